"""Tiger (``examples/tiger.pomdp``): the exact EFE plan's margin between listening and opening the door
that the evidence points to, after one and two net agreeing listens, for horizons ``d`` (the whole depth-d
tree, ``leaf="zero"``: the d-step problem). Positive: the plan opens.

    python -m benchmarks.tiger_margins --horizons 3,4,5,6,8,10,18
"""
from __future__ import annotations

import argparse

import torch

import problems
from torchact.search import SearchConfig, search


def margins(horizons, delta: float = 0.95) -> list[tuple[int, float, float, int]]:
    m = problems.make("pomdp").model
    rows = []
    for d in horizons:
        cfg = SearchConfig(search="sophisticated", simulations=10 ** 6, batch=64, delta=delta,
                           epsilon=delta ** d + 1e-12, leaf="zero")
        out = []
        for net in (1, 2):
            p = 0.85 ** net / (0.85 ** net + 0.15 ** net)            # P(tiger-left) after net listens left
            b = m.belief_from_dense([torch.tensor([[p, 1 - p]], dtype=torch.float64)])
            r = search(m, b, config=cfg, generator=torch.Generator().manual_seed(0))
            out.append(float(r.q[0] - r.q[2]))                       # Q(listen) - Q(open-right)
        rows.append((d, out[0], out[1], int(r.stats["tree_edges"])))
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--horizons", default="3,4,5,6,7,8,10,18")
    a = ap.parse_args(argv)
    print("| horizon d | Q(listen) - Q(open) at net 1 | at net 2 | edges of the depth-d tree |")
    print("|---|---|---|---|")
    for d, m1, m2, e in margins([int(x) for x in a.horizons.split(",")]):
        print(f"| {d} | {m1:.2f} | {m2:.2f} | {e} |")


if __name__ == "__main__":
    main()
