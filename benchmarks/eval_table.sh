#!/usr/bin/env bash
# The README's comparison (Tables 2-4 rebuilt for the melody data): every row of
# benchmarks/train_table.sh plus the shipped model and the interpolation baselines, each
# keydance model with and without the velocity-factor following step (RMI as published and
# with the step), on the melody test split. Two `keydance evaluate` runs in parallel (one
# thread each), merged by benchmarks/merge_eval.py into OUT_DIR/results.md.
#   bash benchmarks/eval_table.sh [RUNS_DIR] [OUT_DIR]
# BUDGET=full scores the rows of `BUDGET=full bash benchmarks/train_table.sh` (each row's
# checkpoint-best.pt, chosen on the validation clips) into docs/eval-table-full.
set -euo pipefail
budget=${BUDGET:-quarter}
if [ "$budget" = full ]; then
  runs=${1:-runs/table-full}; out=${2:-docs/eval-table-full}; ck=checkpoint-best.pt
else
  runs=${1:-runs/table}; out=${2:-docs/eval-table}; ck=checkpoint-last.pt
fi
py=${PYTHON:-.venv/bin/python}
data=../shared/data/melody
mkdir -p "$out"
ev() { OMP_NUM_THREADS=1 $py -m keydance evaluate --follow both --data "$data" "$@"; }
ev --methods interpolation interpolation+follow model --checkpoint checkpoints/melody.pt \
  "$runs"/{whole,one_lstm,condition_fc}/$ck --out "$out/part-a" > "$runs/eval-a.log" 2>&1 &
a=$!
extra=()
[ "$budget" = full ] || extra=("$runs"/rmi_1056/checkpoint-best.pt)
ev --methods model --checkpoint "$runs"/{one_decoder,no_vfac,no_key_loss,rmi}/$ck "${extra[@]}" \
  --out "$out/part-b" > "$runs/eval-b.log" 2>&1 &
b=$!
wait $a
wait $b
$py benchmarks/merge_eval.py "$out" "$out/part-a" "$out/part-b"
