"""The rows' table (issue 27, session 10): per file and budget, both arms' ADR, the paired difference, simulations and
wall seconds per decision (episode totals / steps), the leaf's share of the learned arm's time, the load.
python docs/results/amortised27/c3/rows_table.py docs/results/amortised27/c3/time_*.jsonl; an argument A.jsonl+B.jsonl
is one row set in several files (session 11's RS(15,15) 0.25 s row in two halves); episodes pair by their seed."""
import collections
import json
import sys


def mse(x):
    m = sum(x) / len(x)
    return m, (sum((y - m) ** 2 for y in x) / (len(x) - 1) / len(x)) ** 0.5 if len(x) > 1 else float("nan")


for f in sys.argv[1:]:
    rows = [json.loads(line) for part in f.split("+") for line in open(part) if line.strip()]
    by = collections.defaultdict(dict)
    for r in rows:
        by[(r["budget"], r["seed"])][r["arm"]] = r
    for b in sorted({k[0] for k in by}):
        eps = [v for k, v in by.items() if k[0] == b]
        pairs = [v for v in eps if len(v) == 2]
        out = {"file": f, "budget_s": b}
        for arm in ("exact", "amortised"):
            rs = [v[arm] for v in eps if arm in v]
            if not rs:
                continue
            m, s = mse([r["discounted_return"] for r in rs])
            steps = sum(r["steps"] for r in rs)
            out[arm] = {"N": len(rs), "adr": round(m, 2), "se": round(s, 2), "steps": round(steps / len(rs), 1),
                        "sims_per_decision": round(sum(r["simulations"] for r in rs) / steps),
                        "s_per_decision": round(sum(r["seconds"] for r in rs) / steps, 4),
                        "slowest_episode_mean_s": round(max(r["seconds"] / max(1, r["steps"]) for r in rs), 4),
                        **({"slowest_decision_s": round(max(r["max_decision_seconds"] for r in rs), 4)}
                           if all("max_decision_seconds" in r for r in rs) else {}),  # rows since session 11
                        "load": round(sum(r["loadavg"] for r in rs) / len(rs), 2)}
            if arm == "amortised":
                out[arm]["leaf_share"] = round(sum(r["leaf_seconds"] for r in rs) / sum(r["seconds"] for r in rs), 3)
        if pairs:
            m, s = mse([v["amortised"]["discounted_return"] - v["exact"]["discounted_return"] for v in pairs])
            out["paired"] = {"N": len(pairs), "diff": round(m, 2), "se": round(s, 2), "z": round(m / s, 2) if s else None}
        print(json.dumps(out))
