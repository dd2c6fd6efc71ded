"""Exact vs amortised EFE: ADR and seconds per decision at equal simulation budgets and at equal wall time.

``python -m benchmarks.amortised --problem PROBLEM [problem options] --checkpoint PATH --budgets 100,300,1000,1350
--episodes 5``

For every budget ``b`` both evaluators play the same seeded episodes (seed ``--seed + i``; for each
episode the exact and the amortised agent run back to back, so machine load hits both alike). Then the
*equal wall time* row: the amortised agent gets, per decision, the seconds the exact agent spent per
decision at ``--ref-budget`` (default: the largest budget), with no simulation cap. The table (markdown) and
a JSON record go to stdout and ``--out``. Timings are ratios measured in one run; the thread count is
recorded.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import torch

import problems as problem_registry
from torchact.agent import run_episode
from torchact.amortised import load_checkpoint
from torchact.evaluators import ExactEFE
from torchact.planners import make_planner
from torchact.run import summarise
from torchact.search import SearchConfig
from train.amortised import add_problem_options

__all__ = ["main", "compare"]


def _config(problem, args, **over) -> SearchConfig:
    kw = {k: v for k, v in problem.defaults.items() if k in SearchConfig.__dataclass_fields__}
    kw["search"] = "paper"  # the evidence of docs/amortised.md was measured with the paper's search
    for k in ("batch", "root_action", "kappa", "epsilon"):
        v = getattr(args, k.replace("-", "_"), None)
        if v is not None:
            kw[k] = v
    if args.greedy:
        kw["greedy"] = True
    kw.update(over)
    return SearchConfig(**kw)


def _play(problem, config: SearchConfig, evaluator, seed: int, max_steps: int, planner: str) -> dict:
    p = make_planner(planner, problem, config, evaluator)
    rec = run_episode(problem.env, problem.model, p, seed=seed, max_steps=max_steps)
    return rec.to_dict()


def _row(label: str, budget, recs: list[dict]) -> dict:
    s = summarise(recs)
    return {"evaluator": label, "budget": budget, **s}


def compare(problem, evaluator, *, budgets: Sequence[int], episodes: int, seed: int, args, ref_budget: Optional[int],
            exact_budgets: Optional[Sequence[int]] = None, amortised_budgets: Optional[Sequence[int]] = None,
            progress: bool = True) -> list[dict]:
    """Rows of the table: exact and amortised at each budget, then amortised at exact's time per decision
    at ``ref_budget`` (skipped when ``None``). ``exact_budgets`` / ``amortised_budgets`` restrict either side."""
    max_steps = args.max_steps or problem.max_steps
    exact = ExactEFE()
    eb = list(budgets if exact_budgets is None else exact_budgets)
    ab = list(budgets if amortised_budgets is None else amortised_budgets)
    allb = sorted(set(eb) | set(ab))
    rows = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=episodes * (len(eb) + len(ab) + (ref_budget is not None)), desc="benchmark", unit="episode")
    per_budget = {}
    for b in allb:
        cfg = _config(problem, args, simulations=int(b), seconds=None)
        ex, am = [], []
        for i in range(episodes):  # back to back per seed, so load drifts hit both alike
            for lab, ev, out, on in (("exact", exact, ex, b in eb), ("amortised", evaluator, am, b in ab)):
                if on:
                    out.append(_play(problem, cfg, ev, seed + i, max_steps, args.planner))
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(budget=b, last=lab)
        per_budget[b] = (ex, am)
        rows += [_row("exact", b, ex)] if ex else []
        rows += [_row("amortised", b, am)] if am else []
    if ref_budget is not None:
        ref = per_budget[ref_budget][0]
        t_ref = sum(r["seconds"] for r in ref) / max(1, sum(r["steps"] for r in ref))
        cfg = _config(problem, args, simulations=None, seconds=t_ref)
        am = []
        for i in range(episodes):
            am.append(_play(problem, cfg, evaluator, seed + i, max_steps, args.planner))
            if bar is not None:
                bar.update(1)
        rows.append({**_row("amortised", f"{t_ref:.4f} s (= exact@{ref_budget})", am), "seconds_budget": t_ref})
    if bar is not None:
        bar.close()
    return rows


def table(rows: list[dict]) -> str:
    out = ["| evaluator | budget / decision | ADR (mean ± s.e.) | sd | steps | simulations / decision | seconds / decision |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        sims = r["simulations_mean"] / max(r["steps_mean"], 1e-9)
        out.append(f"| {r['evaluator']} | {r['budget']} | {r['discounted_return_mean']:.2f} ± {r['discounted_return_se']:.2f} "
                   f"| {r['discounted_return_sd']:.2f} | {r['steps_mean']:.1f} | {sims:.0f} | {r['seconds_per_decision']:.4f} |")
    return "\n".join(out)


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--problem", default="tmaze")
    known, _ = pre.parse_known_args(argv)
    p = argparse.ArgumentParser(prog="python -m benchmarks.amortised", description=__doc__.splitlines()[0])
    p.add_argument("--problem", default="tmaze")
    p.add_argument("--checkpoint", required=True, help="amortised checkpoint (python -m train.amortised --out)")
    p.add_argument("--budgets", default="100,300,1000,1350", help="simulations per decision, comma-separated")
    p.add_argument("--exact-budgets", default=None, help="exact evaluator only at these (default --budgets)")
    p.add_argument("--amortised-budgets", default=None, help="amortised evaluator only at these (default --budgets)")
    p.add_argument("--ref-budget", type=int, default=None, help="exact budget whose time/decision the "
                                                                "equal-time row gets (default: the largest exact "
                                                                "budget; 0: no equal-time row)")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--planner", default="act")
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--root-action", choices=("efe", "visits"), default=None)
    p.add_argument("--kappa", type=float, default=None)
    p.add_argument("--epsilon", type=float, default=None)
    p.add_argument("--greedy", action="store_true")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default=None, help="JSON output file")
    p.add_argument("--quiet", action="store_true")
    add_problem_options(p, known.problem)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    popts = {k[2:]: v for k, v in vars(args).items() if k.startswith("p_")}
    try:
        problem = problem_registry.make(args.problem, **popts)
        ints = lambda x: [int(b) for b in x.split(",") if b]  # noqa: E731
        budgets = ints(args.budgets)
        eb = ints(args.exact_budgets) if args.exact_budgets else budgets
        ab = ints(args.amortised_budgets) if args.amortised_budgets else budgets
        ref = None if args.ref_budget == 0 else (args.ref_budget or max(eb))
        if ref is not None and ref not in eb:
            raise ValueError(f"--ref-budget {ref} is not one of the exact budgets {eb}")
        delta = _config(problem, args).delta
        evaluator = load_checkpoint(args.checkpoint, problem, delta=delta)
    except (ValueError, TypeError) as e:
        p.error(str(e))
    t0 = time.perf_counter()
    rows = compare(problem, evaluator, budgets=budgets, episodes=args.episodes, seed=args.seed, args=args,
                   ref_budget=ref, exact_budgets=eb, amortised_budgets=ab, progress=not args.quiet)
    meta = evaluator.meta
    rec = {"problem": args.problem, "params": problem.params, "checkpoint": args.checkpoint,
           "target": meta.get("target"), "training": meta.get("training"), "trained_with": meta.get("search"),
           "config": dataclasses.asdict(_config(problem, args)), "episodes": args.episodes, "seed": args.seed,
           "threads": torch.get_num_threads(), "wall_seconds": time.perf_counter() - t0, "rows": rows}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(rec, indent=1, default=str) + "\n")
    tr = meta.get("training") or {}
    print(table(rows))
    if tr:
        print(f"\nnetwork held-out RMSE {tr.get('heldout_rmse', math.nan):.4f} nats (predicting the mean: "
              f"{tr.get('baseline_rmse', math.nan):.4f}; {tr.get('n_train')} train / {tr.get('n_heldout')} held-out nodes)")
    print(f"{args.episodes} episodes per row, seeds {args.seed}..{args.seed + args.episodes - 1}, "
          f"threads {torch.get_num_threads()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
