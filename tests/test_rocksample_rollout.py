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
    p = problems.make("rocksample", model=model, heuristic=heuristic, preferences="task")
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
    p = problems.make("rocksample", heuristic=False, preferences="task")
    for b in _beliefs(p, 5, 9)[::3]:
        (v1, n1, r1), (v2, n2, r2) = _both(p, b, torch.tensor([1]), None, None)
        assert n1 == n2 and torch.equal(r1, r2)
        assert abs(v1.item() - v2.item()) <= 1e-13 * abs(v2.item())


def test_fused_one_step_g1_unfactorised_heuristic():
    """With the heuristic on the unfactorised model the first step (read on the same marginals) agrees: a
    one-step rollout equals the generic one to 1e-13 relative on every belief (longer walks may part where
    the generic walk re-reads a marginal of 0.5 as 0.5 - 4e-16 after a move: docs/rocksample.md §8)."""
    p = problems.make("rocksample", heuristic=True, preferences="task")
    for b in _beliefs(p, 6, 9)[::3]:
        (v1, _, r1), (v2, _, r2) = _both(p, b, torch.tensor([17]), None, p.prior)
        assert torch.equal(r1, r2)
        assert abs(v1.item() - v2.item()) <= 1e-13 * abs(v2.item())


def test_preferred_numpy_equals_torch():
    """The heuristic's preferred set on numpy arrays (the fused walk's) is :meth:`preferred`'s, on random
    marginals with exact 0.5s and known-good / known-bad rocks mixed in, on every cell and the exit."""
    p = problems.make("rocksample", model="factorised", heuristic=True, preferences="task")
    rng = np.random.default_rng(0)
    B, k = 400, 8
    pg = rng.choice([0.0, 0.5, 0.997, 1.0, 0.3, 0.7], size=(B, k))
    pg = np.where(rng.random((B, k)) < 0.5, rng.random((B, k)), pg)
    pos = rng.integers(0, 50, size=B)
    want = p.prior.preferred(torch.as_tensor(pos), torch.as_tensor(pg)).numpy()
    assert (p.prior.preferred_numpy(pos, pg) == want).all()
    assert 0 < want.mean() < 1


def test_fused_stands_aside():
    p = problems.make("rocksample", model="factorised", heuristic=True, preferences="task")
    b = p.model.initial_belief()
    hook = p.model.rollout_walker
    assert hook(b, p.prior, ExactEFE(), "predicted") is not None
    assert hook(b, p.prior, ExactEFE(), "sampled") is None                   # sampled readings: the generic walk

    class Other(ExactEFE):
        pass
    assert hook(b, p.prior, Other(), "predicted") is None                    # another evaluator
    assert hook(b, lambda m, bb: torch.zeros(bb.batch, m.num_actions), ExactEFE(), "predicted") is None
    assert not hasattr(problems.make("rocksample", preferences="paper").model, "rollout_walker")
    assert not hasattr(problems.make("rocksample", preferences="task", fused_rollout=False).model, "rollout_walker")
    assert not hasattr(problems.make("rocksample", model="factorised", preferences="task", joint_tables=True).model,
                       "rollout_walker")


def test_fused_search_same_decision():
    """A seeded sophisticated search takes the same root q with the fused walk as with the generic one."""
    from torchact.search import SearchConfig, search
    qs = []
    for fused in (True, False):
        p = problems.make("rocksample", model="factorised", heuristic=True, preferences="task", fused_rollout=fused)
        cfg = SearchConfig(**{**{k: v for k, v in p.defaults.items()}, "search": "sophisticated", "simulations": 40})
        r = search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(2),
                   prior=p.prior)
        qs.append(r.q)
    assert (qs[0] - qs[1]).abs().max().item() < 1e-10
