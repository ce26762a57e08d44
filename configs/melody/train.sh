#!/usr/bin/env bash
# The shipped melody model's recipe: four stages on the cpu preset, each from the last one's
# weights (fresh Adam), as 2 DDP processes of one thread (both cores of a 2-core machine), about
# 90 minutes there; then the average of stages 3 and 4 (docs/training.md explains each stage).
# Usage: configs/melody/train.sh CACHE RUNS   (CACHE from `keydance prepare ../shared/data/melody`)
set -euo pipefail
cache=${1:?usage: train.sh CACHE RUNS}
runs=${2:?usage: train.sh CACHE RUNS}
py=${PYTHON:-python}
here=$(cd "$(dirname "$0")" && pwd)
stage() {  # stage NAME [--init-from CHECKPOINT]
  local name=$1; shift
  [ -f "$runs/$name/checkpoint-last.pt" ] && [ -f "$runs/$name/done" ] && return 0
  local resume=()
  [ -f "$runs/$name/checkpoint-last.pt" ] && resume=(--resume)
  OMP_NUM_THREADS=1 "$py" -m torch.distributed.run --standalone --nproc_per_node 2 -m keydance train \
    --preset cpu --config "$here/$name.json" --ablation no_key_loss --data "$cache" --out "$runs/$name" \
    --threads 1 --quiet "${resume[@]}" "$@"
  touch "$runs/$name/done"
}
stage 1-curriculum
stage 2-all-lengths --init-from "$runs/1-curriculum/checkpoint-last.pt"
stage 3-long --init-from "$runs/2-all-lengths/checkpoint-last.pt"
stage 4-controls --init-from "$runs/3-long/checkpoint-last.pt"
"$py" -m keydance average "$runs/3-long/checkpoint-last.pt" "$runs/4-controls/checkpoint-last.pt" \
  --weights 0.5 0.5 -o "$runs/melody-average.pt"
