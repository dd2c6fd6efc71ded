#!/bin/bash
# issue 27, session 10: the equal-time rows of the mixed leaf (the AlphaZero-iterated network, mix 0.5) against the
# rollout leaf, 100 unseen random layouts (0-99, environment seeds 0-99), both arms interleaved per episode;
# two jobs at a time on the 2-core machine and nothing else (job A and job B below, started together)
CK=docs/results/amortised27/ckpt/leaf27c3_it1.pt
D=docs/results/amortised27/c3
L="leaf --problem rocksample --heuristic --preferences task --random-layouts --first-layout 0 --seed 0 --episodes 100 \
   --threads 1 --checkpoint $CK --mix 0.5 --quiet"
job_a() {
  python -m benchmarks.amortised $L --n 7 --k 8 --seconds 0.05,0.1,0.25 --jsonl $D/time_rs78.jsonl --out $D/time_rs78.json
  python -m benchmarks.amortised $L --n 7 --k 8 --seconds 0.0625 --amortised-only 0.0625 --jsonl $D/time_rs78_quarter.jsonl \
      --out $D/time_rs78_quarter.json
  python -m benchmarks.amortised $L --n 11 --k 11 --seconds 0.05 --jsonl $D/time_rs1111_005.jsonl --out $D/time_rs1111_005.json
}
job_b() {
  python -m benchmarks.amortised $L --n 11 --k 11 --seconds 0.25,0.1 --jsonl $D/time_rs1111.jsonl --out $D/time_rs1111.json
}
case "$1" in a) job_a ;; b) job_b ;; *) echo "usage: rows.sh a|b"; exit 2 ;; esac
