"""The fused RockSample rollout (issue 22; problems.rocksample.RockSampleRollout): the rollout leaf stepped on
(cell, rock marginals) gives the generic walk's values (torchact.leaf) on the same seeds, draws the same random
numbers, and stands aside wherever it does not apply."""
import numpy as np
import pytest
import torch

import problems
from torchact.efe import perceive
from torchact.evaluators import ExactEFE
from torchact.leaf import rollout_values


def _beliefs(p, seed, steps=14):
    """Posteriors along a seeded episode of random moves, checks and samples (real, non-product-looking beliefs)."""
    obs = p.env.reset(seed)
    b = perceive(p.model, p.model.initial_belief(), None, obs)
    rng = np.random.default_rng(seed)
    out = [b]
    U = p.model.num_actions
    for _ in range(steps):
        u = int(rng.integers(0, U)) if rng.random() < 0.5 else int(rng.integers(5, U))
        r = p.env.step(u)
        if r.done:
            break
        b = perceive(p.model, b, u, r.observation)
        out.append(b)
    return out


def _batch(p, beliefs):
    dense = [b.dense(p.model.sizes) for b in beliefs]
    return p.model.belief_from_dense([torch.cat([d[f] for d in dense]) for f in range(len(p.model.sizes))])


def _both(p, belief, depth, rollout_depth, prior):
    out = []
    for fused in (True, False):
        g = torch.Generator().manual_seed(11)
        v, n_eval = rollout_values(p.model, ExactEFE(), prior, belief, depth, dmax=18, delta=0.95,
                                   rollout_depth=rollout_depth, rollout="predicted", generator=g, fused=fused)
        out.append((v, n_eval, torch.rand(3, generator=g)))                  # the generator's state after it
    return out


@pytest.mark.parametrize("model,heuristic,rollout_depth,backend", [
    ("factorised", True, None, "numpy"), ("factorised", True, 4, "torch"), ("factorised", False, None, "torch"),
    ("per-rock", True, None, "torch"), ("per-rock", False, 4, "numpy"), ("per-rock", True, 4, "numpy")])
def test_fused_equals_generic_factored(model, heuristic, rollout_depth, backend):
    p = problems.make("rocksample", model=model, heuristic=heuristic, preferences="task", rollout_policy="heuristic", rollout_checks="predicted")
    p.model.rollout_walker.backend = backend
    b = _batch(p, _beliefs(p, 3, 10) + _beliefs(p, 4, 10))
    depth = torch.arange(b.batch) % 5
    (v1, n1, r1), (v2, n2, r2) = _both(p, b, depth, rollout_depth, p.prior)
    assert n1 == n2 and torch.equal(r1, r2)
    assert (v1 - v2).abs().max().item() < 1e-12
    assert v1.std().item() > 1.0                                              # the leaves do differ


def test_fused_equals_generic_unfactorised_uniform():
    """The unfactorised model (joint beliefs) without a heuristic: G1 is linear in the belief through one
    marginal, so the closed form holds for any joint belief (to 1e-13 relative)."""
    p = problems.make("rocksample", heuristic=False, preferences="task", rollout_policy="heuristic", rollout_checks="predicted")
    for b in _beliefs(p, 5, 9)[::3]:
        (v1, n1, r1), (v2, n2, r2) = _both(p, b, torch.tensor([1]), None, None)
        assert n1 == n2 and torch.equal(r1, r2)
        assert abs(v1.item() - v2.item()) <= 1e-13 * abs(v2.item())


def test_fused_unfactorised_equals_generic_factorised():
    """With the heuristic on the unfactorised model: the fused walk on the joint belief equals the generic
    walk on the factorised model's belief with the same marginals (the exact reference: there a rock at 1/2
    stays at 1/2; the generic walk on the joint re-reads it as 1/2 +- 4e-16, see RockSampleRollout)."""
    pu = problems.make("rocksample", heuristic=True, preferences="task", rollout_policy="heuristic", rollout_checks="predicted")
    pf = problems.make("rocksample", model="factorised", heuristic=True, preferences="task", rollout_policy="heuristic", rollout_checks="predicted")
    for b in _beliefs(pu, 6, 9)[::3]:
        pos, pg = pu.prior.marginals(b)
        bf = pf.model.belief_from_dense([torch.nn.functional.one_hot(pos, 50).to(torch.float64)]
                                        + [torch.stack([1 - pg[:, i], pg[:, i]], 1) for i in range(8)])
        vs = []
        for p, bb, fused in ((pu, b, True), (pf, bf, False)):
            g = torch.Generator().manual_seed(11)
            vs.append(rollout_values(p.model, ExactEFE(), p.prior, bb, torch.tensor([1]), dmax=18, delta=0.95,
                                     rollout_depth=None, rollout="predicted", generator=g, fused=fused)[0].item())
        assert abs(vs[0] - vs[1]) <= 1e-10 * abs(vs[1])


def test_preferred_numpy_equals_torch():
    """The heuristic's preferred set on numpy arrays (the fused walk's) is :meth:`preferred`'s, on random
    marginals with exact 0.5s and known-good / known-bad rocks mixed in, on every cell and the exit."""
    p = problems.make("rocksample", model="factorised", heuristic=True, preferences="task", rollout_policy="heuristic", rollout_checks="predicted")
    rng = np.random.default_rng(0)
    B, k = 400, 8
    pg = rng.choice([0.0, 0.5, 0.997, 1.0, 0.3, 0.7], size=(B, k))
    pg = np.where(rng.random((B, k)) < 0.5, rng.random((B, k)), pg)
    pos = rng.integers(0, 50, size=B)
    want = p.prior.preferred(torch.as_tensor(pos), torch.as_tensor(pg)).numpy()
    assert (p.prior.preferred_numpy(pos, pg) == want).all()
    assert 0 < want.mean() < 1


def test_fused_stands_aside():
    p = problems.make("rocksample", model="factorised", heuristic=True, preferences="task", rollout_policy="heuristic", rollout_checks="predicted")
    b = p.model.initial_belief()
    hook = p.model.rollout_walker
    assert hook(b, p.prior, ExactEFE(), "predicted") is not None
    assert hook(b, p.prior, ExactEFE(), "sampled") is not None               # numpy: sampled readings too
    p.model.rollout_walker.backend = "torch"
    assert hook(b, p.prior, ExactEFE(), "sampled") is None                   # torch: the generic walk
    p.model.rollout_walker.backend = "numpy"

    class Other(ExactEFE):
        pass
    assert hook(b, p.prior, Other(), "predicted") is None                    # another evaluator
    assert hook(b, lambda m, bb: torch.zeros(bb.batch, m.num_actions), ExactEFE(), "predicted") is None
    assert not hasattr(problems.make("rocksample", n=3, k=2, layout="random", preferences="paper").model, "rollout_walker")
    assert not hasattr(problems.make("rocksample", n=3, k=2, layout="random", preferences="task", rollout_policy="heuristic", fused_rollout=False).model,
                       "rollout_walker")
    assert not hasattr(problems.make("rocksample", n=3, k=2, layout="random", model="factorised", preferences="task", rollout_policy="heuristic",
                                     joint_tables=True).model,
                       "rollout_walker")


def test_fused_search_same_decision():
    """A seeded sophisticated search on the factorised model takes the same root q with the numpy and the torch
    fused walks and with ``--no-fused-rollout`` (the generic walk)."""
    from torchact.search import SearchConfig, search
    qs = []
    for backend in ("numpy", "torch", None):
        p = problems.make("rocksample", model="factorised", heuristic=True, preferences="task", rollout_policy="heuristic",
                          fused_rollout=backend is not None, rollout_checks="predicted")
        if backend is not None:
            p.model.rollout_walker.backend = backend
        cfg = SearchConfig(**{**p.defaults, "search": "sophisticated", "simulations": 40})
        r = search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(2),
                   prior=p.prior)
        qs.append(r.q)
    assert (qs[0] - qs[1]).abs().max().item() < 1e-10
    assert (qs[0] - qs[2]).abs().max().item() < 1e-10
    assert qs[0].std().item() > 0.1


def test_fused_sampled_reading_is_the_posterior():
    """``rollout="sampled"`` on the fused walk: a check draws its reading with probability P(o | b, a) and the
    rock's marginal becomes perceive's posterior after that reading (eq. 5)."""
    p = problems.make("rocksample", model="factorised", heuristic=False, preferences="task", rollout_policy="heuristic", rollout_checks="predicted")
    b0 = p.model.initial_belief()
    n = 4000
    walk = p.model.rollout_walker(b0.select(torch.zeros(n, dtype=torch.long)), None, ExactEFE(), "sampled")
    g = torch.Generator().manual_seed(5)
    pg_before = walk.pg.copy()
    walk.step(torch.zeros(n, dtype=torch.long), g)
    a = torch.rand(n, 13, generator=torch.Generator().manual_seed(5), dtype=torch.float64).argmax(1).numpy()   # pick's draw
    i = 3                                                                     # check-3 from the start cell
    rows = np.flatnonzero(a == 5 + i)
    assert rows.size > 200
    post = walk.pg[rows, i]
    want = {}
    for o in (1, 2):                                                          # good, bad
        q = perceive(p.model, b0, 5 + i, [21, o, None])
        want[o] = float(q.dense(p.model.sizes)[1 + i][0, 1])
    assert np.all(np.isclose(post, want[1], rtol=0, atol=1e-12) | np.isclose(post, want[2], rtol=0, atol=1e-12))
    frac_good = np.mean(np.isclose(post, want[1], rtol=0, atol=1e-12))
    assert abs(frac_good - 0.5) < 4 * np.sqrt(0.25 / rows.size)               # P(good) = 1/2 at P = 1/2
    others = np.setdiff1d(np.arange(8), [i])
    assert np.array_equal(walk.pg[rows][:, others], pg_before[rows][:, others])


def _one_rock(checks):
    """RS(3, 1) with the rover on the rock's cell and the rock at 1/2: the heuristic checks it (one preferred
    action), then samples it if good, then walks east to the exit (one preferred action at every step)."""
    from problems.rocksample import Layout, RockSampleHeuristic, RockSampleRollout, build_factorised
    lay = Layout(n=3, start=(0, 1), rocks=((0, 1),))
    m = build_factorised(lay, 1.0, preferences="task")
    m.rollout_walker = RockSampleRollout(lay, m, checks=checks)
    prior = RockSampleHeuristic(lay, True)
    pos = torch.zeros(1, 10, dtype=torch.float64)
    pos[0, lay.cell(0, 1)] = 1.0

    def belief(p_good):
        reader = RockSampleHeuristic(lay, True)
        for rock in ([[p_good, 1 - p_good]], [[1 - p_good, p_good]]):
            b = m.belief_from_dense([pos, torch.tensor(rock, dtype=torch.float64)])
            if abs(reader.marginals(b)[1][0, 0].item() - p_good) < 1e-9:
                return b
        raise AssertionError("no rock ordering gives the marginal")

    def value(b, depth, dmax):
        v, _ = rollout_values(m, ExactEFE(), prior, b, torch.tensor([depth]), dmax=dmax, delta=0.95,
                              rollout_depth=None, rollout="predicted", generator=torch.Generator().manual_seed(0))
        return v.item()
    return m, belief, value


@pytest.mark.parametrize("p_good", [0.5, 0.3, 0.8])
def test_rollout_checks_closed_form(p_good):
    """``--rollout-checks``: an on-cell check (an exact reading) in the fused walk. ``split``: V(b) = G1(check) +
    delta (P V(b | good) + (1 - P) V(b | bad)), the two posteriors walked by the predicted walk (P is 0 or 1
    there, so no further split); ``expected``: V(b) = G1(check) + delta (V(b | bad) + P (ln C_r[0] - ln C_r[+10]))
    (a good sample's risk, expected, on the walk that moves on). ``predicted`` keeps P and checks to the horizon."""
    delta, dmax = 0.95, 7
    m, belief, value_pred = _one_rock("predicted")
    b, good, bad = belief(p_good), belief(1.0), belief(0.0)
    g_check = value_pred(b, dmax - 1, dmax)                                  # one step: the check's G1
    v_good, v_bad = value_pred(good, 1, dmax), value_pred(bad, 1, dmax)
    lnCr = m.lnC[-1].to(torch.float64)
    _, _, value_split = _one_rock("split")
    _, _, value_exp = _one_rock("expected")
    split = g_check + delta * (p_good * v_good + (1 - p_good) * v_bad)
    expected = g_check + delta * (v_bad + p_good * (lnCr[1] - lnCr[2]).item())
    assert abs(value_split(b, 0, dmax) - split) < 1e-10
    assert abs(value_exp(b, 0, dmax) - expected) < 1e-10
    assert v_good < v_bad - 9.0                                              # the good rock is worth ~c * 10 nats
    assert value_split(b, 0, dmax) < value_pred(b, 0, dmax) - 3.0 * p_good   # predicted: the rock at nothing


def test_rollout_checks_split_seeded():
    """The split walk on RS(7,8) posteriors (many leaves, several splits each): seeded, deterministic, one value
    per leaf, and below the predicted walk's on average (it sees the undecided rocks' worth)."""
    vals = {}
    for checks in ("split", "split", "predicted"):
        p = problems.make("rocksample", model="factorised", heuristic=True, preferences="task", rollout_policy="heuristic", rollout_checks=checks)
        b = _batch(p, _beliefs(p, 3, 10) + _beliefs(p, 4, 10))
        g = torch.Generator().manual_seed(11)
        v, _ = rollout_values(p.model, ExactEFE(), p.prior, b, torch.arange(b.batch) % 5, dmax=18, delta=0.95,
                              rollout_depth=None, rollout="predicted", generator=g)
        vals.setdefault(checks, []).append(v)
    assert torch.equal(vals["split"][0], vals["split"][1]) and vals["split"][0].shape == (b.batch,)
    assert (vals["split"][0] - vals["predicted"][0]).mean().item() < -1.0
