"""The speed-ups of issue 13 change no number: fast paths against their reference forms, bit for bit, and the
model's derived tables (issue 16)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import problems
import importlib
from torchact.model import (LN_FLOOR, LN_FLOOR_OUTCOME, LN_IMPOSSIBLE, Belief, Cond, GenerativeModel, _Cond,
                            safe_log)

efe = importlib.import_module("torchact.efe")  # the module (torchact.efe is also a function's name)


def _reference_joint(belief, parents, sizes):
    """The mean-field joint as the product of the gathered entries (the form before issue 13)."""
    _, strides, v, li = efe._joint_entries(belief, parents, sizes)
    return (li * strides.view(1, -1, 1)).sum(1), v.prod(1)


@pytest.mark.parametrize("dense_mask", [(True, True, True), (False, True, True), (True, False, True),
                                        (False, False, True), (True, True, False)])
def test_joint_chain_is_bit_identical_to_the_gathered_product(dense_mask):
    g = torch.Generator().manual_seed(3)
    B, sizes = 11, (5, 2, 3)
    vals, idxs = [], []
    for s, dense in zip(sizes, dense_mask):
        if dense:
            v = torch.rand(B, s, generator=g, dtype=torch.float64)
            vals.append(v / v.sum(1, keepdim=True))
            idxs.append(None)
        else:
            K = 2
            v = torch.rand(B, K, generator=g, dtype=torch.float64)
            vals.append(v / v.sum(1, keepdim=True))
            idxs.append(torch.stack([torch.randperm(s, generator=g)[:K] for _ in range(B)]))
    b = Belief(vals, idxs)
    parents = (0, 1, 2)
    i, v = efe.joint(b, parents, sizes)
    ri, rv = _reference_joint(b, parents, sizes)
    assert i.shape == ri.shape == (B, v.shape[1])
    assert torch.equal(i, ri) and torch.equal(v, rv)


def test_joint_chain_on_rocksample_factorised_beliefs():
    p = problems.make("rocksample", model="factorised")
    m = p.model
    obs = p.env.reset(0)
    root = efe.perceive(m, m.initial_belief(), None, obs)
    kids = efe.propagate(m, Belief([v.expand(m.num_actions, -1) for v in root.val],
                                   [None if i is None else i.expand(m.num_actions, -1) for i in root.idx]),
                         torch.arange(m.num_actions))
    cond = m.A[1]
    i, v = efe.joint(kids, cond.parents, cond.sizes)
    ri, rv = _reference_joint(kids, cond.parents, cond.sizes)
    assert torch.equal(i, ri) and torch.equal(v, rv)


def test_cond_is_public_and_the_old_name_still_works():
    assert _Cond is Cond
    m = problems.make("tmaze").model
    assert all(isinstance(c, Cond) for c in m.A + m.B)


def test_safe_log_floors_and_impossible_values():
    x = torch.tensor([0.0, 1e-320, 0.5, 1.0], dtype=torch.float64)
    assert torch.equal(safe_log(x, LN_FLOOR_OUTCOME), torch.log(x.clamp_min(1e-16)))
    y = safe_log(x, LN_FLOOR, LN_IMPOSSIBLE)
    assert y[0] == -1e30 and y[1] == np.log(1e-300) and y[2] == np.log(0.5) and y[3] == 0
    n = safe_log(x.numpy(), LN_FLOOR, -np.inf)
    assert n[0] == -np.inf and n[1] == np.log(1e-300) and n[2] == np.log(0.5)


def test_model_owns_its_derived_tables():
    m = problems.make("rocksample", model="factorised").model
    groups = [g.members for g in m.transition_groups]
    assert sorted(f for g in groups for f in g) == list(range(len(m.sizes)))
    rocks = [g for g in m.transition_groups if len(g.members) > 1]
    assert len(rocks) == 1 and rocks[0].members == list(range(1, 9))
    assert rocks[0].index.shape[0] == 8 * m.B[1].table.index.shape[0]
    assert m.injective[1] is None                              # a dense factor: never coalesced
    inj = m.injective[0]                                       # the sparse position: a deterministic map
    assert inj is not None and inj.shape == (m.num_actions,)
    u = problems.make("rocksample").model
    # "sample" merges a good rock with a bad one at the rock's cell; checks are the identity
    assert not bool(u.injective[0][4]) and bool(u.injective[0][5:].all())
    assert "_transition_groups_cache" not in vars(m) and "_injective_cache" not in vars(m)


def test_derive_tables_is_called_by_the_constructor():
    m = GenerativeModel.from_dense(A=[np.eye(2)], B=np.stack([np.eye(2), np.eye(2)[::-1]]), D=[0.5, 0.5])
    assert [g.members for g in m.transition_groups] == [[0]]


def test_search_stats_is_typed_and_reads_as_the_former_dict():
    from torchact.search import SearchConfig, SearchStats, search
    p = problems.make("tmaze")
    root = p.model.initial_belief()
    for kind in ("paper", "sophisticated"):
        # share_depths off: shared across depths the T-maze's belief graph closes at 20 edges, before the budget
        res = search(p.model, root, config=SearchConfig(simulations=30, batch=4, search=kind, share_depths=False),
                     generator=torch.Generator().manual_seed(0))
        st = res.stats
        assert isinstance(st, SearchStats) and st.simulations == st["simulations"] == 30
        assert st.get("evaluations") == st.evaluations and dict(st) == st.as_dict()
        assert ("solved" in st) == (kind == "sophisticated") and ("tree_edges" in st) == (kind == "sophisticated")
        with pytest.raises(KeyError):
            st["nothing"]
        s = res.tree.summary()
        U = p.model.num_actions
        assert len(s["visits"]) == len(s["value"]) == len(s["policy"]) == U
        assert abs(sum(s["policy"]) - 1) < 1e-12 and s["nodes"] == st.tree_nodes
        assert s["policy"] == res.policy.tolist()        # the search's own root rule (efe, gamma 1)
        assert [v is None for v in s["value"]] == [bool(x) for x in torch.isnan(res.q).tolist()]


def _reference_coalesce(rows, cols, vals, B, size):
    """The global-unique form of efe._coalesce (before issue 13), the oracle of its row-sorted form."""
    keep = vals > 0
    rows, cols, vals = rows[keep], cols[keep], vals[keep]
    uniq, inv = torch.unique(rows * size + cols, sorted=True, return_inverse=True)
    summed = torch.zeros(uniq.numel(), dtype=vals.dtype).index_add_(0, inv, vals)
    r = uniq // size
    counts = torch.bincount(r, minlength=B)
    K = max(int(counts.max()) if counts.numel() else 1, 1)
    slot = torch.arange(uniq.numel()) - (torch.cumsum(counts, 0) - counts)[r]
    out_i, out_v = torch.zeros(B, K, dtype=torch.long), torch.zeros(B, K, dtype=vals.dtype)
    out_i[r, slot] = uniq % size
    out_v[r, slot] = summed
    return out_i, out_v


@pytest.mark.parametrize("seed", range(6))
def test_row_coalesce_is_bit_identical_to_the_global_unique(seed):
    g = torch.Generator().manual_seed(seed)
    n, W, size = 7, [23, 1][seed % 2], [5, 40, 1000][seed % 3]
    ci = torch.randint(0, size, (n, W), generator=g)
    w = torch.rand(n, W, generator=g, dtype=torch.float64)
    w[torch.rand(n, W, generator=g) < 0.3] = 0                       # padding / impossible entries
    w[seed % n] = 0                                                   # a row with nothing left
    r = torch.arange(n).unsqueeze(1).expand(-1, W)
    ri, rv = _reference_coalesce(r.reshape(-1), ci.reshape(-1), w.reshape(-1), n, size)
    i, v = efe._coalesce(ci, w, size)
    assert torch.equal(i, ri) and torch.equal(v, rv)


def test_default_threads_follows_the_measured_crossover(monkeypatch):
    S = importlib.import_module("torchact.search_base")
    m = problems.make("tmaze").model
    monkeypatch.setattr(S, "TWO_THREADS_FROM_BATCH", None)
    assert S.default_threads(m, 16) == 1 and S.default_threads(m, 4096) == 1
    monkeypatch.setattr(S, "TWO_THREADS_FROM_BATCH", 64)
    monkeypatch.setattr(S.os, "cpu_count", lambda: 2)
    assert S.default_threads(m, 16) == 1 and S.default_threads(m, 64) == 2
    monkeypatch.setattr(S.os, "cpu_count", lambda: 1)
    assert S.default_threads(m, 64) == 1


def test_joint_entries_of_one_parent_are_its_entries():
    g = torch.Generator().manual_seed(1)
    v = torch.rand(4, 3, generator=g, dtype=torch.float64)
    i = torch.randint(0, 9, (4, 3), generator=g)
    for b in (Belief([v], [i]), Belief([v], [None])):
        cols, strides, jv, js = efe._joint_entries(b, (0,), (9 if b.idx[0] is not None else 3,))
        assert jv.shape == js.shape == (4, 1, 3) and torch.equal(jv[:, 0], v)
        assert torch.equal(js[:, 0], i if b.idx[0] is not None else torch.arange(3).expand(4, 3))
        assert torch.equal(cols, torch.arange(3).view(1, 3))


def test_benchmark_arms_alternate_and_report_medians():
    from benchmarks.throughput import run_arms
    calls = []

    def arm(label, rates):
        it = iter(rates)

        def f(**req):
            calls.append(label)
            return {"sims_per_s": next(it), "seconds": 1.0, "req": req}
        return f

    out = run_arms({"a": arm("a", [0, 1, 5, 3, 9]), "b": arm("b", [0, 2, 2, 7, 8])}, {"x": 1}, repeat=4)
    assert calls == ["a", "b", "a", "b", "b", "a", "a", "b", "b", "a"]   # warm-up, then alternating rounds
    assert out["a"]["sims_per_s"] == 4.0 and out["b"]["sims_per_s"] == 4.5   # medians of the timed rounds
    assert out["a"]["sims_per_s_all"] == [1, 5, 3, 9] and out["a"]["req"] == {"x": 1}
