#!/usr/bin/env bash
# The paper's Table 3 ablations (and the GPT-2 baseline) at one equal budget, on the token
# cache of the shipped tokenizer: full, w/o balanced attention, w/o RMS, neither, gpt2.
# Resumable like scripts/train.sh; each run lands in runs/ablation-<name>/.
#   nohup nice scripts/ablations.sh > runs/ablations.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/drivingworld}
TOKENS=${TOKENS:-data/world-v1-tokens}
STEPS=${ABLATION_STEPS:-1000}
export CANDLE_NUM_THREADS=1 RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
[ -f "$TOKENS/tokens.json" ] || { echo "no token cache in $TOKENS: run scripts/train.sh first"; exit 1; }
run() {
  local name=$1; shift
  [ -f "runs/ablation-$name/world-f16.safetensors" ] && return 0
  "$BIN" train world --tokens "$TOKENS" --preset small --out "runs/ablation-$name" --steps "$STEPS" --resume "$@"
}
run full
run no-ba --no-balanced-attention
run no-rms --no-rms
run neither --no-balanced-attention --no-rms
run gpt2 --arch gpt2
echo "all ablations done"
