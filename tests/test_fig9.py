"""Fig. 9 (section 4.4): the neuronal encoding of torchact.neuronal and the reproduction's files."""
from __future__ import annotations

import dataclasses
import json

import pytest
import torch

import problems
from problems.tmaze import CENTRE, CUE, LEFT, RIGHT, state
from torchact import SearchConfig, perceive, search
from torchact.neuronal import (branch_probabilities, predictive_belief, record_episode, smooth,
                               transition_matrices, unit_rates, without_absorbing)
from torchact.reproduce import fig9

CFG = SearchConfig(simulations=16, batch=1, delta=0.9, epsilon=0.4, greedy=True, root_action="efe")


@pytest.fixture(scope="module")
def rec():
    return fig9.run(CFG, seed=0)


def test_caption_unit_numbers():
    # caption: units 1/2 = centre in epoch 1 (right/left context); 21 / 19 = right / left arm in epoch 3
    assert fig9.unit_number(1, state(CENTRE, 0)) == 1 and fig9.unit_number(1, state(CENTRE, 1)) == 2
    assert fig9.unit_number(2, state(CENTRE, 0)) == 9
    assert fig9.unit_number(3, state(RIGHT, 0)) == 21 and fig9.unit_number(3, state(LEFT, 0)) == 19
    assert state(CUE, 0) + 1 == 7  # "concentrated in state 7 (lower arm, first hidden context)"


def test_raster_shape_range_and_normalisation(rec):
    R = rec.raster
    assert R.shape == (24, 3 * 16)                      # 24 units, one column per simulation
    assert rec.epoch_of_column.tolist() == [0] * 16 + [1] * 16 + [2] * 16
    assert (R >= -1e-12).all() and (R <= 1 + 1e-12).all()
    sums = R.reshape(3, 8, -1).sum(1)                   # each epoch's 8 units sum to 1 in every column
    assert torch.allclose(sums, torch.ones_like(sums), atol=1e-9)


def test_path_and_right_arm_unit(rec):
    model = problems.make("tmaze").model
    assert [model.actions[a] for a in rec.actions[:2]] == ["go-cue", "go-right"]
    assert rec.true_states == [state(CENTRE, 0), state(CUE, 0), state(RIGHT, 0)]
    right, left = rec.raster[20], rec.raster[18]
    assert right[-1] > left[-1]                         # third epoch: right-arm unit ends above left-arm unit
    assert right[-1] == pytest.approx(1.0) and left[-1] == pytest.approx(0.0)
    # after the cue (epoch 2) the prediction already favours the right arm
    assert right[31] > 0.5 > left[31]


def test_present_and_postdictive_rows(rec):
    R = rec.raster
    for t in range(3):  # diagonal blocks: the present belief, constant within the epoch
        block = R[8 * t: 8 * t + 8, 16 * t: 16 * t + 16]
        assert torch.allclose(block, rec.beliefs[t].unsqueeze(1).expand(-1, 16))
    assert rec.beliefs[0, :2].tolist() == pytest.approx([0.5, 0.5])   # epoch 1: centre, context unknown
    # postdiction: after the cue, the belief about epoch 1 is "centre, reward right" (unit 1), not 50/50
    assert R[0, 16:].tolist() == pytest.approx([1.0] * 32)
    assert R[1, 16:].abs().max() < 1e-9


def test_predictive_rows_follow_the_tree(rec):
    model = problems.make("tmaze").model
    res = rec.results[0]  # the tree after all 16 simulations of epoch 1 is the last column of epoch 1
    br = branch_probabilities(res.tree, "efe", 1.0)
    assert torch.allclose(rec.raster[8:16, 15], predictive_belief(model, res.tree, 1, br))
    assert torch.allclose(rec.raster[16:24, 15], predictive_belief(model, res.tree, 2, br))
    # depth 1: the softmax(-G) mixture of the root's children = the root policy applied to their beliefs
    ch = res.tree.children[0]
    mix = (res.policy.unsqueeze(1) * res.tree.belief_val[0][ch]).sum(0)
    assert torch.allclose(rec.raster[8:16, 15], mix)


def test_k1_search_is_a_prefix():
    model = problems.make("tmaze").model
    b = model.initial_belief()
    g0 = torch.Generator().manual_seed(3)
    start = g0.get_state()
    prev = None
    for n in range(1, 25):
        g = torch.Generator()
        g.set_state(start)
        tr = search(model, b, config=dataclasses.replace(CFG, simulations=n), generator=g).tree
        if prev is not None:
            m = prev.num_nodes
            assert tr.num_nodes in (m, m + 1)
            for f in ("parent", "action", "depth", "G_node", "terminal"):
                assert torch.equal(getattr(tr, f)[:m], getattr(prev, f)[:m]), f
            dv = tr.visits[:tr.num_nodes].clone()
            dv[:m] -= prev.visits[:m]
            assert dv[0] == 1 and set(dv.tolist()) <= {0.0, 1.0}   # one more simulation: one path
            for v in dv.nonzero().flatten().tolist()[1:]:
                assert dv[int(tr.parent[v])] == 1
        prev = tr


def test_branch_probabilities_normalised():
    model = problems.make("tmaze").model
    res = search(model, model.initial_belief(), config=dataclasses.replace(CFG, simulations=60),
                 generator=torch.Generator().manual_seed(1))
    tr = res.tree
    for rule in ("efe", "visits", "selection"):
        p = branch_probabilities(tr, rule)
        assert p[0] == 1
        for v in range(tr.num_nodes):
            ch = tr.children[v][tr.children[v] >= 0]
            if ch.numel():
                assert float(p[ch].sum()) == pytest.approx(1.0)
        for d in range(int(tr.depth[:tr.num_nodes].max()) + 3):
            assert float(predictive_belief(model, tr, d, p).sum()) == pytest.approx(1.0)
    assert torch.allclose(branch_probabilities(tr, "efe")[tr.children[0]], res.policy)
    with pytest.raises(ValueError, match="rule"):
        branch_probabilities(tr, "nope")


def test_smooth_and_transitions():
    model = problems.make("tmaze").model
    B = transition_matrices(model)
    assert B.shape == (4, 8, 8) and torch.allclose(B.sum(1), torch.ones(4, 8, dtype=B.dtype))
    assert B[CUE, state(CUE, 1), state(CENTRE, 1)] == 1 and B[CUE, state(LEFT, 0), state(LEFT, 0)] == 1
    x0 = model.initial_belief()
    x1 = perceive(model, x0, CUE, [4 * CUE + 3])        # cue-right at the cue arm
    q = smooth(model, [x0.val[0][0], x1.val[0][0]], [CUE])
    assert q[0].tolist() == pytest.approx([1, 0, 0, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="actions"):
        smooth(model, [x0.val[0][0]], [CUE])


def test_bad_input():
    p = problems.make("tmaze", context="right")
    with pytest.raises(ValueError, match="batch=1"):
        record_episode(p.env, p.model, SearchConfig(simulations=4, batch=4), seed=0)
    with pytest.raises(ValueError, match="epoch"):
        unit_rates(p.model, None, 3, [], [], 3)
    with pytest.raises(ValueError, match="predictive"):
        unit_rates(p.model, None, 0, [p.model.initial_belief().val[0][0]], [], 3)
    m = without_absorbing(p.model)
    assert all(a is None for a in m.absorbing) and p.model.absorbing[0] is not None


def test_reproduction_writes_files(tmp_path):
    assert fig9.main(["--out", str(tmp_path), "--sims", "3", "--seeds", "2"]) == 0
    d = json.loads((tmp_path / "fig9.json").read_text())
    assert len(d["raster"]) == 24 and len(d["raster"][0]) == 9
    assert len(d["beliefs"]) == 3 and len(d["trees"]) == 3 and d["units"] == {"right_arm": 21, "left_arm": 19}
    assert d["robustness"]["seeds"] == 2
    png = tmp_path / "fig9.png"
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
