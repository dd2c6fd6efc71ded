"""Command line: ``python -m torchact.run [PROBLEM] [options]`` — plan and act for some episodes.

With no arguments it runs a T-maze demo (4 episodes) and prints what the agent did and a summary.
``--out FILE.jsonl`` writes one JSON object per episode (flushed after each), and the resolved config of
the run to the sidecar ``FILE.jsonl.config.json`` (see :mod:`torchact.config`); the run ends with the
summary on stdout. Logging and progress live here (and in :mod:`torchact.logging`), never inside the search.

Structure (where to add things):

- :func:`build_parser` — every flag; problem options are added from the problem registry.
- :func:`parse_args` — argv (+ ``--config FILE``) to a namespace; shorthands that rewrite argv (such as
  ``--pomdp FILE``) are applied first, in :func:`_pomdp_shorthand`.
- :func:`build` — **the one place where the problem, search config, evaluator and planner are built**
  from the namespace. Worker processes and Ray tasks call it too, so whatever it understands works with
  ``--workers`` and in sweeps.
- :func:`decision_hooks` — extra ``on_decision(t, result, belief)`` callbacks for an episode (e.g. saving
  pictures); they run wherever the episode runs.
- :func:`run_one` — one episode (seed ``seed + episode``) with its hooks; :class:`Runner` — the loop over
  episodes: resume, workers, JSONL, TensorBoard, progress bars, Ctrl-C.
"""
from __future__ import annotations

import argparse
import inspect
import json
import math
import multiprocessing
import os
import signal
import sys
from collections import OrderedDict
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable, Iterator, Optional, Sequence

import torch

import problems as problem_registry

from .agent import EpisodeRecord, run_episode
from .config import ConfigError, check_search_budget, config_defaults, environment_info, load_config_file, now_iso
from .results import ResultsError, ResultsSink, check_out_path, no_sigint, read_records, write_record  # noqa: F401
from .evaluators import make_evaluator
from .planners import make_planner, planner_names
from .search import SEARCHES, SearchConfig
from .tree import Tree

__all__ = ["main", "build_parser", "parse_args", "build", "Built", "run_one", "decision_hooks", "search_config",
           "summarise", "format_summary", "read_records", "resolved_config", "UsageError"]

DEFAULT_PROBLEM = "tmaze"
#: exit status of a run stopped by Ctrl-C (the shell's convention, 128 + SIGINT)
INTERRUPTED = 130
#: exit status of a usage error (argparse's): bad flags, files that cannot be used, budgets exceeded
USAGE = 2
#: largest seed torch's generator takes (every episode's seed, ``seed + episode``, must fit)
MAX_SEED = 2**64 - 1
#: bound on --gamma and --kappa: they multiply G (and ln E); beyond this, -gamma G overflows to -inf
MAX_PRECISION = 1e6
#: bound on --workers and --threads: every worker is a process that imports torch (~0.3 GB), every thread a
#: torch pool thread (--threads 100000 could not start its threads)
MAX_PARALLEL = max(8, 4 * (os.cpu_count() or 1))


class UsageError(Exception):
    """A command-line error, raised (instead of exiting) by parsers made with ``raise_errors=True``."""


class RunParser(argparse.ArgumentParser):
    """An ArgumentParser that can raise :class:`UsageError` instead of exiting (used by the sweep)."""

    raise_errors = False

    def error(self, message: str):  # type: ignore[override]
        if self.raise_errors:
            raise UsageError(message)
        super().error(message)


def _positive_int(name: str):
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, got {s!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, got {v}")
        return v
    return parse


def _nonneg_int(name: str):
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 0, got {s!r}") from None
        if v < 0:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 0, got {v}")
        return v
    return parse


def _float_in(name: str, lo: float, hi: float, lo_open: bool = True, hi_open: bool = True):
    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {s!r}") from None
        ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi) and math.isfinite(v)
        if not ok:
            l, r = "(" if lo_open else "[", ")" if hi_open else "]"
            raise argparse.ArgumentTypeError(f"{name} must be in {l}{lo}, {hi}{r}, got {v}")
        return v
    return parse


def build_parser(problem: Optional[str] = DEFAULT_PROBLEM) -> RunParser:
    """The full parser, with ``problem``'s own options in a group of their own."""
    p = RunParser(allow_abbrev=False,
        prog="python -m torchact.run",
        description="Plan with Active Inference Tree Search (AcT) and act in a problem for some episodes.",
        epilog=f"problems: {', '.join(problem_registry.names())}. Problem options are listed with "
               f"'python -m torchact.run PROBLEM --help'. '--pomdp FILE' runs a Cassandra .pomdp file "
               f"(shorthand for 'pomdp --file FILE').")
    p.add_argument("problem", nargs="?", default=DEFAULT_PROBLEM, help=f"problem name (default {DEFAULT_PROBLEM})")
    g = p.add_argument_group("episodes")
    g.add_argument("--episodes", type=_positive_int("--episodes"), default=None,
                   help="number of episodes (default 4 for the demo, else 1)")
    g.add_argument("--seed", type=_nonneg_int("--seed"), default=0,
                   help=f"base seed; episode i uses seed + i (at most {MAX_SEED})")
    g.add_argument("--max-steps", type=_positive_int("--max-steps"), default=None,
                   help="episode length cap (default: the problem's)")
    g.add_argument("--out", metavar="FILE.jsonl", default=None, help="write one JSON object per episode")
    g.add_argument("--quiet", action="store_true", help="print only the summary")
    g.add_argument("--plot-tree", metavar="FILE.png", default=None,
                   help="save a picture of the search tree after each decision (the last one stays; needs matplotlib)")
    s = p.add_argument_group("search (defaults: the problem's, else the library's)")
    s.add_argument("--planner", default="act", help=f"planner: {', '.join(planner_names())} (default act)")
    s.add_argument("--search", choices=SEARCHES, default=None,
                   help="AcT search: 'paper' (Algorithm 1, the reproduction) or 'sophisticated' (AND-OR tree that "
                        "branches on outcomes and backs up EFE exactly; docs/sophisticated.md)")
    s.add_argument("--evaluator", default="exact", help="leaf evaluator: exact, or NAME:ARG (default exact)")
    s.add_argument("--sims", type=_positive_int("--sims"), default=None, help="simulations per decision")
    s.add_argument("--seconds", type=_float_in("--seconds", 0, math.inf), default=None,
                   help="wall-clock budget per decision (with or instead of --sims)")
    s.add_argument("--batch", type=_positive_int("--batch"), default=None,
                   help="K: leaves selected and evaluated together per iteration")
    s.add_argument("--expand", choices=("one", "all"), default=None, help="children created per expansion")
    s.add_argument("--kappa", type=_float_in("--kappa", 0, MAX_PRECISION, lo_open=False, hi_open=False), default=None,
                   help="kappa_p, weight of the exploration prior E (0 = FE)")
    s.add_argument("--gamma", type=_float_in("--gamma", 0, MAX_PRECISION, lo_open=False, hi_open=False), default=None,
                   help="precision gamma")
    s.add_argument("--delta", type=_float_in("--delta", 0, 1), default=None, help="discount delta")
    s.add_argument("--epsilon", type=_float_in("--epsilon", 0, 1), default=None,
                   help="discount horizon eps (d_max = ceil(ln eps / ln delta))")
    s.add_argument("--root-action", choices=("efe", "visits"), default=None,
                   help="root rule: softmax(-gamma G) of the root's children, or their visit counts")
    s.add_argument("--greedy", action="store_true", default=None, help="take the most probable root action")
    s.add_argument("--backup", choices=("mean", "sum"), default=None, help="path integration rule")
    s.add_argument("--absorbing", choices=("terminal", "continue"), default=None,
                   help="whether nodes on absorbing states are terminal (sophisticated: value 0) or go on "
                        "(sophisticated: their cheapest G1 repeated to the horizon; its default)")
    s.add_argument("--outcome-threshold", type=_float_in("--outcome-threshold", 0, 1), default=None,
                   help="sophisticated: drop outcomes with P(o | b, a) below this and renormalise (default 1e-3)")
    s.add_argument("--value", choices=("min", "expected"), default=None,
                   help="sophisticated: V(b) = min_a Q (default) or sum_a softmax(-gamma Q) Q")
    s.add_argument("--leaf", choices=("zero", "horizon"), default=None,
                   help="sophisticated: value of an unexpanded leaf: 0, or the root's cheapest G1 per remaining "
                        "step (default horizon)")
    s.add_argument("--widen", type=_float_in("--widen", 0, math.inf, lo_open=False), default=None,
                   help="sophisticated: progressive widening, at most 1 + W sqrt(N) edges per node in the "
                        "heuristic's order (default 0: every allowed action first)")
    s.add_argument("--threads", type=_positive_int("--threads"), default=1,
                   help="torch intra-op threads (default 1: the search's tensors are small, and on a loaded "
                        "2-core machine 2 threads made small ops ~300x slower; raise it for large models)")
    g.add_argument("--resume", action="store_true",
                   help="continue --out FILE: skip the episodes already in it (same seeds, same results)")
    g.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out FILE and its sidecar (without it, or --resume, the run refuses)")
    g.add_argument("--problem-module", metavar="FILE.py", action="append", default=None,
                   help="import FILE.py first: its @problems.register problems can be run (docs/tutorial.md)")
    g.add_argument("--config", metavar="FILE.toml", default=None,
                   help="read flags from a TOML file (keys are flag names; command-line flags override it)")
    g.add_argument("--workers", type=_positive_int("--workers"), default=1,
                   help="run episodes in N processes (same per-episode results as 1; default 1)")
    lg = p.add_argument_group("logging")
    lg.add_argument("--logdir", metavar="DIR", default=None,
                    help="write TensorBoard events to DIR/{problem}__{tag}__{seed}__{time}")
    lg.add_argument("--tag", default=None, help="run tag in the TensorBoard folder name (default: the planner)")
    lg.add_argument("--log-images", metavar="N", type=_nonneg_int("--log-images"), default=0,
                    help="with --logdir: log pictures of the root belief and the tree every N episodes (0 = off)")
    if problem is None:
        return p
    try:
        spec = problem_registry.spec(problem)
    except problem_registry.UnknownProblem:
        return p
    pg = p.add_argument_group(f"{problem} options")
    for o in spec.options:
        flag = "--" + o.name.replace("_", "-")
        if o.type is bool:
            pg.add_argument(flag, dest=f"p_{o.name}", action=argparse.BooleanOptionalAction, default=o.default,
                            help=f"{o.help} (default {o.default})")
        else:
            pg.add_argument(flag, dest=f"p_{o.name}", type=o.type, default=o.default, choices=o.choices,
                            metavar=None if o.choices else o.name.upper(),
                            help=f"{o.help} (default {o.default})")
    return p


def search_config(args: argparse.Namespace, defaults: dict) -> SearchConfig:
    """Resolve the search settings: command line, then the problem's defaults, then the library's."""
    flags = {"simulations": args.sims, "seconds": args.seconds, "batch": args.batch, "expand": args.expand,
             "kappa": args.kappa, "gamma": args.gamma, "delta": args.delta, "epsilon": args.epsilon,
             "root_action": args.root_action, "greedy": args.greedy, "backup": args.backup,
             "absorbing": args.absorbing, "search": args.search, "outcome_threshold": args.outcome_threshold,
             "value": args.value, "leaf": args.leaf, "widen": args.widen}
    kw = {k: v for k, v in defaults.items() if k in SearchConfig.__dataclass_fields__}
    kw.update({k: v for k, v in flags.items() if v is not None})
    if args.seconds is not None and args.sims is None:
        kw["simulations"] = None
    return SearchConfig(**kw)


def summarise(records: Sequence[dict]) -> dict:
    """Mean, sd and standard error of the discounted return, and mean steps / simulations / seconds."""
    n = len(records)
    r = torch.tensor([x["discounted_return"] for x in records], dtype=torch.float64)
    sd = float(r.std(unbiased=True)) if n > 1 else 0.0
    steps = sum(x["steps"] for x in records)
    return {
        "episodes": n,
        "discounted_return_mean": float(r.mean()) if n else float("nan"),
        "discounted_return_sd": sd,
        "discounted_return_se": sd / math.sqrt(n) if n > 1 else 0.0,
        "return_mean": sum(x["return"] for x in records) / max(n, 1),
        "steps_mean": steps / max(n, 1),
        "simulations_mean": sum(x["simulations"] for x in records) / max(n, 1),
        "seconds_per_decision": sum(x["seconds"] for x in records) / max(steps, 1),
    }


def format_summary(s: dict) -> str:
    return (f"summary: {s['episodes']} episodes | discounted return {s['discounted_return_mean']:.4f} "
            f"± {s['discounted_return_sd']:.4f} sd (± {s['discounted_return_se']:.4f} s.e.) | "
            f"return {s['return_mean']:.4f} | steps {s['steps_mean']:.2f} | "
            f"simulations/episode {s['simulations_mean']:.1f} | seconds/decision {s['seconds_per_decision']:.4f}")


# ---------------------------------------------------------------------------------------------------
# argv -> namespace
# ---------------------------------------------------------------------------------------------------
def _pre_parse(argv: Sequence[str]) -> argparse.Namespace:
    """The problem name and --config from argv, ignoring everything else (errors are left to the full parse)."""
    pre = build_parser(None)
    pre.raise_errors = True
    try:
        known, _ = pre.parse_known_args([a for a in argv if a not in ("-h", "--help")])
    except UsageError:
        known = argparse.Namespace(problem=None, config=None)
    return known


def _pomdp_shorthand(argv: list[str]) -> list[str]:
    """``--pomdp FILE`` (or ``--pomdp=FILE``) is shorthand for ``pomdp --file FILE``."""
    for k, a in enumerate(argv):
        if a == "--pomdp" or a.startswith("--pomdp="):
            path = a.split("=", 1)[1] if "=" in a else (argv[k + 1] if k + 1 < len(argv) else "")
            if not path or path.startswith("-"):
                build_parser("pomdp").error("--pomdp needs a FILE")
            rest = argv[:k] + argv[k + (1 if "=" in a else 2):]
            return (rest if rest[:1] == ["pomdp"] else ["pomdp"] + rest) + ["--file", path]
    return argv


def _load_problem_modules(argv: Sequence[str], raise_errors: bool) -> None:
    """``--problem-module FILE.py`` (repeatable): import the file before the problem name is resolved, so its
    ``@register`` problems are known here, in ``NAME --help`` and in worker processes (problems.MODULES_ENV)."""
    for k, a in enumerate(argv):
        if a == "--problem-module" or a.startswith("--problem-module="):
            path = a.split("=", 1)[1] if "=" in a else (argv[k + 1] if k + 1 < len(argv) else "")
            try:
                problem_registry.load_problem_module(path)
            except (OSError, ImportError, ValueError) as e:
                parser = build_parser(None)
                parser.raise_errors = raise_errors
                parser.error(f"--problem-module: {e}")


def parse_args(argv: Sequence[str], *, raise_errors: bool = False) -> tuple[RunParser, argparse.Namespace]:
    """Parse ``argv`` (with ``--config FILE`` read first; the command line overrides it).

    The namespace gets ``demo`` (no arguments at all) and a resolved ``episodes``.
    """
    argv = _pomdp_shorthand(list(argv))
    _load_problem_modules(argv, raise_errors)
    known = _pre_parse(argv)
    cfg, source = {}, None
    if known.config:
        source = known.config
        cfg = load_config_file(known.config)  # ConfigError: the caller reports it
    name = known.problem if known.problem and known.problem in _problem_names() else None
    if name is None:
        name = str(cfg.get("problem", DEFAULT_PROBLEM))
    parser = build_parser(name)
    parser.raise_errors = raise_errors
    if cfg:
        parser.set_defaults(**config_defaults(parser, cfg, source))
    args = parser.parse_args(argv)
    try:
        problem_registry.spec(args.problem)
    except problem_registry.UnknownProblem as e:
        parser.error(str(e))
    args.demo = not argv
    if args.demo:  # the embedded default: a greedy T-maze agent, so the epistemic detour is visible
        args.greedy = True
    if args.episodes is None:
        args.episodes = 4 if args.demo else 1
    if args.resume and not args.out:
        parser.error("--resume needs --out FILE.jsonl (the file to continue)")
    if args.overwrite and not args.out:
        parser.error("--overwrite needs --out FILE.jsonl (the file to replace)")
    for flag, v in (("--workers", args.workers), ("--threads", args.threads)):
        if v is not None and v > MAX_PARALLEL:
            why = ("each worker is a process importing torch, ~0.3 GB" if flag == "--workers" else
                   "torch starts a pool thread for each")
            parser.error(f"{flag} {v}: at most {MAX_PARALLEL} (4 x the {os.cpu_count()} cores, at least 8; {why})")
    if args.seed + args.episodes - 1 > MAX_SEED:
        parser.error(f"--seed {args.seed} with {args.episodes} episodes: the last episode's seed "
                     f"{args.seed + args.episodes - 1} is above {MAX_SEED}, the largest torch takes")
    if args.out:
        try:
            check_out_path(args.out, resume=args.resume, overwrite=args.overwrite)
        except ResultsError as e:
            parser.error(str(e))
    if args.log_images and not args.logdir:
        parser.error("--log-images needs --logdir DIR")
    return parser, args


def _problem_names() -> list[str]:
    return problem_registry.names()


# ---------------------------------------------------------------------------------------------------
# namespace -> problem, config, evaluator, planner
# ---------------------------------------------------------------------------------------------------
@dataclass
class Built:
    """What a run plans with (built from the namespace by :func:`build`)."""

    problem: Any
    config: SearchConfig
    evaluator: Any
    planner: Any
    max_steps: int


def build(args: argparse.Namespace) -> Built:
    """Build the problem, the search config, the evaluator and the planner from the parsed flags.

    Raises ValueError / TypeError with a readable message on bad settings. Called in the main process
    and in every worker process / Ray task (so it must depend on ``args`` only).
    """
    popts = {k[2:]: v for k, v in vars(args).items() if k.startswith("p_")}
    problem = problem_registry.make(args.problem, **popts)
    config = search_config(args, problem.defaults)
    check_search_budget(problem.model, config)  # depth from delta/eps, batch, nodes: before any allocation
    evaluator = make_evaluator(args.evaluator, problem)
    check = getattr(evaluator, "check_search", None)  # e.g. a checkpoint trained at another delta
    if check is not None:
        check(config)
    planner = make_planner(args.planner, problem, config, evaluator)
    return Built(problem, config, evaluator, planner, args.max_steps or problem.max_steps)


def decision_hooks(args: argparse.Namespace, built: Built, episode: int) -> list[Callable]:
    """Extra ``on_decision(t, result, belief)`` callbacks for one episode (none by default)."""
    if getattr(args, "plot_tree", None):  # --plot-tree: overwrite the picture after every decision
        from .viz import LastTreePlot
        return [LastTreePlot(args.plot_tree, built.problem.model, built.config, autosave=True)]
    return []


# ---------------------------------------------------------------------------------------------------
# one episode
# ---------------------------------------------------------------------------------------------------
def _accepts_progress(planner: Any) -> bool:
    try:
        return "progress" in inspect.signature(planner.plan).parameters
    except (TypeError, ValueError):
        return False


def run_one(args: argparse.Namespace, built: Built, episode: int, *,
            stats: Optional[Callable[[dict], None]] = None, progress: Optional[Callable[[int], None]] = None,
            hooks: Sequence[Callable] = ()) -> dict:
    """Run episode ``episode`` (seed ``args.seed + episode``) and return its JSONL record.

    ``stats(d)`` receives :func:`torchact.logging.decision_stats` of every decision (with pictures when
    ``--log-images`` asks for them); ``progress(n)`` the simulations done, where the planner takes it.
    """
    seed = args.seed + episode
    images = bool(args.log_images) and episode % args.log_images == 0
    calls = list(hooks) + list(decision_hooks(args, built, episode))
    if stats is not None:
        from .logging import belief_image, decision_stats, tree_image

        def log_decision(t, res, belief):
            pics = None
            if images:
                pics = {"root_belief": belief_image(built.problem.model, belief)}
                if isinstance(res.tree, Tree):  # pictures draw the paper search's tree
                    pics["tree"] = tree_image(res.tree)
            stats(decision_stats(res, images=pics))
        calls.append(log_decision)

    def on_decision(t, res, belief):
        for c in calls:
            c(t, res, belief)

    if progress is not None and not _accepts_progress(built.planner):
        progress = None
    rec: EpisodeRecord = run_episode(built.problem.env, built.problem.model, built.planner, seed=seed,
                                     max_steps=built.max_steps, on_decision=on_decision if calls else None,
                                     progress=progress)
    return {"problem": args.problem, "episode": episode, **rec.to_dict()}


# worker processes and Ray tasks: the built problem is cached per distinct namespace
_CACHE: "OrderedDict[str, Built]" = OrderedDict()
_CACHE_SIZE = 4


def _cached_build(argsd: dict) -> tuple[argparse.Namespace, Built]:
    key = json.dumps(argsd, sort_keys=True, default=str)
    args = argparse.Namespace(**argsd)
    if key not in _CACHE:
        _CACHE[key] = build(args)
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    _CACHE.move_to_end(key)
    return args, _CACHE[key]


def episode_task(argsd: dict, episode: int, collect: bool = False, threads: Optional[int] = None,
                 tag: Any = None) -> tuple[Any, int, dict, list]:
    """One episode in a worker (process pool or Ray task): ``(tag, episode, record, decision stats)``."""
    if threads is not None and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    args, built = _cached_build(argsd)
    decisions: list = []
    rec = run_one(args, built, episode, stats=decisions.append if collect else None)
    return tag, episode, rec, decisions


def _worker_init(threads: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's business
    torch.set_num_threads(threads)


def threads_per_worker(args: argparse.Namespace, workers: int) -> int:
    """``--threads`` if given, else the cores shared out between the workers (at least 1)."""
    return args.threads or max(1, (os.cpu_count() or 1) // workers)


def process_pool(workers: int, threads: int):
    """A 'spawn' pool (no forked torch state); every worker ignores SIGINT and uses ``threads`` threads.

    The workers are started with SIGINT ignored (an ignored signal stays ignored across exec, and Python
    then installs no KeyboardInterrupt handler): a Ctrl-C that reaches the whole process group while a
    worker is still importing torch, before its initializer runs, would otherwise kill that worker with a
    traceback of its own. Meanwhile the main process holds SIGINT blocked (Linux keeps a blocked signal
    pending even while it is ignored) and gets it as soon as the pool exists.
    """
    import threading

    ctx = multiprocessing.get_context("spawn")
    if threading.current_thread() is not threading.main_thread():
        return ctx.Pool(workers, initializer=_worker_init, initargs=(threads,))
    with no_sigint():
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            return ctx.Pool(workers, initializer=_worker_init, initargs=(threads,))
        finally:
            signal.signal(signal.SIGINT, old)


def bounded_imap(pool, fn: Callable, items, window: int, *, ordered: bool = True) -> Iterator:
    """``pool.imap`` with at most ``window`` tasks submitted ahead: ``items`` is consumed lazily (the pool's
    own imap reads the whole iterable into its queue at once, which for ``--episodes 10**9`` is a list of
    every episode). ``ordered=False`` yields results as they finish."""
    import queue
    from collections import deque

    it = iter(items)
    if ordered:
        pending: deque = deque()
        for x in it:
            pending.append(pool.apply_async(fn, (x,)))
            if len(pending) >= window:
                yield pending.popleft().get()
        while pending:
            yield pending.popleft().get()
        return
    done: "queue.Queue" = queue.Queue()
    outstanding = 0
    for x in it:
        pool.apply_async(fn, (x,), callback=lambda r: done.put((True, r)), error_callback=lambda e: done.put((False, e)))
        outstanding += 1
        while outstanding >= window:
            ok, r = done.get()
            outstanding -= 1
            if not ok:
                raise r
            yield r
    while outstanding:
        ok, r = done.get()
        outstanding -= 1
        if not ok:
            raise r
        yield r


# ---------------------------------------------------------------------------------------------------
# results files
# ---------------------------------------------------------------------------------------------------
# read_records / write_record live in torchact.results (one sink for run and sweep); re-exported here

def resolved_config(args: argparse.Namespace, built: Built, argv: Sequence[str]) -> dict:
    """Every parameter of the run after all defaults are applied, plus versions (the sidecar JSON)."""
    return {
        "problem": args.problem,
        "problem_options": dict(built.problem.params),
        "planner": args.planner,
        "evaluator": args.evaluator,
        "search": built.config.to_dict(),
        "seed": args.seed,
        "max_steps": built.max_steps,
        "episodes": args.episodes,
        "workers": args.workers,
        "threads": args.threads,
        "out": args.out,
        "logdir": args.logdir,
        "tag": args.tag or args.planner,
        "log_images": args.log_images,
        "config_file": args.config,
        "argv": list(argv),
        "flags": {k: v for k, v in vars(args).items()},
        "versions": environment_info(),
        "created": now_iso(),
    }


def hparams(resolved: dict) -> dict:
    """The flat hyperparameter dict logged to TensorBoard."""
    hp = {k: resolved[k] for k in ("problem", "planner", "evaluator", "seed", "max_steps", "episodes", "workers",
                                   "threads")}
    hp.update({f"search.{k}": v for k, v in resolved["search"].items()})
    hp.update({f"problem.{k}": v for k, v in resolved["problem_options"].items()})
    hp["torchact_version"] = resolved["versions"]["torchact_version"]
    return hp


def _episode_line(rec: dict, extra_keys: Sequence[str]) -> str:
    extra = " ".join(f"{k}={rec[k]}" for k in extra_keys if k in rec)
    return (f"episode {rec['episode']} seed {rec['seed']} {extra}: {' -> '.join(rec['actions'])} | "
            f"return {rec['return']:g} discounted {rec['discounted_return']:.4f} | {rec['simulations']} simulations, "
            f"{rec['seconds']:.3f} s")


# ---------------------------------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------------------------------
class Runner:
    """The loop over episodes of one run: resume, workers, JSONL, TensorBoard, bars, Ctrl-C."""

    def __init__(self, args: argparse.Namespace, built: Built, argv: Sequence[str], parser: RunParser):
        self.args, self.built, self.argv, self.parser = args, built, list(argv), parser
        self.step = 0  # the TensorBoard step: decisions so far in this run
        self.logger = None

    # -- pieces -----------------------------------------------------------------------------------
    def _open_sink(self, resolved: dict) -> ResultsSink:
        """The results sink (checks ``--out``, reads back a file to resume, writes the sidecar)."""
        a = self.args
        sink = ResultsSink(a.out, resolved, episodes=a.episodes, resume=a.resume, overwrite=a.overwrite,
                           problem=a.problem, seed=a.seed, logdir=a.logdir)
        try:
            return sink.open()
        except ResultsError as e:
            self.parser.error(str(e))

    def _open_logger(self, resolved: dict, resumed: bool) -> None:
        from .logging import RunLogger, run_name

        a = self.args
        name = resolved.get("run_name") or run_name(a.problem, resolved["tag"], a.seed)
        resolved["run_name"] = name
        self.logger = RunLogger(a.logdir, name, hparams(resolved), log_hparams=not resumed)

    def _episodes_in_process(self, todo, inner) -> Iterator[tuple[dict, list]]:
        live = None
        if self.logger is not None:
            def live(d):
                self.step += 1
                self.logger.decision(self.step, d)
        close = None
        if inner is not None:
            def close(t, res, belief):
                inner.close()
        for ep in todo:
            rec = run_one(self.args, self.built, ep, stats=live, progress=inner,
                          hooks=[close] if close is not None else [])
            yield rec, []

    def _episodes_in_pool(self, pool, todo, workers: int) -> Iterator[tuple[dict, list]]:
        argsd = vars(self.args)
        fn = partial(episode_task, argsd, collect=self.logger is not None)
        for _tag, _ep, rec, decisions in bounded_imap(pool, fn, todo, 2 * workers):  # in episode order
            yield rec, decisions

    # -- the loop ---------------------------------------------------------------------------------
    def run(self) -> int:
        from .logging import SimulationBar, bars_enabled, episode_bar

        a, built = self.args, self.built
        resolved = resolved_config(a, built, self.argv)
        sink = self._open_sink(resolved)
        done = list(sink.done)
        n_todo = sink.remaining
        self.step = sum(r["steps"] for r in done)
        if a.logdir:
            try:
                self._open_logger(resolved, resumed=bool(done))
            except OSError as e:
                sink.close()
                self.parser.error(f"--logdir {a.logdir}: cannot write TensorBoard events ({e.strerror or e})")
            try:
                sink.write_sidecar()  # now with the run name
            except ResultsError as e:
                self.parser.error(str(e))
        if a.threads is not None and a.workers == 1:
            torch.set_num_threads(a.threads)
        if not a.quiet:
            if a.demo:
                print("demo: T-maze with a greedy AcT agent (see --help for options)")
            print(f"{built.problem.model.describe()}")
            w = (f"threads {torch.get_num_threads()}" if a.workers == 1 else
                 f"workers {a.workers} x threads {threads_per_worker(a, a.workers)}")
            print(f"planner {a.planner}, evaluator {a.evaluator}, {built.config}, {w}")
            if done:
                print(f"resume: {len(done)} episodes already in {a.out}, {n_todo} to run")
        bars = bars_enabled(a.quiet)
        bar = episode_bar(a.episodes, len(done), bars)
        inner = SimulationBar(built.config.simulations, bars) if bars and a.workers == 1 else None
        records = sink.done  # what the file holds (the episodes resumed, then each one written)
        info_keys: list[str] = []
        pool = None
        interrupted = False
        restore: Callable[[], None] = lambda: None  # noqa: E731
        failed: Optional[str] = None
        std_keys = None
        try:
            if a.workers > 1 and n_todo > 1:
                workers = min(a.workers, n_todo)
                pool = process_pool(workers, threads_per_worker(a, a.workers))
                results = self._episodes_in_pool(pool, sink.todo(), workers)
            else:
                results = self._episodes_in_process(sink.todo(), inner)
            for rec, decisions in results:
                if self.logger is not None:
                    for d in decisions:
                        self.step += 1
                        self.logger.decision(self.step, d)
                    self.logger.episode(self.step, rec)
                sink.put(rec)  # in order already: written (with --out) now, and appended to records
                if std_keys is None:
                    std_keys = set(EpisodeRecord(seed=0).to_dict()) | {"problem", "episode"}
                    info_keys = [k for k in rec if k not in std_keys]
                if not a.quiet:
                    line = _episode_line(rec, info_keys)
                    bar.write(line, file=sys.stdout) if bars else print(line)
                n = len(records)
                bar.set_postfix(ret=f"{sum(r['discounted_return'] for r in records) / n:.4f}", refresh=False)
                bar.update(1)
            if pool is not None:
                pool.close()
                pool.join()
                pool = None
        except KeyboardInterrupt:
            interrupted = True
            restore = _ignore_sigint()  # the first Ctrl-C stops the run; a second must not lose the summary
        except ResultsError as e:  # e.g. the disk filled up: what is in the file stays, whole
            failed = str(e)
        finally:
            with no_sigint():
                if pool is not None:
                    pool.terminate()
                    pool.join()
                if inner is not None:
                    inner.close()
                bar.close()
                sink.close()
        records = sorted(records, key=lambda r: r["episode"])
        summary = summarise(records)
        if self.logger is not None:
            self.logger.summary(self.step, summary)
            self.logger.close()
        if failed:
            print(f"error: {failed}", file=sys.stderr)
        if interrupted:
            print(f"interrupted: {len(records)} of {a.episodes} episodes done"
                  + (f"; continue with --resume --out {a.out}" if a.out else ""), file=sys.stderr)
        print(format_summary(summary))
        sys.stdout.flush()
        restore()
        return USAGE if failed else INTERRUPTED if interrupted else 0


def _ignore_sigint() -> Callable[[], None]:
    """Ignore SIGINT from now on (main thread only); returns the function that restores the old handler."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    return lambda: signal.signal(signal.SIGINT, old)


def _check_writable(path: str, flag: str) -> None:
    """Raise ValueError unless ``path`` can be created or written (a file made by the check is removed)."""
    existed = os.path.exists(path)
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path} is a directory")
    try:
        with open(path, "ab"):
            pass
    except OSError as e:
        raise ValueError(f"{flag} {path}: cannot write it ({e.strerror or e})") from None
    if not existed:
        os.remove(path)


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser, args = parse_args(argv)
    except ConfigError as e:
        build_parser(None).error(str(e))
    try:
        built = build(args)
        if getattr(args, "plot_tree", None):  # matplotlib, the file type and that it can be written, before the run
            from .viz import LastTreePlot
            LastTreePlot(args.plot_tree)
            _check_writable(args.plot_tree, "--plot-tree")
            if built.config.search != "paper":
                raise ValueError("--plot-tree draws the paper search's tree; add --search paper to plot it")
    except (ValueError, TypeError, ImportError, OSError) as e:  # ModelError, ConfigError, CheckpointError too
        parser.error(str(e) or type(e).__name__)
    except MemoryError:
        parser.error(f"building {args.problem} ran out of memory; choose a smaller problem")
    return Runner(args, built, argv, parser).run()


if __name__ == "__main__":
    sys.exit(main())
