#!/usr/bin/env bash
# CI's thread-count check: the ci profile's outputs must be the same bits at
# any thread count (docs/performance.md, "Determinism"). Takes the run that
# scripts/ci-regression.sh left in runs/ci as the reference, reruns the whole
# ci pipeline at each given thread count n and requires every file of
# runs/ci to be identical. The thread knobs, each set to n: RAYON_NUM_THREADS
# (the one count the binaries read: fusion_core::runtime) for every stage,
# FUSION_HEAD_THREADS (scripts/pipeline.sh: the fusion heads' count, else 1),
# FUSION_JOBS (the heads trained at once) and FUSION_PREPARE_THREADS (the
# feature banks' step before them). Compared: weights, configs,
# report.json, report.md, the CSVs and the figures; metrics.json and the
# checkpoints' training history too, less their wall-clock fields (seconds,
# samples_per_s, feature_extraction_s). The caches (runs/cache) are the
# reference run's (docs/performance.md, "Determinism", on fresh caches).
# 9-20 s per count on the 2-core CI machine.
#
#   scripts/ci-threads.sh          counts 1 and 3 against runs/ci
#   scripts/ci-threads.sh 1 2 16   the counts given
set -euo pipefail
cd "$(dirname "$0")/.."

[ -f runs/ci/eval/report.json ] || { echo "error: runs/ci/eval/report.json: run scripts/ci-regression.sh first" >&2; exit 2; }
counts=("$@")
[ ${#counts[@]} -gt 0 ] || counts=(1 3)

ref=runs/ci-threads-reference
rm -rf -- "$ref"
cp -r runs/ci "$ref"

# Compares two run trees: the same files, the same bytes, except for the
# wall-clock fields of JSON files and of the JSON strings in a safetensors
# header's metadata (a checkpoint's training history); the heads' logs
# (logs/, progress lines with timings) are left out. Prints what differs.
compare() {
  python3 - "$1" "$2" <<'PY'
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
PY
}

failed=0
for n in "${counts[@]}"; do
  echo "== ci pipeline at RAYON_NUM_THREADS=$n =="
  RAYON_NUM_THREADS=$n FUSION_HEAD_THREADS=$n FUSION_JOBS=$n FUSION_PREPARE_THREADS=$n scripts/pipeline.sh ci --force >"runs/ci-threads-$n.log" 2>&1 \
    || { echo "error: the pipeline failed at $n threads (runs/ci-threads-$n.log)" >&2; exit 1; }
  compare "$ref" runs/ci || failed=1
done
rm -rf -- "$ref"
[ $failed = 0 ] || { echo "error: the ci profile's outputs depend on the thread count" >&2; exit 1; }
