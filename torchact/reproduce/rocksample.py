"""RockSample (section 4.3): Fig. 7 (ADR vs time step), Fig. 8 (ADR vs epsilon, kappa), note 3, readings table.

``python -m torchact.reproduce rocksample [--parts main,eps,kappa,readings] [--episodes N] ...`` runs AcT
episodes and appends one JSON object per episode to ``docs/results/rocksample_<part>_paper.jsonl`` (the
section 4.3 heuristic rule; ``--heuristic-rule legacy`` uses the untagged files of the first rule; a rerun
skips episodes already there, so a long run can be stopped and resumed), then writes
``rocksample.json`` (every summary), ``rocksample_table.md`` (the README table) and the PNGs
``rocksample_fig7.png`` and ``rocksample_fig8.png`` from whatever the JSONL files hold.

Parts:
  main      RS(7,8) and RS(11,11), with the heuristic (epsilon 0.4) and without it (note 3: epsilon 0.7 on
            (7,8), 0.9 on (11,11)); ``--episodes`` each.
  eps       with the heuristic, epsilon in {0.4, ..., 0.9} (kappa 1); ``--sweep-episodes`` each.
  kappa     with the heuristic, kappa in {1, 5, 10} (epsilon 0.4); ``--sweep-episodes`` each.
  readings  RS(7,8) with the heuristic: root_action x backup x absorbing (8 combinations);
            ``--readings-episodes`` each.
Everything else is the problem's default (delta 0.95, the paper's budget, batch 16, root rule ``efe``, the
section 4.3 heuristic rule ``paper``, c = 1).

Tools (each prints and exits): ``--summarise FILE.jsonl ... [--paired-with REF.jsonl]`` tabulates runner
JSONL files (``python -m torchact.run rocksample ... --out FILE``); ``--g-table`` prints the one-step G of
sample / move / check against P(good) and c; ``--root-children FILE.jsonl STEP`` replays a recorded
episode and prints the root's children after one decision.
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import time
from typing import Optional

import torch

import problems
from problems.rocksample import parse_sizes
from torchact.agent import run_episode
from torchact.search import ActPlanner
from torchact.search_base import SearchConfig
from torchact.reproduce import check_outputs, open_output, save_figure

EPSILONS = (0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
KAPPAS = (1.0, 5.0, 10.0)
NOTE3_EPS = {(7, 8): 0.7, (11, 11): 0.9}
PAPER = {  # section 4.3 and note 3: (ADR, sd, steps, simulations per episode)
    ((7, 8), True): (18.35, 4.17, 38.92, 52672.5),
    ((11, 11), True): (15.71, 3.86, 74.93, 238461.0),
    ((7, 8), False): (13.4251, 5.89, None, None),
    ((11, 11), False): (6.15488, 3.82329, None, None),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m torchact.reproduce rocksample", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--parts", default="main", help="comma-separated: main, eps, kappa, readings")
    p.add_argument("--sizes", default="7x8,11x11", help="comma-separated NxK (default 7x8,11x11)")
    p.add_argument("--episodes", type=int, default=100, help="episodes per main row")
    p.add_argument("--sweep-episodes", type=int, default=10, help="episodes per sweep point")
    p.add_argument("--readings-episodes", type=int, default=30, help="episodes per readings combination")
    p.add_argument("--combos", default="all",
                   help="readings part: comma-separated ROOT/BACKUP/ABSORBING (e.g. efe/mean/terminal), or all")
    p.add_argument("--model", default="unfactorised", choices=("unfactorised", "factorised"))
    p.add_argument("--layout", default="standard", choices=("standard", "random"),
                   help="standard layouts, or a random layout per episode (seeded by the episode's seed)")
    p.add_argument("--c", type=float, default=1.0, help="preference scale c of C = [c, -c]")
    p.add_argument("--heuristic-rule", default="paper", choices=("paper", "legacy"),
                   help="the heuristic's rule (problems/rocksample.py); records without one are 'legacy'")
    p.add_argument("--batch", type=int, default=None, help="K (default: the problem's)")
    p.add_argument("--sims", type=int, default=None, help="simulations per decision (default: the paper's)")
    p.add_argument("--heuristic-only", action="store_true", help="main part: only the rows with the heuristic")
    p.add_argument("--no-heuristic-only", action="store_true", help="main part: only the rows without it")
    p.add_argument("--seed", type=int, default=0, help="first seed; episode i uses seed + i")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a loaded machine)")
    p.add_argument("--out", default="docs/results", help="output folder")
    p.add_argument("--report-only", action="store_true", help="only rebuild JSON/PNG/table from the JSONL files")
    p.add_argument("--summarise", nargs="+", metavar="FILE.jsonl", default=None,
                   help="print a markdown table of runner JSONL files (python -m torchact.run ... --out FILE) "
                        "and exit; with --paired-with, the paired difference on the seeds both files hold")
    p.add_argument("--g-table", action="store_true",
                   help="print G(sample), G(move), G(check) on rock 0's cell of RS(7,8) against P(good) for "
                        "c in {1, 3, 5, 10} (the other rocks at 1/2) and exit")
    p.add_argument("--root-children", nargs=2, metavar=("FILE.jsonl", "STEP"), default=None,
                   help="replay the first episode of a runner JSONL file of RS(7,8) with the heuristic to STEP, "
                        "plan once with the file's c and print the root's children (visits, running-mean G, "
                        "G of the node alone) and exit")
    p.add_argument("--paired-with", metavar="FILE.jsonl", default=None,
                   help="with --summarise: the reference file of the paired differences")
    return p


def _tag(rule: str) -> str:
    """File-name tag of a heuristic rule: the part files before issue 12 (no tag) hold the legacy rule's
    episodes, so the section 4.3 rule's go to ``rocksample_<part>_paper.jsonl`` and never mix with them."""
    return "" if rule == "legacy" else f"_{rule}"


def _key(d: dict) -> tuple:
    # records written before issue 12 carry no heuristic_rule: they used the first rule ("legacy")
    return (d["n"], d["k"], d["heuristic"], d["epsilon"], d["kappa"], d["root_action"], d["backup"],
            d["absorbing"], d["c"], d["model"], d["layout"], d["seed"], d.get("heuristic_rule", "legacy"))


def _done(path: str) -> set:
    if not os.path.exists(path):
        return set()
    out = set()
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                out.add(_key(json.loads(line)))
    return out


def run_condition(path: str, *, n: int, k: int, heuristic: bool, episodes: int, args, **over) -> None:
    """Run (or resume) ``episodes`` episodes of one condition, appending to ``path``."""
    done = _done(path)
    problem = None
    for i in range(episodes):
        seed = args.seed + i
        opts = dict(n=n, k=k, model=args.model, heuristic=heuristic, c=args.c, layout=args.layout,
                    heuristic_rule=args.heuristic_rule)
        if args.layout == "random":
            opts["layout_seed"] = seed
        if problem is None or args.layout == "random":
            problem = problems.make("rocksample", **opts)
        kw = {k_: v for k_, v in problem.defaults.items() if k_ in SearchConfig.__dataclass_fields__}
        if args.batch:
            kw["batch"] = args.batch
        if args.sims:
            kw["simulations"] = args.sims
        kw.update(over)
        cfg = SearchConfig(**kw)
        meta = {"n": n, "k": k, "heuristic": heuristic, "epsilon": cfg.epsilon, "kappa": cfg.kappa,
                "root_action": cfg.root_action, "backup": cfg.backup, "absorbing": cfg.absorbing, "c": args.c,
                "model": args.model, "layout": args.layout, "greedy": cfg.greedy, "seed": seed,
                "heuristic_rule": args.heuristic_rule}
        if _key(meta) in done:
            continue
        planner = ActPlanner(problem.model, cfg, prior=problem.prior)
        t0 = time.perf_counter()
        rec = run_episode(problem.env, problem.model, planner, seed=seed, max_steps=problem.max_steps)
        d = {**meta, "batch": cfg.batch, "simulations_per_decision": cfg.simulations, "delta": cfg.delta,
             "threads": torch.get_num_threads(), "wall_s": time.perf_counter() - t0, **rec.to_dict()}
        with open(path, "a") as f:
            f.write(json.dumps(d) + "\n")
        print(f"[{os.path.basename(path)}] RS({n},{k}) h={heuristic} eps={cfg.epsilon} kappa={cfg.kappa} "
              f"{cfg.root_action}/{cfg.backup}/{cfg.absorbing} seed {seed}: ADR {rec.discounted_return:.2f} "
              f"in {rec.steps} steps, {d['wall_s']:.1f} s", flush=True)


# ------------------------------------------------------------------------------------------------ report
def _load(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    out, seen = [], set()
    with open(path) as f:
        for line in f:
            if line.strip():
                d = json.loads(line)
                if _key(d) not in seen:  # an episode written twice (two runs at once) counts once
                    seen.add(_key(d))
                    out.append(d)
    return out


def summarise(rows: list[dict]) -> dict:
    N = len(rows)
    r = [x["discounted_return"] for x in rows]
    mean = sum(r) / N
    sd = math.sqrt(sum((v - mean) ** 2 for v in r) / (N - 1)) if N > 1 else 0.0
    steps = sum(x["steps"] for x in rows)
    return {"episodes": N, "adr_mean": mean, "adr_sd": sd, "adr_se": sd / math.sqrt(N) if N > 1 else 0.0,
            "steps_mean": steps / N, "simulations_per_episode": sum(x["simulations"] for x in rows) / N,
            "seconds_per_decision": sum(x["seconds"] for x in rows) / max(steps, 1),
            "seconds_per_episode": sum(x["seconds"] for x in rows) / N,
            "exited": sum(bool(x["done"]) for x in rows) / N}


def _groups(rows: list[dict], fields: tuple[str, ...]) -> dict:
    out: dict = {}
    for x in rows:
        out.setdefault(tuple(x[f] for f in fields), []).append(x)
    return out


def adr_by_step(rows: list[dict], delta: float = 0.95, T: Optional[int] = None) -> list[float]:
    """Fig. 7: mean over episodes of ``sum_{tau <= t} delta^tau r(tau)`` for t = 0..T-1 (ended episodes hold)."""
    T = T or max(len(x["rewards"]) for x in rows)
    acc = [0.0] * T
    for x in rows:
        s = 0.0
        for t in range(T):
            if t < len(x["rewards"]):
                s += delta ** t * x["rewards"][t]
            acc[t] += s
    return [a / len(rows) for a in acc]


def report(out: str, tag: str = "") -> dict:
    """Summaries, table and figures of the part files ``rocksample_<part><tag>.jsonl`` (``tag``: :func:`_tag`)."""
    res: dict = {"main": [], "eps": [], "kappa": [], "readings": []}
    main = _load(os.path.join(out, f"rocksample_main{tag}.jsonl"))
    rd = _load(os.path.join(out, f"rocksample_readings{tag}.jsonl"))
    # readings episodes with the mean backup and terminal absorbing states, kappa 1 and epsilon 0.4 are
    # main-row episodes of that root rule (same config), and the other way round
    seen_main = {_key(x) for x in main}
    main_all = main + [x for x in rd if x["backup"] == "mean" and x["absorbing"] == "terminal"
                       and x["epsilon"] == 0.4 and x["kappa"] == 1.0 and _key(x) not in seen_main]
    fields = ("n", "k", "heuristic", "epsilon", "model", "c", "root_action")
    for (n, k, h, eps, model, c, ra), rows in sorted(_groups(main_all, fields).items()):
        s = summarise(rows)
        s.update(n=n, k=k, heuristic=h, epsilon=eps, model=model, c=c, root_action=ra,
                 adr_by_step=adr_by_step(rows))
        res["main"].append(s)
    for part, field in (("eps", "epsilon"), ("kappa", "kappa")):
        rows_all = _load(os.path.join(out, f"rocksample_{part}{tag}.jsonl"))
        for (n, k, v), rows in sorted(_groups(rows_all, ("n", "k", field)).items()):
            s = summarise(rows)
            s.update(n=n, k=k, **{field: v})
            res[part].append(s)
    # the main rows with the heuristic are the default combination's episodes too (same config and seeds)
    seen = {_key(x) for x in rd}
    kinds = {(x["n"], x["k"], x["c"], x["model"], x["layout"]) for x in rd}
    for x in main:
        if x["heuristic"] and x["epsilon"] == 0.4 and x["kappa"] == 1.0 and _key(x) not in seen \
                and (x["n"], x["k"], x["c"], x["model"], x["layout"]) in kinds:
            rd.append(x)
            seen.add(_key(x))
    for (ra, bk, ab), rows in sorted(_groups(rd, ("root_action", "backup", "absorbing")).items()):
        s = summarise(rows)
        s.update(root_action=ra, backup=bk, absorbing=ab, n=rows[0]["n"], k=rows[0]["k"])
        res["readings"].append(s)
    with open_output(os.path.join(out, f"rocksample{tag}.json")) as f:
        json.dump(res, f, indent=1)
    _table(res, out, tag)
    _plots(res, out, tag)
    return res


def _table(res: dict, out: str, tag: str = "") -> None:
    lines = ["| problem | heuristic | epsilon | episodes | ADR mean ± sd (± s.e.) | steps | simulations/episode | "
             "s/decision | paper ADR ± sd | paper steps | paper simulations |", "|" + "---|" * 11]
    for s in res["main"]:
        p = PAPER.get(((s["n"], s["k"]), s["heuristic"]), (None,) * 4)
        ps = f"{p[0]:.2f} ± {p[1]:.2f}" if p[0] is not None else ""
        lines.append(f"| RS({s['n']},{s['k']}) {s['model']}, c={s['c']:g}, root {s['root_action']} | "
                     f"{'yes' if s['heuristic'] else 'no'} | "
                     f"{s['epsilon']} | {s['episodes']} | {s['adr_mean']:.2f} ± {s['adr_sd']:.2f} (± {s['adr_se']:.2f}) "
                     f"| {s['steps_mean']:.1f} | {s['simulations_per_episode']:.0f} | {s['seconds_per_decision']:.3f} "
                     f"| {ps} | {p[2] or ''} | {p[3] or ''} |")
    if res["readings"]:
        lines += ["", "| root_action | backup | absorbing | episodes | ADR mean ± sd (± s.e.) | steps | exited |",
                  "|" + "---|" * 7]
        for s in res["readings"]:
            lines.append(f"| {s['root_action']} | {s['backup']} | {s['absorbing']} | {s['episodes']} | "
                         f"{s['adr_mean']:.2f} ± {s['adr_sd']:.2f} (± {s['adr_se']:.2f}) | {s['steps_mean']:.1f} | "
                         f"{s['exited']:.2f} |")
    for part, field in (("eps", "epsilon"), ("kappa", "kappa")):
        if res[part]:
            lines += ["", f"| problem | {field} | episodes | ADR mean ± sd (± s.e.) | steps |", "|" + "---|" * 5]
            for s in res[part]:
                lines.append(f"| RS({s['n']},{s['k']}) | {s[field]} | {s['episodes']} | {s['adr_mean']:.2f} ± "
                             f"{s['adr_sd']:.2f} (± {s['adr_se']:.2f}) | {s['steps_mean']:.1f} |")
    with open_output(os.path.join(out, f"rocksample_table{tag}.md")) as f:
        f.write("\n".join(lines) + "\n")


def _plots(res: dict, out: str, tag: str = "") -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # optional dependency
        print("matplotlib is not installed: skipping the PNGs (pip install matplotlib)")
        return
    if res["main"]:
        fig, ax = plt.subplots(figsize=(6, 4))
        for s in res["main"]:
            lab = (f"RS({s['n']},{s['k']}) {'heuristic' if s['heuristic'] else 'no heuristic'}, root "
                   f"{s['root_action']} (N={s['episodes']})")
            ax.plot(range(len(s["adr_by_step"])), s["adr_by_step"], label=lab)
        ax.set_xlabel("time step")
        ax.set_ylabel("ADR (discounted reward so far)")
        ax.set_title("Fig. 7: AcT on RockSample")
        ax.legend(fontsize=7)
        fig.tight_layout()
        save_figure(fig, os.path.join(out, f"rocksample_fig7{tag}.png"), dpi=120)
        plt.close(fig)
    if res["eps"] or res["kappa"]:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
        for ax, part, field in ((axes[0], "eps", "epsilon"), (axes[1], "kappa", "kappa")):
            for key, rows in sorted(_groups(res[part], ("n", "k")).items()):
                xs = [r[field] for r in rows]
                ax.errorbar(xs, [r["adr_mean"] for r in rows], yerr=[r["adr_se"] for r in rows], marker="o",
                            capsize=3, label=f"RS{key} (N={min(r['episodes'] for r in rows)}/point)")
            ax.set_xlabel(field)
            ax.set_ylabel("ADR")
            ax.legend(fontsize=7)
        axes[0].set_title("Fig. 8A: ADR vs epsilon (kappa 1)")
        axes[1].set_title("Fig. 8B: ADR vs kappa (epsilon 0.4)")
        fig.tight_layout()
        save_figure(fig, os.path.join(out, f"rocksample_fig8{tag}.png"), dpi=120)
        plt.close(fig)


def _runner_rows(path: str) -> list[dict]:
    """Episodes of a runner JSONL file (``python -m torchact.run ... --out path``), one per seed."""
    rows: dict = {}
    with open(path) as f:
        for line in f:
            if line.strip():
                d = json.loads(line)
                rows.setdefault(d["seed"], d)
    return [rows[s_] for s_ in sorted(rows)]


def _checks_on_cell(path: str, rows: list[dict]) -> str:
    """Checks per episode taken on the checked rock's own cell, replaying the moves on the layout named by
    the file's sidecar config (``?`` without one, or for random layouts)."""
    from problems.rocksample import action_names, standard_layout
    try:
        flags = json.load(open(path + ".config.json"))["flags"]
        if flags.get("p_layout", "standard") != "standard":
            return "?"
        lay = standard_layout(int(flags["p_n"]), int(flags["p_k"]))
    except (OSError, KeyError, ValueError):
        return "?"
    moves = dict(zip(action_names(lay.k)[:4], ((0, 1), (0, -1), (1, 0), (-1, 0))))
    total = 0
    for x in rows:
        px, py = lay.start
        for a in x["actions"]:
            if a in moves:
                px = min(max(px + moves[a][0], 0), lay.n - 1)   # east off the grid ends the episode
                py = min(max(py + moves[a][1], 0), lay.n - 1)
            elif a.startswith("check"):
                total += lay.rocks[int(a.split("-")[1])] == (px, py)
    return f"{total / len(rows):.1f}"


def summarise_files(paths: list[str], paired_with: Optional[str] = None) -> str:
    """A markdown table of runner JSONL files: ADR mean ± sd (± s.e.), steps, simulations per episode,
    seconds per decision, checks, bad samples (reward -10) and good rocks left at the end per episode, and the
    paired difference ``file - paired_with`` (mean ± s.e. over the seeds both hold)."""
    ref = {d["seed"]: d for d in _runner_rows(paired_with)} if paired_with else {}
    head = ("| file | episodes | ADR mean ± sd (± s.e.) | steps | simulations/episode | s/decision | "
            "checks/ep (on the rock's cell) | bad samples/ep | good rocks left/ep | exited |")
    lines = [head + (" paired − ref (± s.e., N) |" if paired_with else ""),
             "|" + "---|" * (10 + bool(paired_with))]
    for path in paths:
        rows = _runner_rows(path)
        m = summarise(rows)
        bad = sum(x["rewards"].count(-10.0) for x in rows) / len(rows)
        left = sum(x.get("rocks_left_good", 0) for x in rows) / len(rows)
        checks = sum(sum(a.startswith("check") for a in x["actions"]) for x in rows) / len(rows)
        on_cell = _checks_on_cell(path, rows)
        line = (f"| {os.path.basename(path)} | {m['episodes']} | {m['adr_mean']:.2f} ± {m['adr_sd']:.2f} "
                f"(± {m['adr_se']:.2f}) | {m['steps_mean']:.1f} | {m['simulations_per_episode']:.0f} | "
                f"{m['seconds_per_decision']:.3f} | {checks:.1f} ({on_cell}) | {bad:.2f} | {left:.2f} | "
                f"{m['exited']:.2f} |")
        if paired_with:
            diff = [x["discounted_return"] - ref[x["seed"]]["discounted_return"] for x in rows if x["seed"] in ref]
            N = len(diff)
            mu = sum(diff) / N if N else float("nan")
            se = math.sqrt(sum((v - mu) ** 2 for v in diff) / (N - 1) / N) if N > 1 else float("nan")
            line += f" {mu:+.2f} ± {se:.2f} ({N}) |"
        lines.append(line)
    return "\n".join(lines)


def g_table(cs=(1.0, 3.0, 5.0, 10.0), ps=(0.3, 0.5, 0.7, 0.9, 0.99, 0.999)) -> str:
    """One-step ``G`` of ``sample``, ``north`` (a move) and ``check-0`` on rock 0's cell of RS(7,8), against
    ``P(rock 0 good)`` (the other rocks at 1/2), for each preference scale ``c``: a markdown table."""
    from problems.rocksample import NORTH, SAMPLE, build_factorised, standard_layout
    from torchact.efe import efe, propagate
    lay = standard_layout(7, 8)
    cell = lay.cell(*lay.rocks[0])
    lines = ["| c | " + " | ".join(f"P = {p}" for p in ps) + " |", "|---|" + "---|" * len(ps)]
    for c in cs:
        m = build_factorised(lay, c)
        cells = []
        for p in ps:
            d = [torch.nn.functional.one_hot(torch.tensor([cell]), lay.n ** 2 + 1).double(),
                 torch.tensor([[1 - p, p]], dtype=torch.float64)]
            d += [torch.tensor([[0.5, 0.5]], dtype=torch.float64)] * (lay.k - 1)
            b = m.belief_from_dense(d)
            g = []
            for u in (SAMPLE, NORTH, 5):
                a = torch.tensor([u])
                g.append(float(efe(m, b, a, propagate(m, b, a))))
            cells.append("/".join(f"{v:.2f}" for v in g))
        lines.append(f"| {c:g} | " + " | ".join(cells) + " |")
    return "G(sample)/G(move)/G(check-0), nats, lower is better\n\n" + "\n".join(lines)


def root_children(path: str, step: int) -> str:
    """Replay the first episode of a runner JSONL file (RS(7,8), heuristic, the file's ``c``, the problem's
    search defaults) up to ``step``, plan once and list the root's children: visits ``N``, Algorithm 1's
    running mean ``G = G_sum / N`` and the node's own ``G``. The planner is seeded with 0."""
    from problems.rocksample import SAMPLE as SAMPLE_ACTION
    from torchact.efe import perceive
    side = json.load(open(path + ".config.json"))["flags"]
    rec = _runner_rows(path)[0]
    p = problems.make("rocksample", heuristic=True, c=float(side["p_c"]), heuristic_rule=side["p_heuristic_rule"])
    m = p.model
    b = perceive(m, m.initial_belief(), None, p.env.reset(int(rec["seed"])))
    for a in rec["actions"][:step]:
        u = m.actions.index(a)
        b = perceive(m, b, u, p.env.step(u).observation)
    pos, pg = p.prior.marginals(b)
    cfg = SearchConfig(**{k_: v for k_, v in p.defaults.items() if k_ in SearchConfig.__dataclass_fields__})
    res = ActPlanner(m, cfg, prior=p.prior).plan(b, generator=torch.Generator().manual_seed(0))
    T = res.tree
    out = [f"seed {rec['seed']}, c = {side['p_c']}, step {step}: rover at {(p.env.x, p.env.y)}, "
           f"P(good) = {[round(float(v), 3) for v in pg[0]]}",
           "| action | N | running-mean G | G(node) | its `sample` child: N, G(node) |", "|---|---|---|---|---|"]
    for u in range(m.num_actions):
        i = int(T.children[0, u])
        if i >= 0:
            j = int(T.children[i, SAMPLE_ACTION])
            grand = f"{int(T.visits[j])}, {float(T.G_node[j]):.3f}" if j >= 0 else "—"
            out.append(f"| {m.actions[u]} | {int(T.visits[i])} | {float(T.G_sum[i] / T.visits[i]):.3f} | "
                       f"{float(T.G_node[i]):.3f} | {grand} |")
    return "\n".join(out + [f"chosen: {m.actions[res.action]}"])


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    if args.summarise:
        print(summarise_files(args.summarise, args.paired_with))
        return 0
    if args.root_children:
        torch.set_num_threads(args.threads)
        print(root_children(args.root_children[0], int(args.root_children[1])))
        return 0
    if args.g_table:
        torch.set_num_threads(args.threads)
        print(g_table())
        return 0
    torch.set_num_threads(args.threads)
    tag = _tag(args.heuristic_rule)
    check_outputs(*[os.path.join(args.out, f"rocksample{x}{tag}.{e}") for x, e in
                    (("", "json"), ("_table", "md"), ("_fig7", "png"), ("_fig8", "png"))])  # before the work
    os.makedirs(args.out, exist_ok=True)
    parts = [p for p in args.parts.split(",") if p]
    bad = sorted(set(parts) - {"main", "eps", "kappa", "readings"})
    if bad:
        raise SystemExit(f"unknown part(s) {bad}; parts are main, eps, kappa, readings")
    sizes = parse_sizes(args.sizes)  # a ValueError: one line and status 2 (torchact.reproduce.run)
    if not args.report_only:
        for part in parts:
            path = os.path.join(args.out, f"rocksample_{part}{_tag(args.heuristic_rule)}.jsonl")
            for n, k in sizes:
                if part == "main":
                    hs = [True] if args.heuristic_only else [False] if args.no_heuristic_only else [True, False]
                    for h in hs:
                        eps = 0.4 if h else NOTE3_EPS.get((n, k), 0.7)
                        run_condition(path, n=n, k=k, heuristic=h, episodes=args.episodes, args=args, epsilon=eps)
                elif part == "eps":
                    for e in EPSILONS:
                        run_condition(path, n=n, k=k, heuristic=True, episodes=args.sweep_episodes, args=args,
                                      epsilon=e, kappa=1.0)
                elif part == "kappa":
                    for kp in KAPPAS:
                        run_condition(path, n=n, k=k, heuristic=True, episodes=args.sweep_episodes, args=args,
                                      epsilon=0.4, kappa=kp)
                elif part == "readings":
                    combos = list(itertools.product(("visits", "efe"), ("mean", "sum"), ("terminal", "continue")))
                    if args.combos != "all":
                        combos = [tuple(c.split("/")) for c in args.combos.split(",")]
                    for ra, bk, ab in combos:
                        run_condition(path, n=n, k=k, heuristic=True, episodes=args.readings_episodes, args=args,
                                      root_action=ra, backup=bk, absorbing=ab)
    res = report(args.out, _tag(args.heuristic_rule))
    print(open(os.path.join(args.out, f"rocksample_table{_tag(args.heuristic_rule)}.md")).read())
    return 0
