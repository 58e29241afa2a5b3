#!/usr/bin/env bash
# Table 1's per-frame baseline: v2's chain (scripts/train.sh) and budget with the temporal
# layers off (--no-temporal in every stage), so it differs from v2
# (models/weights/ablation/tokenizer-v2.safetensors) in those layers alone. Resumable like
# scripts/train.sh; the last export, runs/tok-long-per-frame/tokenizer-f16.safetensors,
# ships as models/weights/ablation/tokenizer-per-frame.safetensors (`eval all` compares it).
#   nohup nice scripts/tokenizer-baseline.sh > runs/tokenizer-baseline.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib/setup.sh # BIN, DATA, RUNS
# tokenizer_v1_chain, tokenizer_v2_stage
source scripts/lib/tokenizer-chain.sh
OUT="$RUNS/tok-long-per-frame"
# On a fresh machine the shipped baseline is not trained again (FORCE=1 does).
shipped=$(python3 -c "import json; print(json.load(open('models/weights/manifest.json'))['ablation/tokenizer-per-frame.safetensors'].get('steps', 0))" 2>/dev/null || echo 0)
if [ -z "${FORCE:-}" ] && [ ! -d "$OUT" ] && [ "$shipped" -ge 8000 ]; then
    echo "the shipped per-frame baseline has v2's budget already (FORCE=1 trains it again)"
    exit 0
fi

# v1's budget (its three stages), then v2's (trained on as a whole to step 8000).
tokenizer_v1_chain "$RUNS/tok-small-perframe" "$RUNS/tok-dec-per-frame" "$RUNS/tok-grow2-per-frame" --no-temporal
tokenizer_v2_stage "$RUNS/tok-grow2-per-frame/tokenizer-f16.safetensors" "$OUT" --no-temporal
echo "done: $OUT/tokenizer-f16.safetensors"
