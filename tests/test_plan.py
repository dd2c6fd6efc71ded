"""See the plan (issue 25 item 5): the principal variation in explain (--step N) and --verbose runs, the
flat-root-Q warning, action names in TensorBoard tags, tree pictures of the sophisticated search."""
from __future__ import annotations

import os

import pytest
import torch

from torchact.agent import first_belief
from torchact.explain import one_step_terms
from torchact.plan import flat_root_q, format_pv, principal_variation
from torchact.flags import config_from_argv
from torchact.workers import build

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _Out:
    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def _cli(module, *args):
    """``python -m MODULE ARGS`` in this process (a subprocess per call made the file take minutes)."""
    import contextlib
    import importlib
    import io

    main = importlib.import_module(module).main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([*args, "--threads", "1"])
        except SystemExit as e:
            rc = e.code
    return _Out(rc, out.getvalue(), err.getvalue())


def tmaze_first_decision(search):
    # --no-merge: with merging (the default, issue 22) the arm's reward and penalty outcomes, whose posteriors
    # are equal, are one child (p 1, labelled by the first outcome); the closed form here is per outcome
    extra = ["--no-merge"] if search == "sophisticated" else []
    built = build(config_from_argv(["tmaze", "--search", search, *extra]))
    model = built.problem.model
    _, belief = first_belief(built.problem.env, model, 0)
    res = built.planner.plan(belief, generator=torch.Generator().manual_seed(0))
    return model, belief, res


def test_pv_on_the_tmaze_matches_the_closed_form():
    """Sophisticated search, first decision: the cue, then either cue (P = 1/2, the context prior), then the
    cued arm, whose reward outcome has P = reward_prob = 0.9; each step's G1 is the one-step G of eq. (8)."""
    model, belief, res = tmaze_first_decision("sophisticated")
    pv = principal_variation(res.tree, model)
    assert [s.action for s in pv] == ["go-cue", "go-left"]
    assert pv[0].outcome == {"outcome": "cue:cue-left"} and pv[0].p == pytest.approx(0.5, abs=1e-12)
    assert pv[1].outcome == {"outcome": "left:reward"} and pv[1].p == pytest.approx(0.9, abs=1e-12)
    risk, amb = one_step_terms(model, belief)
    assert pv[0].G1 == pytest.approx(float((risk + amb).sum(1)[3]), abs=1e-9)
    assert pv[0].q == pytest.approx(float(res.q.min()), abs=1e-12) and pv[0].q == float(res.q[3])
    assert pv[1].belief["state"] == ("left/left", pytest.approx(1.0))
    text = format_pv(pv)
    assert "go-cue" in text and "cue:cue-left (p 0.500)" in text and "left:reward (p 0.900)" in text


def test_pv_of_the_paper_tree_follows_the_least_G_child():
    model, _, res = tmaze_first_decision("paper")
    pv = principal_variation(res.tree, model)
    tree = res.tree
    assert pv and pv[0].action == model.actions[int(torch.argmin(res.q.nan_to_num(float("inf"))))]
    G = tree.G
    node = 0
    for s in pv:  # every step is the least-G expanded child of the step before
        ch = [int(c) for c in tree.children[node] if int(c) >= 0]
        best = min(ch, key=lambda c: float(G[c]))
        assert model.actions[int(tree.action[best])] == s.action and s.q == float(G[best])
        node = best
    assert all(int(c) < 0 for c in tree.children[node])


def test_flat_root_q():
    assert flat_root_q(torch.tensor([35.0, 35.01, 35.02, float("nan")]))
    assert not flat_root_q(torch.tensor([35.0, 35.1]))
    assert not flat_root_q(torch.tensor([1.0, float("nan")]))         # one value: nothing to compare
    assert flat_root_q(torch.tensor([0.0, 0.0]))
    assert not flat_root_q(None)


def test_explain_step_n_is_the_episode_decision():
    r = _cli("torchact.explain", "tmaze", "--search", "sophisticated", "--no-merge", "--step", "1", "--seed", "0")
    assert r.returncode == 0, r.stderr
    assert "decision 1 of seed 0" in r.stdout and "principal variation" in r.stdout
    # decision 1 of seed 0: the agent is at the cue, context left (the run's own episode), so the plan is go-left
    assert "0 go-left" in r.stdout and "left:reward (p 0.900)" in r.stdout
    run = _cli("torchact.run", "tmaze", "--search", "sophisticated", "--seed", "0", "--verbose")
    assert run.returncode == 0 and "episode 0 step 1: go-left" in run.stdout
    bad = _cli("torchact.explain", "tmaze", "--step", "9")
    assert bad.returncode == 2 and "--step 9: the episode of seed 0 ends after 2 decisions" in bad.stderr
    bad = _cli("torchact.explain", "tmaze", "--step", "x")
    assert bad.returncode == 2 and "error: --step needs a decision number" in bad.stderr


def test_flat_q_warning_is_one_line_per_episode(capsys):
    """Two actions with the same B and A: the search sees no difference, and the run layer's hook says so once
    per episode (and not under --quiet)."""
    import numpy as np
    from types import SimpleNamespace

    from torchact import GenerativeModel, SearchConfig, search
    from torchact.plan import flat_q_warning
    from torchact.workers import Built, decision_hooks

    model = GenerativeModel.from_dense(A=[np.full((2, 2), 0.5)], B=np.stack([np.eye(2)] * 2), C=[[0.0, 1.0]],
                                       D=[0.5, 0.5], actions=["a", "b"])
    cfg = SearchConfig(search="sophisticated", simulations=20)
    res = search(model, model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
    assert float(res.q[0]) == pytest.approx(float(res.q[1]), rel=1e-12)
    msg = flat_q_warning(3, res)
    assert msg.startswith("warning: step 3: every root Q lies within 0.001 relative of the others")
    built = Built(SimpleNamespace(model=model), cfg, None, None, 5)
    for quiet, want in ((False, 1), (True, 0)):
        hooks = decision_hooks(config_from_argv(["tmaze"] + (["--quiet"] if quiet else [])), built, 0)
        for t in range(3):
            for h in hooks:
                h(t, res, None)
        err = capsys.readouterr().err
        assert err.count("every root Q lies within") == want
        assert want == 0 or err.startswith("episode 0: warning: step 0:")


def test_tensorboard_root_q_tags_carry_action_names(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    r = _cli("torchact.run", "tmaze", "--search", "sophisticated", "--logdir", str(tmp_path), "--quiet")
    assert r.returncode == 0, r.stderr
    (run,) = list(tmp_path.iterdir())
    acc = EventAccumulator(str(run))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"search/root_q/go-cue", "search/root_q/go-left"} <= tags
    assert not any(t.startswith("search/root_q/") and t[-1].isdigit() for t in tags)


# ---------------------------------------------------------------------------------------------------
# POMCP: the principal variation of its history tree, explain and --verbose, TensorBoard's tree picture
# ---------------------------------------------------------------------------------------------------
def test_pomcp_pv_follows_its_acting_rule_and_its_particles():
    """Tiger from the prior: the PV's first step is the action POMCP takes (highest ``V``), with that action's
    ``V`` and visits; its outcome is the most visited observation child, ``p`` that child's share of the
    action's children's visits; the belief is the share of the child's particles, which are draws of the
    posterior after one listen, P(the side heard) = 0.85 (within 4 binomial s.e.)."""
    import math

    import problems
    from torchact.pomcp import POMCPConfig, POMCPPlanner

    prob = problems.make("pomdp", file=os.path.join(ROOT, "examples", "tiger.pomdp"))
    m = prob.model
    pl = POMCPPlanner(prob, POMCPConfig(simulations=2000, discount=0.95, max_depth=18))
    res = pl.plan(m.initial_belief(), generator=torch.Generator().manual_seed(0))
    tree = res.tree
    pv = principal_variation(tree, m)
    assert len(pv) >= 2 and pv[0].higher_better and math.isnan(pv[0].G1)
    a = res.action
    assert pv[0].action == m.actions[a] == "listen" and pv[0].depth == 0
    assert pv[0].q == pytest.approx(float(res.q[a])) and pv[0].visits == tree.aN[a]
    kids = {key: h for (j, key), h in tree.children.items() if j == a}
    key = max(kids, key=lambda k: tree.hN[kids[k]])
    heard = m.modalities[0].labels[key]
    assert pv[0].outcome == {"observation": heard}
    assert pv[0].p == pytest.approx(tree.hN[kids[key]] / sum(tree.hN[h] for h in kids.values()))
    n = len(tree.particles(kids[key]))
    state, share = pv[0].belief["state"]
    assert state == heard and abs(share - 0.85) < 4 * math.sqrt(0.85 * 0.15 / n), (share, n)
    text = format_pv(pv)
    assert "Q is a return, higher is better" in text and "G1=" not in text
    assert f"0 listen  Q={float(res.q[a]):.4f} N={tree.aN[a]} -> observation={heard}" in text


def test_explain_and_verbose_show_pomcp_plans():
    tiger = os.path.join(ROOT, "examples", "tiger.pomdp")
    r = _cli("torchact.explain", "--pomdp", tiger, "--planner", "pomcp", "--sims", "300", "--step", "1")
    assert r.returncode == 0, r.stderr
    assert "decision 1 of seed 0" in r.stdout and "search: planner=pomcp, depth=18, discount=0.95" in r.stdout
    assert "leaf=mixed" in r.stdout and "principal variation" in r.stdout and "higher is better" in r.stdout
    run = _cli("torchact.run", "--pomdp", tiger, "--planner", "pomcp", "--sims", "300", "--episodes", "1",
               "--max-steps", "2", "--verbose")
    assert run.returncode == 0, run.stderr
    assert run.stdout.count("principal variation (") == 2 and "episode 0 step 1: " in run.stdout


@pytest.mark.parametrize("planner", [["--search", "sophisticated"], ["--planner", "pomcp", "--sims", "200"]])
def test_log_images_draw_the_and_or_and_pomcp_trees(tmp_path, planner):
    """--log-images: a tree picture at every decision of the sophisticated search (AND-OR) and of POMCP, not
    only of the paper search."""
    pytest.importorskip("tensorboard")
    pytest.importorskip("matplotlib")
    import json

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "r.jsonl"
    r = _cli("torchact.run", "tmaze", *planner, "--logdir", str(tmp_path / "tb"), "--log-images", "1",
             "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    steps = json.loads(out.read_text().splitlines()[0])["steps"]
    (run,) = list((tmp_path / "tb").iterdir())
    acc = EventAccumulator(str(run), size_guidance={"images": 0})
    acc.Reload()
    imgs = acc.Images("images/tree")
    assert len(imgs) == steps >= 1 and all(i.width > 100 and i.height > 100 for i in imgs)


def test_pv_goes_on_through_beliefs_shared_across_depths():
    """Tiger under deepening with ``share_depths``: after an open the belief is the root's again, a node with no
    edges of its own (an alias). The principal variation goes on through the shared node's edges to the tree's
    deepest depth (marked ``shared``), where without sharing the same tree's PV runs through its own nodes."""
    import problems
    from torchact.search import SearchConfig, search

    p = problems.make("pomdp")
    m, b = p.model, p.model.initial_belief()
    runs = {}
    for share in (True, False):
        cfg = SearchConfig(search="sophisticated", simulations=10 ** 6, batch=8, delta=0.95,
                           epsilon=0.95 ** 6 + 1e-12, outcome_threshold=1e-9, share_depths=share)
        res = search(m, b, config=cfg, generator=torch.Generator().manual_seed(0))
        runs[share] = (res, principal_variation(res.tree, m))
    (res, pv), (res0, pv0) = runs[True], runs[False]
    assert res.stats["solved"] and res0.stats["solved"]
    assert bool((res.tree.alias[:res.tree.num_nodes] >= 0).any())          # sharing happened
    assert [s.depth for s in pv] == list(range(6)) == [s.depth for s in pv0]
    assert [s.action for s in pv] == [s.action for s in pv0]               # the same plan, shared or not
    assert [s.shared for s in pv] == [False] * 3 + [True] * 3              # the root's belief again at depth 3
    assert not any(s.shared for s in pv0)     # without sharing the alias is a merged node of the same depth
    assert all(abs(a.q - b.q) < 1e-9 for a, b in zip(pv[:3], pv0[:3]))
    assert pv[3].q == pytest.approx(pv[0].q, abs=1e-12) and pv0[3].q < pv[3].q  # fewer steps to go: lower
    assert "(shared)" in format_pv(pv)
