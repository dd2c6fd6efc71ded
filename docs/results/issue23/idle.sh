#!/bin/bash
# issue 23's figures on an idle machine (nothing else running); run from the repo root as
#   bash docs/results/issue23/idle.sh TAG [full]
# TAG names the outputs (s8, s9, ...); "full" adds the threads and per-node-cost runs (the seventh landing's set)
set -x
T=${1:?give a tag, e.g. s9}
O=docs/results/issue23
cat /proc/loadavg
python3 -m benchmarks.throughput --problems rs78f,rs1111f,rs1111u --searches paper,sophisticated --threads 1 --repeat 3 --compare 9d697b6 --out $O/throughput_compare_9d697b6_$T.json --overwrite 2>&1 | tee $O/throughput_compare_9d697b6_$T.txt
cat /proc/loadavg
python3 -m benchmarks.throughput --problems rs1111f,rs1515f --searches paper,sophisticated --threads 1 --sims 1350 --repeat 3 --out $O/throughput_rs1515_$T.json --overwrite 2>&1 | tee $O/throughput_rs1515_$T.txt
cat /proc/loadavg
if [ "$2" = full ]; then
  python3 -m benchmarks.throughput --problems rs78f,rs1111f --searches paper,sophisticated --threads 1,2 --repeat 3 --out $O/throughput_threads_$T.json --overwrite 2>&1 | tee $O/throughput_threads_$T.txt
  cat /proc/loadavg
  python3 -m benchmarks.node_cost --out $O/node_cost_$T.json --plot docs/node_cost.png --overwrite 2>&1 | tee $O/node_cost_$T.txt
  cat /proc/loadavg
fi
