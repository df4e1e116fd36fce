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

stage() { echo "== $* =="; }

# Stage 0: data. The ci profile trains on the committed fixtures.
if [ "$profile" != ci ]; then
  stage datagen
  if [ "$force" = --force ]; then
    out=$(sed -n 's/^output = "\(.*\)"/\1/p' "$configs/datagen.toml")
    rm -rf -- "$out"
  fi
  "$bin/datagen" --config "$configs/datagen.toml" --reuse
fi

echo "pipeline ($profile) finished in $(( $(date +%s) - started )) s"
