"""Run configuration: the typed :class:`RunConfig`, ``--config run.toml`` files and the resolved config
recorded next to the results.

**RunConfig** (frozen): the problem and its options, the search settings the user gave
(:class:`SearchOptions`; the problem's defaults and then :class:`~torchact.search.SearchConfig`'s fill the
rest) and the run's own options (episodes, seed, output, workers, ...). Every command-line flag is declared
once, on the field it fills (:func:`flag`: its name, parser, help and group; the field's default is the
flag's default); :mod:`torchact.flags` builds the parser from these declarations, config files and sweep
grids check their keys against them (:func:`config_keys`), and workers and sweeps get the RunConfig itself.

A config file is a flat TOML table whose keys are the runner's flags (``sims = 200``, ``root-action =
"visits"``, ``reward_prob = 0.8``; dashes or underscores; ``problem = "tmaze"`` for the positional). Every
value is checked with the flag's own parser, so a config file accepts exactly what the command line does,
and flags given on the command line override it. One level of tables is allowed for grouping
(``[search]`` / ``[episodes]``); the table names are ignored.

The *resolved* config (every parameter of a run after the command line, the config file, the problem's
defaults and the library's defaults are merged, plus the library and torch versions) is written as a
sidecar JSON ``FILE.jsonl.config.json`` next to ``--out FILE.jsonl``, so the JSONL itself holds episode
records only. ``--resume`` reads the sidecar back and refuses to continue a run with other settings.
"""
from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Sequence

__all__ = ["RunConfig", "SearchOptions", "Flag", "flag", "ConfigKey", "config_keys", "file_values", "file_problem",
           "file_problem_module",
           "positive_int", "nonneg_int", "float_in", "DEFAULT_THREADS", "DEFAULT_PROBLEM", "MAX_SEED",
           "MAX_PRECISION", "MAX_PARALLEL", "ConfigError", "load_config_file", "sidecar_path", "write_sidecar",
           "read_sidecar", "resume_mismatch", "RESUME_KEYS", "search_memory", "check_search_budget",
           "SEARCH_MEMORY_BUDGET", "MAX_CONFIG_BYTES", "ResultsError", "check_out_path", "check_new_output"]

#: flags that cannot be set from a config file
_NOT_IN_FILE = {"help", "config"}
#: resolved-config entries that must agree for ``--resume`` to continue a file (same seeds, same results)
RESUME_KEYS = ("problem", "problem_options", "planner", "evaluator", "search", "seed", "max_steps", "belief")


#: a config file larger than this is not a config file (read no further)
MAX_CONFIG_BYTES = 1 << 20


class ConfigError(ValueError):
    """A config file that cannot be used: unreadable, unknown keys or bad values (the message says which)."""


def load_config_file(path: str) -> dict[str, Any]:
    """Read a TOML config file into a flat ``{key: value}`` dict (one level of tables is flattened)."""
    import tomllib

    try:
        with open(path, "rb") as f:
            data = f.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"config file {path!r} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {path!r} is a directory") from None
    except OSError as e:
        raise ConfigError(f"config file {path!r} cannot be read ({e.strerror or e})") from None
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"config file {path!r} is larger than {MAX_CONFIG_BYTES} bytes: not a config file")
    try:
        raw = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(f"config file {path!r} is not UTF-8 text (byte {e.start}): is it a binary file?") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {path!r} is not valid TOML: {e}") from None
    except ValueError as e:  # e.g. an integer of 5,000 digits (Python's int-from-text limit), issue 24
        raise ConfigError(f"config file {path!r} holds a value that cannot be read: {e}") from None
    flat: dict[str, Any] = {}
    seen: dict[str, str] = {}  # key with dashes as underscores -> the spelling first seen
    for k, v in raw.items():
        items = v.items() if isinstance(v, dict) else [(k, v)]
        for kk, vv in items:
            if isinstance(vv, dict):
                raise ConfigError(f"{path}: table [{k}.{kk}] is nested too deeply (one level of tables at most)")
            first = seen.setdefault(kk.replace("-", "_"), kk)
            if kk in flat or first != kk:  # reward_prob and reward-prob are one key (issue 24)
                also = "" if first == kk else f" (as {first} and {kk})"
                raise ConfigError(f"{path}: key {kk!r} is given twice{also}")
            flat[kk] = vv
    return flat


# ---------------------------------------------------------------------------------------------------
# value parsers: one per kind of flag, shared by the command line, config files and sweep grids
# ---------------------------------------------------------------------------------------------------
def _int_at_least(name: str, lo: int, what: str) -> Callable[[str], int]:
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {what}, got {s!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"{name} must be {what}, got {v}")
        return v
    return parse


def positive_int(name: str) -> Callable[[str], int]:
    """The parser of an integer flag ``>= 1`` (errors name the flag)."""
    return _int_at_least(name, 1, "a positive integer")


def nonneg_int(name: str) -> Callable[[str], int]:
    """The parser of an integer flag ``>= 0`` (errors name the flag)."""
    return _int_at_least(name, 0, "an integer >= 0")


def float_in(name: str, lo: float, hi: float, lo_open: bool = True, hi_open: bool = True) -> Callable[[str], float]:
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


# ---------------------------------------------------------------------------------------------------
# the run configuration: every flag declared once, on the field it fills
# ---------------------------------------------------------------------------------------------------
DEFAULT_PROBLEM = "tmaze"
#: torch intra-op threads of a run, for the CLI (``--threads``) and the Python API (:meth:`RunConfig`'s
#: default) alike: the search's tensors are small, and on a loaded 2-core machine 2 threads made small ops
#: ~300x slower; raise it for large models
DEFAULT_THREADS = 1
#: largest seed torch's generator takes (every episode's seed, ``seed + episode``, must fit)
MAX_SEED = 2**64 - 1
#: bound on --gamma and --kappa: they multiply G (and ln E); beyond this, -gamma G overflows to -inf
MAX_PRECISION = 1e6
#: bound on --widen: search_base.MAX_WIDEN (config imports no torch; a test holds the two equal)
MAX_WIDEN = 1e6
#: bound on --workers and --threads: every worker is a process that imports torch (~0.3 GB), every thread a
#: torch pool thread (--threads 100000 could not start its threads)
MAX_PARALLEL = max(8, 4 * (os.cpu_count() or 1))
#: argument-group titles of the command line, in order
GROUPS = {"episodes": "episodes", "search": "search (defaults: the problem's, else the library's)",
          "logging": "logging"}


@dataclass(frozen=True)
class Flag:
    """How a config field is offered as a flag (and as a config-file / grid key: the flag's name with
    underscores). ``type`` parses a string (None: kept as a string); ``switch``: a ``--x/--no-x`` pair."""

    flag: Optional[str]  # None: the positional problem name
    help: str
    type: Optional[Callable[[str], Any]] = None
    choices: Optional[tuple] = None
    metavar: Optional[str] = None
    group: str = "episodes"
    switch: bool = False

    @property
    def key(self) -> str:
        return self.flag[2:].replace("-", "_") if self.flag else "problem"


def flag(default: Any, name: Optional[str], help: str, **kw) -> Any:
    """A dataclass field whose default is ``default``, offered on the command line as ``name`` (:class:`Flag`).

    Adding a run-level option is one such line on :class:`RunConfig`; the parser, config files, the sidecar
    and sweeps pick it up."""
    return field(default=default, metadata={"flag": Flag(name, help, **kw)})


def _search(name: str, help: str, **kw) -> Any:
    return flag(None, name, help, group="search", **kw)


@dataclass(frozen=True)
class SearchOptions:
    """The :class:`~torchact.search.SearchConfig` fields a run sets; ``None`` leaves a field to the problem's
    defaults, then the library's (:meth:`resolve`)."""

    search: Optional[str] = _search("--search", "AcT search: 'paper' (Algorithm 1, the reproduction) or 'sophisticated' "
                                    "(AND-OR tree that branches on outcomes and backs up EFE exactly; "
                                    "docs/sophisticated.md)", choices=("paper", "sophisticated"))
    simulations: Optional[int] = _search("--sims", "simulations per decision", type=positive_int("--sims"))
    seconds: Optional[float] = _search("--seconds", "wall-clock budget per decision (with or instead of --sims)",
                                       type=float_in("--seconds", 0, math.inf))
    batch: Optional[int] = _search("--batch", "K: leaves selected and evaluated together per iteration",
                                   type=positive_int("--batch"))
    expand: Optional[str] = _search("--expand", "children created per expansion", choices=("one", "all"))
    kappa: Optional[float] = _search("--kappa", "kappa_p, weight of the exploration prior E (0 = FE)",
                                     type=float_in("--kappa", 0, MAX_PRECISION, lo_open=False, hi_open=False))
    gamma: Optional[float] = _search("--gamma", "precision gamma",
                                     type=float_in("--gamma", 0, MAX_PRECISION, lo_open=False, hi_open=False))
    delta: Optional[float] = _search("--delta", "discount delta", type=float_in("--delta", 0, 1))
    epsilon: Optional[float] = _search("--epsilon", "discount horizon eps (d_max = ceil(ln eps / ln delta))",
                                       type=float_in("--epsilon", 0, 1))
    root_action: Optional[str] = _search("--root-action", "root rule: softmax(-gamma G) of the root's children, or "
                                         "their visit counts", choices=("efe", "visits"))
    greedy: Optional[bool] = _search("--greedy", "take the most probable root action (--no-greedy: sample it)",
                                     switch=True)
    backup: Optional[str] = _search("--backup", "path integration rule", choices=("mean", "sum"))
    absorbing: Optional[str] = _search("--absorbing", "whether nodes on absorbing states are terminal "
                                       "(sophisticated: value 0) or go on (sophisticated: their cheapest G1 "
                                       "repeated to the horizon; its default)", choices=("terminal", "continue"))
    outcome_threshold: Optional[float] = _search("--outcome-threshold", "sophisticated: keep an edge's most "
                                                 "probable outcomes until their mass is >= 1 - this, renormalise "
                                                 "(default 1e-3; the dropped mass is in the JSONL)",
                                                 type=float_in("--outcome-threshold", 0, 1))
    value: Optional[str] = _search("--value", "sophisticated: V(b) = min_a Q (default) or sum_a softmax(-gamma Q) Q",
                                   choices=("min", "expected"))
    leaf: Optional[str] = _search("--leaf", "sophisticated: value of an unexpanded leaf: 0, the root's cheapest "
                                  "G1 per remaining step (default horizon), or a default policy's rollout",
                                  choices=("zero", "horizon", "rollout"))
    rollout: Optional[str] = _search("--rollout", "sophisticated, --leaf rollout: walk predicted beliefs B(a) b or "
                                     "posteriors after sampled readings (default predicted)",
                                     choices=("predicted", "sampled"))
    rollout_depth: Optional[int] = _search("--rollout-depth", "sophisticated, --leaf rollout: default-policy steps "
                                           "from a leaf (default: to the horizon)", type=positive_int("--rollout-depth"))
    widen: Optional[float] = _search("--widen", "sophisticated: progressive widening, at most 1 + W sqrt(N) edges "
                                     "per node in the heuristic's order (default 0: every allowed action first)",
                                     type=float_in("--widen", 0, MAX_WIDEN, lo_open=False, hi_open=False))
    anytime: Optional[str] = _search("--anytime", "sophisticated: what a partial budget builds: 'deepening' (exact "
                                     "trees of depth 1, 2, ...; act on the deepest complete one; default), "
                                     "'bounds' (AO*-style lower/upper bounds) or 'best-first' (the former rule)",
                                     choices=("deepening", "bounds", "best-first"))
    merge: Optional[bool] = _search("--merge", "sophisticated: merge outcome children with equal posteriors and "
                                    "share equal beliefs of one depth (default on; exact)", switch=True)
    share_depths: Optional[bool] = _search("--share-depths", "sophisticated, --anytime deepening: a belief met "
                                           "again deeper shares its edges (a DAG; expanded beliefs run to the "
                                           "horizon; default on)", switch=True)
    reuse: Optional[bool] = _search("--reuse", "sophisticated: keep the child (action, observation) of the last "
                                    "tree as the next root (default off)", switch=True)

    def given(self) -> dict[str, Any]:
        """The fields set (not None)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    def resolve(self, defaults: Optional[Mapping[str, Any]] = None) -> Any:
        """The :class:`~torchact.search.SearchConfig`: these options, then ``defaults`` (the problem's), then
        the library's. ``seconds`` without ``simulations`` drops the simulation budget (a time budget only)."""
        from .search import SearchConfig

        kw = dict(defaults or {})
        bad = sorted(set(kw) - set(SearchConfig.__dataclass_fields__))
        if bad:
            raise TypeError(f"search defaults {bad} are not SearchConfig fields")
        kw.update(self.given())
        if self.seconds is not None and self.simulations is None:
            kw["simulations"] = None
        return SearchConfig(**kw)


@dataclass(frozen=True)
class RunConfig:
    """One run: the problem and its options, the search options and the run's options (module docstring).

    ``problem_options`` holds the problem's options by name (as :func:`problems.make` takes them); built
    from flags or a config file it holds every option, defaults filled in. Build one with
    :func:`torchact.flags.config_from_argv` (argv and ``--config FILE``), :meth:`from_toml`, or directly;
    :meth:`check` validates what a single value cannot (``--resume`` needs ``--out``, seeds in range, the
    problem and its options).
    """

    problem: str = flag(DEFAULT_PROBLEM, None, f"problem name (default {DEFAULT_PROBLEM})")
    problem_options: Mapping[str, Any] = field(default_factory=dict)
    episodes: int = flag(1, "--episodes", "number of episodes (default 4 for the demo, else 1)",
                         type=positive_int("--episodes"))
    seed: int = flag(0, "--seed", f"base seed; episode i uses seed + i (at most {MAX_SEED})",
                     type=nonneg_int("--seed"))
    max_steps: Optional[int] = flag(None, "--max-steps", "episode length cap (default: the problem's)",
                                    type=positive_int("--max-steps"))
    out: Optional[str] = flag(None, "--out", "write one JSON object per episode", metavar="FILE.jsonl")
    quiet: bool = flag(False, "--quiet", "print only the summary", switch=True)
    verbose: bool = flag(False, "--verbose", "print every decision's principal variation (the most likely "
                         "action-outcome path of the tree, with Q and beliefs)", switch=True)
    plot_tree: Optional[str] = flag(None, "--plot-tree", "save a picture of the search tree after each decision "
                                    "(the last one stays; needs matplotlib)", metavar="FILE.png")
    planner: str = flag("act", "--planner", "planner: {planners} (default act)", group="search")
    search: SearchOptions = field(default_factory=SearchOptions)
    belief: Optional[str] = flag(None, "--belief", "beliefs: 'joint' (one factor over the product of the model's "
                                 "factors: exact Bayes) or 'mean-field' (one marginal per factor, eq. 4); default "
                                 "joint for several factors with at most 10^5 joint states, else the problem's "
                                 "choice or mean-field (docs/tutorial.md)", choices=("joint", "mean-field"),
                                 group="search")
    evaluator: str = flag("exact", "--evaluator", "leaf evaluator: exact, or NAME:ARG (default exact)",
                          group="search")
    threads: int = flag(DEFAULT_THREADS, "--threads", f"torch intra-op threads (default {DEFAULT_THREADS}: the "
                        "search's tensors are small, and on a loaded 2-core machine 2 threads made small ops ~300x "
                        "slower; raise it for large models)", type=positive_int("--threads"), group="search")
    resume: bool = flag(False, "--resume", "continue --out FILE: skip the episodes already in it (same seeds, "
                        "same results)", switch=True)
    overwrite: bool = flag(False, "--overwrite", "replace an existing --out FILE and its sidecar (without it, or "
                           "--resume, the run refuses)", switch=True)
    problem_module: Optional[str] = flag(None, "--problem-module", "import FILE.py first: its @problems.register "
                                         "problems can be run (docs/tutorial.md)", metavar="FILE.py")
    config: Optional[str] = flag(None, "--config", "read flags from a TOML file (keys are flag names; "
                                 "command-line flags override it)", metavar="FILE.toml")
    workers: int = flag(1, "--workers", "run episodes in N processes (same per-episode results as 1; default 1)",
                        type=positive_int("--workers"))
    logdir: Optional[str] = flag(None, "--logdir", "write TensorBoard events to DIR/{problem}__{tag}__{seed}__{time}",
                                 metavar="DIR", group="logging")
    tag: Optional[str] = flag(None, "--tag", "run tag in the TensorBoard folder name (default: the planner)",
                              group="logging")
    log_images: int = flag(0, "--log-images", "with --logdir: log pictures of the root belief and the tree every N "
                           "episodes (0 = off)", type=nonneg_int("--log-images"), metavar="N", group="logging")
    #: no arguments at all: the T-maze demo (a greedy agent, 4 episodes)
    demo: bool = False

    # -- building ---------------------------------------------------------------------------------
    @classmethod
    def from_toml(cls, path: str, **changes: Any) -> "RunConfig":
        """The config a TOML file describes (the keys of :func:`config_keys`), then ``changes`` by key."""
        import problems as problem_registry

        flat = load_config_file(path)
        module = file_problem_module(flat, path)
        if module is not None:
            try:
                problem_registry.load_problem_module(module)
            except (OSError, ImportError, ValueError) as e:
                raise ConfigError(f"{path}: problem-module: {e}") from None
        values = file_values(flat, path, file_problem(flat, path))
        return cls.from_values({**values, "config": path}).with_values(**changes)

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> "RunConfig":
        """A config from ``{key: value}`` (keys of :func:`config_keys`: flags without dashes, problem
        options by name); the problem's options that are not given take their defaults."""
        problem = values.get("problem", DEFAULT_PROBLEM)
        return cls(problem=problem, problem_options=problem_defaults(problem)).with_values(
            **{k: v for k, v in values.items() if k != "problem"})

    def with_values(self, **values: Any) -> "RunConfig":
        """A copy with ``values`` set by key (run options, search options such as ``sims``, problem options)."""
        keys = config_keys(self.problem)
        run, search, popts = {}, {}, dict(self.problem_options)
        for k, v in values.items():
            ck = keys.get(k.replace("-", "_"))
            if ck is None:
                raise ConfigError(f"unknown key {k!r}; known keys: {', '.join(sorted(keys))}")
            {"run": run, "search": search, "problem": popts}[ck.where][ck.field] = v
        return dataclasses.replace(self, **run, problem_options=popts,
                                   search=dataclasses.replace(self.search, **search))

    # -- checking ---------------------------------------------------------------------------------
    def check(self) -> None:
        """Raise ``ValueError`` (the message names the flags) for settings no single flag can reject."""
        import problems as problem_registry

        try:
            spec = problem_registry.spec(self.problem)
        except problem_registry.UnknownProblem as e:
            raise ValueError(str(e)) from None
        bad = sorted(set(self.problem_options) - {o.name for o in spec.options})
        if bad:
            raise ValueError(f"problem {self.problem!r} has no option(s) {bad}; its options are "
                             f"{sorted(o.name for o in spec.options)}")
        if self.resume and not self.out:
            raise ValueError("--resume needs --out FILE.jsonl (the file to continue)")
        if self.overwrite and not self.out:
            raise ValueError("--overwrite needs --out FILE.jsonl (the file to replace)")
        for name, v in (("--workers", self.workers), ("--threads", self.threads)):
            if v is not None and v > MAX_PARALLEL:
                why = ("each worker is a process importing torch, ~0.3 GB" if name == "--workers" else
                       "torch starts a pool thread for each")
                raise ValueError(f"{name} {v}: at most {MAX_PARALLEL} (4 x the {os.cpu_count()} cores, at least 8; "
                                 f"{why})")
        if self.seed + self.episodes - 1 > MAX_SEED:
            raise ValueError(f"--seed {self.seed} with {self.episodes} episodes: the last episode's seed "
                             f"{self.seed + self.episodes - 1} is above {MAX_SEED}, the largest torch takes")
        if self.out:
            check_out_path(self.out, resume=self.resume, overwrite=self.overwrite)  # ResultsError: a ValueError
        if self.log_images and not self.logdir:
            raise ValueError("--log-images needs --logdir DIR")
        if self.log_images:  # before the run: not a traceback at the first decision and an empty results file
            try:
                import matplotlib  # noqa: F401
            except ImportError:
                raise ValueError("--log-images needs matplotlib: pip install 'torchact[plots]'") from None

    # -- reading ----------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def flags(self) -> dict[str, Any]:
        """Every flag's value by its key, problem options as ``p_NAME`` (the sidecar's ``flags``, as written
        since the first results files; ``torchact.reproduce.rocksample`` reads it)."""
        out: dict[str, Any] = {}
        for ck in config_keys(self.problem).values():
            src = {"run": self, "search": self.search}.get(ck.where)
            out[ck.dest] = self.problem_options.get(ck.field, ck.default) if src is None else getattr(src, ck.field)
        for k, v in self.problem_options.items():
            out.setdefault(f"p_{k}", v)
        out["demo"] = self.demo
        return out


@dataclass(frozen=True)
class ConfigKey:
    """One key of a run's configuration: a flag of :class:`RunConfig` or :class:`SearchOptions`, or a
    problem option. ``where``: ``"run"``, ``"search"`` or ``"problem"``; ``field``: the name it fills."""

    key: str
    where: str
    field: str
    flag: Flag
    default: Any = None

    @property
    def dest(self) -> str:
        """The argparse destination (the key; ``p_NAME`` for a problem option)."""
        return f"p_{self.field}" if self.where == "problem" else self.key

    def parse(self, text: str) -> Any:
        """``text`` as this key's value, checked as the flag checks it (``ValueError`` /
        ``argparse.ArgumentTypeError`` with argparse's wording)."""
        f = self.flag
        if f.switch:
            v = text.strip().lower()
            if v not in ("true", "false"):
                raise ValueError(f"{self.key} is a switch: its values must be true or false, got {text!r}")
            return v == "true"
        if f.type is None:
            v = text
        else:
            try:
                v = f.type(text)
            except argparse.ArgumentTypeError:
                raise
            except (ValueError, TypeError):
                raise argparse.ArgumentTypeError(f"invalid {getattr(f.type, '__name__', 'value')} value: "
                                                 f"{text!r}") from None
        if f.choices is not None and v not in f.choices:
            raise argparse.ArgumentTypeError(f"invalid choice: {v!r} (choose from "
                                             f"{', '.join(repr(c) for c in f.choices)})")
        return v


def _dataclass_keys(cls, where: str) -> list[ConfigKey]:
    out = []
    for f in dataclasses.fields(cls):
        fl = f.metadata.get("flag")
        if fl is not None:
            out.append(ConfigKey(fl.key, where, f.name, fl, f.default))
    return out


def problem_defaults(problem: str) -> dict[str, Any]:
    """The options of ``problem`` with their declared defaults (``{}`` for an unknown problem)."""
    import problems as problem_registry

    try:
        return {o.name: o.default for o in problem_registry.spec(problem).options}
    except problem_registry.UnknownProblem:
        return {}


def config_keys(problem: Optional[str] = None) -> dict[str, ConfigKey]:
    """Every key of a run's configuration, in command-line order: the run flags, the search flags (at
    ``search``'s place) and then ``problem``'s options (none when ``problem`` is None or unknown)."""
    out: dict[str, ConfigKey] = {}
    for f in dataclasses.fields(RunConfig):
        if f.name == "search":
            out.update((k.key, k) for k in _dataclass_keys(SearchOptions, "search"))
        fl = f.metadata.get("flag")
        if fl is not None:
            out[fl.key] = ConfigKey(fl.key, "run", f.name, fl, f.default)
    if problem is not None:
        import problems as problem_registry

        try:
            spec = problem_registry.spec(problem)
        except problem_registry.UnknownProblem:
            spec = None
        for o in spec.options if spec is not None else ():
            fl = Flag("--" + o.name.replace("_", "-"), o.help, type=None if o.type is bool else o.type,
                      choices=o.choices, group="problem", switch=o.type is bool,
                      metavar=None if o.choices else o.name.upper())
            out[o.name] = ConfigKey(o.name, "problem", o.name, fl, o.default)
    return out


def file_problem_module(cfg: Mapping[str, Any], source: Optional[str]) -> Optional[str]:
    """A config file's ``problem-module`` (or ``problem_module``) key: the plugin file to import before its
    ``problem`` is resolved (None when absent)."""
    given = [k for k in ("problem-module", "problem_module") if k in cfg]
    if len(given) > 1:
        raise ConfigError(f"{source}: key 'problem-module' is given twice (as problem-module and problem_module)")
    if not given:
        return None
    v = cfg[given[0]]
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{source}: problem-module = {v!r}: must be the path of a Python file (a string)")
    return v


def file_problem(cfg: Mapping[str, Any], source: Optional[str]) -> str:
    """A config file's ``problem`` key (the default problem when absent); an unknown name is a
    :class:`ConfigError` listing the known ones (import a plugin's file first: :func:`file_problem_module`)."""
    import problems as problem_registry

    name = cfg.get("problem", DEFAULT_PROBLEM)
    if not isinstance(name, str):
        raise ConfigError(f"{source}: problem = {name!r}: must be a problem name (a string)")
    if name not in problem_registry.names():
        raise ConfigError(f"{source}: problem = {name!r}: unknown problem; known problems: "
                          f"{', '.join(problem_registry.names())} (a plugin needs problem-module = \"FILE.py\" "
                          f"or --problem-module)")
    return name


def file_values(cfg: Mapping[str, Any], source: str, problem: Optional[str]) -> dict[str, Any]:
    """Check a config file's ``{key: value}`` against :func:`config_keys` and return ``{key: value}`` typed
    as the flags type them. Raises :class:`ConfigError` naming the file, the key and the fault (unknown keys
    get suggestions)."""
    keys = {k: ck for k, ck in config_keys(problem).items() if k not in _NOT_IN_FILE}
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        k = key.replace("-", "_")
        if k not in keys:
            close = difflib.get_close_matches(k, list(keys), n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ConfigError(f"{source}: unknown key {key!r}{hint}; known keys: {', '.join(sorted(keys))}")
        fl = keys[k].flag
        if fl.switch:
            if not isinstance(value, bool):
                raise ConfigError(f"{source}: {key} = {value!r}: must be true or false")
            out[k] = value
            continue
        if isinstance(value, (list, dict)):
            raise ConfigError(f"{source}: {key} = {value!r}: must be a single value")
        if isinstance(value, bool) and fl.type is not None:
            raise ConfigError(f"{source}: {key} = {value!r}: must not be a boolean")
        v = value
        if fl.type is not None:
            try:
                v = fl.type(str(value))
            except (argparse.ArgumentTypeError, ValueError, TypeError) as e:
                raise ConfigError(f"{source}: {key} = {value!r}: {e}") from None
        elif not isinstance(value, str):
            v = str(value)
        if fl.choices is not None and v not in fl.choices:
            raise ConfigError(f"{source}: {key} = {value!r}: must be one of {', '.join(map(str, fl.choices))}")
        out[k] = v
    return out


class ResultsError(ValueError):
    """A results file that cannot be written or continued (the message names the file, line and fault)."""


def check_out_path(path: str, *, resume: bool, overwrite: bool) -> None:
    """Refuse an ``--out`` that would lose data or cannot be a results file (before anything runs)."""
    if resume and overwrite:
        raise ResultsError("--resume and --overwrite contradict each other: continue the file or replace it")
    if os.path.isdir(path):
        raise ResultsError(f"--out {path} is a directory; give a file name such as {os.path.join(path, 'run.jsonl')}")
    if os.path.exists(path):
        if not os.path.isfile(path):
            raise ResultsError(f"--out {path} is not a regular file (a device or a pipe); give a file name")
        if os.path.getsize(path) > 0 and not (resume or overwrite):
            raise ResultsError(f"--out {path} already exists ({os.path.getsize(path)} bytes): add --resume to "
                               f"continue it, or --overwrite to replace it and its sidecar")
    parent = os.path.dirname(os.path.abspath(path))
    if os.path.exists(parent) and not os.path.isdir(parent):
        raise ResultsError(f"--out {path}: {parent} is not a directory")
    side = sidecar_path(path)
    if not os.path.exists(path) and os.path.exists(side) and not overwrite:
        raise ResultsError(f"--out {path} is new, but {side} exists (a resolved config without its results "
                           f"file, not this run's); move it away, or add --overwrite to replace it")


def check_new_output(path: str, *, overwrite: bool, flag: str = "--out", companions: Sequence[str] = ()) -> None:
    """Refuse an output file (a checkpoint, a report) that would replace a file without ``--overwrite``, or
    that cannot be one (a directory, a device such as ``/dev/full``, a parent that is a file); ``companions``:
    the files written beside it (``PATH.json``), held to the same rule. Raises :class:`ResultsError`."""
    if os.path.isdir(path):
        raise ResultsError(f"{flag} {path} is a directory; give a file name")
    for p in (path, *companions):
        if os.path.exists(p):
            if not os.path.isfile(p):
                raise ResultsError(f"{flag} {path}: {p} is not a regular file (a device or a pipe); give a file name")
            if not overwrite:
                raise ResultsError(f"{flag} {path}: {p} already exists ({os.path.getsize(p)} bytes); add --overwrite "
                                   f"to replace it, or give another file")
    parent = os.path.dirname(os.path.abspath(path))
    if os.path.exists(parent) and not os.path.isdir(parent):
        raise ResultsError(f"{flag} {path}: {parent} is not a directory")


def sidecar_path(out: str) -> str:
    """Where the resolved config of ``--out FILE`` lives: ``FILE.config.json``."""
    return out + ".config.json"


def environment_info() -> dict[str, Any]:
    """Versions and host facts recorded with every run."""
    import torch

    from .version import __version__

    return {"torchact_version": __version__, "torch_version": torch.__version__,
            "python": platform.python_version(), "host": platform.node(), "platform": sys.platform}


def write_sidecar(path: str, resolved: dict[str, Any]) -> None:
    """Write the resolved config atomically (a crash never leaves half a file)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(resolved, f, indent=2, sort_keys=True, default=str)
        f.write("\n")
    os.replace(tmp, path)


def read_sidecar(path: str) -> Optional[dict[str, Any]]:
    """The resolved config at ``path`` (None if there is none); :class:`ConfigError` if it is unusable."""
    if not os.path.exists(path):
        return None
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_CONFIG_BYTES * 16 + 1)
        if len(data) > MAX_CONFIG_BYTES * 16:
            raise ConfigError(f"resolved config {path!r} is larger than {MAX_CONFIG_BYTES * 16} bytes")
        out = json.loads(data.decode("utf-8"))
    except OSError as e:
        raise ConfigError(f"resolved config {path!r} cannot be read ({e.strerror or e})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"resolved config {path!r} is not valid JSON: {e}") from None
    if not isinstance(out, dict):
        raise ConfigError(f"resolved config {path!r} holds a JSON {type(out).__name__}, not an object")
    return out


def _canon(x: Any) -> Any:
    return json.loads(json.dumps(x, sort_keys=True, default=str))


#: search settings added after results files were first written, with the value that reproduces what a
#: file without them ran (the paper search, exactly): a missing key equal to this is not a difference
ADDED_SEARCH_KEYS = {"search": "paper", "outcome_threshold": 1e-3, "value": "min", "leaf": "horizon", "widen": 0.0,
                     "rollout": "predicted", "rollout_depth": None, "anytime": "best-first", "merge": False,
                     "share_depths": False, "reuse": False}
#: settings that only the sophisticated search reads: two paper-search configs never differ on them
SOPHISTICATED_ONLY_KEYS = ("outcome_threshold", "value", "leaf", "widen", "anytime", "merge", "share_depths", "reuse", "rollout",
                           "rollout_depth")


#: settings that only the paper search reads (Algorithm 1's path integration)
PAPER_ONLY_KEYS = ("backup",)
#: the planners that are AcT's own search (``torchact.search.ActPlanner``): ``--search`` picks which
ACT_PLANNERS = ("act", "fe")


def check_planner_reads(planner: str, options: SearchOptions, search: Any) -> None:
    """Raise :class:`ConfigError` for a search flag given (``options``, the run's) that planner ``planner``
    would ignore with the resolved config ``search``: a setting outside what the planner declared it reads
    (:func:`torchact.planners.planner_reads`; POMCP and UCT read the budget, ``--kappa``, ``--delta`` and
    ``--epsilon``; FE fixes ``kappa`` at 0), or one of the other AcT search's settings (a sophisticated-only
    flag with ``--search paper``, ``--backup`` with the sophisticated search). A flag that changes nothing
    must not look as if it had."""
    from .planners import planner_reads

    given = options.given()
    flag_of = {f.name: f.metadata["flag"].flag for f in dataclasses.fields(SearchOptions)}
    reads = planner_reads(planner)

    def flags(keys) -> str:  # in the flags' declaration order
        return ", ".join(flag_of[k] for k in flag_of if k in keys)

    if reads is not None:
        unread = [k for k in given if k not in reads]
        if unread:
            raise ConfigError(f"--planner {planner} does not read {flags(unread)}; it reads {flags(reads)}")
    if planner in ACT_PLANNERS:
        other = SOPHISTICATED_ONLY_KEYS if search.search == "paper" else PAPER_ONLY_KEYS
        unread = [k for k in given if k in other]
        if unread:
            hint = ("add --search sophisticated" if search.search == "paper" else
                    "it is the paper search's (--search paper)")
            raise ConfigError(f"--search {search.search} does not read {flags(unread)} ({hint})")


def resume_mismatch(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """The :data:`RESUME_KEYS` on which two resolved configs differ, as ``key: old -> new`` lines.

    A search setting that the old file predates (:data:`ADDED_SEARCH_KEYS`) counts as its old behaviour."""
    diffs = []
    for k in RESUME_KEYS:
        a, b = _canon(old.get(k)), _canon(new.get(k))
        if k == "belief" and a is None and b is not None:  # a file from before --belief: every run was mean-field
            a = "mean-field"
        if isinstance(a, dict) and isinstance(b, dict):
            if k == "search":
                a = {**{kk: v for kk, v in ADDED_SEARCH_KEYS.items() if kk in b}, **a}
                if a.get("search", "paper") == b.get("search", "paper") == "paper":
                    a = {kk: v for kk, v in a.items() if kk not in SOPHISTICATED_ONLY_KEYS}
                    b = {kk: v for kk, v in b.items() if kk not in SOPHISTICATED_ONLY_KEYS}
            for kk in sorted(set(a) | set(b)):
                if a.get(kk) != b.get(kk):
                    diffs.append(f"{k}.{kk}: {a.get(kk)!r} -> {b.get(kk)!r}")
        elif a != b:
            diffs.append(f"{k}: {a!r} -> {b!r}")
    return diffs


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())

# ---------------------------------------------------------------------------------------------------
# memory budget of one search (checked before anything is allocated)
# ---------------------------------------------------------------------------------------------------
def _budget_from_env() -> int:
    from .search_base import search_memory_budget

    try:
        return search_memory_budget()
    except ValueError as e:
        raise ConfigError(str(e)) from None


#: The per-iteration buffers (the selection noise) of one search may take this much, or the tree's budget
#: where ``TORCHACT_SEARCH_MEMORY`` sets a larger one. The tree itself grows with use up to its own budget
#: (:func:`torchact.search_base.search_memory_budget`) and stops the search there.
SEARCH_MEMORY_BUDGET = 2 * 2**30


def search_memory(model: Any, config: Any) -> dict[str, int]:
    """An estimate, in bytes, of what one AcT search must allocate in its first iteration (torchact.search):

    ``noise``: the per-iteration Gumbel draws ``[d_max + 2, k, U]`` float64 (``k = min(K, simulations)``) at
    their peak, three arrays of that size (the uniform draw and the temporaries of ``-log(-log u)``;
    measured on the T-maze at delta = 0.999999: +1.49 GB of peak memory for a 0.47 GB array, 3.2x);
    ``tree``: the first iteration's tree, ``1 + k U`` nodes of ``per_node`` real bytes (9 int64/float64
    fields, a bool, the ``[U]`` children and prior rows and the belief: ``S_f`` numbers per dense factor,
    an (index, value) pair per slot of a sparse one, as many slots as the initial belief's support);
    ``outcomes``: the sophisticated search's enumeration of the root's ``U`` edges' outcomes from the model's
    ``D`` (:func:`torchact.search_base.outcome_space`). The tree grows past this with use, up to its budget.
    Also returns the sizes it used (``depth``, ``batch``, ``nodes``).
    """
    U = int(model.num_actions)
    K = int(config.batch)
    k = min(K, int(config.simulations)) if config.simulations is not None else K
    depth = int(config.max_depth)
    nodes = 1 + k * U
    item = torch_itemsize(model.dtype)
    belief = 0
    for f, (S, dense) in enumerate(zip(model.sizes, model.dense)):
        belief += int(S) * item if dense else int((model.D[f] > 0).sum()) * (item + 8)
    per_node = 9 * 8 + 1 + 16 * U + belief
    array = (depth + 2) * k * U * 8
    out = {"noise": 3 * array, "noise_array": array, "tree": nodes * per_node, "depth": depth, "batch": k,
           "nodes": nodes, "per_node": per_node, "outcomes": 0}
    if getattr(config, "search", "paper") == "sophisticated":  # the root's U edges, from the model's D
        from .search_base import outcome_space

        sp = outcome_space(model, model.initial_belief())
        out.update(outcomes=sp["bytes"] * U, outcome_count=sp["outcomes"], outcome_width=sp["width"])
    return out


def torch_itemsize(dtype: Any) -> int:
    import torch

    return torch.empty((), dtype=dtype).element_size()


def check_search_budget(model: Any, config: Any, budget: Optional[int] = None) -> dict[str, int]:
    """Raise ``ValueError`` naming the sizes when the first iteration of a search (:func:`search_memory`)
    cannot fit: its noise in :data:`SEARCH_MEMORY_BUDGET` (or the tree's budget where larger), its tree and
    one edge's outcome enumeration in the tree's budget (``budget``, default ``TORCHACT_SEARCH_MEMORY`` or
    :func:`torchact.search_base.search_memory_budget`'s default); returns the estimate.

    The depth ``d_max = ceil(ln eps / ln delta)`` grows without bound as delta -> 1 (delta = 0.999999999 gives
    d_max ~ 9e8), the batch K scales the noise and the first iteration: each is checked here, before the
    search allocates, so a bad flag is an error message instead of a MemoryError minutes later. The
    simulation budget is not: the tree grows with use and stops the search at its budget.
    """
    budget = _budget_from_env() if budget is None else int(budget)
    noise_budget = max(budget, SEARCH_MEMORY_BUDGET)
    try:
        est = search_memory(model, config)
    except OverflowError:  # d_max beyond an int
        raise ValueError(f"delta={config.delta}, epsilon={config.epsilon}: the depth limit ceil(ln eps / ln delta) "
                         f"is too large to represent; lower --delta or raise --epsilon") from None
    gib = lambda b: f"{b / 2**30:.3g} GiB"  # noqa: E731
    if est["noise"] > noise_budget:
        raise ValueError(f"the search would draw {gib(est['noise_array'])} of selection noise per iteration "
                         f"([d_max + 2, K, U] float64 with depth limit d_max={est['depth']} from delta={config.delta}, "
                         f"epsilon={config.epsilon}; batch K={est['batch']}; U={model.num_actions} actions), "
                         f"{gib(est['noise'])} at its peak, more than the budget of {gib(noise_budget)}; lower --delta, "
                         f"raise --epsilon or lower --batch (or raise the budget with TORCHACT_SEARCH_MEMORY=8G)")
    if est["tree"] > budget:
        raise ValueError(f"the search's first iteration would hold {est['nodes']} nodes of {est['per_node']} bytes "
                         f"({gib(est['tree'])}; 1 + batch K={est['batch']} x U={model.num_actions}), more "
                         f"than the tree's budget of {gib(budget)}; lower --batch (or raise the budget with "
                         f"TORCHACT_SEARCH_MEMORY=8G)")
    if est["outcomes"] > budget:
        raise ValueError(f"the sophisticated search would enumerate up to {est['outcome_count']} outcomes x "
                         f"{est['outcome_width']} belief entries per edge for the root's {model.num_actions} edges "
                         f"({gib(est['outcomes'])}), more than the search's memory budget of {gib(budget)}; use "
                         f"--search paper (no outcome branching), or raise the budget with TORCHACT_SEARCH_MEMORY=8G")
    return est
