#!/bin/bash
# issue 27, session 12: how far RS(7,8)'s rollout-leaf search is from its asymptote: the rollout arm alone at 15,000
# simulations per decision (2.5x what 0.25 s gave it on these layouts, 5,893; 15x 0.05 s's 1,003), the rows' layouts and
# seeds 0-99 in two halves (two jobs), to be paired with the rows' rollout arm at 0.05 / 0.1 / 0.25 s
# (c3/time_rs78.jsonl). A budget in simulations: the numbers do not depend on the machine's load
CK=docs/results/amortised27/ckpt/leaf27c3_it1.pt
D=docs/results/amortised27/c3/vector
L="leaf --problem rocksample --heuristic --preferences task --random-layouts --threads 1 --checkpoint $CK --quiet \
   --n 7 --k 8 --sims 15000 --exact-only 15000 --episodes 50"
case "$1" in
  a) python -m benchmarks.amortised $L --first-layout 0 --seed 0 --jsonl $D/sims15k_rs78_a.jsonl --out $D/sims15k_rs78_a.json ;;
  b) python -m benchmarks.amortised $L --first-layout 50 --seed 50 --jsonl $D/sims15k_rs78_b.jsonl --out $D/sims15k_rs78_b.json ;;
  *) echo "usage: asymptote78.sh a|b"; exit 2 ;;
esac
