"""Seeded-record guard: the same seeded runs in this tree and in git revision REV, compared record by record.

    python -m benchmarks.records --compare REV [--only NAME,...] [--keep DIR]

Every run is ``python -m torchact.run ... --out FILE`` in a fresh process with 1 thread, once per tree, so
a refactor or a speed-up can show that it changed no episode (the house rule: seeded records unchanged). Two
records are the same when every field is equal except the wall-time ones (``seconds``, ...) and the keys
that only one side has (a new record field is listed, not counted as a difference). Exit status 1 when a
run differs or fails.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from typing import Optional, Sequence

from benchmarks._git import HERE, checkout

#: name -> the runner's arguments (small budgets: the whole set takes ~2 minutes per tree on one core)
RUNS = {
    "tmaze_paper": "tmaze --episodes 6 --seed 0 --search paper",
    "tmaze_soph": "tmaze --episodes 6 --seed 0 --search sophisticated",
    "tmaze_fe": "tmaze --episodes 3 --seed 0 --planner fe",
    "tiger_paper": "pomdp --episodes 4 --seed 0 --search paper --sims 100 --max-steps 10",
    "tiger_soph": "pomdp --episodes 4 --seed 0 --search sophisticated --sims 100 --max-steps 10",
    "cheese_soph": "pomdp --file examples/cheese.pomdp --episodes 3 --seed 0 --sims 100 --max-steps 10",
    "rs78_paper": "rocksample --episodes 2 --seed 0 --sims 300 --max-steps 20",
    "rs78_soph": "rocksample --episodes 2 --seed 0 --sims 300 --max-steps 20 --search sophisticated",
    "rs78f_paper": "rocksample --episodes 2 --seed 0 --sims 300 --max-steps 20 --model factorised",
    "rs78h_soph": "rocksample --episodes 2 --seed 0 --sims 300 --max-steps 20 --heuristic --search sophisticated",
    "binary_tree": "binary_tree --episodes 3 --seed 0",
    "gx": "gx --episodes 3 --seed 0",
}
#: record fields that hold wall time, or where the checkout lives (differ between any two runs or trees)
VOLATILE = ("second", "time", "wall", "per_s")
PATHS = ("file",)


def _stable(rec: dict, root: str) -> dict:
    out = {}
    for k, v in rec.items():
        if any(t in k for t in VOLATILE):
            continue
        if k in PATHS and isinstance(v, str):
            v = os.path.relpath(v, root) if os.path.isabs(v) else v
        out[k] = v
    return out


def run_records(root: str, name: str, out_dir: str) -> list[dict]:
    """Run ``RUNS[name]`` in the tree at ``root``; its records (volatile fields dropped)."""
    path = os.path.join(out_dir, f"{name}.jsonl")
    cmd = [sys.executable, "-m", "torchact.run", *RUNS[name].split(), "--threads", "1", "--quiet", "--overwrite", "--out", path]
    env = {**os.environ, "PYTHONPATH": root}
    cp = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
    if cp.returncode != 0:
        raise RuntimeError(f"{name} failed in {root}: {cp.stderr.strip().splitlines()[-1:]}")
    with open(path) as f:
        return [_stable(json.loads(line), root) for line in f if line.strip()]


def compare(a: list[dict], b: list[dict]) -> tuple[bool, set]:
    """Whether two runs' records agree on their common keys, and the keys only one side has."""
    only = set()
    if len(a) != len(b):
        return False, only
    for ra, rb in zip(a, b):
        only |= set(ra) ^ set(rb)
        if any(ra[k] != rb[k] for k in set(ra) & set(rb)):
            return False, only
    return True, only


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.records", description=__doc__.splitlines()[0])
    ap.add_argument("--compare", required=True, metavar="REV", help="git revision to compare with (e.g. main)")
    ap.add_argument("--only", default=None, help=f"comma-separated runs (default all: {', '.join(RUNS)})")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep both trees' JSONL under DIR/{current,REV}")
    args = ap.parse_args(argv)
    names = args.only.split(",") if args.only else list(RUNS)
    bad = [n for n in names if n not in RUNS]
    if bad:
        ap.error(f"unknown runs {bad}; known: {', '.join(RUNS)}")
    failed = 0
    with tempfile.TemporaryDirectory() as tmp, checkout(args.compare) as rev_root:
        base = args.keep or tmp
        dirs = {"current": os.path.join(base, "current"), args.compare: os.path.join(base, args.compare)}
        for d in dirs.values():
            os.makedirs(d, exist_ok=True)
        for name in names:
            try:
                cur = run_records(HERE, name, dirs["current"])
                old = run_records(rev_root, name, dirs[args.compare])
            except RuntimeError as e:
                print(f"FAIL {name}: {e}", flush=True)
                failed += 1
                continue
            same, only = compare(cur, old)
            failed += not same
            note = f" (keys in one tree only: {', '.join(sorted(only))})" if only else ""
            print(f"{'same' if same else 'DIFF'} {name}: {len(cur)} episodes{note}", flush=True)
    print(f"{len(names) - failed}/{len(names)} runs give the same records as {args.compare}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
