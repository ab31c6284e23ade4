#!/usr/bin/env bash
# The GPU table in one prepared run (fits in 10 minutes on one H100/RTX-class GPU):
# the authors' eager code path and ours on CUDA, ort-cuda and ort-tensorrt (where present), fp32 and
# fp16, at the paper's sizes.
# Usage on a machine with an NVIDIA GPU, from the repository root:
#   bash benchmarks/gpu_table.sh [OUT_DIR]
# It installs onnxruntime-gpu in place of onnxruntime (and pynvml for device memory) when
# CUDAExecutionProvider is missing. Results: OUT_DIR/gpu_{fp32,fp16,bundled}.{md,json}.
set -euo pipefail
out="${1:-benchmarks/results}"
mkdir -p "$out"
python - <<'PY' || { pip uninstall -y -q onnxruntime; pip install -q onnxruntime-gpu; }
import onnxruntime, sys
sys.exit(0 if "CUDAExecutionProvider" in onnxruntime.get_available_providers() else 1)
PY
pip install -q pynvml nvidia-ml-py 2>/dev/null || true
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/gpu_device.txt"
for precision in fp32 fp16; do
  flag=""; [ "$precision" = fp16 ] && flag="--fp16"
  icvp-bench --variant paper --variant general --variant tiny \
    --backend torch-authors-cuda --backend torch-cuda --backend ort-cuda --backend ort-tensorrt \
    --resolution 512x960 --resolution 540x960 --runs 10 --warmup 3 $flag \
    --json "$out/gpu_$precision.json" > "$out/gpu_$precision.md" \
    || echo "gpu_table: some $precision rows failed (exit 1); their reasons are in the table" >&2
  cat "$out/gpu_$precision.md"
done
# The bundled default model as shipped (float32, windowed regression, confidence) and exported in
# half precision (checked on CPU when this script was written: README "Numerical agreement").
bundled_fp16="$(mktemp -d)/icvp_small_synthetic_fp16.onnx"
icvp-export icvp_infer/models/icvp_small_synthetic.pt -o "$bundled_fp16" --variant small --max-disp 192 \
  --regression-window 4 --confidence --fp16 --no-verify
icvp-bench --variant icvp_infer/models/icvp_small_synthetic.onnx --variant "$bundled_fp16" \
  --backend ort-cuda --resolution 540x960 --runs 10 --warmup 3 \
  --json "$out/gpu_bundled.json" > "$out/gpu_bundled.md" \
  || echo "gpu_table: some bundled-model rows failed (exit 1); their reasons are in the table" >&2
cat "$out/gpu_bundled.md"
# The batch loop on the GPU (bundled model, 24 synthetic 540x960 pairs, disparity and colour view):
# its seconds per pair beside the match's show whether reading and writing hide behind the match.
python -m icvp_infer.benchmarks.batch_loop --pairs 24 --provider cuda --json "$out/gpu_batch_loop.json" \
  || echo "gpu_table: the batch-loop run failed" >&2
