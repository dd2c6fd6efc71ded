"""Search throughput: simulations per second of one decision, both searches, 1 vs 2 threads, and a regression
guard against another git revision.

``python -m benchmarks.throughput [--problems tmaze,rs78u,rs78f,rs1111u] [--searches paper,sophisticated]
[--threads 1,2] [--batch 1,16] [--sims N] [--anytime best-first|deepening|bounds] [--repeat R] [--compare REV]
[--out FILE.json]``

Every measurement is one decision from the first belief of an episode (seed 0, the same generator seed in
every arm), ``expand="one"``. The arms (thread counts, batch sizes ``K``; with ``--compare`` also the two
revisions) are run **interleaved**, round by round, in alternating order, so that a noisy machine slows
them alike; each arm reports the median simulations/s over ``--repeat`` rounds and the ratios are taken
between medians. ``--batch`` defaults to ``1`` and the problem's own ``K`` (16 for RockSample).

``--compare REV`` times the current tree against git revision ``REV`` (checked out with ``git worktree add``
into a temporary directory, removed afterwards): two worker processes, one importing each tree, take the
same decisions in turn and the ratio current / REV is printed per row. Both workers also return the root's
``q`` and the action, so the table says whether the two revisions made the same decision bit for bit.

``--anytime`` runs the sophisticated rows with that rule on both sides (default: each problem's own, as
RockSample's best-first); with ``--compare`` a rule the old revision cannot run (9d697b6 has best-first alone) is
refused in one line before any decision.

``--rss`` also measures the peak resident memory of one RS(11,11) decision at the paper's budget (3,200
simulations, unfactorised), in a fresh subprocess. Results go to stdout and, with ``--out``, to JSON.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import subprocess
import sys
import time

PROBLEMS = {
    "tmaze": ("tmaze", {}),  # its own default budget (16) is too small to time: 200
    "rs78u": ("rocksample", {"n": 7, "k": 8, "model": "unfactorised"}),
    "rs78f": ("rocksample", {"n": 7, "k": 8, "model": "factorised"}),
    "rs1111u": ("rocksample", {"n": 11, "k": 11, "model": "unfactorised"}),
    "rs1111f": ("rocksample", {"n": 11, "k": 11, "model": "factorised"}),
    "rs78p": ("rocksample", {"n": 7, "k": 8, "model": "per-rock"}),
    "rs1111p": ("rocksample", {"n": 11, "k": 11, "model": "per-rock"}),
    "rs1515f": ("rocksample", {"n": 15, "k": 15, "model": "factorised"}),
    "rs1515p": ("rocksample", {"n": 15, "k": 15, "model": "per-rock"}),
}
#: issue 23's figures: (problem, search) -> the current/REV ratio of simulations per second to reach
FIGURES = {("rs78f", "sophisticated"): 5.0, ("rs1111f", "sophisticated"): 5.0, ("rs1111u", "sophisticated"): 5.0,
           ("rs78f", "paper"): 3.0, ("rs1111u", "paper"): 3.0}
#: the revision issue 23's figures are measured against (``--compare`` with another prints no targets)
FIGURES_REV = "9d697b6"
#: and RS(15,15)'s decision time at most this multiple of RS(11,11)'s at the same simulations
RS15_OVER_RS11 = 2.0
HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: the sophisticated search's ``anytime`` rules ``--anytime`` takes
ANYTIME = ("best-first", "deepening", "bounds")


# ------------------------------------------------------------------------------------------------------
# one decision (runs in whichever tree is first on sys.path: the APIs used exist since the first release)
# ------------------------------------------------------------------------------------------------------
class Bench:
    """Builds each problem once and times decisions on it."""

    def __init__(self):
        self.cache: dict = {}

    def problem(self, name: str):
        if name not in self.cache:
            import problems
            from torchact.efe import perceive
            pname, opts = PROBLEMS[name]
            t0 = time.perf_counter()
            p = problems.make(pname, **opts)
            build = time.perf_counter() - t0
            obs = p.env.reset(0)
            root = perceive(p.model, p.model.initial_belief(), None, obs)
            self.cache[name] = (p, root, build)
        return self.cache[name]

    @staticmethod
    def search_config():
        try:
            from torchact.search_base import SearchConfig
        except ImportError:  # a revision from before search_base (e.g. 9d697b6): the front door held it
            from torchact.search import SearchConfig
        return SearchConfig

    def anytimes(self) -> list:
        """The ``anytime`` rules this tree's sophisticated search runs (a tree without the option: best-first,
        its one rule)."""
        SearchConfig = self.search_config()
        if "anytime" not in SearchConfig.__dataclass_fields__:
            return ["best-first"]
        ok = []
        for a in ANYTIME:
            try:
                SearchConfig(search="sophisticated", anytime=a)
                ok.append(a)
            except (ValueError, TypeError):
                pass
        return ok

    def config(self, name: str, search_kind: str, batch: int | None, sims: int | None, anytime: str | None = None):
        SearchConfig = self.search_config()
        p, _, _ = self.problem(name)
        kw = {k: v for k, v in p.defaults.items() if k in SearchConfig.__dataclass_fields__}
        default = 200 if PROBLEMS[name][0] == "tmaze" else kw.get("simulations", 200)
        if search_kind != "paper":
            kw.pop("absorbing", None)  # each search's own default
        kw.update(simulations=sims or default, search=search_kind, expand="one")
        if anytime is not None and search_kind != "paper":
            if "anytime" in SearchConfig.__dataclass_fields__:
                kw["anytime"] = anytime
            elif anytime != "best-first":  # main() refuses this before any decision
                raise ValueError(f"this tree has no anytime {anytime!r}")
        if batch is not None:
            kw["batch"] = batch
        return SearchConfig(**kw)

    def decision(self, name: str, search_kind: str, batch: int | None, sims: int | None, threads: int,
                 anytime: str | None = None) -> dict:
        import torch
        from torchact.search import search
        torch.set_num_threads(threads)
        p, root, build = self.problem(name)
        cfg = self.config(name, search_kind, batch, sims, anytime)
        g = torch.Generator().manual_seed(0)
        t0 = time.perf_counter()
        r = search(p.model, root, config=cfg, generator=g, prior=p.prior)
        dt = time.perf_counter() - t0
        return {"seconds": dt, "simulations": r.stats["simulations"], "evaluations": r.stats["evaluations"],
                "iterations": r.stats["iterations"], "sims_per_s": r.stats["simulations"] / dt,
                "batch": cfg.batch, "threads": torch.get_num_threads(), "action": int(r.action),
                "anytime": getattr(cfg, "anytime", "best-first") if search_kind != "paper" else None,
                "q": [float(x) for x in r.q], "build_s": build}


def _worker(root: str) -> None:
    """Serve decisions over stdin/stdout (one JSON request per line) from the tree at ``root``, and from it alone:
    an editable install's import finder (setuptools' ``__editable__`` finders on ``sys.meta_path``) would serve a
    module the other tree lacks (9d697b6 has no ``torchact.search_base``) from the installed tree, a hybrid of two
    revisions, so it is dropped first."""
    sys.meta_path[:] = [f for f in sys.meta_path if not str(getattr(f, "__module__", "")).startswith("__editable__")]
    sys.path.insert(0, root)
    b = Bench()
    for line in sys.stdin:
        req = json.loads(line)
        try:
            out = {"anytimes": b.anytimes()} if req.get("ask") == "anytimes" else b.decision(**req)
        except Exception as e:  # e.g. an older tree that refuses the problem: reported, not fatal
            out = {"error": f"{type(e).__name__}: {e}".splitlines()[0]}
        print(json.dumps(out), flush=True)


class Worker:
    def __init__(self, root: str):
        env = {**os.environ, "PYTHONPATH": root}
        self.proc = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--_worker", root],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=root)

    def __call__(self, **req) -> dict:
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"benchmark worker died on {req}")
        return json.loads(line)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def bench(name: str, sims: int | None, repeat: int, search_kind: str = "paper") -> dict:
    """In this process, with the current thread count: ``K = 1`` against the problem's ``K``, interleaved."""
    import torch
    b = Bench()
    res = run_arms({"k1": lambda **r: b.decision(**r, batch=1),
                    "batched": lambda **r: b.decision(**r, batch=None)},
                   {"name": name, "search_kind": search_kind, "sims": sims, "threads": torch.get_num_threads()},
                   repeat)
    return {"problem": name, "search": search_kind, "simulations": res["batched"]["simulations"],
            "batch": res["batched"]["batch"], **res,
            "ratio_sims_per_s": res["batched"]["sims_per_s"] / res["k1"]["sims_per_s"],
            "threads": torch.get_num_threads()}


# ------------------------------------------------------------------------------------------------------
def run_arms(arms: dict, request: dict, repeat: int) -> dict:
    """Interleave ``arms`` (label -> callable(**request)) for ``repeat`` rounds, alternating the order."""
    labels = list(arms)
    runs: dict = {lab: [] for lab in labels}
    failed = {}
    for lab in labels:  # warm-up: first-call costs (imports, cached index tables) are not throughput
        w = arms[lab](**request)
        if "error" in w:
            failed[lab] = w
    labels = [lab for lab in labels if lab not in failed]
    for r in range(repeat):
        for lab in (labels if r % 2 == 0 else labels[::-1]):
            runs[lab].append(arms[lab](**request))
    out = dict(failed)
    for lab in labels:
        rs = runs[lab]
        out[lab] = {**rs[0], "sims_per_s": statistics.median(x["sims_per_s"] for x in rs),
                    "seconds": statistics.median(x["seconds"] for x in rs),
                    "sims_per_s_all": [x["sims_per_s"] for x in rs]}
    return out


def _rss_child(threads: int) -> None:
    import torch

    import problems
    from torchact.search_base import SearchConfig
    torch.set_num_threads(threads)
    p = problems.make("rocksample", n=11, k=11, model="unfactorised", heuristic=True)
    after_build = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    b = Bench()
    b.cache["rs1111u"] = (p, p.model.initial_belief(), 0.0)
    kw = {k: v for k, v in p.defaults.items() if k in SearchConfig.__dataclass_fields__}
    r = b.decision("rs1111u", "paper", kw["batch"], kw["simulations"], threads)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(json.dumps({"rss_after_build_GiB": after_build, "rss_peak_GiB": peak, **r}))


def _figures(results: list, rev, threads: int) -> list:
    """Issue 23's figures from the rows (printed, and kept in the JSON): current/REV per (problem, search) of
    :data:`FIGURES`, and RS(15,15)'s decision time against RS(11,11)'s at the same simulations."""
    out = []
    load = os.getloadavg()[0]
    for row in results:
        target = FIGURES.get((row["problem"], row["search"]))
        if rev and target and "compare" in row and _commit(rev) == _commit(FIGURES_REV):
            r = row["compare"][str(threads)]
            out.append({"figure": f"{row['problem']} {row['search']} current/{rev}", "value": r, "target": target,
                        "reached": r >= target})
    for r15 in (r for r in results if r["problem"].startswith("rs1515")):
        for r11 in (r for r in results if r["problem"] in ("rs1111f", "rs1111u", "rs1111p")
                    and r["search"] == r15["search"] and r["simulations"] == r15["simulations"]
                    and r.get("batch") == r15.get("batch")):                  # the same K: like against like
            v = r15["seconds"] / r11["seconds"]
            out.append({"figure": f"{r15['problem']} / {r11['problem']} {r15['search']} K={r15.get('batch')} seconds "
                        f"per decision at {r15['simulations']} simulations", "value": v, "target": RS15_OVER_RS11,
                        "reached": v <= RS15_OVER_RS11})
    if out:
        print(f"figures (1 thread{'' if threads == 1 else f'; {threads} threads'}, load average {load:.1f}):")
        for f in out:
            print(f"  {f['figure']}: {f['value']:.2f} (target {'>=' if 'current/' in f['figure'] else '<='} "
                  f"{f['target']:g}: {'reached' if f['reached'] else 'not reached'})")
    return out


def _commit(rev: str):
    """The commit ``rev`` names in this clone (``None`` when it names none)."""
    r = subprocess.run(["git", "-C", HERE, "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"],
                       capture_output=True, text=True)
    return r.stdout.strip() or None


def _ints(s: str) -> list:
    return [int(x) for x in s.split(",") if x]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.throughput", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", default="tmaze,rs78u,rs78f,rs1111u")
    ap.add_argument("--searches", default="paper,sophisticated", help="comma-separated searches (default both)")
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts, interleaved (default 1,2)")
    ap.add_argument("--batch", default=None, help="comma-separated K (default: 1 and the problem's)")
    ap.add_argument("--sims", type=int, default=None, help="simulations per decision (default: the problem's)")
    ap.add_argument("--anytime", default=None, choices=ANYTIME,
                    help="the sophisticated search's anytime rule on both sides (default: each problem's)")
    ap.add_argument("--repeat", type=int, default=3, help="rounds per arm (median reported)")
    ap.add_argument("--compare", default=None, metavar="REV", help="also time git revision REV, interleaved")
    ap.add_argument("--rss", action="store_true", help="also measure the peak RSS of one RS(11,11) decision")
    ap.add_argument("--out", default=None)
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    ap.add_argument("--_worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_rss_child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._worker:
        _worker(args._worker)
        return 0
    if args._rss_child is not None:
        _rss_child(args._rss_child)
        return 0
    from torchact.results import check_output_flags, output_file
    check_output_flags({"--out": args.out}, overwrite=args.overwrite, error=ap.error)
    threads = _ints(args.threads)
    load_at_start = os.getloadavg()
    for name in args.problems.split(","):
        if name not in PROBLEMS:
            ap.error(f"unknown problem {name!r}; known: {', '.join(PROBLEMS)}")
    from benchmarks._git import checkout  # here, not at the top: the workers run this file in the other tree

    revs = contextlib.ExitStack()  # the --compare checkout, removed after its worker has stopped
    workers: dict = {}
    try:
        workers["current"] = Worker(HERE)
        if args.compare:
            workers[args.compare] = Worker(revs.enter_context(checkout(args.compare)))
            if args.anytime and "sophisticated" in args.searches.split(","):
                can = workers[args.compare](ask="anytimes").get("anytimes", [])
                if args.anytime not in can:
                    print(f"error: --compare {args.compare} cannot run --anytime {args.anytime} (that revision's "
                          f"sophisticated search runs {', '.join(can) or 'no anytime rule'})", file=sys.stderr)
                    return 2
        results = []
        for name in args.problems.split(","):
            for kind in args.searches.split(","):
                batches = _ints(args.batch) if args.batch else [1, None]
                for K in batches:
                    arms = {(w, t): (lambda wk=workers[w], t=t, **req: wk(**req, threads=t))
                            for w in workers for t in threads}
                    req = {"name": name, "search_kind": kind, "batch": K, "sims": args.sims, "anytime": args.anytime}
                    res = run_arms(arms, req, args.repeat)
                    if "error" in res[("current", threads[0])]:
                        print(f"{name:8s} {kind:13s}: {res[('current', threads[0])]['error']}", flush=True)
                        continue
                    first = res[("current", threads[0])]
                    row = {"problem": name, "search": kind, "batch": first["batch"], "anytime": first.get("anytime"),
                           "simulations": first["simulations"], "seconds": first["seconds"],
                           "arms": {f"{w}@{t}": v for (w, t), v in res.items()}}
                    cur = {t: res[("current", t)]["sims_per_s"] for t in threads}
                    line = (f"{name:8s} {kind:13s} K={row['batch']:<3d} sims {row['simulations']:5d}: "
                            + " ".join(f"{t} thr {cur[t]:8.0f}/s" for t in threads))
                    if len(threads) > 1:
                        row["thread_ratio"] = cur[threads[-1]] / cur[threads[0]]
                        line += f" | {threads[-1]}/{threads[0]} thr {row['thread_ratio']:.2f}x"
                    if args.compare and "error" in res[(args.compare, threads[0])]:
                        line += f" | {args.compare}: {res[(args.compare, threads[0])]['error']}"
                    elif args.compare:
                        old = {t: res[(args.compare, t)]["sims_per_s"] for t in threads}
                        row["compare"] = {str(t): cur[t] / old[t] for t in threads}
                        same = all(res[("current", t)]["q"] == res[(args.compare, t)]["q"]
                                   and res[("current", t)]["action"] == res[(args.compare, t)]["action"]
                                   for t in threads)
                        row["same_decision_as_rev"] = same
                        line += (f" | {args.compare}: " + " ".join(f"{old[t]:8.0f}/s" for t in threads)
                                 + " | current/rev " + " ".join(f"{cur[t] / old[t]:.2f}x" for t in threads)
                                 + (" (same q)" if same else " (q differs)"))
                    print(line, flush=True)
                    results.append(row)
    finally:
        for w in workers.values():
            w.close()
        revs.close()
    figures = _figures(results, args.compare, threads[0])
    rss = None
    if args.rss:
        cp = subprocess.run([sys.executable, "-m", "benchmarks.throughput", "--_rss_child", str(threads[0])],
                            capture_output=True, text=True, check=True, cwd=HERE)
        rss = json.loads(cp.stdout.strip().splitlines()[-1])
        print(f"RS(11,11) unfactorised, one decision at {rss['simulations']} simulations: {rss['seconds']:.2f} s, "
              f"peak RSS {rss['rss_peak_GiB']:.2f} GiB (after building the model {rss['rss_after_build_GiB']:.2f} GiB)")
    if args.out:
        with output_file(args.out, overwrite=args.overwrite) as f:
            json.dump({"argv": sys.argv[1:] if argv is None else list(argv), "load_at_start": load_at_start,
                       "load_at_end": os.getloadavg(),
                       "results": results, "figures": figures, "rss": rss}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
