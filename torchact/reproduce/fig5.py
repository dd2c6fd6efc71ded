"""Fig. 5: UCT, AcT and FE on the deceptive binary tree (D = 10, 100, 1000): occupied state vs simulations.

For every planner and depth D, ``--executions`` independent searches from the root, each with up to
``--sims`` simulations. After ``n`` simulations (``n`` on a grid of checkpoints) an execution *occupies*
the state reached by following the planner's preferred child from the root of its search tree until the
tree ends (AcT/FE: the child of lowest path-integrated G, its ``root_action="efe"`` rule applied at every
node; UCT: the most visited child). Over the executions we report, per checkpoint, the mode of the
occupied state, its occupancy probability and the mean failure rate ``(D - d)/D`` of the occupied depth
``d`` (docs/traps.md gives the definitions and the reasons).

AcT/FE searches are the library's :func:`torchact.search.search` (``batch=1, expand="one"`` is exactly
Algorithm 1); a checkpoint ``n`` is a search with budget ``n`` from the same seed, which with ``batch=1``
is the first ``n`` simulations of the longer search. UCT (:mod:`torchact.uct`) reports every checkpoint
from one search.

With ``--closed-loop`` the checkpoints are simulations *per decision* instead: each execution runs one
episode per budget ``n`` (plan with ``n`` simulations, act in the environment, re-plan from the new state,
until a leaf) and occupies the state where the episode ends.

    python -m torchact.reproduce fig5 --executions 1000 --sims 5000          # the paper's settings
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections import Counter
from typing import Optional, Sequence

import torch

import problems as problem_registry
from torchact.model import Belief, GenerativeModel
from torchact.search import search
from torchact.search_base import SearchConfig
from torchact.tree import ROOT, UNVISITED, Tree
from torchact.uct import NO_CHILD, UCTConfig, UCTPlanner, UCTTree
from torchact.reproduce import check_outputs, open_output, save_figure

__all__ = ["IdentityEFE", "act_occupied_node", "uct_occupied_node", "node_state", "run_fig5", "main",
           "checkpoint_grid"]

PLANNERS = ("uct", "act", "fe", "uct-discounted")


class IdentityEFE:
    """Eq. (8) for models whose every modality is the identity on one factor (``A = I``, as in both traps).

    With ``o = A x = x`` and ``H = 0``: ``G = sum_m sum_s x(s) (ln x(s) - ln C_m(s))``, summed over the
    belief's support only, so a 262,143-state point mass costs O(1) instead of a dense 262,143-outcome
    vector (the generic :class:`~torchact.evaluators.ExactEFE` builds ``o`` densely). It returns the same
    numbers as ``ExactEFE`` (tested), with ``ln`` of the same floor ``1e-16``.
    """

    name = "identity"

    def __init__(self, model: GenerativeModel):
        for m, cond in zip(model.modalities, model.A):
            S = model.sizes[cond.parents[0]]
            ok = (len(cond.parents) == 1 and not m.pre_action and cond.table.index.shape[-1] == 1
                  and cond.table.child_size == S and not cond.table.action_dependent
                  and bool((cond.table.index[0, :, 0] == torch.arange(S)).all()))
            if not ok:
                raise ValueError(f"IdentityEFE needs A = identity on one factor; modality {m.name!r} is not")
        self.lnC = [(cond.parents[0], model.lnC[m]) for m, cond in enumerate(model.A)]

    def __call__(self, model: GenerativeModel, parent: Belief, actions: torch.Tensor, child: Belief,
                 depth: torch.Tensor) -> torch.Tensor:
        G = torch.zeros(child.batch, dtype=torch.float64)
        for f, lnC in self.lnC:
            v, i = child.val[f], child.idx[f]
            lc = lnC.unsqueeze(0).expand_as(v) if i is None else lnC[i]
            G += (v * (torch.log(v.clamp_min(1e-16)) - lc)).sum(1)   # o . (ln o - ln C), o = x; x . H = 0
        return G

    def __repr__(self) -> str:
        return "IdentityEFE()"


def node_state(tree: Tree, node: int) -> int:
    """The most probable state of factor 0 at a node of an AcT tree (the state, for a point mass)."""
    v = tree.belief_val[0][node]
    k = int(torch.argmax(v))
    return k if tree.belief_idx[0] is None else int(tree.belief_idx[0][node, k])


def act_occupied_node(tree: Tree, rule: str = "efe") -> int:
    """Follow the preferred child from the root until the tree ends: lowest ``G`` (``"efe"``) or most visits."""
    node = ROOT
    while True:
        ch = tree.children[node]
        ok = ch != UNVISITED
        if not ok.any():
            return node
        c = ch[ok]
        if rule == "visits":
            score = tree.visits[c]
        else:
            score = -(tree.G_sum[c] / tree.visits[c])
        node = int(c[int(torch.argmax(score))])  # ties: the lower action


def uct_occupied_node(tree: UCTTree, rule: str = "visits") -> int:
    """Follow UCT's recommended child (most visits, see :meth:`UCTTree.best_child`) until the tree ends."""
    node = 0
    while True:
        b = tree.best_child(node, rule)
        if b == NO_CHILD:
            return node
        node = b


def checkpoint_grid(sims: int) -> list[int]:
    """1, 2, 5, 10, 20, 50, ... up to ``sims`` (``sims`` included)."""
    out, k = [], 0
    while True:
        for m in (1, 2, 5):
            n = m * 10 ** k
            if n >= sims:
                return sorted(set(out + [sims]))
            out.append(n)
        k += 1


def _act_config(planner: str, sims: int, depth: int, batch: int, kappa: float, delta: float) -> SearchConfig:
    eps = math.exp((depth + 0.5) * math.log(delta))  # d_max = D + 1: the whole tree is reachable
    return SearchConfig(simulations=sims, batch=batch, expand="one", kappa=0.0 if planner == "fe" else kappa,
                        gamma=1.0, delta=delta, epsilon=eps, root_action="efe", greedy=True)


def run_execution(problem, planner: str, *, sims: int, checkpoints: Sequence[int], seed: int, batch: int = 1,
                  kappa: float = 1.0, delta: float = 0.95) -> list[int]:
    """One execution: the occupied state after each checkpoint number of simulations."""
    D = problem.env.spec.D
    if planner.startswith("uct"):
        cfg = UCTConfig(simulations=sims, c=kappa, discount=delta if planner == "uct-discounted" else 1.0,
                        max_depth=D + 1)
        plan = UCTPlanner.for_problem(problem, cfg)
        want, out = set(checkpoints), {}

        def cb(n: int, tree: UCTTree) -> None:
            if n in want:
                out[n] = tree.state[uct_occupied_node(tree)]

        plan.plan(problem.model.initial_belief(), generator=torch.Generator().manual_seed(seed), callback=cb)
        return [out[n] for n in checkpoints]
    ev = IdentityEFE(problem.model)
    res = []
    for n in checkpoints:
        cfg = _act_config(planner, n, D, batch, kappa, delta)
        r = search(problem.model, problem.model.initial_belief(), config=cfg,
                   generator=torch.Generator().manual_seed(seed), evaluator=ev)
        res.append(node_state(r.tree, act_occupied_node(r.tree, cfg.root_action)))
    return res


def run_closed_loop(problem, planner: str, *, sims_per_decision: Sequence[int], seed: int, batch: int = 1,
                    kappa: float = 1.0, delta: float = 0.95) -> list[int]:
    """Closed-loop reading: an episode per budget ``n`` (plan with ``n`` simulations, act, re-plan from the
    new state, until a leaf); the occupied state is where the episode ends."""
    from torchact.agent import run_episode
    from torchact.search import ActPlanner

    D = problem.env.spec.D
    out = []
    for n in sims_per_decision:
        if planner.startswith("uct"):
            cfg = UCTConfig(simulations=n, c=kappa, discount=delta if planner == "uct-discounted" else 1.0,
                            max_depth=D + 1)
            pl = UCTPlanner.for_problem(problem, cfg)
        else:
            pl = ActPlanner(problem.model, _act_config(planner, n, D, batch, kappa, delta),
                            evaluator=IdentityEFE(problem.model))
        run_episode(problem.env, problem.model, pl, seed=seed, max_steps=D + 1)
        out.append(problem.env.state)
    return out


def summarise(spec, occupied: list[list[int]], checkpoints: Sequence[int]) -> dict:
    """Per checkpoint: mode of the occupied state, its probability, mean (and s.e.) failure rate, mean depth."""
    out = {"checkpoints": list(checkpoints), "mode_state": [], "mode_depth": [], "mode_prob": [],
           "failure_mean": [], "failure_se": [], "depth_mean": [], "optimum_prob": []}
    E = len(occupied)
    for j in range(len(checkpoints)):
        col = [row[j] for row in occupied]
        (mode, cnt), = Counter(col).most_common(1)
        f = torch.tensor([spec.failure(s) for s in col], dtype=torch.float64)
        out["mode_state"].append(spec.label(mode))
        out["mode_depth"].append(spec.depth(mode))
        out["mode_prob"].append(cnt / E)
        out["failure_mean"].append(float(f.mean()))
        out["failure_se"].append(float(f.std(unbiased=True) / math.sqrt(E)) if E > 1 else 0.0)
        out["depth_mean"].append(sum(spec.depth(s) for s in col) / E)
        out["optimum_prob"].append(sum(s == spec.optimal for s in col) / E)
    out["final_states"] = dict(Counter(spec.label(row[-1]) for row in occupied).most_common())
    return out


def run_fig5(*, depths: Sequence[int], planners: Sequence[str], executions: int, sims: int,
             checkpoints: Optional[Sequence[int]] = None, seed: int = 0, batch: int = 1, kappa: float = 1.0,
             delta: float = 0.95, scale: float = 1.0, closed_loop: bool = False, log=print) -> dict:
    """Run the Fig. 5 grid and return the JSON-able results."""
    cps = sorted(set(checkpoints)) if checkpoints else checkpoint_grid(sims)
    if cps[-1] > sims or cps[0] < 1:
        raise ValueError(f"checkpoints must lie in [1, sims={sims}], got {cps}")
    results = {"settings": {"depths": list(depths), "planners": list(planners), "executions": executions,
                            "sims": sims, "checkpoints": cps, "seed": seed, "batch": batch, "kappa": kappa,
                            "delta": delta, "scale": scale, "threads": torch.get_num_threads(),
                            "closed_loop": closed_loop,
                            "occupied_state": ("final state of an episode planned with n simulations per decision"
                                               if closed_loop else
                                               "end of the preferred-child path from the root after n simulations")},
               "runs": {}}
    for D in depths:
        problem = problem_registry.make("binary_tree", depth=D, scale=scale)
        for pl in planners:
            t0 = time.perf_counter()
            if closed_loop:
                occ = [run_closed_loop(problem, pl, sims_per_decision=cps, seed=seed + e, batch=batch, kappa=kappa,
                                       delta=delta) for e in range(executions)]
            else:
                occ = [run_execution(problem, pl, sims=sims, checkpoints=cps, seed=seed + e, batch=batch,
                                     kappa=kappa, delta=delta) for e in range(executions)]
            dt = time.perf_counter() - t0
            s = summarise(problem.env.spec, occ, cps)
            s["seconds"] = dt
            s["seconds_per_execution"] = dt / executions
            results["runs"][f"{pl}/D={D}"] = s
            log(f"D={D:5d} {pl:15s} final failure {s['failure_mean'][-1]:.3f} ± {s['failure_se'][-1]:.3f} | mode "
                f"{s['mode_state'][-1]} (p={s['mode_prob'][-1]:.2f}) | optimum p={s['optimum_prob'][-1]:.2f} | "
                f"{dt:.1f} s")
    return results


def merge(parts: Sequence[dict]) -> dict:
    """One results dict from several runs (their runs side by side; settings per part kept in ``parts``)."""
    out = {"settings": dict(parts[0]["settings"]), "runs": {}, "parts": [p["settings"] for p in parts]}
    depths, planners = [], []
    for p in parts:
        for key, run in p["runs"].items():
            out["runs"][key] = {**run, "executions": p["settings"]["executions"], "batch": p["settings"]["batch"]}
        depths += [d for d in p["settings"]["depths"] if d not in depths]
        planners += [q for q in p["settings"]["planners"] if q not in planners]
    out["settings"]["depths"], out["settings"]["planners"] = depths, planners
    ex = sorted({p["settings"]["executions"] for p in parts})
    out["settings"]["executions"] = ex[0] if len(ex) == 1 else f"{ex[0]}-{ex[-1]} (per run: see runs)"
    out["settings"]["batch"] = {q: p["settings"]["batch"] for p in parts for q in p["settings"]["planners"]}
    out["settings"]["sims"] = max(p["settings"]["sims"] for p in parts)
    return out


def plot(results: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = results["settings"]
    depths, planners = st["depths"], st["planners"]
    fig, axes = plt.subplots(3, len(depths), figsize=(4.2 * len(depths), 8.5), squeeze=False)
    colors = {"uct": "tab:red", "act": "tab:blue", "fe": "tab:green", "uct-discounted": "tab:orange"}
    for j, D in enumerate(depths):
        for pl in planners:
            r = results["runs"].get(f"{pl}/D={D}")
            if r is None:
                continue
            x = r["checkpoints"]
            leaf = [s != "optimum" and not s.startswith("spine") for s in r["mode_state"]]
            axes[0, j].plot(x, r["mode_depth"], "-", color=colors.get(pl), label=pl)
            axes[0, j].scatter([a for a, l in zip(x, leaf) if l], [d for d, l in zip(r["mode_depth"], leaf) if l],
                               color=colors.get(pl), marker="v", s=18)
            axes[1, j].plot(x, r["mode_prob"], "-o", ms=3, color=colors.get(pl), label=pl)
            axes[2, j].errorbar(x, r["failure_mean"], yerr=r["failure_se"], fmt="-o", ms=3, color=colors.get(pl),
                                label=pl)
        axes[0, j].set_title(f"D = {D}")
        axes[0, j].set_ylabel("depth of the modal occupied state\n(▼: a deceptive leaf)")
        axes[1, j].set_ylabel("occupancy probability of the mode")
        axes[2, j].set_ylabel("failure rate (D - d)/D")
        axes[2, j].set_ylim(-0.02, 1.02)
        for i in range(3):
            axes[i, j].set_xscale("log")
            axes[i, j].grid(alpha=0.3)
        axes[2, j].set_xlabel("simulations per decision (closed loop)" if st.get("closed_loop") else "simulations")
    axes[0, 0].legend(fontsize=8)
    batch = st["batch"]
    if isinstance(batch, dict):  # merged runs: the batch matters for AcT/FE only
        batch = {k: v for k, v in batch.items() if not k.startswith("uct")}
    fig.suptitle(f"Deceptive binary tree: executions {st['executions']}, up to {st['sims']} simulations, "
                 f"delta={st['delta']}, kappa={st['kappa']}, AcT batch {batch}", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m torchact.reproduce fig5", description=__doc__.splitlines()[0])
    p.add_argument("--depths", type=int, nargs="+", default=[10, 100, 1000], help="tree depths D")
    p.add_argument("--planners", default=",".join(PLANNERS), help=f"comma-separated subset of {PLANNERS}")
    p.add_argument("--executions", type=int, default=1000, help="independent searches per planner and D")
    p.add_argument("--sims", type=int, default=5000, help="simulations per search (the last checkpoint)")
    p.add_argument("--checkpoints", type=int, nargs="*", default=None,
                   help="simulation counts to report (default 1, 2, 5, 10, ..., sims)")
    p.add_argument("--batch", type=int, default=1, help="AcT walkers per iteration (1 = Algorithm 1 exactly)")
    p.add_argument("--kappa", type=float, default=1.0, help="kappa_p of AcT and c of UCT")
    p.add_argument("--delta", type=float, default=0.95, help="discount delta")
    p.add_argument("--scale", type=float, default=1.0, help="C = softmax(scale * reward)")
    p.add_argument("--seed", type=int, default=0, help="execution e uses seed + e")
    p.add_argument("--out", default="docs/results", help="folder for fig5.json and fig5.png")
    p.add_argument("--tag", default="", help="suffix for the file names (fig5TAG.json)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (tiny tensors: 1 is fastest)")
    p.add_argument("--closed-loop", action="store_true",
                   help="checkpoints are simulations per decision: run an episode (plan, act, re-plan) per "
                        "checkpoint and take the state where it ends")
    p.add_argument("--merge", nargs="+", metavar="JSON", default=None,
                   help="run nothing: merge these fig5 result files (e.g. planners run with different "
                        "execution counts) into OUT/fig5TAG.json and plot them")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    planners = [s.strip() for s in args.planners.split(",") if s.strip()]
    bad = [p for p in planners if p not in PLANNERS]
    if bad:
        raise SystemExit(f"unknown planner(s) {bad}; choose from {PLANNERS}")
    if args.executions < 1 or args.sims < 1:
        raise SystemExit("--executions and --sims must be positive")
    torch.set_num_threads(args.threads)
    jp, pp = os.path.join(args.out, f"fig5{args.tag}.json"), os.path.join(args.out, f"fig5{args.tag}.png")
    check_outputs(jp, pp)  # before the work, not after it
    if args.merge:
        res = merge([json.load(open(f)) for f in args.merge])
    else:
        res = run_fig5(depths=args.depths, planners=planners, executions=args.executions, sims=args.sims,
                       checkpoints=args.checkpoints, seed=args.seed, batch=args.batch, kappa=args.kappa,
                       delta=args.delta, scale=args.scale, closed_loop=args.closed_loop)
    os.makedirs(args.out, exist_ok=True)
    with open_output(jp) as fh:
        json.dump(res, fh, indent=1)
    plot(res, pp)
    print(f"wrote {jp} and {pp}")
    return 0
