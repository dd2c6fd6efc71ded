"""The tutorial's second problem (docs/tutorial.md): a key and a door at the ends of a 5-cell corridor.

A single-file problem plugin, like ``examples/hint_bandit.py``: ``python -m torchact.run key-door
--problem-module examples/key_door.py``. The agent starts in cell 0; the key lies in cell 1 or cell 3 (even
odds); the door is at cell 4 and opens only for an agent that holds the key; through it, the episode ends.

Hidden state, three factors:
    position: ``c0`` .. ``c4``, ``out`` (through the door: absorbing);
    key:      ``key-in-c1``, ``key-in-c3`` (where the key lies; it never moves: a static factor);
    holding:  ``empty``, ``key`` (whether the agent holds the key).
Actions: ``left``, ``right`` (one cell, walls at both ends), ``pick-up`` (takes the key when it is in this
cell), ``open`` (at c4 with the key: out; otherwise nothing happens).
The transitions couple the factors: ``holding``'s next state depends on ``position``, ``key`` and
``holding``; ``position``'s on ``position`` and ``holding`` (the door).
Observations, three modalities:
    where:   the position (exact);
    glimpse: ``none`` away from c1 and c3; there ``glint`` with probability ``accuracy`` (0.8) when the key
             lies in this cell (and is not held), with ``1 - accuracy`` when it does not; else ``dark``;
    hand:    ``empty`` / ``key`` (exact).
Preferences: ``C[where] = utility`` (4 nats) for ``out``, 0 elsewhere; ``C[hand] = key_utility`` (2 nats) for
holding the key (a sub-goal: without it a search of ~1,000 simulations from c0 sees no preference at all,
the door being 6 steps away and the tree 4-ary).
Environment reward: +1 on going through the door; discount 0.95.

Why it is the tutorial's example: with one marginal per factor (``--belief mean-field``), a failed pick-up
(the hand stays empty) says nothing about the key's factor, since ``hand`` reads only ``holding``: the
agent keeps believing the key is here and picks up again. The exact joint belief (``--belief joint``, the
default for its 24 joint states) knows that "the key was here" and "the hand is empty after pick-up" cannot
both be true, so P(key here) drops to 0 and the agent walks on to cell 3.
"""
from __future__ import annotations

import numpy as np

from problems import Option, Problem, register
from torchact import Factor, GenerativeModel, Modality, StepResult, Transition
from torchact.reward import RewardModel

POSITIONS = ("c0", "c1", "c2", "c3", "c4", "out")
KEYS = ("key-in-c1", "key-in-c3")
HOLDING = ("empty", "key")
ACTIONS = ("left", "right", "pick-up", "open")
GLIMPSES = ("none", "glint", "dark")
LEFT, RIGHT, PICK, OPEN = range(4)
OUT, DOOR = 5, 4
KEY_CELL = (1, 3)


def next_position(pos: int, holding: int, action: int) -> int:
    """Where ``action`` leads (out is absorbing; the door opens only with the key)."""
    if pos == OUT:
        return OUT
    if action == LEFT:
        return max(pos - 1, 0)
    if action == RIGHT:
        return min(pos + 1, DOOR)
    if action == OPEN and pos == DOOR and holding == 1:
        return OUT
    return pos


def next_holding(pos: int, key: int, holding: int, action: int) -> int:
    """Whether the agent holds the key after ``action`` (pick-up takes it in the key's cell)."""
    return 1 if holding == 1 or (action == PICK and pos == KEY_CELL[key]) else 0


def glimpse_probs(pos: int, key: int, holding: int, accuracy: float) -> np.ndarray:
    """``P(glimpse | position, key, holding)`` over ``GLIMPSES``."""
    p = np.zeros(3)
    if pos not in KEY_CELL:
        p[0] = 1.0
    else:
        here = KEY_CELL[key] == pos and holding == 0
        p[1] = accuracy if here else 1 - accuracy
        p[2] = 1 - p[1]
    return p


def build_model(accuracy: float = 0.8, utility: float = 4.0, key_utility: float = 2.0) -> GenerativeModel:
    """The agent's model: three factors, three modalities, transitions coupled across factors."""
    U = len(ACTIONS)
    B_pos = np.zeros((U, 6, 6, 2))               # [u, next position, position, holding]
    B_key = np.eye(2)                            # static
    B_hold = np.zeros((U, 2, 6, 2, 2))           # [u, next holding, position, key, holding]
    A_glimpse = np.zeros((3, 6, 2, 2))           # [glimpse, position, key, holding]
    for u in range(U):
        for s in range(6):
            for h in range(2):
                B_pos[u, next_position(s, h, u), s, h] = 1.0
                for k in range(2):
                    B_hold[u, next_holding(s, k, h, u), s, k, h] = 1.0
    for s in range(6):
        for k in range(2):
            for h in range(2):
                A_glimpse[:, s, k, h] = glimpse_probs(s, k, h, accuracy)
    C_where = [0.0] * 5 + [utility]
    return GenerativeModel(
        factors=[Factor("position", 6, list(POSITIONS)), Factor("key", 2, list(KEYS)),
                 Factor("holding", 2, list(HOLDING))],
        actions=list(ACTIONS),
        transitions=[Transition(0, B_pos, parents=(0, 2)), Transition(1, B_key),
                     Transition(2, B_hold, parents=(0, 1, 2))],
        modalities=[Modality("where", 6, np.eye(6), (0,), C=C_where, labels=list(POSITIONS)),
                    Modality("glimpse", 3, A_glimpse, (0, 1, 2), labels=list(GLIMPSES)),
                    Modality("hand", 2, np.eye(2), (2,), C=[0.0, key_utility], labels=list(HOLDING))],
        D=[np.eye(6)[0], [0.5, 0.5], [1.0, 0.0]],
        absorbing=[np.arange(6) == OUT, None, None],
        name="key-door")


class KeyDoorEnv:
    """The generative process: ``reset(seed)`` places the key, ``step(action)`` moves, picks up, opens."""

    discount = 0.95

    def __init__(self, accuracy: float = 0.8):
        self.accuracy = accuracy
        self.rng = np.random.default_rng(0)
        self.pos, self.key, self.holding = 0, 0, 0

    def _observe(self) -> list[int]:
        g = int(self.rng.choice(3, p=glimpse_probs(self.pos, self.key, self.holding, self.accuracy)))
        return [self.pos, g, self.holding]

    def reset(self, seed: int) -> list[int]:
        self.rng = np.random.default_rng(seed)
        self.key = int(self.rng.integers(2))
        self.pos, self.holding = 0, 0
        return self._observe()

    def step(self, action: int) -> StepResult:
        if not 0 <= int(action) < len(ACTIONS):
            raise ValueError(f"key-door action must be in [0, {len(ACTIONS)}), got {action}")
        a = int(action)
        self.pos, self.holding = (next_position(self.pos, self.holding, a),
                                  next_holding(self.pos, self.key, self.holding, a))
        done = self.pos == OUT
        return StepResult(self._observe(), 1.0 if done else 0.0, done, {"position": POSITIONS[self.pos]})

    def info(self) -> dict:
        return {"key": KEYS[self.key], "out": self.pos == OUT}


@register("key-door", options=(
    Option("accuracy", float, 0.8, "probability that the glimpse in c1/c3 tells correctly whether the key is there"),
    Option("utility", float, 4.0, "preference for being through the door (C[where][out]), nats"),
    Option("key_utility", float, 2.0, "preference for holding the key (C[hand][key]), nats"),
))
def make_key_door(accuracy: float = 0.8, utility: float = 4.0, key_utility: float = 2.0) -> Problem:
    """A 5-cell corridor, the key in c1 or c3, a door at c4 that opens only with the key (docs/tutorial.md)."""
    if not 0.5 <= accuracy <= 1:
        raise ValueError(f"accuracy must be in [0.5, 1], got {accuracy}")
    return Problem(name="key-door", env=KeyDoorEnv(accuracy), model=build_model(accuracy, utility, key_utility),
                   defaults={"search": "sophisticated", "simulations": 1000, "delta": 0.9, "epsilon": 0.3, "greedy": True},
                   max_steps=20,
                   reward=RewardModel(None, [[0.0] * 5 + [1.0], None, None], "key-door: +1 through the door"))
