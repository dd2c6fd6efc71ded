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
* **what a partial budget builds** (``anytime``, issue 22): ``"deepening"`` (the default) builds the exact
  tree of depth 1, 2, ...: every allowed action of every node at depth ``D`` is expanded, with all its
  outcomes, before any node at ``D + 1``; when depth ``D + 1`` is complete every value is backed up from the
  cut at ``D + 1`` (:meth:`_Search.backup_all`), so the root's ``q`` is always that of the deepest complete
  tree: with ``leaf="zero"`` the exact ``D``-step plan (:func:`exhaustive_q` at ``d_max = D``), with
  ``"horizon"`` the same plus a constant at the cut (every leaf is at depth ``D``), absorbing beliefs valued
  to the full horizon. ``"bounds"`` (AO* / HSVI style) keeps a lower bound ``L`` (0 at a leaf, or the
  evaluator's ``leaf_lower``) beside the value ``V`` and expands the open leaves of the lower bound's best
  plan (``argmin_a QL`` from the root, every outcome) where ``reach * delta^d * (V0 - L0)`` is largest; it
  stops when that plan is closed, whose value is then exact. ``"best-first"`` is the former rule: ``K``
  walkers descend on ``softmax(kappa ln E - gamma Q + ln E_h)`` (eq. 5, second line) among the unsolved
  edges, unexpanded actions first (``widen``: progressive widening), at an edge to the outcome child with
  the largest ``P(o) / (1 + N)``, and back up incrementally. A node is *solved* when every path below it
  ends at a terminal node; when the root is solved the search stops: its ``q`` is the exhaustive
  recursion's.
* **exact savings** (``merge``): outcome children of one edge whose posteriors are equal (to 12 decimals)
  are one child with the summed probability (a Tiger open: both outcomes leave the uniform belief); under
  deepening, nodes of one depth with equal beliefs share one subtree (``alias``): Tiger has ``2d + 1``
  distinct beliefs at depth ``d``, so the depth-``d`` tree costs ``3 d^2`` edges instead of ``O(4^d)``.
  With ``share_depths`` (the default under deepening, for the ``zero`` and ``horizon`` leaves) a belief met
  again at a deeper depth shares the expanded node's edges too: the tree is a DAG over beliefs and its
  values are backed up per depth (:meth:`_Search.backup_dag`); an expanded belief is expanded wherever it
  recurs, so with the ``horizon`` leaf every path through expanded beliefs runs to ``d_max`` and only
  beliefs never expanded take the leaf (Tiger: ``3 (2d - 1)`` edges solve depth ``d``; 100 edges depth 17).
* **reuse** (``reuse``, :class:`~torchact.search.ActPlanner`): the next decision starts from the last
  tree's child ``(a, o)`` whose belief equals the agent's posterior, with its subtree; leaf values are
  recomputed for the new depths (``G1`` is kept: the evaluator must not read the depth, as ``ExactEFE``).
* **time** (``seconds``): every iteration expands at most ``K`` edges and, with a time budget, at most the
  edges that the last iteration's cost per edge says fit before the deadline; the first at most
  :data:`FIRST_EDGES`; no iteration starts after the deadline.
* **batched**: every iteration's expansions are one ``propagate``, one evaluator call, one outcome/posterior
  call over all new children, and the backup is level-synchronous array work (one step per depth, no
  Python loop over nodes).

The root's action is ``argmin_a Q(b0, a)`` (``greedy``) or sampled from ``softmax(-gamma Q)``. One simulation
is one expanded edge (edges kept by ``reuse`` are not counted). The search is invariant to a constant added to every ``G1`` with ``leaf="horizon"``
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
from .leaf import rollout_values
from .model import Belief, GenerativeModel
from .node_kernel import MERGE_DECIMALS as NODE_KERNEL_DECIMALS, for_model as node_kernel_for, walk_for
from .search_base import (MEMORY_STOP, SearchConfig, SearchResult, SearchStats, check_outcome_space, check_root,
                          checked_prior, checked_values, expansion_actions, gumbel_noise, gumbel_rows,
                          search_memory_budget,
                          walker_ranks)
from .tree import ROOT, UNVISITED, AndOrTree, TreeFull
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


#: widest dense belief (sum of the factors' sizes) for which equal posteriors are merged and equal beliefs
#: shared: the comparison reads every node's dense belief once (RockSample's factorised model: 66 at (7, 8))
MERGE_WIDTH = 4096
#: decimals to which beliefs are rounded before they are compared (equal posteriors, shared beliefs; the node
#: kernel's merge rounds as many)
MERGE_DECIMALS = NODE_KERNEL_DECIMALS
#: the largest entry-wise difference at which a child of the last tree holds the agent's posterior (reuse)
REUSE_TOL = 1e-9


def _dense_rows(model: GenerativeModel, belief: Belief) -> np.ndarray:
    """``[n, sum S_f]`` the beliefs' dense marginals side by side, rounded for comparison (numpy on views: a
    sparse factor's entries summed into its states in entry order, as :meth:`Belief.dense`'s scatter)."""
    cols = []
    for f, (v, i) in enumerate(zip(belief.val, belief.idx)):
        vn = v.numpy()
        if i is None:
            cols.append(vn)
            continue
        d = np.zeros((vn.shape[0], model.sizes[f]), dtype=vn.dtype)
        r, ix = np.arange(vn.shape[0]), i.numpy()
        for j in range(vn.shape[1]):  # entry by entry: a row's entries are distinct within one column
            d[r, ix[:, j]] += vn[:, j]
        cols.append(d)
    return np.round(np.concatenate(cols, 1), MERGE_DECIMALS)


def _first_of_equal(keys: np.ndarray) -> np.ndarray:
    """For each row of ``keys``, the first row equal to it (``[n]``; ``i`` where row ``i`` is the first).
    Each row is compared as one opaque byte string (``np.unique`` of a void view, ~8x ``axis=0``'s speed on a
    node batch, issue 23); ``+ 0.0`` makes ``-0.0`` the bytes of ``0.0``, so equal numbers are equal bytes."""
    k = np.ascontiguousarray(keys + 0.0)
    rows = k.view(np.dtype((np.void, k.dtype.itemsize * k.shape[1]))).reshape(-1)
    _, first, inv = np.unique(rows, return_index=True, return_inverse=True)
    return first[inv.reshape(-1)]


class _Search:
    """The runtime state of one sophisticated search (the config stays in :class:`SearchConfig`).

    The stages, in the order a reader meets them: :meth:`reuse` (the last tree's child as the root),
    :meth:`expand` (new edges and their outcome children, stages 2 and 3), :meth:`backup_all` (every value
    from the leaves up, stage 4), and the three rules that pick what to expand (stage 1):
    :meth:`next_level` (iterative deepening), :meth:`bound_tips` (lower and upper bounds) and
    :meth:`select` with its incremental :meth:`backup` (the former best-first rule).
    """

    def __init__(self, model: GenerativeModel, root: Belief, config: SearchConfig, evaluator: Evaluator,
                 prior: Optional[HeuristicPrior], generator: Optional[torch.Generator] = None):
        self.model, self.config, self.evaluator, self.prior = model, config, evaluator, prior
        self.generator = generator  # the rollout leaves' draws
        self.dmax = config.max_depth
        self.h = horizon_weights(config.delta, self.dmax)
        self.n_obs = len(observed_modalities(model))
        self.ln_E = ln_action_prior(model)
        self.floor = 0.0  # the "horizon" leaf rule's per-step cost: min_a G1(b0, a)
        self.evaluations = 0
        self.leaf_fn = getattr(evaluator, "leaf_value", None)
        self.lower_fn = getattr(evaluator, "leaf_lower", None)
        self.compare = config.merge and sum(model.sizes) <= MERGE_WIDTH
        # the fused node kernel (torchact.node_kernel) for a gated model's expansions under the exact EFE: the
        # exact evaluator, or one whose edges are the exact G1 and says so (`exact_edges`: the learned leaf)
        exact_edges = type(evaluator) is ExactEFE or getattr(evaluator, "exact_edges", False) is True
        self.kernel = node_kernel_for(model) if exact_edges else None
        # best-first's descent and backup in C (torchact.node_kernel.TreeWalk; any model), else numpy
        self.walk = walk_for(model, self.dmax) if config.anytime == "best-first" else None
        # the fused path's children's values in C (NodeKernel.values): a leaf known without an evaluation
        self.kernel_values = (self.kernel is not None and self.leaf_fn is None and config.leaf in ("horizon", "zero")
                              and not (self.lower_fn is not None and config.anytime == "bounds"))
        self.space_memo: dict = {}  # check_outcome_space's bound per belief widths (it reads sizes alone)
        # leaf "zero" under deepening: the tree of depth D is the exact D-step problem (absorbing values too)
        self.d_step = config.anytime == "deepening" and config.leaf == "zero" and self.leaf_fn is None
        # a belief met again deeper shares the expanded node's edges (a DAG, backup_dag): only where the leaf
        # value at any depth is known without a new evaluation (zero, or the horizon rule's floor * h[d])
        self.share = (config.share_depths and config.anytime == "deepening" and self.compare
                      and self.leaf_fn is None and config.leaf in ("zero", "horizon"))
        self.level = 0  # deepening: the deepest complete depth; the next level's nodes to expand
        self.queue = np.zeros(0, dtype=np.int64)
        self.reused, self.rebuilt = 0, None
        self.deepest = 0  # the deepest node's depth (the levels best-first's walkers can pass)
        self.root = root
        budget = min(config.simulations or 64, 64)  # the tree grows by doubling (a large store costs its zeroing)
        self.tree = AndOrTree.empty(model, 4 * budget + 16, budget + model.num_actions + 1, self.n_obs)
        self.tree.memory_limit = search_memory_budget()  # each growth is checked against it (issue 24)
        self.tree.ensure_capacity(1, 0, root)
        t = self.tree
        t.write_beliefs(torch.tensor([ROOT]), root)
        t.num_nodes = 1
        if prior is not None:
            t.ln_heuristic[ROOT] = checked_prior(prior, model, root)[0]
            t.n_allowed[ROOT] = int((t.ln_heuristic[ROOT] > -math.inf).sum())
        self.root_g1 = None  # G1(b0, a) of the allowed actions, when the "horizon" leaf needs it before expansion
        if config.leaf == "horizon" and self.leaf_fn is None:  # min_a G1(b0, a) over the allowed actions
            acts = (t.ln_heuristic[ROOT] > -math.inf).nonzero().flatten()
            pb = root.select(torch.zeros(acts.numel(), dtype=torch.long))
            g = checked_values(evaluator, evaluator(model, pb, acts, propagate(model, pb, acts),
                                                    torch.ones(acts.numel(), dtype=torch.long)), acts.numel())
            self.evaluations += acts.numel()
            self.root_g1 = torch.full((model.num_actions,), math.nan, dtype=torch.float64)
            self.root_g1[acts] = g
            self.floor = float(g.min())

    # -- the last decision's tree ---------------------------------------------------------------------------
    def reuse(self, previous: tuple[AndOrTree, int]) -> None:
        """Make the child ``(a, o)`` of the last tree the root: the child of edge ``(root, a)`` whose belief
        equals this decision's root belief (the agent's posterior) to :data:`REUSE_TOL`; none: rebuild
        (``self.rebuilt``). The kept subtree's leaf values are recomputed for their new depths."""
        old, action = previous
        self.rebuilt = True
        e = int(old.edge[ROOT, action]) if 0 <= action < old.edge.shape[1] else UNVISITED
        if e == UNVISITED:
            return
        kids = torch.arange(int(old.child_start[e]), int(old.child_start[e] + old.n_child[e]))
        want = torch.cat(self.root.dense(self.model.sizes), 1)
        got = torch.cat(old.read_beliefs(kids).dense(self.model.sizes), 1)
        match = ((got - want).abs().max(1).values <= REUSE_TOL).nonzero().flatten()
        if not match.numel():
            return
        self.rebuilt = False
        c = int(kids[match[0]])
        if int(old.alias[c]) >= 0:
            c = int(old.alias[c])
        if int(old.n_edges[c]) == 0:  # nothing below it to keep
            return
        t, self.reused = old.subtree(c)
        t.memory_limit = self.tree.memory_limit
        t.write_beliefs(torch.tensor([ROOT]), self.root)
        self.tree = t
        n, m = t.num_nodes, t.num_edges
        self.deepest = int(t.depth[:n].max())
        absorbed = ~torch.isnan(t.rate[:n])
        t.terminal[:n] = absorbed | (t.depth[:n] >= self.dmax)
        t.solved[:n] = t.terminal[:n]
        leaf = (~t.terminal[:n]).nonzero().flatten()
        V0, L0 = self.leaf_values(t.read_beliefs(leaf), t.depth[leaf])
        t.V0[leaf], t.L0[leaf] = V0, L0
        t.e_visits[:m] = 1.0
        t.visits[:n] = 0.0
        open_ = (t.depth[:n] < self.dmax) & ~t.terminal[:n] & (t.n_edges[:n] < t.n_allowed[:n])
        open_ &= t.alias[:n] < 0
        deepest = int(t.depth[:n][open_].min()) if bool(open_.any()) else self.dmax
        self.level = deepest  # every node above this depth is expanded
        self.backup_all(self.level if self.config.anytime == "deepening" else self.dmax)

    # -- stages 2 and 3: expansion and evaluation ------------------------------------------------------
    def leaf_values(self, belief: Belief, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A leaf's value (the ``leaf`` rule or the evaluator's ``leaf_value``) and its lower bound (0, or the
        evaluator's ``leaf_lower``, at most the value), ``[n]`` each, in one call of each."""
        n = depth.numel()
        V0 = torch.zeros(n, dtype=torch.float64)
        if not n:
            return V0, V0.clone()
        if self.leaf_fn is not None:                                        # a learned or rollout value
            V0 = checked_values(self.evaluator, self.leaf_fn(self.model, belief, depth), n)
        elif self.config.leaf == "horizon":
            V0 = torch.from_numpy(self.floor * self.h[np.minimum(depth.numpy(), self.dmax)])
        elif self.config.leaf == "rollout":                                 # torchact.leaf, one batched call
            cfg = self.config
            V0, n_eval = rollout_values(self.model, self.evaluator, self.prior, belief, depth, dmax=self.dmax,
                                        delta=cfg.delta, rollout_depth=cfg.rollout_depth, rollout=cfg.rollout,
                                        generator=self.generator, threshold=cfg.outcome_threshold)
            self.evaluations += n_eval
        if self.lower_fn is not None and self.config.anytime == "bounds":
            L0 = checked_values(self.evaluator, self.lower_fn(self.model, belief, depth), n)
            return V0, torch.minimum(L0, V0)
        return V0, torch.from_numpy(np.minimum(0.0, V0.numpy()))

    def expand(self, parents_np: np.ndarray, acts_np: np.ndarray) -> np.ndarray:
        """Create the edges ``(parent, action)``: ``G1`` in one evaluator call, all their outcome children in
        one :func:`outcome_branches` call (children with equal posteriors merged, ``merge``), and the
        children's leaf values. Returns the new edge ids."""
        t, cfg, model = self.tree, self.config, self.model
        M = parents_np.size
        if self.kernel is not None and t.outcome.shape[1] == self.kernel.n_obs:
            # one C call: x' = B(a) b, G1 (eq. 8-9), the outcome branches (eq. 5), the merge; None: numpy
            C = self.kernel.run_stored(t.belief_val, t.belief_idx, parents_np, acts_np, cfg.outcome_threshold,
                                       merge=self.compare)
            if C is not None:
                return self.expand_fused(parents_np, acts_np, C)
        parents, acts = torch.from_numpy(parents_np), torch.from_numpy(acts_np)
        cdepth = t.depth[parents] + 1
        pb = t.read_beliefs(parents)
        x = propagate(model, pb, acts)                                       # x' = B(a) b
        if self.root_g1 is not None and not parents_np.any():  # the root's: scored already (the floor)
            g1 = self.root_g1[acts]
        else:
            g1 = checked_values(self.evaluator, self.evaluator(model, pb, acts, x, cdepth), M)  # eq. (8)-(9)
            self.evaluations += M
        check_outcome_space(model, x, t.memory_limit, self.space_memo)       # before enumerating
        ob = outcome_branches(model, x, acts, cfg.outcome_threshold)         # P(o | b, a) and eq. (5)
        row, prob, outcome, post, count = self.merged(ob, M)
        R = row.numel()
        e0, n0 = t.num_edges, t.num_nodes
        t.ensure_capacity(n0 + R, e0 + M, post)  # TreeFull (nothing written): the memory budget
        eids = np.arange(e0, e0 + M)
        es, ns = slice(e0, e0 + M), slice(n0, n0 + R)  # new edges and nodes are contiguous: slice writes
        t.num_edges, t.num_nodes = e0 + M, n0 + R
        # the tree's fields written through numpy views (issue 23: each torch index write cost microseconds)
        g1n, cnt, row_n, prob_n = g1.numpy(), count.numpy(), row.numpy(), prob.numpy()
        t.e_node.numpy()[es], t.e_action.numpy()[es], t.G1.numpy()[es] = parents_np, acts_np, g1n
        t.n_child.numpy()[es] = cnt
        offs = np.cumsum(cnt) - cnt
        t.child_start.numpy()[es] = n0 + offs
        t.dropped.numpy()[es] = ob.dropped.numpy()
        t.e_visits.numpy()[es] = 1.0
        t.edge.numpy()[parents_np, acts_np] = eids
        np.add.at(t.n_edges.numpy(), parents_np, 1)
        # the outcome children
        depth = cdepth.numpy()[row_n]
        if depth.size:
            self.deepest = max(self.deepest, int(depth.max()))
        t.parent_edge.numpy()[ns], t.depth.numpy()[ns], t.prob.numpy()[ns] = eids[row_n], depth, prob_n
        if self.n_obs:
            t.outcome.numpy()[ns] = outcome.numpy()
        t.write_beliefs(ns, post)
        if self.prior is not None:
            lp = checked_prior(self.prior, model, post)
            t.ln_heuristic[ns] = lp
            t.n_allowed[ns] = (lp > -math.inf).sum(1)
        self.edge_values(n0, R, post, depth, es, g1n, prob_n, offs)
        return eids

    def expand_fused(self, parents_np: np.ndarray, acts_np: np.ndarray, R: int) -> np.ndarray:
        """:meth:`expand` after the node kernel's call (``R`` children in its buffers): the root's ``G1`` and
        the checks as there, the tree grown, then the kernel writes the edges, children and their beliefs into
        it (``NodeKernel.commit``: the same values as the numpy writes) and the children's values follow."""
        t, cfg, model, kern = self.tree, self.config, self.model, self.kernel
        M = parents_np.size
        g1n = kern.g1(M)
        if self.root_g1 is not None and not parents_np.any():  # the root's: scored already (the floor)
            g1n[:] = self.root_g1.numpy()[acts_np]
        else:
            checked_values(self.evaluator, torch.from_numpy(g1n), M)
            self.evaluations += M
        check_outcome_space(model, kern.predicted(M), t.memory_limit, self.space_memo)
        e0, n0 = t.num_edges, t.num_nodes
        t.ensure_capacity(n0 + R, e0 + M)  # TreeFull (nothing written); the kernel's gate is one entry wide
        kern.commit(t, M, R, e0, n0)
        t.num_edges, t.num_nodes = e0 + M, n0 + R
        es, ns = slice(e0, e0 + M), slice(n0, n0 + R)
        depth, prob_n = t.depth.numpy()[ns], t.prob.numpy()[ns]
        if R:
            self.deepest = max(self.deepest, int(depth.max()))
        post = None
        if self.prior is not None:
            post = t.stored_beliefs(ns)
            lp = checked_prior(self.prior, model, post)
            t.ln_heuristic[ns] = lp
            t.n_allowed[ns] = (lp > -math.inf).sum(1)
        if self.kernel_values:
            a = kern.values(t, M, R, e0, n0, self.h, self.floor, cfg.leaf == "horizon", cfg.delta, cfg.absorbing)
            if a is not None:
                if a.size:  # absorbing "continue": min_a G1(b, a) repeated to the horizon, as child_values
                    self.absorbed_values(n0, a, t.stored_beliefs(ns) if post is None else post, depth)
                    kern.edges(t, M, e0, cfg.delta)
                return np.arange(e0, e0 + M)
        if post is None:
            post = t.stored_beliefs(ns)
        cnt = t.n_child.numpy()[es]
        self.edge_values(n0, R, post, depth, es, g1n, prob_n, np.cumsum(cnt) - cnt)
        return np.arange(e0, e0 + M)

    def edge_values(self, n0: int, R: int, post: Belief, depth: np.ndarray, es: slice, g1n: np.ndarray,
                    prob_n: np.ndarray, offs: np.ndarray) -> None:
        """The new children's values (:meth:`child_values`) and the new edges' ``Q``, ``QL`` and ``e_solved`` from
        them (``backup_all`` / ``backup`` revise them)."""
        t = self.tree
        V0, L0, leaf = self.child_values(n0, R, post, depth)
        t.Q.numpy()[es] = g1n + self.config.delta * np.add.reduceat(prob_n * V0, offs)
        t.QL.numpy()[es] = g1n + self.config.delta * np.add.reduceat(prob_n * L0, offs)
        t.e_solved.numpy()[es] = np.logical_and.reduceat(~leaf, offs)

    def merged(self, ob, M: int) -> tuple:
        """``(row, prob, outcome, posterior, count)`` of :func:`outcome_branches`' children, those of one edge
        with equal posteriors merged into the first (probabilities summed) when ``merge`` is on."""
        row, prob, outcome, post, count = ob.row, ob.prob, ob.outcome, ob.posterior, ob.count
        if self.compare and row.numel() > M:
            keys = np.concatenate([row.numpy()[:, None].astype(np.float64), _dense_rows(self.model, post)], 1)
            first = torch.from_numpy(_first_of_equal(keys))
            keep = (first == torch.arange(row.numel())).nonzero().flatten()
            if keep.numel() < row.numel():
                prob = torch.zeros(row.numel(), dtype=torch.float64).index_add_(0, first, prob)[keep]
                row, outcome, post = row[keep], outcome[keep], post.select(keep)
                count = torch.bincount(row, minlength=M)
        return row, prob, outcome, post, count

    def child_values(self, n0: int, R: int, post: Belief, depth: np.ndarray) -> tuple:
        """The new children's (nodes ``n0 .. n0 + R - 1``, at ``depth``) values ``V0`` and lower bounds ``L0``
        (stored, with ``terminal`` / ``solved`` and the absorbing ``rate``; numpy ``[R]``) and which are leaves
        to expand: 0 at the horizon; on absorbing beliefs ``min_a G1(b, a) * sum_{j < d_max - d} delta^j``
        (``"continue"``: the same outcomes again to the horizon) or 0 (``"terminal"``); else :meth:`leaf_values`."""
        t, model = self.tree, self.model
        ns = slice(n0, n0 + R)
        at_horizon = depth >= self.dmax
        absorbed = is_terminal(model, post).numpy() & ~at_horizon
        V0 = np.zeros(R, dtype=np.float64)
        L0 = np.zeros(R, dtype=np.float64)
        rate = t.rate.numpy()
        if self.config.absorbing == "continue" and absorbed.any():
            a = np.flatnonzero(absorbed)
            V0[a] = L0[a] = self.absorbed_values(n0, a, post, depth)
        elif absorbed.any():
            rate[n0 + np.flatnonzero(absorbed)] = 0.0
        leaf = ~(at_horizon | absorbed)
        if leaf.any():
            li = np.flatnonzero(leaf)
            v, lo = self.leaf_values(post if li.size == R else post.select(torch.from_numpy(li)),
                                     torch.from_numpy(depth[li]))
            V0[li], L0[li] = v.numpy(), lo.numpy()
        t.terminal.numpy()[ns] = ~leaf
        t.solved.numpy()[ns] = ~leaf
        t.V0.numpy()[ns], t.V.numpy()[ns], t.L0.numpy()[ns], t.L.numpy()[ns] = V0, V0, L0, L0
        return V0, L0, leaf

    def absorbed_values(self, n0: int, a: np.ndarray, post: Belief, depth: np.ndarray) -> np.ndarray:
        """``absorbing="continue"``: the children ``n0 + a`` (on absorbing beliefs, ``post`` the new children's)
        get ``rate = min_a G1(b, a)`` over their allowed actions and the value ``rate * h[d]`` (``V0``, ``V``,
        ``L0``, ``L`` written; returned)."""
        t = self.tree
        g = _all_actions_g1(self.model, self.evaluator, post.select(torch.from_numpy(a)), torch.from_numpy(depth[a]))
        self.evaluations += g.numel()
        g = np.where(t.ln_heuristic.numpy()[n0 + a] > -math.inf, g.numpy(), math.inf)
        t.rate.numpy()[n0 + a] = g.min(1)
        v = g.min(1) * self.h[np.minimum(depth[a], self.dmax)]
        for f in (t.V0, t.V, t.L0, t.L):
            f.numpy()[n0 + a] = v
        return v

    def expand_nodes(self, nodes: np.ndarray, cap: int) -> np.ndarray:
        """Every unexpanded allowed action of ``nodes`` (in the heuristic prior's order), at most ``cap`` of
        them: :meth:`expand`. Returns the new edge ids."""
        t = self.tree
        parents, acts = expansion_actions(nodes, t.edge.numpy(), t.ln_heuristic.numpy(), None, "all")
        return self.expand(parents[:cap], acts[:cap]) if parents.size else parents

    # -- stage 4: backup -------------------------------------------------------------------------------------
    def backup_all(self, D: int) -> None:
        """Every value from the leaves up on the tree cut at depth ``D``: :meth:`backup_tree`, or
        :meth:`backup_dag` when beliefs are shared across depths (``share_depths``)."""
        (self.backup_dag if self.share else self.backup_tree)(D)

    def backup_dag(self, D: int) -> None:
        """Stage 4 on the belief DAG (``share_depths``): a node's value depends on its depth ``j`` (the steps
        left), so the values ``V_j`` of every node are computed for ``j = J .. 0`` (``J = D`` with the ``zero``
        leaf: the exact depth-``D`` tree; else ``d_max``), one array pass per ``j`` over the expanded nodes'
        edges. A node *expanded* here is one above the cut (depth ``< D``, complete levels only), not an
        alias; it is expanded at every depth at which it is met (an alias reads its target). At depth ``j``:
        ``V_J = 0``; absorbing beliefs ``rate * h[j]``; expanded nodes ``min_a [G1 + delta sum_o P(o)
        V_{j+1}(child)]`` (or the expected form); every other node the leaf rule at ``j`` (0, or ``floor *
        h[j]``). Each node and edge then keeps the value at its own depth (``V``, ``Q``, ``solved``)."""
        t, cfg = self.tree, self.config
        n, m = t.num_nodes, t.num_edges
        D = min(D, self.dmax)
        J = D if self.d_step else self.dmax
        hw = horizon_weights(cfg.delta, J)
        depth, rate, alias = t.depth.numpy()[:n], t.rate.numpy()[:n], t.alias.numpy()[:n]
        start, n_child, prob, edge = t.child_start.numpy(), t.n_child.numpy(), t.prob.numpy(), t.edge.numpy()
        n_edges, n_allowed, e_node = t.n_edges.numpy()[:n], t.n_allowed.numpy()[:n], t.e_node.numpy()[:m]
        G1 = t.G1.numpy()[:m]
        rep = np.where(alias >= 0, alias, np.arange(n))
        absorbed = ~np.isnan(rate)
        expanded = (alias < 0) & (n_edges > 0) & (depth < D)
        X = np.nonzero(expanded)[0]
        E = np.nonzero(expanded[e_node])[0]                                  # their edges
        cnt = n_child[E]
        offs = np.cumsum(cnt) - cnt
        kids = rep[np.repeat(start[E] - offs, cnt) + np.arange(cnt.sum())]
        pk = prob[np.repeat(start[E] - offs, cnt) + np.arange(cnt.sum())]
        ed = edge[X]                                                         # [nX, U]
        has = ed != UNVISITED
        slot = np.full(max(m, 1), -1, dtype=np.int64)
        slot[E] = np.arange(E.size)
        es = slot[np.maximum(ed, 0)]
        full = n_edges[X] >= n_allowed[X]
        floor = 0.0 if self.d_step else self.floor
        dc = np.minimum(depth, J)
        V_own = np.where(absorbed, np.nan_to_num(rate) * hw[dc], t.V0.numpy()[:n])
        S_own = absorbed | (depth >= self.dmax)
        Q_own, QS_own = t.Q.numpy()[:m].copy(), t.e_solved.numpy()[:m].copy()
        e_depth = depth[e_node[E]]
        Vn, Sn = np.zeros(n), np.full(n, J >= self.dmax)                     # V_J, solved at J
        at = depth == J
        V_own[at & ~absorbed], S_own[at] = 0.0, Sn[at]
        for j in range(J - 1, -1, -1):
            Vj = np.where(absorbed, np.nan_to_num(rate) * hw[j], floor * hw[j])
            Sj = absorbed.copy()
            if E.size:
                q = G1[E] + cfg.delta * np.add.reduceat(pk * Vn[kids], offs)
                qs = np.logical_and.reduceat(Sn[kids], offs)
                qq = np.where(has, q[np.maximum(es, 0)], np.inf)
                if cfg.value == "min":
                    v = qq.min(1)
                else:  # expected: sum_a softmax(-gamma Q)_a Q_a over the expanded actions
                    z = np.where(has, -cfg.gamma * qq, -np.inf)
                    w = np.exp(z - z.max(1, keepdims=True))
                    w /= w.sum(1, keepdims=True)
                    v = (w * np.where(has, qq, 0.0)).sum(1)
                Vj[X] = v
                Sj[X] = full & np.where(has, qs[np.maximum(es, 0)], True).all(1)
                here = e_depth == j
                Q_own[E[here]], QS_own[E[here]] = q[here], qs[here]
            at = depth == j
            V_own[at], S_own[at] = Vj[rep[at]], Sj[rep[at]]
            Vn, Sn = Vj, Sj
        t.V.numpy()[:n], t.solved.numpy()[:n] = V_own, S_own
        t.L.numpy()[:n] = V_own
        t.Q.numpy()[:m], t.QL.numpy()[:m], t.e_solved.numpy()[:m] = Q_own, Q_own, QS_own

    def backup_tree(self, D: int) -> None:
        """Every value from the leaves up, one depth level at a time, on the tree cut at depth ``D`` (nodes at
        ``D`` count as leaves, whether expanded or not): ``Q = G1 + delta sum_o P(o) V(child)`` per edge
        (``np.add.reduceat`` over its contiguous children), ``V(b) = min_a Q`` (or the expected form), the
        same for the lower bounds ``QL`` / ``L``, and the solved flags; an alias takes its target's values."""
        t, cfg = self.tree, self.config
        n, m = t.num_nodes, t.num_edges
        D = min(D, self.dmax)
        depth, rate, alias = t.depth.numpy()[:n], t.rate.numpy()[:n], t.alias.numpy()[:n]
        V, L, solved = t.V.numpy(), t.L.numpy(), t.solved.numpy()
        Q, QL, G1, e_solved = t.Q.numpy(), t.QL.numpy(), t.G1.numpy(), t.e_solved.numpy()
        start, n_child, prob, edge = t.child_start.numpy(), t.n_child.numpy(), t.prob.numpy(), t.edge.numpy()
        n_edges, n_allowed = t.n_edges.numpy(), t.n_allowed.numpy()
        hw = horizon_weights(cfg.delta, D) if self.d_step else self.h
        absorbed = ~np.isnan(rate)
        dc = np.minimum(depth, D)
        V[:n] = np.where(absorbed, np.nan_to_num(rate) * hw[dc], t.V0.numpy()[:n])
        L[:n] = np.where(absorbed, V[:n], t.L0.numpy()[:n])
        solved[:n] = absorbed | (depth >= self.dmax)
        ali = np.nonzero(alias >= 0)[0]
        e_depth = depth[t.e_node.numpy()[:m]]
        e_order = np.argsort(e_depth, kind="stable")
        e_bounds = np.searchsorted(e_depth[e_order], np.arange(D + 1))
        inner = (n_edges[:n] > 0) & (alias < 0)
        n_order = np.argsort(depth, kind="stable")
        n_bounds = np.searchsorted(depth[n_order], np.arange(D + 1))
        for d in range(D, -1, -1):
            if d < D:
                edges = e_order[e_bounds[d]: e_bounds[d + 1]]
                if edges.size:
                    cnt = n_child[edges]
                    offs = np.cumsum(cnt) - cnt
                    kids = np.repeat(start[edges] - offs, cnt) + np.arange(cnt.sum())
                    Q[edges] = G1[edges] + cfg.delta * np.add.reduceat(prob[kids] * V[kids], offs)
                    QL[edges] = G1[edges] + cfg.delta * np.add.reduceat(prob[kids] * L[kids], offs)
                    e_solved[edges] = np.logical_and.reduceat(solved[kids], offs)
                at = n_order[n_bounds[d]: n_bounds[d + 1]] if d < D else np.zeros(0, dtype=np.int64)
                nodes = at[inner[at]]
                if nodes.size:
                    ed = edge[nodes]
                    has = ed != UNVISITED
                    eds = np.maximum(ed, 0)
                    q = np.where(has, Q[eds], np.inf)
                    if cfg.value == "min":
                        V[nodes] = q.min(1)
                    else:  # expected: sum_a softmax(-gamma Q)_a Q_a over the expanded actions
                        z = np.where(has, -cfg.gamma * q, -np.inf)
                        w = np.exp(z - z.max(1, keepdims=True))
                        w /= w.sum(1, keepdims=True)
                        V[nodes] = (w * np.where(has, q, 0.0)).sum(1)
                    full = n_edges[nodes] >= n_allowed[nodes]
                    lo = np.where(has, QL[eds], np.inf).min(1)
                    L[nodes] = np.where(full, lo, np.minimum(lo, t.L0.numpy()[nodes]))
                    solved[nodes] = full & np.where(has, e_solved[eds], True).all(1)
            if ali.size:
                a = ali[depth[ali] == d]
                V[a], L[a], solved[a] = V[alias[a]], L[alias[a]], solved[alias[a]]

    # -- stage 1 under iterative deepening ------------------------------------------------------------------
    def next_level(self) -> bool:
        """Start the next depth: its open nodes (not terminal, not expanded) become the queue, nodes with a
        belief equal to another's at that depth share its subtree (``merge``). False when no node is open
        (every path ends above: the tree is complete to the horizon)."""
        t = self.tree
        n = t.num_nodes
        while self.level < self.dmax:
            d = self.level
            depth, terminal, alias = t.depth.numpy()[:n], t.terminal.numpy()[:n], t.alias.numpy()[:n]
            cand = np.nonzero((depth == d) & ~terminal & (alias < 0))[0]
            # share_depths: the expanded beliefs above this depth are compared too (first, so they are the targets)
            prev = np.nonzero((depth < d) & ~terminal & (alias < 0) & (t.n_edges.numpy()[:n] > 0))[0] \
                if self.share and cand.size else np.zeros(0, dtype=np.int64)
            if self.compare and cand.size + prev.size > 1:
                ne = t.n_edges.numpy()[cand]
                o = np.argsort(ne == 0, kind="stable")                        # expanded nodes first
                cand, ne = cand[o], ne[o]
                pool = np.concatenate([prev, cand])
                first = _first_of_equal(_dense_rows(self.model, t.read_beliefs(torch.from_numpy(pool))))[prev.size:]
                dup = (first != np.arange(prev.size, pool.size)) & (ne == 0)
                t.alias.numpy()[cand[dup]] = pool[first[dup]]
                cand = np.sort(cand[~dup])
            cand = cand[t.n_edges.numpy()[cand] < t.n_allowed.numpy()[cand]]
            if cand.size:
                self.queue = cand
                return True
            self.level += 1   # nothing to expand at this depth: the tree one deeper is complete already
            self.backup_all(self.level)
        return False

    def deepen(self, k: int, cap: int) -> np.ndarray:
        """Expand up to ``cap`` edges of the first ``k`` queued nodes; when the queue empties, the tree one
        level deeper is complete: back it up. Returns the new edge ids."""
        t = self.tree
        new = self.expand_nodes(self.queue[:k], cap)
        q = self.queue
        self.queue = q[t.n_edges.numpy()[q] < t.n_allowed.numpy()[q]]
        if not self.queue.size:
            self.level += 1
            self.backup_all(self.level)
        return new

    # -- stage 1 under bounds (AO* / HSVI style) ------------------------------------------------------------
    def bound_tips(self, k: int) -> np.ndarray:
        """The ``k`` open leaves (not fully expanded) of the lower bound's best plan (``argmin_a QL``, ties by ``Q``, at every
        node from the root; all outcomes of its edges) with the largest ``reach * delta^d * (V - L)``,
        ``reach`` the product of ``P(o)`` from the root. Empty when the best plan has no open leaf."""
        t = self.tree
        n = t.num_nodes
        depth, edge, QL, Q = t.depth.numpy()[:n], t.edge.numpy(), t.QL.numpy(), t.Q.numpy()
        start, n_child, prob, solved = t.child_start.numpy(), t.n_child.numpy(), t.prob.numpy(), t.solved.numpy()
        n_edges = t.n_edges.numpy()[:n]
        full = n_edges >= t.n_allowed.numpy()[:n]  # a node cut short by the budget is a tip again
        reach = np.zeros(n)
        reach[ROOT] = 1.0
        order = np.argsort(depth, kind="stable")
        bounds = np.searchsorted(depth[order], np.arange(int(depth.max()) + 2))
        for d in range(int(depth.max()) + 1):
            at = order[bounds[d]: bounds[d + 1]]
            nodes = at[(reach[at] > 0) & full[at] & ~solved[at]]
            if not nodes.size:
                continue
            ed = edge[nodes]
            has = ed != UNVISITED
            eds = np.maximum(ed, 0)
            key = np.where(has, QL[eds], np.inf)
            tie = key <= key.min(1, keepdims=True) + 1e-12
            best = ed[np.arange(nodes.size), np.argmin(np.where(tie & has, Q[eds], np.inf), 1)]
            cnt = n_child[best]
            offs = np.cumsum(cnt) - cnt
            kids = np.repeat(start[best] - offs, cnt) + np.arange(cnt.sum())
            reach[kids] = np.repeat(reach[nodes], cnt) * prob[kids]
        tips = np.nonzero((reach > 0) & ~full & ~t.terminal.numpy()[:n])[0]
        gap = t.V0.numpy()[tips] - t.L0.numpy()[tips]
        score = reach[tips] * self.config.delta ** depth[tips] * (gap + 1e-9)
        return tips[np.argsort(-score, kind="stable")[:k]]

    # -- stage 1 under best-first (the former rule) ----------------------------------------------------------
    def descend(self, noise) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One best-first iteration's stage 1: the ``noise.shape[1]`` walkers' descent (:meth:`select`), their
        visits (:meth:`visit`) and the new edges' actions (:func:`expansion_actions`): ``(exp_nodes, parents,
        actions)``; ``noise`` numpy ``[d_max + 2, k, U]``, or for the C call :func:`gumbel_rows`' tensor. In one C call where the kernel is built (``expand="one"``; the same numbers), else numpy."""
        t, cfg = self.tree, self.config
        if self.walk is not None and cfg.expand == "one":
            return self.walk.descend(t, noise, self.ln_E, cfg.kappa, cfg.gamma, cfg.widen)
        exp_nodes, passed_nodes, passed_edges = self.select(noise.shape[1], noise)
        self.visit(passed_nodes, passed_edges)
        if not exp_nodes.size:
            return exp_nodes, exp_nodes, exp_nodes
        parents, acts = expansion_actions(exp_nodes, t.edge.numpy(), t.ln_heuristic.numpy(), noise[-1], cfg.expand)
        return exp_nodes, parents, acts

    def select(self, k: int, noise: np.ndarray) -> tuple[np.ndarray, list, list]:
        """Descend ``k`` walkers on ``softmax(kappa ln E - gamma Q + ln E_h)``; returns the nodes where they
        expand (one per walker) and, per level, the nodes and edges they passed (for the visit counts)."""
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

    def backup(self, new_edges: np.ndarray) -> None:
        """Best-first's incremental stage 4: recompute ``Q`` of the new edges and ``V`` / ``Q`` of every
        ancestor, one depth level at a time (the deepest first): ``Q = G1 + delta S`` with ``S(e) = sum_o P(o)
        V(child)`` over the edge's contiguous children, then ``V(b)`` of the edges' parents; a node is solved
        when it is fully expanded and all its edges are, an edge when all its children are."""
        t, cfg = self.tree, self.config
        if self.walk is not None and cfg.value == "min":  # the same numbers in one C call
            self.walk.backup(t, new_edges, cfg.delta)
            return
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
            cnt = n_child[edges]
            offs = np.cumsum(cnt) - cnt
            kids = np.repeat(start[edges] - offs, cnt) + np.arange(cnt.sum())
            Q[edges] = G1[edges] + delta * np.add.reduceat(prob[kids] * V[kids], offs)
            e_solved[edges] = np.logical_and.reduceat(solved[kids], offs)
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


#: the clock of the time budget (a module attribute, so that a test can drive it by the work done)
_now = time.perf_counter

#: with a time budget, the first iteration expands at most this many edges (a probe of the cost per edge)
FIRST_EDGES = 4


class _Clock:
    """The time budget of one decision: ``cap()`` is how many edges the next iteration may expand so that it
    ends by the deadline, from the last iteration's seconds per edge (the first iteration
    expands at most :data:`FIRST_EDGES`); ``last_check`` the time of the last check that let one start."""

    def __init__(self, seconds: Optional[float], t0: float):
        self.seconds, self.t0 = seconds, t0
        self.per_edge = 0.0
        self.last_check = 0.0

    def cap(self) -> Optional[int]:
        """``None`` without a time budget, else the edges that fit (0: stop)."""
        if self.seconds is None:
            return None
        now = _now() - self.t0
        left = self.seconds - now
        if left <= 0:
            return 0
        self.last_check = now
        return max(1, int(0.9 * left / self.per_edge)) if self.per_edge > 0 else FIRST_EDGES

    def spent(self, started: float, edges: int) -> None:
        if edges:
            self.per_edge = (_now() - started) / edges


def search_sophisticated(model: GenerativeModel, root: Belief, *, config: SearchConfig,
                         generator: torch.Generator, evaluator: Optional[Evaluator] = None,
                         prior: Optional[HeuristicPrior] = None,
                         progress: Optional[Callable[[int], None]] = None,
                         on_iteration: Optional[Callable[[Any], None]] = None,
                         previous: Optional[tuple[AndOrTree, int]] = None) -> SearchResult:
    """The sophisticated search from ``root`` (batch 1): see the module docstring. Called by
    :func:`torchact.search.search` for ``config.search == "sophisticated"``; same arguments and result.
    ``previous``: the last decision's tree and action, to start from its child that holds ``root``."""
    check_root(model, root)
    evaluator = evaluator if evaluator is not None else ExactEFE()
    t0 = _now()
    clock = _Clock(config.seconds, t0)
    s = _Search(model, root, config, evaluator, prior, generator)
    if previous is not None:
        s.reuse(previous)
    t = s.tree
    U, K, budget, rule = model.num_actions, config.batch, config.simulations, config.anytime
    sims = iters = 0
    stopped = None
    while True:
        left = None if budget is None else budget - sims
        if left is not None and left <= 0:
            break
        if bool(t.solved[ROOT]):  # the whole tree is expanded: q is exact
            break
        cap = clock.cap() if t.n_edges[ROOT] else FIRST_EDGES  # the root gets an edge whatever the clock says
        if cap == 0:
            break
        cap = min(c for c in (cap, left, K) if c is not None)  # K new edges per iteration, as K walkers
        started = _now()
        try:
            if rule == "deepening":
                if not s.queue.size and not s.next_level():  # complete to the horizon
                    s.backup_all(s.dmax)
                    break
                new_edges = s.deepen(K, cap)
            elif t.n_edges[ROOT] < t.n_allowed[ROOT]:  # the root's every allowed action first
                new_edges = s.expand_nodes(np.zeros(1, dtype=np.int64), cap)
                s.backup_all(s.dmax) if rule == "bounds" else s.backup(new_edges)
            elif rule == "bounds":
                tips = s.bound_tips(K)
                if not tips.size:  # the lower bound's best plan is closed: its value is exact
                    break
                new_edges = s.expand_nodes(tips, cap)
                s.backup_all(s.dmax)
            else:
                shape = (s.dmax + 2, min(K, left or K), U)
                # the compiled descent reads the levels the walkers can pass (the deepest node's depth) and the
                # last (the expansion's): only those are transformed, the same draws and bits (gumbel_rows)
                noise = gumbel_rows(shape, generator, s.deepest) if s.walk is not None and config.expand == "one" \
                    else gumbel_noise(shape, generator).numpy()
                exp_nodes, parents, acts = s.descend(noise)
                if not exp_nodes.size:  # cannot happen while the root is unsolved; never spin
                    break
                new_edges = s.expand(parents[:cap], acts[:cap])
                s.backup(new_edges)
        except TreeFull:  # the memory budget: decide with the tree built (nothing of this batch written)
            stopped = MEMORY_STOP
            break
        t = s.tree
        iters += 1
        clock.spent(started, int(new_edges.size))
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
                        seconds=_now() - t0, tree_nodes=n, max_depth=int(t.depth[:n].max()),
                        root_G=float(t.V[ROOT]), threads=torch.get_num_threads(), tree_edges=m,
                        root_q=[None if math.isnan(x) else x for x in q.tolist()],
                        outcomes_per_edge=float(nc.mean()) if m else 0.0,
                        dropped_mass=float(t.dropped[:m].max()) if m else 0.0, solved=bool(t.solved[ROOT]),
                        solved_depth=(s.dmax if bool(t.solved[ROOT]) else s.level) if rule == "deepening" else None,
                        reused_nodes=s.reused if config.reuse else None, rebuilt=s.rebuilt,
                        last_check=clock.last_check if config.seconds is not None else None,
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
