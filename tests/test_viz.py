"""Tree pictures (torchact.viz): files, arrays for TensorBoard, depth/node limits, the CLI flag."""
from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

import problems
from torchact import SearchConfig, search
from torchact.neuronal import branch_probabilities, reach_probabilities
from torchact.viz import LastTreePlot, require_matplotlib, save_tree, select_nodes, tree_image, tree_layout

pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def small():
    model = problems.make("tmaze").model
    cfg = SearchConfig(simulations=16, batch=1, delta=0.9)
    return model, search(model, model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))


@pytest.fixture(scope="module")
def big():
    model = problems.make("tmaze").model
    cfg = SearchConfig(simulations=600, batch=16, delta=0.9, epsilon=0.1)
    return model, search(model, model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))


def test_save_tree_png(small, tmp_path):
    model, res = small
    path = save_tree(res.tree, str(tmp_path / "sub" / "tree.png"), action_labels=model.actions, title="t")
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_tree_image_for_tensorboard(small, tmp_path):
    _, res = small
    img = tree_image(res.tree, figsize=(4, 3), dpi=50)
    assert img.dtype == np.uint8 and img.shape == (150, 200, 3)
    assert img.min() < 128 < img.max()                   # something is drawn on white
    from torch.utils.tensorboard import SummaryWriter
    w = SummaryWriter(str(tmp_path / "tb"))
    w.add_image("search/tree", img, 0, dataformats="HWC")
    w.close()
    assert any((tmp_path / "tb").iterdir())


def test_limits_keep_a_connected_subtree(big):
    _, res = big
    tr = res.tree
    reach = reach_probabilities(tr, branch_probabilities(tr))
    assert torch.all(reach[1:tr.num_nodes] <= reach[tr.parent[1:tr.num_nodes]] + 1e-12)
    nodes = select_nodes(tr, reach, max_depth=3, max_nodes=25)
    assert 0 in nodes and len(nodes) <= 25
    assert max(int(tr.depth[v]) for v in nodes) <= 3
    keep = set(nodes)
    assert all(int(tr.parent[v]) in keep for v in nodes if v != 0)
    pos = tree_layout(tr, nodes)
    assert set(pos) == keep and all(y == -float(tr.depth[v]) for v, (x, y) in pos.items())
    img = tree_image(tr, max_depth=2, max_nodes=30, figsize=(4, 3), dpi=40)
    assert img.shape == (120, 160, 3)


def test_bad_arguments(small, tmp_path):
    model, res = small
    with pytest.raises(ValueError, match="color"):
        tree_image(res.tree, color="visits")
    with pytest.raises(ValueError, match="action_labels"):
        tree_image(res.tree, action_labels=["a"])
    with pytest.raises(ValueError, match="must end in"):
        save_tree(res.tree, str(tmp_path / "tree.txt"))
    with pytest.raises(ValueError, match="max_nodes"):
        select_nodes(res.tree, torch.ones(res.tree.num_nodes), max_nodes=0)


def test_missing_matplotlib_is_a_clear_error(monkeypatch):
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r"torchact\[plots\]"):
        require_matplotlib()


def test_last_tree_plot(small, tmp_path):
    model, res = small
    rec = LastTreePlot(str(tmp_path / "last.png"), model, SearchConfig(simulations=4, root_action="visits"))
    assert rec.save() is None and rec.kw["rule"] == "visits"
    rec(0, res, None)
    rec(1, res, None)
    assert rec.decisions == 2 and rec.save() == str(tmp_path / "last.png")
    assert (tmp_path / "last.png").stat().st_size > 5000
    auto = LastTreePlot(str(tmp_path / "auto.png"), model, autosave=True)
    auto(0, res, None)
    assert (tmp_path / "auto.png").stat().st_size > 5000


def test_cli_plot_tree(tmp_path):
    from torchact.run import main
    out = tmp_path / "cli.png"
    assert main(["tmaze", "--search", "paper", "--sims", "4", "--plot-tree", str(out), "--quiet"]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(SystemExit):
        main(["tmaze", "--search", "paper", "--sims", "4", "--plot-tree", str(tmp_path / "cli.nope"), "--quiet"])


def test_cli_plot_tree_draws_the_sophisticated_and_pomcp_trees(tmp_path):
    """--plot-tree draws the sophisticated search's AND-OR tree and POMCP's history tree (issue 25)."""
    from torchact.run import main
    for name, extra in (("soph", ["--search", "sophisticated", "--sims", "16"]),
                        ("pomcp", ["--planner", "pomcp", "--sims", "100"])):
        out = tmp_path / f"{name}.png"
        assert main(["tmaze", *extra, "--plot-tree", str(out), "--quiet"]) == 0
        data = out.read_bytes()
        assert data[:4] == b"\x89PNG" and len(data) > 20000


def test_and_or_picture_shows_outcome_probabilities():
    """The T-maze's first sophisticated tree: the cue's two outcomes at 1/2 each, the cued arm's reward at 0.9,
    written on the edges; action nodes named and the value's direction on the colour bar."""
    from matplotlib.figure import Figure
    from torchact.viz import and_or_graph, draw_and_or

    model = problems.make("tmaze").model
    res = search(model, model.initial_belief(), config=SearchConfig(search="sophisticated", simulations=16, merge=False),
                 generator=torch.Generator().manual_seed(0))
    g = and_or_graph(res.tree)
    cue = [e for e, d in g["edges"].items() if d["action"] == 3 and g["depth"][int(res.tree.e_node[e])] == 0]
    assert [round(p, 12) for _, p in g["edges"][cue[0]]["children"]] == [0.5, 0.5]
    fig = Figure()
    ax = fig.add_subplot(1, 1, 1)
    draw_and_or(ax, res.tree, action_labels=model.actions)
    texts = [t.get_text() for t in ax.texts]
    assert "go-cue" in texts and "0.50" in texts and "0.90" in texts
    assert fig.axes[-1].get_ylabel() == "Q (nats, lower is better)"


def test_big_tree_keeps_labels_on_its_most_reached_nodes(big):
    """Above 40 drawn nodes the 40 nodes the plan most likely reaches keep their action names (issue 25)."""
    from matplotlib.figure import Figure
    from torchact.viz import LABELS_SHOWN, draw_tree

    model, res = big
    tree = res.tree
    ax = Figure().add_subplot(1, 1, 1)
    draw_tree(ax, tree, action_labels=model.actions, colorbar=False)
    reach = tree.reach_probabilities(tree.branch_probabilities())
    drawn = select_nodes(tree, reach, max_depth=4, max_nodes=200)
    assert len(drawn) > LABELS_SHOWN
    texts = [t.get_text() for t in ax.texts if t.get_text() in model.actions]
    assert len(texts) == LABELS_SHOWN
    best = max((v for v in drawn if v != 0), key=lambda v: float(reach[v]))
    assert model.actions[int(tree.action[best])] in texts
