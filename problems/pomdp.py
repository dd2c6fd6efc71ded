"""Any POMDP in Cassandra's ``.pomdp`` format (pomdp-solve's file spec; see docs/pomdp.md).

States, actions and observations are the file's; the environment samples ``s ~ start``,
``s' ~ T(.|s,a)``, ``o ~ O(.|s',a)`` and pays ``R(s,a,s',o)`` (costs negated) with a numpy Generator
seeded in ``reset(seed)``. The format has no terminal states, so episodes end after ``max_steps``
(default 20; ``--max-steps``). The agent's model (:func:`build_model`): B from T,
an action-dependent observation modality from O, and a pre-action ``reward`` modality whose outcomes are
the file's distinct reward values with utilities ``C = reward_scale * value``. The search discount
``delta`` defaults to the file's discount when it lies in (0, 1) (else the library's default).

Default file: ``examples/tiger.pomdp`` (Kaelbling, Littman & Cassandra 1998).

The parser (:func:`torchact.pomdp_file.load_pomdp`, :class:`~torchact.pomdp_file.PomdpSpec`) is in the core;
this module holds what is built from a parsed file: the model (:func:`build_model`) and the environment
(:class:`PomdpEnv`), as every other problem does.
"""
from __future__ import annotations

import math
import os
import warnings
from typing import Optional, Sequence

import numpy as np
import torch

from torchact.model import Factor, GenerativeModel, Modality, Transition
from torchact.pomdp_file import PomdpSpec, load_pomdp
from torchact.reward import RewardModel
from torchact.types import StepResult

from . import Option, Problem, register

__all__ = ["make_pomdp", "build_model", "reward_distribution", "PomdpEnv", "DEFAULT_FILE", "MAX_STEPS"]

#: The bundled Tiger file, used when no ``--file`` is given.
DEFAULT_FILE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", "tiger.pomdp")
#: Episode length cap (the format has no terminal states).
MAX_STEPS = 20


@register("pomdp", options=(
    Option("file", str, None, "a .pomdp file (Cassandra's format); default examples/tiger.pomdp"),
    Option("reward_scale", float, 1.0, "C = reward_scale * reward over the reward modality's outcomes"),
    Option("absorbing_states", str, None, "the states that end an episode, comma-separated names or indices, or "
           "'none' (default: derived from T, the states every action keeps with probability 1; none when T is the "
           "identity for every action)"),
))
def make_pomdp(file: Optional[str] = None, reward_scale: float = 1.0, absorbing_states: Optional[str] = None) -> Problem:
    """Any POMDP from a Cassandra .pomdp file (--file FILE, or --pomdp FILE as a shorthand)."""
    path = file or DEFAULT_FILE
    spec = load_pomdp(path)
    absorbing = None
    if absorbing_states is not None:
        absorbing = [] if absorbing_states.strip().lower() == "none" else \
            [x.strip() for x in absorbing_states.split(",") if x.strip()]
    model = build_model(spec, reward_scale=reward_scale, absorbing=absorbing)
    # Tiger at these defaults: docs/pomdp.md §8; greedy (the root's argmin, not a softmax(-gamma q) draw) since the
    # ninth landing: Tiger's exact policy value 11.64 against 10.78, the Cheese maze +1.37 +- 0.06 (100 paired)
    defaults = {"simulations": 100, "search": "sophisticated", "greedy": True}
    if 0 < spec.discount < 1:
        defaults["delta"] = spec.discount
    return Problem(name="pomdp", env=PomdpEnv(spec, info={"file": path, "reward_scale": reward_scale}), model=model, defaults=defaults, max_steps=MAX_STEPS,
                   params={"file": path, "discount": spec.discount}, reward=lambda: expected_reward(spec, model))


def expected_reward(spec: PomdpSpec, model: GenerativeModel) -> RewardModel:
    """The file's reward as ``E[R | s, a] = sum_k P(v_k | s, a) v_k`` from the model's reward modality
    (whose outcomes are the file's distinct reward values, :func:`build_model`)."""
    k = next(i for i, mod in enumerate(model.modalities) if mod.name == "reward")
    tab = model.A[k].table
    vals = torch.as_tensor(reward_distribution(spec)[0], dtype=tab.prob.dtype)  # the file's values
    ex = (tab.prob * vals[tab.index]).sum(-1)                        # [U', S]
    ex = ex.expand(model.num_actions, -1) if ex.shape[0] == 1 else ex
    return RewardModel(ex.tolist(), [None] * len(model.modalities), "pomdp: E[R(s, a, s', o) | s, a] of the file")


# --------------------------------------------------------------------------------------------------
# The generative model
# --------------------------------------------------------------------------------------------------
def reward_distribution(spec: PomdpSpec) -> tuple[np.ndarray, np.ndarray]:
    """The distinct reward values ``v [K]`` (ascending) and ``P(v_k | s, a)`` as COO ``(a, k, s, p)``.

    ``P(v_k | s, a) = sum_{s', o} T(s'|s,a) O(o|s',a) [R(s,a,s',o) = v_k]``: when R does not depend on
    ``o`` (or ``s'``) that axis is not enumerated.
    """
    U, S = spec.num_actions, spec.num_states
    dep_s2, dep_o = spec.reward_depends_on()
    if not dep_s2 and not dep_o:
        a, s = (x.reshape(-1) for x in np.meshgrid(np.arange(U), np.arange(S), indexing="ij"))
        w = np.ones(a.shape[0])
        r = spec.reward(a, s, 0, 0)
    else:
        ta, ts, ts2, tp = spec.T
        if dep_o:
            oa, os2, oo, op = spec.O
            # join T (a, s -> s') with O (a, s' -> o) on (a, s')
            okey = oa * S + os2
            order = np.argsort(okey, kind="stable")
            okey_s, cnt = okey[order], np.bincount(okey, minlength=U * S)
            start = np.concatenate([[0], np.cumsum(cnt)])[:-1]
            tkey = ta * S + ts2
            rep = cnt[tkey]
            a, s, s2 = np.repeat(ta, rep), np.repeat(ts, rep), np.repeat(ts2, rep)
            pt = np.repeat(tp, rep)
            first = np.repeat(start[tkey], rep)
            within = np.arange(rep.sum()) - np.repeat(np.cumsum(rep) - rep, rep)
            j = order[first + within]
            o, w = oo[j], pt * op[j]
        else:
            a, s, s2, o, w = ta, ts, ts2, np.zeros_like(ta), tp
        r = spec.reward(a, s, s2, o)
    values, k = np.unique(r, return_inverse=True)
    key = (a * len(values) + k) * S + s
    uk, inv = np.unique(key, return_inverse=True)
    p = np.bincount(inv, weights=w)
    aa, rest = np.divmod(uk, len(values) * S)
    kk, ss = np.divmod(rest, S)
    return values, (aa, kk, ss, p)


def _coo(shape, idx: Sequence[np.ndarray], val: np.ndarray, dtype) -> torch.Tensor:
    return torch.sparse_coo_tensor(torch.as_tensor(np.stack(idx)), torch.as_tensor(val, dtype=dtype), shape,
                                   check_invariants=True)


def _action_independent(a: np.ndarray, rest: Sequence[np.ndarray], p: np.ndarray, U: int) -> bool:
    """Whether the COO table ``(a, *rest, p)`` is the same for every action."""
    if U == 1:
        return True
    counts = np.bincount(a, minlength=U)
    if not (counts == counts[0]).all():
        return False
    order = np.lexsort(tuple(reversed(rest)) + (a,))
    cols = [x[order].reshape(U, -1) for x in (*rest, p)] if len(a) else []
    return all(bool((c == c[:1]).all()) for c in cols)


def build_model(spec: PomdpSpec, *, reward_scale: float = 1.0, dtype: torch.dtype = torch.float64,
                name: Optional[str] = None, absorbing: Optional[Sequence] = None) -> GenerativeModel:
    """The agent's :class:`GenerativeModel` for a parsed file (module docstring; docs/pomdp.md).

    Factors: one, ``state`` (``S``). Modalities: ``observation`` (``O``, from O; action-dependent unless
    every action has the same O) and ``reward`` (pre-action, outcomes = the distinct reward values,
    ``C = reward_scale * value``). B from T (action-independent when every action has the same T).
    ``absorbing``: the states (names or indices) that end an episode, ``[]`` for none; ``None`` derives them
    from T (:class:`~torchact.model.GenerativeModel`'s rule: kept by every action with probability 1).
    """
    if not math.isfinite(reward_scale) or reward_scale < 0:
        raise ValueError(f"reward_scale must be a finite number >= 0, got {reward_scale}")
    mask = None
    if absorbing is not None:
        mask = [False] * spec.num_states
        for x in absorbing:
            k = spec.states.index(x) if x in spec.states else (int(x) if str(x).isdigit() else None)
            if k is None or not 0 <= k < spec.num_states:
                raise ValueError(f"{spec.filename}: absorbing state {x!r} is not a state of the file "
                                 f"(states: {', '.join(spec.states)})")
            mask[k] = True
    U, S, Ob = spec.num_actions, spec.num_states, spec.num_observations
    ta, ts, ts2, tp = spec.T
    if _action_independent(ta, (ts, ts2), tp, U):
        m = ta == 0
        Btab = _coo((S, S), (ts2[m], ts[m]), tp[m], dtype)            # [S', S]
    else:
        Btab = _coo((U, S, S), (ta, ts2, ts), tp, dtype)              # [U, S', S]
    oa, os2, oo, op = spec.O
    if _action_independent(oa, (os2, oo), op, U):
        m = oa == 0
        Atab = _coo((Ob, S), (oo[m], os2[m]), op[m], dtype)           # [O, S']
    else:
        Atab = _coo((U, Ob, S), (oa, oo, os2), op, dtype)             # [U, O, S']
    values, (ra, rk, rs, rp) = reward_distribution(spec)
    if spec.reward_depends_on()[1] and len(values) > 1:  # R(s, a, s', o) reads o: one outcome, two modalities
        warnings.warn(f"{spec.filename}: R depends on the observation, so the reward is an outcome of both the "
                      f"'observation' and the 'reward' modality and the EFE counts its information gain and "
                      f"ambiguity twice (docs/tutorial.md, 'the .pomdp encoding'); to count it once, let R "
                      f"depend on the states (e.g. win / loss states) and O say nothing there", stacklevel=2)
    K = len(values)
    det = len(ra) == U * S and bool(np.all(np.abs(rp - 1) < 1e-12))
    if det:  # R(s, a) deterministic: an index map [U, S] (a gather, DESIGN §7)
        imap = np.zeros((U, S), dtype=np.int64)
        imap[ra, rs] = rk
        Rtab, rdet = imap, True
    else:
        Rtab, rdet = _coo((U, K, S), (ra, rk, rs), rp, dtype), False
    with np.errstate(over="ignore"):  # an overflow is reported by the model's check of C, naming C[reward]
        utilities = reward_scale * values  # C = scale * reward, ln C = log_softmax(scale * reward)
    mods = [
        Modality("observation", Ob, Atab, (0,), C=None, labels=list(spec.observations)),
        Modality("reward", K, Rtab, (0,), C=utilities, pre_action=True, deterministic=rdet,
                 labels=[f"{v:g}" for v in values]),
    ]
    model = GenerativeModel(factors=[Factor("state", S, list(spec.states))], actions=list(spec.actions),
                            transitions=[Transition(0, Btab)], modalities=mods, D=[spec.start], dtype=dtype,
                            absorbing=None if mask is None else [mask],
                            name=name or os.path.splitext(os.path.basename(spec.filename))[0])
    return model


# --------------------------------------------------------------------------------------------------
# The environment (the generative process)
# --------------------------------------------------------------------------------------------------
class _Rows:
    """Per flat row ``a * S + s``: the outcomes and cumulative probabilities (CSR), for sampling."""

    def __init__(self, a, s, c, p, U: int, S: int):
        key = a * S + s
        order = np.lexsort((c, key))
        self.col, self.p = c[order], p[order]
        cnt = np.bincount(key, minlength=U * S)
        self.ptr = np.concatenate([[0], np.cumsum(cnt)])
        self.S = S

    def sample(self, a: int, s: int, rng: np.random.Generator) -> int:
        r = a * self.S + s
        lo, hi = self.ptr[r], self.ptr[r + 1]
        cp = np.cumsum(self.p[lo:hi])
        k = int(np.searchsorted(cp, rng.random() * cp[-1], side="right"))
        return int(self.col[lo + min(k, hi - lo - 1)])


class PomdpEnv:
    """The generative process of a ``.pomdp`` file: ``s ~ start``; ``step(a)``: ``s' ~ T(.|s,a)``,
    ``o ~ O(.|s',a)``, reward ``R(s,a,s',o)``. The file has no terminal states: ``done`` is always False and
    the runner's ``max_steps`` ends an episode.

    Observations are returned for the agent model of :func:`build_model`: ``[o, None]`` (the reward
    modality is not perceived); ``reset`` returns ``[None, None]`` (the format has no initial observation).
    ``info``: extra keys that :meth:`info` adds to every episode's record.
    """

    def __init__(self, spec: PomdpSpec, info: Optional[dict] = None):
        self.spec = spec
        self._info = dict(info or {})  # extra keys for every episode's record (e.g. file, reward_scale)
        self.discount = spec.discount
        U, S = spec.num_actions, spec.num_states
        self._T = _Rows(*spec.T, U, S)
        self._O = _Rows(*spec.O, U, S)
        self._start_cp = np.cumsum(spec.start)
        self.rng = np.random.default_rng(0)
        self.state = 0
        self.steps = 0
        self.start_state = 0

    def reset(self, seed: int) -> list:
        self.rng = np.random.default_rng(seed)
        self.state = int(min(np.searchsorted(self._start_cp, self.rng.random() * self._start_cp[-1], side="right"),
                             len(self._start_cp) - 1))
        self.start_state = self.state
        self.steps = 0
        return [None, None]

    def step(self, action: int) -> StepResult:
        if not 0 <= int(action) < self.spec.num_actions:
            raise ValueError(f"action {action} out of range [0, {self.spec.num_actions})")
        a, s = int(action), self.state
        s2 = self._T.sample(a, s, self.rng)
        o = self._O.sample(a, s2, self.rng)
        r = float(self.spec.reward(a, s, s2, o))
        self.state = s2
        self.steps += 1
        return StepResult([o, None], r, False, {"state": self.spec.states[s2],
                                               "observation": self.spec.observations[o]})

    def info(self) -> dict:
        return {"start_state": self.spec.states[self.start_state], **self._info}
