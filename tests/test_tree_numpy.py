"""The sophisticated search's tree on numpy views (issue 23, docs/performance.md §10): the numpy kernels give the
former torch expressions' numbers to the bit (the same operations in the same order), on the beliefs a search
builds, so every seeded record stays the same."""
import math

import numpy as np
import pytest
import torch

import problems
from torchact.efe import _coalesce, _kept_by_mass, _unique_inverse, outcome_branches, propagate
from torchact.search import SearchConfig, search


def _tree_beliefs(model_kind: str, sims: int = 120):
    """The beliefs of a best-first task-row tree on RS(7,8) (real posteriors after checks and samples)."""
    p = problems.make("rocksample", model=model_kind, heuristic=True, preferences="task")
    base = {k: v for k, v in p.defaults.items() if k != "simulations"}
    cfg = SearchConfig(**{**base, "search": "sophisticated", "simulations": sims, "seconds": None})
    r = search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(3), prior=p.prior)
    t = r.tree
    return p, t.read_beliefs(torch.arange(t.num_nodes)), t


def _torch_marginals(h, belief):
    """The former torch form of ``RockSampleHeuristic.marginals`` (the reference)."""
    n, k = h.layout.n, h.layout.k
    Q, cells = 2 ** k, n * n
    v, i = belief.val[0], belief.idx[0]
    if h.factorised:
        top = v.argmax(1)
        pos = top if i is None else i.gather(1, top.unsqueeze(1)).squeeze(1)
        pg = [belief.val[f][:, 1] if belief.idx[f] is None else (belief.val[f] * (belief.idx[f] == 1)).sum(1)
              for f in range(1, k + 1)]
        return pos, torch.stack(pg, 1)
    if i is None:
        i = torch.arange(v.shape[1]).expand_as(v)
    s = i.gather(1, v.argmax(1).unsqueeze(1)).squeeze(1)
    pos = torch.where(s < cells * Q, s // Q, torch.full_like(s, cells))
    q = torch.where(i < cells * Q, i % Q, torch.zeros_like(i))
    bits = ((torch.arange(Q).unsqueeze(1) >> h.shift) & 1).to(v.dtype)
    pg = torch.bmm(v.unsqueeze(1), bits[q]).squeeze(1)
    return pos, pg / v.sum(1, keepdim=True).clamp_min(1e-300)


@pytest.mark.parametrize("model_kind", ["unfactorised", "factorised", "per-rock"])
def test_heuristic_on_numpy_equals_torch_form(model_kind):
    """Marginals and ``ln E_h`` of every node of a search tree equal the torch forms bit for bit (the unfactorised
    model's unchecked rocks read 1/2 up to roundoff, and the rule's ``P >= 1/2`` reads that roundoff)."""
    p, beliefs, _ = _tree_beliefs(model_kind)
    h = p.prior
    pos, pg = h.marginals(beliefs)
    pos0, pg0 = _torch_marginals(h, beliefs)
    assert torch.equal(pos, pos0) and torch.equal(pg, pg0)
    pref = h.preferred(pos0, pg0)
    want = torch.log_softmax(torch.where(pref, 0.0, -h.strength).to(torch.float64), 1)
    assert torch.equal(h(p.model, beliefs), want)
    assert beliefs.batch > 50 and 0 < pref.double().mean() < 1


def _coalesce_reference(ci, w, size):
    """Row by row in a Python loop: each state's entries summed in their order, zeros dropped, states ascending."""
    rows = []
    for r in range(ci.shape[0]):
        acc = {}
        for s, x in zip(ci[r].tolist(), w[r]):        # x: a 0-d tensor, so the sums are in the batch's dtype
            if x > 0:
                acc[s] = acc[s] + x if s in acc else x
        rows.append(sorted(acc.items()))
    K = max(1, max(len(r) for r in rows))
    out_i = torch.zeros(len(rows), K, dtype=torch.long)
    out_v = torch.zeros(len(rows), K, dtype=w.dtype)
    for r, items in enumerate(rows):
        for j, (s, x) in enumerate(items):
            out_i[r, j], out_v[r, j] = s, x
    return out_i, out_v


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_coalesce_sums_in_order(dtype):
    """Duplicate states summed in their order (the float sums of accumulating one by one, to the bit), zeros
    dropped, padded with (0, 0); a float32 batch stays float32."""
    g = torch.Generator().manual_seed(0)
    ci = torch.randint(0, 9, (7, 12), generator=g)
    w = torch.rand(7, 12, generator=g, dtype=torch.float64).to(dtype) * (torch.rand(7, 12, generator=g) < 0.8)
    w[3] = 0  # a row with nothing left
    got_i, got_v = _coalesce(ci, w, 9)
    want_i, want_v = _coalesce_reference(ci, w, 9)
    assert got_v.dtype == dtype
    assert torch.equal(got_i, want_i) and torch.equal(got_v, want_v)


def test_unique_inverse_both_ways():
    """The count-table and the sorting forms both give ``np.unique``'s values and inverse."""
    rng = np.random.default_rng(1)
    for bound, n in ((50, 200), (10 ** 7, 30)):   # small bound: the count table; large: the sort
        key = rng.integers(0, bound, size=n)
        uniq, inv = _unique_inverse(key, bound)
        u0, i0 = np.unique(key, return_inverse=True)
        assert np.array_equal(uniq, u0) and np.array_equal(inv, i0.reshape(-1))


def test_kept_by_mass_numpy_closed_form():
    """An edge keeps its most probable outcomes until the kept mass reaches ``1 - threshold`` (ties in order)."""
    P = np.array([0.1, 0.6, 0.3, 0.5, 0.5, 1.0])
    row = np.array([0, 0, 0, 1, 1, 2])
    assert _kept_by_mass(P, row, 3, 0.2).tolist() == [False, True, True, True, True, True]
    assert _kept_by_mass(P, row, 3, 0.5).tolist() == [False, True, False, True, False, True]


@pytest.mark.parametrize("model_kind", ["unfactorised", "factorised"])
def test_outcome_branches_are_bayes(model_kind):
    """On the tree's beliefs and every action, each edge's branch probabilities sum to 1 (threshold 0: nothing
    dropped) and each posterior is normalised; an edge has at least one child, a check more than one."""
    p, beliefs, t = _tree_beliefs(model_kind, sims=40)
    sel = torch.arange(min(beliefs.batch, 12))
    b = beliefs.select(sel)
    U = p.model.num_actions
    rows = sel.repeat_interleave(U)
    acts = torch.arange(U).repeat(sel.numel())
    x = propagate(p.model, beliefs.select(rows), acts)
    ob = outcome_branches(p.model, x, acts, 0.0)
    tot = torch.zeros(rows.numel(), dtype=torch.float64).index_add_(0, ob.row, ob.prob)
    assert torch.allclose(tot, torch.ones_like(tot), atol=1e-12)
    for f, v in enumerate(ob.posterior.val):
        assert torch.allclose(v.sum(1), torch.ones(v.shape[0], dtype=v.dtype), atol=1e-12)
    assert math.isclose(float(ob.dropped.max()), 0.0, abs_tol=1e-15)
    assert b.batch == sel.numel() and int(ob.count.sum()) == ob.row.numel() > rows.numel()
