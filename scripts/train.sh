#!/usr/bin/env bash
# Trains every shipped model on the bundled world, or resumes each stage where it stopped.
# The first two generations of tokenizer and world model (scripts/train-v3.sh the third):
#   v1: tokenizer (3200 joint steps, then its decoder fine-tuned and grown on the frozen
#       codes) -> its token cache -> world model (3000 steps). The ablation world models
#       (scripts/ablations.sh) read these codes; v1's tokenizer ships for them as
#       models/weights/ablation/tokenizer-v1.safetensors.
#   v2 (shipped until v3; scripts/train-v3.sh starts from it): v1's grown tokenizer
#       trained jointly again (encoder and codebook too) to step 8000 -> its token cache
#       -> the world model warm-started from v1's with --new-codes and trained to step
#       5000. The motion estimator that scores path following is v1's (fine-tuned on
#       v1's reconstructions). v2's tokenizer ships as
#       models/weights/ablation/tokenizer-v2.safetensors, and v2's decoder grown again and
#       fine-tuned on v2's frozen codes (last stage) as ablation/tokenizer-grow4.safetensors;
#       the world model as ablation/world-v2.
# Run it again after an interruption; finished stages are skipped. On a 2-core machine:
#   nohup nice scripts/train.sh > runs/train.log 2>&1 &
# Then ship the f16 exports into models/weights/ with their manifest.json entries
# (`scripts/ship.py world runs/world-long` for the world model). On a fresh machine (no
# runs/ folder) the stages whose results are shipped are not trained again.
set -euo pipefail
cd "$(dirname "$0")/.."
MOTION_STEPS=${MOTION_STEPS:-3000}
MOTION_FINETUNE_STEPS=${MOTION_FINETUNE_STEPS:-800}
source scripts/lib/setup.sh # BIN, DATA, RUNS, json_field, tokens_of, two_part

MANIFEST=models/weights/manifest.json
# tokenizer_v1_chain, tokenizer_v2_stage
source scripts/lib/tokenizer-chain.sh

# --- v1 -------------------------------------------------------------------------------
# The tokenizer, its decoder fine-tuned on the frozen codes, then grown by 2 ResBlocks per
# level (each starts as the identity) and fine-tuned again.
TOK_V1="$RUNS/tok-grow2/tokenizer-f16.safetensors"
if [ ! -f "$TOK_V1" ] && [ -f models/weights/ablation/tokenizer-v1.safetensors ]; then
    TOK_V1=models/weights/ablation/tokenizer-v1.safetensors
elif [ ! -f "$TOK_V1" ]; then
    tokenizer_v1_chain "$RUNS/tok-small" "$RUNS/tok-dec" "$RUNS/tok-grow2"
fi
TOKENS_V1="$DATA-tokens"

# The v1 world model, v2's starting point, ships beside v2 (ablation/world-v1.safetensors).
WORLD_V1="$RUNS/world-small/world-f16.safetensors"
if [ ! -f "$WORLD_V1" ] && [ -f models/weights/ablation/world-v1.safetensors ]; then
    WORLD_V1=models/weights/ablation/world-v1.safetensors
elif [ ! -f "$WORLD_V1" ]; then
    tokens_of "$TOK_V1" "$TOKENS_V1"
    # Windows drawn uniformly to step 2226, then weighted to turns (--turn-weight 2).
    "$BIN" train world --tokens "$TOKENS_V1" --preset small --out "$RUNS/world-small" --steps 3000 --resume --until 2226
    "$BIN" train world --tokens "$TOKENS_V1" --preset small --out "$RUNS/world-small" --steps 3000 --resume --turn-weight 2
fi

# --- v2 -------------------------------------------------------------------------------
# v1's grown tokenizer trained jointly from step 3200: one 12800-step cosine, shortened to
# end at step 8000 when it reached step 4242 (as the shipped run was).
TOK="$RUNS/tok-long/tokenizer-f16.safetensors"
if [ ! -f "$TOK" ] && [ -f models/weights/ablation/tokenizer-v2.safetensors ]; then
    TOK=models/weights/ablation/tokenizer-v2.safetensors
elif [ ! -f "$TOK" ]; then
    tokenizer_v2_stage "$TOK_V1" "$RUNS/tok-long"
fi
TOKENS="$DATA-tokens-long"

# The motion estimator: on rendered frames, then fine-tuned on a half-and-half mix with v1's
# reconstructions (what world-model video is decoded into). It reads v2's reconstructions
# as well as a further 800-step fine-tune on them does (60 test clips: dx error 0.166 vs
# 0.165 m, path error at 3 s 3.57 vs 3.67 m), so it stays.
mtok=$(json_field "$MANIFEST" "['motion.safetensors']['tokenizer_sha256']")
want_v1=$("$BIN" weights --field codes_sha256 "$TOK_V1")
if ! { [ -f models/weights/motion.safetensors ] && [ "$mtok" = "$want_v1" ]; } && [ ! -f "$RUNS/motion-recon/motion-f16.safetensors" ]; then
    tokens_of "$TOK_V1" "$TOKENS_V1"
    [ -f "$RUNS/motion/motion-f16.safetensors" ] || "$BIN" train motion --data "$DATA" --out "$RUNS/motion" --steps "$MOTION_STEPS" --resume
    "$BIN" train motion --data "$DATA" --out "$RUNS/motion-recon" --steps "$MOTION_FINETUNE_STEPS" --val-every 400 --lr 1e-3 \
        --init-from "$RUNS/motion/motion-f16.safetensors" --tokens "$TOKENS_V1" --tokenizer "$TOK_V1" --resume
fi

# The world model, warm-started from v1's on the new codes (each code keeps its number:
# the codebook was continued), windows uniform to step 4000, then weighted to turns.
if [ ! -f "$RUNS/world-long/world-f16.safetensors" ] && [ ! -f models/weights/ablation/world-v2.safetensors ]; then
    tokens_of "$TOK" "$TOKENS"
    warm=(--init-from "$WORLD_V1" --new-codes)
    two_part "$RUNS/world-long" world-f16.safetensors 4000 "" "--turn-weight 2" \
        train world --tokens "$TOKENS" --preset small --steps 5000 "${warm[@]}"
fi
# --- v2's grown tokenizer -----------------------------------------------------------
# v2's decoder grown by 2 more ResBlocks per level (4 in all) and fine-tuned on v2's frozen
# codes: the same codes, so the world model above and v2's token cache pair with it.
if [ ! -f "$RUNS/tok-grow4/tokenizer-f16.safetensors" ] && [ ! -f models/weights/ablation/tokenizer-grow4.safetensors ]; then
    "$BIN" train tokenizer --data "$DATA" --preset small --out "$RUNS/tok-grow4" --steps 5000 --lr 3e-4 \
        --init-from "$TOK" --init-step 0 --decoder-only --grow-decoder 2 --resume
fi
echo "all stages done"
