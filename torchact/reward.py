"""The environment's reward as a typed object: what a problem gives through its reward hook
(``Problem.reward``, problems/__init__.py) and what reward-driven planners (POMCP) read.

``r(s, a, o) = sa[a][flat(s)] + sum_m obs[m][o_m]``, either part may be absent:

* ``sa``: ``[U][S]`` (a nested list, or anything ``numpy.asarray`` reads as a ``[U, S]`` array): the reward of
  taking action ``a`` in joint state ``s`` (C order over the model's factors), e.g. RockSample's
  ``R(s, a)`` or a ``.pomdp`` file's ``E[R | s, a]``; or ``None``.
* ``obs``: one entry per modality of the model, in model order: a list ``[O_m]`` of rewards of outcome
  ``o_m`` (e.g. the T-maze's +1 / -1), or ``None`` for a modality without one.

Every number must be finite. :meth:`RewardModel.check` holds the shapes against a model.
The core never imports ``problems``: a problem hands this object over, it is not looked up by name.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Optional, Union

import numpy as np

__all__ = ["RewardModel", "RewardError", "RewardHook", "resolve_reward"]


class RewardError(ValueError):
    """A reward whose shape does not fit its model, or with a non-finite value."""


@dataclass
class RewardModel:
    """``r(s, a, o) = sa[a][flat(s)] + sum_m obs[m][o_m]`` (see the module docstring for the shapes).

    sa: ``[U][S_joint]`` reward of taking ``a`` in the joint state (C order over the factors), or None.
    obs: per modality (in model order) a list ``[O_m]`` of outcome rewards, or None.
    source: what the reward is, for records and docs.
    """

    sa: Optional[list]
    obs: list
    source: str

    def __post_init__(self):
        if self.sa is not None:
            a = np.asarray(self.sa, dtype=float)
            if a.ndim != 2:
                raise RewardError(f"reward {self.source!r}: sa must be [U, S] (actions x joint states), got shape "
                                  f"{a.shape}")
            if not np.isfinite(a).all():
                raise RewardError(f"reward {self.source!r}: sa has non-finite values")
        if not isinstance(self.obs, (list, tuple)):
            raise RewardError(f"reward {self.source!r}: obs must be a list with one entry (a list or None) per "
                              f"modality, got {type(self.obs).__name__}")
        for m, o in enumerate(self.obs):
            if o is not None and not all(math.isfinite(float(x)) for x in o):
                raise RewardError(f"reward {self.source!r}: obs[{m}] has non-finite values")

    def check(self, model: Any) -> "RewardModel":
        """Raise :class:`RewardError` unless the shapes fit ``model`` (a GenerativeModel); returns self."""
        U, S, mods = model.num_actions, model.num_states, model.modalities
        if self.sa is not None:
            shape = np.shape(self.sa)
            if tuple(shape) != (U, S):
                raise RewardError(f"reward {self.source!r}: sa has shape {tuple(shape)}, the model needs [U, S] = "
                                  f"[{U}, {S}]")
        if len(self.obs) != len(mods):
            raise RewardError(f"reward {self.source!r}: obs has {len(self.obs)} entries, the model has "
                              f"{len(mods)} modalities")
        for o, mod in zip(self.obs, mods):
            if o is not None and len(o) != mod.size:
                raise RewardError(f"reward {self.source!r}: obs for modality {mod.name!r} has {len(o)} entries, "
                                  f"the modality has {mod.size} outcomes")
        return self

    def bounds(self) -> tuple[float, float]:
        """``(R_lo, R_hi)``: the smallest and largest one-step reward."""
        lo = hi = 0.0
        if self.sa is not None:
            a = np.asarray(self.sa)
            lo, hi = float(a.min()), float(a.max())
        for o in self.obs:
            if o is not None:
                lo, hi = lo + min(o), hi + max(o)
        return lo, hi


#: a problem's reward hook: the reward itself, or a function of nothing that builds it when a planner asks
#: (RockSample's ``[U, S]`` table is large on big grids, so it is built only then)
RewardHook = Union[RewardModel, Callable[[], RewardModel]]


def resolve_reward(hook: Optional[RewardHook], model: Any) -> Optional[RewardModel]:
    """The :class:`RewardModel` a hook gives (None for no hook), checked against ``model``."""
    if hook is None:
        return None
    reward = hook if isinstance(hook, RewardModel) else hook()
    if not isinstance(reward, RewardModel):
        raise RewardError(f"a problem's reward hook must give a torchact.reward.RewardModel, got "
                          f"{type(reward).__name__}")
    return reward.check(model)
