"""What both AcT searches share: the configuration, the result and its stats, and the checks and random
draws that Algorithm 1 (:mod:`torchact.paper_search`) and the sophisticated search
(:mod:`torchact.sophisticated`) both make.

Both searches import from here and from the layers below (model, efe, tree, action_selection, evaluators),
never from each other or from :mod:`torchact.search`, the front door above both that dispatches on
``SearchConfig.search`` and re-exports these names.
"""
from __future__ import annotations

import math
import weakref
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal, Optional

import numpy as np
import torch

from .efe import is_terminal, observed_modalities
from .model import LN_FLOOR, LN_FLOOR_OUTCOME, Belief, GenerativeModel
from .tree import UNVISITED
from .types import Evaluator, HeuristicPrior

__all__ = ["SEARCHES", "SearchConfig", "SearchResult", "SearchStats", "max_depth", "check_root", "checked_prior",
           "checked_values", "gumbel_noise", "gumbel_rows", "walker_ranks", "expansion_actions", "default_threads",
           "TWO_THREADS_FROM_BATCH", "search_memory_budget", "DEFAULT_MEMORY_FRACTION", "DEFAULT_MEMORY_CAP",
           "MEMORY_STOP", "MAX_WIDEN", "outcome_space", "check_outcome_space"]

#: the default memory budget of one search's tree: this fraction of the machine's physical memory ...
DEFAULT_MEMORY_FRACTION = 1 / 16
#: ... and at most this many bytes (``TORCHACT_SEARCH_MEMORY=8G`` raises both)
DEFAULT_MEMORY_CAP = 512 * 2**20
#: ``SearchStats.stopped`` of a search that stopped at its memory budget
MEMORY_STOP = "memory"
#: largest ``widen``: beyond it ``widen * sqrt(N)`` no longer limits any node's edges, and near 1e308 it
#: overflows (a RuntimeWarning on every selection; issue 24)
MAX_WIDEN = 1e6


def search_memory_budget() -> int:
    """The bytes one search's tree may hold: ``TORCHACT_SEARCH_MEMORY`` (``8G``, ``500M``, bytes) or the
    default, :data:`DEFAULT_MEMORY_FRACTION` of the machine's physical memory and at most
    :data:`DEFAULT_MEMORY_CAP`. A one-line ``ValueError`` for a value that is not a positive size."""
    raw = os.environ.get("TORCHACT_SEARCH_MEMORY", "").strip()
    if not raw:
        try:
            phys = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            phys = 8 * 2**30
        return int(min(DEFAULT_MEMORY_CAP, phys * DEFAULT_MEMORY_FRACTION))
    mult = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}.get(raw[-1].upper(), 1)
    try:
        v = float(raw[:-1] if mult > 1 else raw) * mult
    except ValueError:
        raise ValueError(f"TORCHACT_SEARCH_MEMORY={raw!r}: expected bytes, e.g. 8G or 500M") from None
    if not v > 0 or v != v or v == float("inf"):
        raise ValueError(f"TORCHACT_SEARCH_MEMORY={raw!r}: must be a positive size")
    return int(v)

#: the searches :func:`torchact.search.search` dispatches to (``SearchConfig.search``)
SEARCHES = ("paper", "sophisticated")
#: the sophisticated search's rules for a partial budget (``SearchConfig.anytime``)
ANYTIME = ("deepening", "bounds", "best-first")


def max_depth(delta: float, epsilon: float) -> int:
    """``d_max = ceil(ln eps / ln delta)``: the first depth with ``delta^d <= eps`` (δ=0.95, ε=0.4 → 18)."""
    if not 0 < delta < 1:
        raise ValueError(f"delta must be in (0, 1), got {delta}")
    if not 0 < epsilon < 1:
        raise ValueError(f"epsilon must be in (0, 1), got {epsilon}")
    return max(1, math.ceil(math.log(epsilon) / math.log(delta) - 1e-12))


def outcome_space(model: GenerativeModel, predicted: Belief) -> dict[str, int]:
    """An upper bound on what enumerating the outcomes of one sophisticated edge from ``predicted`` (``x' =
    B(a) b``) holds (:func:`torchact.efe.outcome_branches`), computed from sizes alone, before enumerating:
    ``outcomes``: joint outcomes with a chance to be non-zero, ``min(prod_m O_m, prod_m min(O_m, J_m R_m))``
    (``O_m`` outcomes of modality m, ``J_m`` the support entries of the factors it reads, ``R_m`` the outcomes
    its table gives one state); ``width``: the belief entries each outcome's posterior holds (the widths of
    the factors the modalities read); ``bytes``: ``8 * outcomes * (width + 2)`` plus the ``24`` bytes a
    (state, outcome) pair costs while enumerating, per edge (a gated modality, issue 23, enumerates its gate
    and the one member a context reads, never the members' joint)."""
    obs = observed_modalities(model)
    if not obs:
        return {"outcomes": 1, "width": 0, "bytes": 0}
    fo = sorted({p for m in obs for p in model.A[m].parents})
    w = {f: int(predicted.val[f].shape[1]) for f in fo}
    U = model.num_actions
    codes = 1
    reach = np.ones(U, dtype=np.float64)     # per action: an action-dependent table may read few outcomes
    pairs = np.ones(U, dtype=np.float64)
    gated_pairs, joint_factors = np.zeros(U, dtype=np.float64), set()
    for m in obs:
        cond = model.A[m]
        g = getattr(cond, "gated", None)
        O = int(model.modalities[m].size)
        if g is not None:  # a gated modality reads its gate and one member: enumerated on those alone
            R, J = np.full(U, float(g.child_size)), w[cond.parents[0]] * int(g.member_size)
            gated_pairs += J * R
        else:
            R, J = _outcomes_per_state(cond, U), math.prod(w[p] for p in cond.parents)
            pairs *= R
            joint_factors.update(cond.parents)
        codes *= O
        reach *= np.minimum(O, J * R)
    outcomes = np.minimum(float(codes), reach)                                  # [U]
    width = sum(w.values())
    enumerated = (math.prod(w[f] for f in joint_factors) * pairs if joint_factors else 0.0) + gated_pairs
    worst = int(np.argmax(8 * outcomes * (width + 2) + 24 * enumerated))        # the dearest action
    return {"outcomes": int(outcomes[worst]), "width": width,
            "bytes": int(8 * outcomes[worst] * (width + 2) + 24 * enumerated[worst])}


_OUTCOMES_PER_STATE: dict[int, tuple] = {}  # id of a table's tensor -> (a weak reference to it, the counts)


def _outcomes_per_state(cond, U: int) -> np.ndarray:
    """``[U]``: the most outcomes with non-zero probability that one column of ``cond``'s table gives under each
    action (``R_m`` above; RockSample's per-rock sensors read one outcome except under their own check), cached
    per table since it reads the whole table once."""
    prob = cond.table.prob
    ref, got = _OUTCOMES_PER_STATE.get(id(prob), (None, None))
    if ref is None or ref() is not prob:                                        # new, or another tensor's id
        per = (prob > 0).sum(-1).amax(-1).to(torch.float64).numpy()            # [U']
        got = np.broadcast_to(per, (U,)).copy() if per.shape[0] == 1 else per
        _OUTCOMES_PER_STATE[id(prob)] = (weakref.ref(prob), got)
    return got


def check_outcome_space(model: GenerativeModel, predicted: Belief, budget: Optional[int],
                        memo: Optional[dict] = None) -> None:
    """A one-line ``ValueError`` naming the sizes and the way out when the outcomes of the ``predicted.batch``
    edges about to be expanded (:func:`outcome_space`) would pass ``budget`` bytes (None: no check).
    ``memo``: a dict kept by the caller for one model, holding :func:`outcome_space` per belief widths (it
    reads the sizes alone), so that a search computes it once per widths."""
    if budget is None:
        return
    if memo is None:
        sp = outcome_space(model, predicted)
    else:
        key = tuple(v.shape[1] for v in predicted.val)
        sp = memo.get(key)
        if sp is None:
            sp = memo[key] = outcome_space(model, predicted)
    total = sp["bytes"] * predicted.batch
    if total > budget:
        gib = lambda b: f"{b / 2**30:.3g} GiB"  # noqa: E731
        raise ValueError(f"the sophisticated search would enumerate up to {sp['outcomes']} outcomes x "
                         f"{sp['width']} belief entries per edge for {predicted.batch} edges ({gib(total)}), more "
                         f"than the search's memory budget of {gib(budget)}; use --search paper (no outcome "
                         f"branching), lower --batch, or raise the budget with TORCHACT_SEARCH_MEMORY=8G")


@dataclass(frozen=True)
class SearchConfig:
    """Hyperparameters of one AcT decision (kept apart from the planner's runtime state).

    search: ``"paper"`` (Algorithm 1, the reproduction) or ``"sophisticated"`` (the AND-OR tree over
        beliefs of :mod:`torchact.sophisticated`, DESIGN §5c).
    simulations: simulations per decision (one = one evaluated new node or one terminal visit; in the
        sophisticated search one expanded edge); ``None`` for a time budget only.
    seconds: optional wall-clock budget per decision (checked between iterations).
    batch: ``K``, walkers per iteration; all their new nodes are evaluated in one call.
    expand: ``"one"`` (a random unused action per walker, Algorithm 1) or ``"all"`` (every unused action).
    kappa: ``kappa_p``, weight of the exploration prior ``ln E``; 0 gives the paper's "FE" variant.
    gamma: precision ``gamma`` on ``-G`` (``-Q``) in selection and in the ``"efe"`` root rule.
    delta: discount ``delta`` (``G_Delta = delta^tau G``; ``Q = G1 + delta * E[V]``).
    epsilon: discount horizon ``eps``: nodes at depth ``d_max = ceil(ln eps / ln delta)`` are terminal.
    root_action: ``"efe"``: ``softmax(-gamma G)`` over the root's children (literal reading of "the
        distribution of control states inferred at the root"; ``softmax(-gamma Q)`` in the sophisticated
        search); ``"visits"``: ``N(child) / N(root)``.
    greedy: take the most probable root action instead of sampling it.
    backup: paper search only. ``"mean"``: path integration of Algorithm 1 (running mean of ``G_Delta``);
        ``"sum"``: each node backs up the sum of the ``G_Delta`` from itself down to the leaf.
    absorbing: ``"terminal"``: a node whose belief is entirely on absorbing states is not expanded (in the
        sophisticated search its value is 0); ``"continue"``: the paper search expands it like any other
        node, the sophisticated search values it ``min_a G1(b, a) * sum_{j < d_max - d} delta^j`` (it goes
        on producing the same outcomes to the horizon). ``None`` (the default) means ``"terminal"`` for
        the paper search and ``"continue"`` for the sophisticated one.
    outcome_threshold: sophisticated only: an edge keeps its joint outcomes in descending ``P(o | b, a)``
        until their mass is ``>= 1 - outcome_threshold`` and renormalises them (the dropped mass, at most the
        threshold, is reported; issue 24: it was a threshold on each outcome).
    value: sophisticated only: ``V(b)`` from the ``Q`` of b's expanded actions, ``"min"`` (the best plan)
        or ``"expected"`` (``sum_a softmax(-gamma Q)_a Q_a``, the expected form of Friston et al. 2021).
    leaf: sophisticated only: the value of a leaf that is not yet expanded: ``"zero"`` (admissible, as every
        ``G1 >= 0``), ``"horizon"`` (the root's cheapest one-step ``G1`` for each remaining step,
        ``min_a G1(b0, a) * sum_{j < d_max - d} delta^j``: not admissible, but it shifts with ``G``, so a
        constant added to every ``G1`` changes no decision) or ``"rollout"`` (a default policy's discounted
        ``G1`` to the horizon, :mod:`torchact.leaf`). An evaluator with a ``leaf_value`` method
        overrides both.
    rollout: sophisticated, ``leaf="rollout"``: the beliefs the default policy walks, ``"predicted"``
        (``B(a) b``) or ``"sampled"`` (the posterior after a reading drawn from the model) (:mod:`torchact.leaf`).
    rollout_depth: sophisticated, ``leaf="rollout"``: steps of the default policy from a leaf (``None``: to the
        horizon); the steps after them are charged the rollout's last ``G1`` each.
    widen: sophisticated only: progressive widening; a node gets a new edge only while it has fewer than
        ``1 + widen * sqrt(N(b))`` (or all its edges are solved), in the order of the heuristic prior plus
        Gumbel noise. 0 (the default) expands every allowed action before descending (``anytime="best-first"``
        only).
    anytime: sophisticated only: which part of the tree a partial budget builds (docs/sophisticated.md).
        ``"deepening"`` (the default): iterative deepening, the exact tree of depth 1, 2, ... with every
        outcome of every allowed action expanded; the root's ``q`` is that of the deepest complete depth.
        ``"bounds"``: AO*-style, a lower bound (0, or the evaluator's ``leaf_lower``) and the leaf value
        above at every leaf; expand the leaves of the lower bound's best plan where ``reach * delta^d *
        (upper - lower)`` is largest. ``"best-first"``: the former rule, walkers descending on ``Q``.
    merge: sophisticated only: outcome children of one edge with equal posteriors are merged (their
        probabilities summed) and, with ``anytime="deepening"``, nodes of one depth with equal beliefs
        share one subtree. Exact: the values do not change.
    share_depths: sophisticated, ``anytime="deepening"`` with ``merge`` and the ``"zero"`` or ``"horizon"``
        leaf: a node whose belief equals an expanded node's at a shallower depth shares that node's edges
        (the belief graph is a DAG; values are backed up per depth, :meth:`_Search.backup_dag`). With
        ``"zero"`` the value is still the exact depth-``D`` tree's; with ``"horizon"`` every path through
        expanded beliefs runs to ``d_max`` and only the unexpanded beliefs take the leaf value.
    reuse: sophisticated only, with :class:`~torchact.search.ActPlanner`: after acting ``a`` and observing
        ``o``, the child ``(a, o)`` of the last tree, with its subtree, becomes the next root when its belief
        equals the agent's posterior (else the tree is rebuilt; both reported in ``stats``).
    """

    simulations: Optional[int] = 200
    seconds: Optional[float] = None
    batch: int = 16
    expand: Literal["one", "all"] = "one"
    kappa: float = 1.0
    gamma: float = 1.0
    delta: float = 0.95
    epsilon: float = 0.4
    root_action: Literal["efe", "visits"] = "efe"
    greedy: bool = False
    backup: Literal["mean", "sum"] = "mean"
    absorbing: Optional[Literal["terminal", "continue"]] = None
    search: Literal["paper", "sophisticated"] = "paper"
    outcome_threshold: float = 1e-3
    value: Literal["min", "expected"] = "min"
    leaf: Literal["zero", "horizon", "rollout"] = "horizon"
    widen: float = 0.0
    rollout: Literal["predicted", "sampled"] = "predicted"
    rollout_depth: Optional[int] = None
    anytime: Literal["deepening", "bounds", "best-first"] = "deepening"
    merge: bool = True
    share_depths: bool = True
    reuse: bool = False

    def __post_init__(self):
        if self.search not in SEARCHES:
            raise ValueError(f"search must be one of {SEARCHES}, got {self.search!r}")
        if self.absorbing is None:  # each search's own default (see the class docstring)
            object.__setattr__(self, "absorbing", "terminal" if self.search == "paper" else "continue")
        if self.simulations is None and self.seconds is None:
            raise ValueError("SearchConfig: give a simulation budget, a time budget, or both")
        if self.simulations is not None and (not isinstance(self.simulations, int) or self.simulations < 1):
            raise ValueError(f"simulations must be a positive integer, got {self.simulations!r}")
        if self.seconds is not None and not self.seconds > 0:
            raise ValueError(f"seconds must be positive, got {self.seconds!r}")
        if not isinstance(self.batch, int) or self.batch < 1:
            raise ValueError(f"batch must be a positive integer, got {self.batch!r}")
        for name, allowed in (("expand", ("one", "all")), ("root_action", ("efe", "visits")),
                              ("backup", ("mean", "sum")), ("absorbing", ("terminal", "continue")),
                              ("value", ("min", "expected")), ("leaf", ("zero", "horizon", "rollout")),
                              ("rollout", ("predicted", "sampled")),
                              ("anytime", ANYTIME)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("merge", "share_depths", "reuse"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not math.isfinite(self.kappa) or self.kappa < 0:
            raise ValueError(f"kappa must be a finite number >= 0, got {self.kappa}")
        if not math.isfinite(self.gamma) or self.gamma < 0:
            raise ValueError(f"gamma must be a finite number >= 0, got {self.gamma}")
        if not (isinstance(self.widen, (int, float)) and 0 <= self.widen <= MAX_WIDEN):
            raise ValueError(f"widen must be a number in [0, {MAX_WIDEN:g}], got {self.widen!r}")
        if self.rollout_depth is not None and (not isinstance(self.rollout_depth, int) or self.rollout_depth < 1):
            raise ValueError(f"rollout_depth must be a positive integer or None, got {self.rollout_depth!r}")
        if self.widen and self.search == "sophisticated" and self.anytime != "best-first":
            raise ValueError(f"widen applies to anytime='best-first' only (got anytime={self.anytime!r})")
        if not (isinstance(self.outcome_threshold, (int, float)) and 0 < self.outcome_threshold < 1):
            raise ValueError(f"outcome_threshold must be in (0, 1), got {self.outcome_threshold!r}")
        max_depth(self.delta, self.epsilon)  # validates delta and epsilon

    @property
    def max_depth(self) -> int:
        return max_depth(self.delta, self.epsilon)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class SearchStats(Mapping):
    """What a decision measured (both searches), typed; it also reads as a mapping (``stats["simulations"]``,
    ``stats.get(...)``, ``"solved" in stats``), where the fields that a search does not fill (``None``) are
    absent, so that code written for the former ``dict`` keeps working. :meth:`as_dict` gives a plain dict.

    simulations: simulations run (paper: evaluated new nodes and terminal visits; sophisticated: expanded
    edges); evaluations: nodes (edges) the evaluator scored; iterations: batched iterations; seconds: wall
    time; tree_nodes; max_depth: the deepest node; root_G: the root's path-integrated ``G`` (paper) or
    ``V(b0)`` (sophisticated); threads: torch intra-op threads. Sophisticated only: tree_edges, root_q
    (``Q(b0, a)``, ``None`` where unexpanded), outcomes_per_edge, dropped_mass (the largest outcome mass
    dropped by the threshold), solved (the root's value is exact), solved_depth (the deepest depth whose
    tree is complete: the root's ``q`` is its exact value there), reused_nodes (nodes kept from the last
    decision's tree, ``reuse=True``), rebuilt (reuse asked for, but no child of the last tree held the
    posterior), last_check (with a time budget: the seconds at which the last iteration was let start); stopped: :data:`MEMORY_STOP` where the
    search stopped before its budget because the tree reached its memory budget (the decision is made with
    the tree built), else absent; tree_bytes: what the tree's tensors hold.
    """

    simulations: int
    evaluations: int
    iterations: int
    seconds: float
    tree_nodes: int
    max_depth: int
    root_G: float
    threads: int
    tree_edges: Optional[int] = None
    root_q: Optional[list] = None
    outcomes_per_edge: Optional[float] = None
    dropped_mass: Optional[float] = None
    solved: Optional[bool] = None
    solved_depth: Optional[int] = None
    reused_nodes: Optional[int] = None
    rebuilt: Optional[bool] = None
    last_check: Optional[float] = None
    stopped: Optional[str] = None
    tree_bytes: Optional[int] = None

    def _keys(self) -> list:
        return [f.name for f in fields(self) if getattr(self, f.name) is not None]

    def __getitem__(self, key: str):
        if key not in self._keys():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self):
        return iter(self._keys())

    def __len__(self) -> int:
        return len(self._keys())

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self._keys()}


@dataclass
class SearchResult:
    """What one decision returns: the action, the root's distribution over actions, the tree and stats.

    q: ``[U]`` the root's value per action, lower is better (NaN for unexpanded actions): ``Q(b0, a)`` in
    the sophisticated search, the children's path-integrated ``G`` (Algorithm 1's running mean) in the
    paper's. tree: a :class:`~torchact.tree.Tree` (paper) or :class:`~torchact.tree.AndOrTree`.
    """

    action: int
    policy: torch.Tensor  # [U]
    tree: Any
    stats: Mapping = field(default_factory=dict)  # a SearchStats from both searches
    q: Optional[torch.Tensor] = None  # [U]


def checked_prior(prior: HeuristicPrior, model: GenerativeModel, belief: Belief) -> torch.Tensor:
    """``prior(model, belief)`` (the heuristic ``ln E_h``, DESIGN §4) as float64 ``[B, U]``, or a one-line
    ``ValueError`` for a wrong shape, NaN / +inf, or a node where every action is forbidden."""
    lp = prior(model, belief)
    if not isinstance(lp, torch.Tensor) or lp.shape != (belief.batch, model.num_actions):
        raise ValueError(f"heuristic prior {prior!r} must return a [{belief.batch}, {model.num_actions}] tensor, "
                         f"got {getattr(lp, 'shape', type(lp))}")
    lp = lp.to(torch.float64)
    a = lp.detach().numpy()  # the checks on a numpy view: a few calls of ~1 us against torch's ~10 us (issue 23)
    if np.isnan(a).any() or (a == math.inf).any():
        raise ValueError(f"heuristic prior {prior!r} returned NaN or +inf")
    if (a == -math.inf).all(1).any():
        raise ValueError(f"heuristic prior {prior!r} forbids every action at some node")
    return lp


#: The smallest batch ``K`` at which two torch threads were measured faster than one
#: (``python -m benchmarks.throughput --threads 1,2 --batch 16,256``, docs/performance.md §3); ``None``: no
#: batch size measured so far (K <= 256 on RS(7,8) and RS(11,11), both searches) was faster with 2 threads.
TWO_THREADS_FROM_BATCH: Optional[int] = None


def default_threads(model: GenerativeModel, batch: int) -> int:
    """The torch intra-op threads a decision of ``model`` with ``K = batch`` should use by default (the runner's
    ``--threads`` default): 2 from :data:`TWO_THREADS_FROM_BATCH` on (and only with at least 2 cores), else 1.

    Every op of the search works on a batch of at most ``K`` beliefs, so the batch decides whether an op is
    large enough to split; the measurement found no such size (docs/performance.md §3), so this is 1.
    """
    if TWO_THREADS_FROM_BATCH is not None and batch >= TWO_THREADS_FROM_BATCH and (os.cpu_count() or 1) >= 2:
        return 2
    return 1


def check_root(model: GenerativeModel, root: Belief) -> None:
    """A search starts from one valid belief that is not entirely on absorbing states (both searches)."""
    if root.batch != 1:
        raise ValueError(f"search takes one root belief, got a batch of {root.batch}")
    model.check_belief(root, what="root belief")
    if bool(is_terminal(model, root)[0]):
        raise ValueError("the root belief lies entirely on absorbing states: there is nothing to plan")


def checked_values(evaluator: Evaluator, g: torch.Tensor, M: int) -> torch.Tensor:
    """An evaluator's ``G`` for ``M`` nodes as float64 ``[M]``, or a one-line ``ValueError`` for a wrong
    shape or a non-finite value."""
    g = g.to(torch.float64)
    if g.shape != (M,):
        raise ValueError(f"evaluator {evaluator!r} returned shape {tuple(g.shape)}, expected ({M},)")
    if not np.isfinite(g.detach().numpy()).all():  # a numpy view: one call (issue 23)
        raise ValueError(f"evaluator {evaluator!r} returned a non-finite G")
    return g


def gumbel_noise(shape, generator: torch.Generator) -> torch.Tensor:
    """Standard Gumbel noise of ``shape`` (float64) from ``generator``: ``argmax(logits + noise)`` samples
    ``softmax(logits)`` (the Gumbel-max trick), so one draw per iteration serves every walker and level."""
    u = torch.rand(shape, generator=generator, dtype=torch.float64).clamp_(LN_FLOOR, 1 - LN_FLOOR_OUTCOME)
    return -torch.log(-torch.log(u))


def gumbel_rows(shape, generator: torch.Generator, rows: int) -> torch.Tensor:
    """:func:`gumbel_noise` of ``shape`` at its first ``rows`` levels and its last, ``[min(rows, L - 1) + 1, ...]``:
    the generator draws every uniform of ``shape`` (its stream goes on as after :func:`gumbel_noise`), and
    only the rows returned are transformed (each entry the same bits: clamp and log are element-wise)."""
    u = torch.rand(shape, generator=generator, dtype=torch.float64)
    rows = min(rows, shape[0] - 1)
    u = torch.cat([u[:rows], u[-1:]]).clamp_(LN_FLOOR, 1 - LN_FLOOR_OUTCOME)
    return -torch.log(-torch.log(u))


def walker_ranks(groups: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For walkers grouped by ``groups`` (e.g. the node each one reached): the unique groups, each walker's
    group, and each walker's rank within its group (0, 1, ...), so that walkers meeting at one place take
    distinct choices."""
    srt = np.argsort(groups, kind="stable")  # one stable sort (np.unique's own, and its ~15 calls, avoided)
    g = groups[srt]
    first = np.empty(g.size, dtype=bool)
    first[:1] = True
    np.not_equal(g[1:], g[:-1], out=first[1:])
    slot = np.cumsum(first) - 1                                           # each sorted walker's group
    inv = np.empty(g.size, dtype=np.int64)
    inv[srt] = slot
    rank = np.empty(g.size, dtype=np.int64)
    rank[srt] = np.arange(g.size) - np.flatnonzero(first)[slot]
    return g[first], inv, rank


def expansion_actions(nodes: np.ndarray, children: np.ndarray, ln_heuristic: np.ndarray,
                      noise: Optional[np.ndarray], expand: str) -> tuple[np.ndarray, np.ndarray]:
    """EXPANSION's "draw randomly an unused action" for walkers at ``nodes`` (one per walker): ``(parents,
    actions)`` of the new edges.

    Unused actions are ranked by ``ln E_h + Gumbel noise`` (random, prior-weighted; ``noise=None``: by
    ``ln E_h`` alone, ties in action order); with ``expand="one"`` walker j at a node takes that node's
    rank-th unused action (a walker left without one is dropped), with ``"all"`` every unused action of every
    reached node is taken (the nodes in id order). ``children`` ``[N, U]`` (``UNVISITED`` where unused),
    ``ln_heuristic`` ``[N, U]``, ``noise`` ``[>= n_nodes, U]``.
    """
    if expand == "one":
        uniq, inv, rank = walker_ranks(nodes)
    else:            # every unused action: no walker's rank is read (walker_ranks' groups are np.unique's)
        uniq = np.unique(nodes)
    lnEh = ln_heuristic[uniq]
    unused = (children[uniq] == UNVISITED) & (lnEh > -np.inf)               # [n_u, U]
    score = np.where(unused, lnEh if noise is None else lnEh + noise[:uniq.size], -np.inf)
    order = np.argsort(-score, axis=1, kind="stable")
    n_unused = unused.sum(1)
    if expand == "one":
        ok = rank < n_unused[inv]
        return uniq[inv[ok]], order[inv[ok], rank[ok]]
    ok = np.arange(unused.shape[1]) < n_unused[:, None]                      # each node's first n_unused ranks
    return np.repeat(uniq, n_unused), order[ok]
