"""The tutorial's hint bandit (docs/tutorial.md) written as pymdp arrays, read with ``from_pymdp``.

pymdp's layout: ``A[m]`` is ``(outcomes, location, context)``; ``B[f]`` is ``(next, current, control)``;
``C[m]`` log-preferences; ``D[f]`` initial beliefs. The location factor has three control states (the
actions), the context factor one (it is not controlled, and ``B[1]`` is the identity: it never changes).
The environment is the native one (examples/hint_bandit.py): its observations are ``[hint, reward]``,
the modality order used here. Registered as ``hint-bandit-pymdp`` when loaded with --problem-module.
"""
from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from hint_bandit import HintBanditEnv  # noqa: E402  the same generative process as the native encoding

from problems import Problem, register  # noqa: E402
from torchact import GenerativeModel, from_pymdp  # noqa: E402


def pymdp_arrays(hint_accuracy: float = 0.9, win_prob: float = 0.8, utility: float = 2.0):
    """``A, B, C, D`` lists in pymdp's layout (locations start, hint, left, right; contexts left-better,
    right-better; actions go-hint, go-left, go-right)."""
    q, w = hint_accuracy, win_prob
    A_hint = np.zeros((3, 4, 2))                   # none, says-left, says-right
    A_hint[0, [0, 2, 3], :] = 1.0
    A_hint[1:, 1, :] = [[q, 1 - q], [1 - q, q]]    # at the hint: says the better arm with probability q
    A_reward = np.zeros((3, 4, 2))                 # none, win, loss
    A_reward[0, :2, :] = 1.0
    A_reward[1:, 2, :] = [[w, 1 - w], [1 - w, w]]  # left arm: wins with w when the left is better
    A_reward[1:, 3, :] = [[1 - w, w], [w, 1 - w]]  # right arm
    B_loc = np.zeros((4, 4, 3))
    for u, dest in enumerate((1, 2, 3)):
        B_loc[dest, [0, 1], u] = 1.0               # from start or hint: go where the action says
        B_loc[[2, 3], [2, 3], u] = 1.0             # an arm is never left
    B_ctx = np.eye(2)[:, :, None]                  # uncontrolled and static
    C = [np.zeros(3), np.array([0.0, utility, -utility])]
    D = [np.array([1.0, 0, 0, 0]), np.array([0.5, 0.5])]
    return [A_hint, A_reward], [B_loc, B_ctx], C, D


def build_model(hint_accuracy: float = 0.9, win_prob: float = 0.8, utility: float = 2.0) -> GenerativeModel:
    A, B, C, D = pymdp_arrays(hint_accuracy, win_prob, utility)
    return from_pymdp(
        A, B, C, D, A_dependencies=[[0, 1], [0, 1]], B_dependencies=[[0], [1]],
        factor_names=["location", "context"], modality_names=["hint", "reward"],
        control_names=[["go-hint", "go-left", "go-right"], ["none"]], name="hint-bandit-pymdp")


@register("hint-bandit-pymdp")
def make_hint_bandit_pymdp() -> Problem:
    """The hint bandit from pymdp arrays (docs/tutorial.md)."""
    return Problem(name="hint-bandit-pymdp", env=HintBanditEnv(), model=build_model(),
                   defaults={"delta": 0.9, "epsilon": 0.8, "simulations": 50, "search": "sophisticated"},
                   max_steps=4)
