"""Paired stats of `benchmarks.amortised leaf` JSONL (issue 27, session 10): `python docs/results/amortised27/c3/pair.py FILE [FILE ...]`; per budget, the learned arm against the rollout ("exact") arm of the same episode."""
import json, sys, math, collections
rows = [json.loads(l) for f in sys.argv[1:] for l in open(f) if l.strip()]
by = collections.defaultdict(dict)
for r in rows:
    by[(r["budget"], r["episode"])][r["arm"]] = r
for b in sorted({k[0] for k in by}):
    ps = [v for k, v in by.items() if k[0] == b and "exact" in v and "amortised" in v]
    ex = [p["exact"]["discounted_return"] for p in ps]; am = [p["amortised"]["discounted_return"] for p in ps]
    d = [a - e for a, e in zip(am, ex)]
    n = len(d)
    if n < 2: continue
    m = lambda x: sum(x) / len(x)
    se = lambda x: (sum((y - m(x)) ** 2 for y in x) / (len(x) - 1) / len(x)) ** 0.5
    st = lambda arm: m([p[arm]["steps"] for p in ps])
    sims = lambda arm: m([sum(p[arm]["simulations"]) / max(1, len(p[arm]["simulations"])) if isinstance(p[arm]["simulations"], list) else p[arm]["simulations"] for p in ps])
    print(f"budget {b}: N={n} rollout {m(ex):.2f}±{se(ex):.2f} learned {m(am):.2f}±{se(am):.2f} diff {m(d):+.2f}±{se(d):.2f} ({m(d)/se(d) if se(d) else 0:+.1f} se) steps {st('exact'):.1f}/{st('amortised'):.1f} sims {sims('exact'):.0f}/{sims('amortised'):.0f} load {m([p['exact']['loadavg'] for p in ps]):.1f}")
