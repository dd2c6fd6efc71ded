"""The tutorial's problem (docs/tutorial.md), native encoding: a two-armed bandit with a hidden better arm
and a hint that names the better arm with probability 0.9.

This file is also a single-file problem plugin: ``python -m torchact.run hint-bandit --problem-module
examples/hint_bandit.py --help`` lists its options, and the same runs work as for a built-in problem.

Hidden state, two factors:
    location: ``start``, ``hint``, ``left``, ``right`` (the agent's position; the two arms are absorbing:
              pulling an arm ends the episode);
    context:  ``left-better``, ``right-better`` (which arm pays more; it never changes: a *static* factor).
Actions: ``go-hint``, ``go-left``, ``go-right`` (deterministic moves; from an arm nothing moves).
Observations, two modalities (one outcome index each, every step):
    hint:   ``none``, ``says-left``, ``says-right``; at the hint location it names the better arm with
            probability ``hint_accuracy`` (0.9), elsewhere it is ``none``;
    reward: ``none``, ``win``, ``loss``; at the better arm ``win`` with probability ``win_prob`` (0.8), at the
            other arm with ``1 - win_prob``, elsewhere ``none``.
Preferences: ``C[reward] = (0, utility, -utility)`` (nats; win +2, loss -2); no preference over hints.
Environment reward: +1 for a win, -1 for a loss, 0 otherwise; discount 0.9.
"""
from __future__ import annotations

import numpy as np

from problems import Option, Problem, register
from torchact import Factor, GenerativeModel, Modality, StepResult, Transition
from torchact.reward import RewardModel

LOCATIONS = ("start", "hint", "left", "right")
CONTEXTS = ("left-better", "right-better")
ACTIONS = ("go-hint", "go-left", "go-right")
HINTS = ("none", "says-left", "says-right")
REWARDS = ("none", "win", "loss")
START, HINT, LEFT, RIGHT = range(4)


def hint_probs(location: int, context: int, hint_accuracy: float) -> np.ndarray:
    """``P(hint | location, context)`` over ``HINTS``."""
    p = np.zeros(3)
    if location == HINT:
        p[1 + context] = hint_accuracy          # says-left in left-better, says-right in right-better
        p[2 - context] = 1 - hint_accuracy
    else:
        p[0] = 1.0
    return p


def reward_probs(location: int, context: int, win_prob: float) -> np.ndarray:
    """``P(reward | location, context)`` over ``REWARDS``."""
    p = np.zeros(3)
    if location in (LEFT, RIGHT):
        better = LEFT if context == 0 else RIGHT
        p[1] = win_prob if location == better else 1 - win_prob
        p[2] = 1 - p[1]
    else:
        p[0] = 1.0
    return p


def next_location(location: int, action: int) -> int:
    """Where ``action`` leads from ``location`` (the arms are absorbing)."""
    return location if location in (LEFT, RIGHT) else (HINT, LEFT, RIGHT)[action]


def build_model(hint_accuracy: float = 0.9, win_prob: float = 0.8, utility: float = 2.0) -> GenerativeModel:
    """The agent's generative model: A, B, C, D for two factors and two modalities."""
    B_loc = np.zeros((3, 4, 4))                       # B[u][s', s] = P(s' | s, u): [actions, next, current]
    for u in range(3):
        for s in range(4):
            B_loc[u, next_location(s, u), s] = 1.0
    B_ctx = np.eye(2)                                 # [next, current], the same for every action: static
    A_hint = np.zeros((3, 4, 2))                      # [outcomes, location, context]
    A_reward = np.zeros((3, 4, 2))
    for s in range(4):
        for c in range(2):
            A_hint[:, s, c] = hint_probs(s, c, hint_accuracy)
            A_reward[:, s, c] = reward_probs(s, c, win_prob)
    return GenerativeModel(
        factors=[Factor("location", 4, list(LOCATIONS)), Factor("context", 2, list(CONTEXTS))],
        actions=list(ACTIONS),
        transitions=[Transition(0, B_loc), Transition(1, B_ctx)],
        modalities=[Modality("hint", 3, A_hint, parents=(0, 1), labels=list(HINTS)),
                    Modality("reward", 3, A_reward, parents=(0, 1), C=[0.0, utility, -utility],
                             labels=list(REWARDS))],
        D=[[1.0, 0.0, 0.0, 0.0], [0.5, 0.5]],
        name="hint-bandit")


class HintBanditEnv:
    """The generative process: ``reset(seed)`` draws the better arm, ``step(action)`` moves and observes.

    Observations are lists with one outcome index per modality of the agent's model, in the model's
    order (``[hint, reward]``); ``reset`` returns the first one (``[none, none]`` at the start).
    """

    discount = 0.9

    def __init__(self, hint_accuracy: float = 0.9, win_prob: float = 0.8):
        self.hint_accuracy, self.win_prob = hint_accuracy, win_prob
        self.rng = np.random.default_rng(0)
        self.location, self.context = START, 0

    def _observe(self) -> list[int]:
        h = int(self.rng.choice(3, p=hint_probs(self.location, self.context, self.hint_accuracy)))
        r = int(self.rng.choice(3, p=reward_probs(self.location, self.context, self.win_prob)))
        return [h, r]

    def reset(self, seed: int) -> list[int]:
        self.rng = np.random.default_rng(seed)
        self.context = int(self.rng.integers(2))
        self.location = START
        return self._observe()

    def step(self, action: int) -> StepResult:
        if not 0 <= int(action) < 3:
            raise ValueError(f"hint-bandit action must be in [0, 3), got {action}")
        self.location = next_location(self.location, int(action))
        obs = self._observe()
        reward = {1: 1.0, 2: -1.0}.get(obs[1], 0.0)
        return StepResult(obs, reward, self.location in (LEFT, RIGHT), {"location": LOCATIONS[self.location]})

    def info(self) -> dict:
        return {"context": CONTEXTS[self.context]}


@register("hint-bandit", options=(
    Option("hint_accuracy", float, 0.9, "probability that the hint names the better arm"),
    Option("win_prob", float, 0.8, "probability of a win at the better arm (1 - it at the other)"),
    Option("utility", float, 2.0, "preference for a win (and minus that for a loss) in C, nats"),
))
def make_hint_bandit(hint_accuracy: float = 0.9, win_prob: float = 0.8, utility: float = 2.0) -> Problem:
    """Two-armed bandit with a hidden better arm and a 0.9-accurate hint (docs/tutorial.md)."""
    for name, v in (("hint_accuracy", hint_accuracy), ("win_prob", win_prob)):
        if not 0.5 <= v <= 1:
            raise ValueError(f"{name} must be in [0.5, 1], got {v}")
    return Problem(name="hint-bandit", env=HintBanditEnv(hint_accuracy, win_prob),
                   model=build_model(hint_accuracy, win_prob, utility),
                   defaults={"delta": 0.9, "epsilon": 0.8, "simulations": 50, "search": "sophisticated"},
                   max_steps=4, reward=RewardModel(None, [None, [0.0, 1.0, -1.0]], "hint-bandit: +1 win, -1 loss"))
