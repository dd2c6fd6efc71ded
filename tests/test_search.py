"""AcT search: Algorithm 1 reproduced exactly at K = 1, tree invariants, determinism, a golden tree."""
import json
import math
import os

import pytest
import torch

import problems
from torchact import SearchConfig, is_terminal, propagate, search
from torchact.efe import efe
from torchact.search import exploration_log_prior, max_depth
from torchact.search_base import gumbel_noise
from torchact.tree import UNVISITED

from test_efe import random_model

GOLDEN = os.path.join(os.path.dirname(__file__), "golden", "tmaze_k1_seed7.json")


def tmaze():
    return problems.make("tmaze").model


def reference_algorithm1(model, root, sims, *, kappa, gamma, delta, epsilon, gen):
    """Algorithm 1 written literally, one node object at a time (same random draws as the library)."""
    U, dmax = model.num_actions, math.ceil(math.log(epsilon) / math.log(delta))
    nodes = [dict(parent=None, action=-1, depth=0, belief=root, children={}, N=0, G=0.0, Gd=0.0, term=False)]
    for _ in range(sims):
        v, level = 0, 0
        noise = gumbel_noise((dmax + 2, 1, U), gen)[:, 0]  # the library draws one block per iteration
        while True:  # TREEPOLICY
            n = nodes[v]
            if n["term"]:
                leaf = v
                break
            if len(n["children"]) < U:  # EXPANSION: draw randomly an unused action
                g = noise[-1]
                u = max((a for a in range(U) if a not in n["children"]), key=lambda a: float(g[a]))
                x = propagate(model, n["belief"], torch.tensor([u]))
                d = n["depth"] + 1
                G = float(efe(model, n["belief"], torch.tensor([u]), x))          # EVAL: G(v_tau)
                nodes.append(dict(parent=v, action=u, depth=d, belief=x, children={}, N=0, G=0.0,
                                  Gd=delta ** d * G, term=d >= dmax or bool(is_terminal(model, x)[0])))
                n["children"][u] = len(nodes) - 1
                leaf = len(nodes) - 1
                break
            # VARIATIONALINFERENCE: u' ~ sigma(kappa ln E(v') - gamma G(v')), E = sqrt(2 ln N(v) / N(v'))
            E = [math.sqrt(2 * math.log(n["N"]) / nodes[n["children"][a]]["N"]) for a in range(U)]
            logits = torch.tensor([kappa * math.log(E[a] / sum(E)) - gamma * nodes[n["children"][a]]["G"]
                                   for a in range(U)], dtype=torch.float64)
            v = n["children"][int(torch.argmax(logits + noise[level]))]
            level += 1
        G_delta = nodes[leaf]["Gd"]
        w = leaf
        while w is not None:  # PATHINTEGRATION, the root included
            nodes[w]["N"] += 1
            nodes[w]["G"] += (G_delta - nodes[w]["G"]) / nodes[w]["N"]
            w = nodes[w]["parent"]
    return nodes


@pytest.mark.parametrize("kappa", [0.0, 1.0, 5.0])
def test_k1_reproduces_algorithm1(kappa):
    m = tmaze()
    cfg = SearchConfig(simulations=120, batch=1, expand="one", kappa=kappa, delta=0.9, epsilon=0.4, greedy=True)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(5))
    ref = reference_algorithm1(m, m.initial_belief(), 120, kappa=kappa, gamma=1.0, delta=0.9, epsilon=0.4,
                               gen=torch.Generator().manual_seed(5))
    t = res.tree
    assert t.num_nodes == len(ref)
    assert t.parent[1:t.num_nodes].tolist() == [n["parent"] for n in ref[1:]]
    assert t.action[1:t.num_nodes].tolist() == [n["action"] for n in ref[1:]]
    assert t.visits[:t.num_nodes].tolist() == [n["N"] for n in ref]
    assert torch.allclose(t.G, torch.tensor([n["G"] for n in ref], dtype=torch.float64), atol=1e-12)


def test_exploration_prior_closed_form_equals_literal():
    nv = torch.tensor([[3.0, 1.0, 7.0, 2.0]])
    Nv = 14.0
    E = torch.sqrt(2 * math.log(Nv) / nv)
    assert torch.allclose(exploration_log_prior(nv), torch.log(E / E.sum()), atol=1e-12)


def check_invariants(tree, cfg):
    n = tree.num_nodes
    dmax = cfg.max_depth
    assert int(tree.depth[:n].max()) <= dmax
    for v in range(n):
        ch = tree.children[v]
        kids = ch[ch != UNVISITED]
        assert int(tree.n_children[v]) == kids.numel()
        for c in kids.tolist():
            assert int(tree.parent[c]) == v and int(tree.depth[c]) == int(tree.depth[v]) + 1
            assert int(ch[int(tree.action[c])]) == c
        nk = float(tree.visits[kids].sum()) if kids.numel() else 0.0
        gk = float(tree.G_sum[kids].sum()) if kids.numel() else 0.0
        if v == 0:  # the root is never a leaf: every simulation passes to a child
            assert float(tree.visits[0]) == nk
            assert float(tree.G_sum[0]) == pytest.approx(gk, abs=1e-9)
        elif bool(tree.terminal[v]):  # every visit backs up its own G_Delta again
            assert kids.numel() == 0
            assert float(tree.G_sum[v]) == pytest.approx(float(tree.visits[v] * tree.G_delta[v]), abs=1e-9)
        else:  # one backup at creation, every later one through a child
            assert float(tree.visits[v]) == 1 + nk
            assert float(tree.G_sum[v]) == pytest.approx(float(tree.G_delta[v]) + gk, abs=1e-9)
        if bool(tree.depth[v] == dmax):
            assert bool(tree.terminal[v])
        if v:
            assert float(tree.G_delta[v]) == pytest.approx(cfg.delta ** int(tree.depth[v]) * float(tree.G_node[v]))


@pytest.mark.parametrize("K, expand", [(1, "one"), (8, "one"), (8, "all"), (32, "one")])
@pytest.mark.parametrize("which", ["tmaze", "random"])
def test_tree_invariants(K, expand, which):
    m = tmaze() if which == "tmaze" else random_model(dense_limit=10)
    cfg = SearchConfig(simulations=300, batch=K, expand=expand, delta=0.9, epsilon=0.2)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
    assert res.stats["simulations"] == 300
    assert float(res.tree.visits[0]) == 300
    check_invariants(res.tree, cfg)
    assert res.policy.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("K", [1, 4, 16])
def test_same_seed_same_run_bit_for_bit(K):
    m = random_model(dense_limit=10)
    cfg = SearchConfig(simulations=200, batch=K, delta=0.9, epsilon=0.2)
    a = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(11))
    b = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(11))
    n = a.tree.num_nodes
    assert n == b.tree.num_nodes and a.action == b.action
    for f in ("parent", "action", "visits", "G_sum", "G_node", "children"):
        assert torch.equal(getattr(a.tree, f)[:n], getattr(b.tree, f)[:n]), f
    c = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(12))
    assert not (c.tree.num_nodes == n and torch.equal(c.tree.parent[:n], a.tree.parent[:n])
                and torch.equal(c.tree.action[:n], a.tree.action[:n]))


def golden_tree():
    m = tmaze()
    cfg = SearchConfig(simulations=60, batch=1, expand="one", delta=0.9, epsilon=0.4, greedy=True)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(7))
    return {"config": cfg.to_dict(), "seed": 7, "action": res.action, "tree": res.tree.to_dict()}


def test_golden_tree():
    with open(GOLDEN) as f:
        want = json.load(f)
    got = json.loads(json.dumps(golden_tree()))
    # the config grew fields for the sophisticated search since the golden file was written; the paper
    # search's own settings and its tree must match exactly
    assert got["config"]["search"] == "paper"
    got["config"] = {k: got["config"][k] for k in want["config"]}
    assert got == want


def test_root_rules_and_depth_limit():
    assert max_depth(0.95, 0.4) == 18 and max_depth(0.9, 0.4) == 9
    m = tmaze()
    for rule in ("efe", "visits"):
        cfg = SearchConfig(simulations=100, batch=4, root_action=rule, greedy=True, delta=0.9)
        res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
        t = res.tree
        ch = t.children[0]
        if rule == "visits":
            assert torch.allclose(res.policy, t.visits[ch] / t.visits[ch].sum())
        else:
            assert torch.allclose(res.policy, torch.softmax(-t.G_sum[ch] / t.visits[ch], 0))
        assert res.action == int(torch.argmax(res.policy))


def _check_sums_relative(tree, rel=1e-9):
    """Path integration's sums, with a tolerance relative to their size (a sum of ~1e4 G values carries
    ~1e-12 relative rounding: an absolute 1e-9 fails once enough simulations fit in the budget)."""
    n = tree.num_nodes
    for v in range(n):
        ch = tree.children[v]
        kids = ch[ch != UNVISITED]
        gk = float(tree.G_sum[kids].sum()) if kids.numel() else 0.0
        if v == 0:
            assert float(tree.G_sum[0]) == pytest.approx(gk, rel=rel, abs=1e-9)
        elif not bool(tree.terminal[v]):
            assert float(tree.G_sum[v]) == pytest.approx(float(tree.G_delta[v]) + gk, rel=rel, abs=1e-9)


def test_time_budget_and_growth():
    m = tmaze()
    # a time budget alone: it stops (how many simulations fit depends on the machine)
    cfg = SearchConfig(simulations=None, seconds=0.05, batch=8, delta=0.9, epsilon=0.1)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
    assert res.stats["simulations"] > 0 and res.stats["seconds"] < 2.0
    _check_sums_relative(res.tree)
    # a fixed simulation budget under a loose time budget: the same tree on any machine
    cfg = SearchConfig(simulations=6000, seconds=120.0, batch=8, delta=0.9, epsilon=0.1)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
    assert res.stats["simulations"] == 6000
    _check_sums_relative(res.tree)
    assert float(res.tree.visits[0]) == 6000


def test_tree_grows_past_its_capacity():
    from torchact.tree import NO_PARENT, Tree

    m = tmaze()
    cfg = SearchConfig(simulations=40, batch=4, delta=0.9)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
    t = res.tree
    n, cap = t.num_nodes, t.capacity
    fields = ("parent", "action", "depth", "children", "n_children", "visits", "G_sum", "G_node", "G_delta",
              "terminal", "ln_heuristic", "n_allowed")
    before = {k: getattr(t, k)[:n].clone() for k in fields}
    beliefs = [v[:n].clone() for v in t.belief_val]
    t.ensure_capacity(cap + 1)  # one past: it doubles
    assert t.capacity == 2 * cap
    for k in fields:
        assert getattr(t, k).shape[0] == 2 * cap
        assert torch.equal(getattr(t, k)[:n], before[k]), k
    assert torch.equal(t.parent[cap:], torch.full((cap,), NO_PARENT))
    assert bool((t.children[cap:] == UNVISITED).all()) and bool((t.n_allowed[cap:] == m.num_actions).all())
    assert all(torch.equal(v[:n], b) for v, b in zip(t.belief_val, beliefs))
    t.ensure_capacity(5 * cap)  # far past: exactly what is asked
    assert t.capacity == 5 * cap
    check_invariants(t, cfg)
    empty = Tree.empty(m, 8)
    empty.ensure_capacity(9)
    assert empty.capacity == 16 and empty.belief_val[0].shape == (16, m.sizes[0])


def test_heuristic_prior_orders_and_forbids():
    m = tmaze()
    lp = torch.tensor([0.0, -math.inf, -math.inf, 0.0], dtype=torch.float64)  # forbid the two arms
    prior = lambda model, belief: lp.expand(belief.batch, -1)  # noqa: E731
    cfg = SearchConfig(simulations=80, batch=4, delta=0.9)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0), prior=prior)
    t = res.tree
    assert set(t.action[1:t.num_nodes].tolist()) <= {0, 3}
    assert res.policy[1] == 0 and res.policy[2] == 0
    with pytest.raises(ValueError, match="must return a"):
        search(m, m.initial_belief(), config=cfg, generator=torch.Generator(), prior=lambda mm, b: torch.zeros(3))


def test_evaluator_protocol_is_the_only_path():
    m = tmaze()
    calls = []

    def evaluator(model, parent, actions, child, depth):
        calls.append(int(actions.numel()))
        return torch.full((actions.numel(),), 1.0, dtype=torch.float64)

    cfg = SearchConfig(simulations=64, batch=8, delta=0.9)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0), evaluator=evaluator)
    assert sum(calls) == res.stats["evaluations"] and len(calls) <= res.stats["iterations"]
    n = res.tree.num_nodes
    assert torch.all(res.tree.G_node[1:n] == 1.0)
    with pytest.raises(ValueError, match="returned shape"):
        search(m, m.initial_belief(), config=cfg, generator=torch.Generator(),
               evaluator=lambda *a: torch.zeros(1, dtype=torch.float64))


def _imports(module_path):
    """(module, name) of every ``from X import name`` in a file; X relative to torchact is written ``.X``."""
    import ast
    tree = ast.parse(open(module_path).read())
    return [("." * n.level + (n.module or ""), a.name) for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
            for a in n.names]


def test_the_searches_import_one_way():
    """search_base under both searches, both under the front door: neither search imports the other or
    search.py, and search_base imports neither (issue 26)."""
    import torchact
    here = os.path.dirname(torchact.__file__)
    below = {"search_base": {".search", ".paper_search", ".sophisticated"},
             "paper_search": {".search", ".sophisticated"}, "sophisticated": {".search", ".paper_search"}}
    for mod, banned in below.items():
        got = {m for m, _ in _imports(os.path.join(here, mod + ".py"))}
        assert not got & banned, (mod, got & banned)


def test_no_private_name_crosses_a_module():
    """No ``from X import _name`` anywhere in the library, the problems, train/ or benchmarks/ (tests may)."""
    import torchact
    root = os.path.dirname(os.path.dirname(torchact.__file__))
    bad = []
    for top in ("torchact", "problems", "train", "benchmarks"):
        for dirpath, _, files in os.walk(os.path.join(root, top)):
            for f in files:
                if f.endswith(".py"):
                    p = os.path.join(dirpath, f)
                    bad += [(p, m, n) for m, n in _imports(p) if n.startswith("_") and not n.startswith("__")]
    assert bad == []


def test_the_front_door_re_exports_the_shared_names():
    """Imports written before the split keep working and name the same objects."""
    import importlib
    import torchact
    front, base = importlib.import_module("torchact.search"), importlib.import_module("torchact.search_base")
    for name in ("SearchConfig", "SearchResult", "SearchStats", "max_depth", "check_root", "default_threads",
                 "expansion_actions", "SEARCHES"):
        assert getattr(front, name) is getattr(base, name), name
    assert torchact.SearchConfig is base.SearchConfig and torchact.SearchResult is base.SearchResult
    assert front.search_paper is importlib.import_module("torchact.paper_search").search_paper


def test_search_paper_refuses_a_sophisticated_config():
    from torchact.paper_search import search_paper
    m = tmaze()
    with pytest.raises(ValueError, match="search_paper runs config.search='paper'"):
        search_paper(m, m.initial_belief(), config=SearchConfig(search="sophisticated"),
                     generator=torch.Generator().manual_seed(0))
