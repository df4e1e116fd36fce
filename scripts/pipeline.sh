#!/usr/bin/env bash
# The whole pipeline, one stage command after another:
#   datagen -> seg-train -> depth-train -> fusion-train -> evaluate
# Usage: scripts/pipeline.sh [quick|paper|ci] [--force]
# Fails fast on the first error. A stage whose output exists and was made
# from the same config is skipped; --force reruns every stage.
set -euo pipefail
cd "$(dirname "$0")/.."

profile="${1:-quick}"
force="${2:-}"
case "$profile" in quick|paper|ci) ;; *) echo "usage: $0 [quick|paper|ci] [--force]" >&2; exit 2;; esac
configs="configs/$profile"
[ -d "$configs" ] || { echo "error: $configs: no such profile folder" >&2; exit 2; }

cargo build --release --locked --bins
bin=target/release
started=$(date +%s)

stage() { echo; echo "== $1 ($(( $(date +%s) - started )) s) =="; }

# Decoded-image caches (docs/dataset-format.md, "Decoded cache") live in each
# dataset folder by default; the ci profile's datasets are committed
# fixtures, so its caches go to runs/cache/ (git-ignored, kept by --force).
if [ "$profile" = ci ] && [ -z "${FUSION_CACHE_DIR:-}" ]; then
  export FUSION_CACHE_DIR=runs/cache
fi

# --force deletes everything this profile trains (its data too, except
# committed fixtures), in the background: renamed out of the way first
# (scripts/trash.sh), so no stage waits for the deletion nor sees half of it.
# shellcheck source=scripts/trash.sh
. scripts/trash.sh
outputs=("runs/$profile")
if [ "$profile" != ci ]; then
  data_out=$(sed -n 's/^output = "\(.*\)"/\1/p' "$configs/datagen.toml")
  [ -z "$data_out" ] || outputs+=("$data_out")
fi
swept=()
for out in "${outputs[@]}"; do
  parent=$(dirname -- "$out")
  [[ " ${swept[*]} " == *" $parent "* ]] || { trash_sweep "$parent"; swept+=("$parent"); }
done
if [ "$force" = --force ]; then
  for out in "${outputs[@]}"; do trash_move "$out"; done
fi

# Stage 0: data. The ci profile trains on the committed fixtures.
if [ "$profile" != ci ]; then
  stage datagen
  "$bin/datagen" --config "$configs/datagen.toml" --reuse
fi

# Stages 1 and 2: the producers, trained independently.
stage seg-train
"$bin/seg-train" --config "$configs/seg.toml" --reuse
stage depth-train
"$bin/depth-train" --config "$configs/depth.toml" --reuse

# Stage 3: every fusion head of the profile, on the frozen producers, with
# each seed of the ablation (into <run_dir>/seed-N). The heads are
# independent and small (a thread pool of two mostly waits on them), so they
# run FUSION_JOBS at a time (default: one per core), each on
# FUSION_HEAD_THREADS threads (default one); their results do not depend on
# either (docs/performance.md, "Determinism"; scripts/ci-threads.sh checks).
# Each head's output goes to runs/<profile>/logs/; a failed head stops the
# pipeline once the running ones are done, with the end of its log shown.
case "$profile" in ci) seeds="1";; *) seeds="1 2 3";; esac
jobs_at_once="${FUSION_JOBS:-$(nproc)}"
head_threads="${FUSION_HEAD_THREADS:-1}"
logs="runs/$profile/logs"
mkdir -p "$logs"
# First what the heads share, on FUSION_PREPARE_THREADS threads (default: one
# per core): the decoded cache and each distinct feature bank
# (crates/fusion-core/src/features/store.rs), so that no head builds a bank on
# its one thread while the others wait on its lock. Bank rows do not depend
# on the thread count (docs/performance.md, "Determinism").
prepare_threads="${FUSION_PREPARE_THREADS:-$(nproc)}"
head_cfgs=("$configs"/fusion-*.toml)
stage "fusion-train --prepare: feature banks of ${#head_cfgs[@]} configs on $prepare_threads threads"
if ! RAYON_NUM_THREADS="$prepare_threads" "$bin/fusion-train" --config "${head_cfgs[0]}" --prepare "${head_cfgs[@]:1}" > "$logs/prepare.log" 2>&1; then
  echo "error: fusion-train --prepare failed; the end of $logs/prepare.log:" >&2
  tail -5 "$logs/prepare.log" >&2
  exit 1
fi
grep -h 'computed' "$logs/prepare.log" | sed 's/^fusion */  /' || true
stage "fusion-train: $(ls "$configs"/fusion-*.toml | wc -l) heads x seeds $seeds, $jobs_at_once at a time"
failed=0
running=0
run_head() {  # cfg seed name
  if RAYON_NUM_THREADS="$head_threads" "$bin/fusion-train" --config "$1" --seed "$2" --reuse > "$logs/$3.log" 2>&1; then
    echo "  $3: $(grep -h 'best epoch\|up to date' "$logs/$3.log" | tail -1 | sed 's/^fusion *//') ($(( $(date +%s) - started )) s)"
  else
    echo "  $3: FAILED; the end of $logs/$3.log:" >&2
    tail -5 "$logs/$3.log" >&2
    return 1
  fi
}
# Seed-major order: a head's later seeds start after its first has filled
# any feature cache they share.
for seed in $seeds; do
  for cfg in "$configs"/fusion-*.toml; do
    name="$(basename "$cfg" .toml)-seed-$seed"
    while [ "$running" -ge "$jobs_at_once" ]; do
      wait -n || failed=$((failed + 1))
      running=$((running - 1))
    done
    [ "$failed" -eq 0 ] || break 2
    run_head "$cfg" "$seed" "$name" &
    running=$((running + 1))
  done
done
while [ "$running" -gt 0 ]; do
  wait -n || failed=$((failed + 1))
  running=$((running - 1))
done
if [ "$failed" -gt 0 ]; then
  echo "error: fusion-train failed for $failed head(s); logs in $logs/" >&2
  exit 1
fi

# Stage 4: the report. It is cheap next to training and never stale: rerun it.
stage evaluate
eval_dir=$(sed -n 's/^run_dir = "\(.*\)"/\1/p' "$configs/eval.toml")
rm -rf -- "$eval_dir"
"$bin/evaluate" --config "$configs/eval.toml"

echo
echo "pipeline ($profile) finished in $(( $(date +%s) - started )) s: report in $eval_dir/report.md"
trash_still_running
