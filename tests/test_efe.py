"""EFE (eq. 8-9) and perception (eq. 5) against closed forms; batched = looped; dense = sparse."""
import math

import numpy as np
import pytest
import torch

import problems
from torchact import Belief, Factor, GenerativeModel, Modality, Transition, efe_terms, perceive, propagate
from torchact.efe import efe


def two_state_model(**kw):
    A = [[0.9, 0.2], [0.1, 0.8]]
    B = [[[1.0, 0.0], [0.0, 1.0]], [[0.0, 1.0], [1.0, 0.0]]]  # stay, swap
    return GenerativeModel.from_dense(A=[A], B=B, C=[[1.0, 0.0]], D=[0.3, 0.7], **kw)


def test_two_state_closed_form():
    m = two_state_model()
    x = m.initial_belief()
    # hand-worked: child of "stay" keeps x = [0.3, 0.7]; o = A x = [0.41, 0.59]
    o = [0.9 * 0.3 + 0.2 * 0.7, 0.1 * 0.3 + 0.8 * 0.7]
    lnZ = math.log(math.e + 1.0)
    lnC = [1.0 - lnZ, -lnZ]
    risk = sum(oi * (math.log(oi) - ci) for oi, ci in zip(o, lnC))
    H = [-(0.9 * math.log(0.9) + 0.1 * math.log(0.1)), -(0.2 * math.log(0.2) + 0.8 * math.log(0.8))]
    amb = 0.3 * H[0] + 0.7 * H[1]
    r, a = efe_terms(m, x, torch.tensor([0]), propagate(m, x, torch.tensor([0])))
    assert float(r) == pytest.approx(risk, abs=1e-12)
    assert float(a) == pytest.approx(amb, abs=1e-12)
    # "swap": x' = [0.7, 0.3]
    o2 = [0.9 * 0.7 + 0.2 * 0.3, 0.1 * 0.7 + 0.8 * 0.3]
    risk2 = sum(oi * (math.log(oi) - ci) for oi, ci in zip(o2, lnC))
    amb2 = 0.7 * H[0] + 0.3 * H[1]
    g = efe(m, x, torch.tensor([1]), propagate(m, x, torch.tensor([1])))
    assert float(g) == pytest.approx(risk2 + amb2, abs=1e-12)
    assert risk == pytest.approx(0.41 * math.log(0.41 / math.exp(lnC[0])) + 0.59 * math.log(0.59 / math.exp(lnC[1])))


def test_perception_is_bayes():
    m = two_state_model()
    post = perceive(m, m.initial_belief(), 0, [0])
    p = np.array([0.3 * 0.9, 0.7 * 0.2])
    assert post.val[0][0].numpy() == pytest.approx(p / p.sum(), abs=1e-12)
    post = perceive(m, m.initial_belief(), None, [1])  # t = 1: sigma(ln A.o + ln D)
    p = np.array([0.3 * 0.1, 0.7 * 0.8])
    assert post.val[0][0].numpy() == pytest.approx(p / p.sum(), abs=1e-12)


TMAZE_ONE_STEP = {"go-centre": (2.9470, 0.6931), "go-left": (2.9470, 0.3251), "go-right": (2.9470, 0.3251),
                  "go-cue": (2.9470, 0.0)}


def test_tmaze_one_step_from_centre():
    m = problems.make("tmaze").model
    root = m.initial_belief()
    for u, name in enumerate(m.actions):
        r, a = efe_terms(m, root, torch.tensor([u]), propagate(m, root, torch.tensor([u])))
        risk, amb = TMAZE_ONE_STEP[name]
        assert float(r) == pytest.approx(risk, abs=1e-4), name
        assert float(a) == pytest.approx(amb, abs=1e-4), name
    g = {n: float(efe(m, root, torch.tensor([u]), propagate(m, root, torch.tensor([u]))))
         for u, n in enumerate(m.actions)}
    assert g["go-cue"] == pytest.approx(2.9470, abs=1e-4)
    assert g["go-left"] == pytest.approx(3.2721, abs=1e-4) and g["go-right"] == pytest.approx(3.2721, abs=1e-4)
    assert g["go-centre"] == pytest.approx(3.6402, abs=1e-4)


def test_tmaze_at_cue_with_context_known():
    m = problems.make("tmaze").model
    at_cue = perceive(m, m.initial_belief(), 3, [4 * 3 + 3])  # cue arm says "cue-right"
    assert at_cue.val[0][0, 6] == pytest.approx(1.0)  # cue arm, reward right
    g = {n: float(efe(m, at_cue, torch.tensor([u]), propagate(m, at_cue, torch.tensor([u]))))
         for u, n in enumerate(m.actions)}
    assert g["go-right"] == pytest.approx(2.0402, abs=1e-4)
    assert g["go-left"] == pytest.approx(5.2402, abs=1e-4)


def random_model(S=40, O=(5, 7), U=3, seed=0, sparse_inputs=False, dense_limit=4096):
    rng = np.random.default_rng(seed)
    B = rng.random((U, S, S)) ** 4
    B[B < 0.3] = 0
    B[:, 0, :] += 1e-3
    B /= B.sum(1, keepdims=True)
    mods = []
    for m, o in enumerate(O):
        A = rng.random((U, o, S)) ** 3 if m == 0 else rng.random((o, S)) ** 3
        A[A < 0.2] = 0
        A[..., 0, :] += 1e-3
        A /= A.sum(-2, keepdims=True)
        t = torch.tensor(A).to_sparse() if sparse_inputs else A
        mods.append(Modality(f"o{m}", o, t, C=rng.normal(size=o), pre_action=(m == 1)))
    Bt = torch.tensor(B).to_sparse() if sparse_inputs else B
    D = rng.random(S) ** 6
    D[D < 0.05] = 0
    D[0] += 1e-3
    D /= D.sum()
    return GenerativeModel(factors=[Factor("s", S)], actions=[f"u{u}" for u in range(U)],
                           transitions=[Transition(0, Bt)], modalities=mods, D=[D], dense_limit=dense_limit)


def _batch(m, n=9, seed=1):
    rng = np.random.default_rng(seed)
    x = rng.random((n, m.sizes[0])) ** 5
    x[x < 0.1] = 0
    x[:, 1] += 1e-2
    x /= x.sum(1, keepdims=True)
    u = torch.tensor(rng.integers(0, m.num_actions, n))
    return torch.tensor(x), u


@pytest.mark.parametrize("variant", [dict(), dict(sparse_inputs=True), dict(dense_limit=10),
                                     dict(sparse_inputs=True, dense_limit=10)])
def test_batched_equals_loop_and_storage_agrees(variant):
    ref = random_model()
    m = random_model(**variant)
    x, u = _batch(m)
    pb = m.belief_from_dense([x])
    cb = propagate(m, pb, u)
    g = efe(m, pb, u, cb)
    # the same numbers from a loop of single evaluations
    for i in range(len(u)):
        p1 = m.belief_from_dense([x[i:i + 1]])
        c1 = propagate(m, p1, u[i:i + 1])
        assert float(efe(m, p1, u[i:i + 1], c1)) == pytest.approx(float(g[i]), abs=1e-12)
    # and from the dense reference storage
    pr = ref.belief_from_dense([x])
    cr = propagate(ref, pr, u)
    assert torch.allclose(efe(ref, pr, u, cr), g, atol=1e-12)
    assert torch.allclose(cb.dense(m.sizes)[0], cr.dense(ref.sizes)[0], atol=1e-12)
    # against explicit dense linear algebra, eq. (8)-(9)
    Bd = ref.B[0].table.to_dense()
    for i in range(len(u)):
        xi = x[i]
        xc = Bd[int(u[i])] @ xi
        tot = 0.0
        for mi, cond in enumerate(ref.A):
            Ad = cond.table.to_dense()
            Au = Ad[int(u[i])] if Ad.shape[0] > 1 else Ad[0]
            s = xi if ref.modalities[mi].pre_action else xc
            o = Au @ s
            H = -(Au * torch.where(Au > 0, Au.log(), torch.zeros_like(Au))).sum(0)
            tot += float((o * (torch.log(o.clamp_min(1e-16)) - ref.lnC[mi])).sum() + s @ H)
        assert float(g[i]) == pytest.approx(tot, abs=1e-10)


def test_factorised_joint_parents_match_unfactorised():
    """Two factors (2 x 3) with a modality on both equal the same model flattened to 6 states."""
    rng = np.random.default_rng(3)
    A = rng.random((4, 2, 3))
    A /= A.sum(0, keepdims=True)
    B1 = np.stack([np.eye(2), np.eye(2)[::-1]])
    B2 = np.stack([np.eye(3), np.roll(np.eye(3), 1, axis=0)])
    d1, d2 = np.array([0.4, 0.6]), np.array([0.2, 0.3, 0.5])
    C = rng.normal(size=4)
    fm = GenerativeModel(factors=[Factor("a", 2), Factor("b", 3)], actions=["x", "y"],
                         transitions=[Transition(0, B1), Transition(1, B2)],
                         modalities=[Modality("o", 4, A, parents=(0, 1), C=C)], D=[d1, d2])
    Bj = np.stack([np.kron(B1[u], B2[u]) for u in range(2)])
    um = GenerativeModel.from_dense(A=[A.reshape(4, 6)], B=Bj, C=[C], D=np.kron(d1, d2))
    for u in range(2):
        fb, ub = fm.initial_belief(), um.initial_belief()
        g1 = efe(fm, fb, torch.tensor([u]), propagate(fm, fb, torch.tensor([u])))
        g2 = efe(um, ub, torch.tensor([u]), propagate(um, ub, torch.tensor([u])))
        assert float(g1) == pytest.approx(float(g2), abs=1e-12)


def test_grouped_transitions_match_joint_model():
    """Two same-shaped factors that each depend on themselves and a third (propagated as one stacked batch)
    give the same predicted marginals as the flattened joint model."""
    rng = np.random.default_rng(4)
    U = 2
    Bp = np.stack([np.roll(np.eye(3), u, axis=0) for u in range(U)])             # position: [U, 3, 3]
    Br = [rng.random((U, 2, 2, 3)) for _ in range(2)]                            # rock_i | rock_i, pos
    Br = [b / b.sum(1, keepdims=True) for b in Br]
    A = np.full((2, 3), 0.5)
    d = [np.array([0.2, 0.5, 0.3]), np.array([0.4, 0.6]), np.array([0.7, 0.3])]
    fm = GenerativeModel(factors=[Factor("pos", 3), Factor("r0", 2), Factor("r1", 2)], actions=["a", "b"],
                         transitions=[Transition(0, Bp), Transition(1, Br[0], parents=(1, 0)),
                                      Transition(2, Br[1], parents=(2, 0))],
                         modalities=[Modality("o", 2, A, parents=(0,))], D=d)
    x = fm.initial_belief()
    for u in range(U):
        got = propagate(fm, x, torch.tensor([u])).dense(fm.sizes)
        for i, f in enumerate((1, 2)):  # marginal of rock_i: sum over its parents' product
            want = np.einsum("nrp,r,p->n", Br[i][u], d[f], d[0])
            assert got[f][0].numpy() == pytest.approx(want, abs=1e-12)
        assert got[0][0].numpy() == pytest.approx(Bp[u] @ d[0], abs=1e-12)


def test_sparse_deterministic_map_with_merging_actions():
    """A sparse factor whose map is a permutation under one action and merges states under another: rows
    of both kinds in one batch match the dense reference."""
    S = 30
    perm = np.roll(np.arange(S), 3)
    merge = np.arange(S) // 2
    maps = np.stack([perm, merge, np.arange(S)])
    A = np.full((2, S), 0.5)

    def build(limit):
        return GenerativeModel(factors=[Factor("s", S)], actions=["perm", "merge", "stay"],
                               transitions=[Transition(0, maps, deterministic=True)],
                               modalities=[Modality("o", 2, A)], D=[np.full(S, 1 / S)], dense_limit=limit)

    sp, de = build(10), build(4096)
    x, _ = _batch(de, n=6, seed=2)
    u = torch.tensor([0, 1, 2, 1, 0, 0])
    got = propagate(sp, sp.belief_from_dense([x]), u).dense(sp.sizes)[0]
    want = propagate(de, de.belief_from_dense([x]), u).val[0]
    assert torch.allclose(got, want, atol=1e-12)
