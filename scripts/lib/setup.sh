# The training scripts' common start (sourced after `cd` to the repository): the binary,
# built when missing; the bundled world, made when missing; the run folder; and the helpers
# their stages share.
BIN=${BIN:-target/release/drivingworld}
DATA=${DATA:-data/world-v1}
RUNS=${RUNS:-runs}
export CANDLE_NUM_THREADS=1 RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
[ -x "$BIN" ] || cargo build --release
mkdir -p "$RUNS"
[ -f "$DATA/dataset.json" ] || "$BIN" data make --out "$DATA" --clips 1200 --frames 40 --seed 0

# A field of a JSON file (a python index such as "['steps']"), or nothing.
json_field() {
    python3 -c "import json; print(json.load(open('$1'))$2)" 2>/dev/null || true
}

# Re-encode $2 into the cache $3 when it is missing or was made by another tokenizer's codes.
tokens_of() {
    local want have
    want=$("$BIN" weights --field codes_sha256 "$1")
    have=$(json_field "$2/tokens.json" "['tokenizer_sha256']")
    [ "$want" = "$have" ] || "$BIN" data tokenize --data "$DATA" --tokenizer "$1" --out "$2"
}

# The step a training run's checkpoint reached (0 without one).
ckpt_step() {
    python3 -c "import json; d = json.load(open('$1/checkpoint/trainer.json')); print(d.get('step', d.get('meta', {}).get('step', 0)))" 2>/dev/null || echo 0
}

# One training run in two parts: to step STOP with the first arguments, then resumed with
# the second ones (a changed schedule, the turn weighting); skipped once OUT holds EXPORT.
#   two_part OUT EXPORT STOP "FIRST..." "THEN..." COMMAND...
two_part() {
    local out=$1 export=$2 stop=$3 first=$4 then=$5
    shift 5
    [ -f "$out/$export" ] && return
    # shellcheck disable=SC2086 # the parts are word lists
    if [ "$(ckpt_step "$out")" -lt "$stop" ]; then
        "$BIN" "$@" --out "$out" $first --until "$stop" --resume
    fi
    # shellcheck disable=SC2086
    "$BIN" "$@" --out "$out" $then --resume
}
