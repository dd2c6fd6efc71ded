#!/bin/bash
# issue 27, session 11: the mixed leaf (the rows' design) against the rollout leaf on the *standard* RS(7,8) layout
# at 0.25 s per decision, where a published near-optimal value exists (SARSOP 21.47); environment seeds 0-99 in two
# halves (job a: 0-49, job b: 50-99), the only two jobs on the 2-core machine
CK=docs/results/amortised27/ckpt/leaf27c3_it1.pt
D=docs/results/amortised27/c3
L="leaf --problem rocksample --heuristic --preferences task --threads 1 --checkpoint $CK --mix 0.5 --quiet \
   --n 7 --k 8 --episodes 50 --seconds 0.25"
case "$1" in
  a) python -m benchmarks.amortised $L --seed 0 --jsonl $D/time_rs78std_025a.jsonl --out $D/time_rs78std_025a.json ;;
  b) python -m benchmarks.amortised $L --seed 50 --jsonl $D/time_rs78std_025b.jsonl --out $D/time_rs78std_025b.json ;;
  *) echo "usage: rows_std.sh a|b"; exit 2 ;;
esac
