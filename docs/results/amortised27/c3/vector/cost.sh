#!/bin/bash
# issue 27, session 12: the rows' checkpoint (32-32 ReLU) per leaf and per simulation, the vector layers
# (TORCHACT_NET_VECTOR=1, the default) against the scalar loops (=0), alternating run by run, three rounds,
# RS(7,8) / RS(11,11) / RS(15,15) at 300 and 1,300 simulations; one job on an idle machine
D=docs/results/amortised27/c3/vector
CK=docs/results/amortised27/ckpt/leaf27c3_it1.pt
for round in 1 2 3; do
  for size in "7 8" "11 11" "15 15"; do
    set -- $size
    for sims in 300 1300; do
      for v in 1 0; do
        TORCHACT_NET_VECTOR=$v python -m benchmarks.amortised cost --checkpoint $CK --n $1 --k $2 \
            --search-sims $sims --out $D/cost_v${v}.jsonl > /dev/null
      done
    done
  done
done
