"""A single-file problem plugin: copy this file, rename the problem, fill in the model and the environment.

    python -m torchact.run my-problem --problem-module examples/problem_template.py --help
    python -m torchact.run my-problem --problem-module examples/problem_template.py --episodes 20 --out r.jsonl
    python -m torchact.explain my-problem --problem-module examples/problem_template.py

(or install it and declare an entry point, docs/tutorial.md "Plugins"). The example inside: a lamp is on or
off (hidden, never changes); ``look`` sees it with probability ``accuracy``, ``wait`` sees nothing; the agent
prefers to see the lamp on.
"""
from __future__ import annotations

import numpy as np

from problems import Option, Problem, register
from torchact import Factor, GenerativeModel, Modality, StepResult, Transition
from torchact.reward import RewardModel

STATES = ("on", "off")
ACTIONS = ("look", "wait")
OUTCOMES = ("nothing", "see-on", "see-off")


def likelihood(accuracy: float) -> np.ndarray:
    """``A[o, s] = P(outcome o | state s, look)``; ``wait`` always gives ``nothing`` (so A depends on the action)."""
    A = np.zeros((2, 3, 2))                                  # [actions, outcomes, states]
    A[0, 1:, :] = [[accuracy, 1 - accuracy], [1 - accuracy, accuracy]]
    A[1, 0, :] = 1.0
    return A


def build_model(accuracy: float = 0.8) -> GenerativeModel:
    return GenerativeModel(
        factors=[Factor("lamp", 2, list(STATES))],
        actions=list(ACTIONS),
        transitions=[Transition(0, np.stack([np.eye(2)] * 2))],   # B[u][s', s]: the lamp never changes
        modalities=[Modality("sight", 3, likelihood(accuracy), C=[0.0, 1.0, 0.0], labels=list(OUTCOMES))],
        D=[[0.5, 0.5]], name="my-problem")


class LampEnv:
    """The environment protocol: ``discount``, ``reset(seed) -> observation``, ``step(action) -> StepResult``,
    ``info() -> dict``. An observation is a list with one outcome index per modality of the model."""

    discount = 0.9

    def __init__(self, accuracy: float = 0.8):
        self.A = likelihood(accuracy)
        self.rng, self.state = np.random.default_rng(0), 0

    def reset(self, seed: int) -> list:
        self.rng = np.random.default_rng(seed)               # everything random comes from the seed
        self.state = int(self.rng.integers(2))
        return [0]                                           # the first observation: nothing seen yet

    def step(self, action: int) -> StepResult:
        o = int(self.rng.choice(3, p=self.A[int(action), :, self.state]))
        return StepResult([o], float(o == 1), False)         # observation, reward, done

    def info(self) -> dict:
        return {"lamp": STATES[self.state]}                  # recorded with every episode


@register("my-problem", options=(Option("accuracy", float, 0.8, "probability that look sees the lamp right"),))
def make_my_problem(accuracy: float = 0.8) -> Problem:
    """A lamp that is on or off; look at it (template for your own problem)."""
    if not 0.5 <= accuracy <= 1:
        raise ValueError(f"accuracy must be in [0.5, 1], got {accuracy}")
    return Problem(name="my-problem", env=LampEnv(accuracy), model=build_model(accuracy),
                   defaults={"delta": 0.9, "simulations": 20}, max_steps=3,
                   reward=RewardModel(None, [[0.0, 1.0, 0.0]], "my-problem: 1 for seeing the lamp on"))  # = step's
