"""Planner registry for the runner (``--planner NAME``): each entry builds a Planner from a problem.

A builder takes ``(problem, config, evaluator)`` and returns an object with ``plan(belief, generator=...)``.
Planners defined in other modules are imported lazily through ``_LAZY`` (name -> module).

**Progress.** A planner whose ``plan`` also takes ``progress=callback`` (called with the number of new
simulations as the search goes; the runner's progress bar) declares it, at registration
(``@register_planner(NAME, progress=True)``) or as a class attribute ``reports_progress = True``
(:class:`ProgressPlanner`); the runner passes ``progress`` to those only (:func:`reports_progress`).

**What it reads.** A planner that reads only some of the search settings names them at registration
(``reads=("simulations", "seconds", ...)``, :class:`~torchact.search_base.SearchConfig` field names), so that the
runner refuses a flag it would ignore (:func:`torchact.config.check_planner_reads`); ``None`` (the default, and
every plugin that says nothing): the whole config.
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable, ClassVar, Optional, Protocol, runtime_checkable

from .search import ActPlanner
from .search_base import SearchConfig

__all__ = ["register_planner", "make_planner", "planner_names", "reports_progress", "planner_reads", "ProgressPlanner"]

_REGISTRY: dict[str, Callable] = {}
#: planners registered with ``progress=True``
_PROGRESS: set[str] = set()
#: the search settings a planner reads, where it declared them (module docstring, "What it reads")
_READS: dict[str, frozenset] = {}
#: planners that live in their own module, imported on first use
_LAZY: dict[str, str] = {"uct": "torchact.uct", "uct-discounted": "torchact.uct", "pomcp": "torchact.pomcp",
                       "pomcp-particles": "torchact.pomcp"}


@runtime_checkable
class ProgressPlanner(Protocol):
    """A planner that reports progress: ``plan(belief, *, generator=None, progress=None)`` calls
    ``progress(n)`` with the simulations done since the last call."""

    reports_progress: ClassVar[bool]

    def plan(self, belief: Any, *, generator: Any = None, progress: Optional[Callable[[int], None]] = None) -> Any:
        ...


def register_planner(name: str, *, progress: bool = False, reads: Optional[tuple[str, ...]] = None):
    """Decorator: register ``builder(problem, config, evaluator) -> planner`` under ``name``; ``progress``:
    the planner's ``plan`` takes ``progress=``; ``reads``: the :class:`SearchConfig` fields it reads, where it
    reads only some (module docstring)."""
    if reads is not None:
        unknown = sorted(set(reads) - {f.name for f in dataclasses.fields(SearchConfig)})
        if unknown:
            raise ValueError(f"register_planner({name!r}): reads names no SearchConfig field: {unknown}")

    def deco(builder: Callable) -> Callable:
        _REGISTRY[name] = builder
        (_PROGRESS.add if progress else _PROGRESS.discard)(name)
        if reads is None:
            _READS.pop(name, None)
        else:
            _READS[name] = frozenset(reads)
        return builder
    return deco


def planner_reads(name: str) -> Optional[frozenset]:
    """The :class:`SearchConfig` fields planner ``name`` reads, or ``None``: all of them (it declared none)."""
    _import(name)
    return _READS.get(name)


def reports_progress(name: str, planner: Any = None) -> bool:
    """Whether planner ``name`` (built: ``planner``) takes ``progress=``: its class attribute
    ``reports_progress`` where it has one, else what it was registered with."""
    declared = getattr(type(planner), "reports_progress", None) if planner is not None else None
    if declared is not None:
        return bool(declared)
    _import(name)
    return name in _PROGRESS


def _import(name: str) -> None:
    """Import the module of a lazily registered planner (its registration runs then)."""
    if name not in _REGISTRY and name in _LAZY:
        importlib.import_module(_LAZY[name])


def planner_names() -> list[str]:
    return sorted(set(_REGISTRY) | set(_LAZY))


def make_planner(name: str, problem, config: SearchConfig, evaluator=None):
    """Build planner ``name`` for ``problem`` (raises ``ValueError`` naming the known planners)."""
    _import(name)
    if name not in _REGISTRY:
        raise ValueError(f"unknown planner {name!r}; known planners: {', '.join(planner_names())}")
    return _REGISTRY[name](problem, config, evaluator)


@register_planner("act", progress=True)
def _act(problem, config: SearchConfig, evaluator=None):
    """Active Inference Tree Search (Algorithm 1), with the problem's heuristic prior if it has one."""
    return ActPlanner(problem.model, config, evaluator=evaluator, prior=problem.prior)


@register_planner("fe", progress=True,
                  reads=tuple(f.name for f in dataclasses.fields(SearchConfig) if f.name != "kappa"))
def _fe(problem, config: SearchConfig, evaluator=None):
    """The paper's "FE" variant: AcT without the exploration prior E (kappa_p = 0)."""
    return ActPlanner(problem.model, dataclasses.replace(config, kappa=0.0), evaluator=evaluator,
                      prior=problem.prior)
