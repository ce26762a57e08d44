#!/usr/bin/env bash
# The controls model's recipe: the plain melody Transformer (checkpoints/melody-per-frame-controls.pt)
# widened to take every control optionally (model.controls) and fine-tuned with each control
# dropped or coarsened at random per window (control_drop), for 8,000 steps of 32 transitions
# of 5 to 160 frames; one process on both cores of a 2-core machine. Run again after an
# interruption: it resumes.
# Usage: configs/controls/train.sh CACHE RUN [CONFIG]   (CACHE from `keydance prepare ../shared/data/melody`)
set -euo pipefail
cache=${1:?usage: train.sh CACHE RUN [CONFIG]}
run=${2:?usage: train.sh CACHE RUN [CONFIG]}
here=$(cd "$(dirname "$0")" && pwd)
config=${3:-$here/c1.json}
py=${PYTHON:-python}
resume=()
[ -f "$run/checkpoint-last.pt" ] && resume=(--resume)
"$py" -m keydance train --method transformer --preset cpu --config "$config" --data "$cache" \
  --out "$run" --threads "${THREADS:-2}" --quiet ${MAX_MINUTES:+--max-minutes "$MAX_MINUTES"} "${resume[@]}"
