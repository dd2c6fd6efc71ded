"""POMCP (Silver & Veness 2010, "Monte-Carlo Planning in Large POMDPs") on any torchact generative model.

``--planner pomcp`` plans on the agent's :class:`~torchact.model.GenerativeModel` used as a simulator:
``s' ~ B_f(. | parents, a)`` factor by factor, ``o_m ~ A_m(. | s', a)`` for every *observed* modality
(pre-action modalities are never perceived, :func:`torchact.efe.perceive`, so they are not simulated as
observations either), and a reward ``r(s, a, o)`` from the problem's reward hook (:func:`reward_model`;
per problem in docs/peers.md). So it runs on every registered problem and every ``.pomdp`` file.

One simulation (Silver & Veness's Algorithm 1, iteratively):

1. **Root sample.** ``s ~ b(h_0)``, the root belief handed to :meth:`POMCPPlanner.plan` (each factor
   drawn from its marginal), or, with ``root="particles"``, a particle of the planner's own filter.
2. **Selection** in the tree of histories: at a history ``h`` take the action maximising UCB1
   ``V(ha) + c sqrt(ln N(h) / N(ha))`` (unvisited actions first, ties at random), sample ``(s', o, r)``
   from the simulator, add ``s`` to ``h``'s particles ``B(h)`` and go on to the history ``hao``.
3. **Expansion.** A history not in the tree is added (every action with ``N = V = 0``), and
4. **Leaf value** of the new history, up to the horizon ``d_max`` (in the runner AcT's
   ``ceil(ln eps / ln delta)``; Silver & Veness stop where ``gamma^d < 0.01``, ``--epsilon 0.01`` here).
   By default (``leaf="mixed"``, issue 25; a deviation from Silver & Veness) the midpoint of two values
   tabulated once on the joint states: the best return with the state known (``leaf="mdp"``, value
   iteration, :func:`expected_rollout_values` with ``best=True``; optimistic: it values every belief as if
   the state were known) and the best return of repeating one action (``leaf="blind"``,
   :func:`blind_values`; a policy that ignores its observations, so it cannot over-value information),
   as AlphaGo mixes its two leaf evaluations half and half. ``leaf="expected"``: the rollout policy's
   expected return; ``leaf="sampled"`` (Silver & Veness, and the fallback where the joint table is too
   large): one rollout, actions from the rollout policy (uniform, or the problem's preferred actions) until
   a terminal state or ``d_max``. docs/peers.md section 3b says why (Tiger got worse with the budget).
5. **Backup.** ``R = r + gamma R'`` along the path; ``N(h) += 1``, ``N(ha) += 1``,
   ``V(ha) += (R - V(ha)) / N(ha)``.

**Tree reuse** (``reuse=True``, the default; Silver & Veness's section 3.2; issue 25, docs/peers.md section 3d): after the real action ``a`` and
observation ``o`` (the agent loop's :meth:`POMCPPlanner.observe`) the subtree of the history ``hao``, its
counts, values and particles, is the next decision's tree (:meth:`POMCPTree.subtree`) and the new
simulations are added to it; where the last tree never reached ``hao`` the search starts a new one. With
``root="exact"`` the root states are still drawn from the agent's exact belief, which is the law of the
states the kept subtree's simulations reached ``hao`` with (``b(h)`` pushed through ``a`` and conditioned on
``o``; exactly so on a joint belief, while a mean-field one drops correlations the subtree keeps), so no
particle has to be topped up; the kept values were gathered with one step less to ``d_max``.

A simulated state that is terminal (absorbing in some factor, :attr:`GenerativeModel.absorbing`) ends
the simulation. Acting: the root action with the highest ``V`` (Silver & Veness), the policy reported is
the root's visit distribution. The exploration constant (:func:`exploration_constant`, ``--kappa``) is
``c = kappa * (R_hi - R_lo)``, one step's reward range, over the tabulated ``mixed`` / ``mdp`` / ``blind``
leaves, and ``c = kappa *
(R_hi - R_lo) * sum_{t < d_max} gamma^t``, the range of discounted returns over the horizon, over a rollout
leaf (``exploration="auto"``; Silver & Veness's ``c = R_hi - R_lo`` is the range of returns seen in trial
runs). A pessimistic rollout leaf needs the wide ``c`` (else the first-tried action's deeper subtree wins);
a leaf whose error is a few steps' rewards needs only one reward range (docs/peers.md section 3b).

**Beliefs.** The runner's agent loop tracks every planner's belief exactly (:func:`torchact.efe.perceive`),
and ``root="exact"`` (the default) draws the root states from that belief. POMCP's own belief, a particle
set updated from the simulator by rejection sampling with importance resampling when rejection starves
(:func:`update_particles`), is ``root="particles"``: :meth:`POMCPPlanner.observe` (called by a loop that
drives the planner, e.g. ``benchmarks/peers.py``) updates it. Every history node keeps the particles that
reached it (:meth:`POMCPTree.particles`).

**Hot loop.** No torch op and no per-node object per simulation: every conditional is a flat Python list
of child values and cumulative probabilities (one row of ``R`` entries per ``(action, parent value)``,
sampled by a linear scan over at most ``R`` entries; deterministic tables are a plain index), the tree a
struct of arrays (lists; histories ``[n]``, action nodes ``[n * U]``) with one dict from
``(action node, observation)`` to the child history, and the particles two flat lists (node, state).
"""
from __future__ import annotations

import bisect
import math
import random
import time
import dataclasses
from dataclasses import asdict, dataclass, field
from typing import Callable, Literal, Optional, Sequence

import numpy as np
import torch

from .model import Belief, GenerativeModel
from .planners import register_planner
from .reward import RewardModel, resolve_reward
from .search_base import SearchConfig

__all__ = ["POMCPConfig", "Simulator", "RewardModel", "reward_model", "POMCPTree", "POMCPResult", "pomcp_search",
           "POMCPPlanner", "update_particles", "preferred_rollout", "exploration_constant", "blind_values"]


#: the values of a new history (:attr:`POMCPConfig.leaf`)
LEAVES = ("mdp", "blind", "mixed", "expected", "sampled")
#: the rules for UCB1's ``c`` (:attr:`POMCPConfig.exploration`)
EXPLORATION = ("auto", "bound", "reward", "observed", "values")


@dataclass(frozen=True)
class POMCPConfig:
    """Hyperparameters of one POMCP decision.

    simulations / seconds: the budget (either or both; the search stops at the first reached).
    kappa: exploration constant in units of a reward range (``exploration`` says which, :func:`exploration_constant`).
    discount: ``gamma``.
    max_depth: horizon of tree and rollouts (from the runner: AcT's ``d_max = ceil(ln eps / ln delta)``, as UCT).
    root: ``"exact"`` (root states drawn from the belief handed to ``plan``) or ``"particles"`` (the
        planner's own particle filter, see :meth:`POMCPPlanner.observe`).
    particles: size of the particle filter's set.
    leaf: the value of a new history: ``"mixed"`` (the default), the midpoint of ``"mdp"`` and ``"blind"``;
        ``"mdp"``, the best return with the state known (value iteration on the joint states: an optimistic
        bound, no sampling noise; the default before, it over-listens on Tiger, docs/peers.md 3b);
        ``"blind"``, the best return of repeating one action (:func:`blind_values`); ``"expected"``, the
        rollout policy's expected return from its state; all tabulated once per planner
        (:func:`expected_rollout_values`; one sampled rollout where the joint table is too large);
        ``"sampled"``, one sampled rollout (Silver & Veness). Issue 25: the sampled rollout's noise decided
        Tiger's actions, and the uniform rollout's pessimism made it worse with the budget (docs/peers.md 3b).
    exploration: ``c`` of UCB1: ``"auto"`` (the default), ``"reward"`` over a tabulated ``mixed``, ``mdp`` or
        ``blind`` leaf, else
        ``"bound"``; ``"bound"``, ``kappa`` times the a-priori bound of :func:`exploration_constant`;
        ``"reward"``, ``kappa (R_hi - R_lo)``, one step's reward range; ``"observed"``, ``kappa`` times the range of the returns seen so far in
        this search (Silver & Veness's ``R_hi - R_lo`` of returns, taken online; the bound until two returns
        differ); ``"values"``, ``kappa`` times the range of the action values ``V(ha)`` the tree has held
        (min-max normalised values, as MuZero's).
    reuse: keep the tree between decisions (the default, issue 25; Silver & Veness, section 3.2): after the real action ``a`` and
        observation ``o`` the subtree of the history ``hao`` (its counts, values and particles) is the next
        decision's tree (:meth:`POMCPTree.subtree`), the new simulations added to it; a new tree where the
        last one never reached ``hao``. Needs the agent loop's ``reset`` / ``observe`` hooks
        (:attr:`POMCPPlanner.own_belief`).
    """

    simulations: Optional[int] = 1000
    seconds: Optional[float] = None
    kappa: float = 1.0
    discount: float = 0.95
    max_depth: int = 90
    root: Literal["exact", "particles"] = "exact"
    particles: int = 1000
    leaf: Literal["mdp", "blind", "mixed", "expected", "sampled"] = "mixed"
    exploration: Literal["auto", "bound", "reward", "observed", "values"] = "auto"
    reuse: bool = True

    def __post_init__(self):
        if self.simulations is None and self.seconds is None:
            raise ValueError("POMCP needs a simulation budget (--sims), a time budget (--seconds), or both")
        if self.simulations is not None and (not isinstance(self.simulations, int) or self.simulations < 1):
            raise ValueError(f"simulations must be a positive integer, got {self.simulations!r}")
        if self.seconds is not None and not self.seconds > 0:
            raise ValueError(f"seconds must be positive, got {self.seconds!r}")
        if not math.isfinite(self.kappa) or self.kappa < 0:
            raise ValueError(f"kappa (the exploration constant) must be a finite number >= 0, got {self.kappa}")
        if not 0 < self.discount <= 1:
            raise ValueError(f"discount must be in (0, 1], got {self.discount}")
        if not isinstance(self.max_depth, int) or self.max_depth < 1:
            raise ValueError(f"max_depth must be a positive integer, got {self.max_depth!r}")
        if self.root not in ("exact", "particles"):
            raise ValueError(f"root must be 'exact' or 'particles', got {self.root!r}")
        if not isinstance(self.particles, int) or self.particles < 1:
            raise ValueError(f"particles must be a positive integer, got {self.particles!r}")
        if self.leaf not in LEAVES:
            raise ValueError(f"leaf must be one of {', '.join(map(repr, LEAVES))}, got {self.leaf!r}")
        if self.exploration not in EXPLORATION:
            raise ValueError(f"exploration must be one of {', '.join(map(repr, EXPLORATION))}, got {self.exploration!r}")
        if not isinstance(self.reuse, bool):
            raise ValueError(f"reuse must be True or False, got {self.reuse!r}")

    @classmethod
    def from_search_config(cls, config: SearchConfig) -> "POMCPConfig":
        """The runner's options: ``--sims``, ``--seconds``, ``--kappa`` (exploration), ``--delta`` (discount),
        ``--epsilon`` (the depth limit ``d_max``, the same as AcT's)."""
        return cls(simulations=config.simulations, seconds=config.seconds, kappa=config.kappa,
                   discount=config.delta, max_depth=config.max_depth)

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------------------------------
# The reward: the problem's (its reward hook), else the preferences
# --------------------------------------------------------------------------------------------------
def _preference_reward(problem) -> RewardModel:
    """Fallback: the model's log-preferences ``ln C`` (the EFE's extrinsic term) as the reward: ``ln C_m(o_m)``
    of every observed modality, and ``E[ln C_m | s, a]`` of every pre-action one, read on the modality's
    parents (any factors, in any order) of every joint state."""
    m = problem.model
    U, J = m.num_actions, m.num_states
    joint = np.arange(J)
    sa = None
    obs = []
    for mod, cond, lnc in zip(m.modalities, m.A, m.lnC):
        if mod.pre_action:
            tab = cond.table
            ex = (tab.prob * lnc[tab.index]).sum(-1).to(torch.float64).numpy()   # [U', P]: P over the parents
            ex = np.broadcast_to(ex[:, _parent_index(m, cond.parents, joint)], (U, J))
            sa = ex.copy() if sa is None else sa + ex
            obs.append(None)
        else:
            obs.append(lnc.tolist())
    return RewardModel(None if sa is None else sa.tolist(), obs, "preferences: ln C of the outcomes")


def reward_model(problem) -> RewardModel:
    """The reward POMCP plans for on ``problem``: the environment's, from the problem's reward hook
    (``problem.reward``, :func:`torchact.reward.resolve_reward`), else ``ln C`` (:func:`_preference_reward`)."""
    given = resolve_reward(getattr(problem, "reward", None), problem.model)
    return given if given is not None else _preference_reward(problem)


# --------------------------------------------------------------------------------------------------
# The simulator: flat tables for sampling
# --------------------------------------------------------------------------------------------------
class _Cond:
    """One conditional as flat lists: ``idx``/``cum`` of length ``U' * P * R`` (row ``(u, p)``)."""

    __slots__ = ("parents", "strides", "P", "R", "act", "idx", "cum", "prob")

    def __init__(self, parents, sizes, table):
        self.parents = list(parents)
        st, acc = [], 1
        for s in reversed(sizes):
            st.append(acc)
            acc *= s
        self.strides = list(reversed(st))
        Up, P, R = table.index.shape
        self.P, self.R, self.act = P, R, Up > 1
        cum = table.prob.to(torch.float64).cumsum(-1)
        cum = cum / cum[..., -1:].clamp_min(1e-300)                  # the last real entry's cum is exactly 1
        self.idx = table.index.reshape(-1).tolist()
        self.cum = cum.reshape(-1).tolist()
        self.prob = table.prob.to(torch.float64).reshape(-1).tolist()

    def row(self, s, a: int) -> int:
        p = 0
        for q, st in zip(self.parents, self.strides):
            p += s[q] * st
        return ((a if self.act else 0) * self.P + p) * self.R

    def sample(self, s, a: int, rand) -> int:
        base = self.row(s, a)
        if self.R == 1:
            return self.idx[base]
        x, k, end, cum = rand(), base, base + self.R - 1, self.cum
        while k < end and x >= cum[k]:
            k += 1
        return self.idx[k]

    def likelihood(self, s, a: int, value: int) -> float:
        base = self.row(s, a)
        return sum(self.prob[k] for k in range(base, base + self.R) if self.idx[k] == value and self.prob[k] > 0)


class Simulator:
    """The generative model as a sampler: ``step(s, a, rand) -> (s', observation key, reward, terminal)``.

    States are lists of factor values; the observation key is the mixed-radix number of the observed
    modalities' outcomes (model order). ``rand`` is a ``random.Random().random``.
    """

    def __init__(self, model: GenerativeModel, reward: RewardModel):
        self.model = model
        self.F, self.U = len(model.sizes), model.num_actions
        self.B = [_Cond(c.parents, c.sizes, c.table) for c in model.B]
        self.observed = [m for m, mod in enumerate(model.modalities) if not mod.pre_action]
        self.A = [_Cond(model.A[m].parents, model.A[m].sizes, model.A[m].table) for m in self.observed]
        self.O = [int(model.modalities[m].size) for m in self.observed]
        self.absorbing = [None if a is None else a.tolist() for a in model.absorbing]
        st, acc = [], 1
        for s in reversed(model.sizes):
            st.append(acc)
            acc *= s
        self.strides = list(reversed(st))
        self.reward = reward
        self.r_sa = reward.sa
        self.r_obs = [reward.obs[m] for m in self.observed]
        unobserved_reward = [m for m, r in enumerate(reward.obs) if r is not None and m not in self.observed]
        if unobserved_reward:
            raise ValueError(f"reward on unobserved modalities {unobserved_reward}")
        self.r_lo, self.r_hi = reward.bounds()

    def flat(self, s) -> int:
        f = 0
        for v, st in zip(s, self.strides):
            f += v * st
        return f

    def unflat(self, j: int) -> list:
        out = []
        for st, S in zip(self.strides, self.model.sizes):
            out.append((j // st) % S)
        return out

    def terminal(self, s) -> bool:
        for f, mask in enumerate(self.absorbing):
            if mask is not None and mask[s[f]]:
                return True
        return False

    def step(self, s, a: int, rand):
        r = self.r_sa[a][self.flat(s)] if self.r_sa is not None else 0.0
        s2 = [c.sample(s, a, rand) for c in self.B]
        key = 0
        for c, O, ro in zip(self.A, self.O, self.r_obs):
            o = c.sample(s2, a, rand)
            key = key * O + o
            if ro is not None:
                r += ro[o]
        return s2, key, r, self.terminal(s2)

    def obs_key(self, obs: Sequence[Optional[int]]) -> int:
        """The key of a real observation (one entry per modality of the model, as the environment gives it)."""
        key = 0
        for m, O in zip(self.observed, self.O):
            if obs[m] is None:
                raise ValueError(f"observation of modality {self.model.modalities[m].name!r} is missing")
            key = key * O + int(obs[m])
        return key

    def obs_likelihood(self, s2, a: int, key: int) -> float:
        """``prod_m A_m(o_m | s', a)`` of the observation with key ``key``."""
        p = 1.0
        for c, O in zip(reversed(self.A), reversed(self.O)):
            key, o = divmod(key, O)
            p *= c.likelihood(s2, a, o)
        return p


class _RootSampler:
    """Draws root states from a (mean-field) belief: each factor from its marginal (bisect on cumulants)."""

    def __init__(self, model: GenerativeModel, belief: Belief):
        if belief.batch != 1:
            raise ValueError(f"POMCP plans from one belief, got a batch of {belief.batch}")
        self.vals, self.cums = [], []
        for f in range(len(model.sizes)):
            v = belief.val[f][0].to(torch.float64)
            i = belief.idx[f][0] if belief.idx[f] is not None else torch.arange(v.shape[0])
            keep = v > 0
            v, i = v[keep], i[keep]
            if v.numel() == 0:
                raise ValueError(f"belief over factor {model.factors[f].name!r} has no mass")
            c = v.cumsum(0)
            self.vals.append(i.tolist())
            self.cums.append((c / c[-1]).tolist())

    def __call__(self, rand) -> list:
        out = []
        for v, c in zip(self.vals, self.cums):
            k = bisect.bisect_right(c, rand())
            out.append(v[min(k, len(v) - 1)])
        return out


def preferred_rollout(problem, sim: Simulator, chunk: int = 4096) -> Optional[tuple[list, list]]:
    """The problem's heuristic prior (``problem.prior``, e.g. RockSample's section 4.3 rule) as POMCP's
    preferred actions in rollouts: the prior read on the point-mass belief of every joint state, once.

    Returns ``(mask_of_state [S_joint], actions_of_mask [M])`` (state -> index of its set of preferred
    actions -> the actions), or None when the problem has no prior.
    """
    prior = problem.prior
    if prior is None:
        return None
    m = problem.model
    J = m.num_states
    masks: dict[tuple, int] = {}
    of_state = []
    for lo in range(0, J, chunk):
        j = torch.arange(lo, min(J, lo + chunk))
        vals, idxs = [], []
        for f, S in enumerate(m.sizes):
            v = (j // sim.strides[f]) % S
            if m.dense[f]:
                vals.append(torch.nn.functional.one_hot(v, S).to(m.dtype))
                idxs.append(None)
            else:
                vals.append(torch.ones(len(j), 1, dtype=m.dtype))
                idxs.append(v.unsqueeze(1))
        lp = prior(m, Belief(vals, idxs))                             # [B, U] log-prior
        pref = (lp >= lp.max(1, keepdim=True).values - 1e-9).numpy()
        for row in pref:
            key = tuple(np.flatnonzero(row).tolist())
            of_state.append(masks.setdefault(key, len(masks)))
    actions = [None] * len(masks)
    for key, i in masks.items():
        actions[i] = list(key)
    return of_state, actions


#: the largest ``joint states x actions x joint successors`` for which :func:`expected_rollout_values` tabulates
MAX_EXPECTED_ROLLOUT = 4_000_000


def _parent_index(model: GenerativeModel, parents, joint: np.ndarray) -> np.ndarray:
    """The flat index over ``parents`` (C order) of every joint state in ``joint``."""
    strides = np.cumprod([1] + list(model.sizes[::-1]))[-2::-1]
    p = np.zeros(len(joint), dtype=np.int64)
    for q in parents:
        p = p * model.sizes[q] + (joint // strides[q]) % model.sizes[q]
    return p


def expected_rollout_values(sim: Simulator, gamma: float, depth: int,
                            rollout: Optional[tuple[list, list]] = None, best: bool = False,
                            blind: bool = False) -> Optional[list]:
    """The expected return of the rollout policy (uniform, or uniform over the preferred actions of
    :func:`preferred_rollout`) from every joint state, for every number of steps left: ``V[k][s]``,
    ``V_0 = 0``, ``V_k(s) = sum_u pi(u | s) [R(s, u) + sum_s' T(s' | s, u) (R_o(s', u) + gamma [s' not
    terminal] V_{k-1}(s'))]`` (``R_o``: the expected reward of the observation). It is what a sampled rollout
    estimates, without its sampling noise. ``best=True``: the max over ``u`` in place of the policy's mean
    (value iteration, the known-state optimum); ``blind=True``: one chain per action, ``alpha_u^k`` with
    ``alpha_u^{k-1}`` in the bracket, and ``V_k = max_u alpha_u^k`` (:func:`blind_values`). None when the
    joint transition is larger than :data:`MAX_EXPECTED_ROLLOUT` entries (then rollouts are sampled)."""
    m = sim.model
    J, U = m.num_states, sim.U
    joint = np.arange(J)
    strides = np.cumprod([1] + list(m.sizes[::-1]))[-2::-1]
    width = 1
    for c in m.B:
        width *= c.table.index.shape[-1]
    if J * U * width > MAX_EXPECTED_ROLLOUT:
        return None
    nxt, prob = [], []                                            # per action: [J, width] successors and probabilities
    for u in range(U):
        n_u, p_u = np.zeros((J, 1), dtype=np.int64), np.ones((J, 1))
        for f, c in enumerate(m.B):
            idx, pr = c.table.index.numpy(), c.table.prob.to(torch.float64).numpy()
            row = _parent_index(m, c.parents, joint)
            a = u if idx.shape[0] > 1 else 0
            n_u = (n_u[:, :, None] + idx[a][row][:, None, :] * strides[f]).reshape(J, -1)
            p_u = (p_u[:, :, None] * pr[a][row][:, None, :]).reshape(J, -1)
        nxt.append(n_u)
        prob.append(p_u)
    r_o = np.zeros((U, J))                                        # expected reward of the observation after u, at s'
    for c, mi in zip(sim.A, sim.observed):
        ro = sim.reward.obs[mi]
        if ro is None:
            continue
        tab = m.A[mi].table
        idx, pr = tab.index.numpy(), tab.prob.to(torch.float64).numpy()
        row = _parent_index(m, m.A[mi].parents, joint)
        ro = np.asarray(ro, dtype=np.float64)
        for u in range(U):
            a = u if idx.shape[0] > 1 else 0
            r_o[u] += (pr[a][row] * ro[idx[a][row]]).sum(-1)
    r_sa = np.asarray(sim.r_sa, dtype=np.float64) if sim.r_sa is not None else np.zeros((U, J))
    alive = np.array([not sim.terminal(sim.unflat(j)) for j in range(J)], dtype=np.float64)
    pi = np.full((J, U), 1.0 / U)
    if rollout is not None:
        of_state, actions = rollout
        pi = np.zeros((J, U))
        for j, k in enumerate(of_state):
            pi[j, actions[k]] = 1.0 / len(actions[k])
    V = [np.zeros(J)]
    alpha = np.zeros((J, U))                                      # blind: the return of repeating u, per u
    for _ in range(depth):
        cont = np.zeros((J, U))
        for u in range(U):
            after = r_o[u] + gamma * alive * (alpha[:, u] if blind else V[-1])   # [J] over s'
            cont[:, u] = r_sa[u] + (prob[u] * after[nxt[u]]).sum(-1)
        alpha = cont
        V.append(cont.max(-1) if best or blind else (pi * cont).sum(-1))
    return [v.tolist() for v in V]


def blind_values(sim: Simulator, gamma: float, depth: int) -> Optional[list]:
    """The blind-policy values (Hauskrecht 2000, "Value-function approximations for POMDPs", the usual lower
    bound of HSVI and DESPOT): ``V[k][s] = max_a alpha_a^k(s)``, where ``alpha_a^k`` is the expected return of
    repeating action ``a`` for ``k`` steps from ``s`` (:func:`expected_rollout_values` with ``blind=True``).
    A policy that ignores its observations: over-valuing information the way the known-state optimum
    (``best=True``) does is impossible; the one freedom kept, the action chosen per state, is its gap to the
    belief-level bound ``max_a sum_s b(s) alpha_a(s)``. None where the table is too large."""
    return expected_rollout_values(sim, gamma, depth, blind=True)


# --------------------------------------------------------------------------------------------------
# The tree and the search
# --------------------------------------------------------------------------------------------------
@dataclass
class POMCPTree:
    """Histories ``[n]`` (``N``, ``depth``), their action nodes ``[n * U]`` (``N``, ``V``), the observation
    edges ``(action node, observation key) -> history`` and the particles (flat: node, state)."""

    num_actions: int
    hN: list = field(default_factory=list)
    depth: list = field(default_factory=list)
    aN: list = field(default_factory=list)
    aV: list = field(default_factory=list)
    children: dict = field(default_factory=dict)
    p_node: list = field(default_factory=list)
    p_state: list = field(default_factory=list)

    @property
    def num_nodes(self) -> int:
        return len(self.hN)

    def add(self, depth: int) -> int:
        self.hN.append(0)
        self.depth.append(depth)
        self.aN.extend([0] * self.num_actions)
        self.aV.extend([0.0] * self.num_actions)
        return len(self.hN) - 1

    def root_visits(self) -> torch.Tensor:
        return torch.tensor(self.aN[:self.num_actions], dtype=torch.float64)

    def child(self, node: int, action: int, key: int) -> Optional[int]:
        return self.children.get((node * self.num_actions + action, key))

    def subtree(self, node: int) -> tuple["POMCPTree", int]:
        """The subtree below history ``node`` as a tree of its own (``node`` its root, depth 0; counts, values
        and particles kept, nodes renumbered breadth first). Returns ``(tree, nodes kept)``."""
        U = self.num_actions
        kids: dict = {}
        for (an, key), ch in self.children.items():
            kids.setdefault(an // U, []).append((an % U, key, ch))
        new, order = {node: 0}, [node]
        for h in order:                                   # breadth first: the list grows as it is read
            for _, _, ch in kids.get(h, ()):
                new[ch] = len(order)
                order.append(ch)
        t = POMCPTree(U)
        d0 = self.depth[node]
        for h in order:
            t.hN.append(self.hN[h])
            t.depth.append(self.depth[h] - d0)
            t.aN.extend(self.aN[h * U:(h + 1) * U])
            t.aV.extend(self.aV[h * U:(h + 1) * U])
            for a, key, ch in kids.get(h, ()):
                t.children[(new[h] * U + a, key)] = new[ch]
        for h, st in zip(self.p_node, self.p_state):
            j = new.get(h)
            if j is not None:
                t.p_node.append(j)
                t.p_state.append(st)
        return t, len(order)

    def particles(self, node: int) -> list:
        """The flat joint states of the particles that reached history ``node`` (``B(h)``)."""
        pn = np.asarray(self.p_node)
        return np.asarray(self.p_state)[pn == node].tolist()


@dataclass
class POMCPResult:
    """One decision (the shape of AcT's ``SearchResult``): ``q`` holds the root's action values ``V(h0 a)``
    (returns, higher is better; NaN where unvisited)."""

    action: int
    policy: torch.Tensor
    tree: POMCPTree
    q: torch.Tensor
    stats: dict = field(default_factory=dict)


def exploration_constant(sim: Simulator, config: POMCPConfig) -> float:
    """``c = kappa * (R_hi - R_lo) * sum_{t < d_max} gamma^t``: ``kappa`` times the range of the discounted
    returns over the horizon (Silver & Veness set ``c`` to the range of returns seen in trial runs; this is
    that range's a-priori bound from the one-step reward range); with ``exploration="reward"`` (``"auto"``
    over a tabulated ``mixed`` / ``mdp`` / ``blind`` leaf, resolved by :func:`pomcp_search`) ``kappa * (R_hi - R_lo)``."""
    g, d = config.discount, config.max_depth
    horizon = d if g >= 1 else (1 - g ** d) / (1 - g)
    if config.exploration == "reward":                       # the one-step reward range, no horizon factor
        horizon = 1.0
    return config.kappa * max(sim.r_hi - sim.r_lo, 1e-12) * horizon


def pomcp_search(sim: Simulator, root_sample: Callable, config: POMCPConfig, rng: random.Random,
                 rollout: Optional[tuple[list, list]] = None, leaf_values: Optional[list] = None,
                 tree: Optional[POMCPTree] = None) -> POMCPResult:
    """Run POMCP from root states ``root_sample(rand)`` (module docstring), adding the simulations to ``tree``
    (its node 0 the root: a kept subtree, :attr:`POMCPConfig.reuse`) or to a new tree. Returns :class:`POMCPResult`."""
    if config.exploration == "auto":   # one reward range over a tabulated bound leaf, the horizon bound over a rollout
        bound_leaf = leaf_values is not None and config.leaf in ("mdp", "blind", "mixed")
        config = dataclasses.replace(config, exploration="reward" if bound_leaf else "bound")
    t0 = time.perf_counter()
    U, gamma, dmax = sim.U, config.discount, config.max_depth
    c = c0 = exploration_constant(sim, config)
    observed_c = config.exploration == "observed"
    values_c = config.exploration == "values"
    lo_ret, hi_ret = math.inf, -math.inf
    reused = tree is not None
    if tree is None:
        tree = POMCPTree(U)
        tree.add(0)
    elif tree.num_actions != U or not tree.hN:
        raise ValueError(f"the tree to continue has {tree.num_actions} actions and {tree.num_nodes} nodes; the model has {U} actions")
    hN, aN, aV, children, depth = tree.hN, tree.aN, tree.aV, tree.children, tree.depth
    p_node, p_state = tree.p_node, tree.p_state
    rand, randrange = rng.random, rng.randrange
    step, terminal, flat = sim.step, sim.terminal, sim.flat
    of_state, pref_actions = rollout if rollout is not None else (None, None)
    budget = config.simulations if config.simulations is not None else 1 << 62
    deadline = t0 + config.seconds if config.seconds is not None else math.inf
    log, sqrt = math.log, math.sqrt
    n = rollout_steps = 0
    reused_nodes = tree.num_nodes if reused else (0 if config.reuse else None)
    path_a: list = []
    path_r: list = []
    while n < budget and (n == 0 or time.perf_counter() < deadline):
        n += 1
        s = root_sample(rand)
        h, d = 0, 0
        del path_a[:], path_r[:]
        ret = 0.0
        while True:
            # selection: UCB1 at history h (unvisited actions first, ties at random) ---------------
            base = h * U
            Nh = hN[h]
            best, best_s, ties = 0, -math.inf, 0
            lnN = log(Nh) if Nh > 0 else 0.0
            for a in range(U):
                na = aN[base + a]
                sc = math.inf if na == 0 else aV[base + a] + c * sqrt(lnN / na)
                if sc > best_s:
                    best, best_s, ties = a, sc, 1
                elif sc == best_s:
                    ties += 1
                    if randrange(ties) == 0:
                        best = a
            a = best
            p_node.append(h)
            p_state.append(flat(s))
            s, key, r, term = step(s, a, rand)
            path_a.append(base + a)
            path_r.append(r)
            d += 1
            if term or d >= dmax:
                break
            e = (base + a, key)
            nxt = children.get(e)
            if nxt is None:                                          # expansion, then rollout
                children[e] = tree.add(d)
                if leaf_values is not None:                          # the rollout's expected return
                    ret = leaf_values[dmax - d][flat(s)]
                    break
                disc = 1.0
                while d < dmax and not term:
                    if of_state is None:
                        u = randrange(U)
                    else:
                        acts = pref_actions[of_state[flat(s)]]
                        u = acts[randrange(len(acts))]
                    s, _, r, term = step(s, u, rand)
                    ret += disc * r
                    disc *= gamma
                    d += 1
                    rollout_steps += 1
                break
            h = nxt
        # backup: R = r + gamma R' along the path ------------------------------------------------
        for i in range(len(path_a) - 1, -1, -1):
            ret = path_r[i] + gamma * ret
            j = path_a[i]
            aN[j] += 1
            aV[j] += (ret - aV[j]) / aN[j]
            hN[j // U] += 1
            if values_c:
                v = aV[j]
                if v < lo_ret:
                    lo_ret = v
                if v > hi_ret:
                    hi_ret = v
        if values_c:
            c = config.kappa * (hi_ret - lo_ret) if hi_ret > lo_ret else c0
        elif observed_c:
            if ret < lo_ret:
                lo_ret = ret
            if ret > hi_ret:
                hi_ret = ret
            c = config.kappa * (hi_ret - lo_ret) if hi_ret > lo_ret else c0
    # acting: the highest value among the visited root actions -------------------------------------
    q = torch.full((U,), math.nan, dtype=torch.float64)
    for a in range(U):
        if aN[a]:
            q[a] = aV[a]
    visits = tree.root_visits()
    best = max((a for a in range(U) if aN[a]), key=lambda a: (aV[a], aN[a]))
    stats = {"simulations": n, "evaluations": 0, "rollout_steps": rollout_steps, "seconds": time.perf_counter() - t0,
             "tree_nodes": tree.num_nodes, "max_depth": max(depth), "root_value": aV[best], "exploration_c": c,
             "reused_nodes": reused_nodes}
    return POMCPResult(action=best, policy=visits / visits.sum(), tree=tree, q=q, stats=stats)


def update_particles(sim: Simulator, particles: Sequence[int], action: int, key: int, n: int, rng: random.Random,
                     max_tries: int = 20) -> tuple[list, str]:
    """The particle filter: ``n`` particles of ``b(hao)`` from the flat states ``particles`` of ``b(h)``.

    Rejection sampling from the simulator (a particle ``s``, ``s' ~ B``, ``o' ~ A``; kept when
    ``o' = o``; Silver & Veness's update) for at most ``max_tries * n`` draws; if fewer than ``n`` were
    accepted the rest come from importance resampling: every particle propagated once and weighted by
    ``A(o | s', a)``. Returns ``(particles, how)`` with ``how`` ``"rejection"`` or ``"importance"``.
    Raises ValueError when no particle can produce the observation.
    """
    if not particles:
        raise ValueError("the particle set is empty")
    rand, out = rng.random, []
    npart = len(particles)
    for _ in range(max_tries * n):
        s = sim.unflat(particles[int(rand() * npart)])
        s2, k, _, _ = sim.step(s, action, rand)
        if k == key:
            out.append(sim.flat(s2))
            if len(out) == n:
                return out, "rejection"
    prop, w = [], []
    for j in particles:
        s2 = [cd.sample(sim.unflat(j), action, rand) for cd in sim.B]
        prop.append(sim.flat(s2))
        w.append(sim.obs_likelihood(s2, action, key))
    tot = sum(w)
    if tot <= 0:
        raise ValueError("no particle explains the observation (particle deprivation)")
    cum = np.cumsum(w) / tot
    while len(out) < n:
        out.append(prop[min(bisect.bisect_right(cum, rand()), npart - 1)])
    return out, "importance"


class POMCPPlanner:
    """POMCP as a :class:`~torchact.types.Planner` on a problem's generative model."""

    def __init__(self, problem, config: POMCPConfig, reward: Optional[RewardModel] = None, rollout="problem"):
        self.problem, self.model, self.config = problem, problem.model, config
        self.reward = reward if reward is not None else reward_model(problem)
        self.sim = Simulator(self.model, self.reward)
        self.rollout = preferred_rollout(problem, self.sim) if rollout == "problem" else None
        if config.leaf in ("blind", "mixed"):
            self.leaf_values = blind_values(self.sim, config.discount, config.max_depth)
            if config.leaf == "mixed" and self.leaf_values is not None:
                hi = expected_rollout_values(self.sim, config.discount, config.max_depth, best=True)
                self.leaf_values = [(0.5 * (np.asarray(a) + np.asarray(b))).tolist() for a, b in zip(hi, self.leaf_values)]
        elif config.leaf != "sampled":
            self.leaf_values = expected_rollout_values(self.sim, config.discount, config.max_depth, self.rollout,
                                                       best=config.leaf == "mdp")
        else:
            self.leaf_values = None
        self.rng = random.Random(0)
        self.particles: Optional[list] = None
        self.exact_since: Optional[int] = None  # the real step at which the filter starved (then: the exact belief)
        self._steps = 0
        self._last: Optional[POMCPTree] = None  # reuse: the last decision's tree, then the kept subtree
        self._kept: Optional[POMCPTree] = None

    # the loop's hooks: the planner's own belief (root="particles") and the kept tree (reuse) -----------
    @property
    def own_belief(self) -> bool:
        """Whether the agent loop must drive :meth:`reset` / :meth:`observe` (``root="particles"``, or
        ``reuse``: the kept subtree is the real action's and observation's)."""
        return self.config.root == "particles" or self.config.reuse

    def reset(self, seed: int, belief: Optional[Belief] = None) -> None:
        """Start an episode: no tree kept; with ``root="particles"`` the particle set drawn from ``belief``
        (the agent's first belief, after the first observation; each factor from its marginal), or from ``D``."""
        self.rng = random.Random(seed)
        self.exact_since, self._steps = None, 0
        self._last = self._kept = None
        if self.config.root == "particles":
            sample = _RootSampler(self.model, self.model.initial_belief() if belief is None else belief)
            self.particles = [self.sim.flat(sample(self.rng.random)) for _ in range(self.config.particles)]

    def observe(self, action: int, observation: Sequence[Optional[int]]) -> Optional[str]:
        """The real ``action`` and ``observation`` (one entry per modality): with ``reuse`` the last tree's
        history ``h a o`` becomes the kept subtree; with ``root="particles"`` the particle set is updated
        (returns ``"rejection"``, ``"importance"``, or ``"exact"`` once the filter has starved)."""
        self._steps += 1
        key = self.sim.obs_key(observation)
        if self._last is not None:
            child = self._last.child(0, int(action), key)
            self._kept = self._last.subtree(child)[0] if child is not None else None
            self._last = None
        if self.config.root != "particles":
            return None
        if self.exact_since is not None:
            return "exact"
        if self.particles is None:
            raise ValueError("call reset(seed) before observe()")
        try:
            self.particles, how = update_particles(self.sim, self.particles, action, key, self.config.particles, self.rng)
        except ValueError:  # particle deprivation: plan from the exact belief handed to plan() from now on
            self.particles, self.exact_since = None, self._steps
            return "exact"
        return how

    def plan(self, belief: Belief, *, generator: torch.Generator, progress=None) -> POMCPResult:
        seed = int(torch.randint(0, 2 ** 62, (1,), generator=generator))
        rng = random.Random(seed)
        if self.config.root == "particles" and self.particles is not None:
            parts, sim = self.particles, self.sim
            root = lambda rand: sim.unflat(parts[int(rand() * len(parts))])  # noqa: E731
        else:
            self.model.check_belief(belief)
            root = _RootSampler(self.model, belief)
        kept, self._kept = self._kept, None
        res = pomcp_search(self.sim, root, self.config, rng, self.rollout, self.leaf_values, tree=kept)
        if self.config.reuse:
            self._last = res.tree
        if progress is not None:
            progress(res.stats["simulations"])
        return res

    def __repr__(self) -> str:
        return f"POMCPPlanner({self.config}, reward={self.reward.source!r}, rollout={'preferred' if self.rollout else 'uniform'})"


#: what the runner's flags set in POMCP (:meth:`POMCPConfig.from_search_config`); the runner refuses the others
#: (:func:`torchact.config.check_planner_reads`): its tree reuse, for one, is POMCPConfig's (``reuse``, on by default)
RUNNER_READS = ("simulations", "seconds", "kappa", "delta", "epsilon")


@register_planner("pomcp", reads=RUNNER_READS)
def _pomcp(problem, config: SearchConfig, evaluator=None):
    """POMCP on the agent's generative model: ``--sims``/``--seconds`` budget, ``c = kappa`` x the return range,
    discount ``delta``; rollouts follow the problem's heuristic prior where it has one (``--heuristic``)."""
    return POMCPPlanner(problem, POMCPConfig.from_search_config(config))


@register_planner("pomcp-particles", reads=RUNNER_READS)
def _pomcp_particles(problem, config: SearchConfig, evaluator=None):
    """POMCP with its own belief, as Silver & Veness: root states from a particle filter that the agent loop
    updates with each real action and observation (rejection sampling, importance resampling when it starves)."""
    return POMCPPlanner(problem, dataclasses.replace(POMCPConfig.from_search_config(config), root="particles"))
