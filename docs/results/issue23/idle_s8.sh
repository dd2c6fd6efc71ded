#!/bin/bash
# issue 23's figures on an idle machine (nothing else running); run from the repo root
set -x
O=docs/results/issue23
cat /proc/loadavg
python3 -m benchmarks.throughput --problems rs78f,rs1111f,rs1111u --searches paper,sophisticated --threads 1 --repeat 3 --compare 9d697b6 --out $O/throughput_compare_9d697b6_s8.json --overwrite 2>&1 | tee $O/throughput_compare_9d697b6_s8.txt
cat /proc/loadavg
python3 -m benchmarks.throughput --problems rs1111f,rs1515f --searches paper,sophisticated --threads 1 --sims 1350 --repeat 3 --out $O/throughput_rs1515_s8.json --overwrite 2>&1 | tee $O/throughput_rs1515_s8.txt
cat /proc/loadavg
