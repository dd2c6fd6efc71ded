"""Best-first's bookkeeping in C (``torchact.node_kernel.TreeWalk``: the walkers' descent, their visits and
expansion actions, the incremental backup) and the node kernel's writes into the tree (``NodeKernel.commit``)
give the numpy path's numbers to the bit (issue 23, ninth landing)."""
import math

import numpy as np
import pytest
import torch

import problems
import torchact.sophisticated as so
from torchact import node_kernel
from torchact.efe import perceive
from torchact.search import search
from torchact.search_base import SearchConfig, gumbel_noise, gumbel_rows

FIELDS = ("V", "Q", "visits", "e_visits", "solved", "e_solved", "e_action", "e_node", "n_child", "child_start",
          "parent_edge", "depth", "prob", "G1", "terminal", "n_edges", "edge", "V0", "L0", "L", "QL", "rate")


def _libm_is_numpys() -> bool:
    """The C functions call libm's ``log`` / ``exp``; numpy's float64 ones are libm's but on machines where numpy
    has its own SIMD forms (AVX-512), which may differ in the last bit: there the numbers are held to 1e-12."""
    x = np.random.default_rng(0).uniform(1e-3, 60.0, 4000)
    return (all(np.log(x) == [math.log(v) for v in x])
            and all(np.exp(-x) == [math.exp(-v) for v in x]))


def _decide(p, root, cfg):
    r = search(p.model, root, config=cfg, generator=torch.Generator().manual_seed(5), prior=p.prior)
    t = r.tree
    n, m = t.num_nodes, t.num_edges
    out = {"q": r.q.numpy().copy(), "action": int(r.action)}
    for f in FIELDS:
        v = getattr(t, f)
        out[f] = v[:m].numpy().copy() if f in t._EDGE_FIELDS else v[:n].numpy().copy()
    out["beliefs"] = [v[:n].numpy().copy() for v in t.belief_val]
    return out


def _start(name, **opts):
    p = problems.make(name, **opts)
    return p, perceive(p.model, p.model.initial_belief(), None, p.env.reset(0))


def _config(p, **extra):
    kw = {k: v for k, v in p.defaults.items() if k in SearchConfig.__dataclass_fields__}
    kw.pop("seconds", None)
    kw.update(search="sophisticated", anytime="best-first", simulations=300, expand="one")
    kw.update(extra)
    return SearchConfig(**kw)


CASES = [("rocksample", {"n": 7, "k": 8, "model": "factorised"}),
         ("rocksample", {"n": 5, "k": 3, "layout": "random", "model": "factorised", "heuristic": True,
                         "preferences": "task"}),
         ("pomdp", {"file": "examples/cheese.pomdp"}),     # edges of up to 6 outcomes: the backup's sums
         ("tmaze", {})]


@pytest.mark.parametrize("name,opts", CASES)
@pytest.mark.parametrize("extra", [{}, {"batch": 1}, {"widen": 1.0}, {"kappa": 0.0}])
def test_the_compiled_descent_and_backup_give_the_numpy_paths_bits(name, opts, extra, monkeypatch):
    if node_kernel.load() is None:
        pytest.skip(node_kernel.REASON)
    p, root = _start(name, **opts)
    cfg = _config(p, **extra)
    fast = _decide(p, root, cfg)
    monkeypatch.setattr(so, "walk_for", lambda *a, **k: None)        # select / visit / expansion_actions / backup
    slow = _decide(p, root, cfg)
    exact = _libm_is_numpys()
    for k in fast:
        for a, b in (zip(fast[k], slow[k]) if k == "beliefs" else [(fast[k], slow[k])]):
            if exact or a.dtype != np.float64:
                assert np.array_equal(a, b, equal_nan=True), k
            else:
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, equal_nan=True)
    assert fast["e_visits"].sum() > 300                             # the walkers passed edges (visits counted)


@pytest.mark.parametrize("name,opts", CASES[:2])
@pytest.mark.parametrize("extra", [{}, {"anytime": "deepening", "leaf": "zero"}, {"anytime": "bounds"}])
def test_the_kernels_writes_into_the_tree_are_the_numpy_paths(name, opts, extra, monkeypatch):
    """TORCHACT_NODE_KERNEL=0: the whole search on numpy (expansion, tree writes, the children's values with
    the horizon / zero leaf or the task's rollout, descent, backup)."""
    if node_kernel.load() is None:
        pytest.skip(node_kernel.REASON)
    p, root = _start(name, **opts)
    cfg = _config(p, **extra)
    fast = _decide(p, root, cfg)
    monkeypatch.setenv("TORCHACT_NODE_KERNEL", "0")
    slow = _decide(p, root, cfg)
    for k in ("action", "e_action", "e_node", "n_child", "child_start", "parent_edge", "depth", "edge", "n_edges",
              "visits", "e_visits", "solved", "terminal"):
        assert np.array_equal(fast[k], slow[k]), k
    for k in ("q", "V", "Q", "prob", "G1", "V0", "L0", "L", "QL", "rate"):                            # the kernel's numbers: to 1e-12
        np.testing.assert_allclose(fast[k], slow[k], rtol=0, atol=1e-12, equal_nan=True)
    for a, b in zip(fast["beliefs"], slow["beliefs"]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_gumbel_rows_are_gumbel_noise_rows_and_leave_the_generator_where_it_did():
    shape = (34, 16, 13)
    for rows in (0, 1, 5, 32, 33, 40):
        g1, g2 = torch.Generator().manual_seed(rows), torch.Generator().manual_seed(rows)
        full = gumbel_noise(shape, g1)
        part = gumbel_rows(shape, g2, rows)
        r = min(rows, shape[0] - 1)
        assert part.shape == (r + 1, 16, 13)
        assert torch.equal(part[:r], full[:r]) and torch.equal(part[-1], full[-1])
        assert torch.equal(torch.rand(3, generator=g1), torch.rand(3, generator=g2))   # the same stream after


def test_the_walk_is_built_for_best_first_alone(monkeypatch):
    if node_kernel.load() is None:
        pytest.skip(node_kernel.REASON)
    p, root = _start("tmaze")
    made = []
    real = so.walk_for
    monkeypatch.setattr(so, "walk_for", lambda *a: made.append(a) or real(*a))
    for anytime in ("best-first", "deepening", "bounds"):
        search(p.model, root, config=_config(p, anytime=anytime, simulations=20),
               generator=torch.Generator().manual_seed(0))
    assert len(made) == 1
    monkeypatch.setenv("TORCHACT_NODE_KERNEL", "0")
    assert node_kernel.walk_for(p.model, 8) is None


def test_without_a_compiler_best_first_runs_on_numpy(no_compiler):
    no_compiler(node_kernel)
    p, root = _start("tmaze")
    assert node_kernel.walk_for(p.model, 8) is None and "not available" in node_kernel.REASON
    r = search(p.model, root, config=_config(p, simulations=40), generator=torch.Generator().manual_seed(0))
    assert r.stats["simulations"] == 40


def test_the_kernels_values_with_absorbing_continue_are_the_numpy_paths(monkeypatch):
    """The children on absorbing beliefs (the exit) valued ``min_a G1`` to the horizon after the C values."""
    if node_kernel.load() is None:
        pytest.skip(node_kernel.REASON)
    p, root = _start("rocksample", n=5, k=3, layout="random", model="factorised")
    for _ in range(3):                                                 # three steps east: the exit is near
        root = perceive(p.model, root, 2, p.env.step(2).observation)
    cfg = _config(p, absorbing="continue", simulations=600)
    seen = []
    real = so._Search.absorbed_values
    monkeypatch.setattr(so._Search, "absorbed_values", lambda self, n0, a, *r: seen.append(a.size) or real(self, n0, a, *r))
    fast = _decide(p, root, cfg)
    assert sum(seen) > 0                                               # the exit was reached on the C path
    monkeypatch.setenv("TORCHACT_NODE_KERNEL", "0")
    slow = _decide(p, root, cfg)
    for k in ("action", "e_action", "n_child", "edge", "solved", "terminal"):
        assert np.array_equal(fast[k], slow[k]), k
    for k in ("q", "V", "Q", "V0", "L0", "QL", "rate"):
        np.testing.assert_allclose(fast[k], slow[k], rtol=0, atol=1e-12, equal_nan=True)
