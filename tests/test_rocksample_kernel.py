"""The compiled RockSample rollout (problems.rocksample_kernel): the same values (1e-12), the same random
numbers and the same decisions as the numpy walk; numpy when no compiler is there; bad input refused."""
import numpy as np
import pytest
import torch

import problems
from problems import rocksample_kernel as rk
from torchact.evaluators import ExactEFE
from torchact.leaf import rollout_values
from torchact.search import SearchConfig, search

needs_cc = pytest.mark.skipif(rk.load() is None, reason=rk.REASON or "no compiled rollout")


def _tree_beliefs(p, sims=60, seed=0):
    base = {k: v for k, v in p.defaults.items() if k != "simulations"}
    cfg = SearchConfig(**{**base, "search": "sophisticated", "simulations": sims})
    res = search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(seed),
                 prior=p.prior)
    t = res.tree
    ids = torch.arange(t.num_nodes)
    return t.read_beliefs(ids), t.depth[:t.num_nodes].clone()


def _both_backends(p, b, depth, seed):
    """``{backend: (values, evaluations, generator state after)}`` of the compiled and the numpy walk."""
    walker, out = p.model.rollout_walker, {}
    for backend in ("c", "numpy"):
        walker.backend = backend
        g = torch.Generator().manual_seed(seed)
        v, ne = rollout_values(p.model, ExactEFE(), p.prior, b, depth, dmax=18, delta=0.95, rollout_depth=None,
                               rollout="predicted", generator=g)
        out[backend] = (v, ne, g.get_state())
    walker.backend = "c"
    return out


@needs_cc
@pytest.mark.parametrize("heuristic", [True, False])
@pytest.mark.parametrize("n, k, layout, model", [(7, 8, "standard", "factorised"), (7, 8, "standard", "per-rock"),
                                                 (5, 3, "random", "unfactorised"), (5, 3, "random", "factorised")])
def test_compiled_walk_equals_numpy(n, k, layout, model, heuristic):
    p = problems.make("rocksample", n=n, k=k, layout=layout, model=model, heuristic=heuristic, preferences="task")
    walker = p.model.rollout_walker
    assert walker.backend == "c"
    b, depth = _tree_beliefs(p)
    assert b.batch > 20
    out = _both_backends(p, b, depth, seed=7)
    assert float((out["c"][0] - out["numpy"][0]).abs().max()) <= 1e-12
    assert out["c"][1] == out["numpy"][1] > 0                   # the same one-step evaluations
    assert torch.equal(out["c"][2], out["numpy"][2])            # the same random numbers drawn
    assert float(out["c"][0].abs().min()) > 0                   # real values, not zeros


@needs_cc
def test_compiled_walk_short_rollouts_and_tail():
    """``--rollout-depth 3``: rows stop at different steps (the horizon comes first for deep leaves)."""
    p = problems.make("rocksample", n=5, k=3, layout="random", heuristic=True, preferences="task")
    walker = p.model.rollout_walker
    b, depth = _tree_beliefs(p, sims=40)
    depth = (depth + torch.arange(depth.numel()) % 17).clamp_max(18)          # leaves from 0 to 18 steps left
    vals = []
    for backend in ("c", "numpy"):
        walker.backend = backend
        v, _ = rollout_values(p.model, ExactEFE(), p.prior, b, depth, dmax=18, delta=0.95, rollout_depth=3,
                              rollout="predicted", generator=torch.Generator().manual_seed(1))
        vals.append(v)
    assert float((vals[0] - vals[1]).abs().max()) <= 1e-12
    assert bool((vals[0][depth >= 18] == 0).all())                          # at the horizon: nothing left


@needs_cc
def test_compiled_search_takes_the_same_decision():
    p = problems.make("rocksample", heuristic=True, preferences="task")
    walker = p.model.rollout_walker
    base = {k: v for k, v in p.defaults.items() if k != "simulations"}
    cfg = SearchConfig(**{**base, "search": "sophisticated", "simulations": 160})
    res = {}
    for backend in ("c", "numpy"):
        walker.backend = backend
        res[backend] = search(p.model, p.model.initial_belief(), config=cfg,
                              generator=torch.Generator().manual_seed(3), prior=p.prior)
    assert res["c"].action == res["numpy"].action
    q1, q2 = res["c"].q, res["numpy"].q
    ok = ~torch.isnan(q1)
    assert torch.equal(ok, ~torch.isnan(q2))
    assert float((q1[ok] - q2[ok]).abs().max()) <= 1e-9
    assert res["c"].stats.tree_nodes == res["numpy"].stats.tree_nodes


def test_without_a_compiler_numpy_is_used(no_compiler):
    no_compiler(rk)
    assert rk.load() is None
    assert "not available" in rk.REASON and "no-such-cc" in rk.REASON
    p = problems.make("rocksample", n=3, k=2, layout="random", heuristic=True, preferences="task")
    assert p.model.rollout_walker.backend == "numpy"
    with pytest.raises(ImportError, match="not available"):
        problems.make("rocksample", n=3, k=2, layout="random", preferences="task", rollout_backend="c")


def test_bad_backend_and_bad_cells_refused():
    with pytest.raises(ValueError, match="rollout_backend must be one of"):
        problems.make("rocksample", n=3, k=2, layout="random", preferences="task", rollout_backend="fortran")
    lib = rk.load()
    if lib is None:
        pytest.skip(rk.REASON)
    p = problems.make("rocksample", n=3, k=2, layout="random", preferences="task")
    w = p.model.rollout_walker
    with pytest.raises(ValueError, match="rollout cells must be in"):
        rk.rollout(lib, w.np, k=2, U=7, cells=9, side=3, pos=np.array([10]), pg=np.full((1, 2), 0.5),
                   L=np.array([2]), u=np.zeros(14), dj=np.ones(2), prior=None, eps=1e-16)
    with pytest.raises(ValueError, match="uniforms"):
        rk.rollout(lib, w.np, k=2, U=7, cells=9, side=3, pos=np.array([1]), pg=np.full((1, 2), 0.5),
                   L=np.array([2]), u=np.zeros(3), dj=np.ones(2), prior=None, eps=1e-16)


def test_auto_model_follows_the_preferences():
    assert len(problems.make("rocksample", n=3, k=2, layout="random").model.sizes) == 1            # paper: joint
    assert len(problems.make("rocksample", n=3, k=2, layout="random", preferences="task").model.sizes) == 3


@needs_cc
@pytest.mark.parametrize("n, k, layout", [(7, 8, "standard"), (5, 3, "random"), (11, 11, "standard")])
def test_target_rule_compiled_equals_numpy(n, k, layout):
    """``--rollout-policy target``: the compiled walk equals the numpy walk (values, draws)."""
    p = problems.make("rocksample", n=n, k=k, layout=layout, heuristic=True, preferences="task",
                      rollout_policy="target")
    b, depth = _tree_beliefs(p, sims=40)
    out = _both_backends(p, b, depth, seed=5)
    assert float((out["c"][0] - out["numpy"][0]).abs().max()) <= 1e-12
    assert out["c"][1] == out["numpy"][1]
    assert torch.equal(out["c"][2], out["numpy"][2])


def test_target_rule_on_a_hand_made_row():
    """The rule's choices on RS(5,3)'s cells, against the closed form of its scores."""
    p = problems.make("rocksample", n=5, k=3, layout="random", heuristic=True, preferences="task",
                      rollout_policy="target")
    w, lay = p.model.rollout_walker, p.model.rollout_walker.layout
    n, tol, d = lay.n, p.prior.tol, 0.95
    (x0, y0), (x1, y1), _ = lay.rocks
    cell0 = y0 * n + x0
    pg = np.array([[1.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    pos = np.array([cell0, cell0, cell0])
    pref = w.preferred_target(pos, pg, tol)
    assert pref[0].nonzero()[0].tolist() == [4]                     # known good here: sample
    assert pref[1].nonzero()[0].tolist() == [5]                     # undecided here: check it
    assert pref[2].nonzero()[0].tolist() == [2]                     # nothing left: east, to the exit
    # away from every rock: the best of P_i d^(dist + 1) + d^(dist + n - x_i) and the exit's d^(n - x - 1)
    for cell in range(n * n):
        if cell in [r[1] * n + r[0] for r in lay.rocks]:
            continue
        x, y = cell % n, cell // n
        P = np.array([0.9, 0.6, 0.2])
        score = [P[i] * d ** (abs(rx - x) + abs(ry - y) + 1) + d ** (abs(rx - x) + abs(ry - y) + n - rx)
                 for i, (rx, ry) in enumerate(lay.rocks)]
        got = w.preferred_target(np.array([cell]), P[None, :], tol)[0]
        i = int(np.argmax(score))
        if score[i] > d ** (n - x - 1):
            rx, ry = lay.rocks[i]
            want = {a for a, ok in ((0, ry > y), (1, ry < y), (2, rx > x), (3, rx < x)) if ok}
        else:
            want = {2}
        assert set(got.nonzero()[0].tolist()) == want, (cell, score)
    assert w.preferred_target(np.array([n * n]), pg[:1], tol).all()  # the exit: every action


def test_target_rule_refuses_what_it_does_not_walk():
    """The target rule (the default policy under ``--preferences task``) needs the numpy or compiled walk of
    predicted beliefs: the torch backend, another ``--rollout-checks`` and sampled rollouts are refused with the
    flag to use, never silently walked by the heuristic rule."""
    with pytest.raises(ValueError, match="--rollout-backend torch use --rollout-policy heuristic"):
        problems.make("rocksample", n=3, k=2, layout="random", heuristic=True, preferences="task",
                      rollout_backend="torch")
    with pytest.raises(ValueError, match="--rollout-checks split applies to --rollout-policy heuristic"):
        problems.make("rocksample", n=3, k=2, layout="random", heuristic=True, preferences="task",
                      rollout_checks="split")
    p = problems.make("rocksample", n=3, k=2, layout="random", heuristic=True, preferences="task")
    assert p.model.rollout_walker.policy == "target"                      # the default
    with pytest.raises(ValueError, match="--rollout sampled use --rollout-policy heuristic"):
        p.model.rollout_walker(p.model.initial_belief(), p.prior, ExactEFE(), "sampled")
    q = problems.make("rocksample", n=3, k=2, layout="random", heuristic=True, preferences="task",
                      rollout_policy="heuristic", rollout_backend="torch", rollout_checks="predicted")
    assert q.model.rollout_walker(q.model.initial_belief(), q.prior, ExactEFE(), "predicted") is not None
    with pytest.raises(ValueError, match="rollout_policy must be one of|rollout policy must be one of"):
        problems.make("rocksample", n=3, k=2, layout="random", preferences="task", rollout_policy="greedy")
