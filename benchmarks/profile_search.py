"""Profile one search: run decisions for py-spy, and summarise py-spy's raw (collapsed) output.

    py-spy record -r 500 -f raw -o /tmp/rs78u-paper.txt -- python -m benchmarks.profile_search rs78u paper
    python -m benchmarks.profile_search --summarise /tmp/rs78u-paper.txt [--root search_sophisticated]

The first form plans ``--decisions`` decisions (default 15) from the first belief of seed 0 at the problem's
defaults (1 thread); the second prints, for the samples inside the search (``--root``, default ``search``
for the paper search), each function's inclusive share and each function's self share.
"""
from __future__ import annotations

import argparse
import collections
import sys
import time


def _key(frame: str) -> str:
    name, _, where = frame.partition(" (")
    return f"{name} ({where.split(':')[0].split('/')[-1]})" if where else name


def summarise(path: str, root: str, top: int = 25) -> str:
    incl: collections.Counter = collections.Counter()
    own: collections.Counter = collections.Counter()
    total = 0
    with open(path) as f:
        for line in f:
            stack, n = line.rsplit(" ", 1)
            frames = stack.split(";")
            at = [i for i, fr in enumerate(frames) if fr.startswith(root + " (")]
            if not at:
                continue
            frames = frames[at[0]:]
            total += int(n)
            for k in {_key(fr) for fr in frames}:
                incl[k] += int(n)
            own[_key(frames[-1])] += int(n)
    if not total:
        return f"{path}: no samples inside {root!r}"
    out = [f"{path}: {total} samples in {root}", "inclusive:"]
    out += [f"  {100 * v / total:5.1f}%  {k}" for k, v in incl.most_common(top)]
    out += ["self:"] + [f"  {100 * v / total:5.1f}%  {k}" for k, v in own.most_common(top // 2)]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.profile_search", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("problem", nargs="?", default="rs78u")
    ap.add_argument("search", nargs="?", default="paper", choices=("paper", "sophisticated"))
    ap.add_argument("--decisions", type=int, default=15)
    ap.add_argument("--summarise", default=None, metavar="RAW", help="summarise a py-spy raw file instead")
    ap.add_argument("--root", default=None, help="the function whose samples count (default: the search's)")
    args = ap.parse_args(argv)
    if args.summarise:
        print(summarise(args.summarise, args.root or "search"))
        return 0
    import torch

    from benchmarks.throughput import Bench
    torch.set_num_threads(1)
    b = Bench()
    for _ in range(args.decisions):
        t0 = time.perf_counter()
        r = b.decision(args.problem, args.search, None, None, 1)
        print(f"{args.problem} {args.search}: {r['simulations']} simulations in {time.perf_counter() - t0:.3f} s",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
