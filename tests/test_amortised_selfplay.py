"""Issue 27: self-play leaf labels, the size-free RockSample features and network, resumable training."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import problems
from torchact.amortised import (CheckpointError, LeafNet, RockStepFeatures, leaf_net_for, load_leaf_checkpoint,
                                rock_step_features, save_leaf_checkpoint)
from torchact.config import SearchOptions
from torchact.search import search
from train.amortised import main as train_main
from train.data import selfplay_leaves
from train.selfplay import belief_rows, label_noise, main as selfplay_main, parse_sizes


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _rs(n=7, k=8, seed=3, **kw):
    return problems.make("rocksample", n=n, k=k, heuristic=True, preferences="task", layout="random",
                         layout_seed=seed, **kw)


def _cfg(problem, sims=40):
    return SearchOptions(search="sophisticated", simulations=sims).resolve({**problem.defaults, "seconds": None})


@pytest.fixture(scope="module")
def sp_file(tmp_path_factory):
    """Three short self-play episodes (two sizes), every decision twinned."""
    path = tmp_path_factory.mktemp("sp") / "sp.jsonl"
    argv = ["--out", str(path), "--episodes", "3", "--sizes", "5x3,6x4", "--sims", "60", "--seed", "70",
            "--max-steps", "4", "--twin-every", "1", "--per-decision", "3", "--min-visits", "2", "--quiet"]
    assert selfplay_main(argv) == 0
    return path, argv


def test_step_features_match_the_belief_featuriser():
    """RockStepFeatures on a tree's beliefs = rock_step_features on train.selfplay's raw rows of them."""
    p = _rs()
    cfg = _cfg(p)
    t = search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0),
               prior=p.prior).tree
    ids = torch.arange(t.num_nodes)
    b = t.read_beliefs(ids)
    r = (cfg.max_depth - t.depth[ids].long()).clamp_min(0)
    feats = RockStepFeatures.for_problem(p, cfg.max_depth)
    g1, q1 = feats(b, r)
    raw = belief_rows(b, p.model.sizes, 7, 8)
    rocks = torch.tensor(p.params["layout_cells"]["rocks"], dtype=torch.float32)
    g2, q2 = rock_step_features(raw["ex"], raw["ey"], raw["pexit"], raw["good"], rocks[:, 0], rocks[:, 1], 7, r,
                                cfg.max_depth)
    assert torch.allclose(g1, g2, atol=1e-5) and torch.allclose(q1, q2, atol=1e-5)
    # the start (0, n // 2): the steps to the exit are n, a rock's distance is |x| + |y - 3|
    assert g1[0, 1].item() == pytest.approx(7 / 10) and g1[0, 0].item() == 0.0
    d0 = (rocks[:, 0] - 0).abs() + (rocks[:, 1] - 3).abs()
    assert torch.allclose(q1[0, :, 3], d0 / 10) and torch.allclose(q1[0, :, 0], torch.full((8,), 0.5))


def test_set_net_ignores_padded_rocks():
    """mean+sum pooling: a row padded with absent rocks (P(good) = -1) gives the same value."""
    torch.manual_seed(0)
    net = LeafNet("sets", 12, 8, (16, 16), "mean+sum")
    glob, rock = torch.randn(5, 12), torch.rand(5, 3, 8)
    pad = torch.zeros(5, 2, 8)
    pad[..., 0] = -1
    assert torch.allclose(net(glob, rock), net(glob, torch.cat([rock, pad], 1)), atol=1e-6)
    assert not torch.allclose(net(glob, rock), net(glob, rock[:, :2]))  # the sum sees the number of rocks


def test_selfplay_rows_are_the_search_values_and_resume(sp_file):
    path, argv = sp_file
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    assert {r["seed"] for r in rows} == {70, 71, 72}
    assert {(r["n"], r["k"]) for r in rows} == {(5, 3), (6, 4)}
    roots = [r for r in rows if r["kind"] == "root"]
    assert all(r["twin"] is not None and r["r"] == r["dmax"] for r in roots)
    assert all(r["twin"] is None and r["r"] < r["dmax"] and r["visits"] >= 2 for r in rows if r["kind"] == "node")
    # the first root label is the backed-up root V of the episode's first search, replayed
    first = min((r for r in roots if r["seed"] == 70), key=lambda r: r["t"])
    p = problems.make("rocksample", n=5, k=3, heuristic=True, preferences="task", layout="random", layout_seed=70)
    from torchact.agent import first_belief
    import dataclasses
    _, b = first_belief(p.env, p.model, 70)
    cfg = dataclasses.replace(_cfg(p, 60), reuse=False)
    res = search(p.model, b, config=cfg, generator=torch.Generator().manual_seed(70), prior=p.prior)
    assert first["V"] == pytest.approx(float(res.stats["root_G"]), abs=1e-9)
    n_before = len(rows)
    assert selfplay_main(argv) == 0  # resumable: the episodes already there are skipped
    assert len(path.read_text().splitlines()) == n_before


def test_label_noise_closed_form():
    rows = [{"n": 7, "k": 8, "kind": "root", "V": v, "twin": w} for v, w in ((10.0, 9.0), (20.0, 21.0), (5.0, 5.0))]
    rows.append({"n": 7, "k": 8, "kind": "root", "V": 0.0, "twin": None})
    out = label_noise(rows)["7x8"]
    d = torch.tensor([1.0, -1.0, 0.0])
    assert out["pairs"] == 3 and out["noise_sd_nats"] == pytest.approx(float(d.std()) / math.sqrt(2))
    assert out["root_V_sd_nats"] == pytest.approx(float(torch.tensor([10.0, 20.0, 5.0, 0.0]).std()))


def test_selfplay_leaves_pads_sizes(sp_file):
    path, _ = sp_file
    d = selfplay_leaves(path, max_depth=32, delta=0.95)  # the task defaults: eps = 0.2, delta = 0.95
    assert d.rock.shape[1:] == (4, 8)
    small = (d.glob[:, 4] - 0.3).abs() < 1e-6  # k / 10 of RS(5,3)
    assert bool(small.any()) and bool((d.rock[small][:, 3, 0] == -1).all())
    with pytest.raises(ValueError, match="d_max"):
        selfplay_leaves(path, max_depth=10, delta=0.95)


def test_selfplay_rows_carry_their_preference_scale(sp_file, tmp_path):
    """Each row records the task preferences' scale it was made at (the default 3); a reader told another scale
    refuses the file by name (a label is a value under one C = c * r), and rows written before the scale was
    recorded read as c = 1 (the default then)."""
    path, _ = sp_file
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    assert {r["c"] for r in rows} == {3.0}
    assert len(selfplay_leaves(path, max_depth=32, delta=0.95, c=3.0).y) > 0
    with pytest.raises(ValueError, match="preference scale c = \\[3.0\\].*--c 3"):
        selfplay_leaves(path, max_depth=32, delta=0.95, c=1.0)
    old = tmp_path / "old.jsonl"
    old.write_text("".join(json.dumps({k: v for k, v in r.items() if k != "c"}) + "\n" for r in rows))
    assert len(selfplay_leaves(old, max_depth=32, delta=0.95, c=1.0).y) > 0
    with pytest.raises(ValueError, match="c = \\[1.0\\]"):
        selfplay_leaves(old, max_depth=32, delta=0.95, c=3.0)


def test_train_resume_and_size_free_checkpoint(sp_file, tmp_path):
    path, _ = sp_file
    out = tmp_path / "sp.pt"
    base = ["--problem", "rocksample", "--heuristic", "--preferences", "task", "--target", "leaf",
            "--selfplay", str(path), "--hidden", "16,16", "--lr", "1e-3", "--batch-size", "32", "--threads", "1",
            "--holdout", "0.34", "--quiet", "--logdir", str(tmp_path / "tb")]
    assert train_main(base + ["--epochs", "3", "--out", str(out)]) == 0
    meta = json.loads((tmp_path / "sp.pt.json").read_text())
    assert meta["size_free"] and meta["training"]["epochs"] == 3
    assert len(meta["training"]["heldout_rmse_per_epoch"]) == 3
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    out2 = tmp_path / "sp2.pt"
    assert train_main(base + ["--epochs", "2", "--out", str(out2), "--resume", str(out)]) == 0
    meta2 = json.loads((tmp_path / "sp2.pt.json").read_text())
    assert meta2["training"]["epochs"] == 5
    assert meta2["training"]["heldout_rmse_per_epoch"][:3] == meta["training"]["heldout_rmse_per_epoch"]
    # one checkpoint for every size; not for other preferences or another delta
    big = problems.make("rocksample", n=11, k=11, heuristic=True, preferences="task")
    leaf = load_leaf_checkpoint(out2, big, config=_cfg(big))
    b = big.model.initial_belief()
    v = leaf.leaf_value(big.model, b, torch.tensor([1]))
    assert v.shape == (1,) and math.isfinite(float(v))
    with pytest.raises(CheckpointError, match="preferences"):
        load_leaf_checkpoint(out2, problems.make("rocksample", heuristic=True, preferences="paper"))
    with pytest.raises(CheckpointError, match="c trained"):
        load_leaf_checkpoint(out2, problems.make("rocksample", heuristic=True, preferences="task", c=2.0))
    import dataclasses
    with pytest.raises(CheckpointError, match="delta"):
        load_leaf_checkpoint(out2, big, config=dataclasses.replace(_cfg(big), delta=0.9))


def test_selfplay_bad_input():
    with pytest.raises(ValueError, match="NxK"):
        parse_sizes("7by8")
    with pytest.raises(SystemExit):
        selfplay_main(["--out", "/tmp/x.jsonl", "--sims", "0"])


def test_residual_leaf_is_the_rollout_plus_the_net(sp_file, tmp_path):
    """form residual-rollout: V = rollout_values (the search's rollout settings) + h(r) * net; the rollout
    base of train.data.rollout_base on self-play rows equals the leaf's own on the same beliefs."""
    import dataclasses

    from torchact.evaluators import ExactEFE
    from torchact.leaf import rollout_values
    from train.data import rollout_base, selfplay_beliefs

    path, _ = sp_file
    out = tmp_path / "res.pt"
    assert train_main(["--problem", "rocksample", "--heuristic", "--preferences", "task", "--target", "leaf",
                       "--selfplay", str(path), "--residual", "--hidden", "8,8", "--epochs", "2", "--threads", "1",
                       "--holdout", "0.34", "--quiet", "--logdir", str(tmp_path / "tb"), "--out", str(out)]) == 0
    meta = json.loads((tmp_path / "res.pt.json").read_text())
    assert meta["form"] == "residual-rollout" and "heldout_rollout_rmse_nats" in meta["training"]
    rows = [json.loads(x) for x in path.read_text().splitlines() if json.loads(x)["seed"] == 70]
    p = problems.make("rocksample", n=5, k=3, heuristic=True, preferences="task", layout="random", layout_seed=70)
    cfg = _cfg(p)
    leaf = load_leaf_checkpoint(out, p, config=cfg)
    b = selfplay_beliefs(p, rows)
    depth = torch.tensor([cfg.max_depth - r["r"] for r in rows])
    net_part = leaf.net(*leaf.features(b, cfg.max_depth - depth)).double().detach() * leaf.h[depth]
    leaf.generator.manual_seed(70)
    v = leaf.leaf_value(p.model, b, depth)
    ref, _ = rollout_values(p.model, ExactEFE(), p.prior, b, depth, dmax=cfg.max_depth, delta=cfg.delta,
                            rollout_depth=cfg.rollout_depth, rollout=cfg.rollout,
                            generator=torch.Generator().manual_seed(70), threshold=cfg.outcome_threshold)
    assert torch.allclose(v, ref + net_part, atol=1e-9)
    assert torch.allclose(rollout_base(rows, cfg, seed=0), ref, atol=1e-9)
    # the rover's cell and the rock marginals rebuild the tree's belief: the first row is the start
    assert b.val[0][0].argmax().item() == p.params["layout_cells"]["start"][1] * 5 + p.params["layout_cells"]["start"][0]
    with pytest.raises(CheckpointError, match="rollout"):
        load_leaf_checkpoint(out, p, config=dataclasses.replace(cfg, rollout="sampled"))


def test_siblings_rows_share_a_set_per_decision_and_match_the_tree(tmp_path):
    """--siblings labels the root's children (depth 1) of each search; selfplay_leaves gives the rows one step
    below the root of one decision one sibling set, and none to the others."""
    path = tmp_path / "sib.jsonl"
    assert selfplay_main(["--out", str(path), "--episodes", "2", "--sizes", "5x3", "--sims", "120", "--seed", "71",
                          "--max-steps", "3", "--twin-every", "0", "--per-decision", "1", "--min-visits", "2",
                          "--siblings", "--quiet"]) == 0
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    dmax = rows[0]["dmax"]
    assert any(r["kind"] == "child" for r in rows)
    assert all(r["r"] == dmax - 1 for r in rows if r["kind"] == "child")
    # every decision labels several children of its root (two nodes may hold equal beliefs: not compared)
    assert all(sum(r["t"] == t and r["r"] == dmax - 1 for r in rows) >= 2 for t in {r["t"] for r in rows})
    d = selfplay_leaves(path, max_depth=dmax, delta=0.95)
    depth1 = d.remaining == dmax - 1
    assert bool((d.sib[depth1] >= 0).all()) and bool((d.sib[d.remaining == dmax] == -1).all())
    key = torch.tensor([(r["seed"] * 1000 + r["t"]) * 10000 + r.get("parent", 0) for r in rows])
    for s in torch.unique(d.sib[d.sib >= 0]).tolist():   # a set: one parent in one decision of one episode
        assert torch.unique(key[d.sib == s]).numel() == 1 and int((d.sib == s).sum()) >= 2
    # the pair loss trains on them, and the summary reports the held-out sibling-difference error
    out = tmp_path / "pw.pt"
    base = ["--problem", "rocksample", "--n", "5", "--k", "3", "--layout", "random", "--heuristic", "--preferences", "task", "--target",
            "leaf", "--selfplay", str(path), "--epochs", "2", "--hidden", "8", "--holdout", "0.5", "--out", str(out),
            "--logdir", str(tmp_path / "tb"), "--quiet"]
    assert train_main(base + ["--pair-weight", "1"]) == 0
    meta = json.loads((tmp_path / "pw.pt.json").read_text())
    assert meta["data"]["pair_weight"] == 1.0 and meta["training"]["heldout_sibling_sets"] >= 1
    assert meta["training"]["heldout_sibling_rmse_nats"] >= 0
    with pytest.raises(SystemExit):   # no sibling sets among root rows alone: one clear error line
        train_main(base + ["--pair-weight", "1", "--kinds", "root", "--overwrite"])


def test_deep_sibling_sets_label_the_children_of_inner_nodes(tmp_path):
    """--deep-sets S labels the children of up to S inner nodes at depths 1 .. --deep-max - 1, one parent per
    depth in turn; each row's parent is its parent node in the tree (its parent edge's node), and the rows of
    one parent in one decision are one sibling set."""
    from train.selfplay import deep_sibling_sets

    path = tmp_path / "deep.jsonl"
    assert selfplay_main(["--out", str(path), "--episodes", "1", "--sizes", "5x3", "--sims", "400", "--seed", "72",
                          "--max-steps", "2", "--twin-every", "0", "--per-decision", "1", "--min-visits", "2",
                          "--deep-sets", "3", "--deep-max", "4", "--quiet"]) == 0
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    dmax = rows[0]["dmax"]
    child_depths = {dmax - r["r"] for r in rows if r["kind"] == "child"}
    assert child_depths and child_depths <= {2, 3, 4} and 2 in child_depths
    assert all(r["parent"] == -1 for r in rows if r["kind"] == "root")
    d = selfplay_leaves(path, max_depth=dmax, delta=0.95)
    deep = torch.tensor([r["kind"] == "child" for r in rows])
    assert bool((d.sib[deep] >= 0).all())
    # the selection by hand: a tree of parents 0 <- 1, 2 (depth 1) <- 3, 4 (of 1), 5 (of 2) at depth 2
    parent = torch.tensor([-1, 0, 0, 1, 1, 2, 3, 3])
    depth = torch.tensor([0, 1, 1, 2, 2, 2, 3, 3])
    ok = torch.tensor([False, True, True, True, True, True, True, True])
    g = torch.Generator().manual_seed(0)
    assert deep_sibling_sets(ok, parent, depth, 1, 4, g).tolist() == [3, 4]        # depth 1 first: node 1 (2 kids)
    assert deep_sibling_sets(ok, parent, depth, 5, 4, g).tolist() == [3, 4, 6, 7]  # then depth 2: node 3
    assert deep_sibling_sets(ok, parent, depth, 5, 2, g).tolist() == [3, 4]        # --deep-max 2: parents at depth 1
    assert deep_sibling_sets(ok, parent, depth, 0, 4, g).numel() == 0


def test_sibling_errors_closed_form_and_pair_loss_trains():
    """The sibling metrics are the errors centred within sets: a constant offset per set costs nothing."""
    from train.amortised import sibling_errors
    from train.data import LeafData

    V = torch.tensor([1.0, 3.0, 10.0, 14.0, 5.0], dtype=torch.float64)
    sib = torch.tensor([0, 0, 1, 1, -1])
    d = LeafData(torch.zeros(5, 2), None, torch.ones(5, dtype=torch.long), V, V.float(), torch.zeros(5), None, sib)
    err = torch.tensor([5.0, 5.0, -2.0, -2.0, 9.0], dtype=torch.float64)   # an offset per set
    s = sibling_errors(d, err)
    assert s["heldout_sibling_sets"] == 2 and s["heldout_sibling_rows"] == 4
    assert s["heldout_sibling_rmse_nats"] == pytest.approx(0.0, abs=1e-12)
    assert s["heldout_sibling_label_sd_nats"] == pytest.approx(math.sqrt((1 + 1 + 4 + 4) / 4), abs=1e-12)
    err2 = torch.tensor([1.0, -1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    assert sibling_errors(d, err2)["heldout_sibling_rmse_nats"] == pytest.approx(math.sqrt(2 / 4), abs=1e-12)


def test_selfplay_epsilon_sets_the_labels_horizon(sp_file, tmp_path):
    """Labels carry their search's d_max: the task default (eps = 0.2: 32 steps) or ``--epsilon`` (0.4: 18, the
    labels made before the eighth landing), and reading them for another horizon is refused."""
    path, _ = sp_file
    assert {json.loads(x)["dmax"] for x in path.read_text().splitlines()} == {32}
    old = tmp_path / "old.jsonl"
    assert selfplay_main(["--out", str(old), "--episodes", "1", "--sizes", "5x3", "--sims", "20", "--seed", "80",
                          "--max-steps", "1", "--twin-every", "0", "--min-visits", "1", "--epsilon", "0.4",
                          "--quiet"]) == 0
    assert {json.loads(x)["dmax"] for x in old.read_text().splitlines()} == {18}
    with pytest.raises(ValueError, match="d_max"):
        selfplay_leaves(old, max_depth=32, delta=0.95)


@pytest.fixture(scope="module")
def value_ckpt(sp_file, tmp_path_factory):
    """A small value-form leaf checkpoint trained on ``sp_file`` (the mixed leaf's and self-labelling's network)."""
    d = tmp_path_factory.mktemp("value")
    out = d / "val.pt"
    assert train_main(["--problem", "rocksample", "--heuristic", "--preferences", "task", "--target", "leaf",
                       "--selfplay", str(sp_file[0]), "--hidden", "8,8", "--epochs", "2", "--threads", "1",
                       "--holdout", "0.34", "--quiet", "--logdir", str(d / "tb"), "--out", str(out)]) == 0
    return out


def test_mixed_leaf_averages_the_net_and_the_rollout(sp_file, value_ckpt, tmp_path):
    """set_mix(w): V = w * h(r) * net + (1 - w) * rollout_values (w = 1 the value form, w = 0 the rollout leaf
    itself; the search's own rollout leaf draws its tie-breaks from the search's generator, so trees part there);
    amortised:PATH@mix=W builds it; a bad weight and a residual checkpoint are refused by name."""
    from torchact.evaluators import ExactEFE, make_evaluator
    from torchact.leaf import rollout_values
    from train.data import selfplay_beliefs

    path, _ = sp_file
    out = value_ckpt
    rows = [json.loads(x) for x in path.read_text().splitlines() if json.loads(x)["seed"] == 70]
    p = problems.make("rocksample", n=5, k=3, heuristic=True, preferences="task", layout="random", layout_seed=70)
    cfg = _cfg(p)
    b = selfplay_beliefs(p, rows)
    depth = torch.tensor([cfg.max_depth - r["r"] for r in rows])
    ref, _ = rollout_values(p.model, ExactEFE(), p.prior, b, depth, dmax=cfg.max_depth, delta=cfg.delta,
                            rollout_depth=cfg.rollout_depth, rollout=cfg.rollout,
                            generator=torch.Generator().manual_seed(0), threshold=cfg.outcome_threshold)
    net_only = load_leaf_checkpoint(out, p, config=cfg).leaf_value(p.model, b, depth)
    assert not torch.allclose(net_only, ref, atol=1e-3)   # the net is not the rollout
    for w in (0.0, 0.3, 1.0):
        leaf = load_leaf_checkpoint(out, p, config=cfg).set_mix(w)
        assert torch.allclose(leaf.leaf_value(p.model, b, depth), w * net_only + (1 - w) * ref, atol=1e-9)
    spec = make_evaluator(f"amortised:{out}@mix=0.25", p)
    assert spec.mix == 0.25 and spec.for_problem(p).mix == 0.25
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="@mix=W applies to a leaf-value checkpoint"):
        make_evaluator(f"amortised:{junk}@mix=0.5", p)
    for bad in (-0.1, 1.5, "x"):
        with pytest.raises(CheckpointError, match="mix"):
            load_leaf_checkpoint(out, p, config=cfg).set_mix(bad)
    res = tmp_path / "res.pt"
    assert train_main(["--problem", "rocksample", "--heuristic", "--preferences", "task", "--target", "leaf",
                       "--selfplay", str(path), "--residual", "--hidden", "8,8", "--epochs", "1", "--threads", "1",
                       "--holdout", "0.34", "--quiet", "--logdir", str(tmp_path / "tb2"), "--out", str(res)]) == 0
    with pytest.raises(CheckpointError, match="residual"):
        load_leaf_checkpoint(res, p, config=cfg).set_mix(0.5)


def test_selfplay_with_a_learned_leaf_labels_its_own_search(value_ckpt, tmp_path, capsys):
    """train.selfplay --checkpoint: the agent's search uses the learned (or mixed) leaf; every row names it,
    and the root's label is that search's root value."""
    import dataclasses

    from torchact.agent import first_belief

    out = value_ckpt
    sp2 = tmp_path / "sp2.jsonl"
    assert selfplay_main(["--out", str(sp2), "--episodes", "1", "--sizes", "5x3", "--sims", "60", "--seed", "90",
                          "--max-steps", "2", "--twin-every", "0", "--per-decision", "2", "--min-visits", "2",
                          "--quiet", "--checkpoint", str(out), "--mix", "0.5"]) == 0
    rows = [json.loads(x) for x in sp2.read_text().splitlines()]
    assert rows and all(r["leaf"] == {"checkpoint": str(out), "mix": 0.5} for r in rows)
    with pytest.raises(SystemExit):   # a mix weighs a learned leaf: refused without one
        selfplay_main(["--out", str(tmp_path / "sp3.jsonl"), "--episodes", "1", "--sizes", "5x3", "--mix", "0.5"])
    assert "--mix weighs a learned leaf: give its --checkpoint" in capsys.readouterr().err
    p = problems.make("rocksample", n=5, k=3, heuristic=True, preferences="task", layout="random", layout_seed=90)
    cfg = dataclasses.replace(_cfg(p, 60), reuse=False)
    leaf = load_leaf_checkpoint(out, p, config=cfg).set_mix(0.5)
    _, b0 = first_belief(p.env, p.model, 90)   # run_episode's first belief and generator
    first = search(p.model, b0, config=cfg, generator=torch.Generator().manual_seed(90), prior=p.prior,
                   evaluator=leaf)
    plain = search(p.model, b0, config=cfg, generator=torch.Generator().manual_seed(90), prior=p.prior)
    assert rows[0]["kind"] == "root"
    assert rows[0]["V"] == pytest.approx(float(first.stats["root_G"]), abs=1e-9)
    assert float(first.stats["root_G"]) != pytest.approx(float(plain.stats["root_G"]), abs=1e-6)


def test_realised_values_closed_form():
    """train.selfplay --mc: sum_{j<r} delta^j g[t+j], the exit's G1 after the end, NaN past a cut."""
    from train.selfplay import realised_values

    z = realised_values([1.0, 2.0, 3.0], True, 0.5, 0.9, 4)
    assert z.shape == (3, 4)
    assert z[0] == pytest.approx([1.0, 2.8, 5.23, 5.23 + 0.5 * 0.729])
    assert z[2] == pytest.approx([3.0, 3.45, 3.855, 4.2195])
    cut = realised_values([1.0, 2.0, 3.0], False, 0.5, 0.9, 4)
    assert cut[0, :3] == pytest.approx(z[0, :3]) and np.isnan(cut[0, 3])
    assert cut[2, 0] == 3.0 and np.isnan(cut[2, 1:]).all()


def test_selfplay_mc_rows_are_the_played_values_to_go(tmp_path):
    """--mc rows: r = 1 is the G1 of the action taken (the first decision's equals a fresh search's edge),
    each row obeys z(t, r) = z(t, 1) + delta z(t + 1, r - 1), and past the exit every step costs the exit's G1."""
    import dataclasses

    from problems.rocksample import exit_step_g1
    from torchact.agent import first_belief
    from train.data import selfplay_leaves

    path = tmp_path / "mc.jsonl"
    assert selfplay_main(["--out", str(path), "--episodes", "1", "--sizes", "5x3", "--sims", "60", "--seed", "93",
                          "--max-steps", "40", "--twin-every", "0", "--per-decision", "1", "--min-visits", "2",
                          "--explore", "0", "--mc", "--quiet"]) == 0
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    mc = {(r["t"], r["r"]): r["V"] for r in rows if r["kind"] == "mc"}
    roots = [r for r in rows if r["kind"] == "root"]
    T, dmax = len(roots), roots[0]["dmax"]
    assert T > 1 and len(mc) == T * dmax   # the episode reached the exit within the cap: every window written
    assert all(r["ex"] == roots[0]["ex"] for r in rows if r["kind"] == "mc" and r["t"] == 0)
    p = problems.make("rocksample", n=5, k=3, heuristic=True, preferences="task", layout="random", layout_seed=93)
    cfg = dataclasses.replace(_cfg(p, 60), reuse=False)
    delta = cfg.delta
    for t in range(T - 1):
        for r in range(2, dmax + 1):
            assert mc[t, r] == pytest.approx(mc[t, 1] + delta * mc[t + 1, r - 1], abs=1e-9)
    g_exit = exit_step_g1(p.model, 5)
    assert mc[T - 1, dmax] == pytest.approx(mc[T - 1, 1] + g_exit * sum(delta ** j for j in range(1, dmax)), abs=1e-9)
    _, b0 = first_belief(p.env, p.model, 93)
    first = search(p.model, b0, config=cfg, generator=torch.Generator().manual_seed(93), prior=p.prior)
    tr = first.tree
    assert mc[0, 1] == pytest.approx(float(tr.G1[int(tr.edge[0, first.action])]), abs=1e-12)
    data = selfplay_leaves(path, max_depth=dmax, delta=delta, kinds=("mc",))
    assert len(data) == T * dmax
    assert bool((data.sib == -1).all())   # one belief's values at several r are no sibling set


def test_root_bias_closed_form():
    """report's root_bias: V_root - z(r = d_max) per decision, the episode the unit of its s.e."""
    from train.selfplay import root_bias

    rows = []
    for seed, gaps in ((1, [1.0, 3.0]), (2, [-1.0, 1.0])):
        for t, g in enumerate(gaps):
            rows.append({"n": 5, "k": 3, "seed": seed, "t": t, "kind": "root", "V": 10.0 + g, "dmax": 4, "r": 4})
            rows.append({"n": 5, "k": 3, "seed": seed, "t": t, "kind": "mc", "V": 10.0, "dmax": 4, "r": 4})
            rows.append({"n": 5, "k": 3, "seed": seed, "t": t, "kind": "mc", "V": 99.0, "dmax": 4, "r": 3})
    b = root_bias(rows)["5x3"]
    assert b["decisions"] == 4 and b["episodes"] == 2
    assert b["mean_nats"] == pytest.approx(1.0)
    assert b["se_episodes_nats"] == pytest.approx(abs(2.0 - 0.0) / math.sqrt(2) / math.sqrt(2))
    assert b["first_decision_mean_nats"] == pytest.approx(0.0)
