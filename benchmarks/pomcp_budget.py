"""POMCP against its budget (issue 25): Tiger and the key-and-door plugin, with the leaf value and the
exploration constant as arms (``POMCPConfig.leaf``, ``.exploration``). One JSONL record per episode.

    python -m benchmarks.pomcp_budget tiger --sims 100,500,5000 --episodes 100      # the defaults: leaf mdp, c auto
    python -m benchmarks.pomcp_budget key-door --sims 1000,5000,20000 --episodes 100
    python -m benchmarks.pomcp_budget tiger --sims 500 --leaf expected --exploration bound   # an arm
"""
from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np
import torch

from torchact.results import output_file

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def make(problem: str):
    """``(problem, discount, d_max, max_steps)`` as the runner builds them: the runner's belief (joint for the
    key and door, :func:`torchact.joint.choose_belief`) and its POMCP settings."""
    import dataclasses

    import problems
    from torchact.joint import choose_belief, joint_model
    if problem == "tiger":
        return problems.make("pomdp", file=os.path.join(ROOT, "examples", "tiger.pomdp")), 0.95, 18, 20
    problems.load_problem_module(os.path.join(ROOT, "examples", "key_door.py"))
    prob = problems.make("key-door")
    if choose_belief(prob.model, None, prefer=prob.belief) == "joint":
        prob = dataclasses.replace(prob, model=joint_model(prob.model))
    return prob, 0.9, 9, 30        # the runner's POMCP settings: delta, d_max, max_steps


def main(argv=None) -> None:
    from torchact.agent import run_episode
    from torchact.pomcp import EXPLORATION, POMCPConfig, POMCPPlanner

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("problem", choices=("tiger", "key-door"))
    ap.add_argument("--sims", default="100,500,5000")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--leaf", default=POMCPConfig.leaf, choices=("mdp", "expected", "sampled"))
    ap.add_argument("--exploration", default=POMCPConfig.exploration, choices=EXPLORATION)
    ap.add_argument("--out-dir", default="docs/results/pomcp25")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    prob, gamma, depth, steps = make(a.problem)
    os.makedirs(a.out_dir, exist_ok=True)
    for sims in map(int, a.sims.split(",")):
        cfg = POMCPConfig(simulations=sims, discount=gamma, max_depth=depth, leaf=a.leaf, exploration=a.exploration)
        planner = POMCPPlanner(prob, cfg)
        out = os.path.join(a.out_dir, f"{a.problem}_{a.leaf}_{a.exploration}_{sims}sims.jsonl")
        done = [json.loads(x) for x in open(out)] if os.path.exists(out) else []
        with output_file(out, append=True) as f:  # continued, one writer at a time
            for ep in range(len(done), a.episodes):
                rec = run_episode(prob.env, prob.model, planner, seed=ep, max_steps=steps).to_dict()
                rec["episode"], rec["config"] = ep, cfg.to_dict()
                f.write(json.dumps(rec) + "\n")
                f.flush()
                done.append(rec)
        r = np.array([x["discounted_return"] for x in done])
        se = r.std(ddof=1) / math.sqrt(len(r)) if len(r) > 1 else float("nan")
        print(f"{a.problem} leaf={a.leaf} exploration={a.exploration} sims={sims}: {r.mean():.2f} ± {se:.2f} "
              f"(N={len(r)}) -> {out}", flush=True)


if __name__ == "__main__":
    main()
