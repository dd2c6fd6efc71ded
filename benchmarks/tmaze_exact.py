"""T-maze exact planning: time to the exact depth-H expected free energy values, H = 4..8.

The sophisticated search with a budget that expands the whole AND-OR tree (``batch`` walkers, every unused
action expanded, outcome threshold 1e-12) stops when the root is solved; its root ``q`` is then the
exhaustive recursion's (checked against :func:`torchact.sophisticated.exhaustive_q` up to ``--check``).
The pymdp 1.0.4 figures were measured on this kind of machine (2 cores) and are fixed references here:
its sophisticated-inference tree search took 4.2 s at H = 5 and over 480 s at H = 6; its exhaustive policy
evaluation 7.5 s (5.4 GB) at horizon 10 and ran out of memory at 11.

    python -m benchmarks.tmaze_exact --horizons 4,5,6,7,8 --repeats 3
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import problems
from torchact import SearchConfig
from torchact.results import check_output_flags, output_file
from torchact.search import search
from torchact.sophisticated import exhaustive_q

PYMDP_SI = {5: 4.2, 6: 480.0}  # seconds; H = 6 is a lower bound ("over 480 s")


def exact_config(H: int, batch: int = 256) -> SearchConfig:
    """A sophisticated-search budget that expands the whole depth-``H`` AND-OR tree of the T-maze."""
    return SearchConfig(search="sophisticated", simulations=10 ** 8, batch=batch, expand="all", delta=0.9,
                        epsilon=0.9 ** H + 1e-12, outcome_threshold=1e-12)


def exact_time(H: int, repeats: int = 3, batch: int = 256) -> float:
    """Median seconds to the exact depth-``H`` values of the T-maze (benchmarks/peers.py times pymdp beside it)."""
    m = problems.make("tmaze").model
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        res = search(m, m.initial_belief(), config=exact_config(H, batch), generator=torch.Generator().manual_seed(r))
        times.append(time.perf_counter() - t0)
    assert res.stats["solved"], "the budget did not expand the whole tree"
    return statistics.median(times)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--horizons", default="4,5,6,7,8")
    ap.add_argument("--repeats", type=int, default=3, help="timings per horizon (the median is printed)")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--check", type=int, default=4, help="compare with the plain recursion up to this H")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="write the rows as JSON")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    a = ap.parse_args(argv)
    check_output_flags({"--out": a.out}, overwrite=a.overwrite, error=ap.error)
    torch.set_num_threads(a.threads)
    m = problems.make("tmaze").model
    rows = []
    print(f"threads {torch.get_num_threads()}, batch {a.batch}")
    print("| H | seconds (median) | edges | nodes | q(cue) | max abs diff to recursion | pymdp SI tree search | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for H in [int(x) for x in a.horizons.split(",")]:
        cfg = exact_config(H, a.batch)
        times = []
        for r in range(a.repeats):
            t0 = time.perf_counter()
            res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(r))
            times.append(time.perf_counter() - t0)
        assert res.stats["solved"], "the budget did not expand the whole tree"
        diff = float("nan")
        if H <= a.check:
            diff = float((res.q - exhaustive_q(m, m.initial_belief(), cfg)).abs().max())
        sec = statistics.median(times)
        ref = PYMDP_SI.get(H)
        ratio = f"{ref / sec:,.0f}x" + (" (at least)" if H == 6 else "") if ref else "—"
        print(f"| {H} | {sec:.3f} | {res.stats['tree_edges']} | {res.stats['tree_nodes']} | {float(res.q[3]):.4f} | "
              f"{diff:.1e} | {f'{ref:g} s' if ref else '—'} | {ratio} |", flush=True)
        rows.append({"H": H, "seconds": times, "edges": res.stats["tree_edges"], "nodes": res.stats["tree_nodes"],
                     "q": res.q.tolist(), "max_abs_diff": diff, "threads": torch.get_num_threads()})
    if a.out:
        with output_file(a.out, overwrite=a.overwrite) as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
