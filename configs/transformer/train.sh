#!/usr/bin/env bash
# The melody Transformer's recipe: the transformer family's cpu preset (every length 5..160 from
# the start, AdamW, cosine schedule) for 10,000 steps of 32 transitions, an eighth of them asking
# for their velocity factors times 0.5 to 1.8; one process on both cores of a 2-core machine,
# about 55 minutes there (THREADS=1 keeps it to one core where other work shares the machine).
# Run again after an interruption: it resumes.
# Usage: configs/transformer/train.sh CACHE RUN   (CACHE from `keydance prepare ../shared/data/melody`)
set -euo pipefail
cache=${1:?usage: train.sh CACHE RUN}
run=${2:?usage: train.sh CACHE RUN}
py=${PYTHON:-python}
here=$(cd "$(dirname "$0")" && pwd)
resume=()
[ -f "$run/checkpoint-last.pt" ] && resume=(--resume)
"$py" -m keydance train --method transformer --preset cpu --config "$here/melody.json" --data "$cache" \
  --out "$run" --threads "${THREADS:-2}" --quiet "${resume[@]}"
