#!/usr/bin/env bash
# Controls for SAI's failure, each deployed as SAI's robot A beside pi_B(2) on the same 30 seeds,
# on a copy of the run (its "eval sai" done again with the control as pi_A3.pt; the recorded
# rollouts carry its sha256). MODE:
#   stage1-finetune: pi_A(1) fine-tuned exactly as pi_A(3) is (1500 steps from pi_A1, the same
#     options) on its Stage-1 demonstrations alone, no Stage-3 data. If it fails as pi_A(3)
#     does, the fine-tuning fails, not the Stage-3 labels.
#   scratch: pi_A(3)'s data (Stage 1 and Stage 3, weight 5) trained from scratch as pi_A1 is
#     (3000 steps, no --init).
# Run from the repository root: pi_a3_controls.sh MODE RUN_DIR CONTROL_DIR [SEED] (SEED: the
# training seed, default 0; the same command resumes).
set -euo pipefail
mode=$1 run=$2 control=$3 seed=${4:-0}
case $mode in
  stage1-finetune) train=(--stages stage1 --steps 1500 --init "$control/checkpoints/pi_A1.pt") ;;
  scratch) train=(--stages stage1 stage3 --steps 3000) ;;
  *) echo "MODE is stage1-finetune or scratch" >&2; exit 2 ;;
esac
train+=(--seed "$seed")
[ -d "$control" ] || cp -a "$run" "$control"
model="$control/pi_A3_$mode$([ "$seed" = 0 ] || echo "-seed$seed").pt"
if [ ! -f "$model" ]; then
  .venv/bin/sai-console train --dataset "$control/dataset" --out "$model" --robot A --tasks painting \
    --outcomes success failure --chunk 100 --history-start held --image-downsample 1 "${train[@]}"
fi
redo=()
if [ ! -f "$control/control-evaluated" ]; then
  cp "$model" "$control/checkpoints/pi_A3.pt"
  redo=(--redo "eval sai")
fi
.venv/bin/sai-console experiment --out "$control" --stage3-episodes 10 --rollouts 30 --ablations --lockstep "${redo[@]}"
touch "$control/control-evaluated"
