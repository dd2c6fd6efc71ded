"""Leaf values that see past the tree: default-policy rollouts for the sophisticated search's unexpanded
leaves (``SearchConfig(leaf="rollout")``, CLI ``--leaf rollout``; DESIGN §5c-5d, docs/sophisticated.md).

A leaf at depth ``d`` stands for the ``d_max - d`` steps left to the horizon. The rollout value runs a
default policy from the leaf's belief for ``L = min(rollout_depth, d_max - d)`` steps and sums the
one-step EFE of eq. (8)-(9) along the way, then charges the last step's ``G1`` for each step left after it:

    V(b) = sum_{j < L} delta^j G1(b_j, a_j)  +  delta^L G1(b_{L-1}, a_{L-1}) sum_{i < d_max - d - L} delta^i

so that every leaf, like every absorbing belief (``absorbing="continue"``: its cheapest ``G1`` repeated to
the horizon), stands for the whole horizon and all values share one scale (DESIGN §5d). With
``rollout_depth`` at least ``d_max`` the tail is empty: the rollout runs to the horizon. On a belief on
absorbing states the default policy goes on acting there, which costs what the tree's continuation value
charges whenever every action has the same ``G1`` there (RockSample's exit, the T-maze's arms).

* **the default policy**: the heuristic prior's preferred actions (those at the row's largest log-prior),
  one of them uniformly at random; without a prior, uniform over every action.
* **the belief it walks** (``rollout``): ``"predicted"``: ``b_{j+1} = B(a_j) b_j`` (no observation, as the
  paper's tree holds beliefs); ``"sampled"``: ``b_{j+1}`` is the posterior after an outcome drawn from
  ``P(o | b_j, a_j)`` (:func:`torchact.efe.outcome_branches`), which is drawing a state from the leaf's
  belief and the readings from the model: the posterior after each reading is the belief over that state.

Batched: one call per iteration over every new leaf, ``L`` steps of one ``propagate``, one evaluator call,
one prior call and (sampled) one ``outcome_branches`` over all rows; no per-node Python object. Seeded:
the action choices and the outcome draws come from the search's generator.

**A fused walk** (issue 22): a model may carry ``model.rollout_walker``, a callable
``(belief, prior, evaluator, rollout) -> walker or None`` that a problem sets when it can step the default
policy and ``G1`` on a smaller state than the belief (RockSample: the rover's cell and the rock marginals,
:class:`problems.rocksample.RockSampleRollout`). A walker has ``step(depth, generator) -> G1 [n]`` (draw the
default policy's action with :func:`pick`, evaluate, advance) and ``select(keep) -> walker``; it must give
this module's generic walk's values (a test holds them to 1e-12) and draw the same random numbers, so a
seeded search takes the same decisions either way. A walker may instead offer ``walk_all(steps, delta,
generator) -> (value, last)``: every row's whole rollout in one call (``steps [n]`` steps for row ``n``,
``value = sum_j delta^j G1_j``, ``last`` its final ``G1``), drawing the same random numbers in the same order
(RockSample's compiled walk, :mod:`problems.rocksample_kernel`). ``None`` (another evaluator, prior or ``rollout``) keeps
the generic walk.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from .efe import outcome_branches, propagate
from .model import Belief, GenerativeModel
from .search_base import checked_prior, checked_values
from .types import Evaluator, HeuristicPrior

__all__ = ["ROLLOUTS", "rollout_values", "default_actions", "pick"]

#: the beliefs a rollout walks (``SearchConfig.rollout``)
ROLLOUTS = ("predicted", "sampled")


def pick(preferred: Optional[torch.Tensor], n: int, U: int, generator: torch.Generator) -> torch.Tensor:
    """One action per row ``[n]``, uniformly among the row's ``preferred`` ones (bool ``[n, U]``; ``None``:
    all): one ``torch.rand(n, U)`` draw from ``generator`` (the draw every walk makes per step)."""
    u = torch.rand(n, U, generator=generator, dtype=torch.float64)
    if preferred is not None:
        u = torch.where(preferred, u, torch.full_like(u, -1.0))
    return u.argmax(1)


def default_actions(model: GenerativeModel, belief: Belief, prior: Optional[HeuristicPrior],
                    generator: torch.Generator) -> torch.Tensor:
    """The default policy's action ``[n]``: uniformly among the prior's preferred actions (its row maximum),
    or among all actions without a prior."""
    preferred = None
    if prior is not None:
        lp = checked_prior(prior, model, belief)
        preferred = lp >= lp.max(1, keepdim=True).values - 1e-12
    return pick(preferred, belief.batch, model.num_actions, generator)


class _BeliefWalk:
    """The generic walk: the default policy on the belief itself (module docstring)."""

    def __init__(self, model: GenerativeModel, evaluator: Evaluator, prior: Optional[HeuristicPrior], belief: Belief,
                 rollout: str, threshold: float):
        self.model, self.evaluator, self.prior, self.b = model, evaluator, prior, belief
        self.rollout, self.threshold = rollout, threshold

    def select(self, keep: torch.Tensor) -> "_BeliefWalk":
        self.b = self.b.select(keep)
        return self

    def step(self, depth: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        model, b = self.model, self.b
        a = default_actions(model, b, self.prior, generator)
        x = propagate(model, b, a)
        g = checked_values(self.evaluator, self.evaluator(model, b, a, x, depth + 1), b.batch)
        if self.rollout == "predicted":
            self.b = x
        else:
            ob = outcome_branches(model, x, a, self.threshold)
            self.b = ob.posterior.select(_sample_outcomes(ob.prob, ob.row, ob.count, generator))
        return g


def _sample_outcomes(prob: torch.Tensor, row: torch.Tensor, count: torch.Tensor, generator: torch.Generator
                     ) -> torch.Tensor:
    """One child per row, drawn with probability ``prob`` within the row's contiguous group: ``[n]`` indices."""
    n = count.numel()
    start = torch.cumsum(count, 0) - count
    cum = torch.cumsum(prob, 0)
    before = torch.where(start > 0, cum[(start - 1).clamp_min(0)], torch.zeros_like(cum[:n]))
    within = cum - before[row]                                      # cumulative P within each row
    draw = torch.rand(n, generator=generator, dtype=prob.dtype) * within[start + count - 1]
    below = torch.zeros(n, dtype=torch.long).index_add_(0, row, (within <= draw[row]).long())
    return start + torch.minimum(below, count - 1)


def rollout_values(model: GenerativeModel, evaluator: Evaluator, prior: Optional[HeuristicPrior], belief: Belief,
                   depth: torch.Tensor, *, dmax: int, delta: float, rollout_depth: Optional[int], rollout: str,
                   generator: torch.Generator, threshold: float = 1e-3, fused: bool = True
                   ) -> tuple[torch.Tensor, int]:
    """The rollout value ``V(b)`` ``[n]`` of each leaf belief (module docstring) at depth ``depth`` ``[n]``,
    and the number of one-step evaluations it took. ``fused``: use the model's ``rollout_walker`` where it
    offers one (module docstring); ``False`` always walks the belief."""
    if rollout not in ROLLOUTS:
        raise ValueError(f"rollout must be one of {ROLLOUTS}, got {rollout!r}")
    n = belief.batch
    left = (dmax - depth).clamp_min(0)                                    # steps to the horizon [n]
    L = left.clamp_max(dmax if rollout_depth is None else rollout_depth)  # steps rolled out [n]
    value = torch.zeros(n, dtype=torch.float64)
    last = torch.zeros(n, dtype=torch.float64)
    rows = torch.arange(n)
    hook = getattr(model, "rollout_walker", None) if fused and n else None
    walk = hook(belief, prior, evaluator, rollout) if hook is not None else None
    if walk is None:
        walk = _BeliefWalk(model, evaluator, prior, belief, rollout, threshold)
    d = depth
    evaluations = 0
    if hasattr(walk, "walk_all"):                                         # a walker that runs every step at once
        value, last = walk.walk_all(L, delta, generator)
        evaluations = int(L.sum())
    else:
        for j in range(int(L.max()) if n else 0):
            live = L[rows] > j
            if not bool(live.all()):                                      # rows whose rollout has ended
                keep = live.nonzero().flatten()
                rows, walk, d = rows[keep], walk.select(keep), d[keep]
            if not rows.numel():
                break
            g = walk.step(d, generator)
            evaluations += rows.numel()
            value[rows] += delta ** j * g
            last[rows] = g
            d = d + 1
    # the steps left after the rollout: its last G1 for each (the tail weight sum_{i < left - L} delta^i)
    tail = left - L
    if bool((tail > 0).any()):
        dl = torch.tensor(delta, dtype=torch.float64)
        w = (1 - dl ** tail.to(torch.float64)) / (1 - dl)
        value += dl ** L.to(torch.float64) * last * w
    return value, evaluations
