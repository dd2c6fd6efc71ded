"""Per-node cost of the factored RockSample model against the number of rocks ``k``: the gated likelihoods
(evaluated on the marginals) against the same model with joint tables (``joint=True``, ``2^k`` entries per
node), for the three per-node kernels: prediction + EFE (``propagate`` + ``efe_terms``, the paper search's
node) and outcome branching (``outcome_branches``, the sophisticated search's edge).

``python -m benchmarks.node_cost [--ks 4,...,15] [--joint-max 10] [--nodes 64] [--repeat 5]
[--out docs/results/node_cost.json] [--plot docs/node_cost.png]``

Layout: RockSample(11, k), rocks drawn with ``layout_seed`` 0; ``nodes`` beliefs per batch (position known,
rock marginals uniform in (0.05, 0.95)), one action per node (cycling over all actions). Each ``k`` runs
both arms interleaved ``repeat`` times after a warm-up; the median time per node is reported (microseconds),
with the load average. ``--joint-max``: the largest ``k`` the joint arm runs at (its tables grow as 2^k).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
import torch

from torchact.results import check_output_flags, output_file


def _beliefs(model, layout, nodes: int, rng):
    P = layout.n ** 2 + 1
    pos = rng.integers(0, layout.n ** 2, nodes)
    d = [torch.zeros(nodes, P, dtype=torch.float64)]
    d[0][torch.arange(nodes), torch.as_tensor(pos)] = 1.0
    for _ in range(layout.k):
        p = torch.as_tensor(rng.uniform(0.05, 0.95, nodes))
        d.append(torch.stack([1 - p, p], 1))
    return model.belief_from_dense(d)


def _time(fn, reps: int = 3) -> float:
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def measure(k: int, nodes: int, repeat: int, joint: bool, n: int = 11) -> dict:
    from problems.rocksample import build_factorised, random_layout
    from torchact.efe import efe_terms, outcome_branches, propagate
    lay = random_layout(n, k, 0)
    arms = {"gated": build_factorised(lay)}
    if joint:
        arms["joint"] = build_factorised(lay, joint=True)
    u = torch.arange(nodes) % (5 + k)
    beliefs = {a: _beliefs(m, lay, nodes, np.random.default_rng(0)) for a, m in arms.items()}
    kernels = {
        "efe": lambda m, b: efe_terms(m, b, u, propagate(m, b, u)),
        "branches": lambda m, b: outcome_branches(m, propagate(m, b, u), u, 0.0),
    }
    out = {"k": k, "n": n, "nodes": nodes}
    for kname, fn in kernels.items():
        runs = {a: [] for a in arms}
        for a, m in arms.items():              # warm-up
            fn(m, beliefs[a])
        for r in range(repeat):
            for a in (list(arms) if r % 2 == 0 else list(arms)[::-1]):
                m, b = arms[a], beliefs[a]
                runs[a].append(_time(lambda: fn(m, b)) / nodes * 1e6)
        for a in arms:
            out[f"{kname}_{a}_us"] = statistics.median(runs[a])
            out[f"{kname}_{a}_all"] = runs[a]
    return out


def plot(rows: list, path: str, load: tuple) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
    for i, (kname, title) in enumerate((("efe", "prediction + EFE (paper search node)"),
                                        ("branches", "outcome branches (sophisticated edge)"))):
        for arm, style in (("gated", "o-"), ("joint", "s--")):
            pts = [(r["k"], r[f"{kname}_{arm}_us"]) for r in rows if f"{kname}_{arm}_us" in r]
            if pts:
                ax[i].plot(*zip(*pts), style, label="gated (marginals)" if arm == "gated" else "joint tables (2^k)")
        ax[i].set_yscale("log")
        ax[i].set_xlabel("rocks k")
        ax[i].set_ylabel("microseconds per node")
        ax[i].set_title(title, fontsize=9)
        ax[i].grid(alpha=0.3)
        ax[i].legend(fontsize=8)
    fig.suptitle(f"RockSample(11, k) factorised, 1 thread, batch of {rows[0]['nodes']} nodes; "
                 f"load average {load[0]:.1f}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.node_cost", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ks", default="4,5,6,7,8,9,10,11,12,13,14,15")
    ap.add_argument("--joint-max", type=int, default=10)
    ap.add_argument("--nodes", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default=None)
    ap.add_argument("--plot", default=None)
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out / --plot")
    args = ap.parse_args(argv)
    check_output_flags({"--out": args.out, "--plot": args.plot}, overwrite=args.overwrite, error=ap.error)
    torch.set_num_threads(1)
    load0 = os.getloadavg()
    rows = []

    def save() -> None:
        if args.out:   # after every k, so that a run cut short keeps what it measured
            with output_file(args.out, overwrite=True) as f:  # checked above; rewritten after every k
                json.dump({"argv": sys.argv[1:] if argv is None else list(argv), "load_at_start": load0,
                           "load_at_end": os.getloadavg(), "rows": rows}, f, indent=1)

    for k in (int(x) for x in args.ks.split(",")):
        r = measure(k, args.nodes, args.repeat, k <= args.joint_max)
        rows.append(r)
        save()
        print(f"k={k:2d}  efe: gated {r['efe_gated_us']:8.2f} us/node"
              + (f"  joint {r['efe_joint_us']:9.2f}" if "efe_joint_us" in r else "")
              + f" | branches: gated {r['branches_gated_us']:8.2f}"
              + (f"  joint {r['branches_joint_us']:9.2f}" if "branches_joint_us" in r else ""), flush=True)
    if args.plot:
        plot(rows, args.plot, load0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
