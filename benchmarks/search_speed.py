"""Simulations per second of one AcT decision on RS(7,8) (both models, heuristic on), K = 1, 16, 64.

    python benchmarks/search_speed.py

Median of 3 seeded decisions each, 1 torch thread; the figures quoted in docs/algorithm.md §3.
"""
from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

import problems  # noqa: E402
from torchact.search import search  # noqa: E402
from torchact.search_base import SearchConfig  # noqa: E402


def main() -> int:
    torch.set_num_threads(1)
    print(f"torch threads {torch.get_num_threads()}")
    for model in ("factorised", "unfactorised"):
        p = problems.make("rocksample", model=model, heuristic=True)
        root = p.model.initial_belief()
        base = None
        for K in (1, 16, 64):
            sims = 400 if K == 1 else 1350
            cfg = SearchConfig(simulations=sims, batch=K, delta=0.95, epsilon=0.4)
            ts = []
            for rep in range(3):
                t = time.perf_counter()
                search(p.model, root, config=cfg, generator=torch.Generator().manual_seed(rep), prior=p.prior)
                ts.append(time.perf_counter() - t)
            rate = sims / sorted(ts)[1]
            base = base or rate
            print(f"RS(7,8) {model:13s} K={K:3d}: {rate:8.0f} simulations/s ({rate / base:4.1f}x K=1)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
