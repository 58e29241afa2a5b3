#!/usr/bin/env bash
# The paper's Table 3 ablations (and the GPT-2 baseline) at one equal budget, on the token
# cache of v1's tokenizer (models/weights/ablation/tokenizer-v1.safetensors, whose codes
# data/world-v1-tokens holds): full, w/o balanced attention, w/o RMS, neither, gpt2.
# Resumable like scripts/train.sh; each run lands in runs/ablation-<name>/ and is shipped
# by scripts/ship.py.
#   nohup nice scripts/ablations.sh > runs/ablations.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/drivingworld}
TOKENS=${TOKENS:-data/world-v1-tokens}
STEPS=${ABLATION_STEPS:-1000}
export CANDLE_NUM_THREADS=1 RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
[ -f "$TOKENS/tokens.json" ] || "$BIN" data tokenize --data "${DATA:-data/world-v1}" --tokenizer models/weights/ablation/tokenizer-v1.safetensors --out "$TOKENS"
run() {
  local name=$1; shift
  local out="runs/ablation-$name"
  [ -f "$out/world-f16.safetensors" ] || "$BIN" train world --tokens "$TOKENS" --preset small --out "$out" --steps "$STEPS" --resume "$@"
  # Shipped as models/weights/ablation/world-NAME.safetensors (with its manifest entry),
  # which `eval all` reports and `serve --variant NAME=FILE` offers.
  if [ "$name" != gpt2 ]; then
    python3 scripts/ship.py ablation "$name" "$@"
  fi
}
run full
run no-ba --no-balanced-attention
run no-rms --no-rms
run neither --no-balanced-attention --no-rms
run gpt2 --arch gpt2
echo "all ablations done; commit models/weights/ablation/ and models/weights/manifest.json, then the report:"
echo "  $BIN eval all --data data/world-v1 --out docs/results --gpt2 runs/ablation-gpt2/world-f16.safetensors"
