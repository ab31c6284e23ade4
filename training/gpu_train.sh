#!/usr/bin/env bash
# One prepared GPU visit for the default model (issue 18, model v20): fine-tune a checkpoint on the device
# for MINUTES (default 8, so the visit fits its 10-minute command limit with start-up), then put
# the weights (authors' format, no optimizer, ~10 MB), their moving average and the log under
# OUT_DIR to bring back.
#
#   device run (the bundled checkpoint is tracked, so nothing needs carrying):
#     bash training/gpu_train.sh icvp_infer/models/icvp_small_synthetic.pt 8 "$OUT"
#   back here:  python -m training.validate icvp_infer/models/icvp_small_synthetic.pt <files_at>/gpu_weights{,_ema}.pt
#
# Arguments after OUT_DIR go to training.train after the recipe's own, so they override it (the
# last of a repeated option wins): e.g. "--large-plain 0.6" (training/README.md, Model v22), or
# "--preset medium" (widened from the small checkpoint; its weights come back as float16).
#
# Needs only what the device image has (torch with CUDA, opencv, scikit-image, numpy): the
# repository is put on PYTHONPATH, nothing is installed. Scenes come from 12 worker processes.
set -euo pipefail
init="$1"; minutes="${2:-8}"; out="${3:-${OUT:-runs/gpu}}"
run="$(mktemp -d)"  # the live checkpoint (with its optimizer, ~40 MB) stays out of OUT_DIR
trap 'rm -rf "$run"' EXIT
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
mkdir -p "$out"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/gpu_device.txt"
# The recipe of v12-v18 (training/README.md, "Model v20"): crops of the deciding validation size,
# frozen BatchNorm, a weight average, bf16 autocast; batch 4 (about 4 x 5 GB of float32
# activations at 384x768, half that in bf16, measured on a CPU) with the learning rate scaled by
# sqrt(4) from v18's 3e-5 at batch 1.
python -m training.train --out "$run" --init "$init" --minutes "$minutes" --device cuda \
    --workers 12 --threads 4 --batch 4 --height 384 --width 768 --max-disp 192 --near-min 0.15 \
    --lr 6e-5 --warmup-steps 50 --freeze-bn --ema 0.999 --bf16 --val-every 500 --snapshot-minutes 0 \
    --seed 20 "${@:4}"
cp "$run/log.txt" "$out/gpu_log.txt"
python - "$run/last.pt" "$out/gpu_weights.pt" "$run/ema_last.pt" "$out/gpu_weights_ema.pt" <<'PY'
import sys, torch
from icvp_infer.export import float16_state_dict
COME_BACK_BYTES = 15 * 2**20  # the device's files come back only under 16 MB each
for source, target in zip(sys.argv[1::2], sys.argv[2::2]):
    ck = torch.load(source, map_location="cpu", weights_only=True)
    for entry in ("optimizer", "ema_state_dict"):
        ck.pop(entry, None)
    weights = ck["model_state_dict"]
    if sum(v.numel() * v.element_size() for v in weights.values()) > COME_BACK_BYTES:  # medium: 16.5 MB
        ck["model_state_dict"] = float16_state_dict(weights)  # as a bundled medium stores them anyway
    torch.save(ck, target)
PY
ls -la "$out"
