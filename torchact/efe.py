"""Batched expected free energy (eq. 8-9), belief propagation ``x' = B(u) x`` and perception (eq. 5).

All functions take a :class:`~torchact.model.Belief` batch ``[B]`` and a per-row action ``u [B]`` and work
through the model's ELL tables with one gather and one scatter per conditional: no Python loop over rows.

Sign convention: ``G`` is a free energy and is **minimised**; planners score children with ``-gamma * G``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from .model import LN_FLOOR, LN_FLOOR_OUTCOME, LN_IMPOSSIBLE, Belief, Cond, GenerativeModel, ModelError, safe_log

__all__ = ["efe", "efe_terms", "modality_terms", "gated_outcome", "propagate", "perceive", "is_terminal", "joint", "observed_modalities",
           "outcome_branches", "OutcomeBranches"]

#: Floor inside ``ln o`` so that ``0 ln 0 = 0`` (DESIGN §3); the model's :data:`~torchact.model.LN_FLOOR_OUTCOME`.
EPS = LN_FLOOR_OUTCOME


def joint(belief: Belief, parents: Sequence[int], sizes: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean-field joint over ``parents``: ``(index [B, J], value [B, J])`` with C-order joint indices.

    A dense factor contributes all its ``S_f`` states, a sparse one its ``K_f`` support entries, so ``J``
    is the product of those (e.g. 1 x 2^8 for RockSample's position and eight rocks). The outer product is
    one gather over the concatenated marginals with a cached combination table (a handful of ops whatever
    the number of parents, since per-op overhead dominates at these sizes).
    """
    if len(parents) == 1:
        p, s = parents[0], sizes[0]
        v, i = belief.val[p], belief.idx[p]
        return (_arange(s).expand(v.shape[0], s) if i is None else i), v
    # A chain of broadcast outer products, parent by parent (last parent fastest, C order): the value
    # product is taken in the same order as a product over the gathered entries, so it is bit-identical
    # to it, in n - 1 multiplications of growing size instead of a [B, n, J] gather and a reduction.
    B = belief.val[parents[0]].shape[0]
    stride = 1
    terms = []
    for p, s in zip(reversed(parents), reversed(sizes)):
        i = belief.idx[p]
        terms.append(_arange_times(s, stride) if i is None else i * stride)   # state * C-order stride
        stride *= int(s)
    terms.reverse()
    val, idx = belief.val[parents[0]], terms[0]
    for p, t in zip(parents[1:], terms[1:]):
        v = belief.val[p]
        val = (val.unsqueeze(2) * v.unsqueeze(1)).flatten(1)
        idx = (idx.unsqueeze(2) + t.unsqueeze(1)).flatten(1)
    return (idx if idx.shape[0] == B else idx.expand(B, -1)), val


def _joint_entries(belief: Belief, parents: Sequence[int], sizes: Sequence[int]
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The mean-field joint over ``parents`` entry by entry: the combination table ``cols [n, J]`` (into the
    parents' concatenated entries, last parent fastest), the C-order ``strides [n]``, each parent's value
    ``[B, n, J]`` and state ``[B, n, J]`` at every joint entry."""
    vals, locs, widths = [], [], []
    for p, s in zip(parents, sizes):
        v, i = belief.val[p], belief.idx[p]
        vals.append(v)
        locs.append(_arange(s).expand(v.shape[0], s) if i is None else i)
        widths.append(v.shape[1])
    cols, strides = _combinations(tuple(widths), tuple(int(s) for s in sizes))
    n, J = len(widths), cols.shape[1]
    B = vals[0].shape[0]
    if n == 1:  # one parent: its entries are the joint (no gather)
        return cols, strides, vals[0].unsqueeze(1), locs[0].unsqueeze(1)
    c = cols.view(1, -1).expand(B, -1)  # torch.gather: ~4x faster than advanced indexing along dim 1
    v = torch.gather(torch.cat(vals, 1), 1, c).view(B, n, J)                  # [B, n, J]
    li = torch.gather(torch.cat(locs, 1), 1, c).view(B, n, J)
    return cols, strides, v, li


_ARANGE: dict[int, torch.Tensor] = {}
_COMB: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def _arange(s: int) -> torch.Tensor:
    t = _ARANGE.get(s)
    if t is None:
        t = _ARANGE[s] = torch.arange(s)
    return t


_ARANGE_TIMES: dict[tuple[int, int], torch.Tensor] = {}


def _arange_times(s: int, stride: int) -> torch.Tensor:
    """``arange(s) * stride`` as a ``[1, s]`` row (a dense parent's contribution to the joint index)."""
    t = _ARANGE_TIMES.get((s, stride))
    if t is None:
        t = _ARANGE_TIMES[(s, stride)] = (torch.arange(s) * stride).view(1, s)
    return t


def _combinations(widths: tuple[int, ...], sizes: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """Column table ``[n, J]`` into the concatenated parent entries (last parent fastest), and C-order
    strides ``[n]`` of the parents' state spaces; cached per (widths, sizes)."""
    key = (widths, sizes)
    hit = _COMB.get(key)
    if hit is None:
        grids = torch.meshgrid(*[torch.arange(w) for w in widths], indexing="ij")
        offs = torch.cumsum(torch.tensor((0,) + widths[:-1]), 0)
        cols = torch.stack([g.reshape(-1) + o for g, o in zip(grids, offs)])
        strides = torch.tensor([int(np.prod(sizes[i + 1:])) for i in range(len(sizes))], dtype=torch.long)
        hit = _COMB[key] = (cols, strides)
    return hit


def _gather(cond: Cond, u: torch.Tensor, jidx: torch.Tensor, flat: Optional[torch.Tensor] = None
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Child indices and probabilities ``[B, J, R]`` for joint parent values ``jidx [B, J]`` under ``u [B]``
    (``flat``: the rows' :func:`_flat_rows`, when the caller has them)."""
    tab = cond.table
    Up, P, R = tab.index.shape
    if flat is None:
        flat = _flat_rows(u, jidx, Up, P)
    B, J = jidx.shape
    ci, cp = _take_rows(tab.index, tab.prob, flat.numpy())
    return torch.from_numpy(ci).view(B, J, R), torch.from_numpy(cp).view(B, J, R)


def _take_rows(index: torch.Tensor, prob: torch.Tensor, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``flat`` of an ELL table's ``index`` / ``prob`` seen as ``[U' * P, R]`` (numpy ``[len(flat), R]``;
    np.take: ~4x index_select's speed on a node batch's few thousand rows, issue 23)."""
    R = index.shape[-1]
    return (np.take(index.numpy().reshape(-1, R), flat, axis=0), np.take(prob.numpy().reshape(-1, R), flat, axis=0))


def _flat_rows(u: torch.Tensor, jidx: torch.Tensor, Up: int, P: int) -> torch.Tensor:
    """Row ids ``u * P + p`` into a ``[U' * P, ...]`` view (flat index_select beats 2-D advanced indexing)."""
    if Up == 1:
        return jidx.reshape(-1)
    return (u.unsqueeze(1) * P + jidx).reshape(-1)


def _coalesce(ci: torch.Tensor, w: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sum duplicate state entries row by row and drop zeros: ``(index [n, K], value [n, K])`` from
    ``ci, w [n, W]``, each row's states in increasing order, padded with (0, 0) to the largest row's count.

    One stable sort per row: duplicates become adjacent in their original order, so each sum is taken in
    the same order as accumulating the entries one by one (bit-identical to a global ``unique``).
    """
    n, W = ci.shape
    pos = w > 0
    if W == 1:  # one entry per row (e.g. a known position): nothing to merge
        return torch.where(pos, ci, 0), torch.where(pos, w, 0)
    # numpy on views (issue 23): the same stable sort, and sequential sums in the same order (np.bincount
    # over the row-major cells as scatter_add_ along each row)
    ci_np, w_np = ci.numpy(), w.numpy()
    perm = np.argsort(np.where(pos.numpy(), ci_np, size), axis=1, kind="stable")    # dropped entries sort last
    sk = np.take_along_axis(np.where(pos.numpy(), ci_np, size), perm, 1)
    sv = np.take_along_axis(w_np, perm, 1)
    valid = sk < size
    new = np.ones_like(valid)
    new[:, 1:] = sk[:, 1:] != sk[:, :-1]
    slot = np.where(valid, new.cumsum(1) - 1, W)                                 # column W: the dropped ones
    K = max(int((new & valid).sum(1).max()) if n else 1, 1)
    cell = (np.arange(n)[:, None] * (W + 1) + slot).reshape(-1)
    vals = np.where(valid, sv, 0).reshape(-1)
    if vals.dtype == np.float64:
        out_v = np.bincount(cell, weights=vals, minlength=n * (W + 1)).reshape(n, W + 1)
    else:  # bincount sums in float64: a float32 model's sums stay float32, in order
        out_v = np.zeros(n * (W + 1), dtype=vals.dtype)
        np.add.at(out_v, cell, vals)
        out_v = out_v.reshape(n, W + 1)
    out_i = np.zeros(n * (W + 1), dtype=ci_np.dtype)
    out_i[cell] = np.where(valid, sk, 0).reshape(-1)
    out_i = out_i.reshape(n, W + 1)
    return (torch.from_numpy(np.ascontiguousarray(out_i[:, :K])),
            torch.from_numpy(np.ascontiguousarray(out_v[:, :K])))


def _joint_np(vals: list, idxs: list, sizes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`joint` on numpy arrays (``vals[j]`` ``[B, W_j]``, ``idxs[j]`` ``[B, W_j]`` or ``None`` for a
    dense parent): the same chain of outer products, parent by parent, so the values are its bits."""
    if len(vals) == 1:
        v, i = vals[0], idxs[0]
        return (np.broadcast_to(np.arange(sizes[0]), v.shape) if i is None else i), v
    B = vals[0].shape[0]
    stride = 1
    terms = []
    for v, i, s in zip(reversed(vals), reversed(idxs), reversed(sizes)):
        terms.append(np.arange(s)[None, :] * stride if i is None else i * stride)  # state * C-order stride
        stride *= int(s)
    terms.reverse()
    val, idx = vals[0], terms[0]
    for v, t in zip(vals[1:], terms[1:]):
        val = (val[:, :, None] * v[:, None, :]).reshape(B, -1)
        idx = idx[:, :, None] + t[:, None, :]
        idx = idx.reshape(idx.shape[0], -1)
    return (idx if idx.shape[0] == B else np.broadcast_to(idx, (B, idx.shape[1]))), val


def _scatter_rows(ci: np.ndarray, w: np.ndarray, size: int) -> np.ndarray:
    """``zeros(n, size).scatter_add_(1, ci, w)`` in numpy: every cell's entries summed in input order
    (``np.bincount`` accumulates sequentially, as the scatter does on one thread)."""
    n = ci.shape[0]
    cell = (np.arange(n)[:, None] * size + ci).reshape(-1)
    if w.dtype == np.float64:
        return np.bincount(cell, weights=w.reshape(-1), minlength=n * size).reshape(n, size)
    out = np.zeros(n * size, dtype=w.dtype)  # bincount sums in float64: a float32 model's sums stay float32
    np.add.at(out, cell, w.reshape(-1))
    return out.reshape(n, size)


def propagate(model: GenerativeModel, belief: Belief, u: torch.Tensor) -> Belief:
    """Predicted belief ``x' = B(u) x`` for every row (eq. 9, first line), factor by factor.

    A factor whose transition has other parents (e.g. a rock that turns bad when sampled at its cell)
    takes the mean-field joint of those parents. ``u``: ``[B]`` action indices. Dense factors whose
    transitions have the same shape (RockSample's k rocks) are propagated together as one stacked batch.
    Numpy on views of the tensors (issue 23: a node batch's ops are a few microseconds of torch overhead
    each); the products and the sums (in input order) are the torch form's, so the numbers are its bits.
    """
    B = belief.batch
    un = u.numpy()
    bval = [v.numpy() for v in belief.val]
    bidx = [None if i is None else i.numpy() for i in belief.idx]
    vals: list = [None] * len(model.B)
    idxs: list = [None] * len(model.B)
    for group in model.transition_groups:
        members, index, prob = group.members, group.index, group.prob
        f0 = members[0]
        cond = model.B[f0]
        G = len(members)
        tab = cond.table
        Up, P, R = tab.index.shape
        if G == 1:
            jidx, jval = _joint_np([bval[p] for p in cond.parents], [bidx[p] for p in cond.parents], cond.sizes)
            flat = (jidx if Up == 1 else un[:, None] * P + jidx).reshape(-1)
            index, prob = tab.index, tab.prob
        else:
            # stack the members' parents slot by slot: batch [G*B]
            sv = [np.concatenate([bval[model.B[f].parents[j]] for f in members], 0) for j in range(len(cond.parents))]
            si = [None if bidx[cond.parents[j]] is None else
                  np.concatenate([bidx[model.B[f].parents[j]] for f in members], 0) for j in range(len(cond.parents))]
            jidx, jval = _joint_np(sv, si, cond.sizes)
            uu = un if Up > 1 else np.zeros_like(un)
            rows = (np.arange(G)[:, None] * Up + uu[None, :]).reshape(-1)              # [G*B]
            P, R = index.shape[1], index.shape[2]
            flat = (rows[:, None] * P + jidx).reshape(-1)
        ci, cp = _take_rows(index, prob, flat)
        ci, cp = ci.reshape(*jidx.shape, R), cp.reshape(*jidx.shape, R)                   # [B, J, R]
        w = (jval[:, :, None] * cp).reshape(cp.shape[0], -1)                            # [G*B, J*R]
        ci = ci.reshape(ci.shape[0], -1)
        f = f0
        if model.dense[f]:
            out = torch.from_numpy(_scatter_rows(ci, w, model.sizes[f]))
            for g, fm in enumerate(members):
                vals[fm] = out[g * B:(g + 1) * B]
        elif R == 1 and cond.parents == (f,):
            # a deterministic map: rows whose action is injective keep their entries distinct as they are;
            # only the others (e.g. RockSample's "sample", which merges good and bad) need coalescing
            inj = model.injective[f].numpy()
            ok = inj[un] if inj.size > 1 else np.broadcast_to(inj, (B,))
            if ok.all():
                vals[f], idxs[f] = torch.from_numpy(w), torch.from_numpy(ci)
            else:
                bad = np.flatnonzero(~ok)
                i2, v2 = _coalesce(torch.from_numpy(ci[bad]), torch.from_numpy(w[bad]), model.sizes[f])
                K = max(ci.shape[1], i2.shape[1])
                out_i = np.zeros((B, K), dtype=ci.dtype)
                out_v = np.zeros((B, K), dtype=w.dtype)
                out_i[:, :ci.shape[1]], out_v[:, :w.shape[1]] = ci, w
                out_i[bad], out_v[bad] = 0, 0
                out_i[bad, :i2.shape[1]], out_v[bad, :v2.shape[1]] = i2.numpy(), v2.numpy()
                vals[f], idxs[f] = torch.from_numpy(out_v), torch.from_numpy(out_i)
        else:
            idxs[f], vals[f] = _coalesce(torch.from_numpy(ci), torch.from_numpy(w), model.sizes[f])
    return Belief(vals, idxs)


def _gated_contexts(cond: Cond, x: Belief, u: torch.Tensor):
    """The contexts of a gated modality at every (row, gate support entry): ``(gate value [B, Kg], context
    [B, Kg], member marginals [B, k, S], the selected member's marginal [B, Kg, S])``, numpy arrays (views
    or gathers of the tensors: issue 23, per-op overhead)."""
    g = cond.gated
    gate, members = cond.parents[0], cond.parents[1:]
    gv, gi = x.val[gate].numpy(), x.idx[gate]
    gi = np.broadcast_to(np.arange(g.gate_size), gv.shape) if gi is None else gi.numpy()
    ctx = gi if g.select.shape[0] == 1 else u.numpy()[:, None] * g.gate_size + gi
    X = np.stack([x.val[f].numpy() for f in members], 1)                          # [B, k, S]
    sel = np.maximum(g.select.numpy().reshape(-1)[ctx], 0)                       # [B, Kg] (-1 reads none: any)
    xs = X[np.arange(X.shape[0])[:, None], sel]                                  # [B, Kg, S]
    return gv, ctx, X, xs


#: reductions of at most this many terms are taken in numpy (a sequential sum or product, as torch's on a
#: small inner dimension: the same bits, tests/test_efe_numpy.py); longer ones stay torch calls on numpy
#: views, whose order (vectorised partial sums) numpy's pairwise sums do not reproduce
SMALL_REDUCE = 4


def _sum(a: np.ndarray, axis: int) -> np.ndarray:
    """``a.sum(axis)`` with torch's float order: numpy for at most :data:`SMALL_REDUCE` terms, else torch."""
    if a.shape[axis] <= SMALL_REDUCE:
        return a.sum(axis)
    return torch.from_numpy(np.ascontiguousarray(a)).sum(axis).numpy()


def _prod(a: np.ndarray, axis: int) -> np.ndarray:
    """``a.prod(axis)`` with torch's float order (as :func:`_sum`)."""
    if a.shape[axis] <= SMALL_REDUCE:
        return a.prod(axis)
    return torch.from_numpy(np.ascontiguousarray(a)).prod(axis).numpy()


def gated_outcome(cond: Cond, x: Belief, u: torch.Tensor, ambiguity: bool = True
                  ) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
    """``o_m = A_m x`` ``[B, O]`` (eq. 9) and ``x . H_m`` ``[B]`` (eq. 8; ``None`` without ``ambiguity``) of a
    gated modality (:class:`~torchact.model.GatedLikelihood`), on the factor marginals: per gate entry
    ``g``, ``sum_s A(o | u, g, s) x_sel(s)`` for the one member the context reads, or in a product context
    ``P(hit) = prod_j (allow . x_j)`` (a product of marginals, e.g. RockSample's ``prod_i (1 - P_i)``); then
    weighted by the gate's marginal. Equal to the mean-field joint's ``A x`` up to the order of the sums."""
    o, amb = _gated_outcome_np(cond, x, u, ambiguity)
    return torch.from_numpy(o), (None if amb is None else torch.from_numpy(amb))


def _gated_outcome_np(cond: Cond, x: Belief, u: torch.Tensor, ambiguity: bool = True
                      ) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """:func:`gated_outcome` on numpy arrays: the products and sums of the torch form it replaced, in the
    same order (issue 23: that form was ~20 torch calls of a few microseconds each on ``[B, k, 2]``)."""
    g = cond.gated
    gv, ctx, X, xs = _gated_contexts(cond, x, u)
    B, Kg = ctx.shape
    O, S = g.child_size, g.member_size
    cf = ctx.reshape(-1)
    L = g.local.numpy().reshape(-1, O, S)[cf].reshape(B, Kg, O, S)
    oc = _sum(L * xs[:, :, None, :], -1)                                         # [B, Kg, O]
    if g.has_product:
        pm = g.product.numpy().reshape(-1)[ctx]                                  # [B, Kg]
        if pm.any():  # only rows in a product context read it (the others' values are discarded)
            allow = g.allow.numpy().reshape(-1, S)[cf].reshape(B, Kg, 1, S)
            hit = _prod(_sum(X[:, None] * allow, -1), -1)                        # prod_j allow . x_j   [B, Kg]
            po = np.zeros_like(oc)
            po[..., g.hit] = hit
            po[..., g.miss] = 1 - hit
            oc = np.where(pm[..., None], po, oc)
    o = _sum(gv[..., None] * oc, 1)                                              # [B, O]
    if not ambiguity:
        return o, None
    H = g.H.numpy().reshape(-1, S)[cf].reshape(B, Kg, S)                         # 0 in product contexts
    return o, _sum(gv * _sum(H * xs, -1), 1)


def _gated_loglik(cond: Cond, u: int, o: int, q: list, only: Optional[int] = None) -> dict:
    """Perception with a gated modality (eq. 5): ``E[ln A(o | u, .)]`` over the other parents' current
    marginals ``q`` (dense), for each parent factor: ``{factor: [S_f]}`` (``only``: that factor's entry alone,
    the same numbers; the mean-field loop reads one factor per call)."""
    g = cond.gated
    gate, members = cond.parents[0], cond.parents[1:]
    uu = u if g.action_dependent else 0
    lik = g.local[uu, :, o, :]                                                   # [G, S]
    ll = safe_log(lik, LN_FLOOR, LN_IMPOSSIBLE)
    sel = g.select[uu]                                                           # [G]
    X = torch.stack([q[f] for f in members], 0)                                  # [k, S]
    xs = X[sel.clamp_min(0)]                                                     # [G, S]
    e_gate = (ll * xs).sum(-1)                                                   # [G]
    qg = q[gate]
    out = {gate: e_gate}
    for j, f in enumerate(members):
        if only is not None and f != only:
            continue
        mine = (sel == j).unsqueeze(-1)                                          # [G, 1]
        out[f] = (qg.unsqueeze(-1) * torch.where(mine, ll, e_gate.unsqueeze(-1))).sum(0)
    return out


def _gated_prob(cond: Cond, u: int, o: int, q: list) -> torch.Tensor:
    """``P(o | u)`` of a gated modality under the marginals ``q`` (the perception's impossibility check)."""
    g = cond.gated
    uu = u if g.action_dependent else 0
    X = torch.stack([q[f] for f in cond.parents[1:]], 0)
    xs = X[g.select[uu].clamp_min(0)]
    return (q[cond.parents[0]] * (g.local[uu, :, o, :] * xs).sum(-1)).sum()


def _risk(o: np.ndarray, lnC: torch.Tensor) -> torch.Tensor:
    """``o . (ln o - ln C)`` per row (eq. 8, risk): the floored log through torch (``safe_log``'s, the same
    bits for an entry wherever it sits), the rest on numpy views."""
    ln = torch.log(torch.from_numpy(np.maximum(o, EPS))).numpy()                # safe_log(o, EPS)
    return torch.from_numpy(_sum(o * (ln - lnC.numpy()), 1))


def _terms(model: GenerativeModel, parent: Belief, u: torch.Tensor, child: Belief):
    """Per modality ``m``: ``(m, risk_m [B], ambiguity_m [B] or None)`` (eq. 8; ``None``: ``H_m = 0``).
    Numpy on views of the tensors (issue 23), the products and sums in the torch form's order."""
    un = None
    for m, cond in enumerate(model.A):
        x = parent if model.modalities[m].pre_action else child
        if cond.gated is not None:   # context-specific: on the marginals, O(k) per node
            o, amb_m = _gated_outcome_np(cond, x, u, ambiguity=not model.unambiguous[m])
            yield m, _risk(o, model.lnC[m]), (None if amb_m is None else torch.from_numpy(amb_m))  # eq. (8)
            continue
        jidx, jval = _joint_np([x.val[p].numpy() for p in cond.parents],
                               [None if x.idx[p] is None else x.idx[p].numpy() for p in cond.parents], cond.sizes)
        tab = cond.table
        Up, P, R = tab.index.shape
        if Up > 1 and un is None:
            un = u.numpy()
        flat = (jidx if Up == 1 else un[:, None] * P + jidx).reshape(-1)            # rows of A_m and of H_m
        B, J = jval.shape
        oi, op = _take_rows(tab.index, tab.prob, flat)
        oi, op = oi.reshape(B, J * R), op.reshape(B, J, R)
        o = _scatter_rows(oi, (jval[:, :, None] * op).reshape(B, J * R), tab.child_size)  # o_m = A_m x [B, O_m]
        risk = _risk(o, model.lnC[m])                                                    # eq. (8), risk
        if model.unambiguous[m]:  # H_m = 0 (a deterministic A_m): x . H adds exactly 0
            yield m, risk, None
            continue
        Hx = np.take(model.H[m].numpy().reshape(-1), flat).reshape(B, J)                 # H_m [U', P]
        yield m, risk, torch.from_numpy(_sum(jval * Hx, 1))                              # eq. (8), x . H


def modality_terms(model: GenerativeModel, parent: Belief, u: torch.Tensor, child: Belief
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Risk and ambiguity of each child node per modality: two ``[B, M]`` tensors (eq. 8, read per ``m``).

    ``risk_m = o_m . (ln o_m - ln C_m)`` with ``o_m = A_m x`` (eq. 9) and ``ambiguity_m = x . H_m``,
    ``H_m = -diag(A_m . ln A_m)`` (eq. 9). ``x`` is the child's belief, or the parent's for a pre-action
    (reward-like) modality; an action-dependent ``A_m`` uses the action ``u`` that led to the child. A gated
    modality is evaluated on the marginals (:func:`gated_outcome`), any other on its parents' mean-field joint.
    """
    risk = torch.zeros(child.batch, len(model.A), dtype=model.dtype)
    amb = torch.zeros(child.batch, len(model.A), dtype=model.dtype)
    for m, r, a in _terms(model, parent, u, child):
        risk[:, m] = r
        if a is not None:
            amb[:, m] = a
    return risk, amb


def efe_terms(model: GenerativeModel, parent: Belief, u: torch.Tensor, child: Belief
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """Risk and ambiguity of each child node, summed over modalities: two ``[B]`` tensors (eq. 8, the sum
    over ``m`` of :func:`modality_terms`, accumulated modality by modality)."""
    risk = torch.zeros(child.batch, dtype=model.dtype)
    amb = torch.zeros(child.batch, dtype=model.dtype)
    for _, r, a in _terms(model, parent, u, child):
        risk += r
        if a is not None:
            amb += a
    return risk, amb


def efe(model: GenerativeModel, parent: Belief, u: torch.Tensor, child: Belief) -> torch.Tensor:
    """Expected free energy ``G`` of each child (eq. 8), ``[B]`` (nats; lower is better)."""
    risk, amb = efe_terms(model, parent, u, child)
    return risk + amb


def is_terminal(model: GenerativeModel, belief: Belief, tol: float = 1e-9) -> torch.Tensor:
    """``[B]`` bool: the belief lies entirely on absorbing states of some factor (DESIGN §4)."""
    out = np.zeros(belief.batch, dtype=bool)
    for f, mask in enumerate(model.absorbing):
        if mask is None:
            continue
        v, i, mk = belief.val[f].numpy(), belief.idx[f], mask.numpy()
        on = _sum(v * mk if i is None else v * mk[i.numpy()], 1)   # numpy views (issue 23), torch's sums
        out |= on >= 1 - tol
    return torch.from_numpy(out)


def perceive(model: GenerativeModel, belief: Belief, u: Optional[int], obs: Sequence[Optional[int]],
             iterations: int = 16) -> Belief:
    """Posterior after acting ``u`` and observing ``obs`` (eq. 5, first line).

    ``x_t = sigma(ln A . o_t + ln(B(u_{t-1}) x_{t-1}))``; with ``u=None`` (the first epoch) the prior is the
    belief itself (``ln D`` when called on :meth:`GenerativeModel.initial_belief`) and action-dependent
    modalities are skipped (no action has produced them). ``obs[m]`` is an outcome index or ``None``
    (not observed); pre-action modalities are never used for perception. With several factors the
    mean-field posterior is found by fixed-point iteration (exact for one factor).
    """
    if belief.batch != 1:
        raise ValueError(f"perceive takes one belief, got a batch of {belief.batch}")
    if len(obs) != len(model.modalities):
        raise ModelError(f"observation: expected {len(model.modalities)} entries (one per modality "
                         f"{[m.name for m in model.modalities]}), got {len(obs)}")
    if u is not None:
        if not 0 <= int(u) < model.num_actions:
            raise ModelError(f"action {u} out of range [0, {model.num_actions})")
        belief = propagate(model, belief, torch.tensor([int(u)]))
    prior = [d[0] for d in belief.dense(model.sizes)]
    loglik = []  # (modality, ln P(o_m | joint parents) reshaped to the parents' sizes)
    for m, (mod, cond) in enumerate(zip(model.modalities, model.A)):
        o = obs[m]
        if o is None or mod.pre_action or (u is None and cond.action_dependent):
            continue
        o = int(o)
        if not 0 <= o < mod.size:
            raise ModelError(f"observation for modality {mod.name!r}: outcome {o} outside [0, {mod.size})")
        if cond.gated is not None:    # evaluated on the marginals (below), never as a joint table
            loglik.append((m, None, (0 if u is None else int(u), o)))
            continue
        lik = cond.table.likelihood(0 if u is None else int(u), o).view(cond.sizes)
        # ln A . o_t; an impossible outcome gets LN_IMPOSSIBLE (exp gives exactly 0, 0 * it stays finite)
        loglik.append((m, safe_log(lik, LN_FLOOR, LN_IMPOSSIBLE), lik))
    q = [p.clone() for p in prior]
    lnprior = [safe_log(p, LN_FLOOR, LN_IMPOSSIBLE) for p in prior]
    n_iter = 1 if len(model.sizes) == 1 else iterations
    for _ in range(n_iter):
        before = list(q) if n_iter > 1 else None   # the sweep replaces q[f], never writes into it
        for f in range(len(q)):
            ln = lnprior[f].clone()
            for m, ll, lik in loglik:
                parents = model.A[m].parents
                if f not in parents:
                    continue
                if ll is None:
                    ln = ln + _gated_loglik(model.A[m], *lik, q, only=f)[f]
                    continue
                t = ll
                # expectation of ln A under the other parents' current marginals
                for ax in reversed(range(len(parents))):
                    if parents[ax] != f:
                        t = torch.tensordot(t, q[parents[ax]], dims=([ax], [0]))
                ln = ln + t
            q[f] = torch.softmax(ln, 0)
        # a sweep that changed no bit is the fixed point: every later sweep is the same computation on the same
        # marginals, so stopping gives the same posterior as running all ``iterations`` (RockSample: the cell is
        # observed, so the rocks are settled after one sweep and the second confirms it)
        if before is not None and all(torch.equal(a, b) for a, b in zip(before, q)):
            break
    # an observation impossible under the prediction is an error, not a silent renormalisation
    for m, ll, lik in loglik:
        parents = model.A[m].parents
        if ll is None:
            p = _gated_prob(model.A[m], *lik, prior)
            if float(p) <= 0:
                raise ModelError(f"observation {obs[m]} of modality {model.modalities[m].name!r} has probability "
                                 f"0 under the model's prediction")
            continue
        p = lik
        for ax in reversed(range(len(parents))):
            p = torch.tensordot(p, prior[parents[ax]], dims=([ax], [0]))
        if float(p) <= 0:
            raise ModelError(f"observation {obs[m]} of modality {model.modalities[m].name!r} has probability 0 "
                             f"under the model's prediction")
    return model.belief_from_dense([x.unsqueeze(0) for x in q])


# --------------------------------------------------------------------------------------------------
# Outcome branching (the sophisticated search's AND nodes, DESIGN §5c)
# --------------------------------------------------------------------------------------------------
#: The largest joint outcome space whose codes are enumerated exactly (the product of the observed
#: modalities' sizes must fit in an int64 code with room for the row index).
MAX_OUTCOME_CODES = 2 ** 40


@dataclass
class OutcomeBranches:
    """The outcome children of a batch of ``M`` edges ``(b, u)``, flattened to ``R`` rows (grouped by edge,
    in increasing joint-outcome order).

    row: ``[R]`` int64, the edge (input row) each child belongs to; prob: ``[R]`` ``P(o | b, u)`` after
    dropping outcomes below the threshold and renormalising; outcome: ``[R, n_obs]`` int64, the outcome of
    each observed modality (:func:`observed_modalities` order); posterior: the beliefs ``[R]`` after seeing
    ``o`` (eq. 5, first line); count: ``[M]`` children per edge; dropped: ``[M]`` the probability mass
    dropped by the threshold.
    """

    row: torch.Tensor
    prob: torch.Tensor
    outcome: torch.Tensor
    posterior: Belief
    count: torch.Tensor
    dropped: torch.Tensor


def kept_by_mass(P_o: torch.Tensor, row: torch.Tensor, M: int, threshold: float) -> torch.Tensor:
    """Which outcomes an edge keeps: its outcomes in descending ``P(o | b, a)`` (ties in outcome order), each
    kept while the mass kept before it is below ``1 - threshold`` of the edge's total, so the kept mass is
    ``>= 1 - threshold`` and the most probable outcome is always kept (issue 24: a threshold on each outcome
    dropped 99.9 % of a near-uniform modality's mass). ``P_o`` ``[R]`` with the edge ``row`` ``[R]`` of each."""
    return torch.from_numpy(_kept_by_mass(P_o.numpy(), row.numpy(), M, threshold))


def _kept_by_mass(P_o: np.ndarray, row: np.ndarray, M: int, threshold: float) -> np.ndarray:
    """:func:`kept_by_mass` on numpy arrays (``[R]`` float64, ``[R]`` int64 -> ``[R]`` bool)."""
    if not P_o.size:
        return np.zeros(0, dtype=bool)
    o1 = np.argsort(-P_o, kind="stable")
    order = o1[np.argsort(row[o1], kind="stable")]                       # by edge, then descending P
    p, r = P_o[order], row[order]
    total = np.bincount(row, weights=P_o, minlength=M)
    excl = np.cumsum(p) - p                                              # mass before each, over all edges
    first = np.ones(r.size, dtype=bool)
    first[1:] = r[1:] != r[:-1]
    seg = np.maximum.accumulate(np.where(first, np.arange(r.size), 0))  # the edge's first entry
    before = excl - excl[seg]                                            # the edge's mass before it (0 at the first)
    keep = np.zeros(P_o.size, dtype=bool)
    keep[order] = before < (1.0 - threshold) * total[r]
    return keep


def observed_modalities(model: GenerativeModel) -> list[int]:
    """The modalities the agent observes after acting (every one but the pre-action, reward-like ones)."""
    return [m for m, mod in enumerate(model.modalities) if not mod.pre_action]


def outcome_branches(model: GenerativeModel, predicted: Belief, u: torch.Tensor, threshold: float
                     ) -> OutcomeBranches:
    """Every joint outcome ``o`` of the observed modalities after ``u``, with ``P(o | b, u)`` and the posterior.

    ``predicted`` is ``x' = B(u) b`` (batch ``[M]``). ``P(o | b, u) = sum_s' prod_m A_m(o_m | s', u) x'(s')``
    over the mean-field joint of the factors the observed modalities read (eq. 9's ``o = A x``, jointly over
    modalities). The most probable outcomes are kept until their mass is ``>= 1 - threshold``
    (:func:`kept_by_mass`) and renormalised (the most probable outcome of an edge is always kept). The posterior is exact Bayes on that joint, ``P(s' | o) ∝
    prod_m A_m(o_m | s') x'(s')`` (eq. 5, first line), returned as its factor marginals: for one factor this
    is eq. (5) exactly; with several factors it is the moment-matched mean-field posterior, which equals
    :func:`perceive`'s fixed point whenever the posterior factorises (RockSample, where the position is
    known). No Python loop over rows or outcomes.
    """
    M = predicted.batch
    obs = observed_modalities(model)
    F = len(model.sizes)
    if not obs:  # nothing is observed: one child per edge, the prediction itself
        ar = torch.arange(M)
        return OutcomeBranches(ar, torch.ones(M, dtype=torch.float64), torch.zeros(M, 0, dtype=torch.long),
                               predicted, torch.ones(M, dtype=torch.long), torch.zeros(M, dtype=torch.float64))
    reads = _separable(model, predicted, obs)
    if reads is not None:
        return _outcome_branches_separable(model, predicted, u, threshold, obs, reads)
    gated = [model.modalities[m].name for m in obs if model.A[m].gated is not None]
    if gated:
        raise ModelError(f"outcome branching: the gated modalities {gated} need their gate factor known (one "
                         f"support entry) and no member read by another observed modality")
    fo = sorted({p for m in obs for p in model.A[m].parents})            # factors the observations read
    n_codes = 1
    for m in obs:
        n_codes *= model.modalities[m].size
    if n_codes * max(M, 1) > MAX_OUTCOME_CODES:
        raise ModelError(f"the joint outcome space of the observed modalities "
                         f"{[model.modalities[m].name for m in obs]} has {n_codes} outcomes: too large to "
                         f"enumerate (limit {MAX_OUTCOME_CODES // max(M, 1)} for a batch of {M})")
    # mean-field joint over fo, keeping each factor's state and its local slot (dense: state, sparse: entry).
    # From here on numpy on views of the tensors (issue 23): the arrays are a few thousand entries, where
    # torch's per-call and masked-indexing costs dominated; the operations and their order are those of
    # the torch version (sequential index sums: np.bincount as index_add_), so the numbers are the same.
    cols, _, v, js = _joint_entries(predicted, fo, [model.sizes[f] for f in fo])   # js: [M, n, J] states
    widths = [predicted.val[f].shape[1] for f in fo]
    offs = np.cumsum((0,) + tuple(widths[:-1]))
    jv = v.prod(1).numpy()                                               # [M, J]
    js, cols = js.numpy(), cols.numpy()
    rr, jj = np.nonzero(jv > 0)                                          # only the support: [E]
    w = jv[rr, jj]                                                       # [E]
    st = js[rr, :, jj]                                                   # [E, n]
    slot = (cols - offs[:, None])[:, jj].T                               # [E, n] local slot per factor
    # joint outcome code and weight of every (support state, outcome combination) with non-zero weight,
    # modality by modality: the zero-probability combinations are dropped after each modality (in the
    # same order as dropping them at the end, so the entries and their products are the same), so that
    # many modalities that are deterministic under an action (one sensor per rock) do not multiply out
    e_idx = np.arange(w.shape[0])                                        # [E2] support entry
    code = np.zeros(w.shape[0], dtype=np.int64)
    wk = w
    un = u.numpy()
    for m in obs:
        cond = model.A[m]
        pos = [fo.index(p) for p in cond.parents]
        p = np.zeros(w.shape[0], dtype=np.int64)
        for k, s in zip(pos, cond.sizes):
            p = p * s + st[:, k]
        tab = cond.table
        Up, P, R = tab.index.shape
        flat = (p if Up == 1 else un[rr] * P + p)[e_idx]
        oi = tab.index.numpy().reshape(-1, R)[flat]                      # [E2, R]
        op = tab.prob.numpy().reshape(-1, R)[flat]
        wt = wk[:, None] * op
        ri, ci = np.nonzero(wt > 0)                                      # row-major: the order of a mask
        code = code[ri] * model.modalities[m].size + oi[ri, ci]
        e_idx = e_idx[ri]
        wk = wt[ri, ci]
    wk = wk.astype(np.float64, copy=False)
    key = rr[e_idx] * n_codes + code
    uniq, inv = _unique_inverse(key, M * n_codes)
    P_o = np.bincount(inv, weights=wk, minlength=uniq.size)
    orow = uniq // n_codes
    # threshold: keep the most probable outcomes up to mass 1 - threshold, renormalise them
    kept = _kept_by_mass(P_o, orow, M, threshold)
    total = np.bincount(orow, weights=P_o, minlength=M)
    kept_mass = np.bincount(orow[kept], weights=P_o[kept], minlength=M)
    dropped = np.clip(total - kept_mass, 0, None) / total
    child_of = np.full(uniq.size, -1, dtype=np.int64)
    n_kept = int(kept.sum())
    child_of[kept] = np.arange(n_kept)
    row = orow[kept]
    prob = P_o[kept] / kept_mass[row]
    ocode = uniq[kept] % n_codes
    outcome = np.empty((n_kept, len(obs)), dtype=np.int64)
    rest = ocode.copy()
    for j in range(len(obs) - 1, -1, -1):                                # decode C-order codes
        s = model.modalities[obs[j]].size
        outcome[:, j] = rest % s
        rest = rest // s
    # posterior marginals: scatter each entry's weight / P(o) into its child's slot, factor by factor
    ch = child_of[inv]                                                   # [E2]
    ok = ch >= 0
    ch, e_ok = ch[ok], e_idx[ok]
    wn = wk[ok] / P_o[kept][ch]
    out_val: list = [None] * F
    out_idx: list = [None] * F
    # every observed factor's marginals side by side in one [n_kept, sum of widths] table, filled by one
    # accumulating sum (each cell receives the same entries in the same order as factor by factor)
    width = int(sum(widths))
    flat_cell = (ch[:, None] * width + offs[None, :] + slot[e_ok]).reshape(-1)
    qall = np.bincount(flat_cell, weights=np.repeat(wn, len(fo)), minlength=n_kept * width).reshape(n_kept, width)
    row_t = torch.from_numpy(row)
    for f in range(F):
        if f in fo:
            k = fo.index(f)
            out_val[f] = torch.from_numpy(np.ascontiguousarray(qall[:, offs[k]:offs[k] + widths[k]])).to(
                predicted.val[f].dtype)
        else:
            out_val[f] = predicted.val[f][row_t]
        out_idx[f] = None if predicted.idx[f] is None else predicted.idx[f][row_t]
    count = torch.from_numpy(np.bincount(row, minlength=M))
    return OutcomeBranches(row_t, torch.from_numpy(prob), torch.from_numpy(outcome), Belief(out_val, out_idx),
                           count, torch.from_numpy(dropped))


def _unique_inverse(key: np.ndarray, bound: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(key, return_inverse=True)`` for non-negative ``key < bound``: by a count table when
    ``bound`` is small against the keys (a node batch's joint outcome codes), else by sorting."""
    if bound <= 16 * key.size + 1024:
        seen = np.bincount(key, minlength=bound) > 0
        uniq = np.flatnonzero(seen)
        rank = np.cumsum(seen) - 1
        return uniq, rank[key]
    uniq, inv = np.unique(key, return_inverse=True)
    return uniq, inv.reshape(-1)


def _separable(model: GenerativeModel, predicted: Belief, obs: list[int]) -> Optional[list]:
    """Per observed modality, its parents that are uncertain (more than one support entry) in ``predicted``,
    when no uncertain factor is read by two observed modalities and at least two modalities read an
    uncertain factor (e.g. RockSample's per-rock sensors, the position being known); else ``None``.

    Then the observed modalities are independent given the prediction (the mean-field joint is a product
    over disjoint factor sets and the known factors are single states), so ``P(o | b, u) = prod_m
    P(o_m | b, u)`` and each factor's posterior depends only on its modality's outcome: the joint outcome
    space need not be enumerated against the joint state space.
    """
    reads, seen = [], set()
    any_gated = False
    for m in obs:
        cond = model.A[m]
        unc = [f for f in cond.parents if predicted.val[f].shape[1] > 1]
        if cond.gated is not None:   # a gated modality: its gate must be known; it may read any member
            if cond.parents[0] in unc:
                return None
            any_gated = True
        if seen.intersection(unc):
            return None
        seen.update(unc)
        reads.append(unc)
    return reads if any_gated or sum(1 for r in reads if r) >= 2 else None


def _outcome_branches_separable(model: GenerativeModel, predicted: Belief, u: torch.Tensor, threshold: float,
                                obs: list[int], reads: list) -> OutcomeBranches:
    """:func:`outcome_branches` for independent observed modalities (:func:`_separable`): each modality's
    ``P(o_m | b, u)`` and Bayes posterior over its own parents' joint (eq. 9's ``o = A x``, eq. 5), then the
    joint outcomes as products, enumerated edge by edge in increasing joint-outcome order. The numbers are
    those of the joint enumeration up to the order of the float sums (``tests/test_rocksample_per_rock.py``)."""
    M = predicted.batch
    F = len(model.sizes)
    dt = torch.float64
    p_mod, post = [], {}                  # per modality [M, O_m]; per uncertain factor (m, [M, O_m, width])
    gated_post = {}                       # per gated modality: (selected member slot [M], its posterior [M, O, S])
    for mi, m in enumerate(obs):
        cond, O = model.A[m], model.modalities[m].size
        if cond.gated is not None:        # the gate is one known state: the context reads one member
            g = cond.gated
            gv, ctx, _, xs = _gated_contexts(cond, predicted, u)                 # [M, 1], [M, 1, S] (numpy)
            L = g.local.numpy().reshape(-1, O, g.member_size)[ctx[:, 0]]         # [M, O, S]
            w = (gv[:, :1, None].astype(np.float64) * L.astype(np.float64)
                 * xs.astype(np.float64))                                        # [M, O, S]
            pm = _sum(w, -1)                                                     # P(o_m | b, u), eq. 9
            p_mod.append(torch.from_numpy(pm))
            gated_post[mi] = (torch.from_numpy(g.select.numpy().reshape(-1)[ctx[:, 0]]),
                              torch.from_numpy(w / np.maximum(pm[..., None], 1e-300)))             # eq. 5
            continue
        cols, _, v, js = _joint_entries(predicted, cond.parents, cond.sizes)   # [M, n, J]
        jv = v.prod(1).to(dt)                                                 # [M, J]
        code = js[:, 0]
        for k in range(1, len(cond.parents)):
            code = code * cond.sizes[k] + js[:, k]
        oi, op = _gather(cond, u, code)                                       # [M, J, R]
        w = jv.unsqueeze(-1) * op.to(dt)                                      # [M, J, R]
        pm = torch.zeros(M, O, dtype=dt).scatter_add_(1, oi.flatten(1), w.flatten(1))
        p_mod.append(pm)
        widths = [predicted.val[f].shape[1] for f in cond.parents]
        offs = [0] + list(np.cumsum(widths[:-1]))
        for k, f in enumerate(cond.parents):
            if f not in reads[mi]:
                continue
            slot = (cols[k] - int(offs[k])).view(1, -1, 1).expand_as(oi)    # [M, J, R] local slot
            cell = (oi * widths[k] + slot).flatten(1)
            q = torch.zeros(M, O * widths[k], dtype=dt).scatter_add_(1, cell, w.flatten(1)).view(M, O, widths[k])
            post[f] = (mi, q / pm.unsqueeze(-1).clamp_min(1e-300))
    # joint outcomes: every combination of outcomes with P_m > 0, edge by edge, last modality fastest (numpy
    # on views of the tensors from here, the same products and sums in the same order: issue 23)
    row = np.arange(M)
    P_o = np.ones(M)
    choice = np.zeros((M, 0), dtype=np.int64)
    for mi in range(len(obs)):
        pm = p_mod[mi].numpy()[row]                                           # [N, O]
        ri, ci = np.nonzero(pm > 0)                                           # row-major: the order of a mask
        row = row[ri]
        P_o = P_o[ri] * pm[ri, ci]
        choice = np.concatenate([choice[ri], ci[:, None]], 1)
    kept = _kept_by_mass(P_o, row, M, threshold)
    total = np.bincount(row, weights=P_o, minlength=M)
    kept_mass = np.bincount(row[kept], weights=P_o[kept], minlength=M)
    dropped = np.clip(total - kept_mass, 0, None) / total
    orow_np, outcome_np = row[kept], choice[kept]
    prob = P_o[kept] / kept_mass[orow_np]
    orow, outcome = torch.from_numpy(orow_np), torch.from_numpy(outcome_np)
    out_val: list = [None] * F
    out_idx: list = [None] * F
    for f in range(F):
        if f in post:
            mi, q = post[f]
            out_val[f] = q[orow, outcome[:, mi]].to(predicted.val[f].dtype)
        else:
            out_val[f] = predicted.val[f][orow]
        out_idx[f] = None if predicted.idx[f] is None else predicted.idx[f][orow]
    for mi, (sel, q) in gated_post.items():   # the member each row's context read gets its Bayes posterior
        members = model.A[obs[mi]].parents[1:]
        s_row = sel.numpy()[orow_np]
        q_row = q[orow, outcome[:, mi]]                                          # [R, S]
        for j in np.unique(s_row[s_row >= 0]):                                  # -1: the context reads none
            f = members[j]
            hit = torch.from_numpy(np.flatnonzero(s_row == j))
            out_val[f][hit] = q_row[hit].to(out_val[f].dtype)   # a fresh copy (indexed by orow above)
    count = torch.from_numpy(np.bincount(orow_np, minlength=M))
    return OutcomeBranches(orow, torch.from_numpy(prob), outcome, Belief(out_val, out_idx), count,
                           torch.from_numpy(dropped))
