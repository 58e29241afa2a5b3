#!/usr/bin/env bash
# Trains every shipped model on the bundled world, or resumes each stage where it stopped:
# dataset -> tokenizer -> token cache -> world model, and the motion estimator. Run it
# again after an interruption; finished stages are skipped. On a 2-core machine:
#   nohup nice scripts/train.sh > runs/train.log 2>&1 &
# Then copy the exports into models/weights/ (scripts/ship.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/drivingworld}
DATA=${DATA:-data/world-v1}
RUNS=${RUNS:-runs}
TOKENIZER_STEPS=${TOKENIZER_STEPS:-5000}
WORLD_STEPS=${WORLD_STEPS:-3000}
MOTION_STEPS=${MOTION_STEPS:-3000}
export CANDLE_NUM_THREADS=1 RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
[ -x "$BIN" ] || cargo build --release
mkdir -p "$RUNS"

[ -f "$DATA/dataset.json" ] || "$BIN" data make --out "$DATA" --clips 1200 --frames 40 --seed 0

TOK="$RUNS/tok-small/tokenizer-f16.safetensors"
[ -f "$TOK" ] || "$BIN" train tokenizer --data "$DATA" --preset small --out "$RUNS/tok-small" --steps "$TOKENIZER_STEPS" --resume

[ -f "$RUNS/motion/motion-f16.safetensors" ] || "$BIN" train motion --data "$DATA" --out "$RUNS/motion" --steps "$MOTION_STEPS" --resume

# Re-encode when the cache is missing or was made by another tokenizer.
TOKENS="$DATA-tokens"
want=$(sha256sum "$TOK" | cut -d' ' -f1)
have=$(python3 -c "import json,sys; print(json.load(open('$TOKENS/tokens.json'))['tokenizer_sha256'])" 2>/dev/null || true)
[ "$want" = "$have" ] || "$BIN" data tokenize --data "$DATA" --tokenizer "$TOK" --out "$TOKENS"

[ -f "$RUNS/world-small/world-f16.safetensors" ] || "$BIN" train world --tokens "$TOKENS" --preset small --out "$RUNS/world-small" --steps "$WORLD_STEPS" --resume
echo "all stages done"
