#!/usr/bin/env bash
# GPU checks of the selective-scan kernels, on a machine with a CUDA GPU.
#
#   OUT=/some/dir bash benchmarks/gpu_check.sh [--quick | --full]
#   HMT_GPU_CHECK_DRY=1 bash benchmarks/gpu_check.sh   # rehearsal on a CPU: same steps, Pallas
#                                                      # interpreted, the benchmark at stage 4
#
# 1. the Pallas tests compiled by Triton (HMT_PALLAS_INTERPRET=0) and every XLA impl's tests,
# 2. the parity fixtures with every impl (pallas compiled),
# 3. benchmarks/scan_bench.py on the GPU: stages 1 and 3 (56x56, 14x14), B = 1 and 8, the
#    four fast impls (--full: all stages and the reference too; --quick: stage 1 only),
#    table and JSON with %-of-copy-bandwidth.
# Sized to fit one 10-minute device call: pytest <= 300 s, parity <= 120 s, bench <= 420 s
# (each step is cut by `timeout` and the others still run).
# Everything lands under $OUT (default ./gpu_check_out). Needs a CUDA jaxlib, and installs
# nothing, so that it also runs on a GPU machine without network access whose image brings
# its own JAX (e.g. 0.11.x with the CUDA 13 plugin on Python 3.12, without
# tensorflow-datasets / grain, none of which these checks import), where `pip install -e .`
# against the 0.10.2 that pyproject.toml pins would fail. The package runs from this checkout
# instead (PYTHONPATH), and devices.txt records the JAX version that gave the results.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
OUT=${OUT:-gpu_check_out}
mkdir -p "$OUT"
QUICK=${1:-}
log() { echo "== $*" | tee -a "$OUT/summary.txt"; }

nvidia-smi > "$OUT/nvidia-smi.txt" 2>&1 || true
python - > "$OUT/devices.txt" 2>&1 <<'PY'
import jax
print(jax.__version__, jax.default_backend(), jax.devices())
PY
cat "$OUT/devices.txt"
DRY=${HMT_GPU_CHECK_DRY:-0}
INTERPRET=0
if [ "$DRY" = 1 ]; then
  log "dry run on $(awk '{print $2}' "$OUT/devices.txt"): Pallas interpreted, benchmark at stage 4"
  INTERPRET=1
elif ! grep -q " gpu " "$OUT/devices.txt"; then
  log "no GPU backend in jax (see devices.txt): this needs a jaxlib with a CUDA plugin"
  exit 2
fi

log "pytest (HMT_PALLAS_INTERPRET=$INTERPRET)"
# no -x: one device call should report every failure, not the first one
HMT_PALLAS_INTERPRET=$INTERPRET timeout 300 python -m pytest -q -rfEs -p no:cacheprovider \
  tests/ops/test_selective_scan_pallas.py tests/ops/test_selective_scan.py tests/ops/test_cross_scan.py \
  > "$OUT/pytest.txt" 2>&1
log "pytest rc=$? ($(tail -1 "$OUT/pytest.txt"))"

log "parity fixtures"
timeout 120 python -m hmt_jax.tools.parity -v tests/fixtures/selective_scan_*.npz \
  > "$OUT/parity.txt" 2>&1
log "parity rc=$? ($(grep -c PASS "$OUT/parity.txt") PASS)"

log "scan benchmark"
FAST=(--impls associative chunked fused pallas)
if [ "$DRY" = 1 ]; then
  ARGS=(--stages 4 --batches 1 "${FAST[@]}")
elif [ "$QUICK" = "--quick" ]; then
  ARGS=(--stages 1 --batches 1 8 "${FAST[@]}")
elif [ "$QUICK" = "--full" ]; then
  ARGS=(--stages 1 2 3 4 --batches 1 8)
else
  ARGS=(--stages 1 3 --batches 1 8 "${FAST[@]}")
fi
timeout 420 python benchmarks/scan_bench.py "${ARGS[@]}" --no-torch --repeats 10 \
  --json "$OUT/scan_bench_gpu.json" > "$OUT/scan_bench_gpu.txt" 2> "$OUT/scan_bench_gpu.err"
log "bench rc=$?"
cat "$OUT/scan_bench_gpu.txt"
