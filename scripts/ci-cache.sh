#!/usr/bin/env bash
# CI's cache-size check: the ci profile's outputs must be the same bits
# whatever the CPU's caches (docs/performance.md, "Same bits on every CPU").
# The `gemm` crate reads the L1/L2/L3 sizes from
# /sys/devices/system/cpu/cpu*/cache and derives its blocking from them; this
# reruns the whole ci pipeline in a private mount namespace where those files
# give other L1, L2 and L3 sizes and associativities than the machine's
# (48 KB 12-way L1 and 2 MB 16-way L2, an Intel server core's, or 32 KB
# 8-way and 512 KB 8-way where the machine has those), and requires every file of runs/ci to
# equal the run scripts/ci-regression.sh left there. Needs root (a mount
# namespace): without it, says so and exits 0 without checking. ~10-20 s.
set -euo pipefail
cd "$(dirname "$0")/.."

[ -f runs/ci/eval/report.json ] || { echo "error: runs/ci/eval/report.json: run scripts/ci-regression.sh first" >&2; exit 2; }
if ! unshare -m true 2>/dev/null; then
  echo "ci-cache: skipped, not checked (unshare -m needs root here)"
  exit 0
fi

ref=runs/ci-cache-reference
fake=runs/ci-cache-sysfs
rm -rf -- "$ref" "$fake"
cp -r runs/ci "$ref"

# A copy of each data/unified cache description with other sizes.
mounts=()
for index in /sys/devices/system/cpu/cpu[0-9]*/cache/index[0-9]*; do
  type=$(cat "$index/type")
  [ "$type" = Instruction ] && continue
  level=$(cat "$index/level")
  copy="$fake/${index#/sys/devices/system/cpu/}"
  mkdir -p "$copy"
  for f in "$index"/*; do [ -f "$f" ] && cat "$f" >"$copy/$(basename "$f")" 2>/dev/null || true; done
  # Sizes other than the machine's own (an AMD Zen 3 core's where it has an
  # Intel server core's L1).
  case $level:$(cat "$index/size") in
    1:48K) echo 32K >"$copy/size"; echo 8 >"$copy/ways_of_associativity" ;;
    1:*) echo 48K >"$copy/size"; echo 12 >"$copy/ways_of_associativity" ;;
    2:2048K) echo 512K >"$copy/size"; echo 8 >"$copy/ways_of_associativity" ;;
    2:*) echo 2048K >"$copy/size"; echo 16 >"$copy/ways_of_associativity" ;;
    *) echo 55296K >"$copy/size"; echo 11 >"$copy/ways_of_associativity" ;;
  esac
  mounts+=("$copy:$index")
done
[ ${#mounts[@]} -gt 0 ] || { echo "ci-cache: skipped, not checked (no cache descriptions in /sys)"; rm -rf -- "$ref" "$fake"; exit 0; }

echo "== ci pipeline with other cache sizes =="
unshare -m bash -c '
  set -e
  for m in "$@"; do mount --bind "${m%%:*}" "${m#*:}"; done
  first=${1%%:*}
  cmp -s "$first/size" "${1#*:}/size" || { echo "error: the faked cache sizes did not take" >&2; exit 1; }
  scripts/pipeline.sh ci --force
' bash "${mounts[@]}" >runs/ci-cache.log 2>&1 \
  || { echo "error: the pipeline failed with other cache sizes (runs/ci-cache.log)" >&2; exit 1; }
status=0
python3 scripts/compare_runs.py "$ref" runs/ci || status=1
rm -rf -- "$ref" "$fake"
[ $status = 0 ] || { echo "error: the ci profile's outputs depend on the CPU's cache sizes" >&2; exit 1; }
