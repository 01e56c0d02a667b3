#!/usr/bin/env bash
# Control for SAI's failure: pi_A(1) fine-tuned exactly as pi_A(3) is (1500 steps from pi_A1,
# same options), on its Stage-1 demonstrations alone, no Stage-3 data; deployed as SAI's robot A
# beside pi_B(2) on the same 30 seeds. If it fails as pi_A(3) does, the fine-tuning fails, not
# the Stage-3 labels. Run from the repository root: finetune_control.sh RUN_DIR CONTROL_DIR
# (the same command resumes).
set -euo pipefail
run=$1 control=$2
[ -d "$control" ] || cp -a "$run" "$control"
if [ ! -f "$control/pi_A3_stage1_only.pt" ]; then
  .venv/bin/sai-console train --dataset "$control/dataset" --out "$control/pi_A3_stage1_only.pt" --robot A \
    --stages stage1 --tasks painting --outcomes success failure --chunk 100 --steps 1500 \
    --history-start held --image-downsample 1 --init "$control/checkpoints/pi_A1.pt"
fi
redo=()
if [ ! -f "$control/control-evaluated" ]; then  # "eval sai" again, now deploying the control as pi_A3.pt
  cp "$control/pi_A3_stage1_only.pt" "$control/checkpoints/pi_A3.pt"
  redo=(--redo "eval sai")
fi
.venv/bin/sai-console experiment --out "$control" --stage3-episodes 10 --rollouts 30 --ablations --lockstep "${redo[@]}"
touch "$control/control-evaluated"
