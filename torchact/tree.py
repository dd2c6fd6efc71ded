"""The planning tree as one record of preallocated tensors, indexed by node id (no node objects).

Node fields are ``[N]``, edge fields ``[N, U]``; node 0 is the root, ``UNVISITED = -1`` marks a child
that has not been expanded. Beliefs are stored per factor: dense factors as ``[N, S_f]``, sparse ones as
padded ``(index, value)`` pairs ``[N, K_f]`` whose width grows with the largest support written.

Memory (issue 24): a tree starts small (:data:`INITIAL_NODES`) and grows geometrically with use
(``ensure_capacity``, for a simulation and a time budget alike). With a ``memory_limit`` (bytes) every
growth is checked first against the real bytes of a row, the widest sparse belief the store holds or is
about to hold included; a growth that would pass the limit raises :class:`TreeFull` before anything is
allocated or written, and the search stops there with what it built.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from .action_selection import root_policy, selection_logits
from .model import Belief, GenerativeModel

__all__ = ["Tree", "AndOrTree", "TreeFull", "MemoryBudgetTooSmall", "check_first_allocation", "ROOT", "UNVISITED", "NO_PARENT", "INITIAL_NODES"]

ROOT = 0
UNVISITED = -1
NO_PARENT = -1
#: the rows a tree starts with (beyond the first iteration's): it doubles from there as it is used
INITIAL_NODES = 256


class TreeFull(Exception):
    """A growth of the tree would pass its ``memory_limit``; nothing was allocated or written (the search
    catches it, stops and decides with the tree it has)."""

    def __init__(self, need: int, limit: int, rows: int):
        self.need, self.limit, self.rows = need, limit, rows
        super().__init__(f"the tree would need {need / 2**20:.1f} MiB for {rows} rows, more than its limit of "
                         f"{limit / 2**20:.1f} MiB")


class MemoryBudgetTooSmall(ValueError):
    """The memory budget does not hold even the tree's first allocation (there is no tree to decide with):
    a ``ValueError``, so the command line prints it as one ``error:`` line (issue 24)."""

    def __init__(self, need: int, limit: int):
        self.need, self.limit = need, limit
        super().__init__(f"the search's memory budget ({limit / 1024:.0f} KiB, TORCHACT_SEARCH_MEMORY) is below its "
                         f"first tree ({need / 1024:.0f} KiB); raise TORCHACT_SEARCH_MEMORY")


def check_first_allocation(tree) -> None:
    """Before the root is written (``num_nodes == 0``): a tree allocated beyond its ``memory_limit`` is cut
    down to what the limit holds (an empty tree's rows are all alike, so its fields are sliced), the node and
    edge rows in proportion; :class:`MemoryBudgetTooSmall` where not even the root and one row per action
    fit. The growths after are checked by ``_grown`` (issue 24: the first allocation was not)."""
    lim = tree.memory_limit
    if tree.num_nodes or lim is None or tree.nbytes <= lim:
        return
    need = tree.nbytes
    scale = lim / need
    U = tree.children.shape[1] if isinstance(tree, Tree) else tree.edge.shape[1]
    if isinstance(tree, Tree):
        rows = {"nodes": (tree._FIELDS, int(tree.capacity * scale))}
    else:
        rows = {"nodes": (tree._NODE_FIELDS, int(tree.node_capacity * scale)),
                "edges": (tree._EDGE_FIELDS, int(tree.edge_capacity * scale))}
    if min(n for _, n in rows.values()) < 1 + U:
        raise MemoryBudgetTooSmall(need, lim)
    for fields, n in rows.values():
        for name in fields:
            setattr(tree, name, getattr(tree, name)[:n].clone())
    n = rows["nodes"][1]
    tree.belief_val[:] = [v[:n].clone() for v in tree.belief_val]
    tree.belief_idx[:] = [None if i is None else i[:n].clone() for i in tree.belief_idx]
    assert tree.nbytes <= lim


def _row_bytes(tensors) -> int:
    """Bytes of one row (first dimension) of each tensor, summed."""
    return sum(t.element_size() * (t[0].numel() if t.shape[0] else math.prod(t.shape[1:])) for t in tensors
               if t is not None)


def belief_widths(belief_val: list, belief_idx: list, belief: Optional[Belief] = None) -> list:
    """Each factor's store width after ``belief`` is written (a sparse store widens to the widest support)."""
    out = [v.shape[1] for v in belief_val]
    if belief is not None:
        for f, i in enumerate(belief.idx):
            if i is not None:
                out[f] = max(out[f], belief.val[f].shape[1])
    return out


def belief_row_bytes(belief_val: list, belief_idx: list, widths: Optional[list] = None) -> int:
    """The bytes one node's belief takes in the store at ``widths`` (default: the store's own): ``S_f``
    numbers per dense factor, an (int64 index, value) pair per slot of a sparse one."""
    widths = widths or [v.shape[1] for v in belief_val]
    return sum(w * (v.element_size() + (8 if i is not None else 0))
               for w, v, i in zip(widths, belief_val, belief_idx))


# ---------------------------------------------------------------------------------------------------
# belief storage, shared by both trees: dense factors [N, S_f], sparse ones padded (index, value) [N, K_f]
# ---------------------------------------------------------------------------------------------------
def alloc_beliefs(model: GenerativeModel, capacity: int) -> tuple[list, list]:
    belief_val, belief_idx = [], []
    for f, S in enumerate(model.sizes):
        if model.dense[f]:
            belief_val.append(torch.zeros(capacity, S, dtype=model.dtype))
            belief_idx.append(None)
        else:
            belief_val.append(torch.zeros(capacity, 1, dtype=model.dtype))
            belief_idx.append(torch.zeros(capacity, 1, dtype=torch.long))
    return belief_val, belief_idx


def grow_beliefs(belief_val: list, belief_idx: list, new: int, widths: Optional[list] = None) -> None:
    """Reallocate every factor's store to ``new`` rows and (sparse factors) ``widths`` slots, in place in
    the lists; a store already that size is kept."""
    widths = widths or [v.shape[1] for v in belief_val]
    for f in range(len(belief_val)):
        old = belief_val[f]
        if old.shape[0] == new and old.shape[1] == widths[f]:
            continue
        n, w = old.shape
        v = torch.zeros(new, widths[f], dtype=old.dtype)
        v[:n, :w] = old
        belief_val[f] = v
        if belief_idx[f] is not None:
            i = torch.zeros(new, widths[f], dtype=torch.long)
            i[:n, :w] = belief_idx[f]
            belief_idx[f] = i


def read_beliefs(belief_val: list, belief_idx: list, nodes: torch.Tensor) -> Belief:
    """The beliefs at rows ``nodes`` as a :class:`Belief` batch (``np.take`` on views: a gather, ~3x torch's
    indexing per factor on a node batch, issue 23)."""
    n = np.asarray(nodes)
    n = np.flatnonzero(n) if n.dtype == bool else n  # a mask selects its rows, as torch indexing does
    take = lambda t: torch.from_numpy(np.take(t.numpy(), n, axis=0))  # noqa: E731
    return Belief([take(v) for v in belief_val], [None if i is None else take(i) for i in belief_idx])


def root_values(ids: torch.Tensor, values: torch.Tensor, fill: float) -> torch.Tensor:
    """``values[ids]`` as float64 where ``ids >= 0`` (an expanded child or edge of the root), ``fill`` elsewhere:
    the root's per-action view of a node or edge field, ``[U]``."""
    ok = ids >= 0
    out = torch.full((ids.shape[0],), fill, dtype=torch.float64)
    out[ok] = values[ids[ok]].to(torch.float64)
    return out


def write_beliefs(belief_val: list, belief_idx: list, nodes, belief: Belief) -> None:
    """Store ``belief`` (batch ``[len(nodes)]``) at rows ``nodes`` (an index tensor or, cheaper, a slice of
    contiguous rows), widening a sparse store when needed."""
    rows = nodes.numpy() if isinstance(nodes, torch.Tensor) else nodes
    for f, (v, i) in enumerate(zip(belief.val, belief.idx)):
        if i is None:
            belief_val[f].numpy()[rows] = v.numpy()  # a copy into the store's view (issue 23)
            continue
        K = v.shape[1]
        if K > belief_val[f].shape[1]:  # widen the padded store
            pad = K - belief_val[f].shape[1]
            belief_val[f] = torch.nn.functional.pad(belief_val[f], (0, pad))
            belief_idx[f] = torch.nn.functional.pad(belief_idx[f], (0, pad))
        sv, si = belief_val[f].numpy(), belief_idx[f].numpy()  # copies into the store's views (issue 23)
        if K < sv.shape[1]:  # clear the padding of a narrower belief
            sv[rows] = 0
        sv[rows, :K] = v.numpy()
        si[rows, :K] = i.numpy()


class _BeliefStore:
    """The node beliefs of a tree (``belief_val`` / ``belief_idx``, :func:`alloc_beliefs`), by node id."""

    def write_beliefs(self, nodes: torch.Tensor, belief: Belief) -> None:
        """Store ``belief`` (batch ``[len(nodes)]``) at ``nodes``."""
        write_beliefs(self.belief_val, self.belief_idx, nodes, belief)

    def read_beliefs(self, nodes: torch.Tensor) -> Belief:
        """The beliefs at ``nodes`` as a :class:`Belief` batch."""
        return read_beliefs(self.belief_val, self.belief_idx, nodes)

    def stored_beliefs(self, rows: slice) -> Belief:
        """The beliefs at a contiguous range of node ids as views of the store (no copy), e.g. the children just
        written; :meth:`read_beliefs` gathers (copies) arbitrary ids."""
        return Belief(self.belief_val, self.belief_idx).select(rows)


@dataclass
class Tree(_BeliefStore):
    """A search tree of at most ``capacity`` nodes (it grows by doubling when needed).

    Fields (``N`` = capacity, ``U`` = actions):
        parent [N] int64, action [N] int64 (the action from the parent), depth [N] int64,
        children [N, U] int64 (``UNVISITED`` where not expanded), n_children [N] int64,
        visits [N] float64 (``N(v)``), G_sum [N] float64 (sum of the ``G_Delta`` backed up through v),
        G_node [N] float64 (the evaluator's ``G(v)`` of the node alone, undiscounted),
        G_delta [N] float64 (``delta^tau G(v)``), terminal [N] bool,
        ln_heuristic [N, U] float64 (``ln E_h``, the heuristic log-prior; 0 without a heuristic),
        n_allowed [N] int64 (actions whose ln_heuristic is not ``-inf``; a node is fully expanded when
        ``n_children == n_allowed``).
    ``G(v)`` of Algorithm 1 (the running mean of path integration) is ``G_sum / visits``.
    """

    parent: torch.Tensor
    action: torch.Tensor
    depth: torch.Tensor
    children: torch.Tensor
    n_children: torch.Tensor
    visits: torch.Tensor
    G_sum: torch.Tensor
    G_node: torch.Tensor
    G_delta: torch.Tensor
    terminal: torch.Tensor
    ln_heuristic: torch.Tensor
    n_allowed: torch.Tensor
    belief_val: list[torch.Tensor]
    belief_idx: list[Optional[torch.Tensor]]
    num_nodes: int = 0
    memory_limit: Optional[int] = None

    _FIELDS = ("parent", "action", "depth", "children", "n_children", "visits", "G_sum", "G_node", "G_delta",
               "terminal", "ln_heuristic", "n_allowed")

    @classmethod
    def empty(cls, model: GenerativeModel, capacity: int) -> "Tree":
        U = model.num_actions
        z = lambda *s, dt=torch.float64: torch.zeros(*s, dtype=dt)  # noqa: E731
        belief_val, belief_idx = alloc_beliefs(model, capacity)
        return cls(parent=torch.full((capacity,), NO_PARENT, dtype=torch.long),
                   action=torch.full((capacity,), -1, dtype=torch.long), depth=z(capacity, dt=torch.long),
                   children=torch.full((capacity, U), UNVISITED, dtype=torch.long),
                   n_children=z(capacity, dt=torch.long), visits=z(capacity), G_sum=z(capacity),
                   G_node=z(capacity), G_delta=z(capacity), terminal=z(capacity, dt=torch.bool),
                   ln_heuristic=z(capacity, U), n_allowed=torch.full((capacity,), U, dtype=torch.long),
                   belief_val=belief_val, belief_idx=belief_idx)

    @property
    def capacity(self) -> int:
        return self.parent.shape[0]

    @property
    def G(self) -> torch.Tensor:
        """Path-integrated ``G`` of each node (running mean of ``G_Delta``), ``[num_nodes]``."""
        n = self.num_nodes
        return self.G_sum[:n] / self.visits[:n].clamp_min(1)

    def row_bytes(self, belief: Optional[Belief] = None) -> int:
        """The real bytes of one node: its fields and its belief at the store's width (after ``belief``)."""
        return _row_bytes(getattr(self, k) for k in self._FIELDS) + belief_row_bytes(
            self.belief_val, self.belief_idx, belief_widths(self.belief_val, self.belief_idx, belief))

    @property
    def nbytes(self) -> int:
        """What the tree's tensors hold, in bytes."""
        return self.capacity * self.row_bytes()

    def ensure_capacity(self, n: int, belief: Optional[Belief] = None) -> None:
        """Grow every field (doubling, up to ``memory_limit``) so that ``n`` nodes fit, and widen the sparse
        belief stores so that ``belief`` (the nodes about to be written) fits; :class:`TreeFull` (nothing
        allocated) where that would pass ``memory_limit``."""
        check_first_allocation(self)
        widths = belief_widths(self.belief_val, self.belief_idx, belief)
        wider = widths != [v.shape[1] for v in self.belief_val]
        if n <= self.capacity and not wider:
            return
        new = _grown(self.capacity, n, self.row_bytes(belief), self.memory_limit)
        _grow_fields(self, self._FIELDS, new, {"parent": NO_PARENT, "action": UNVISITED, "children": UNVISITED,
                                               "n_allowed": self.children.shape[1]})
        grow_beliefs(self.belief_val, self.belief_idx, new, widths)

    def root_visits(self) -> torch.Tensor:
        """``[U]`` visits of the root's child per action (0 where not expanded)."""
        return root_values(self.children[ROOT], self.visits, 0.0)

    def root_q(self) -> torch.Tensor:
        """``[U]`` the path-integrated ``G`` of the root's children (Algorithm 1's running mean; NaN where
        not expanded): the paper search's counterpart of the sophisticated search's ``Q(b0, a)``."""
        ch = self.children[ROOT]
        return root_values(ch, self.G_sum, math.nan) / root_values(ch, self.visits, math.nan)

    def policy(self, rule: str = "efe", gamma: float = 1.0) -> torch.Tensor:
        """``[U]`` the paper search's root policy: ``"efe"``: ``softmax(-gamma G_sum / N)`` of the root's
        children (in that order of operations, the golden tree's), or ``"visits"``: their visit counts."""
        ch = self.children[ROOT]
        return root_policy(root_values(ch, self.G_sum, math.nan), self.visits[ch.clamp_min(0)], rule=rule,
                           gamma=gamma, per_visit=rule == "efe")

    def summary(self, rule: str = "efe", gamma: float = 1.0) -> dict:
        """The root at a glance, per action ``[U]``: ``visits`` (0 where not expanded), ``value`` (the
        children's path-integrated ``G``, ``None`` where not expanded) and ``policy`` (:meth:`policy`), with
        the tree's size."""
        return _summary(self.root_visits(), self.root_q(), self.policy(rule, gamma), nodes=self.num_nodes)

    def branch_probabilities(self, rule: str = "efe", gamma: float = 1.0, kappa: float = 1.0) -> torch.Tensor:
        """Probability of the edge into each node from its parent, ``[num_nodes]`` (1 at the root).

        Siblings are the expanded children of one node; each node's children sum to 1.
        ``rule``: ``"efe"``: ``softmax(-gamma G(v'))`` with ``G`` path-integrated (the search's ``"efe"`` root
        rule, "the distribution of control states inferred" at that node); ``"visits"``: ``N(v') / sum N``;
        ``"selection"``: the selection distribution ``softmax(kappa ln E(v') - gamma G(v') + ln E_h)`` (eq. 5,
        second line) that the next simulation would sample from.
        """
        if rule not in ("efe", "visits", "selection"):
            raise ValueError(f"rule must be 'efe', 'visits' or 'selection', got {rule!r}")
        n = self.num_nodes
        ch = self.children[:n]                                               # [n, U]
        has = ch != UNVISITED
        chs = ch.clamp_min(0)
        nv = self.visits[chs].clamp_min(1)
        G = self.G_sum[chs] / nv
        if rule == "visits":
            logits = torch.log(self.visits[chs].clamp_min(1e-300))
        elif rule == "selection":  # the search's own selection logits (torchact.action_selection)
            logits = torch.from_numpy(selection_logits(G.numpy(), nv.numpy(), has.numpy(), self.ln_heuristic[:n].numpy(),
                                                       kappa=kappa, gamma=gamma))
        else:
            logits = -gamma * G
        logits = torch.where(has, logits, torch.full_like(logits, -math.inf))
        p = torch.softmax(logits, 1).nan_to_num(0.0)                         # rows without children -> 0
        out = torch.ones(n, dtype=torch.float64)
        nodes = ch[has]
        out[nodes] = p[has]
        return out


    def reach_probabilities(self, branch: torch.Tensor) -> torch.Tensor:
        """Probability of reaching each node from the root (product of branch probabilities), ``[num_nodes]``."""
        n = self.num_nodes
        reach = branch[:n].clone()
        depth, parent = self.depth[:n], self.parent[:n]
        for d in range(1, int(depth.max()) + 1 if n else 0):  # level by level: parents are final first
            at = (depth == d).nonzero().flatten()
            reach[at] = reach[at] * reach[parent[at]]
        return reach

    def path(self, node: int) -> list[int]:
        """Node ids from the root to ``node``."""
        out = [node]
        while self.parent[out[-1]] != NO_PARENT:
            out.append(int(self.parent[out[-1]]))
        return out[::-1]

    def to_dict(self) -> dict:
        """A JSON-able snapshot of the tree's structure and statistics (for golden tests and pictures)."""
        n = self.num_nodes
        return {
            "num_nodes": n,
            "parent": self.parent[:n].tolist(),
            "action": self.action[:n].tolist(),
            "depth": self.depth[:n].tolist(),
            "visits": self.visits[:n].tolist(),
            "G": [round(g, 10) for g in self.G.tolist()],
            "G_node": [round(g, 10) for g in self.G_node[:n].tolist()],
            "terminal": self.terminal[:n].tolist(),
        }


def _summary(visits: torch.Tensor, value: torch.Tensor, policy: torch.Tensor, nodes: int) -> dict:
    return {"visits": visits.tolist(), "value": [None if math.isnan(v) else v for v in value.tolist()],
            "policy": policy.tolist(), "nodes": nodes}


def _grown(capacity: int, n: int, row: int, limit: Optional[int], fixed: int = 0) -> int:
    """The rows to grow to for ``n`` (double the ``capacity``, at least ``n``), at most what ``limit`` bytes
    hold at ``row`` bytes a row besides ``fixed`` bytes; :class:`TreeFull` where even ``n`` rows do not fit."""
    need = max(n, capacity)  # never shrink: the rows held stay
    new = max(need, 2 * capacity if n > capacity else capacity)
    if limit is not None:
        if fixed + need * row > limit:
            raise TreeFull(fixed + need * row, limit, need)
        new = min(new, (limit - fixed) // max(row, 1))
    return new


def _grow_fields(obj, names: tuple, new: int, fills: dict) -> None:
    """Reallocate the ``[N, ...]`` fields ``names`` of ``obj`` to ``new`` rows, padding with ``fills``."""
    for name in names:
        old = getattr(obj, name)
        if old.shape[0] == new:
            continue
        t = torch.full((new, *old.shape[1:]), fills.get(name, 0), dtype=old.dtype)
        t[: old.shape[0]] = old
        setattr(obj, name, t)


@dataclass
class AndOrTree(_BeliefStore):
    """The sophisticated search's AND-OR tree (DESIGN §5c): OR nodes hold beliefs, AND nodes (edges) actions.

    An edge ``(b, a)`` holds the one-step ``G1(b, a)`` (eq. 8-9) and one child per joint outcome ``o`` of the
    observed modalities; its children are the contiguous node ids ``child_start .. child_start + n_child``.

    Node fields (``N`` = node capacity, ``U`` = actions):
        parent_edge [N] int64 (``NO_PARENT`` at the root), depth [N] int64, prob [N] float64 (``P(o | b, a)``
        of the edge into the node, renormalised), outcome [N, n_obs] int64 (the outcome that led here),
        visits [N] float64, V [N] float64 (the node's value), V0 [N] float64 (its value as a leaf: 0, the
        absorbing continuation, or an evaluator's estimate), terminal [N] bool (never expanded: depth
        ``d_max`` or absorbing), solved [N] bool (its value is exact: every path below ends at a terminal
        node), edge [N, U] int64 (``UNVISITED`` where not expanded), n_edges [N], n_allowed [N] (actions
        the heuristic prior allows), ln_heuristic [N, U] float64 (``ln E_h``), L [N] / L0 [N] (the lower
        bound on the node's value and its leaf value, ``anytime="bounds"``), rate [N] (on absorbing beliefs the
        per-step cost ``min_a G1`` repeated to the horizon, NaN elsewhere), alias [N] (``NO_PARENT``, or a node
        at the same depth with the same belief whose value this node shares and which is expanded instead).
    Edge fields (``E`` = edge capacity):
        e_node [E], e_action [E], G1 [E], Q [E] (``G1 + delta * sum_o P(o) V(child)``), e_visits [E],
        child_start [E], n_child [E], dropped [E] (outcome mass below the threshold), e_solved [E],
        QL [E] (``Q`` of the lower bounds).
    """

    parent_edge: torch.Tensor
    depth: torch.Tensor
    prob: torch.Tensor
    outcome: torch.Tensor
    visits: torch.Tensor
    V: torch.Tensor
    V0: torch.Tensor
    terminal: torch.Tensor
    solved: torch.Tensor
    edge: torch.Tensor
    n_edges: torch.Tensor
    n_allowed: torch.Tensor
    ln_heuristic: torch.Tensor
    e_node: torch.Tensor
    e_action: torch.Tensor
    G1: torch.Tensor
    Q: torch.Tensor
    e_visits: torch.Tensor
    child_start: torch.Tensor
    n_child: torch.Tensor
    dropped: torch.Tensor
    e_solved: torch.Tensor
    L: torch.Tensor
    L0: torch.Tensor
    rate: torch.Tensor
    alias: torch.Tensor
    QL: torch.Tensor
    belief_val: list[torch.Tensor]
    belief_idx: list[Optional[torch.Tensor]]
    num_nodes: int = 0
    num_edges: int = 0
    memory_limit: Optional[int] = None

    _NODE_FIELDS = ("parent_edge", "depth", "prob", "outcome", "visits", "V", "V0", "terminal", "solved", "edge",
                    "n_edges", "n_allowed", "ln_heuristic", "L", "L0", "rate", "alias")
    _EDGE_FIELDS = ("e_node", "e_action", "G1", "Q", "e_visits", "child_start", "n_child", "dropped", "e_solved",
                    "QL")

    @classmethod
    def empty(cls, model: GenerativeModel, nodes: int, edges: int, n_obs: int) -> "AndOrTree":
        U = model.num_actions
        z = lambda *s, dt=torch.float64: torch.zeros(*s, dtype=dt)  # noqa: E731
        L, B = torch.long, torch.bool
        belief_val, belief_idx = alloc_beliefs(model, nodes)
        return cls(parent_edge=torch.full((nodes,), NO_PARENT, dtype=L), depth=z(nodes, dt=L), prob=z(nodes),
                   outcome=z(nodes, n_obs, dt=L), visits=z(nodes), V=z(nodes), V0=z(nodes),
                   terminal=z(nodes, dt=B), solved=z(nodes, dt=B), edge=torch.full((nodes, U), UNVISITED, dtype=L),
                   n_edges=z(nodes, dt=L), n_allowed=torch.full((nodes,), U, dtype=L), ln_heuristic=z(nodes, U),
                   e_node=z(edges, dt=L), e_action=z(edges, dt=L), G1=z(edges), Q=z(edges), e_visits=z(edges),
                   child_start=z(edges, dt=L), n_child=z(edges, dt=L), dropped=z(edges), e_solved=z(edges, dt=B),
                   belief_val=belief_val, belief_idx=belief_idx, L=z(nodes), L0=z(nodes),
                   rate=torch.full((nodes,), math.nan, dtype=torch.float64),
                   alias=torch.full((nodes,), NO_PARENT, dtype=L), QL=z(edges))

    @property
    def node_capacity(self) -> int:
        return self.depth.shape[0]

    @property
    def edge_capacity(self) -> int:
        return self.G1.shape[0]

    def node_bytes(self, belief: Optional[Belief] = None) -> int:
        """The real bytes of one OR node: its fields and its belief at the store's width (after ``belief``)."""
        return _row_bytes(getattr(self, k) for k in self._NODE_FIELDS) + belief_row_bytes(
            self.belief_val, self.belief_idx, belief_widths(self.belief_val, self.belief_idx, belief))

    @property
    def edge_bytes(self) -> int:
        return _row_bytes(getattr(self, k) for k in self._EDGE_FIELDS)

    @property
    def nbytes(self) -> int:
        """What the tree's tensors hold, in bytes."""
        return self.node_capacity * self.node_bytes() + self.edge_capacity * self.edge_bytes

    def ensure_capacity(self, nodes: int, edges: int, belief: Optional[Belief] = None) -> None:
        """Grow the node and edge fields (doubling, up to ``memory_limit``) so that ``nodes`` nodes and
        ``edges`` edges fit, the sparse belief stores widened for ``belief`` (the nodes about to be written);
        :class:`TreeFull` (nothing allocated) where that would pass ``memory_limit``."""
        check_first_allocation(self)
        widths = belief_widths(self.belief_val, self.belief_idx, belief)
        wider = widths != [v.shape[1] for v in self.belief_val]
        if nodes <= self.node_capacity and edges <= self.edge_capacity and not wider:
            return
        e_new = max(edges, 2 * self.edge_capacity) if edges > self.edge_capacity else self.edge_capacity
        row = self.node_bytes(belief)
        lim = self.memory_limit
        n_new = _grown(self.node_capacity, nodes, row, lim, fixed=max(edges, self.edge_capacity) * self.edge_bytes)
        if lim is not None:  # the edges double too, within what the nodes leave
            e_new = max(edges, self.edge_capacity, min(e_new, (lim - n_new * row) // max(self.edge_bytes, 1)))
        _grow_fields(self, self._NODE_FIELDS, n_new,
                     {"parent_edge": NO_PARENT, "edge": UNVISITED, "n_allowed": self.edge.shape[1],
                      "rate": math.nan, "alias": NO_PARENT})
        grow_beliefs(self.belief_val, self.belief_idx, n_new, widths)
        _grow_fields(self, self._EDGE_FIELDS, e_new, {})


    def subtree(self, node: int) -> tuple["AndOrTree", int]:
        """The subtree below ``node`` as a new tree with ``node`` as its root (depths shifted so that the root
        is at 0), and the number of nodes kept. Node and edge ids keep their order, so every edge's children
        stay contiguous; an alias whose target lies outside the subtree is dropped (the node becomes a leaf
        to expand). Level by level over array slices: no Python loop over nodes."""
        n, m = self.num_nodes, self.num_edges
        edge, start, n_child = self.edge.numpy(), self.child_start.numpy(), self.n_child.numpy()
        keep_n, keep_e, cur = [np.array([node])], [], np.array([node])
        while cur.size:
            ed = edge[cur]
            ed = ed[ed != UNVISITED]
            if not ed.size:
                break
            keep_e.append(ed)
            cnt = n_child[ed]
            offs = np.cumsum(cnt) - cnt
            cur = np.repeat(start[ed] - offs, cnt) + np.arange(cnt.sum())
            keep_n.append(cur)
        kn = np.sort(np.concatenate(keep_n))
        ke = np.sort(np.concatenate(keep_e)) if keep_e else np.zeros(0, dtype=np.int64)
        nmap = np.full(n, -1, dtype=np.int64)
        nmap[kn] = np.arange(kn.size)
        emap = np.full(max(m, 1), -1, dtype=np.int64)
        emap[ke] = np.arange(ke.size)
        kn_t, ke_t = torch.from_numpy(kn), torch.from_numpy(ke)
        out = AndOrTree(**{f: getattr(self, f)[kn_t].clone() for f in self._NODE_FIELDS},
                        **{f: getattr(self, f)[ke_t].clone() for f in self._EDGE_FIELDS},
                        belief_val=[v[kn_t].clone() for v in self.belief_val],
                        belief_idx=[None if i is None else i[kn_t].clone() for i in self.belief_idx],
                        num_nodes=int(kn.size), num_edges=int(ke.size))
        out.depth -= int(self.depth[node])
        pe = out.parent_edge.numpy()
        pe[:] = np.where(pe >= 0, emap[np.maximum(pe, 0)], NO_PARENT)
        pe[0] = NO_PARENT
        out.prob[0] = 1.0
        e = out.edge.numpy()
        e[:] = np.where(e >= 0, emap[np.maximum(e, 0)], UNVISITED)
        al = out.alias.numpy()
        al[:] = np.where(al >= 0, nmap[np.maximum(al, 0)], NO_PARENT)
        out.e_node.numpy()[:] = nmap[out.e_node.numpy()]
        out.child_start.numpy()[:] = nmap[out.child_start.numpy()]
        return out, int(kn.size)

    def root_visits(self) -> torch.Tensor:
        """``[U]`` visits of the root's edge per action (0 where not expanded)."""
        return root_values(self.edge[ROOT], self.e_visits, 0.0)

    def root_q(self) -> torch.Tensor:
        """``[U]`` ``Q(b0, a)`` of the root's edges (NaN where not expanded)."""
        return root_values(self.edge[ROOT], self.Q, math.nan)

    def policy(self, rule: str = "efe", gamma: float = 1.0) -> torch.Tensor:
        """``[U]`` the sophisticated search's root policy: ``"efe"``: ``softmax(-gamma Q(b0, .))``, or
        ``"visits"``: the root edges' visit counts."""
        return root_policy(self.root_q(), self.root_visits(), rule=rule, gamma=gamma)

    def summary(self, rule: str = "efe", gamma: float = 1.0) -> dict:
        """The root at a glance, per action ``[U]``: ``visits`` of the root's edges, ``value`` ``Q(b0, a)``
        (``None`` where not expanded) and ``policy`` (:meth:`policy`), with the tree's size."""
        return {**_summary(self.root_visits(), self.root_q(), self.policy(rule, gamma), nodes=self.num_nodes),
                "edges": self.num_edges}

    def to_dict(self) -> dict:
        """A JSON-able snapshot of the structure and values (for tests and pictures)."""
        n, m = self.num_nodes, self.num_edges
        return {"num_nodes": n, "num_edges": m, "parent_edge": self.parent_edge[:n].tolist(),
                "depth": self.depth[:n].tolist(), "prob": self.prob[:n].tolist(), "V": self.V[:n].tolist(),
                "visits": self.visits[:n].tolist(), "terminal": self.terminal[:n].tolist(),
                "e_node": self.e_node[:m].tolist(), "e_action": self.e_action[:m].tolist(),
                "G1": self.G1[:m].tolist(), "Q": self.Q[:m].tolist(), "n_child": self.n_child[:m].tolist()}
