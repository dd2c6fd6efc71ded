"""The EFE, propagate and the tree's belief gathers on numpy views (issue 23, docs/performance.md §12): the numpy
forms give the former torch expressions' numbers to the bit (the same products, sums in input order, torch's
log and torch's reductions over more than ``SMALL_REDUCE`` terms), on the beliefs a search builds, so the paper
search's seeded records stay the same."""
import numpy as np
import pytest
import torch

import problems
from torchact.efe import (SMALL_REDUCE, _joint_np, _prod, _scatter_rows, _sum, efe, gated_outcome, is_terminal, joint,
                          propagate)
from torchact.search import SearchConfig, search
from torchact.sophisticated import _first_of_equal


def _paper_tree(model_kind: str, sims: int = 200, **kw):
    """A paper-search tree on RS(7,8) (or ``kw``'s size) and every belief in it (real predicted beliefs)."""
    p = problems.make("rocksample", model=model_kind, **kw)
    base = {k: v for k, v in p.defaults.items() if k in SearchConfig.__dataclass_fields__ and k != "simulations"}
    cfg = SearchConfig(**{**base, "search": "paper", "simulations": sims})
    r = search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(5), prior=p.prior)
    t = r.tree
    return p, t.read_beliefs(torch.arange(t.num_nodes)), t


def _torch_gated_outcome(cond, x, u):
    """The former torch form of ``gated_outcome`` (the reference)."""
    g = cond.gated
    gate, members = cond.parents[0], cond.parents[1:]
    gv, gi = x.val[gate], x.idx[gate]
    if gi is None:
        gi = torch.arange(g.gate_size).expand(gv.shape[0], -1)
    ctx = gi if g.select.shape[0] == 1 else u.unsqueeze(1) * g.gate_size + gi
    X = torch.stack([x.val[f] for f in members], 1)
    sel = g.select.view(-1)[ctx].clamp_min(0)
    xs = X.gather(1, sel.unsqueeze(-1).expand(-1, -1, g.member_size))
    B, Kg = ctx.shape
    O, S = g.child_size, g.member_size
    L = g.local.view(-1, O, S).index_select(0, ctx.reshape(-1)).view(B, Kg, O, S)
    oc = (L * xs.unsqueeze(2)).sum(-1)
    if g.has_product:
        pm = g.product.view(-1)[ctx]
        allow = g.allow.view(-1, S).index_select(0, ctx.reshape(-1)).view(B, Kg, 1, S)
        hit = (X.unsqueeze(1) * allow).sum(-1).prod(-1)
        po = torch.zeros_like(oc)
        po[..., g.hit] = hit
        po[..., g.miss] = 1 - hit
        oc = torch.where(pm.unsqueeze(-1), po, oc)
    o = (gv.unsqueeze(-1) * oc).sum(1)
    H = g.H.view(-1, S).index_select(0, ctx.reshape(-1)).view(B, Kg, S)
    return o, (gv * (H * xs).sum(-1)).sum(1)


def _torch_propagate_rocks(model, belief, u):
    """The former torch form of propagate's stacked group (RockSample's k rocks) (the reference)."""
    group = [g for g in model.transition_groups if len(g.members) > 1][0]
    members, index, prob = group.members, group.index, group.prob
    cond = model.B[members[0]]
    B, G = belief.batch, len(members)
    sv = [torch.cat([belief.val[model.B[f].parents[j]] for f in members], 0) for j in range(len(cond.parents))]
    si = [None if belief.idx[cond.parents[j]] is None else
          torch.cat([belief.idx[model.B[f].parents[j]] for f in members], 0) for j in range(len(cond.parents))]
    from torchact.model import Belief
    jidx, jval = joint(Belief(sv, si), tuple(range(len(sv))), cond.sizes)
    Up = cond.table.index.shape[0]
    uu = u if Up > 1 else torch.zeros_like(u)
    rows = (torch.arange(G).unsqueeze(1) * Up + uu.unsqueeze(0)).reshape(-1)
    P, R = index.shape[1], index.shape[2]
    flat = (rows.unsqueeze(1) * P + jidx).reshape(-1)
    ci = index.reshape(-1, R)[flat].view(*jidx.shape, R)
    cp = prob.reshape(-1, R)[flat].view(*jidx.shape, R)
    w = (jval.unsqueeze(-1) * cp).flatten(1)
    out = torch.zeros(w.shape[0], model.sizes[members[0]], dtype=w.dtype).scatter_add_(1, ci.flatten(1), w)
    return [out[g * B:(g + 1) * B] for g in range(G)]


@pytest.mark.parametrize("n", list(range(1, 40)) + [64, 100, 257])
def test_small_reductions_are_torchs_bits(n):
    """``_sum`` / ``_prod``: numpy up to SMALL_REDUCE terms, torch beyond, and either way torch's exact numbers."""
    g = torch.Generator().manual_seed(n)
    a = torch.rand(50, 3, n, generator=g, dtype=torch.float64) + 0.5
    assert torch.equal(torch.from_numpy(_sum(a.numpy(), -1)), a.sum(-1))
    assert torch.equal(torch.from_numpy(_prod(a.numpy(), -1)), a.prod(-1))
    b = torch.rand(50, n, 3, generator=g, dtype=torch.float64)
    assert torch.equal(torch.from_numpy(_sum(b.numpy(), 1)), b.sum(1))
    assert SMALL_REDUCE <= 4  # sizes verified sequential in both libraries


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_scatter_rows_is_scatter_add(dtype):
    """Duplicate cells are summed in input order, as ``scatter_add_`` on one thread (float32 stays float32)."""
    g = torch.Generator().manual_seed(0)
    ci = torch.randint(0, 5, (40, 30), generator=g)
    w = torch.rand(40, 30, generator=g, dtype=torch.float64).to(dtype) * 1e3
    want = torch.zeros(40, 5, dtype=dtype).scatter_add_(1, ci, w)
    got = _scatter_rows(ci.numpy(), w.numpy(), 5)
    assert got.dtype == want.numpy().dtype and np.array_equal(got, want.numpy())


def test_joint_np_is_joint():
    p, beliefs, _ = _paper_tree("unfactorised", sims=60)
    for parents in [(0,)]:
        cond = p.model.A[0]
        ji, jv = joint(beliefs, cond.parents, cond.sizes)
        ni, nv = _joint_np([beliefs.val[f].numpy() for f in cond.parents],
                           [None if beliefs.idx[f] is None else beliefs.idx[f].numpy() for f in cond.parents], cond.sizes)
        assert np.array_equal(ni, ji.numpy()) and np.array_equal(nv, jv.numpy())
    p, beliefs, _ = _paper_tree("factorised", sims=60)
    parents, sizes = (1, 0, 2), (2, 50, 2)  # dense, sparse, dense: the outer products in C order
    ji, jv = joint(beliefs, parents, sizes)
    ni, nv = _joint_np([beliefs.val[f].numpy() for f in parents],
                       [None if beliefs.idx[f] is None else beliefs.idx[f].numpy() for f in parents], sizes)
    assert np.array_equal(ni, ji.numpy()) and np.array_equal(nv, jv.numpy())


@pytest.mark.parametrize("model_kind", ["factorised", "per-rock"])
def test_gated_outcome_and_propagate_are_the_torch_forms(model_kind):
    """On every belief of a paper-search tree, with every action (the east column's product context, the
    checks, the samples): o, x . H and the propagated rocks equal the former torch expressions to the bit."""
    p, beliefs, _ = _paper_tree(model_kind)
    m = p.model
    # the tree's rock marginals at every cell of the grid (the east column's exit included)
    few = beliefs.select(torch.arange(min(beliefs.batch, 12)))
    cells = m.sizes[0] - 1
    beliefs = few.select(torch.arange(few.batch).repeat(cells))
    beliefs.idx[0] = torch.arange(cells).repeat_interleave(few.batch).unsqueeze(1)
    B, U = beliefs.batch, m.num_actions
    rows = torch.arange(B).repeat_interleave(U)
    acts = torch.arange(U).repeat(B)
    x = beliefs.select(rows)
    seen_product = False
    for cond in m.A:
        if cond.gated is None:
            continue
        o, amb = gated_outcome(cond, x, acts)
        o_ref, amb_ref = _torch_gated_outcome(cond, x, acts)
        assert torch.equal(o, o_ref) and torch.equal(amb, amb_ref)
        seen_product |= bool(cond.gated.product.view(-1)[x.idx[0][:, 0] + acts * cond.gated.gate_size].any()) \
            if cond.gated.select.shape[0] > 1 else False
    assert seen_product  # the exit's prod_i (1 - P_i) was exercised
    if model_kind == "factorised":
        got = propagate(m, x, acts)
        for f, ref in zip(range(1, len(m.sizes)), _torch_propagate_rocks(m, x, acts)):
            assert torch.equal(got.val[f], ref)


def test_efe_and_is_terminal_on_the_unfactorised_model_keep_long_sums_in_torch():
    """The unfactorised model's 2^k-entry sums (> SMALL_REDUCE terms) go through torch: G equals the sum of
    torch's own per-modality expressions to the bit, and is_terminal equals the torch form."""
    p, beliefs, _ = _paper_tree("unfactorised", sims=80)
    m = p.model
    U = m.num_actions
    rows = torch.arange(beliefs.batch).repeat_interleave(U)
    acts = torch.arange(U).repeat(beliefs.batch)
    x = beliefs.select(rows)
    cx = propagate(m, x, acts)
    G = efe(m, x, acts, cx)
    from torchact.efe import EPS
    from torchact.model import safe_log
    risk = torch.zeros(x.batch, dtype=m.dtype)
    amb = torch.zeros(x.batch, dtype=m.dtype)
    for mi, cond in enumerate(m.A):
        xb = x if m.modalities[mi].pre_action else cx
        jidx, jval = joint(xb, cond.parents, cond.sizes)
        Up, P, R = cond.table.index.shape
        flat = (jidx if Up == 1 else acts.unsqueeze(1) * P + jidx).reshape(-1)
        oi = cond.table.index.reshape(-1, R)[flat].view(*jidx.shape, R)
        op = cond.table.prob.reshape(-1, R)[flat].view(*jidx.shape, R)
        o = torch.zeros(x.batch, cond.table.child_size, dtype=jval.dtype)
        o.scatter_add_(1, oi.flatten(1), (jval.unsqueeze(-1) * op).flatten(1))
        risk += (o * (safe_log(o, EPS) - m.lnC[mi])).sum(1)
        if not m.unambiguous[mi]:
            amb += (jval * m.H[mi].reshape(-1)[flat].view_as(jval)).sum(1)
    assert torch.equal(G, risk + amb)
    ref = torch.zeros(cx.batch, dtype=torch.bool)
    for f, mask in enumerate(m.absorbing):
        if mask is not None:
            v, i = cx.val[f], cx.idx[f]
            ref |= ((v * mask).sum(1) if i is None else (v * mask[i]).sum(1)) >= 1 - 1e-9
    assert torch.equal(is_terminal(m, cx), ref)


def test_first_of_equal_bytes_is_unique_rows():
    """The byte-view merge finds the first equal row as ``np.unique(axis=0)`` does, with -0.0 == 0.0."""
    rng = np.random.default_rng(0)
    base = np.round(rng.random((9, 7)), 12)
    keys = base[rng.integers(0, 9, 60)]
    keys[::7, 2] = -0.0 * keys[::7, 2]  # a signed zero where some rows hold +0.0 after the line below
    keys[1::7, 2] = 0.0
    _, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    assert np.array_equal(_first_of_equal(keys), first[inv.reshape(-1)])


def test_tree_belief_store_roundtrip():
    """read_beliefs / write_beliefs on numpy views: what is written at a slice or at index rows reads back."""
    p, beliefs, t = _paper_tree("factorised", sims=40)
    n = t.num_nodes
    rows = torch.tensor([n - 1, 0, 3])
    b = t.read_beliefs(rows)
    for f in range(len(b.val)):
        assert torch.equal(b.val[f], t.belief_val[f][rows])
    t.write_beliefs(torch.tensor([1, 2, 4]), b)
    again = t.read_beliefs(torch.tensor([1, 2, 4]))
    assert all(torch.equal(a, c) for a, c in zip(again.val, b.val))


def test_walker_ranks_is_the_unique_form():
    """walker_ranks by one stable sort: the groups, each walker's group and its rank within it are those of
    the former ``np.unique(return_inverse, return_counts)`` form, for any walker count (none included)."""
    from torchact.search_base import walker_ranks
    rng = np.random.default_rng(1)
    for n in (0, 1, 2, 5, 16, 64, 300):
        for _ in range(20):
            groups = rng.integers(0, max(1, n // 2), n)
            uniq, inv, counts = np.unique(groups, return_inverse=True, return_counts=True)
            srt = np.argsort(inv, kind="stable")
            rank = np.empty_like(inv)
            rank[srt] = np.arange(inv.size) - (np.cumsum(counts) - counts)[inv[srt]]
            got = walker_ranks(groups)
            assert np.array_equal(got[0], uniq) and np.array_equal(got[1], inv) and np.array_equal(got[2], rank)
