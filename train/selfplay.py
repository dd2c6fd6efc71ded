"""Self-play leaf-value labels for RockSample (issue 27): the search's own backed-up values.

``python -m train.selfplay --out runs/sp27.jsonl --episodes 200 --sizes 7x8,11x11 --sims 1000 --seed 5000``;
``python -m train.selfplay report --data runs/sp27.jsonl --checkpoint CKPT``: the label noise and the held-out error.

The agent is the task rows' sophisticated search (``--preferences task``: factorised model, K = 64, the rollout
leaf stepped by the compiled walk, the heuristic prior) with ``reuse`` off, so that every decision's tree is a
fresh search of ``--sims`` simulations from the agent's belief. Episode ``i`` plays RockSample at size
``sizes[i % len(sizes)]`` on the random layout ``--seed + i`` (environment seed the same), with ``--explore``
random root actions (among the expanded ones) for coverage. After every decision it writes, one JSONL line each:

* the root's backed-up ``V`` (``kind = "root"``, ``r = d_max`` steps to go), and
* up to ``--per-decision`` non-terminal inner nodes with at least ``--min-visits`` visits (``kind = "node"``,
  ``r = d_max - depth``; drawn uniformly), their ``V`` after the search (undiscounted at their depth);
* with ``--siblings``, every non-terminal child of the root (depth 1) with at least ``--min-visits`` visits
  (``kind = "child"``, its ``action``): siblings labelled by one search, for a loss on their differences (the
  leaf's job is to rank siblings; issue 27);
* with ``--deep-sets S``, the children of up to ``S`` inner nodes at depths 1 .. ``--deep-max - 1`` (children at
  depths 2 .. ``--deep-max``, where the search actually reads its leaves; one parent per depth in turn, each
  drawn uniformly among those with at least two labellable children), every child with ``--min-visits``
  visits (kind ``child``);

every non-root row carries ``parent`` (its parent node's id in that decision's tree): rows of one decision with
one parent are one sibling set (:func:`train.data.selfplay_leaves`);

with ``--mc``, after the episode, its realised values-to-go (``kind = "mc"``, AlphaZero's outcome ``z`` in the
search's units): for the root belief ``b_t`` of every decision and every ``r = 1 .. d_max``,
``sum_{j < r} delta^j G1(b_{t+j}, a_{t+j})`` over the actions actually taken (their edges' ``G1``, eq. 8-9),
each step after the exit charged the exit's ``G1`` as the search does (``absorbing="continue"``); windows that
run past an episode cut at ``--max-steps`` are not written (:func:`realised_values`). They measure the played
policy's value, not the search's estimate of it, so set against the root rows they show the search's own bias;

and on every ``--twin-every``-th decision a second, independent search (another generator) from the same root
belief, whose root ``V`` is the row's ``twin``: ``V - twin`` over those rows measures the label noise.

A row carries what :func:`torchact.amortised.rock_step_features` needs (the rover's expected cell, ``P(exit)``,
``P(good)`` per rock, the rocks' cells, ``n``, ``k``, ``r``), so features are computed at training time. The
file is appended episode by episode and a rerun skips the episodes it already holds (resumable).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from problems.rocksample import exit_step_g1, parse_sizes
from torchact.agent import run_episode
from torchact.config import SearchOptions, float_in
from torchact.planners import make_planner
from torchact.search import search

from .data import task_problem

__all__ = ["main", "belief_rows", "parse_sizes", "deep_sibling_sets", "realised_values", "root_bias"]


def belief_rows(belief, sizes: Sequence[int], n: int, k: int) -> dict:
    """The raw RockSample quantities of a factorised belief batch: ``ex, ey`` (expected column / row over the
    grid cells, 0 weight on the exit), ``pexit``, ``good [M, k]``."""
    dense = belief.dense(sizes)
    pos = dense[0].to(torch.float64)                          # [M, n*n + 1]
    cells = torch.arange(n * n)
    ex = pos[:, : n * n] @ (cells % n).to(torch.float64)
    ey = pos[:, : n * n] @ (cells // n).to(torch.float64)
    good = torch.stack([dense[1 + i][:, 1].to(torch.float64) for i in range(k)], 1)
    return {"ex": ex, "ey": ey, "pexit": pos[:, n * n], "good": good}


def realised_values(g: Sequence[float], done: bool, g_exit: float, delta: float, dmax: int) -> np.ndarray:
    """The realised values-to-go of one episode (``--mc``): ``out[t, r - 1] = sum_{j < r} delta^j g[t + j]``
    for ``r = 1 .. dmax``, ``g[t]`` the ``G1`` of the action taken at decision ``t``; past the last decision
    the exit's ``g_exit`` per step if the episode ended there (``done``), else NaN (a cut episode's windows
    that run past the cut have no value). float64 ``[T, dmax]``."""
    g = np.asarray(g, dtype=np.float64)
    T = len(g)
    tail = np.full(dmax, g_exit if done else np.nan)
    ext = np.concatenate([g, tail])
    w = delta ** np.arange(dmax)
    out = np.empty((T, dmax))
    for t in range(T):
        out[t] = np.cumsum(ext[t:t + dmax] * w)
    return out


def deep_sibling_sets(ok: torch.Tensor, parent: torch.Tensor, depth: torch.Tensor, sets: int, deep_max: int,
                      gen: torch.Generator) -> torch.Tensor:
    """The labellable children (``ok [m]``) of up to ``sets`` parents at depths ``1 .. deep_max - 1`` with at
    least two of them: one parent per depth in turn (the shallowest first), each uniform among its depth's."""
    kids = ok.nonzero().flatten()
    par = parent[kids]
    par_ids, counts = torch.unique(par[par >= 0], return_counts=True)
    cand = par_ids[(counts >= 2) & (depth[par_ids] >= 1) & (depth[par_ids] < deep_max)]
    by_depth = [cand[depth[cand] == d] for d in range(1, deep_max)]
    by_depth = [c[torch.randperm(c.numel(), generator=gen)] for c in by_depth if c.numel()]
    chosen: list[int] = []
    j = 0
    while len(chosen) < sets and any(j < c.numel() for c in by_depth):
        chosen += [int(c[j]) for c in by_depth if j < c.numel()][: sets - len(chosen)]
        j += 1
    return kids[torch.isin(par, torch.tensor(chosen, dtype=torch.long))]


def _config(problem, sims: int, epsilon=None):
    """The task search of the labels: the problem's defaults (``epsilon`` overriding its horizon: the labels of
    the seventh landing were made at the then default 0.4, d_max 18; the task default is 0.2 since the eighth)."""
    cfg = SearchOptions(search="sophisticated", simulations=sims,
                        epsilon=epsilon).resolve({**problem.defaults, "seconds": None})
    return dataclasses.replace(cfg, reuse=False)


def label_noise(rows: Sequence[dict]) -> dict:
    """The label noise of the root rows that have a twin (the same belief searched twice, independently):
    per size, ``noise_sd = sd(V - twin) / sqrt(2)`` (one label's noise), the mean gap, and the spread of
    the root labels themselves (their sd over the decisions, and within each ``r``)."""
    out = {}
    for (n, k) in sorted({(r["n"], r["k"]) for r in rows}):
        rs = [r for r in rows if (r["n"], r["k"]) == (n, k) and r["kind"] == "root"]
        tw = [r for r in rs if r.get("twin") is not None]
        if len(tw) < 2:
            continue
        d = torch.tensor([r["V"] - r["twin"] for r in tw], dtype=torch.float64)
        V = torch.tensor([r["V"] for r in rs], dtype=torch.float64)
        out[f"{n}x{k}"] = {"pairs": len(tw), "noise_sd_nats": float(d.std() / 2 ** 0.5),
                           "noise_rms_nats": float(d.pow(2).mean().sqrt() / 2 ** 0.5),
                           "mean_gap_nats": float(d.mean()), "max_abs_gap_nats": float(d.abs().max()),
                           "root_labels": len(rs), "root_V_sd_nats": float(V.std())}
    return out


def root_bias(rows: Sequence[dict]) -> dict:
    """The search's root value against what the played policy then realised from that belief (``--mc`` rows at
    ``r = d_max``): per size, the mean and sd of ``V_root - z`` and its standard error over the episodes (the
    decisions of one episode share their future, so the episode is the unit). Negative: the search expects
    less free energy than its own play realises (optimism: the min over sampled futures, the leaf's values)."""
    by_size: dict = {}
    for r in rows:
        by_size.setdefault((r["n"], r["k"]), []).append(r)
    out = {}
    for (n, k), rs in sorted(by_size.items()):
        z = {(r["seed"], r["t"]): r["V"] for r in rs if r["kind"] == "mc" and r["r"] == r["dmax"]}
        pairs = [(r["seed"], r["t"], r["V"] - z[r["seed"], r["t"]]) for r in rs
                 if r["kind"] == "root" and (r["seed"], r["t"]) in z]
        if len(pairs) < 2:
            continue
        d = torch.tensor([x for _, _, x in pairs], dtype=torch.float64)
        per_ep: dict = {}
        for seed, _, x in pairs:
            per_ep.setdefault(seed, []).append(x)
        ep = torch.tensor([sum(v) / len(v) for v in per_ep.values()], dtype=torch.float64)
        first = torch.tensor([x for _, t, x in pairs if t == 0], dtype=torch.float64)
        out[f"{n}x{k}"] = {"decisions": len(pairs), "episodes": len(per_ep), "mean_nats": float(d.mean()),
                           "sd_nats": float(d.std()),
                           "se_episodes_nats": float(ep.std() / len(ep) ** 0.5) if len(ep) > 1 else float("nan"),
                           "first_decision_mean_nats": float(first.mean())}
    return out


def report(argv: Sequence[str]) -> int:
    """``python -m train.selfplay report --data JSONL [--checkpoint CKPT] [--out JSON]``: the label noise and,
    with a checkpoint, its error on the episodes it held out, per kind of row and per size, beside the
    targets' sd and the RMSE of predicting each ``r``'s mean over the other episodes."""
    from torchact.amortised import load_leaf_checkpoint
    from torchact.sophisticated import horizon_weights

    from .data import label_scale, selfplay_leaves

    p = argparse.ArgumentParser(prog="python -m train.selfplay report")
    p.add_argument("--data", required=True)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--out", default=None)
    p.add_argument("--epsilon", type=float_in("--epsilon", 0, 1), default=None,
                   help="the search's horizon eps (default: the problem's; 0.4 for labels made before the eighth landing)")
    p.add_argument("--c", type=float_in("--c", 0, float("inf")), default=None,
                   help="the task preferences' scale (default: the labels' own, 1 for labels made before the ninth landing)")
    args = p.parse_args(argv)
    with open(args.data) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    rec: dict = {"data": args.data, "rows": len(rows), "episodes": len({r["seed"] for r in rows}),
                 "label_noise": label_noise(rows), "root_bias": root_bias(rows)}
    if args.checkpoint:
        first = rows[0]
        problem = task_problem(first["n"], first["k"], first["seed"], label_scale(first) if args.c is None else args.c)
        cfg = _config(problem, first["sims"], args.epsilon)
        leaf = load_leaf_checkpoint(args.checkpoint, problem, config=cfg)
        held = set(leaf.meta["training"]["heldout_group_ids"])
        h = torch.from_numpy(horizon_weights(cfg.delta, cfg.max_depth))
        errors = {}
        for size in sorted({(r["n"], r["k"]) for r in rows}):
            for kind in ("root", "node"):
                sub = [r for r in rows if (r["n"], r["k"]) == size and r["kind"] == kind]
                if not sub:
                    continue
                tmp = Path(args.data + f".{size[0]}x{size[1]}.{kind}.tmp")
                tmp.write_text("".join(json.dumps(r) + "\n" for r in sub))
                try:
                    d = selfplay_leaves(tmp, max_depth=cfg.max_depth, delta=cfg.delta, kinds=(kind,),
                                        residual_config=cfg if leaf.residual else None, c=problem.params["c"])
                finally:
                    tmp.unlink()
                te = torch.isin(d.group, torch.tensor(sorted(held)))
                if not bool(te.any()):
                    continue
                with torch.inference_mode():
                    pred = leaf.net(d.glob, d.rock).double() * h[cfg.max_depth - d.remaining]
                if d.base is not None:  # the residual form: the rollout leaf's value + the correction
                    pred = pred + d.base
                err = (pred - d.V)[te]
                tr = ~te
                means = {int(r): float(d.V[tr & (d.remaining == r)].mean()) for r in torch.unique(d.remaining[tr])}
                base = torch.tensor([means.get(int(r), float(d.V[tr].mean())) for r in d.remaining[te]],
                                    dtype=torch.float64)
                errors[f"{size[0]}x{size[1]}/{kind}"] = {
                    "heldout_rows": int(te.sum()), "rmse_nats": float(err.pow(2).mean().sqrt()),
                    "mae_nats": float(err.abs().mean()), "target_sd_nats": float(d.V[te].std()),
                    **({} if d.base is None else
                       {"rollout_rmse_nats": float((d.base - d.V)[te].pow(2).mean().sqrt())}),
                    "per_r_mean_rmse_nats": float((base - d.V[te]).pow(2).mean().sqrt())}
        rec.update(checkpoint=args.checkpoint, heldout_seeds=sorted(held), errors=errors)
    text = json.dumps(rec, indent=1)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["report"]:
        return report(argv[1:])
    p = argparse.ArgumentParser(prog="python -m train.selfplay", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="JSONL of labels (appended; episodes already there are skipped)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=5000, help="episode i: layout and environment seed --seed + i")
    p.add_argument("--sizes", default="7x8", help="RockSample sizes NxK, comma-separated, cycled per episode")
    p.add_argument("--sims", type=int, default=1000, help="simulations per search (default 1000)")
    p.add_argument("--per-decision", type=int, default=6, help="inner nodes labelled per decision (default 6)")
    p.add_argument("--min-visits", type=int, default=20, help="an inner node's visits to be labelled (default 20)")
    p.add_argument("--siblings", action="store_true",
                   help="also label every child of the root with --min-visits visits (kind child)")
    p.add_argument("--deep-sets", type=int, default=0,
                   help="also label the children of this many inner nodes at depths 1 .. --deep-max - 1 (kind child)")
    p.add_argument("--deep-max", type=int, default=6, help="the deepest sibling set's depth (default 6)")
    p.add_argument("--twin-every", type=int, default=3, help="a second search every this many decisions (0: none)")
    p.add_argument("--explore", type=float, default=0.1)
    p.add_argument("--max-steps", type=int, default=60)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--epsilon", type=float_in("--epsilon", 0, 1), default=None,
                   help="the search's horizon eps (default: the problem's)")
    p.add_argument("--c", type=float_in("--c", 0, float("inf")), default=None,
                   help="the task preferences' scale (default: the problem's, 3; each row records it)")
    p.add_argument("--checkpoint", default=None,
                   help="the agent's leaf: a leaf checkpoint (the learned search labels itself: AlphaZero's loop; "
                        "default the rollout leaf)")
    p.add_argument("--mix", type=float, default=1.0, help="with --checkpoint: the mixed leaf's weight on the net")
    p.add_argument("--mc", action="store_true",
                   help="also write the realised values-to-go of every decision's root belief (kind mc), r = 1 .. d_max")
    args = p.parse_args(argv)
    try:
        sizes = parse_sizes(args.sizes)
    except ValueError as e:
        p.error(str(e))
    for name in ("episodes", "sims", "per_decision", "min_visits", "max_steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    if args.deep_sets < 0 or args.deep_max < 2:
        p.error("--deep-sets must be >= 0 and --deep-max >= 2")
    if args.twin_every < 0 or not 0 <= args.explore <= 1:
        p.error("--twin-every must be >= 0 and --explore in [0, 1]")
    if args.mix != 1.0 and not args.checkpoint:
        p.error("--mix weighs a learned leaf: give its --checkpoint")
    torch.set_num_threads(args.threads)
    leaf = None
    if args.checkpoint:
        from torchact.amortised import load_leaf_checkpoint
        first = task_problem(sizes[0][0], sizes[0][1], args.seed, args.c)
        try:
            leaf = load_leaf_checkpoint(args.checkpoint, first,
                                        config=_config(first, args.sims, args.epsilon)).set_mix(args.mix)
        except ValueError as e:
            p.error(str(e))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if out.is_file():
        with out.open() as f:
            done = {json.loads(line)["seed"] for line in f if line.strip()}
    t_start = time.perf_counter()
    with out.open("a") as fh:
        for i in range(args.episodes):
            seed = args.seed + i
            if seed in done:
                continue
            n, k = sizes[i % len(sizes)]
            problem = task_problem(n, k, seed, args.c)
            rocks = [list(map(int, r)) for r in problem.params["layout_cells"]["rocks"]]
            cfg = _config(problem, args.sims, args.epsilon)
            dmax = cfg.max_depth
            ev = None if leaf is None else leaf.for_problem(problem)
            planner = make_planner("act", problem, cfg, ev)
            gen = torch.Generator().manual_seed(seed * 7919 + 1)
            rows: list[dict] = []
            step = [0]
            taken: list[float] = []   # --mc: the G1 of each decision's action (after --explore)

            class Agent:  # the search's own action, or with probability explore a random expanded one
                def plan(self, belief, *, generator, **kw):
                    res = planner.plan(belief, generator=generator, **kw)
                    t = res.tree
                    m = t.num_nodes
                    ok = (~t.terminal[:m]) & (t.visits[:m] >= args.min_visits) & (t.depth[:m] > 0)
                    cand = ok.nonzero().flatten()
                    pick = cand[torch.randperm(cand.numel(), generator=gen)[: args.per_decision]]
                    kinds = ["root"] + ["node"] * pick.numel()
                    parent = torch.full((m,), -1, dtype=torch.long)   # a node's parent node (the root: -1)
                    pe = t.parent_edge[1:m]
                    parent[1:] = torch.where(pe >= 0, t.e_node[pe.clamp_min(0)], -1)
                    if args.siblings:
                        kids = (ok & (t.depth[:m] == 1)).nonzero().flatten()
                        kids = kids[~torch.isin(kids, pick)]   # a child drawn above is labelled once
                        pick = torch.cat([pick, kids])
                        kinds += ["child"] * kids.numel()
                    if args.deep_sets:
                        kids = deep_sibling_sets(ok, parent, t.depth[:m], args.deep_sets, args.deep_max, gen)
                        kids = kids[~torch.isin(kids, pick)]
                        pick = torch.cat([pick, kids])
                        kinds += ["child"] * kids.numel()
                    ids = torch.cat([torch.zeros(1, dtype=torch.long), pick])
                    raw = belief_rows(t.read_beliefs(ids), problem.model.sizes, n, k)
                    twin = None
                    if args.twin_every and step[0] % args.twin_every == 0:
                        g2 = torch.Generator().manual_seed(seed * 7919 + 2 + step[0])
                        twin = float(search(problem.model, belief, config=cfg, generator=g2, evaluator=ev,
                                            prior=problem.prior).stats["root_G"])
                    for j, node in enumerate(ids.tolist()):
                        rows.append({"seed": seed, "n": n, "k": k, "t": step[0], "kind": kinds[j],
                                     "r": dmax - int(t.depth[node]), "V": float(t.V[node]),
                                     "visits": float(t.visits[node]) if j else float(res.stats["simulations"]),
                                     "ex": float(raw["ex"][j]), "ey": float(raw["ey"][j]),
                                     "pexit": float(raw["pexit"][j]), "good": [round(float(x), 6) for x in raw["good"][j]],
                                     "twin": twin if j == 0 else None, "parent": int(parent[node])})
                    step[0] += 1
                    if args.explore > 0 and float(torch.rand((), generator=gen)) < args.explore:
                        allowed = (res.policy > 0).nonzero().flatten()
                        res.action = int(allowed[torch.randint(allowed.numel(), (), generator=gen)])
                    if args.mc:
                        e = int(t.edge[0, res.action])
                        if e < 0:   # never: the action is the search's or an expanded one
                            raise RuntimeError(f"--mc: the root edge of action {res.action} was not expanded")
                        taken.append(float(t.G1[e]))
                    return res

            rec = run_episode(problem.env, problem.model, Agent(), seed=seed, max_steps=args.max_steps)
            if args.mc:
                z = realised_values(taken, rec.done, exit_step_g1(problem.model, n), cfg.delta, dmax)
                for root in [r for r in rows if r["kind"] == "root"]:
                    for r_left in range(1, dmax + 1):
                        v = z[root["t"], r_left - 1]
                        if np.isfinite(v):
                            rows.append({**root, "kind": "mc", "r": r_left, "V": float(v), "twin": None})
            episode_return = rec.to_dict()["discounted_return"]   # once, not per row
            for r in rows:
                r.update(rocks=rocks, dmax=dmax, sims=args.sims, c=problem.params["c"],
                         leaf=None if leaf is None else {"checkpoint": args.checkpoint, "mix": args.mix},
                         episode_return=episode_return)
                fh.write(json.dumps(r) + "\n")
            fh.flush()
            if not args.quiet:
                print(f"episode {i} seed {seed} RS({n},{k}): {len(rows)} labels, {step[0]} decisions, "
                      f"ADR {rows[-1]['episode_return']:.2f}, {time.perf_counter() - t_start:.0f} s", file=sys.stderr,
                      flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
