"""Sweeps: ``python -m torchact.sweep [PROBLEM] --grid KEY=V1,V2 ... [run flags]`` — a grid of runs.

Every point of the grid (the Cartesian product of the ``--grid`` entries; keys are the runner's flags,
e.g. ``epsilon``, ``kappa``, ``sims``, or a problem option) is one run of :mod:`torchact.run` with those
flags added to the base flags, written to ``OUT_DIR/{problem}__{key=value}__....jsonl`` (+ its resolved
config sidecar). Every episode is one task; tasks run on a backend:

- ``local`` (default): in this process (``--workers 1``) or in a pool of ``--workers`` spawned processes;
- ``ray``: each episode a Ray task (``pip install 'torchact[ray]'``), on the cluster at ``--ray-address``
  or on a local instance with ``--ray-cpus`` CPUs (default 2) that is shut down at the end.

Results stream back in any order and are written as soon as they are next in their file (each file is in
episode order, so a sweep gives the same files on every backend, timings aside, and ``--resume``
continues it). At the end ``summary.csv``, ``summary.json`` and (with matplotlib) ``summary.png`` are
written to OUT_DIR and the table is printed. Ctrl-C stops cleanly, keeping every finished episode.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import itertools
import json
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Iterator, Optional, Sequence

from . import run as runner
from . import ray_session
from . import workers as workers_
from .config import ConfigError, ResultsError, RunConfig, check_out_path, config_keys, positive_int
from .flags import UsageError, config_from_argv
from .results import ResultsSink

__all__ = ["main", "parse_grid", "GridError", "SweepError", "Point", "check_ray_address"]

#: run flags the sweep owns (they cannot be grid keys or base flags)
_RESERVED = {"out", "resume", "overwrite", "workers", "logdir", "quiet", "config", "help", "log_images", "tag"}


class GridError(ValueError):
    """A ``--grid`` entry that cannot be used (the message names the entry and the fault)."""


class SweepError(RuntimeError):
    """A sweep that cannot start (backend missing or unreachable, bad flags)."""


def parse_grid(items: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``["epsilon=0.4,0.5", "kappa=1"]`` -> ``[("epsilon", ["0.4", "0.5"]), ("kappa", ["1"])]``."""
    out: list[tuple[str, list[str]]] = []
    seen = set()
    for it in items:
        key, eq, vals = it.partition("=")
        key = key.strip().lstrip("-").replace("-", "_")
        if not eq or not key:
            hint = " (put the problem name before --grid)" if not eq and it in _problem_names() else ""
            raise GridError(f"grid entry {it!r} must look like KEY=V1,V2,... (e.g. epsilon=0.4,0.5,0.6){hint}")
        values = [v.strip() for v in vals.split(",")]
        if not vals.strip() or any(v == "" for v in values):
            raise GridError(f"grid entry {it!r} has an empty value; write KEY=V1,V2,... without empty items")
        if key in seen:
            raise GridError(f"grid key {key!r} is given twice")
        if len(set(values)) != len(values):
            raise GridError(f"grid entry {it!r} repeats a value")
        seen.add(key)
        out.append((key, values))
    if not out:
        raise GridError("--grid needs at least one KEY=V1,V2,... entry")
    return out


def _problem_names() -> list[str]:
    import problems

    return problems.names()


def _grid_key(keys: dict, key: str) -> Any:
    """The config key (:func:`torchact.config.config_keys`) a grid entry sweeps, after checking it can be swept."""
    if key in _RESERVED:
        raise GridError(f"grid key {key!r} is set by the sweep itself and cannot be swept")
    if key == "problem":
        raise GridError("the problem cannot be a grid key: run one sweep per problem")
    if key not in keys:
        known = sorted(k for k in keys if k not in _RESERVED and k != "problem")
        raise GridError(f"grid key {key!r} is not a flag of the runner; known keys: {', '.join(known)}")
    return keys[key]


def _grid_value(keys: dict, key: str, value: str) -> Any:
    """One grid value, parsed and checked as its flag parses it (``GridError`` naming the point's fault)."""
    ck = _grid_key(keys, key)
    try:
        return ck.parse(value)
    except (argparse.ArgumentTypeError, ValueError) as e:
        if ck.flag.switch:
            raise GridError(f"grid key {key!r} is a switch: its values must be true or false, got {value!r}") from None
        raise GridError(f"grid point {key}={value}: argument {ck.flag.flag}: {e}") from None


def _safe(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_.=+" else "_" for c in s)


@dataclass
class Point:
    """One grid point: its values (as given), its run config and its results file."""

    index: int
    values: dict[str, Any]  # typed as their flags parse them (ints, floats, bools, strings)
    config: RunConfig
    out: str
    resolved: dict
    sink: Any = None  # its ResultsSink (torchact.results): resume, sidecar, writes in episode order
    decisions: dict = field(default_factory=dict)  # episode -> decision stats, until its record is written
    logger: Any = None
    step: int = 0
    given: dict[str, str] = field(default_factory=dict)  # the values as written on the command line (file names)

    @property
    def done(self) -> list:
        return self.sink.done if self.sink is not None else []

    @property
    def name(self) -> str:
        return "__".join(f"{k}={v}" for k, v in (self.given or self.values).items())


def check_ray_address(address: str, timeout: float = 5.0) -> None:
    """Fail fast, with a clear message, when ``host:port`` (or ``ray://host:port``) does not answer."""
    if address in ("auto", "local"):
        return
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise SweepError(f"--ray-address {address!r} must be HOST:PORT, ray://HOST:PORT or auto")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as e:
        raise SweepError(f"cannot reach a Ray cluster at {address}: {e} (start one with 'ray start --head', or "
                         f"leave out --ray-address to start a local instance)") from None


def _import_ray():
    try:
        import ray
    except ImportError:
        raise SweepError("--backend ray needs ray: pip install 'torchact[ray]'") from None
    return ray


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchact.sweep", allow_abbrev=False,
        description="Run a grid of torchact.run settings; one results file per point, and a summary.",
        epilog="Every other flag (and the problem name) is passed to each run: see python -m torchact.run --help. "
               "Example: python -m torchact.sweep tmaze --grid epsilon=0.4,0.5,0.6 kappa=1,5,10 --episodes 100")
    p.add_argument("--grid", nargs="+", required=True, metavar="KEY=V1,V2",
                   help="grid entries: a run flag and its values (e.g. epsilon=0.4,0.5 kappa=1,5,10)")
    p.add_argument("--out-dir", default=None, help="results folder (default sweeps/{problem}__{time})")
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="where episodes run (default local)")
    p.add_argument("--workers", type=positive_int("--workers"), default=1,
                   help="local backend: processes (default 1: in this process)")
    p.add_argument("--ray-address", default=None,
                   help="ray backend: cluster address (HOST:PORT, ray://HOST:PORT, auto); default: a local instance")
    p.add_argument("--ray-cpus", type=positive_int("--ray-cpus"), default=2,
                   help="ray backend: CPUs of the local instance (default 2)")
    on_off = argparse.BooleanOptionalAction  # switches come in pairs, as the runner's do
    p.add_argument("--resume", action=on_off, default=False, help="skip the episodes already in OUT_DIR")
    p.add_argument("--overwrite", action=on_off, default=False, help="replace results files already in OUT_DIR")
    p.add_argument("--logdir", default=None, help="TensorBoard: one run per grid point under DIR")
    p.add_argument("--quiet", action=on_off, default=False, help="print only the summary table")
    p.add_argument("--plot", action=on_off, default=True, help="draw summary.png (with matplotlib)")
    p.add_argument("--metric", nargs="+", default=[], metavar="KEY",
                   help="summary columns: the mean over episodes of each KEY of the problem's info() (e.g. "
                        "rocksample's good_sampled), beside the return")
    return p


# ---------------------------------------------------------------------------------------------------
# backends: each yields (point index, episode, record, decision stats) as results arrive
# ---------------------------------------------------------------------------------------------------
def _local(tasks: Iterator[tuple], n_tasks: int, workers: int, threads: int) -> Iterator[tuple]:
    if workers == 1 or n_tasks <= 1:
        for config, ep, collect, pi in tasks:  # in this process, with --threads if given
            yield workers_.episode_task(config, ep, collect, config.threads, pi)
        return
    workers = min(workers, n_tasks)
    pool = workers_.process_pool(workers, threads)
    try:
        yield from workers_.bounded_imap(pool, _star_task, ((config, ep, collect, None, pi)
                                                            for config, ep, collect, pi in tasks),
                                         4 * workers, ordered=False)  # lazily: --episodes 10**9 is no list
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def _star_task(t: tuple) -> tuple:
    return workers_.episode_task(*t)


def start_ray(address: Optional[str], cpus: int):
    """Join the cluster at ``address`` or start a local instance with ``cpus`` CPUs; returns a session:
    ``.ray`` (the module) and ``.shutdown()``. A local instance runs under its own temp dir with a watchdog
    that ends it if this process dies, even by SIGKILL (:mod:`torchact.ray_session`)."""
    if address:
        check_ray_address(address)
    ray = _import_ray()
    kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if address:
        kw["address"] = address
    else:
        root = os.path.dirname(os.path.dirname(os.path.abspath(runner.__file__)))
        path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p)
        kw.update(num_cpus=cpus, runtime_env={"env_vars": {"PYTHONPATH": path}})
    try:
        if address:
            ray.init(**kw)
            return ray_session.LocalRay(ray)  # a cluster we joined: shutdown() only disconnects
        return ray_session.start_local(ray, **kw)
    except Exception as e:  # noqa: BLE001 -- ray raises many kinds; all mean the same to the user
        try:
            ray.shutdown()
        finally:
            raise SweepError(f"cannot start or join Ray ({address or 'local instance'}): {type(e).__name__}: {e}") from None


def _ray(tasks: Iterator[tuple], ray, cpus: int, threads: int) -> Iterator[tuple]:
    """Each episode a Ray task (at most a few per CPU in flight); results as they finish."""
    remote = ray.remote(num_cpus=1)(workers_.episode_task)
    window = max(4, 2 * int(ray.cluster_resources().get("CPU", cpus)))
    queue = iter(tasks)  # generated lazily
    pending: list = []
    more = True
    while more or pending:
        while more and len(pending) < window:
            t = next(queue, None)
            if t is None:
                more = False
                break
            config, ep, collect, pi = t
            pending.append(remote.remote(config, ep, collect, threads, pi))
        if not pending:
            break
        ready, pending = ray.wait(pending, num_returns=1)
        for r in ready:
            yield ray.get(r)


# ---------------------------------------------------------------------------------------------------
# summary
# ---------------------------------------------------------------------------------------------------
SUMMARY_KEYS = ("episodes", "discounted_return_mean", "discounted_return_sd", "discounted_return_se", "return_mean",
                "steps_mean", "simulations_mean", "seconds_per_decision")


def metric_mean(records: Sequence[dict], key: str) -> float:
    """The mean of a problem's ``info()`` entry ``key`` over episode records (bools count as 0/1; NaN with no
    records); a missing or non-numeric entry is a :class:`SweepError` naming the key."""
    vals = []
    for r in records:
        v = r.get(key)
        if isinstance(v, bool) or isinstance(v, (int, float)):
            vals.append(float(v))
        else:
            raise SweepError(f"--metric {key}: episode {r.get('episode')} has {key} = {v!r}, not a number")
    return sum(vals) / len(vals) if vals else float("nan")


def summary_rows(points: Sequence[Point], metrics: Sequence[str] = ()) -> list[dict]:
    rows = []
    for p in points:
        done = sorted(p.done, key=lambda r: r["episode"])
        s = runner.summarise(done)
        rows.append({**p.values, **{k: s[k] for k in SUMMARY_KEYS}, **{f"{m}_mean": metric_mean(done, m) for m in metrics},
                     "file": os.path.basename(p.out)})
    return rows


def format_table(rows: Sequence[dict], keys: Sequence[str], metrics: Sequence[str] = ()) -> str:
    cols = list(keys) + ["episodes", "discounted_return_mean", "discounted_return_se", "steps_mean", "simulations_mean"]
    cols += [f"{m}_mean" for m in metrics]
    fmt = lambda v: f"{v:.4f}" if isinstance(v, float) else str(v)  # noqa: E731
    cells = [[fmt(r[c]) for c in cols] for r in rows]
    w = [max(len(c), *(len(x[i]) for x in cells)) if cells else len(c) for i, c in enumerate(cols)]
    line = lambda xs: "  ".join(x.rjust(w[i]) for i, x in enumerate(xs))  # noqa: E731
    return "\n".join([line(cols), line(["-" * n for n in w]), *(line(x) for x in cells)])


def plot_summary(rows: Sequence[dict], keys: Sequence[str], path: str, problem: str) -> bool:
    """Discounted return (mean ± s.e.) against the first grid key, one line per setting of the others."""
    try:
        import matplotlib
        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    x_key, rest = keys[0], list(keys[1:])

    def num(v: Any):
        if isinstance(v, bool):
            return None
        try:
            return float(v)
        except (TypeError, ValueError):
            return None
    xs_all = [r[x_key] for r in rows]
    numeric = all(num(v) is not None for v in xs_all)
    cats = list(dict.fromkeys(xs_all))
    fig, ax = plt.subplots(figsize=(6, 4))
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in rest), []).append(r)
    for g, rs in groups.items():
        rs = [r for r in rs if r["episodes"]]
        if not rs:
            continue
        xs = [num(r[x_key]) if numeric else cats.index(r[x_key]) for r in rs]
        order = sorted(range(len(rs)), key=lambda i: xs[i])
        label = ", ".join(f"{k}={v}" for k, v in zip(rest, g)) or None
        ax.errorbar([xs[i] for i in order], [rs[i]["discounted_return_mean"] for i in order],
                    yerr=[rs[i]["discounted_return_se"] for i in order], marker="o", capsize=3, label=label)
    if not numeric:
        ax.set_xticks(range(len(cats)))
        ax.set_xticklabels(cats)
    ax.set_xlabel(x_key)
    ax.set_ylabel("discounted return (mean ± s.e.)")
    ax.set_title(f"{problem}: sweep over {', '.join(keys)}", fontsize=9)
    if rest:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def write_summary(points: Sequence[Point], keys: Sequence[str], out_dir: str, problem: str, plot: bool,
                  metrics: Sequence[str] = ()) -> str:
    rows = summary_rows(points, metrics)
    with open(os.path.join(out_dir, "summary.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump({"grid": list(keys), "rows": rows}, f, indent=2)
    if plot:
        plot_summary(rows, keys, os.path.join(out_dir, "summary.png"), problem)
    return format_table(rows, keys, metrics)


# ---------------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------------
def _points(sw: argparse.Namespace, base: list[str], grid: list[tuple[str, list[str]]]) -> list[Point]:
    bad = [a for a in base if a.split("=")[0] in ("--out", "--resume", "--workers", "--logdir", "--log-images",
                                                      "--tag")]
    if bad:
        raise SweepError(f"{bad[0]} is not a base flag of a sweep (the sweep sets it; see --out-dir, --logdir, "
                         f"--workers, --resume)")
    base_config = config_from_argv(base, raise_errors=True, demo=False)
    problem = base_config.problem
    keys = config_keys(problem)
    parsed = [(k, [_grid_value(keys, k, v) for v in vals]) for k, vals in grid]  # every value, before any point
    names = [k for k, _ in grid]
    out_dir = sw.out_dir or os.path.join("sweeps", f"{problem}__{int(time.time())}")
    points = []
    seen: dict[str, str] = {}   # a point's typed values -> its name (one point given twice is refused)
    files: set[str] = set()
    for i, (combo, typed) in enumerate(zip(itertools.product(*[vals for _, vals in grid]),
                                           itertools.product(*[vals for _, vals in parsed]))):
        given = dict(zip(names, combo))
        values = dict(zip(names, typed))
        name = "__".join(f"{k}={v}" for k, v in given.items())
        key = json.dumps(list(typed), default=str)
        if key in seen:
            raise GridError(f"grid points {seen[key]} and {name} are the same point (the same values once parsed); "
                            f"give each value once")
        seen[key] = name
        stem = _safe(f"{problem}__{name}")
        if stem in files:  # two points whose readable names collide (e.g. '/' and '_' in a path): add a hash
            stem = f"{stem}__{hashlib.sha1(key.encode()).hexdigest()[:10]}"
        files.add(stem)
        out = os.path.join(out_dir, stem + ".jsonl")
        config = base_config.with_values(**dict(zip(names, typed)))
        try:
            config.check()  # its results file is checked by main, for the whole sweep
        except ValueError as e:
            raise GridError(f"grid point {', '.join(f'{k}={v}' for k, v in given.items())}: {e}") from None
        config = config.with_values(out=out, resume=sw.resume, overwrite=sw.overwrite)
        try:
            built = workers_.build(config)
        except (ValueError, TypeError) as e:
            raise GridError(f"grid point {name}: {e}") from None
        if i == 0:
            _check_metrics(sw.metric, built.problem)
        resolved = runner.resolved_config(config, built, base)
        resolved["sweep"] = {"grid": dict(parsed), "point": values, "backend": sw.backend}
        points.append(Point(i, values, config, out, resolved, given=given))
        del built
    return points


def _check_metrics(metrics: Sequence[str], problem: Any) -> None:
    """Every ``--metric`` must be a key of the problem's ``info()`` (read after ``reset(0)``), before any run."""
    if not metrics:
        return
    problem.env.reset(0)
    info = problem.env.info()
    bad = [m for m in metrics if m not in info]
    if bad:
        raise SweepError(f"--metric {bad[0]}: not a key of {problem.name}'s info(); its keys: "
                         f"{', '.join(sorted(info)) or '(none)'}")


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = build_parser()
    sw, base = p.parse_known_args(argv)
    try:
        if sw.workers > runner.MAX_PARALLEL:
            raise SweepError(f"--workers {sw.workers}: at most {runner.MAX_PARALLEL} (each worker is a process "
                             f"importing torch, ~0.3 GB)")
        if sw.backend == "ray" and sw.ray_address is None and sw.ray_cpus > runner.MAX_PARALLEL:
            raise SweepError(f"--ray-cpus {sw.ray_cpus}: at most {runner.MAX_PARALLEL} for the local instance "
                             f"(each CPU runs a worker process importing torch, ~0.3 GB; as --workers)")
        grid = parse_grid(sw.grid)
        if sw.backend != "ray" and (sw.ray_address is not None):
            raise SweepError("--ray-address needs --backend ray")
        points = _points(sw, base, grid)
        for pt in points:  # before any file is touched: an existing file needs --resume or --overwrite
            try:
                check_out_path(pt.out, resume=sw.resume, overwrite=sw.overwrite)
            except ResultsError as e:
                raise SweepError(f"{e} (or --resume / --overwrite for the whole sweep)") from None
        session = start_ray(sw.ray_address, sw.ray_cpus) if sw.backend == "ray" else None  # before any file is touched
    except (GridError, SweepError, ConfigError, UsageError) as e:
        p.error(str(e))
    try:
        return _run(sw, grid, points, session.ray if session is not None else None)
    finally:
        if session is not None:
            session.shutdown()


def _run(sw: argparse.Namespace, grid: list, points: list[Point], ray=None) -> int:
    from .monitor import RunLogger, bars_enabled, episode_bar, run_name

    keys = [k for k, _ in grid]
    out_dir = os.path.dirname(points[0].out) or "."
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        print(f"error: --out-dir {out_dir}: cannot create it ({e.strerror or e})", file=sys.stderr)
        return 2
    for pt in points:
        a = pt.config
        pt.sink = ResultsSink(pt.out, pt.resolved, episodes=a.episodes, resume=sw.resume, overwrite=sw.overwrite,
                              problem=a.problem, seed=a.seed, logdir=sw.logdir)
        try:
            pt.sink.open()
        except ResultsError as e:
            print(f"error: {e}", file=sys.stderr)
            for q in points:
                if q.sink is not None:
                    q.sink.close()
            return 2
        pt.step = sum(r["steps"] for r in pt.done)
        if sw.logdir:
            pt.resolved["logdir"] = sw.logdir
            name = pt.resolved.get("run_name") or run_name(a.problem, pt.name, a.seed)
            pt.resolved["run_name"] = name
            pt.logger = RunLogger(sw.logdir, name, runner.hparams(pt.resolved), log_hparams=not pt.done)
            pt.sink.write_sidecar()
    collect = sw.logdir is not None
    tasks = ((pt.config, ep, collect, pt.index) for pt in points for ep in pt.sink.todo())  # lazily
    n_tasks = sum(pt.sink.remaining for pt in points)
    total = sum(pt.config.episodes for pt in points)
    bars = bars_enabled(sw.quiet)
    bar = episode_bar(total, total - n_tasks, bars)
    if not sw.quiet:
        print(f"sweep: {len(points)} points x episodes -> {out_dir} ({n_tasks} episodes to run, backend "
              f"{sw.backend})")
    threads = points[0].config.threads or (1 if sw.backend == "ray" else
                                           workers_.threads_per_worker(points[0].config, sw.workers))
    interrupted = False
    restore = lambda: None  # noqa: E731
    failed = None
    results = None
    try:
        if sw.backend == "ray":
            results = _ray(tasks, ray, sw.ray_cpus, threads)
        else:
            results = _local(tasks, n_tasks, sw.workers, threads)
        for pi, ep, rec, decisions in results:
            pt = points[pi]
            pt.decisions[ep] = decisions
            for r in pt.sink.put(rec):  # written in episode order (a record that comes early waits)
                e = r["episode"]
                ds = pt.decisions.pop(e)
                if pt.logger is not None:
                    for d in ds:
                        pt.step += 1
                        pt.logger.decision(pt.step, d)
                    pt.logger.episode(pt.step, r)
                if not sw.quiet:
                    line = f"{pt.name}: episode {e} discounted return {r['discounted_return']:.4f}, {r['steps']} steps"
                    bar.write(line, file=sys.stdout) if bars else print(line)
                bar.update(1)
    except KeyboardInterrupt:
        interrupted = True
        restore = runner.ignore_sigint()  # a second Ctrl-C must not lose the summary
    except ResultsError as e:  # e.g. the disk filled up: the files hold whole records
        failed = str(e)
    finally:
        if results is not None:
            results.close()  # stops the process pool / leaves Ray's tasks to the shutdown
        bar.close()
        for pt in points:
            pt.sink.close()
            if pt.logger is not None:
                pt.logger.summary(pt.step, runner.summarise(pt.done))
                pt.logger.close()
    try:
        table = write_summary(points, keys, out_dir, points[0].config.problem, plot=sw.plot, metrics=sw.metric)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        table = write_summary(points, keys, out_dir, points[0].config.problem, plot=sw.plot)
        failed = failed or str(e)
    if failed:
        print(f"error: {failed}", file=sys.stderr)
    if interrupted:
        print(f"interrupted: {sum(len(p.done) for p in points)} of {total} episodes done; continue with --resume "
              f"--out-dir {out_dir}", file=sys.stderr)
    print(table)
    sys.stdout.flush()
    restore()
    return 2 if failed else runner.INTERRUPTED if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
