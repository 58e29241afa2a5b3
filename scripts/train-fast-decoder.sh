#!/usr/bin/env bash
# The real-time decoder (`models/candidates/fast`), as it was made: the shipped tokenizer's
# decoder laid out as `fast` (`--decoder-layout fast`: 1.49 GFLOP a frame against v6's 6.09;
# the layers it keeps by name and shape start as v6's) and trained on v4's frozen codes, so it
# pairs with the shipped world model. A 7000-step cosine, lengthened at step 2027 to end at
# 9500; resumable, skipped once exported.
# On a 2-core machine: nohup nice scripts/train-fast-decoder.sh > runs/train-fast.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib/setup.sh # BIN, DATA, RUNS, two_part

two_part "$RUNS/tok-fast" tokenizer-f16.safetensors 2027 "--steps 7000" "--schedule-steps 9500" \
    train tokenizer --data "$DATA" --preset small --init-from models/weights/tokenizer.safetensors --init-step 0 \
    --lr 4e-4 --log-mse-weight 0.05 --val-every 1000 --val-windows 64 --decoder-only --decoder-layout fast
echo "the fast decoder is in $RUNS/tok-fast/tokenizer-f16.safetensors"
