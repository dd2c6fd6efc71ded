"""UCT (Kocsis & Szepesvári 2006): Monte Carlo tree search with UCB1 selection and random rollouts.

The baseline of the paper's trap experiments (sections 4.1-4.2). It plans on the *generative process*
(a state-level simulator), not on the agent's generative model, and plugs into the runner as
``--planner uct`` (undiscounted returns) or ``--planner uct-discounted`` (returns discounted by δ).

Simulator contract (what a problem must give UCT). The problem's environment has

    simulate(state, action, rng) -> (next_state, reward, done)

a pure function (it must not change the environment) on *flat state indices of the agent's model*
(C order over the model's factors), with ``rng`` a :class:`random.Random` for stochastic problems.
``reward`` is received on the transition, ``done`` ends the episode. The root state is sampled from the
belief handed to :meth:`UCTPlanner.plan` (for the fully observed MDPs here the belief is a point mass, so
the root is the true state). Problems that provide it: ``binary_tree`` and ``gx``.

One simulation (the same budget accounting as AcT, :mod:`torchact.search`):

1. **Selection.** From the root, while the node is fully expanded and not terminal, move to the child
   maximising the UCB1 score ``Q(v') + c * sqrt(2 ln N(v) / N(v'))`` (Auer et al. 2002; Kocsis &
   Szepesvári's bias term ``2 C_p sqrt(ln n / n_j)`` with ``C_p = c / sqrt(2)``; ties broken at random).
   ``c`` plays the role of AcT's ``kappa_p`` (the paper sets both to 1): AcT's ``E(v')`` is the same
   ``sqrt(2 ln N(v) / N(v'))``.
2. **Expansion.** At a node that is not fully expanded, create one child for an unused action drawn at
   random (as AcT's ``expand="one"``).
3. **Rollout.** From the new node, uniformly random actions until ``done`` or the depth limit
   ``d_max`` (the same ``ceil(ln eps / ln delta)`` as AcT); the return is
   ``sum_t gamma^t r_t`` with ``gamma = delta`` (discounted) or 1 (undiscounted).
4. **Backup.** Every node on the path adds the return from its incoming edge onward to ``W`` and 1 to
   ``N`` (the root counts visits only).

A simulation that ends at a terminal node (``done``, or at depth ``d_max``) creates nothing and backs up
the path's rewards; like AcT's terminal revisits it counts as one simulation. So after ``n`` simulations
the tree has at most ``n + 1`` nodes.

Acting: the root's child with the most visits (ties: higher mean, then lower index), or with the highest
mean (``recommend="value"``); the policy reported is the visit distribution.

The tree is a struct of arrays indexed by node id (plain Python lists while searching: the search is a
scalar loop and lists are the fastest store for it; :meth:`UCTTree.tensors` gives torch copies).
"""
from __future__ import annotations

import math
import random
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Literal, Optional

import torch

from .model import Belief, GenerativeModel
from .planners import register_planner
from .search_base import SearchConfig

__all__ = ["UCTConfig", "UCTTree", "UCTResult", "UCTPlanner", "uct_search", "sample_state", "NO_CHILD"]

NO_CHILD = -1


@dataclass(frozen=True)
class UCTConfig:
    """Hyperparameters of one UCT decision.

    simulations: simulations per decision (one = one new node and its rollout, or one terminal visit).
    c: exploration constant in ``Q + c sqrt(2 ln N(v) / N(v'))`` (the paper's ``kappa_p``).
    discount: ``gamma`` of the returns; 1.0 = undiscounted (the objective of the deceptive tree).
    max_depth: depth limit ``d_max`` of tree and rollouts (nodes there are terminal).
    recommend: ``"visits"`` (most visited root child) or ``"value"`` (highest mean return).
    """

    simulations: int = 5000
    c: float = 1.0
    discount: float = 1.0
    max_depth: int = 18
    recommend: Literal["visits", "value"] = "visits"

    def __post_init__(self):
        if not isinstance(self.simulations, int) or self.simulations < 1:
            raise ValueError(f"simulations must be a positive integer, got {self.simulations!r}")
        if not math.isfinite(self.c) or self.c < 0:
            raise ValueError(f"c must be a finite number >= 0, got {self.c}")
        if not 0 < self.discount <= 1:
            raise ValueError(f"discount must be in (0, 1], got {self.discount}")
        if not isinstance(self.max_depth, int) or self.max_depth < 1:
            raise ValueError(f"max_depth must be a positive integer, got {self.max_depth!r}")
        if self.recommend not in ("visits", "value"):
            raise ValueError(f"recommend must be 'visits' or 'value', got {self.recommend!r}")

    @classmethod
    def from_search_config(cls, config: SearchConfig, *, discounted: bool) -> "UCTConfig":
        """The UCT counterpart of an AcT config: same budget, ``c = kappa``, same depth limit."""
        if config.simulations is None:
            raise ValueError("UCT needs a simulation budget (--sims); a time budget alone is not supported")
        return cls(simulations=config.simulations, c=config.kappa, discount=config.delta if discounted else 1.0,
                   max_depth=config.max_depth)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class UCTTree:
    """Struct of arrays (lists) indexed by node id; node 0 is the root.

    parent, action, depth, state: ``[n]`` ints; reward ``[n]`` (received on the edge into the node);
    terminal ``[n]`` bools; children ``[n * U]`` (``NO_CHILD`` where not expanded, row-major);
    visits ``[n]``; W ``[n]`` (sum of the returns from the node's incoming edge onward).
    """

    num_actions: int
    parent: list = field(default_factory=list)
    action: list = field(default_factory=list)
    depth: list = field(default_factory=list)
    state: list = field(default_factory=list)
    reward: list = field(default_factory=list)
    terminal: list = field(default_factory=list)
    children: list = field(default_factory=list)
    n_children: list = field(default_factory=list)
    visits: list = field(default_factory=list)
    W: list = field(default_factory=list)

    @property
    def num_nodes(self) -> int:
        return len(self.parent)

    def add(self, parent: int, action: int, depth: int, state: int, reward: float, terminal: bool) -> int:
        i = len(self.parent)
        self.parent.append(parent)
        self.action.append(action)
        self.depth.append(depth)
        self.state.append(state)
        self.reward.append(reward)
        self.terminal.append(terminal)
        self.children.extend([NO_CHILD] * self.num_actions)
        self.n_children.append(0)
        self.visits.append(0)
        self.W.append(0.0)
        if parent >= 0:
            self.children[parent * self.num_actions + action] = i
            self.n_children[parent] += 1
        return i

    def child(self, node: int, action: int) -> int:
        return self.children[node * self.num_actions + action]

    def Q(self, node: int) -> float:
        """Mean return from the node's incoming edge onward."""
        return self.W[node] / self.visits[node] if self.visits[node] else 0.0

    def best_child(self, node: int, rule: str = "visits") -> int:
        """The recommended child of ``node`` (``NO_CHILD`` if it has none): most visits (ties: higher mean,
        then lower action) or highest mean (ties: more visits, then lower action)."""
        best, key = NO_CHILD, None
        for a in range(self.num_actions):
            ch = self.children[node * self.num_actions + a]
            if ch == NO_CHILD:
                continue
            k = (self.visits[ch], self.Q(ch)) if rule == "visits" else (self.Q(ch), self.visits[ch])
            if key is None or k > key:
                best, key = ch, k
        return best

    def tensors(self) -> dict[str, torch.Tensor]:
        """Torch copies of the node fields (``children`` as ``[n, U]``)."""
        n, U = self.num_nodes, self.num_actions
        return {"parent": torch.tensor(self.parent), "action": torch.tensor(self.action),
                "depth": torch.tensor(self.depth), "state": torch.tensor(self.state),
                "reward": torch.tensor(self.reward, dtype=torch.float64), "terminal": torch.tensor(self.terminal),
                "children": torch.tensor(self.children).view(n, U), "visits": torch.tensor(self.visits),
                "W": torch.tensor(self.W, dtype=torch.float64)}


@dataclass
class UCTResult:
    """What one UCT decision returns (the same shape as AcT's ``SearchResult``)."""

    action: int
    policy: torch.Tensor  # [U] visit distribution over the root's children
    tree: UCTTree
    stats: dict = field(default_factory=dict)


def sample_state(model: GenerativeModel, belief: Belief, rng: random.Random) -> int:
    """Draw a flat (C-order) hidden-state index from a batch-of-one belief."""
    if belief.batch != 1:
        raise ValueError(f"UCT plans from one belief, got a batch of {belief.batch}")
    flat = 0
    for f, S in enumerate(model.sizes):
        v = belief.val[f][0].tolist()
        i = belief.idx[f][0].tolist() if belief.idx[f] is not None else range(S)
        r, acc, pick = rng.random() * sum(v), 0.0, None
        for s, p in zip(i, v):
            if p <= 0:
                continue
            acc += p
            pick = s
            if acc >= r:
                break
        if pick is None:
            raise ValueError(f"belief over factor {model.factors[f].name!r} has no mass")
        flat = flat * S + int(pick)
    return flat


def uct_search(simulate: Callable, root_state: int, num_actions: int, *, config: UCTConfig, rng: random.Random,
               callback: Optional[Callable[[int, UCTTree], None]] = None) -> UCTResult:
    """Run UCT from ``root_state`` with the simulator ``simulate(state, action, rng)``.

    Args:
        simulate: the generative process (see the module docstring).
        root_state: the root's state (a flat index for :class:`UCTPlanner`; any value ``simulate`` takes).
        num_actions: ``U``.
        config: hyperparameters.
        rng: the source of every random draw (tie-breaks, expansion order, rollouts, the simulator's).
        callback: optional ``callback(n, tree)`` after each simulation ``n = 1, 2, ...`` (for anytime curves).
    Returns:
        :class:`UCTResult` (action, visit policy ``[U]``, tree, stats).
    """
    t0 = time.perf_counter()
    U, c, gamma, dmax = num_actions, config.c, config.discount, config.max_depth
    tree = UCTTree(U)
    tree.add(-1, -1, 0, root_state, 0.0, False)
    ch, N, W = tree.children, tree.visits, tree.W
    rand, randrange = rng.random, rng.randrange
    rollout_steps = 0
    for n in range(1, config.simulations + 1):
        # 1. selection (UCB1) -------------------------------------------------------------------------
        node, path = 0, [0]
        while not tree.terminal[node] and tree.n_children[node] == U:
            lnN = math.log(N[node])
            best, best_s, ties = NO_CHILD, -math.inf, 1
            base = node * U
            for a in range(U):
                j = ch[base + a]
                s = W[j] / N[j] + c * math.sqrt(2.0 * lnN / N[j])   # Q + c sqrt(2 ln N(v) / N(v'))
                if s > best_s:
                    best, best_s, ties = j, s, 1
                elif s == best_s:                                    # random tie-break (reservoir)
                    ties += 1
                    if randrange(ties) == 0:
                        best = j
            node = best
            path.append(node)
        # 2. expansion: one random unused action ------------------------------------------------------
        ret = 0.0
        if not tree.terminal[node]:
            base = node * U
            unused = [a for a in range(U) if ch[base + a] == NO_CHILD]
            a = unused[randrange(len(unused))]
            s2, r, done = simulate(tree.state[node], a, rng)
            d2 = tree.depth[node] + 1
            node = tree.add(node, a, d2, s2, float(r), bool(done) or d2 >= dmax)
            path.append(node)
            # 3. rollout: uniformly random actions to the end or the depth limit ---------------------
            s, d, disc, over = s2, d2, 1.0, bool(done) or d2 >= dmax
            while not over:
                s, r, done = simulate(s, randrange(U), rng)
                d += 1
                ret += disc * r                                      # return from the new node's state on
                disc *= gamma
                rollout_steps += 1
                over = done or d >= dmax
        # 4. backup: return from each node's incoming edge onward -------------------------------------
        for v in reversed(path):
            N[v] += 1
            if v:
                ret = tree.reward[v] + gamma * ret
                W[v] += ret
        if callback is not None:
            callback(n, tree)
    # acting -------------------------------------------------------------------------------------------
    visits = torch.zeros(U, dtype=torch.float64)
    for a in range(U):
        j = ch[a]
        if j != NO_CHILD:
            visits[a] = N[j]
    policy = visits / visits.sum()
    best = tree.best_child(0, config.recommend)
    stats = {"simulations": config.simulations, "evaluations": tree.num_nodes - 1, "rollout_steps": rollout_steps,
             "seconds": time.perf_counter() - t0, "tree_nodes": tree.num_nodes, "max_depth": max(tree.depth),
             "root_value": tree.Q(best)}
    return UCTResult(action=tree.action[best], policy=policy, tree=tree, stats=stats)


class UCTPlanner:
    """UCT as a :class:`~torchact.types.Planner` on a problem's simulator (``env.simulate``)."""

    def __init__(self, simulate: Callable, model: GenerativeModel, config: UCTConfig):
        self.simulate = simulate
        self.model = model
        self.config = config

    @classmethod
    def for_problem(cls, problem, config: UCTConfig) -> "UCTPlanner":
        sim = getattr(problem.env, "simulate", None)
        if not callable(sim):
            raise ValueError(f"planner 'uct' needs an environment with simulate(state, action, rng) -> "
                             f"(next_state, reward, done); problem {problem.name!r} has none "
                             f"(problems with one: binary_tree, gx)")
        return cls(sim, problem.model, config)

    def plan(self, belief: Belief, *, generator: torch.Generator,
             callback: Optional[Callable[[int, UCTTree], None]] = None, progress=None) -> UCTResult:
        seed = int(torch.randint(0, 2 ** 62, (1,), generator=generator))
        rng = random.Random(seed)
        root = sample_state(self.model, belief, rng)
        res = uct_search(self.simulate, root, self.model.num_actions, config=self.config, rng=rng, callback=callback)
        if progress is not None:
            progress(res.stats["simulations"])
        return res

    def __repr__(self) -> str:
        return f"UCTPlanner({self.config})"


#: what the runner's flags set in UCT (:meth:`UCTConfig.from_search_config`; plain UCT reads ``delta`` only
#: through the depth limit ``d_max``); the runner refuses the others (:func:`torchact.config.check_planner_reads`)
RUNNER_READS = ("simulations", "kappa", "delta", "epsilon")


@register_planner("uct", progress=True, reads=RUNNER_READS)
def _uct(problem, config: SearchConfig, evaluator=None):
    """UCT on undiscounted returns (the deceptive tree's objective), ``c = kappa``."""
    return UCTPlanner.for_problem(problem, UCTConfig.from_search_config(config, discounted=False))


@register_planner("uct-discounted", progress=True, reads=RUNNER_READS)
def _uct_discounted(problem, config: SearchConfig, evaluator=None):
    """UCT on returns discounted by ``delta``."""
    return UCTPlanner.for_problem(problem, UCTConfig.from_search_config(config, discounted=True))
