"""Exact vs amortised EFE: ADR and seconds per decision at equal simulation budgets and at equal wall time.

``python -m benchmarks.amortised --problem PROBLEM [problem options] --checkpoint PATH --budgets 100,300,1000,1350
--episodes 5``; ``python -m benchmarks.amortised leaf ...``: the learned leaf value of the sophisticated search
against its exact (horizon-rule) leaf, ADR against wall time per decision (:func:`leaf_main`).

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
import os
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
from torchact.results import check_output_flags, output_file
from torchact.run import summarise
from torchact.config import SearchOptions, float_in
from torchact.search_base import SearchConfig
from torchact.flags import add_problem_flags, add_search_flags, problem_options, search_options

__all__ = ["main", "compare"]


def _config(problem, args, **over) -> SearchConfig:
    """The search flags, then ``over``, then the problem's defaults; the paper search (the evidence of
    docs/amortised.md was measured with it)."""
    return dataclasses.replace(search_options(args), search="paper").resolve({**problem.defaults, **over})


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


# ==================================================================================================
# ``leaf``: exact vs learned leaf values in the sophisticated search, ADR against wall time (issue 17)
# ==================================================================================================
def _paired(a: Sequence[float], b: Sequence[float]) -> dict:
    """Mean and s.e. of ``b - a`` over paired episodes."""
    d = torch.tensor([y - x for x, y in zip(a, b)], dtype=torch.float64)
    n = d.numel()
    return {"n": n, "mean": float(d.mean()), "se": float(d.std() / math.sqrt(n)) if n > 1 else 0.0}


def _mean_se(x: Sequence[float]) -> tuple[float, float]:
    t = torch.tensor(list(x), dtype=torch.float64)
    return float(t.mean()), (float(t.std() / math.sqrt(t.numel())) if t.numel() > 1 else 0.0)


def leaf_rows(records: Sequence[dict]) -> list[dict]:
    """One row per (budget, arm) from the per-episode records, with the paired difference to exact."""
    rows = []
    budgets = sorted({r["budget"] for r in records}, key=lambda b: (isinstance(b, str), b))
    for b in budgets:
        by = {arm: sorted((r for r in records if r["budget"] == b and r["arm"] == arm), key=lambda r: r["episode"])
              for arm in ("exact", "amortised")}
        for arm, recs in by.items():
            if not recs:
                continue
            m, se = _mean_se([r["discounted_return"] for r in recs])
            steps = sum(r["steps"] for r in recs)
            row = {"budget": b, "budget_kind": recs[0].get("budget_kind"), "arm": arm, "episodes": len(recs), "adr": m, "adr_se": se,
                   "steps_mean": steps / len(recs),
                   "simulations_per_decision": sum(r["simulations"] for r in recs) / steps,
                   "seconds_per_decision": sum(r["seconds"] for r in recs) / steps}
            sims = sum(r["simulations"] for r in recs)
            row["search_us_per_simulation"] = 1e6 * sum(r["seconds"] for r in recs) / max(sims, 1)
            if arm == "amortised":
                row["net_us_per_simulation"] = 1e6 * sum(r["leaf_seconds"] for r in recs) / sims
                g1 = sum(r["g1_seconds"] for r in recs)
                if g1 > 0:  # 0 where the fused node kernel expanded the edges (not timed apart)
                    row["efe_us_per_simulation"] = 1e6 * g1 / sims
                ex = {r["episode"]: r for r in by["exact"]}
                pairs = [(ex[r["episode"]]["discounted_return"], r["discounted_return"]) for r in recs
                         if r["episode"] in ex]
                if pairs:
                    row["paired_minus_exact"] = _paired(*zip(*pairs))
            rows.append(row)
    return rows


def leaf_table(rows: Sequence[dict]) -> str:
    out = ["| budget / decision | leaf | N | ADR ± s.e. | amortised − exact (paired) ± s.e. | simulations / decision | "
           "s / decision | network µs / sim | EFE µs / sim |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        pd = r.get("paired_minus_exact")
        b = f"{r['budget']} s" if r.get("budget_kind") == "seconds" else f"{r['budget']} simulations"
        out.append(f"| {b} | {r['arm']} | {r['episodes']} | {r['adr']:.2f} ± {r['adr_se']:.2f} | "
                   + (f"{pd['mean']:+.2f} ± {pd['se']:.2f}" if pd else "") + f" | {r['simulations_per_decision']:.0f} | "
                   f"{r['seconds_per_decision']:.3f} | " + (f"{r['net_us_per_simulation']:.1f}" if "net_us_per_simulation" in r else "")
                   + " | " + (f"{r['efe_us_per_simulation']:.1f}" if "efe_us_per_simulation" in r else "") + " |")
    return "\n".join(out)


def leaf_plot(rows: Sequence[dict], path: str, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for arm, c in (("exact", "tab:blue"), ("amortised", "tab:orange")):
        rs = [r for r in rows if r["arm"] == arm and not isinstance(r["budget"], str)]
        if rs:
            ax.errorbar([r["seconds_per_decision"] for r in rs], [r["adr"] for r in rs],
                        yerr=[r["adr_se"] for r in rs], marker="o", capsize=3, color=c,
                        label=f"{arm} leaf" + (" (horizon rule)" if arm == "exact" else " (learned V)"))
    ax.set_xscale("log")
    ax.set_xlabel("wall seconds per decision (measured)")
    ax.set_ylabel("ADR (mean ± s.e.)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def leaf_main(argv: Sequence[str]) -> int:
    """``python -m benchmarks.amortised leaf --problem P --checkpoint PATH --seconds 0.05,0.1,0.25,1 ...``.

    For every per-decision wall budget (in the order given) and every episode ``i`` (env seed ``--seed + i``;
    with ``--random-layouts`` a RockSample layout ``--first-layout + i``, never one the network was trained
    on: the training layouts are checked), the exact-leaf and the learned-leaf searches play the same
    episode back to back, alternating which goes first, in this one process, so load hits both alike.
    Every episode is one JSONL line (``--jsonl``); the table, a PNG and the summary go to stdout/--png/--out.
    ``--sims N`` instead runs fixed simulation budgets (the sanity rows)."""
    from torchact.amortised import load_leaf_checkpoint

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--problem", default="rocksample")
    known, _ = pre.parse_known_args(argv)
    p = argparse.ArgumentParser(prog="python -m benchmarks.amortised leaf", description=leaf_main.__doc__.splitlines()[0])
    p.add_argument("--problem", default="rocksample")
    p.add_argument("--checkpoint", required=True, help="leaf checkpoint (python -m train.amortised --target leaf)")
    p.add_argument("--mix", type=float, default=1.0,
                   help="the learned arm's leaf: mix * net + (1 - mix) * the rollout leaf (default 1: the net alone)")
    p.add_argument("--seconds", dest="budget_seconds", default=None,
                   help="wall seconds per decision, comma-separated (e.g. 0.05,0.1,0.25,1)")
    # dest budget_sims: search_options reads every search flag's dest ("sims"), which took this list as a budget
    p.add_argument("--sims", dest="budget_sims", default=None, help="or: simulations per decision, comma-separated")
    p.add_argument("--exact-only", default="", help="budgets (of --seconds/--sims) run for the exact leaf only")
    p.add_argument("--amortised-only", default="", help="budgets run for the learned leaf only")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--random-layouts", action="store_true", help="rocksample: layout seed --first-layout + i")
    p.add_argument("--first-layout", type=int, default=0, help="with --random-layouts: episode i's layout seed is this + i")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--jsonl", required=True, help="per-episode records (appended)")
    p.add_argument("--out", default=None, help="summary JSON")
    p.add_argument("--png", default=None)
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out / --png")
    p.add_argument("--quiet", action="store_true")
    add_search_flags(p, ("epsilon", "greedy"))
    add_problem_flags(p, known.problem)
    args = p.parse_args(argv)
    check_output_flags({"--out": args.out, "--png": args.png}, overwrite=args.overwrite, error=p.error)
    torch.set_num_threads(args.threads)
    popts = problem_options(args)
    if (args.budget_seconds is None) == (args.budget_sims is None):
        p.error("give one of --seconds or --sims")
    kind = "seconds" if args.budget_seconds else "simulations"
    budgets = [float(x) if kind == "seconds" else int(x) for x in (args.budget_seconds or args.budget_sims).split(",") if x]
    exact_only = {float(x) if kind == "seconds" else int(x) for x in args.exact_only.split(",") if x}
    amortised_only = {float(x) if kind == "seconds" else int(x) for x in args.amortised_only.split(",") if x}

    def make_problem(i: int):
        if args.random_layouts:
            return problem_registry.make(args.problem, **{**popts, "layout": "random", "layout_seed": args.first_layout + i})
        return problem_registry.make(args.problem, **popts)

    try:
        base = make_problem(0)
        base_cfg = dataclasses.replace(search_options(args), search="sophisticated").resolve(
            {**base.defaults, "seconds": None})
        leaf = load_leaf_checkpoint(args.checkpoint, base, config=base_cfg).set_mix(args.mix)
    except (ValueError, TypeError) as e:
        p.error(str(e))
    trained = (leaf.meta.get("data") or {}).get("layout_seeds")
    if args.random_layouts and trained:
        lo, hi = trained
        overlap = [args.first_layout + i for i in range(args.episodes) if lo <= args.first_layout + i <= hi]
        if overlap:
            p.error(f"layout seeds {overlap} were used in training ({lo}..{hi}): choose --first-layout outside")
    max_steps = args.max_steps or base.max_steps
    Path(args.jsonl).parent.mkdir(parents=True, exist_ok=True)
    records = []
    t0 = time.perf_counter()
    with output_file(args.jsonl, append=True, what="--jsonl") as fh:
        for b in budgets:
            cfg = dataclasses.replace(base_cfg, seconds=b if kind == "seconds" else None,
                                      simulations=None if kind == "seconds" else b)
            for i in range(args.episodes):
                problem = make_problem(i)
                arms = [] if b in amortised_only else [("exact", ExactEFE())]
                if b not in exact_only:
                    arms.append(("amortised", leaf.for_problem(problem)))
                if i % 2:
                    arms.reverse()
                for arm, ev in arms:
                    if arm == "amortised":
                        ev.reset_timing()
                    planner = make_planner("act", problem, cfg, ev)
                    rec = run_episode(problem.env, problem.model, planner, seed=args.seed + i, max_steps=max_steps).to_dict()
                    row = {"budget": b, "budget_kind": kind, "arm": arm, "episode": i, "seed": args.seed + i,
                           "layout_seed": args.first_layout + i if args.random_layouts else None,
                           **{k: rec[k] for k in ("discounted_return", "return", "steps", "simulations", "seconds",
                                                  "max_decision_seconds")},
                           "leaf_rule": "learned" if arm == "amortised" else cfg.leaf, "loadavg": os.getloadavg()[0],
                           **({"mix": args.mix} if arm == "amortised" else {})}
                    if arm == "amortised":
                        row.update({k: ev.timing[k] for k in ("leaf_seconds", "leaf_calls", "leaf_rows", "g1_seconds")})
                    fh.write(json.dumps(row) + "\n")
                    fh.flush()
                    records.append(row)
                if not args.quiet:
                    print(f"budget {b} episode {i}: " + ", ".join(f"{r['arm']} {r['discounted_return']:.2f}"
                                                                 for r in records[-len(arms):]), file=sys.stderr)
    rows = leaf_rows(records)
    print(leaf_table(rows))
    rec = {"problem": args.problem, "params": popts, "random_layouts": args.random_layouts,
           "layout_seeds": [args.first_layout, args.first_layout + args.episodes - 1] if args.random_layouts else None,
           "checkpoint": args.checkpoint, "mix": args.mix, "training": leaf.meta.get("training"), "data": leaf.meta.get("data"),
           "config": dataclasses.asdict(base_cfg), "episodes": args.episodes, "seed": args.seed,
           "threads": torch.get_num_threads(), "jsonl": args.jsonl, "wall_seconds": time.perf_counter() - t0,
           "rows": rows}
    if args.out:
        with output_file(args.out, overwrite=args.overwrite) as f:
            f.write(json.dumps(rec, indent=1, default=str) + "\n")
    if args.png:
        leaf_plot(rows, args.png, f"{args.problem} {popts if not args.random_layouts else '(random layouts)'}")
    return 0


def cost_main(argv: Sequence[str]) -> int:
    """``python -m benchmarks.amortised cost --checkpoint CKPT [--n 7 --k 8] [--rounds 200] [--search-sims 300]``:
    the learned leaf's cost against the rollout leaf's (the task rows' compiled walk) on the same leaves,
    interleaved call by call in one process (issue 27). The leaves are the unexpanded, non-terminal nodes of
    seeded searches of the task rows' configuration on random layouts (``--layouts``), taken ``--batch`` at a
    time (the search's K); each round times one call of each arm, in a rotating order: ``rollout``, ``learned``
    (features, network and ``h(r)`` in one compiled call, :mod:`torchact.feature_kernel`; the lean torch forward
    without a compiler) and ``learned-before`` (``--before-checkpoint``'s network, default the same, with
    ``AmortisedLeaf.fast = False``: the torch features and the former forward, the eighth landing's path).
    Prints µs per leaf for each, their ratios (medians over rounds of per-round ratios) and the load average.
    ``--search-sims S``: also, per layout and round of ``--search-rounds``, one seeded search of ``S``
    simulations with each learned arm (alternating which goes first), and the leaf's and the edges' exact EFE
    µs per simulation from the leaf's own timers (issue 27's item 3 figure: leaf ≤ 0.5 × the exact EFE)."""
    import os

    from torchact.amortised import load_leaf_checkpoint
    from torchact.leaf import rollout_values
    from torchact.search import search

    p = argparse.ArgumentParser(prog="python -m benchmarks.amortised cost")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--before-checkpoint", default=None,
                   help="the learned-before arm's network (default --checkpoint's), e.g. the eighth landing's 64-64 SiLU")
    p.add_argument("--n", type=int, default=7)
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--layouts", type=int, default=4, help="random layouts 0.. whose search trees give the leaves")
    p.add_argument("--batch", type=int, default=64, help="leaves per call (default 64, the task rows' K)")
    p.add_argument("--rounds", type=int, default=200)
    p.add_argument("--search-sims", type=int, default=0, help="also time whole searches of this many simulations")
    p.add_argument("--search-rounds", type=int, default=3, help="searches per layout and arm (default 3)")
    p.add_argument("--epsilon", type=float_in("--epsilon", 0, 1), default=None,
                   help="the search's horizon eps (default: the problem's)")
    p.add_argument("--c", type=float_in("--c", 0, float("inf")), default=None,
                   help="the task preferences' scale (default: the problem's, 3; 1 for the checkpoints made before "
                        "the ninth landing)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    for name in ("layouts", "batch", "rounds", "search_rounds"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    if args.search_sims < 0:
        p.error(f"--search-sims must be >= 0, got {args.search_sims}")
    torch.set_num_threads(1)
    names = ("rollout", "learned", "learned-before")
    arms: dict = {a: [] for a in names}
    ratios: dict = {"learned/rollout": [], "learned-before/rollout": [], "learned/learned-before": []}
    per_sim: dict = {a: {"leaf_s": 0.0, "g1_s": 0.0, "sims": 0, "search_s": 0.0} for a in ("learned", "learned-before")}
    load0 = os.getloadavg()
    for lay in range(args.layouts):
        problem = problem_registry.make("rocksample", n=args.n, k=args.k, heuristic=True, preferences="task",
                                        layout="random", layout_seed=lay, c=args.c)
        cfg = SearchOptions(search="sophisticated", simulations=600,
                            epsilon=args.epsilon).resolve({**problem.defaults, "seconds": None})
        try:
            leaf = load_leaf_checkpoint(args.checkpoint, problem, config=cfg)
            before = load_leaf_checkpoint(args.before_checkpoint or args.checkpoint, problem, config=cfg)
        except (ValueError, TypeError) as e:
            p.error(str(e))
        before.fast = False
        # the edges through the evaluator's own (timed) exact G1, not the fused node kernel: this benchmark's
        # per-simulation ratio is the leaf against that G1 (the kernel's edges are not timed apart)
        leaf.exact_edges = before.exact_edges = False
        learned = {"learned": leaf, "learned-before": before}
        b0 = problem.model.initial_belief()
        res = search(problem.model, b0, config=cfg, generator=torch.Generator().manual_seed(lay), prior=problem.prior)
        t = res.tree
        m = t.num_nodes
        ids = ((~t.terminal[:m]) & (t.n_edges[:m] == 0)).nonzero().flatten()[: args.batch]
        b, depth = t.read_beliefs(ids), t.depth[ids].long()
        gen = torch.Generator().manual_seed(0)
        ev = ExactEFE()
        for r in range(args.rounds // args.layouts):
            order = names[r % 3:] + names[: r % 3]
            dt = {}
            for arm in order:
                t0 = time.perf_counter()
                if arm == "rollout":
                    rollout_values(problem.model, ev, problem.prior, b, depth, dmax=cfg.max_depth, delta=cfg.delta,
                                   rollout_depth=cfg.rollout_depth, rollout=cfg.rollout, generator=gen,
                                   threshold=cfg.outcome_threshold)
                else:
                    learned[arm].leaf_value(problem.model, b, depth)
                dt[arm] = (time.perf_counter() - t0) / ids.numel()
                arms[arm].append(dt[arm])
            for key in ratios:
                a, c = key.split("/")
                ratios[key].append(dt[a] / dt[c])
        if args.search_sims:
            scfg = dataclasses.replace(cfg, simulations=args.search_sims)
            for ev_ in learned.values():
                ev_.check_search(scfg)
            for r in range(args.search_rounds):
                for arm in (("learned", "learned-before") if r % 2 == 0 else ("learned-before", "learned")):
                    ev_ = learned[arm]
                    ev_.reset_timing()
                    t0 = time.perf_counter()
                    out = search(problem.model, b0, config=scfg, generator=torch.Generator().manual_seed(100 + lay),
                                 prior=problem.prior, evaluator=ev_)
                    acc = per_sim[arm]
                    acc["search_s"] += time.perf_counter() - t0
                    acc["leaf_s"] += ev_.timing["leaf_seconds"]
                    acc["g1_s"] += ev_.timing["g1_seconds"]
                    acc["sims"] += int(out.stats["simulations"])
    med = lambda x: float(torch.tensor(x).median())  # noqa: E731
    rec = {"n": args.n, "k": args.k, "batch": args.batch, "rounds": len(arms["rollout"]), "checkpoint": args.checkpoint,
           "architecture": leaf.meta["architecture"], "before_checkpoint": args.before_checkpoint or args.checkpoint,
           "before_architecture": before.meta["architecture"], "max_depth": cfg.max_depth,
           "compiled": bool(leaf.compiled),
           **{f"{a}_us_per_leaf": 1e6 * med(arms[a]) for a in names},
           **{f"ratio_{k.replace('/', '_over_').replace('-', '_')}": med(v) for k, v in ratios.items()},
           "loadavg_start": load0, "loadavg": os.getloadavg(), "threads": 1}
    if args.search_sims:
        for arm, acc in per_sim.items():
            key = arm.replace("-", "_")
            rec[f"{key}_search"] = {"simulations": acc["sims"], "leaf_us_per_sim": 1e6 * acc["leaf_s"] / acc["sims"],
                                    "efe_us_per_sim": 1e6 * acc["g1_s"] / acc["sims"],
                                    "search_us_per_sim": 1e6 * acc["search_s"] / acc["sims"],
                                    "leaf_over_efe": acc["leaf_s"] / acc["g1_s"]}
        rec["search_sims"] = args.search_sims
    print(json.dumps(rec))
    if args.out:
        with output_file(args.out, append=True, what="--out") as fh:
            fh.write(json.dumps(rec) + "\n")
    return 0


# ==================================================================================================
# ``tiger``: the learned leaf against the exact values on Tiger's belief lattice (issue 27's diagnosis)
# ==================================================================================================
def _tiger_belief(problem, pl: float):
    return problem.model.belief_from_dense([torch.tensor([[pl, 1.0 - pl]], dtype=torch.float64)])


def tiger_values(problem, config, leaf, ns: Sequence[int], accuracy: float = 0.85) -> dict:
    """``V(b_n, r)`` exact (``train.data.label_value`` ``solve``: the exhaustive recursion's value) and the
    learned leaf's, at Tiger's lattice beliefs ``b_n`` (``n`` net listens to the left: ``P(left) = a^n /
    (a^n + (1 - a)^n)``) and every ``r = 1 .. d_max``; ``error[i][r - 1] = net - exact`` (nats)."""
    from train.data import label_value

    dmax = config.max_depth
    exact, net = [], []
    for n in ns:
        pl = accuracy ** n / (accuracy ** n + (1 - accuracy) ** n)
        b = _tiger_belief(problem, pl)
        exact.append([label_value(problem, b, r, config, generator=torch.Generator().manual_seed(0), method="solve")
                      for r in range(1, dmax + 1)])
        net.append([float(v) for v in leaf.leaf_value(problem.model, b.select(torch.zeros(dmax, dtype=torch.long)),
                                                      torch.tensor([dmax - r for r in range(1, dmax + 1)]))])
    err = [[a - e for a, e in zip(x, y)] for x, y in zip(net, exact)]
    flat = torch.tensor(err).flatten()
    return {"n": list(ns), "exact": exact, "net": net, "error": err, "rmse": float(flat.pow(2).mean().sqrt()),
            "max_abs": float(flat.abs().max())}


def tiger_policy(problem, config, evaluator, horizon: int, accuracy: float = 0.85) -> tuple[list, list]:
    """The greedy root policy ``pi[n + H]`` (ties split) and ``q`` of a seeded search from every lattice
    belief ``n = -H .. H``: the agent replans from its belief at every step, so this is its whole policy."""
    from torchact.search import search

    pi, qs = [], []
    for n in range(-horizon, horizon + 1):
        pl = accuracy ** n / (accuracy ** n + (1 - accuracy) ** n)
        r = search(problem.model, _tiger_belief(problem, pl), config=config, generator=torch.Generator().manual_seed(0),
                   prior=problem.prior, evaluator=evaluator)
        q = r.q.to(torch.float64)
        best = (q <= torch.nan_to_num(q, nan=math.inf).min() + 1e-12)
        pi.append((best.to(torch.float64) / best.sum()).tolist())
        qs.append([None if math.isnan(x) else x for x in q.tolist()])
    return pi, qs


def tiger_main(argv: Sequence[str]) -> int:
    """``python -m benchmarks.amortised tiger --checkpoint CKPT --sims 10,30,100 [--epsilon 0.7351]``: a learned
    Tiger leaf against the exact values, free of episode noise (issue 27). (1) ``V(b, r)`` of the network and of
    the exact recursion at the lattice beliefs ``n = -N .. N`` and every ``r``; (2) for every budget, the greedy
    root action at every lattice belief of the exact-leaf search (the search's own leaf rule) and of the
    learned-leaf search, and the expected discounted return of each policy over ``--horizon`` steps from the
    uniform belief (``benchmarks.tiger_policy_value.policy_value``: backward induction, no sampling)."""
    import numpy as np

    from benchmarks.tiger import DEFAULT_FILE
    from benchmarks.tiger_policy_value import policy_value
    from torchact.amortised import load_leaf_checkpoint

    p = argparse.ArgumentParser(prog="python -m benchmarks.amortised tiger", description=tiger_main.__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--sims", dest="budget_sims", default="10,30,100", help="simulations per decision, comma-separated")
    p.add_argument("--horizon", type=int, default=20, help="episode steps of the policy value (default 20)")
    p.add_argument("--lattice", type=int, default=6, help="the value table's beliefs n = -N .. N (default 6)")
    p.add_argument("--out", default=None, help="JSON record")
    p.add_argument("--overwrite", action="store_true")
    add_search_flags(p, ("epsilon", "greedy"))
    args = p.parse_args(argv)
    check_output_flags({"--out": args.out}, overwrite=args.overwrite, error=p.error)
    torch.set_num_threads(1)
    try:
        budgets = [int(x) for x in args.budget_sims.split(",") if x]
        if not budgets or min(budgets) < 1:
            raise ValueError(f"--sims needs positive integers, got {args.budget_sims!r}")
        problem = problem_registry.make("pomdp")
        if problem.model.num_actions != 3 or list(problem.model.sizes) != [2]:
            raise ValueError("the tiger diagnosis needs the Tiger model (2 states, 3 actions)")
        cfg = dataclasses.replace(search_options(args), search="sophisticated", greedy=True).resolve(
            {**problem.defaults, "seconds": None})
        leaf = load_leaf_checkpoint(args.checkpoint, problem, config=cfg)
    except (ValueError, TypeError) as e:
        p.error(str(e))
    ns = list(range(-args.lattice, args.lattice + 1))
    values = tiger_values(problem, cfg, leaf, ns)
    print(f"net - exact V(b_n, r), nats (rows n = {ns[0]}..{ns[-1]}, columns r = 1..{cfg.max_depth}); "
          f"RMSE {values['rmse']:.2f}, max {values['max_abs']:.2f}")
    for n, row in zip(ns, values["error"]):
        print(f"  n={n:+3d} " + " ".join(f"{e:+7.2f}" for e in row))
    H = args.horizon
    arms = []
    for b in budgets:
        c = dataclasses.replace(cfg, simulations=b)
        for arm, ev in (("exact", ExactEFE()), ("amortised", leaf)):
            pi, qs = tiger_policy(problem, c, ev, H)
            value = policy_value(np.array(pi), H, DEFAULT_FILE)
            acts = "".join(next((c for c, x in zip("L<>", row) if x == 1), "?")
                           for row in pi[H - args.lattice:H + args.lattice + 1])
            arms.append({"simulations": b, "arm": arm, "leaf_rule": "learned" if arm == "amortised" else c.leaf,
                         "policy_value": value, "actions": acts, "policy": pi, "q": qs})
            print(f"{b:6d} simulations {arm:9s}: expected return over {H} steps {value:7.3f}; greedy action at "
                  f"n = {ns[0]}..{ns[-1]}: {acts}  (L listen, < open-left, > open-right, ? a tie)")
    rec = {"checkpoint": args.checkpoint, "training": leaf.meta.get("training"), "data": leaf.meta.get("data"),
           "config": dataclasses.asdict(cfg), "horizon": H, "values": values, "arms": arms}
    if args.out:
        with output_file(args.out, overwrite=args.overwrite) as f:
            f.write(json.dumps(rec, indent=1, default=str) + "\n")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["leaf"]:
        return leaf_main(argv[1:])
    if argv[:1] == ["cost"]:
        return cost_main(argv[1:])
    if argv[:1] == ["tiger"]:
        return tiger_main(argv[1:])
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
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default=None, help="JSON output file")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.add_argument("--quiet", action="store_true")
    add_search_flags(p, ("batch", "root_action", "kappa", "epsilon", "greedy"))
    add_problem_flags(p, known.problem)
    args = p.parse_args(argv)
    check_output_flags({"--out": args.out}, overwrite=args.overwrite, error=p.error)
    if args.threads:
        torch.set_num_threads(args.threads)
    popts = problem_options(args)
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
        with output_file(args.out, overwrite=args.overwrite) as f:
            f.write(json.dumps(rec, indent=1, default=str) + "\n")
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
