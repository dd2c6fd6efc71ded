#!/bin/bash
# issue 27, session 11: the RS(15,15) equal-time rows of the same mixed leaf as rows.sh (iterated once, mix 0.5, chosen on
# the tuning layouts at session 10, never on these) against the rollout leaf, 100 unseen random layouts (0-99,
# environment seeds 0-99), both arms interleaved per episode; the 0.25 s row in two halves (layouts 0-49 and 50-99,
# the same episodes as one 100-episode run) so that the two jobs, started together on the 2-core machine with nothing
# else running, take about the same time
CK=docs/results/amortised27/ckpt/leaf27c3_it1.pt
D=docs/results/amortised27/c3
L="leaf --problem rocksample --heuristic --preferences task --random-layouts --threads 1 --checkpoint $CK --mix 0.5 \
   --quiet --n 15 --k 15"
job_a() {
  python -m benchmarks.amortised $L --first-layout 0 --seed 0 --episodes 50 --seconds 0.25 \
      --jsonl $D/time_rs1515_025a.jsonl --out $D/time_rs1515_025a.json
  python -m benchmarks.amortised $L --first-layout 0 --seed 0 --episodes 100 --seconds 0.1 \
      --jsonl $D/time_rs1515_01.jsonl --out $D/time_rs1515_01.json
}
job_b() {
  python -m benchmarks.amortised $L --first-layout 50 --seed 50 --episodes 50 --seconds 0.25 \
      --jsonl $D/time_rs1515_025b.jsonl --out $D/time_rs1515_025b.json
  python -m benchmarks.amortised $L --first-layout 0 --seed 0 --episodes 100 --seconds 0.05 \
      --jsonl $D/time_rs1515_005.jsonl --out $D/time_rs1515_005.json
}
case "$1" in a) job_a ;; b) job_b ;; *) echo "usage: rows15.sh a|b"; exit 2 ;; esac
