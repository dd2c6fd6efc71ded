"""Planner registry for the runner (``--planner NAME``): each entry builds a Planner from a problem.

A builder takes ``(problem, config, evaluator)`` and returns an object with ``plan(belief, generator=...)``.
Planners defined in other modules are imported lazily through ``_LAZY`` (name -> module).
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Callable

from .search import ActPlanner, SearchConfig

__all__ = ["register_planner", "make_planner", "planner_names"]

_REGISTRY: dict[str, Callable] = {}
#: planners that live in their own module, imported on first use
_LAZY: dict[str, str] = {"uct": "torchact.uct", "uct-discounted": "torchact.uct", "pomcp": "torchact.pomcp"}


def register_planner(name: str):
    def deco(builder: Callable) -> Callable:
        _REGISTRY[name] = builder
        return builder
    return deco


def planner_names() -> list[str]:
    return sorted(set(_REGISTRY) | set(_LAZY))


def make_planner(name: str, problem, config: SearchConfig, evaluator=None):
    """Build planner ``name`` for ``problem`` (raises ``ValueError`` naming the known planners)."""
    if name not in _REGISTRY and name in _LAZY:
        importlib.import_module(_LAZY[name])
    if name not in _REGISTRY:
        raise ValueError(f"unknown planner {name!r}; known planners: {', '.join(planner_names())}")
    return _REGISTRY[name](problem, config, evaluator)


@register_planner("act")
def _act(problem, config: SearchConfig, evaluator=None):
    """Active Inference Tree Search (Algorithm 1), with the problem's heuristic prior if it has one."""
    return ActPlanner(problem.model, config, evaluator=evaluator, prior=problem.prior)


@register_planner("fe")
def _fe(problem, config: SearchConfig, evaluator=None):
    """The paper's "FE" variant: AcT without the exploration prior E (kappa_p = 0)."""
    return ActPlanner(problem.model, dataclasses.replace(config, kappa=0.0), evaluator=evaluator,
                      prior=problem.prior)
