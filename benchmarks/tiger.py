"""Tiger (``examples/tiger.pomdp``): AcT's searches next to the optimal finite-horizon value.

The optimum is computed here by value iteration on a fine belief grid (two states: the belief is one number
``p = P(tiger-left)``; linear interpolation between grid points), for the same horizon as the episodes and
the file's discount: ``V_t(p) = max_a [R(p, a) + delta sum_o P(o | p, a) V_{t-1}(p'_{a,o})]``, ``V_0 = 0``.
Each planner row runs ``--episodes`` episodes through ``torchact.run`` (raw JSONL kept under ``--out-dir``)
and prints the mean discounted return ± s.e. and its ratio to the optimum.

    python -m benchmarks.tiger --episodes 100 --out-dir docs/results
"""
from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np

from torchact.pomdp_file import load_pomdp

DEFAULT_FILE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", "tiger.pomdp")

#: (label, extra flags, raw JSONL name) of the planner rows; rows 1-5 ran before issue 22 (best-first, no merge);
#: the rows without --greedy ran when the .pomdp default sampled the root's softmax(-gamma q) (before the ninth
#: landing, docs/pomdp.md §8): they name --no-greedy so that they reproduce their JSONL
_OLD = ["--anytime", "best-first", "--no-merge"]
_S = "--no-greedy"
ROWS = (
    ("paper search", ["--search", "paper", _S], "tiger_row0"),
    ("sophisticated best-first (the .pomdp default before issue 22)", ["--search", "sophisticated", _S, *_OLD],
     "tiger_row1"),
    ("sophisticated best-first, greedy", ["--search", "sophisticated", "--greedy", *_OLD], "tiger_row2"),
    ("sophisticated best-first, greedy, 1000 sims", ["--search", "sophisticated", "--greedy", "--sims", "1000",
                                                     *_OLD], "tiger_row3"),
    ("sophisticated best-first, greedy, d_max 3", ["--search", "sophisticated", "--greedy", "--epsilon", "0.8574",
                                                   *_OLD], "tiger_row4"),
    ("exact EFE plan, d_max 3 (whole tree)", ["--search", "sophisticated", "--greedy", "--epsilon", "0.8574",
                                              "--sims", "100000", "--batch", "256", "--expand", "all", *_OLD],
     "tiger_row5"),
    ("sophisticated, iterative deepening (the .pomdp default before share_depths)", [_S, "--no-share-depths"],
     "tiger22_deepening"),
    ("sophisticated, iterative deepening, greedy", ["--greedy", "--no-share-depths"], "tiger22_deepening_greedy"),
    ("sophisticated, bounds", ["--anytime", "bounds", _S], "tiger22_bounds"),
    ("sophisticated, best-first, merged", ["--anytime", "best-first", _S], "tiger22_best-first"),
    ("sophisticated, iterative deepening, reuse", ["--reuse", _S, "--no-share-depths"], "tiger22_deepening_reuse"),
    # issue 22, second half: beliefs shared across depths (the default since), and the rollout leaf at the frontier
    ("sophisticated, deepening, shared across depths, sampled (the .pomdp default before the ninth landing)", [_S],
     "tiger22/share_sampled"),
    ("sophisticated, deepening, shared across depths, greedy (the .pomdp default)", ["--greedy"],
     "tiger22/share_greedy"),
    ("sophisticated, deepening, rollout leaf (uniform, predicted)", ["--leaf", "rollout", _S],
     "tiger22/rollout_uniform_sampled"),
)


def dense_tables(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """``T[a, s, s2]``, ``O[a, s2, o]``, expected reward ``R[a, s]``, start ``b0`` and the discount of a file."""
    spec = load_pomdp(path)
    S, A, Z = spec.num_states, spec.num_actions, spec.num_observations
    T = np.zeros((A, S, S))
    a, s, s2, p = spec.T
    np.add.at(T, (a, s, s2), p)
    O = np.zeros((A, S, Z))
    a, s2, o, p = spec.O
    np.add.at(O, (a, s2, o), p)
    R = np.zeros((A, S))
    for ai in range(A):
        for si in range(S):
            for s2i in range(S):
                for oi in range(Z):
                    w = T[ai, si, s2i] * O[ai, s2i, oi]
                    if w:
                        R[ai, si] += w * float(spec.reward(ai, si, s2i, oi))
    return T, O, R, np.asarray(spec.start, dtype=np.float64), spec.discount


def optimal_value(path: str, horizon: int, grid: int = 20001) -> float:
    """The optimal ``horizon``-step discounted value from the file's start belief (two-state files only)."""
    T, O, R, b0, delta = dense_tables(path)
    A, S, _ = T.shape
    if S != 2:
        raise ValueError(f"the belief-grid value iteration handles two states, {path} has {S}")
    p = np.linspace(0.0, 1.0, grid)                                      # P(state 0)
    b = np.stack([p, 1 - p], 1)                                          # [G, 2]
    V = np.zeros(grid)
    for _ in range(horizon):
        best = np.full(grid, -np.inf)
        for a in range(A):
            pred = b @ T[a]                                              # [G, S2]
            joint = pred[:, :, None] * O[a][None]                        # [G, S2, Z]
            po = joint.sum(1)                                            # [G, Z]
            post0 = np.where(po > 0, joint[:, 0, :] / np.maximum(po, 1e-300), 0.5)
            cont = (po * np.interp(post0, p, V)).sum(1)
            best = np.maximum(best, b @ R[a] + delta * cont)
        V = best
    return float(np.interp(b0[0], p, V))


def run_row(flags: list[str], episodes: int, out: str, file: str) -> list[dict]:
    from torchact.run import main

    argv = ["--pomdp", file, "--episodes", str(episodes), "--quiet", "--out", out, *flags]
    if os.path.exists(out):
        argv.append("--resume")
    if main(argv) != 0:
        raise SystemExit(f"run failed: {argv}")
    with open(out) as f:
        return [json.loads(line) for line in f if line.strip()]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--file", default=DEFAULT_FILE)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=20, help="episode length (the runner's cap for .pomdp files)")
    ap.add_argument("--out-dir", default="docs/results")
    ap.add_argument("--rows", default=None, help="comma-separated row numbers to run (default all)")
    a = ap.parse_args(argv)
    opt = optimal_value(a.file, a.horizon)
    print(f"optimal {a.horizon}-step discounted value (belief-grid value iteration): {opt:.3f}")
    print("| planner | mean discounted return ± s.e. | fraction of optimal | steps | s/decision | N |")
    print("|---|---|---|---|---|---|")
    pick = None if a.rows is None else {int(x) for x in a.rows.split(",")}
    for i, (label, flags, name) in enumerate(ROWS):
        if pick is not None and i not in pick:
            continue
        out = os.path.join(a.out_dir, f"{name}.jsonl")
        recs = run_row(flags, a.episodes, out, a.file)
        r = np.array([x["discounted_return"] for x in recs])
        se = r.std(ddof=1) / math.sqrt(len(r)) if len(r) > 1 else float("nan")
        spd = np.mean([x["seconds_per_decision"] for x in recs])
        steps = np.mean([x["steps"] for x in recs])
        print(f"| {label} (`{' '.join(flags) or 'defaults'}`) | {r.mean():.2f} ± {se:.2f} | {r.mean() / opt:.2f} | "
              f"{steps:.1f} | {spd:.4f} | {len(r)} |", flush=True)


if __name__ == "__main__":
    main()
