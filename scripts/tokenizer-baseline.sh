#!/usr/bin/env bash
# Table 1's per-frame baseline: the shipped tokenizer's chain (scripts/train.sh) and budget
# with the temporal layers off (--no-temporal in every stage), so it differs from the
# shipped tokenizer in those layers alone. Resumable like scripts/train.sh; the last
# export, runs/tok-long-per-frame/tokenizer-f16.safetensors, ships as
# models/weights/ablation/tokenizer-per-frame.safetensors (`eval all` compares it).
#   nohup nice scripts/tokenizer-baseline.sh > runs/tokenizer-baseline.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/drivingworld}
DATA=${DATA:-data/world-v1}
RUNS=${RUNS:-runs}
export CANDLE_NUM_THREADS=1 RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
[ -x "$BIN" ] || cargo build --release
[ -f "$DATA/dataset.json" ] || "$BIN" data make --out "$DATA" --clips 1200 --frames 40 --seed 0
ckpt_step() {
    python3 -c "import json; print(json.load(open('$1/checkpoint/trainer.json'))['step'])" 2>/dev/null || echo 0
}
common=(--data "$DATA" --preset small --no-temporal)
OUT="$RUNS/tok-long-per-frame"
# On a fresh machine the shipped baseline is not trained again (FORCE=1 does).
shipped=$(python3 -c "import json; print(json.load(open('models/weights/manifest.json'))['ablation/tokenizer-per-frame.safetensors'].get('steps', 0))" 2>/dev/null || echo 0)
if [ -z "${FORCE:-}" ] && [ ! -d "$OUT" ] && [ "$shipped" -ge 8000 ]; then
    echo "the shipped per-frame baseline has v2's budget already (FORCE=1 trains it again)"
    exit 0
fi

# v1's budget: 3200 joint steps, 3000 decoder-only, then the decoder grown by 2 ResBlocks
# per level and 5400 more decoder-only steps.
[ -f "$RUNS/tok-small-perframe/tokenizer-f16.safetensors" ] || "$BIN" train tokenizer "${common[@]}" --out "$RUNS/tok-small-perframe" --steps 3200 --resume
[ -f "$RUNS/tok-dec-per-frame/tokenizer-f16.safetensors" ] || "$BIN" train tokenizer "${common[@]}" --out "$RUNS/tok-dec-per-frame" --steps 3000 --lr 3e-4 \
    --init-from "$RUNS/tok-small-perframe/tokenizer-f16.safetensors" --init-step 0 --decoder-only --resume
[ -f "$RUNS/tok-grow2-per-frame/tokenizer-f16.safetensors" ] || "$BIN" train tokenizer "${common[@]}" --out "$RUNS/tok-grow2-per-frame" --steps 5400 --lr 3e-4 \
    --init-from "$RUNS/tok-dec-per-frame/tokenizer-f16.safetensors" --init-step 0 --decoder-only --grow-decoder 2 --resume

# v2's: trained on as a whole from step 3200, one 12800-step cosine shortened at step 4242 to
# end at step 8000, as the shipped tokenizer was.
if [ ! -f "$OUT/tokenizer-f16.safetensors" ]; then
    if [ "$(ckpt_step "$OUT")" -lt 4242 ]; then
        "$BIN" train tokenizer "${common[@]}" --out "$OUT" --init-from "$RUNS/tok-grow2-per-frame/tokenizer-f16.safetensors" --init-step 3200 --steps 12800 --until 4242 --resume
    fi
    "$BIN" train tokenizer "${common[@]}" --out "$OUT" --resume --schedule-steps 8000
fi
echo "done: $OUT/tokenizer-f16.safetensors"
