#!/bin/bash
# issue 27, session 11: AlphaZero's value target z (the realised value-to-go of the search's own play) beside the
# search's backed-up values, for RockSample at the defaults (c = 3, eps = 0.2). Run from the repository root.
#   mc.sh labels78 | labels1111 | train_m2 | train_m1 | screen M | screen11 M | report
R=${RUNS:-runs/s11}
D=docs/results/amortised27/c3
C="--problem rocksample --heuristic --preferences task --target leaf --epochs 30 --lr 2e-3 --batch-size 512 \
   --threads 1 --activation ReLU --pair-weight 1 --hidden 32,32"
SP="--sims 2000 --explore 0 --twin-every 0 --mc --siblings --deep-sets 6 --deep-max 6 --min-visits 10 --quiet"
mkdir -p $R
case "$1" in
  labels78)   python -m train.selfplay --out $R/sp_mc_a.jsonl --episodes 100 --sizes 7x8 --seed 12000 $SP ;;
  labels1111) python -m train.selfplay --out $R/sp_mc_b.jsonl --episodes 60 --sizes 11x11 --seed 13000 $SP ;;
  train_m2)   # M2: AlphaZero's z alone (the realised values-to-go and the roots of the new RS(7,8) episodes)
    python -m train.amortised $C --selfplay $R/sp_mc_a.jsonl --kinds root,mc --pair-weight 0 --out $R/m2.pt --overwrite ;;
  train_m1)   # M1: session 10's labels (the rollout and the learned search's root, node, child rows) + all new rows
    cat ${SP10:-/tmp/s10/sp_ab_it1.jsonl} $R/sp_mc_a.jsonl $R/sp_mc_b.jsonl > $R/sp_m1.jsonl
    python -m train.amortised $C --selfplay $R/sp_m1.jsonl --kinds root,node,child,mc --out $R/m1.pt --overwrite ;;
  screen)     # equal simulations on the tuning layouts 200-299, as session 10's screen (the rollout arm: its file)
    python -m benchmarks.amortised leaf --problem rocksample --heuristic --preferences task --n 7 --k 8 \
      --random-layouts --first-layout 200 --seed 200 --episodes 100 --threads 1 --sims 1000 --checkpoint $R/$2.pt \
      --mix ${MIX:-0.5} --amortised-only 1000 --jsonl $D/screen/scr_${2}_m${MIX:-0.5}_s1000.jsonl --quiet ;;
  screen11)   # RS(11,11), tuning layouts 200-249
    python -m benchmarks.amortised leaf --problem rocksample --heuristic --preferences task --n 11 --k 11 \
      --random-layouts --first-layout 200 --seed 200 --episodes 50 --threads 1 --sims 1000 --checkpoint $R/$2.pt \
      --mix ${MIX:-0.5} --amortised-only 1000 --jsonl $D/screen/scr11_${2}_m${MIX:-0.5}_s1000.jsonl --quiet ;;
  report) cat $R/sp_mc_a.jsonl $R/sp_mc_b.jsonl > $R/sp_mc.jsonl
          python -m train.selfplay report --data $R/sp_mc.jsonl --out $D/mc_report.json ;;
  *) echo "usage: mc.sh labels78|labels1111|train_m1|train_m2|screen M|screen11 M|report"; exit 2 ;;
esac
