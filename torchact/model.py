"""The generative model: factors, modalities, A/B/C/D/E (paper eq. 2, DESIGN §2).

Every conditional distribution of the model (a factor's transition ``B_f`` or a modality's likelihood
``A_m``) is stored in one format, an *ELL table* (a padded column-sparse layout, as in ELLPACK):

    index[u, p, r]  int64   the r-th child value (next state of f, or outcome of m) reachable from the
                            joint parent value ``p`` under action ``u``
    prob[u, p, r]   float   its probability (0 for padding)

``p`` enumerates the joint values of the conditional's parent factors in C order (last parent fastest),
``u`` has size ``U`` (the model's actions) or 1 (action-independent), and ``R`` is the largest number of
non-zero entries in any column.  A deterministic transition has ``R = 1`` (an index map: a gather, not a
matrix product, DESIGN §7); a dense 16-outcome likelihood has ``R <= 16``; RockSample(11,11)'s 247,809-state
transition is 247,809 x 1.  The same gather/scatter code thus serves dense toy models and sparse large ones.

Beliefs (:class:`Belief`) hold one marginal per factor (a mean-field posterior, eq. 4); a factor is
stored *dense* (``[B, S_f]``) when small and *sparse* (padded ``(index, value)`` pairs ``[B, K]``) when
large, so that a node of RockSample(11,11) keeps at most 2^11 numbers instead of 247,809.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Union

import numpy as np
import torch

__all__ = [
    "Belief",
    "ELLTable",
    "Factor",
    "Modality",
    "Transition",
    "GenerativeModel",
    "ModelError",
    "Cond",
    "TransitionGroup",
    "safe_log",
    "LN_FLOOR",
    "LN_FLOOR_OUTCOME",
    "LN_IMPOSSIBLE",
    "DENSE_FACTOR_LIMIT",
    "MAX_ABS_C",
]

#: Factors with more states than this are stored sparse at the tree's nodes.
DENSE_FACTOR_LIMIT = 4096
#: Tolerance on ``sum = 1`` for every probability column.
PROB_TOL = 1e-4
#: Largest |C| (a utility, in nats) accepted: ``ln C = log_softmax(C)`` and ``-gamma G`` stay finite in
#: float32 and float64 (C = 1e308 overflows the softmax; beyond ~50 nats the softmax is one-hot anyway).
MAX_ABS_C = 1e6

TensorLike = Union[torch.Tensor, np.ndarray, Sequence]


class ModelError(ValueError):
    """A generative model (or a belief) is malformed; the message names the tensor, index and fault."""


# --------------------------------------------------------------------------------------------------
# Logarithms of probabilities: the one place where ln 0 is floored
# --------------------------------------------------------------------------------------------------
#: Floor inside ``ln o`` of the EFE's risk term, so that ``0 ln 0 = 0`` (DESIGN §3; eq. 8).
LN_FLOOR_OUTCOME = 1e-16
#: Floor of ``ln p`` where ``p`` is a probability that may underflow (perception, priors, uniform draws).
LN_FLOOR = 1e-300
#: ``ln`` of an impossible event in perception: ``exp`` gives exactly 0 and ``0 * LN_IMPOSSIBLE`` stays finite.
LN_IMPOSSIBLE = -1e30


def safe_log(x, floor: float, impossible: Optional[float] = None):
    """``ln max(x, floor)`` for a torch tensor or a numpy array; with ``impossible``, entries ``x <= 0`` get
    ``impossible`` instead (e.g. :data:`LN_IMPOSSIBLE`, or ``-inf``). Every floored logarithm of the model
    and the searches goes through here (the floors that the seeded records depend on are unchanged)."""
    if isinstance(x, torch.Tensor):
        ln = torch.log(x.clamp_min(floor))
        return ln if impossible is None else torch.where(x > 0, ln, torch.full_like(x, impossible))
    with np.errstate(divide="ignore"):
        ln = np.log(np.maximum(x, floor))
    return ln if impossible is None else np.where(x > 0, ln, impossible)


# --------------------------------------------------------------------------------------------------
# Beliefs
# --------------------------------------------------------------------------------------------------
@dataclass
class Belief:
    """A batch of factorised beliefs, one marginal per hidden-state factor.

    For factor ``f``: ``val[f]`` is ``[B, S_f]`` when ``idx[f] is None`` (dense), else ``val[f]`` and
    ``idx[f]`` are ``[B, K_f]`` (sparse: state ``idx[f][b, k]`` has probability ``val[f][b, k]``; padding
    entries carry value 0 and any index).
    """

    val: list[torch.Tensor]
    idx: list[Optional[torch.Tensor]]

    @property
    def batch(self) -> int:
        return self.val[0].shape[0]

    def dense(self, sizes: Sequence[int]) -> list[torch.Tensor]:
        """Each factor's marginal as a dense ``[B, S_f]`` tensor."""
        out = []
        for f, (v, i) in enumerate(zip(self.val, self.idx)):
            if i is None:
                out.append(v)
            else:
                d = torch.zeros(v.shape[0], sizes[f], dtype=v.dtype)
                d.scatter_add_(1, i, v)
                out.append(d)
        return out

    def select(self, rows: torch.Tensor) -> "Belief":
        """The beliefs at the given batch rows."""
        return Belief([v[rows] for v in self.val], [None if i is None else i[rows] for i in self.idx])


# --------------------------------------------------------------------------------------------------
# Conditional tables
# --------------------------------------------------------------------------------------------------
@dataclass
class ELLTable:
    """A conditional distribution ``P(child | parents, u)`` in padded column-sparse form.

    index: ``[U', P, R]`` int64 child values; prob: ``[U', P, R]`` probabilities (``U'`` is 1 or U).
    """

    index: torch.Tensor
    prob: torch.Tensor
    child_size: int

    @property
    def action_dependent(self) -> bool:
        return self.index.shape[0] > 1

    def entropy(self) -> torch.Tensor:
        """``-sum_r p ln p`` per column, ``[U', P]``: the ambiguity vector ``H = -diag(A . ln A)`` of eq. (9)."""
        p = self.prob
        return -(p * torch.where(p > 0, p.log(), torch.zeros_like(p))).sum(-1)

    def likelihood(self, u: int, outcome: int) -> torch.Tensor:
        """``P(child = outcome | p, u)`` for every joint parent value ``p``: ``[P]``."""
        uu = u if self.action_dependent else 0
        return (self.prob[uu] * (self.index[uu] == outcome)).sum(-1)

    def to_dense(self) -> torch.Tensor:
        """``[U', child, P]`` dense copy (for tests, export and small models)."""
        Up, P, R = self.index.shape
        out = torch.zeros(Up, self.child_size, P, dtype=self.prob.dtype)
        cols = torch.arange(P).view(1, P, 1).expand(Up, P, R)
        us = torch.arange(Up).view(Up, 1, 1).expand(Up, P, R)
        out.index_put_((us.reshape(-1), self.index.reshape(-1), cols.reshape(-1)), self.prob.reshape(-1),
                       accumulate=True)
        return out

    def nbytes(self) -> int:
        return self.index.numel() * self.index.element_size() + self.prob.numel() * self.prob.element_size()


def _as_tensor(x: TensorLike, dtype: torch.dtype) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x if x.is_sparse else x.to(dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype)


def _unravel(p: int, sizes: Sequence[int]) -> tuple[int, ...]:
    return tuple(int(v) for v in np.unravel_index(p, tuple(sizes))) if sizes else ()


def build_table(what: str, table: TensorLike, child_size: int, parent_sizes: Sequence[int], n_actions: int,
                dtype: torch.dtype, *, deterministic: bool = False) -> ELLTable:
    """Validate a conditional and convert it to an :class:`ELLTable`.

    ``table`` is either a probability tensor of shape ``[child, *parents]`` (action-independent) or
    ``[U, child, *parents]`` (dense or torch-sparse COO), or, with ``deterministic=True``, an integer
    index map of shape ``[*parents]`` or ``[U, *parents]`` giving the single child value.
    ``what`` names the tensor in error messages (e.g. ``"B[location]"``).
    """
    parent_sizes = tuple(int(s) for s in parent_sizes)
    P = int(np.prod(parent_sizes)) if parent_sizes else 1
    if deterministic:
        t = torch.as_tensor(np.asarray(table) if not isinstance(table, torch.Tensor) else table)
        if t.is_floating_point():
            raise ModelError(f"{what}: a deterministic index map must hold integers, got {t.dtype}")
        t = t.long()
        if tuple(t.shape) == parent_sizes:
            t = t.unsqueeze(0)
        if tuple(t.shape) != (n_actions, *parent_sizes) and tuple(t.shape) != (1, *parent_sizes):
            raise ModelError(f"{what}: expected an index map of shape {parent_sizes} or "
                             f"{(n_actions, *parent_sizes)}, got {tuple(t.shape)}")
        bad = (t < 0) | (t >= child_size)
        if bad.any():
            at = tuple(int(v) for v in bad.nonzero()[0])
            raise ModelError(f"{what}: index map value {int(t[at])} at {at} is outside [0, {child_size})")
        index = t.reshape(t.shape[0], P, 1)
        return ELLTable(index, torch.ones(index.shape, dtype=dtype), child_size)

    t = _as_tensor(table, dtype)
    shape = tuple(t.shape)
    if shape == (child_size, *parent_sizes):
        t = t.unsqueeze(0)
    elif shape != (n_actions, child_size, *parent_sizes):
        raise ModelError(f"{what}: expected shape {(child_size, *parent_sizes)} or "
                         f"{(n_actions, child_size, *parent_sizes)} (actions, outcomes/next states, "
                         f"parent states), got {shape}")
    Up = t.shape[0]
    if t.is_sparse:
        t = t.coalesce()
        ind = t.indices()  # [1 + 1 + nparents, nnz]
        vals = t.values().to(dtype)
        if not torch.isfinite(vals).all():
            k = int((~torch.isfinite(vals)).nonzero()[0])
            raise ModelError(f"{what}: non-finite value {float(vals[k])} at index "
                             f"{tuple(int(v) for v in ind[:, k])}")
        if (vals < 0).any():
            k = int((vals < 0).nonzero()[0])
            raise ModelError(f"{what}: negative entry {float(vals[k])} at index "
                             f"{tuple(int(v) for v in ind[:, k])}")
        u, c = ind[0], ind[1]
        p = torch.zeros_like(u)
        for s, row in zip(parent_sizes, ind[2:]):
            p = p * s + row
        col = u * P + p
        order = torch.argsort(col, stable=True)
        col, c, vals = col[order], c[order], vals[order]
        counts = torch.bincount(col, minlength=Up * P)
        R = max(int(counts.max()), 1)
        start = torch.cumsum(counts, 0) - counts
        slot = torch.arange(col.numel()) - start[col]
        index = torch.zeros(Up * P, R, dtype=torch.long)
        prob = torch.zeros(Up * P, R, dtype=dtype)
        index[col, slot] = c
        prob[col, slot] = vals
        index, prob = index.view(Up, P, R), prob.view(Up, P, R)
    else:
        flat = t.reshape(Up, child_size, P)
        if not torch.isfinite(flat).all():
            at = tuple(int(v) for v in (~torch.isfinite(t)).nonzero()[0])
            raise ModelError(f"{what}: non-finite value {float(t[at])} (NaN or inf) at index {at}")
        if (flat < 0).any():
            at = tuple(int(v) for v in (t < 0).nonzero()[0])
            raise ModelError(f"{what}: negative entry {float(t[at])} at index {at}")
        cols = flat.transpose(1, 2)  # [U', P, child]
        R = max(int((cols > 0).sum(-1).max()), 1)
        prob, index = torch.topk(cols, R, dim=-1)
        index = torch.where(prob > 0, index, torch.zeros_like(index))
    sums = prob.sum(-1)
    bad = (sums - 1).abs() > PROB_TOL
    if bad.any():
        u, p = (int(v) for v in bad.nonzero()[0])
        au = f"action {u}, " if Up > 1 else ""
        raise ModelError(f"{what}: column for {au}parent state {_unravel(p, parent_sizes)} sums to "
                         f"{float(sums[u, p]):.6g}, expected 1 (tolerance {PROB_TOL})")
    prob = prob / sums.unsqueeze(-1)  # remove the residual rounding
    return ELLTable(index.contiguous(), prob.contiguous(), child_size)


# --------------------------------------------------------------------------------------------------
# Model parts
# --------------------------------------------------------------------------------------------------
@dataclass
class Factor:
    """A hidden-state factor: ``name``, ``size`` and optional state labels."""

    name: str
    size: int
    labels: Optional[list[str]] = None


@dataclass
class Transition:
    """``B_f``: the transition of factor ``factor`` given its ``parents`` (default: itself) and the action.

    ``table``: ``[U, S_f', *S_parents]`` or ``[S_f', *S_parents]`` probabilities (dense or torch sparse),
    or with ``deterministic=True`` an index map ``[U, *S_parents]``.
    """

    factor: int
    table: TensorLike
    parents: Optional[tuple[int, ...]] = None
    deterministic: bool = False


@dataclass
class Modality:
    """``A_m`` and ``C_m`` for one observation modality.

    table: ``[O_m, *S_parents]`` or ``[U, O_m, *S_parents]`` (action-dependent, as the paper does for
    RockSample), dense or torch sparse, or an index map with ``deterministic=True``.
    C: log-preferences over the ``O_m`` outcomes (utilities up to a constant); the model keeps
    ``ln C = log_softmax(C)`` (DESIGN §2). ``None`` means no preference (uniform).
    pre_action: the outcome depends on the state *before* the action (a POMDP reward ``R(s, u)``); the
    EFE then evaluates ``A_m`` on the parent's belief with the action that leads to the child.
    """

    name: str
    size: int
    table: TensorLike
    parents: tuple[int, ...] = (0,)
    C: Optional[TensorLike] = None
    pre_action: bool = False
    deterministic: bool = False
    labels: Optional[list[str]] = None


@dataclass
class Cond:
    """One conditional of a built model, as the planners read it: ``model.B[f]`` (a factor's transition)
    and ``model.A[m]`` (a modality's likelihood) are ``Cond`` objects.

    parents: the parent factors, in the order of the table's joint parent index (C order, last fastest);
    sizes: their sizes; table: the :class:`ELLTable` ``P(child | parents, u)``.
    """

    parents: tuple[int, ...]
    sizes: tuple[int, ...]
    table: ELLTable


#: the former private name of :class:`Cond` (kept so that existing imports keep working)
_Cond = Cond


@dataclass
class TransitionGroup:
    """Factors whose transitions are propagated as one stacked batch (see
    :attr:`GenerativeModel.transition_groups`): ``members`` (factor ids), and for a group of more than one
    factor the members' tables stacked along the action axis, ``index``/``prob`` ``[G * U', P, R]``
    (``None`` for a factor alone)."""

    members: list
    index: Optional[torch.Tensor] = None
    prob: Optional[torch.Tensor] = None


class GenerativeModel:
    """A discrete POMDP generative model for active inference (eq. 1-2).

    Args:
        factors: hidden-state factors (an unfactorised model has one).
        actions: names of the control states ``U`` (one action set for the whole model).
        transitions: one :class:`Transition` per factor (``B``).
        modalities: the observation modalities (``A`` and ``C``).
        D: initial belief per factor, each ``[S_f]`` (normalised).
        E: optional prior over actions ``[U]`` (used as ``ln E`` by planners that want it).
        absorbing: per factor, an optional bool mask ``[S_f]`` of absorbing states; by default it is
            derived from B for factors whose transition depends only on themselves (a state is
            absorbing when every action keeps it there with probability 1). A *static* factor, whose B
            is the identity for every action (a context such as the tiger's side), is set aside: its
            states never change, so none of them is absorbing (else every belief would be terminal).
            A problem that means "absorbing" declares the mask.
        dtype: floating dtype of tables and beliefs.
        dense_limit: factors larger than this are held sparse in beliefs.
    """

    def __init__(self, *, factors: Sequence[Factor], actions: Sequence[str], transitions: Sequence[Transition],
                 modalities: Sequence[Modality], D: Sequence[TensorLike], E: Optional[TensorLike] = None,
                 absorbing: Optional[Sequence[Optional[TensorLike]]] = None, dtype: torch.dtype = torch.float64,
                 dense_limit: int = DENSE_FACTOR_LIMIT, name: str = "model"):
        self.name = name
        self.dtype = dtype
        self.factors = list(factors)
        self.actions = list(actions)
        self.modalities = list(modalities)
        if not self.factors:
            raise ModelError("a model needs at least one hidden-state factor")
        if not self.actions:
            raise ModelError("a model needs at least one action")
        self.sizes = tuple(int(f.size) for f in self.factors)
        F, U = len(self.sizes), len(self.actions)
        for f in self.factors:
            if int(f.size) < 1:
                raise ModelError(f"factor {f.name!r}: size must be >= 1, got {f.size}")
        self.dense = [s <= dense_limit for s in self.sizes]

        # B ---------------------------------------------------------------------------------------
        by_factor: dict[int, Transition] = {}
        for t in transitions:
            if not 0 <= t.factor < F:
                raise ModelError(f"transition for factor index {t.factor}: the model has {F} factors")
            if t.factor in by_factor:
                raise ModelError(f"B[{self.factors[t.factor].name}] is given twice")
            by_factor[t.factor] = t
        missing = [self.factors[f].name for f in range(F) if f not in by_factor]
        if missing:
            raise ModelError(f"no transition (B) given for factor(s) {missing}")
        self.B: list[Cond] = []
        for f in range(F):
            t = by_factor[f]
            parents = tuple(t.parents) if t.parents is not None else (f,)
            self._check_parents(f"B[{self.factors[f].name}]", parents)
            sizes = tuple(self.sizes[p] for p in parents)
            tab = build_table(f"B[{self.factors[f].name}]", t.table, self.sizes[f], sizes, U, dtype,
                              deterministic=t.deterministic)
            self.B.append(Cond(parents, sizes, tab))

        # A, C ------------------------------------------------------------------------------------
        if not self.modalities:
            raise ModelError("a model needs at least one observation modality")
        self.A: list[Cond] = []
        self.lnC: list[torch.Tensor] = []
        self.H: list[torch.Tensor] = []
        for m in self.modalities:
            parents = tuple(m.parents)
            self._check_parents(f"A[{m.name}]", parents)
            sizes = tuple(self.sizes[p] for p in parents)
            tab = build_table(f"A[{m.name}]", m.table, int(m.size), sizes, U, dtype, deterministic=m.deterministic)
            self.A.append(Cond(parents, sizes, tab))
            self.H.append(tab.entropy())  # eq. (9): H = -diag(A . ln A), [U', P]
            if m.C is None:
                c = torch.zeros(int(m.size), dtype=dtype)
            else:
                c = _as_tensor(m.C, dtype)
                if c.is_sparse:
                    c = c.to_dense()
                if tuple(c.shape) != (int(m.size),):
                    raise ModelError(f"C[{m.name}]: expected shape ({m.size},), got {tuple(c.shape)}")
                if torch.isnan(c).any():
                    raise ModelError(f"C[{m.name}]: NaN at index {int(torch.isnan(c).nonzero()[0])}")
                if not torch.isfinite(c).all():
                    i = int((~torch.isfinite(c)).nonzero()[0])
                    raise ModelError(f"C[{m.name}]: non-finite value {float(c[i])} at index {i}; preferences are "
                                     f"utilities in nats and must be finite (|C| <= {MAX_ABS_C:g})")
                if (c.abs() > MAX_ABS_C).any():
                    i = int(torch.argmax(c.abs()))
                    raise ModelError(f"C[{m.name}]: value {float(c[i]):g} at index {i} exceeds |C| <= {MAX_ABS_C:g} "
                                     f"nats; scale the preferences down (e.g. a smaller reward scale)")
            self.lnC.append(torch.log_softmax(c, 0))  # ln C, normalised per modality

        # D, E --------------------------------------------------------------------------------------
        if len(D) != F:
            raise ModelError(f"D: expected one initial belief per factor ({F}), got {len(D)}")
        self.D = [self._check_dist(f"D[{self.factors[f].name}]", _as_tensor(d, dtype), self.sizes[f])
                  for f, d in enumerate(D)]
        self.E = None if E is None else self._check_dist("E", _as_tensor(E, dtype), U)

        # absorbing states ----------------------------------------------------------------------------
        self.absorbing: list[Optional[torch.Tensor]] = []
        for f in range(F):
            given = None if absorbing is None else absorbing[f]
            if given is not None:
                mask = torch.as_tensor(np.asarray(given), dtype=torch.bool)
                if tuple(mask.shape) != (self.sizes[f],):
                    raise ModelError(f"absorbing[{self.factors[f].name}]: expected shape ({self.sizes[f]},), "
                                     f"got {tuple(mask.shape)}")
            elif self.B[f].parents == (f,):
                tab = self.B[f].table
                stay = (tab.index == torch.arange(self.sizes[f]).view(1, -1, 1)) & (tab.prob > 0)
                mask = ((tab.prob * stay).sum(-1) >= 1 - 1e-9).all(0)
                if bool(mask.all()):  # a static factor: nothing moves, so "staying" says nothing
                    mask = None
            else:
                mask = None
            self.absorbing.append(mask if mask is not None and bool(mask.any()) else None)
        self.derive_tables()

    # ------------------------------------------------------------------------------------------
    def derive_tables(self) -> None:
        """Build the tables the planners derive from A and B, once (called by the constructor; call it again
        after editing ``A``/``B`` in place):

        * ``transition_groups``: a list of :class:`TransitionGroup`. Dense factors of the same size whose
          transitions have parents of the same sizes and storage and tables of the same shape (e.g.
          RockSample's k rocks) are propagated together as one stacked batch (``torchact.efe.propagate``).
        * ``unambiguous``: per modality, whether ``H_m = 0`` everywhere (a deterministic ``A_m``, e.g. a
          position readout), so that its ambiguity term ``x . H_m`` of eq. (8) is exactly 0 and is skipped.
        * ``injective``: per factor, ``None``, or for a factor whose transition is a deterministic map of
          itself, a ``[U']`` bool tensor: under which actions the map sends distinct states to distinct
          states (a sparse belief then needs no coalescing after ``x' = B(u) x``).
        """
        groups: dict = {}
        for f, cond in enumerate(self.B):
            if self.dense[f]:
                key = (self.sizes[f], cond.sizes, tuple(self.dense[p] for p in cond.parents),
                       tuple(cond.table.index.shape))
            else:
                key = ("alone", f)
            groups.setdefault(key, []).append(f)
        self.transition_groups: list[TransitionGroup] = []
        for members in groups.values():
            if len(members) == 1:
                self.transition_groups.append(TransitionGroup(members))
            else:
                self.transition_groups.append(TransitionGroup(
                    members, torch.cat([self.B[f].table.index for f in members], 0),
                    torch.cat([self.B[f].table.prob for f in members], 0)))
        self.unambiguous: list[bool] = [bool((H == 0).all()) for H in self.H]
        self.injective: list[Optional[torch.Tensor]] = []
        for f, cond in enumerate(self.B):
            if self.dense[f] or cond.table.index.shape[-1] != 1 or cond.parents != (f,):
                self.injective.append(None)
                continue
            ix = cond.table.index[..., 0]
            self.injective.append(torch.tensor([torch.unique(row).numel() == row.numel() for row in ix]))

    # ------------------------------------------------------------------------------------------
    def _check_parents(self, what: str, parents: tuple[int, ...]) -> None:
        if not parents:
            raise ModelError(f"{what}: needs at least one parent factor")
        for p in parents:
            if not 0 <= p < len(self.sizes):
                raise ModelError(f"{what}: parent factor index {p} out of range (model has {len(self.sizes)})")
        if len(set(parents)) != len(parents):
            raise ModelError(f"{what}: repeated parent factor in {parents}")

    @staticmethod
    def _check_dist(what: str, d: torch.Tensor, size: int) -> torch.Tensor:
        if d.is_sparse:
            d = d.to_dense()
        if tuple(d.shape) != (size,):
            raise ModelError(f"{what}: expected shape ({size},), got {tuple(d.shape)}")
        if not torch.isfinite(d).all():
            raise ModelError(f"{what}: non-finite value at index {int((~torch.isfinite(d)).nonzero()[0])}")
        if (d < 0).any():
            raise ModelError(f"{what}: negative entry at index {int((d < 0).nonzero()[0])}")
        if abs(float(d.sum()) - 1) > PROB_TOL:
            raise ModelError(f"{what}: sums to {float(d.sum()):.6g}, expected 1 (tolerance {PROB_TOL})")
        return d / d.sum()

    # ------------------------------------------------------------------------------------------
    def is_static(self, f: int) -> bool:
        """Whether factor ``f``'s B is the identity for every action (its state never changes)."""
        c = self.B[f]
        if c.parents != (f,):
            return False
        tab = c.table
        stay = (tab.index == torch.arange(self.sizes[f]).view(1, -1, 1)) & (tab.prob > 0)
        return bool(((tab.prob * stay).sum(-1) >= 1 - 1e-9).all())

    def check_belief(self, belief: "Belief", what: str = "root belief") -> None:
        """Raise :class:`ModelError` unless ``belief`` is a batch of beliefs of this model.

        Checks, per factor (the message names the factor and the fault): the storage the model uses for
        it (dense ``[B, S_f]``, or sparse ``(index, value)`` pairs ``[B, K_f]`` for factors larger than
        ``dense_limit``, see :meth:`belief_from_dense`), the size, a floating dtype, finite non-negative
        values, indices in ``[0, S_f)``, and every row summing to 1 within :data:`PROB_TOL`. A batch
        of any size ``B >= 1`` is allowed; every factor must have the same batch.
        """
        if not isinstance(belief, Belief):
            raise ModelError(f"{what}: expected a torchact Belief (see GenerativeModel.belief_from_dense), got "
                             f"{type(belief).__name__}")
        F = len(self.sizes)
        if len(belief.val) != F or len(belief.idx) != F:
            raise ModelError(f"{what}: has {len(belief.val)} factor marginals, the model has {F} factors "
                             f"({', '.join(f.name for f in self.factors)})")
        batch = None
        for f, (v, i) in enumerate(zip(belief.val, belief.idx)):
            name, S = self.factors[f].name, self.sizes[f]
            where = f"{what}, factor {name!r}"
            if not isinstance(v, torch.Tensor) or v.dim() != 2:
                shape = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
                raise ModelError(f"{where}: expected a [batch, {S if i is None else 'K'}] tensor, got {shape}")
            if not v.is_floating_point():
                raise ModelError(f"{where}: probabilities must be floating point, got {v.dtype}")
            if v.dtype != self.dtype:
                raise ModelError(f"{where}: dtype {v.dtype}, the model's is {self.dtype}; convert it with "
                                 f".to({self.dtype}) (or build the model in {v.dtype})")
            if batch is None:
                batch = v.shape[0]
            if v.shape[0] != batch or v.shape[0] < 1:
                raise ModelError(f"{where}: batch {v.shape[0]}, the first factor's is {batch} (batch must be >= 1 "
                                 f"and the same for every factor)")
            if self.dense[f]:
                if i is not None:
                    raise ModelError(f"{where}: given sparse, but this model stores factor {name!r} (size {S}) "
                                     f"dense; use model.belief_from_dense")
                if v.shape[1] != S:
                    raise ModelError(f"{where}: size {v.shape[1]}, the factor has {S} states")
            else:
                if i is None:
                    raise ModelError(f"{where}: given dense, but this model stores factor {name!r} (size {S}) "
                                     f"as (index, value) pairs; use model.belief_from_dense")
                if not isinstance(i, torch.Tensor) or tuple(i.shape) != tuple(v.shape):
                    shape = tuple(i.shape) if isinstance(i, torch.Tensor) else type(i).__name__
                    raise ModelError(f"{where}: index shape {shape} differs from value shape {tuple(v.shape)}")
                if i.is_floating_point() or i.dtype == torch.bool:
                    raise ModelError(f"{where}: indices must be integers, got {i.dtype}")
                bad = (i < 0) | (i >= S)
                if bool(bad.any()):
                    b, k = (int(x) for x in bad.nonzero()[0])
                    raise ModelError(f"{where}: state index {int(i[b, k])} (row {b}) is outside [0, {S})")
            if not bool(torch.isfinite(v).all()):
                b, k = (int(x) for x in (~torch.isfinite(v)).nonzero()[0])
                raise ModelError(f"{where}: non-finite value {float(v[b, k])} (row {b}, entry {k})")
            if bool((v < 0).any()):
                b, k = (int(x) for x in (v < 0).nonzero()[0])
                raise ModelError(f"{where}: negative probability {float(v[b, k]):.6g} (row {b}, entry {k})")
            sums = v.sum(1)
            off = (sums - 1).abs() > PROB_TOL
            if bool(off.any()):
                b = int(off.nonzero()[0])
                raise ModelError(f"{where}: row {b} sums to {float(sums[b]):.6g}, expected 1 (tolerance {PROB_TOL})")

    @property
    def num_actions(self) -> int:
        return len(self.actions)

    @property
    def num_states(self) -> int:
        """Size of the joint hidden-state space ``prod_f S_f``."""
        return int(np.prod(self.sizes))

    def initial_belief(self) -> Belief:
        """The prior ``D`` as a batch of one belief."""
        return self.belief_from_dense([d.unsqueeze(0) for d in self.D])

    def belief_from_dense(self, marginals: Sequence[torch.Tensor]) -> Belief:
        """Build a :class:`Belief` (sparse where the model says so) from dense ``[B, S_f]`` marginals."""
        vals, idxs = [], []
        for f, m in enumerate(marginals):
            m = m.to(self.dtype)
            if m.dim() == 1:
                m = m.unsqueeze(0)
            if self.dense[f]:
                vals.append(m)
                idxs.append(None)
            else:
                k = max(int((m > 0).sum(1).max()), 1)
                v, i = torch.topk(m, k, dim=1)
                vals.append(v)
                idxs.append(torch.where(v > 0, i, torch.zeros_like(i)))
        return Belief(vals, idxs)

    def nbytes(self) -> int:
        """Memory held by the A and B tables, in bytes."""
        return sum(c.table.nbytes() for c in self.B + self.A)

    def describe(self) -> str:
        fs = ", ".join(f"{f.name}:{f.size}" for f in self.factors)
        ms = ", ".join(f"{m.name}:{m.size}" for m in self.modalities)
        return (f"{self.name}: factors [{fs}] ({self.num_states} joint states), {self.num_actions} actions, "
                f"modalities [{ms}], tables {self.nbytes() / 2**20:.1f} MiB")

    @classmethod
    def from_dense(cls, *, A: Sequence[TensorLike], B: TensorLike, C: Optional[Sequence[TensorLike]] = None,
                   D: TensorLike, E: Optional[TensorLike] = None, actions: Optional[Sequence[str]] = None,
                   state_labels: Optional[list[str]] = None, modality_names: Optional[Sequence[str]] = None,
                   **kw) -> "GenerativeModel":
        """An unfactorised model from arrays: ``A[m]`` ``[O_m, S]`` or ``[U, O_m, S]``, ``B`` ``[U, S, S]``
        (``B[u][s', s] = P(s' | s, u)``, column-stochastic), ``C[m]`` ``[O_m]`` log-preferences, ``D`` ``[S]``."""
        Bt = _as_tensor(B, kw.get("dtype", torch.float64))
        if Bt.dim() != 3:
            raise ModelError(f"B: expected shape (U, S, S), got {tuple(Bt.shape)}")
        U, S = Bt.shape[0], Bt.shape[-1]
        actions = list(actions) if actions is not None else [f"u{u}" for u in range(U)]
        if len(actions) != U:
            raise ModelError(f"actions: {len(actions)} names for {U} actions in B")
        mods = []
        for m, a in enumerate(A):
            at = _as_tensor(a, kw.get("dtype", torch.float64))
            name = modality_names[m] if modality_names is not None else f"o{m}"
            mods.append(Modality(name=name, size=int(at.shape[-2]), table=at, parents=(0,),
                                 C=None if C is None else C[m]))
        return cls(factors=[Factor("state", S, state_labels)], actions=actions,
                   transitions=[Transition(0, Bt)], modalities=mods, D=[D], E=E, **kw)
