#!/usr/bin/env bash
# The comparison of docs/evaluation.md (Tables 2-4 rebuilt for the melody data): every row of
# benchmarks/train_table.sh plus the shipped model and the interpolation baselines, each
# keydance model with and without the velocity-factor following step (RMI as published and
# with the step), on the melody test split. Two `keydance evaluate` runs in parallel (one
# thread each), merged by benchmarks/merge_eval.py into OUT_DIR/results.md.
#   bash benchmarks/eval_table.sh [RUNS_DIR] [OUT_DIR]
# BUDGET=full scores the rows of `BUDGET=full bash benchmarks/train_table.sh` (each row's
# checkpoint-best.pt, chosen on the validation clips) one row at a time, as each finishes, into
# OUT_DIR/rows/ROW (the baselines and the shipped model into rows/baselines), copies each row's
# training log to OUT_DIR/curves/ROW-metrics.jsonl with its plot, and merges whatever rows are
# scored into OUT_DIR/results.md. A row scored already is not scored again (delete its folder to
# redo it); a row still training (no RUNS_DIR/ROW/finished) is left for later.
set -euo pipefail
budget=${BUDGET:-quarter}
py=${PYTHON:-.venv/bin/python}
data=../shared/data/melody
ev() { OMP_NUM_THREADS=1 $py -m keydance evaluate --follow both --data "$data" "$@"; }
if [ "$budget" = full ]; then
  runs=${1:-runs/table-full}; out=${2:-$runs/eval}
  rows=(whole one_lstm condition_fc one_decoder no_vfac no_key_loss rmi)
  mkdir -p "$out/rows" "$out/curves"
  if [ ! -f "$out/rows/baselines/results.json" ]; then
    ev --methods interpolation interpolation+follow model --checkpoint checkpoints/melody.pt \
      --out "$out/rows/baselines" > "$out/rows/baselines.log" 2>&1
  fi
  for name in "${rows[@]}"; do
    [ -f "$out/rows/$name/results.json" ] && continue
    if [ ! -f "$runs/$name/finished" ]; then echo "$name: not finished, not scored"; continue; fi
    cp "$runs/$name/metrics.jsonl" "$out/curves/$name-metrics.jsonl"
    $py -m keydance plot-training "$out/curves/$name-metrics.jsonl" -o "$out/curves/$name.png" \
      | sed -n 1p > "$out/curves/$name-convergence.txt"
    ev --methods model --checkpoint "$runs/$name/checkpoint-best.pt" --out "$out/rows/$name" \
      > "$out/rows/$name.log" 2>&1
    echo "$name: scored -> $out/rows/$name"
  done
  parts=("$out/rows/baselines")
  for name in "${rows[@]}"; do [ -f "$out/rows/$name/results.json" ] && parts+=("$out/rows/$name"); done
  $py benchmarks/merge_eval.py "$out" "${parts[@]}"
  exit 0
fi
runs=${1:-runs/table}; out=${2:-$runs/eval}; ck=checkpoint-last.pt
mkdir -p "$out"
ev --methods interpolation interpolation+follow model --checkpoint checkpoints/melody.pt \
  "$runs"/{whole,one_lstm,condition_fc}/$ck --out "$out/part-a" > "$runs/eval-a.log" 2>&1 &
a=$!
ev --methods model --checkpoint "$runs"/{one_decoder,no_vfac,no_key_loss,rmi}/$ck "$runs"/rmi_1056/checkpoint-best.pt \
  --out "$out/part-b" > "$runs/eval-b.log" 2>&1 &
b=$!
wait $a
wait $b
$py benchmarks/merge_eval.py "$out" "$out/part-a" "$out/part-b"
