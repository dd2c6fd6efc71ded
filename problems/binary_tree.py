"""The deceptive binary tree of Coquelin & Munos (2007), as the MDP of the paper's section 4.1.

Source: P.-A. Coquelin and R. Munos, "Bandit Algorithms for Tree Search", UAI 2007 (INRIA RR-6141,
arXiv cs/0703062), section 2 and its Fig. 1 ("a bad example for UCT"); recast as an MDP in the AcT
paper, section 4.1 and Fig. 4. Both say: two actions, 2D + 1 states, deterministic rewards; action 2
at each level ends the episode at a leaf worth (D - d)/D; action 1 moves on; at time D - 1, action 1
reaches an absorbing state worth 1 and action 2 one worth 0. The indexing below makes both statements
hold at once: ``d`` is the depth of the *leaf* (the number of actions taken to reach it), so the first
deceptive leaf (action 2 at the root) is worth (D - 1)/D and the last one (action 2 at time D - 1, depth
D) is worth 0. This matches Coquelin & Munos' Fig. 1 as I know it (leaves labelled (D-1)/D, (D-2)/D, ...,
1/D, 0 and 1 along the spine); the original text could not be consulted offline, so the check rests on
the AcT paper's two sentences, which admit no other indexing.

States (2D + 1), index:
    ``d``           for d = 0 .. D-1: the spine node at depth d (the root is 0); reward 0
    ``D + d - 1``   for d = 1 .. D:   the deceptive leaf at depth d (action 2 from spine d - 1);
                                      reward ``(D - d)/D``, absorbing
    ``2D``          the optimal leaf at depth D (action 1 from spine D - 1); reward 1, absorbing

Actions (2): index 0 = the paper's action "1" (move forward along the spine), index 1 = action "2"
(take the deceptive leaf). Transitions are deterministic; leaves are absorbing (both actions stay).
The reward of a state is received on entering it; an episode ends at a leaf.

Agent's model (exactly the process): one factor of 2D + 1 states; one modality of 2D + 1 outcomes with
``A`` the identity (an index map); ``B`` as above (index maps, so D = 1000 costs a few kB);
``C = softmax(scale * reward(s))`` over the outcomes ("rewards spread over observations by a probabilistic
distribution encoding preferences"; ``ln C = log_softmax``), with ``scale`` an option (default 1);
``D`` = the root. δ = 0.95 (the paper's).

Environment protocol plus the state-level simulator UCT needs (:mod:`torchact.uct`):
``simulate(state, action, rng) -> (next_state, reward, done)`` on the flat state index above.

Depth limit. AcT's tree is cut at ``d_max = ceil(ln eps / ln delta)``; with the library's eps = 0.4 that
is 18, which would make depths beyond 18 unreachable by construction when D = 100 or 1000. The problem's
default search settings therefore set ``epsilon = delta^(D + 0.5)`` so that ``d_max = D + 1`` (the whole
tree can be reached), see docs/traps.md.
"""
from __future__ import annotations

import math

import numpy as np

from torchact.model import Factor, GenerativeModel, Modality, Transition
from torchact.types import StepResult

from . import Option, Problem, register

FORWARD, LEAF = 0, 1  # the paper's actions "1" and "2"
ACTIONS = ("1-forward", "2-leaf")
#: Largest depth D accepted (2D + 1 states; the paper's figures use D <= 1000): checked before allocation.
MAX_DEPTH = 100_000


class BinaryTreeSpec:
    """Index arithmetic of the deceptive tree of depth ``D`` (see the module docstring)."""

    def __init__(self, D: int):
        if not isinstance(D, (int, np.integer)) or D < 1:
            raise ValueError(f"binary tree depth D must be a positive integer, got {D!r}")
        if D > MAX_DEPTH:
            raise ValueError(f"binary tree depth D={D} gives {2 * D + 1} states, more than the budget of D <= "
                             f"{MAX_DEPTH} (problems.binary_tree.MAX_DEPTH)")
        self.D = int(D)
        self.num_states = 2 * self.D + 1
        self.optimal = 2 * self.D

    def is_leaf(self, s: int) -> bool:
        return s >= self.D

    def depth(self, s: int) -> int:
        """Depth of state ``s`` (the number of actions from the root to reach it)."""
        if s < self.D:
            return s
        return self.D if s == self.optimal else s - self.D + 1

    def reward(self, s: int) -> float:
        """Reward received on entering ``s``: 0 on the spine, (D - d)/D at the deceptive leaf of depth d, 1 at the optimum."""
        if s < self.D:
            return 0.0
        if s == self.optimal:
            return 1.0
        return (self.D - self.depth(s)) / self.D

    def next_state(self, s: int, a: int) -> int:
        if self.is_leaf(s):
            return s  # absorbing
        if a == FORWARD:
            return s + 1 if s + 1 < self.D else self.optimal
        return self.D + s  # the deceptive leaf at depth s + 1

    def failure(self, s: int) -> float:
        """The paper's failure rate of occupying ``s``: (D - d)/D with d its depth (0 = no failure)."""
        return (self.D - self.depth(s)) / self.D

    def label(self, s: int) -> str:
        if s < self.D:
            return f"spine{s}"
        return "optimum" if s == self.optimal else f"leaf{self.depth(s)}"


def build_model(D: int, scale: float = 1.0) -> GenerativeModel:
    """The agent's generative model (identity A, deterministic B, C = softmax(scale * reward))."""
    spec = BinaryTreeSpec(D)
    S = spec.num_states
    nxt = np.array([[spec.next_state(s, a) for s in range(S)] for a in (FORWARD, LEAF)], dtype=np.int64)  # [U, S]
    rewards = np.array([spec.reward(s) for s in range(S)])
    D0 = np.zeros(S)
    D0[0] = 1.0
    return GenerativeModel(
        factors=[Factor("node", S)], actions=list(ACTIONS),
        transitions=[Transition(0, nxt, deterministic=True)],
        modalities=[Modality("node", S, np.arange(S), (0,), C=scale * rewards, deterministic=True)],
        D=[D0], name=f"binary_tree(D={D})",
        dense_limit=256)  # beliefs are point masses: keep them sparse at the tree's nodes


class BinaryTreeEnv:
    """The generative process: starts at the root; ``step`` moves deterministically; leaves end the episode."""

    def __init__(self, D: int, discount: float = 0.95):
        self.spec = BinaryTreeSpec(D)
        self.discount = discount
        self.state = 0

    def reset(self, seed: int) -> list[int]:
        self.state = 0
        return [self.state]

    def simulate(self, state: int, action: int, rng=None) -> tuple[int, float, bool]:
        """One state-level transition (for UCT): ``(next_state, reward, done)``; ``rng`` is unused."""
        if not 0 <= action < 2:
            raise ValueError(f"binary tree action must be 0 or 1, got {action}")
        if not 0 <= state < self.spec.num_states:
            raise ValueError(f"binary tree state must be in [0, {self.spec.num_states}), got {state}")
        s2 = self.spec.next_state(state, action)
        return s2, self.spec.reward(s2) if not self.spec.is_leaf(state) else 0.0, self.spec.is_leaf(s2)

    def step(self, action: int) -> StepResult:
        s2, r, done = self.simulate(self.state, int(action))
        self.state = s2
        return StepResult([s2], r, done, {"state": self.spec.label(s2)})

    def info(self) -> dict:
        return {"final_state": self.spec.label(self.state), "depth": self.spec.depth(self.state),
                "failure": self.spec.failure(self.state)}


def full_depth_epsilon(D: int, delta: float) -> float:
    """``eps = delta^(D + 0.5)``: AcT's depth limit ``ceil(ln eps / ln delta)`` becomes D + 1."""
    eps = math.exp((D + 0.5) * math.log(delta))
    if not eps > 0:
        raise ValueError(f"delta^(D + 0.5) underflows for D = {D}, delta = {delta}")
    return eps


@register("binary_tree", options=(
    Option("depth", int, 10, "depth D of the deceptive tree (the paper: 10, 100, 1000)"),
    Option("scale", float, 1.0, "C = softmax(scale * reward) over the 2D + 1 outcomes"),
))
def make_binary_tree(depth: int = 10, scale: float = 1.0) -> Problem:
    """Deceptive binary tree (Coquelin & Munos 2007; section 4.1): 2D + 1 states, 2 actions, trap leaves."""
    if not math.isfinite(scale):
        raise ValueError(f"scale must be finite, got {scale}")
    delta = 0.95
    return Problem(name="binary_tree", env=BinaryTreeEnv(depth, delta), model=build_model(depth, scale),
                   defaults={"delta": delta, "epsilon": full_depth_epsilon(depth, delta), "simulations": 5000,
                             "kappa": 1.0, "batch": 1, "root_action": "efe", "greedy": True},
                   max_steps=depth + 1)
