#!/usr/bin/env python3
"""Record in a world-model weight file which tokenizer its codes came from.

    scripts/stamp_tokenizer.py WORLD.safetensors TOKENIZER_SHA256

Sets `tokenizer_sha256` in the file's `dw.meta` metadata (what `train world` writes into
its exports since the field exists; files exported before lack it), leaving the tensors
as they are. The pipeline then refuses to pair the weights with any other tokenizer.
"""
import json, struct, sys


def stamp(path, sha):
    if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        sys.exit(f"{sha!r} is not a hex SHA-256 (64 lowercase hex digits)")
    raw = open(path, "rb").read()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n])
    meta = json.loads(header["__metadata__"]["dw.meta"])
    if meta.get("tokenizer_sha256") == sha:
        return False
    if meta.get("tokenizer_sha256"):
        sys.exit(f"{path} already names tokenizer {meta['tokenizer_sha256']}, not {sha}")
    meta["tokenizer_sha256"] = sha
    header["__metadata__"]["dw.meta"] = json.dumps(meta, separators=(",", ":"))
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the data stays 8-byte aligned
    open(path, "wb").write(struct.pack("<Q", len(text)) + text + raw[8 + n:])
    return True


if __name__ == "__main__":
    path, sha = sys.argv[1], sys.argv[2]
    print(f"{path}: {'stamped with' if stamp(path, sha) else 'already names'} tokenizer {sha[:12]}")
