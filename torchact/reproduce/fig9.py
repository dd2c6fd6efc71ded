"""Fig. 9 (section 4.4): T-maze beliefs, search trees, 24-unit raster and two firing rates over 3 epochs.

The T-maze with the reward in the right arm (``problems.make("tmaze", context="right")``), three epochs:
plan at the centre, plan at the cue arm, plan in the arm reached (there the arm's absorbing states are
treated as ordinary states so that a tree can be grown, as the paper draws one). Each epoch runs AcT with
``K = 1`` (Algorithm 1) and ``--sims`` simulations (16, as the paper's 3 x 3 blocks of 8 units x 16
columns), and the unit rates of :mod:`torchact.neuronal` are recorded after every simulation. Writes
``fig9.png`` (four panels) and ``fig9.json`` (the data of every panel) under ``--out``.
See ``docs/fig9.md`` for the encoding and the deviations from the paper.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from typing import Optional, Sequence

import torch

import problems
from problems.tmaze import LEFT, LOCATIONS, RIGHT, state

from ..neuronal import EpisodeRaster, branch_probabilities, record_episode
from ..search import SearchConfig
from torchact.reproduce import check_outputs, open_output, save_figure

__all__ = ["main", "run", "build_parser", "unit_number"]

EPOCHS = 3


def unit_number(epoch: int, s: int, S: int = 8) -> int:
    """1-based unit number of state ``s`` (0-based) at ``epoch`` (1-based), the caption's numbering."""
    return (epoch - 1) * S + s + 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m torchact.reproduce fig9", description=__doc__.splitlines()[0])
    p.add_argument("--out", default=os.path.join("docs", "results"), help="output folder (default docs/results)")
    p.add_argument("--sims", type=int, default=16, help="simulations per epoch (default 16; raster columns)")
    p.add_argument("--seed", type=int, default=0, help="seed of the environment and the search (default 0)")
    p.add_argument("--greedy", action=argparse.BooleanOptionalAction, default=True,
                   help="take the most probable root action (default) or sample it (--no-greedy)")
    p.add_argument("--root-action", choices=("efe", "visits"), default="efe",
                   help="root rule of the search (default efe: softmax(-gamma G))")
    p.add_argument("--rule", choices=("efe", "visits", "selection"), default=None,
                   help="branch probabilities for edge widths and predictive rates (default: the root rule)")
    p.add_argument("--kappa", type=float, default=1.0, help="kappa_p (default 1)")
    p.add_argument("--seeds", type=int, default=20,
                   help="also run seeds 0..N-1 and report how often the path is cue, then right (default 20; 0 = skip)")
    p.add_argument("--no-png", action="store_true", help="write the JSON only")
    return p


def _config(args) -> SearchConfig:
    if args.sims < 1:
        raise SystemExit(f"--sims must be >= 1, got {args.sims}")
    # delta 0.9 as section 4.4; eps 0.4 as the rest of the paper (d_max = 9, never reached here)
    return SearchConfig(simulations=args.sims, batch=1, expand="one", kappa=args.kappa, gamma=1.0, delta=0.9,
                        epsilon=0.4, root_action=args.root_action, greedy=args.greedy)


def run(config: SearchConfig, seed: int, rule: Optional[str] = None) -> EpisodeRaster:
    """One Fig. 9 episode: the T-maze, reward at the right, three epochs."""
    prob = problems.make("tmaze", context="right")
    env = prob.env
    return record_episode(env, prob.model, config, seed=seed, epochs=EPOCHS, rule=rule,
                          true_state=lambda: state(env.location, env.context))


def _summary(rec: EpisodeRaster, model) -> dict:
    S = model.sizes[0]
    r_unit, l_unit = unit_number(3, state(RIGHT, 0), S), unit_number(3, state(LEFT, 0), S)
    n = rec.raster.shape[1] // EPOCHS
    right, left = rec.raster[r_unit - 1], rec.raster[l_unit - 1]
    return {
        # the moves made in the maze: up to the first that ends the episode (an arm)
        "path": [model.actions[a] for a in rec.actions[:next((i + 1 for i, d in enumerate(rec.done) if d),
                                                              len(rec.done))]],
        "right_unit_end_of_epoch": [float(right[(e + 1) * n - 1]) for e in range(EPOCHS)],
        "left_unit_end_of_epoch": [float(left[(e + 1) * n - 1]) for e in range(EPOCHS)],
    }


def _plot(rec: EpisodeRaster, model, rule: str, config: SearchConfig, path: str) -> None:
    from ..viz import draw_tree, require_matplotlib

    Figure, FigureCanvasAgg = require_matplotlib()
    S = model.sizes[0]
    E, n = EPOCHS, rec.raster.shape[1] // EPOCHS
    fig = Figure(figsize=(11, 13))
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(4, 3, height_ratios=[1.0, 1.3, 1.7, 0.9], hspace=0.45, wspace=0.3,
                          top=0.94, bottom=0.05, left=0.1, right=0.93)
    labels = [f"{s + 1} {model.factors[0].labels[s]}" for s in range(S)]
    # panel 1: beliefs and true states
    ax = fig.add_subplot(gs[0, :])
    ax.imshow(rec.beliefs.T.numpy(), cmap="gray_r", vmin=0, vmax=1, aspect="auto", interpolation="nearest")
    ax.scatter(range(E), rec.true_states, s=120, facecolors="none", edgecolors="c", linewidths=2.5)
    ax.set_yticks(range(S))
    ax.set_yticklabels(labels, fontsize=7)
    acts = [model.actions[a] for a in rec.actions]
    ax.set_xticks(range(E))
    ax.set_xticklabels([f"epoch {t + 1}\n(then {acts[t]})" if t < E - 1 else f"epoch {t + 1}" for t in range(E)],
                       fontsize=8)
    ax.set_title("beliefs over the 8 hidden states (black = 1; cyan = true state)", fontsize=9)
    # panel 2: the tree of each epoch
    short = [l for l in LOCATIONS]
    vmax = max(float(r.tree.G.max()) for r in rec.results)
    vmin = min(float(r.tree.G.min()) for r in rec.results)
    for t, res in enumerate(rec.results):
        ax = fig.add_subplot(gs[1, t])
        draw_tree(ax, res.tree, action_labels=short, rule=rule, gamma=config.gamma, kappa=config.kappa,
                  max_depth=4, vmin=vmin, vmax=vmax, colorbar=(t == E - 1),
                  title=f"epoch {t + 1}: chose {short[res.action]}")
    # panel 3: raster of the 24 units
    ax = fig.add_subplot(gs[2, :])
    ax.imshow(rec.raster.numpy(), cmap="gray_r", vmin=0, vmax=1, aspect="auto", interpolation="nearest")
    for k in range(1, E):
        ax.axhline(k * S - 0.5, color="r", lw=0.8)
        ax.axvline(k * n - 0.5, color="r", lw=0.8)
    ax.set_yticks(range(E * S))
    ax.set_yticklabels([str(u + 1) for u in range(E * S)], fontsize=6)
    ax.set_ylabel("unit (8 states x 3 epochs)", fontsize=8)
    ax.set_xticks([0] + [k * n - 1 for k in range(1, E + 1)])
    ax.set_xticklabels(["1"] + [str(k * n) for k in range(1, E + 1)])
    ax.set_xlabel(f"simulation ({n} per epoch; epochs 1 | 2 | 3)", fontsize=8)
    ax.set_title("unit rates: postdictive (above the diagonal blocks), present (diagonal), "
                 "predictive (below)", fontsize=9)
    # panel 4: right-arm and left-arm units of epoch 3
    ax = fig.add_subplot(gs[3, :])
    r_unit, l_unit = unit_number(3, state(RIGHT, 0), S), unit_number(3, state(LEFT, 0), S)
    x = torch.arange(1, E * n + 1).numpy()
    ax.plot(x, rec.raster[r_unit - 1].numpy(), "k-", label=f"unit {r_unit}: right arm (epoch 3)")
    ax.plot(x, rec.raster[l_unit - 1].numpy(), "k--", label=f"unit {l_unit}: left arm (epoch 3)")
    for k in range(1, E):
        ax.axvline(k * n + 0.5, color="0.6", lw=0.8, ls=":")
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlim(0.5, E * n + 0.5)
    ax.set_xlabel("simulation", fontsize=8)
    ax.set_ylabel("rate", fontsize=8)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title("firing rates of the units for the right and left arm in the third epoch", fontsize=9)
    fig.suptitle(f"Fig. 9: T-maze, reward at the right; AcT K=1, {n} simulations per epoch, "
                 f"{'greedy' if config.greedy else 'sampled'} {config.root_action} root rule", fontsize=10, y=0.985)
    save_figure(fig, path, dpi=110)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(list(argv) if argv is not None else None)
    config = _config(args)
    rule = args.rule or config.root_action
    check_outputs(*[os.path.join(args.out, f) for f in ("fig9.json", *(() if args.no_png else ("fig9.png",)))])
    if not args.no_png:
        from ..viz import require_matplotlib
        require_matplotlib()  # fail before the work, not after
    t0 = time.perf_counter()
    model = problems.make("tmaze", context="right").model
    rec = run(config, args.seed, rule)
    seconds = time.perf_counter() - t0
    S = model.sizes[0]
    summ = _summary(rec, model)
    robust = None
    if args.seeds > 0:
        paths, ends = [], []
        for s in range(args.seeds):
            r = run(config, s, rule)
            sm = _summary(r, model)
            paths.append(sm["path"])
            ends.append((sm["right_unit_end_of_epoch"], sm["left_unit_end_of_epoch"]))
        ok = sum(p == ["go-cue", "go-right"] for p in paths)
        robust = {
            "seeds": args.seeds,
            "cue_then_right": ok,
            "paths": {" -> ".join(p): sum(q == p for q in paths) for p in map(list, {tuple(p) for p in paths})},
            "mean_right_unit_end_of_epoch": [sum(e[0][k] for e in ends) / len(ends) for k in range(EPOCHS)],
            "mean_left_unit_end_of_epoch": [sum(e[1][k] for e in ends) / len(ends) for k in range(EPOCHS)],
        }
    trees = []
    for res in rec.results:
        d = res.tree.to_dict()
        d["branch_probability"] = [round(x, 10) for x in branch_probabilities(res.tree, rule, config.gamma,
                                                                               config.kappa).tolist()]
        d["action_chosen"] = model.actions[res.action]
        d["root_policy"] = res.policy.tolist()
        trees.append(d)
    out = {
        "experiment": "fig9",
        "problem": {"name": "tmaze", "context": "right", "reward_prob": 0.9, "utility": 2.0},
        "seed": args.seed,
        "config": config.to_dict(),
        "branch_rule": rule,
        "epochs": EPOCHS,
        "simulations_per_epoch": config.simulations,
        "state_labels": list(model.factors[0].labels),
        "actions": list(model.actions),
        "beliefs": rec.beliefs.tolist(),
        "true_states": rec.true_states,
        "actions_taken": [model.actions[a] for a in rec.actions],
        "observations": rec.observations,
        "rewards": rec.rewards,
        "raster": [[round(v, 8) for v in row] for row in rec.raster.tolist()],
        "raster_rows": "unit (tau-1)*8 + s + 1 for state s (0-based, 2*location+context) at epoch tau",
        "epoch_of_column": rec.epoch_of_column.tolist(),
        "units": {"right_arm": unit_number(3, state(RIGHT, 0), S), "left_arm": unit_number(3, state(LEFT, 0), S)},
        "firing_rates": {"right_arm": rec.raster[unit_number(3, state(RIGHT, 0), S) - 1].tolist(),
                         "left_arm": rec.raster[unit_number(3, state(LEFT, 0), S) - 1].tolist()},
        "summary": summ,
        "trees": trees,
        "robustness": robust,
        "seconds": seconds,
        "threads": torch.get_num_threads(),
    }
    os.makedirs(args.out, exist_ok=True)
    jpath = os.path.join(args.out, "fig9.json")
    with open_output(jpath) as f:
        json.dump(out, f, indent=1)
    written = [jpath]
    if not args.no_png:
        ppath = os.path.join(args.out, "fig9.png")
        _plot(rec, model, rule, config, ppath)
        written.append(ppath)
    print(f"fig9: path {' -> '.join(summ['path'])}; right-arm unit {out['units']['right_arm']} / left-arm unit "
          f"{out['units']['left_arm']} at the end of epochs 1-3: "
          + ", ".join(f"{r:.3f}/{l:.3f}" for r, l in zip(summ['right_unit_end_of_epoch'],
                                                        summ['left_unit_end_of_epoch'])))
    if robust:
        print(f"fig9: seeds 0..{robust['seeds'] - 1}: cue then right in {robust['cue_then_right']}/{robust['seeds']}; "
              f"paths {robust['paths']}")
    print("wrote " + ", ".join(written))
    return 0
