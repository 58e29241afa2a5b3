# The training scripts' common start (sourced after `cd` to the repository): the binary,
# built when missing; the bundled world, made when missing; the run folder.
BIN=${BIN:-target/release/drivingworld}
DATA=${DATA:-data/world-v1}
RUNS=${RUNS:-runs}
export CANDLE_NUM_THREADS=1 RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
[ -x "$BIN" ] || cargo build --release
mkdir -p "$RUNS"
[ -f "$DATA/dataset.json" ] || "$BIN" data make --out "$DATA" --clips 1200 --frames 40 --seed 0
