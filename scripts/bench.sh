#!/usr/bin/env bash
# Benchmark: candle models vs PyTorch implementations of the same networks, on
# this machine's CPU, in one run (docs/performance.md). Not a test; CI never runs it.
#
#   scripts/bench.sh                      # batches 8,32,128; threads 1,2; 3 s per cell
#   BATCH=8 THREADS=1 SECONDS_PER_CELL=1 scripts/bench.sh
#   KERNELS=fused VENV=/path/to/venv scripts/bench.sh   # our kernels only; another torch venv
#
# Creates .venv-bench/ once (pip install torch safetensors numpy: PyPI's torch
# brings its CUDA libraries, ~5 GB), builds the bench binary (release), checks
# that our weight files load strictly into the PyTorch modules and give the same
# outputs (1e-4), runs both, and writes docs/bench/<date>.{json,md}.
set -euo pipefail
cd "$(dirname "$0")/.."

BATCH=${BATCH:-8,32,128}
THREADS=${THREADS:-1,2}
SECONDS_PER_CELL=${SECONDS_PER_CELL:-3}
WARMUP=${WARMUP:-1}
OUT_DIR=${OUT_DIR:-docs/bench}
STAMP=${STAMP:-$(date +%Y-%m-%d)}
KERNELS=${KERNELS:-fused,candle}
VENV=${VENV:-.venv-bench}
# glibc returns freed heap memory to the OS above 128 KiB by default, so every
# training step page-faults its large tensors in afresh (~10-18% of a candle
# step). Both frameworks run with the settings the stage binaries make
# themselves (runtime::keep_freed_memory: trim above 1 GiB, no fresh mappings);
# override with GLIBC_TUNABLES= to measure the default.
export GLIBC_TUNABLES=${GLIBC_TUNABLES-glibc.malloc.trim_threshold=1073741824:glibc.malloc.mmap_max=0}
PY=$VENV/bin/python

if ! "$PY" -c 'import torch, safetensors, numpy' 2>/dev/null; then
    echo "bench.sh: installing torch into $VENV (once; a few GB)" >&2
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet torch safetensors numpy
fi

cargo build --release -p fusion-cli --bin bench
BENCH=target/release/bench

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

echo "bench.sh: parity check (strict load, outputs to 1e-4)" >&2
"$BENCH" --export-dir "$work/export" --export-only
"$PY" scripts/bench/torch_bench.py --check "$work/export"

# Candle and torch run back to back for each (threads, stage), one fresh process
# each, so that both see about the same machine load.
common=(--batch "$BATCH" --seconds "$SECONDS_PER_CELL" --warmup "$WARMUP")
# Only the candle side has a kernel choice.
load_before=$(cut -d' ' -f1-3 /proc/loadavg)
candle_files=() torch_files=() loads=""
for n in ${THREADS//,/ }; do
    for stage in depth seg fusion fusion-infer health-infer; do
        l1=$(cut -d' ' -f1 /proc/loadavg)
        loads+="$stage/$n:$l1 "
        echo "bench.sh: $stage, $n thread(s), load average $l1" >&2
        c="$work/candle-$n-$stage.json" t="$work/torch-$n-$stage.json"
        "$BENCH" "${common[@]}" --kernels "$KERNELS" --threads "$n" --stages "$stage" --json "$c" >/dev/null
        "$PY" scripts/bench/torch_bench.py "${common[@]}" --threads "$n" --stages "$stage" --json "$t"
        candle_files+=("$c") torch_files+=("$t")
    done
done
# The policy server's round trip (candle only: the server is this project's).
for n in ${THREADS//,/ }; do
    echo "bench.sh: serve, $n thread(s)" >&2
    c="$work/candle-$n-serve.json"
    "$BENCH" "${common[@]}" --kernels fused --threads "$n" --stages serve --json "$c" >/dev/null
    candle_files+=("$c")
done
load_after=$(cut -d' ' -f1-3 /proc/loadavg)

mkdir -p "$OUT_DIR"
cpu=$(lscpu | sed -n 's/^Model name:[[:space:]]*//p')
cores=$(lscpu | sed -n 's/^CPU(s):[[:space:]]*//p')
tpc=$(lscpu | sed -n 's/^Thread(s) per core:[[:space:]]*//p')
"$PY" scripts/bench/combine.py --candle "${candle_files[@]}" --torch "${torch_files[@]}" \
    --md "$OUT_DIR/$STAMP.md" --json "$OUT_DIR/$STAMP.json" \
    --command "BATCH=$BATCH THREADS=$THREADS SECONDS_PER_CELL=$SECONDS_PER_CELL WARMUP=$WARMUP KERNELS=$KERNELS scripts/bench.sh" \
    --note "GLIBC_TUNABLES=$GLIBC_TUNABLES (both frameworks)" \
    --note "lscpu: $cpu, CPU(s) $cores, threads per core $tpc" \
    --note "load average (1/5/15 min) before: $load_before, after: $load_after" \
    --note "1-min load average as each stage/threads pair started: ${loads% }"
echo "bench.sh: wrote $OUT_DIR/$STAMP.md and $OUT_DIR/$STAMP.json" >&2
