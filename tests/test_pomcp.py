"""POMCP on the generative model: Tiger behaviour, the particle filter against the exact belief, the
simulator's tables, rewards per problem and the runner."""
from __future__ import annotations

import dataclasses
import math
import os
import random

import numpy as np
import pytest
import torch

import problems
from torchact.efe import perceive
from torchact.planners import make_planner
from torchact.pomcp import (POMCPConfig, POMCPPlanner, Simulator, pomcp_search, reward_model, update_particles)
from torchact.reward import RewardError, RewardModel
from torchact.run import main
from torchact.search import SearchConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIGER = os.path.join(ROOT, "examples", "tiger.pomdp")
LISTEN, OPEN_LEFT, OPEN_RIGHT = range(3)


def tiger():
    return problems.make("pomdp", file=TIGER)


def test_tiger_listens_before_opening():
    """With 300 simulations POMCP listens before its first open in >= 90% of seeded episodes."""
    prob = tiger()
    planner = make_planner("pomcp", prob, SearchConfig(simulations=300, delta=0.95))
    from torchact.agent import run_episode
    listened_first = 0
    episodes = 20
    for seed in range(episodes):
        rec = run_episode(prob.env, prob.model, planner, seed=seed, max_steps=4)
        first_open = next((t for t, a in enumerate(rec.actions) if a != "listen"), len(rec.actions))
        listened_first += first_open >= 1
    assert listened_first >= 0.9 * episodes


def test_tiger_reward_and_exploration_constant():
    prob = tiger()
    r = reward_model(prob)
    assert r.sa == [[-1.0, -1.0], [-100.0, 10.0], [10.0, -100.0]]   # R(s, a): listen, open-left, open-right
    assert r.bounds() == (-100.0, 10.0)
    default = make_planner("pomcp", prob, SearchConfig(simulations=50, kappa=0.5))
    gen = lambda: torch.Generator().manual_seed(0)                          # noqa: E731
    res = default.plan(prob.model.initial_belief(), generator=gen())
    assert default.config.leaf == "mixed" and default.config.exploration == "auto"
    assert res.stats["exploration_c"] == pytest.approx(0.5 * 110)           # over a tabulated leaf: kappa (R_hi - R_lo)
    pl = POMCPPlanner(prob, dataclasses.replace(default.config, leaf="sampled"))
    res = pl.plan(prob.model.initial_belief(), generator=gen())
    horizon = (1 - 0.95 ** 18) / (1 - 0.95)                                 # d_max = 18 (eps 0.4)
    assert res.stats["exploration_c"] == pytest.approx(0.5 * 110 * horizon)  # over a rollout: kappa (R_hi - R_lo) sum gamma^t
    assert res.stats["simulations"] == 50 and res.policy.sum() == pytest.approx(1.0)
    # exploration="observed": kappa times the range of the returns this search saw (below the a-priori bound)
    observed = POMCPPlanner(prob, dataclasses.replace(pl.config, exploration="observed"))
    res = observed.plan(prob.model.initial_belief(), generator=gen())
    assert 0 < res.stats["exploration_c"] < 0.5 * 110 * horizon


def test_expected_rollout_value_is_the_uniform_rollouts_closed_form():
    """Tiger under the uniform rollout policy: every action's expected reward is (-1 + 10 - 100) / 3 in either
    state, so ``V_k = r (1 - gamma^k) / (1 - gamma)``; a sampled rollout estimates the same number."""
    from torchact.pomcp import expected_rollout_values
    prob = tiger()
    sim = Simulator(prob.model, reward_model(prob))
    V = expected_rollout_values(sim, 0.95, 18)
    r = (-1 + 10 - 100) / 3
    for k in (0, 1, 6, 18):
        assert V[k] == pytest.approx([r * (1 - 0.95 ** k) / (1 - 0.95)] * 2)
    rng, n, tot = random.Random(0), 4000, 0.0
    for _ in range(n):
        s, disc = [0], 1.0
        for _ in range(6):
            s, _, rew, _ = sim.step(s, rng.randrange(3), rng.random)
            tot += disc * rew
            disc *= 0.95
    sd = 49.5 * math.sqrt((1 - 0.95 ** 12) / (1 - 0.95 ** 2))               # per-step sd 49.5, 6 discounted steps
    assert abs(tot / n - V[6][0]) < 4 * sd / math.sqrt(n)


def test_tiger_decisions_that_the_rollout_noise_used_to_decide():
    """One listen heard the tiger left (P = 0.85): listening is worth 13.9, opening the right door 4.4 (value
    iteration, 20 steps); at 500 simulations POMCP with the expected rollout value (``leaf="expected"``)
    listens in at least 18 of 20 seeded decisions (with one sampled rollout per new history,
    ``leaf="sampled"``, in 22 of 30), and from the prior it never opens."""
    from torchact.model import Belief
    prob = tiger()
    base = make_planner("pomcp", prob, SearchConfig(simulations=500, delta=0.95))
    pl = POMCPPlanner(prob, dataclasses.replace(base.config, leaf="expected", exploration="bound"))
    for p, need in ((0.5, 20), (0.85, 18), (0.15, 18)):
        b = Belief([torch.tensor([[p, 1 - p]], dtype=prob.model.dtype)], [None])
        acts = [pl.plan(b, generator=torch.Generator().manual_seed(s)).action for s in range(20)]
        assert acts.count(LISTEN) >= need, (p, acts)


def test_mdp_leaf_is_the_known_state_optimum():
    """``leaf="mdp"`` (the default before ``mixed``): the best return with the state known, by value iteration. Tiger with the
    state known opens the other door every step (+10; the tiger then resets), so ``V_k = 10 (1 - gamma^k) /
    (1 - gamma)`` from either state; the key and door (joint states) with the key in cell 1 is out after 6
    steps from cell 0 (reward +1 on the 6th), ``V_9 = gamma^5``, and never out within 5 steps."""
    from torchact.pomcp import expected_rollout_values
    prob = tiger()
    base = make_planner("pomcp", prob, SearchConfig(simulations=10, delta=0.95))
    pl = POMCPPlanner(prob, dataclasses.replace(base.config, leaf="mdp"))
    for k in (0, 1, 7, 18):
        assert pl.leaf_values[k] == pytest.approx([10 * (1 - 0.95 ** k) / (1 - 0.95)] * 2)
    assert pl.leaf_values == expected_rollout_values(pl.sim, 0.95, 18, best=True)
    from benchmarks.pomcp_budget import make
    kd, gamma, depth, _ = make("key-door")
    pl = POMCPPlanner(kd, POMCPConfig(simulations=10, discount=gamma, max_depth=depth, leaf="mdp"))
    start = pl.sim.flat([0])                                # joint state 0: cell 0, key at 1, empty hand
    assert kd.model.parts.factors[0].labels[0] == "c0" and kd.model.parts.factors[1].labels[0] == "at-1"
    assert pl.leaf_values[9][start] == pytest.approx(0.9 ** 5) and pl.leaf_values[5][start] == 0.0


def test_blind_leaf_is_the_best_repeated_action():
    """``leaf="blind"``: the best return of repeating one action (Hauskrecht's blind policies), per state. Tiger:
    with one step left, opening the safe door pays 10; from two steps on every open meets a reset tiger
    (``10 + 0.95 (10 - 100) / 2`` and worse), so listening forever wins, ``V_k = -(1 - gamma^k) / (1 - gamma)``.
    The key and door: no single action gets out from the start; at cell 4 holding the key ``open`` pays 1.
    ``leaf="mixed"`` is the midpoint of this value and the known-state optimum."""
    from benchmarks.pomcp_budget import make
    from torchact.pomcp import blind_values, expected_rollout_values
    prob = tiger()
    base = make_planner("pomcp", prob, SearchConfig(simulations=10, delta=0.95))
    pl = POMCPPlanner(prob, dataclasses.replace(base.config, leaf="blind"))
    assert pl.leaf_values[0] == [0.0, 0.0] and pl.leaf_values[1] == pytest.approx([10.0, 10.0])
    for k in (2, 7, 18):
        assert pl.leaf_values[k] == pytest.approx([-(1 - 0.95 ** k) / (1 - 0.95)] * 2)
    assert pl.leaf_values == blind_values(pl.sim, 0.95, 18)
    mixed = base
    assert mixed.config.leaf == "mixed"                                 # the default
    best = expected_rollout_values(pl.sim, 0.95, 18, best=True)
    for k in (1, 18):
        assert mixed.leaf_values[k] == pytest.approx([(b + v) / 2 for b, v in zip(best[k], pl.leaf_values[k])])
    kd, gamma, depth, _ = make("key-door")
    pl = POMCPPlanner(kd, POMCPConfig(simulations=10, discount=gamma, max_depth=depth, leaf="blind"))
    assert [f.labels for f in kd.model.parts.factors][1:] == [["at-1", "at-3"], ["no", "yes"]]
    start, at_door = 0, 4 * 4 + 0 * 2 + 1                   # joint states in C order: (cell 4, key at 1, holding)
    assert pl.leaf_values[depth][start] == 0.0 and pl.leaf_values[depth][at_door] == pytest.approx(1.0)


def test_tiger_opens_when_sure_at_5000_simulations():
    """Issue 25: after three net hears of the left (P(tiger left) = 0.9945) opening the right door is worth
    2.46 more than listening (value iteration, 18 steps left). At 5,000 simulations the default mixed leaf
    opens it in 5 of 6 seeded decisions; the known-state leaf (``leaf="mdp"``, the former default) ties the two
    (root values within 1 of each other) and opens in 2 of 6 (docs/peers.md section 3b)."""
    from benchmarks.pomcp_budget import p_left, make, tiger_exact_q
    from torchact.model import Belief
    prob, gamma, depth, _ = make("tiger")
    q = tiger_exact_q(3, depth, gamma)
    assert q[OPEN_RIGHT] - q[LISTEN] == pytest.approx(2.46, abs=0.01)
    b = Belief([torch.tensor([[p_left(3), 1 - p_left(3)]], dtype=prob.model.dtype)], [None])
    opens = {}
    for leaf in ("mixed", "mdp"):
        pl = POMCPPlanner(prob, POMCPConfig(simulations=5000, discount=gamma, max_depth=depth, leaf=leaf))
        acts = [pl.plan(b, generator=torch.Generator().manual_seed(s)).action for s in range(6)]
        assert OPEN_LEFT not in acts
        opens[leaf] = acts.count(OPEN_RIGHT)
    assert opens["mixed"] >= 5 and opens["mdp"] <= 3, opens


def test_tiger_policy_value_and_exact_q():
    """The Tiger helpers of benchmarks/pomcp_budget.py: the 20-step optimum from the uniform belief is 11.88;
    the policy that opens after two net hears is worth 11.64 over 20 steps and after three 9.57 (its value
    from the frequencies of its own episodes, read back from the records)."""
    from benchmarks.pomcp_budget import tiger_exact_q, tiger_open_frequencies, tiger_policy_value
    assert max(tiger_exact_q(0, 20, 0.95)) == pytest.approx(11.8796, abs=1e-4)
    q = tiger_exact_q(2, 18, 0.95)
    assert q[OPEN_RIGHT] > q[LISTEN] > q[OPEN_LEFT]                   # two hears of the left: open the right door
    thr = lambda k: {n: ((1, 0, 1) if n >= k else (0, 0, 1)) for n in range(25)}   # noqa: E731
    assert tiger_policy_value(thr(2)) == pytest.approx(11.636, abs=1e-3)
    assert tiger_policy_value(thr(3)) == pytest.approx(9.569, abs=1e-3)
    prob = tiger()
    from torchact.agent import run_episode

    class Threshold:                                                  # opens after three net hears
        def plan(self, belief, generator, **kw):
            p = float(belief.val[0][0][0])
            a = OPEN_RIGHT if p > 0.99 else OPEN_LEFT if p < 0.01 else LISTEN
            return type("R", (), {"action": a, "stats": {}})()
    recs = [run_episode(prob.env, prob.model, Threshold(), seed=s, max_steps=20).to_dict() for s in range(10)]
    freq = tiger_open_frequencies(recs)
    assert all(o == 0 and w == 0 for n, (o, w, d) in freq.items() if n < 3)
    assert all(o == d and w == 0 for n, (o, w, d) in freq.items() if n >= 3)
    assert tiger_policy_value(freq) == pytest.approx(9.569, abs=1e-3)


def test_particle_filter_matches_exact_belief():
    """Rejection-sampling updates of 4000 particles track perceive's posterior on a seeded observation sequence,
    within 4 standard errors of a sequential filter: each step adds the binomial error ``p (1 - p) / n`` of its
    resampling to the previous error carried through the Bayes map ``p' = L0 p / (L0 p + L1 (1 - p))``."""
    prob = tiger()
    m = prob.model
    sim = Simulator(m, reward_model(prob))
    rng = random.Random(1)
    n = 4000
    parts = [rng.randrange(2) for _ in range(n)]
    belief = perceive(m, m.initial_belief(), None, [None, None])
    p, var = 0.5, 0.25 / n
    for o in (0, 0, 1, 0, 0, 0, 1):                         # listen, hear left/right
        parts, how = update_particles(sim, parts, LISTEN, sim.obs_key([o, None]), n, rng)
        assert how == "rejection"
        belief = perceive(m, belief, LISTEN, [o, None])
        L0, L1 = (0.85, 0.15) if o == 0 else (0.15, 0.85)  # P(o | left), P(o | right)
        slope = L0 * L1 / (L0 * p + L1 * (1 - p)) ** 2     # d p' / d p
        p = float(belief.val[0][0, 0])
        var = slope ** 2 * var + p * (1 - p) / n
        est = parts.count(0) / n
        assert abs(est - p) < 4 * math.sqrt(var), (est, p, math.sqrt(var))


def test_particle_filter_importance_fallback():
    """An observation that rejection never produces within its tries falls back to importance resampling."""
    prob = tiger()
    sim = Simulator(prob.model, reward_model(prob))
    rng = random.Random(0)
    # every particle tiger-left; hearing right has probability 0.15 per draw: with 1 try per particle
    parts, how = update_particles(sim, [0] * 200, LISTEN, sim.obs_key([1, None]), 200, rng, max_tries=0)
    assert how == "importance" and set(parts) == {0}
    with pytest.raises(ValueError, match="empty"):
        update_particles(sim, [], LISTEN, 0, 10, rng)


def test_planner_particle_root():
    """root="particles": the planner's own filter (reset / observe) drives the root states."""
    prob = tiger()
    pl = POMCPPlanner(prob, POMCPConfig(simulations=200, root="particles", particles=500))
    pl.reset(0)
    for _ in range(3):
        pl.observe(LISTEN, [0, None])
    assert pl.particles.count(0) / 500 > 0.9                 # three "left"s: P(left) = 0.994
    res = pl.plan(prob.model.initial_belief(), generator=torch.Generator().manual_seed(0))  # a 50/50 belief
    root = res.tree.particles(0)
    assert len(root) == 200 and root.count(0) / 200 > 0.9    # the root states came from the particles


def test_simulator_samples_the_tables():
    """The flat sampler reproduces B and A of a factorised model (RockSample(2,1) with a stochastic sensor)."""
    prob = problems.make("rocksample", n=3, k=2, layout="random", layout_seed=1, model="factorised")
    m = prob.model
    sim = Simulator(m, reward_model(prob))
    rng = random.Random(0)
    s = [m.sizes[0] - 2, 1, 0]                                   # a cell, rock 0 good, rock 1 bad
    counts = np.zeros(3)
    check0 = 5
    n = 20000
    for _ in range(n):
        s2, key, r, term = sim.step(s, check0, rng.random)
        assert s2 == s and r == 0.0 and not term
        counts[key % 3] += 1                                     # key = position * 3 + sensor
    p_good = float(m.A[1].table.likelihood(check0, 1)[sim.flat(s) if False else
                   int(np.ravel_multi_index(tuple(s), m.A[1].sizes))])
    assert abs(counts[1] / n - p_good) < 4 * math.sqrt(p_good * (1 - p_good) / n)
    assert counts[0] == 0


def test_rocksample_reward_matches_environment():
    """R(s, a) of the POMCP reward model equals the environment's reward for every action from the start."""
    prob = problems.make("rocksample", n=3, k=2, layout="random", layout_seed=3)
    r = reward_model(prob)
    env = prob.env
    lay = env.layout
    Q = 2 ** lay.k
    for seed in range(4):
        env.reset(seed)
        q = int("".join("1" if g else "0" for g in env.good), 2)
        s = lay.cell(env.x, env.y) * Q + q
        for a in range(prob.model.num_actions):
            env.reset(seed)
            assert r.sa[a][s] == env.step(a).reward
    # sampling on a rock's cell
    (rx, ry) = lay.rocks[0]
    for q in range(Q):
        good = (q >> (lay.k - 1)) & 1
        assert r.sa[4][lay.cell(rx, ry) * Q + q] == (10.0 if good else -10.0)


def test_rocksample_preferred_rollout_and_terminal():
    """--heuristic gives preferred-action rollouts; exiting is terminal and the search respects the budget."""
    prob = problems.make("rocksample", n=3, k=2, layout="random", layout_seed=2, heuristic=True)
    base = make_planner("pomcp", prob, SearchConfig(simulations=300, delta=0.95))
    pl = POMCPPlanner(prob, dataclasses.replace(base.config, leaf="sampled"))
    expected = POMCPPlanner(prob, dataclasses.replace(base.config, leaf="expected"))
    assert pl.rollout is not None
    of_state, acts = pl.rollout
    assert len(of_state) == prob.model.num_states and all(acts)
    res = pl.plan(prob.model.initial_belief(), generator=torch.Generator().manual_seed(0))
    assert res.stats["simulations"] == 300 and res.stats["rollout_steps"] > 0 and pl.leaf_values is None
    assert sum(res.tree.aN[:prob.model.num_actions]) == 300
    res = expected.plan(prob.model.initial_belief(), generator=torch.Generator().manual_seed(0))
    assert res.stats["simulations"] == 300 and res.stats["rollout_steps"] == 0
    # the tabulated leaf value is the preferred-action rollout's expected return (a sampled mean agrees)
    from torchact.pomcp import expected_rollout_values
    V = expected_rollout_values(pl.sim, 0.95, 18, pl.rollout)
    assert V == expected.leaf_values
    rng, j0 = random.Random(0), 0
    tot, n = 0.0, 3000
    for _ in range(n):
        s, disc, term, d = pl.sim.unflat(j0), 1.0, False, 0
        while d < 5 and not term:
            a = acts[of_state[pl.sim.flat(s)]]
            s, _, rew, term = pl.sim.step(s, a[rng.randrange(len(a))], rng.random)
            tot += disc * rew
            disc *= 0.95
            d += 1
    assert abs(tot / n - V[5][j0]) < 4 * 10 * math.sqrt(5) / math.sqrt(n)   # |r| <= 10: sd <= 10 sqrt(5)
    sim = pl.sim
    exit_state = [prob.model.num_states - 1]
    assert sim.terminal(exit_state)


def test_tmaze_goes_to_the_cue_first():
    """At 1,500 simulations POMCP goes to the cue from the prior in 10 of 10 seeded decisions (at 500 it
    does in 13 of 20 with the expected leaf, 14 of 20 with the sampled one: the bound ``c`` explores the
    T-maze's 4 actions almost uniformly at that budget, docs/peers.md section 3b)."""
    prob = problems.make("tmaze")
    pl = make_planner("pomcp", prob, SearchConfig(simulations=1500, delta=0.9))
    acts = [pl.plan(prob.model.initial_belief(), generator=torch.Generator().manual_seed(s)).action
            for s in range(10)]
    assert [prob.model.actions[a] for a in acts] == ["go-cue"] * 10


def test_seconds_budget_and_errors():
    prob = tiger()
    pl = make_planner("pomcp", prob, SearchConfig(simulations=None, seconds=0.05))
    res = pl.plan(prob.model.initial_belief(), generator=torch.Generator().manual_seed(0))
    assert res.stats["simulations"] >= 1
    with pytest.raises(ValueError, match="simulation budget"):
        POMCPConfig(simulations=None, seconds=None)
    with pytest.raises(ValueError, match="kappa"):
        POMCPConfig(kappa=-1)
    with pytest.raises(ValueError, match="batch of 2"):
        b = prob.model.initial_belief()
        pl.plan(b.select(torch.tensor([0, 0])), generator=torch.Generator())


def test_same_seed_same_episode(tmp_path):
    out1, out2 = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    for out in (out1, out2):
        assert main(["--pomdp", TIGER, "--planner", "pomcp", "--sims", "100", "--episodes", "2", "--quiet",
                     "--max-steps", "5", "--out", str(out)]) == 0
    import json
    strip = lambda f: [{k: v for k, v in json.loads(l).items() if "seconds" not in k}  # noqa: E731
                       for l in f.read_text().splitlines()]
    assert strip(out1) == strip(out2)


def test_runs_on_every_problem():
    """The planner builds and plans on every registered problem's model."""
    for name in problems.names():
        kw = {"n": 3, "k": 2, "layout": "random"} if name == "rocksample" else {}
        prob = problems.make(name, **kw)
        pl = make_planner("pomcp", prob, SearchConfig(simulations=20))
        res = pl.plan(prob.model.initial_belief(), generator=torch.Generator().manual_seed(0))
        assert 0 <= res.action < prob.model.num_actions, name


def test_pomcp_particles_in_the_agent_loop():
    """--planner pomcp-particles: the agent loop drives the planner's own filter (reset on the first belief,
    observe after every step), Tiger still listens before opening, and its filter tracks the exact belief."""
    from torchact.agent import run_episode
    prob = tiger()
    planner = make_planner("pomcp-particles", prob, SearchConfig(simulations=300, delta=0.95))
    assert planner.own_belief and make_planner("pomcp", prob, SearchConfig(simulations=10)).own_belief   # reuse
    assert not POMCPPlanner(prob, POMCPConfig(simulations=10, reuse=False)).own_belief
    listened_first = 0
    for seed in range(20):
        rec = run_episode(prob.env, prob.model, planner, seed=seed, max_steps=2)
        first_open = next((t for t, a in enumerate(rec.actions) if a != "listen"), len(rec.actions))
        listened_first += first_open >= 1
        if rec.actions == ["listen", "listen"]:  # two listens: the filter's P(tiger-left) against the exact one
            b = prob.model.initial_belief()
            for o in rec.observations[1:]:
                b = perceive(prob.model, b, LISTEN, o)
            p_left = float(b.dense(prob.model.sizes)[0][0, 0])
            p_hat = planner.particles.count(0) / len(planner.particles)
            assert abs(p_hat - p_left) < 4 * math.sqrt(p_left * (1 - p_left) / len(planner.particles)) + 0.02
    assert listened_first >= 18


def test_the_reward_comes_from_the_problem_hook():
    """POMCP plans for ``Problem.reward`` (RockSample's is ``problems.rocksample.reward_table``, the T-maze's
    +/-1 on outcomes) and for ``ln C`` only where a problem gives none (the binary tree)."""
    from problems.rocksample import reward_table
    rs = problems.make("rocksample", n=3, k=2, layout="random", layout_seed=3)
    assert callable(rs.reward)
    assert reward_model(rs).sa == reward_table(rs.env.layout, rs.model.num_states, rs.model.num_actions).tolist()
    tm = problems.make("tmaze")
    r = reward_model(tm)
    assert r.sa is None and r.obs[0][0] == 1.0 and r.obs[0][1] == -1.0 and sum(r.obs[0]) == 0.0
    assert r.bounds() == (-1.0, 1.0)
    bt = problems.make("binary_tree", depth=3)
    assert bt.reward is None and reward_model(bt).source.startswith("preferences")
    # a plugin's own reward replaces the problem's: the same T-maze, rewarded for the cue outcomes only
    mine = RewardModel(None, [[1.0 if o % 4 >= 2 else 0.0 for o in range(16)]], "cue")
    assert reward_model(dataclasses.replace(tm, reward=mine)) is mine


def test_a_bad_reward_is_a_clear_error():
    tm = problems.make("tmaze")
    with pytest.raises(RewardError, match="non-finite"):
        RewardModel(None, [[math.nan] * 16], "nan")
    with pytest.raises(RewardError, match=r"sa must be \[U, S\]"):
        RewardModel([1.0, 2.0], [None], "flat")
    with pytest.raises(RewardError, match="non-finite"):
        RewardModel([[0.0, math.inf]], [None], "inf")
    with pytest.raises(RewardError, match=r"the model needs \[U, S\] = \[4, 8\]"):
        reward_model(dataclasses.replace(tm, reward=RewardModel([[0.0] * 8] * 3, [None], "short")))
    with pytest.raises(RewardError, match="16 outcomes"):
        reward_model(dataclasses.replace(tm, reward=RewardModel(None, [[0.0] * 15], "few")))
    with pytest.raises(RewardError, match="1 modalities"):
        reward_model(dataclasses.replace(tm, reward=RewardModel(None, [None, None], "many")))
    with pytest.raises(RewardError, match="must give a torchact.reward.RewardModel"):
        reward_model(dataclasses.replace(tm, reward=lambda: [1.0]))
    with pytest.raises(TypeError, match="reward must be a torchact.reward.RewardModel"):
        dataclasses.replace(tm, reward=[1.0, -1.0])


def _walk_equal(big, node, sub, snode, U):
    """The subtree of ``big`` below ``node`` and ``sub`` below ``snode`` hold the same counts, values and edges."""
    assert big.hN[node] == sub.hN[snode]
    assert big.aN[node * U:(node + 1) * U] == sub.aN[snode * U:(snode + 1) * U]
    assert big.aV[node * U:(node + 1) * U] == sub.aV[snode * U:(snode + 1) * U]
    edges = {(an % U, k): c for (an, k), c in big.children.items() if an // U == node}
    sedges = {(an % U, k): c for (an, k), c in sub.children.items() if an // U == snode}
    assert edges.keys() == sedges.keys()
    return sum(_walk_equal(big, edges[e], sub, sedges[e], U) for e in edges) + 1


def test_subtree_keeps_counts_values_and_particles():
    """POMCPTree.subtree (reuse): the history (listen, hear-left) of a 300-simulation Tiger tree as a tree of
    its own: every count, value and edge below it, renumbered, its particles the same states, depths from 0."""
    prob = tiger()
    pl = POMCPPlanner(prob, POMCPConfig(simulations=300, discount=0.95, max_depth=18))
    tree = pl.plan(prob.model.initial_belief(), generator=torch.Generator().manual_seed(0)).tree
    child = tree.child(0, LISTEN, 0)
    sub, kept = tree.subtree(child)
    assert kept == sub.num_nodes == _walk_equal(tree, child, sub, 0, 3) > 10
    assert sorted(sub.particles(0)) == sorted(tree.particles(child)) and len(sub.particles(0)) == tree.hN[child]
    below = [h for h in range(tree.num_nodes) if _below(tree, child, h)]
    assert sub.depth == sorted(sub.depth) and sub.depth[0] == 0
    assert max(sub.depth) == max(tree.depth[h] for h in below) - tree.depth[child]
    assert len(sub.p_node) == sum(1 for h in tree.p_node if h in set(below))


def _below(tree, top, h):
    """Whether history ``h`` lies in the subtree of ``top``."""
    parent = {c: an // tree.num_actions for (an, _), c in tree.children.items()}
    while h != top and h in parent:
        h = parent[h]
    return h == top


def test_reuse_continues_the_real_histories_subtree():
    """POMCPConfig.reuse: after the real (listen, hear-left) the next decision adds its simulations to the kept
    subtree (root visits = kept + new), reported as reused_nodes; an (action, observation) the last tree never
    reached starts a new tree; a new episode drops the tree; the agent loop drives it (own_belief), seeded."""
    from torchact.agent import run_episode
    prob = tiger()
    cfg = POMCPConfig(simulations=200, discount=0.95, max_depth=18, reuse=True)
    pl = POMCPPlanner(prob, cfg)
    assert pl.own_belief and pl.particles is None
    gen = lambda s: torch.Generator().manual_seed(s)                        # noqa: E731
    b0 = prob.model.initial_belief()
    pl.reset(0, b0)
    r1 = pl.plan(b0, generator=gen(0))
    assert r1.stats["reused_nodes"] == 0
    child = r1.tree.child(0, LISTEN, 0)
    kept_visits, kept_nodes = r1.tree.hN[child], r1.tree.subtree(child)[1]
    assert pl.observe(LISTEN, [0, None]) is None
    b1 = perceive(prob.model, b0, LISTEN, [0, None])
    r2 = pl.plan(b1, generator=gen(1))
    assert r2.stats["reused_nodes"] == kept_nodes > 1 and r2.tree.hN[0] == kept_visits + 200
    # one simulation tries one root action: observing another leaves nothing to keep
    one = POMCPPlanner(prob, dataclasses.replace(cfg, simulations=1))
    one.reset(0, b0)
    tried = one.plan(b0, generator=gen(0)).action
    one.observe((tried + 1) % 3, [0, None])
    assert one.plan(b1, generator=gen(1)).stats["reused_nodes"] == 0
    # the agent loop: no reuse at the first decision, then kept subtrees; the same seed the same episode
    recs = [run_episode(prob.env, prob.model, pl, seed=4, max_steps=6) for _ in range(2)]
    assert recs[0].reused_nodes[0] == 0 and all(n > 0 for n in recs[0].reused_nodes[1:])
    assert recs[0].actions == recs[1].actions and recs[0].reused_nodes == recs[1].reused_nodes
    with pytest.raises(ValueError, match="reuse must be True or False"):
        POMCPConfig(reuse="yes")


@pytest.mark.slow
def test_tiger_reuse_opens_after_two_net_hears_at_5000_simulations():
    """Issue 25: after two net hears (P(tiger left) = 0.9698) opening the right door is worth 0.76 more than
    listening (18 steps left). With the tree kept from the decisions at 0 and 1 hears (reuse), 5,000 simulations
    open it in at least 7 of 8 seeded decisions (8 of 8 measured, docs/peers.md section 3d); a fresh tree
    is a coin toss there (4 of 8 at 5,000, 5 of 8 at 20,000)."""
    from benchmarks.pomcp_budget import p_left, make, tiger_exact_q
    from torchact.model import Belief
    prob, gamma, depth, _ = make("tiger")
    q = tiger_exact_q(2, depth, gamma)
    assert q[OPEN_RIGHT] - q[LISTEN] == pytest.approx(0.76, abs=0.01)
    bel = lambda n: Belief([torch.tensor([[p_left(n), 1 - p_left(n)]], dtype=prob.model.dtype)], [None])  # noqa: E731
    pl = POMCPPlanner(prob, POMCPConfig(simulations=5000, discount=gamma, max_depth=depth, reuse=True))
    acts = []
    for seed in range(8):
        pl.reset(seed)
        for k in range(2):
            pl.plan(bel(k), generator=torch.Generator().manual_seed(1000 * seed + k))
            pl.observe(LISTEN, [0, None])
        acts.append(pl.plan(bel(2), generator=torch.Generator().manual_seed(seed)).action)
    assert acts.count(OPEN_RIGHT) >= 7, acts
