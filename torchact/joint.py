"""Exact joint beliefs as a model transformation: one factor over the product of a model's factors.

The model's beliefs are one marginal per factor (a mean-field posterior, eq. 4). Where a factor's transition
depends on another factor (the key-and-door problem: whether the agent holds the key depends on where the
key is), perception with eq. (5) per factor loses the correlation: after a failed pick-up the belief that
the key is here does not drop to 0. :func:`joint_model` rewrites the model with **one** factor whose states
are the joint states ``(s_1, ..., s_F)`` in C order (last factor fastest, the order of
:attr:`GenerativeModel.num_states` and of a :class:`~torchact.reward.RewardModel`'s ``sa``), with

    B(s' | s, u)   = prod_f B_f(s'_f | s_parents(f), u)      (eq. 2, the factorised transition, multiplied out)
    A_m(o | s, u)  = A_m(o | s_parents(m), u)                 (the same likelihood, re-indexed)
    D(s)           = prod_f D_f(s_f)

so a belief over it is the exact posterior of the factorised model, and perception (eq. 5 on one factor
is exact Bayes) and both searches run on it unchanged. Preferences, pre-action modalities, labels and
``E`` are carried; a joint state is absorbing when any of its factors' states is (the factorised model's
``is_terminal`` asks whether some factor lies on its absorbing states; on the joint this becomes "the
belief lies on the union", a deviation only for a belief split across two factors' absorbing sets, see
docs/tutorial.md). :meth:`JointModel.marginals` maps a joint belief back to per-factor marginals for display.

:func:`choose_belief` is the run layer's rule (``--belief joint|mean-field``): joint by default when the
model has more than one factor and at most :data:`JOINT_LIMIT` joint states.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch

from .model import Belief, Factor, GenerativeModel, ModelError, Modality, Transition

__all__ = ["JointModel", "joint_model", "joint_belief", "choose_belief", "JOINT_LIMIT", "BELIEFS"]

#: The largest joint state space that ``--belief`` (unset) turns into one factor (issue 25).
JOINT_LIMIT = 10 ** 5
#: The values of ``--belief``.
BELIEFS = ("joint", "mean-field")
#: Joint states get labels ``"a|b|c"`` up to this many states (beyond, none: a picture could not show them).
LABEL_LIMIT = 4096


class JointModel(GenerativeModel):
    """A :class:`GenerativeModel` with one factor over the product of ``parts``' factors (:func:`joint_model`).

    parts: the factorised model it was built from; :meth:`marginals` gives each original factor's marginal.
    """

    parts: GenerativeModel

    def marginals(self, belief: Belief) -> list[torch.Tensor]:
        """Each original factor's marginal ``[B, S_f]`` of a joint belief (for display and tests)."""
        sizes = self.parts.sizes
        full = belief.dense(self.sizes)[0].reshape(belief.batch, *sizes)
        F = len(sizes)
        return [full.sum(dim=tuple(d + 1 for d in range(F) if d != f)) if F > 1 else full for f in range(F)]


def _states(sizes: Sequence[int]) -> torch.Tensor:
    """``[N, F]``: every joint state's per-factor values, C order."""
    grids = torch.meshgrid(*[torch.arange(int(s)) for s in sizes], indexing="ij")
    return torch.stack([g.reshape(-1) for g in grids], 1)


def _parent_index(states: torch.Tensor, parents: Sequence[int], sizes: Sequence[int]) -> torch.Tensor:
    """``[N]``: the joint parent value (C order over ``parents``) of every joint state."""
    p = torch.zeros(states.shape[0], dtype=torch.long)
    for f, s in zip(parents, sizes):
        p = p * int(s) + states[:, f]
    return p


def _table(index: torch.Tensor, prob: torch.Tensor, child: int, N: int, U: int) -> tuple[object, bool]:
    """A constructor table from per-joint-state ELL entries ``[U', N, R]``: an index map when every column has
    one entry of probability 1, else a torch sparse ``[U', child, N]`` (``[child, N]`` when ``U' = 1``)."""
    if index.shape[-1] == 1 and bool((prob == 1).all()):
        ix = index[..., 0]
        return (ix if ix.shape[0] == U else ix[0]), True
    Up, _, R = index.shape
    keep = prob > 0
    us = torch.arange(Up).view(Up, 1, 1).expand(Up, N, R)[keep]
    cols = torch.arange(N).view(1, N, 1).expand(Up, N, R)[keep]
    ind = torch.stack([us, index[keep], cols]) if Up > 1 else torch.stack([index[keep], cols])
    shape = (Up, child, N) if Up > 1 else (child, N)
    return torch.sparse_coo_tensor(ind, prob[keep], shape, check_invariants=True).coalesce(), False


def joint_model(model: GenerativeModel, *, limit: Optional[int] = JOINT_LIMIT) -> JointModel:
    """``model`` rewritten over its joint state space (module docstring); ``limit``: refuse a larger one."""
    if isinstance(model, JointModel):
        return model
    sizes, F, U, N = model.sizes, len(model.sizes), model.num_actions, model.num_states
    if limit is not None and N > limit:
        raise ModelError(f"--belief joint: {model.name}'s joint state space has {N:,} states (factors "
                         f"{' x '.join(map(str, sizes))}), above the limit {limit:,}; use --belief mean-field")
    states = _states(sizes)                                                     # [N, F]
    # B: the product of the factors' next-state entries (each factor's ELL columns gathered at its parents)
    idx = torch.zeros(1, N, 1, dtype=torch.long)
    prob = torch.ones(1, N, 1, dtype=model.dtype)
    stride = [int(np.prod(sizes[f + 1:])) for f in range(F)]
    for f, cond in enumerate(model.B):                                          # eq. (2): prod_f B_f
        p = _parent_index(states, cond.parents, cond.sizes)
        fi, fp = cond.table.index[:, p], cond.table.prob[:, p]                  # [U'_f, N, R_f]
        if fi.shape[0] != idx.shape[0]:
            Up = max(fi.shape[0], idx.shape[0])
            fi, fp = fi.expand(Up, -1, -1), fp.expand(Up, -1, -1)
            idx, prob = idx.expand(Up, -1, -1), prob.expand(Up, -1, -1)
        idx = (idx.unsqueeze(-1) + fi.unsqueeze(-2) * stride[f]).flatten(-2)
        prob = (prob.unsqueeze(-1) * fp.unsqueeze(-2)).flatten(-2)
    table, det = _table(idx, prob, N, N, U)
    labels = None
    if N <= LABEL_LIMIT:
        names = [f.labels or [str(s) for s in range(f.size)] for f in model.factors]
        labels = ["|".join(names[f][int(v)] for f, v in enumerate(row)) for row in states.tolist()]
    mods = []
    for m, cond in zip(model.modalities, model.A):                              # A_m re-indexed
        p = _parent_index(states, cond.parents, cond.sizes)
        t, mdet = _table(cond.table.index[:, p], cond.table.prob[:, p], m.size, N, U)
        mods.append(Modality(m.name, m.size, t, (0,), C=m.C, pre_action=m.pre_action, deterministic=mdet,
                             labels=m.labels))
    D = model.D[0]
    for d in model.D[1:]:
        D = (D.unsqueeze(-1) * d.unsqueeze(0)).flatten()
    absorbing = torch.zeros(N, dtype=torch.bool)
    for f, mask in enumerate(model.absorbing):
        if mask is not None:
            absorbing |= mask[states[:, f]]
    jm = JointModel(factors=[Factor("+".join(f.name for f in model.factors), N, labels)], actions=model.actions,
                    transitions=[Transition(0, table, deterministic=det)], modalities=mods, D=[D], E=model.E,
                    absorbing=[absorbing], dtype=model.dtype,
                    name=model.name)
    jm.parts = model
    return jm


def joint_belief(model: JointModel, belief: Belief) -> Belief:
    """A factorised belief of ``model.parts`` as a belief of the joint model (the product of its marginals)."""
    dense = belief.dense(model.parts.sizes)
    x = dense[0]
    for d in dense[1:]:
        x = (x.unsqueeze(-1) * d.unsqueeze(1)).flatten(1)
    return model.belief_from_dense([x])


def choose_belief(model: GenerativeModel, belief: Optional[str], *, prefer: Optional[str] = None) -> str:
    """The belief a run uses: ``belief`` (``--belief``) when given, else ``prefer`` (the problem's choice,
    e.g. RockSample's mean-field, exact there), else joint for a model of several factors with at most
    :data:`JOINT_LIMIT` joint states, else mean-field. A one-factor model gets ``"mean-field"`` whatever is
    asked: its one marginal is already the exact belief, and nothing is transformed."""
    if belief is not None and belief not in BELIEFS:
        raise ValueError(f"--belief {belief!r}: expected one of {', '.join(BELIEFS)}")
    if len(model.sizes) == 1:
        return "mean-field"
    if belief is not None:
        return belief
    if prefer is not None:
        return choose_belief(model, prefer)
    return "joint" if model.num_states <= JOINT_LIMIT else "mean-field"
