"""Command line: ``python -m torchact.run [PROBLEM] [options]`` — plan and act for some episodes.

With no arguments it runs a T-maze demo (4 episodes) and prints what the agent did and a summary.
``--out FILE.jsonl`` writes one JSON object per episode (flushed after each), and the resolved config of
the run to the sidecar ``FILE.jsonl.config.json`` (see :mod:`torchact.config`); the run ends with the
summary on stdout. Logging and progress live here (and in :mod:`torchact.monitor`), never inside the search.

The run is split by job (docs/architecture.md):

- :mod:`torchact.config` — :class:`~torchact.config.RunConfig`, the typed run configuration; every flag is
  declared there once, on the field it fills.
- :mod:`torchact.flags` — argv (+ ``--config FILE``) -> RunConfig (:func:`parse_args`, :func:`build_parser`).
- :mod:`torchact.workers` — RunConfig -> problem, search config, evaluator, planner (:func:`build`); one
  episode (:func:`run_one`); worker processes and Ray tasks (:func:`episode_task`).
- :mod:`torchact.results` — the results sink (JSONL, sidecar, resume).
- here — :class:`Runner`, the loop over episodes of one run (resume, workers, JSONL, TensorBoard, progress
  bars, Ctrl-C), :func:`run` (the Python API) and :func:`main` (the command line).
"""
from __future__ import annotations

import math
import os
import signal
import sys
from functools import partial
from typing import Callable, Iterator, Optional, Sequence

import torch

from .agent import EpisodeRecord, first_belief
from .config import MAX_PARALLEL, ConfigError, RunConfig, environment_info, now_iso  # noqa: F401
from .flags import UsageError, build_parser, parse_args, search_config  # noqa: F401
from .results import ResultsError, ResultsSink, no_sigint, read_records
from .search_base import SearchConfig
from .workers import (Built, bounded_imap, build, decision_hooks, episode_task, process_pool,  # noqa: F401
                      run_one, threads_per_worker)

__all__ = ["main", "run", "Runner", "build_parser", "parse_args", "build", "Built", "run_one", "decision_hooks",
           "search_config", "summarise", "format_summary", "read_records", "resolved_config", "UsageError",
           "RunConfig"]

#: exit status of a run stopped by Ctrl-C (the shell's convention, 128 + SIGINT)
INTERRUPTED = 130
#: exit status of a usage error (argparse's): bad flags, files that cannot be used, budgets exceeded
USAGE = 2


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
        **({"dropped_mass_max": max(x["dropped_mass"] for x in records if "dropped_mass" in x)}
           if any("dropped_mass" in x for x in records) else {}),
        **({"memory_stops": sum(x.get("memory_stops", 0) for x in records)}
           if any(x.get("memory_stops") for x in records) else {}),
    }


def format_summary(s: dict) -> str:
    if not s["episodes"]:
        return "summary: 0 episodes"
    extra = ""
    if s.get("dropped_mass_max"):
        extra += f" | outcome mass dropped <= {s['dropped_mass_max']:.3g} per edge"
    if s.get("memory_stops"):
        extra += f" | {s['memory_stops']} decisions stopped at the memory budget"
    return (f"summary: {s['episodes']} episodes | discounted return {s['discounted_return_mean']:.4f} "
            f"± {s['discounted_return_sd']:.4f} sd (± {s['discounted_return_se']:.4f} s.e.) | "
            f"return {s['return_mean']:.4f} | steps {s['steps_mean']:.2f} | "
            f"simulations/episode {s['simulations_mean']:.1f} | seconds/decision {s['seconds_per_decision']:.4f}"
            + extra)


# ---------------------------------------------------------------------------------------------------
# results files
# ---------------------------------------------------------------------------------------------------
# read_records / write_record live in torchact.results (one sink for run and sweep); re-exported here

def resolved_config(config: RunConfig, built: Built, argv: Sequence[str]) -> dict:
    """Every parameter of the run after all defaults are applied, plus versions (the sidecar JSON)."""
    return {
        "problem": config.problem,
        "problem_options": dict(built.problem.params),
        "planner": config.planner,
        "evaluator": config.evaluator,
        "search": built.config.to_dict(),
        "seed": config.seed,
        "max_steps": built.max_steps,
        "belief": built.belief,
        "episodes": config.episodes,
        "workers": config.workers,
        "threads": config.threads,
        "out": config.out,
        "logdir": config.logdir,
        "tag": config.tag or config.planner,
        "log_images": config.log_images,
        "config_file": config.config,
        "argv": list(argv),
        "flags": config.flags(),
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

    def __init__(self, config: RunConfig, built: Built, argv: Sequence[str] = (),
                 error: Optional[Callable[[str], None]] = None):
        """``error(message)`` reports a usage error found once the run starts (it must not return; the
        command line's is ``parser.error``; the default raises :class:`UsageError`)."""
        self.config, self.built, self.argv = config, built, list(argv)
        self.error = error or _raise_usage
        self.step = 0  # the TensorBoard step: decisions so far in this run
        self.logger = None

    # -- pieces -----------------------------------------------------------------------------------
    def _open_sink(self, resolved: dict) -> ResultsSink:
        """The results sink (checks ``--out``, reads back a file to resume, writes the sidecar)."""
        a = self.config
        sink = ResultsSink(a.out, resolved, episodes=a.episodes, resume=a.resume, overwrite=a.overwrite,
                           problem=a.problem, seed=a.seed, logdir=a.logdir)
        try:
            return sink.open()
        except ResultsError as e:
            self.error(str(e))

    def _open_logger(self, resolved: dict, resumed: bool) -> None:
        from .monitor import RunLogger, run_name

        a = self.config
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
            rec = run_one(self.config, self.built, ep, stats=live, progress=inner,
                          hooks=[close] if close is not None else [])
            yield rec, []

    def _episodes_in_pool(self, pool, todo, workers: int) -> Iterator[tuple[dict, list]]:
        fn = partial(episode_task, self.config, collect=self.logger is not None)
        for _tag, _ep, rec, decisions in bounded_imap(pool, fn, todo, 2 * workers):  # in episode order
            yield rec, decisions

    # -- the loop ---------------------------------------------------------------------------------
    def run(self) -> int:
        from .monitor import SimulationBar, bars_enabled, episode_bar

        a, built = self.config, self.built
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
                self.error(f"--logdir {a.logdir}: cannot write TensorBoard events ({e.strerror or e})")
            try:
                sink.write_sidecar()  # now with the run name
            except ResultsError as e:
                self.error(str(e))
        if a.threads is not None and a.workers == 1:
            torch.set_num_threads(a.threads)
        if not a.quiet:
            if a.demo:
                print("demo: T-maze with a greedy AcT agent (see --help for options)")
            print(f"{built.problem.model.describe()}")
            if len(built.problem.model.sizes) > 1 or built.belief == "joint":
                print(f"belief {built.belief}" + (" (exact: one factor over the joint states)" if built.belief == "joint"
                      else " (one marginal per factor, eq. 4)"))
            w = (f"threads {torch.get_num_threads()}" if a.workers == 1 else
                 f"workers {a.workers} x threads {threads_per_worker(a, a.workers)}")
            print(planner_line(a, built, w))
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
            restore = ignore_sigint()  # the first Ctrl-C stops the run; a second must not lose the summary
        except ResultsError as e:  # e.g. the disk filled up: what is in the file stays, whole
            failed = str(e)
        except (ValueError, TypeError, ArithmeticError, ImportError, MemoryError) as e:
            # an episode failed (a plugin, an evaluator, a model that meets an observation it calls impossible):
            # the episodes before it are in the file, whole; one line says why
            msg = (str(e).strip().splitlines() or [type(e).__name__])[0]
            failed = f"an episode failed, the {len(records)} before it are kept: {type(e).__name__}: {msg}"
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


def ignore_sigint() -> Callable[[], None]:
    """Ignore SIGINT from now on (main thread only); returns the function that restores the old handler."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    return lambda: signal.signal(signal.SIGINT, old)


def planner_line(config: RunConfig, built: Built, where: str) -> str:
    """What the run plans with: the planner's own config where it has one that is not AcT's ``SearchConfig``
    (POMCP's ``POMCPConfig``, UCT's ``UCTConfig``: the settings it really uses), else the evaluator and the
    ``SearchConfig``."""
    own = getattr(built.planner, "config", None)
    if own is not None and not isinstance(own, SearchConfig):
        return f"planner {config.planner}, {own}, {where}"
    return f"planner {config.planner}, evaluator {config.evaluator}, {built.config}, {where}"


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


def _raise_usage(message: str) -> None:
    raise UsageError(message)


def run(config: RunConfig, argv: Sequence[str] = ()) -> int:
    """Run ``config`` as the command line would (the Python API): checks it, builds it, runs the episodes
    (JSONL, sidecar, summary on stdout) and returns the exit status. Bad settings raise :class:`UsageError`."""
    try:
        config.check()
        built = build(config)
    except (ValueError, TypeError, ImportError, OSError) as e:
        raise UsageError(str(e) or type(e).__name__) from None
    return Runner(config, built, argv).run()


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser, config, built = _prepare(argv)
    except KeyboardInterrupt:  # Ctrl-C while building (the Runner handles it from its first episode on)
        print("interrupted before the first episode: nothing was run", file=sys.stderr)
        return INTERRUPTED
    return Runner(config, built, argv, parser.error).run()


def _prepare(argv: list):
    """argv -> (parser, config, built): flags, config file, problem, planner, checked before the run."""
    try:
        parser, config = parse_args(argv)
    except ConfigError as e:
        build_parser(None).error(str(e))
    try:
        built = build(config)
        if config.plot_tree:  # matplotlib, the file type and that it can be written, before the run
            from .viz import LastTreePlot
            LastTreePlot(config.plot_tree)
            _check_writable(config.plot_tree, "--plot-tree")
        first_belief(built.problem.env, built.problem.model, config.seed)  # a terminal start: an error, not 0 steps
    except (ValueError, TypeError, ImportError, OSError) as e:  # ModelError, ConfigError, CheckpointError too
        parser.error(str(e) or type(e).__name__)
    except MemoryError:
        parser.error(f"building {config.problem} ran out of memory; choose a smaller problem")
    return parser, config, built


if __name__ == "__main__":
    sys.exit(main())
