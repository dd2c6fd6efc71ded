"""Sophisticated AcT: an AND-OR tree over beliefs that branches on outcomes and backs up expected free energy
exactly (DESIGN §5c; ``SearchConfig(search="sophisticated")``, CLI ``--search sophisticated``).

Algorithm 1 keeps, at every node, the running mean of ``delta^tau G`` over the node's subtree and holds the
*predicted* belief ``B(u) x`` at each child. The first makes a deeper subtree look cheaper and lets a constant
added to every ``G`` change the decision; the second means the tree never sees a belief sharpen, so it
cannot value "look, then act on what you saw" (docs/sophisticated.md). This search keeps the paper's four
stages and its EFE, and changes what the tree holds:

* **OR nodes** hold beliefs ``b``; **edges** (AND nodes) ``(b, a)`` hold the one-step ``G1(b, a)`` of
  eq. (8)-(9) (the EFE of the predicted belief ``B(a) b``, pre-action modalities on ``b``) and one child per
  joint outcome ``o`` of the observed modalities, with ``P(o | b, a)`` and the posterior of eq. (5)
  (:func:`torchact.efe.outcome_branches`; an edge keeps its most probable outcomes until their mass is
  ``>= 1 - outcome_threshold`` and renormalises them).
* **values**: ``Q(b, a) = G1(b, a) + delta * sum_o P(o | b, a) V(b'_o)`` and ``V(b) = min_a Q(b, a)`` over
  b's expanded actions (``value="expected"``: ``sum_a softmax(-gamma Q)_a Q_a``). ``V = 0`` at depth
  ``d_max``; on a belief on absorbing states ``V(b) = min_a G1(b, a) * sum_{j < d_max - d} delta^j``
  (``absorbing="continue"``, the default: it goes on producing the same outcomes to the horizon, so every
  path has the same length) or 0 (``"terminal"``); at a leaf not yet expanded the ``leaf`` rule (0, or the
  root's cheapest ``G1`` per remaining step) or the evaluator's ``leaf_value``.
* **selection** (eq. 5, second line, as Algorithm 1 but on ``Q``): ``K`` walkers descend together; at a node
  with an unexpanded allowed action a walker expands one (unexpanded actions first; with ``widen > 0`` only
  while the node has fewer than ``1 + widen * sqrt(N(b))`` edges, progressive widening in the order of the
  heuristic prior, so that a strong prior makes the tree deep rather than wide), else it samples
  ``a ~ softmax(kappa ln E - gamma Q + ln E_h)`` among the edges not yet solved; at an edge it goes to the
  outcome child that most needs visits, the largest ``P(o) / (1 + N)`` (walkers meeting at one edge take the
  first, second, ... of that order). A node is *solved* when every path below it ends at a terminal node;
  its value is then exact and walkers pass it by. When the root is solved the search stops early: its ``q``
  is the exhaustive recursion's (:func:`exhaustive_q`).
* **batched**: every iteration's expansions are one ``propagate``, one evaluator call, one outcome/posterior
  call over all new children, and the backup is level-synchronous array work (one step per depth, no
  Python loop over nodes).

The root's action is ``argmin_a Q(b0, a)`` (``greedy``) or sampled from ``softmax(-gamma Q)``. One simulation
is one expanded edge. The search is invariant to a constant added to every ``G1`` with ``leaf="horizon"``
(every path's value then shifts by the same amount at each depth); with ``leaf="zero"`` only at full
expansion.
"""
from __future__ import annotations

import math
import time
from typing import Any, Callable, Optional

import numpy as np
import torch

from .action_selection import choose, ln_action_prior, selection_logits
from .efe import is_terminal, observed_modalities, outcome_branches, propagate
from .evaluators import ExactEFE
from .model import Belief, GenerativeModel
from .search_base import (MEMORY_STOP, SearchConfig, SearchResult, SearchStats, check_outcome_space, check_root,
                          checked_prior, checked_values, expansion_actions, gumbel_noise, search_memory_budget,
                          walker_ranks)
from .tree import INITIAL_NODES, ROOT, UNVISITED, AndOrTree, TreeFull
from .types import Evaluator, HeuristicPrior

__all__ = ["search_sophisticated", "exhaustive_q", "horizon_weights"]


def horizon_weights(delta: float, dmax: int) -> np.ndarray:
    """``h[d] = sum_{j < d_max - d} delta^j`` for ``d = 0 .. d_max`` (``h[d_max] = 0``): the weight of a
    per-step cost repeated from depth ``d`` to the horizon: ``(1 - delta^(d_max - d)) / (1 - delta)`` (``d_max - d``
    at delta = 1), computed in O(d_max) as the running sum of the powers, so the numbers are the former
    O(d_max^2) sums' to the bit (``--delta 0.99999``: d_max = 91,629, once per decision)."""
    out = np.zeros(dmax + 1, dtype=np.float64)
    out[:dmax] = np.cumsum(np.power(float(delta), np.arange(dmax, dtype=np.float64)))[::-1]
    return out


def _all_actions_g1(model: GenerativeModel, evaluator: Evaluator, belief: Belief, depth: torch.Tensor
                    ) -> torch.Tensor:
    """``G1(b, a)`` for every row of ``belief`` and every action: ``[n, U]`` (one evaluator call)."""
    n, U = belief.batch, model.num_actions
    rows = torch.arange(n).repeat_interleave(U)
    acts = torch.arange(U).repeat(n)
    pb = belief.select(rows)
    g = evaluator(model, pb, acts, propagate(model, pb, acts), depth[rows] + 1)
    return checked_values(evaluator, g, n * U).view(n, U)


class _Search:
    """The runtime state of one sophisticated search (the config stays in :class:`SearchConfig`)."""

    def __init__(self, model: GenerativeModel, root: Belief, config: SearchConfig, evaluator: Evaluator,
                 prior: Optional[HeuristicPrior]):
        self.model, self.config, self.evaluator, self.prior = model, config, evaluator, prior
        self.dmax = config.max_depth
        self.h = horizon_weights(config.delta, self.dmax)
        self.n_obs = len(observed_modalities(model))
        budget = min(config.simulations or INITIAL_NODES, INITIAL_NODES)  # it grows with use (issue 24)
        self.tree = AndOrTree.empty(model, 4 * budget + 16, budget + model.num_actions + 1, self.n_obs)
        self.tree.memory_limit = search_memory_budget()
        self.tree.ensure_capacity(1, 0, root)
        self.ln_E = ln_action_prior(model)
        self.floor = 0.0  # the "horizon" leaf rule's per-step cost: min_a G1(b0, a), set at the first expansion
        self.evaluations = 0
        t = self.tree
        t.write_beliefs(torch.tensor([ROOT]), root)
        t.num_nodes = 1
        if prior is not None:
            t.ln_heuristic[ROOT] = checked_prior(prior, model, root)[0]
            t.n_allowed[ROOT] = int((t.ln_heuristic[ROOT] > -math.inf).sum())

    # -- stage 1: selection --------------------------------------------------------------------------
    def select(self, k: int, noise: np.ndarray) -> tuple[np.ndarray, list, list]:
        """Descend ``k`` walkers; returns the nodes where they expand (one per walker) and, per level, the
        nodes and edges they passed (for the visit counts)."""
        t, cfg = self.tree, self.config
        terminal, solved = t.terminal.numpy(), t.solved.numpy()
        n_edges, n_allowed, edge = t.n_edges.numpy(), t.n_allowed.numpy(), t.edge.numpy()
        Q, e_visits, e_solved = t.Q.numpy(), t.e_visits.numpy(), t.e_solved.numpy()
        start, n_child, prob, visits = t.child_start.numpy(), t.n_child.numpy(), t.prob.numpy(), t.visits.numpy()
        lnEh = t.ln_heuristic.numpy()
        cur = np.zeros(k, dtype=np.int64)
        live = np.arange(k)
        at_expand, passed_nodes, passed_edges = [], [], []
        level = 0
        while live.size:
            nodes = cur[live]
            ok = ~(terminal[nodes] | solved[nodes])          # only a solved root can stop a walker here
            live, nodes = live[ok], nodes[ok]
            passed_nodes.append(nodes)
            expandable = n_edges[nodes] < n_allowed[nodes]   # unexpanded actions first
            if cfg.widen:  # progressive widening: at most 1 + widen * sqrt(N(b)) edges, unless all are solved
                ed0 = edge[nodes]
                all_solved = np.where(ed0 != UNVISITED, e_solved[np.maximum(ed0, 0)], True).all(1)
                room = n_edges[nodes] < 1 + np.floor(cfg.widen * np.sqrt(visits[nodes]))
                expandable &= room | all_solved
            at_expand.append(nodes[expandable])
            live, nodes = live[~expandable], nodes[~expandable]
            if not live.size:
                break
            ed = edge[nodes]                                                 # [n, U]
            has = ed != UNVISITED
            eds = np.maximum(ed, 0)
            has &= ~e_solved[eds]                                            # solved edges are exact
            nv = np.where(has, e_visits[eds], 1.0)
            logits = selection_logits(Q[eds], nv, has, lnEh[nodes], kappa=cfg.kappa, gamma=cfg.gamma,
                                      ln_E=self.ln_E)
            e = ed[np.arange(live.size), np.argmax(logits + noise[level, live], axis=1)]
            passed_edges.append(e)
            # the outcome child that most needs visits: largest P(o) / (1 + N) among the unsolved children;
            # walkers meeting at one edge take the first, second, ... of that order
            R = int(n_child[e].max())
            cand = start[e][:, None] + np.arange(R)                          # [n, R]
            valid = np.arange(R) < n_child[e][:, None]
            cand = np.where(valid, cand, 0)
            valid &= ~solved[cand]
            score = np.where(valid, prob[cand] / (1.0 + visits[cand]), -np.inf)
            order = np.argsort(-score, axis=1, kind="stable")
            _, _, rank = walker_ranks(e)
            rank = rank % np.maximum(valid.sum(1), 1)
            cur[live] = cand[np.arange(live.size), order[np.arange(live.size), rank]]
            level += 1
        return np.concatenate(at_expand), passed_nodes, passed_edges

    # -- stages 2 and 3: expansion and evaluation ------------------------------------------------------
    def expand(self, parents_np: np.ndarray, acts_np: np.ndarray, set_floor: bool = False) -> np.ndarray:
        """Create the edges ``(parent, action)``: ``G1`` in one evaluator call, all their outcome children in
        one :func:`outcome_branches` call, and the children's leaf values. Returns the new edge ids.
        ``set_floor`` (the root's expansion): the "horizon" leaf rule's per-step cost is ``min G1`` here."""
        t, cfg, model = self.tree, self.config, self.model
        M = parents_np.size
        parents, acts = torch.from_numpy(parents_np), torch.from_numpy(acts_np)
        pb = t.read_beliefs(parents)
        x = propagate(model, pb, acts)                                       # x' = B(a) b
        cdepth = t.depth[parents] + 1
        g1 = checked_values(self.evaluator, self.evaluator(model, pb, acts, x, cdepth), M)  # eq. (8)-(9)
        self.evaluations += M
        if set_floor:
            self.floor = float(g1.min())
        check_outcome_space(model, x, t.memory_limit)                        # before enumerating
        ob = outcome_branches(model, x, acts, cfg.outcome_threshold)         # P(o | b, a) and eq. (5)
        R = ob.row.numel()
        e0, n0 = t.num_edges, t.num_nodes
        t.ensure_capacity(n0 + R, e0 + M, ob.posterior)  # TreeFull (nothing written): the memory budget
        eids = torch.arange(e0, e0 + M)
        nids = torch.arange(n0, n0 + R)
        es, ns = slice(e0, e0 + M), slice(n0, n0 + R)  # new edges and nodes are contiguous: slice writes
        t.num_edges, t.num_nodes = e0 + M, n0 + R
        t.e_node[es], t.e_action[es], t.G1[es] = parents, acts, g1
        t.n_child[es] = ob.count
        t.child_start[es] = n0 + torch.cumsum(ob.count, 0) - ob.count
        t.dropped[es] = ob.dropped
        t.e_visits[es] = 1.0
        t.edge.numpy()[parents_np, acts_np] = eids.numpy()
        np.add.at(t.n_edges.numpy(), parents_np, 1)
        # the outcome children
        depth = cdepth[ob.row]
        t.parent_edge[ns], t.depth[ns], t.prob[ns] = eids[ob.row], depth, ob.prob
        if self.n_obs:
            t.outcome[ns] = ob.outcome
        t.write_beliefs(ns, ob.posterior)
        if self.prior is not None:
            lp = checked_prior(self.prior, model, ob.posterior)
            t.ln_heuristic[ns] = lp
            t.n_allowed[ns] = (lp > -math.inf).sum(1)
        at_horizon = depth >= self.dmax
        absorbed = is_terminal(model, ob.posterior) & ~at_horizon
        V0 = torch.zeros(R, dtype=torch.float64)
        h = torch.from_numpy(self.h)[depth.clamp_max(self.dmax)]
        if cfg.absorbing == "continue" and bool(absorbed.any()):
            # V(b) = min_a G1(b, a) * sum_{j < d_max - d} delta^j: the same outcomes again to the horizon
            a = absorbed.nonzero().flatten()
            g = _all_actions_g1(model, self.evaluator, ob.posterior.select(a), depth[a])
            self.evaluations += g.numel()
            g = torch.where(t.ln_heuristic[nids[a]] > -math.inf, g, torch.full_like(g, math.inf))
            V0[a] = g.min(1).values * h[a]
        leaf = ~(at_horizon | absorbed)
        if bool(leaf.any()):
            lv = getattr(self.evaluator, "leaf_value", None)
            li = leaf.nonzero().flatten()
            if lv is not None:                                               # a learned V at the leaves
                V0[li] = checked_values(self.evaluator, lv(model, ob.posterior.select(li), depth[li]), li.numel())
            elif cfg.leaf == "horizon":
                V0[li] = self.floor * h[li]
        t.terminal[nids] = ~leaf
        t.solved[nids] = ~leaf
        t.V0[nids] = V0
        t.V[nids] = V0
        return eids.numpy()

    # -- stage 4: backup ---------------------------------------------------------------------------------
    def backup(self, new_edges: np.ndarray) -> None:
        """Recompute ``Q`` of the new edges and ``V`` / ``Q`` of every ancestor, one depth level at a time.

        At each level: ``S(e) = sum_o P(o) V(child)`` over an edge's contiguous children (``np.add.reduceat``),
        ``Q = G1 + delta S``, then ``V(b)`` of the edges' parents from their expanded edges' ``Q``; a node is
        solved when it is fully expanded and all its edges are, an edge when all its children are.
        """
        t, cfg = self.tree, self.config
        e_node, G1, Q = t.e_node.numpy(), t.G1.numpy(), t.Q.numpy()
        start, n_child, e_solved = t.child_start.numpy(), t.n_child.numpy(), t.e_solved.numpy()
        parent_edge, depth, prob = t.parent_edge.numpy(), t.depth.numpy(), t.prob.numpy()
        V, V0, solved, edge = t.V.numpy(), t.V0.numpy(), t.solved.numpy(), t.edge.numpy()
        n_edges, n_allowed = t.n_edges.numpy(), t.n_allowed.numpy()
        delta, gamma = cfg.delta, cfg.gamma
        pending = np.unique(new_edges)
        while pending.size:
            pd = depth[e_node[pending]]
            at = pd == pd.max()                                             # the deepest level first
            edges, pending = pending[at], pending[~at]
            # Q(b, a) = G1 + delta * sum_o P(o | b, a) V(b'_o), over each edge's children
            cnt = n_child[edges]
            offs = np.cumsum(cnt) - cnt
            kids = np.repeat(start[edges] - offs, cnt) + np.arange(cnt.sum())
            Q[edges] = G1[edges] + delta * np.add.reduceat(prob[kids] * V[kids], offs)
            e_solved[edges] = np.logical_and.reduceat(solved[kids], offs)
            # V(b) of the edges' parents from their expanded actions
            nodes = np.unique(e_node[edges])
            ed = edge[nodes]
            has = ed != UNVISITED
            q = np.where(has, Q[np.maximum(ed, 0)], np.inf)
            if cfg.value == "min":
                v = q.min(1)
            else:  # expected: sum_a softmax(-gamma Q)_a Q_a over the expanded actions
                z = np.where(has, -gamma * q, -np.inf)
                w = np.exp(z - z.max(1, keepdims=True))
                w /= w.sum(1, keepdims=True)
                v = (w * np.where(has, q, 0.0)).sum(1)
            V[nodes] = np.where(has.any(1), v, V0[nodes])
            full = n_edges[nodes] >= n_allowed[nodes]
            solved[nodes] = full & np.where(has, e_solved[np.maximum(ed, 0)], True).all(1)
            pe = parent_edge[nodes]
            pending = np.union1d(pending, pe[pe >= 0])

    def visit(self, passed_nodes: list, passed_edges: list) -> None:
        visits, e_visits = self.tree.visits.numpy(), self.tree.e_visits.numpy()
        for nodes in passed_nodes:
            np.add.at(visits, nodes, 1.0)
        for e in passed_edges:
            np.add.at(e_visits, e, 1.0)


def search_sophisticated(model: GenerativeModel, root: Belief, *, config: SearchConfig,
                         generator: torch.Generator, evaluator: Optional[Evaluator] = None,
                         prior: Optional[HeuristicPrior] = None,
                         progress: Optional[Callable[[int], None]] = None,
                         on_iteration: Optional[Callable[[Any], None]] = None) -> SearchResult:
    """The sophisticated search from ``root`` (batch 1): see the module docstring. Called by
    :func:`torchact.search.search` for ``config.search == "sophisticated"``; same arguments and result."""
    check_root(model, root)
    evaluator = evaluator if evaluator is not None else ExactEFE()
    t0 = time.perf_counter()
    s = _Search(model, root, config, evaluator, prior)
    t = s.tree
    U, K, budget = model.num_actions, config.batch, config.simulations
    sims = iters = 0
    stopped = None
    while True:
        if budget is not None and sims >= budget:
            break
        if config.seconds is not None and iters and time.perf_counter() - t0 >= config.seconds:
            break
        if bool(t.solved[ROOT]):  # the whole tree is expanded: q is exact
            break
        k = K if budget is None else min(K, budget - sims)
        noise = gumbel_noise((s.dmax + 2, k, U), generator).numpy()
        if iters == 0:  # the root's every allowed action first (its G1 also sets the "horizon" leaf rule)
            exp_nodes, passed_nodes, passed_edges = np.zeros(1, dtype=np.int64), [np.zeros(1, np.int64)], []
            expand = "all"
        else:
            exp_nodes, passed_nodes, passed_edges = s.select(k, noise)
            expand = config.expand
        iters += 1
        s.visit(passed_nodes, passed_edges)
        if not exp_nodes.size:  # cannot happen while the root is unsolved; never spin
            break
        parents, acts = expansion_actions(exp_nodes, t.edge.numpy(), t.ln_heuristic.numpy(), noise[-1], expand)
        if budget is not None and parents.size > budget - sims:
            parents, acts = parents[: budget - sims], acts[: budget - sims]
        try:
            new_edges = s.expand(parents, acts, set_floor=iters == 1)
        except TreeFull:  # the memory budget: decide with the tree built (nothing of this batch written)
            stopped = MEMORY_STOP
            break
        s.backup(new_edges)
        sims += new_edges.size
        if progress is not None:
            progress(int(new_edges.size))
        if on_iteration is not None:
            on_iteration(t)

    q = t.root_q()
    policy = t.policy(config.root_action, config.gamma)
    if policy.sum() <= 0:
        raise RuntimeError("the search expanded no action of the root (budget too small?)")
    action = choose(policy, q, config.greedy, generator, tol=1e-12)
    n, m = t.num_nodes, t.num_edges
    nc = t.n_child[:m].to(torch.float64)
    stats = SearchStats(simulations=sims, evaluations=s.evaluations, iterations=iters,
                        seconds=time.perf_counter() - t0, tree_nodes=n, max_depth=int(t.depth[:n].max()),
                        root_G=float(t.V[ROOT]), threads=torch.get_num_threads(), tree_edges=m,
                        root_q=[None if math.isnan(x) else x for x in q.tolist()],
                        outcomes_per_edge=float(nc.mean()) if m else 0.0,
                        dropped_mass=float(t.dropped[:m].max()) if m else 0.0, solved=bool(t.solved[ROOT]),
                        stopped=stopped, tree_bytes=t.nbytes)
    return SearchResult(action=action, policy=policy, tree=t, stats=stats, q=q)


def exhaustive_q(model: GenerativeModel, root: Belief, config: SearchConfig, *,
                 evaluator: Optional[Evaluator] = None, prior: Optional[HeuristicPrior] = None) -> torch.Tensor:
    """The exhaustive recursion of the sophisticated search's values, ``Q(b0, a)`` ``[U]`` (NaN for actions
    the prior forbids): a plain depth-first recursion with no tree, one edge at a time.

    ``Q(b, a) = G1(b, a) + delta sum_o P(o | b, a) V(b'_o)``; ``V = min_a Q`` (or the expected form); ``V = 0``
    at ``d_max``; on absorbing beliefs the continuation (or 0 with ``absorbing="terminal"``). The reference
    the tree must equal at full expansion (tests), and the cost it avoids: ``O((U R)^d_max)`` edges.
    """
    evaluator = evaluator if evaluator is not None else ExactEFE()
    dmax, delta, U = config.max_depth, config.delta, model.num_actions
    h = horizon_weights(delta, dmax)

    def allowed(b: Belief) -> torch.Tensor:
        if prior is None:
            return torch.ones(U, dtype=torch.bool)
        return checked_prior(prior, model, b)[0] > -math.inf

    def q_of(b: Belief, d: int) -> torch.Tensor:
        q = torch.full((U,), math.nan, dtype=torch.float64)
        for a in allowed(b).nonzero().flatten().tolist():
            u = torch.tensor([a])
            x = propagate(model, b, u)
            g1 = float(evaluator(model, b, u, x, torch.tensor([d + 1]))[0])
            ob = outcome_branches(model, x, u, config.outcome_threshold)
            ev = sum(float(ob.prob[r]) * value(ob.posterior.select(torch.tensor([r])), d + 1)
                     for r in range(ob.row.numel()))
            q[a] = g1 + delta * ev
        return q

    def value(b: Belief, d: int) -> float:
        if d >= dmax:
            return 0.0
        if bool(is_terminal(model, b)[0]):
            if config.absorbing == "terminal":
                return 0.0
            ok = allowed(b)
            g = _all_actions_g1(model, evaluator, b, torch.tensor([d]))[0]
            return float(g[ok].min()) * float(h[d])
        q = q_of(b, d)
        q = q[~torch.isnan(q)]
        if config.value == "min":
            return float(q.min())
        w = torch.softmax(-config.gamma * q, 0)
        return float((w * q).sum())

    return q_of(root, 0)
