"""The per-rock RockSample model (one sensor modality per rock) against the factorised one with joint tables
(``joint=True``: the sensor and reward enumerated over the mean-field joint): the same one-step EFE (risk and
ambiguity), posteriors, outcome-branch probabilities and root ``q``, to 1e-10 relative
(problems.rocksample.build_per_rock; docs/performance.md §7). The gated forms: tests/test_gated.py."""
import numpy as np
import pytest
import torch

import problems
from problems.rocksample import (NONE, PerRockEnv, RockSampleEnv, build_factorised, build_per_rock,
                                 random_layout, standard_layout)
from torchact.efe import efe_terms, outcome_branches, perceive, propagate
from torchact import efe as efe_mod
from torchact import sophisticated as soph_mod
from torchact.search import SearchConfig, search

REL = 1e-10
LAYOUTS = {"rs53": random_layout(5, 3, 0), "rs78": standard_layout(7, 8)}


def close(a, b):
    a, b = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
    assert a.shape == b.shape
    err = (a - b).abs().max()
    assert float(err) <= REL * max(float(b.abs().max()), 1e-300), (a, b)


def beliefs(model, layout, rng):
    """Known positions (start, a rock's cell, the east column, the exit) x rock marginals (uniform, random,
    near-certain, certain)."""
    n, k = layout.n, layout.k
    cells = [layout.cell(*layout.start), layout.cell(*layout.rocks[0]), layout.cell(n - 1, 0), n * n]
    margs = [np.full(k, 0.5), rng.uniform(0.05, 0.95, k), rng.choice([1e-6, 1 - 1e-6, 0.3], k),
             rng.choice([0.0, 1.0], k)]
    out = []
    for c in cells:
        for g in margs:
            dense = [torch.eye(n * n + 1, dtype=torch.float64)[c].unsqueeze(0)]
            dense += [torch.tensor([[1 - x, x]], dtype=torch.float64) for x in g]
            out.append(model.belief_from_dense(dense))
    return out


def dense(model, b):
    return [d[0] for d in b.dense(model.sizes)]


@pytest.fixture(scope="module", params=sorted(LAYOUTS))
def pair(request):
    lay = LAYOUTS[request.param]
    return lay, build_factorised(lay, joint=True), build_per_rock(lay)


def test_shapes(pair):
    lay, f, p = pair
    assert p.sizes == f.sizes and len(p.modalities) == lay.k + 2
    assert all(p.A[1 + i].parents == (0, 1 + i) for i in range(lay.k))


def test_one_step_efe_matches(pair):
    lay, f, p = pair
    rng = np.random.default_rng(1)
    U = 5 + lay.k
    for b0 in beliefs(f, lay, rng):
        for u in range(U):
            uu = torch.tensor([u])
            cf, cp = propagate(f, b0, uu), propagate(p, b0, uu)
            for x, y in zip(dense(f, cf), dense(p, cp)):
                close(y, x)
            rf, af = efe_terms(f, b0, uu, cf)
            rp, ap = efe_terms(p, b0, uu, cp)
            close(rp, rf)
            close(ap, af)


def spread(obs, u, k):
    s = [NONE] * k
    if u is not None and u >= 5:
        s[u - 5] = obs[1]
    return [obs[0]] + s + [None]


def test_perceive_matches(pair):
    lay, f, p = pair
    rng = np.random.default_rng(2)
    n, k = lay.n, lay.k
    bs = beliefs(f, lay, rng)[:12]                             # not from the exit
    if k > 3:   # RS(7,8): perceive's mean-field iteration on the factorised model's 2^8 joint is slow
        bs, acts = bs[1::4] + bs[2::4], [2, 4, 5, 5 + k - 1]
    else:
        acts = [0, 2, 4] + list(range(5, 5 + k))
    for b0 in bs:
        for u in acts:
            pf = propagate(f, b0, torch.tensor([u]))
            pos = int(pf.dense(f.sizes)[0][0].argmax())
            readings = [1, 2] if u >= 5 and pos < n * n else [NONE]
            for r in readings:
                of = [pos, r, None]
                try:
                    qf = perceive(f, b0, u, of)
                except Exception:                               # impossible under the prediction: both refuse
                    with pytest.raises(Exception):
                        perceive(p, b0, u, spread(of, u, k))
                    continue
                qp = perceive(p, b0, u, spread(of, u, k))
                for x, y in zip(dense(f, qf), dense(p, qp)):
                    close(y, x)


def test_outcome_branches_match(pair):
    lay, f, p = pair
    rng = np.random.default_rng(3)
    k = lay.k
    bs = beliefs(f, lay, rng)
    for u in range(5 + k):
        for b0 in bs:
            uu = torch.tensor([u])
            of = outcome_branches(f, propagate(f, b0, uu), uu, 0.0)
            op = outcome_branches(p, propagate(p, b0, uu), uu, 0.0)
            # map the per-rock outcome (position, sensor-0..k-1) to the factorised (position, sensor)
            mapped = op.outcome[:, 1:].max(1).values if k else None
            assert op.outcome.shape[0] == of.outcome.shape[0]
            assert torch.equal(op.outcome[:, 0], of.outcome[:, 0])
            assert torch.equal(mapped, of.outcome[:, 1])
            assert int((op.outcome[:, 1:] != NONE).sum(1).max()) <= 1
            close(op.prob, of.prob)
            for x, y in zip(dense(f, of.posterior), dense(p, op.posterior)):
                close(y, x)


def _root_q(model, env, kind, sims):
    cfg = SearchConfig(simulations=sims, batch=16, search=kind, delta=0.95, epsilon=0.4, kappa=1.0,
                       root_action="efe", greedy=True, expand="one")
    root = perceive(model, model.initial_belief(), None, env.reset(0))
    r = search(model, root, config=cfg, generator=torch.Generator().manual_seed(0))
    return r.q, int(r.action)


@pytest.mark.parametrize("kind", ["paper", "sophisticated"])
def test_root_q_matches(pair, kind, monkeypatch):
    """The search's root q: the same to 1e-10. For the sophisticated search with the joint outcome
    enumeration (the separable shortcut off): its probabilities are the factorised model's sums in the same
    order, so the tree is the same. The shortcut's own agreement is the next test's (it computes the
    probabilities from 2 terms, not 2^k, and so keeps exact ties that the 2^k-term sums break by rounding:
    the search's outcome selection, argmax of P(o) / (1 + visits), may then take another child first)."""
    lay, f, p = pair
    if kind == "sophisticated":
        monkeypatch.setattr(efe_mod, "_separable", lambda *a: None)
    qf, af = _root_q(f, RockSampleEnv(lay), kind, 400)
    qp, ap = _root_q(p, PerRockEnv(lay), kind, 400)
    close(qp, qf)
    assert ap == af


def test_separable_outcome_branches_in_a_search(pair, monkeypatch):
    """Every outcome_branches call of a sophisticated search on the per-rock model: the separable shortcut
    (used) and the joint enumeration give the same children, probabilities and posteriors to 1e-10."""
    lay, f, p = pair
    orig = efe_mod.outcome_branches
    calls = []

    def both(model, pred, u, thr):
        a = orig(model, pred, u, thr)
        assert efe_mod._separable(model, pred, efe_mod.observed_modalities(model)) is not None
        with monkeypatch.context() as mp:
            mp.setattr(efe_mod, "_separable", lambda *x: None)
            b = orig(model, pred, u, thr)
        assert torch.equal(a.row, b.row) and torch.equal(a.outcome, b.outcome) and torch.equal(a.count, b.count)
        close(a.prob, b.prob)
        close(a.dropped + 1, b.dropped + 1)
        for x, y in zip(a.posterior.val, b.posterior.val):
            close(x, y)
        calls.append(1)
        return a

    monkeypatch.setattr(soph_mod, "outcome_branches", both)
    _root_q(p, PerRockEnv(lay), "sophisticated", 400)
    assert len(calls) > 3


def test_factorised_takes_the_joint_path(pair):
    lay, f, p = pair
    b = propagate(f, f.initial_belief(), torch.tensor([5]))
    assert efe_mod._separable(f, b, efe_mod.observed_modalities(f)) is None


def test_problem_option_and_env():
    pr = problems.make("rocksample", n=5, k=3, layout="random", model="per-rock", heuristic=True)
    assert isinstance(pr.env, PerRockEnv) and pr.model.name.endswith("per-rock")
    obs = pr.env.reset(0)
    assert len(obs) == len(pr.model.modalities) == 3 + 2
    r = pr.env.step(5 + 1)                                   # check-1: the reading lands on sensor-1
    assert r.observation[1] == NONE and r.observation[3] == NONE and r.observation[2] in (1, 2)
    with pytest.raises(ValueError, match="per-rock"):
        problems.make("rocksample", n=5, k=3, layout="random", model="per_rock")
