"""Selection logits and the root policy, shared by both searches (and by the Fig. 9 branch probabilities).

One module owns the two formulas of the search that pick actions (after mctx's ``action_selection``):

* **selection** (Algorithm 1, VARIATIONALINFERENCE; eq. 5, second line): at a fully expanded node a walker
  samples ``u' ~ softmax(kappa * ln E(v') - gamma * G(v') + ln E_h(u') + ln E_model(u'))``, where
  ``E(v') = sqrt(2 ln N(v) / N(v'))`` normalised over the children (the paper's exploration prior),
  ``ln E_h`` a domain heuristic (DESIGN §4) and ``E_model`` the model's prior over actions (eq. 2's ``E``).
  The paper's search puts the path-integrated ``G(v')`` there, the sophisticated search ``Q(b, u')``.
* **root policy**: ``softmax(-gamma * value)`` over the root's expanded actions (``root_action="efe"``), or
  the visit distribution (``"visits"``); greedy takes the best, lower value then lower index on ties.

The selection works on numpy arrays (zero-copy views of the tree), since per-op overhead of tiny torch ops
dominates there; a torch tensor in gives a torch tensor out.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch

from .model import LN_FLOOR, safe_log

__all__ = ["exploration_log_prior", "selection_logits", "root_policy", "choose", "ln_action_prior"]


def exploration_log_prior(child_visits, mask=None):
    """``ln E(v')`` with ``E(v') = sqrt(2 ln N(v) / N(v'))`` normalised over the children: ``[n, U]``.

    Normalising over the children cancels the parent's ``2 ln N(v)``, so
    ``ln E(v') = -1/2 ln N(v') - logsumexp_children(-1/2 ln N(v'))``. This closed form equals the literal
    one wherever that is defined (N(v) > 1) and stays finite where it is not. ``mask`` ``[n, U]`` marks
    the children that exist (others are left out of the normalisation).
    """
    if isinstance(child_visits, torch.Tensor):
        m = None if mask is None else mask.numpy()
        return torch.from_numpy(exploration_log_prior(child_visits.numpy(), m))
    a = -0.5 * np.log(child_visits)
    if mask is not None:
        a = np.where(mask, a, -np.inf)
    amax = a.max(-1, keepdims=True)
    with np.errstate(invalid="ignore"):  # a row without children is all -inf (NaN here, masked by callers)
        return a - amax - np.log(np.exp(a - amax).sum(-1, keepdims=True))


def selection_logits(value: np.ndarray, child_visits: np.ndarray, has: np.ndarray, ln_heuristic: np.ndarray, *,
                     kappa: float, gamma: float, ln_E: Optional[np.ndarray] = None) -> np.ndarray:
    """The selection logits ``[n, U]`` of eq. (5), second line (``-inf`` where no child exists).

    value: ``[n, U]`` the children's ``G`` (paper) or ``Q`` (sophisticated), lower is better;
    child_visits: ``[n, U]`` ``N(v')`` (1 where no child exists); has: ``[n, U]`` bool, the child exists;
    ln_heuristic: ``[n, U]`` ``ln E_h`` (0 without a heuristic); ln_E: ``[U]`` ``ln E`` of the model or ``None``.
    """
    logits = -gamma * value + ln_heuristic                                    # -gamma G(v') [+ ln E_h]
    if kappa:
        logits = logits + kappa * exploration_log_prior(child_visits, has)  # + kappa ln E(v')
    if ln_E is not None:
        logits = logits + ln_E                                            # + ln E (eq. 2's policy prior)
    return np.where(has, logits, -np.inf)


def root_policy(value: torch.Tensor, visits: torch.Tensor, *, rule: str, gamma: float,
                per_visit: bool = False) -> torch.Tensor:
    """The distribution over root actions ``[U]`` (0 for unexpanded actions, whose ``value`` is NaN).

    ``rule="efe"``: ``softmax(-gamma * value)`` (the paper's literal "distribution of control states inferred
    at the root"); ``"visits"``: ``N(child) / sum N``. With ``per_visit``, ``value`` is a sum over the
    child's visits (the paper's ``G_sum``) and the logits are ``-gamma * value / visits``, in that order of
    operations, so the paper's seeded records stay bit-identical.
    """
    ok = ~torch.isnan(value)
    p = torch.zeros(value.shape[0], dtype=torch.float64)
    if not ok.any():
        return p
    if rule == "visits":
        n = visits[ok]
        p[ok] = n / n.sum()
    else:
        logits = -gamma * value[ok] / visits[ok] if per_visit else -gamma * value[ok]
        p[ok] = torch.softmax(logits, 0)
    return p


def choose(policy: torch.Tensor, value: torch.Tensor, greedy: bool, generator: torch.Generator, *,
           tol: float = 0.0) -> int:
    """Sample an action from ``policy`` or, greedy, take its most probable one; ties (common for visit
    counts) go to the lower ``value`` (within a relative ``tol``; the paper's search uses exact equality),
    then to the lower index."""
    if not greedy:
        return int(torch.multinomial(policy, 1, generator=generator))
    best = policy.max()
    cand = (policy >= best - 1e-12).nonzero().flatten()
    if cand.numel() > 1:
        g = value[cand]
        cand = cand[g <= g.min() + tol * max(1.0, abs(float(g.min())))]
    return int(cand[0])


def ln_action_prior(model) -> Optional[np.ndarray]:
    """``ln E`` of the model's prior over actions ``[U]`` as a numpy array (``None`` when the model has none)."""
    if model.E is None:
        return None
    return safe_log(model.E.to(torch.float64).numpy(), LN_FLOOR, -math.inf)
