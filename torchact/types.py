"""Plug-in contracts: evaluators, heuristic priors, environments and planners (STYLE habit 4).

Every contract is a :class:`typing.Protocol`, so any object (or function) with the right call shape
plugs in; the search never branches on the concrete type.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional, Protocol, Sequence, runtime_checkable

import torch

from .model import Belief, GenerativeModel

__all__ = ["Evaluator", "HeuristicPrior", "Environment", "StepResult", "Planner", "Observation"]

#: One outcome index per modality of the agent's model; ``None`` where the modality is not observed.
Observation = Sequence[Optional[int]]


@runtime_checkable
class Evaluator(Protocol):
    """EVAL of Algorithm 1: scores newly expanded nodes, all of them in one call.

    Args:
        model: the generative model.
        parent: beliefs of the new nodes' parents, batch ``[M]``.
        actions: ``[M]`` int64, the action that led from each parent to its new node.
        child: beliefs of the new nodes, batch ``[M]``.
        depth: ``[M]`` int64, each new node's depth ``tau`` (the root has depth 0).
    Returns:
        ``[M]`` float64: ``G(v_tau)``, undiscounted (the search applies ``delta^tau``); lower is better.
    """

    def __call__(self, model: GenerativeModel, parent: Belief, actions: torch.Tensor, child: Belief,
                 depth: torch.Tensor) -> torch.Tensor: ...


class HeuristicPrior(Protocol):
    """A domain heuristic as a prior over actions at a node: ``ln E_h(u | x)``, ``[B, U]`` (DESIGN §4).

    It is added to the selection logits and orders expansion (unused actions are drawn in proportion to
    ``E_h``). ``-inf`` forbids an action at that node.
    """

    def __call__(self, model: GenerativeModel, belief: Belief) -> torch.Tensor: ...


@dataclass
class StepResult:
    """What :meth:`Environment.step` returns: the next observation, the reward, whether the episode ended."""

    observation: Observation
    reward: float
    done: bool
    info: dict = field(default_factory=dict)


class Environment(Protocol):
    """The generative process (the world the agent acts in).

    ``reset(seed)`` starts an episode and returns the first observation, ``step(action)`` applies an
    action index of the agent's model. Observations are per-modality outcome indices of the agent's model.
    ``info()`` returns problem keys recorded with every episode (e.g. the T-maze's true context).
    """

    discount: float

    def reset(self, seed: int) -> Observation: ...

    def step(self, action: int) -> StepResult: ...

    def info(self) -> dict[str, Any]: ...


class Planner(Protocol):
    """Anything that maps a belief to an action: ``plan(belief, generator=...)`` returns an object with
    ``.action`` (int), ``.policy`` (``[U]`` distribution over root actions) and ``.stats`` (a dict).

    A planner that keeps a belief of its own (e.g. POMCP's particle filter, ``--planner pomcp-particles``)
    says so with ``own_belief = True`` and has ``reset(seed, belief)`` and ``observe(action, observation)``: the agent loop calls ``reset`` at the
    start of an episode with the first belief (after the first observation), then ``observe(action,
    observation)`` after every step; ``plan`` still receives the exact belief, which such a planner may ignore."""

    def plan(self, belief: Belief, *, generator: torch.Generator) -> Any: ...
