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
``--plot-tree FILE.png``).
"""
from __future__ import annotations

import os
from typing import Any, Optional, Sequence

import numpy as np
import torch

from .tree import ROOT, Tree

__all__ = ["select_nodes", "tree_layout", "draw_tree", "plot_tree", "save_tree", "tree_image", "LastTreePlot",
           "require_matplotlib"]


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
        self.kw = dict(kw)
        if model is not None:
            self.kw.setdefault("action_labels", list(model.actions))
        if config is not None:
            self.kw.setdefault("rule", config.root_action)
            self.kw.setdefault("gamma", config.gamma)
            self.kw.setdefault("kappa", config.kappa)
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
