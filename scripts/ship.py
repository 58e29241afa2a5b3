#!/usr/bin/env python3
"""Ship a finished world-model run as committed weights, with its manifest entry.

    scripts/ship.py world [RUN] [EXPORT]       # default runs/world-small, its world-f16.safetensors
    scripts/ship.py ablation NAME [FLAGS...]   # runs/ablation-NAME (scripts/ablations.sh)

`world` makes the run the explorer's default, models/weights/world.safetensors, keeping
the measured numbers already recorded for the very same weights; measure it then
(`eval all`, `bench`). `ablation` ships a Table 3 variant as
models/weights/ablation/world-NAME.safetensors, which `eval all` reports and `serve
--ablations` offers. Either way the entry records the command, budget, hashes and
validation losses, and the file names the tokenizer whose codes it learned.
"""
import hashlib, json, pathlib, shutil, struct, sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
from stamp_tokenizer import stamp
MANIFEST = ROOT / "models/weights/manifest.json"


def run_info(run):
    if not (run / "run.json").is_file():
        sys.exit(f"{run} holds no run.json: not a `train world` run folder")
    return json.loads((run / "run.json").read_text())


def install(src, dst, tokenizer_sha256):
    """Copies `src` to `dst` with its tokenizer stamped (exports made before `train world`
    recorded it lack it); `dst` is replaced only once the copy is complete."""
    if not src.is_file():
        sys.exit(f"{src} is missing: finish the run (or export a snapshot with `train world --resume --until N`)")
    tmp = dst.with_suffix(".tmp")
    shutil.copyfile(src, tmp)
    stamp(tmp, tokenizer_sha256)
    tmp.replace(dst)


def step_of(path):
    raw = path.read_bytes()
    header = json.loads(raw[8:8 + struct.unpack("<Q", raw[:8])[0]])
    return json.loads(header["__metadata__"]["dw.meta"])["step"]


def entry(run, dst, what, command):
    """The manifest entry of `dst`, shipped from `run`; `command(info, steps)` is the
    command line that trained it."""
    info = run_info(run)
    val = [json.loads(l) for l in (run / "val.jsonl").read_text().splitlines() if l.strip()]
    steps = step_of(dst)
    return {
        "what": what,
        "preset": info["preset"],
        "arch": info["arch"],
        "command": command(info, steps),
        "seed": 0,
        "steps": steps,
        "batch": f"{info['batch']} sequences x {info['frames']} frames",
        "dtype": "f16",
        "sha256": hashlib.sha256(dst.read_bytes()).hexdigest(),
        "tokenizer_sha256": info["tokenizer_sha256"],
        "val_loss": {str(v["step"]): round(v["loss"], 4) for v in val},
    }


def record(key, new):
    manifest = json.loads(MANIFEST.read_text())
    old = manifest.get(key, {})
    # Measurements recorded for these very weights stay.
    if old.get("sha256") == new["sha256"]:
        new = {**old, **new}
    manifest[key] = new
    MANIFEST.write_text(json.dumps(manifest, indent=2, ensure_ascii=False) + "\n")
    last = list(new["val_loss"].items())[-1] if new["val_loss"] else ("-", "-")
    dst = ROOT / "models/weights" / key
    print(f"shipped {dst.relative_to(ROOT)} ({dst.stat().st_size / 1e6:.1f} MB, {new['steps']} steps, sha256 {new['sha256'][:12]}), val loss {last[1]} at step {last[0]}")


def ship_world(args):
    run = ROOT / (args[0] if args else "runs/world-small")
    src = ROOT / args[1] if len(args) > 1 else run / "world-f16.safetensors"
    dst = ROOT / "models/weights/world.safetensors"
    info = run_info(run)
    install(src, dst, info["tokenizer_sha256"])
    rel = run.relative_to(ROOT) if run.is_relative_to(ROOT) else run
    record("world.safetensors", {
        **entry(run, dst,
                f"DrivingWorld world model ({info['arch']}, {info['preset']} preset): next-frame + internal-frame AR with balanced attention and random masking, on the shipped tokenizer's tokens",
                lambda i, steps: f"drivingworld train world --tokens {i['tokens']} --preset {i['preset']} --out {rel} --steps {steps}"),
        "data": f"{info['tokens']} (drivingworld data tokenize --data data/world-v1 --tokenizer models/weights/tokenizer.safetensors --out {info['tokens']})",
    })


def ship_ablation(args):
    if not args:
        sys.exit("usage: scripts/ship.py ablation NAME [FLAGS...]")
    name, flags = args[0], args[1:]
    run = ROOT / "runs" / f"ablation-{name}"
    dst = ROOT / "models/weights/ablation" / f"world-{name}.safetensors"
    install(run / "world-f16.safetensors", dst, run_info(run)["tokenizer_sha256"])
    record(f"ablation/world-{name}.safetensors", entry(
        run, dst,
        f"Table 3 ablation variant `{name}`: the small world model trained at the ablations' one budget (`eval all` reports it; `serve --ablations` offers it)",
        lambda i, steps: " ".join([f"drivingworld train world --tokens {i['tokens']} --preset {i['preset']} --out runs/ablation-{name} --steps {steps}", *flags]),
    ))


if __name__ == "__main__":
    kinds = {"world": ship_world, "ablation": ship_ablation}
    if len(sys.argv) < 2 or sys.argv[1] not in kinds:
        sys.exit(__doc__)
    kinds[sys.argv[1]](sys.argv[2:])
