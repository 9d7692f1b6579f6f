#!/usr/bin/env bash
# The GPU calls of pending kinematic sweeps (sweep-kin-gpu2.json, sweep-track-pose-kin.json), run on the device from the repository root after the wheel install:
#   bash benchmarks/experiments/pending/gpu-kin2.sh ROBOT [BUDGET_S] [SWEEP_FILE] [NAME]
# Results (sweep JSON/PNG, the saved networks, the log) go to $OUT.
set -uo pipefail
export PYTHONUNBUFFERED=1
here=benchmarks/experiments/pending
robot=$1; budget=${2:-450}; sweep=${3:-$here/sweep-kin-gpu2.json}; name=${4:-kin-gpu2-$robot}
python benchmarks/sweep.py "$sweep" --seeds 3 --robots "$robot" --num-envs 1024 \
  --budget-s "$budget" --eval-every 40 --name "$name" --out-dir "$OUT" \
  --save-params "$OUT/$name.npz" 2>&1 | tee "$OUT/$name.log"
