"""The T-maze (the paper's Tiger problem recast for active inference, section 4.4; Friston et al. 2015).

States (8): 4 locations x 2 contexts, index ``2 * location + context``, in the order of Fig. 9's caption:
locations ``centre, left arm, right arm, cue arm`` (cue = the lower arm); contexts ``0 = reward at the
right``, ``1 = reward at the left`` (so state 7 is "cue arm, reward right" and states 5 / 3 are the right /
left arm in that context, as the paper's text and Fig. 9 say).

Actions (4): go to ``centre``, ``left``, ``right``, ``cue``; moves are deterministic, the context never
changes, and both upper arms are absorbing (the episode ends there).

Outcomes: one modality of 16 = 4 positions x {reward, penalty, cue-left, cue-right}, index
``4 * position + kind``. At the centre the cue is ambiguous (cue-left or cue-right with p = 0.5 whatever
the context); at the cue arm it names the context (cue-right when the reward is at the right); the
rewarded arm gives reward with p = ``reward_prob`` (0.9) and penalty otherwise, the other arm the reverse.

Preferences: ``C = softmax(utility)`` over the 16 outcomes with utility 2 for reward, -2 for penalty and 0
else (``ln C = log_softmax``). Initial belief: the centre, 50/50 context. Discount ``delta = 0.9``.

Environment reward: +1 for a reward outcome, -1 for a penalty, 0 otherwise; discount 0.9.
"""
from __future__ import annotations

import numpy as np

from torchact.model import Factor, GenerativeModel, Modality, Transition
from torchact.reward import RewardModel
from torchact.types import StepResult

from . import Option, Problem, register

LOCATIONS = ("centre", "left", "right", "cue")
CONTEXTS = ("right", "left")  # where the reward is
KINDS = ("reward", "penalty", "cue-left", "cue-right")
CENTRE, LEFT, RIGHT, CUE = range(4)
REWARD, PENALTY, CUE_LEFT, CUE_RIGHT = range(4)


def state(location: int, context: int) -> int:
    return 2 * location + context


def outcome_probs(location: int, context: int, reward_prob: float) -> np.ndarray:
    """``P(kind | location, context)`` over the 4 outcome kinds at ``location``."""
    p = np.zeros(4)
    rewarded = RIGHT if context == 0 else LEFT
    if location == CENTRE:
        p[CUE_LEFT] = p[CUE_RIGHT] = 0.5
    elif location == CUE:
        p[CUE_RIGHT if context == 0 else CUE_LEFT] = 1.0
    else:
        good = location == rewarded
        p[REWARD] = reward_prob if good else 1 - reward_prob
        p[PENALTY] = 1 - p[REWARD]
    return p


def build_model(reward_prob: float = 0.9, utility: float = 2.0) -> GenerativeModel:
    """The agent's generative model (exactly the generative process: A, B, C, D of section 4.4)."""
    S, O, U = 8, 16, 4
    A = np.zeros((O, S))
    for loc in range(4):
        for ctx in range(2):
            A[4 * loc: 4 * loc + 4, state(loc, ctx)] = outcome_probs(loc, ctx, reward_prob)
    B = np.zeros((U, S, S))
    for u in range(U):
        for loc in range(4):
            for ctx in range(2):
                dest = loc if loc in (LEFT, RIGHT) else u  # upper arms are absorbing
                B[u, state(dest, ctx), state(loc, ctx)] = 1.0
    util = np.zeros(O)
    for loc in range(4):
        util[4 * loc + REWARD] = utility
        util[4 * loc + PENALTY] = -utility
    D = np.zeros(S)
    D[state(CENTRE, 0)] = D[state(CENTRE, 1)] = 0.5
    labels = [f"{LOCATIONS[s // 2]}/{CONTEXTS[s % 2]}" for s in range(S)]
    olabels = [f"{LOCATIONS[o // 4]}:{KINDS[o % 4]}" for o in range(O)]
    return GenerativeModel(
        factors=[Factor("state", S, labels)], actions=[f"go-{l}" for l in LOCATIONS],
        transitions=[Transition(0, B)], modalities=[Modality("outcome", O, A, (0,), C=util, labels=olabels)],
        D=[D], name="tmaze")


class TMazeEnv:
    """The generative process. ``context``: ``"random"`` (drawn from the seed), ``"right"`` or ``"left"``."""

    discount = 0.9

    def __init__(self, reward_prob: float = 0.9, context: str = "random"):
        if context not in ("random", "right", "left"):
            raise ValueError(f"context must be 'random', 'right' or 'left', got {context!r}")
        self.reward_prob = reward_prob
        self.context_mode = context
        self.rng = np.random.default_rng(0)
        self.location, self.context = CENTRE, 0

    def _observe(self) -> list[int]:
        p = outcome_probs(self.location, self.context, self.reward_prob)
        kind = int(self.rng.choice(4, p=p))
        return [4 * self.location + kind]

    def reset(self, seed: int) -> list[int]:
        self.rng = np.random.default_rng(seed)
        if self.context_mode == "random":
            self.context = int(self.rng.integers(2))
        else:
            self.context = CONTEXTS.index(self.context_mode)
        self.location = CENTRE
        return self._observe()

    def step(self, action: int) -> StepResult:
        if not 0 <= action < 4:
            raise ValueError(f"T-maze action must be in [0, 4), got {action}")
        if self.location not in (LEFT, RIGHT):
            self.location = action
        obs = self._observe()
        kind = obs[0] % 4
        reward = 1.0 if kind == REWARD else (-1.0 if kind == PENALTY else 0.0)
        return StepResult(obs, reward, self.location in (LEFT, RIGHT), {"location": LOCATIONS[self.location]})

    def info(self) -> dict:
        return {"context": CONTEXTS[self.context]}


@register("tmaze", options=(
    Option("reward_prob", float, 0.9, "probability of reward in the rewarded arm"),
    Option("context", str, "random", "true reward side", ("random", "right", "left")),
    Option("utility", float, 2.0, "utility of reward (and minus that of penalty) in C"),
))
def make_tmaze(reward_prob: float = 0.9, context: str = "random", utility: float = 2.0) -> Problem:
    """T-maze / Tiger of section 4.4: 8 states, 4 actions, 16 outcomes; go to the cue, then the rewarded arm."""
    if not 0.5 <= reward_prob <= 1:
        raise ValueError(f"reward_prob must be in [0.5, 1], got {reward_prob}")
    return Problem(name="tmaze", env=TMazeEnv(reward_prob, context), model=build_model(reward_prob, utility),
                   defaults={"delta": 0.9, "simulations": 16, "root_action": "efe", "search": "sophisticated"},
                   max_steps=4, reward=environment_reward())


def environment_reward() -> RewardModel:
    """The environment's reward on the outcomes: +1 for a reward outcome, -1 for a penalty, 0 otherwise."""
    r = [1.0 if o % len(KINDS) == REWARD else -1.0 if o % len(KINDS) == PENALTY else 0.0
         for o in range(len(LOCATIONS) * len(KINDS))]
    return RewardModel(None, [r], "tmaze: +1 reward outcome, -1 penalty outcome")
