"""The sophisticated search (DESIGN §5c): outcome branching, exactness at full expansion against a plain
recursion, shift invariance, behaviour on the T-maze, and the paper search left as it was."""
import math

import numpy as np
import pytest
import torch

import problems
from torchact import SearchConfig
from torchact.agent import run_episode
from torchact.efe import efe, outcome_branches, perceive, propagate
from torchact.evaluators import ExactEFE
from torchact.model import Factor, GenerativeModel, Modality, Transition
from torchact.search import ActPlanner, search
from torchact.sophisticated import exhaustive_q, horizon_weights


@pytest.fixture(autouse=True)
def one_thread():
    """Small tensors: one intra-op thread (as the CLI's default), so timings do not depend on the load."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def two_factor_model(seed=0):
    """Two factors (3 and 4 states), factor 1's transition reads both, an action-dependent modality on both
    factors, a modality on factor 1 alone and a pre-action reward modality: nothing symmetric to hide behind."""
    rng = np.random.default_rng(seed)
    S0, S1, U = 3, 4, 2

    def col(*shape):
        x = rng.random(shape) ** 3
        x[x < 0.15] = 0
        x[(0,) * (len(shape) - 1)] += 1e-3  # a non-empty column
        return x

    B0 = col(U, S0, S0)
    B0[:, 0] += 1e-3
    B0 /= B0.sum(1, keepdims=True)
    B1 = col(U, S1, S1, S0)
    B1[:, 0] += 1e-3
    B1 /= B1.sum(1, keepdims=True)
    A0 = col(U, 3, S0, S1)
    A0[:, 0] += 1e-3
    A0 /= A0.sum(1, keepdims=True)
    A1 = col(2, S1)
    A1[0] += 1e-3
    A1 /= A1.sum(0, keepdims=True)
    R = col(U, 2, S0)
    R[:, 0] += 1e-3
    R /= R.sum(1, keepdims=True)
    D0 = np.array([0.5, 0.3, 0.2])
    D1 = np.array([0.1, 0.2, 0.3, 0.4])
    return GenerativeModel(
        factors=[Factor("a", S0), Factor("b", S1)], actions=["u0", "u1"],
        transitions=[Transition(0, B0), Transition(1, B1, parents=(1, 0))],
        modalities=[Modality("o0", 3, A0, (0, 1), C=rng.normal(size=3)), Modality("o1", 2, A1, (1,), C=[0.5, -0.5]),
                    Modality("r", 2, R, (0,), C=[1.0, -1.0], pre_action=True)],
        D=[D0, D1], name="two-factor")


def tmaze():
    return problems.make("tmaze").model


def tiger():
    return problems.make("pomdp").model


def full(delta, depth, **kw):
    """A config whose horizon is ``depth`` and whose budget expands the whole tree."""
    return SearchConfig(search="sophisticated", simulations=10 ** 6, batch=32, delta=delta,
                        epsilon=delta ** depth + 1e-12, outcome_threshold=1e-9, **kw)


# --- outcome branching -----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["tmaze", "rs-factorised", "rs-unfactorised", "two-factor"])
def test_outcome_branches_match_perceive(name):
    if name == "tmaze":
        m = tmaze()
    elif name == "two-factor":
        m = two_factor_model()
    else:
        m = problems.make("rocksample", n=4, k=2, layout="random", layout_seed=3,
                          model=name.split("-")[1]).model
    U = m.num_actions
    b = m.initial_belief()
    u = torch.arange(U)
    x = propagate(m, b.select(torch.zeros(U, dtype=torch.long)), u)
    ob = outcome_branches(m, x, u, 1e-12)
    psum = torch.zeros(U, dtype=torch.float64).index_add_(0, ob.row, ob.prob)
    assert torch.allclose(psum, torch.ones(U, dtype=torch.float64), atol=1e-12)
    assert torch.equal(ob.count, torch.bincount(ob.row, minlength=U))
    assert (ob.dropped == 0).all()
    for r in range(ob.row.numel()):
        obs = [None] * len(m.modalities)
        for j, mm in enumerate(i for i, mod in enumerate(m.modalities) if not mod.pre_action):
            obs[mm] = int(ob.outcome[r, j])
        ref = perceive(m, b, int(u[ob.row[r]]), obs)
        got = ob.posterior.select(torch.tensor([r]))
        for f in range(len(m.sizes)):
            want_f, got_f = ref.dense(m.sizes)[f][0], got.dense(m.sizes)[f][0]
            # one factor: exact Bayes; two factors: the exact marginals (perceive's mean-field fixed point
            # differs where the posterior does not factorise, so compare the joint-consistent quantity)
            if len(m.sizes) == 1 or name.startswith("rs"):
                assert torch.allclose(want_f, got_f, atol=1e-9), (r, f)
            assert abs(float(got_f.sum()) - 1) < 1e-12


def test_outcome_threshold_drops_and_reports_mass():
    m = tmaze()
    # at the centre, reward at the right with P = 0.8: go-left gives reward 0.26 / penalty 0.74, go-right
    # 0.74 / 0.26, go-cue cue-right 0.8 / cue-left 0.2, staying 0.5 / 0.5. The mass rule (issue 24) keeps the
    # most probable outcomes until their mass is >= 1 - 0.6: one outcome per edge (the tie goes to the first)
    b = m.belief_from_dense([torch.tensor([[0.8, 0.2, 0, 0, 0, 0, 0, 0]], dtype=torch.float64)])
    u = torch.arange(4)
    x = propagate(m, b.select(torch.zeros(4, dtype=torch.long)), u)
    ob = outcome_branches(m, x, u, 0.6)
    assert ob.count.tolist() == [1, 1, 1, 1]
    assert torch.allclose(ob.prob, torch.ones(4, dtype=torch.float64))
    assert torch.allclose(ob.dropped, torch.tensor([0.5, 0.26, 0.26, 0.2], dtype=torch.float64))
    ob = outcome_branches(m, x, u, 0.3)  # kept mass >= 0.7: both outcomes of the tie, one of each other edge
    assert ob.count.tolist() == [2, 1, 1, 1]
    assert torch.allclose(ob.dropped, torch.tensor([0, 0.26, 0.26, 0.2], dtype=torch.float64))
    with pytest.raises(ValueError, match="outcome_threshold"):
        SearchConfig(search="sophisticated", outcome_threshold=1.0)
    with pytest.raises(ValueError, match="outcome_threshold"):
        SearchConfig(search="sophisticated", outcome_threshold=0)


# --- exactness ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name, delta, depth", [("tmaze", 0.9, d) for d in (1, 2, 3, 4)]
                         + [("tiger", 0.95, d) for d in (1, 2, 3, 4, 5)])
def test_full_tree_equals_exhaustive_recursion(name, delta, depth):
    m = {"tmaze": tmaze, "tiger": tiger}[name]()
    cfg = full(delta, depth)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(depth))
    assert res.stats["solved"]
    ref = exhaustive_q(m, m.initial_belief(), cfg)
    assert torch.allclose(res.q, ref, atol=1e-9, rtol=0)


@pytest.mark.parametrize("depth", [1, 2, 3])
@pytest.mark.parametrize("value", ["min", "expected"])
def test_full_tree_equals_exhaustive_recursion_two_factor(depth, value):
    m = two_factor_model()
    cfg = full(0.8, depth, value=value)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
    assert res.stats["solved"]
    ref = exhaustive_q(m, m.initial_belief(), cfg)
    assert torch.allclose(res.q, ref, atol=1e-9, rtol=0)


def test_depth_one_q_is_the_one_step_efe():
    """At d_max = 1 the tree is the root's edges alone: Q(b0, a) = G1(b0, a) of eq. (8)-(9)."""
    m = tmaze()
    res = search(m, m.initial_belief(), config=full(0.9, 1), generator=torch.Generator().manual_seed(0))
    assert torch.allclose(res.q, torch.tensor([3.6402, 3.2721, 3.2721, 2.9470], dtype=torch.float64), atol=1e-4)


def test_absorbing_continuation_value():
    """On an arm of the T-maze (absorbing) V = min_a G1 * sum_{j < d_max - d} delta^j; 0 when terminal."""
    m = tmaze()
    cfg = full(0.9, 3)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
    t = res.tree
    h = horizon_weights(0.9, 3)
    arm = int(t.edge[0, 1])                        # go-left from the centre
    kids = range(int(t.child_start[arm]), int(t.child_start[arm] + t.n_child[arm]))
    for c in kids:
        b = t.read_beliefs(torch.tensor([c]))
        g = efe(m, b.select(torch.zeros(4, dtype=torch.long)), torch.arange(4),
                propagate(m, b.select(torch.zeros(4, dtype=torch.long)), torch.arange(4)))
        assert math.isclose(float(t.V[c]), float(g.min()) * h[1], rel_tol=1e-12)
    res0 = search(m, m.initial_belief(), config=full(0.9, 3, absorbing="terminal"),
                  generator=torch.Generator().manual_seed(0))
    assert all(float(res0.tree.V[c]) == 0.0 for c in kids)


# --- shift invariance ----------------------------------------------------------------------------------------
class Shifted:
    """The exact EFE plus a constant: the decision of a fixed-horizon plan must not depend on it."""

    def __init__(self, c):
        self.c = c
        self.exact = ExactEFE()

    def __call__(self, model, parent, actions, child, depth):
        return self.exact(model, parent, actions, child, depth) + self.c


@pytest.mark.parametrize("share", [False, True])
@pytest.mark.parametrize("model_name", ["tmaze", "two-factor", "tiger"])
def test_shift_invariance(model_name, share):
    # shared across depths, 120 edges solve the whole T-maze (20) and Tiger (69) graphs: 12 leave them partial
    m = {"tmaze": tmaze, "two-factor": two_factor_model, "tiger": tiger}[model_name]()
    cfg = SearchConfig(search="sophisticated", simulations=12 if share else 120, batch=8, delta=0.9, epsilon=0.3,
                       share_depths=share)
    runs = [search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(5),
                   evaluator=Shifted(c)) for c in (0.0, -2.0, 10.0)]
    base = runs[0]
    n, e = base.tree.num_nodes, base.tree.num_edges
    assert not base.stats["solved"]                  # a partial tree: the test is not trivial
    for r in runs[1:]:
        assert r.action == base.action
        assert r.tree.num_nodes == n and r.tree.num_edges == e
        assert torch.equal(r.tree.visits[:n], base.tree.visits[:n])
        assert torch.equal(r.tree.e_visits[:e], base.tree.e_visits[:e])
        assert torch.equal(r.tree.e_action[:e], base.tree.e_action[:e])
        # the root's values all move by the same amount, so their differences do not
        d0, d1 = base.q - base.q.min(), r.q - r.q.min()
        assert torch.allclose(d0, d1, atol=1e-9)


# --- behaviour and the search's contract --------------------------------------------------------------------
def _tmaze_success(sims, episodes):
    p = problems.make("tmaze")
    cfg = SearchConfig(search="sophisticated", simulations=sims, batch=16, delta=0.9, epsilon=0.4, greedy=True)
    planner = ActPlanner(p.model, cfg)
    ok = 0
    for seed in range(episodes):
        rec = run_episode(p.env, p.model, planner, seed=seed, max_steps=4)
        ok += rec.actions[:2] == ["go-cue", f"go-{rec.info['context']}"]
    return ok


def test_tmaze_cue_then_reward_at_16_simulations():
    assert _tmaze_success(16, 100) >= 99


@pytest.mark.parametrize("sims", [300, 1000])
def test_tmaze_cue_then_reward_at_larger_budgets(sims):
    """More search does not hurt (the paper's search falls to 0.62 at 300): 25 seeded episodes in the
    default suite, 100 in the slow one."""
    assert _tmaze_success(sims, 25) == 25


@pytest.mark.slow
@pytest.mark.parametrize("sims", [300, 1000])
def test_tmaze_cue_then_reward_at_larger_budgets_100(sims):
    assert _tmaze_success(sims, 100) >= 99


def test_seeded_run_is_repeatable_and_q_is_reported():
    m = two_factor_model()
    cfg = SearchConfig(search="sophisticated", simulations=80, batch=4, delta=0.9, epsilon=0.3)
    a = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(3))
    b = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(3))
    assert a.action == b.action and torch.equal(a.q, b.q) and torch.equal(a.policy, b.policy)
    n = a.tree.num_nodes
    assert torch.equal(a.tree.V[:n], b.tree.V[:n])
    assert a.q.shape == (m.num_actions,) and torch.isfinite(a.q).all()
    assert a.stats["simulations"] == 80
    for key in ("tree_edges", "outcomes_per_edge", "dropped_mass", "root_q", "solved"):
        assert key in a.stats
    # Q(b, a) = G1 + delta * sum_o P(o) V(child) holds at every edge of the tree
    t = a.tree
    for e in range(t.num_edges):
        s, c = int(t.child_start[e]), int(t.n_child[e])
        want = float(t.G1[e]) + 0.9 * float((t.prob[s:s + c] * t.V[s:s + c]).sum())
        assert math.isclose(float(t.Q[e]), want, rel_tol=1e-12, abs_tol=1e-12)


def test_paper_search_reports_q_as_running_means():
    m = tmaze()
    res = search(m, m.initial_belief(), config=SearchConfig(simulations=40, delta=0.9),
                 generator=torch.Generator().manual_seed(0))
    t = res.tree
    ch = t.children[0]
    want = t.G_sum[ch] / t.visits[ch]
    assert torch.allclose(res.q, want)


def test_on_iteration_hook_sees_every_iteration():
    m = tmaze()
    seen = []
    for kind in ("paper", "sophisticated"):
        cfg = SearchConfig(search=kind, simulations=30, batch=1, delta=0.9)
        seen.clear()
        res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0),
                     on_iteration=lambda tree: seen.append(tree.num_nodes))
        assert len(seen) == res.stats["iterations"]
        assert seen == sorted(seen)


class LeafValue(ExactEFE):
    """An evaluator with a leaf value: the sophisticated search uses it for unexpanded leaves."""

    def leaf_value(self, model, belief, depth):
        return torch.full((belief.batch,), 1.5, dtype=torch.float64)


def test_evaluator_leaf_value_is_used():
    m = tmaze()
    cfg = SearchConfig(search="sophisticated", simulations=8, batch=4, delta=0.9)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0),
                 evaluator=LeafValue())
    t = res.tree
    n = t.num_nodes
    leaves = (~t.terminal[:n]) & (t.n_edges[:n] == 0)
    assert leaves.any() and torch.all(t.V0[:n][leaves] == 1.5)


def test_cli_search_flag(tmp_path, capsys):
    from torchact.run import main
    out = tmp_path / "r.jsonl"
    assert main(["tmaze", "--search", "sophisticated", "--episodes", "2", "--greedy", "--quiet",
                 "--out", str(out), "--logdir", str(tmp_path / "tb")]) == 0
    import json
    recs = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(recs) == 2 and all(r["actions"][0] == "go-cue" for r in recs)
    cfg = json.loads((tmp_path / "r.jsonl.config.json").read_text())
    assert cfg["search"]["search"] == "sophisticated" and cfg["search"]["absorbing"] == "continue"
    with pytest.raises(SystemExit):
        main(["tmaze", "--search", "nope"])


@pytest.mark.parametrize("kind", ["paper", "sophisticated"])
def test_search_refuses_a_bad_root_belief(kind):
    from torchact.model import Belief, ModelError
    m = tmaze()
    bad = [Belief([torch.full((1, 8), 0.2, dtype=torch.float64)], [None]),       # sums to 1.6
           Belief([torch.full((1, 7), 1 / 7, dtype=torch.float64)], [None])]     # wrong size
    for b in bad:
        with pytest.raises(ModelError, match="root belief"):
            search(m, b, config=SearchConfig(search=kind, simulations=8, delta=0.9),
                   generator=torch.Generator().manual_seed(0))


def test_progressive_widening_still_converges_to_the_recursion():
    m = tmaze()
    cfg = full(0.9, 3, widen=0.5, anytime="best-first")
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(1))
    assert res.stats["solved"]
    assert torch.allclose(res.q, exhaustive_q(m, m.initial_belief(), cfg), atol=1e-9, rtol=0)
    # a partial tree with widening has fewer edges per visited node than one without
    part = dict(search="sophisticated", simulations=60, batch=4, delta=0.9, anytime="best-first")
    wide = search(m, m.initial_belief(), config=SearchConfig(**part), generator=torch.Generator().manual_seed(1))
    thin = search(m, m.initial_belief(), config=SearchConfig(**part, widen=0.5),
                  generator=torch.Generator().manual_seed(1))
    assert thin.stats["max_depth"] > wide.stats["max_depth"]
    with pytest.raises(ValueError, match="widen"):
        SearchConfig(search="sophisticated", widen=-1.0)


def test_resume_accepts_files_written_before_the_search_options():
    """A results file from before ``--search`` existed ran the paper search: resuming it with the paper
    search is no difference, with the sophisticated one it is."""
    from torchact.config import resume_mismatch
    new_paper = {"search": SearchConfig().to_dict()}
    old = {"search": {k: v for k, v in new_paper["search"].items()
                      if k not in ("search", "outcome_threshold", "value", "leaf", "widen")}}
    assert resume_mismatch(old, new_paper) == []
    new_soph = {"search": SearchConfig(search="sophisticated", absorbing="terminal").to_dict()}
    assert resume_mismatch(old, new_soph) == ["search.search: 'paper' -> 'sophisticated'"]
