"""Amortised EFE: a ``torch.nn.Module`` that stands in for EVAL of Algorithm 1 (design card, DESIGN §1).

The paper notes that EFE computations could be "approximated or amortised to reduce computational
demands" (section 3, "not explored in this article"; discussion). :class:`AmortisedEFE` implements the
:class:`~torchact.types.Evaluator` protocol with a small network, batched over every new node of an
iteration exactly like :class:`~torchact.evaluators.ExactEFE`, so the search needs no change at all.

**What the network predicts (the target).** Path integration (Algorithm 1, PATHINTEGRATION) makes a
node's value the running mean of the ``G_Delta = delta^tau' G(v_tau')`` backed up through it. We train the
network on what that mean reaches in a large exact search, expressed at the node's own depth:

    y(v) = (G_sum(v) / N(v)) / delta^tau(v)          (nodes with N(v) >= n_min, ``target="subtree"``)

The search multiplies whatever the evaluator returns by ``delta^tau`` (``G_Delta = delta^tau G``), so a
new leaf scored ``y`` enters its parent's running mean with the value its whole subtree would have
given: one evaluation looks further than one step. In practice ``y`` is the mean of the first ``h``
backups through the node (``train.data``, ``--horizon h``), so one evaluation stands for ``h`` exact
simulations. ``target="hybrid"`` predicts only what lies below the node: the first of those ``h`` backups
is the node's own ``G(v)`` (eq. 8), so ``y = G(v) / h + R(v)`` and the network learns ``R``; the evaluator
returns ``G(v) / h + net``, exact where exact is cheap, learned for the remainder. See ``docs/amortised.md``.

**Features** (:class:`FeatureLayout`): for the new node *and* its parent, each factor's marginal
(dense factors as the marginal itself; sparse, unfactorised factors through an ``EmbeddingBag`` of the
support weighted by the probabilities, i.e. a linear map of the belief that never densifies it), the
action one-hot ``[U]`` that led to the node, and the depth (``tau / d_max`` and a one-hot of ``tau``).
The parent matters for pre-action (reward-like) modalities such as RockSample's sampling outcome.

Checkpoints (:func:`save_checkpoint` / :func:`load_checkpoint`) hold the state dict, the target's
standardisation and a JSON record of the architecture, the problem and its sizes, a fingerprint of the
model's tables, the feature layout and the library version; loading uses ``torch.load(weights_only=True)``
and refuses a checkpoint that does not fit the problem, saying what differs.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import torch
from torch import nn

from .efe import efe
from .evaluators import register_evaluator
from .model import Belief, GenerativeModel

__all__ = ["FeatureLayout", "ValueNet", "AmortisedEFE", "CheckpointError", "features", "model_fingerprint",
           "model_signature", "save_checkpoint", "load_checkpoint", "TARGETS", "FORMAT"]

#: checkpoint format tag (bumped when the feature layout or the file changes meaning)
FORMAT = "torchact.amortised/1"
#: what the network can be trained to predict (see the module docstring)
TARGETS = ("subtree", "hybrid")


class CheckpointError(ValueError):
    """A checkpoint is malformed or does not fit the problem it is loaded for (the message says why)."""


# --------------------------------------------------------------------------------------------------
# Features
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FeatureLayout:
    """How a node becomes the network's input.

    sizes: factor sizes ``S_f``; dense: per factor, whether its marginal is fed as is (else embedded);
    num_actions: ``U``; max_depth: ``d_max`` (depth one-hot has ``d_max + 1`` slots, deeper is clamped).
    The dense block is ``[child marginals (dense factors) | parent marginals | action one-hot [U] |
    tau / d_max | depth one-hot [d_max + 1]]``; sparse factors come as padded ``(index, value)`` pairs.
    """

    sizes: tuple[int, ...]
    dense: tuple[bool, ...]
    num_actions: int
    max_depth: int

    @classmethod
    def for_model(cls, model: GenerativeModel, max_depth: int) -> "FeatureLayout":
        return cls(tuple(int(s) for s in model.sizes), tuple(bool(d) for d in model.dense), model.num_actions,
                   int(max_depth))

    @property
    def dense_width(self) -> int:
        return 2 * sum(s for s, d in zip(self.sizes, self.dense) if d) + self.num_actions + 1 + self.max_depth + 1

    @property
    def sparse_factors(self) -> list[int]:
        return [f for f, d in enumerate(self.dense) if not d]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["sizes"], d["dense"] = list(self.sizes), list(self.dense)
        d["dense_width"] = self.dense_width
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureLayout":
        return cls(tuple(d["sizes"]), tuple(d["dense"]), int(d["num_actions"]), int(d["max_depth"]))


def features(layout: FeatureLayout, parent: Belief, actions: torch.Tensor, child: Belief, depth: torch.Tensor
             ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
    """Network input for ``M`` nodes: ``(dense [M, layout.dense_width] float32, sparse)``.

    ``sparse`` holds, per sparse factor, child then parent, ``(index [M, K] int64, value [M, K] float32)``.
    """
    M = child.batch
    blocks = []
    for b in (child, parent):
        for f, d in enumerate(layout.dense):
            if d:
                blocks.append(b.val[f].to(torch.float32))                      # [M, S_f]
    blocks.append(nn.functional.one_hot(actions.long(), layout.num_actions).to(torch.float32))  # [M, U]
    dep = depth.long().clamp(0, layout.max_depth)
    blocks.append((dep.to(torch.float32) / layout.max_depth).unsqueeze(1))    # [M, 1]
    blocks.append(nn.functional.one_hot(dep, layout.max_depth + 1).to(torch.float32))  # [M, d_max + 1]
    dense = torch.cat(blocks, 1)
    sparse = []
    for f in layout.sparse_factors:
        for b in (child, parent):
            sparse.append((b.idx[f].long(), b.val[f].to(torch.float32)))
    if dense.shape != (M, layout.dense_width):
        raise ValueError(f"features: built {tuple(dense.shape)}, layout expects ({M}, {layout.dense_width}); "
                         f"the beliefs do not match the layout {layout}")
    return dense, sparse


# --------------------------------------------------------------------------------------------------
# The network
# --------------------------------------------------------------------------------------------------
class ValueNet(nn.Module):
    """An MLP on node features; sparse factors enter through a shared ``EmbeddingBag`` (one per factor).

    ``forward(dense [M, D], sparse) -> [M]`` in target units: the raw output is de-standardised with the
    training targets' mean and sd (buffers ``y_mean``, ``y_std``).
    """

    def __init__(self, layout: FeatureLayout, hidden: Sequence[int] = (128, 128), embed: int = 32):
        super().__init__()
        self.layout = layout
        self.hidden = tuple(int(h) for h in hidden)
        self.embed_dim = int(embed)
        self.embeds = nn.ModuleList(nn.EmbeddingBag(layout.sizes[f], self.embed_dim, mode="sum")
                                    for f in layout.sparse_factors)
        width = layout.dense_width + 2 * self.embed_dim * len(self.embeds)
        layers: list[nn.Module] = []
        for h in self.hidden:
            layers += [nn.Linear(width, h), nn.SiLU()]
            width = h
        layers.append(nn.Linear(width, 1))
        self.mlp = nn.Sequential(*layers)
        self.register_buffer("y_mean", torch.zeros(()))
        self.register_buffer("y_std", torch.ones(()))

    def forward(self, dense: torch.Tensor, sparse: Sequence[tuple[torch.Tensor, torch.Tensor]] = ()) -> torch.Tensor:
        parts = [dense]
        for j, (idx, val) in enumerate(sparse):  # child, parent for each sparse factor
            # sum_k val_k * E[idx_k]: a linear map of the sparse belief (padding has value 0)
            parts.append(self.embeds[j // 2](idx, per_sample_weights=val))
        x = torch.cat(parts, 1)
        return self.mlp(x).squeeze(1) * self.y_std + self.y_mean

    def architecture(self) -> dict:
        return {"class": "ValueNet", "hidden": list(self.hidden), "embed": self.embed_dim, "activation": "SiLU"}


# --------------------------------------------------------------------------------------------------
# The evaluator
# --------------------------------------------------------------------------------------------------
class AmortisedEFE:
    """An :class:`~torchact.types.Evaluator` backed by a trained :class:`ValueNet`.

    ``target="subtree"``: returns the network's prediction of the node's path-integrated value
    (undiscounted, at the node's depth). ``target="hybrid"``: returns ``own_weight`` times the exact ``G``
    of eq. (8) at the node (``1 / h``) plus the network's prediction of the remainder. Either way the
    search applies ``delta^tau``.
    """

    name = "amortised"

    def __init__(self, net: ValueNet, *, target: str = "subtree", own_weight: float = 1.0,
                 meta: Optional[dict] = None):
        if target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
        if not 0 < own_weight <= 1:
            raise ValueError(f"own_weight must be in (0, 1], got {own_weight}")
        self.net = net.eval()
        self.target = target
        self.own_weight = float(own_weight)
        self.meta = dict(meta or {})

    @property
    def layout(self) -> FeatureLayout:
        return self.net.layout

    def __call__(self, model: GenerativeModel, parent: Belief, actions: torch.Tensor, child: Belief,
                 depth: torch.Tensor) -> torch.Tensor:
        dense, sparse = features(self.layout, parent, actions, child, depth)
        with torch.inference_mode():
            g = self.net(dense, sparse).to(torch.float64)                     # [M]
        if self.target == "hybrid":
            # exact G(v) (eq. 8) with the weight of the node's own backup, plus the learned remainder
            g = g + self.own_weight * efe(model, parent, actions, child).to(torch.float64)
        return g

    def check_search(self, config: Any) -> None:
        """Refuse a search whose ``delta`` differs from the one the targets were generated with (the
        runner calls this once the search config is known)."""
        check_delta(self.meta, getattr(config, "delta", None), path=f"checkpoint {self.meta.get('path', '?')!r}")

    def __repr__(self) -> str:
        src = self.meta.get("path")
        return f"AmortisedEFE(target={self.target!r}{', path=' + repr(src) if src else ''})"


# --------------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------------
def model_signature(model: GenerativeModel) -> dict:
    """What a checkpoint must agree with: factor sizes, action names, modality sizes (JSON-able)."""
    return {"name": model.name, "factors": [[f.name, int(f.size)] for f in model.factors],
            "actions": list(model.actions), "modalities": [[m.name, int(m.size)] for m in model.modalities]}


def model_fingerprint(model: GenerativeModel) -> str:
    """sha256 of the model's tables (B, A, ln C, D): equal sizes with other tables or preferences differ."""
    h = hashlib.sha256()
    h.update(json.dumps(model_signature(model), sort_keys=True).encode())
    for t in [c.table for c in model.B] + [c.table for c in model.A]:
        h.update(t.index.contiguous().numpy().tobytes())
        h.update(t.prob.to(torch.float64).contiguous().numpy().round(12).tobytes())
    for x in list(model.lnC) + list(model.D):
        h.update(x.to(torch.float64).contiguous().numpy().round(12).tobytes())
    return h.hexdigest()


def _version() -> str:
    from . import __version__
    return __version__


def save_checkpoint(path: Union[str, Path], net: ValueNet, *, target: str, problem: Any, search: dict,
                    own_weight: float = 1.0, extra: Optional[dict] = None) -> dict:
    """Write ``path`` (a state dict + a JSON metadata string; ``weights_only`` loadable) and ``path.json``.

    ``problem``: the :class:`~problems.Problem` the data came from; ``search``: the search settings that
    generated the targets (``delta`` and ``backup`` define what the target means). Returns the metadata.
    """
    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    params = {k: v for k, v in dict(getattr(problem, "params", {}) or {}).items()
              if isinstance(v, (int, float, str, bool)) or v is None}
    meta = {
        "format": FORMAT,
        "library_version": _version(),
        "target": target,
        "own_weight": float(own_weight),
        "architecture": net.architecture(),
        "features": net.layout.to_dict(),
        "problem": {"name": problem.name, "params": params},
        "model": model_signature(problem.model),
        "model_fingerprint": model_fingerprint(problem.model),
        "search": dict(search),
        **(extra or {}),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": net.state_dict(), "meta_json": json.dumps(meta)}, path)
    Path(str(path) + ".json").write_text(json.dumps(meta, indent=2) + "\n")
    return meta


#: metadata a checkpoint must carry (key -> the sub-keys read from it)
_META_KEYS = {"format": (), "target": (), "architecture": ("class", "hidden", "embed"), "features": ("max_depth",),
              "problem": ("name", "params"), "model": (), "model_fingerprint": (), "search": ()}


def _load_failure(e: BaseException) -> str:
    """What went wrong in ``torch.load``, without torch's advice to retry with ``weights_only=False`` (which
    would execute whatever the file holds: never the right advice for a file that is not ours)."""
    text = str(e)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1].split("Check the documentation", 1)[0]
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and "weights_only" not in ln]
    detail = lines[0] if lines else ""
    return f"{type(e).__name__}{': ' + detail[:200] if detail else ''}"


def _read(path: Union[str, Path]) -> tuple[dict, dict]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"amortised checkpoint {str(path)!r} does not exist")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
        raise CheckpointError(f"{str(path)!r} is not a loadable torchact checkpoint ({_load_failure(e)}); "
                              f"checkpoints are written by python -m train.amortised") from None
    if not isinstance(blob, dict) or "state_dict" not in blob or "meta_json" not in blob:
        raise CheckpointError(f"{str(path)!r} is not a torchact amortised checkpoint (no state_dict/meta_json)")
    try:
        meta = json.loads(blob["meta_json"])
    except (TypeError, ValueError):
        raise CheckpointError(f"{str(path)!r}: its metadata (meta_json) is not a JSON string") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{str(path)!r}: its metadata is a JSON {type(meta).__name__}, not an object")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{str(path)!r}: checkpoint format {meta.get('format')!r}, this library reads {FORMAT!r}")
    missing = [k for k in _META_KEYS if k not in meta]
    missing += [f"{k}.{kk}" for k, sub in _META_KEYS.items() if k in meta for kk in sub
                if not isinstance(meta[k], dict) or kk not in meta[k]]
    if missing:
        raise CheckpointError(f"{str(path)!r}: its metadata lacks {', '.join(missing)} (not written by this "
                              f"library's save_checkpoint)")
    if not isinstance(blob["state_dict"], dict):
        raise CheckpointError(f"{str(path)!r}: state_dict is a {type(blob['state_dict']).__name__}, not a dict")
    return blob["state_dict"], meta


def check_delta(meta: dict, delta: Optional[float], *, path: str = "checkpoint") -> None:
    """Raise :class:`CheckpointError` if the targets were generated at another ``delta`` than the search's."""
    s = meta.get("search", {})
    if delta is not None and isinstance(s, dict) and "delta" in s and abs(float(s["delta"]) - float(delta)) > 1e-12:
        raise CheckpointError(f"{path}: targets were generated with delta={s['delta']}, the search uses "
                              f"delta={delta}; the target (a discounted subtree mean) would mean something else "
                              f"(run with --delta {s['delta']}, or train at this delta)")


def check_fit(meta: dict, problem: Any, *, path: str = "checkpoint", max_depth: Optional[int] = None,
              delta: Optional[float] = None) -> None:
    """Raise :class:`CheckpointError` naming what differs if the checkpoint was trained for another problem."""
    want = meta["problem"]
    sig = model_signature(problem.model)
    if want["name"] != problem.name:
        raise CheckpointError(f"{path} was trained for problem {want['name']!r} {want['params']}, "
                              f"not {problem.name!r}")
    if meta["model"] != sig:
        got = {k: v for k, v in dict(getattr(problem, "params", {}) or {}).items() if k in want["params"]}
        diff = {k: (want["params"][k], got.get(k)) for k in want["params"] if want["params"][k] != got.get(k)}
        raise CheckpointError(f"{path} was trained for {want['name']} with model sizes {meta['model']['factors']} "
                              f"and {len(meta['model']['actions'])} actions, but this problem's model has "
                              f"{sig['factors']} and {len(sig['actions'])} actions"
                              + (f" (options that differ, trained vs now: {diff})" if diff else ""))
    if meta["model_fingerprint"] != model_fingerprint(problem.model):
        got = dict(getattr(problem, "params", {}) or {})
        diff = {k: (v, got.get(k)) for k, v in want["params"].items() if got.get(k) != v}
        raise CheckpointError(f"{path} was trained for {want['name']} of the same sizes but different tables or "
                              f"preferences" + (f" (options that differ, trained vs now: {diff})" if diff else
                                                " (e.g. another layout, sensor or preference scale)"))
    layout = FeatureLayout.for_model(problem.model, meta["features"]["max_depth"])
    if layout != FeatureLayout.from_dict(meta["features"]):
        raise CheckpointError(f"{path}: feature layout {meta['features']} does not fit this model ({layout})")
    check_delta(meta, delta, path=path)


def load_checkpoint(path: Union[str, Path], problem: Any = None, *, delta: Optional[float] = None) -> AmortisedEFE:
    """Load an :class:`AmortisedEFE` (``torch.load(weights_only=True)``), checking it fits ``problem``."""
    state, meta = _read(path)
    if problem is not None:
        check_fit(meta, problem, path=f"checkpoint {str(path)!r}", delta=delta)
    arch = meta["architecture"]
    if arch.get("class") != "ValueNet":
        raise CheckpointError(f"{str(path)!r}: unknown architecture {arch.get('class')!r}")
    try:
        net = ValueNet(FeatureLayout.from_dict(meta["features"]), hidden=arch["hidden"], embed=arch["embed"])
    except (TypeError, KeyError, ValueError) as e:
        raise CheckpointError(f"{str(path)!r}: its metadata does not describe a network ({type(e).__name__}: {e})") from None
    try:
        net.load_state_dict(state)
    except (RuntimeError, TypeError, KeyError) as e:
        raise CheckpointError(f"{str(path)!r}: weights do not match the architecture in its metadata: {e}") from e
    meta["path"] = str(path)
    return AmortisedEFE(net, target=meta["target"], own_weight=float(meta.get("own_weight", 1.0)), meta=meta)


@register_evaluator("amortised")
def _build(problem, arg: Optional[str]) -> AmortisedEFE:
    """``--evaluator amortised:PATH`` (a checkpoint written by ``python -m train.amortised``)."""
    if not arg:
        raise ValueError("--evaluator amortised needs a checkpoint: amortised:PATH")
    # the search's delta is not known here (it is a search flag); the metadata records the training delta
    return load_checkpoint(arg, problem)
