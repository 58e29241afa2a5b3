# The shipped tokenizer's training chain, shared by scripts/train.sh (the shipped tokenizer)
# and scripts/tokenizer-baseline.sh (Table 1's per-frame baseline, the same chain with
# --no-temporal). Sourced after scripts/lib/setup.sh (BIN, DATA, two_part). Each stage is
# skipped once it has exported its weights and resumes from its checkpoint otherwise.

# v1's stages into SMALL, DEC and GROW: 3200 joint steps; 3000 decoder-only steps on the
# frozen codes; the decoder grown by 2 ResBlocks per level (each starts as the identity)
# and 5400 more decoder-only steps. Extra flags (e.g. --no-temporal) go to every stage.
#   tokenizer_v1_chain SMALL DEC GROW [FLAGS...]
tokenizer_v1_chain() {
    local small=$1 dec=$2 grow=$3
    shift 3
    local common=(--data "$DATA" --preset small "$@")
    [ -f "$small/tokenizer-f16.safetensors" ] || "$BIN" train tokenizer "${common[@]}" --out "$small" --steps 3200 --resume
    [ -f "$dec/tokenizer-f16.safetensors" ] || "$BIN" train tokenizer "${common[@]}" --out "$dec" --steps 3000 --lr 3e-4 \
        --init-from "$small/tokenizer-f16.safetensors" --init-step 0 --decoder-only --resume
    [ -f "$grow/tokenizer-f16.safetensors" ] || "$BIN" train tokenizer "${common[@]}" --out "$grow" --steps 5400 --lr 3e-4 \
        --init-from "$dec/tokenizer-f16.safetensors" --init-step 0 --decoder-only --grow-decoder 2 --resume
}

# v2's stage into OUT: FROM (v1's grown tokenizer) trained on as a whole from step 3200,
# one 12800-step cosine shortened at step 4242 to end at step 8000, as the shipped run was.
#   tokenizer_v2_stage FROM OUT [FLAGS...]
tokenizer_v2_stage() {
    local from=$1 out=$2
    shift 2
    two_part "$out" tokenizer-f16.safetensors 4242 "--steps 12800" "--schedule-steps 8000" \
        train tokenizer --data "$DATA" --preset small "$@" --init-from "$from" --init-step 3200
}
