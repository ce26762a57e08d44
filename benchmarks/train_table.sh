#!/usr/bin/env bash
# Train every row of the README's comparison table (Tables 2-4) with one matched budget:
# the cpu preset, 4 batches of 64 per curriculum epoch (264 steps, a quarter of the shipped
# melody model's 1,056), the interpolation prior on, seed 0, no validation during training (each
# row is its checkpoint-last.pt, so no run picks its best step on the test clips). Two runs at a
# time, one thread each. rmi_1056 is RMI at the shipped model's own budget and recipe instead.
#   bash benchmarks/train_table.sh [CACHE_OR_DATA] [RUNS_DIR]
set -euo pipefail
data=${1:-cache/melody}
runs=${2:-runs/table}
py=${PYTHON:-.venv/bin/python}
mkdir -p "$runs"
if [ -z "${1:-}" ]; then
  # One prepared cache (features, the seeded split, statistics) for every run; reused if there.
  $py -m keydance prepare ../shared/data/melody -o "$data"
fi
jobs=(whole one_lstm condition_fc one_decoder no_vfac no_key_loss rmi rmi_1056)
resume_flag() { [ -f "$1/checkpoint-last.pt" ] && echo --resume || true; }
run_one() {
  name=$1
  if [ "$name" = rmi_1056 ]; then
    # RMI at the shipped melody model's budget and recipe (1,056 steps, validation, best step).
    $py -m keydance train --method rmi --preset cpu --config configs/melody-rmi.json \
      --data "$data" --out "$runs/$name" --threads 1 --quiet $(resume_flag "$runs/$name")
  elif [ "$name" = rmi ]; then
    $py -m keydance train --method rmi --preset cpu --config configs/table-rmi.json \
      --data "$data" --out "$runs/$name" --threads 1 --quiet $(resume_flag "$runs/$name")
  elif [ "$name" = whole ]; then
    $py -m keydance train --preset cpu --config configs/table-prior.json \
      --data "$data" --out "$runs/$name" --threads 1 --quiet $(resume_flag "$runs/$name")
  else
    $py -m keydance train --preset cpu --config configs/table-prior.json --ablation "$name" \
      --data "$data" --out "$runs/$name" --threads 1 --quiet $(resume_flag "$runs/$name")
  fi > "$runs/$name.log" 2>&1
  echo "$name done ($?)"
}
export -f run_one resume_flag; export data runs py
printf '%s\n' "${jobs[@]}" | xargs -P 2 -I{} bash -c 'run_one {}'
