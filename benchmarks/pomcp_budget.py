"""POMCP against its budget (issue 25): Tiger, the key-and-door plugin, a small RockSample and the T-maze, with the leaf value and the
exploration constant as arms (``POMCPConfig.leaf``, ``.exploration``). One JSONL record per episode.

    python -m benchmarks.pomcp_budget tiger --sims 100,500,5000 --episodes 100      # POMCPConfig's defaults
    python -m benchmarks.pomcp_budget key-door --sims 1000,5000,20000 --episodes 100
    python -m benchmarks.pomcp_budget rocksample --sims 500 --episodes 20 --leaf mixed   # RS(5,5), random layout 0, heuristic
    python -m benchmarks.pomcp_budget tmaze --sims 500 --episodes 100
    python -m benchmarks.pomcp_budget tiger --sims 500 --leaf expected --exploration bound   # an arm
    python -m benchmarks.pomcp_budget tiger-decisions --sims 5000 --leaf mdp,blind --kappa 0.3,1
    python -m benchmarks.pomcp_budget tiger --sims 5000 --reuse off         # a fresh tree every decision

``tiger-decisions`` is the diagnosis of single decisions: root ``V(ha)``, visits and the action chosen by
value and by visits at the beliefs after ``n = 0..5`` net hears, next to the exact ``Q`` (value
iteration on the belief, ``d_max`` steps left), 4 seeds each (JSON under ``--out-dir``); with reuse (the default) the
decision at ``n`` continues the subtree kept from the decision at ``n - 1`` (listen, then a hear of the left),
as in an episode that has listened ``n`` times. A Tiger row also
prints the exact expected 20-step return of the policy its episodes played: the open frequency at each
net count ``|n|`` (of the same-side hears since the last open), evaluated on Tiger's belief chain
(:func:`tiger_policy_value`): the figure without the luck of which opens met the tiger.
"""
from __future__ import annotations

import argparse
import collections
import functools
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
    if problem == "tmaze":                      # the runner's T-maze POMCP settings (delta 0.9, d_max 9, 4 steps)
        return problems.make("tmaze"), 0.9, 9, 4
    if problem == "rocksample":                 # a small RockSample with the heuristic's preferred rollouts
        prob = problems.make("rocksample", n=5, k=5, layout="random", layout_seed=0, heuristic=True)
        return prob, 0.95, 18, prob.max_steps
    problems.load_problem_module(os.path.join(ROOT, "examples", "key_door.py"))
    prob = problems.make("key-door")
    if choose_belief(prob.model, None, prefer=prob.belief) == "joint":
        prob = dataclasses.replace(prob, model=joint_model(prob.model))
    return prob, 0.9, 9, 30        # the runner's POMCP settings: delta, d_max, max_steps


#: Tiger (examples/tiger.pomdp): hearing accuracy, rewards of listen / the right door / the tiger's door
HEAR, LISTEN_R, DOOR_R, TIGER_R = 0.85, -1.0, 10.0, -100.0
#: the door away from the tiger after hears of the left (n > 0): open-right (actions listen, open-left, open-right)
OPEN_SAFE = 2


def p_left(n: int) -> float:
    """P(tiger left) after ``n`` net hears of the left (negative: of the right) from the uniform belief."""
    a, b = HEAR ** abs(n), (1 - HEAR) ** abs(n)
    return a / (a + b) if n >= 0 else b / (a + b)


def tiger_exact_q(n: int, k: int, gamma: float) -> tuple:
    """The exact ``Q`` (listen, open-left, open-right) at the belief after ``n`` net hears with ``k`` steps left:
    value iteration on Tiger's belief chain (an open resets the belief to uniform, ``n = 0``)."""
    @functools.lru_cache(None)
    def V(n, k):
        return 0.0 if k == 0 else max(Q(n, k))

    @functools.lru_cache(None)
    def Q(n, k):
        p = p_left(n)
        hear_left = HEAR * p + (1 - HEAR) * (1 - p)
        reset = gamma * V(0, k - 1)
        return (LISTEN_R + gamma * (hear_left * V(n + 1, k - 1) + (1 - hear_left) * V(n - 1, k - 1)),
                p * TIGER_R + (1 - p) * DOOR_R + reset, (1 - p) * TIGER_R + p * DOOR_R + reset)
    return Q(n, k)


def tiger_open_frequencies(records) -> dict:
    """``{|n|: (safe opens, tiger-side opens, decisions)}`` over the episodes: how the agent acted at each net
    count (hears of one side minus the other since the last open; modality 0 is the hear, 0 = tiger-left);
    at ``n = 0`` both doors are a coin toss and every open counts as a safe-side one."""
    out = collections.defaultdict(lambda: [0, 0, 0])
    for r in records:
        n = 0
        for t, a in enumerate(r["actions"]):
            out[abs(n)][2] += 1
            if a == "listen":
                n += 1 if r["observations"][t + 1][0] == 0 else -1
            else:
                out[abs(n)][0 if n == 0 or (n > 0) == (a == "open-right") else 1] += 1
                n = 0
    return {k: tuple(v) for k, v in sorted(out.items())}


def tiger_policy_value(freq: dict, gamma: float = 0.95, steps: int = 20) -> float:
    """The exact expected ``steps``-step discounted return from the uniform belief of the policy that, at net
    count ``|n|``, opens the door away from the heard side, opens the other, or listens with the frequencies of
    :func:`tiger_open_frequencies` (a count never met opens the safe-side door)."""
    @functools.lru_cache(None)
    def W(n, t):
        if t == 0:
            return 0.0
        safe, wrong, d = freq.get(abs(n), (1, 0, 1))
        p = p_left(n)
        right = max(p, 1 - p)                                 # P(the tiger is on the heard side)
        after = gamma * W(0, t - 1)
        hear_left = HEAR * p + (1 - HEAR) * (1 - p)
        listened = LISTEN_R + gamma * (hear_left * W(n + 1, t - 1) + (1 - hear_left) * W(n - 1, t - 1))
        return (safe * (right * DOOR_R + (1 - right) * TIGER_R + after)
                + wrong * ((1 - right) * DOOR_R + right * TIGER_R + after) + (d - safe - wrong) * listened) / d
    return W(0, steps)


def tiger_decisions(a) -> None:
    """Single decisions at the beliefs after n = 0..5 net hears (module docstring)."""
    from torchact.model import Belief
    from torchact.pomcp import POMCPConfig, POMCPPlanner
    prob, gamma, depth, steps = make("tiger")
    m, rows = prob.model, []
    for n in range(6):
        print(f"n = {n}: P(tiger left) = {p_left(n):.4f}, exact Q (listen, open-left, open-right, {depth} left) "
              f"{[round(x, 2) for x in tiger_exact_q(n, depth, gamma)]}")
    for leaf in a.leaf.split(","):
        for kappa in map(float, a.kappa.split(",")):
            cfg = POMCPConfig(simulations=int(a.sims), discount=gamma, max_depth=depth, kappa=kappa, leaf=leaf,
                              exploration=a.exploration, reuse=a.reuse == "on")
            planner = POMCPPlanner(prob, cfg)
            belief = lambda n: Belief([torch.tensor([[p_left(n), 1 - p_left(n)]], dtype=m.dtype)], [None])  # noqa: E731
            for n in range(6):
                b = belief(n)
                q_true = tiger_exact_q(n, depth, gamma)
                for seed in range(a.seeds):
                    if cfg.reuse:   # the decisions at 0 .. n - 1 of an episode that listened and heard the left each time
                        planner.reset(seed)
                        for k in range(n):
                            planner.plan(belief(k), generator=torch.Generator().manual_seed(1000 * seed + k))
                            planner.observe(0, [0, None])            # listen, hear the tiger on the left
                    res = planner.plan(b, generator=torch.Generator().manual_seed(seed))
                    rows.append({"leaf": leaf, "kappa": kappa, "n": n, "seed": seed, "q": res.q.tolist(),
                                 "visits": res.tree.aN[:m.num_actions], "by_value": res.action,
                                 "by_visits": max(range(m.num_actions), key=lambda u: res.tree.aN[u]),
                                 "exact_q": list(q_true), "exact_best": max(range(3), key=lambda u: q_true[u]),
                                 "exploration_c": res.stats["exploration_c"], "reuse": cfg.reuse,
                                 "reused_nodes": res.stats["reused_nodes"]})
                mine = [r for r in rows if r["leaf"] == leaf and r["kappa"] == kappa and r["n"] == n]
                print(f"leaf={leaf} kappa={kappa} n={n}: right by value {sum(r['by_value'] == r['exact_best'] for r in mine)}"
                      f"/{a.seeds}, by visits {sum(r['by_visits'] == r['exact_best'] for r in mine)}/{a.seeds}, "
                      f"V(listen) - V(open-right) {[round(r['q'][0] - r['q'][2], 1) for r in mine]} "
                      f"(exact {q_true[0] - q_true[2]:.2f})", flush=True)
            for by in ("by_value", "by_visits"):     # the policy these decisions make (n > 5 acts as n = 5)
                mine = [r for r in rows if r["leaf"] == leaf and r["kappa"] == kappa]
                freq = {n: (sum(r[by] == OPEN_SAFE for r in mine if r["n"] == n),
                            sum(r[by] == 3 - OPEN_SAFE for r in mine if r["n"] == n), a.seeds) for n in range(6)}
                freq.update({n: freq[5] for n in range(6, steps + 1)})
                print(f"leaf={leaf} kappa={kappa}: acting {by.replace('_', ' ')}, the policy's exact expected "
                      f"{steps}-step return {tiger_policy_value(freq, gamma, steps):.2f} (optimum "
                      f"{max(tiger_exact_q(0, steps, gamma)):.2f})", flush=True)
    tag = "_reuse" if a.reuse == "on" else ""
    out = os.path.join(a.out_dir, f"tiger_decisions_{a.sims}sims_{a.leaf.replace(',', '-')}{tag}_{a.seeds}seeds.json")
    with output_file(out) as f:
        json.dump(rows, f)
    print(f"-> {out}")


def main(argv=None) -> None:
    from torchact.agent import run_episode
    from torchact.pomcp import EXPLORATION, LEAVES, POMCPConfig, POMCPPlanner

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("problem", choices=("tiger", "key-door", "rocksample", "tmaze", "tiger-decisions"))
    ap.add_argument("--sims", default="100,500,5000")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--leaf", default=POMCPConfig.leaf, help=f"one of {', '.join(LEAVES)} (tiger-decisions: a list)")
    ap.add_argument("--kappa", default="1", help="tiger-decisions: a list of kappa")
    ap.add_argument("--seeds", type=int, default=4, help="tiger-decisions: seeded decisions per belief")
    ap.add_argument("--exploration", default=POMCPConfig.exploration, choices=EXPLORATION)
    ap.add_argument("--reuse", default="on" if POMCPConfig.reuse else "off", choices=("off", "on"),
                    help="keep the tree between decisions (POMCPConfig.reuse)")
    ap.add_argument("--out-dir", default="docs/results/pomcp25")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    bad = [x for x in a.leaf.split(",") if x not in LEAVES]
    if bad or ("," in a.leaf and a.problem != "tiger-decisions"):
        ap.error(f"--leaf: one of {', '.join(LEAVES)}" + (" (a list only with tiger-decisions)" if not bad else ""))
    os.makedirs(a.out_dir, exist_ok=True)
    if a.problem == "tiger-decisions":
        return tiger_decisions(a)
    prob, gamma, depth, steps = make(a.problem)
    for sims in map(int, a.sims.split(",")):
        cfg = POMCPConfig(simulations=sims, discount=gamma, max_depth=depth, leaf=a.leaf, exploration=a.exploration,
                          reuse=a.reuse == "on")
        planner = POMCPPlanner(prob, cfg)
        tag = "_reuse" if cfg.reuse else ""
        out = os.path.join(a.out_dir, f"{a.problem}_{a.leaf}_{a.exploration}{tag}_{sims}sims.jsonl")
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
        extra = ""
        if a.problem == "tiger":
            freq = tiger_open_frequencies(done)
            extra = (f"; opens / decisions at |n| = {dict(freq)}; the policy played, exactly: "
                     f"{tiger_policy_value(freq, gamma, steps):.2f}")
        print(f"{a.problem} leaf={a.leaf} exploration={a.exploration} reuse={a.reuse} sims={sims}: {r.mean():.2f} ± {se:.2f} "
              f"(N={len(r)}){extra} -> {out}", flush=True)


if __name__ == "__main__":
    main()
