"""Active Inference Tree Search (Algorithm 1): variational inference → expansion → evaluation → path integration.

One call of :func:`search_paper` builds a tree from a root belief under a budget and returns the action with
diagnostics. Each iteration runs ``K = config.batch`` simulations at once:

1. **Variational inference (selection).** ``K`` walkers descend from the root together. At a fully
   expanded, non-terminal node each walker samples a child from
   ``softmax(kappa * ln E(v') - gamma * G(v') [+ ln E_h])`` (Algorithm 1, VARIATIONALINFERENCE; eq. 5
   second line), with ``E(v') = sqrt(2 ln N(v) / N(v'))`` normalised over the children.
2. **Expansion.** A walker that reaches a node that is not fully expanded creates a child ``x' = B(u') x``
   for an unused ``u'`` drawn at random (``expand="one"``, the paper) or all unused children
   (``expand="all"``). Walkers that meet at one node take distinct actions; with ``expand="one"`` a walker
   left without an unused action is dropped for that iteration.
3. **Evaluation.** Every new node is scored in one evaluator call: ``G_Delta = delta^tau * G(v_tau)``.
   A walker that ends at a terminal node backs up that node's stored ``G_Delta`` again (EVAL of a terminal
   node is deterministic), which counts as a simulation.
4. **Path integration.** For every node on the path, root included:
   ``N += 1; G += (G_Delta - G) / N`` (kept as ``G_sum / N``, the same running mean).

With ``K = 1`` and ``expand="one"`` this is exactly Algorithm 1 (one simulation = one new node or one
visit of a terminal node). Nodes at depth ``d_max = ceil(ln eps / ln delta)`` are terminal (``delta^d <
eps``), and so is a node whose belief lies entirely on absorbing states (``absorbing="terminal"``).

The search is reached through the front door :func:`torchact.search.search` (``config.search ==
"paper"``); its shared pieces (``SearchConfig``, ``SearchResult``, the checks and the noise) are in
:mod:`torchact.search_base`, the four stages below are this module's.
"""
from __future__ import annotations

import math
import time
from typing import Any, Callable, Optional

import numpy as np
import torch

from .action_selection import choose, ln_action_prior, selection_logits
from .efe import is_terminal, propagate
from .evaluators import ExactEFE
from .model import Belief, GenerativeModel
from .search_base import (MEMORY_STOP, SearchConfig, SearchResult, SearchStats, check_root, checked_prior,
                          checked_values, expansion_actions, gumbel_noise, search_memory_budget)
from .tree import INITIAL_NODES, ROOT, UNVISITED, Tree, TreeFull
from .types import Evaluator, HeuristicPrior

__all__ = ["search_paper"]


def _select(tree: Tree, k: int, noise: np.ndarray, kappa: float, gamma: float, ln_E: Optional[np.ndarray]
            ) -> tuple[np.ndarray, np.ndarray]:
    """Stage 1, variational inference: descend ``k`` walkers from the root together. Returns the nodes
    where walkers stopped at a terminal node and those where they will expand (one entry per walker)."""
    terminal, n_children, n_allowed = tree.terminal.numpy(), tree.n_children.numpy(), tree.n_allowed.numpy()
    children, visits, G_sum, lnEh = tree.children.numpy(), tree.visits.numpy(), tree.G_sum.numpy(), \
        tree.ln_heuristic.numpy()
    cur = np.zeros(k, dtype=np.int64)
    live = np.arange(k)
    at_terminal, at_expand = [], []
    level = 0
    while live.size:
        nodes = cur[live]
        term = terminal[nodes]
        expandable = ~term & (n_children[nodes] < n_allowed[nodes])
        at_terminal.append(nodes[term])
        at_expand.append(nodes[expandable])
        go = ~(term | expandable)
        live, nodes = live[go], nodes[go]
        if not live.size:
            break
        ch = children[nodes]                                             # [n, U]
        has = ch != UNVISITED                                            # False only where forbidden
        chs = np.maximum(ch, 0)
        nv = np.where(has, visits[chs], 1.0)
        logits = selection_logits(G_sum[chs] / nv, nv, has, lnEh[nodes], kappa=kappa, gamma=gamma, ln_E=ln_E)
        pick = np.argmax(logits + noise[level, live], axis=1)            # u' ~ softmax(...) (Gumbel-max)
        cur[live] = ch[np.arange(live.size), pick]
        level += 1
    return np.concatenate(at_terminal), np.concatenate(at_expand)


def _expand_and_evaluate(model: GenerativeModel, tree: Tree, parents_np: np.ndarray, acts_np: np.ndarray, *,
                         config: SearchConfig, evaluator: Evaluator, prior: Optional[HeuristicPrior]) -> np.ndarray:
    """Stages 2 and 3: create the children ``x' = B(u') x`` of ``(parents, actions)`` and score them all in
    one evaluator call, ``G_Delta = delta^tau G(v_tau)``. Returns the new node ids."""
    M = parents_np.size
    n0 = tree.num_nodes
    acts = torch.from_numpy(acts_np)
    pb = tree.read_beliefs(torch.from_numpy(parents_np))
    cb = propagate(model, pb, acts)                                      # x' = B(u') x
    tree.ensure_capacity(n0 + M, cb)  # TreeFull (nothing written) where the memory budget is reached
    tree.num_nodes = n0 + M
    new_ids = np.arange(n0, n0 + M)
    ids = slice(n0, n0 + M)  # the new nodes are contiguous: slice writes, no index tensors
    # the tree's bookkeeping goes through zero-copy numpy views (a torch index_put costs ~5 us per call)
    depth_np = tree.depth.numpy()[parents_np] + 1
    tree.parent.numpy()[ids] = parents_np
    tree.action.numpy()[ids] = acts_np
    tree.depth.numpy()[ids] = depth_np
    tree.children.numpy()[parents_np, acts_np] = new_ids
    np.add.at(tree.n_children.numpy(), parents_np, 1)
    depth = torch.from_numpy(depth_np)
    tree.write_beliefs(ids, cb)
    term = depth_np >= config.max_depth
    if config.absorbing == "terminal":
        term |= is_terminal(model, cb).numpy()
    tree.terminal.numpy()[ids] = term
    if prior is not None:
        lp = checked_prior(prior, model, cb)
        tree.ln_heuristic[ids] = lp
        tree.n_allowed[ids] = (lp > -math.inf).sum(1)
    g = checked_values(evaluator, evaluator(model, pb, acts, cb, depth), M).numpy()  # one call, every new node
    tree.G_node.numpy()[ids] = g
    disc = torch.exp(torch.from_numpy(depth_np.astype(np.float64) * math.log(config.delta))).numpy()  # delta^tau
    tree.G_delta.numpy()[ids] = disc * g                                       # G_Delta = delta^tau G
    return new_ids


def _backup(tree: Tree, leaves: np.ndarray, rule: str) -> None:
    """Stage 4, path integration (root included): ``N += 1; G += (G_Delta - G) / N`` for every node on the
    path of each leaf (kept as ``G_sum / N``), or with ``rule="sum"`` the sum of ``G_Delta`` below."""
    visits, G_sum = tree.visits.numpy(), tree.G_sum.numpy()
    parent, G_delta = tree.parent.numpy(), tree.G_delta.numpy()
    cur_n = leaves
    val = G_delta[leaves]
    cum = np.zeros_like(val)
    while cur_n.size:
        if rule == "sum":
            cum = cum + G_delta[cur_n]
            add = cum
        else:
            add = val
        np.add.at(visits, cur_n, 1.0)                                    # N += 1
        np.add.at(G_sum, cur_n, add)                                     # G = G_sum / N: the running mean
        par = parent[cur_n]
        keep = par >= 0
        cur_n, val, cum = par[keep], val[keep], cum[keep]


def search_paper(model: GenerativeModel, root: Belief, *, config: SearchConfig, generator: torch.Generator,
                 evaluator: Optional[Evaluator] = None, prior: Optional[HeuristicPrior] = None,
                 progress: Optional[Callable[[int], None]] = None,
                 on_iteration: Optional[Callable[[Any], None]] = None) -> SearchResult:
    """Algorithm 1 from ``root`` (batch 1): see the module docstring. Called by :func:`torchact.search.search`
    for ``config.search == "paper"``; same arguments and result (the tree is a :class:`~torchact.tree.Tree`)."""
    if config.search != "paper":
        raise ValueError(f"search_paper runs config.search='paper', got {config.search!r} "
                         "(torchact.search.search dispatches on it)")
    check_root(model, root)
    evaluator = evaluator if evaluator is not None else ExactEFE()
    U, K, dmax = model.num_actions, config.batch, config.max_depth
    budget = config.simulations
    t0 = time.perf_counter()
    # the tree starts small and grows with use, up to the memory budget (issue 24)
    first = K if budget is None else min(K, budget)  # the walkers of the first iteration
    tree = Tree.empty(model, min(budget if budget is not None else INITIAL_NODES, INITIAL_NODES) + 1 + first * U)
    tree.memory_limit = search_memory_budget()
    tree.ensure_capacity(1, root)
    tree.write_beliefs(torch.tensor([ROOT]), root)
    tree.num_nodes = 1
    if prior is not None:
        tree.ln_heuristic[ROOT] = checked_prior(prior, model, root)[0]
        tree.n_allowed[ROOT] = int((tree.ln_heuristic[ROOT] > -math.inf).sum())
    ln_E = ln_action_prior(model)
    sims = evals = iters = 0
    stopped = None
    gumbel_rows = dmax + 2  # selection levels (<= d_max + 1) and one row for expansion

    while True:
        if budget is not None and sims >= budget:
            break
        if config.seconds is not None and iters and time.perf_counter() - t0 >= config.seconds:
            break
        k = K if budget is None else min(K, budget - sims)
        iters += 1
        # Every random draw of the iteration comes from the torch generator in one call; the tree's
        # statistics are read through zero-copy numpy views, since per-op overhead of tiny torch ops
        # dominates selection (DESIGN §7: the hot loop holds no per-node Python objects either way).
        noise = gumbel_noise((gumbel_rows, k, U), generator).numpy()              # [levels + 1, k, U]
        term_leaves, exp_nodes = _select(tree, k, noise, config.kappa, config.gamma, ln_E)   # 1.
        room = None if budget is None else budget - sims - term_leaves.size
        new_ids = np.empty(0, dtype=np.int64)
        if exp_nodes.size and (room is None or room > 0):
            parents_np, acts_np = expansion_actions(exp_nodes, tree.children.numpy(), tree.ln_heuristic.numpy(),
                                                    noise[-1], config.expand)
            if room is not None and parents_np.size > room:
                parents_np, acts_np = parents_np[:room], acts_np[:room]
            try:
                new_ids = _expand_and_evaluate(model, tree, parents_np, acts_np, config=config,   # 2. and 3.
                                               evaluator=evaluator, prior=prior)
            except TreeFull:  # the memory budget: decide with the tree built (nothing of this batch written)
                stopped = MEMORY_STOP
                break
            evals += new_ids.size
        leaves = np.concatenate([term_leaves, new_ids])
        if room is not None and term_leaves.size > budget - sims:
            leaves = leaves[: budget - sims]
        _backup(tree, leaves, config.backup)                                 # 4.
        sims += leaves.size
        if progress is not None:
            progress(int(leaves.size))
        if on_iteration is not None:
            on_iteration(tree)

    q = tree.root_q()
    policy = tree.policy(config.root_action, config.gamma)
    if policy.sum() <= 0:
        raise RuntimeError("the search expanded no child of the root (budget too small?)")
    action = choose(policy, q, config.greedy, generator)
    n = tree.num_nodes
    seconds = time.perf_counter() - t0
    stats = SearchStats(simulations=sims, evaluations=evals, iterations=iters, seconds=seconds, tree_nodes=n,
                        max_depth=int(tree.depth[:n].max()), root_G=float(tree.G[ROOT]),
                        threads=torch.get_num_threads(), stopped=stopped, tree_bytes=tree.nbytes)
    return SearchResult(action=action, policy=policy, tree=tree, stats=stats, q=q)
