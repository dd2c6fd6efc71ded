"""The perfect-information ceiling of RockSample records: for each episode, the discounted return of the best
tour when every rock's quality is known from the start (collect good rocks in the best order, then exit east;
discount 0.95, +10 per good rock, +10 at the exit), read from the record's ``rocks_good`` and the layout in its
``.config.json``. An upper bound on any policy's return on that episode; the POMDP optimum (SARSOP 21.47 on
RS(7,8)) lies between it and ours.

    python docs/results/task_sims/s8_fullinfo.py FILE.jsonl [...]
"""
import functools
import json
import statistics as st
import sys

DISCOUNT = 0.95


def ceiling(n, rocks, start, good):
    @functools.lru_cache(None)
    def v(p, left):
        best = DISCOUNT ** (n - 1 - p[0]) * 10                    # walk to the east column, exit (+10 on that step)
        for i in left:
            t = abs(rocks[i][0] - p[0]) + abs(rocks[i][1] - p[1])
            best = max(best, DISCOUNT ** t * (10 + DISCOUNT * v(tuple(rocks[i]), left - {i})))
        return best
    return v(tuple(start), frozenset(good))


for f in sys.argv[1:]:
    lay = json.load(open(f + ".config.json"))["problem_options"]["layout_cells"]
    rs = [json.loads(line) for line in open(f) if line.strip()]
    ub = [ceiling(lay["n"], lay["rocks"], lay["start"], [i for i, c in enumerate(r["rocks_good"]) if c == "1"])
          for r in rs]
    ours = [r["discounted_return"] for r in rs]
    print(f"{f}: N {len(rs)}  perfect information {st.mean(ub):.2f}  ours {st.mean(ours):.2f}  "
          f"gap {st.mean(u - o for u, o in zip(ub, ours)):.2f}")
