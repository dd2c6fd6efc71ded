"""TensorBoard and progress-bar helpers for the runner (logging lives here and in run.py, never in search).

TensorBoard layout (cleanrl style): one run folder per run, ``{problem}__{tag}__{seed}__{unix time}``;
hyperparameters once, as a text table (``hyperparameters``) and through the HParams plugin; scalars
namespaced on **one step axis, the run's decision count** (decision ``k`` of the run is step ``k``,
1-based; an episode's scalars are logged at the step of its last decision):

- per decision: ``search/root_G``, ``search/tree_nodes``, ``search/max_depth``, ``search/policy_entropy``,
  ``search/simulations``, ``perf/simulations_per_s``, ``perf/evaluations_per_s``, and the histogram
  ``search/root_visits`` (bucket ``u`` holds the visit count of the root's child for action ``u``);
- per episode: ``episode/discounted_return``, ``episode/return``, ``episode/steps``, ``episode/simulations``;
- at the end: ``summary/discounted_return_mean`` (the HParams metric);
- with ``--log-images N``: ``images/root_belief`` and ``images/tree`` at every decision of every N-th episode.

Per-decision numbers are plain dicts (:func:`decision_stats`), so worker processes and Ray tasks can
compute them next to the search and send them back; only the main process writes events.
"""
from __future__ import annotations

import math
import sys
import time
from typing import Any, Optional, Sequence

import torch

__all__ = ["run_name", "decision_stats", "RunLogger", "hparams_table", "belief_image", "tree_image",
           "bars_enabled", "episode_bar", "SimulationBar"]

DECISION_SCALARS = ("search/root_G", "search/tree_nodes", "search/max_depth", "search/policy_entropy",
                    "search/simulations", "perf/simulations_per_s", "perf/evaluations_per_s")
EPISODE_SCALARS = ("episode/discounted_return", "episode/return", "episode/steps", "episode/simulations")


def run_name(problem: str, tag: str, seed: int, t: Optional[float] = None) -> str:
    """``{problem}__{tag}__{seed}__{time}`` (time in whole seconds since the epoch)."""
    safe = lambda s: "".join(c if c.isalnum() or c in "-_.=+" else "_" for c in str(s))
    return f"{safe(problem)}__{safe(tag)}__{seed}__{int(time.time() if t is None else t)}"


def tag_name(name: str) -> str:
    """An action name as a TensorBoard tag part (``/`` and spaces would nest or split the tag)."""
    return "".join(c if c.isalnum() or c in "-_.:" else "_" for c in str(name)) or "_"


def decision_stats(res: Any, *, images: Optional[dict] = None, actions: Optional[Sequence[str]] = None
                   ) -> dict[str, Any]:
    """The numbers logged for one decision, from a planner's result (``.policy``, ``.stats``, ``.tree``).

    ``visits`` is ``[U]``: the visit count of the root's child per action (0 where not expanded).
    ``actions``: the model's action names (TensorBoard's ``search/root_q/<name>`` tags), kept as ``actions``.
    """
    st = res.stats
    p = res.policy.to(torch.float64)
    nz = p[p > 0]
    d: dict[str, Any] = {
        "root_G": float(st.get("root_G", math.nan)),
        "tree_nodes": int(st.get("tree_nodes", 0)),
        "max_depth": int(st.get("max_depth", 0)),
        "policy_entropy": float(-(nz * nz.log()).sum()),
        "simulations": int(st.get("simulations", 0)),
        "evaluations": int(st.get("evaluations", 0)),
        "seconds": float(st.get("seconds", 0.0)),
    }
    tree = getattr(res, "tree", None)
    if tree is not None and hasattr(tree, "root_visits"):
        d["visits"] = tree.root_visits().tolist()
    q = getattr(res, "q", None)
    if q is not None:
        d["q"] = [None if math.isnan(x) else x for x in q.tolist()]
    for k in ("tree_edges", "outcomes_per_edge", "dropped_mass"):  # the sophisticated search's own
        if k in st:
            d[k] = float(st[k])
    if actions is not None:
        d["actions"] = list(actions)
    if images:
        d["images"] = images
    return d


def hparams_table(hp: dict[str, Any]) -> str:
    """A markdown table ``| parameter | value |`` (TensorBoard's text plugin renders it)."""
    rows = "\n".join(f"| {k} | {v} |" for k, v in sorted(hp.items()))
    return "| parameter | value |\n|---|---|\n" + rows


def _hp_value(v: Any):
    if isinstance(v, bool) or isinstance(v, (int, float, str)):
        return v
    return str(v)


class RunLogger:
    """One TensorBoard run: ``RunLogger(logdir, name, hparams)``; then :meth:`decision`, :meth:`episode`,
    :meth:`close`. Reopening the same folder (``--resume``) appends a new event file; steps continue."""

    def __init__(self, logdir: str, name: str, hparams: dict[str, Any], *, log_hparams: bool = True):
        from torch.utils.tensorboard import SummaryWriter
        from torch.utils.tensorboard.summary import hparams as hp_summary

        import os

        self.path = os.path.join(logdir, name)
        self.writer = SummaryWriter(log_dir=self.path)
        if log_hparams:
            hp = {k: _hp_value(v) for k, v in hparams.items()}
            self.writer.add_text("hyperparameters", hparams_table(hp), 0)
            exp, ssi, sei = hp_summary(hp, {"summary/discounted_return_mean": math.nan,
                                            "episode/discounted_return": math.nan})
            fw = self.writer._get_file_writer()
            for s in (exp, ssi, sei):
                fw.add_summary(s)

    def decision(self, step: int, d: dict[str, Any]) -> None:
        w = self.writer
        for k in ("root_G", "tree_nodes", "max_depth", "policy_entropy", "simulations", "tree_edges",
                  "outcomes_per_edge", "dropped_mass"):
            if k in d:
                w.add_scalar(f"search/{k}", d[k], step)
        names = d.get("actions")
        for a, qa in enumerate(d.get("q") or []):
            if qa is not None:
                w.add_scalar(f"search/root_q/{tag_name(names[a]) if names else a}", qa, step)
        sec = max(d["seconds"], 1e-9)
        w.add_scalar("perf/simulations_per_s", d["simulations"] / sec, step)
        w.add_scalar("perf/evaluations_per_s", d["evaluations"] / sec, step)
        v = d.get("visits")
        if v:
            U = len(v)
            n = float(sum(v))
            w.add_histogram_raw("search/root_visits", min=0.0, max=float(U - 1), num=n,
                                sum=float(sum(u * c for u, c in enumerate(v))),
                                sum_squares=float(sum(u * u * c for u, c in enumerate(v))),
                                bucket_limits=[u + 0.5 for u in range(U)], bucket_counts=list(v),
                                global_step=step)
        for tag, img in (d.get("images") or {}).items():
            w.add_image(f"images/{tag}", img, step, dataformats="HWC")

    def episode(self, step: int, rec: dict[str, Any]) -> None:
        w = self.writer
        w.add_scalar("episode/discounted_return", rec["discounted_return"], step)
        w.add_scalar("episode/return", rec["return"], step)
        w.add_scalar("episode/steps", rec["steps"], step)
        w.add_scalar("episode/simulations", rec["simulations"], step)
        w.flush()

    def summary(self, step: int, s: dict[str, Any]) -> None:
        if s.get("episodes"):
            self.writer.add_scalar("summary/discounted_return_mean", s["discounted_return_mean"], step)

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()


# ---------------------------------------------------------------------------------------------------
# pictures (matplotlib, imported on use)
# ---------------------------------------------------------------------------------------------------
def _figure_array(fig) -> "Any":
    import numpy as np

    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()  # [H, W, 3] uint8
    import matplotlib.pyplot as plt

    plt.close(fig)
    return img


def _pyplot():
    try:
        import matplotlib
        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError("--log-images needs matplotlib: pip install 'torchact[plots]'") from None
    return plt


def belief_image(model: Any, belief: Any, *, max_states: int = 64):
    """Bar charts of the root belief, one panel per factor (the ``max_states`` most probable states)."""
    plt = _pyplot()
    dense = belief.dense(model.sizes)
    F = len(dense)
    fig, axes = plt.subplots(F, 1, figsize=(6, 1.6 * F + 0.6), squeeze=False)
    for f, (ax, p) in enumerate(zip(axes[:, 0], dense)):
        p = p[0].to(torch.float64)
        if p.numel() > max_states:
            top = torch.topk(p, max_states).indices.sort().values
            ax.bar(range(len(top)), p[top].tolist())
            ax.set_xticks(range(len(top)))
            ax.set_xticklabels([str(int(i)) for i in top], fontsize=5, rotation=90)
        else:
            ax.bar(range(p.numel()), p.tolist())
        name = getattr(model.factors[f], "name", f"factor {f}")
        ax.set_ylabel(name, fontsize=7)
        ax.set_ylim(0, 1)
    axes[0, 0].set_title("root belief", fontsize=8)
    fig.tight_layout()
    return _figure_array(fig)


def tree_image(tree: Any, **kw):
    """The search tree as an RGB ``[H, W, 3]`` array: :func:`torchact.viz.tree_image` (one picture for all uses)."""
    _pyplot()  # the helpful error when matplotlib is missing
    from .viz import tree_image as _tree_image

    return _tree_image(tree, **kw)


# ---------------------------------------------------------------------------------------------------
# progress bars (tqdm)
# ---------------------------------------------------------------------------------------------------
def bars_enabled(quiet: bool) -> bool:
    """Bars only on a terminal and without ``--quiet``."""
    return not quiet and sys.stdout.isatty()


def episode_bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="ep", desc="episodes", disable=not enabled, dynamic_ncols=True,
                file=sys.stdout)


class SimulationBar:
    """The inner bar over the simulations of one decision: created on the decision's first progress call,
    shown only if the decision runs longer than ``delay`` seconds, closed by :meth:`close` after it."""

    def __init__(self, total: Optional[int], enabled: bool, delay: float = 1.0):
        self.total, self.enabled, self.delay = total, enabled, delay
        self.bar = None

    def __call__(self, n: int) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, unit="sim", desc="simulations", leave=False, delay=self.delay,
                            position=1, dynamic_ncols=True, file=sys.stdout)
        self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
