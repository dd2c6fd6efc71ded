"""Why an action is preferred: each action's one-step G split into risk and ambiguity per modality, next to
the root values of a search from the same belief.

``python -m torchact.explain PROBLEM [problem options] [search flags]`` takes the runner's flags (see
``python -m torchact.run PROBLEM --help``; ``--pomdp FILE`` and ``--problem-module FILE.py`` included),
builds the problem, takes the belief the agent plans its first decision from (``D`` updated with the
environment's first observation for ``--seed``) and prints the table. :func:`explain` does the same for
any model and belief.

The split is eq. (8) read per modality ``m`` (the planner's ``G`` is the sum over ``m``, as in
:func:`torchact.efe.efe_terms`):

    risk_m      = o_m . (ln o_m - ln C_m),   o_m = A_m x            (eq. 8, first term; eq. 9: o = A x)
    ambiguity_m = x . H_m,                   H_m = -diag(A_m . ln A_m)  (eq. 8, second term; eq. 9)

with ``x = B(u) b`` the predicted belief after action ``u`` (or ``b`` itself for a pre-action modality such
as a ``.pomdp`` file's reward).
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import torch

from .efe import modality_terms, propagate
from .model import Belief, GenerativeModel
from .plan import format_pv, principal_variation

__all__ = ["Explanation", "explain", "one_step_terms", "main"]


def one_step_terms(model: GenerativeModel, belief: Belief) -> tuple[torch.Tensor, torch.Tensor]:
    """Risk and ambiguity of every action one step ahead of ``belief`` (a batch of one), per modality:
    two ``[U, M]`` tensors (nats). Their sum over ``M`` is :func:`torchact.efe.efe_terms` of each child."""
    if belief.batch != 1:
        raise ValueError(f"one_step_terms takes one belief, got a batch of {belief.batch}")
    model.check_belief(belief, what="belief")
    U = model.num_actions
    u = torch.arange(U)
    parent = belief.select(torch.zeros(U, dtype=torch.long))
    child = propagate(model, parent, u)                              # x = B(u) b  (eq. 9, first line)
    risk, amb = modality_terms(model, parent, u, child)              # eq. (8) per modality
    return risk, amb


@dataclass
class Explanation:
    """The table :func:`explain` returns; ``str()`` of it prints it.

    risk, ambiguity: ``[U, M]`` one-step terms per action and modality; G: ``[U]`` their sum.
    q, policy: the search's root values (``SearchResult.q``, NaN for an unexpanded action) and root
    distribution; ``None`` without a search. settings: what the search ran with.
    """

    actions: list[str]
    modalities: list[str]
    risk: torch.Tensor
    ambiguity: torch.Tensor
    q: Optional[torch.Tensor] = None
    policy: Optional[torch.Tensor] = None
    settings: dict = field(default_factory=dict)
    title: str = ""
    pv: list = field(default_factory=list)

    @property
    def G(self) -> torch.Tensor:
        return (self.risk + self.ambiguity).sum(1)

    def rows(self) -> list[dict[str, Any]]:
        """One dict per action (JSON-ready)."""
        out = []
        for u, a in enumerate(self.actions):
            r = {"action": a, "G": float(self.G[u])}
            for m, name in enumerate(self.modalities):
                r[f"risk[{name}]"] = float(self.risk[u, m])
                r[f"ambiguity[{name}]"] = float(self.ambiguity[u, m])
            if self.q is not None:
                r["search_q"] = None if math.isnan(float(self.q[u])) else float(self.q[u])
            if self.policy is not None:
                r["search_policy"] = float(self.policy[u])
            out.append(r)
        return out

    def __str__(self) -> str:
        rows = self.rows()
        heads = list(rows[0])
        cells = [[f"{v:.4f}" if isinstance(v, float) else ("-" if v is None else str(v)) for v in r.values()]
                 for r in rows]
        width = [max(len(h), *(len(c[k]) for c in cells)) for k, h in enumerate(heads)]
        line = lambda vals: "  ".join(v.ljust(w) if k == 0 else v.rjust(w)  # noqa: E731
                                      for k, (v, w) in enumerate(zip(vals, width)))
        text = [self.title] if self.title else []
        text += ["one-step G = sum over modalities of risk + ambiguity (eq. 8-9), nats, lower is better"]
        if self.settings:
            text.append("search: " + ", ".join(f"{k}={v}" for k, v in self.settings.items()))
        text += [line(heads), line(["-" * w for w in width])] + [line(c) for c in cells]
        if self.pv:
            text.append(format_pv(self.pv))
        return "\n".join(text)


def explain(model: GenerativeModel, belief: Optional[Belief] = None, *, planner: Any = None, config: Any = None,
            seed: int = 0, title: str = "", result: Any = None) -> Explanation:
    """Each action's one-step ``G`` split into risk and ambiguity per modality, with the root values and the
    principal variation of one search from ``belief`` (default: ``D``) by ``planner`` (or an
    :class:`~torchact.search.ActPlanner` with ``config``; neither: no search). ``result``: a search already
    made from ``belief`` (e.g. an episode's own decision), used instead of planning again."""
    belief = model.initial_belief() if belief is None else belief
    risk, amb = one_step_terms(model, belief)
    q = policy = None
    settings: dict = {}
    if planner is None and config is not None:
        from .search import ActPlanner
        planner = ActPlanner(model, config)
    pv: list = []
    if planner is not None or result is not None:
        res = result if result is not None else planner.plan(belief, generator=torch.Generator().manual_seed(int(seed)))
        try:
            pv = principal_variation(res.tree, model)
        except TypeError:  # a planner without a tree of ours
            pv = []
        q = None if getattr(res, "q", None) is None else res.q.detach().to(torch.float64)
        policy = res.policy.detach().to(torch.float64)
        cfg = getattr(planner, "config", config)
        if cfg is not None and hasattr(cfg, "search"):  # an AcT search's settings
            from .search_base import max_depth
            settings = {"search": cfg.search, "depth": max_depth(cfg.delta, cfg.epsilon), "delta": cfg.delta,
                        "simulations": cfg.simulations, "greedy": cfg.greedy, "seed": int(seed)}
        elif cfg is not None and hasattr(cfg, "exploration"):  # POMCP (POMCPConfig): the settings it plans with
            settings = {"planner": "pomcp", "depth": cfg.max_depth, "discount": cfg.discount,
                        "simulations": cfg.simulations, "leaf": cfg.leaf, "exploration": cfg.exploration,
                        "seed": int(seed)}
        elif cfg is not None:  # another planner's (no search/delta/greedy of AcT's)
            settings = {"planner": type(planner).__name__, "simulations": getattr(cfg, "simulations", None),
                        "depth": getattr(cfg, "max_depth", None), "seed": int(seed)}
    return Explanation(list(model.actions), [m.name for m in model.modalities], risk, amb, q, policy, settings,
                       title, pv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    from .agent import first_belief
    from .flags import parse_args
    from .workers import build

    argv = list(sys.argv[1:] if argv is None else argv)
    if "-h" in argv or "--help" in argv:
        print("python -m torchact.explain PROBLEM [--step N] [flags]: each action's one-step G split into risk and "
              "ambiguity per modality, next to the root values and the principal variation of the search at "
              "decision N (default 0, the first) of the seeded episode. It takes the flags of python -m "
              "torchact.run (--seed picks the episode; the other episode and output flags are ignored):\n")
    argv, step = _step_flag(argv)
    parser, args = parse_args(argv)
    parser.prog = "python -m torchact.explain"
    try:
        built = build(args)
        prob = built.problem
        if step is None:
            _, belief = first_belief(prob.env, prob.model, args.seed)  # the agent's first belief
            res, what = None, "first decision"
        else:
            belief, res = decision_at(built, args.seed, step)
            what = f"decision {step}"
        ex = explain(prob.model, belief, planner=built.planner, seed=args.seed, result=res,
                     title=f"{args.problem} ({prob.model.describe()}), {what} of seed {args.seed}")
        if not ex.settings:
            ex.settings = {"search": built.config.search, "simulations": built.config.simulations}
    except (ValueError, TypeError, ImportError, OSError) as e:
        parser.error(str(e) or type(e).__name__)
    print(ex)
    return 0


def _step_flag(argv: list) -> tuple[list, Optional[int]]:
    """``--step N`` (or ``--step=N``) taken out of ``argv``: ``(rest, N or None)``; a bad N exits 2."""
    for k, a in enumerate(argv):
        if a == "--step" or a.startswith("--step="):
            text = a.split("=", 1)[1] if "=" in a else (argv[k + 1] if k + 1 < len(argv) else "")
            rest = argv[:k] + argv[k + (1 if "=" in a else 2):]
            if not text.isdigit():
                print(f"python -m torchact.explain: error: --step needs a decision number N >= 0, got {text!r}",
                      file=sys.stderr)
                raise SystemExit(2)
            return rest, int(text)
    return argv, None


def decision_at(built: Any, seed: int, step: int) -> tuple[Belief, Any]:
    """The belief and the search result of decision ``step`` of the seeded episode ``seed`` (the same episode
    as ``python -m torchact.run ... --seed SEED``); ``ValueError`` when the episode ends before it."""
    from .agent import run_episode

    got: dict = {}

    def keep(t, res, belief):
        if t == step:
            got["at"] = (belief, res)

    prob = built.problem
    rec = run_episode(prob.env, prob.model, built.planner, seed=seed, max_steps=step + 1, on_decision=keep)
    if "at" not in got:
        raise ValueError(f"--step {step}: the episode of seed {seed} ends after {rec.steps} decisions "
                         f"(0 .. {rec.steps - 1})")
    return got["at"]


if __name__ == "__main__":
    sys.exit(main())
