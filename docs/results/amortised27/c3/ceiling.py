"""Issue 27, session 11: the fully observed ceiling of RockSample on the rows' layouts.

With every rock's quality known at the start, the best expected discounted reward (delta = 0.95, the
task's) is E_G[W(G, start)] over the 2^k quality vectors G (each rock good with probability 1/2), where
W(R, p) is the best return from cell p with the good rocks R not yet sampled (subset DP, exact):

    W(R, p) = max( 10 delta^(n - x_p - 1),                       # walk east and exit
                   max_{i in R} delta^d(p, i) (10 + delta W(R - i, i)) )  # walk to rock i, sample it

(moving to rock i takes d Manhattan steps, the sample is the next step; a bad rock is never visited). No
policy of the partially observed problem can score more in expectation (information is free here), so
ceiling - score bounds what any leaf, learned or not, could still add. Usage:
    PYTHONPATH=. python docs/results/amortised27/c3/ceiling.py [--rows FILE:N:K ...]
prints the ceiling per size over layouts 0-99 (and the standard layouts), and each rows file's arms against it.
"""
import argparse
import json
import math
import sys
from collections import defaultdict

import numpy as np

from problems.rocksample import DISCOUNT, random_layout, standard_layout


def ceiling(layout, delta: float = DISCOUNT) -> float:
    n, rocks = layout.n, list(layout.rocks)
    k = len(rocks)
    cells = rocks + [tuple(layout.start)]                       # positions 0..k-1 the rocks, k the start
    d = np.array([[abs(a[0] - b[0]) + abs(a[1] - b[1]) for b in rocks] for a in cells], float)   # [k+1, k]
    exit_v = np.array([10.0 * delta ** (n - c[0] - 1) for c in cells])                        # [k+1]
    W = np.empty((1 << k, k + 1))
    W[0] = exit_v
    pop = np.array([bin(m).count("1") for m in range(1 << k)])
    for c in range(1, k + 1):
        masks = np.nonzero(pop == c)[0]
        best = np.broadcast_to(exit_v, (len(masks), k + 1)).copy()
        for i in range(k):
            m = masks[(masks >> i) & 1 == 1]
            if len(m) == 0:
                continue
            sel = (masks >> i) & 1 == 1
            cont = 10.0 + delta * W[m ^ (1 << i), i]                               # sample i, then go on from i
            cand = delta ** d[:, i][None, :] * cont[:, None]                          # [|m|, k+1]
            best[sel] = np.maximum(best[sel], cand)
        W[masks] = best
    return float(W[:, k].mean())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", nargs="*", default=[], metavar="FILE:N:K",
                   help="benchmarks.amortised leaf rows on RS(N,K) random layouts to set against the ceiling")
    p.add_argument("--layouts", type=int, default=100)
    args = p.parse_args(argv)
    for n, k in [(7, 8), (11, 11), (15, 15)]:
        vals = [ceiling(random_layout(n, k, s)) for s in range(args.layouts)]
        print(f"RS({n},{k}): fully observed ceiling over random layouts 0-{args.layouts - 1}: mean {np.mean(vals):.2f} "
              f"(sd {np.std(vals, ddof=1):.2f}); the standard layout {ceiling(standard_layout(n, k)):.2f}")
    for spec in args.rows:
        f, n, k = spec.rsplit(":", 2)
        n, k = int(n), int(k)
        arms = defaultdict(dict)
        for line in open(f):
            r = json.loads(line)
            arms[(r["budget"], r["arm"])][r["layout_seed"]] = r["discounted_return"]
        for (b, arm), rows in sorted(arms.items()):
            gap = np.array([ceiling(random_layout(n, k, s)) - v for s, v in rows.items()])
            print(f"{f} RS({n},{k}) {b} s {arm}: N = {len(gap)}, score {np.mean(list(rows.values())):.2f}, "
                  f"ceiling - score {gap.mean():.2f} +- {gap.std(ddof=1) / math.sqrt(len(gap)):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
