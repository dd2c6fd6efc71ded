"""Issue 27, item 3: the learned leaf's features in one pass over the search's belief arrays (C and numpy, equal
to the one definition, rock_step_features, at float64 to 1e-12) and the network's lean forward (equal to the
former one)."""
from __future__ import annotations

import json

import pytest
import torch

import problems
from torchact import feature_kernel as fk
from torchact.amortised import (CheckpointError, LeafNet, PROXIMITY, STEP_SCALE, RockStepFeatures, leaf_net_for,
                                load_leaf_checkpoint, rock_step_features, save_leaf_checkpoint)
from torchact.config import SearchOptions
from torchact.model import Belief
from torchact.search import search
from train.selfplay import belief_rows


def _tree_leaves(n, k, seed, sims=80):
    p = problems.make("rocksample", n=n, k=k, heuristic=True, preferences="task", layout="random", layout_seed=seed)
    cfg = SearchOptions(search="sophisticated", simulations=sims).resolve({**p.defaults, "seconds": None})
    t = search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(seed),
               prior=p.prior).tree
    ids = torch.arange(t.num_nodes)
    b = t.read_beliefs(ids)
    r = (cfg.max_depth - t.depth[ids].long()).clamp_min(0)
    return p, cfg, b, r


def _reference(p, cfg, b, r):
    """rock_step_features at float64 on the beliefs' exact moments (train.selfplay's rows of them)."""
    n, k = p.params["layout_cells"]["n"], len(p.params["layout_cells"]["rocks"])
    raw = belief_rows(b, p.model.sizes, n, k)
    rocks = torch.tensor(p.params["layout_cells"]["rocks"], dtype=torch.float64)
    return rock_step_features(raw["ex"], raw["ey"], raw["pexit"], raw["good"], rocks[:, 0], rocks[:, 1], n, r,
                              cfg.max_depth, dtype=torch.float64)


def _args(p, cfg, b, r, dense=False):
    n, rocks = p.params["layout_cells"]["n"], p.params["layout_cells"]["rocks"]
    k = len(rocks)
    rx = torch.tensor([float(c[0]) for c in rocks], dtype=torch.float64).numpy()
    ry = torch.tensor([float(c[1]) for c in rocks], dtype=torch.float64).numpy()
    pos_val, pos_idx = b.val[0], b.idx[0]
    if dense:  # the same position marginal as a dense [M, n^2 + 1] row
        pos_val, pos_idx = b.dense(p.model.sizes)[0], None
    return (pos_val, pos_idx, list(b.val[1:1 + k]), rx, ry, n, r, cfg.max_depth, STEP_SCALE, PROXIMITY)


@pytest.mark.parametrize("n,k,seed", [(7, 8, 0), (5, 3, 4), (11, 11, 2)])
@pytest.mark.parametrize("dense", [False, True])
def test_kernel_and_numpy_equal_the_definition(n, k, seed, dense):
    p, cfg, b, r = _tree_leaves(n, k, seed)
    g_ref, q_ref = _reference(p, cfg, b, r)
    args = _args(p, cfg, b, r, dense)
    g_np, q_np = fk.rock_features_numpy(*args)
    assert g_np.shape == g_ref.shape and q_np.shape == q_ref.shape
    assert torch.allclose(g_np, g_ref, atol=1e-12, rtol=0) and torch.allclose(q_np, q_ref, atol=1e-12, rtol=0)
    if fk.load() is None:
        pytest.skip(fk.REASON)
    g_c, q_c = fk.rock_features(*args)
    assert torch.allclose(g_c, g_ref, atol=1e-12, rtol=0) and torch.allclose(q_c, q_ref, atol=1e-12, rtol=0)
    # the featuriser (float32, what the net reads) is the definition rounded once
    feats = RockStepFeatures.for_problem(p, cfg.max_depth)
    g32, q32 = feats(b, r)
    assert g32.dtype == torch.float32 and torch.equal(g32, g_ref.float()) and torch.equal(q32, q_ref.float())


def test_uncertain_position_and_the_exit():
    """A position spread over two cells and the exit: E x, E y weigh the cells, P(exit) the rest (by hand)."""
    p, cfg, b, r = _tree_leaves(5, 3, 1, sims=10)
    M = 2
    val = torch.tensor([[0.25, 0.5, 0.25], [1.0, 0.0, 0.0]], dtype=torch.float64)
    idx = torch.tensor([[6, 13, 25], [25, 0, 0]])                   # cells (1, 1), (3, 2), the exit (25)
    good = [torch.tensor([[0.2, 0.8], [0.5, 0.5]], dtype=torch.float64) for _ in range(3)]
    bel = Belief([val] + good, [idx] + [None] * 3)
    rem = torch.tensor([5, 40])                                         # 40 > d_max: clamped
    g, q = fk.rock_features_numpy(val, idx, good, *_args(p, cfg, b, r)[3:5], 5, rem, cfg.max_depth, STEP_SCALE,
                                  PROXIMITY)
    ex, ey = 0.25 * 1 + 0.5 * 3, 0.25 * 1 + 0.5 * 2
    assert g[0, 0].item() == pytest.approx(0.25) and g[1, 0].item() == 1.0
    assert g[0, 1].item() == pytest.approx((5 - ex) / 10) and g[0, 2].item() == pytest.approx(0.95 ** (5 - ex))
    assert g[0, 5].item() == pytest.approx(5 / cfg.max_depth) and g[1, 5].item() == 1.0
    assert g[0, 6 + 5].item() == 1.0 and g[1, 6 + cfg.max_depth].item() == 1.0 and float(g[:, 6:].sum()) == M
    rx = p.params["layout_cells"]["rocks"][0][0]
    ry = p.params["layout_cells"]["rocks"][0][1]
    assert q[0, 0, 3].item() == pytest.approx((abs(rx - ex) + abs(ry - ey)) / 10)
    if fk.load() is not None:
        g_c, q_c = fk.rock_features(val, idx, good, *_args(p, cfg, b, r)[3:5], 5, rem, cfg.max_depth, STEP_SCALE,
                                    PROXIMITY)
        assert torch.allclose(g_c, g, atol=1e-12, rtol=0) and torch.allclose(q_c, q, atol=1e-12, rtol=0)
    feats = RockStepFeatures.for_problem(p, cfg.max_depth)
    g2, q2 = feats.reference(bel, rem, torch.float64)
    assert torch.allclose(g2, g, atol=1e-6) and torch.allclose(q2, q, atol=1e-6)


def test_no_compiler_and_switch_give_the_numpy_path(no_compiler, monkeypatch):
    p, cfg, b, r = _tree_leaves(5, 3, 4)
    args = _args(p, cfg, b, r)
    want = fk.rock_features_numpy(*args)
    no_compiler(fk)
    assert fk.load() is None and "not available" in fk.REASON
    got = fk.rock_features(*args)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    feats = RockStepFeatures.for_problem(p, cfg.max_depth)
    assert fk.LeafKernel.of(feats, leaf_net_for(feats, (8,), activation="ReLU"), STEP_SCALE, PROXIMITY) is None
    monkeypatch.setattr(fk, "_TRIED", False)
    monkeypatch.setenv("TORCHACT_FEATURE_KERNEL", "0")
    assert fk.load() is None


@pytest.mark.parametrize("activation", ["SiLU", "ReLU"])
def test_lean_forward_is_the_former_forward(activation):
    """The split first layer (and the unmasked pooling of a featuriser's own batch) is the same map."""
    torch.manual_seed(0)
    net = LeafNet("sets", 39, 8, (16, 12), "mean+sum", activation).eval()
    glob, rock = torch.randn(30, 39), torch.randn(30, 6, 8)
    rock[..., 0] = rock[..., 0].abs()
    with torch.inference_mode():
        ref = net.reference_forward(glob, rock)
        assert torch.allclose(net(glob, rock), ref, atol=1e-5, rtol=1e-5)
        assert torch.allclose(net(glob, rock, padded=False), ref, atol=1e-5, rtol=1e-5)
        padded = torch.cat([rock, torch.zeros(30, 2, 8)], 1)
        padded[:, 6:, 0] = -1.0                                       # two absent rocks
        assert torch.allclose(net(glob, padded), ref, atol=1e-5, rtol=1e-5)
    mean = LeafNet("sets", 39, 8, (16,), "mean", activation).eval()
    with torch.inference_mode():
        assert torch.allclose(mean(glob, rock, padded=False), mean.reference_forward(glob, rock), atol=1e-5)
    with pytest.raises(ValueError, match="activation"):
        LeafNet("sets", 39, 8, (16,), "mean", "tanh")


@pytest.mark.parametrize("activation,hidden", [("ReLU", (32, 32)), ("SiLU", (16, 8, 12))])
def test_fast_leaf_equals_the_former_leaf_and_checkpoint_roundtrip(tmp_path, activation, hidden):
    """AmortisedLeaf's compiled leaf (feature_kernel.LeafKernel: features, network, h(r) in one call) and its
    torch fallback (the lean forward) give the former path's values; the compiled weights follow an in-place
    change of the net; another layout (for_problem) gets its own; a checkpoint records and reloads its
    activation, and a bad one is refused in one line."""
    p, cfg, b, r = _tree_leaves(7, 8, 0)
    feats = RockStepFeatures.for_problem(p, cfg.max_depth)
    torch.manual_seed(1)
    net = leaf_net_for(feats, hidden, activation=activation)
    path = tmp_path / "net.pt"
    save_leaf_checkpoint(path, net, feats, problem=p, config=cfg)
    leaf = load_leaf_checkpoint(path, p, config=cfg)
    assert leaf.net.activation == activation and leaf.meta["architecture"]["activation"] == activation
    depth = torch.tensor(cfg.max_depth) - r
    depth[:3] = torch.tensor([0, cfg.max_depth, cfg.max_depth + 2])   # the clamps at both ends
    fast = leaf.leaf_value(p.model, b, depth)
    assert fk.load() is None or leaf.compiled                          # the compiled leaf where it loads
    leaf.fast = False
    slow = leaf.leaf_value(p.model, b, depth)
    leaf.fast, compiled, leaf.compiled = True, leaf.compiled, False
    lean = leaf.leaf_value(p.model, b, depth)
    assert torch.allclose(fast, slow, rtol=1e-5, atol=1e-5) and torch.allclose(lean, slow, rtol=1e-5, atol=1e-5)
    assert leaf.timing["leaf_calls"] == 3 and float(slow.abs().max()) > 0
    leaf.compiled = compiled
    with torch.no_grad():
        leaf.net.rho[-1].bias += 1.0                                   # V moves by h(depth) * y_std
    moved = leaf.leaf_value(p.model, b, depth)
    hd = leaf.h[depth.clamp(0, cfg.max_depth)]
    assert torch.allclose(moved - fast, hd * float(leaf.net.y_std), rtol=1e-4, atol=1e-4)
    other = problems.make("rocksample", n=7, k=8, heuristic=True, preferences="task", layout="random", layout_seed=9)
    o = leaf.for_problem(other)
    assert o.compiled is None and o.fast
    o.leaf_value(other.model, b, depth)
    if fk.load() is not None:
        assert o.compiled and o.compiled is not leaf.compiled and o.compiled.f is o.features
    meta = json.loads((tmp_path / "net.pt.json").read_text())
    blob = torch.load(path, weights_only=True)
    meta["architecture"]["activation"] = "GELU"
    blob["meta_json"] = json.dumps(meta)
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="activation"):
        load_leaf_checkpoint(tmp_path / "bad.pt", p, config=cfg)


def test_cost_benchmark_times_every_arm(tmp_path, capsys):
    """benchmarks.amortised cost: per leaf (rollout, learned, learned-before on another network) and per
    simulation (the leaf against the edges' exact EFE), one JSON record appended to --out."""
    from benchmarks.amortised import main as bench_main

    p, cfg, _, _ = _tree_leaves(5, 3, 0, sims=10)
    feats = RockStepFeatures.for_problem(p, cfg.max_depth)
    for name, act, hidden in (("a.pt", "ReLU", (8,)), ("b.pt", "SiLU", (8, 8))):
        save_leaf_checkpoint(tmp_path / name, leaf_net_for(feats, hidden, activation=act), feats, problem=p, config=cfg)
    out = tmp_path / "cost.jsonl"
    assert bench_main(["cost", "--checkpoint", str(tmp_path / "a.pt"), "--before-checkpoint", str(tmp_path / "b.pt"),
                       "--n", "5", "--k", "3", "--layouts", "1", "--rounds", "3", "--batch", "8", "--search-sims", "30",
                       "--search-rounds", "2", "--out", str(out)]) == 0
    rec = json.loads(out.read_text().splitlines()[-1])
    assert rec["rounds"] == 3 and rec["architecture"]["activation"] == "ReLU"
    assert rec["before_architecture"]["hidden"] == [8, 8]
    for arm in ("rollout", "learned", "learned-before"):
        assert rec[f"{arm}_us_per_leaf"] > 0
    for arm in ("learned_search", "learned_before_search"):
        s = rec[arm]
        assert s["simulations"] == 60 and s["leaf_over_efe"] == pytest.approx(s["leaf_us_per_sim"] / s["efe_us_per_sim"])
    with pytest.raises(SystemExit):
        bench_main(["cost", "--checkpoint", str(tmp_path / "a.pt"), "--rounds", "0"])
    capsys.readouterr()


def test_learned_leaf_edges_on_the_node_kernel(tmp_path):
    """The learned leaf's edges are ExactEFE's G1 (``exact_edges``), so the sophisticated search expands them with
    the fused node kernel where it serves the model: the same root q (to the kernel's 1e-12 against numpy) and
    action as every edge through the evaluator's own G1 (``exact_edges = False``, which the cost benchmark
    uses to time them), and the G1 counters then read the numpy path's edges only."""
    from torchact import node_kernel

    p, cfg, _, _ = _tree_leaves(5, 3, 1, sims=10)
    feats = RockStepFeatures.for_problem(p, cfg.max_depth)
    torch.manual_seed(3)
    save_leaf_checkpoint(tmp_path / "n.pt", leaf_net_for(feats, (8,), activation="ReLU"), feats, problem=p, config=cfg)
    cfg = SearchOptions(search="sophisticated", simulations=120).resolve({**p.defaults, "seconds": None})
    out = {}
    for flag in (True, False):
        leaf = load_leaf_checkpoint(tmp_path / "n.pt", p, config=cfg)
        leaf.exact_edges = flag
        out[flag] = (search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(5),
                            prior=p.prior, evaluator=leaf), leaf.timing["g1_rows"])
    (fused, g1_fused), (plain, g1_plain) = out[True], out[False]
    assert g1_plain > 0
    if node_kernel.for_model(p.model) is not None:
        assert g1_fused == 0                       # every edge in the kernel
    assert fused.action == plain.action
    assert torch.allclose(fused.q, plain.q, rtol=0, atol=1e-9, equal_nan=True)


@pytest.mark.parametrize("n,k,seed", [(7, 8, 0), (5, 3, 4), (11, 11, 2)])
def test_vector_layers_are_the_scalar_loops_bit_for_bit(n, k, seed):
    """The network's layers in eight-float vectors (LeafKernel.vector, widths 16-128) sum every output in the
    scalar loops' order: the same float64 values, bit for bit, for each vector width, an odd number of rocks
    (the two-rock blocks' remainder), a SiLU net (its global part and rho vectorised, its phi not) and a width
    with no vector form; and both equal the torch forward to float32 rounding."""
    if fk.load() is None:
        pytest.skip(fk.REASON)
    p, cfg, b, r = _tree_leaves(n, k, seed)
    feats = RockStepFeatures.for_problem(p, cfg.max_depth)
    depth = torch.tensor(cfg.max_depth) - r
    h = torch.linspace(1.0, 2.0, cfg.max_depth + 1, dtype=torch.float64)
    for activation, hidden in [("ReLU", (16, 16)), ("ReLU", (32, 32)), ("ReLU", (64, 64)), ("ReLU", (128, 128)),
                               ("SiLU", (32, 32)), ("ReLU", (24, 24))]:
        torch.manual_seed(len(hidden) + hidden[0])
        net = leaf_net_for(feats, hidden, activation=activation).eval()
        kern = fk.LeafKernel.of(feats, net, STEP_SCALE, PROXIMITY)
        fast = kern(b, depth, h)
        kern.vector = False                                           # read at the next call
        slow = kern(b, depth, h)
        assert torch.equal(fast, slow), (activation, hidden)
        with torch.inference_mode():
            ref = net(*feats(b, r), padded=False).to(torch.float64) * h[depth.clamp(0, cfg.max_depth)]
        assert torch.allclose(fast, ref, rtol=1e-5, atol=1e-5), (activation, hidden)
