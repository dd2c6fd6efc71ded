"""Key and door: a plugin problem with three factors, where one factor's transition depends on the others.

    python -m torchact.run key-door --problem-module examples/key_door.py --episodes 4
    python -m torchact.run key-door --problem-module examples/key_door.py --planner pomcp --sims 1000

A corridor of 5 cells (0 to 4); the agent starts in cell 0. A key lies in cell 1 or cell 3 (the agent
does not know which: the ``key`` factor, which never changes). ``pick-up`` in the key's cell puts it in
the agent's hand (the ``holding`` factor's transition depends on the cell and on the key); the agent sees
its cell and whether it holds the key, never the key itself. The door at the east end of cell 4 opens
only with the key: ``open`` there while holding it leads ``out`` (absorbing: the episode ends), which
pays +1 (discount 0.95); the agent prefers being out by 3 nats.

A good plan is *right, pick-up; if the hand is empty, right, right, pick-up; then to cell 4 and open*:
6 steps when the key is in cell 1 (right, pick-up, right, right, right, open), 7 when it is in cell 3
(right, pick-up, right, right, pick-up, right, open).
"""
from __future__ import annotations

import numpy as np

from problems import Option, Problem, register
from torchact import Factor, GenerativeModel, Modality, StepResult, Transition
from torchact.reward import RewardModel

CELLS = ("c0", "c1", "c2", "c3", "c4", "out")
OUT = 5
KEYS = ("at-1", "at-3")
KEY_CELL = (1, 3)
HOLDING = ("no", "yes")
ACTIONS = ("left", "right", "pick-up", "open")
LEFT, RIGHT, PICK_UP, OPEN = range(4)


def next_cell(cell: int, holding: int, action: int) -> int:
    """The cell after ``action``: moves stay in the corridor; ``open`` in cell 4 with the key leads out."""
    if cell == OUT:
        return OUT
    if action == LEFT:
        return max(cell - 1, 0)
    if action == RIGHT:
        return min(cell + 1, 4)
    if action == OPEN and cell == 4 and holding:
        return OUT
    return cell


def next_holding(holding: int, cell: int, key: int, action: int) -> int:
    """Whether the agent holds the key after ``action``: ``pick-up`` in the key's cell takes it."""
    return int(holding or (action == PICK_UP and cell == KEY_CELL[key]))


def build_model(utility: float = 3.0) -> GenerativeModel:
    """The agent's model: three factors (cell, key, holding), two observed modalities (cell, hand)."""
    U, C, K, H = len(ACTIONS), len(CELLS), len(KEYS), len(HOLDING)
    B_cell = np.zeros((U, C, C, H))                  # [actions, next cell, cell, holding]
    B_hold = np.zeros((U, H, H, C, K))               # [actions, next holding, holding, cell, key]
    for u in range(U):
        for c in range(C):
            for h in range(H):
                B_cell[u, next_cell(c, h, u), c, h] = 1.0
                for k in range(K):
                    B_hold[u, next_holding(h, c, k, u), h, c, k] = 1.0
    return GenerativeModel(
        factors=[Factor("cell", C, list(CELLS)), Factor("key", K, list(KEYS)), Factor("holding", H, list(HOLDING))],
        actions=list(ACTIONS),
        transitions=[Transition(0, B_cell, parents=(0, 2)), Transition(1, np.eye(K)),
                     Transition(2, B_hold, parents=(2, 0, 1))],
        modalities=[Modality("where", C, np.eye(C), parents=(0,), C=[0.0] * OUT + [utility], labels=list(CELLS)),
                    Modality("hand", H, np.eye(H), parents=(2,), labels=list(HOLDING))],
        D=[np.eye(C)[0], [0.5, 0.5], [1.0, 0.0]],
        absorbing=[np.arange(C) == OUT, None, None],
        name="key-door")


class KeyDoorEnv:
    """The corridor (environment protocol, docs/tutorial.md): observations ``[cell, holding]``."""

    discount = 0.95

    def __init__(self):
        self.rng = np.random.default_rng(0)
        self.cell, self.key, self.holding = 0, 0, 0

    def reset(self, seed: int) -> list:
        self.rng = np.random.default_rng(seed)
        self.cell, self.key, self.holding = 0, int(self.rng.integers(2)), 0
        return [self.cell, self.holding]

    def step(self, action: int) -> StepResult:
        a = int(action)
        cell = next_cell(self.cell, self.holding, a)
        self.holding = next_holding(self.holding, self.cell, self.key, a)
        self.cell = cell
        out = cell == OUT
        return StepResult([self.cell, self.holding], 1.0 if out else 0.0, out)

    def info(self) -> dict:
        return {"key": KEYS[self.key], "out": self.cell == OUT}


@register("key-door", options=(Option("utility", float, 3.0, "preference for being out, in nats (C)"),))
def make_key_door(utility: float = 3.0) -> Problem:
    """A 5-cell corridor, a key in cell 1 or 3, a door that opens only with the key."""
    return Problem(name="key-door", env=KeyDoorEnv(), model=build_model(utility),
                   defaults={"search": "sophisticated", "delta": 0.9, "epsilon": 0.4, "simulations": 2000},
                   max_steps=30,
                   reward=RewardModel(None, [[0.0] * OUT + [1.0], None], "key-door: +1 through the door"))  # = step's
