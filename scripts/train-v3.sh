#!/usr/bin/env bash
# The third generation (the shipped pair, v6 and world v3), from the v2 pair, as it was made:
#   v3: the v2 pair's tokenizer trained on as a whole for 7000 more steps with the log-MSE term;
#   v4: v3 trained 3200 more joint steps with its codebook grown to 4096 codes;
#   v5: v4's decoder grown by 2 more ResBlocks per level and fine-tuned on v4's frozen codes,
#       so it makes v4's very codes (and pairs with a world model on them); v6: v5's decoder
#       grown by 2 more ResBlocks per level again (8 in all) and fine-tuned on the same codes;
#   the world model: the v2 pair's moved onto v4's codes (`--new-codes --tokenizer`, its
#       image vocabulary grown to 4096) and trained from its step 5000 to 7000, windows
#       uniform to step 6000, then weighted to turns.
# Each stage is skipped once it has exported its weights and resumes from its checkpoint
# otherwise; the stops and schedule changes are where the shipped weights' runs made them.
# On a 2-core machine: nohup nice scripts/train-v3.sh > runs/train-v3.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib/setup.sh # BIN, DATA, RUNS, tokens_of, two_part

# The v2 pair this generation starts from (shipped before it, kept in models/weights/ablation/).
V2_TOK=${FROM_TOKENIZER:-models/weights/ablation/tokenizer-grow4.safetensors}
V2_WORLD=${FROM_WORLD:-models/weights/ablation/world-v2.safetensors}
common=(train tokenizer --data "$DATA" --preset small --init-step 0 --log-mse-weight 0.05 --val-every 500 --val-windows 64)

# v3: one 9000-step cosine from the v2 tokenizer, shortened at step 559 to end at 7000.
two_part "$RUNS/tok-v3" tokenizer-f16.safetensors 559 "--steps 9000" "--schedule-steps 7000" \
    "${common[@]}" --init-from "$V2_TOK" --lr 2e-4 --rewarm 200
# v4: the codebook grown to 4096; a 3600-step cosine shortened at step 253 to end at 3200.
two_part "$RUNS/tok-b" tokenizer-f16.safetensors 253 "--steps 3600" "--schedule-steps 3200" \
    "${common[@]}" --init-from "$RUNS/tok-v3/tokenizer-f16.safetensors" --lr 1e-4 --rewarm 100 --grow-codebook 4096
TOK_V4="$RUNS/tok-b/tokenizer-f16.safetensors"
# v5: decoder-only on v4's codes; a 3000-step cosine lengthened at step 559 to end at 4500.
two_part "$RUNS/tok-v5" tokenizer-f16.safetensors 559 "--steps 3000" "--schedule-steps 4500" \
    "${common[@]}" --init-from "$TOK_V4" --lr 3e-4 --decoder-only --grow-decoder 2
# v6: v5's decoder grown again (8 ResBlocks per level) and fine-tuned 2500 steps on the same codes.
[ -f "$RUNS/tok-g8a/tokenizer-f16.safetensors" ] || "$BIN" "${common[@]}" --out "$RUNS/tok-g8a" \
    --init-from "$RUNS/tok-v5/tokenizer-f16.safetensors" --steps 2500 --lr 2e-4 --decoder-only --grow-decoder 2 --resume

# The world model on v4's codes (v5 and v6 make the same ones).
TOKENS="$DATA-v4-tokens"
tokens_of "$TOK_V4" "$TOKENS"
two_part "$RUNS/world-v4" world-f16.safetensors 6000 "" "--turn-weight 2" \
    train world --tokens "$TOKENS" --preset small --steps 7000 \
    --init-from "$V2_WORLD" --new-codes --tokenizer "$TOK_V4"
echo "all stages done"
