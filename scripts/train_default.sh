#!/usr/bin/env bash
# The exact commands that produced rayinit/weights/default.safetensors (+ the regression and R+T twins
# in runs/default_{regression,rt}/, not shipped) on a 2-core CPU machine. Each stage stops cleanly after
# its wall-clock budget (checkpoint + export) and is resumable across sessions:
#   RESUME=1 DIFF_MIN=60 scripts/train_default.sh   # continues every runs/*/checkpoint.pt that exists
# Budgets (minutes): DIFF_MIN for the diffusion model, TWIN_MIN for each twin; DEADLINE (UTC, HH:MM)
# caps the twins so that everything stops before it. The shipped run: DEADLINE=20:07 (defaults otherwise).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DIFF_MIN=${DIFF_MIN:-84}
TWIN_MIN=${TWIN_MIN:-11}
DEADLINE=${DEADLINE:-}
export OMP_NUM_THREADS=2

resume_flag() {  # --resume where RESUME=1 and the run has a checkpoint
  if [[ "${RESUME:-0}" == 1 && -f "runs/$1/checkpoint.pt" ]]; then echo --resume; fi
}

budget() {  # min(want, minutes left before DEADLINE - 1)
  local want=$1
  if [[ -n "$DEADLINE" ]]; then
    local left=$(( ( $(date -u -d "$DEADLINE" +%s) - $(date -u +%s) ) / 60 - 1 ))
    (( left < want )) && want=$left
  fi
  echo "$want"
}

# 1. the shipped default: CPU-size ray diffusion on on-the-fly synthetic scenes
# shellcheck disable=SC2046
$PY -m rayinit.cli train --config configs/train/synthetic_cpu.json --out runs/default_diffusion \
  --max-minutes "$DIFF_MIN" --val-at-end --no-progress $(resume_flag default_diffusion) \
  --export rayinit/weights/default --export-dtype float16

# 2. the ray-regression twin and 3. the R+T baseline: same data, same (shorter) budget each
for name in regression rt; do
  m=$(budget "$TWIN_MIN")
  if (( m < 2 )); then echo "no time left for $name"; continue; fi
  # shellcheck disable=SC2046
  $PY -m rayinit.cli train --config "configs/train/synthetic_cpu_${name}.json" --out "runs/default_${name}" \
    --max-minutes "$m" --no-progress $(resume_flag "default_${name}")
done
