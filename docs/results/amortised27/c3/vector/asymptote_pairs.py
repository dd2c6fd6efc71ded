"""issue 27, session 12: the rollout arm at 15,000 simulations per decision against the same arm at the rows' wall
budgets, paired by environment seed (= layout seed): `python docs/results/amortised27/c3/vector/asymptote_pairs.py`"""
import json, math
D = "docs/results/amortised27/c3/"
def rows(f):
    return [json.loads(l) for l in open(D + f) if l.strip()]
big = {r["seed"]: r for f in ("vector/sims15k_rs78_a.jsonl", "vector/sims15k_rs78_b.jsonl") for r in rows(f)
       if r["arm"] == "exact"}
arms = {f"{b} s (session 10)": {r["seed"]: r for r in rows("time_rs78.jsonl") if r["arm"] == "exact" and r["budget"] == b}
        for b in (0.05, 0.1, 0.25)}
arms["0.05 s (session 12)"] = {r["seed"]: r for r in rows("vector/time_rs78_005.jsonl") if r["arm"] == "exact"}
m = lambda x: sum(x) / len(x)
se = lambda x: (sum((y - m(x)) ** 2 for y in x) / (len(x) - 1) / len(x)) ** 0.5
spd = lambda rs: sum(r["simulations"] for r in rs) / sum(r["steps"] for r in rs)
b = list(big.values())
print(f"15,000 simulations: N={len(b)} ADR {m([r['discounted_return'] for r in b]):.2f} ± "
      f"{se([r['discounted_return'] for r in b]):.2f}, {spd(b):.0f} simulations / decision, "
      f"{m([r['steps'] for r in b]):.1f} steps")
for name, a in arms.items():
    s = sorted(set(a) & set(big))
    d = [big[k]["discounted_return"] - a[k]["discounted_return"] for k in s]
    x = [a[k]["discounted_return"] for k in s]
    print(f"15,000 sims − rollout at {name}: N={len(s)} ({m(x):.2f} ± {se(x):.2f}, {spd([a[k] for k in s]):.0f} sims / "
          f"decision): {m(d):+.2f} ± {se(d):.2f} ({m(d) / se(d):+.1f} s.e.)")
