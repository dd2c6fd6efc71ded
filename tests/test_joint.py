"""Exact joint beliefs (torchact.joint, issue 25 item 4): the joint model's perception is exact Bayes, the
key-and-door failed pick-up leaves P(key here) = 0, and the run layer chooses the belief."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

import problems
from torchact import Factor, GenerativeModel, Modality, Transition
from torchact.efe import perceive
from torchact.flags import config_from_argv
from torchact.joint import JOINT_LIMIT, choose_belief, joint_belief, joint_model
from torchact.workers import build

KEY_DOOR = "examples/key_door.py"


def two_factor_model() -> GenerativeModel:
    """Two coupled factors: a's next state depends on a and b, and one modality reads a XOR b (noisy), so the
    exact posterior is correlated and no product of marginals equals it."""
    rng = np.random.default_rng(3)
    U, Sa, Sb = 2, 3, 2
    Ba = rng.random((U, Sa, Sa, Sb)) + 0.1
    Ba /= Ba.sum(1, keepdims=True)                         # [u, a', a, b]
    Bb = rng.random((U, Sb, Sb)) + 0.1
    Bb /= Bb.sum(1, keepdims=True)
    A = np.zeros((2, Sa, Sb))
    for a, b in itertools.product(range(Sa), range(Sb)):
        A[(a + b) % 2, a, b] = 0.9
        A[1 - (a + b) % 2, a, b] = 0.1
    A2 = rng.random((3, Sa)) + 0.1
    A2 /= A2.sum(0, keepdims=True)
    return GenerativeModel(factors=[Factor("a", Sa), Factor("b", Sb)], actions=["x", "y"],
                           transitions=[Transition(0, Ba, parents=(0, 1)), Transition(1, Bb)],
                           modalities=[Modality("parity", 2, A, (0, 1)), Modality("a-ish", 3, A2, (0,))],
                           D=[[0.2, 0.3, 0.5], [0.6, 0.4]]), Ba, Bb, A, A2


def exact_bayes(Ba, Bb, A, A2, D, steps):
    """The posterior over (a, b) by enumeration: P(s' | o) ∝ A(o | s') sum_s B(s' | s, u) P(s)."""
    p = np.outer(*D)
    for u, (o1, o2) in steps:
        if u is not None:
            q = np.zeros_like(p)
            for a, b, a2, b2 in itertools.product(range(3), range(2), range(3), range(2)):
                q[a2, b2] += Ba[u, a2, a, b] * Bb[u, b2, b] * p[a, b]
            p = q
        p = p * A[o1] * A2[o2][:, None]
        p = p / p.sum()
    return p


def test_joint_perception_is_exact_bayes():
    model, Ba, Bb, A, A2 = two_factor_model()
    jm = joint_model(model)
    assert jm.sizes == (6,) and jm.num_states == model.num_states
    steps = [(None, (1, 0)), (0, (0, 2)), (1, (1, 1)), (1, (0, 0))]
    b = jm.initial_belief()
    for u, obs in steps:
        b = perceive(jm, b, u, list(obs))
    want = exact_bayes(Ba, Bb, A, A2, [np.array(d) for d in ([0.2, 0.3, 0.5], [0.6, 0.4])], steps)
    got = b.dense(jm.sizes)[0].reshape(3, 2).numpy()
    np.testing.assert_allclose(got, want, atol=1e-12)
    # the marginals map back, and the mean-field posterior is not the exact one here (the test can fail)
    ma, mb = jm.marginals(b)
    np.testing.assert_allclose(ma[0].numpy(), want.sum(1), atol=1e-12)
    np.testing.assert_allclose(mb[0].numpy(), want.sum(0), atol=1e-12)
    mf = model.initial_belief()
    for u, obs in steps:
        mf = perceive(model, mf, u, list(obs))
    assert np.abs(mf.dense(model.sizes)[0][0].numpy() - want.sum(1)).max() > 1e-3


def test_joint_model_tables_are_the_product():
    model, Ba, Bb, A, A2 = two_factor_model()
    jm = joint_model(model)
    B = jm.B[0].table.to_dense()                          # [U, 6, 6]: [u, s', s]
    for u, a, b, a2, b2 in itertools.product(range(2), range(3), range(2), range(3), range(2)):
        assert float(B[u, a2 * 2 + b2, a * 2 + b]) == pytest.approx(Ba[u, a2, a, b] * Bb[u, b2, b], abs=1e-12)
    np.testing.assert_allclose(jm.D[0].numpy(), np.outer([0.2, 0.3, 0.5], [0.6, 0.4]).ravel(), atol=1e-12)
    assert jm.factors[0].labels[3] == "1|1" and jm.actions == model.actions
    assert joint_model(jm) is jm
    jb = joint_belief(jm, model.initial_belief())
    np.testing.assert_allclose(jb.val[0].numpy(), jm.initial_belief().val[0].numpy(), atol=1e-12)


def key_door():
    problems.load_problem_module(KEY_DOOR)
    return problems.make("key-door")


def failed_pick_up(model):
    """Key in c3: step right to c1, pick up, the hand stays empty (observations: [cell, holding])."""
    b = perceive(model, model.initial_belief(), None, [0, 0])
    b = perceive(model, b, 1, [1, 0])
    return perceive(model, b, 2, [1, 0])


def test_key_door_failed_pick_up():
    m = key_door().model
    jm = joint_model(m)
    p_joint = float(jm.marginals(failed_pick_up(jm))[1][0, 0])
    p_mf = float(failed_pick_up(m).dense(m.sizes)[1][0, 0])
    assert p_joint == 0.0                                  # exact: the key cannot have been in c1
    assert p_mf == pytest.approx(0.5, abs=1e-9)            # mean-field: "hand" reads only "holding", key stays 1/2


def test_key_door_absorbing_and_reward_carried():
    prob = key_door()
    jm = joint_model(prob.model)
    out = [i for i, lab in enumerate(jm.factors[0].labels) if lab.startswith("out|")]
    assert jm.absorbing[0].nonzero().flatten().tolist() == out and len(out) == 4
    from torchact.reward import resolve_reward
    assert resolve_reward(prob.reward, jm).obs[0][5] == 1.0


def test_choose_belief_rule():
    model = two_factor_model()[0]
    assert choose_belief(model, None) == "joint"
    assert choose_belief(model, "mean-field") == "mean-field"
    assert choose_belief(model, None, prefer="mean-field") == "mean-field"
    assert choose_belief(model, "joint", prefer="mean-field") == "joint"
    tiger = GenerativeModel.from_dense(A=[np.eye(2)], B=np.stack([np.eye(2)] * 2), D=[0.5, 0.5])
    assert choose_belief(tiger, "joint") == "mean-field"    # one factor: nothing to transform
    with pytest.raises(ValueError, match="--belief"):
        choose_belief(model, "exact")
    big = GenerativeModel(factors=[Factor("x", 400), Factor("y", 300)], actions=["a"],
                          transitions=[Transition(0, np.zeros((400,), dtype=np.int64), deterministic=True),
                                       Transition(1, np.zeros((300,), dtype=np.int64), deterministic=True)],
                          modalities=[Modality("o", 2, np.full((2, 400), 0.5), (0,))],
                          D=[np.eye(400)[0], np.eye(300)[0]])
    assert big.num_states > JOINT_LIMIT and choose_belief(big, None) == "mean-field"
    with pytest.raises(ValueError, match="joint state space has 120,000 states"):
        joint_model(big)


def test_run_layer_builds_the_joint_model():
    built = build(config_from_argv(["key-door", "--problem-module", KEY_DOOR]))
    assert built.belief == "joint" and built.problem.model.sizes == (24,)
    built = build(config_from_argv(["key-door", "--problem-module", KEY_DOOR, "--belief", "mean-field"]))
    assert built.belief == "mean-field" and built.problem.model.sizes == (6, 2, 2)
    # RockSample keeps its mean-field (exact there), so its seeded records do not change
    built = build(config_from_argv(["rocksample", "--n", "3", "--k", "2", "--layout", "random", "--model", "factorised"]))
    assert built.belief == "mean-field" and len(built.problem.model.sizes) == 3
    with pytest.raises(ValueError, match="heuristic prior"):
        build(config_from_argv(["rocksample", "--n", "3", "--k", "2", "--layout", "random", "--model", "factorised", "--heuristic",
                                "--belief", "joint"]))


def test_perceive_fixed_point_stop_on_coupled_factors(monkeypatch):
    """Where the mean-field sweeps matter (coupled factors: one sweep is not the fixed point), perceive's stop at
    a sweep that changed no bit gives the posterior of all 16 sweeps bit for bit."""
    model = two_factor_model()[0]
    b0 = model.initial_belief()
    steps = [(None, [0, 1]), (1, [1, 2]), (0, [0, 0])]
    b = b0
    got = []
    for u, obs in steps:
        b = perceive(model, b, u, obs)
        got.append(b)
    one = perceive(model, b0, None, [0, 1], iterations=1)
    assert not all(bool((x == y).all()) for x, y in zip(one.val, got[0].val))   # one sweep is not enough here
    monkeypatch.setattr(torch, "equal", lambda a, c: False)                     # no stop: all 16 sweeps
    b = b0
    for (u, obs), q in zip(steps, got):
        b = perceive(model, b, u, obs)
        assert all(bool((x == y).all()) for x, y in zip(b.val, q.val))
