"""Search throughput: simulations and EFE evaluations per second, ``K = 1, expand=one`` vs the batched default.

``python -m benchmarks.throughput [--problems tmaze,rs78u,rs78f,rs1111u,rs1111f] [--sims N] [--repeat R]``

For each problem, one decision from the first belief of an episode (seed 0) is planned twice in the same
process: with Algorithm 1's ``K = 1, expand="one"`` and with the batched default (``K`` = the problem's,
16 for RockSample). The ratio of simulations per second (batched / K=1) is printed with
``torch.get_num_threads()``. ``--rss`` also measures the peak resident memory of one RS(11,11) decision
at the paper's budget (3,200 simulations, unfactorised), in a fresh subprocess.
Results go to stdout and, with ``--out FILE.json``, to a JSON file.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import subprocess
import sys
import time

import torch

import problems
from torchact.efe import perceive
from torchact.search import SearchConfig, search

PROBLEMS = {
    "tmaze": ("tmaze", {}),  # its own default budget (16) is too small to time: 200
    "rs78u": ("rocksample", {"n": 7, "k": 8, "model": "unfactorised"}),
    "rs78f": ("rocksample", {"n": 7, "k": 8, "model": "factorised"}),
    "rs1111u": ("rocksample", {"n": 11, "k": 11, "model": "unfactorised"}),
    "rs1111f": ("rocksample", {"n": 11, "k": 11, "model": "factorised"}),
}


def one_decision(problem, config: SearchConfig, seed: int = 0) -> dict:
    obs = problem.env.reset(seed)
    b = perceive(problem.model, problem.model.initial_belief(), None, obs)
    g = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    r = search(problem.model, b, config=config, generator=g, prior=problem.prior)
    dt = time.perf_counter() - t0
    return {"seconds": dt, "simulations": r.stats["simulations"], "evaluations": r.stats["evaluations"],
            "sims_per_s": r.stats["simulations"] / dt, "evals_per_s": r.stats["evaluations"] / dt,
            "tree_nodes": r.stats["tree_nodes"], "max_depth": r.stats["max_depth"]}


def bench(name: str, sims: int | None, repeat: int, search_kind: str = "paper") -> dict:
    pname, opts = PROBLEMS[name]
    t0 = time.perf_counter()
    p = problems.make(pname, **opts)
    build = time.perf_counter() - t0
    kw = {k: v for k, v in p.defaults.items() if k in SearchConfig.__dataclass_fields__}
    default = 200 if pname == "tmaze" else kw.get("simulations", 200)
    if search_kind != "paper":
        kw.pop("absorbing", None)  # each search's own default
    base = SearchConfig(**{**kw, "simulations": sims or default, "search": search_kind})
    batched = base if base.batch > 1 else dataclasses.replace(base, batch=16)
    single = dataclasses.replace(base, batch=1, expand="one")
    out = {"problem": name, "search": search_kind, "build_s": build, "simulations": base.simulations,
           "batch": batched.batch}
    for label, cfg in (("k1", single), ("batched", batched)):
        runs = [one_decision(p, cfg) for _ in range(repeat)]
        best = max(runs, key=lambda r: r["sims_per_s"])
        out[label] = best
    out["ratio_sims_per_s"] = out["batched"]["sims_per_s"] / out["k1"]["sims_per_s"]
    out["threads"] = torch.get_num_threads()
    return out


def _rss_child() -> None:
    torch.set_num_threads(int(sys.argv[sys.argv.index("--threads") + 1]) if "--threads" in sys.argv else 1)
    p = problems.make("rocksample", n=11, k=11, model="unfactorised", heuristic=True)
    after_build = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    kw = {k: v for k, v in p.defaults.items() if k in SearchConfig.__dataclass_fields__}
    r = one_decision(p, SearchConfig(**kw))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(json.dumps({"rss_after_build_GiB": after_build, "rss_peak_GiB": peak, **r}))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.throughput", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", default="tmaze,rs78u,rs78f,rs1111u,rs1111f")
    ap.add_argument("--sims", type=int, default=None, help="simulations per decision (default: the problem's)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--searches", default="paper,sophisticated",
                    help="comma-separated searches to time, in the same run (default both)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rss", action="store_true", help="also measure the peak RSS of one RS(11,11) decision")
    ap.add_argument("--out", default=None)
    ap.add_argument("--_rss_child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args._rss_child:
        _rss_child()
        return 0
    results = []
    for name, kind in [(n, k) for n in args.problems.split(",") for k in args.searches.split(",")]:
        r = bench(name, args.sims, args.repeat, kind)
        results.append(r)
        print(f"{name:8s} {kind:13s} threads {r['threads']} sims {r['simulations']}: K=1 {r['k1']['sims_per_s']:8.1f} sims/s "
              f"{r['k1']['evals_per_s']:8.1f} evals/s | K={r['batch']} {r['batched']['sims_per_s']:8.1f} sims/s "
              f"{r['batched']['evals_per_s']:8.1f} evals/s | ratio {r['ratio_sims_per_s']:.2f}x "
              f"(build {r['build_s']:.1f} s)", flush=True)
    rss = None
    if args.rss:
        cp = subprocess.run([sys.executable, "-m", "benchmarks.throughput", "--_rss_child", "--threads",
                             str(args.threads)], capture_output=True, text=True, check=True)
        rss = json.loads(cp.stdout.strip().splitlines()[-1])
        print(f"RS(11,11) unfactorised, one decision at {rss['simulations']} simulations: {rss['seconds']:.2f} s, "
              f"peak RSS {rss['rss_peak_GiB']:.2f} GiB (after building the model {rss['rss_after_build_GiB']:.2f} GiB)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"results": results, "rss": rss, "threads": torch.get_num_threads()}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
