"""The sophisticated search's anytime rules (issue 22): iterative deepening is exact at every complete depth,
the bounds rule's lower bound holds, merged outcomes and shared beliefs change no value, a reused tree starts
from the agent's posterior, and a time budget ends the decision."""
import math

import pytest
import torch

import problems
from torchact import sophisticated
from torchact.efe import perceive
from torchact.evaluators import ExactEFE
from torchact.search import ActPlanner, SearchConfig, search
from torchact.sophisticated import exhaustive_q
from torchact.tree import ROOT

from test_sophisticated import one_thread, tiger, tmaze, two_factor_model  # noqa: F401 (an autouse fixture)


def depth_config(delta, depth, **kw):
    return SearchConfig(search="sophisticated", simulations=10 ** 6, batch=8, delta=delta,
                        epsilon=delta ** depth + 1e-12, outcome_threshold=1e-9, **kw)


MODELS = {"tiger": tiger, "tmaze": tmaze, "two-factor": two_factor_model}


@pytest.mark.parametrize("share", [False, True])
@pytest.mark.parametrize("name", ["tiger", "tmaze", "two-factor"])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_deepening_at_a_budget_that_solves_depth_d_is_exhaustive_q_at_d(name, d, share):
    """A budget one edge past the depth-d tree: the search stops inside depth d + 1 and acts on depth d,
    whose root q is the exhaustive recursion's at horizon d (``leaf="zero"``: the d-step problem). With beliefs
    shared across depths a deeper level can cost no new edge (every belief in it was met above), so the
    search may solve a depth past d on that budget; its q is then the exhaustive recursion's at that depth."""
    m = MODELS[name]()
    b = m.initial_belief()
    at_d = depth_config(0.9, d, leaf="zero", share_depths=share)
    edges_d = search(m, b, config=at_d, generator=torch.Generator().manual_seed(0)).stats["tree_edges"]
    cfg = SearchConfig(search="sophisticated", simulations=edges_d + 1, batch=8, delta=0.9,
                       epsilon=0.9 ** 6 + 1e-12, outcome_threshold=1e-9, leaf="zero", share_depths=share)
    res = search(m, b, config=cfg, generator=torch.Generator().manual_seed(0))
    solved = res.stats["solved_depth"]
    assert solved == d and not res.stats["solved"] if not share else solved >= d
    at = depth_config(0.9, solved, leaf="zero")
    assert torch.allclose(res.q, exhaustive_q(m, b, at), atol=1e-10, rtol=0)


@pytest.mark.parametrize("name", ["tiger", "tmaze", "two-factor"])
@pytest.mark.parametrize("anytime", ["deepening", "bounds", "best-first"])
def test_merged_outcomes_give_the_unmerged_root_q(name, anytime):
    m = MODELS[name]()
    b = m.initial_belief()
    runs = [search(m, b, config=depth_config(0.9, 3, anytime=anytime, merge=merge),
                   generator=torch.Generator().manual_seed(1)) for merge in (True, False)]
    exact = exhaustive_q(m, b, depth_config(0.9, 3))
    if anytime == "bounds":  # AO* stops once its best plan is closed: that plan's value is exact
        for r in runs:
            assert int(torch.argmin(r.q)) == int(torch.argmin(exact))
            assert math.isclose(float(r.q.min()), float(exact.min()), abs_tol=1e-9)
        assert math.isclose(float(runs[0].q.min()), float(runs[1].q.min()), abs_tol=1e-12)
    else:
        assert all(r.stats["solved"] for r in runs)
        assert torch.allclose(runs[0].q, runs[1].q, atol=1e-12, rtol=0)
        assert torch.allclose(runs[0].q, exact, atol=1e-9, rtol=0)
    if name == "tiger":  # the opens' two outcomes (both the uniform belief) are one child
        assert runs[0].stats["tree_edges"] < runs[1].stats["tree_edges"]


@pytest.mark.parametrize("share", [False, True])
def test_tiger_has_2d_plus_1_distinct_beliefs_at_depth_d(share):
    """Tiger's depth-d beliefs are the 2d + 1 net listen counts -d .. d (an open resets to the uniform one).
    Shared within a depth: 2d + 1 own nodes at depth d; shared across depths too, only the two new extremes
    +-d are new at depth d (the others, the uniform belief among them, were met above), so the whole depth-D
    tree costs 3 (2D - 1) edges instead of 3 D^2."""
    m = tiger()
    res = search(m, m.initial_belief(), config=depth_config(0.95, 5, share_depths=share),
                 generator=torch.Generator().manual_seed(0))
    t = res.tree
    n = t.num_nodes
    own = t.alias[:n] < 0
    for d in range(1, 5):
        assert int(((t.depth[:n] == d) & own).sum()) == (2 if share else 2 * d + 1)
    # every depth-4 belief was expanded once: 3 actions each, 2 children for a listen, 1 for an open
    assert res.stats["tree_edges"] == (3 * (2 * 5 - 1) if share else sum(3 * (2 * d - 1) for d in range(1, 6)))


def test_bounds_lower_bound_holds_at_every_budget():
    m = tiger()
    b = m.initial_belief()
    full = depth_config(0.95, 5, anytime="bounds", leaf="zero")
    exact = float(exhaustive_q(m, b, full).min())
    for sims in (3, 10, 30, 60):
        cfg = SearchConfig(**{**full.to_dict(), "simulations": sims})
        res = search(m, b, config=cfg, generator=torch.Generator().manual_seed(0))
        assert float(res.tree.L[ROOT]) <= exact + 1e-9
    res = search(m, b, config=full, generator=torch.Generator().manual_seed(0))
    assert math.isclose(float(res.tree.L[ROOT]), exact, abs_tol=1e-9)


@pytest.mark.parametrize("name", ["tiger", "tmaze"])
def test_reused_root_holds_the_posterior_and_gives_a_fresh_trees_q(name):
    """Act, observe the most probable outcome, perceive: the next decision starts from the child that holds
    ``perceive``'s posterior, and once the tree is complete again its q is a fresh search's."""
    m = tiger() if name == "tiger" else tmaze()
    cfg = depth_config(0.95, 4, reuse=True)
    planner = ActPlanner(m, cfg)
    b = m.initial_belief()
    planner.reset(0, b)
    gen = torch.Generator().manual_seed(0)
    first = planner.plan(b, generator=gen)
    a, t = first.action, first.tree
    e = int(t.edge[ROOT, a])
    s, c = int(t.child_start[e]), int(t.n_child[e])
    kid = s + int(torch.argmax(t.prob[s:s + c]))
    observed = [i for i, mod in enumerate(m.modalities) if not mod.pre_action]
    o = [None] * len(m.modalities)
    for j, mi in enumerate(observed):
        o[mi] = int(t.outcome[kid, j])
    post = perceive(m, b, a, o)
    planner.observe(a, o)
    second = planner.plan(post, generator=gen)
    assert second.stats["reused_nodes"] > 1 and second.stats["rebuilt"] is False
    want = torch.cat(post.dense(m.sizes), 1)
    held = torch.cat(t.read_beliefs(torch.tensor([kid])).dense(m.sizes), 1)
    assert torch.allclose(held, want, atol=1e-12, rtol=0)
    assert torch.equal(torch.cat(second.tree.read_beliefs(torch.tensor([ROOT])).dense(m.sizes), 1), want)
    fresh = search(m, post, config=SearchConfig(**{**cfg.to_dict(), "reuse": False}),
                   generator=torch.Generator().manual_seed(0))
    assert second.stats["solved"] and torch.allclose(second.q, fresh.q, atol=1e-9, rtol=0)
    assert second.stats["simulations"] < fresh.stats["simulations"]
    assert second.tree.num_nodes == fresh.tree.num_nodes


def test_a_reuse_mismatch_is_a_rebuild():
    m = tiger()
    cfg = depth_config(0.95, 3, reuse=True)
    planner = ActPlanner(m, cfg)
    b = m.initial_belief()
    planner.reset(0, b)
    first = planner.plan(b, generator=torch.Generator().manual_seed(0))
    planner.observe(first.action, [0])
    skewed = m.belief_from_dense([torch.tensor([[0.3, 0.7]], dtype=torch.float64)])
    second = planner.plan(skewed, generator=torch.Generator().manual_seed(0))
    assert second.stats["rebuilt"] is True and second.stats["reused_nodes"] == 0


class Clocked(ExactEFE):
    """The exact EFE on a clock that advances ``cost`` seconds per scored edge: a time budget measured in
    work, so that the test does not depend on the machine's load."""

    def __init__(self, cost):
        super().__init__()
        self.cost, self.now = cost, 0.0

    def __call__(self, model, parent, actions, child, depth):
        self.now += self.cost * actions.numel()
        return super().__call__(model, parent, actions, child, depth)


@pytest.mark.parametrize("anytime", ["deepening", "bounds", "best-first"])
def test_a_time_budget_ends_the_decision_rocksample(anytime, monkeypatch):
    """RS(7,8) at 0.05 s, each scored edge costing 1 ms of the search's clock: no iteration starts after the
    deadline and the overrun beyond the last check is at most the budget, so the decision ends within 2x of
    it; most of the budget is used. Real seconds: docs/sophisticated.md gives the idle-machine command."""
    p = problems.make("rocksample", heuristic=True)
    ev = Clocked(1e-3)
    monkeypatch.setattr(sophisticated, "_now", lambda: ev.now)
    cfg = SearchConfig(search="sophisticated", simulations=None, seconds=0.05, anytime=anytime)
    res = search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0),
                 prior=p.prior, evaluator=ev)
    st = res.stats
    assert st["iterations"] >= 2 and st["last_check"] < 0.05
    assert st["seconds"] - st["last_check"] <= 0.05 and st["seconds"] <= 0.1
    assert st["evaluations"] * 1e-3 >= 0.025


def test_cli_anytime_merge_reuse_flags(tmp_path, capsys):
    """The flags reach the config file; --reuse records the kept nodes per decision (0 at an episode's first);
    a bad rule and widening outside best-first are one-line errors (exit 2)."""
    import json

    from torchact.run import main
    out = tmp_path / "r.jsonl"
    assert main(["tmaze", "--episodes", "2", "--greedy", "--quiet", "--reuse", "--anytime", "deepening",
                 "--no-merge", "--out", str(out)]) == 0
    recs = [json.loads(line) for line in out.read_text().splitlines()]
    assert all(len(r["reused_nodes"]) == r["steps"] and r["reused_nodes"][0] == 0 for r in recs)
    assert any(n > 0 for r in recs for n in r["reused_nodes"])
    cfg = json.loads((tmp_path / "r.jsonl.config.json").read_text())["search"]
    assert (cfg["anytime"], cfg["merge"], cfg["reuse"]) == ("deepening", False, True)
    for bad in (["--anytime", "sideways"], ["--widen", "1"]):
        with pytest.raises(SystemExit) as e:
            main(["tmaze", "--search", "sophisticated", "--episodes", "1", "--quiet", *bad])
        assert e.value.code == 2
    assert "widen applies to anytime='best-first' only" in capsys.readouterr().err


def test_beliefs_shared_across_depths_give_the_tree_root_q_at_a_fraction_of_the_edges():
    """Tiger at d_max 8, solved whole: the DAG (a belief met again deeper shares its edges, values per
    depth) and the tree have the same root q to 1e-9, the tree with 3 d^2 = 192 edges, the DAG 3 (2d - 1) = 45."""
    m = tiger()
    b = m.initial_belief()
    runs = [search(m, b, config=depth_config(0.95, 8, share_depths=share), generator=torch.Generator().manual_seed(0))
            for share in (False, True)]
    assert all(r.stats["solved"] for r in runs)
    assert [r.stats["tree_edges"] for r in runs] == [192, 45]
    assert torch.allclose(runs[0].q, runs[1].q, atol=1e-9, rtol=0)
