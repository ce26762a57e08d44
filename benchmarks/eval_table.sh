#!/usr/bin/env bash
# The README's comparison (Tables 2-4 rebuilt for the melody data): every row of
# benchmarks/train_table.sh plus the shipped model and the interpolation baselines, each
# keydance model with and without the velocity-factor following step, on the melody test split.
#   bash benchmarks/eval_table.sh [RUNS_DIR] [OUT_DIR]
set -euo pipefail
runs=${1:-runs/table}
out=${2:-docs/eval-table}
py=${PYTHON:-.venv/bin/python}
cks=(checkpoints/melody.pt)
for name in whole one_lstm condition_fc one_decoder no_vfac no_key_loss rmi; do
  cks+=("$runs/$name/checkpoint-last.pt")
done
$py -m keydance evaluate --checkpoint "${cks[@]}" --methods interpolation interpolation+follow model \
  --follow both --data ../shared/data/melody --out "$out"
