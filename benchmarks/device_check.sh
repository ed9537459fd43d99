#!/usr/bin/env bash
# What to run when an accelerator is available (under 10 minutes on one GPU), from the repository root:
#   1. the U-Net parity and reference-sharing tests against diffusers, on the accelerator (float32 at the highest
#      matmul precision: TF32 would not meet the 1e-4 parity tolerance);
#   2. one Stage II step at the paper's setting (IF-I-XL shapes, random weights, 3 prompts x 8 views at 64^2,
#      float16, the shared bird mesh when present): its time and the device's peak memory;
#   3. the plan's prediction for that step beside them (benchmarks/device_step.py prints both as one JSON line).
# Results go to $OUT (default: runs/device_check). --dry runs a small model on whatever backend there is (a CPU
# check that the script works: tests/test_device_check.py).
#
#   benchmarks/device_check.sh            # on the GPU machine
#   benchmarks/device_check.sh --dry      # anywhere, about a minute
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/device_check}
DRY=0
for arg in "$@"; do
  case "$arg" in
    --dry) DRY=1 ;;
    *) echo "device_check.sh: unknown argument $arg (only --dry)" >&2; exit 2 ;;
  esac
done
mkdir -p "$OUT"
"$PY" -c "import jax; print('backend', jax.default_backend(), jax.devices())" | tee "$OUT/backend.txt"
if [ "$DRY" = 1 ]; then
  JAX_DEFAULT_MATMUL_PRECISION=highest "$PY" -m pytest -q -n 0 -p no:cacheprovider tests/test_unet.py \
    -k "position_code" | tee "$OUT/tests.txt"
  "$PY" benchmarks/device_step.py --dry | tee "$OUT/step.json"
else
  JAX_DEFAULT_MATMUL_PRECISION=highest "$PY" -m pytest -q -n 0 -p no:cacheprovider tests/test_unet.py \
    -m "not slow" -k "parity or sharing or locality" | tee "$OUT/tests.txt"
  MESH=()
  [ -f ../shared/meshes/bird.obj ] && MESH=(--mesh ../shared/meshes/bird.obj)
  "$PY" benchmarks/device_step.py --dtype float16 --prompts 3 --views 8 "${MESH[@]}" | tee "$OUT/step.json"
fi
echo "device_check: done; results in $OUT"
