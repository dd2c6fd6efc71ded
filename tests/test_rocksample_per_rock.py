"""The per-rock RockSample model (one sensor modality per rock) against the factorised one: the same
one-step EFE (risk and ambiguity), posteriors, outcome-branch probabilities and root ``q``, to 1e-10
relative (problems.rocksample.build_per_rock; docs/performance.md §7)."""
import numpy as np
import pytest
import torch

import problems
from problems.rocksample import (NONE, PerRockEnv, RockSampleEnv, build_factorised, build_per_rock,
                                 random_layout, standard_layout)
from torchact.efe import efe_terms, outcome_branches, perceive, propagate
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
    return lay, build_factorised(lay), build_per_rock(lay)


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
    for b0 in beliefs(f, lay, rng)[:12]:                       # not from the exit
        for u in [0, 2, 4] + list(range(5, 5 + k)):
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


@pytest.mark.parametrize("kind", ["paper", "sophisticated"])
def test_root_q_matches(pair, kind):
    lay, f, p = pair
    sims = 120 if lay.k > 3 else 200
    cfg = SearchConfig(simulations=sims, batch=16, search=kind, delta=0.95, epsilon=0.4, kappa=1.0,
                       root_action="efe", greedy=True, expand="one")
    ef, ep = RockSampleEnv(lay), PerRockEnv(lay)
    obs_f, obs_p = ef.reset(0), ep.reset(0)
    rf = search(f, perceive(f, f.initial_belief(), None, obs_f), config=cfg,
                generator=torch.Generator().manual_seed(0))
    rp = search(p, perceive(p, p.initial_belief(), None, obs_p), config=cfg,
                generator=torch.Generator().manual_seed(0))
    close(rp.q, rf.q)
    assert int(rp.action) == int(rf.action)


def test_problem_option_and_env():
    pr = problems.make("rocksample", n=5, k=3, layout="random", model="per-rock", heuristic=True)
    assert isinstance(pr.env, PerRockEnv) and pr.model.name.endswith("per-rock")
    obs = pr.env.reset(0)
    assert len(obs) == len(pr.model.modalities) == 3 + 2
    r = pr.env.step(5 + 1)                                   # check-1: the reading lands on sensor-1
    assert r.observation[1] == NONE and r.observation[3] == NONE and r.observation[2] in (1, 2)
    with pytest.raises(ValueError, match="per-rock"):
        problems.make("rocksample", n=5, k=3, layout="random", model="per_rock")
