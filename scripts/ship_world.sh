#!/usr/bin/env bash
# Ships a finished world-model run as the explorer's default: copies its f16 export to
# models/weights/world.safetensors and records it in models/weights/manifest.json (steps,
# tokenizer, validation losses, commands), keeping any measured numbers already recorded
# for the same weights. Then measure it (eval world, bench) and add those numbers.
#   scripts/ship_world.sh [RUN_DIR] [EXPORT]     # default runs/world-small, its world-f16.safetensors
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:-runs/world-small}
SRC=${2:-$RUN/world-f16.safetensors}
[ -f "$SRC" ] || { echo "no $SRC: finish the run (or export a snapshot with train world --resume --until N)" >&2; exit 1; }
# Exports made before `train world` recorded the tokenizer get it from the run; the
# stamped copy replaces the shipped file only once it is complete.
cp "$SRC" models/weights/world.safetensors.tmp
python3 scripts/stamp_tokenizer.py models/weights/world.safetensors.tmp "$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["tokenizer_sha256"])' "$RUN/run.json")"
mv models/weights/world.safetensors.tmp models/weights/world.safetensors
python3 - "$RUN" "$SRC" <<'PY'
import hashlib, json, struct, sys
run, src = sys.argv[1], sys.argv[2]
info = json.load(open(f"{run}/run.json"))
raw = open("models/weights/world.safetensors", "rb").read()
header = json.loads(raw[8:8 + struct.unpack("<Q", raw[:8])[0]])
meta = json.loads(header.get("__metadata__", {}).get("dw.meta", "{}"))
steps = meta.get("step")

val = {}
for line in open(f"{run}/val.jsonl"):
    r = json.loads(line)
    val[str(r["step"])] = round(r["loss"], 4)
path = "models/weights/manifest.json"
manifest = json.load(open(path))
sha = hashlib.sha256(raw).hexdigest()
old = manifest.get("world.safetensors", {})
entry = {
    "what": f"DrivingWorld world model ({info['arch']}, {info['preset']} preset): next-frame + internal-frame AR with balanced attention and random masking, on the shipped tokenizer's tokens",
    "preset": info["preset"],
    "command": f"drivingworld train world --tokens {info['tokens']} --preset {info['preset']} --out {run} --steps {steps}",
    "data": f"{info['tokens']} (drivingworld data tokenize --data data/world-v1 --tokenizer models/weights/tokenizer.safetensors --out {info['tokens']})",
    "seed": 0,
    "steps": steps,
    "batch": f"{info['batch']} sequences x {info['frames']} frames",
    "dtype": "f16",
    "sha256": sha,
    "tokenizer_sha256": info["tokenizer_sha256"],
    "val_loss": val,
}
# Measurements recorded for these very weights stay.
for k, v in old.items():
    if k not in entry and old.get("sha256") == sha:
        entry[k] = v
manifest["world.safetensors"] = entry
json.dump(manifest, open(path, "w"), indent=2)
open(path, "a").write("\n")
print(f"shipped {src}: step {steps}, sha256 {sha[:12]}, val loss {val}")
PY
