#!/usr/bin/env bash
# Single-GPU SHAD3S DM training, <= 15 minutes on one H100-class card, one output folder:
#   bash training/hatch/train_gpu.sh [DATA_ROOT] [OUT]
# Leaves OUT/ckpt_last.pt (GAN + L1 twin), OUT/metrics.jsonl, OUT/samples/ and, from the
# evaluation, OUT/eval/{table.md,metrics.json,grid.png,light_*.png}.
set -euo pipefail
cd "$(dirname "$0")/../.."
DATA="${1:-data/shad3s}"
OUT="${2:-runs/hatch_gpu}"
PY="${PY:-.venv/bin/python}"
python_has_cuda=$("$PY" -c 'import torch; print(int(torch.cuda.is_available()))')
if [ "$python_has_cuda" != "1" ]; then
  echo "train_gpu.sh: torch sees no CUDA GPU; use --config cpu on this machine" >&2
  exit 2
fi
"$PY" -m daemon.cli train-hatch --config gpu --data "$DATA" --out "$OUT" --no-progress
"$PY" -m daemon.cli eval-hatch --data "$DATA" --out "$OUT/eval" \
  --model "$OUT/ckpt_last.pt:gan" --label DM --model "$OUT/ckpt_last.pt:l1" --label "L1 U-Net"
echo "done: $OUT"
