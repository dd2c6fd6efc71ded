"""The sophisticated search's tree cost against another checkout, interleaved (issue 23, docs/performance.md §10).

    python -m benchmarks.tree_speed --trees /work/main,. --rounds 5 --sims 300 --decisions 3 \
        [--n 7 --k 8 --model unfactorised] [--out docs/results/issue23/tree_speed_rs78u.json]

Each round runs, for every tree in turn, one subprocess (``PYTHONPATH`` and working directory the tree) that
plans ``--decisions`` decisions of ``--sims`` simulations from RockSample's first belief (seeds 0, 1, ...,
after one warm-up decision; the task rows' settings: ``--heuristic --search sophisticated --preferences
task``, best-first, the rollout leaf, 1 thread) and reports the seconds of the decisions and the seconds
spent in the rollout leaf (``torchact.sophisticated.rollout_values``, timed by a wrapper), both in CPU
seconds of the process (:data:`CLOCK`; the wall seconds of the decisions too). The tree's cost
is the rest. Budgets are in simulations, so every tree builds the same trees when it is bit-identical to the
other (the root ``q`` of every decision is compared); the seconds depend on the machine's load, so the
rounds alternate the trees and the ratios are of the medians (and of the fastest rounds, the least
disturbed by other jobs), printed with the load average.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

#: the worker's clock: the process's CPU seconds (one thread), which a loaded machine inflates far less
#: than the wall clock (waiting for a core is not counted); the wall seconds are reported beside them
CLOCK = time.process_time


def worker(a) -> None:
    import torch

    import problems
    import torchact.sophisticated as soph
    from torchact.search import SearchConfig, search

    torch.set_num_threads(1)
    p = problems.make("rocksample", n=a.n, k=a.k, model=a.model, heuristic=True, preferences="task")
    base = {k: v for k, v in p.defaults.items() if k != "simulations"}
    cfg = SearchConfig(**{**base, "search": "sophisticated", "simulations": a.sims, "seconds": None})
    spent = [0.0]
    inner = soph.rollout_values

    def timed(*args, **kw):
        t = CLOCK()
        try:
            return inner(*args, **kw)
        finally:
            spent[0] += CLOCK() - t

    soph.rollout_values = timed
    b = p.model.initial_belief()
    search(p.model, b, config=cfg, generator=torch.Generator().manual_seed(0), prior=p.prior)  # warm-up
    spent[0] = 0.0
    qs = []
    t, w = CLOCK(), time.perf_counter()
    for i in range(a.decisions):
        r = search(p.model, b, config=cfg, generator=torch.Generator().manual_seed(i), prior=p.prior)
        qs.append(r.stats.root_q)
    total, wall = CLOCK() - t, time.perf_counter() - w
    print(json.dumps({"total": total, "rollout": spent[0], "wall": wall, "q": qs}))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.tree_speed", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trees", default="/work/main,.", help="comma-separated checkouts; the first is the baseline")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--sims", type=int, default=300)
    ap.add_argument("--decisions", type=int, default=3)
    ap.add_argument("--n", type=int, default=7)
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--model", default="unfactorised", choices=("unfactorised", "factorised", "per-rock"))
    ap.add_argument("--out", default=None, help="write the rounds and the ratios as JSON")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        worker(a)
        return 0
    from torchact.results import check_output_flags, output_file

    check_output_flags({"--out": a.out}, overwrite=a.overwrite, error=ap.error)
    trees = [os.path.abspath(t) for t in a.trees.split(",")]
    for t in trees:
        if not os.path.isdir(os.path.join(t, "torchact")):
            print(f"error: {t} holds no torchact package", file=sys.stderr)
            return 2
    args = ["--worker", "--sims", str(a.sims), "--decisions", str(a.decisions), "--n", str(a.n), "--k", str(a.k),
            "--model", a.model]
    runs: dict = {t: [] for t in trees}
    loads = []
    for r in range(a.rounds):
        for t in trees:
            env = {**os.environ, "PYTHONPATH": t}
            out = subprocess.run([sys.executable, os.path.abspath(__file__), *args], cwd=t, env=env,
                                 capture_output=True, text=True)
            if out.returncode:
                print(f"error: the worker in {t} failed: {out.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
                return 2
            runs[t].append(json.loads(out.stdout.strip().splitlines()[-1]))
        loads.append(os.getloadavg()[0])
        print(f"round {r + 1}: " + "  ".join(
            f"{os.path.basename(t) or t}: CPU {runs[t][-1]['total']:.3f} s, tree "
            f"{runs[t][-1]['total'] - runs[t][-1]['rollout']:.3f} s" for t in trees) + f"  (load {loads[-1]:.2f})",
            flush=True)
    summary = {}
    for t in trees:
        tot = statistics.median(x["total"] for x in runs[t]) / a.decisions
        tree = statistics.median(x["total"] - x["rollout"] for x in runs[t]) / a.decisions
        summary[t] = {"seconds_per_decision": tot, "tree_seconds_per_decision": tree,
                      "rollout_seconds_per_decision": tot - tree,
                      "min_tree_seconds_per_decision": min(x["total"] - x["rollout"] for x in runs[t]) / a.decisions}
    b = trees[0]
    for t in trees:
        s = summary[t]
        s["tree_speedup"] = summary[b]["tree_seconds_per_decision"] / s["tree_seconds_per_decision"]
        s["decision_speedup"] = summary[b]["seconds_per_decision"] / s["seconds_per_decision"]
        s["min_tree_speedup"] = summary[b]["min_tree_seconds_per_decision"] / s["min_tree_seconds_per_decision"]
        s["wall_seconds_per_decision"] = statistics.median(x["wall"] for x in runs[t]) / a.decisions
        s["same_q_as_baseline"] = runs[t][0]["q"] == runs[b][0]["q"]
        print(f"{t}: CPU {s['seconds_per_decision'] * 1e3:.1f} ms per decision ({s['decision_speedup']:.2f}x), tree "
              f"{s['tree_seconds_per_decision'] * 1e3:.1f} ms ({s['tree_speedup']:.2f}x; fastest round "
              f"{s['min_tree_seconds_per_decision'] * 1e3:.1f} ms, {s['min_tree_speedup']:.2f}x), rollout "
              f"{s['rollout_seconds_per_decision'] * 1e3:.1f} ms; root q equal to the baseline's: "
              f"{s['same_q_as_baseline']} (wall {s['wall_seconds_per_decision'] * 1e3:.1f} ms per decision)")
    print(f"load average (1 min) per round: {', '.join(f'{x:.2f}' for x in loads)}")
    if a.out:
        with output_file(a.out, overwrite=a.overwrite) as f:
            json.dump({"args": vars(a), "trees": trees, "summary": summary, "runs": runs, "loadavg_1min": loads,
                       "time": time.strftime("%Y-%m-%dT%H:%M:%S")}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
