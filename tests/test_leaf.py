"""Rollout leaf values (torchact/leaf.py, ``--leaf rollout``): hand-computed sums on a two-step model,
seeded determinism, the tail past ``--rollout-depth``, and the search plumbing."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import problems
from torchact.evaluators import ExactEFE
from torchact.leaf import rollout_values
from torchact.model import Factor, GenerativeModel, Modality, Transition
from torchact.search import SearchConfig, search

torch.set_num_threads(1)


def peek_model():
    """Two static states; ``see`` reads the state with accuracy 0.9 (no preference); ``pay`` (pre-action):
    ``wait`` gives ``meh``, ``bet`` gives ``win`` in state 0 and ``lose`` in state 1, ``C = [0, 2, -2]``."""
    A = np.array([[0.9, 0.1], [0.1, 0.9]])
    pay = np.zeros((2, 3, 2))
    pay[0, 0, :] = 1                       # wait: meh
    pay[1, 1, 0] = pay[1, 2, 1] = 1        # bet: win in state 0, lose in state 1
    return GenerativeModel(factors=[Factor("s", 2)], actions=["wait", "bet"],
                           transitions=[Transition(0, np.stack([np.eye(2)] * 2))],
                           modalities=[Modality("see", 2, A, (0,)),
                                       Modality("pay", 3, pay, (0,), C=[0.0, 2.0, -2.0], pre_action=True)],
                           D=[np.array([0.5, 0.5])], name="peek")


def bet_when_sure(model, belief):
    """Prefer ``bet`` when P(state 0) >= 0.7, else ``wait`` (a belief-dependent default policy)."""
    p0 = belief.dense(model.sizes)[0][:, 0]
    lp = torch.full((belief.batch, 2), -3.0, dtype=torch.float64)
    lp[:, 1] = torch.where(p0 >= 0.7, 0.0, -3.0)
    lp[:, 0] = torch.where(p0 >= 0.7, -3.0, 0.0)
    return torch.log_softmax(lp, 1)


def _H(p):
    return -sum(x * math.log(x) for x in p if x > 0)


def _g1(p0, act):
    """The one-step EFE on the peek model, by hand: ``see``'s risk against a uniform C and its ambiguity
    H(0.9), plus ``pay``'s risk ``o . (ln o - ln C)``."""
    lnC = torch.log_softmax(torch.tensor([0.0, 2.0, -2.0], dtype=torch.float64), 0).tolist()
    o = [0.9 * p0 + 0.1 * (1 - p0), 0.1 * p0 + 0.9 * (1 - p0)]
    g = -_H(o) + math.log(2) + _H([0.9, 0.1])
    if act == 0:
        return g - lnC[0]
    return g - _H([p0, 1 - p0]) - p0 * lnC[1] - (1 - p0) * lnC[2]


def _batch(model, p0, n):
    return model.belief_from_dense([torch.tensor([[p0, 1 - p0]] * n, dtype=torch.float64)])


def test_predicted_rollout_is_the_hand_computed_sum():
    """Predicted beliefs never sharpen: from P(s0) = 0.5 the policy waits twice (d_max = 2, delta = 0.5)."""
    m = peek_model()
    v, n_eval = rollout_values(m, ExactEFE(), bet_when_sure, _batch(m, 0.5, 3), torch.zeros(3, dtype=torch.long),
                               dmax=2, delta=0.5, rollout_depth=None, rollout="predicted",
                               generator=torch.Generator().manual_seed(0))
    assert torch.allclose(v, torch.full((3,), 1.5 * _g1(0.5, 0), dtype=torch.float64), atol=1e-12)
    assert n_eval == 6
    # from P(s0) = 0.8 it bets; one step of rollout, then its G1 for each of the 3 steps left (d_max 4)
    v, _ = rollout_values(m, ExactEFE(), bet_when_sure, _batch(m, 0.8, 1), torch.zeros(1, dtype=torch.long),
                          dmax=4, delta=0.5, rollout_depth=1, rollout="predicted",
                          generator=torch.Generator().manual_seed(0))
    assert float(v) == pytest.approx(_g1(0.8, 1) * (1 + 0.5 + 0.25 + 0.125), abs=1e-12)
    # a leaf at depth d has d_max - d steps left
    v, _ = rollout_values(m, ExactEFE(), bet_when_sure, _batch(m, 0.8, 2), torch.tensor([1, 3]),
                          dmax=4, delta=0.5, rollout_depth=None, rollout="predicted",
                          generator=torch.Generator().manual_seed(0))
    assert v.tolist() == pytest.approx([_g1(0.8, 1) * 1.75, _g1(0.8, 1)], abs=1e-12)


def test_sampled_rollout_is_one_of_the_hand_computed_paths():
    """Sampled readings: after the first wait the reading says s0 (P 0.5; the posterior 0.9, then bet) or s1
    (posterior 0.1, wait again); every row is one of the two sums and the reading is drawn with P 0.5."""
    m = peek_model()
    n = 2000
    args = dict(dmax=2, delta=0.5, rollout_depth=None, rollout="sampled")
    v, _ = rollout_values(m, ExactEFE(), bet_when_sure, _batch(m, 0.5, n), torch.zeros(n, dtype=torch.long),
                          generator=torch.Generator().manual_seed(1), **args)
    saw0 = _g1(0.5, 0) + 0.5 * _g1(0.9, 1)
    saw1 = _g1(0.5, 0) + 0.5 * _g1(0.1, 0)
    is0 = (v - saw0).abs() < 1e-10
    is1 = (v - saw1).abs() < 1e-10
    assert bool((is0 | is1).all())
    assert abs(float(is0.double().mean()) - 0.5) < 0.05            # seeded: 2000 fair draws
    v2, _ = rollout_values(m, ExactEFE(), bet_when_sure, _batch(m, 0.5, n), torch.zeros(n, dtype=torch.long),
                           generator=torch.Generator().manual_seed(1), **args)
    assert torch.equal(v, v2)                                       # seeded and deterministic


def test_uniform_default_policy_without_a_prior():
    m = peek_model()
    v, _ = rollout_values(m, ExactEFE(), None, _batch(m, 0.8, 400), torch.full((400,), 1), dmax=2, delta=0.5,
                          rollout_depth=None, rollout="predicted", generator=torch.Generator().manual_seed(0))
    bet = (v - _g1(0.8, 1)).abs() < 1e-12
    wait = (v - _g1(0.8, 0)).abs() < 1e-12
    assert bool((bet | wait).all()) and 0.4 < float(bet.double().mean()) < 0.6


@pytest.mark.parametrize("rollout", ["predicted", "sampled"])
def test_search_with_rollout_leaves_is_seeded(rollout):
    # the target rule (the default) walks predicted beliefs only; sampled rollouts take the heuristic rule
    p = problems.make("rocksample", model="factorised", heuristic=True, preferences="task",
                      rollout_policy="target" if rollout == "predicted" else "heuristic")
    cfg = SearchConfig(search="sophisticated", simulations=48, batch=16, leaf="rollout", rollout=rollout,
                       rollout_depth=3, greedy=True)
    res = [search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(3),
                  prior=p.prior) for _ in range(2)]
    assert res[0].stats.root_q == res[1].stats.root_q and res[0].action == res[1].action
    t = res[0].tree
    n = t.num_nodes
    leaves = (~t.terminal[:n]) & (t.n_edges[:n] == 0)
    assert bool(leaves.any()) and bool((t.V0[:n][leaves] > 0).all())
    assert res[0].stats.evaluations > res[0].stats.simulations      # the rollouts' steps are counted


def test_bad_rollout_settings_are_refused():
    with pytest.raises(ValueError, match="rollout_depth"):
        SearchConfig(search="sophisticated", leaf="rollout", rollout_depth=0)
    with pytest.raises(ValueError, match="rollout"):
        SearchConfig(search="sophisticated", leaf="rollout", rollout="both")
