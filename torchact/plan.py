"""The plan a search tree holds, in words: the principal variation (the most likely action-outcome path
from the root, with Q and beliefs) and the warning for a decision whose root values are all the same.

Read by ``python -m torchact.explain`` (the PV of any decision, ``--step N``), by ``--verbose`` runs and by the
run layer's per-decision hooks (:func:`torchact.workers.decision_hooks`). Works on both AcT trees
(:class:`~torchact.tree.Tree`, :class:`~torchact.tree.AndOrTree`), on POMCP's history tree
(:class:`~torchact.pomcp.POMCPTree`: Q is a return there, higher is better) and on a model rewritten by
:func:`torchact.joint.joint_model` (its beliefs shown per original factor).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import torch

from .model import Belief, GenerativeModel

__all__ = ["PVStep", "principal_variation", "format_pv", "flat_root_q", "flat_q_warning", "FLAT_Q_REL"]

#: Root values closer than this (relative to their magnitude) are "the same" to :func:`flat_root_q`.
FLAT_Q_REL = 1e-3


@dataclass
class PVStep:
    """One step of the principal variation: the best action at a node and the most likely outcome after it.

    q: the action's value at the node (``Q(b, a)`` of the sophisticated search; the child's path-integrated
    ``G`` in the paper's, lower is better; POMCP's ``V(ha)``, a return, higher is better); G1: its one-step
    ``G`` (the sophisticated search's edge; the node's own ``G`` in the paper's; NaN for POMCP); outcome: the
    most likely outcome's label per observed modality and ``p`` its probability ``P(o | b, a)`` (``None``/1 in
    the paper's tree, which does not branch on outcomes; POMCP: the most visited observation and its share
    of the action's visits); belief: the most probable state of each factor at the node reached, with its
    probability (POMCP: the share of the node's particles).
    """

    depth: int
    action: str
    q: float
    G1: float
    visits: float
    outcome: Optional[dict] = None
    p: float = 1.0
    belief: dict = field(default_factory=dict)
    higher_better: bool = False
    shared: bool = False  # on a shallower node's edges with the same belief (--share-depths): its q has more steps to go


def _belief_summary(model: GenerativeModel, belief: Belief) -> dict:
    marg = model.marginals(belief) if hasattr(model, "marginals") else belief.dense(model.sizes)
    factors = model.parts.factors if hasattr(model, "parts") else model.factors
    out = {}
    for f, m in zip(factors, marg):
        s = int(torch.argmax(m[0]))
        out[f.name] = ((f.labels[s] if f.labels else str(s)), float(m[0, s]))
    return out


def principal_variation(tree: Any, model: GenerativeModel, *, max_steps: int = 50) -> list[PVStep]:
    """The tree's most likely action-outcome path from the root: at each node the expanded action of least
    value (the search's greedy choice), then that action's most probable outcome child (the sophisticated
    search's AND-OR tree) or its one child (the paper's tree), until a node with nothing expanded.
    ``model`` is the model the search ran on (it names actions, outcomes and states).

    With beliefs shared across depths (``share_depths``) a node whose belief was met at a shallower depth holds
    no edges of its own (an *alias*): the path goes on through that node's edges (this step and the ones after it
    are marked ``shared``: their q are the shallower nodes', with more steps to go), up to the tree's deepest depth, so
    the variation does not stop at the first shared belief (Tiger: after an open the belief is the root's)."""
    from .efe import observed_modalities
    from .tree import ROOT, UNVISITED, AndOrTree, Tree

    out: list[PVStep] = []
    if isinstance(tree, AndOrTree):
        obs = observed_modalities(model)
        node = ROOT
        deepest = int(tree.depth[:tree.num_nodes].max()) if tree.num_nodes else 0
        while len(out) < min(max_steps, max(deepest, 1)):
            if int(tree.alias[node]) >= 0:   # an alias: its target's edges (same depth: merged; shallower: shared)
                node = int(tree.alias[node])
            shared = int(tree.depth[node]) < len(out)   # on a shallower node's subtree from here on
            edges = tree.edge[node]
            edges = edges[edges != UNVISITED]
            if edges.numel() == 0:
                break
            e = int(edges[torch.argmin(tree.Q[edges])])
            start, n = int(tree.child_start[e]), int(tree.n_child[e])
            if n == 0:
                out.append(PVStep(len(out), model.actions[int(tree.e_action[e])], float(tree.Q[e]),
                                  float(tree.G1[e]), float(tree.e_visits[e]), shared=shared))
                break
            child = start + int(torch.argmax(tree.prob[start:start + n]))
            o = tree.outcome[child].tolist()
            names = {}
            for k, m in enumerate(obs):
                lab = model.modalities[m].labels
                names[model.modalities[m].name] = lab[o[k]] if lab else str(o[k])
            out.append(PVStep(len(out), model.actions[int(tree.e_action[e])], float(tree.Q[e]),
                              float(tree.G1[e]), float(tree.e_visits[e]), names, float(tree.prob[child]),
                              _belief_summary(model, tree.read_beliefs(torch.tensor([child]))), shared=shared))
            node = child
        return out
    if isinstance(tree, Tree):
        node = ROOT
        G = tree.G
        while len(out) < max_steps:
            ch = tree.children[node]
            ch = ch[ch != UNVISITED]
            if ch.numel() == 0:
                break
            c = int(ch[torch.argmin(G[ch])])
            out.append(PVStep(int(tree.depth[node]), model.actions[int(tree.action[c])], float(G[c]),
                              float(tree.G_node[c]), float(tree.visits[c]),
                              belief=_belief_summary(model, tree.read_beliefs(torch.tensor([c])))))
            node = c
        return out
    if hasattr(tree, "aN") and hasattr(tree, "hN"):  # POMCP's history tree (torchact.pomcp.POMCPTree)
        return _pomcp_pv(tree, model, max_steps)
    raise TypeError(f"principal_variation: no principal variation for a {type(tree).__name__} tree")


def _pomcp_pv(tree: Any, model: GenerativeModel, max_steps: int) -> list[PVStep]:
    """POMCP's principal variation: at each history the visited action of highest ``V`` (POMCP's acting rule,
    ties to the most visited), then its most visited observation child; ``p`` is that child's share of the
    visits of the action's children, the belief the share of the child's particles per factor value."""
    from .efe import observed_modalities

    U = tree.num_actions
    obs = observed_modalities(model)
    sizes = [int(model.modalities[m].size) for m in obs]
    kids: dict = {}
    for (j, key), h in tree.children.items():                        # action node -> [(observation key, history)]
        kids.setdefault(j, []).append((key, h))
    pn, ps = (torch.tensor(tree.p_node, dtype=torch.long), torch.tensor(tree.p_state, dtype=torch.long))
    out: list[PVStep] = []
    h = 0
    while len(out) < max_steps:
        visited = [a for a in range(U) if tree.aN[h * U + a] > 0]
        if not visited:
            break
        a = max(visited, key=lambda u: (tree.aV[h * U + u], tree.aN[h * U + u]))
        j = h * U + a
        step = PVStep(tree.depth[h], model.actions[a], tree.aV[j], math.nan, tree.aN[j], higher_better=True)
        out.append(step)
        ch = kids.get(j)
        if not ch:
            break
        key, nxt = max(ch, key=lambda kh: tree.hN[kh[1]])
        total = sum(tree.hN[c] for _, c in ch)
        step.p = tree.hN[nxt] / total if total else 1.0
        names, k = {}, key
        for m, O in zip(reversed(obs), reversed(sizes)):
            k, o = divmod(k, O)
            lab = model.modalities[m].labels
            names[model.modalities[m].name] = lab[o] if lab else str(o)
        step.outcome = dict(reversed(list(names.items())))
        states = ps[pn == nxt]
        if states.numel():
            step.belief = _belief_summary(model, _particle_belief(model, states))
        h = nxt
    return out


def _particle_belief(model: GenerativeModel, states: torch.Tensor) -> Belief:
    """The mean-field belief (dense marginals) of particles given as flat joint states (C order over factors)."""
    vals, rest = [], states
    marg = []
    for S in reversed(model.sizes):
        rest, v = rest // S, rest % S
        marg.append(torch.bincount(v, minlength=S).to(model.dtype) / states.numel())
    for m in reversed(marg):
        vals.append(m.unsqueeze(0))
    return Belief(vals, [None] * len(vals))


def format_pv(pv: Sequence[PVStep]) -> str:
    """The principal variation, one line per step: ``depth action Q=.. G1=.. -> outcome (p) | belief``."""
    if not pv:
        return "principal variation: (the root has no expanded action)"
    ret = pv[0].higher_better
    lines = [f"principal variation ({len(pv)} steps; " + ("Q is a return, higher is better):" if ret else
                                                         "Q lower is better):")]
    for s in pv:
        o = "" if s.outcome is None else " -> " + ", ".join(f"{k}={v}" for k, v in s.outcome.items()) + \
            f" (p {s.p:.3f})"
        b = "; ".join(f"{k}={v} {p:.2f}" for k, (v, p) in s.belief.items())
        g1 = "" if ret else f" G1={s.G1:.4f}"
        sh = " (shared)" if s.shared else ""
        lines.append(f"  {s.depth:>2} {s.action}{sh}  Q={s.q:.4f}{g1} N={s.visits:g}{o}" + (f" | {b}" if b else ""))
    return "\n".join(lines)


def flat_root_q(q: Optional[torch.Tensor], rel: float = FLAT_Q_REL) -> bool:
    """Whether every expanded root value lies within ``rel`` (relative) of the others (two or more of them):
    the search sees no difference between the actions (e.g. a tree too shallow to reach any preference)."""
    if q is None:
        return False
    v = q[~torch.isnan(q)].to(torch.float64)
    if v.numel() < 2:
        return False
    spread = float(v.max() - v.min())
    return spread <= rel * max(float(v.abs().max()), 1e-12)


def flat_q_warning(t: int, res: Any) -> Optional[str]:
    """The one-line warning for a decision whose root values are all the same (:func:`flat_root_q`), or None."""
    q = getattr(res, "q", None)
    if not flat_root_q(q):
        return None
    v = q[~torch.isnan(q)]
    st = getattr(res, "stats", {}) or {}
    return (f"warning: step {t}: every root Q lies within {FLAT_Q_REL:g} relative of the others "
            f"(Q ~ {float(v.mean()):.4g}, tree depth {int(st.get('max_depth', 0))}, {int(st.get('simulations', 0))} "
            f"simulations): the search sees no difference between the actions; raise --sims or the horizon")
