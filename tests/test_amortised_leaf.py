"""The learned leaf value of the sophisticated search (issue 17): targets, fit, behaviour, refusals, batching;
issue 27's Tiger diagnosis (at the end)."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

import problems
import train.data as train_data
from benchmarks.amortised import main as bench_main, tiger_policy, tiger_values
from benchmarks.tiger_policy_value import policy_value
from torchact import ActPlanner, SearchConfig, run_episode
from torchact.amortised import (AmortisedLeaf, CheckpointError, RockFeatures, leaf_features_for, leaf_net_for,
                                load_leaf_checkpoint, save_leaf_checkpoint)
from torchact.evaluators import ExactEFE, make_evaluator
from torchact.run import main as run_main
from torchact.search import search
from torchact.sophisticated import exhaustive_q, horizon_weights
from train.amortised import fit_leaf, main as train_main
from train.data import generate_leaves, label_value

#: the T-maze with d_max = 4 (epsilon 0.9^4), where the exhaustive value is cheap
TM_CFG = SearchConfig(search="sophisticated", simulations=16, batch=16, delta=0.9, epsilon=0.6561, greedy=True)


@pytest.fixture(scope="module")
def tmaze():
    return problems.make("tmaze")


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # two intra-op threads on a shared 2-core machine make the small nets 30x slower
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def tm_data(tmaze):
    torch.manual_seed(0)
    return generate_leaves(lambda ep: tmaze, TM_CFG, TM_CFG, episodes=20, seed=1000, per_decision=4, mix=2,
                           exhaustive=True, split="belief", progress=False)


@pytest.fixture(scope="module")
def tm_ckpt(tmp_path_factory, tmaze, tm_data):
    torch.manual_seed(0)
    feats = leaf_features_for(tmaze, TM_CFG.max_depth)
    net = leaf_net_for(feats, (64, 64))
    summary = fit_leaf(tm_data, net, h=torch.from_numpy(horizon_weights(0.9, 4)), dmax=4, epochs=500, lr=1e-2,
                       batch_size=64, seed=0)  # ~5 s
    path = tmp_path_factory.mktemp("leaf") / "tmaze_leaf.pt"
    save_leaf_checkpoint(path, net, feats, problem=tmaze, config=TM_CFG, extra={"training": summary})
    return path, summary


def test_labels_are_the_exhaustive_value(tmaze):
    """The label of a belief with r steps to go is min_a of exhaustive_q at d_max = r."""
    b = tmaze.model.initial_belief()
    for r in (1, 3):
        cfg = dataclasses.replace(TM_CFG, epsilon=0.9 ** r)
        assert cfg.max_depth == r
        v = label_value(tmaze, b, r, TM_CFG, exhaustive=True, generator=torch.Generator())
        assert v == pytest.approx(float(exhaustive_q(tmaze.model, b, cfg).min()), abs=1e-12)
    # a deep search from the belief that solves its tree backs up the same value
    v_search = label_value(tmaze, b, 3, dataclasses.replace(TM_CFG, simulations=5000), exhaustive=False,
                           generator=torch.Generator().manual_seed(0))
    assert v_search == pytest.approx(label_value(tmaze, b, 3, TM_CFG, exhaustive=True, generator=None), abs=1e-9)


def test_tiny_network_is_within_0_1_nats_of_the_exhaustive_value_on_held_out_beliefs(tmaze, tm_data, tm_ckpt):
    path, summary = tm_ckpt
    # held out by distinct belief: none of these beliefs was trained on
    assert summary["n_heldout"] >= 20 and summary["heldout_max_abs_nats"] < 0.1
    assert summary["heldout_target_sd_nats"] > 0.2  # the targets do vary: the bar is not trivial
    # fresh beliefs (other episodes and mixtures), labelled independently with exhaustive_q
    fresh = generate_leaves(lambda ep: tmaze, TM_CFG, TM_CFG, episodes=4, seed=7000, per_decision=3, mix=3,
                            exhaustive=True, split="belief", progress=False)
    ev = load_leaf_checkpoint(path, tmaze, config=TM_CFG)
    key = lambda g: {tuple(x) for x in g.round(decimals=5).tolist()}  # noqa: E731
    unseen = torch.tensor([tuple(x) not in key(tm_data.glob) for x in fresh.glob.round(decimals=5).tolist()])
    assert unseen.sum() >= 10
    with torch.inference_mode():
        pred = ev.net(fresh.glob).double() * ev.h[4 - fresh.remaining]
    assert (pred - fresh.V)[unseen].abs().max() < 0.1


def test_search_with_the_learned_leaf_takes_the_cue_then_the_rewarded_arm(tmaze, tm_ckpt):
    ev = load_leaf_checkpoint(tm_ckpt[0], tmaze, config=TM_CFG)
    planner = ActPlanner(tmaze.model, TM_CFG, evaluator=ev)
    ok = 0
    for seed in range(100):
        rec = run_episode(tmaze.env, tmaze.model, planner, seed=seed, max_steps=4)
        ok += rec.actions[:2] == ["go-cue", f"go-{rec.info['context']}"]
    assert ok >= 95


def test_one_network_call_per_iteration_and_exact_g1_on_the_edges(tmaze, tm_ckpt):
    ev = load_leaf_checkpoint(tm_ckpt[0], tmaze, config=TM_CFG)
    cfg = dataclasses.replace(TM_CFG, simulations=64, batch=8)
    res = search(tmaze.model, tmaze.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(1),
                 evaluator=ev)
    t = ev.timing
    assert 1 <= t["leaf_calls"] <= res.stats["iterations"] and t["leaf_rows"] > t["leaf_calls"]
    exact = search(tmaze.model, tmaze.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(1))
    m = min(res.tree.num_edges, exact.tree.num_edges)
    # the root's edges are the same (every root action is expanded first) and their G1 is the exact one
    U = tmaze.model.num_actions
    assert m >= U and torch.allclose(res.tree.G1[:U], exact.tree.G1[:U], atol=0)


def test_refuses_another_delta_horizon_search_or_problem(tmaze, tm_ckpt, tmp_path, capsys):
    path = tm_ckpt[0]
    ev = load_leaf_checkpoint(path, tmaze)
    with pytest.raises(CheckpointError, match="delta trained 0.9 vs search 0.95"):
        ev.check_search(dataclasses.replace(TM_CFG, delta=0.95, epsilon=0.95 ** 4))
    with pytest.raises(CheckpointError, match="max_depth trained 4 vs search 9"):
        ev.check_search(dataclasses.replace(TM_CFG, epsilon=0.4))
    with pytest.raises(CheckpointError, match="sophisticated search"):
        ev.check_search(dataclasses.replace(TM_CFG, search="paper"))
    with pytest.raises(CheckpointError, match="not bound"):
        ev.leaf_value(tmaze.model, tmaze.model.initial_belief(), torch.tensor([1]))
    with pytest.raises(CheckpointError, match="trained for problem 'tmaze'"):
        load_leaf_checkpoint(path, problems.make("rocksample", n=2, k=1, layout="random"))
    with pytest.raises(CheckpointError, match="preferences"):
        load_leaf_checkpoint(path, problems.make("tmaze", utility=3.0))
    assert isinstance(make_evaluator(f"amortised:{path}", tmaze), AmortisedLeaf)
    # the CLI: the default T-maze horizon (d_max 9) is refused with one argparse line; the trained one runs
    with pytest.raises(SystemExit):
        run_main(["tmaze", "--search", "sophisticated", "--evaluator", f"amortised:{path}", "--episodes", "1",
                  "--out", str(tmp_path / "a.jsonl")])
    err = capsys.readouterr().err
    assert "max_depth trained 4 vs search 9" in err and "Traceback" not in err
    assert run_main(["tmaze", "--search", "sophisticated", "--epsilon", "0.6561", "--evaluator",
                     f"amortised:{path}", "--episodes", "2", "--out", str(tmp_path / "b.jsonl")]) == 0


def test_rock_features_agree_between_the_two_models_and_ignore_the_layout_identity():
    uf = problems.make("rocksample", n=5, k=3, layout="random", layout_seed=3)
    fa = problems.make("rocksample", n=5, k=3, layout="random", layout_seed=3, model="factorised")
    r = torch.tensor([7])
    for p in (uf, fa):
        assert isinstance(leaf_features_for(p, 18), RockFeatures)
    b_u, b_f = uf.model.initial_belief(), fa.model.initial_belief()
    g_u, k_u = leaf_features_for(uf, 18)(b_u, r)
    g_f, k_f = leaf_features_for(fa, 18)(b_f, r)
    assert torch.allclose(g_u, g_f) and torch.allclose(k_u, k_f)
    assert torch.allclose(k_u[0, :, 0], torch.full((3,), 0.5))        # P(good) of every rock at the start
    lay = uf.params["layout_cells"]
    assert torch.allclose(k_u[0, :, 1] * 5, torch.tensor([float(x) - lay["start"][0] for x, _ in lay["rocks"]]))


def test_train_cli_leaf_target(tmp_path):
    out = tmp_path / "t.pt"
    assert train_main(["--problem", "tmaze", "--target", "leaf", "--labels", "exhaustive", "--epsilon", "0.6561",
                       "--episodes", "4", "--per-decision", "2", "--mix", "1", "--split", "belief", "--epochs", "5",
                       "--hidden", "8", "--out", str(out), "--quiet"]) == 0
    meta = load_leaf_checkpoint(out, problems.make("tmaze")).meta
    assert meta["search"]["max_depth"] == 4 and meta["search"]["delta"] == 0.9
    assert meta["identity"]["tables_sha256"] and not meta["layout_free"]
    assert meta["data"]["labels"] == "exhaustive" and meta["training"]["examples"] > 0


def test_rocksample_random_layouts_network_serves_unseen_layouts_and_refuses_others(tmp_path):
    out = tmp_path / "rs.pt"
    args = ["--problem", "rocksample", "--n", "4", "--k", "2", "--layout", "random", "--heuristic", "--target", "leaf", "--labels",
            "search", "--label-sims", "30", "--sims", "20", "--episodes", "3", "--max-steps", "3",
            "--per-decision", "2", "--epochs", "3", "--hidden", "8", "--quiet"]
    assert train_main(args + ["--random-layouts", "--out", str(out)]) == 0
    ev = load_leaf_checkpoint(out, problems.make("rocksample", n=4, k=2, heuristic=True, layout="random",
                                                 layout_seed=1000))
    assert ev.meta["layout_free"] and ev.meta["data"]["layout_seeds"] == [1000, 1002]
    unseen = problems.make("rocksample", n=4, k=2, heuristic=True, layout="random", layout_seed=7)
    cfg = SearchConfig(**{**{k: v for k, v in unseen.defaults.items() if k in SearchConfig.__dataclass_fields__},
                          "search": "sophisticated", "simulations": 40})
    ev.check_search(cfg)
    e7 = ev.for_problem(unseen)
    res = search(unseen.model, unseen.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0),
                 evaluator=e7, prior=unseen.prior)
    assert e7.timing["leaf_calls"] >= 1 and res.stats["simulations"] == 40
    with pytest.raises(CheckpointError, match="heuristic prior"):
        ev.for_problem(problems.make("rocksample", n=4, k=2, layout="random", layout_seed=7))
    with pytest.raises(CheckpointError, match="factors"):
        ev.for_problem(problems.make("rocksample", n=4, k=3, heuristic=True, layout="random", layout_seed=7))
    # trained on one layout only: another layout is refused
    one = tmp_path / "one.pt"
    assert train_main(args + ["--layout-seed", "5", "--out", str(one)]) == 0
    with pytest.raises(CheckpointError, match="tables differ"):
        load_leaf_checkpoint(one, unseen)


def test_leaf_benchmark_budget_flags_reach_the_search(tm_ckpt, tmp_path):
    """--sims / --seconds are the benchmark's budget lists, not the search flags' dests (issue 27: both were
    read as the search's own simulations / seconds, and the benchmark failed)."""
    path, _ = tm_ckpt
    out = tmp_path / "b.jsonl"
    common = ["leaf", "--problem", "tmaze", "--checkpoint", str(path), "--epsilon", "0.6561", "--greedy",
              "--episodes", "1", "--quiet", "--jsonl", str(out)]
    assert bench_main(common + ["--sims", "4"]) == 0
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert {r["arm"] for r in rows} == {"exact", "amortised"}
    assert all(r["budget"] == 4 and r["simulations"] == 4 * r["steps"] for r in rows)
    assert bench_main(common + ["--seconds", "0.05"]) == 0
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert {r["budget_kind"] for r in rows} == {"simulations", "seconds"}
    # each episode's slowest decision is on record (a time row's worst case, not only its mean)
    assert all(0 < r["max_decision_seconds"] <= r["seconds"] for r in rows)


# --------------------------------------------------------------------------------------------------
# Issue 27's Tiger diagnosis: exact ``solve`` labels, labels at every remaining horizon, and the noise-free
# diagnosis of a learned Tiger leaf (its values on the belief lattice, its policy and that policy's value)
# --------------------------------------------------------------------------------------------------
#: Tiger (examples/tiger.pomdp, delta 0.95) at d_max 3 (epsilon 0.95^3): the exhaustive recursion is cheap
TIGER_CFG = SearchConfig(search="sophisticated", simulations=100, delta=0.95, epsilon=0.95 ** 3, greedy=True)


@pytest.fixture(scope="module")
def tiger():
    return problems.make("pomdp")


def _belief(problem, pl: float):
    return problem.model.belief_from_dense([torch.tensor([[pl, 1 - pl]], dtype=torch.float64)])


def test_solve_labels_equal_the_exhaustive_recursion(tiger):
    """The zero-leaf deepening search run until solved backs up the exhaustive recursion's value."""
    assert TIGER_CFG.max_depth == 3
    gen = torch.Generator().manual_seed(0)
    for pl in (0.5, 0.85, 0.97, 0.15, 0.3):
        b = _belief(tiger, pl)
        for r in (1, 2, 3):
            ex = label_value(tiger, b, r, TIGER_CFG, generator=gen, method="exhaustive")
            assert label_value(tiger, b, r, TIGER_CFG, generator=gen, method="solve") == pytest.approx(ex, abs=1e-9)
    # the value grows with the remaining horizon (every step costs at least the cheapest listen)
    vs = [label_value(tiger, _belief(tiger, 0.5), r, TIGER_CFG, generator=gen, method="solve") for r in (1, 2, 3)]
    assert vs[0] < vs[1] < vs[2]


def test_solve_labels_refuse_an_unsolved_root(tiger, monkeypatch):
    monkeypatch.setattr(train_data, "SOLVE_SIMULATIONS", 2)
    with pytest.raises(ValueError, match="did not solve the root"):
        label_value(tiger, _belief(tiger, 0.5), 3, TIGER_CFG, generator=torch.Generator(), method="solve")
    with pytest.raises(ValueError, match="label method"):
        label_value(tiger, _belief(tiger, 0.5), 3, TIGER_CFG, generator=torch.Generator(), method="bogus")


def test_every_depth_labels_each_belief_at_every_remaining_horizon(tiger):
    data = generate_leaves(lambda ep: tiger, TIGER_CFG, TIGER_CFG, episodes=1, seed=1000, per_decision=1,
                           max_steps=3, method="solve", every_depth=True, progress=False)
    dmax = TIGER_CFG.max_depth
    assert len(data) % dmax == 0 and len(data) > 0
    # the rows come in blocks of d_max per drawn belief (r = 1 .. d_max), each the solved value at that r
    belief = data.glob[:, :2].to(torch.float64)
    assert sorted(data.remaining[:dmax].tolist()) == [1, 2, 3]
    for j in range(len(data)):
        pl = float(belief[j, 0])
        v = label_value(tiger, _belief(tiger, pl), int(data.remaining[j]), TIGER_CFG, generator=torch.Generator(),
                        method="solve")
        assert float(data.V[j]) == pytest.approx(v, abs=1e-4)   # the features store the belief as float32


class _ExactLeaf:
    """A leaf whose value is the exact recursion's (the reference a learned leaf is measured against)."""

    name = "exact-leaf"

    def __init__(self, problem, config):
        self.problem, self.config, self.efe = problem, config, ExactEFE()

    def __call__(self, *args):
        return self.efe(*args)

    def leaf_value(self, model, belief, depth):
        d = belief.dense(model.sizes)[0]
        dmax = self.config.max_depth
        return torch.tensor([0.0 if dmax - int(depth[i]) == 0 else
                             label_value(self.problem, _belief(self.problem, float(d[i, 0])), dmax - int(depth[i]),
                                         self.config, generator=torch.Generator(), method="solve")
                             for i in range(depth.numel())], dtype=torch.float64)


def test_tiger_values_and_policy_of_an_exact_leaf(tiger):
    """With the exact leaf the value table's error is 0 at every (n, r) (so its r <-> depth bookkeeping is right),
    and the greedy policy listens at the uniform belief, opens the far door once it is sure, and is worth the
    same as the exact-leaf search's."""
    leaf = _ExactLeaf(tiger, TIGER_CFG)
    v = tiger_values(tiger, TIGER_CFG, leaf, [-2, 0, 3])
    assert v["max_abs"] < 1e-9 and len(v["exact"]) == 3 and len(v["exact"][0]) == TIGER_CFG.max_depth
    cfg = dataclasses.replace(TIGER_CFG, simulations=6)
    pi, q = tiger_policy(tiger, cfg, leaf, horizon=4)
    assert pi[4] == [1.0, 0.0, 0.0]                    # n = 0: listen
    assert pi[0][1] == 1.0 and pi[8][2] == 1.0          # n = -4 (tiger right): open left; n = +4: open right
    pi_exact, _ = tiger_policy(tiger, dataclasses.replace(TIGER_CFG, simulations=1000), ExactEFE(), horizon=4)
    assert policy_value(np.array(pi), 4) == pytest.approx(policy_value(np.array(pi_exact), 4), abs=1e-12)


def test_tiger_cli_trains_and_diagnoses(tmp_path, capsys):
    ckpt = tmp_path / "t.pt"
    assert train_main(["--problem", "pomdp", "--target", "leaf", "--labels", "solve", "--every-depth",
                       "--epsilon", str(0.95 ** 3), "--episodes", "2", "--max-steps", "3", "--per-decision", "1",
                       "--split", "belief", "--epochs", "3", "--hidden", "8", "--out", str(ckpt), "--quiet"]) == 0
    meta = json.loads((tmp_path / "t.pt.json").read_text())
    assert meta["data"]["labels"] == "solve" and meta["data"]["every_depth"] is True
    assert meta["data"]["label_simulations"] is None
    out = tmp_path / "d.json"
    assert bench_main(["tiger", "--checkpoint", str(ckpt), "--epsilon", str(0.95 ** 3), "--sims", "5",
                       "--horizon", "4", "--lattice", "2", "--out", str(out)]) == 0
    rec = json.loads(out.read_text())
    assert [a["arm"] for a in rec["arms"]] == ["exact", "amortised"]
    assert len(rec["values"]["error"]) == 5 and all(len(a["policy"]) == 9 for a in rec["arms"])
    with pytest.raises(SystemExit) as e:
        bench_main(["tiger", "--checkpoint", str(ckpt), "--epsilon", str(0.95 ** 3), "--sims", "0"])
    assert e.value.code == 2
    assert "error: --sims needs positive integers" in capsys.readouterr().err
