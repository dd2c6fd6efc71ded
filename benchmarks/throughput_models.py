"""RockSample's three agent models (per-rock, factorised, unfactorised) as arms interleaved in one process
(benchmarks.throughput's Bench/run_arms), both searches, K = 16, 1 thread (docs/performance.md §7).

usage: python -m benchmarks.throughput_models rs78|rs1111 SIMS(0: the problem's budget) ROUNDS OUT.json [--overwrite]"""
import json, os, sys, torch
from benchmarks.throughput import Bench, run_arms
torch.set_num_threads(1)
from torchact.results import ResultsError, check_output, output_file
n_k, sims, repeat, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
overwrite = sys.argv[5:] == ["--overwrite"]
try:
    check_output(out, overwrite=overwrite, what="OUT")  # before the work
except ResultsError as e:
    sys.exit(f"error: {e}")
b = Bench()
load0 = os.getloadavg()
rows = []
for kind in ("paper", "sophisticated"):
    arms = {m: (lambda m=m, **r: b.decision(name=f"{n_k}{m}", **r)) for m in ("p", "f", "u")}
    res = run_arms(arms, {"search_kind": kind, "batch": 16, "sims": sims, "threads": 1}, repeat)
    row = {"problem": n_k, "search": kind, "batch": 16, "simulations": res["p"]["simulations"],
           "arms": {f"{n_k}{m}": v for m, v in res.items()},
           "per_rock_over_factorised": res["p"]["sims_per_s"] / res["f"]["sims_per_s"],
           "per_rock_over_unfactorised": res["p"]["sims_per_s"] / res["u"]["sims_per_s"],
           "same_q_per_rock_factorised": max(abs(a - c) for a, c in zip(res["p"]["q"], res["f"]["q"])),
           "same_action": res["p"]["action"] == res["f"]["action"]}
    print(kind, {m: round(res[m]["sims_per_s"]) for m in res}, "p/f %.2fx p/u %.2fx" % (
        row["per_rock_over_factorised"], row["per_rock_over_unfactorised"]), "max|dq| p-f", row["same_q_per_rock_factorised"], flush=True)
    rows.append(row)
with output_file(out, overwrite=overwrite, what="OUT") as f:
    json.dump({"argv": sys.argv[1:], "script": "benchmarks/throughput_models.py", "load_at_start": load0,
               "load_at_end": os.getloadavg(), "results": rows}, f, indent=1)
