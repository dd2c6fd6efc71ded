"""Active Inference Tree Search (Algorithm 1): variational inference → expansion → evaluation → path integration.

One call of :func:`search` builds a tree from a root belief under a budget and returns the action with
diagnostics. Each iteration runs ``K = config.batch`` simulations at once:

1. **Variational inference (selection).** ``K`` walkers descend from the root together. At a fully
   expanded, non-terminal node each walker samples a child from
   ``softmax(kappa * ln E(v') - gamma * G(v') [+ ln E_h])`` (Algorithm 1, VARIATIONALINFERENCE; eq. 5
   second line), with ``E(v') = sqrt(2 ln N(v) / N(v'))`` normalised over the children.
2. **Expansion.** A walker that reaches a node that is not fully expanded creates a child ``x' = B(u') x``
   for an unused ``u'`` drawn at random (``expand="one"``, the paper) or all unused children
   (``expand="all"``). Walkers that meet at one node take distinct actions; with ``expand="one"`` a walker
   left without an unused action is dropped for that iteration.
3. **Evaluation.** Every new node is scored in one evaluator call: ``G_Delta = delta^tau * G(v_tau)``.
   A walker that ends at a terminal node backs up that node's stored ``G_Delta`` again (EVAL of a terminal
   node is deterministic), which counts as a simulation.
4. **Path integration.** For every node on the path, root included:
   ``N += 1; G += (G_Delta - G) / N`` (kept as ``G_sum / N``, the same running mean).

With ``K = 1`` and ``expand="one"`` this is exactly Algorithm 1 (one simulation = one new node or one
visit of a terminal node). Nodes at depth ``d_max = ceil(ln eps / ln delta)`` are terminal (``delta^d <
eps``), and so is a node whose belief lies entirely on absorbing states (``absorbing="terminal"``).

``SearchConfig(search="sophisticated")`` dispatches to :mod:`torchact.sophisticated` instead: an AND-OR
tree that branches on outcomes and backs up expected free energy exactly (DESIGN §5c). Both searches are
built from the same stages (selection logits and the root policy in :mod:`torchact.action_selection`,
``propagate`` and the evaluator for expansion and evaluation) and return the same :class:`SearchResult`.
"""
from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Callable, Literal, Optional

import numpy as np
import torch

from .action_selection import choose, exploration_log_prior, ln_action_prior, root_policy, selection_logits
from .efe import is_terminal, propagate
from .evaluators import ExactEFE
from .model import LN_FLOOR, LN_FLOOR_OUTCOME, Belief, GenerativeModel
from .tree import ROOT, UNVISITED, Tree
from .types import Evaluator, HeuristicPrior

__all__ = ["SearchConfig", "SearchResult", "SearchStats", "search", "default_threads", "ActPlanner", "max_depth", "exploration_log_prior",
           "root_policy", "SEARCHES"]

#: the searches :func:`search` dispatches to (``SearchConfig.search``)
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
    outcome_threshold: sophisticated only: joint outcomes with ``P(o | b, a)`` below it are dropped and
        the rest renormalised (the dropped mass is reported).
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
    reuse: sophisticated only, with :class:`ActPlanner`: after acting ``a`` and observing ``o``, the child
        ``(a, o)`` of the last tree, with its subtree, becomes the next root when its belief equals the
        agent's posterior (else the tree is rebuilt; both reported in ``stats``).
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
                              ("rollout", ("predicted", "sampled")), ("anytime", ANYTIME)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("merge", "reuse"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not math.isfinite(self.kappa) or self.kappa < 0:
            raise ValueError(f"kappa must be a finite number >= 0, got {self.kappa}")
        if not math.isfinite(self.gamma) or self.gamma < 0:
            raise ValueError(f"gamma must be a finite number >= 0, got {self.gamma}")
        if not (isinstance(self.widen, (int, float)) and math.isfinite(self.widen) and self.widen >= 0):
            raise ValueError(f"widen must be a finite number >= 0, got {self.widen!r}")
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
    posterior), last_check (with a time budget: the seconds at which the last iteration was let start).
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


def _checked_prior(prior: HeuristicPrior, model: GenerativeModel, belief: Belief) -> torch.Tensor:
    lp = prior(model, belief)
    if not isinstance(lp, torch.Tensor) or lp.shape != (belief.batch, model.num_actions):
        raise ValueError(f"heuristic prior {prior!r} must return a [{belief.batch}, {model.num_actions}] tensor, "
                         f"got {getattr(lp, 'shape', type(lp))}")
    lp = lp.to(torch.float64)
    if torch.isnan(lp).any() or (lp == math.inf).any():
        raise ValueError(f"heuristic prior {prior!r} returned NaN or +inf")
    if (lp == -math.inf).all(1).any():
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


def _checked_values(evaluator: Evaluator, g: torch.Tensor, M: int) -> torch.Tensor:
    g = g.to(torch.float64)
    if g.shape != (M,):
        raise ValueError(f"evaluator {evaluator!r} returned shape {tuple(g.shape)}, expected ({M},)")
    if not torch.isfinite(g).all():
        raise ValueError(f"evaluator {evaluator!r} returned a non-finite G")
    return g


def _gumbel(shape, generator: torch.Generator) -> torch.Tensor:
    u = torch.rand(shape, generator=generator, dtype=torch.float64).clamp_(LN_FLOOR, 1 - LN_FLOOR_OUTCOME)
    return -torch.log(-torch.log(u))


def _walker_ranks(groups: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For walkers grouped by ``groups`` (e.g. the node each one reached): the unique groups, each walker's
    group, and each walker's rank within its group (0, 1, ...), so that walkers meeting at one place take
    distinct choices."""
    uniq, inv, counts = np.unique(groups, return_inverse=True, return_counts=True)
    srt = np.argsort(inv, kind="stable")
    starts = np.cumsum(counts) - counts
    rank = np.empty_like(inv)
    rank[srt] = np.arange(inv.size) - starts[inv[srt]]
    return uniq, inv, rank


def expansion_actions(nodes: np.ndarray, children: np.ndarray, ln_heuristic: np.ndarray, noise: np.ndarray,
                      expand: str) -> tuple[np.ndarray, np.ndarray]:
    """EXPANSION's "draw randomly an unused action" for walkers at ``nodes`` (one per walker): ``(parents,
    actions)`` of the new edges.

    Unused actions are ranked by ``ln E_h + Gumbel noise`` (random, prior-weighted); with ``expand="one"``
    walker j at a node takes that node's rank-th unused action (a walker left without one is dropped), with
    ``"all"`` every unused action of every reached node is taken. ``children`` ``[N, U]`` (``UNVISITED``
    where unused), ``ln_heuristic`` ``[N, U]``, ``noise`` ``[>= n_nodes, U]``.
    """
    U = children.shape[1]
    uniq, inv, rank = _walker_ranks(nodes)
    unused = (children[uniq] == UNVISITED) & (ln_heuristic[uniq] > -np.inf)   # [n_u, U]
    score = np.where(unused, ln_heuristic[uniq] + noise[:uniq.size], -np.inf)
    order = np.argsort(-score, axis=1, kind="stable")
    n_unused = unused.sum(1)
    if expand == "one":
        ok = rank < n_unused[inv]
        par_u, rnk = inv[ok], rank[ok]
    else:
        rnk_all = np.broadcast_to(np.arange(U), (uniq.size, U))
        ok = rnk_all < n_unused[:, None]
        par_u = np.broadcast_to(np.arange(uniq.size)[:, None], (uniq.size, U))[ok]
        rnk = rnk_all[ok]
    return uniq[par_u], order[par_u, rnk]


def _select(tree: Tree, k: int, noise: np.ndarray, kappa: float, gamma: float, ln_E: Optional[np.ndarray]
            ) -> tuple[np.ndarray, np.ndarray]:
    """Stage 1, variational inference: descend ``k`` walkers from the root together. Returns the nodes
    where walkers stopped at a terminal node and those where they will expand (one entry per walker)."""
    terminal, n_children, n_allowed = tree.terminal.numpy(), tree.n_children.numpy(), tree.n_allowed.numpy()
    children, visits, G_sum, lnEh = tree.children.numpy(), tree.visits.numpy(), tree.G_sum.numpy(), \
        tree.ln_heuristic.numpy()
    cur = np.zeros(k, dtype=np.int64)
    live = np.arange(k)
    at_terminal, at_expand = [], []
    level = 0
    while live.size:
        nodes = cur[live]
        term = terminal[nodes]
        expandable = ~term & (n_children[nodes] < n_allowed[nodes])
        at_terminal.append(nodes[term])
        at_expand.append(nodes[expandable])
        go = ~(term | expandable)
        live, nodes = live[go], nodes[go]
        if not live.size:
            break
        ch = children[nodes]                                             # [n, U]
        has = ch != UNVISITED                                            # False only where forbidden
        chs = np.maximum(ch, 0)
        nv = np.where(has, visits[chs], 1.0)
        logits = selection_logits(G_sum[chs] / nv, nv, has, lnEh[nodes], kappa=kappa, gamma=gamma, ln_E=ln_E)
        pick = np.argmax(logits + noise[level, live], axis=1)            # u' ~ softmax(...) (Gumbel-max)
        cur[live] = ch[np.arange(live.size), pick]
        level += 1
    return np.concatenate(at_terminal), np.concatenate(at_expand)


def _expand_and_evaluate(model: GenerativeModel, tree: Tree, parents_np: np.ndarray, acts_np: np.ndarray, *,
                         config: SearchConfig, evaluator: Evaluator, prior: Optional[HeuristicPrior]) -> np.ndarray:
    """Stages 2 and 3: create the children ``x' = B(u') x`` of ``(parents, actions)`` and score them all in
    one evaluator call, ``G_Delta = delta^tau G(v_tau)``. Returns the new node ids."""
    M = parents_np.size
    n0 = tree.num_nodes
    tree.ensure_capacity(n0 + M)
    tree.num_nodes = n0 + M
    new_ids = np.arange(n0, n0 + M)
    ids = slice(n0, n0 + M)  # the new nodes are contiguous: slice writes, no index tensors
    # the tree's bookkeeping goes through zero-copy numpy views (a torch index_put costs ~5 us per call)
    depth_np = tree.depth.numpy()[parents_np] + 1
    tree.parent.numpy()[ids] = parents_np
    tree.action.numpy()[ids] = acts_np
    tree.depth.numpy()[ids] = depth_np
    tree.children.numpy()[parents_np, acts_np] = new_ids
    np.add.at(tree.n_children.numpy(), parents_np, 1)
    acts, depth = torch.from_numpy(acts_np), torch.from_numpy(depth_np)
    pb = tree.read_beliefs(torch.from_numpy(parents_np))
    cb = propagate(model, pb, acts)                                      # x' = B(u') x
    tree.write_beliefs(ids, cb)
    term = depth_np >= config.max_depth
    if config.absorbing == "terminal":
        term |= is_terminal(model, cb).numpy()
    tree.terminal.numpy()[ids] = term
    if prior is not None:
        lp = _checked_prior(prior, model, cb)
        tree.ln_heuristic[ids] = lp
        tree.n_allowed[ids] = (lp > -math.inf).sum(1)
    g = _checked_values(evaluator, evaluator(model, pb, acts, cb, depth), M)   # one call for every new node
    tree.G_node[ids] = g
    tree.G_delta[ids] = torch.exp(depth.to(torch.float64) * math.log(config.delta)) * g  # G_Delta = delta^tau G
    return new_ids


def _backup(tree: Tree, leaves: np.ndarray, rule: str) -> None:
    """Stage 4, path integration (root included): ``N += 1; G += (G_Delta - G) / N`` for every node on the
    path of each leaf (kept as ``G_sum / N``), or with ``rule="sum"`` the sum of ``G_Delta`` below."""
    visits, G_sum = tree.visits.numpy(), tree.G_sum.numpy()
    parent, G_delta = tree.parent.numpy(), tree.G_delta.numpy()
    cur_n = leaves
    val = G_delta[leaves]
    cum = np.zeros_like(val)
    while cur_n.size:
        if rule == "sum":
            cum = cum + G_delta[cur_n]
            add = cum
        else:
            add = val
        np.add.at(visits, cur_n, 1.0)                                    # N += 1
        np.add.at(G_sum, cur_n, add)                                     # G = G_sum / N: the running mean
        par = parent[cur_n]
        keep = par >= 0
        cur_n, val, cum = par[keep], val[keep], cum[keep]


def search(model: GenerativeModel, root: Belief, *, config: SearchConfig, generator: torch.Generator,
           evaluator: Optional[Evaluator] = None, prior: Optional[HeuristicPrior] = None,
           progress: Optional[Callable[[int], None]] = None,
           on_iteration: Optional[Callable[[Any], None]] = None, previous: Optional[tuple] = None) -> SearchResult:
    """Run AcT from ``root`` (a batch of one belief) and choose an action.

    Args:
        model: the agent's generative model.
        root: the current belief ``x_t`` (batch 1).
        config: hyperparameters (``config.search`` picks the paper's search or the sophisticated one).
        generator: the source of every random draw (the same seed gives the same tree, bit for bit).
        evaluator: leaf evaluator (default :class:`ExactEFE`).
        prior: optional heuristic log-prior over actions (DESIGN §4).
        progress: optional callback receiving the number of new simulations after each iteration.
        on_iteration: optional callback receiving the tree after each iteration (with ``K = 1`` and
            ``expand="one"``: after each simulation), e.g. to record Fig. 9's raster in linear time.
    Returns:
        :class:`SearchResult` with the action, the root policy ``[U]``, the root values ``q`` ``[U]``, the
        tree and ``stats`` (simulations, evaluations, iterations, seconds, max_depth, tree_nodes, ...).
    """
    if config.search == "sophisticated":
        from .sophisticated import search_sophisticated
        return search_sophisticated(model, root, config=config, generator=generator, evaluator=evaluator,
                                    prior=prior, progress=progress, on_iteration=on_iteration, previous=previous)
    check_root(model, root)
    evaluator = evaluator if evaluator is not None else ExactEFE()
    U, K, dmax = model.num_actions, config.batch, config.max_depth
    budget = config.simulations
    t0 = time.perf_counter()
    tree = Tree.empty(model, (budget if budget is not None else 4096) + 1 + K * U)
    tree.write_beliefs(torch.tensor([ROOT]), root)
    tree.num_nodes = 1
    if prior is not None:
        tree.ln_heuristic[ROOT] = _checked_prior(prior, model, root)[0]
        tree.n_allowed[ROOT] = int((tree.ln_heuristic[ROOT] > -math.inf).sum())
    ln_E = ln_action_prior(model)
    sims = evals = iters = 0
    gumbel_rows = dmax + 2  # selection levels (<= d_max + 1) and one row for expansion

    while True:
        if budget is not None and sims >= budget:
            break
        if config.seconds is not None and iters and time.perf_counter() - t0 >= config.seconds:
            break
        k = K if budget is None else min(K, budget - sims)
        iters += 1
        # Every random draw of the iteration comes from the torch generator in one call; the tree's
        # statistics are read through zero-copy numpy views, since per-op overhead of tiny torch ops
        # dominates selection (DESIGN §7: the hot loop holds no per-node Python objects either way).
        noise = _gumbel((gumbel_rows, k, U), generator).numpy()              # [levels + 1, k, U]
        term_leaves, exp_nodes = _select(tree, k, noise, config.kappa, config.gamma, ln_E)   # 1.
        room = None if budget is None else budget - sims - term_leaves.size
        new_ids = np.empty(0, dtype=np.int64)
        if exp_nodes.size and (room is None or room > 0):
            parents_np, acts_np = expansion_actions(exp_nodes, tree.children.numpy(), tree.ln_heuristic.numpy(),
                                                    noise[-1], config.expand)
            if room is not None and parents_np.size > room:
                parents_np, acts_np = parents_np[:room], acts_np[:room]
            new_ids = _expand_and_evaluate(model, tree, parents_np, acts_np, config=config,   # 2. and 3.
                                           evaluator=evaluator, prior=prior)
            evals += new_ids.size
        leaves = np.concatenate([term_leaves, new_ids])
        if room is not None and term_leaves.size > budget - sims:
            leaves = leaves[: budget - sims]
        _backup(tree, leaves, config.backup)                                 # 4.
        sims += leaves.size
        if progress is not None:
            progress(int(leaves.size))
        if on_iteration is not None:
            on_iteration(tree)

    q = tree.root_q()
    policy = tree.policy(config.root_action, config.gamma)
    if policy.sum() <= 0:
        raise RuntimeError("the search expanded no child of the root (budget too small?)")
    action = choose(policy, q, config.greedy, generator)
    n = tree.num_nodes
    seconds = time.perf_counter() - t0
    stats = SearchStats(simulations=sims, evaluations=evals, iterations=iters, seconds=seconds, tree_nodes=n,
                        max_depth=int(tree.depth[:n].max()), root_G=float(tree.G[ROOT]),
                        threads=torch.get_num_threads())
    return SearchResult(action=action, policy=policy, tree=tree, stats=stats, q=q)


class ActPlanner:
    """AcT as a :class:`~torchact.types.Planner`: a model, a config, an evaluator and an optional prior.

    With the sophisticated search and ``config.reuse``, the planner keeps the last decision's tree: it takes
    the agent loop's ``reset`` / ``observe`` hooks (``own_belief``), drops the tree at each episode's start
    and hands ``(tree, action)`` to the next :func:`search`, which starts from the child that holds the
    agent's posterior (the belief ``plan`` receives stays the agent's, exactly)."""

    def __init__(self, model: GenerativeModel, config: SearchConfig, *, evaluator: Optional[Evaluator] = None,
                 prior: Optional[HeuristicPrior] = None):
        self.model = model
        self.config = config
        self.evaluator = evaluator if evaluator is not None else ExactEFE()
        self.prior = prior
        self._last: Optional[tuple] = None

    @property
    def own_belief(self) -> bool:
        """True when the planner keeps its tree between decisions (it then wants the loop's hooks)."""
        return self.config.search == "sophisticated" and self.config.reuse

    def reset(self, seed: int, belief: Belief) -> None:
        """A new episode: no tree to reuse."""
        self._last = None

    def observe(self, action: int, observation: Any) -> None:
        """The action taken (the tree's child is found by its belief, so the observation is not needed)."""
        if self._last is not None:
            self._last = (self._last[0], int(action))

    def plan(self, belief: Belief, *, generator: torch.Generator,
             progress: Optional[Callable[[int], None]] = None,
             on_iteration: Optional[Callable[[Any], None]] = None) -> SearchResult:
        res = search(self.model, belief, config=self.config, generator=generator, evaluator=self.evaluator,
                     prior=self.prior, progress=progress, on_iteration=on_iteration,
                     previous=self._last if self.own_belief else None)
        if self.own_belief:
            self._last = (res.tree, res.action)
        return res

    def __repr__(self) -> str:
        return f"ActPlanner({self.config}, evaluator={self.evaluator!r})"
