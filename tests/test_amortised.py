"""Amortised EFE (issue 6): training, checkpoints and their fit check, swapping through the protocol only."""
from __future__ import annotations

import inspect
import json
import math
from pathlib import Path

import pytest
import torch

import problems
import importlib
search_mod = importlib.import_module("torchact.search")
from problems import Problem
from torchact import ActPlanner, GenerativeModel, SearchConfig, make_evaluator, run_episode
from torchact.amortised import (AmortisedEFE, CheckpointError, FeatureLayout, ValueNet, features,
                                load_checkpoint, save_checkpoint)
from torchact.run import main as run_main
from train.amortised import fit, main as train_main
from train.data import NodeData, generate, tree_examples

DATA_CFG = SearchConfig(simulations=200, batch=16, delta=0.9, epsilon=0.4)


@pytest.fixture(scope="module")
def tmaze():
    return problems.make("tmaze")


@pytest.fixture(scope="module")
def tmaze_data(tmaze):
    torch.manual_seed(0)
    return generate(tmaze, DATA_CFG, episodes=12, seed=100, horizon=4, explore=0.2, progress=False)


@pytest.fixture(scope="module")
def trained(tmaze, tmaze_data):
    net, hist = fit(tmaze_data, target="subtree", hidden=(32, 32), epochs=60, lr=3e-3, batch_size=64, seed=0,
                    progress=False)
    return net, hist


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory, tmaze, trained):
    path = tmp_path_factory.mktemp("amortised") / "tmaze.pt"
    save_checkpoint(path, trained[0], target="subtree", problem=tmaze, search=DATA_CFG.to_dict())
    return path


# ------------------------------------------------------------------------------------------------
def test_dataset_targets_are_first_h_backups(tmaze, tmaze_data):
    """y(v) = mean of the first h G_Delta backed up through v (v and the next h-1 nodes created below it) / delta^tau."""
    d = tmaze_data
    assert len(d) > 200 and d.dense.shape[1] == FeatureLayout.for_model(tmaze.model, DATA_CFG.max_depth).dense_width
    assert torch.isfinite(d.y).all()
    res = search_mod.search(tmaze.model, tmaze.model.initial_belief(), config=DATA_CFG,
                            generator=torch.Generator().manual_seed(5))
    t, h = res.tree, 4
    ex = tree_examples(t, d.layout, DATA_CFG.delta, 0, 0, horizon=h)
    n = t.num_nodes
    want = []
    for v in range(1, n):
        below = [u for u in range(n) if v in t.path(u)][:h]  # ids are creation order
        if bool(t.terminal[v]):
            want.append(float(t.G_node[v]))
        elif len(below) == h:
            want.append(float(t.G_delta[below].mean()) / DATA_CFG.delta ** int(t.depth[v]))
    assert torch.allclose(ex.y.double(), torch.tensor(want, dtype=torch.float64), atol=1e-5)
    # an arm is absorbing, hence terminal: every backup through it is its own G
    on_arm = d.dense[:, 2:6].sum(1) > 1 - 1e-6
    assert on_arm.any() and torch.allclose(d.y[on_arm], d.g_exact[on_arm], atol=1e-4)
    # horizon=None: the final running mean (G_sum / N) / delta^tau of nodes with N >= n_min
    ex2 = tree_examples(t, d.layout, DATA_CFG.delta, 8, 0, horizon=None)
    v = torch.arange(1, n)[t.visits[1:n] >= 8]
    assert torch.allclose(ex2.y.double(), (t.G_sum[v] / t.visits[v]) / DATA_CFG.delta ** t.depth[v].double(), atol=1e-5)


def test_training_lowers_heldout_loss(trained):
    net, hist = trained
    assert hist["n_train"] > 0 and hist["n_heldout"] > 0
    assert min(hist["heldout"]) < 0.3 * hist["heldout"][0]
    assert hist["heldout_rmse"] < 0.5 * hist["baseline_rmse"]  # far better than predicting the mean


def test_checkpoint_roundtrip_same_predictions(ckpt, tmaze, trained, tmaze_data):
    blob = torch.load(ckpt, weights_only=True)  # loadable without unpickling code
    assert set(blob) == {"state_dict", "meta_json"}
    meta = json.loads(Path(str(ckpt) + ".json").read_text())
    assert meta["problem"]["name"] == "tmaze" and meta["features"]["sizes"] == [8]
    assert meta["architecture"]["hidden"] == [32, 32] and meta["library_version"]
    ev = load_checkpoint(ckpt, tmaze)
    assert isinstance(ev, AmortisedEFE) and ev.target == "subtree"
    net = trained[0]
    with torch.no_grad():
        a = net(tmaze_data.dense, tmaze_data.sparse)
        b = ev.net(tmaze_data.dense, tmaze_data.sparse)
    assert torch.equal(a, b)
    # the evaluator on raw beliefs gives the same numbers as the net on the stored features
    m = tmaze.model
    root = m.initial_belief()
    from torchact.efe import propagate
    par = m.belief_from_dense([root.val[0].expand(4, 8)])
    child = propagate(m, par, torch.arange(4))
    g = ev(m, par, torch.arange(4), child, torch.ones(4, dtype=torch.long))
    dense, sparse = features(ev.layout, par, torch.arange(4), child, torch.ones(4, dtype=torch.long))
    with torch.no_grad():
        assert torch.allclose(g, net(dense, sparse).double())
    assert g.shape == (4,) and g.dtype == torch.float64


def test_checkpoint_for_other_problem_or_size_is_refused(ckpt, tmaze):
    # same problem, same sizes, other preferences: the fingerprint differs
    with pytest.raises(CheckpointError, match=r"same sizes but different tables or preferences.*utility"):
        load_checkpoint(ckpt, problems.make("tmaze", utility=3.0))
    # same name, other sizes
    small = GenerativeModel.from_dense(A=[torch.eye(3)], B=torch.eye(3).expand(2, 3, 3), D=torch.ones(3) / 3)
    with pytest.raises(CheckpointError, match=r"model sizes \[\['state', 8\]\].*\[\['state', 3\]\]"):
        load_checkpoint(ckpt, Problem(name="tmaze", env=None, model=small))
    # another problem altogether
    with pytest.raises(CheckpointError, match=r"trained for problem 'tmaze'.*not 'other'"):
        load_checkpoint(ckpt, Problem(name="other", env=None, model=small))
    # through the CLI: a clear argparse error, not a traceback
    with pytest.raises(SystemExit):
        run_main(["tmaze", "--utility", "3", "--evaluator", f"amortised:{ckpt}", "--quiet"])


def test_rocksample_size_mismatch_is_refused(tmp_path):
    if "rocksample" not in problems.names():
        pytest.skip("RockSample is not on this branch")
    if not _has_opts("rocksample", "n", "k", "layout", "model"):
        pytest.skip("rocksample has no n/k/layout/model options")
    rs = problems.make("rocksample", n=5, k=2, layout="random", model="factorised")
    layout = FeatureLayout.for_model(rs.model, 3)
    path = tmp_path / "rs.pt"
    save_checkpoint(path, ValueNet(layout, hidden=(8,)), target="subtree", problem=rs, search={"delta": 0.95})
    with pytest.raises(CheckpointError, match=r"rock-2.*'k': \(2, 3\)"):
        load_checkpoint(path, problems.make("rocksample", n=5, k=3, layout="random", model="factorised"))
    with pytest.raises(CheckpointError, match=r"'n': \(5, 6\)"):
        load_checkpoint(path, problems.make("rocksample", n=6, k=2, layout="random", model="factorised"))
    # same sizes, another random layout: the tables differ
    with pytest.raises(CheckpointError, match="same sizes but different tables"):
        load_checkpoint(path, problems.make("rocksample", n=5, k=2, layout="random", layout_seed=1, model="factorised"))
    assert load_checkpoint(path, rs).layout == layout


def _has_opts(name, *opts):
    return set(opts) <= {o.name for o in problems.spec(name).options}


def test_bad_checkpoints_and_specs(tmp_path, tmaze):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt", tmaze)
    bad = tmp_path / "bad.pt"
    torch.save({"weights": torch.zeros(2)}, bad)
    with pytest.raises(CheckpointError, match="not a torchact amortised checkpoint"):
        load_checkpoint(bad, tmaze)
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="not a loadable"):
        load_checkpoint(junk, tmaze)
    with pytest.raises(ValueError, match="amortised:PATH"):
        make_evaluator("amortised", tmaze)


def _cue_then_reward(records):
    for r in records:
        arm = "go-" + r["context"]
        assert r["actions"] == ["go-cue", arm], r


@pytest.mark.parametrize("sims", [4])
@pytest.mark.parametrize("kind", ["paper", "sophisticated"])
def test_tmaze_greedy_keeps_cue_then_reward_cli(ckpt, tmp_path, sims, kind):
    """The network scores new nodes (paper) or edges' G1 (sophisticated): either search takes it."""
    out = tmp_path / f"ep{sims}.jsonl"
    assert run_main(["tmaze", "--search", kind, "--greedy", "--episodes", "6", "--sims", str(sims), "--evaluator",
                     f"amortised:{ckpt}", "--out", str(out), "--quiet"]) == 0
    recs = [json.loads(l) for l in out.read_text().splitlines()]
    assert {r["context"] for r in recs} == {"left", "right"}
    _cue_then_reward(recs)


def test_tmaze_python_api_swap(ckpt, tmaze):
    # 4 simulations: one network evaluation per root child, so the network alone ranks the moves. At 16
    # simulations this small test network keeps the behaviour in 26/40 episodes against 39/40 for the exact
    # EFE (docs/amortised.md): deeper trees mix its errors in.
    ev = load_checkpoint(ckpt, tmaze)
    cfg = SearchConfig(simulations=4, batch=16, delta=0.9, greedy=True)
    recs = []
    for seed in range(4):
        env = problems.make("tmaze").env
        rec = run_episode(env, tmaze.model, ActPlanner(tmaze.model, cfg, evaluator=ev), seed=seed, max_steps=4)
        recs.append({"context": rec.info["context"], "actions": rec.actions})
    _cue_then_reward(recs)


def test_swapped_through_the_protocol_only(ckpt, tmaze):
    """No search module names the amortised evaluator; a search calls whatever it is given, once per iteration."""
    for name in ("search", "search_base", "paper_search", "sophisticated"):
        src = inspect.getsource(importlib.import_module(f"torchact.{name}")).lower()
        assert "amortis" not in src and "valuenet" not in src, name
    ev = load_checkpoint(ckpt, tmaze)
    calls = []

    def counting(model, parent, actions, child, depth):  # a plain function: the protocol is all it has
        calls.append(int(actions.numel()))
        return ev(model, parent, actions, child, depth)

    cfg = SearchConfig(simulations=60, batch=8, delta=0.9)
    root = tmaze.model.initial_belief()
    a = search_mod.search(tmaze.model, root, config=cfg, generator=torch.Generator().manual_seed(3), evaluator=counting)
    b = search_mod.search(tmaze.model, root, config=cfg, generator=torch.Generator().manual_seed(3), evaluator=ev)
    assert sum(calls) == a.stats["evaluations"] > 0
    assert len(calls) <= a.stats["iterations"]
    assert torch.equal(a.tree.G_sum[: a.tree.num_nodes], b.tree.G_sum[: b.tree.num_nodes])
    # the stored node values are exactly the network's (not the exact EFE)
    n = a.tree.num_nodes
    assert not torch.allclose(a.tree.G_node[1:n], _exact_tree_values(tmaze, a.tree))


def _exact_tree_values(problem, tree):
    from torchact.efe import efe
    n = tree.num_nodes
    v = torch.arange(1, n)
    return efe(problem.model, tree.read_beliefs(tree.parent[v]), tree.action[v], tree.read_beliefs(v))


def test_hybrid_is_exact_plus_remainder(tmaze, tmaze_data):
    net, hist = fit(tmaze_data, target="hybrid", hidden=(16,), epochs=5, seed=0, own_weight=0.25, progress=False)
    ev = AmortisedEFE(net, target="hybrid", own_weight=0.25)
    m = tmaze.model
    par = m.belief_from_dense([m.D[0].expand(4, 8)])
    from torchact.efe import efe, propagate
    u = torch.arange(4)
    child = propagate(m, par, u)
    dep = torch.ones(4, dtype=torch.long)
    dense, sparse = features(ev.layout, par, u, child, dep)
    with torch.no_grad():
        want = 0.25 * efe(m, par, u, child) + net(dense, sparse).double()
    assert torch.allclose(ev(m, par, u, child, dep), want)


def test_sparse_belief_embedding(tmaze):
    """An unfactorised model held sparse (dense_limit below its size) trains and plans through EmbeddingBag."""
    base = tmaze.model
    m = GenerativeModel.from_dense(A=[base.A[0].table.to_dense()[0]], B=base.B[0].table.to_dense(),
                                   C=[torch.tensor([2.0, -2, 0, 0] * 4)], D=base.D[0], dense_limit=4,
                                   actions=base.actions)
    assert not m.dense[0]
    prob = Problem(name="tmaze-sparse", env=problems.make("tmaze").env, model=m, max_steps=4)
    data = generate(prob, DATA_CFG, episodes=6, seed=0, horizon=4, progress=False)
    assert len(data.sparse) == 2 and data.dense.shape[1] == 4 + 1 + DATA_CFG.max_depth + 1
    net, hist = fit(data, hidden=(32,), epochs=30, seed=0, progress=False)
    assert min(hist["heldout"]) < hist["heldout"][0]
    assert len(net.embeds) == 1
    # the embedding of a sparse belief is the linear map of its dense form
    idx, val = data.sparse[0]
    dense_b = torch.zeros(idx.shape[0], 8).scatter_add_(1, idx, val)
    assert torch.allclose(net.embeds[0](idx, per_sample_weights=val), dense_b @ net.embeds[0].weight, atol=1e-5)
    res = search_mod.search(m, m.initial_belief(), config=DATA_CFG, generator=torch.Generator().manual_seed(0),
                            evaluator=AmortisedEFE(net))
    assert math.isfinite(res.stats["root_G"])


def test_train_cli_writes_checkpoint_and_tensorboard(tmp_path):
    out, logdir = tmp_path / "c.pt", tmp_path / "tb"
    assert train_main(["--problem", "tmaze", "--episodes", "4", "--sims", "40", "--epochs", "3", "--hidden", "8",
                       "--out", str(out), "--logdir", str(logdir), "--quiet", "--data", str(tmp_path / "d.pt")]) == 0
    meta = json.loads(Path(str(out) + ".json").read_text())
    assert meta["search"]["simulations"] == 40 and meta["training"]["n_heldout"] > 0
    assert any(p.name.startswith("events.out.tfevents") for p in logdir.iterdir())
    assert NodeData.from_dict(torch.load(tmp_path / "d.pt", weights_only=True)).dense.shape[0] == meta["training"]["examples"]
    load_checkpoint(out, problems.make("tmaze"))


def test_benchmark_cli_smoke(ckpt, tmp_path, capsys):
    from benchmarks.amortised import main as bench_main
    out = tmp_path / "b.json"
    assert bench_main(["--problem", "tmaze", "--checkpoint", str(ckpt), "--budgets", "16,32", "--episodes", "2",
                       "--greedy", "--quiet", "--out", str(out)]) == 0
    rec = json.loads(out.read_text())
    labels = [(r["evaluator"], r["budget"]) for r in rec["rows"]]
    assert labels[:4] == [("exact", 16), ("amortised", 16), ("exact", 32), ("amortised", 32)]
    assert labels[4][0] == "amortised" and "exact@32" in labels[4][1]
    assert "| evaluator |" in capsys.readouterr().out
