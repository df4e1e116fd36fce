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

compare() { python3 scripts/compare_runs.py "$1" "$2"; }

failed=0
for n in "${counts[@]}"; do
  echo "== ci pipeline at RAYON_NUM_THREADS=$n =="
  RAYON_NUM_THREADS=$n FUSION_HEAD_THREADS=$n FUSION_JOBS=$n FUSION_PREPARE_THREADS=$n scripts/pipeline.sh ci --force >"runs/ci-threads-$n.log" 2>&1 \
    || { echo "error: the pipeline failed at $n threads (runs/ci-threads-$n.log)" >&2; exit 1; }
  compare "$ref" runs/ci || failed=1
done
rm -rf -- "$ref"
[ $failed = 0 ] || { echo "error: the ci profile's outputs depend on the thread count" >&2; exit 1; }
