#!/usr/bin/env bash
# Trains every shipped model on the bundled world, or resumes each stage where it stopped:
# dataset -> tokenizer -> token cache -> motion estimator -> world model -> the
# tokenizer's decoder fine-tune -> its grown decoder. Run it again after an interruption;
# finished stages are skipped. On a 2-core machine:
#   nohup nice scripts/train.sh > runs/train.log 2>&1 &
# Then ship the f16 exports into models/weights/ with their manifest.json entries
# (`scripts/ship.py world` for the world model; runs/tok-grow2's export, runs/tok-dec's
# decoder grown by 2 ResBlocks per level and fine-tuned again, is the shipped tokenizer).
# On a fresh machine (no runs/ folder) each stage warm-starts from the shipped weights at
# the step the manifest records, so a run split across machines still adds up.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/drivingworld}
DATA=${DATA:-data/world-v1}
RUNS=${RUNS:-runs}
TOKENIZER_STEPS=${TOKENIZER_STEPS:-3200}
DECODER_STEPS=${DECODER_STEPS:-3000}
GROW_STEPS=${GROW_STEPS:-5400}
WORLD_STEPS=${WORLD_STEPS:-3000}
# The world model draws windows uniformly until here, then weighted to turns (--turn-weight 2).
WORLD_TURNS_FROM=${WORLD_TURNS_FROM:-2226}
MOTION_STEPS=${MOTION_STEPS:-3000}
MOTION_FINETUNE_STEPS=${MOTION_FINETUNE_STEPS:-800}
export CANDLE_NUM_THREADS=1 RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
[ -x "$BIN" ] || cargo build --release
mkdir -p "$RUNS"

[ -f "$DATA/dataset.json" ] || "$BIN" data make --out "$DATA" --clips 1200 --frames 40 --seed 0

# A field of a JSON file (a python index such as "['steps']"), or nothing.
json_field() {
    python3 -c "import json; print(json.load(open('$1'))$2)" 2>/dev/null || true
}
MANIFEST=models/weights/manifest.json

# Without its checkpoint (a fresh machine), the tokenizer continues from the shipped
# weights at the step they reached.
TOK="$RUNS/tok-small/tokenizer-f16.safetensors"
step=$(json_field "$MANIFEST" "['tokenizer.safetensors']['steps']")
if [ ! -f "$TOK" ] && [ -n "$step" ] && [ "$step" -ge "$TOKENIZER_STEPS" ]; then
    TOK=models/weights/tokenizer.safetensors
elif [ ! -f "$TOK" ]; then
    warm=()
    [ -n "$step" ] && warm=(--init-from models/weights/tokenizer.safetensors --init-step "$step")
    "$BIN" train tokenizer --data "$DATA" --preset small --out "$RUNS/tok-small" --steps "$TOKENIZER_STEPS" --resume "${warm[@]}"
fi

# Re-encode when the cache is missing or was made by another tokenizer.
TOKENS="$DATA-tokens"
# Whose codes a tokenizer makes (a decoder fine-tune makes its parent's): what token caches
# and world models are paired by.
want=$("$BIN" weights --field codes_sha256 "$TOK")
have=$(json_field "$TOKENS/tokens.json" "['tokenizer_sha256']")
[ "$want" = "$have" ] || "$BIN" data tokenize --data "$DATA" --tokenizer "$TOK" --out "$TOKENS"

# The motion estimator: on rendered frames, then fine-tuned on a half-and-half mix with the
# tokenizer's reconstructions (what world-model video is decoded into).
# The shipped one stands while it was fine-tuned on this tokenizer's reconstructions.
mtok=$(json_field "$MANIFEST" "['motion.safetensors']['tokenizer_sha256']")
if ! { [ -f models/weights/motion.safetensors ] && [ "$mtok" = "$want" ]; } && [ ! -f "$RUNS/motion-recon/motion-f16.safetensors" ]; then
    [ -f "$RUNS/motion/motion-f16.safetensors" ] || "$BIN" train motion --data "$DATA" --out "$RUNS/motion" --steps "$MOTION_STEPS" --resume
    "$BIN" train motion --data "$DATA" --out "$RUNS/motion-recon" --steps "$MOTION_FINETUNE_STEPS" --val-every 400 --lr 1e-3 \
        --init-from "$RUNS/motion/motion-f16.safetensors" --tokens "$TOKENS" --tokenizer "$TOK" --resume
fi

# The world model likewise continues from the shipped weights, if they were trained on
# this tokenizer's tokens.
wstep=$(json_field "$MANIFEST" "['world.safetensors']['steps']")
wtok=$(json_field "$MANIFEST" "['world.safetensors']['tokenizer_sha256']")
if [ ! -f "$RUNS/world-small/world-f16.safetensors" ] && ! { [ -n "$wstep" ] && [ "$wstep" -ge "$WORLD_STEPS" ]; }; then
    warm=()
    [ -n "$wstep" ] && [ "$wtok" = "$want" ] && warm=(--init-from models/weights/world.safetensors)
    # Both calls carry the warm start: the second needs it when the first had nothing to train.
    "$BIN" train world --tokens "$TOKENS" --preset small --out "$RUNS/world-small" --steps "$WORLD_STEPS" --resume --until "$WORLD_TURNS_FROM" "${warm[@]}"
    "$BIN" train world --tokens "$TOKENS" --preset small --out "$RUNS/world-small" --steps "$WORLD_STEPS" --resume --turn-weight 2 "${warm[@]}"
fi

# Last, the tokenizer's decoder is fine-tuned on its frozen codes, then grown by 2 ResBlocks
# per level (each starts as the identity) and fine-tuned again (the shipped tokenizer is
# the grown one): the codes stay the same, so the stages above, which read only codes, did
# not wait for them. Without runs/tok-small the shipped one stands in, already grown.
if [ "$TOK" != models/weights/tokenizer.safetensors ]; then
    DEC="$RUNS/tok-dec/tokenizer-f16.safetensors"
    [ -f "$DEC" ] || "$BIN" train tokenizer --data "$DATA" --preset small --out "$RUNS/tok-dec" --steps "$DECODER_STEPS" --lr 3e-4 \
        --init-from "$TOK" --init-step 0 --decoder-only --resume
    [ -f "$RUNS/tok-grow2/tokenizer-f16.safetensors" ] || "$BIN" train tokenizer --data "$DATA" --preset small --out "$RUNS/tok-grow2" \
        --steps "$GROW_STEPS" --lr 3e-4 --init-from "$DEC" --init-step 0 --decoder-only --grow-decoder 2 --resume
fi
echo "all stages done"
