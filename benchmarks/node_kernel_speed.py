"""The node kernel's effect on the task rows' decisions (issue 23): simulations per ``--seconds`` decision from the
start belief of RockSample at the task preferences' defaults, with the compiled node kernel and without it
(``TORCHACT_NODE_KERNEL=0``: the numpy path), the two alternated decision by decision in one process.

    python -m benchmarks.node_kernel_speed [--n 7 --k 8] [--seconds 0.25] [--rounds 5] [--out FILE.json]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.node_kernel_speed", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=7)
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=0.25)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    import torch

    import problems
    from torchact.efe import perceive
    from torchact.search import search
    from torchact.search_base import SearchConfig
    torch.set_num_threads(1)
    p = problems.make("rocksample", n=a.n, k=a.k, preferences="task", heuristic=True)
    root = perceive(p.model, p.model.initial_belief(), None, p.env.reset(0))
    kw = {k: v for k, v in p.defaults.items() if k in SearchConfig.__dataclass_fields__}
    kw.update(simulations=None, seconds=a.seconds, search="sophisticated")
    cfg = SearchConfig(**kw)
    sims: dict = {"kernel": [], "numpy": []}
    before = os.environ.get("TORCHACT_NODE_KERNEL")
    try:
        for r in range(a.rounds + 1):                    # round 0 warms both up and is not counted
            for arm in (("kernel", "numpy") if r % 2 else ("numpy", "kernel")):
                os.environ["TORCHACT_NODE_KERNEL"] = "1" if arm == "kernel" else "0"
                res = search(p.model, root, config=cfg, generator=torch.Generator().manual_seed(r), prior=p.prior)
                if r:
                    sims[arm].append(res.stats.simulations)
    finally:
        if before is None:
            os.environ.pop("TORCHACT_NODE_KERNEL", None)
        else:
            os.environ["TORCHACT_NODE_KERNEL"] = before
    load = open("/proc/loadavg").read().split()[0] if os.path.exists("/proc/loadavg") else "?"
    med = {k: statistics.median(v) for k, v in sims.items()}
    out = {"n": a.n, "k": a.k, "seconds": a.seconds, "rounds": a.rounds, "simulations": sims, "median": med,
           "ratio": med["kernel"] / med["numpy"], "load_average": load}
    print(f"RS({a.n},{a.k}) task defaults, {a.seconds} s per decision, load {load}: kernel {med['kernel']:.0f} "
          f"simulations, numpy {med['numpy']:.0f}: {out['ratio']:.2f}x")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
