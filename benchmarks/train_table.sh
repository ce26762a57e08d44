#!/usr/bin/env bash
# Train every row of the comparison table (Tables 2-4, docs/evaluation.md) with one matched budget.
#   bash benchmarks/train_table.sh [CACHE_OR_DATA] [RUNS_DIR]
# BUDGET=quarter (default): the cpu preset, 4 batches of 64 per curriculum epoch (264 steps, a
#   quarter of the plain recipe's 1,056), the interpolation prior on, seed 0, no validation
#   during training (each row is its checkpoint-last.pt, so no run picks its best step on the
#   test clips). Two runs at a time, one thread each. rmi_1056 is RMI at the plain recipe's budget.
# BUDGET=full: four times the plain recipe's budget, 4,224 steps of 2 x 32 (configs/table-full.json:
#   the compiled recipe, configs/melody-fast-compiled.json: its curriculum, peak lr 2e-3 and cosine
#   from step 1,056, L_vfac in 3 cm/frame; RMI configs/table-full-rmi-1proc.json, the same schedule
#   and global batch in one process;
#   docs/training.md says why not L_vfac in 1 cm/frame), validation on the validation clips every 96
#   steps, each row its checkpoint-best.pt. One row at a time on both cores (torchrun, 2
#   processes of one thread): about two hours a row on the 2-core CPU. A stopped row resumes
#   where it stopped. ROWS="whole no_vfac" picks rows; MAX_STEPS=N stops each row at step N (a
#   smoke test); MAX_MINUTES=M stops each row after M minutes with checkpoint-last saved (run the
#   script again to resume it); rows already scored by `BUDGET=full bash benchmarks/eval_table.sh`
#   (RUNS_DIR/eval/rows) are skipped.
set -euo pipefail
budget=${BUDGET:-quarter}
data=${1:-cache/melody}
if [ "$budget" = full ]; then runs=${2:-runs/table-full}; else runs=${2:-runs/table}; fi
py=${PYTHON:-.venv/bin/python}
mkdir -p "$runs"
if [ -z "${1:-}" ]; then
  # One prepared cache (features, the seeded split, statistics) for every run; reused if there.
  $py -m keydance prepare ../shared/data/melody -o "$data"
fi
if [ "$budget" = full ]; then
  read -r -a jobs <<< "${ROWS:-whole one_lstm condition_fc one_decoder no_vfac no_key_loss rmi}"
else
  read -r -a jobs <<< "${ROWS:-whole one_lstm condition_fc one_decoder no_vfac no_key_loss rmi rmi_1056}"
fi
resume_flag() { [ -f "$1/checkpoint-last.pt" ] && echo --resume || true; }
run_full() {
  name=$1
  if [ -f "$runs/eval/rows/$name/results.json" ]; then echo "$name: scored already, skipped"; return 0; fi
  train=(-m keydance train --preset cpu --data "$data" --out "$runs/$name" --threads 1 --quiet
         $(resume_flag "$runs/$name") ${MAX_STEPS:+--max-steps $MAX_STEPS} ${MAX_MINUTES:+--max-minutes $MAX_MINUTES})
  # Both cores on one row: two DDP processes of one thread (the measured fastest layout here).
  ddp=(env OMP_NUM_THREADS=1 $py -m torch.distributed.run --standalone --nproc_per_node 2 "${train[@]}")
  local rc=0
  case $name in
    # RMI (no Transformers) in one process of one thread with the same global batch of 64
    # (configs/table-full-rmi-1proc.json), so it can share the machine with another run.
    rmi) env OMP_NUM_THREADS=1 $py "${train[@]}" --method rmi --config configs/table-full-rmi-1proc.json ;;
    whole) "${ddp[@]}" --config configs/table-full.json ;;
    *) "${ddp[@]}" --config configs/table-full.json --ablation "$name" ;;
  esac > "$runs/$name.log" 2>&1 || rc=$?
  # A row is finished when its whole schedule ran (not stopped by MAX_STEPS or MAX_MINUTES).
  if [ "$rc" = 0 ] && [ -z "${MAX_STEPS:-}${MAX_MINUTES:-}" ]; then touch "$runs/$name/finished"; fi
  echo "$name done ($rc)"
  return $rc
}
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
if [ "$budget" = full ]; then
  for name in "${jobs[@]}"; do run_full "$name"; done
else
  export -f run_one resume_flag; export data runs py
  printf '%s\n' "${jobs[@]}" | xargs -P 2 -I{} bash -c 'run_one {}'
fi
