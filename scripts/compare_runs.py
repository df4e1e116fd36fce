#!/usr/bin/env python3
"""Compares two run trees of the ci profile (scripts/ci-threads.sh,
scripts/ci-cache.sh): the same files, the same bytes, except for the
wall-clock fields of JSON files and of the JSON strings in a safetensors
header's metadata (a checkpoint's training history); the heads' logs (logs/,
progress lines with timings) are left out. Prints what differs; exit 1 if
anything does.

    scripts/compare_runs.py RUN_A RUN_B
"""
import json, pathlib, struct, sys

TIMING = {"seconds", "samples_per_s", "feature_extraction_s"}

def strip(v):
    if isinstance(v, dict):
        return {k: strip(x) for k, x in v.items() if k not in TIMING}
    if isinstance(v, list):
        return [strip(x) for x in v]
    if isinstance(v, str) and v[:1] in "{[":
        try:
            return strip(json.loads(v))
        except ValueError:
            return v
    return v

def content(path):
    b = path.read_bytes()
    if path.suffix == ".json":
        return strip(json.loads(b))
    if path.suffix == ".safetensors":
        n = struct.unpack("<Q", b[:8])[0]
        return strip(json.loads(b[8 : 8 + n])), b[8 + n :]
    return b

a, b = (pathlib.Path(p) for p in sys.argv[1:3])
def files(root):
    found = (str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    return sorted(f for f in found if not f.startswith("logs/"))
fa, fb = files(a), files(b)
bad = [f"only in one run: {f}" for f in sorted(set(fa) ^ set(fb))]
bad += [f"differs: {f}" for f in fa if f in fb and content(a / f) != content(b / f)]
print("\n".join(bad) if bad else f"identical: {len(fa)} files")
sys.exit(1 if bad else 0)
