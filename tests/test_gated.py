"""Gated (context-specific) likelihoods: RockSample's factored models evaluated on the marginals against the
same models with joint tables over all ``1 + k`` factors (``joint=True``), to 1e-10: the tables themselves,
one-step EFE, perception, outcome branches and the root ``q`` of both searches; the product-of-marginals
exit term; the errors; models too large for any joint enumeration (docs/performance.md §8)."""
import numpy as np
import pytest
import torch

import problems
from problems.rocksample import (GOOD, BAD, NONE, build_factorised, build_per_rock, random_layout,
                                 standard_layout)
from torchact.efe import efe_terms, outcome_branches, perceive, propagate
from torchact.model import Factor, GatedLikelihood, GenerativeModel, ModelError, Modality, Transition
from torchact.search import SearchConfig, search
from test_rocksample_per_rock import beliefs   # known positions x rock marginals (uniform .. certain)

REL = 1e-10
LAYOUTS = {"rs53": random_layout(5, 3, 0), "rs78": standard_layout(7, 8)}
BUILDERS = {"factorised": build_factorised, "per-rock": build_per_rock}


def close(a, b):
    a, b = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
    assert a.shape == b.shape
    err = float((a - b).abs().max()) if a.numel() else 0.0
    assert err <= REL * max(float(b.abs().max()) if b.numel() else 0.0, 1.0), err


@pytest.fixture(scope="module", params=[(lay, b) for lay in sorted(LAYOUTS) for b in sorted(BUILDERS)],
                ids=lambda p: f"{p[0]}-{p[1]}")
def pair(request):
    lay, kind = LAYOUTS[request.param[0]], BUILDERS[request.param[1]]
    return lay, kind, kind(lay), kind(lay, joint=True)


def test_gated_tables_are_the_joint_tables(pair):
    """Materialised over the joint, every gated likelihood is the joint builder's table, entry for entry."""
    _, _, g, j = pair
    n_gated = 0
    for cg, cj in zip(g.A, j.A):
        if cg.gated is None:
            continue
        n_gated += 1
        assert cj.gated is None and cg.parents == cj.parents
        assert torch.equal(cg.table.to_dense(), cj.table.to_dense())
    assert n_gated == (2 if g.name.endswith("factorised") else 1)


def test_one_step_efe_and_branches_match(pair):
    lay, _, g, j = pair
    rng = np.random.default_rng(1)
    U = g.num_actions
    u = torch.arange(U)
    for b0 in beliefs(g, lay, rng):
        rows = torch.zeros(U, dtype=torch.long)
        bg, bj = b0.select(rows), b0.select(rows)
        cg, cj = propagate(g, bg, u), propagate(j, bj, u)
        rg, ag = efe_terms(g, bg, u, cg)
        rj, aj = efe_terms(j, bj, u, cj)
        close(rg, rj)
        close(ag, aj)
        if int(b0.idx[0][0, 0]) == lay.n ** 2:          # the exit: no outcome branching from there
            continue
        og, oj = outcome_branches(g, cg, u, 0.0), outcome_branches(j, cj, u, 0.0)
        assert torch.equal(og.row, oj.row) and torch.equal(og.outcome, oj.outcome)
        close(og.prob, oj.prob)
        for x, y in zip(og.posterior.val, oj.posterior.val):
            close(x, y)


def test_perceive_matches(pair):
    lay, kind, g, j = pair
    rng = np.random.default_rng(2)
    k = lay.k
    for b0 in beliefs(g, lay, rng)[:12:2]:
        pos = int(b0.idx[0][0, 0])
        for u in range(5, 5 + k, max(1, k // 3)):
            for r in (GOOD, BAD):
                obs = [pos, r, None] if kind is build_factorised else \
                    [pos] + [r if i == u - 5 else NONE for i in range(k)] + [None]
                try:
                    qj = perceive(j, b0, u, obs)
                except ModelError:                              # impossible under the prediction: both refuse
                    with pytest.raises(ModelError, match="probability 0"):
                        perceive(g, b0, u, obs)
                    continue
                qg = perceive(g, b0, u, obs)
                for x, y in zip(qg.val, qj.val):
                    close(x, y)


def _root_q(model, root, kind, sims=400, prior=None):
    cfg = SearchConfig(simulations=sims, batch=16, search=kind, delta=0.95, epsilon=0.4, kappa=1.0,
                       root_action="efe", greedy=True, expand="one")
    r = search(model, root, config=cfg, generator=torch.Generator().manual_seed(0), prior=prior)
    return r.q, int(r.action)


@pytest.mark.parametrize("kind", ["paper", "sophisticated"])
def test_root_q_matches(pair, kind):
    """The root ``q`` of both searches to 1e-10, the same action. The root's rock marginals are drawn in
    (0.2, 0.8): at exact ties (every rock at 1/2) the sophisticated search's outcome selection, argmax of
    P(o) / (1 + visits), depends on the last bit of P(o), which the joint's 2^k-term sums and the gated
    2-term sums round differently (docs/performance.md §7)."""
    lay, _, g, j = pair
    rng = np.random.default_rng(5)
    d = [torch.eye(lay.n ** 2 + 1, dtype=torch.float64)[lay.cell(*lay.start)].unsqueeze(0)]
    d += [torch.tensor([[1 - x, x]], dtype=torch.float64) for x in rng.uniform(0.2, 0.8, lay.k)]
    qg, ag = _root_q(g, g.belief_from_dense(d), kind)
    qj, aj = _root_q(j, j.belief_from_dense(d), kind)
    close(qg, qj)
    assert ag == aj


def test_exit_term_is_a_product_of_marginals():
    """The exit (``east`` from the east column) is rewarded with ``prod_i P(rock i bad)``: risk of the one
    reward modality in closed form."""
    lay = random_layout(4, 6, 1)
    m = build_factorised(lay)
    pg = torch.tensor([0.1, 0.3, 0.5, 0.7, 0.9, 0.2], dtype=torch.float64)
    d = [torch.eye(17, dtype=torch.float64)[lay.cell(3, 2)].unsqueeze(0)]
    d += [torch.stack([1 - p, p]).unsqueeze(0) for p in pg]
    b = m.belief_from_dense(d)
    from torchact.efe import gated_outcome
    o, amb = gated_outcome(m.A[2], b, torch.tensor([2]))
    hit = float(torch.prod(1 - pg))
    assert abs(float(o[0, 0]) - hit) < 1e-15 and abs(float(o[0, 1]) - (1 - hit)) < 1e-15
    assert float(amb[0]) == 0.0                              # deterministic given the rocks: H = 0


@pytest.mark.parametrize("model", ["factorised", "per-rock"])
def test_linear_in_the_rocks(model):
    """k = 40 rocks (2^40 joint configurations: no joint table or enumeration could run): one step of EFE,
    perception and outcome branching on the marginals, with the closed-form values of a check."""
    pr = problems.make("rocksample", n=9, k=40, layout="random", model=model)
    m = pr.model
    b = perceive(m, m.initial_belief(), None, pr.env.reset(0))
    U = m.num_actions
    u = torch.arange(U)
    rows = torch.zeros(U, dtype=torch.long)
    child = propagate(m, b.select(rows), u)
    risk, amb = efe_terms(m, b.select(rows), u, child)
    assert torch.isfinite(risk).all() and torch.isfinite(amb).all()
    ob = outcome_branches(m, child, u, 0.0)
    assert int(ob.count[5]) == 2 and int(ob.count[0]) == 1             # check-0: good or bad; a move: none
    p = ob.prob[ob.row == 5]
    assert torch.allclose(p, torch.full((2,), 0.5, dtype=torch.float64), atol=1e-15)
    obs = [int(b.idx[0][0, 0])] + ([GOOD] if model == "factorised" else [GOOD] + [NONE] * 39) + [None]
    q = perceive(m, b, 5, obs)
    lay_eta = 2.0 ** (-np.hypot(*np.subtract(pr.params["layout_cells"]["start"],
                                             pr.params["layout_cells"]["rocks"][0])) / 20.0)
    assert abs(float(q.val[1][0, 1]) - (1 + lay_eta) / 2) < 1e-12         # Bayes from 1/2: P(good) = accuracy


def test_rs15_standard_layout_builds_and_plans():
    for model in ("factorised", "per-rock"):
        pr = problems.make("rocksample", n=15, k=15, model=model, heuristic=True)
        assert pr.params["layout_cells"]["start"] == [0, 7] and len(pr.params["layout_cells"]["rocks"]) == 15
        assert pr.model.nbytes() < 2 ** 24
        root = perceive(pr.model, pr.model.initial_belief(), None, pr.env.reset(0))
        for kind in ("paper", "sophisticated"):
            q, a = _root_q(pr.model, root, kind, sims=64, prior=pr.prior)
            assert torch.isfinite(q).all() and 0 <= a < 20


def test_sizes_that_do_not_fit_are_refused_in_one_line():
    with pytest.raises(ValueError, match="use --model factorised or per-rock"):
        problems.make("rocksample", n=15, k=15, model="unfactorised")
    with pytest.raises(ValueError, match="MAX_FACTORED_BYTES"):
        problems.make("rocksample", n=400, k=60, layout="random", model="factorised")
    with pytest.raises(ValueError, match="MAX_JOINT_STATES"):
        build_factorised(standard_layout(15, 15), joint=True)


def _tiny(**kw):
    """A gate of 2 values and two binary members."""
    spec = dict(select=[[0, 1]], local=torch.tensor([[[[0.9, 0.1], [0.1, 0.9]]] * 2]))
    spec.update(kw)
    return GenerativeModel(
        factors=[Factor("g", 2), Factor("a", 2), Factor("b", 2)], actions=["stay"],
        transitions=[Transition(f, torch.eye(2).unsqueeze(0)) for f in range(3)],
        modalities=[Modality("o", 2, GatedLikelihood(**spec), (0, 1, 2))],
        D=[torch.tensor([0.5, 0.5])] * 3)


def test_gated_errors_are_one_line():
    _tiny()
    with pytest.raises(ModelError, match="select holds 2"):
        _tiny(select=[[0, 2]])
    with pytest.raises(ModelError, match="sums to"):
        _tiny(local=torch.tensor([[[[0.9, 0.1], [0.2, 0.9]]] * 2]))
    with pytest.raises(ModelError, match="pre_action"):
        _tiny(product=[[True, False]], allow=torch.ones(1, 2, 2))
    with pytest.raises(ModelError, match="reads no member"):
        _tiny(select=[[-1, 1]])
    with pytest.raises(ModelError, match="expected shape"):
        _tiny(local=torch.ones(1, 3, 2, 2) / 2)


def test_uncertain_gate_efe_matches_joint_and_branching_refuses():
    """An uncertain gate: the EFE still on the marginals (weighted by the gate), equal to the joint table's;
    outcome branching refuses in one line (it needs the gate known)."""
    m = _tiny()
    joint = GenerativeModel(
        factors=m.factors, actions=m.actions, transitions=[Transition(f, torch.eye(2).unsqueeze(0)) for f in range(3)],
        modalities=[Modality("o", 2, m.A[0].table.to_dense()[0].view(2, 2, 2, 2), (0, 1, 2))],
        D=[torch.tensor([0.5, 0.5])] * 3)
    d = [torch.tensor([[0.3, 0.7]], dtype=torch.float64), torch.tensor([[0.2, 0.8]], dtype=torch.float64),
         torch.tensor([[0.6, 0.4]], dtype=torch.float64)]     # normalised (the gated sums assume it)
    b, bj = m.belief_from_dense(d), joint.belief_from_dense(d)
    u = torch.zeros(1, dtype=torch.long)
    for x, y in zip(efe_terms(m, b, u, b), efe_terms(joint, bj, u, bj)):
        close(x, y)
    q, qj = perceive(m, b, 0, [1]), perceive(joint, bj, 0, [1])
    for x, y in zip(q.val, qj.val):
        close(x, y)
    with pytest.raises(ModelError, match="gate factor known"):
        outcome_branches(m, b, u, 0.0)


def test_gated_outcomes_one_rock_per_cell():
    """A deterministic reward on (position, the rock there) (the task preferences' shape): sampling rock 0's
    cell emits +1 when it is good, -1 when bad, everything else 0; o = A x is (P_0, 0, 1 - P_0) there."""
    from problems.rocksample import SAMPLE, gated_outcomes
    lay = random_layout(3, 2, 0)
    U, P = 5 + lay.k, lay.n ** 2 + 1
    outcome = np.ones((U, P, 2), dtype=int)                    # outcomes (-1, 0, +1): index 1 is 0
    select = np.full((U, P), -1)
    c0 = lay.cell(*lay.rocks[0])
    outcome[SAMPLE, c0] = [0, 2]
    select[SAMPLE, c0] = 0
    m = build_factorised(lay)
    m2 = GenerativeModel(factors=m.factors, actions=m.actions,
                         transitions=[Transition(f, c.table.index[..., 0].view(c.table.index.shape[0], *c.sizes),
                                                 parents=c.parents, deterministic=True) for f, c in enumerate(m.B)],
                         modalities=[Modality("r", 3, gated_outcomes(outcome, select, 3), tuple(range(lay.k + 1)),
                                              pre_action=True)],
                         D=m.D, dense_limit=lay.n ** 2)
    d = [torch.eye(P, dtype=torch.float64)[c0].unsqueeze(0), torch.tensor([[0.3, 0.7]], dtype=torch.float64),
         torch.tensor([[0.5, 0.5]], dtype=torch.float64)]
    from torchact.efe import gated_outcome
    o, amb = gated_outcome(m2.A[0], m2.belief_from_dense(d), torch.tensor([SAMPLE]))
    assert torch.allclose(o[0], torch.tensor([0.3, 0.0, 0.7], dtype=torch.float64), atol=1e-15)
    assert float(amb[0]) == 0.0
    o, _ = gated_outcome(m2.A[0], m2.belief_from_dense(d), torch.tensor([0]))
    assert torch.equal(o[0], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))


def test_gated_loglik_one_factor_is_the_all_factors_entry(pair):
    """perceive's mean-field loop reads one factor per call (``only``): the same bits as that factor's entry of
    the all-factors call, for the gate and every member (the agent's perception on RS(15,15) was 2/3 of an
    episode's time at 0.05 s per decision before)."""
    from torchact.efe import _gated_loglik

    lay, kind, g, _ = pair
    rng = np.random.default_rng(5)
    for b0 in beliefs(g, lay, rng)[:6]:
        q = [d[0] for d in b0.dense(g.sizes)]
        for m, cond in enumerate(g.A):
            if cond.gated is None:
                continue
            for u in (0, 5):
                full = _gated_loglik(cond, u, 0, q)
                for f in cond.parents:
                    assert torch.equal(_gated_loglik(cond, u, 0, q, only=f)[f], full[f])


def test_perceive_fixed_point_stop_is_all_sweeps(pair, monkeypatch):
    """perceive stops its mean-field sweeps when one changes no bit: the same posterior as all 16 sweeps
    (forced here by a torch.equal that never holds)."""
    lay, kind, g, _ = pair
    rng = np.random.default_rng(7)
    cases = []
    for b0 in beliefs(g, lay, rng)[:8:2]:
        pos = int(b0.idx[0][0, 0])
        u = 5
        obs = [pos, GOOD, None] if kind is build_factorised else [pos] + [GOOD] + [NONE] * (lay.k - 1) + [None]
        try:
            cases.append((b0, u, obs, perceive(g, b0, u, obs)))
        except ModelError:   # impossible under the prediction
            continue
    assert cases
    monkeypatch.setattr(torch, "equal", lambda a, b: False)
    for b0, u, obs, q in cases:
        full = perceive(g, b0, u, obs)
        assert all(x.shape == y.shape and bool((x == y).all()) for x, y in zip(q.val, full.val))
