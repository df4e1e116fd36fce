#!/usr/bin/env bash
# CI's regression check: the whole pipeline (ci profile) on the committed
# fixtures through the real binaries, then its report.json against the
# committed fixtures/expected/ci-report.json (integers, booleans and strings
# exactly; floats to 1e-4 relative; paths and weight hashes ignored: fusion_core::eval::regression).
#
#   scripts/ci-regression.sh            check
#   scripts/ci-regression.sh --update   accept the current report as expected
#                                       (after a deliberate change; commit it)
set -euo pipefail
cd "$(dirname "$0")/.."

scripts/pipeline.sh ci --force
expected=fixtures/expected/ci-report.json
actual=runs/ci/eval/report.json
if [ "${1:-}" = --update ]; then
  mkdir -p "$(dirname "$expected")"
  cp "$actual" "$expected"
  echo "updated $expected"
else
  target/release/report-diff "$expected" "$actual"
fi
