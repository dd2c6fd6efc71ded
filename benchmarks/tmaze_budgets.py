"""T-maze under the sophisticated search at several budgets: cue first, then the rewarded arm, per seeded
episode (the default suite's check, ``tests/test_sophisticated.py::_tmaze_success``, with 100 episodes and a
raw JSONL per budget). Greedy, ``delta`` 0.9, ``epsilon`` 0.4, ``K`` 16, 4 steps, seeds 0 .. episodes - 1.

    python -m benchmarks.tmaze_budgets --sims 300,1000 --episodes 100 --out-dir docs/results/tiger22
"""
from __future__ import annotations

import argparse
import json
import os

import torch

import problems
from torchact.agent import run_episode
from torchact.search import ActPlanner, SearchConfig


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sims", default="16,300,1000")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--out-dir", default="docs/results/tiger22")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    os.makedirs(a.out_dir, exist_ok=True)
    p = problems.make("tmaze")
    for sims in (int(x) for x in a.sims.split(",")):
        cfg = SearchConfig(search="sophisticated", simulations=sims, batch=16, delta=0.9, epsilon=0.4, greedy=True)
        planner = ActPlanner(p.model, cfg)
        ok = 0
        path = os.path.join(a.out_dir, f"tmaze_sims{sims}.jsonl")
        with open(path, "w") as f:
            for seed in range(a.episodes):
                rec = run_episode(p.env, p.model, planner, seed=seed, max_steps=4)
                hit = rec.actions[:2] == ["go-cue", f"go-{rec.info['context']}"]
                ok += hit
                f.write(json.dumps({"seed": seed, "sims": sims, "actions": rec.actions, "context": rec.info["context"],
                                    "cue_then_reward": hit, "simulations": rec.simulations}) + "\n")
        print(f"sims {sims}: cue then the rewarded arm {ok}/{a.episodes} ({path})", flush=True)


if __name__ == "__main__":
    main()
