"""RockSample(n, k) (Smith & Simmons 2004; the paper's section 4.3, note 3 and appendix A.1).

**The problem (the generative process).** A rover on an ``n x n`` grid knows where ``k`` rocks lie but not
which are good. Cells are ``(x, y)`` with ``x`` growing east and ``y`` growing north; cell index
``y * n + x``. Actions (``5 + k``): ``north`` (y+1), ``south`` (y-1), ``east`` (x+1), ``west`` (x-1),
``sample``, ``check-0 .. check-(k-1)``.

* Moving east from the east column (``x = n-1``) leaves the grid through the exit: reward +10 and the
  episode ends. **A move north, south or west off the grid leaves the rover where it is, with reward 0**
  (the standard definition leaves it open; POMCP forbids such moves with -100, the appendix sends the
  rover to an absorbing "border" state; we keep every action legal and harmless in the world, and the
  agent's preferences penalise the bump, as the appendix's A^3 does).
* ``sample`` on a rock's cell: +10 if the rock is good (it then turns bad), -10 if it is bad. ``sample``
  on a cell without a rock does nothing (reward 0).
* ``check-i`` returns a reading of rock ``i`` (``good``/``bad``), correct with probability
  ``(1 + eta) / 2``, ``eta = 2^(-d / d0)``, ``d`` the Euclidean distance from the rover to the rock,
  ``d0 = 20``. Every other action returns the reading ``none``.
* Discount 0.95. Rock qualities are drawn per episode from the seed (each good with probability 1/2).

**Layouts** (``layout="standard"``): the fixed layouts used across the POMDP literature, as in
Silver & Veness's POMCP ``rocksample.cpp`` (``Init_7_8``/``Init_11_11``, "equivalent to
RockSample_7_8.pomdpx"), which DESPOT and SARSOP's benchmark files share, cells as ``(x, y)``:

* RockSample(7, 8): start ``(0, 3)``; rocks ``(2,0) (0,1) (3,1) (6,3) (2,4) (3,4) (5,5) (1,6)``.
* RockSample(11, 11): start ``(0, 5)``; rocks ``(0,3) (0,7) (1,8) (2,4) (3,3) (3,8) (4,3) (5,8) (6,1)
  (9,3) (9,9)``.
* RockSample(15, 15): start ``(0, 7)``; rocks ``(0,4) (0,11) (1,8) (2,4) (2,12) (3,9) (4,3) (5,14) (6,0)
  (6,8) (9,3) (10,2) (11,7) (12,12) (14,9)`` (``Init_15_15`` of a POMCP-derived ``rocksample.cpp``; the
  DESPOT sources we could read generate (15,15) with ``InitGeneral``). Only the factored models reach it.

``layout="random"`` (the paper's "different (random) arrangements of rocks"): ``k`` distinct rock cells
drawn uniformly from ``layout_seed``, start ``(0, n // 2)`` (as POMCP's ``InitGeneral``). The agent's
model depends on the layout, so a random layout is fixed when the problem is built; experiments over
random layouts build one problem per episode (``torchact/reproduce/rocksample.py``).

**The agent's generative model**, built two ways from the same definition (``model=``):

* ``unfactorised`` (the paper's): one factor of ``n^2 * 2^k + 1`` states, ``s = cell * 2^k + q`` with
  ``q = sum_i r_i 2^(k-1-i)`` (rock 0 is the most significant bit, ``r_i = 1`` good) and one absorbing
  exit state ``n^2 * 2^k`` (12,545 states for (7,8), 247,809 for (11,11)). B is a deterministic index map,
  A is sparse, and beliefs at the nodes are sparse (at most ``2^k`` non-zeros).
* ``factorised``: factors ``position`` (``n^2 + 1`` values, the last is the exit) and ``rock-i`` (2 values:
  0 bad, 1 good); ``B[rock-i]`` has parents ``(rock-i, position)`` (a rock turns bad when sampled at its
  cell). The joint index of ``(position, rock-0, ..., rock-(k-1))`` in C order is exactly the unfactorised
  state index, so both models share one table builder.
* ``per-rock``: the factorised model with one sensor modality per rock on ``(position, rock-i)``
  (:func:`build_per_rock`; observations ``[position, sensor-0 .. sensor-(k-1), None]``, :class:`PerRockEnv`);
  the same EFE, posteriors and outcome probabilities as ``factorised`` (docs/performance.md §7).

Modalities (the paper's three, section 4.3 and appendix A.1):

* ``position`` (``n^2 + 1`` outcomes, A^1): the rover's cell (or the exit), no preference.
* ``sensor`` (A^2, action-dependent): outcomes ``none, good, bad``; ``check-i`` reads rock ``i`` with the
  standard sensor above, every other action gives ``none``. No preference.
* ``reward`` (A^3, a reward-like modality evaluated on the state *before* the action, DESIGN §2/§5):
  outcomes ``reward, penalty`` with ``C = [c, -c]``. Sampling a rock gives reward if it is good and
  penalty if it is bad; sampling where there is no rock is penalised; exiting is rewarded only when no
  good rock remains (else penalised); a move off the grid (the appendix's border) is penalised; every
  other step gives reward or penalty with 0.5 each (maximal ambiguity); the exit state gives 0.5/0.5.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from torchact.evaluators import ExactEFE, register_evaluator
from torchact.model import Belief, Factor, GatedLikelihood, GenerativeModel, Modality, Transition, safe_log
from torchact.reward import RewardModel
from torchact.types import StepResult

from . import Option, Problem, register

__all__ = ["Layout", "standard_layout", "gated_outcomes", "random_layout", "RockSampleEnv", "build_unfactorised",
           "build_factorised", "build_per_rock", "PerRockEnv", "build_appendix_2_1", "RockSampleHeuristic", "HEURISTIC_RULES", "action_names",
           "efficiency", "parse_sizes", "NORTH", "SOUTH", "EAST", "WEST", "SAMPLE", "NONE", "GOOD", "BAD", "REWARD", "PENALTY"]

NORTH, SOUTH, EAST, WEST, SAMPLE = range(5)
NONE, GOOD, BAD = range(3)        # sensor outcomes
REWARD, PENALTY = range(2)        # reward outcomes
D0 = 20.0                         # half-efficiency distance (Smith & Simmons 2004)
DISCOUNT = 0.95

_STANDARD = {
    (7, 8): ((0, 3), ((2, 0), (0, 1), (3, 1), (6, 3), (2, 4), (3, 4), (5, 5), (1, 6))),
    (11, 11): ((0, 5), ((0, 3), (0, 7), (1, 8), (2, 4), (3, 3), (3, 8), (4, 3), (5, 8), (6, 1), (9, 3),
                        (9, 9))),
    (15, 15): ((0, 7), ((0, 4), (0, 11), (1, 8), (2, 4), (2, 12), (3, 9), (4, 3), (5, 14), (6, 0), (6, 8),
                        (9, 3), (10, 2), (11, 7), (12, 12), (14, 9))),
}


@dataclass(frozen=True)
class Layout:
    """Grid size ``n``, start cell and rock cells, all as ``(x, y)``."""

    n: int
    start: tuple[int, int]
    rocks: tuple[tuple[int, int], ...]

    @property
    def k(self) -> int:
        return len(self.rocks)

    def cell(self, x: int, y: int) -> int:
        return y * self.n + x

    def to_dict(self) -> dict:
        return {"n": self.n, "start": list(self.start), "rocks": [list(r) for r in self.rocks]}


def standard_layout(n: int, k: int) -> Layout:
    """The literature's fixed layout of RockSample(7,8) or (11,11) (see the module docstring)."""
    if (n, k) not in _STANDARD:
        raise ValueError(f"no standard layout for RockSample({n},{k}); standard layouts exist for "
                         f"{sorted(_STANDARD)}: use layout='random'")
    start, rocks = _STANDARD[(n, k)]
    return Layout(n, start, rocks)


def random_layout(n: int, k: int, seed: int) -> Layout:
    """``k`` distinct rock cells drawn uniformly from ``seed``; start ``(0, n // 2)``."""
    if k > n * n:
        raise ValueError(f"cannot place {k} rocks on a {n}x{n} grid")
    rng = np.random.default_rng(seed)
    cells = rng.choice(n * n, size=k, replace=False)
    return Layout(n, (0, n // 2), tuple((int(c % n), int(c // n)) for c in cells))


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``"7x8,11x11"`` -> ``[(7, 8), (11, 11)]`` (RockSample(n, k) sizes on a command line); a clear
    ``ValueError`` naming the part that is not ``NxK`` with ``n >= 2``, ``k >= 1``."""
    out = []
    for part in text.split(","):
        try:
            n, k = (int(x) for x in part.lower().split("x"))
        except ValueError:
            raise ValueError(f"--sizes: {part!r} is not NxK (e.g. 7x8)") from None
        if n < 2 or k < 1:
            raise ValueError(f"--sizes: {part!r} needs n >= 2 and k >= 1")
        out.append((n, k))
    return out


def efficiency(layout: Layout) -> np.ndarray:
    """Sensor efficiency ``eta = 2^(-d/d0)`` for every cell and rock: ``[n^2, k]``."""
    n = layout.n
    xs, ys = np.arange(n * n) % n, np.arange(n * n) // n
    rx = np.array([r[0] for r in layout.rocks], dtype=float)
    ry = np.array([r[1] for r in layout.rocks], dtype=float)
    d = np.sqrt((xs[:, None] - rx[None]) ** 2 + (ys[:, None] - ry[None]) ** 2)
    return 2.0 ** (-d / D0)


def action_names(k: int) -> list[str]:
    return ["north", "south", "east", "west", "sample"] + [f"check-{i}" for i in range(k)]


# --------------------------------------------------------------------------------------------------
# The environment's reward: the one definition (the world, the task preferences and POMCP read it)
# --------------------------------------------------------------------------------------------------
#: The environment's reward values, in the order of the task preferences' reward outcomes.
REWARD_VALUES = (-10.0, 0.0, 10.0)


def cell_rewards(layout: Layout) -> np.ndarray:
    """The environment's reward ``R[u, position, good]`` ``[5 + k, n^2 + 1, 2]``: acting ``u`` at ``position``
    (``n^2`` is the exit) with the rock on that cell bad (``good = 0``) or good (``1``; a cell without a rock
    reads both columns alike). ``east`` from the east column: +10 (the exit, whatever rocks are left);
    ``sample`` on a rock's cell: +10 good, -10 bad; everything else, and every action at the exit: 0.

    It depends on (position, the rock there) only, so a model can evaluate it from two marginals.
    """
    n, k = layout.n, layout.k
    cells = n * n
    R = np.zeros((5 + k, cells + 1, 2))
    R[EAST, [y * n + n - 1 for y in range(n)], :] = 10.0
    for rx, ry in layout.rocks:
        R[SAMPLE, ry * n + rx] = (-10.0, 10.0)
    return R


def _joint_rewards(layout: Layout, pos: np.ndarray, q: np.ndarray) -> np.ndarray:
    """:func:`cell_rewards` at joint values ``(position pos [J], configuration q [J])``: ``[U, J]``."""
    at = rock_here(layout, pos)
    good = np.where(at >= 0, (q >> np.maximum(layout.k - 1 - at, 0)) & 1, 0)
    return cell_rewards(layout)[:, pos, good]


def rock_here(layout: Layout, pos: np.ndarray) -> np.ndarray:
    """The rock on each position's cell, ``-1`` where there is none (and at the exit): ``[J]``."""
    at = np.full(np.shape(pos), -1)
    for i, (rx, ry) in enumerate(layout.rocks):
        at[pos == ry * layout.n + rx] = i
    return at


# --------------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------------
class RockSampleEnv:
    """The generative process of RockSample (module docstring). Observations: ``[position, sensor, None]``.

    ``qualities``: optional fixed rock qualities (``True`` = good) instead of drawing them from the seed.
    """

    discount = DISCOUNT

    def __init__(self, layout: Layout, qualities: Optional[Sequence[bool]] = None):
        if qualities is not None and len(qualities) != layout.k:
            raise ValueError(f"qualities: expected {layout.k} values (one per rock), got {len(qualities)}")
        self.layout = layout
        self.qualities = None if qualities is None else np.array(qualities, dtype=bool)
        self.eta = efficiency(layout)
        self.reward = cell_rewards(layout)
        self.here = rock_here(layout, np.arange(layout.n ** 2 + 1))
        self.rng = np.random.default_rng(0)
        self.x, self.y = layout.start
        self.good = np.zeros(layout.k, dtype=bool)
        self.initial_good = self.good.copy()
        self.exited = False

    def _pos(self) -> int:
        return self.layout.n ** 2 if self.exited else self.layout.cell(self.x, self.y)

    def reset(self, seed: int) -> list:
        self.rng = np.random.default_rng(seed)
        self.good = self.rng.random(self.layout.k) < 0.5
        if self.qualities is not None:  # fixed rock qualities (tests, demos); the sensor noise still follows the seed
            self.good = self.qualities.copy()
        self.initial_good = self.good.copy()
        self.x, self.y = self.layout.start
        self.exited = False
        return [self._pos(), NONE, None]

    def step(self, action: int) -> StepResult:
        n, k = self.layout.n, self.layout.k
        if not 0 <= action < 5 + k:
            raise ValueError(f"RockSample action must be in [0, {5 + k}), got {action}")
        if self.exited:
            raise RuntimeError("the episode has ended (the rover left through the exit)")
        i = int(self.here[self._pos()])
        reward, reading = float(self.reward[action, self._pos(), int(i >= 0 and self.good[i])]), NONE
        if action == EAST:
            if self.x + 1 < n:
                self.x += 1
            else:
                self.exited = True
        elif action == WEST:
            self.x = max(self.x - 1, 0)
        elif action == NORTH:
            self.y = min(self.y + 1, n - 1)
        elif action == SOUTH:
            self.y = max(self.y - 1, 0)
        elif action == SAMPLE:
            if i >= 0:
                self.good[i] = False
        else:
            i = action - 5
            p_correct = (1 + self.eta[self.layout.cell(self.x, self.y), i]) / 2
            correct = self.rng.random() < p_correct
            reading = GOOD if (self.good[i] == correct) else BAD
        return StepResult([self._pos(), reading, None], reward, self.exited, {})

    def info(self) -> dict:
        return {"good_rocks": int(self.initial_good.sum()),
                "rocks_good": "".join("1" if g else "0" for g in self.initial_good),
                "rocks_left_good": int(self.good.sum())}


# --------------------------------------------------------------------------------------------------
# Tables shared by both models: one row per joint value (position, rock-0, ..., rock-(k-1))
# --------------------------------------------------------------------------------------------------
def _joint_dynamics(layout: Layout, pos: np.ndarray, q: np.ndarray, *, border: bool = False):
    """Next position and rock configuration for every action: two ``[U, J]`` int arrays.

    ``pos``/``q`` ``[J]``: position (``n^2`` is the exit, ``n^2 + 1`` the border) and configuration
    (rock 0 the most significant bit). With ``border=True`` a move off the grid leads to the absorbing
    border (the appendix); otherwise the rover stays (the standard world).
    """
    n, k = layout.n, layout.k
    U = 5 + k
    cells = n * n
    inside = pos < cells
    x, y = pos % n, pos // n
    npos = np.repeat(pos[None], U, 0).copy()
    nq = np.repeat(q[None], U, 0).copy()
    off = cells + 1 if border else None
    for u, (dx, dy) in ((NORTH, (0, 1)), (SOUTH, (0, -1)), (EAST, (1, 0)), (WEST, (-1, 0))):
        tx, ty = x + dx, y + dy
        ok = inside & (tx >= 0) & (tx < n) & (ty >= 0) & (ty < n)
        npos[u, ok] = (ty * n + tx)[ok]
        if u == EAST:
            npos[u, inside & (tx >= n)] = cells                 # through the exit
        elif off is not None:
            npos[u, inside & ~ok] = off
    for i, (rx, ry) in enumerate(layout.rocks):               # sample: the rock at this cell turns bad
        at = inside & (pos == ry * n + rx)
        nq[SAMPLE, at] = q[at] & ~(1 << (k - 1 - i))
    return npos, nq


def _bit(q: np.ndarray, i: int, k: int) -> np.ndarray:
    return (q >> (k - 1 - i)) & 1


def _joint_likelihoods(layout: Layout, pos: np.ndarray, q: np.ndarray, *, border: bool = False):
    """``P(sensor = good | ., u)``, ``P(sensor = bad | ., u)`` and ``P(reward | ., u)``: three ``[U, J]``.

    The sensor is evaluated on the state after the action (a check does not move the rover), the reward on
    the state before it (``pre_action``).
    """
    n, k = layout.n, layout.k
    U, J, cells = 5 + k, pos.shape[0], n * n
    inside = pos < cells
    eta = efficiency(layout)                                   # [n^2, k]
    p_good = np.zeros((U, J))
    p_bad = np.zeros((U, J))
    for i in range(k):
        e = np.where(inside, eta[np.minimum(pos, cells - 1), i], 0.0)
        acc = (1 + e) / 2                                      # P(correct reading)
        g = _bit(q, i, k) == 1
        p_good[5 + i] = np.where(inside, np.where(g, acc, 1 - acc), 0.0)
        p_bad[5 + i] = np.where(inside, np.where(g, 1 - acc, acc), 0.0)
    p_rew = np.full((U, J), 0.5)                               # ordinary steps: maximal ambiguity
    x, y = pos % n, pos // n
    rock_at = np.full(J, -1)
    for i, (rx, ry) in enumerate(layout.rocks):
        rock_at[inside & (pos == ry * n + rx)] = i
    samp = np.zeros(J)                                         # no rock here: penalty
    for i in range(k):
        at = rock_at == i
        samp[at] = _bit(q[at], i, k)
    p_rew[SAMPLE] = np.where(inside, samp, 0.5)                # sampling: good -> reward; bad / no rock -> penalty
    exit_now = inside & (x == n - 1)
    p_rew[EAST] = np.where(exit_now, (q == 0).astype(float), 0.5)  # exit rewarded only with no good rock left
    p_rew[NORTH] = np.where(inside & (y == n - 1), 0.0, p_rew[NORTH])  # bump (the appendix's border)
    p_rew[SOUTH] = np.where(inside & (y == 0), 0.0, p_rew[SOUTH])
    p_rew[WEST] = np.where(inside & (x == 0), 0.0, p_rew[WEST])
    return p_good, p_bad, p_rew


def _coo(U: int, probs: Sequence[tuple[int, np.ndarray]], cols: np.ndarray, col_shape: Sequence[int],
         O: int, dtype=torch.float64) -> torch.Tensor:
    """A sparse ``[U, O, *col_shape]`` tensor from ``(outcome, P[U, J])`` pairs over joint columns ``cols``."""
    us, os_, cs, vs = [], [], [], []
    for o, p in probs:
        uu, jj = np.nonzero(p > 0)
        us.append(uu)
        os_.append(np.full(uu.shape, o))
        cs.append(cols[jj])
        vs.append(p[uu, jj])
    u = np.concatenate(us)
    o = np.concatenate(os_)
    c = np.concatenate(cs)
    v = np.concatenate(vs)
    sub = np.unravel_index(c, tuple(col_shape))
    ind = torch.as_tensor(np.stack([u, o, *sub]), dtype=torch.long)
    return torch.sparse_coo_tensor(ind, torch.as_tensor(v, dtype=dtype), (U, O, *col_shape), check_invariants=False)


def _sensor_reward_tables(layout: Layout, pos: np.ndarray, q: np.ndarray, cols: np.ndarray,
                          col_shape: Sequence[int], *, border: bool = False):
    U = 5 + layout.k
    pg, pb, pr = _joint_likelihoods(layout, pos, q, border=border)
    pn = 1 - pg - pb
    sensor = _coo(U, [(NONE, pn), (GOOD, pg), (BAD, pb)], cols, col_shape, 3)
    reward = _coo(U, [(REWARD, pr), (PENALTY, 1 - pr)], cols, col_shape, 2)
    return sensor, reward


#: The agent's preferences over the reward modality (``preferences=``; docs/rocksample.md).
PREFERENCES = ("paper", "task")
ROLLOUT_CHECKS = ("predicted", "split", "expected")   # an on-cell check in the fused rollout (RockSampleRollout)
MODELS = ("auto", "unfactorised", "factorised", "per-rock")   # the agent's model (auto: by the preferences)
ROLLOUT_POLICIES = ("heuristic", "target")   # the fused rollout's default policy (--rollout-policy)
ROLLOUT_BACKENDS = ("auto", "c", "numpy", "torch")    # the fused rollout's (auto: the compiled walk, else numpy)


def _utilities(c: float) -> np.ndarray:
    if not (math.isfinite(c) and c > 0):
        raise ValueError(f"the preference scale c must be a positive number, got {c}")
    return np.array([c, -c])


def _reward_modality(layout: Layout, pos: np.ndarray, q: np.ndarray, cols: np.ndarray, col_shape: Sequence[int],
                     parents: tuple, c: float, preferences: str, *, border: bool = False) -> Modality:
    """The pre-action reward modality over the joint columns ``cols`` (position ``pos``, configuration ``q``).

    ``paper``: the appendix's A^3, outcomes ``reward, penalty`` with ``C = [c, -c]`` (module docstring).
    ``task``: outcomes the environment's rewards :data:`REWARD_VALUES` (-10, 0, +10) from
    :func:`cell_rewards` (deterministic given the state and the action), ``C = c * r``, so that
    ``ln C = log_softmax(c r)`` and the risk of a step is ``-c E[r]`` up to a constant and the outcome
    entropy; the exit emits 0 under every action (under ``absorbing="continue"`` it goes on costing an
    ordinary step, so every path has the horizon's length and the constant cancels).
    """
    if preferences == "paper":
        reward = _sensor_reward_tables(layout, pos, q, cols, col_shape, border=border)[1]
        return Modality("reward", 2, reward, parents, C=_utilities(c), pre_action=True, labels=["reward", "penalty"])
    if preferences != "task":
        raise ValueError(f"preferences must be one of {PREFERENCES}, got {preferences!r}")
    if border:
        raise ValueError("the task preferences are defined on the standard state space (no border state)")
    _utilities(c)  # validates c
    k = layout.k
    r = _joint_rewards(layout, pos, q)                                    # [U, J]: R(s, u) of the world
    table = _coo(5 + k, [(o, (r == v).astype(float)) for o, v in enumerate(REWARD_VALUES)], cols, col_shape, 3)
    return Modality("reward", 3, table, parents, C=c * np.array(REWARD_VALUES), pre_action=True,
                    labels=[f"{v:+g}" for v in REWARD_VALUES])


def build_unfactorised(layout: Layout, c: float = 1.0, *, exit_per_config: bool = False, border: bool = False,
                       dtype: torch.dtype = torch.float64, preferences: str = "paper") -> GenerativeModel:
    """The paper's unfactorised model: ``n^2 * 2^k + 1`` states (module docstring).

    ``exit_per_config``/``border``: the appendix's variant (an exit state per rock configuration and an
    absorbing border state, ``(n^2 + 1) 2^k + 1`` states); off by default (the standard problem).
    """
    n, k = layout.n, layout.k
    Q, cells = 2 ** k, n * n
    n_exit = Q if exit_per_config else 1
    S = cells * Q + n_exit + (1 if border else 0)
    s = np.arange(S)
    pos = np.where(s < cells * Q, s // Q, cells)
    q = np.where(s < cells * Q, s % Q, (s - cells * Q) if exit_per_config else 0)
    if border:
        pos[S - 1], q[S - 1] = cells + 1, 0
        q = np.where(pos == cells + 1, 0, q)

    def index(p: np.ndarray, qq: np.ndarray) -> np.ndarray:
        out = p * Q + qq
        ex = p == cells
        out[ex] = cells * Q + (qq[ex] if exit_per_config else 0)
        if border:
            out[p == cells + 1] = S - 1
        return out

    npos, nq = _joint_dynamics(layout, pos, q, border=border)
    Bmap = index(npos, nq)                                     # [U, S] deterministic
    absorbing = pos >= cells
    Bmap[:, absorbing] = s[absorbing]
    sensor = _sensor_reward_tables(layout, pos, q, s, (S,), border=border)[0]
    n_pos = cells + (2 if border else 1)
    D = np.zeros(S)
    sx, sy = layout.start
    D[layout.cell(sx, sy) * Q + np.arange(Q)] = 1.0 / Q
    labels = None
    if S <= 64:
        labels = [f"cell{p}" if p < cells else ("exit" if p == cells else "border") for p in pos]
        labels = [f"{l}/q{qq}" for l, qq in zip(labels, q)]
    return GenerativeModel(
        factors=[Factor("state", S, labels)], actions=action_names(k),
        transitions=[Transition(0, torch.as_tensor(Bmap), deterministic=True)],
        modalities=[Modality("position", n_pos, torch.as_tensor(pos), (0,), deterministic=True),
                    Modality("sensor", 3, sensor, (0,), labels=["none", "good", "bad"]),
                    _reward_modality(layout, pos, q, s, (S,), (0,), c, preferences, border=border)],
        D=[D], absorbing=[absorbing], dtype=dtype, name=f"rocksample({n},{k})-unfactorised")


def _factorised_parts(layout: Layout):
    """Factors, transitions, ``D`` and absorbing masks of the factored models (position x k rocks)."""
    n, k = layout.n, layout.k
    cells = n * n
    P = cells + 1
    # position transition: evaluated with every rock bad (position does not depend on the rocks)
    npos, _ = _joint_dynamics(layout, np.arange(P), np.zeros(P, dtype=np.int64))
    npos[:, cells] = cells
    trans = [Transition(0, torch.as_tensor(npos), deterministic=True)]
    for i, (rx, ry) in enumerate(layout.rocks):               # B[rock-i]: parents (rock-i, position)
        m = np.repeat(np.repeat(np.arange(2)[:, None], P, 1)[None], 5 + k, 0).copy()  # [U, 2, P]
        m[SAMPLE, :, ry * n + rx] = 0
        trans.append(Transition(1 + i, torch.as_tensor(m), parents=(1 + i, 0), deterministic=True))
    factors = [Factor("position", P)] + [Factor(f"rock-{i}", 2, ["bad", "good"]) for i in range(k)]
    D = [np.zeros(P)] + [np.array([0.5, 0.5])] * k
    D[0][layout.cell(*layout.start)] = 1.0
    absorbing = [np.arange(P) == cells] + [None] * k
    return factors, trans, D, absorbing


def gated_outcomes(outcome: np.ndarray, select: np.ndarray, size: int) -> GatedLikelihood:
    """A deterministic gated likelihood over ``(position, rock-0 .. rock-(k-1))`` from per-context outcomes:
    ``outcome[u, position, s]`` (int, ``[U, n^2 + 1, 2]``) the outcome emitted in context ``(u, position)``
    when the rock the context reads (``select[u, position]``, ``-1``: none; then both columns must agree) is
    bad (``s = 0``) or good (``1``). E.g. a reward that depends on (position, the rock there) only."""
    outcome, select = np.asarray(outcome), np.asarray(select)
    local = np.zeros(outcome.shape[:2] + (size,) + outcome.shape[2:])
    np.put_along_axis(local, outcome[:, :, None, :], 1.0, axis=2)
    return GatedLikelihood(select, local)


def _gated_sensor_reward(layout: Layout):
    """The sensor (A^2) and reward (A^3) of the factored models as :class:`~torchact.model.GatedLikelihood`
    over ``(position, rock-0 .. rock-(k-1))``: the same numbers as :func:`_joint_likelihoods`' tables, stated
    per (action, position) context on the one rock a context reads (``check-i``: rock ``i``; ``sample`` on
    rock ``i``'s cell: rock ``i``), and the exit's "no good rock left" as the product ``prod_i P(rock i bad)``.
    ``O(U n^2)`` numbers whatever ``k`` (the joint tables have ``U n^2 2^k``)."""
    n, k = layout.n, layout.k
    U, cells = 5 + k, n * n
    P = cells + 1
    eta = efficiency(layout)                                   # [n^2, k]
    # sensor: under check-i from a cell, rock i's reading; everything else (and the exit) reads "none"
    s_sel = np.full((U, P), -1)
    s_loc = np.zeros((U, P, 3, 2))
    s_loc[:, :, NONE, :] = 1.0
    for i in range(k):
        acc = (1 + eta[:, i]) / 2                              # P(correct reading) per cell
        pg = np.stack([1 - acc, acc], 1)                       # [cells, rock bad/good]
        pb = np.stack([acc, 1 - acc], 1)
        s_sel[5 + i, :cells] = i
        s_loc[5 + i, :cells, GOOD] = pg
        s_loc[5 + i, :cells, BAD] = pb
        s_loc[5 + i, :cells, NONE] = 1 - pg - pb               # as the joint tables compute it
    sensor = GatedLikelihood(s_sel, s_loc)
    # reward: 0.5/0.5 by default; sampling reads the rock on the cell; exiting: every rock bad; bumps
    r_sel = np.full((U, P), -1)
    p_rew = np.full((U, P, 2), 0.5)                            # P(reward) per context and rock state
    x, y = np.arange(cells) % n, np.arange(cells) // n
    p_rew[SAMPLE, :cells] = 0.0                                # no rock here: penalty
    for i, (rx, ry) in enumerate(layout.rocks):
        c = ry * n + rx
        r_sel[SAMPLE, c] = i
        p_rew[SAMPLE, c] = [0.0, 1.0]                          # good -> reward, bad -> penalty
    product = np.zeros((U, P), dtype=bool)
    product[EAST, :cells][x == n - 1] = True                   # the exit: rewarded only with no good rock left
    allow = np.ones((U, P, 2))
    allow[product] = [1.0, 0.0]                                # the allowed rock state: bad
    for u, edge in ((NORTH, y == n - 1), (SOUTH, y == 0), (WEST, x == 0)):   # bumps (the appendix's border)
        p_rew[u, :cells][edge] = 0.0
    r_loc = np.stack([p_rew, 1 - p_rew], 2)                    # [U, P, (reward, penalty), rock state]
    reward = GatedLikelihood(r_sel, r_loc, product=product, allow=allow, hit=REWARD, miss=PENALTY)
    return sensor, reward


def _factored_reward(layout: Layout, c: float, preferences: str, joint: bool) -> Modality:
    """The reward modality of the factored models (factorised, per-rock) on ``(position, rock-0 ..
    rock-(k-1))``: a gated likelihood on the marginals (``O(k)`` per node) for both preference modes, or,
    with ``joint=True``, :func:`_reward_modality`'s table over the mean-field joint (``2^k`` entries per node;
    the former form, kept to test against). ``paper``: the appendix's A^3 (the exit term the product
    ``prod_i P(rock i bad)``); ``task``: the environment's rewards :func:`cell_rewards`, which depend on
    (position, the rock there) only, so ``sample`` on rock ``i``'s cell reads rock ``i`` and every other
    context reads none."""
    n, k = layout.n, layout.k
    everything = tuple(range(k + 1))
    if joint:
        _check_joint_states(n, k)
        P, Q = n * n + 1, 2 ** k
        j = np.arange(P * Q)
        return _reward_modality(layout, j // Q, j % Q, j, (P,) + (2,) * k, everything, c, preferences)
    if preferences == "paper":
        return Modality("reward", 2, _gated_sensor_reward(layout)[1], everything, C=_utilities(c),
                        pre_action=True, labels=["reward", "penalty"])
    if preferences != "task":
        raise ValueError(f"preferences must be one of {PREFERENCES}, got {preferences!r}")
    _utilities(c)  # validates c
    R = cell_rewards(layout)                                           # [U, n^2 + 1, 2]
    outcome = np.searchsorted(np.array(REWARD_VALUES), R)              # the outcome index of each reward
    select = np.full(R.shape[:2], -1)
    select[SAMPLE, [ry * n + rx for rx, ry in layout.rocks]] = np.arange(k)   # sample on rock i's cell: rock i
    return Modality("reward", 3, gated_outcomes(outcome, select, 3), everything, C=c * np.array(REWARD_VALUES),
                    pre_action=True, labels=[f"{v:+g}" for v in REWARD_VALUES])


def build_factorised(layout: Layout, c: float = 1.0, *, dtype: torch.dtype = torch.float64,
                     sparse_position: bool = True, joint: bool = False, preferences: str = "paper"
                     ) -> GenerativeModel:
    """Position x k rocks (module docstring); the same A/B/C/D as :func:`build_unfactorised`.

    ``sparse_position``: hold the position factor sparse at the nodes (its belief has one non-zero).
    The sensor and the reward are gated likelihoods (:func:`_gated_sensor_reward`): a node's EFE, perception
    and outcome branches cost ``O(k)``. ``joint=True`` builds them as tables over the mean-field joint of
    all ``1 + k`` factors instead (``2^k`` entries per node; the former form, kept to test against).
    """
    n, k = layout.n, layout.k
    Q, cells = 2 ** k, n * n
    P = cells + 1
    factors, trans, D, absorbing = _factorised_parts(layout)
    if joint:
        _check_joint_states(n, k)
        J = P * Q
        j = np.arange(J)
        pos, q = j // Q, j % Q
        sensor = _sensor_reward_tables(layout, pos, q, j, (P,) + (2,) * k)[0]
    else:
        sensor = _gated_sensor_reward(layout)[0]
    everything = tuple(range(k + 1))
    return GenerativeModel(
        factors=factors,
        actions=action_names(k), transitions=trans,
        modalities=[Modality("position", P, torch.arange(P), (0,), deterministic=True),
                    Modality("sensor", 3, sensor, everything, labels=["none", "good", "bad"]),
                    _factored_reward(layout, c, preferences, joint)],
        D=D, absorbing=absorbing, dtype=dtype, dense_limit=(cells if sparse_position else 4096),
        name=f"rocksample({n},{k})-factorised")


def build_per_rock(layout: Layout, c: float = 1.0, *, dtype: torch.dtype = torch.float64,
                   joint: bool = False, preferences: str = "paper") -> GenerativeModel:
    """Position x k rocks with one sensor modality per rock: the same beliefs, EFE and outcome
    probabilities as :func:`build_factorised` (``tests/test_rocksample_per_rock.py``), other modalities.

    Factors and transitions are :func:`build_factorised`'s. Modalities: ``position``; ``sensor-0 ..
    sensor-(k-1)``, sensor ``i`` on ``(position, rock-i)`` (``none, good, bad``: under ``check-i`` the
    standard distance-dependent reading of rock ``i``, under every other action ``none``); ``reward`` as in
    the factorised model, on every factor (below). Observations are ``[position, sensor-0 .. sensor-(k-1),
    None]``: :class:`PerRockEnv` spreads the world's one reading onto the checked rock's modality.

    *Exactness.* Sensor ``i``'s ``o = A x`` is the factorised sensor's restricted to rock ``i`` when
    ``check-i`` is the action and ``[1, 0, 0]`` otherwise, so the entropies and ambiguities agree term by
    term. The constant of the "no preference" ``ln C = -ln 3`` would not: ``k`` uniform modalities add
    ``-o . ln C = k ln 3`` to every node's risk, the factorised sensor ``ln 3``, a per-node offset of
    ``(k - 1) ln 3`` that the search would accumulate with depth. Each sensor ``i`` therefore gets the
    unnormalised ``ln C_i = -ln(3) / k`` on every outcome (set on the built model, since
    ``Modality.C`` is always normalised): the sum over the ``k`` modalities is ``-ln 3`` whatever the
    outcome, exactly the factorised risk. ``reward`` is the factorised model's gated likelihood (its exit
    term, "rewarded only with no good rock left", is the product ``prod_i P(rock i bad)`` of the marginals);
    ``joint=True``: its table over the mean-field joint of every factor instead (docs/performance.md §7).
    """
    n, k = layout.n, layout.k
    Q, cells = 2 ** k, n * n
    P = cells + 1
    factors, trans, D, absorbing = _factorised_parts(layout)
    reward = _factored_reward(layout, c, preferences, joint)             # the factorised model's
    pos = np.repeat(np.arange(P), 2)                          # joint (position, rock-i): rock fastest
    bit = np.tile(np.arange(2), P)
    U = 5 + k
    cols = np.arange(2 * P)
    sensors = []
    for i in range(k):
        # rock i's reading: the standard sensor of a one-rock layout (row 5 = its check), moved to check-i
        one_good, one_bad, _ = _joint_likelihoods(Layout(n, layout.start, (layout.rocks[i],)), pos, bit)
        p_good, p_bad = np.zeros((U, 2 * P)), np.zeros((U, 2 * P))
        p_good[5 + i], p_bad[5 + i] = one_good[5], one_bad[5]
        table = _coo(U, [(NONE, 1 - p_good - p_bad), (GOOD, p_good), (BAD, p_bad)], cols, (P, 2), 3)
        sensors.append(Modality(f"sensor-{i}", 3, table, (0, 1 + i), labels=["none", "good", "bad"]))
    m = GenerativeModel(
        factors=factors, actions=action_names(k), transitions=trans,
        modalities=[Modality("position", P, torch.arange(P), (0,), deterministic=True)] + sensors
        + [reward],
        D=D, absorbing=absorbing, dtype=dtype, dense_limit=cells,
        name=f"rocksample({n},{k})-per-rock")
    for i in range(k):                                         # sum over the k sensors: ln C = -ln 3 (above)
        m.lnC[1 + i] = torch.full((3,), -math.log(3.0) / k, dtype=dtype)
    return m


class PerRockEnv(RockSampleEnv):
    """The RockSample world with the observations of :func:`build_per_rock`: ``[position, sensor-0 ..
    sensor-(k-1), None]`` (the checked rock's modality holds the reading, every other one ``none``)."""

    def _spread(self, obs: list, action: Optional[int]) -> list:
        s = [NONE] * self.layout.k
        if action is not None and action >= 5:
            s[action - 5] = obs[1]
        return [obs[0]] + s + [obs[2]]

    def reset(self, seed: int) -> list:
        return self._spread(super().reset(seed), None)

    def step(self, action: int) -> StepResult:
        r = super().step(action)
        return StepResult(self._spread(r.observation, action), r.reward, r.done, r.info)


#: The appendix's RockSample(2,1) (Fig. A.1/A.2): rock at the bottom-right cell, start at the top-left.
APPENDIX_LAYOUT = Layout(2, (0, 1), ((1, 0),))


def build_appendix_2_1(c: float = 1.0) -> GenerativeModel:
    """The appendix's 11-state RockSample(2,1): an exit per rock quality and an absorbing border.

    State order is the appendix's (Fig. A.2): 0/1 = R0 (bottom-left) bad/good, 2/3 = the rock cell,
    4/5 = R1 (top-left, the start), 6/7 = R2 (top-right), 8/9 = exit bad/good, 10 = border. The sensor is
    the standard one (see docs/rocksample.md for where the appendix's A^2 departs from it).
    """
    return build_unfactorised(APPENDIX_LAYOUT, c, exit_per_config=True, border=True)


# --------------------------------------------------------------------------------------------------
# The heuristic policy of section 4.3, as a prior over actions at a node
# --------------------------------------------------------------------------------------------------
HEURISTIC_RULES = ("paper", "legacy")


class RockSampleHeuristic:
    """``ln E_h(u | x)`` of section 4.3, computed from each node's belief: ``[B, U]``.

    Preferred actions get log-prior 0, every other action ``-strength``, then the row is normalised. The
    prior never forbids an action (``strength`` is finite), so the search stays complete. Two rules:

    ``rule="paper"`` (the default): section 4.3 as written, read on the belief. The paper states the
    heuristic by observations ("approach the rocks with more *good* observations", "check rocks with
    uncertain outcomes ensuing from inconsistent observations", "sample where the rock is evaluated as
    good", "head for the exit" when nothing is left), as POMCP's preferred actions for RockSample count
    good minus bad readings (Silver & Veness 2010). The node's belief holds those counts, weighted by each
    reading's accuracy, so we state every clause on ``P_i = P(rock i good)`` and on the accuracy
    ``a_i = (1 + eta_i) / 2`` of a reading of rock ``i`` *from the rover's cell* (``a_i = 1`` on the
    rock's own cell, where ``eta = 1``):

    * **Check while a reading could change the decision.** ``check-i`` is preferred iff
      ``min(P_i, 1 - P_i) > 1 - a_i + tol``: one more reading from here, if it disagreed, would move the
      belief across 1/2 (whether the rock is worth approaching). With no reading (``P = 1/2``) this holds;
      after one reading from the same spot ``P_i = a_i`` and it does not (one consistent reading is
      trusted as far as the decision to approach goes, never for sampling, below); after two readings
      that disagree the belief is back near 1/2, so the rock is **re-checked**; a reading from farther
      away is re-checked once the rover is close enough for a reading to outweigh it.
    * **On a rock's own cell, check before sampling unless the rock is known.** There ``a_i = 1`` and the
      rule above reads ``tol < P_i < 1 - tol``: the rover checks (a perfect reading, one step) and that
      check is the *only* preferred action. With ``tol = 0.005`` "known good" is ``P_i >= 0.995``: a
      sample is then worth ``+10`` with probability >= 0.995 against a check's sure cost of one step
      (5 % of everything after it), while at any ``P_i < 0.995`` reached by distant readings an error
      costs ``-20`` relative to a sample of a good rock (the legacy rule sampled 0.57 bad rocks per
      RS(7,8) episode, this rule 0.01; docs/rocksample.md §6). A sample is preferred only there:
      **sample a rock evaluated good**.
    * **Approach the rock believed best.** Rocks with ``P_i >= 1/2`` (at least as many good readings as
      bad, weighted) and not known bad (``P_i > tol``) are worth a visit; every such rock will be checked
      on its cell, so the best to visit first is the nearest (discount 0.95 per step; Manhattan
      distance, ties keep every nearest rock): the moves that bring the rover closer to it are preferred.
      (Moving towards every candidate at once lets the rover oscillate between rocks on opposite sides.)
    * **Head for the exit when nothing good is left**: no rock worth a visit -> ``east`` (plus any check
      the first clause still asks for). ``east`` is also the fallback when nothing else is preferred.

    ``rule="legacy"``: the first rule, kept for comparison: ``sample`` alone on the cell of a rock with
    ``P > 0.5``; else ``check-i`` for ``lo < P_i < hi`` (0.1, 0.9) and moves towards the nearest rock with
    ``P > 0.5``; ``east`` when no rock has ``P >= 0.5``. It trusts one distant reading and never checks
    on a rock's cell.

    Both rules read the belief of either model (``factorised`` or not) and batch over the rows.
    """

    def __init__(self, layout: Layout, factorised: bool, strength: float = 3.0, lo: float = 0.1, hi: float = 0.9,
                 rule: str = "paper", tol: float = 0.005):
        if not (math.isfinite(strength) and strength >= 0):
            raise ValueError(f"heuristic strength must be a finite number >= 0, got {strength}")
        if rule not in HEURISTIC_RULES:
            raise ValueError(f"heuristic rule must be one of {HEURISTIC_RULES}, got {rule!r}")
        if not 0 <= tol < 0.5:
            raise ValueError(f"heuristic tol must be in [0, 0.5), got {tol}")
        self.layout, self.factorised, self.strength, self.lo, self.hi = layout, factorised, strength, lo, hi
        self.rule, self.tol = rule, tol
        n, k = layout.n, layout.k
        self.rx = torch.tensor([r[0] for r in layout.rocks])
        self.ry = torch.tensor([r[1] for r in layout.rocks])
        self.rock_cell = self.ry * n + self.rx
        self.shift = torch.tensor([k - 1 - i for i in range(k)])
        eta = torch.as_tensor(efficiency(layout), dtype=torch.float64)          # [n^2, k]
        self.accuracy = torch.cat([(1 + eta) / 2, torch.ones(1, k, dtype=torch.float64)])  # exit row: unused

    def marginals(self, belief: Belief) -> tuple[torch.Tensor, torch.Tensor]:
        """``(position [B] (n^2 = exit), P(rock i good) [B, k])`` from a belief batch.

        On numpy views of the belief (issue 23: a node batch is a few hundred entries, where torch's per-call
        cost dominated); the unfactorised model's sums stay one ``torch.bmm`` and one ``torch.sum`` on the
        same operands as before, so the numbers are the same to the bit (an unchecked rock reads 1/2 up to
        roundoff there, and the rule's ``P >= 1/2`` test reads that roundoff)."""
        n, k = self.layout.n, self.layout.k
        Q, cells = 2 ** k, n * n
        v = belief.val[0].numpy()
        i = None if belief.idx[0] is None else belief.idx[0].numpy()
        top = v.argmax(1)                                                      # the first maximum, as torch's
        B = v.shape[0]
        if self.factorised:
            pos = top if i is None else i[np.arange(B), top]
            pg = np.empty((B, k), dtype=v.dtype)
            for f in range(1, k + 1):
                vf, idf = belief.val[f].numpy(), belief.idx[f]
                pg[:, f - 1] = vf[:, 1] if idf is None else (vf * (idf.numpy() == 1)).sum(1)
            return torch.from_numpy(pos), torch.from_numpy(pg)
        if i is None:
            i = np.broadcast_to(np.arange(v.shape[1]), v.shape)
        s = i[np.arange(B), top]
        pos = np.where(s < cells * Q, s // Q, cells)
        q = np.where(i < cells * Q, i % Q, 0)
        if getattr(self, "_bits", None) is None or self._bits.dtype != v.dtype:
            self._bits = ((np.arange(Q)[:, None] >> self.shift.numpy()) & 1).astype(v.dtype)   # [2^k, k] lookup
        vt = torch.from_numpy(v)
        bq = np.take(self._bits, q, axis=0)                                   # [B, J, k] (5x bits[q]'s speed)
        pg = torch.bmm(vt.unsqueeze(1), torch.from_numpy(bq)).squeeze(1)      # [B, k]
        pg = pg / vt.sum(1, keepdim=True).clamp_min(1e-300)
        return torch.from_numpy(pos), pg

    def __call__(self, model: GenerativeModel, belief: Belief) -> torch.Tensor:
        pos, pg = self.marginals(belief)
        # the rule on numpy views (preferred_numpy, held equal to preferred by a test): a node batch costs a
        # few numpy calls instead of ~40 small torch calls (issue 23); one log_softmax as before
        pref = self.preferred_numpy(pos.numpy(), pg.numpy())
        lp = np.where(pref, 0.0, -float(self.strength))
        return torch.log_softmax(torch.from_numpy(lp), 1)

    def preferred(self, pos: torch.Tensor, pg: torch.Tensor) -> torch.Tensor:
        """The preferred actions ``[B, U]`` (bool) at cell ``pos [B]`` with ``P(rock i good) = pg [B, k]``:
        the rule's, ``east`` where it prefers nothing, every action at the exit."""
        pref = self._paper(pos, pg) if self.rule == "paper" else self._legacy(pos, pg)
        pref[:, EAST] |= ~pref.any(1)
        pref[pos >= self.layout.n ** 2] = True                                 # the exit: no preference
        return pref

    def preferred_numpy(self, pos: np.ndarray, pg: np.ndarray) -> np.ndarray:
        """:meth:`preferred` on numpy arrays (the fused rollout's; the same rule, a test holds them equal):
        ``pos [B]`` int, ``pg [B, k]`` float64 -> ``[B, U]`` bool."""
        if self.rule != "paper":
            return self.preferred(torch.as_tensor(pos), torch.as_tensor(pg)).numpy()
        if getattr(self, "_np", None) is None:
            self._np = (self.rx.numpy(), self.ry.numpy(), self.rock_cell.numpy(), self.accuracy.numpy())
        rx, ry, rock_cell, accuracy = self._np
        n, k = self.layout.n, self.layout.k
        B, tol = pos.shape[0], self.tol
        acc = accuracy[np.minimum(pos, n * n)]
        pref = np.zeros((B, 5 + k), dtype=bool)
        check = np.minimum(pg, 1 - pg) > (1 - acc) + tol
        worth = (pg >= 0.5) & (pg > tol)
        here = pos[:, None] == rock_cell[None, :]
        pref[:, 5:] = check
        x, y = pos % n, pos // n                                              # _approach
        dx, dy = rx[None, :] - x[:, None], ry[None, :] - y[:, None]
        dist = np.where(worth, np.abs(dx) + np.abs(dy), 1 << 30)
        target = worth & (dist == dist.min(1, keepdims=True))
        pref[:, NORTH] |= (target & (dy > 0)).any(1)
        pref[:, SOUTH] |= (target & (dy < 0)).any(1)
        pref[:, EAST] |= (target & (dx > 0)).any(1)
        pref[:, WEST] |= (target & (dx < 0)).any(1)
        pref[:, EAST] |= ~worth.any(1)
        on_unknown = (here & check).any(1)
        pref[on_unknown] = False
        pref[:, 5:] |= here & check & on_unknown[:, None]
        sample_now = (here & (pg >= 1 - tol)).any(1)
        pref[sample_now] = False
        pref[sample_now, SAMPLE] = True
        pref[:, EAST] |= ~pref.any(1)                                         # preferred()'s fix-ups
        pref[pos >= n * n] = True
        return pref

    def _approach(self, pref: torch.Tensor, pos: torch.Tensor, target_set: torch.Tensor) -> None:
        """Prefer the moves towards the nearest rock of ``target_set`` ``[B, k]`` (Manhattan; ties keep all)."""
        n = self.layout.n
        x, y = pos % n, pos // n
        dx = self.rx.unsqueeze(0) - x.unsqueeze(1)                            # [B, k]
        dy = self.ry.unsqueeze(0) - y.unsqueeze(1)
        dist = torch.where(target_set, dx.abs() + dy.abs(), torch.full_like(dx, 1 << 30))
        target = target_set & (dist == dist.min(1, keepdim=True).values)
        pref[:, NORTH] |= (target & (dy > 0)).any(1)
        pref[:, SOUTH] |= (target & (dy < 0)).any(1)
        pref[:, EAST] |= (target & (dx > 0)).any(1)
        pref[:, WEST] |= (target & (dx < 0)).any(1)

    def _paper(self, pos: torch.Tensor, pg: torch.Tensor) -> torch.Tensor:
        """Preferred actions ``[B, U]`` (bool) of the section 4.3 rule (class docstring)."""
        n, k = self.layout.n, self.layout.k
        B, U, tol = pos.shape[0], 5 + k, self.tol
        acc = self.accuracy[pos.clamp(max=n * n)].to(pg.dtype)               # [B, k], 1 on a rock's cell
        pref = torch.zeros(B, U, dtype=torch.bool)
        check = torch.minimum(pg, 1 - pg) > (1 - acc) + tol                   # a reading could flip the decision
        worth = (pg >= 0.5) & (pg > tol)                                      # worth a visit
        here = pos.unsqueeze(1) == self.rock_cell.unsqueeze(0)               # [B, k]
        pref[:, 5:] = check
        self._approach(pref, pos, worth)
        pref[:, EAST] |= ~worth.any(1)                                        # nothing good left: exit
        on_unknown = (here & check).any(1)                                    # an undecided rock here: check it
        pref[on_unknown] = False
        pref[:, 5:] |= here & check & on_unknown.unsqueeze(1)
        sample_now = (here & (pg >= 1 - tol)).any(1)                          # a rock known good here: sample it
        pref[sample_now] = False
        pref[sample_now, SAMPLE] = True
        return pref

    def _legacy(self, pos: torch.Tensor, pg: torch.Tensor) -> torch.Tensor:
        """Preferred actions ``[B, U]`` (bool) of the first rule (class docstring)."""
        k = self.layout.k
        B, U = pos.shape[0], 5 + k
        pref = torch.zeros(B, U, dtype=torch.bool)
        good = pg > 0.5
        uncertain = (pg > self.lo) & (pg < self.hi)
        here = (pos.unsqueeze(1) == self.rock_cell.unsqueeze(0))            # [B, k]
        sample_now = (here & good).any(1)
        pref[:, 5:] = uncertain
        self._approach(pref, pos, good)
        pref[:, EAST] |= ~(pg >= 0.5).any(1)
        pref[sample_now] = False
        pref[sample_now, SAMPLE] = True
        return pref

    def __repr__(self) -> str:
        if self.rule == "paper":
            return f"RockSampleHeuristic(rule='paper', strength={self.strength}, tol={self.tol})"
        return f"RockSampleHeuristic(rule='legacy', strength={self.strength}, lo={self.lo}, hi={self.hi})"


# --------------------------------------------------------------------------------------------------
# The fused rollout of the task preferences (issue 22): the default policy on (cell, rock marginals)
# --------------------------------------------------------------------------------------------------
class RockSampleRollout:
    """``model.rollout_walker`` of the task preferences (:mod:`torchact.leaf`, "a fused walk"): the rollout
    on predicted beliefs stepped on the rover's cell ``[n]`` and the rock marginals ``P(rock i good) [n, k]``
    instead of the belief, every step a few gathers on ``[n]`` / ``[n, k]`` tensors.

    Why it is exact. On a predicted belief (no observation) the cell is known and moves by the position's
    deterministic ``B``; a marginal changes only when its rock is sampled on its cell (it turns bad: ``P_i =
    0``). ``G1`` (eq. 8-9) is linear in the belief through the outcome probabilities, which read one marginal
    at most (the task reward on ``sample`` at rock ``i``'s cell reads rock ``i``; ``check-i`` reads rock
    ``i``), so it is a closed form in ``(cell, P)`` for any belief of the unfactorised model too, not only a
    product one:

    * position (deterministic, no preference): ``-ln C_pos[cell']``, the cell after the action;
    * sensor (on the state after the action): ``-ln C_s[none]`` summed over the sensor modalities, except
      ``check-i`` from a cell: rock ``i``'s modality gives ``sum_o o (ln o - ln C_i[o])`` over
      ``o = (P a + (1 - P)(1 - a), P (1 - a) + (1 - P) a)`` (good, bad), ``a = (1 + eta_i) / 2``, plus the
      ambiguity ``H(a)`` (eq. 9);
    * reward (pre-action, deterministic): ``-ln C_r[outcome(u, cell)]`` from :func:`cell_rewards`, except
      ``sample`` on rock ``i``'s cell: ``o = (1 - P_i, 0, P_i)`` over (-10, 0, +10), ``sum o (ln o - ln C_r)``.

    Logarithms take the model's floor (``ln max(o, LN_FLOOR_OUTCOME)``), as :func:`torchact.efe.efe` does.
    The default policy is :meth:`RockSampleHeuristic.preferred` (its preferred set is the prior's row
    maximum) or uniform, drawn with :func:`torchact.leaf.pick` like the generic walk. Offered for the exact
    evaluator (``ExactEFE`` itself) and this layout's heuristic or no prior; anything else returns ``None``
    (the generic walk). ``tests/test_rocksample_rollout.py`` holds it to the generic walk to 1e-12 on the
    factored models. On the unfactorised model the generic walk re-reads the marginals from the joint belief
    at every step, and a rock no reading has touched comes out at ``1/2 ± 4e-16`` (measured over one search:
    42 % above, 32 % exact, 26 % below), so the heuristic's "worth a visit" (``P >= 1/2``) flips at random
    there; the fused walk keeps the exact ``1/2`` (the rock is worth a visit), as the factored models do: the
    two walks then part on such rocks, and the fused one equals the generic walk on the factorised model
    (test). docs/rocksample.md §8 measures what that changes.

    ``checks`` (``--rollout-checks``, numpy backend): what an undecided rock's check on its own cell (an exact
    reading) does in the predicted walk: ``predicted`` (the default) nothing, ``split`` the two readings' rows,
    ``expected`` one row charged the expected good sample (:class:`_RockWalkNumpy`; docs/rocksample.md §8
    measures them: neither beats ``predicted`` at 150 or 220 simulations).

    ``rollout="sampled"`` (numpy backend): a check draws its reading from ``P(o | b, a)`` and the rock's
    marginal becomes its posterior (eq. 5 on one marginal); not bit-identical to the generic sampled walk
    (which draws among the outcome branches), tested against ``perceive`` instead.
    """

    def __init__(self, layout: Layout, model: GenerativeModel, backend: str = "auto", checks: str = "predicted",
                 policy: str = "heuristic"):
        from torchact.model import LN_FLOOR_OUTCOME

        if policy not in ROLLOUT_POLICIES:
            raise ValueError(f"rollout policy must be one of {ROLLOUT_POLICIES}, got {policy!r}")
        if policy == "target" and backend == "torch":
            raise ValueError("--rollout-policy target needs the numpy or the compiled walk (--rollout-backend "
                             "auto|c|numpy); with --rollout-backend torch use --rollout-policy heuristic")
        if policy == "target" and checks != "predicted":
            raise ValueError(f"--rollout-checks {checks} applies to --rollout-policy heuristic (the target rule "
                             "resolves an on-cell check in expectation itself)")
        self.policy = policy

        if backend not in ROLLOUT_BACKENDS:
            raise ValueError(f"backend must be one of {ROLLOUT_BACKENDS}, got {backend!r}")
        if backend in ("auto", "c"):
            from problems import rocksample_kernel

            lib = rocksample_kernel.load()
            if lib is None and backend == "c":
                raise ImportError(rocksample_kernel.REASON)  # one line on the CLI
            backend = "c" if lib is not None else "numpy"
        if checks not in ROLLOUT_CHECKS:
            raise ValueError(f"rollout checks must be one of {ROLLOUT_CHECKS}, got {checks!r}")
        self.backend, self.checks = backend, checks

        n, k = layout.n, layout.k
        U, cells = 5 + k, n * n
        P = cells + 1
        self.layout, self.model, self.k, self.cells, self.eps = layout, model, k, cells, LN_FLOOR_OUTCOME
        self.reader = RockSampleHeuristic(layout, len(model.sizes) > 1)        # marginals of either model
        npos, _ = _joint_dynamics(layout, np.arange(P), np.zeros(P, dtype=np.int64))
        npos[:, cells] = cells                                                  # the exit is absorbing
        self.npos = torch.as_tensor(npos)                                       # [U, P]
        lnC = [c.to(torch.float64) for c in model.lnC]
        per_rock = len(model.modalities) == k + 2                               # position, k sensors, reward
        sensor_of = [1 + i for i in range(k)] if per_rock else [1] * k
        none_sum = sum(-lnC[m][NONE] for m in sorted(set(sensor_of)))
        lnCs = torch.stack([lnC[m] for m in sensor_of])                         # [k, 3]
        lnCr = lnC[-1]                                                          # the reward modality's
        outcome = torch.as_tensor(np.searchsorted(np.array(REWARD_VALUES), cell_rewards(layout)[:, :, 0]))
        self.rock_at = torch.as_tensor(rock_here(layout, np.arange(P)))         # [P], -1: none
        # the constant part of G1 per (action, cell): position + sensors' "none" + the reward outcome
        G0 = -lnC[0][self.npos] + none_sum - lnCr[outcome]                      # [U, P]
        G0[5:, :cells] -= -lnCs[:, NONE].unsqueeze(1)                           # check-i from a cell: rock i varies
        G0[SAMPLE, self.rock_at >= 0] += lnCr[outcome[SAMPLE, self.rock_at >= 0]]  # sample on a rock: varies
        self.G0 = G0
        self.lnCs, self.lnCr = lnCs, lnCr
        acc = (1 + torch.as_tensor(efficiency(layout), dtype=torch.float64)) / 2  # [cells, k]
        self.acc = acc
        self.H = -(acc * safe_log(acc, self.eps) + (1 - acc) * safe_log(1 - acc, self.eps))  # eq. (9): H(a)
        self.rock_cell = torch.as_tensor(np.asarray(layout.rocks)[:, 1] * n + np.asarray(layout.rocks)[:, 0])
        # the numpy walk's and the compiled walk's tables (problems.rocksample_kernel reads them by pointer:
        # contiguous int64 / float64), with the heuristic's own (accuracy with its exit row, the rocks'
        # coordinates) read off a reader of this layout
        tables = {name: getattr(self, name) for name in ("npos", "G0", "lnCs", "lnCr", "rock_at", "acc", "H",
                                                         "rock_cell")}
        tables.update(accuracy=self.reader.accuracy, rx=self.reader.rx, ry=self.reader.ry)
        self.np = {name: np.ascontiguousarray(a.numpy(), np.float64 if a.dtype.is_floating_point else np.int64)
                   for name, a in tables.items()}
        self.dpow = DISCOUNT ** np.arange(3 * n + 2, dtype=np.float64)                # the target rule's delta^j

    def preferred_target(self, pos: np.ndarray, pg: np.ndarray, tol: float) -> np.ndarray:
        """The target rule (``--rollout-policy target``) ``[B, U]`` (bool): a rock known good here (``P >= 1 -
        tol``): sample; an undecided rock here (``P > tol``): check it (the walk then charges the expected
        sample, ``checks="expected"``); else the moves towards the best of "collect rock ``i``, then exit",
        ``P_i delta^(d_i + 1) + delta^(d_i + n - x_i)`` (``d_i`` the Manhattan distance; the reward of the check's
        expected sample one step after the check, the exit's ``n - x_i`` east moves later), and "exit now",
        ``delta^(n - x - 1)`` (east); every action at the exit. The task's discount ``delta`` = 0.95; the first
        best rock on ties, the exit on a tie with it. Equal to the compiled rule (``tests/test_rocksample_kernel.py``)."""
        T, n, k = self.np, self.layout.n, self.k
        B = pos.shape[0]
        rx, ry, rock_cell, dpow = T["rx"], T["ry"], T["rock_cell"], self.dpow
        pref = np.zeros((B, 5 + k), dtype=bool)
        x, y = pos % n, pos // n
        here = pos[:, None] == rock_cell[None, :]
        sample_now = (here & (pg >= 1 - tol)).any(1)
        undecided = here & (pg > tol)
        check_here = undecided.any(1) & ~sample_now
        d = np.abs(rx[None, :] - x[:, None]) + np.abs(ry[None, :] - y[:, None])
        inside = pos < self.cells
        dd = np.where(inside[:, None], d, 0)
        v = np.where((pg > tol) & ~here, pg * dpow[dd + 1] + dpow[dd + n - rx[None, :]], -np.inf)
        best = v.argmax(1) if k else np.zeros(B, dtype=np.int64)
        rows = np.arange(B)
        go = v[rows, best] > dpow[np.where(inside, n - x - 1, 0)]
        dx, dy = rx[best] - x, ry[best] - y
        pref[:, NORTH] = go & (dy > 0)
        pref[:, SOUTH] = go & (dy < 0)
        pref[:, EAST] = (go & (dx > 0)) | ~go
        pref[:, WEST] = go & (dx < 0)
        pref[check_here] = False
        pref[:, 5:] |= undecided & check_here[:, None]
        pref[sample_now] = False
        pref[sample_now, SAMPLE] = True
        pref[~inside] = True
        return pref

    def __call__(self, belief: Belief, prior, evaluator, rollout: str) -> Optional["_RockWalk"]:
        if rollout not in ("predicted", "sampled") or type(evaluator) is not ExactEFE:
            return None
        if rollout == "sampled" and self.backend == "torch":
            return None
        if prior is not None and not (isinstance(prior, RockSampleHeuristic) and prior.layout == self.layout):
            return None
        pos, pg = self.reader.marginals(belief)
        pref = None if prior is None or prior.strength <= 1e-12 else prior    # strength 0: every action
        resolve = self.checks if rollout == "predicted" else "predicted"
        target = self.policy == "target" and pref is not None
        if target:
            if rollout != "predicted":
                raise ValueError("--rollout-policy target walks predicted beliefs; with --rollout sampled use "
                                 "--rollout-policy heuristic")
            resolve = "expected"                  # the target rule checks a rock on its cell once: expected
        if self.backend == "c" and rollout == "predicted" and (resolve == "predicted" or target) and (
                pref is None or pref.rule == "paper"):
            return _RockWalkC(self, pref, pos.numpy().copy(), pg.to(torch.float64).numpy().copy(), target=target)
        if self.backend in ("numpy", "c"):
            return _RockWalkNumpy(self, pref, pos.numpy().copy(), pg.to(torch.float64).numpy().copy(),
                                  sampled=rollout == "sampled", resolve=resolve, target=target)
        if resolve != "predicted":
            raise ValueError(f"rollout checks {resolve!r} need the numpy backend")
        return _RockWalk(self, pref, pos.clone(), pg.to(torch.float64).clone())


def _check_g1(og, ob, lnCs, H, eps):
    """``check-i``'s varying part of ``G1`` from a cell (eq. (8)-(9)): the sensor's risk over the readings
    ``(good, bad)`` with probabilities ``og, ob`` against ``ln C_i`` (``lnCs [n, 3]``), plus the ambiguity
    ``H(a)``; numpy or torch arrays alike (both fused walks)."""
    return og * (safe_log(og, eps) - lnCs[:, GOOD]) + ob * (safe_log(ob, eps) - lnCs[:, BAD]) + H


def _sample_g1(P, lnCr, eps):
    """``sample``'s reward risk on rock ``i``'s cell (eq. (8)): outcomes ``(1 - P, 0, P)`` over (-10, 0, +10)
    against ``ln C_r``; numpy or torch arrays alike (both fused walks)."""
    return (1 - P) * (safe_log(1 - P, eps) - lnCr[0]) + P * (safe_log(P, eps) - lnCr[2])


class _RockWalkC:
    """The compiled walk (:mod:`problems.rocksample_kernel`): :class:`_RockWalkNumpy` with ``rollout
    "predicted"`` and ``checks "predicted"`` (or, with ``target``, the target rule and ``checks "expected"``),
    every step of every row in one C call (``walk_all``, read by
    :func:`torchact.leaf.rollout_values`): the same rule, the same ``G1`` terms in the same order and the same
    random numbers (one ``torch.rand`` block of ``sum(L) * U`` from the generator, read step by step and row
    by row as the numpy walk draws them), values equal to 1e-12 (``tests/test_rocksample_kernel.py``)."""

    def __init__(self, tables: RockSampleRollout, prior: Optional[RockSampleHeuristic], pos: np.ndarray,
                 pg: np.ndarray, target: bool = False):
        self.t, self.prior, self.pos, self.pg, self.target = tables, prior, pos, pg, target

    def walk_all(self, steps: torch.Tensor, delta: float, generator: torch.Generator
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(value, last)`` ``[n]``: row ``r`` walked ``steps[r]`` steps, ``value = sum_j delta^j G1_j``,
        ``last`` its last ``G1`` (0 where ``steps`` is 0)."""
        from problems import rocksample_kernel

        t = self.t
        U = 5 + t.k
        L = steps.numpy().astype(np.int64)
        Lmax = int(L.max()) if L.size else 0
        u = torch.rand(int(L.sum()) * U, generator=generator, dtype=torch.float64).numpy()
        dj = np.array([delta ** j for j in range(Lmax)], dtype=np.float64)
        value, last, self.pos, self.pg = rocksample_kernel.rollout(
            rocksample_kernel.load(), t.np, k=t.k, U=U, cells=t.cells, side=t.layout.n, pos=self.pos,
            pg=self.pg, L=L, u=u, dj=dj, prior=self.prior, eps=t.eps, target=t.dpow if self.target else None)
        return torch.from_numpy(value), torch.from_numpy(last)


class _RockWalkNumpy:
    """:class:`_RockWalk` in numpy (the default backend): the same steps, a microsecond per operation on these
    small arrays where a torch call costs several; the random numbers are still the generator's.

    ``resolve`` (``--rollout-checks``, docs/rocksample.md §8) says what a check of an undecided rock on its own
    cell does; there the reading is exact (efficiency 1 at distance 0), so the posterior is 1 with probability
    ``P`` and 0 with ``1 - P`` (eq. 5 on one marginal):

    * ``predicted``: nothing (the predicted belief keeps ``P``; the heuristic then checks to the horizon);
    * ``split``: the row splits into the two readings' rows, weighted ``P`` (``P_i = 1``: the heuristic samples
      it next) and ``1 - P`` (``P_i = 0``: it walks on); a leaf's value is the weighted sum over its rows, the
      expected value of the default policy over the on-cell readings;
    * ``expected``: one row; the next step is charged the expected reward of sampling on a good reading,
      ``P (-ln C_r[+10] + ln C_r[0])`` on top of its own G1, and the rock is done (``P_i = 0``): ``split``
      without the good reading's one-step delay of the rest of the walk.

    Checks from a distance stay predicted in every mode (their readings are noisy; the heuristic walks on).
    """

    def __init__(self, tables: RockSampleRollout, prior: Optional[RockSampleHeuristic], pos: np.ndarray,
                 pg: np.ndarray, sampled: bool = False, resolve: str = "predicted", target: bool = False):
        self.t, self.prior, self.pos, self.pg, self.sampled = tables, prior, pos, pg, sampled
        self.target = target and prior is not None
        self.resolve = resolve
        n = pos.shape[0]
        self.w, self.owner, self.leaves = np.ones(n), np.arange(n), n                    # rows of each leaf
        self.pending = np.zeros(n)                                                       # "expected": next step's credit

    def select(self, keep: torch.Tensor) -> "_RockWalkNumpy":
        keep = keep.numpy()
        index = np.full(self.leaves, -1)
        index[keep] = np.arange(keep.size)
        rows = np.flatnonzero(index[self.owner] >= 0)
        self.pos, self.pg, self.w, self.pending = self.pos[rows], self.pg[rows], self.w[rows], self.pending[rows]
        self.owner, self.leaves = index[self.owner[rows]], keep.size
        return self

    def step(self, depth: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        from torchact.leaf import pick

        t, T, pos, pg = self.t, self.t.np, self.pos, self.pg
        n = pos.shape[0]
        if self.prior is None:
            pref = None
        elif self.target:                                                       # --rollout-policy target
            pref = torch.from_numpy(t.preferred_target(pos, pg, self.prior.tol))
        else:
            pref = torch.from_numpy(self.prior.preferred_numpy(pos, pg))
        a = pick(pref, n, 5 + t.k, generator).numpy()
        g = T["G0"][a, pos]
        inside = pos < t.cells
        i = np.maximum(a - 5, 0)
        c = np.flatnonzero((a >= 5) & inside)
        if c.size:                                                              # eq. (8)-(9): risk + H(a)
            ci, cp = i[c], pos[c]
            P = pg[c, ci]
            acc = T["acc"][cp, ci]
            og = P * acc + (1 - P) * (1 - acc)
            ob = P * (1 - acc) + (1 - P) * acc
            g[c] += _check_g1(og, ob, T["lnCs"][ci], T["H"][cp, ci], t.eps)
            if self.sampled:   # a reading drawn from P(o | b, a) and the rock's posterior (eq. 5, one marginal)
                good = torch.rand(c.size, generator=generator, dtype=torch.float64).numpy() < og
                pg[c, ci] = np.where(good, P * acc / np.maximum(og, 1e-300), P * (1 - acc) / np.maximum(ob, 1e-300))
        r = T["rock_at"][pos]
        s = np.flatnonzero((a == SAMPLE) & (r >= 0))
        if s.size:                                                              # eq. (8): the reward's risk
            ri = r[s]
            P = pg[s, ri]
            g[s] += _sample_g1(P, T["lnCr"], t.eps)
            pg[s, ri] = 0.0                                                     # a sampled rock turns bad
        g += self.pending
        self.pending = np.zeros(n)
        out, owner = g * self.w, self.owner
        self.pos = T["npos"][a, pos]
        if c.size and self.resolve != "predicted":                              # an exact reading on the rock's cell
            ci, cp = i[c], pos[c]
            P = pg[c, ci]
            h = np.flatnonzero((cp == T["rock_cell"][ci]) & (P > 0) & (P < 1))
            if h.size:
                rows, rock, P = c[h], ci[h], P[h]
                if self.resolve == "expected":                                  # eq. (8): a good sample's risk, expected
                    self.pending[rows] = P * (T["lnCr"][1] - T["lnCr"][2])
                    pg[rows, rock] = 0.0
                else:                                                           # split: the good reading's rows appended
                    good = pg[rows].copy()
                    good[np.arange(rows.size), rock] = 1.0
                    pg[rows, rock] = 0.0
                    wg = self.w[rows] * P
                    self.w[rows] *= 1 - P
                    self.pos = np.concatenate([self.pos, self.pos[rows]])
                    self.pg = np.concatenate([pg, good])
                    self.w = np.concatenate([self.w, wg])
                    self.owner = np.concatenate([self.owner, self.owner[rows]])
                    self.pending = np.zeros(self.pos.shape[0])
        if n == self.leaves:                                                    # one row per leaf, in order
            return torch.from_numpy(out)
        return torch.from_numpy(np.bincount(owner, weights=out, minlength=self.leaves))


class _RockWalk:
    """One batch of fused rollouts (:class:`RockSampleRollout`): cells ``[n]``, marginals ``[n, k]``."""

    def __init__(self, tables: RockSampleRollout, prior: Optional[RockSampleHeuristic], pos: torch.Tensor,
                 pg: torch.Tensor):
        self.t, self.prior, self.pos, self.pg = tables, prior, pos, pg

    def select(self, keep: torch.Tensor) -> "_RockWalk":
        self.pos, self.pg = self.pos[keep], self.pg[keep]
        return self

    def step(self, depth: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        from torchact.leaf import pick

        t, pos, pg = self.t, self.pos, self.pg
        n = pos.shape[0]
        pref = None if self.prior is None else self.prior.preferred(pos, pg)
        a = pick(pref, n, 5 + t.k, generator)
        g = t.G0[a, pos]
        inside = pos < t.cells
        i = (a - 5).clamp_min(0)
        check = (a >= 5) & inside
        if bool(check.any()):                                                   # eq. (8)-(9): risk + H(a)
            c = check.nonzero().flatten()
            ci, cp = i[c], pos[c]
            P = pg[c, ci]
            acc = t.acc[cp, ci]
            og = P * acc + (1 - P) * (1 - acc)
            ob = P * (1 - acc) + (1 - P) * acc
            g[c] += _check_g1(og, ob, t.lnCs[ci], t.H[cp, ci], t.eps)
        r = t.rock_at[pos]
        samp = (a == SAMPLE) & (r >= 0)
        if bool(samp.any()):                                                    # eq. (8): the reward's risk
            s = samp.nonzero().flatten()
            ri = r[s]
            P = pg[s, ri]
            g[s] += _sample_g1(P, t.lnCr, t.eps)
            pg[s, ri] = 0.0                                                     # a sampled rock turns bad
        self.pos = t.npos[a, pos]
        return g


# --------------------------------------------------------------------------------------------------
# An optimistic leaf value for the task preferences (every rock revealed)
# --------------------------------------------------------------------------------------------------
class RockSampleBound(ExactEFE):
    """The exact EFE at the tree's edges and, at a leaf, an optimistic value on the task preferences' scale
    (``--evaluator rocksample-bound[:D_MAX]``, the sophisticated search's ``leaf_value`` slot).

    With every rock revealed, a good rock ``i`` is worth at most +10 discounted by the steps to reach and
    sample it, ``delta^{d_i}`` (``d_i`` the Manhattan distance: the sample is step ``d_i``), and the exit at
    most +10 at ``delta^{x_e}`` (``x_e = n - 1 - x`` moves east, then the exit), each counted if it falls
    within the ``m = d_max - d`` steps left: ``U(b) = sum_i P_i 10 delta^{d_i} + 10 delta^{x_e}``, an upper
    bound on any policy's expected discounted reward (the fully observed problem's value is below it). On
    the EFE scale a step of reward ``r`` costs ``g0 - c r`` (``g0``: an ordinary step's ``G1``, read off the
    exit, where every action emits 0), so the leaf is ``V = g0 sum_{j < m} delta^j - c U(b)``: a step of
    reward 0 to the horizon, less the most the rewards could give (it leaves out the information gain).
    """

    name = "rocksample-bound"

    def __init__(self, layout: Layout, factorised: bool, c: float, delta: float = DISCOUNT, dmax: int = 18):
        self.layout, self.c, self.delta, self.dmax = layout, c, delta, dmax
        self.reader = RockSampleHeuristic(layout, factorised)
        self.g0: Optional[float] = None

    def leaf_value(self, model: GenerativeModel, belief: Belief, depth: torch.Tensor) -> torch.Tensor:
        n = self.layout.n
        if self.g0 is None:  # an ordinary step's G1: any action at the exit
            self.g0 = exit_step_g1(model, n, self)
        pos, pg = self.reader.marginals(belief)
        m = (self.dmax - depth).clamp_min(0).to(torch.float64).unsqueeze(1)          # steps left [B, 1]
        inside = pos < n * n
        x, y = pos % n, pos // n
        d = ((self.reader.rx.unsqueeze(0) - x.unsqueeze(1)).abs()
             + (self.reader.ry.unsqueeze(0) - y.unsqueeze(1)).abs()).to(torch.float64)  # [B, k]
        dl = self.delta
        rocks = (pg * 10.0 * dl ** d * (d < m)).sum(1)
        xe = (n - 1 - x).to(torch.float64)
        exit_ = 10.0 * dl ** xe * (xe < m.squeeze(1))
        U = torch.where(inside, rocks + exit_, torch.zeros_like(rocks))
        h = (1 - dl ** m.squeeze(1)) / (1 - dl)
        return self.g0 * h - self.c * U

    def __repr__(self) -> str:
        return f"RockSampleBound(c={self.c}, delta={self.delta}, dmax={self.dmax})"


def exit_step_g1(model: GenerativeModel, n: int, evaluator: Optional[ExactEFE] = None) -> float:
    """``G1`` of one step on the exit (eq. 8-9; every action there is the same): what the search charges each
    step after the exit to the horizon (``absorbing="continue"``), the rate of :class:`RockSampleBound`'s leaf
    and of the realised values-to-go of ``train.selfplay --mc``."""
    from torchact.efe import propagate
    ev = ExactEFE() if evaluator is None else evaluator
    exit_b = model.belief_from_dense([d.unsqueeze(0) for d in _exit_marginals(model, n * n)])
    u = torch.tensor([SAMPLE])
    return float(ev(model, exit_b, u, propagate(model, exit_b, u), torch.ones(1, dtype=torch.long)))


def _exit_marginals(model: GenerativeModel, cells: int) -> list:
    """Dense marginals of a belief on the exit, for either model (unfactorised: the one exit state)."""
    if len(model.sizes) == 1:
        return [torch.eye(model.sizes[0], dtype=model.dtype)[-1]]
    return [torch.eye(model.sizes[0], dtype=model.dtype)[cells]] + [torch.full((2,), 0.5, dtype=model.dtype)
                                                                      for _ in model.sizes[1:]]


@register_evaluator("rocksample-bound")
def _bound_evaluator(problem, arg):
    if problem is None or problem.name != "rocksample" or problem.params.get("preferences") != "task":
        raise ValueError("the rocksample-bound evaluator needs rocksample --preferences task")
    lay = Layout(**{**problem.params["layout_cells"], "start": tuple(problem.params["layout_cells"]["start"]),
                    "rocks": tuple(tuple(r) for r in problem.params["layout_cells"]["rocks"])})
    return RockSampleBound(lay, len(problem.model.sizes) > 1, problem.params["c"],
                           dmax=18 if arg is None else int(arg))


# --------------------------------------------------------------------------------------------------
# Registry entry
# --------------------------------------------------------------------------------------------------
def paper_budget(n: int, k: int) -> int:
    """Simulations per decision of the paper: 52,672.5 / 38.92 ~ 1,350 on (7,8); 238,461 / 74.93 ~ 3,200 on (11,11)."""
    if (n, k) == (11, 11):
        return 3200
    return 1350


#: Largest n^2 * 2^k accepted by the models that hold joint tables (the unfactorised model, and the factored
#: ones built with ``joint=True``): about 8 kB of peak memory per joint state.
MAX_JOINT_STATES = 1_000_000
#: Largest estimated size of a factored model's tables (bytes): ``O(k U n^2)``, linear in the rocks.
MAX_FACTORED_BYTES = 2 ** 30


def _check_joint_states(n: int, k: int) -> None:
    if k > 62 or n * n * 2 ** k > MAX_JOINT_STATES:  # before any allocation
        size = n * n * 2 ** k if k <= 62 else f"{n * n} * 2^{k}"
        raise ValueError(f"RockSample({n},{k}) has n^2 * 2^k = {size} joint states (position x rock "
                         f"qualities), more than the budget of {MAX_JOINT_STATES} for a model with joint tables "
                         f"(problems.rocksample.MAX_JOINT_STATES): use --model factorised or per-rock")


def _check_factored(n: int, k: int) -> None:
    est = (k + 2) * (5 + k) * 2 * (n * n + 1) * 16                  # B[rock-i] [U, 2P] + the gated A, index + prob
    if k > 62 or est > MAX_FACTORED_BYTES:
        raise ValueError(f"RockSample({n},{k}): the factored model's tables would take about {est / 2**30:.1f} GiB, "
                         f"more than the budget of {MAX_FACTORED_BYTES / 2**30:.0f} GiB (problems.rocksample."
                         f"MAX_FACTORED_BYTES) or k > 62: choose a smaller n or k")


@register("rocksample", options=(
    Option("n", int, 7, "grid side"),
    Option("k", int, 8, "number of rocks"),
    Option("layout", str, "standard", "rock layout", ("standard", "random")),
    Option("layout_seed", int, 0, "seed of a random layout"),
    Option("model", str, "auto", "agent's model (per-rock: factorised, one sensor modality per rock; auto: "
           "unfactorised, the paper's, with --preferences paper, factorised with task: the same beliefs, cheaper)",
           MODELS),
    Option("heuristic", bool, False, "use the heuristic policy of section 4.3 as a prior over actions"),
    Option("heuristic_strength", float, 3.0, "log-prior penalty of non-preferred actions in the heuristic"),
    Option("heuristic_rule", str, "paper", "heuristic rule: section 4.3 as written (paper) or the first rule "
           "(legacy: trusts one distant reading, never checks on a rock's cell)", HEURISTIC_RULES),
    Option("c", float, None, "preference scale: C = [c, -c] over (reward, penalty), default 1 (paper), or "
           "C = c * r with --preferences task, default 3 with --heuristic and 1 without (chosen at equal "
           "simulations; docs/rocksample.md §8)"),
    Option("preferences", str, "paper", "reward modality: the appendix's A^3 (paper) or the environment's "
           "rewards -10/0/+10 with C = c * r and the exit going on with reward 0 (task; docs/rocksample.md)",
           PREFERENCES),
    Option("fused_rollout", bool, True, "--preferences task: the sophisticated search's rollout leaf stepped on the "
           "cell and the rock marginals (the same values as walking the belief, several times cheaper; "
           "--no-fused-rollout walks the belief)"),
    Option("rollout_checks", str, "predicted", "--preferences task, fused rollout: an undecided rock's check on its cell "
           "keeps the predicted belief (predicted), splits the walk into the two exact readings (split), or charges "
           "the expected sample on one walk (expected); docs/rocksample.md §8", ROLLOUT_CHECKS),
    Option("rollout_policy", str, "target", "--preferences task with --heuristic, fused rollout: the default "
           "policy is the target rule (target: the best of each rock's P delta^d and the exit, an on-cell check "
           "resolved in expectation; predicted rollouts on the numpy or compiled walk) or the section 4.3 "
           "heuristic (heuristic); docs/rocksample.md §8", ROLLOUT_POLICIES),
    Option("rollout_backend", str, "auto", "--preferences task, fused rollout: compiled C (built at first use "
           "with the system compiler; auto falls back to numpy without one), numpy, or torch", ROLLOUT_BACKENDS),
    Option("joint_tables", bool, False, "factorised / per-rock: the sensor and reward as tables over the joint of "
           "all factors (2^k entries per node, the former form) instead of gated likelihoods on the marginals"),
))
def make_rocksample(n: int = 7, k: int = 8, layout: str = "standard", layout_seed: int = 0,
                    model: str = "auto", heuristic: bool = False, heuristic_strength: float = 3.0,
                    heuristic_rule: str = "paper", c: Optional[float] = None, preferences: str = "paper",
                    joint_tables: bool = False, fused_rollout: bool = True, rollout_checks: str = "predicted",
                    rollout_backend: str = "auto", rollout_policy: str = "target") -> Problem:
    """RockSample(n, k) of section 4.3: rover, k rocks, sensor, exit east; unfactorised or factorised model
    (``auto``: unfactorised with the paper's preferences, factorised with the task's; docs/rocksample.md §8)."""
    if n < 1 or k < 1:
        raise ValueError(f"RockSample needs n >= 1 and k >= 1, got n={n}, k={k}")
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if preferences not in PREFERENCES:
        raise ValueError(f"preferences must be one of {PREFERENCES}, got {preferences!r}")
    if rollout_backend not in ROLLOUT_BACKENDS:
        raise ValueError(f"rollout_backend must be one of {ROLLOUT_BACKENDS}, got {rollout_backend!r}")
    if c is None:  # the preference scale: the paper's c = 1; the task's 3 with the heuristic, measured at equal
        # simulations on seeds 100-299 (RS(7,8) +0.26 +- 0.16 over 200 paired, RS(11,11) +0.93 +- 0.34 over 100), and
        # 1 without it (uniform rollouts: c = 3 -1.55 +- 0.84 over 50 paired; docs/rocksample.md §8)
        c = 3.0 if preferences == "task" and heuristic else 1.0
    if model == "auto":
        model = "factorised" if preferences == "task" else "unfactorised"
    if model == "unfactorised" or joint_tables:
        _check_joint_states(n, k)
    if model != "unfactorised":
        _check_factored(n, k)
    if layout == "standard":
        lay = standard_layout(n, k)
    elif layout == "random":
        lay = random_layout(n, k, layout_seed)
    else:
        raise ValueError(f"layout must be 'standard' or 'random', got {layout!r}")
    if rollout_checks not in ROLLOUT_CHECKS:
        raise ValueError(f"rollout_checks must be one of {ROLLOUT_CHECKS}, got {rollout_checks!r}")
    if model == "unfactorised":
        m = build_unfactorised(lay, c, preferences=preferences)
    elif model == "factorised":
        m = build_factorised(lay, c, joint=joint_tables, preferences=preferences)
    elif model == "per-rock":
        m = build_per_rock(lay, c, joint=joint_tables, preferences=preferences)
    if preferences == "task" and fused_rollout and not joint_tables:   # the rollout leaf on (cell, marginals)
        m.rollout_walker = RockSampleRollout(lay, m, backend=rollout_backend, checks=rollout_checks,
                                             policy=rollout_policy)
    prior = (RockSampleHeuristic(lay, model != "unfactorised", heuristic_strength, rule=heuristic_rule)
             if heuristic else None)
    defaults = {"delta": 0.95, "epsilon": 0.4, "kappa": 1.0, "simulations": paper_budget(n, k), "batch": 16,
                "root_action": "efe", "greedy": True, "backup": "mean", "absorbing": "terminal",
                # the sophisticated search (the paper search reads no `anytime`): best-first, not the library's
                # iterative deepening, which at 0.25 s solves 2-3 steps exactly and, on the paper's preferences,
                # checks to the step cap (RS(7,8): 0.04 against 12.3; docs/rocksample.md §8, eighth landing)
                "anytime": "best-first"}
    if preferences == "task":  # the exit goes on emitting reward 0: every path has the horizon's length
        # the sophisticated search's leaf: the heuristic (or uniform) rollout on predicted beliefs to the horizon,
        # chosen by measurement at equal time (docs/rocksample.md §8; the paper search reads neither key);
        # K = 64 and the last decision's subtree kept (reuse), measured at equal simulations and timed
        # interleaved (§8, "fourth pass"; the paper search reads K too); the horizon eps = 0.2 (32 steps instead
        # of 18: the rollouts see the exit and the farther rocks), measured at equal simulations on seeds 100-199
        # (§8, "sixth pass")
        defaults.update(absorbing="continue", leaf="rollout", rollout="predicted", rollout_depth=None,
                        batch=64, reuse=True, epsilon=0.2)
    env = PerRockEnv(lay) if model == "per-rock" else RockSampleEnv(lay)
    return Problem(name="rocksample", env=env, model=m, defaults=defaults,
                   max_steps=100 if n * n <= 64 else 200, prior=prior,
                   params={"layout_cells": lay.to_dict(), "preferences": preferences, "c": c},
                   reward=lambda: RewardModel(reward_table(lay, m.num_states, m.num_actions).tolist(),
                                              [None] * len(m.modalities), "rocksample: R(s, a) of the environment"),
                   # the rover's position is known at every step (a one-hot belief), and given it each rock's
                   # reading and sampling involve that rock alone, so one marginal per factor is the exact
                   # posterior; the joint would only cost (RS(7,8): 12,544 joint states; docs/tutorial.md)
                   belief="mean-field")


def reward_table(layout: Layout, num_states: int, num_actions: int) -> np.ndarray:
    """The environment's reward ``R(s, a)`` as ``[U, S]`` over the joint states (C order: position, then the
    rocks' bits, rock 0 the highest; states from ``n^2 2^k`` on are the exit), read off :func:`cell_rewards`
    (the one definition of RockSample's reward, which the world and the task preferences read too): the
    problem's reward hook (POMCP) reads it."""
    n, k = layout.n, layout.k
    Q, cells = 2 ** k, n * n
    S = num_states
    if S < cells * Q + 1:
        raise ValueError(f"RockSample's reward R(s, a) expects the standard state space, got {S} joint states")
    s = np.arange(S)
    inside = s < cells * Q
    pos, q = np.where(inside, s // Q, cells), np.where(inside, s % Q, 0)
    return _joint_rewards(layout, pos, q)[:num_actions]
