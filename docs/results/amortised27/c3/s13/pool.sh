#!/bin/bash
# issue 27, session 13: every equal-time row of the rows' design (ckpt/leaf27c3_it1.pt, mix 0.5, against the rollout
# leaf; 100 episodes each) per layout set, and pooled over the layout sets (episodes pair by seed = layout; each
# budget's rows on disjoint seeds). The rows of record on layouts 0-99 are the latest run of each budget (the vector
# network's 0.05 s rows, session 12; sessions 10 and 11 at 0.1 / 0.25 s); none is left out of a pool.
C=docs/results/amortised27/c3
V=$C/vector
S=$C/s13
T="python $C/rows_table.py"
echo "# RS(11,11): 0-99 | 100-199 | 300-399 | pooled"
$T $V/time_rs1111_005.jsonl $V/rep_rs1111_005.jsonl $S/rep3_rs1111_005a.jsonl+$S/rep3_rs1111_005b.jsonl \
   $V/time_rs1111_005.jsonl+$V/rep_rs1111_005.jsonl+$S/rep3_rs1111_005a.jsonl+$S/rep3_rs1111_005b.jsonl
$T $C/time_rs1111.jsonl $V/rep_rs1111_01a.jsonl+$V/rep_rs1111_01b.jsonl+$V/rep_rs1111_025a.jsonl+$V/rep_rs1111_025b.jsonl \
   $S/rep3_rs1111_01a.jsonl+$S/rep3_rs1111_01b.jsonl+$S/rep3_rs1111_025a.jsonl+$S/rep3_rs1111_025b.jsonl \
   $C/time_rs1111.jsonl+$V/rep_rs1111_01a.jsonl+$V/rep_rs1111_01b.jsonl+$V/rep_rs1111_025a.jsonl+$V/rep_rs1111_025b.jsonl+$S/rep3_rs1111_01a.jsonl+$S/rep3_rs1111_01b.jsonl+$S/rep3_rs1111_025a.jsonl+$S/rep3_rs1111_025b.jsonl
echo "# RS(15,15): 0-99 | 100-199 | pooled"
$T $V/time_rs1515_005.jsonl $V/rep_rs1515_005.jsonl $V/time_rs1515_005.jsonl+$V/rep_rs1515_005.jsonl
$T $C/time_rs1515_01.jsonl $S/rep_rs1515_01a.jsonl+$S/rep_rs1515_01b.jsonl \
   $C/time_rs1515_01.jsonl+$S/rep_rs1515_01a.jsonl+$S/rep_rs1515_01b.jsonl
$T $C/time_rs1515_025a.jsonl+$C/time_rs1515_025b.jsonl $V/rep_rs1515_025a.jsonl+$V/rep_rs1515_025b.jsonl \
   $C/time_rs1515_025a.jsonl+$C/time_rs1515_025b.jsonl+$V/rep_rs1515_025a.jsonl+$V/rep_rs1515_025b.jsonl
echo "# RS(7,8): 0-99 | 300-399 | pooled (0.05 s: the vector network's row on 0-99)"
$T $V/time_rs78_005.jsonl $S/rep3_rs78_005a.jsonl+$S/rep3_rs78_005b.jsonl $V/time_rs78_005.jsonl+$S/rep3_rs78_005a.jsonl+$S/rep3_rs78_005b.jsonl
R3="$S/rep3_rs78_01a.jsonl+$S/rep3_rs78_01b.jsonl+$S/rep3_rs78_025a.jsonl+$S/rep3_rs78_025b.jsonl"
F=/tmp/time_rs78_s10_01_025.jsonl  # session 10's RS(7,8) rows at 0.1 and 0.25 s (its 0.05 s row, scalar network, is the vector row's seeds)
python3 -c "import json,sys; [print(l, end='') for l in open(sys.argv[1]) if json.loads(l)['budget'] != 0.05]" \
    $C/time_rs78.jsonl > $F
$T $F $R3 $F+$R3
rm -f $F
