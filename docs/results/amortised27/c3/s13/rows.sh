#!/bin/bash
# issue 27, session 13: RS(15,15)'s 0.1 s row replicated on layouts never used before (100-199, environment seeds
# 100-199; training used 5000+, tuning 200-299), the design unchanged (ckpt/leaf27c3_it1.pt, mix 0.5 against the
# rollout leaf, both arms interleaved per episode, 1 thread), in two halves of 50 started together as the only two
# jobs on the 2-core machine
CK=docs/results/amortised27/ckpt/leaf27c3_it1.pt
D=docs/results/amortised27/c3/s13
F="leaf --problem rocksample --heuristic --preferences task --random-layouts --episodes 50 --threads 1 \
   --checkpoint $CK --mix 0.5 --quiet --n 15 --k 15 --seconds 0.1"
job_a() {
  python -m benchmarks.amortised $F --first-layout 100 --seed 100 --jsonl $D/rep_rs1515_01a.jsonl --out $D/rep_rs1515_01a.json
}
job_b() {
  python -m benchmarks.amortised $F --first-layout 150 --seed 150 --jsonl $D/rep_rs1515_01b.jsonl --out $D/rep_rs1515_01b.json
}
# then a third row of RS(11,11) (and RS(7,8)) on layouts never used before, 300-399 (environment seeds 300-399),
# every budget, in two halves of 50 (c: 300-349, d: 350-399) started together as the only two jobs; decided before
# any of them ran, and reported whatever they show, beside the rows on 0-99 and 100-199 and pooled with them
T="leaf --problem rocksample --heuristic --preferences task --random-layouts --episodes 50 --threads 1 \
   --checkpoint $CK --mix 0.5 --quiet"
third() {  # $1: first layout (= first environment seed), $2: a / b
  for b in 0.25 0.1 0.05; do
    python -m benchmarks.amortised $T --n 11 --k 11 --first-layout $1 --seed $1 --seconds $b \
        --jsonl $D/rep3_rs1111_${b/./}$2.jsonl --out $D/rep3_rs1111_${b/./}$2.json
  done
  for b in 0.05 0.1 0.25; do
    python -m benchmarks.amortised $T --n 7 --k 8 --first-layout $1 --seed $1 --seconds $b \
        --jsonl $D/rep3_rs78_${b/./}$2.jsonl --out $D/rep3_rs78_${b/./}$2.json
  done
}
# last, the standard RS(7,8) layout (where SARSOP's 21.47 is published, 1.5 above both leaves at 0.25 s,
# c3/rows_std.sh): the rollout arm alone at 15,000 simulations per decision, environment seeds 0-99 in two halves,
# to be paired with c3/time_rs78std_025{a,b}.jsonl's rollout arm; a budget in simulations, so load-free
S="leaf --problem rocksample --heuristic --preferences task --threads 1 --checkpoint $CK --quiet \
   --n 7 --k 8 --sims 15000 --exact-only 15000 --episodes 50"
case "$1" in a) job_a ;; b) job_b ;; c) third 300 a ;; d) third 350 b ;;
  e) python -m benchmarks.amortised $S --seed 0 --jsonl $D/sims15k_rs78std_a.jsonl --out $D/sims15k_rs78std_a.json ;;
  f) python -m benchmarks.amortised $S --seed 50 --jsonl $D/sims15k_rs78std_b.jsonl --out $D/sims15k_rs78std_b.json ;;
  *) echo "usage: rows.sh a|b|c|d|e|f"; exit 2 ;; esac
