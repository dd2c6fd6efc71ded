"""Flags -> :class:`~torchact.config.RunConfig`: the command line of ``python -m torchact.run``.

The parser is generated from the declarations on :class:`~torchact.config.RunConfig` and
:class:`~torchact.config.SearchOptions` (:func:`~torchact.config.flag`) and from the problem's
:class:`problems.Option` list, so each flag and its default is written once, there. Switches come in pairs
(``--greedy/--no-greedy``). Other tools reuse the same declarations:

- :func:`add_search_flags` / :func:`add_problem_flags` add the search flags (all, or some) and a problem's
  option flags to any ``argparse`` parser; :func:`search_options` / :func:`problem_options` read them back,
  and :func:`search_config` resolves the :class:`~torchact.search.SearchConfig` against a problem's defaults.
- :func:`parse_args` is the runner's whole argv -> config path: ``--pomdp FILE`` shorthand, ``--config
  FILE.toml`` (flags override it), the demo, and :meth:`RunConfig.check`.
"""
from __future__ import annotations

import argparse
import dataclasses
from typing import Any, Iterable, Mapping, Optional, Sequence

import problems as problem_registry

from .config import (DEFAULT_PROBLEM, GROUPS, ConfigKey, RunConfig, SearchOptions, config_keys, file_problem,
                     file_problem_module, file_values, load_config_file)

__all__ = ["UsageError", "RunParser", "build_parser", "parse_args", "add_search_flags", "add_problem_flags",
           "search_options", "problem_options", "search_config", "config_from_args", "config_from_argv"]


class UsageError(Exception):
    """A command-line error, raised (instead of exiting) by parsers made with ``raise_errors=True``."""


class RunParser(argparse.ArgumentParser):
    """An ArgumentParser that can raise :class:`UsageError` instead of exiting (used by the sweep)."""

    raise_errors = False

    def error(self, message: str):  # type: ignore[override]
        if self.raise_errors:
            raise UsageError(message)
        super().error(message)


def _add(group, ck: ConfigKey) -> None:
    """Add the flag of one config key to ``group`` (a parser or an argument group)."""
    f = ck.flag
    if f.flag is None:
        group.add_argument(ck.dest, nargs="?", default=ck.default, help=f.help)
        return
    help = f.help
    if "{planners}" in help:
        from .planners import planner_names

        help = help.replace("{planners}", ", ".join(planner_names()))
    if ck.where == "problem":
        help = f"{help} (default {ck.default})"
    if f.switch:
        group.add_argument(f.flag, dest=ck.dest, action=argparse.BooleanOptionalAction, default=ck.default,
                           help=help)
    else:
        group.add_argument(f.flag, dest=ck.dest, type=f.type, default=ck.default, choices=f.choices,
                           metavar=f.metavar, help=help)


def build_parser(problem: Optional[str] = DEFAULT_PROBLEM) -> RunParser:
    """The runner's parser, with ``problem``'s own options in a group of their own."""
    p = RunParser(allow_abbrev=False,
        prog="python -m torchact.run",
        description="Plan with Active Inference Tree Search (AcT) and act in a problem for some episodes.",
        epilog=f"problems: {', '.join(problem_registry.names())}. Problem options are listed with "
               f"'python -m torchact.run PROBLEM --help'. '--pomdp FILE' runs a Cassandra .pomdp file "
               f"(shorthand for 'pomdp --file FILE').")
    groups = {g: p.add_argument_group(title) for g, title in GROUPS.items()}
    for ck in config_keys(problem).values():
        if ck.where == "problem":
            if "problem" not in groups:
                groups["problem"] = p.add_argument_group(f"{problem} options")
            _add(groups["problem"], ck)
        elif ck.flag.flag is None:
            _add(p, ck)
        else:
            _add(groups[ck.flag.group], ck)
    return p


# ---------------------------------------------------------------------------------------------------
# the declarations, for other tools' parsers (train/, benchmarks/)
# ---------------------------------------------------------------------------------------------------
def add_search_flags(parser: argparse.ArgumentParser, keys: Optional[Iterable[str]] = None,
                     title: str = GROUPS["search"]) -> None:
    """Add the search flags (``--sims``, ``--delta``, ...; only ``keys``, e.g. ``("sims", "delta")``, when
    given) to ``parser``, declared as the runner declares them; read them with :func:`search_options`."""
    all_keys = {k: ck for k, ck in config_keys(None).items() if ck.where == "search"}
    want = list(all_keys) if keys is None else [k.replace("-", "_") for k in keys]
    bad = [k for k in want if k not in all_keys]
    if bad:
        raise ValueError(f"not search flags: {bad}; the search flags are {sorted(all_keys)}")
    g = parser.add_argument_group(title)
    for k in want:
        _add(g, all_keys[k])


def add_problem_flags(parser: argparse.ArgumentParser, problem: str) -> None:
    """Add ``problem``'s options (``--name``, dest ``p_name``) to ``parser``; nothing for an unknown problem.
    Read them with :func:`problem_options`."""
    keys = [ck for ck in config_keys(problem).values() if ck.where == "problem"]
    if keys:
        g = parser.add_argument_group(f"{problem} options")
        for ck in keys:
            _add(g, ck)


def search_options(args: argparse.Namespace) -> SearchOptions:
    """The :class:`SearchOptions` of parsed flags (search flags the parser does not have count as not given)."""
    keys = [ck for ck in config_keys(None).values() if ck.where == "search"]
    return SearchOptions(**{ck.field: getattr(args, ck.dest, None) for ck in keys})


def problem_options(args: argparse.Namespace) -> dict[str, Any]:
    """The problem options of parsed flags (the ``p_NAME`` destinations), by name."""
    return {k[2:]: v for k, v in vars(args).items() if k.startswith("p_")}


def search_config(args: argparse.Namespace, defaults: Mapping[str, Any]) -> Any:
    """The :class:`~torchact.search.SearchConfig` of parsed flags: the flags, then ``defaults`` (the
    problem's), then the library's."""
    return search_options(args).resolve(defaults)


def config_from_args(args: argparse.Namespace, *, demo: bool = False) -> RunConfig:
    """The :class:`RunConfig` of a namespace parsed by :func:`build_parser` (not checked: see
    :meth:`RunConfig.check`)."""
    run = {ck.field: getattr(args, ck.dest) for ck in config_keys(None).values() if ck.where == "run"}
    search = search_options(args)
    if demo:  # the embedded default: a greedy T-maze agent, so the epistemic detour is visible
        search = dataclasses.replace(search, greedy=True)
        run["episodes"] = 4
    return RunConfig(**run, problem_options=problem_options(args), search=search, demo=demo)


# ---------------------------------------------------------------------------------------------------
# argv -> config
# ---------------------------------------------------------------------------------------------------
def _pre_parse(argv: Sequence[str]) -> argparse.Namespace:
    """The problem name, --config and --problem-module from argv, ignoring everything else (errors are left
    to the full parse). ``problem`` is None where argv names none (so a config file's ``problem`` counts)."""
    pre = build_parser(None)
    pre.set_defaults(problem=None)
    pre.raise_errors = True
    try:
        known, _ = pre.parse_known_args([a for a in argv if a not in ("-h", "--help")])
    except UsageError:
        known = argparse.Namespace(problem=None, config=None, problem_module=None)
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


def _load_problem_module(path: Optional[str], raise_errors: bool, where: str = "--problem-module") -> None:
    """``--problem-module FILE.py`` (or a config file's ``problem-module`` key): import the file before the
    problem name is resolved, so its ``@register`` problems are known here and in ``NAME --help`` (worker
    processes: ``workers.build``)."""
    if path is None:
        return
    try:
        problem_registry.load_problem_module(path)
    except (OSError, ImportError, ValueError) as e:
        parser = build_parser(None)
        parser.raise_errors = raise_errors
        parser.error(f"{where}: {e}")


def parse_args(argv: Sequence[str], *, raise_errors: bool = False,
               demo: Optional[bool] = None) -> tuple[RunParser, RunConfig]:
    """Parse ``argv`` (with ``--config FILE`` read first; the command line overrides it) into a checked
    :class:`RunConfig`; returns the parser too (for errors found later). A config file that cannot be used
    raises :class:`~torchact.config.ConfigError`. ``demo``: whether this is the demo (default: no arguments).

    A config file's ``problem`` and ``problem-module`` keys work as the positional problem and
    ``--problem-module`` do: the module is imported first (the flag's, else the file's; a relative path is
    relative to the current directory, as the flag's), then the problem is the command line's, else the
    file's, else the default, and the file's keys are checked against that problem's options."""
    argv = _pomdp_shorthand(list(argv))
    known = _pre_parse(argv)
    cfg, source = {}, None
    if known.config:
        source = known.config
        cfg = load_config_file(known.config)  # ConfigError: the caller reports it
    module = getattr(known, "problem_module", None)
    file_module = file_problem_module(cfg, source) if cfg else None
    if module is not None:
        _load_problem_module(module, raise_errors)
    _load_problem_module(file_module, raise_errors, f"{source}: problem-module")
    name = known.problem if known.problem and known.problem in problem_registry.names() else None
    if name is None:
        name = file_problem(cfg, source) if cfg else DEFAULT_PROBLEM
    parser = build_parser(name)
    parser.raise_errors = raise_errors
    if cfg:
        keys = config_keys(name)
        parser.set_defaults(**{keys[k].dest: v for k, v in file_values(cfg, source, name).items()})
    args = parser.parse_args(argv)
    config = config_from_args(args, demo=not argv if demo is None else demo)
    try:
        config.check()
    except ValueError as e:
        parser.error(str(e))
    return parser, config


def config_from_argv(argv: Sequence[str], *, raise_errors: bool = False, demo: Optional[bool] = None) -> RunConfig:
    """The config of ``python -m torchact.run ARGV`` (``--config FILE`` read first; flags override it).
    Bad flags exit with status 2 (``raise_errors=True``: raise :class:`UsageError`). ``demo``: whether no
    arguments mean the demo (default yes; a sweep's base flags say no). (Was ``RunConfig.from_flags``, which
    made ``config`` import ``flags`` back.)"""
    return parse_args(argv, raise_errors=raise_errors, demo=demo)[1]
