"""Issue 22's RockSample figure rows: the sophisticated search on the task's own reward, every other setting at
its default, 100 episodes on seeds 0-99, one thread (docs/rocksample.md, "Task preferences").

    python -m benchmarks.task_rows rows                       # the three rows at --seconds 0.25 (idle machine)
    python -m benchmarks.task_rows rows --rows rs78 --sims 300 --episodes 20 --tag s300   # at equal simulations
    python -m benchmarks.task_rows rows --rows rs78 --episodes 10 -- --leaf horizon       # extra runner flags
    python -m benchmarks.task_rows rows --rows rs78 --tag generic -- --no-fused-rollout   # the generic rollout walk
    python -m benchmarks.task_rows speed --rounds 3            # simulations per 0.25 s of each leaf design
    python -m benchmarks.task_rows speed --designs rollout-predicted-horizon,rollout-predicted-horizon-fused-torch,rollout-predicted-horizon-generic \
        --rounds 5 --tag fused                                 # the fused rollout against walking the belief

``rows`` runs each row as ``python -m torchact.run ROW --threads 1 --episodes N --seed S --out FILE`` (one
process after another, never two at once) and writes ``docs/results/task_rows/<row>_<budget>[_<tag>].jsonl``;
the runner's summary line is printed under the exact command. ``speed`` times one decision from the start
belief of RS(7,8) for each leaf design, the designs interleaved round by round in one process (so machine
load hits them alike), and writes the simulations per decision with the load average to
``docs/results/task_rows/speed.json``: at equal time the designs differ by these ratios.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from torchact.results import check_output_flags, output_file

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "docs", "results", "task_rows")

#: the figure rows (issue 22): name -> runner argv
ROWS = {
    "rs78": ["rocksample", "--heuristic", "--search", "sophisticated", "--preferences", "task"],
    "rs1111": ["rocksample", "--n", "11", "--k", "11", "--heuristic", "--search", "sophisticated",
               "--preferences", "task"],
    "rs78-noh": ["rocksample", "--no-heuristic", "--search", "sophisticated", "--preferences", "task"],
}
#: the targets (100 episodes, seeds 0-99, 0.25 s): DESPOT here and the paper's no-heuristic figure
TARGETS = {"rs78": 20.1, "rs1111": 20.2, "rs78-noh": 13.4}

#: leaf designs timed by ``speed``: name -> SearchConfig fields
DESIGNS = {
    "horizon": {"leaf": "horizon"},
    "rollout-predicted-d1": {"leaf": "rollout", "rollout": "predicted", "rollout_depth": 1},
    "rollout-predicted-d4": {"leaf": "rollout", "rollout": "predicted", "rollout_depth": 4},
    "rollout-predicted-horizon": {"leaf": "rollout", "rollout": "predicted", "rollout_depth": None},
    "rollout-predicted-horizon-fused-numpy": {"leaf": "rollout", "rollout": "predicted", "rollout_depth": None,
                                              "fused": "numpy", "checks": "predicted"},
    "rollout-predicted-horizon-fused-torch": {"leaf": "rollout", "rollout": "predicted", "rollout_depth": None,
                                              "fused": "torch", "checks": "predicted"},
    # the fused walk's on-cell checks (--rollout-checks; the plain design above takes the problem's default)
    "rollout-predicted-horizon-checks-predicted": {"leaf": "rollout", "rollout": "predicted", "rollout_depth": None,
                                                   "checks": "predicted"},
    "rollout-predicted-horizon-checks-split": {"leaf": "rollout", "rollout": "predicted", "rollout_depth": None,
                                               "checks": "split"},
    "rollout-predicted-horizon-checks-expected": {"leaf": "rollout", "rollout": "predicted", "rollout_depth": None,
                                                  "checks": "expected"},
    "rollout-predicted-horizon-generic": {"leaf": "rollout", "rollout": "predicted", "rollout_depth": None,
                                          "fused": False},
    "rollout-sampled-d4": {"leaf": "rollout", "rollout": "sampled", "rollout_depth": 4},
    "rollout-sampled-horizon": {"leaf": "rollout", "rollout": "sampled", "rollout_depth": None},
    "rollout-predicted-horizon-K32": {"leaf": "rollout", "rollout": "predicted", "rollout_depth": None, "batch": 32},
    "rollout-predicted-horizon-K64": {"leaf": "rollout", "rollout": "predicted", "rollout_depth": None, "batch": 64},
    # the agent's model and the walk's backend (issue 23): the task rows' former defaults against today's
    "unfactorised-numpy-K16": {"model": "unfactorised", "fused": "numpy", "checks": "predicted", "batch": 16},
    "unfactorised-c-K16": {"model": "unfactorised", "fused": "c", "checks": "predicted", "batch": 16},
    "factorised-numpy-K16": {"model": "factorised", "fused": "numpy", "checks": "predicted", "batch": 16},
    "factorised-c-K16": {"model": "factorised", "fused": "c", "checks": "predicted", "batch": 16},
    "factorised-c-K32": {"model": "factorised", "fused": "c", "checks": "predicted", "batch": 32},
    "factorised-c-K64": {"model": "factorised", "fused": "c", "checks": "predicted", "batch": 64},
    "K32": {"batch": 32}, "K64": {"batch": 64}, "K128": {"batch": 128}, "K256": {"batch": 256},   # today's defaults
    "default": {},
}


def rows(a) -> None:
    os.makedirs(a.out_dir, exist_ok=True)
    budget = ["--sims", str(a.sims)] if a.sims else ["--seconds", str(a.seconds)]
    label = f"s{a.sims}" if a.sims else f"{a.seconds:g}s"
    names = a.rows.split(",")
    for name in names:
        if name not in ROWS:
            sys.exit(f"error: unknown row {name!r}; rows: {', '.join(ROWS)}")
    outs = {name: os.path.join(a.out_dir, f"{name}_{label}{'_' + a.tag if a.tag else ''}.jsonl") for name in names}
    check_output_flags({f"row {n}": p for n, p in outs.items()}, overwrite=a.overwrite, error=a.error)
    for name in names:
        out = outs[name]
        argv = [*ROWS[name], *budget, "--threads", "1", "--episodes", str(a.episodes), "--seed", str(a.seed),
                "--out", out, *(["--overwrite"] if a.overwrite else []), "--quiet", *a.extra]
        print("python -m torchact.run " + " ".join(argv), flush=True)
        r = subprocess.run([sys.executable, "-m", "torchact.run", *argv], cwd=ROOT, capture_output=True, text=True)
        lines = (r.stdout + r.stderr).strip().splitlines()
        print(f"  {name} (target {TARGETS[name]}): {lines[-1] if lines else '(no output)'}", flush=True)
        if r.returncode:
            sys.exit(r.returncode)


def speed(a) -> None:
    import torch

    out_path = os.path.join(a.out_dir, f"speed{'_' + a.tag if a.tag else ''}.json")
    check_output_flags({"speed": out_path}, overwrite=a.overwrite, error=a.error)

    import problems
    from torchact.search import SearchConfig, search

    torch.set_num_threads(1)
    made = {}

    def problem(model):                                # one problem per agent's model ("auto": the default)
        if model not in made:
            made[model] = problems.make("rocksample", n=a.n, k=a.k, heuristic=not a.no_heuristic,
                                        preferences="task", model=model)
        return made[model]

    names = a.designs.split(",") if a.designs else list(DESIGNS)      # in the order given: the first is the reference
    unknown = [d for d in names if d not in DESIGNS]
    if unknown:
        a.error(f"unknown designs {unknown}; known: {','.join(DESIGNS)}")
    designs = {d: DESIGNS[d] for d in names}
    sims = {d: [] for d in designs}
    loads = []
    for r in range(a.rounds):
        for d, kw in designs.items():
            kw = dict(kw)
            p = problem(kw.pop("model", "auto"))
            walker = p.model.rollout_walker            # the fused rollout (problems.rocksample.RockSampleRollout)
            checks, backend = walker.checks, walker.backend   # the problem's defaults (backend: the compiled walk)
            base = {k: v for k, v in p.defaults.items() if k != "simulations"}
            fused = kw.pop("fused", backend)               # the fused walk's backend, or False: the generic walk
            p.model.rollout_walker = walker if fused else None
            if fused:
                walker.backend, walker.checks = fused, kw.pop("checks", checks)
            kw.pop("checks", None)
            cfg = SearchConfig(**{**base, **kw, "search": "sophisticated", "simulations": None, "seconds": a.seconds})
            res = search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(r),
                         prior=p.prior)
            sims[d].append(res.stats.simulations)
            p.model.rollout_walker, walker.backend, walker.checks = walker, backend, checks
        loads.append(open("/proc/loadavg").read().split()[0])
    out = {"problem": f"rocksample({a.n},{a.k})" + (" no heuristic" if a.no_heuristic else ""),
           "seconds": a.seconds, "rounds": a.rounds, "loadavg_1min": loads, "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
           "simulations_per_decision": {d: sum(v) / len(v) for d, v in sims.items()}, "raw": sims}
    with output_file(out_path, overwrite=a.overwrite) as f:
        json.dump(out, f, indent=1)
    ref = next(iter(out["simulations_per_decision"].values()))
    for d, v in out["simulations_per_decision"].items():
        print(f"{d:28s} {v:8.1f} simulations per {a.seconds} s ({v / ref:.2f} of the first design)")
    print("load average (1 min) per round:", " ".join(loads))


def parse_args(argv=None) -> argparse.Namespace:
    """The command line; runner flags after ``--`` go to every row (``extra``)."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.task_rows", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("rows", "speed"))
    ap.add_argument("--rows", default=",".join(ROWS), help=f"rows to run (default all: {','.join(ROWS)})")
    ap.add_argument("--seconds", type=float, default=0.25, help="time budget per decision (default 0.25)")
    ap.add_argument("--sims", type=int, default=None, help="a simulation budget instead of the time budget")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=3, help="speed: interleaved rounds")
    ap.add_argument("--tag", default="", help="suffix of the JSONL names (design comparisons) and of speed.json")
    ap.add_argument("--designs", default="", help=f"speed: designs to time (default all: {','.join(DESIGNS)})")
    ap.add_argument("--n", type=int, default=7, help="speed: grid side")
    ap.add_argument("--k", type=int, default=8, help="speed: rocks")
    ap.add_argument("--no-heuristic", action="store_true", help="speed: no heuristic prior (uniform rollouts)")
    ap.add_argument("--out-dir", default=OUT)
    ap.add_argument("--overwrite", action="store_true", help="replace existing row / speed files (tracked results)")
    ap.add_argument("extra", nargs="*", help="after --: more runner flags for every row")
    argv = list(sys.argv[1:] if argv is None else argv)
    cut = argv.index("--") if "--" in argv else len(argv)   # argparse drops a positional list given after options
    a = ap.parse_args(argv[:cut])
    a.extra = [*a.extra, *argv[cut + 1:]]
    a.error = ap.error
    return a


def main(argv=None) -> None:
    a = parse_args(argv)
    rows(a) if a.what == "rows" else speed(a)


if __name__ == "__main__":
    main()
