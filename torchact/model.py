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
    "GatedLikelihood",
    "GatedTable",
    "GatedCond",
    "DerivedTables",
    "MAX_MATERIALISED_COLUMNS",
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
class GatedLikelihood:
    """A context-specific likelihood ``A_m`` (pass it as :attr:`Modality.table`): given the action ``u`` and
    the value ``g`` of a *gate* factor (the modality's first parent), the outcome reads at most one of the
    other parents, the *members* (dense factors of one size ``S``), or, in a *product* context, all of
    them through a product of indicators. The shape of RockSample's sensor (``check-i`` reads rock ``i``),
    its reward (``sample`` on a rock's cell reads that rock; the exit is rewarded only when every rock is
    bad: ``prod_i P(rock i bad)``) and of any "one rock per cell" dependency. A node's ``o = A x`` is then
    computed on the marginals (``O(k)``), never on the members' ``S^k`` joint states.

    With ``U'`` = 1 (action-independent) or the model's ``U`` and ``G`` the gate's size:

    select: ``[U', G]`` int, the member slot (0-based, into ``parents[1:]``) read in context ``(u, g)``, or
        ``-1``: the context reads no member (then ``local[u, g, :, s]`` must not depend on ``s``).
    local: ``[U', G, O, S]``, ``P(o | u, g, s_select)`` (columns sum to 1).
    product: optional ``[U', G]`` bool, the product contexts: ``P(hit | u, g, s) = prod_j allow[u, g, s_j]``
        over every member and ``P(miss) = 1 - P(hit)`` (``local`` is unused there). Only for a
        ``pre_action`` (reward-like, never observed) modality, with ``allow`` in {0, 1} (so ``H = 0``).
    allow: ``[U', G, S]`` 0/1, the member states allowed by a product context. hit, miss: two outcomes.
    """

    select: TensorLike
    local: TensorLike
    product: Optional[TensorLike] = None
    allow: Optional[TensorLike] = None
    hit: int = 0
    miss: int = 1


@dataclass
class GatedTable:
    """A validated :class:`GatedLikelihood` as the model holds it (``model.A[m].gated``): ``select [U', G]``,
    ``local [U', G, O, S]``, ``product [U', G]`` bool (all False when none), ``allow [U', G, S]``,
    ``H [U', G, S]`` the entropy of each local column (eq. 9's ``H``; 0 in product contexts), ``hit``/``miss``,
    ``gate_size`` G, ``member_size`` S, ``child_size`` O."""

    select: torch.Tensor
    local: torch.Tensor
    product: torch.Tensor
    allow: torch.Tensor
    H: torch.Tensor
    hit: int
    miss: int
    gate_size: int
    member_size: int
    child_size: int

    @property
    def action_dependent(self) -> bool:
        return self.select.shape[0] > 1

    @property
    def has_product(self) -> bool:
        return bool(self.product.any())

    def columns(self, n_members: int) -> int:
        return self.gate_size * self.member_size ** n_members

    def to_ell(self, n_members: int) -> ELLTable:
        """The same likelihood over the joint ``(gate, member_0, ..)`` in C order, as an :class:`ELLTable`
        (for planners that read joint tables, e.g. POMCP; ``O(G S^k)``: refused beyond
        :data:`MAX_MATERIALISED_COLUMNS` columns)."""
        G, S, k, O = self.gate_size, self.member_size, n_members, self.child_size
        P = self.columns(k)
        Up = self.select.shape[0]
        if P * Up > MAX_MATERIALISED_COLUMNS:
            raise ModelError(f"a gated likelihood over {G} x {S}^{k} = {P} joint columns is too large to "
                             f"materialise as a joint table (limit {MAX_MATERIALISED_COLUMNS} columns x actions)")
        j = torch.arange(P)
        g = j // (S ** k)
        states = torch.stack([(j // S ** (k - 1 - i)) % S for i in range(k)], 1)      # [P, k]
        sel = self.select[:, g]                                                      # [U', P]
        s_sel = states.gather(1, sel.clamp_min(0).T.contiguous()).T if k else torch.zeros_like(sel)  # [U', P]
        u = torch.arange(Up).view(-1, 1).expand(Up, P)
        col = self.local[u, g.expand(Up, P), :, s_sel]                                # [U', P, O]
        ok = self.allow[u.unsqueeze(-1), g.view(1, P, 1).expand(Up, P, k), states.unsqueeze(0).expand(Up, P, k)]
        hit = ok.prod(-1)                                                             # [U', P]
        prod_col = torch.zeros(Up, P, O, dtype=col.dtype)
        prod_col[..., self.hit] = hit
        prod_col[..., self.miss] = 1 - hit
        col = torch.where(self.product[:, g].unsqueeze(-1), prod_col, col)
        R = O
        prob, index = torch.topk(col, R, dim=-1)
        nz = int((prob > 0).sum(-1).max())
        prob, index = prob[..., :max(nz, 1)], index[..., :max(nz, 1)]
        index = torch.where(prob > 0, index, torch.zeros_like(index))
        return ELLTable(index.contiguous(), prob.contiguous(), O)


#: Largest joint table (columns x actions) a :class:`GatedTable` is materialised to on request.
MAX_MATERIALISED_COLUMNS = 2 ** 24


def build_gated(what: str, spec: GatedLikelihood, size: int, parent_sizes: Sequence[int], dense: Sequence[bool],
                n_actions: int, dtype: torch.dtype, pre_action: bool) -> GatedTable:
    """Validate a :class:`GatedLikelihood` (``what`` names it in errors) and build its :class:`GatedTable`."""
    if len(parent_sizes) < 2:
        raise ModelError(f"{what}: a gated likelihood needs the gate and at least one member as parents")
    G, members = int(parent_sizes[0]), [int(s) for s in parent_sizes[1:]]
    if len(set(members)) > 1 or not all(dense[1:]):
        raise ModelError(f"{what}: the members (parents after the gate) must be dense factors of one size, got "
                         f"sizes {members}")
    S = members[0] if members else 1
    k, O = len(members), int(size)
    select = torch.as_tensor(np.asarray(spec.select) if not isinstance(spec.select, torch.Tensor) else spec.select)
    if select.is_floating_point():
        raise ModelError(f"{what}: select must hold integers, got {select.dtype}")
    select = select.long()
    if select.dim() == 1:
        select = select.unsqueeze(0)
    Up = select.shape[0]
    if tuple(select.shape) not in ((1, G), (n_actions, G)):
        raise ModelError(f"{what}: select: expected shape ({G},) or ({n_actions}, {G}), got {tuple(select.shape)}")
    if bool(((select < -1) | (select >= k)).any()):
        raise ModelError(f"{what}: select holds {int(select[(select < -1) | (select >= k)][0])}, outside "
                         f"[-1, {k}) (member slots)")
    local = _as_tensor(spec.local, dtype)
    if local.dim() == 3:
        local = local.unsqueeze(0)
    if tuple(local.shape) != (Up, G, O, S):
        raise ModelError(f"{what}: local: expected shape {(Up, G, O, S)}, got {tuple(local.shape)}")
    if not bool(torch.isfinite(local).all()) or bool((local < 0).any()):
        raise ModelError(f"{what}: local: entries must be finite and non-negative")
    if spec.product is None:
        product = torch.zeros(Up, G, dtype=torch.bool)
        allow = torch.ones(Up, G, S, dtype=dtype)
    else:
        product = torch.as_tensor(np.asarray(spec.product)).to(torch.bool).reshape(Up, G)
        if spec.allow is None:
            raise ModelError(f"{what}: product contexts need allow [U', G, S]")
        allow = _as_tensor(spec.allow, dtype).reshape(Up, G, S)
        if bool(((allow != 0) & (allow != 1)).any()):
            raise ModelError(f"{what}: allow must hold 0 or 1 (a product of indicators)")
        if bool(product.any()) and not pre_action:
            raise ModelError(f"{what}: product contexts are only supported on a pre_action (never observed) "
                             f"modality")
    if not (0 <= spec.hit < O and 0 <= spec.miss < O and spec.hit != spec.miss):
        raise ModelError(f"{what}: hit and miss must be two distinct outcomes in [0, {O})")
    sums = local.sum(2)                                                              # [U', G, S]
    bad = ((sums - 1).abs() > PROB_TOL) & ~product.unsqueeze(-1)
    if bool(bad.any()):
        u, g, s = (int(v) for v in bad.nonzero()[0])
        raise ModelError(f"{what}: local column (action {u}, gate {g}, member state {s}) sums to "
                         f"{float(sums[u, g, s]):.6g}, expected 1 (tolerance {PROB_TOL})")
    local = torch.where(product.view(Up, G, 1, 1), torch.full_like(local, 1.0 / O), local / sums.unsqueeze(2))
    flat = (local[..., :1] - local).abs().amax((2, 3))                               # [U', G]
    if bool(((select < 0) & (flat > 1e-12) & ~product).any()):
        u, g = (int(v) for v in ((select < 0) & (flat > 1e-12) & ~product).nonzero()[0])
        raise ModelError(f"{what}: context (action {u}, gate {g}) reads no member (select -1) but its local "
                         f"columns differ by member state")
    H = -(local * torch.where(local > 0, local.log(), torch.zeros_like(local))).sum(2)   # [U', G, S], eq. (9)
    H = torch.where(product.unsqueeze(-1), torch.zeros_like(H), H)
    return GatedTable(select.contiguous(), local.contiguous(), product, allow.contiguous(), H.contiguous(),
                      int(spec.hit), int(spec.miss), G, S, O)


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
    #: a context-specific likelihood (:class:`GatedTable`), else None
    gated: Optional[GatedTable] = None

    @property
    def action_dependent(self) -> bool:
        """Whether the conditional depends on the action."""
        return (self.gated if self.gated is not None else self.table).action_dependent


class GatedCond(Cond):
    """``model.A[m]`` of a gated modality: ``gated`` is its :class:`GatedTable`; ``table``, the joint ELL
    table, is materialised on first use (POMCP and exports read it; refused on models too large for it)."""

    def __init__(self, parents: tuple[int, ...], sizes: tuple[int, ...], gated: GatedTable):
        self.parents, self.sizes, self.gated = parents, sizes, gated
        self._table: Optional[ELLTable] = None

    def __repr__(self) -> str:
        return f"GatedCond(parents={self.parents}, sizes={self.sizes}, gated={self.gated.gate_size}x" \
               f"{self.gated.member_size}^{len(self.parents) - 1})"

    @property
    def table(self) -> ELLTable:  # type: ignore[override]
        if self._table is None:
            self._table = self.gated.to_ell(len(self.parents) - 1)
        return self._table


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


@dataclass
class DerivedTables:
    """What the planners derive from a model's A and B, built once by the model (``model.derived``; the
    model's ``transition_groups``/``unambiguous``/``injective`` read it):

    * ``transition_groups``: a list of :class:`TransitionGroup`. Dense factors of the same size whose
      transitions have parents of the same sizes and storage and tables of the same shape (e.g.
      RockSample's k rocks) are propagated together as one stacked batch (``torchact.efe.propagate``).
    * ``unambiguous``: per modality, whether ``H_m = 0`` everywhere (a deterministic ``A_m``, e.g. a
      position readout), so that its ambiguity term ``x . H_m`` of eq. (8) is exactly 0 and is skipped.
    * ``injective``: per factor, ``None``, or for a factor whose transition is a deterministic map of
      itself, a ``[U']`` bool tensor: under which actions the map sends distinct states to distinct
      states (a sparse belief then needs no coalescing after ``x' = B(u) x``).
    """

    transition_groups: list
    unambiguous: list
    injective: list

    @classmethod
    def build(cls, model: "GenerativeModel") -> "DerivedTables":
        groups: dict = {}
        for f, cond in enumerate(model.B):
            if model.dense[f]:
                key = (model.sizes[f], cond.sizes, tuple(model.dense[p] for p in cond.parents),
                       tuple(cond.table.index.shape))
            else:
                key = ("alone", f)
            groups.setdefault(key, []).append(f)
        transition_groups: list[TransitionGroup] = []
        for members in groups.values():
            if len(members) == 1:
                transition_groups.append(TransitionGroup(members))
            else:
                transition_groups.append(TransitionGroup(
                    members, torch.cat([model.B[f].table.index for f in members], 0),
                    torch.cat([model.B[f].table.prob for f in members], 0)))
        unambiguous = [bool((H == 0).all()) for H in model.H]
        injective: list[Optional[torch.Tensor]] = []
        for f, cond in enumerate(model.B):
            if model.dense[f] or cond.table.index.shape[-1] != 1 or cond.parents != (f,):
                injective.append(None)
                continue
            ix = cond.table.index[..., 0]
            injective.append(torch.tensor([torch.unique(row).numel() == row.numel() for row in ix]))
        return cls(transition_groups, unambiguous, injective)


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
            if isinstance(m.table, GatedLikelihood):
                gt = build_gated(f"A[{m.name}]", m.table, int(m.size), sizes, [self.dense[p] for p in parents],
                                 U, dtype, m.pre_action)
                self.A.append(GatedCond(parents, sizes, gt))
                self.H.append(gt.H)       # eq. (9) per context and member state, [U', G, S]
            else:
                tab = build_table(f"A[{m.name}]", m.table, int(m.size), sizes, U, dtype,
                                  deterministic=m.deterministic)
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
        """Build :attr:`derived` (a :class:`DerivedTables`) from A and B, once (called by the constructor; call
        it again after editing ``A``/``B`` in place)."""
        self.derived = DerivedTables.build(self)

    @property
    def transition_groups(self) -> list:
        """:attr:`DerivedTables.transition_groups`."""
        return self.derived.transition_groups

    @property
    def unambiguous(self) -> list:
        """:attr:`DerivedTables.unambiguous`."""
        return self.derived.unambiguous

    @property
    def injective(self) -> list:
        """:attr:`DerivedTables.injective`."""
        return self.derived.injective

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
        def size(c: Cond) -> int:
            if c.gated is None:
                return c.table.nbytes()
            g = c.gated
            return sum(t.numel() * t.element_size() for t in (g.select, g.local, g.product, g.allow, g.H))
        return sum(size(c) for c in self.B + self.A)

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
