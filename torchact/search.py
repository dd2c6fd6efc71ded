"""The front door of the AcT searches: :func:`search` runs one decision with the search that
``config.search`` names, and :class:`ActPlanner` wraps it as a planner.

* ``"paper"``: Algorithm 1 (:mod:`torchact.paper_search`): selection, expansion, evaluation and path
  integration of the running mean of ``delta^tau G`` over a tree of predicted beliefs.
* ``"sophisticated"``: the AND-OR tree over beliefs of :mod:`torchact.sophisticated`, which branches on
  outcomes and backs up expected free energy exactly (DESIGN §5c).

Both are built from the same stages (selection logits and the root policy in
:mod:`torchact.action_selection`, ``propagate`` and the evaluator for expansion and evaluation), share the
pieces in :mod:`torchact.search_base` and return the same :class:`SearchResult`. This module sits above both
(neither imports it) and re-exports the shared names, so ``from torchact.search import SearchConfig`` and
the other imports that predate the split keep working.
"""
from __future__ import annotations

from typing import Any, Callable, Optional

import torch

from .action_selection import exploration_log_prior, root_policy
from .evaluators import ExactEFE
from .model import Belief, GenerativeModel
from .paper_search import search_paper
from .search_base import (SEARCHES, TWO_THREADS_FROM_BATCH, SearchConfig, SearchResult, SearchStats, check_root,
                          default_threads, expansion_actions, max_depth)
from .sophisticated import search_sophisticated
from .types import Evaluator, HeuristicPrior

__all__ = ["SearchConfig", "SearchResult", "SearchStats", "search", "default_threads", "ActPlanner", "max_depth",
           "exploration_log_prior", "root_policy", "SEARCHES", "check_root", "expansion_actions",
           "TWO_THREADS_FROM_BATCH", "search_paper", "search_sophisticated"]

#: the search of each ``SearchConfig.search`` value
_SEARCH_OF = {"paper": search_paper, "sophisticated": search_sophisticated}


def search(model: GenerativeModel, root: Belief, *, config: SearchConfig, generator: torch.Generator,
           evaluator: Optional[Evaluator] = None, prior: Optional[HeuristicPrior] = None,
           progress: Optional[Callable[[int], None]] = None,
           on_iteration: Optional[Callable[[Any], None]] = None, previous: Optional[tuple] = None) -> SearchResult:
    """Run AcT from ``root`` (a batch of one belief) and choose an action.

    Args:
        model: the agent's generative model.
        root: the current belief ``x_t`` (batch 1).
        config: hyperparameters (``config.search`` picks the paper's search or the sophisticated one).
        generator: the source of every random draw (the same seed gives the same tree, bit for bit).
        evaluator: leaf evaluator (default :class:`ExactEFE`).
        prior: optional heuristic log-prior over actions (DESIGN §4).
        progress: optional callback receiving the number of new simulations after each iteration.
        on_iteration: optional callback receiving the tree after each iteration (with ``K = 1`` and
            ``expand="one"``: after each simulation), e.g. to record Fig. 9's raster in linear time.
        previous: sophisticated search only: ``(tree, action)`` of the last decision, whose child that holds
            ``root`` becomes the root (``SearchConfig.reuse``; :class:`ActPlanner` keeps it).
    Returns:
        :class:`SearchResult` with the action, the root policy ``[U]``, the root values ``q`` ``[U]``, the
        tree and ``stats`` (simulations, evaluations, iterations, seconds, max_depth, tree_nodes, ...).
    """
    extra = {}
    if previous is not None:
        if config.search != "sophisticated":
            raise ValueError("a previous tree (reuse) is for the sophisticated search only")
        extra["previous"] = previous
    return _SEARCH_OF[config.search](model, root, config=config, generator=generator, evaluator=evaluator,
                                     prior=prior, progress=progress, on_iteration=on_iteration, **extra)


class ActPlanner:
    """AcT as a :class:`~torchact.types.Planner`: a model, a config, an evaluator and an optional prior.

    With the sophisticated search and ``config.reuse``, the planner keeps the last decision's tree: it takes
    the agent loop's ``reset`` / ``observe`` hooks (``own_belief``), drops the tree at each episode's start
    and hands ``(tree, action)`` to the next :func:`search`, which starts from the child that holds the
    agent's posterior (the belief ``plan`` receives stays the agent's, exactly)."""

    def __init__(self, model: GenerativeModel, config: SearchConfig, *, evaluator: Optional[Evaluator] = None,
                 prior: Optional[HeuristicPrior] = None):
        self.model = model
        self.config = config
        self.evaluator = evaluator if evaluator is not None else ExactEFE()
        self.prior = prior
        self._last: Optional[tuple] = None

    @property
    def own_belief(self) -> bool:
        """True when the planner keeps its tree between decisions (it then wants the loop's hooks)."""
        return self.config.search == "sophisticated" and self.config.reuse

    def reset(self, seed: int, belief: Belief) -> None:
        """A new episode: no tree to reuse."""
        self._last = None

    def observe(self, action: int, observation: Any) -> None:
        """The action taken (the tree's child is found by its belief, so the observation is not needed)."""
        if self._last is not None:
            self._last = (self._last[0], int(action))

    def plan(self, belief: Belief, *, generator: torch.Generator,
             progress: Optional[Callable[[int], None]] = None,
             on_iteration: Optional[Callable[[Any], None]] = None) -> SearchResult:
        res = search(self.model, belief, config=self.config, generator=generator, evaluator=self.evaluator,
                     prior=self.prior, progress=progress, on_iteration=on_iteration,
                     previous=self._last if self.own_belief else None)
        if self.own_belief:
            self._last = (res.tree, res.action)
        return res

    def __repr__(self) -> str:
        return f"ActPlanner({self.config}, evaluator={self.evaluator!r})"
