"""RockSample: environment, both model builders, the appendix's RockSample(2,1), the heuristic, CLI."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import problems
from problems.rocksample import (APPENDIX_LAYOUT, BAD, EAST, GOOD, NONE, NORTH, PENALTY, REWARD, SAMPLE, SOUTH,
                                 WEST, Layout, RockSampleEnv, RockSampleHeuristic, build_appendix_2_1,
                                 build_factorised, build_unfactorised, efficiency, random_layout,
                                 standard_layout)
from torchact.agent import run_episode
from torchact.efe import efe, efe_terms, perceive, propagate
from torchact.search import ActPlanner, SearchConfig

torch.set_num_threads(1)

SMALL = Layout(3, (0, 1), ((1, 1), (2, 0)))


def _column_stochastic(model):
    for cond in model.B + model.A:
        s = cond.table.prob.sum(-1)
        assert torch.allclose(s, torch.ones_like(s), atol=1e-9)
        assert (cond.table.prob >= 0).all()


# ---------------------------------------------------------------------------------------------- layouts
def test_standard_layouts():
    l78 = standard_layout(7, 8)
    assert l78.start == (0, 3)
    assert l78.rocks == ((2, 0), (0, 1), (3, 1), (6, 3), (2, 4), (3, 4), (5, 5), (1, 6))
    l11 = standard_layout(11, 11)
    assert l11.start == (0, 5)
    assert l11.rocks == ((0, 3), (0, 7), (1, 8), (2, 4), (3, 3), (3, 8), (4, 3), (5, 8), (6, 1), (9, 3), (9, 9))
    with pytest.raises(ValueError, match="no standard layout"):
        standard_layout(5, 5)
    r = random_layout(7, 8, seed=3)
    assert len(set(r.rocks)) == 8 and r.start == (0, 3)
    assert r == random_layout(7, 8, seed=3) and r != random_layout(7, 8, seed=4)


# ---------------------------------------------------------------------------------------------- environment
def test_sensor_efficiency_hand_computed():
    lay = standard_layout(7, 8)
    eta = efficiency(lay)
    # rover at the start (0, 3), rock 3 at (6, 3): d = 6, eta = 2^(-6/20)
    assert eta[lay.cell(0, 3), 3] == pytest.approx(2 ** (-0.3))
    # rock 0 at (2, 0): d = sqrt(4 + 9)
    assert eta[lay.cell(0, 3), 0] == pytest.approx(2 ** (-math.sqrt(13) / 20))
    assert eta[lay.cell(2, 0), 0] == pytest.approx(1.0)
    # the environment's reading is correct with probability (1 + eta) / 2
    env = RockSampleEnv(lay, qualities=[True] * 8)
    hits, N = 0, 4000
    env.reset(0)
    for _ in range(N):
        hits += env.step(5 + 3).observation[1] == GOOD
    p = (1 + 2 ** (-0.3)) / 2
    assert abs(hits / N - p) < 4 * math.sqrt(p * (1 - p) / N)


def test_rewards_and_moves():
    env = RockSampleEnv(SMALL, qualities=[True, False])
    assert env.reset(0) == [SMALL.cell(0, 1), NONE, None]
    assert env.step(WEST).reward == 0 and env.x == 0                 # off the grid: stay, reward 0
    assert env.step(SAMPLE).reward == 0                               # no rock here
    r = env.step(EAST)                                                # to (1, 1): rock 0
    assert r.observation[0] == SMALL.cell(1, 1) and r.reward == 0
    assert env.step(SAMPLE).reward == 10                              # good rock ...
    assert env.step(SAMPLE).reward == -10                             # ... which turned bad
    env.step(SOUTH)
    env.step(EAST)                                                    # (2, 0): rock 1, bad
    assert env.step(SAMPLE).reward == -10
    assert env.step(SOUTH).reward == 0 and env.y == 0
    r = env.step(EAST)                                                # through the exit
    assert r.reward == 10 and r.done and r.observation[0] == 9
    assert env.info()["rocks_good"] == "10"
    with pytest.raises(ValueError, match="action"):
        RockSampleEnv(SMALL).step(99)
    assert RockSampleEnv.discount == 0.95


# ---------------------------------------------------------------------------------------------- models
@pytest.mark.parametrize("n,k", [(7, 8)])
def test_sizes_and_stochasticity_78(n, k):
    lay = standard_layout(n, k)
    u = build_unfactorised(lay)
    assert u.num_states == 12545 and u.num_actions == 13
    assert not u.dense[0]                                           # beliefs at the nodes are sparse
    assert int(u.absorbing[0].sum()) == 1 and bool(u.absorbing[0][-1])
    _column_stochastic(u)
    f = build_factorised(lay)
    assert f.sizes == (50,) + (2,) * 8
    _column_stochastic(f)
    b = perceive(u, u.initial_belief(), None, [lay.cell(0, 3), NONE, None])
    assert b.idx[0].shape[1] == 256                                  # support 2^k


@pytest.mark.slow
def test_sizes_and_stochasticity_1111():
    lay = standard_layout(11, 11)
    u = build_unfactorised(lay)
    assert u.num_states == 247809 and u.num_actions == 16
    _column_stochastic(u)
    f = build_factorised(lay)
    assert f.sizes == (122,) + (2,) * 11
    _column_stochastic(f)


def _product_beliefs(lay, seed, B=6):
    """Random product beliefs (certain position, random rock marginals) in both representations."""
    g = torch.Generator().manual_seed(seed)
    n, k = lay.n, lay.k
    fm = build_factorised(lay)
    um = build_unfactorised(lay)
    pos = torch.randint(0, n * n, (B,), generator=g)
    pr = torch.rand(B, k, generator=g, dtype=torch.float64)
    pr[0, 0] = 1.0  # include certain rocks
    pr[1, 1] = 0.0
    fd = [torch.nn.functional.one_hot(pos, n * n + 1).double()] + [torch.stack([1 - pr[:, i], pr[:, i]], 1)
                                                                    for i in range(k)]
    joint = torch.zeros(B, um.num_states, dtype=torch.float64)
    for q in range(2 ** k):
        bits = [(q >> (k - 1 - i)) & 1 for i in range(k)]
        w = torch.ones(B, dtype=torch.float64)
        for i, bit in enumerate(bits):
            w = w * (pr[:, i] if bit else 1 - pr[:, i])
        joint[torch.arange(B), pos * 2 ** k + q] = w
    return um, fm, um.belief_from_dense([joint]), fm.belief_from_dense(fd)


def test_unfactorised_and_factorised_give_the_same_efe():
    um, fm, bu, bf = _product_beliefs(SMALL, 0)
    U = um.num_actions
    for u in range(U):
        act = torch.full((bu.batch,), u)
        cu, cf = propagate(um, bu, act), propagate(fm, bf, act)
        gu, gf = efe(um, bu, act, cu), efe(fm, bf, act, cf)
        assert torch.allclose(gu, gf, atol=1e-10), (u, gu, gf)
    # and against a hand-computed value: check-1 from (0, 1) with rock 1 at (2, 0), P(good) = p
    b = um.belief_from_dense([torch.zeros(1, um.num_states, dtype=torch.float64)
                              .index_fill_(1, torch.tensor([SMALL.cell(0, 1) * 4 + q for q in range(4)]), 0.25)])
    act = torch.tensor([5 + 1])
    risk, amb = efe_terms(um, b, act, propagate(um, b, act))
    acc = (1 + 2 ** (-math.sqrt(5) / 20)) / 2
    lnC = torch.log_softmax(torch.tensor([1.0, -1.0], dtype=torch.float64), 0)
    # position: certain (risk ln 10, outcomes uniform); sensor: o = [0, .5, .5] vs uniform C; reward: 0.5/0.5
    r_exp = math.log(10) + (math.log(3) - math.log(2)) + (math.log(0.5) - float(lnC.mean()))
    a_exp = -(acc * math.log(acc) + (1 - acc) * math.log(1 - acc)) + math.log(2)
    assert float(risk) == pytest.approx(r_exp) and float(amb) == pytest.approx(a_exp)


def test_reward_modality_values():
    lay = SMALL
    m = build_unfactorised(lay, c=2.0)
    A = m.A[2].table.to_dense()            # [U, 2, S]: P(reward/penalty | s, u), evaluated before u
    Q = 4
    s = lambda x, y, q: lay.cell(x, y) * Q + q  # noqa: E731
    assert A[SAMPLE, REWARD, s(1, 1, 0b10)] == 1 and A[SAMPLE, PENALTY, s(1, 1, 0b01)] == 1
    assert A[SAMPLE, PENALTY, s(0, 0, 0b11)] == 1                   # no rock here
    assert A[EAST, REWARD, s(2, 2, 0b00)] == 1                      # exit with no good rock left
    assert A[EAST, PENALTY, s(2, 2, 0b01)] == 1                     # exit leaving a good rock
    assert A[NORTH, PENALTY, s(1, 2, 0)] == 1 and A[WEST, PENALTY, s(0, 1, 0)] == 1  # bumps
    assert A[NORTH, REWARD, s(1, 1, 0)] == 0.5 and A[5, REWARD, s(1, 1, 0)] == 0.5
    assert torch.allclose(m.lnC[2], torch.log_softmax(torch.tensor([2.0, -2.0], dtype=torch.float64), 0))


# ---------------------------------------------------------------------------------------------- appendix
def test_appendix_rocksample_2_1():
    m = build_appendix_2_1()
    assert m.num_states == 11 and m.actions == ["north", "south", "east", "west", "sample", "check-0"]
    D = m.D[0]
    assert D[4] == 0.5 and D[5] == 0.5 and D.sum() == 1            # R1 (top-left), rock bad / good
    assert m.absorbing[0].nonzero().flatten().tolist() == [8, 9, 10]
    B = m.B[0].table.to_dense()                                       # [U, S', S]
    for u in range(6):
        assert torch.allclose(B[u].sum(0), torch.ones(11, dtype=torch.float64))
    # next state of every state, read off the appendix's B matrices (column = current state)
    expected = {
        "north": [4, 5, 6, 7, 10, 10, 10, 10, 8, 9, 10],
        "south": [10, 10, 10, 10, 0, 1, 2, 3, 8, 9, 10],
        "east": [2, 3, 8, 9, 6, 7, 8, 9, 8, 9, 10],
        "west": [10, 10, 0, 1, 10, 10, 4, 5, 8, 9, 10],
        "sample": [0, 1, 2, 2, 4, 5, 6, 7, 8, 9, 10],
        "check-0": list(range(11)),
    }
    for name, nxt in expected.items():
        u = m.actions.index(name)
        assert B[u].argmax(0).tolist() == nxt, name
    # A^1: the six locations R0, rock, R1, R2, exit, border
    A1 = m.A[0].table.to_dense()[0]
    assert A1.argmax(0).tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5]
    # A^2 under cr, where the appendix agrees with the standard sensor: the rock-good columns
    A2 = m.A[1].table.to_dense()[5]                                  # [3, S]: none, good, bad
    eta = efficiency(APPENDIX_LAYOUT)[:, 0]
    for st, cell in ((1, 0), (5, 2), (7, 3)):
        assert A2[GOOD, st] == pytest.approx((1 + eta[cell]) / 2)
    assert A2[GOOD, 3] == 1                                          # at the rock: eta = 1
    # A^3 under sr: reward only for sampling the good rock at its cell (state 3)
    A3 = m.A[2].table.to_dense()
    assert A3[SAMPLE, REWARD, :8].tolist() == [0, 0, 0, 1, 0, 0, 0, 0]
    # exiting: rewarded from the bad-rock states (into state 8), penalised from good ones (into 9)
    assert A3[EAST, REWARD, 2] == 1 and A3[EAST, PENALTY, 3] == 1
    assert A3[EAST, REWARD, 6] == 1 and A3[EAST, PENALTY, 7] == 1
    assert A3[NORTH, PENALTY, 4] == 1                                # into the border


# ---------------------------------------------------------------------------------------------- heuristic
def test_legacy_heuristic_prefers_the_described_actions():
    lay = SMALL
    for factorised in (False, True):
        m = build_factorised(lay) if factorised else build_unfactorised(lay)
        h = RockSampleHeuristic(lay, factorised, strength=3.0, rule="legacy")

        def belief(x, y, p):
            if factorised:
                d = [torch.nn.functional.one_hot(torch.tensor([lay.cell(x, y)]), 10).double()]
                d += [torch.tensor([[1 - pi, pi]], dtype=torch.float64) for pi in p]
                return m.belief_from_dense(d)
            j = torch.zeros(1, m.num_states, dtype=torch.float64)
            for q in range(4):
                j[0, lay.cell(x, y) * 4 + q] = (p[0] if q & 2 else 1 - p[0]) * (p[1] if q & 1 else 1 - p[1])
            return m.belief_from_dense([j])

        best = lambda b: set((h(m, b)[0] == h(m, b)[0].max()).nonzero().flatten().tolist())  # noqa: E731
        assert best(belief(0, 1, [0.5, 0.5])) == {5, 6}                   # check both uncertain rocks
        assert best(belief(1, 1, [0.95, 0.0])) == {SAMPLE}                 # at a rock believed good
        assert best(belief(0, 1, [0.95, 0.0])) == {EAST}                   # approach rock 0 at (1, 1)
        assert best(belief(2, 2, [0.0, 0.6])) == {SOUTH, 6}                # approach rock 1, check it
        assert best(belief(1, 1, [0.0, 0.0])) == {EAST}                    # nothing left: exit
        lp = h(m, belief(0, 1, [0.5, 0.5]))
        assert torch.allclose(lp.exp().sum(1), torch.ones(1, dtype=torch.float64))


def _hand_dense(m, lay, factorised, x, y, p):
    """Dense factors of a belief: the rover certain at ``(x, y)``, independent rocks, ``P(rock i good) = p[i]``."""
    k = lay.k
    if factorised:
        d = [torch.nn.functional.one_hot(torch.tensor([lay.cell(x, y)]), lay.n ** 2 + 1).double()]
        return d + [torch.tensor([[1 - pi, pi]], dtype=torch.float64) for pi in p]
    j = torch.zeros(1, m.num_states, dtype=torch.float64)
    for q in range(2 ** k):
        w = 1.0
        for i in range(k):
            w *= p[i] if (q >> (k - 1 - i)) & 1 else 1 - p[i]
        j[0, lay.cell(x, y) * 2 ** k + q] = w
    return [j]


def _hand_belief(m, lay, factorised, x, y, p):
    return m.belief_from_dense(_hand_dense(m, lay, factorised, x, y, p))


@pytest.mark.parametrize("factorised", [False, True])
def test_paper_heuristic_on_hand_made_beliefs(factorised):
    lay = SMALL                                  # 3x3, rock 0 at (1, 1), rock 1 at (2, 0); start (0, 1)
    m = build_factorised(lay) if factorised else build_unfactorised(lay)
    h = RockSampleHeuristic(lay, factorised)     # rule="paper" is the default
    assert h.rule == "paper"

    def best(b):
        lp = h(m, b)
        assert lp.shape == (b.batch, m.num_actions)
        assert torch.allclose(lp.exp().sum(1), torch.ones(b.batch, dtype=torch.float64))
        return {m.actions[i] for i in (lp[0] == lp[0].max()).nonzero().flatten().tolist()}

    hb = lambda x, y, p: _hand_belief(m, lay, factorised, x, y, p)  # noqa: E731
    # on a rock's cell, believed good but not known: check it there (a perfect reading) before sampling
    assert best(hb(1, 1, [0.7, 0.0])) == {"check-0"}
    assert best(hb(1, 1, [0.99, 0.0])) == {"check-0"}
    # known good: sample
    assert best(hb(1, 1, [0.999, 0.0])) == {"sample"}
    # every rock known bad: head east, from anywhere
    assert best(hb(1, 1, [0.0, 0.0])) == {"east"}
    assert best(hb(0, 2, [0.001, 0.002])) == {"east"}
    # approach the nearest rock worth a visit, and check the rocks a reading could still decide
    assert best(hb(2, 2, [0.0, 0.6])) == {"south", "check-1"}
    # the legacy rule samples on the first belief (P = 0.7 > 0.5) without checking on the cell
    legacy = RockSampleHeuristic(lay, factorised, rule="legacy")
    lp = legacy(m, hb(1, 1, [0.7, 0.0]))[0]
    assert int(lp.argmax()) == SAMPLE and lp[5] < lp[SAMPLE]


@pytest.mark.parametrize("factorised", [False, True])
def test_paper_heuristic_rechecks_disagreeing_readings(factorised):
    """Readings taken through the model's own perception: one reading is trusted (as far as approaching
    goes) from the cell it was taken on, two that disagree put the rock back in doubt and it is re-checked."""
    lay = Layout(5, (0, 2), ((4, 2),))           # one rock 4 cells east: a reading is ~93 % accurate
    m = build_factorised(lay) if factorised else build_unfactorised(lay)
    h = RockSampleHeuristic(lay, factorised)
    here = lay.cell(0, 2)
    b0 = perceive(m, m.initial_belief(), None, [here, NONE, None])
    best = lambda b: {m.actions[i] for i in (h(m, b)[0] == h(m, b)[0].max()).nonzero().flatten().tolist()}  # noqa: E731
    assert "check-0" in best(b0)                                      # no reading yet
    b1 = perceive(m, b0, 5, [here, GOOD, None])
    p1 = float(h.marginals(b1)[1][0, 0])
    assert p1 == pytest.approx((1 + 2 ** (-4 / 20)) / 2)
    assert best(b1) == {"east"}                                       # trusted: approach, no re-check here
    b2 = perceive(m, b1, 5, [here, BAD, None])                        # a second reading that disagrees
    assert float(h.marginals(b2)[1][0, 0]) == pytest.approx(0.5)
    assert "check-0" in best(b2)                                      # re-check
    b3 = perceive(m, b2, 5, [here, BAD, None])                        # now two bad readings against one good
    assert best(b3) == {"east"} and float(h.marginals(b3)[1][0, 0]) < 0.5   # nothing worth a visit: exit


def test_paper_heuristic_batches_over_beliefs():
    """One call on a batch of beliefs gives the rows of one call per belief (no per-row loop needed)."""
    lay = SMALL
    for factorised in (False, True):
        m = build_factorised(lay) if factorised else build_unfactorised(lay)
        h = RockSampleHeuristic(lay, factorised)
        cases = [(1, 1, [0.7, 0.0]), (1, 1, [0.999, 0.3]), (0, 2, [0.0, 0.0]), (2, 2, [0.0, 0.6]), (0, 1, [0.5, 0.5])]
        rows = [h(m, _hand_belief(m, lay, factorised, *c)) for c in cases]
        dense = [_hand_dense(m, lay, factorised, *c) for c in cases]
        batch = m.belief_from_dense([torch.cat([d[f] for d in dense]) for f in range(len(dense[0]))])
        assert torch.equal(h(m, batch), torch.cat(rows))


@pytest.mark.parametrize("seed", [0, 2])
def test_paper_heuristic_episode_checks_on_the_cell_and_never_samples_a_bad_rock(seed):
    p = problems.make("rocksample", n=5, k=3, layout="random", layout_seed=0, heuristic=True)
    cfg = SearchConfig(**{**p.defaults, "simulations": 150})
    rec = run_episode(p.env, p.model, ActPlanner(p.model, cfg, prior=p.prior), seed=seed, max_steps=40)
    lay = p.env.layout
    assert rec.done and rec.actions[-1] == "east" and p.env.info()["rocks_left_good"] == 0
    assert -10.0 not in rec.rewards                                   # never samples a bad rock
    replay = RockSampleEnv(lay)
    replay.reset(seed)
    samples = 0
    for t, a in enumerate(rec.actions):
        if a == "sample":                                             # on a rock's cell, right after checking it there
            i = lay.rocks.index((replay.x, replay.y))
            assert rec.actions[t - 1] == f"check-{i}", rec.actions
            samples += 1
        replay.step(p.model.actions.index(a))
    assert samples >= 1


# ---------------------------------------------------------------------------------------------- behaviour
def _greedy_actions(model_kind: str, seed: int, steps: int = 8):
    p = problems.make("rocksample", n=3, k=2, layout="random", layout_seed=1, model=model_kind, heuristic=True)
    cfg = SearchConfig(**{**p.defaults, "simulations": 60, "greedy": True})
    rec = run_episode(p.env, p.model, ActPlanner(p.model, cfg, prior=p.prior), seed=seed, max_steps=steps)
    return rec.actions


def test_models_give_the_same_greedy_episode():
    assert _greedy_actions("unfactorised", 5) == _greedy_actions("factorised", 5)


def test_episode_checks_samples_a_good_rock_and_exits():
    lay = Layout(3, (0, 1), ((1, 1),))
    env = RockSampleEnv(lay, qualities=[True])
    model = build_unfactorised(lay)
    prior = RockSampleHeuristic(lay, False)
    cfg = SearchConfig(simulations=200, batch=8, delta=0.95, epsilon=0.4, root_action="visits", greedy=True)
    rec = run_episode(env, model, ActPlanner(model, cfg, prior=prior), seed=0, max_steps=20)
    assert any(a.startswith("check") for a in rec.actions)
    assert "sample" in rec.actions and rec.rewards[rec.actions.index("sample")] == 10
    assert rec.done and rec.actions[-1] == "east" and rec.rewards[-1] == 10
    assert rec.discounted_return > 10


# ---------------------------------------------------------------------------------------------- CLI
def test_cli_smoke(tmp_path, capsys):
    from torchact.run import main
    out = tmp_path / "rs.jsonl"
    rc = main(["rocksample", "--n", "4", "--k", "2", "--layout", "random", "--sims", "20", "--batch", "4",
               "--max-steps", "3", "--heuristic", "--c", "2", "--out", str(out), "--quiet", "--threads", "1"])
    assert rc == 0
    rec = json.loads(out.read_text().splitlines()[0])
    assert rec["problem"] == "rocksample" and 1 <= rec["steps"] <= 3
    assert "summary" in capsys.readouterr().out
    from torchact.reproduce.rocksample import summarise_files
    table = summarise_files([str(out)], paired_with=str(out)).splitlines()
    assert len(table) == 3 and "| rs.jsonl | 1 |" in table[2] and "+0.00" in table[2]


def test_bad_options_raise():
    with pytest.raises(ValueError, match="standard layout"):
        problems.make("rocksample", n=5, k=3)
    with pytest.raises(ValueError, match="c must be"):
        problems.make("rocksample", c=-1.0)
    with pytest.raises(ValueError, match="model must be"):
        problems.make("rocksample", model="dense")


def test_throughput_benchmark_smoke():
    from benchmarks.throughput import bench
    r = bench("tmaze", 20, 1)
    assert r["k1"]["simulations"] == 20 and r["batched"]["simulations"] == 20
    assert r["ratio_sims_per_s"] > 0 and r["threads"] == torch.get_num_threads()
