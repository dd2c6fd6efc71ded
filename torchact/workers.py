"""Config -> what a run plans with, and the episodes it runs: in this process, in worker processes, in Ray.

- :func:`build` — **the one place where the problem, search config, evaluator and planner are built** from
  a :class:`~torchact.config.RunConfig`. Worker processes and Ray tasks call it too (they get the config
  itself, as data), so whatever it understands works with ``--workers`` and in sweeps.
- :func:`decision_hooks` — extra ``on_decision(t, result, belief)`` callbacks for an episode (e.g. saving
  pictures); they run wherever the episode runs.
- :func:`run_one` — one episode (seed ``seed + episode``) with its hooks; :func:`episode_task` — one
  episode in a worker (the built problem cached per config); :func:`process_pool`, :func:`bounded_imap`.
"""
from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import signal
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Optional, Sequence

import torch

import problems as problem_registry

from .agent import run_episode
from .config import RunConfig, check_planner_reads, check_search_budget
from .evaluators import make_evaluator
from .joint import choose_belief, joint_model
from .plan import flat_q_warning, format_pv, principal_variation
from .planners import make_planner, reports_progress
from .results import no_sigint
from .search import SearchConfig

__all__ = ["Built", "build", "decision_hooks", "run_one", "episode_task", "threads_per_worker", "process_pool",
           "bounded_imap"]


@dataclass
class Built:
    """What a run plans with (built from the config by :func:`build`). ``progress``: whether the planner
    declares that its ``plan`` takes ``progress=`` (:func:`torchact.planners.reports_progress`). ``belief``:
    ``"joint"`` when the problem's model was rewritten over its joint states (:mod:`torchact.joint`)."""

    problem: Any
    config: SearchConfig
    evaluator: Any
    planner: Any
    max_steps: int
    progress: bool = False
    belief: str = "mean-field"


def build(config: RunConfig) -> Built:
    """Build the problem, the search config, the evaluator and the planner of a run.

    Raises ValueError / TypeError with a readable message on bad settings. Called in the main process
    and in every worker process / Ray task (so it must depend on ``config`` only).
    """
    if config.problem_module:  # a spawned worker has not seen the parent's --problem-module import
        problem_registry.load_problem_module(config.problem_module)
    problem = problem_registry.make(config.problem, **config.problem_options)
    belief = choose_belief(problem.model, config.belief, prefer=problem.belief)
    if belief == "joint":  # --belief joint: perception and the search on the exact joint belief
        if problem.prior is not None:
            raise ValueError(f"--belief joint: problem {config.problem!r}'s heuristic prior reads the factorised "
                             f"belief; use --belief mean-field, or drop the heuristic")
        problem = dataclasses.replace(problem, model=joint_model(problem.model))
    search = config.search.resolve(problem.defaults)
    check_planner_reads(config.planner, config.search, search)  # a flag the planner would ignore: refused
    check_search_budget(problem.model, search)  # depth from delta/eps, batch, nodes: before any allocation
    evaluator = make_evaluator(config.evaluator, problem)
    check = getattr(evaluator, "check_search", None)  # e.g. a checkpoint trained at another delta
    if check is not None:
        check(search)
    planner = make_planner(config.planner, problem, search, evaluator)
    return Built(problem, search, evaluator, planner, config.max_steps or problem.max_steps,
                 reports_progress(config.planner, planner), belief)


def decision_hooks(config: RunConfig, built: Built, episode: int) -> list[Callable]:
    """Extra ``on_decision(t, result, belief)`` callbacks for one episode: the flat-root-Q warning (the first
    such decision of the episode, on stderr, unless ``--quiet``), ``--verbose``'s principal variation (stdout)
    and ``--plot-tree``'s picture."""
    import sys


    hooks: list[Callable] = []
    model = built.problem.model
    if not config.quiet:
        warned = []

        def warn_flat(t, res, belief):
            if not warned:
                msg = flat_q_warning(t, res)
                if msg is not None:
                    warned.append(t)
                    print(f"episode {episode}: {msg}", file=sys.stderr)
        hooks.append(warn_flat)
    if config.verbose:
        def show_pv(t, res, belief):
            try:
                pv = format_pv(principal_variation(res.tree, model))
            except TypeError as e:  # a planner whose tree has no principal variation here
                pv = str(e)
            print(f"episode {episode} step {t}: {model.actions[res.action]}\n{pv}", flush=True)
        hooks.append(show_pv)
    if config.plot_tree:  # --plot-tree: overwrite the picture after every decision
        from .viz import LastTreePlot
        hooks.append(LastTreePlot(config.plot_tree, model, built.config, autosave=True))
    return hooks


def run_one(config: RunConfig, built: Built, episode: int, *,
            stats: Optional[Callable[[dict], None]] = None, progress: Optional[Callable[[int], None]] = None,
            hooks: Sequence[Callable] = ()) -> dict:
    """Run episode ``episode`` (seed ``config.seed + episode``) and return its JSONL record.

    ``stats(d)`` receives :func:`torchact.monitor.decision_stats` of every decision (with pictures when
    ``--log-images`` asks for them); ``progress(n)`` the simulations done, where the planner declares it.
    """
    seed = config.seed + episode
    images = bool(config.log_images) and episode % config.log_images == 0
    calls = list(hooks) + list(decision_hooks(config, built, episode))
    if stats is not None:
        from .monitor import belief_image, decision_stats, tree_image
        from .viz import picture_options

        def log_decision(t, res, belief):
            pics = None
            if images:
                pics = {"root_belief": belief_image(built.problem.model, belief),  # every tree: Tree, AND-OR, POMCP's
                        "tree": tree_image(res.tree, **picture_options(built.problem.model, built.config))}
            stats(decision_stats(res, images=pics, actions=built.problem.model.actions))
        calls.append(log_decision)

    def on_decision(t, res, belief):
        for c in calls:
            c(t, res, belief)

    rec = run_episode(built.problem.env, built.problem.model, built.planner, seed=seed, max_steps=built.max_steps,
                      on_decision=on_decision if calls else None, progress=progress if built.progress else None)
    return {"problem": config.problem, "episode": episode, **rec.to_dict()}


# worker processes and Ray tasks: the built problem is cached per distinct config
_CACHE: "OrderedDict[str, Built]" = OrderedDict()
_CACHE_SIZE = 4


def _cached_build(config: RunConfig) -> Built:
    key = json.dumps(config.to_dict(), sort_keys=True, default=str)
    if key not in _CACHE:
        _CACHE[key] = build(config)
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    _CACHE.move_to_end(key)
    return _CACHE[key]


def episode_task(config: RunConfig, episode: int, collect: bool = False, threads: Optional[int] = None,
                 tag: Any = None) -> tuple[Any, int, dict, list]:
    """One episode in a worker (process pool or Ray task): ``(tag, episode, record, decision stats)``."""
    if threads is not None and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    built = _cached_build(config)
    decisions: list = []
    rec = run_one(config, built, episode, stats=decisions.append if collect else None)
    return tag, episode, rec, decisions


def _worker_init(threads: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's business
    torch.set_num_threads(threads)


def threads_per_worker(config: RunConfig, workers: int) -> int:
    """``--threads`` if given, else the cores shared out between the workers (at least 1)."""
    return config.threads or max(1, (os.cpu_count() or 1) // workers)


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
