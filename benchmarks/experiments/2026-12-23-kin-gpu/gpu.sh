#!/usr/bin/env bash
# The GPU calls of 2026-12-23-kin-gpu, run on the device from the repository root after the wheel install:
#   bash benchmarks/experiments/2026-12-23-kin-gpu/gpu.sh sweep ur5e|aubo_i5 [BUDGET_S] [SWEEP_FILE]
# Results (sweep JSON/PNG, the saved networks, the log) go to $OUT.
set -uo pipefail
export PYTHONUNBUFFERED=1
here=benchmarks/experiments/2026-12-23-kin-gpu
case "$1" in
  sweep)
    robot=$2; budget=${3:-470}; sweep=${4:-$here/sweep-kin-gpu.json}
    python benchmarks/sweep.py "$sweep" --seeds 3 --robots "$robot" --num-envs 1024 \
      --budget-s "$budget" --eval-every 40 --name "kin-gpu-$robot" --out-dir "$OUT" \
      --save-params "$OUT/kin-gpu-$robot.npz" 2>&1 | tee "$OUT/kin-gpu-$robot.log"
    ;;
  *) echo "unknown step $1"; exit 2 ;;
esac
