"""Pictures of an AcT search tree, for any problem (needs matplotlib: ``pip install 'torchact[plots]'``).

The tree after a decision is drawn level by level (root on top): nodes coloured by their path-integrated
``G`` (Algorithm 1's running mean; lower is better), edges as wide as the probability of choosing that
branch (:meth:`torchact.tree.Tree.branch_probabilities`, ``softmax(-gamma G)`` over a node's expanded
children by default, as the paper's Fig. 9). Large trees are cut to ``max_depth`` levels and to the
``max_nodes`` nodes most likely to be reached, so the picture stays readable; terminal nodes are squares.

matplotlib is imported inside the functions and only its Agg canvas is used (no pyplot, no global backend
change), so this module costs nothing to import and works without a display.

Entry points: :func:`plot_tree` (a ``matplotlib.figure.Figure``), :func:`draw_tree` (into a given axes),
:func:`save_tree` (a PNG/PDF/SVG file), :func:`tree_image` (an RGB ``uint8`` array ``[H, W, 3]`` for
TensorBoard's ``add_image(tag, img, dataformats="HWC")``) and :class:`LastTreePlot` (the CLI's
``--plot-tree FILE.png``). The sophisticated search's AND-OR tree and POMCP's history tree are drawn by
:func:`draw_and_or` (the same entry points dispatch to it): belief nodes, action nodes coloured by value,
outcome probabilities on the edges.
"""
from __future__ import annotations

import os
from typing import Any, Optional, Sequence

import numpy as np
import torch

from .tree import ROOT, Tree

__all__ = ["select_nodes", "tree_layout", "draw_tree", "plot_tree", "save_tree", "tree_image", "picture_options",
           "LastTreePlot", "require_matplotlib", "and_or_graph", "draw_and_or"]


#: Drawn nodes that get an action label by default (beyond it, the most reached ones keep theirs).
LABELS_SHOWN = 40


def require_matplotlib():
    """Import matplotlib (its object API and the Agg canvas) or fail with how to install it."""
    try:
        import matplotlib  # noqa: F401
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("torchact.viz needs matplotlib; install it with  pip install 'torchact[plots]'  "
                          "(or  pip install matplotlib)") from e
    return Figure, FigureCanvasAgg


def select_nodes(tree: Tree, reach: torch.Tensor, *, max_depth: Optional[int] = 4,
                 max_nodes: Optional[int] = 200) -> list[int]:
    """The nodes to draw: depth ``<= max_depth``, at most ``max_nodes``, the most likely to be reached first.

    A child is never more likely than its parent, so keeping the top nodes by (reach, shallower first)
    keeps a connected subtree that contains the root. ``reach``: ``[num_nodes]``.
    """
    if max_depth is not None and max_depth < 0:
        raise ValueError(f"max_depth must be >= 0 or None, got {max_depth}")
    if max_nodes is not None and max_nodes < 1:
        raise ValueError(f"max_nodes must be >= 1 or None, got {max_nodes}")
    n = tree.num_nodes
    depth = tree.depth[:n]
    ok = torch.ones(n, dtype=torch.bool) if max_depth is None else depth <= max_depth
    ids = ok.nonzero().flatten()
    if max_nodes is not None and ids.numel() > max_nodes:
        # sort by reach (desc), then depth (asc), then id: parents come before their children
        key = sorted(ids.tolist(), key=lambda v: (-float(reach[v]), int(depth[v]), v))
        ids = torch.tensor(key[:max_nodes])
    keep = set(ids.tolist())
    keep.add(ROOT)
    parent = tree.parent
    return sorted(v for v in keep if v == ROOT or int(parent[v]) in keep)


def tree_layout(tree: Tree, nodes: Sequence[int]) -> dict[int, tuple[float, float]]:
    """``node -> (x, y)``: ``y = -depth``; leaves spaced evenly in depth-first (action) order, parents centred."""
    keep = set(nodes)
    kids: dict[int, list[int]] = {v: [] for v in nodes}
    for v in nodes:
        if v != ROOT:
            kids[int(tree.parent[v])].append(v)
    for v in kids:
        kids[v].sort(key=lambda c: int(tree.action[c]))
    pos: dict[int, tuple[float, float]] = {}
    next_x = [0.0]

    def place(v: int) -> float:  # iterative enough for drawn trees (max_depth levels)
        ch = [c for c in kids[v] if c in keep]
        if not ch:
            x = next_x[0]
            next_x[0] += 1.0
        else:
            xs = [place(c) for c in ch]
            x = (xs[0] + xs[-1]) / 2
        pos[v] = (x, -float(tree.depth[v]))
        return x

    place(ROOT)
    return pos


def draw_tree(ax: Any, tree: Tree, *, action_labels: Optional[Sequence[str]] = None, rule: str = "efe",
              gamma: float = 1.0, kappa: float = 1.0, max_depth: Optional[int] = 4,
              max_nodes: Optional[int] = 200, color: str = "G", cmap: str = "viridis_r",
              vmin: Optional[float] = None, vmax: Optional[float] = None, max_width: float = 6.0,
              labels: Optional[bool] = None, title: Optional[str] = None, colorbar: bool = True) -> Any:
    """Draw ``tree`` into the matplotlib axes ``ax``; returns the node scatter (a ``PathCollection``).

    action_labels: names of the actions (edge labels), e.g. ``model.actions``; default ``u0, u1, ...``.
    rule / gamma / kappa: branch probabilities (:meth:`~torchact.tree.Tree.branch_probabilities`); an edge's
        width is ``0.3 + max_width * p``.
    color: ``"G"`` (path-integrated, ``G_sum / N``) or ``"G_node"`` (the node's own EFE, undiscounted).
    labels: write the action under each node; default: under every node when at most :data:`LABELS_SHOWN` (40)
        are drawn, else under the 40 nodes the plan most likely reaches (``reach_probabilities``), so a big
        tree keeps the names along its likely paths.
    """
    require_matplotlib()
    if not isinstance(tree, Tree):  # the sophisticated search's AND-OR tree, POMCP's history tree
        return draw_and_or(ax, tree, action_labels=action_labels, gamma=gamma, title=title, colorbar=colorbar,
                           max_depth=3 if max_depth == 4 else max_depth, max_nodes=max_nodes)
    if color not in ("G", "G_node"):
        raise ValueError(f"color must be 'G' or 'G_node', got {color!r}")
    if tree.num_nodes < 1:
        raise ValueError("the tree is empty")
    branch = tree.branch_probabilities(rule, gamma, kappa)
    reach = tree.reach_probabilities(branch)
    nodes = select_nodes(tree, reach, max_depth=max_depth, max_nodes=max_nodes)
    pos = tree_layout(tree, nodes)
    n = tree.num_nodes
    values = (tree.G if color == "G" else tree.G_node[:n]).numpy()
    U = tree.children.shape[1]
    names = list(action_labels) if action_labels is not None else [f"u{u}" for u in range(U)]
    if len(names) != U:
        raise ValueError(f"action_labels: expected {U} names, got {len(names)}")
    from matplotlib.collections import LineCollection

    segs, widths = [], []
    for v in nodes:
        if v == ROOT:
            continue
        p = int(tree.parent[v])
        segs.append([pos[p], pos[v]])
        widths.append(0.3 + max_width * float(branch[v]))
    if segs:
        ax.add_collection(LineCollection(segs, linewidths=widths, colors="0.35", zorder=1, capstyle="round"))
    xs = np.array([pos[v][0] for v in nodes])
    ys = np.array([pos[v][1] for v in nodes])
    vals = values[nodes]
    term = tree.terminal[nodes].numpy()
    lo = float(vals.min()) if vmin is None else vmin
    hi = float(vals.max()) if vmax is None else vmax
    if hi <= lo:
        hi = lo + 1e-9
    sc = None
    for mask, marker in ((~term, "o"), (term, "s")):
        if mask.any():
            sc = ax.scatter(xs[mask], ys[mask], c=vals[mask], cmap=cmap, vmin=lo, vmax=hi, s=60, marker=marker,
                            edgecolors="k", linewidths=0.5, zorder=2)
    labelled = set(nodes)
    if labels is None:  # every node up to LABELS_SHOWN drawn nodes, beyond them the LABELS_SHOWN most reached
        labels = True
        if len(nodes) > LABELS_SHOWN:
            labelled = set(sorted(nodes, key=lambda v: -float(reach[v]))[:LABELS_SHOWN + 1])
    if labels:
        for v in nodes:
            if v != ROOT and v in labelled:
                ax.annotate(names[int(tree.action[v])], pos[v], xytext=(0, -9), textcoords="offset points",
                            ha="center", va="top", fontsize=6, zorder=3)
    dmax = int(tree.depth[:n].max())
    shown = int(max(-ys.min(), 0))
    cut = len(nodes) < n
    info = f"{len(nodes)}/{n} nodes, depth {shown}" + (f" of {dmax}" if shown < dmax else "")
    ax.set_title(f"{title}\n{info}" if title else info, fontsize=8)
    ax.set_yticks([-d for d in range(shown + 1)])
    ax.set_yticklabels([str(d) for d in range(shown + 1)], fontsize=6)
    ax.set_ylabel("depth", fontsize=7)
    ax.set_xticks([])
    ax.set_xlim(xs.min() - 0.7, xs.max() + 0.7)
    ax.set_ylim(ys.min() - 0.6, 0.4)
    for s in ("top", "right", "bottom"):
        ax.spines[s].set_visible(False)
    if colorbar and sc is not None:
        cb = ax.figure.colorbar(sc, ax=ax, fraction=0.05, pad=0.02)
        cb.set_label(("G" if color == "G" else "G(node)") + " (nats, lower is better)", fontsize=6)
        cb.ax.tick_params(labelsize=6)
    if cut:
        ax.text(0.99, 0.01, "cut: depth/node limit", transform=ax.transAxes, ha="right", va="bottom",
                fontsize=6, color="0.4")
    return sc


def plot_tree(tree: Tree, *, figsize: tuple[float, float] = (7.0, 4.0), **kw) -> Any:
    """A ``matplotlib.figure.Figure`` with the tree (keyword arguments: :func:`draw_tree`)."""
    Figure, FigureCanvasAgg = require_matplotlib()
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    draw_tree(ax, tree, **kw)
    fig.tight_layout()
    return fig


def _check_image_path(path: str) -> None:
    Figure, FigureCanvasAgg = require_matplotlib()
    ext = os.path.splitext(str(path))[1].lower().lstrip(".")
    formats = FigureCanvasAgg(Figure()).get_supported_filetypes()
    if ext not in formats:
        raise ValueError(f"cannot write a picture to {path!r}: the name must end in one of "
                         f"{', '.join('.' + f for f in sorted(formats))}")


def save_tree(tree: Tree, path: str, *, dpi: int = 150, **kw) -> str:
    """Write the tree picture to ``path`` (format from the extension: .png, .pdf, .svg, ...); returns it."""
    _check_image_path(path)
    fig = plot_tree(tree, **kw)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return str(path)


def tree_image(tree: Tree, *, dpi: int = 100, **kw) -> np.ndarray:
    """The tree picture as an RGB ``uint8`` array ``[H, W, 3]`` (TensorBoard: ``dataformats="HWC"``)."""
    fig = plot_tree(tree, **kw)
    fig.set_dpi(dpi)
    canvas = fig.canvas
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[..., :3])


def picture_options(model: Any = None, config: Any = None) -> dict:
    """The keyword arguments of a run's tree picture (:func:`draw_tree`): the model's action names, and the
    search's root rule, ``gamma`` and ``kappa`` (an AcT ``SearchConfig``; POMCP's config has none of them).
    Shared by ``--plot-tree`` (:class:`LastTreePlot`) and ``--log-images`` (TensorBoard's ``images/tree``)."""
    kw: dict = {}
    if model is not None:
        kw["action_labels"] = list(model.actions)
    if config is not None:
        kw["rule"], kw["gamma"], kw["kappa"] = config.root_action, config.gamma, config.kappa
    return kw


class LastTreePlot:
    """``on_decision`` callback for :func:`torchact.agent.run_episode`: keep the last tree, save it at the end.

    Checks up front that matplotlib is installed and that ``path`` names a picture format, so a run does not
    fail after the work is done. ``save()`` writes the tree of the last decision seen; with
    ``autosave=True`` every call saves at once (the CLI's ``--plot-tree FILE.png``: the hook runs wherever
    the episode runs, worker processes included, so the file always holds the latest decision's tree).
    """

    def __init__(self, path: str, model: Any = None, config: Any = None, *, autosave: bool = False, **kw):
        _check_image_path(path)
        self.path = str(path)
        self.model = model
        self.kw = {**picture_options(model, config), **kw}
        self.autosave = autosave
        self.last: Optional[tuple[int, Any]] = None
        self.decisions = 0

    def __call__(self, t: int, result: Any, belief: Any = None) -> None:
        self.last = (t, result)
        self.decisions += 1
        if self.autosave:
            self.save()

    def save(self) -> Optional[str]:
        """Write the last tree (returns the path), or ``None`` if no decision was made."""
        if self.last is None:
            return None
        t, res = self.last
        names = self.kw.get("action_labels")
        act = names[res.action] if names else str(res.action)
        kw = dict(self.kw)
        kw["title"] = kw.get("title") or f"last decision (step {t + 1}): {act}"
        return save_tree(res.tree, self.path, **kw)


# --------------------------------------------------------------------------------------------------
# AND-OR trees: the sophisticated search's (torchact.tree.AndOrTree) and POMCP's (torchact.pomcp.POMCPTree)
# --------------------------------------------------------------------------------------------------
def and_or_graph(tree: Any, *, gamma: float = 1.0) -> dict:
    """The tree as a plain AND-OR graph, for :func:`draw_and_or`: ``or_children[v] = [edge, ...]`` (action
    nodes under belief/history ``v``), per edge ``action``, ``value`` and ``share`` (the chance of taking
    it at its node: ``softmax(-gamma Q)`` for the sophisticated search, visit share for POMCP) and
    ``children = [(node, p)]`` with ``p`` the outcome probability ``P(o | b, a)`` (sophisticated) or the
    share of the action's visits that went to that observation (POMCP); ``value_name`` says what the values
    are and which way is better."""
    from .tree import UNVISITED, AndOrTree

    out: dict = {"or_children": {}, "edges": {}, "depth": {}}
    if isinstance(tree, AndOrTree):
        n = tree.num_nodes
        out["value_name"] = "Q (nats, lower is better)"
        for v in range(n):
            out["depth"][v] = int(tree.depth[v])
            es = [int(e) for e in tree.edge[v].tolist() if e != UNVISITED]
            out["or_children"][v] = es
            if not es:
                continue
            share = torch.softmax(-gamma * tree.Q[es], 0).tolist()
            for e, s in zip(es, share):
                start, k = int(tree.child_start[e]), int(tree.n_child[e])
                out["edges"][e] = {"action": int(tree.e_action[e]), "value": float(tree.Q[e]), "share": s,
                                   "children": [(c, float(tree.prob[c])) for c in range(start, start + k)]}
        return out
    if hasattr(tree, "aN") and hasattr(tree, "hN"):  # POMCP's history tree
        U = tree.num_actions
        out["value_name"] = "V (return, higher is better)"
        kids: dict = {}
        for (anode, _key), h in tree.children.items():
            kids.setdefault(anode, []).append(h)
        for v in range(tree.num_nodes):
            out["depth"][v] = int(tree.depth[v])
            es = [v * U + a for a in range(U) if tree.aN[v * U + a] > 0]
            out["or_children"][v] = es
            tot = sum(tree.aN[e] for e in es) or 1
            for e in es:
                ch = sorted(kids.get(e, []))
                out["edges"][e] = {"action": e % U, "value": float(tree.aV[e]), "share": tree.aN[e] / tot,
                                   "children": [(h, tree.hN[h] / max(tree.aN[e], 1)) for h in ch]}
        return out
    raise TypeError(f"no AND-OR picture for a {type(tree).__name__}")


def draw_and_or(ax: Any, tree: Any, *, action_labels: Optional[Sequence[str]] = None, gamma: float = 1.0,
                max_depth: Optional[int] = 3, max_nodes: Optional[int] = 120, cmap: str = "viridis_r",
                title: Optional[str] = None, colorbar: bool = True, **_: Any) -> Any:
    """Draw an AND-OR tree (:func:`and_or_graph`) into ``ax``: belief/history nodes as circles, action nodes
    as squares coloured by their value and labelled with the action, the edge into an action as wide as its
    share at the node, and each outcome edge labelled with its probability. The drawn part is the
    ``max_nodes`` belief nodes most likely reached (product of shares and outcome probabilities) down to
    ``max_depth`` decisions. Other keywords (``rule``, ``kappa``: the paper tree's) are ignored."""
    require_matplotlib()
    g = and_or_graph(tree, gamma=gamma)
    if not g["or_children"]:
        raise ValueError("the tree is empty")
    U = max([e["action"] for e in g["edges"].values()] + [0]) + 1
    names = list(action_labels) if action_labels is not None else [f"u{u}" for u in range(U)]
    reach = {ROOT: 1.0}
    order = [ROOT]
    frontier = [ROOT]
    while frontier:  # breadth first; children are never more likely than their parents
        nxt = []
        for v in frontier:
            if max_depth is not None and g["depth"][v] >= max_depth:
                continue
            for e in g["or_children"].get(v, []):
                ed = g["edges"][e]
                for c, p in ed["children"]:
                    reach[c] = reach[v] * ed["share"] * p
                    nxt.append(c)
        order += nxt
        frontier = nxt
    keep = set(sorted(order, key=lambda v: (-reach[v], g["depth"][v], v))[:max_nodes or len(order)])
    keep.add(ROOT)
    pos_or: dict = {}
    pos_and: dict = {}
    next_x = [0.0]

    def place(v: int) -> float:
        xs = []
        for e in g["or_children"].get(v, []):
            ch = [c for c, _ in g["edges"][e]["children"] if c in keep]
            if v in keep and (max_depth is None or g["depth"][v] < max_depth):
                cx = [place(c) for c in ch]
                if cx:
                    x = (cx[0] + cx[-1]) / 2
                else:
                    x = next_x[0]
                    next_x[0] += 1.0
                pos_and[e] = (x, -2.0 * g["depth"][v] - 1)
                xs.append(x)
        if xs:
            x = (xs[0] + xs[-1]) / 2
        else:
            x = next_x[0]
            next_x[0] += 1.0
        pos_or[v] = (x, -2.0 * g["depth"][v])
        return x

    place(ROOT)
    from matplotlib.collections import LineCollection

    segs, widths, texts = [], [], []
    for v, pv in pos_or.items():
        for e in g["or_children"].get(v, []):
            if e not in pos_and:
                continue
            ed = g["edges"][e]
            segs.append([pv, pos_and[e]])
            widths.append(0.3 + 4.0 * ed["share"])
            for c, p in ed["children"]:
                if c in pos_or:
                    segs.append([pos_and[e], pos_or[c]])
                    widths.append(0.5)
                    mid = ((pos_and[e][0] + pos_or[c][0]) / 2, (pos_and[e][1] + pos_or[c][1]) / 2)
                    texts.append((mid, f"{p:.2f}"))
    if segs:
        ax.add_collection(LineCollection(segs, linewidths=widths, colors="0.4", zorder=1))
    es = list(pos_and)
    vals = np.array([g["edges"][e]["value"] for e in es]) if es else np.zeros(0)
    if "higher" in g["value_name"] and cmap.endswith("_r"):  # the good end keeps its colour (yellow)
        cmap = cmap[:-2]
    sc = None
    if es:
        sc = ax.scatter([pos_and[e][0] for e in es], [pos_and[e][1] for e in es], c=vals, cmap=cmap, marker="s",
                        s=40, edgecolors="k", linewidths=0.5, zorder=2)
    ax.scatter([p[0] for p in pos_or.values()], [p[1] for p in pos_or.values()], c="white", marker="o", s=30,
               edgecolors="k", linewidths=0.6, zorder=2)
    labelled = set(sorted(es, key=lambda e: -g["edges"][e]["share"])[:LABELS_SHOWN]) if len(es) > LABELS_SHOWN \
        else set(es)
    for e in es:
        if e in labelled:
            ax.annotate(names[g["edges"][e]["action"]], pos_and[e], xytext=(6, 0), textcoords="offset points",
                        ha="left", va="center", fontsize=6, zorder=3)
    for xy, t in texts[:4 * LABELS_SHOWN]:
        ax.annotate(t, xy, ha="center", va="center", fontsize=5, color="0.2", zorder=3,
                    bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.8})
    info = f"{len(pos_or)}/{len(g['or_children'])} belief nodes, {len(es)} action nodes"
    ax.set_title(f"{title}\n{info}" if title else info, fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    xs = [p[0] for p in pos_or.values()]
    ax.set_xlim(min(xs) - 0.8, max(xs) + 0.8)
    ax.set_ylim(min(p[1] for p in pos_or.values()) - 0.6, 0.5)
    for s in ("top", "right", "bottom", "left"):
        ax.spines[s].set_visible(False)
    if colorbar and sc is not None:
        cb = ax.figure.colorbar(sc, ax=ax, fraction=0.05, pad=0.02)
        cb.set_label(g["value_name"], fontsize=6)
        cb.ax.tick_params(labelsize=6)
    return sc
