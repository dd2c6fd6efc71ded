"""pymdp-layout import/export: the T-maze written as pymdp arrays gives the native T-maze's EFE values."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from problems.tmaze import CENTRE, CUE, LEFT, RIGHT, build_model as native_tmaze, outcome_probs
from torchact.efe import efe, propagate
from torchact.model import GenerativeModel, ModelError
from torchact.pymdp_io import from_pymdp, to_pymdp
from torchact.search import SearchConfig, search
from torchact.tree import ROOT


def pymdp_tmaze(reward_prob: float = 0.9, utility: float = 2.0):
    """The T-maze of problems/tmaze.py written in pymdp's layout, factorised: location (4) x context (2).

    A[0]: (16, 4, 2) one modality of 4 positions x {reward, penalty, cue-left, cue-right};
    B[0]: (4, 4, 4) location, controlled (arms absorbing); B[1]: (2, 2, 1) context, uncontrolled.
    """
    A = np.zeros((16, 4, 2))
    for loc in range(4):
        for ctx in range(2):
            A[4 * loc: 4 * loc + 4, loc, ctx] = outcome_probs(loc, ctx, reward_prob)
    B_loc = np.zeros((4, 4, 4))
    for u in range(4):
        for loc in range(4):
            B_loc[loc if loc in (LEFT, RIGHT) else u, loc, u] = 1.0
    B_ctx = np.eye(2)[:, :, None]
    C = np.zeros(16)
    C[0::4], C[1::4] = utility, -utility
    D = [np.eye(4)[CENTRE], np.array([0.5, 0.5])]
    return [A], [B_loc, B_ctx], [C], D


def _sequences(model: GenerativeModel, depth: int):
    """Every action sequence up to ``depth``: the beliefs along it and the G of each step."""
    out = {}
    frontier = [((), model.initial_belief())]
    for _ in range(depth):
        nxt = []
        for seq, b in frontier:
            U = model.num_actions
            par = b.select(torch.zeros(U, dtype=torch.long))
            u = torch.arange(U)
            ch = propagate(model, par, u)
            g = efe(model, par, u, ch)
            for k in range(U):
                out[seq + (k,)] = float(g[k])
                nxt.append((seq + (k,), ch.select(torch.tensor([k]))))
        frontier = nxt
    return out


def test_pymdp_tmaze_matches_native_efe():
    native = native_tmaze()
    A, B, C, D = pymdp_tmaze()
    model = from_pymdp(A, B, C, D, control_names=[["centre", "left", "right", "cue"], None])
    assert model.actions == ["centre", "left", "right", "cue"]
    assert model.sizes == (4, 2)
    g_native, g_pymdp = _sequences(native, 3), _sequences(model, 3)
    assert len(g_native) == 4 + 16 + 64
    for seq, g in g_native.items():
        assert g_pymdp[seq] == pytest.approx(g, abs=1e-10), seq
    # the closed-form one-step values of DESIGN §5 (cue 2.9470, arms 3.2721, stay 3.6402)
    assert [round(g_pymdp[(u,)], 4) for u in range(4)] == [3.6402, 3.2721, 3.2721, 2.9470]


def test_pymdp_tmaze_search_matches_native():
    """The same search (same seed) on both models builds trees with the same G at the root's children."""
    cfg = SearchConfig(simulations=40, batch=1, delta=0.9)
    trees = []
    for model in (native_tmaze(), from_pymdp(*pymdp_tmaze())):
        r = search(model, model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(3))
        ch = r.tree.children[ROOT]
        trees.append((r.action, (r.tree.G_sum[ch] / r.tree.visits[ch]).tolist(), r.tree.visits[ch].tolist(),
                      r.policy.tolist()))
    assert trees[0][0] == trees[1][0]
    assert trees[0][3] == pytest.approx(trees[1][3], abs=1e-10)
    assert trees[0][1] == pytest.approx(trees[1][1], abs=1e-10)
    assert trees[0][2] == trees[1][2]


def test_unfactorised_pymdp_layout():
    """One factor of 8 states: A (16, 8), B (8, 8, 4) is the native model exactly."""
    native = native_tmaze()
    A = native.A[0].table.to_dense()[0].numpy()                   # [16, 8]
    B = native.B[0].table.to_dense().numpy().transpose(1, 2, 0)   # [8, 8, 4]
    model = from_pymdp([A], [B], [native.modalities[0].C], [native.D[0].numpy()])
    g1, g2 = _sequences(native, 2), _sequences(model, 2)
    for k in g1:
        assert g2[k] == pytest.approx(g1[k], abs=1e-12)


def test_round_trip():
    A, B, C, D = pymdp_tmaze()
    model = from_pymdp(A, B, C, D)
    out = to_pymdp(model)
    assert out["A_dependencies"] == [[0, 1]] and out["B_dependencies"] == [[0], [1]]
    np.testing.assert_allclose(out["A"][0], A[0])
    np.testing.assert_allclose(out["B"][0], B[0])
    np.testing.assert_allclose(out["B"][1], B[1])
    np.testing.assert_allclose(out["C"][0], torch.log_softmax(torch.tensor(C[0]), 0).numpy())  # ln C
    for d, d0 in zip(out["D"], D):
        np.testing.assert_allclose(d, d0)
    again = from_pymdp(**out)
    g1, g2 = _sequences(model, 2), _sequences(again, 2)
    for k in g1:
        assert g2[k] == pytest.approx(g1[k], abs=1e-12)


def test_two_control_factors_make_a_product_action_set():
    """Two controlled factors (U = 2 and 3) give 6 joint actions, last factor fastest; B[f] follows u_f."""
    rng = np.random.default_rng(0)

    def stoch(*shape):
        x = rng.random(shape)
        return x / x.sum(0, keepdims=True)

    B = [stoch(2, 2, 2), stoch(3, 3, 3), stoch(2, 2, 1)]
    A = [stoch(4, 2, 3, 2)]
    model = from_pymdp(A, B, factor_names=["a", "b", "c"], control_names=[["x", "y"], ["p", "q", "r"], None])
    assert model.actions == ["a=x,b=p", "a=x,b=q", "a=x,b=r", "a=y,b=p", "a=y,b=q", "a=y,b=r"]
    dense0 = model.B[0].table.to_dense().numpy()   # [6, 2, 2]
    dense1 = model.B[1].table.to_dense().numpy()   # [6, 3, 3]
    for u in range(6):
        ua, ub = np.unravel_index(u, (2, 3))
        np.testing.assert_allclose(dense0[u], B[0][:, :, ua])
        np.testing.assert_allclose(dense1[u], B[1][:, :, ub])
    assert not model.B[2].table.action_dependent
    out = to_pymdp(model)
    for b, b0 in zip(out["B"], B):
        np.testing.assert_allclose(b, b0)


def test_dependencies_and_errors():
    rng = np.random.default_rng(1)
    A = rng.random((3, 2))
    A /= A.sum(0)
    B0 = np.stack([np.eye(2), np.eye(2)[::-1]], -1)           # (2, 2, 2)
    B1 = np.zeros((3, 3, 2, 1))                                # factor 1 depends on itself and factor 0
    B1[0, :, 0, 0] = 1
    B1[1, :, 1, 0] = 1
    m = from_pymdp([A], [B0, B1], A_dependencies=[[0]], B_dependencies=[[0], [1, 0]])
    assert m.B[1].parents == (1, 0) and m.A[0].parents == (0,)
    with pytest.raises(ModelError, match=r"B\[1\]: expected shape"):
        from_pymdp([A], [B0, B1], A_dependencies=[[0]])
    with pytest.raises(ModelError, match=r"A\[0\]: expected shape"):
        from_pymdp([A], [B0, B1], B_dependencies=[[0], [1, 0]])
    with pytest.raises(ModelError, match="out of range"):
        from_pymdp([A], [B0], A_dependencies=[[3]])
    with pytest.raises(ModelError, match="sums to"):
        from_pymdp([A * 2], [B0])
    from problems.pomdp import build_model
    from torchact.pomdp_file import load_pomdp
    tiger = build_model(load_pomdp("examples/tiger.pomdp"))
    with pytest.raises(ModelError, match="depends on the action|pre-action"):
        to_pymdp(tiger)
