#!/bin/bash
# issue 27, session 12: the 0.05 s rows again with the vector network layers (c9a315a: the same values, 2.0-3.1x
# cheaper per call), the design unchanged (ckpt/leaf27c3_it1.pt, mix 0.5 against the rollout leaf, the rows of
# rows.sh / rows15.sh): 100 unseen random layouts (0-99, environment seeds 0-99), both arms interleaved per
# episode, two jobs started together on the 2-core machine with nothing else running. Only the 0.05 s rows: the
# budget where the learned arm's lower simulation count (0.71-0.75x) left the figure short
CK=docs/results/amortised27/ckpt/leaf27c3_it1.pt
D=docs/results/amortised27/c3/vector
L="leaf --problem rocksample --heuristic --preferences task --random-layouts --first-layout 0 --seed 0 --episodes 100 \
   --threads 1 --checkpoint $CK --mix 0.5 --quiet --seconds 0.05"
job_a() {
  python -m benchmarks.amortised $L --n 15 --k 15 --jsonl $D/time_rs1515_005.jsonl --out $D/time_rs1515_005.json
}
job_b() {
  python -m benchmarks.amortised $L --n 11 --k 11 --jsonl $D/time_rs1111_005.jsonl --out $D/time_rs1111_005.json
  python -m benchmarks.amortised $L --n 7 --k 8 --jsonl $D/time_rs78_005.jsonl --out $D/time_rs78_005.json
}
# the replication on layouts never used before (100-199, environment seeds 100-199; training used 5000+, tuning 200-299)
R="leaf --problem rocksample --heuristic --preferences task --random-layouts --first-layout 100 --seed 100 \
   --episodes 100 --threads 1 --checkpoint $CK --mix 0.5 --quiet --seconds 0.05"
job_c() {
  python -m benchmarks.amortised $R --n 15 --k 15 --jsonl $D/rep_rs1515_005.jsonl --out $D/rep_rs1515_005.json
}
job_d() {
  python -m benchmarks.amortised $R --n 11 --k 11 --jsonl $D/rep_rs1111_005.jsonl --out $D/rep_rs1111_005.json
}
# after the RS(11,11) 0.05 s row did not replicate there: RS(11,11)'s 0.1 and 0.25 s rows (reached at session 10 on
# layouts 0-99) on layouts 100-199 too, each budget in two halves of 50 so that the two jobs balance
H="leaf --problem rocksample --heuristic --preferences task --random-layouts --episodes 50 --threads 1 \
   --checkpoint $CK --mix 0.5 --quiet --n 11 --k 11"
job_e() {
  python -m benchmarks.amortised $H --first-layout 100 --seed 100 --seconds 0.25 --jsonl $D/rep_rs1111_025a.jsonl \
      --out $D/rep_rs1111_025a.json
  python -m benchmarks.amortised $H --first-layout 100 --seed 100 --seconds 0.1 --jsonl $D/rep_rs1111_01a.jsonl \
      --out $D/rep_rs1111_01a.json
}
job_f() {
  python -m benchmarks.amortised $H --first-layout 150 --seed 150 --seconds 0.25 --jsonl $D/rep_rs1111_025b.jsonl \
      --out $D/rep_rs1111_025b.json
  python -m benchmarks.amortised $H --first-layout 150 --seed 150 --seconds 0.1 --jsonl $D/rep_rs1111_01b.jsonl \
      --out $D/rep_rs1111_01b.json
}
# then RS(15,15)'s 0.25 s row on layouts 100-199, in two halves
F="leaf --problem rocksample --heuristic --preferences task --random-layouts --episodes 50 --threads 1 \
   --checkpoint $CK --mix 0.5 --quiet --n 15 --k 15 --seconds 0.25"
job_g() {
  python -m benchmarks.amortised $F --first-layout 100 --seed 100 --jsonl $D/rep_rs1515_025a.jsonl --out $D/rep_rs1515_025a.json
}
job_h() {
  python -m benchmarks.amortised $F --first-layout 150 --seed 150 --jsonl $D/rep_rs1515_025b.jsonl --out $D/rep_rs1515_025b.json
}
case "$1" in a) job_a ;; b) job_b ;; c) job_c ;; d) job_d ;; e) job_e ;; f) job_f ;; g) job_g ;; h) job_h ;;
  *) echo "usage: rows005.sh a|b|c|d|e|f|g|h"; exit 2 ;; esac
