"""The tutorial's comparison (docs/tutorial.md, "Same problem, three encodings"): the hint bandit written
natively, as pymdp arrays and as .pomdp files, run with the same search settings and seeds.

    PYTHONPATH=$PWD python examples/compare_encodings.py docs/results/tutorial [--episodes 100]

writes one JSONL per (encoding, setting) with ``python -m torchact.run`` (the raw per-episode records) and
prints, per cell: the share of episodes whose first action is ``go-hint``, the share that end on the better
arm, and the discounted return, each with its standard error over the N episodes.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

HERE = os.path.relpath(os.path.dirname(os.path.abspath(__file__)))  # relative: the records name no home folder

#: encoding -> the runner's arguments that select it
ENCODINGS = {
    "native": ["hint-bandit", "--problem-module", os.path.join(HERE, "hint_bandit.py")],
    "pymdp": ["hint-bandit-pymdp", "--problem-module", os.path.join(HERE, "hint_bandit_pymdp.py")],
    "pomdp": ["--pomdp", os.path.join(HERE, "hint_bandit.pomdp"), "--reward-scale", "2"],
    "pomdp-once": ["--pomdp", os.path.join(HERE, "hint_bandit_once.pomdp"), "--reward-scale", "2"],
}
#: setting -> search flags (depth d_max = ceil(ln eps / ln delta): eps 0.9 -> 1, 0.85 -> 2, 0.4 -> 9)
SETTINGS = {
    "sophisticated-d1-greedy": ["--search", "sophisticated", "--epsilon", "0.9", "--greedy"],
    "sophisticated-d2-greedy": ["--search", "sophisticated", "--epsilon", "0.85", "--greedy"],
    "sophisticated-d2-greedy-terminal": ["--search", "sophisticated", "--epsilon", "0.85", "--greedy",
                                         "--absorbing", "terminal"],
    "sophisticated-d2": ["--search", "sophisticated", "--epsilon", "0.85", "--no-greedy"],
    "paper-d2": ["--search", "paper", "--epsilon", "0.85", "--no-greedy"],
    "paper-d9": ["--search", "paper", "--epsilon", "0.4", "--no-greedy"],
}
# (the sampled settings name --no-greedy: a .pomdp file's default is greedy since the ninth landing, the native
# and pymdp problems' is not, and every encoding must run the same rule)
COMMON = ["--delta", "0.9", "--sims", "50", "--max-steps", "4", "--seed", "0", "--quiet"]


def better_arm(rec: dict) -> str:
    """The better arm of an episode: the native environment records ``context``, the .pomdp one the start
    state (``start-L``: the left arm is better)."""
    side = rec["context"].split("-")[0] if "context" in rec else {"L": "left", "R": "right"}[rec["start_state"][-1]]
    return f"go-{side}"


def mean_se(xs: list[float]) -> tuple[float, float]:
    n = len(xs)
    m = sum(xs) / n
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (n - 1)) if n > 1 else 0.0
    return m, sd / math.sqrt(n)


def summarise(recs: list[dict]) -> dict:
    hint = [float(bool(r["actions"]) and r["actions"][0] == "go-hint") for r in recs]
    good = [float(bool(r["actions"]) and r["actions"][-1] == better_arm(r)) for r in recs]
    ret = [r["discounted_return"] for r in recs]
    steps = [r["steps"] for r in recs]
    out = {"episodes": len(recs)}
    for k, xs in (("hint_first", hint), ("better_arm", good), ("discounted_return", ret), ("steps", steps)):
        out[k], out[k + "_se"] = mean_se(xs)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("outdir")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--encodings", nargs="*", default=list(ENCODINGS))
    p.add_argument("--settings", nargs="*", default=list(SETTINGS))
    a = p.parse_args(argv)
    from torchact.run import main as run

    os.makedirs(a.outdir, exist_ok=True)
    rows = []
    for s in a.settings:
        for e in a.encodings:
            out = os.path.join(a.outdir, f"{e}__{s}.jsonl")
            rc = run([*ENCODINGS[e], *SETTINGS[s], *COMMON, "--episodes", str(a.episodes), "--out", out,
                      "--overwrite"])
            if rc != 0:
                return rc
            with open(out) as f:
                recs = [json.loads(line) for line in f if line.strip()]
            rows.append({"encoding": e, "setting": s, **summarise(recs)})
    with open(os.path.join(a.outdir, "summary.json"), "w") as f:
        json.dump(rows, f, indent=1)
    print(f"{'setting':24} {'encoding':11} {'N':>4} {'hint first':>14} {'better arm':>14} {'disc. return':>16}")
    for r in rows:
        print(f"{r['setting']:24} {r['encoding']:11} {r['episodes']:4d} {r['hint_first']:8.2f} ± {r['hint_first_se']:.2f}"
              f" {r['better_arm']:8.2f} ± {r['better_arm_se']:.2f} {r['discounted_return']:9.3f} ± "
              f"{r['discounted_return_se']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
