#!/usr/bin/env python3
"""Ship a finished Table 3 ablation run (scripts/ablations.sh) as committed weights.

    scripts/ship_ablation.py NAME [FLAGS...]

copies runs/ablation-NAME/world-f16.safetensors to
models/weights/ablation/world-NAME.safetensors and writes its manifest entry (command,
budget, hashes, validation loss), so `drivingworld eval all` reports it without training.
"""
import hashlib, json, pathlib, shutil, struct, sys

root = pathlib.Path(__file__).resolve().parent.parent
name, flags = sys.argv[1], sys.argv[2:]
run = root / "runs" / f"ablation-{name}"
src, dst = run / "world-f16.safetensors", root / "models/weights/ablation" / f"world-{name}.safetensors"
if not src.is_file():
    sys.exit(f"{src} is missing: the run has not finished")
info = json.loads((run / "run.json").read_text())
val = [json.loads(l) for l in (run / "val.jsonl").read_text().splitlines() if l.strip()]
raw = src.read_bytes()
header = json.loads(raw[8:8 + struct.unpack("<Q", raw[:8])[0]])
steps = json.loads(header["__metadata__"]["dw.meta"])["step"]
# Exports made before `train world` recorded the tokenizer get it from the run; the
# stamped copy replaces the shipped file only once it is complete.
sys.path.insert(0, str(root / "scripts"))
from stamp_tokenizer import stamp
tmp = dst.with_suffix(".tmp")
shutil.copyfile(src, tmp)
stamp(tmp, info["tokenizer_sha256"])
tmp.replace(dst)
manifest_path = root / "models/weights/manifest.json"
manifest = json.loads(manifest_path.read_text())
manifest[f"ablation/world-{name}.safetensors"] = {
    "what": f"Table 3 ablation variant `{name}`: the small world model trained at the ablations' one budget (`eval all` reports it; `serve --ablations` offers it)",
    "preset": info["preset"],
    "arch": info["arch"],
    "command": " ".join([f"drivingworld train world --tokens {info['tokens']} --preset {info['preset']}", f"--out runs/ablation-{name}", f"--steps {steps}", *flags]),
    "seed": 0,
    "steps": steps,
    "batch": f"{info['batch']} sequences x {info['frames']} frames",
    "dtype": "f16",
    "sha256": hashlib.sha256(dst.read_bytes()).hexdigest(),
    "tokenizer_sha256": info["tokenizer_sha256"],
    "val_loss": {str(v["step"]): round(v["loss"], 4) for v in val},
}
manifest_path.write_text(json.dumps(manifest, indent=2, ensure_ascii=False) + "\n")
print(f"shipped {dst.relative_to(root)} ({dst.stat().st_size / 1e6:.1f} MB, {steps} steps), val loss {val[-1]['loss']:.4f} at step {val[-1]['step']}")
