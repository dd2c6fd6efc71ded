"""RockSample's task preferences (``preferences="task"``): the environment's rewards as the reward modality's
outcomes, ``C = c * r`` (docs/rocksample.md)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import problems
from problems.rocksample import (EAST, NORTH, REWARD_VALUES, SAMPLE, Layout, RockSampleEnv, build_factorised,
                                 build_per_rock, build_unfactorised, cell_rewards, efficiency)
from torchact.efe import efe, efe_terms, propagate
from torchact.search_base import SearchConfig

torch.set_num_threads(1)

SMALL = Layout(3, (0, 1), ((1, 1), (2, 0)))


def _h(p):
    return -sum(x * math.log(x) for x in p if x > 0)


def test_reward_table_is_the_worlds_reward():
    """Every (position, rock qualities, action) of a small world: the env's reward is cell_rewards's."""
    lay = SMALL
    R = cell_rewards(lay)
    for x in range(3):
        for y in range(3):
            for good in ((False, False), (True, False), (False, True), (True, True)):
                for u in range(5 + lay.k):
                    env = RockSampleEnv(lay, qualities=good)
                    env.reset(0)
                    env.x, env.y = x, y
                    here = [i for i, r in enumerate(lay.rocks) if r == (x, y)]
                    g = int(bool(here) and good[here[0]])
                    assert env.step(u).reward == R[u, lay.cell(x, y), g]
    assert R[EAST, lay.cell(2, 1)].tolist() == [10, 10] and R[EAST, lay.cell(1, 1)].tolist() == [0, 0]
    assert R[SAMPLE, lay.cell(1, 1)].tolist() == [-10, 10] and R[SAMPLE, lay.cell(0, 0)].tolist() == [0, 0]
    assert (R[:, lay.n ** 2] == 0).all()                       # the exit emits 0 forever


@pytest.mark.parametrize("c", [0.3, 1.0])
def test_one_step_g_of_sample_check_move_matches_the_closed_form(c):
    """Factorised model, rover on rock 0's cell (1, 1), P(rock 0 good) = 0.7, P(rock 1 good) = 0.4:
    G1 = risk + ambiguity of the three modalities, in closed form."""
    lay = SMALL
    m = build_factorised(lay, c, preferences="task")
    P = lay.n ** 2 + 1
    pos = torch.zeros(1, P, dtype=torch.float64)
    pos[0, lay.cell(1, 1)] = 1
    p0, p1 = 0.7, 0.4
    b = m.belief_from_dense([pos, torch.tensor([[1 - p0, p0]], dtype=torch.float64),
                            torch.tensor([[1 - p1, p1]], dtype=torch.float64)])
    lnC = torch.log_softmax(c * torch.tensor(REWARD_VALUES, dtype=torch.float64), 0).tolist()  # [-10, 0, +10]
    base = math.log(P) + math.log(3)               # position one-hot vs uniform C; sensor 'none' vs uniform C
    acc1 = (1 + efficiency(lay)[lay.cell(1, 1), 1]) / 2          # rock 1 at (2, 0), distance sqrt 2
    pg1 = p1 * acc1 + (1 - p1) * (1 - acc1)
    expected = {
        SAMPLE: base - _h([p0, 1 - p0]) - p0 * lnC[2] - (1 - p0) * lnC[0],
        NORTH: base - lnC[1],
        5 + 0: base - _h([p0, 1 - p0]) - lnC[1],            # on the cell: a perfect reading (no ambiguity)
        5 + 1: base - _h([pg1, 1 - pg1]) - lnC[1] + _h([acc1, 1 - acc1]),
    }
    for u, g in expected.items():
        act = torch.tensor([u])
        assert float(efe(m, b, act, propagate(m, b, act))) == pytest.approx(g, abs=1e-10), u
    # the exit: east from the east column is +10 whatever is left; at the exit every action emits 0
    pos.zero_()
    pos[0, lay.cell(2, 1)] = 1
    b = m.belief_from_dense([pos, torch.tensor([[0.5, 0.5]]), torch.tensor([[0.5, 0.5]])])
    act = torch.tensor([EAST])
    assert float(efe(m, b, act, propagate(m, b, act))) == pytest.approx(base - lnC[2], abs=1e-10)
    ex = propagate(m, b, act)
    for u in (EAST, SAMPLE, 5):
        r, a = efe_terms(m, ex, torch.tensor([u]), propagate(m, ex, torch.tensor([u])))
        assert float(r + a) == pytest.approx(base - lnC[1], abs=1e-10)


def test_three_models_give_the_same_task_efe():
    um = build_unfactorised(SMALL, 1.0, preferences="task")
    fm = build_factorised(SMALL, 1.0, preferences="task")
    pm = build_per_rock(SMALL, 1.0, preferences="task")
    rng = np.random.default_rng(0)
    for cell in range(SMALL.n ** 2):
        p = rng.random(2)
        pos = torch.zeros(1, SMALL.n ** 2 + 1, dtype=torch.float64)
        pos[0, cell] = 1
        rocks = [torch.tensor([[1 - x, x]], dtype=torch.float64) for x in p]
        bf, bp = fm.belief_from_dense([pos] + rocks), pm.belief_from_dense([pos] + rocks)
        joint = torch.zeros(1, um.num_states, dtype=torch.float64)
        for q in range(4):
            joint[0, cell * 4 + q] = (p[0] if q & 2 else 1 - p[0]) * (p[1] if q & 1 else 1 - p[1])
        bu = um.belief_from_dense([joint])
        for u in range(um.num_actions):
            a = torch.tensor([u])
            g = [float(efe(mm, bb, a, propagate(mm, bb, a))) for mm, bb in ((um, bu), (fm, bf), (pm, bp))]
            assert g[1] == pytest.approx(g[0], abs=1e-10) and g[2] == pytest.approx(g[0], abs=1e-10), (cell, u)


def test_problem_option_and_defaults():
    p = problems.make("rocksample", model="factorised", preferences="task", c=0.5)
    assert p.defaults["absorbing"] == "continue"
    assert (p.defaults["leaf"], p.defaults["rollout"], p.defaults["rollout_depth"]) == ("rollout", "predicted", None)
    assert p.model.modalities[-1].size == 3 and p.model.modalities[-1].pre_action
    assert problems.make("rocksample", model="factorised").defaults["absorbing"] == "terminal"
    # the task's horizon: eps = 0.2 (32 steps at delta = 0.95); the paper's preferences keep the paper's 0.4
    assert p.defaults["epsilon"] == 0.2 and SearchConfig(delta=0.95, epsilon=0.2).max_depth == 32
    assert problems.make("rocksample", model="factorised").defaults["epsilon"] == 0.4
    # best-first for the sophisticated search under both preferences (deepening checks to the step cap on the
    # paper's at 0.25 s: docs/rocksample.md §8, eighth landing)
    assert p.defaults["anytime"] == problems.make("rocksample").defaults["anytime"] == "best-first"
    with pytest.raises(ValueError, match="preferences"):
        problems.make("rocksample", preferences="reward")


def test_cli_rejects_a_bad_preference(capsys):
    from torchact.run import main
    with pytest.raises(SystemExit) as e:
        main(["rocksample", "--preferences", "nope"])
    assert e.value.code == 2
    assert "error" in capsys.readouterr().err


def test_optimistic_bound_leaf_value_by_hand():
    """RockSampleBound: V = g0 sum_{j<m} delta^j - c (sum_i P_i 10 delta^{d_i} + 10 delta^{x_e}), counting only
    what falls within the m steps left; g0 is an ordinary step's G1 (position, sensor 'none', reward 0)."""
    from problems.rocksample import RockSampleBound
    c, dl = 0.5, 0.95
    m = build_factorised(SMALL, c, preferences="task")
    ev = RockSampleBound(SMALL, True, c, delta=dl, dmax=18)
    pos = torch.zeros(2, SMALL.n ** 2 + 1, dtype=torch.float64)
    pos[:, SMALL.cell(0, 1)] = 1
    b = m.belief_from_dense([pos, torch.tensor([[0.3, 0.7]] * 2, dtype=torch.float64),
                             torch.tensor([[0.6, 0.4]] * 2, dtype=torch.float64)])
    lnC = torch.log_softmax(c * torch.tensor(REWARD_VALUES, dtype=torch.float64), 0).tolist()
    g0 = math.log(10) + math.log(3) - lnC[1]
    h = lambda j: (1 - dl ** j) / (1 - dl)  # noqa: E731
    v = ev.leaf_value(m, b, torch.tensor([0, 16]))            # 18 and 2 steps left
    full = g0 * h(18) - c * (0.7 * 10 * dl ** 1 + 0.4 * 10 * dl ** 3 + 10 * dl ** 2)
    short = g0 * h(2) - c * (0.7 * 10 * dl ** 1)              # rock 1 (3 steps) and the exit (2) out of reach
    assert v.tolist() == pytest.approx([full, short], abs=1e-10)
    assert ev.g0 == pytest.approx(g0, abs=1e-10)
    with pytest.raises(ValueError, match="preferences task"):
        from torchact.evaluators import make_evaluator
        make_evaluator("rocksample-bound", problems.make("rocksample", model="factorised"))


def test_task_rows_passes_runner_flags_after_the_separator():
    """``benchmarks.task_rows rows ... -- FLAGS``: the flags reach every row (argparse alone dropped them)."""
    from benchmarks.task_rows import parse_args

    a = parse_args(["rows", "--rows", "rs78", "--episodes", "10", "--", "--leaf", "horizon", "--rollout-policy",
                    "target"])
    assert a.what == "rows" and a.rows == "rs78" and a.episodes == 10
    assert a.extra == ["--leaf", "horizon", "--rollout-policy", "target"]
    assert parse_args(["speed", "--rounds", "2"]).extra == []



def test_preference_scale_defaults():
    """The `c` option's default is the preferences' own (docs/rocksample.md §8, "The preference scale"): the
    paper's 1; the task's 3 with the heuristic and 1 without (each chosen at equal simulations); a given c wins.
    The model's task C is c times the rewards -10 / 0 / +10."""
    import problems as registry
    from problems.rocksample import REWARD_VALUES

    cases = {("paper", True): 1.0, ("paper", False): 1.0, ("task", True): 3.0, ("task", False): 1.0}
    for (prefs, heur), want in cases.items():
        p = registry.make("rocksample", n=5, k=3, layout="random", preferences=prefs, heuristic=heur)
        assert p.params["c"] == want, (prefs, heur)
        if prefs == "task":
            C = [m.C for m in p.model.modalities if m.name == "reward"][0]
            got = torch.as_tensor(np.asarray(C), dtype=torch.float64).flatten()
            ref = want * torch.tensor(REWARD_VALUES, dtype=torch.float64)   # up to its normaliser
            assert torch.allclose(torch.log_softmax(got, 0), torch.log_softmax(ref, 0))
    assert registry.make("rocksample", n=5, k=3, layout="random", preferences="task", heuristic=True, c=1.0).params["c"] == 1.0
