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
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import torch
from torch import nn

from .efe import efe
from .evaluators import register_evaluator
from .model import Belief, GenerativeModel

__all__ = ["FeatureLayout", "ValueNet", "AmortisedEFE", "CheckpointError", "features", "model_fingerprint",
           "AmortisedLeaf", "LeafNet", "MarginalFeatures", "RockFeatures", "leaf_features_for", "leaf_net_for",
           "model_identity", "save_leaf_checkpoint", "load_leaf_checkpoint", "LEAF_FORMAT",
           "model_signature", "save_checkpoint", "load_checkpoint", "TARGETS", "FORMAT", "RockStepFeatures",
           "rock_step_features", "STEP_SCALE", "PROXIMITY", "POOLS", "ACTIVATIONS", "SIZE_FREE_OPTIONS"]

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
    for c in model.B + model.A:
        if c.gated is not None:   # a gated likelihood: its own tables (its joint table may not fit in memory)
            g = c.gated
            h.update(g.select.contiguous().numpy().tobytes())
            h.update(g.product.contiguous().numpy().tobytes())
            for t in (g.local, g.allow):
                h.update(t.to(torch.float64).contiguous().numpy().round(12).tobytes())
            continue
        t = c.table
        h.update(t.index.contiguous().numpy().tobytes())
        h.update(t.prob.to(torch.float64).contiguous().numpy().round(12).tobytes())
    for x in list(model.lnC) + list(model.D):
        h.update(x.to(torch.float64).contiguous().numpy().round(12).tobytes())
    return h.hexdigest()


def _version() -> str:
    from .version import __version__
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


def load_failure(e: BaseException) -> str:
    """What went wrong in ``torch.load``, without torch's advice to retry with ``weights_only=False`` (which
    would execute whatever the file holds: never the right advice for a file that is not ours)."""
    text = str(e)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1].split("Check the documentation", 1)[0]
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and "weights_only" not in ln]
    detail = lines[0] if lines else ""
    return f"{type(e).__name__}{': ' + detail[:200] if detail else ''}"


def _read(path: Union[str, Path], fmt: str = FORMAT, keys: Optional[dict] = None) -> tuple[dict, dict]:
    path = Path(path)
    keys = _META_KEYS if keys is None else keys
    if path.is_dir():
        raise CheckpointError(f"amortised checkpoint {str(path)!r} is a directory; give the checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"amortised checkpoint {str(path)!r} does not exist")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
        raise CheckpointError(f"{str(path)!r} is not a loadable torchact checkpoint ({load_failure(e)}); "
                              f"checkpoints are written by python -m train.amortised") from None
    if not isinstance(blob, dict) or "state_dict" not in blob or "meta_json" not in blob:
        raise CheckpointError(f"{str(path)!r} is not a torchact amortised checkpoint (no state_dict/meta_json)")
    try:
        meta = json.loads(blob["meta_json"])
    except (TypeError, ValueError):
        raise CheckpointError(f"{str(path)!r}: its metadata (meta_json) is not a JSON string") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{str(path)!r}: its metadata is a JSON {type(meta).__name__}, not an object")
    if meta.get("format") != fmt:
        raise CheckpointError(f"{str(path)!r}: checkpoint format {meta.get('format')!r}, expected {fmt!r}")
    missing = [k for k in keys if k not in meta]
    missing += [f"{k}.{kk}" for k, sub in keys.items() if k in meta for kk in sub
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


def _format_of(path: Union[str, Path]) -> Optional[str]:
    """The format tag in ``path.json`` beside a checkpoint (None if absent or unreadable)."""
    try:
        return json.loads(Path(str(path) + ".json").read_text()).get("format")
    except (OSError, ValueError, AttributeError):
        pass
    try:
        return json.loads(torch.load(path, map_location="cpu", weights_only=True)["meta_json"]).get("format")
    except Exception:  # noqa: BLE001 - _read reports what is wrong with the file
        return None


@register_evaluator("amortised")
def _build(problem, arg: Optional[str]):
    """``--evaluator amortised:PATH`` (a checkpoint written by ``python -m train.amortised``): an
    :class:`AmortisedEFE`, or an :class:`AmortisedLeaf` for a leaf-value checkpoint (``--target leaf``);
    ``amortised:PATH@mix=W`` the leaf averaged with the rollout leaf (:meth:`AmortisedLeaf.set_mix`)."""
    if not arg:
        raise ValueError("--evaluator amortised needs a checkpoint: amortised:PATH")
    path, sep, opt = arg.rpartition("@mix=")
    if sep:  # amortised:PATH@mix=W: the mixed leaf (AmortisedLeaf.set_mix), a leaf checkpoint's option only
        if _format_of(path) != LEAF_FORMAT and Path(path).is_file():
            raise ValueError(f"--evaluator amortised:{arg}: @mix=W applies to a leaf-value checkpoint "
                             f"(train.amortised --target leaf); {path!r} is not one")
        return load_leaf_checkpoint(path, problem).set_mix(opt)
    if _format_of(arg) == LEAF_FORMAT:
        return load_leaf_checkpoint(arg, problem)  # bound to the search by the runner's check_search
    # the search's delta is not known here (it is a search flag); the metadata records the training delta
    return load_checkpoint(arg, problem)


# ==================================================================================================
# The leaf value of the sophisticated search (issue 17)
# ==================================================================================================
#: checkpoint format tag of a leaf-value network
LEAF_FORMAT = "torchact.amortised-leaf/1"


def _remaining_block(remaining: torch.Tensor, dmax: int) -> torch.Tensor:
    """``[r / d_max | one-hot r (d_max + 1)]`` for the remaining steps ``r = d_max - depth``."""
    r = remaining.long().clamp(0, dmax)
    return torch.cat([(r.to(torch.float32) / dmax).unsqueeze(1),
                      nn.functional.one_hot(r, dmax + 1).to(torch.float32)], 1)


class MarginalFeatures:
    """Generic leaf features: every factor's marginal (dense factors only) and the remaining steps."""

    kind = "marginals"

    def __init__(self, sizes: Sequence[int], max_depth: int):
        self.sizes, self.max_depth = tuple(int(s) for s in sizes), int(max_depth)

    @classmethod
    def for_problem(cls, problem: Any, max_depth: int) -> "MarginalFeatures":
        m = problem.model
        if not all(m.dense):
            raise CheckpointError(f"{problem.name}: the generic leaf features need dense factors; "
                                  f"factors {[f.name for f, d in zip(m.factors, m.dense) if not d]} are sparse")
        return cls(m.sizes, max_depth)

    @property
    def width(self) -> int:
        return sum(self.sizes) + self.max_depth + 2

    def __call__(self, belief: Belief, remaining: torch.Tensor) -> tuple[torch.Tensor, None]:
        x = torch.cat([v.to(torch.float32) for v in belief.val] + [_remaining_block(remaining, self.max_depth)], 1)
        return x, None

    def to_dict(self) -> dict:
        return {"kind": self.kind, "sizes": list(self.sizes), "max_depth": self.max_depth}


class RockFeatures:
    """RockSample leaf features that do not depend on the layout's identity, so one network serves random
    layouts: per rock ``[P(good), dx / n, dy / n, |dx| + |dy| / 2n, on the rock]`` (rock minus the rover's
    expected cell), and globally ``[E x / n, E y / n, P(exit), (n - E x) / n | remaining steps]``. Works on
    the unfactorised model (rock qualities read off the sparse joint support) and the factorised one."""

    kind = "rocksample"
    per_rock = 5

    def __init__(self, n: int, k: int, rocks: Sequence[Sequence[int]], factorised: bool, max_depth: int):
        self.n, self.k, self.factorised, self.max_depth = int(n), int(k), bool(factorised), int(max_depth)
        self.rx = torch.tensor([float(r[0]) for r in rocks])
        self.ry = torch.tensor([float(r[1]) for r in rocks])
        # per state of the position (factorised) or joint (unfactorised) factor: [x / n, y / n, exit, good bits]
        cells, Q = n * n, 1 << k
        S = cells + 1 if factorised else cells * Q + 1
        s = torch.arange(S)
        pos = s if factorised else torch.where(s < cells * Q, s // Q, torch.full_like(s, cells))
        inside = pos < cells
        cols = [torch.where(inside, pos % n, 0).float() / n, torch.where(inside, pos // n, 0).float() / n,
                (~inside).float()]
        if not factorised:
            q = torch.where(s < cells * Q, s % Q, torch.zeros_like(s))
            cols += [((q >> (k - 1 - i)) & 1).float() for i in range(k)]   # rock i's bit (_bit's order)
        self.table = torch.stack(cols, 1)                                     # [S, 3 (+ k)]

    @classmethod
    def for_problem(cls, problem: Any, max_depth: int) -> "RockFeatures":
        lay = dict(getattr(problem, "params", {}) or {}).get("layout_cells")
        if not lay:
            raise CheckpointError(f"{problem.name}: no layout_cells in the problem's params")
        factorised = len(problem.model.factors) > 1
        return cls(lay["n"], len(lay["rocks"]), lay["rocks"], factorised, max_depth)

    @property
    def global_width(self) -> int:
        return 4 + self.max_depth + 2

    def moments(self, belief: Belief) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``E x / n, E y / n`` (the exit weighs 0), ``P(exit)`` ``[M]`` and ``P(good)`` ``[M, k]`` of a belief."""
        s, v = belief.idx[0], belief.val[0].to(torch.float32)
        # expectations under the belief of the per-state table: one gather and one contraction
        m = torch.einsum("mk,mkc->mc", v, self.table[s]) if s is not None else v @ self.table   # [M, 3 (+ k)]
        if self.factorised:
            good = torch.stack([belief.val[1 + i][:, 1] for i in range(self.k)], 1).to(torch.float32)   # [M, k]
        else:
            good = m[:, 3:]
        return m[:, 0], m[:, 1], m[:, 2], good

    def __call__(self, belief: Belief, remaining: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ex, ey, p_exit, good = self.moments(belief)
        dx = self.rx / self.n - ex.unsqueeze(1)                                    # [M, k]
        dy = self.ry / self.n - ey.unsqueeze(1)
        dist = (dx.abs() + dy.abs()) / 2
        rock = torch.stack([good, dx, dy, dist, (dist < 1e-4).float()], 2)          # [M, k, 5] (cells are 1 / 2n apart)
        glob = torch.cat([ex.unsqueeze(1), ey.unsqueeze(1), p_exit.unsqueeze(1), (1 - ex).unsqueeze(1),
                          _remaining_block(remaining, self.max_depth)], 1)
        return glob, rock

    def to_dict(self) -> dict:
        return {"kind": self.kind, "n": self.n, "k": self.k, "factorised": self.factorised,
                "max_depth": self.max_depth}


#: the distance scale of :func:`rock_step_features` (cells): features in steps, not in fractions of ``n``
STEP_SCALE = 10.0
#: the per-step proximity factor of :func:`rock_step_features` (a fixed feature transform, not the search's delta)
PROXIMITY = 0.95


def rock_step_features(ex: torch.Tensor, ey: torch.Tensor, p_exit: torch.Tensor, good: torch.Tensor,
                       rx: torch.Tensor, ry: torch.Tensor, n: int, remaining: torch.Tensor, max_depth: int,
                       dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """RockSample leaf features in *steps* (issue 27), so that one network serves every size: per rock
    ``[P(good), dx / S, dy / S, d / S, on the rock, (n - x_rock) / S, q^d, P(good) q^d]`` with ``d`` the
    Manhattan distance from the rover's expected cell (in cells), ``S`` = :data:`STEP_SCALE` and
    ``q`` = :data:`PROXIMITY`; globally ``[P(exit), (n - E x) / S, q^(n - E x), n / S, k / S | remaining]``
    (the steps to the exit on the east edge; ``n`` and ``k`` because the preferences' constants depend on
    ``k``). ``ex, ey`` are in cells, ``good [M, k]``, ``rx, ry [k]`` (or ``[M, k]``: a layout per row); float32 ``glob [M, 5 + d_max + 2]``,
    ``rock [M, k, 8]``. The one definition: the featuriser (:class:`RockStepFeatures`) and the training
    rows (``train.selfplay``) both call it; the search's leaves take the same numbers from
    :mod:`torchact.feature_kernel` (held to this function at ``dtype=torch.float64`` to 1e-12)."""
    ex, ey, p_exit, good = (x.to(dtype) for x in (ex, ey, p_exit, good))
    dx = rx.to(dtype) - ex.unsqueeze(1)                                       # [M, k] (cells)
    dy = ry.to(dtype) - ey.unsqueeze(1)
    d = dx.abs() + dy.abs()
    near = PROXIMITY ** d
    to_exit = (n - rx.to(dtype)).expand_as(d)
    rock = torch.stack([good, dx / STEP_SCALE, dy / STEP_SCALE, d / STEP_SCALE, (d < 1e-3).to(dtype),
                        to_exit / STEP_SCALE, near, good * near], 2)
    steps_out = n - ex
    k = good.shape[1]
    glob = torch.cat([p_exit.unsqueeze(1), (steps_out / STEP_SCALE).unsqueeze(1), (PROXIMITY ** steps_out).unsqueeze(1),
                      torch.full_like(ex, n / STEP_SCALE).unsqueeze(1), torch.full_like(ex, k / STEP_SCALE).unsqueeze(1),
                      _remaining_block(remaining, max_depth).to(dtype)], 1)
    return glob, rock


class RockStepFeatures(RockFeatures):
    """:func:`rock_step_features` of a RockSample belief (factorised or not, as :class:`RockFeatures`): a
    network on them is free of the size and the layout (``size_free`` checkpoints)."""

    kind = "rocksample-steps"
    per_rock = 8
    size_free = True

    @property
    def global_width(self) -> int:
        return 5 + self.max_depth + 2

    def __call__(self, belief: Belief, remaining: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """float32 ``(glob, rock)``: :meth:`one_pass` where it applies, else :meth:`reference`."""
        f64 = self.one_pass(belief, remaining)
        if f64 is None:
            return self.reference(belief, remaining)
        return f64[0].to(torch.float32), f64[1].to(torch.float32)

    _rxy = None

    def one_pass(self, belief: Belief, remaining: torch.Tensor) -> Optional[tuple[torch.Tensor, torch.Tensor]]:
        """float64 ``(glob, rock)`` in one pass over the belief arrays (:mod:`torchact.feature_kernel`, issue 27
        item 3) on the factorised model (dense rock marginals), else ``None``."""
        if not self.factorised or any(belief.idx[1 + i] is not None or belief.val[1 + i].shape[1] != 2
                                      for i in range(self.k)):
            return None
        from .feature_kernel import rock_features
        if self._rxy is None:
            self._rxy = (self.rx.to(torch.float64).numpy().copy(), self.ry.to(torch.float64).numpy().copy())
        return rock_features(belief.val[0], belief.idx[0], belief.val[1:1 + self.k], *self._rxy, self.n,
                             remaining, self.max_depth, STEP_SCALE, PROXIMITY)

    def reference(self, belief: Belief, remaining: torch.Tensor, dtype: torch.dtype = torch.float32
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """The torch path (:meth:`RockFeatures.moments` and :func:`rock_step_features`): any model of the
        family; the definition the fast path is tested against, and the cost benchmark's "before"."""
        ex, ey, p_exit, good = self.moments(belief)
        return rock_step_features(ex * self.n, ey * self.n, p_exit, good, self.rx, self.ry, self.n, remaining,
                                  self.max_depth, dtype)


_FEATURES = {"marginals": MarginalFeatures, "rocksample": RockFeatures, "rocksample-steps": RockStepFeatures}


def leaf_features_for(problem: Any, max_depth: int, kind: Optional[str] = None):
    """The featuriser for ``problem`` (RockSample's layout-free one for ``rocksample``, else the marginals)."""
    kind = kind or ("rocksample" if problem.name == "rocksample" else "marginals")
    if kind not in _FEATURES:
        raise CheckpointError(f"unknown leaf feature kind {kind!r}; known: {sorted(_FEATURES)}")
    return _FEATURES[kind].for_problem(problem, max_depth)


class LeafNet(nn.Module):
    """``V(b, r) / h(r)``: the per-step value of a belief with ``r`` steps to go (``h(r) = sum_{j<r} delta^j``).

    ``kind="mlp"`` on the global features; ``kind="sets"`` (RockSample): a per-rock encoder ``phi`` on
    ``[rock features | global]``, mean-pooled over rocks, and ``rho`` on ``[pool | global]``, so the network
    is invariant to the order of the rocks and to their identity. Output de-standardised with the training
    targets' mean and sd (buffers).
    """

    def __init__(self, kind: str, global_width: int, per_rock: int = 0, hidden: Sequence[int] = (64, 64),
                 pool: str = "mean", activation: str = "SiLU"):
        super().__init__()
        if kind not in ("mlp", "sets"):
            raise ValueError(f"LeafNet kind must be 'mlp' or 'sets', got {kind!r}")
        if pool not in POOLS:
            raise ValueError(f"LeafNet pool must be one of {POOLS}, got {pool!r}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"LeafNet activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        self.kind, self.global_width, self.per_rock, self.pool = kind, int(global_width), int(per_rock), pool
        self.activation = activation
        self.hidden = tuple(int(h) for h in hidden)

        def mlp(width: int, out: Optional[int]) -> nn.Sequential:
            layers: list[nn.Module] = []
            for h in self.hidden:
                layers += [nn.Linear(width, h), ACTIVATIONS[activation]()]
                width = h
            if out is not None:
                layers.append(nn.Linear(width, out))
            return nn.Sequential(*layers)

        if kind == "sets":
            self.phi = mlp(self.per_rock + self.global_width, None)
            self.rho = mlp(self.hidden[-1] * (2 if pool == "mean+sum" else 1) + self.global_width, 1)
        else:
            self.rho = mlp(self.global_width, 1)
        self.register_buffer("y_mean", torch.zeros(()))
        self.register_buffer("y_std", torch.ones(()))

    def forward(self, glob: torch.Tensor, rock: Optional[torch.Tensor] = None, padded: bool = True) -> torch.Tensor:
        """The value (target units). ``phi``'s first layer on ``[rock | glob]`` is split into its rock columns
        on ``[M, k, per_rock]`` and its global columns on ``[M, G]`` once per row, broadcast over the rocks: the
        same map as :meth:`reference_forward` without repeating the global features ``k`` times (issue 27,
        item 3: the leaf is on the search's hot path). ``padded=False`` promises that no row has absent rocks
        (a featuriser's own batch: one size), so the pooling skips the mask (the same numbers)."""
        if self.kind != "sets":
            return self.rho(glob).squeeze(1) * self.y_std + self.y_mean
        first, P = self.phi[0], self.per_rock
        z = nn.functional.linear(rock, first.weight[:, :P]) + \
            nn.functional.linear(glob, first.weight[:, P:], first.bias).unsqueeze(1)
        for j in range(1, len(self.phi)):
            z = self.phi[j](z)
        return self._head(z, glob, rock if padded else None)

    def reference_forward(self, glob: torch.Tensor, rock: Optional[torch.Tensor] = None) -> torch.Tensor:
        """:meth:`forward` as written before issue 27's item 3 (``phi`` on the concatenation): the test's
        reference and ``benchmarks.amortised cost``'s "before"."""
        if self.kind == "sets":
            g = glob.unsqueeze(1).expand(-1, rock.shape[1], -1)
            return self._head(self.phi(torch.cat([rock, g], 2)), glob, rock)
        return self.rho(glob).squeeze(1) * self.y_std + self.y_mean

    def _head(self, z: torch.Tensor, glob: torch.Tensor, rock: Optional[torch.Tensor]) -> torch.Tensor:
        """The pooling over rocks and ``rho`` (``rock=None``: every rock present)."""
        if self.pool == "mean+sum" and rock is None:
            total = z.sum(1)
            pooled = torch.cat([total / z.shape[1], total / STEP_SCALE], 1)
        elif self.pool == "mean+sum":  # the sum sees how many rocks there are (a value adds over rocks)
            # rows padded to more rocks (a batch of sizes) carry absent rocks with P(good) = -1
            present = (rock[..., :1] >= 0).to(z.dtype)
            total = (z * present).sum(1)
            pooled = torch.cat([total / present.sum(1).clamp_min(1.0), total / STEP_SCALE], 1)
        else:
            pooled = z.mean(1)
        return self.rho(torch.cat([pooled, glob], 1)).squeeze(1) * self.y_std + self.y_mean

    def architecture(self) -> dict:
        return {"class": "LeafNet", "kind": self.kind, "global_width": self.global_width, "per_rock": self.per_rock,
                "hidden": list(self.hidden), "activation": self.activation, "pool": self.pool}


#: how LeafNet's set encoder pools over rocks
POOLS = ("mean", "mean+sum")
#: LeafNet's hidden activations (``ReLU``: ~7x cheaper than ``SiLU`` per element on the search's CPU, issue 27)
ACTIVATIONS = {"SiLU": nn.SiLU, "ReLU": lambda: nn.ReLU(inplace=True)}


def leaf_net_for(featuriser, hidden: Sequence[int] = (64, 64), pool: Optional[str] = None,
                 activation: str = "SiLU") -> LeafNet:
    """The network for a featuriser: the set encoder on RockSample's per-rock features (``pool`` default
    ``mean``; ``mean+sum`` for the size-free features), else an MLP."""
    if featuriser.kind in ("rocksample", "rocksample-steps"):
        pool = pool or ("mean+sum" if featuriser.kind == "rocksample-steps" else "mean")
        return LeafNet("sets", featuriser.global_width, featuriser.per_rock, hidden, pool, activation)
    return LeafNet("mlp", featuriser.width, 0, hidden, activation=activation)


def model_identity(problem: Any) -> dict:
    """What a leaf checkpoint must agree with: the model's signature and its sha256, the sha256 of the
    signature with the preferences (ln C), the full-table fingerprint, and the heuristic prior."""
    sig = model_signature(problem.model)
    h = hashlib.sha256(json.dumps(sig, sort_keys=True).encode())
    signature_sha = h.hexdigest()
    for x in problem.model.lnC:
        h.update(x.to(torch.float64).contiguous().numpy().round(12).tobytes())
    params = dict(getattr(problem, "params", {}) or {})
    return {"problem": problem.name, "signature": sig, "signature_sha256": signature_sha,
            "preferences_sha256": h.hexdigest(), "tables_sha256": model_fingerprint(problem.model),
            "prior": repr(getattr(problem, "prior", None)),
            "options": {k: params[k] for k in SIZE_FREE_OPTIONS if k in params}}


#: a size-free checkpoint (one network for every RockSample size) must agree on these problem options
SIZE_FREE_OPTIONS = ("preferences", "c", "heuristic", "heuristic_strength", "heuristic_rule", "model", "rollout_policy",
                     "rollout_checks")


#: the search settings a leaf value depends on: a search with others is refused
LEAF_SEARCH_KEYS = ("delta", "max_depth", "value", "absorbing", "outcome_threshold")


def leaf_search_settings(config: Any) -> dict:
    return {"delta": float(config.delta), "max_depth": int(config.max_depth), "value": config.value,
            "absorbing": config.absorbing, "outcome_threshold": float(config.outcome_threshold)}


class AmortisedLeaf:
    """The sophisticated search's evaluator with a learned leaf value (the hybrid form): edges get the exact
    one-step ``G1`` of eq. (8)-(9) (``__call__``, :class:`~torchact.evaluators.ExactEFE`), and every leaf
    not yet expanded gets ``V(b) = h(r) * net(b, r)`` (``leaf_value``), one network call per iteration over
    all that iteration's new leaves (the search batches them). Before use it must be bound to a search
    config (:meth:`check_search`, which the runner calls and which refuses another delta, horizon, value
    rule, absorbing rule or outcome threshold than the targets were generated with)."""

    name = "amortised-leaf"

    def __init__(self, net: LeafNet, featuriser, meta: dict, prior: Any = None):
        self.net = net.eval()
        self.features = featuriser
        self.meta = meta
        self.config: Optional[dict] = None
        self.h: Optional[torch.Tensor] = None
        # the residual form (issue 27): V = the rollout leaf's value + h(r) * net, the rollout as the search's
        self.residual = meta.get("form") == "residual-rollout"
        # the mixed leaf (issue 27, session 10): V = mix * h(r) * net + (1 - mix) * the rollout leaf's value, the
        # value-form network averaged with the search's own rollout (AlphaGo's lambda, Silver et al. 2016); 1: the
        # network alone (the value form), 0: the rollout leaf itself. Set with set_mix (or amortised:PATH@mix=W)
        self.mix = 1.0
        self.prior, self.search_config = prior, None
        self.generator = torch.Generator().manual_seed(0)  # the rollout's tie-breaks (seeded at check_search)
        # issue 27 item 3: the fast features and forward (False: the former path, for the cost benchmark)
        self.fast = True
        # the edges are ExactEFE's G1 (__call__), so the search may expand them with its fused node kernel
        # (sophisticated.py); the G1 timing counters then stay 0. False: every edge through __call__ (timed)
        self.exact_edges = True
        self.compiled = None  # the compiled leaf (feature_kernel.LeafKernel), False where it does not apply
        self.reset_timing()

    def set_mix(self, mix: float) -> "AmortisedLeaf":
        """Average the value-form network with the rollout leaf: ``V = mix * net + (1 - mix) * rollout``
        (``mix`` in ``[0, 1]``; the residual form already adds the rollout, so it refuses a mix)."""
        try:
            mix = float(mix)
        except (TypeError, ValueError):
            raise CheckpointError(f"leaf mix must be a number in [0, 1], got {mix!r}") from None
        if not 0.0 <= mix <= 1.0:
            raise CheckpointError(f"leaf mix must be in [0, 1], got {mix}")
        if self.residual and mix != 1.0:
            raise CheckpointError(f"checkpoint {self.path!r} is the residual form (the rollout plus a correction); "
                                  f"a mix applies to a value-form network")
        self.mix = mix
        return self

    def reset_timing(self) -> None:
        self.timing = {"g1_calls": 0, "g1_rows": 0, "g1_seconds": 0.0,
                       "leaf_calls": 0, "leaf_rows": 0, "leaf_seconds": 0.0}

    @property
    def path(self) -> str:
        return str(self.meta.get("path", "?"))

    def __call__(self, model: GenerativeModel, parent: Belief, actions: torch.Tensor, child: Belief,
                 depth: torch.Tensor) -> torch.Tensor:
        t0 = time.perf_counter()
        g = efe(model, parent, actions, child).to(torch.float64)
        tm = self.timing
        tm["g1_calls"] += 1
        tm["g1_rows"] += int(actions.numel())
        tm["g1_seconds"] += time.perf_counter() - t0
        return g

    def check_search(self, config: Any) -> None:
        """Refuse (``CheckpointError``) a search the targets do not describe, else bind to it."""
        if getattr(config, "search", None) != "sophisticated":
            raise CheckpointError(f"checkpoint {self.path!r} is a leaf value of the sophisticated search; "
                                  f"the search is {getattr(config, 'search', None)!r} (use --search sophisticated)")
        want, got = self.meta["search"], leaf_search_settings(config)
        diff = {k: (want.get(k), got[k]) for k in LEAF_SEARCH_KEYS if want.get(k) != got[k]}
        if diff:
            what = ", ".join(f"{k} trained {a!r} vs search {b!r}" for k, (a, b) in diff.items())
            raise CheckpointError(f"checkpoint {self.path!r} was trained for another search: {what}; a leaf value "
                                  f"is the value of the remaining steps at that delta and horizon (train one for "
                                  f"these settings, or run with the trained ones)")
        if self.residual:
            want_r = (self.meta.get("training_search") or {}).get("rollout"), \
                (self.meta.get("training_search") or {}).get("rollout_depth")
            got_r = (getattr(config, "rollout", None), getattr(config, "rollout_depth", None))
            if want_r != got_r:
                raise CheckpointError(f"checkpoint {self.path!r} corrects the rollout leaf (rollout, rollout_depth) "
                                      f"= {want_r}; the search's is {got_r}")
        self.config, self.search_config = got, config
        self.generator.manual_seed(0)
        from .sophisticated import horizon_weights
        self.h = torch.from_numpy(horizon_weights(got["delta"], got["max_depth"]))

    def leaf_value(self, model: GenerativeModel, belief: Belief, depth: torch.Tensor) -> torch.Tensor:
        """``V`` of ``belief`` at ``depth`` (undiscounted at that depth): ``h(d_max - depth) * net``."""
        if self.h is None:
            raise CheckpointError(f"checkpoint {self.path!r}: the leaf value is not bound to a search config; "
                                  f"call .check_search(config) first (the runner does)")
        t0 = time.perf_counter()
        dmax = self.config["max_depth"]
        if self.fast and self.compiled is None:
            from .feature_kernel import LeafKernel
            self.compiled = LeafKernel.of(self.features, self.net, STEP_SCALE, PROXIMITY) or False
        # features, network and h(r) in one compiled call (torchact.feature_kernel, issue 27 item 3)
        v = self.compiled(belief, depth, self.h) if self.fast and self.compiled else None
        if v is None:  # the torch path: the net's lean forward, or (fast False) the former path
            r = (dmax - depth.long()).clamp(0, dmax)
            with torch.inference_mode():  # no autograd record (issue 27: the leaf is on the search's hot path)
                if self.fast:
                    y = self.net(*self.features(belief, r), padded=False).to(torch.float64)
                else:  # before issue 27's item 3 (benchmarks.amortised cost's "before")
                    feats = getattr(self.features, "reference", self.features)
                    y = self.net.reference_forward(*feats(belief, r)).to(torch.float64)
            v = y * self.h[dmax - r]
        if self.residual or self.mix < 1.0:  # the rollout leaf's value (torchact.leaf, the compiled walk)
            from .evaluators import ExactEFE
            from .leaf import rollout_values
            c = self.search_config
            base, _ = rollout_values(model, ExactEFE(), self.prior, belief, depth, dmax=dmax, delta=c.delta,
                                     rollout_depth=c.rollout_depth, rollout=c.rollout, generator=self.generator,
                                     threshold=c.outcome_threshold)
            v = v + base if self.residual else self.mix * v + (1.0 - self.mix) * base
        tm = self.timing
        tm["leaf_calls"] += 1
        tm["leaf_rows"] += int(depth.numel())
        tm["leaf_seconds"] += time.perf_counter() - t0
        return v

    def for_problem(self, problem: Any) -> "AmortisedLeaf":
        """The same network for another problem of the family it was trained on (e.g. a RockSample layout it
        never saw), after checking the problem's identity; the config binding is kept."""
        check_leaf_identity(self.meta, problem, path=self.path)
        out = AmortisedLeaf(self.net, leaf_features_for(problem, self.meta["search"]["max_depth"],
                                                        self.meta["features"]["kind"]), self.meta,
                            getattr(problem, "prior", None))
        out.config, out.h, out.timing, out.search_config = self.config, self.h, self.timing, self.search_config
        out.fast = self.fast  # its own compiled leaf (the layout's rocks), built at its first call
        out.mix, out.exact_edges = self.mix, self.exact_edges
        return out

    def __repr__(self) -> str:
        return f"AmortisedLeaf(path={self.path!r})"


def check_leaf_identity(meta: dict, problem: Any, *, path: str) -> None:
    """Refuse a problem whose model is not the one (or of the family) the leaf network was trained on."""
    want, got = meta["identity"], model_identity(problem)
    if want["problem"] != got["problem"]:
        raise CheckpointError(f"checkpoint {path!r} was trained for problem {want['problem']!r}, not {got['problem']!r}")
    if meta.get("size_free"):  # issue 27: features in steps; the sizes may differ, the options may not
        wo, go = want.get("options", {}), got["options"]
        diff = {k: (wo.get(k), go.get(k)) for k in SIZE_FREE_OPTIONS if wo.get(k) != go.get(k)}
        if diff:
            what = ", ".join(f"{k} trained {a!r} vs {b!r}" for k, (a, b) in diff.items())
            raise CheckpointError(f"checkpoint {path!r} was trained with other problem options: {what}")
        if want["prior"] != got["prior"]:
            raise CheckpointError(f"checkpoint {path!r} was trained with the heuristic prior {want['prior']}, "
                                  f"this problem has {got['prior']}")
        return
    if want["signature_sha256"] != got["signature_sha256"]:
        raise CheckpointError(f"checkpoint {path!r} was trained for a model with factors "
                              f"{want['signature']['factors']} and {len(want['signature']['actions'])} actions; "
                              f"this model has {got['signature']['factors']} and {len(got['signature']['actions'])}")
    if want["preferences_sha256"] != got["preferences_sha256"]:
        raise CheckpointError(f"checkpoint {path!r} was trained with other preferences (ln C), e.g. another c")
    if want["prior"] != got["prior"]:
        raise CheckpointError(f"checkpoint {path!r} was trained with the heuristic prior {want['prior']}, "
                              f"this problem has {got['prior']}")
    if not meta.get("layout_free") and want["tables_sha256"] != got["tables_sha256"]:
        raise CheckpointError(f"checkpoint {path!r} was trained on one model and this one's tables differ "
                              f"(another layout, sensor or option)")


def save_leaf_checkpoint(path: Union[str, Path], net: LeafNet, featuriser, *, problem: Any, config: Any,
                         layout_free: bool = False, extra: Optional[dict] = None,
                         resume: Optional[dict] = None) -> dict:
    """Write a leaf-value checkpoint (``weights_only`` loadable) and ``PATH.json``; returns the metadata.
    A featuriser with ``size_free`` (:class:`RockStepFeatures`) makes a checkpoint for every size of the
    problem (``size_free``, which implies ``layout_free``). ``resume``: the training state (the last weights,
    the optimizer's state, the epochs done), kept so that
    training can resume (``train.amortised --resume``)."""
    size_free = bool(getattr(featuriser, "size_free", False))
    meta = {"format": LEAF_FORMAT, "library_version": _version(), "architecture": net.architecture(),
            "features": featuriser.to_dict(), "identity": model_identity(problem),
            "layout_free": bool(layout_free) or size_free, "size_free": size_free,
            "search": leaf_search_settings(config), **(extra or {})}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"state_dict": net.state_dict(), "meta_json": json.dumps(meta)}
    if resume is not None:
        blob["resume"] = resume
    torch.save(blob, path)
    Path(str(path) + ".json").write_text(json.dumps(meta, indent=2) + "\n")
    return meta


def load_leaf_checkpoint(path: Union[str, Path], problem: Any, *, config: Any = None) -> AmortisedLeaf:
    """Load an :class:`AmortisedLeaf` for ``problem`` (refused if not its model or family); with ``config``
    also bound to (and checked against) that search config."""
    state, meta = _read(path, fmt=LEAF_FORMAT, keys={"architecture": ("class", "kind", "global_width", "per_rock",
                                                                          "hidden"),
                                                     "features": ("kind", "max_depth"), "identity": (),
                                                     "search": LEAF_SEARCH_KEYS})
    meta["path"] = str(path)
    check_leaf_identity(meta, problem, path=str(path))
    a = meta["architecture"]
    feats = leaf_features_for(problem, meta["features"]["max_depth"], meta["features"]["kind"])
    try:
        net = LeafNet(a["kind"], a["global_width"], a["per_rock"], a["hidden"], a.get("pool", "mean"),
                      a.get("activation", "SiLU"))
    except ValueError as e:
        raise CheckpointError(f"{str(path)!r}: its metadata does not describe a network ({e})") from None
    try:
        net.load_state_dict(state)
    except (RuntimeError, TypeError, KeyError) as e:
        raise CheckpointError(f"{str(path)!r}: weights do not match the architecture in its metadata: {e}") from None
    ev = AmortisedLeaf(net, feats, meta, getattr(problem, "prior", None))
    if config is not None:
        ev.check_search(config)
    return ev
