"""Problem registry: ``problems.make(name, **kw)`` builds a :class:`Problem` (environment + agent model).

Each problem module registers a factory with :func:`register`; modules in this package are imported on
first use, so adding a problem is adding a file. A factory's keyword arguments are its options; the CLI
offers them as ``--name`` flags (see :class:`Option`).
"""
from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import inspect
import os
import pkgutil
import sys
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from torchact.reward import RewardHook, RewardModel

__all__ = ["Problem", "Option", "register", "make", "names", "spec", "ProblemSpec", "UnknownProblem",
           "load_problem_module", "load_entry_points", "ENTRY_POINT_GROUP", "MODULES_ENV"]

#: Installed distributions add problems through entry points of this group (the value names a module
#: whose ``@register`` calls run when it is imported, e.g. ``mybandit = "mypkg.mybandit"``).
ENTRY_POINT_GROUP = "torchact.problems"
#: Files loaded by :func:`load_problem_module`, ``os.pathsep``-separated; worker processes (``--workers``)
#: inherit it and load the same files, so their registries hold the same problems.
MODULES_ENV = "TORCHACT_PROBLEM_MODULES"


@dataclass
class Problem:
    """A ready problem: the generative process, the agent's model and the settings the paper uses.

    env: the environment (``reset(seed)``, ``step(action)``, ``info()``, ``discount``).
    model: the agent's :class:`~torchact.model.GenerativeModel`.
    defaults: search settings for this problem (e.g. ``{"delta": 0.9, "simulations": 100}``) that the
        runner uses where the user gives none: :class:`~torchact.search.SearchConfig` fields, checked when the
        problem is made (an unknown key or a bad value is an error, never dropped).
    max_steps: episode length cap.
    prior: optional heuristic log-prior over actions (``HeuristicPrior``).
    params: the options the problem was built with (recorded with results).
    reward: the environment's reward, for reward-driven planners (POMCP): a
        :class:`~torchact.reward.RewardModel` (``R(s, a)`` as ``[U, S]``, and/or per modality a list of
        outcome rewards), or a function of nothing that builds one when a planner asks. ``None``: the
        problem gives none (POMCP then plans for the preferences ``ln C``).
    belief: the belief this problem prefers when ``--belief`` is not given (``"joint"`` or ``"mean-field"``),
        or ``None`` for the rule of :func:`torchact.joint.choose_belief` (joint for several factors with at
        most 10^5 joint states). RockSample says mean-field: there it is exact (module docstring there).
    """

    name: str
    env: Any
    model: Any
    defaults: dict = field(default_factory=dict)
    max_steps: int = 100
    prior: Optional[Callable] = None
    params: dict = field(default_factory=dict)
    reward: Optional[RewardHook] = None
    belief: Optional[str] = None

    def __post_init__(self):
        from torchact.search_base import SearchConfig

        if self.reward is not None and not (isinstance(self.reward, RewardModel) or callable(self.reward)):
            raise TypeError(f"problem {self.name!r}: reward must be a torchact.reward.RewardModel or a function "
                            f"of nothing returning one, got {type(self.reward).__name__}")

        if self.belief not in (None, "joint", "mean-field"):
            raise TypeError(f"problem {self.name!r}: belief must be 'joint', 'mean-field' or None, got {self.belief!r}")
        bad = sorted(set(self.defaults) - set(SearchConfig.__dataclass_fields__))
        if bad:
            raise TypeError(f"problem {self.name!r}: defaults {bad} are not search settings (SearchConfig fields: "
                            f"{', '.join(SearchConfig.__dataclass_fields__)})")
        SearchConfig(**self.defaults)  # a bad value is this problem's error, named by SearchConfig


@dataclass(frozen=True)
class Option:
    """A problem option offered on the CLI as ``--{name}`` (underscores become dashes)."""

    name: str
    type: Callable
    default: Any
    help: str
    choices: Optional[tuple] = None


@dataclass(frozen=True)
class ProblemSpec:
    name: str
    factory: Callable[..., Problem]
    options: tuple[Option, ...]
    summary: str
    origin: str = ""  # where it was registered from (an entry point, a --problem-module file, a module)


class UnknownProblem(KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return self.args[0]


_REGISTRY: dict[str, ProblemSpec] = {}
_LOADED = False
#: what is being imported now (the innermost last), so a registration can say where it came from
_LOADING: list[str] = []


def _origin(factory: Callable) -> str:
    where = _LOADING[-1] if _LOADING else f"module {factory.__module__!r}"
    try:
        path = inspect.getsourcefile(factory)
    except TypeError:
        path = None
    return f"{where} ({path})" if path and path not in where else where


def register(name: str, *, options: tuple[Option, ...] = (), summary: str = ""):
    """Decorator: register ``factory(**options) -> Problem`` under ``name``."""

    def deco(factory: Callable[..., Problem]) -> Callable[..., Problem]:
        origin = _origin(factory)
        if name in _REGISTRY and _REGISTRY[name].factory is not factory:
            raise ValueError(f"problem {name!r} is registered twice: first by {_REGISTRY[name].origin}, then by "
                             f"{origin}; load only one of them, or rename one")
        doc = (factory.__doc__ or "").strip().splitlines()
        _REGISTRY[name] = ProblemSpec(name, factory, tuple(options), summary or (doc[0] if doc else ""), origin)
        return factory

    return deco


def _load() -> None:
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    for mod in pkgutil.iter_modules(__path__):
        if not mod.name.startswith("_"):
            importlib.import_module(f"{__name__}.{mod.name}")
    _load_plugins()


def _load_plugins() -> None:
    """The problems from outside the package: entry points, then the files named in :data:`MODULES_ENV`."""
    load_entry_points()
    for path in filter(None, os.environ.get(MODULES_ENV, "").split(os.pathsep)):
        load_problem_module(path)


def load_entry_points(group: str = ENTRY_POINT_GROUP) -> list[str]:
    """Import every installed entry point of ``group`` (their ``@register`` calls add problems).

    Returns the entry points' names. A distribution declares one in its ``pyproject.toml``::

        [project.entry-points."torchact.problems"]
        mybandit = "mybandit"

    An entry point that fails to import raises ``ImportError`` naming it and its distribution.
    """
    done = []
    for ep in importlib.metadata.entry_points(group=group):
        dist = getattr(getattr(ep, "dist", None), "name", "?")
        _LOADING.append(f"entry point {ep.name!r} = {ep.value!r} of distribution {dist!r}")
        try:
            ep.load()
        except Exception as e:
            raise ImportError(f"problem plugin {ep.name!r} = {ep.value!r} (entry point group {group!r}, "
                              f"distribution {dist!r}) failed to import: {type(e).__name__}: {e}") from e
        finally:
            _LOADING.pop()
        done.append(ep.name)
    return done


def load_problem_module(path: str) -> Any:
    """Import the Python file ``path``; its ``@register`` calls add problems (``--problem-module FILE.py``).

    Loading the same file again does nothing (the module is kept in ``sys.modules`` under the file's stem,
    so ``import stem`` elsewhere gives the same module). The file is added to :data:`MODULES_ENV`, which
    worker processes inherit. Raises ``FileNotFoundError`` / ``ImportError`` with the path, and
    ``ValueError`` when the file registers no problem.
    """
    full = os.path.realpath(os.fspath(path))
    if os.path.isdir(full):
        raise ImportError(f"problem module {path!r} is a directory; give the Python file (FILE.py)")
    if not os.path.isfile(full):
        raise FileNotFoundError(f"problem module {path!r}: no such file")
    if not full.endswith(".py"):
        raise ImportError(f"problem module {path!r}: expected a Python file (FILE.py)")
    for mod in list(sys.modules.values()):
        f = getattr(mod, "__file__", None)
        if f and os.path.realpath(f) == full:
            _remember(full)
            return mod
    stem = os.path.splitext(os.path.basename(full))[0]
    name = stem if stem.isidentifier() and stem not in sys.modules else f"_torchact_problem_{abs(hash(full))}"
    before = set(_REGISTRY)
    spec_ = importlib.util.spec_from_file_location(name, full)
    mod = importlib.util.module_from_spec(spec_)
    sys.modules[name] = mod
    _LOADING.append(f"--problem-module {full}")
    try:
        spec_.loader.exec_module(mod)
    except Exception as e:
        del sys.modules[name]
        raise ImportError(f"problem module {path!r} failed to import: {type(e).__name__}: {e}") from e
    finally:
        _LOADING.pop()
    if not set(_REGISTRY) - before:
        raise ValueError(f"problem module {path!r} registers no problem: decorate a factory with "
                         f"@problems.register(NAME) (see docs/tutorial.md)")
    _remember(full)
    return mod


def _remember(full: str) -> None:
    have = [p for p in os.environ.get(MODULES_ENV, "").split(os.pathsep) if p]
    if full not in have:
        os.environ[MODULES_ENV] = os.pathsep.join(have + [full])


def names() -> list[str]:
    """Registered problem names."""
    _load()
    return sorted(_REGISTRY)


def spec(name: str) -> ProblemSpec:
    """The registered :class:`ProblemSpec` for ``name`` (raises :class:`UnknownProblem`)."""
    _load()
    if name not in _REGISTRY:
        raise UnknownProblem(f"unknown problem {name!r}; known problems: {', '.join(names())}")
    return _REGISTRY[name]


def _check_type(problem: str, o: Option, v: Any) -> None:
    """An option's value must be of its declared type (an int where a float is declared is fine; ``None``
    where the default is ``None``): ``TypeError`` naming the option, never a deep traceback later."""
    if v is None and o.default is None or o.type not in (int, float, bool, str):
        return
    ok = isinstance(v, o.type) and not (o.type is int and isinstance(v, bool))
    if o.type is float and isinstance(v, int) and not isinstance(v, bool):
        ok = True
    if not ok:
        raise TypeError(f"problem {problem!r}: option {o.name} must be of type {o.type.__name__}, got {v!r}")


def make(name: str, **kw) -> Problem:
    """Build problem ``name`` with options ``kw`` (unknown options are an error naming the known ones)."""
    s = spec(name)
    known = {o.name for o in s.options}
    bad = sorted(set(kw) - known)
    if bad:
        raise TypeError(f"problem {name!r} has no option(s) {bad}; its options are {sorted(known)}")
    args = {o.name: o.default for o in s.options}
    args.update(kw)
    for o in s.options:
        _check_type(name, o, args[o.name])
    prob = s.factory(**args)
    if not isinstance(prob, Problem):  # e.g. a plugin factory that forgot its return
        raise TypeError(f"problem {name!r}: its factory ({s.origin}) returned {type(prob).__name__}, "
                        f"not a problems.Problem")
    prob.params = {**args, **prob.params}
    return prob
