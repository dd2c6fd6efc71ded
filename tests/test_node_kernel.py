"""The fused node kernel (torchact.node_kernel, issue 23): on every belief of real sophisticated-search trees
(RS(7,8) standard and a random RS(5,3) layout, the factorised model, both preference modes) and every action,
the prediction, ``G1`` (eq. 8-9) and the outcome branches (rows, outcomes, probabilities, posteriors, counts,
dropped mass: eq. 5) equal the numpy path's (propagate, ExactEFE, outcome_branches) to 1e-12; the search with
the kernel decides as the search without it; a model of another shape and a missing compiler fall back."""
from types import SimpleNamespace

import pytest
import torch

import problems
from torchact import node_kernel as nk
from torchact.efe import efe, outcome_branches, perceive, propagate
from torchact.search import search
from torchact.search_base import SearchConfig
from torchact.sophisticated import _Search

TOL = 1e-12


def _need_kernel():
    if nk.load() is None:
        pytest.skip(nk.REASON)


def _problem(layout, preferences):
    n, k = (7, 8) if layout == "standard" else (5, 3)
    p = problems.make("rocksample", n=n, k=k, model="factorised", preferences=preferences, layout=layout,
                      heuristic=True)
    root = perceive(p.model, p.model.initial_belief(), None, p.env.reset(0))
    return p, root


def _tree(p, root, monkeypatch, sims=600):
    monkeypatch.setenv("TORCHACT_NODE_KERNEL", "0")   # the tree of the numpy path
    cfg = SearchConfig(simulations=sims, batch=16, search="sophisticated")
    r = search(p.model, root, config=cfg, generator=torch.Generator().manual_seed(0), prior=p.prior)
    monkeypatch.setenv("TORCHACT_NODE_KERNEL", "1")
    return r


@pytest.mark.parametrize("preferences", ["paper", "task"])
@pytest.mark.parametrize("layout", ["standard", "random"])
def test_kernel_equals_numpy_on_every_belief_of_a_tree(layout, preferences, monkeypatch):
    _need_kernel()
    p, root = _problem(layout, preferences)
    model = p.model
    t = _tree(p, root, monkeypatch).tree
    U = model.num_actions
    rows = torch.arange(t.num_nodes).repeat_interleave(U)
    acts = torch.arange(U).repeat(t.num_nodes)
    pb = t.read_beliefs(rows)
    kern = nk.for_model(model)
    assert kern is not None
    g1k, pred, (row, prob, out, post, count, dropped) = kern.expand(pb, acts.numpy(), 1e-3)
    x = propagate(model, pb, acts)
    g1 = efe(model, pb, acts, x).double()
    ob = outcome_branches(model, x, acts, 1e-3)
    assert t.num_nodes > 300 and ob.row.numel() > rows.numel()   # real branching: checks read outcomes
    assert torch.equal(ob.row, row) and torch.equal(ob.outcome, out) and torch.equal(ob.count, count)
    assert float((g1 - g1k).abs().max()) <= TOL
    assert float((ob.prob - prob).abs().max()) <= TOL
    assert float((ob.dropped - dropped).abs().max()) <= TOL
    for a, b in zip(x.dense(model.sizes), pred.dense(model.sizes)):
        assert float((a - b).abs().max()) <= TOL
    for a, b in zip(ob.posterior.dense(model.sizes), post.dense(model.sizes)):
        assert float((a - b).abs().max()) <= TOL
    # the kernel's merge of equal posteriors is the search's (sophisticated._Search.merged)
    row_m, prob_m, out_m, post_m, count_m = _Search.merged(SimpleNamespace(compare=True, model=model), ob, rows.numel())
    _, _, (row_k, prob_k, out_k, post_k, count_k, _) = kern.expand(pb, acts.numpy(), 1e-3, merge=True)
    assert torch.equal(row_m, row_k) and torch.equal(out_m, out_k) and torch.equal(count_m, count_k)
    assert float((prob_m - prob_k).abs().max()) <= TOL
    for a, b in zip(post_m.dense(model.sizes), post_k.dense(model.sizes)):
        assert float((a - b).abs().max()) <= TOL


@pytest.mark.parametrize("anytime", ["deepening", "best-first"])
def test_search_with_the_kernel_decides_as_without(anytime, monkeypatch):
    _need_kernel()
    p, root = _problem("standard", "paper")
    cfg = SearchConfig(simulations=400, batch=16, search="sophisticated", anytime=anytime)
    out = {}
    for flag in ("0", "1"):
        monkeypatch.setenv("TORCHACT_NODE_KERNEL", flag)
        out[flag] = search(p.model, root, config=cfg, generator=torch.Generator().manual_seed(3), prior=p.prior)
    q0, q1 = out["0"].q, out["1"].q
    ok = ~torch.isnan(q0)
    assert torch.equal(ok, ~torch.isnan(q1)) and float((q0[ok] - q1[ok]).abs().max()) <= 1e-9
    assert out["0"].action == out["1"].action
    assert out["0"].stats.tree_nodes == out["1"].stats.tree_nodes
    assert out["0"].stats.evaluations == out["1"].stats.evaluations


def test_other_shapes_and_no_compiler_fall_back(no_compiler):
    for model in ("unfactorised", "per-rock"):
        p = problems.make("rocksample", n=5, k=3, layout="random", model=model)
        assert nk._shape(p.model) is not None and nk.for_model(p.model) is None
    tmaze = problems.make("tmaze")
    assert nk.for_model(tmaze.model) is None
    no_compiler(nk)
    p, root = _problem("random", "paper")
    assert nk.for_model(p.model) is None
    assert "not available" in nk.REASON and "no-such-cc" in nk.REASON
    r = search(p.model, root, config=SearchConfig(simulations=64, batch=16, search="sophisticated"),
               generator=torch.Generator().manual_seed(0), prior=p.prior)
    assert r.stats.simulations == 64


def test_an_uncertain_gate_is_left_to_numpy():
    _need_kernel()
    p, root = _problem("random", "paper")
    kern = nk.for_model(p.model)
    b = root.select(torch.zeros(2, dtype=torch.long))
    v, i = b.val[0], b.idx[0]
    b.val[0] = torch.tensor([[0.5, 0.5], [1.0, 0.0]], dtype=v.dtype)
    b.idx[0] = torch.stack([i[:, 0], (i[:, 0] + 1) % p.model.sizes[0]], 1)
    assert kern.gates(b) is None
    assert kern.expand(b, torch.zeros(2, dtype=torch.long).numpy(), 1e-3) is None


def test_all_unused_actions_is_expansion_actions_all():
    """The deepening expansion's action list (expansion_actions' "all" without noise, ``noise=None``) is
    expansion_actions' "all" with zero noise: the same parents and actions on random trees with forbidden and
    tied actions."""
    import numpy as np

    from torchact.search_base import expansion_actions
    from torchact.tree import UNVISITED
    rng = np.random.default_rng(0)
    for _ in range(500):
        N, U = 30, int(rng.integers(1, 14))
        edge = np.where(rng.random((N, U)) < 0.5, UNVISITED, 1)
        ln = np.where(rng.random((N, U)) < 0.2, -np.inf, rng.choice([0.0, -1.0, -3.0, np.log(0.3)], (N, U)))
        nodes = rng.choice(N, size=int(rng.integers(1, 20)), replace=bool(rng.integers(2)))
        p1, a1 = expansion_actions(nodes, edge, ln, np.zeros((nodes.size, U)), "all")
        p2, a2 = expansion_actions(nodes, edge, ln, None, "all")
        assert np.array_equal(p1, p2) and np.array_equal(a1, a2)
