#!/usr/bin/env bash
# CI's check of scripts/trash.sh, how `scripts/pipeline.sh --force` deletes
# a previous run in the background: on a scratch tree in runs/ci-trash, the
# old run is gone from its path at once and deleted whole, nothing beside
# it or behind a symbolic link in it is touched, the deletions are no jobs
# of the caller's shell (the pipeline's `wait -n` waits for its heads
# alone), and what an interrupted deletion left is swept. Under a second.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/trash.sh
. scripts/trash.sh

scratch=runs/ci-trash
rm -rf -- "$scratch"
mkdir -p "$scratch"
failures=0
check() {  # description, then the test command
  local what="$1"; shift
  if "$@"; then echo "ok: $what"; else echo "FAILED: $what" >&2; failures=$((failures + 1)); fi
}
wait_deleted() {  # waits (10 s at most) for every deletion started so far
  local pid i
  for pid in "${trash_pids[@]}"; do
    for ((i = 0; i < 100; i++)); do trash_running "$pid" || break; sleep 0.1; done
  done
}
trash_empty() { [ -z "$(ls -A "$1/.fusion-trash")" ]; }

# A run: nested folders, many files, a link to a folder outside it.
run="$scratch/runs/paper"
mkdir -p "$run/seg" "$run/logs" "$scratch/outside" "$scratch/runs/paper-kept"
for i in $(seq 1 200); do echo "$i" > "$run/logs/$i.log"; done
echo weights > "$run/seg/seg.safetensors"
echo precious > "$scratch/outside/keep.txt"
echo kept > "$scratch/runs/paper-kept/keep.txt"
ln -s "$(pwd)/$scratch/outside" "$run/link-to-outside"

trash_move "$run" > "$scratch/move.log"
check "the run's path is free at once" test ! -e "$run"
check "no job of this shell deletes it" test -z "$(jobs -p)"
wait_deleted
check "the run is deleted whole" trash_empty "$scratch/runs"
check "what its link pointed to is kept" test -f "$scratch/outside/keep.txt"
check "a folder beside it is kept" test -f "$scratch/runs/paper-kept/keep.txt"
check "the move says where it went" grep -q "moved $run to $scratch/runs/.fusion-trash/paper\." "$scratch/move.log"

check "a missing path is no error" trash_move "$scratch/runs/never-made"

# A link as the run's path (data kept elsewhere): the link goes, not its target.
ln -s "$(pwd)/$scratch/outside" "$scratch/runs/data-link"
trash_move "$scratch/runs/data-link" > /dev/null
wait_deleted
check "a link is removed, not followed" test -f "$scratch/outside/keep.txt"
check "the link is gone" test ! -L "$scratch/runs/data-link"

# What an interrupted deletion leaves (part of a tree) is swept by the next run.
mkdir -p "$scratch/runs/.fusion-trash/paper.20261222T080000.123/logs"
echo half > "$scratch/runs/.fusion-trash/paper.20261222T080000.123/logs/1.log"
trash_sweep "$scratch/runs" > "$scratch/sweep.log"
wait_deleted
check "an interrupted deletion is swept" trash_empty "$scratch/runs"
check "the sweep says so" grep -q "left by an interrupted --force" "$scratch/sweep.log"
check "a sweep with no trash folder is no error" trash_sweep "$scratch/outside"

rm -rf -- "$scratch"
[ "$failures" -eq 0 ] || { echo "error: $failures check(s) of scripts/trash.sh failed" >&2; exit 1; }
echo "ci-trash: all checks passed"
