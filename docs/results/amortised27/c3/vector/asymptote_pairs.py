"""issue 27, sessions 12-13: the rollout arm at 15,000 simulations per decision against the rows' arms at their wall
budgets, paired by environment seed (= layout seed): `python docs/results/amortised27/c3/vector/asymptote_pairs.py`
(the random layouts 0-99, session 12) or `... std` (the standard RS(7,8) layout, seeds 0-99, session 13: against
both arms of c3/rows_std.sh's 0.25 s row)"""
import json
import sys

D = "docs/results/amortised27/c3/"


def rows(f):
    return [json.loads(line) for line in open(D + f) if line.strip()]


def by_seed(files, arm, budget=None):
    return {r["seed"]: r for f in files for r in rows(f) if r["arm"] == arm and budget in (None, r["budget"])}


if sys.argv[1:] == ["std"]:
    big = by_seed(("s13/sims15k_rs78std_a.jsonl", "s13/sims15k_rs78std_b.jsonl"), "exact")
    std = ("time_rs78std_025a.jsonl", "time_rs78std_025b.jsonl")
    arms = {"0.25 s, rollout leaf (session 11)": by_seed(std, "exact"),
            "0.25 s, mixed learned leaf (session 11)": by_seed(std, "amortised")}
else:
    big = by_seed(("vector/sims15k_rs78_a.jsonl", "vector/sims15k_rs78_b.jsonl"), "exact")
    arms = {f"rollout at {b} s (session 10)": by_seed(("time_rs78.jsonl",), "exact", b) for b in (0.05, 0.1, 0.25)}
    arms["rollout at 0.05 s (session 12)"] = by_seed(("vector/time_rs78_005.jsonl",), "exact")


def m(x):
    return sum(x) / len(x)


def se(x):
    return (sum((y - m(x)) ** 2 for y in x) / (len(x) - 1) / len(x)) ** 0.5


def spd(rs):
    return sum(r["simulations"] for r in rs) / sum(r["steps"] for r in rs)


b = list(big.values())
print(f"15,000 simulations: N={len(b)} ADR {m([r['discounted_return'] for r in b]):.2f} ± "
      f"{se([r['discounted_return'] for r in b]):.2f}, {spd(b):.0f} simulations / decision, "
      f"{m([r['steps'] for r in b]):.1f} steps")
for name, a in arms.items():
    s = sorted(set(a) & set(big))
    d = [big[k]["discounted_return"] - a[k]["discounted_return"] for k in s]
    x = [a[k]["discounted_return"] for k in s]
    print(f"15,000 sims − {name}: N={len(s)} ({m(x):.2f} ± {se(x):.2f}, {spd([a[k] for k in s]):.0f} sims / "
          f"decision): {m(d):+.2f} ± {se(d):.2f} ({m(d) / se(d):+.1f} s.e.)")
