"""Fig. 6: UCT and AcT on the non-Lipschitz g(x) (kappa_p = 1, 5, 10): x of visited nodes vs depth, and nu(x).

For each planner and kappa_p (UCT's exploration constant c = kappa_p), ``--executions`` independent
searches from the root interval [0, 1], each with ``--sims`` simulations. A *visited node* is a node of
the search tree (one per simulation that created one; the root excluded); its ``x`` is the midpoint of its
interval and its depth the interval's level. We collect, over all executions, the 2-D histogram of
(depth, x) (the scatter of Fig. 6C), the histogram ``nu(x)`` (100 bins), the fraction of visited x below
0.5, the mean and max depth, the spread of ``nu(x)`` (its entropy and standard deviation) and the best
``g`` found per execution. A second figure gives panels A and B: ``g(x)`` and the Lipschitz constant
``M`` averaged over the transitions between consecutive depths, for x < 0.5 and x >= 0.5.

    python -m torchact.reproduce fig6 --executions 1000 --sims 5000        # paper: 1000 executions each
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from typing import Optional, Sequence

import numpy as np
import torch

import problems as problem_registry
from problems.gx import IntervalTree
from problems.gx import g as g_fn
from torchact.search import search
from torchact.search_base import SearchConfig
from torchact.uct import UCTConfig, UCTPlanner

from .fig5 import IdentityEFE
from torchact.reproduce import check_outputs, open_output, save_figure

__all__ = ["visited_nodes", "run_fig6", "lipschitz_by_depth", "main"]

X_BINS = 100      # bins of nu(x)
SCATTER_BINS = 256  # x bins of the (depth, x) scatter histogram


def visited_nodes(problem, planner: str, *, kappa: float, sims: int, seed: int, batch: int = 1,
                  uct_discounted: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """One execution: ``(depth [n], state [n])`` of every tree node but the root."""
    L = problem.env.tree.L
    gen = torch.Generator().manual_seed(seed)
    if planner == "uct":
        cfg = UCTConfig(simulations=sims, c=kappa, discount=0.95 if uct_discounted else 1.0, max_depth=L)
        res = UCTPlanner.for_problem(problem, cfg).plan(problem.model.initial_belief(), generator=gen)
        return np.asarray(res.tree.depth[1:]), np.asarray(res.tree.state[1:])
    cfg = SearchConfig(simulations=sims, batch=batch, expand="one", kappa=kappa, gamma=1.0, delta=0.95,
                       epsilon=0.4, root_action="efe", greedy=True)
    res = search(problem.model, problem.model.initial_belief(), config=cfg, generator=gen,
                 evaluator=IdentityEFE(problem.model))
    t, n = res.tree, res.tree.num_nodes
    k = torch.argmax(t.belief_val[0][1:n], dim=1, keepdim=True)
    states = t.belief_idx[0][1:n].gather(1, k).squeeze(1) if t.belief_idx[0] is not None else k.squeeze(1)
    return t.depth[1:n].numpy(), states.numpy()


def lipschitz_by_depth(L: int) -> dict:
    """Panel B: mean ``|g(x') - g(x)| / |x' - x|`` over parent -> child transitions into each depth."""
    t = IntervalTree(L)
    mids = t.midpoints()
    gv = g_fn(mids)
    out = {"depth": [], "left": [], "right": []}
    for d in range(1, L + 1):
        ch = np.arange(2 ** d - 1, 2 ** (d + 1) - 1)
        par = (ch - 1) // 2
        M = np.abs(gv[ch] - gv[par]) / np.abs(mids[ch] - mids[par])
        left = mids[ch] < 0.5
        out["depth"].append(d)
        out["left"].append(float(M[left].mean()))
        out["right"].append(float(M[~left].mean()))
    return out


def run_fig6(*, planners: Sequence[str], kappas: Sequence[float], executions: int, sims: int, seed: int = 0,
             batch: int = 1, scale: float = 1.0, uct_discounted: bool = False, reward: str = "leaf",
             log=print) -> dict:
    problem = problem_registry.make("gx", scale=scale, reward=reward)
    L = problem.env.tree.L
    gmid = problem.env._g
    mids = problem.env.tree.midpoints()
    res = {"settings": {"planners": list(planners), "kappas": list(kappas), "executions": executions, "sims": sims,
                        "seed": seed, "batch": batch, "scale": scale, "uct_discounted": uct_discounted, "reward": reward,
                        "levels": L, "threads": torch.get_num_threads(),
                        "visited_node": "every search-tree node but the root; x = midpoint of its interval"},
           "runs": {}, "lipschitz": lipschitz_by_depth(L)}
    for pl in planners:
        for kp in kappas:
            t0 = time.perf_counter()
            hist2d = np.zeros((L + 1, SCATTER_BINS), dtype=np.int64)
            nu = np.zeros(X_BINS, dtype=np.int64)
            depth_sum = n_tot = n_left = depth_max = 0
            best_g, x_sum, x2_sum = [], 0.0, 0.0
            depth_counts = np.zeros(L + 1, dtype=np.int64)
            for e in range(executions):
                d, s = visited_nodes(problem, pl, kappa=kp, sims=sims, seed=seed + e, batch=batch,
                                     uct_discounted=uct_discounted)
                x = mids[s]
                xb = np.minimum((x * SCATTER_BINS).astype(np.int64), SCATTER_BINS - 1)
                np.add.at(hist2d, (d, xb), 1)
                nu += np.bincount(np.minimum((x * X_BINS).astype(np.int64), X_BINS - 1), minlength=X_BINS)
                depth_counts += np.bincount(d, minlength=L + 1)
                n_tot += x.size
                n_left += int((x < 0.5).sum())
                depth_sum += int(d.sum())
                depth_max = max(depth_max, int(d.max()))
                x_sum += float(x.sum())
                x2_sum += float((x ** 2).sum())
                best_g.append(float(gmid[s].max()))
            p = nu / nu.sum()
            nz = p[p > 0]
            mean_x = x_sum / n_tot
            r = {"kappa": kp, "nodes": int(n_tot), "frac_below_half": n_left / n_tot, "depth_mean": depth_sum / n_tot,
                 "depth_max": depth_max, "x_mean": mean_x, "x_sd": math.sqrt(max(x2_sum / n_tot - mean_x ** 2, 0.0)),
                 "nu_entropy": float(-(nz * np.log(nz)).sum()), "nu_entropy_max": math.log(X_BINS),
                 "best_g_mean": float(np.mean(best_g)), "best_g_ge_0.99": float(np.mean(np.array(best_g) >= 0.99)),
                 "depth_counts": depth_counts.tolist(), "nu": nu.tolist(), "hist2d": hist2d.tolist(),
                 "seconds": time.perf_counter() - t0}
            r["seconds_per_execution"] = r["seconds"] / executions
            res["runs"][f"{pl}/kappa={kp:g}"] = r
            log(f"{pl:4s} kappa={kp:<4g} below 0.5: {r['frac_below_half']:.3f} | depth mean {r['depth_mean']:.2f} max "
                f"{depth_max} | nu entropy {r['nu_entropy']:.3f}/{math.log(X_BINS):.3f} sd {r['x_sd']:.3f} | best g "
                f"{r['best_g_mean']:.3f} | {r['seconds']:.1f} s")
    return res


def plot(res: dict, path: str, path_g: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = res["settings"]
    planners, kappas = st["planners"], st["kappas"]
    fig, axes = plt.subplots(2 * len(planners), len(kappas), figsize=(4.2 * len(kappas), 3.3 * 2 * len(planners)),
                             squeeze=False, gridspec_kw={"height_ratios": [2, 1] * len(planners)})
    for i, pl in enumerate(planners):
        for j, kp in enumerate(kappas):
            r = res["runs"].get(f"{pl}/kappa={kp:g}")
            ax, axh = axes[2 * i, j], axes[2 * i + 1, j]
            if r is None:
                continue
            h = np.asarray(r["hist2d"], dtype=float)
            dd, xb = np.nonzero(h)
            xc = (xb + 0.5) / h.shape[1]
            w = np.log1p(h[dd, xb])
            ax.scatter(xc, dd, s=4 + 10 * w / max(w.max(), 1), c=w, cmap="viridis", alpha=0.6, lw=0)
            ax.set_ylim(h.shape[0] - 0.5, -0.5)
            ax.set_xlim(0, 1)
            ax.axvline(0.5, color="grey", lw=0.5)
            ax.set_title(f"{pl.upper()}  kappa_p = {kp:g}  (below 0.5: {r['frac_below_half']:.2f}, "
                         f"mean depth {r['depth_mean']:.1f})", fontsize=8)
            ax.set_ylabel("depth")
            nu = np.asarray(r["nu"], dtype=float)
            axh.bar((np.arange(nu.size) + 0.5) / nu.size, nu / nu.sum(), width=1 / nu.size, color="tab:blue")
            axh.set_xlim(0, 1)
            axh.set_ylabel("nu(x)")
            axh.set_xlabel("x")
    fig.suptitle(f"g(x): visited nodes, {st['executions']} executions x {st['sims']} simulations "
                 f"(batch {st['batch']})", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.5))
    x = np.linspace(1e-3, 1, 20001)
    a.plot(x, g_fn(x), lw=0.3)
    a.set_title("A: g(x), eq. (10)")
    a.set_xlabel("x")
    lp = res["lipschitz"]
    b.semilogy(lp["depth"], lp["left"], "b-o", ms=3, label="x < 0.5")
    b.semilogy(lp["depth"], lp["right"], "r-o", ms=3, label="x >= 0.5")
    b.set_title("B: mean Lipschitz constant M of transitions into each depth", fontsize=9)
    b.set_xlabel("depth")
    b.legend()
    fig.tight_layout()
    save_figure(fig, path_g, dpi=110)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m torchact.reproduce fig6", description=__doc__.splitlines()[0])
    p.add_argument("--planners", default="uct,act", help="comma-separated subset of uct, act")
    p.add_argument("--kappas", type=float, nargs="+", default=[1.0, 5.0, 10.0], help="kappa_p values (UCT: c)")
    p.add_argument("--executions", type=int, default=1000, help="independent searches per planner and kappa")
    p.add_argument("--sims", type=int, default=5000, help="simulations per search")
    p.add_argument("--batch", type=int, default=1, help="AcT walkers per iteration (1 = Algorithm 1 exactly)")
    p.add_argument("--scale", type=float, default=1.0, help="C = softmax(scale * g(midpoint))")
    p.add_argument("--uct-discounted", action="store_true", help="UCT on returns discounted by 0.95")
    p.add_argument("--reward", choices=("leaf", "every"), default="leaf",
                   help="UCT's reward: g at the final leaf (default) or g(midpoint) on entering every state")
    p.add_argument("--seed", type=int, default=0, help="execution e uses seed + e")
    p.add_argument("--out", default="docs/results", help="folder for fig6.json, fig6.png, fig6_g.png")
    p.add_argument("--tag", default="", help="suffix for the file names")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--plot-only", metavar="JSON", default=None, help="run nothing: re-plot a fig6 result file")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    planners = [s.strip() for s in args.planners.split(",") if s.strip()]
    if not planners or any(p not in ("uct", "act") for p in planners):
        raise SystemExit(f"--planners must be a subset of uct,act, got {args.planners!r}")
    if args.executions < 1 or args.sims < 1:
        raise SystemExit("--executions and --sims must be positive")
    torch.set_num_threads(args.threads)
    pp, pg = os.path.join(args.out, f"fig6{args.tag}.png"), os.path.join(args.out, f"fig6{args.tag}_g.png")
    jp = os.path.join(args.out, f"fig6{args.tag}.json")
    check_outputs(pp, pg, *([] if args.plot_only else [jp]))  # before the work, not after it
    os.makedirs(args.out, exist_ok=True)
    if args.plot_only:
        with open(args.plot_only) as fh:
            plot(json.load(fh), pp, pg)
        print(f"wrote {pp} and {pg}")
        return 0
    res = run_fig6(planners=planners, kappas=args.kappas, executions=args.executions, sims=args.sims,
                   seed=args.seed, batch=args.batch, scale=args.scale, uct_discounted=args.uct_discounted,
                   reward=args.reward)
    with open_output(jp) as fh:
        json.dump(res, fh)
    plot(res, pp, pg)
    print(f"wrote {jp}, {pp} and {pg}")
    return 0
