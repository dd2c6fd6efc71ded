"""The perceive → plan → act loop against an environment (Algorithm 1's outer loop).

Each epoch: plan from the current belief, act in the environment, then update the belief with the real
observation (eq. 5, first line) and plan again from a new root.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import torch

from .efe import is_terminal, perceive
from .model import Belief, GenerativeModel, ModelError
from .types import Environment, Planner

__all__ = ["EpisodeRecord", "run_episode", "check_initial_belief"]


@dataclass
class EpisodeRecord:
    """One episode: what the agent did, saw and what it cost (the JSONL record of the runner).

    observations: one entry per observation, the first from ``env.reset`` and then one after every action
    (``steps + 1`` entries): each a list with one outcome index per modality of the agent's model, ``None``
    where a modality was not observed. reused_nodes: per decision, the tree nodes kept from the last decision,
    where the planner reports them (the sophisticated search with ``reuse``; absent from the record else).
    """

    seed: int
    actions: list[str] = field(default_factory=list)
    observations: list[list] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    simulations: list[int] = field(default_factory=list)
    evaluations: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    reused_nodes: list[int] = field(default_factory=list)
    done: bool = False
    info: dict = field(default_factory=dict)
    dropped_mass: Optional[float] = None  # sophisticated search: the most outcome mass an edge dropped
    memory_stops: int = 0  # decisions whose search stopped at the tree's memory budget
    exact_belief_from: Optional[int] = None  # pomcp-particles: the step from which it planned on the exact belief
    discount: float = 1.0

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def total_return(self) -> float:
        return float(sum(self.rewards))

    @property
    def discounted_return(self) -> float:
        """``sum_t discount^t r_t`` (the ADR of one execution, section 4.3)."""
        return float(sum(self.discount ** t * r for t, r in enumerate(self.rewards)))

    def to_dict(self) -> dict:
        return {
            "seed": self.seed,
            "steps": self.steps,
            "return": self.total_return,
            "discounted_return": self.discounted_return,
            "simulations": int(sum(self.simulations)),
            "evaluations": int(sum(self.evaluations)),
            "seconds": float(sum(self.seconds)),
            "seconds_per_decision": float(sum(self.seconds) / max(1, self.steps)),
            "max_decision_seconds": float(max(self.seconds, default=0.0)),  # the time budget's worst decision
            "actions": list(self.actions),
            "rewards": list(self.rewards),
            "observations": [list(o) for o in self.observations],
            "done": self.done,
            **({"reused_nodes": list(self.reused_nodes)} if self.reused_nodes else {}),
            **({"dropped_mass": self.dropped_mass} if self.dropped_mass is not None else {}),
            **({"memory_stops": self.memory_stops} if self.memory_stops else {}),
            **({"exact_belief_from": self.exact_belief_from} if self.exact_belief_from is not None else {}),
            **self.info,
        }


def _plain(obs) -> list:
    return [None if o is None else int(o) for o in obs]


def check_initial_belief(model: GenerativeModel, belief: Belief) -> None:
    """Raise :class:`ModelError` when the episode's first belief is already terminal (nothing would be planned).

    The message names each factor whose belief lies entirely on its absorbing states, those states, and
    how to change it (instead of an episode of zero steps).
    """
    if not bool(is_terminal(model, belief)[0]):
        return
    dense = belief.dense(model.sizes)
    parts = []
    for f, mask in enumerate(model.absorbing):
        if mask is None:
            continue
        if float((dense[f][0] * mask.to(dense[f].dtype)).sum()) >= 1 - 1e-9:
            labels = model.factors[f].labels
            states = [labels[s] if labels else str(s) for s in mask.nonzero().flatten().tolist()]
            parts.append(f"factor {model.factors[f].name!r} lies on its absorbing states {states} (states "
                         f"that every action keeps where they are, derived from B, or declared with absorbing=)")
    raise ModelError(
        "the initial belief (D, after the first observation) is already terminal, so the episode would end "
        f"before any plan: {'; '.join(parts)}. Start D off those states, or, if they are not meant to end the "
        "episode, pass GenerativeModel(..., absorbing=[mask or None per factor]) with a False mask for that "
        "factor (from_pymdp takes the same absorbing=; in a .pomdp file, let some action leave those states or declare them: --absorbing-states none or NAMES); a factor whose B is the identity for every action is "
        "never absorbing")


def first_belief(env: Environment, model: GenerativeModel, seed: int) -> tuple[Any, Belief]:
    """Reset ``env`` with ``seed`` and return its first observation and the agent's first belief, eq. (5) at
    t = 1: sigma(ln A.o + ln D); raises :class:`ModelError` when that belief is already terminal."""
    obs = env.reset(int(seed))
    belief = perceive(model, model.initial_belief(), None, obs)
    check_initial_belief(model, belief)
    return obs, belief


def run_episode(env: Environment, model: GenerativeModel, planner: Planner, *, seed: int, max_steps: int,
                on_decision: Optional[Callable[[int, Any, Belief], None]] = None,
                progress: Optional[Callable[[int], None]] = None) -> EpisodeRecord:
    """Run one episode with the environment and the planner both seeded from ``seed``.

    ``on_decision(t, result, belief)`` is called after every plan (the runner logs there).
    ``progress(n)`` is passed to the planner (simulations done), where it takes one.
    """
    gen = torch.Generator().manual_seed(int(seed))
    obs, belief = first_belief(env, model, seed)
    rec = EpisodeRecord(seed=int(seed), discount=float(getattr(env, "discount", 1.0)))
    rec.observations.append(_plain(obs))
    own_belief = bool(getattr(planner, "own_belief", False))  # a planner with a belief of its own (types.Planner)
    if own_belief:
        planner.reset(int(seed), belief)
    for t in range(max_steps):
        if bool(is_terminal(model, belief)[0]):
            break
        t0 = time.perf_counter()
        kw = {"progress": progress} if progress is not None else {}
        res = planner.plan(belief, generator=gen, **kw)
        dt = time.perf_counter() - t0
        if on_decision is not None:
            on_decision(t, res, belief)
        step = env.step(res.action)
        rec.actions.append(model.actions[res.action])
        rec.rewards.append(float(step.reward))
        rec.simulations.append(int(res.stats.get("simulations", 0)))
        rec.evaluations.append(int(res.stats.get("evaluations", 0)))
        if res.stats.get("dropped_mass") is not None:
            rec.dropped_mass = max(rec.dropped_mass or 0.0, float(res.stats["dropped_mass"]))
        if res.stats.get("stopped") is not None:
            rec.memory_stops += 1
        rec.seconds.append(dt)
        if res.stats.get("reused_nodes") is not None:
            rec.reused_nodes.append(int(res.stats["reused_nodes"]))
        rec.observations.append(_plain(step.observation))
        if step.done:
            rec.done = True
            break
        belief = perceive(model, belief, res.action, step.observation)  # eq. (5), t > 1
        if own_belief and planner.observe(res.action, step.observation) == "exact" and rec.exact_belief_from is None:
            rec.exact_belief_from = t + 1  # the planner's own belief starved: it plans from this one from here
    rec.info = dict(env.info())
    return rec
