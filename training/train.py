"""Train an ICVP preset on procedural scenes (CPU friendly, resumable, time-boxed).

    python -m training.train --out runs/tiny --minutes 90 [--resume]
    python -m training.train --out runs/small --preset small --init runs/tiny/last.pt ...
    python -m training.train --out runs/tiny192 --init runs/tiny/last.pt --max-disp 192 \
        --width 288 --near-min 0.15 --lr 2.5e-4     # fine-tune at the shipped max disparity
    python -m training.train ... --device cuda --workers 12 --batch 8   # on a GPU (training/gpu_train.sh)

Loss: smooth L1 (paper) on the soft-argmax, plus with ``--distribution-loss W`` W times the
cross-entropy of the softmax over disparity planes against a unimodal target at the ground truth
(``distribution_loss``), Adam, gradient clipping at max norm 0.1 (paper), learning rate
halved at 60/75/85/93 % of this run's time budget (a resumed run starts again at ``--lr``),
optionally ramped up over the first ``--warmup-steps`` of the run.
Checkpoints are written in the authors' format (``model_state_dict``, ``epoch``,
``optimizer``; weights on the CPU, so any machine reads them) to ``OUT/last.pt`` every 5 minutes
and on SIGTERM/Ctrl-C; the log with validation EPE on held-out generated scenes goes to
``OUT/log.txt``. ``--workers N`` generates scenes in N processes (each with its own seed), for a
GPU that would otherwise wait for them.

``--init`` weights of a narrower network than ``--preset`` (``tiny`` weights for ``small``) are
widened first (``training/widen.py``): the wider network starts out computing exactly what the
narrow one does.

``--freeze-bn`` keeps every BatchNorm layer in eval mode (normalised by the running statistics
of the weights it starts from, which stay fixed): at batch 2 the per-batch statistics are noisy
and differ from those the exported model uses. ``--ema DECAY`` keeps an exponential moving average
of the weights as well (``ema_state_dict`` in ``last.pt``); each snapshot ``step_N.pt`` then has an
``ema_N.pt`` beside it with the averaged weights as its ``model_state_dict``.

``--bf16`` runs the forward pass under bfloat16 autocast (mixed precision: the weights, the
optimizer, the loss and the disparity regression stay float32; validation runs in float32). On a
CPU with AMX (``amx_bf16``) a 320x640 training pass takes about a third of the float32 time
(training/README.md, Model v12); a CPU without native bfloat16 emulates it, which is slower than
float32, so the trainer says so and refuses nothing. With AVX512-BF16 but no AMX (Zen 5) a
384x768 pass takes 0.6x float32's time, once a wrong kernel there is avoided (the trainer checks
for it at start; Model v21). A pass whose gradient is not finite is skipped, never applied.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from icvp_infer.export import ICVP, PRESETS, CheckpointError, build_model, infer_config, load_state_dict
from icvp_infer.export.regression import full_resolution, upsample_disparity_axis

from .scenes import SceneConfig, SceneGenerator, load_photographs
from .widen import widen

#: Crops lower than this train slowly at batch 1 on CPU (slow native 3D convolutions): measured
#: at 192 px high (Model v5), not at 320 (Model v9); the boundary between is not measured.
SLOW_BATCH1_BELOW_HEIGHT = 224
VAL_SEED = 10_000_019  # held-out scenes: a seed range training never uses

#: Scale (px) of the Laplace target of ``--distribution-loss``: softmax_k(-|k - gt| / scale), the
#: unimodal target of AcfNet (Zhang et al., AAAI 2020) at its base scale.
TARGET_SCALE_PX = 1.0

#: Training stops (saving the last good weights) after this many skipped passes in a row.
MAX_NON_FINITE_STEPS = 20


def to_batch(samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[torch.Tensor, ...]:
    left = torch.from_numpy(np.stack([s[0] for s in samples])).permute(0, 3, 1, 2).float()
    right = torch.from_numpy(np.stack([s[1] for s in samples])).permute(0, 3, 1, 2).float()
    disp = torch.from_numpy(np.stack([s[2] for s in samples]))[:, None]
    return left, right, disp


class SceneStream(torch.utils.data.IterableDataset):
    """Endless training batches (``to_batch`` tensors) of ``batch`` scenes; each DataLoader
    worker draws from its own seed (``seed + 7919 * worker``; worker 0 is the main process's)."""

    def __init__(self, cfg: SceneConfig, seed: int, batch: int, photos: list[np.ndarray]) -> None:
        self.cfg, self.seed, self.batch, self.photos = cfg, seed, batch, photos

    def __iter__(self):
        worker = torch.utils.data.get_worker_info()
        if worker is not None:
            cv2.setNumThreads(1)
        gen = SceneGenerator(self.cfg, seed=self.seed + 7919 * (worker.id if worker else 0), photos=self.photos)
        while True:
            yield to_batch([gen.sample() for _ in range(self.batch)])


def training_so_far(ck: dict) -> dict[str, float]:
    """Steps and seconds of training behind a checkpoint of this trainer (its own run plus the
    ``prior`` run(s) an ``--init`` fine-tune started from) or of a packaged model (its card's
    ``training`` record)."""
    if "training" in ck:
        return {"steps": ck["training"]["steps"], "elapsed_s": ck["training"]["wall_minutes"] * 60}
    prior = ck.get("prior", {"steps": 0, "elapsed_s": 0.0})
    return {"steps": prior["steps"] + ck.get("step", 0), "elapsed_s": prior["elapsed_s"] + ck.get("elapsed_s", 0.0)}


def regression_in_float32(model: torch.nn.Module) -> None:
    """Make ``model.regression`` (softmax over up to 192 planes and its expectation) run in
    float32 even under autocast: in bfloat16 (8 significant bits) a disparity near 150 px would be
    rounded to whole pixels. Changes this model object only, not its weights or its export."""
    bare_forward = model.regression.forward

    def float32_forward(cost: torch.Tensor, height: int, width: int) -> torch.Tensor:
        with torch.autocast(cost.device.type, enabled=False):
            return bare_forward(cost.float(), height, width)

    model.regression.forward = float32_forward


def keep_log_probabilities(model: ICVP) -> dict[str, torch.Tensor]:
    """Make ``model.regression`` the authors' soft-argmax (window 0) computed from log-probabilities,
    and in training mode leave the (N, max_disp, H, W) log-softmax over the disparity planes of
    each forward pass in the returned dict under ``"log_p"`` (for ``distribution_loss``, without
    resizing the volume twice). The disparity equals ``regress_disparity``'s up to float rounding.
    Changes this model object only, not its weights or its export."""
    store: dict[str, torch.Tensor] = {}

    def forward(cost: torch.Tensor, height: int, width: int) -> torch.Tensor:
        volume = full_resolution(upsample_disparity_axis(cost[:, 0], model.max_disp), height, width)
        log_p = torch.log_softmax(volume, dim=1)
        planes = torch.arange(model.max_disp, dtype=log_p.dtype, device=log_p.device)[None, :, None, None]
        if model.training:
            store["log_p"] = log_p
        return (log_p.exp() * planes).sum(dim=1, keepdim=True)

    model.regression.forward = forward
    return store


def distribution_loss(log_p: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
                      scale: float = TARGET_SCALE_PX) -> torch.Tensor:
    """Mean cross-entropy (nats) over the ``valid`` pixels between the (N, D, H, W) log-softmax
    ``log_p`` over planes 0..D-1 px and the Laplace target softmax_k(-|k - gt| / scale); ``gt``
    and ``valid``: (N, 1, H, W) px and bool. The soft-argmax loss alone is indifferent to how the
    probability is spread as long as its mean is right; this one asks for one sharp mode at the
    ground truth, which is what the exported windowed soft-argmax reads (and its confidence)."""
    planes = torch.arange(log_p.shape[1], dtype=log_p.dtype, device=log_p.device)[None, :, None, None]
    target = torch.softmax(-(planes - gt).abs() / scale, dim=1)
    cross_entropy = -(target * log_p).sum(dim=1, keepdim=True)
    return cross_entropy[valid].mean()


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bfloat16 natively (CUDA, or a CPU with avx512_bf16 or AMX)."""
    if device.type != "cpu":
        return True
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")  # private torch API: may be absent
    return any(getattr(torch.cpu, probe, lambda: False)() for probe in probes)


def bf16_dilated_weight_grad_matches() -> bool:
    """Whether this CPU's bfloat16 weight gradient of a dilated 2D convolution on a channels-last
    input is right. With torch 2.13 on a Zen 5 EPYC (``avx512_bf16``, no AMX) it is not: for 24
    channels at 32x64, dilation 3, it came out non-finite in 37-100 % of the calls, and otherwise
    off by up to 1e36 (training/README.md, Model v21); on another such VM the same call crashed
    the process (SIGSEGV). Compares three calls with float32; may crash: run it through
    ``bf16_dilated_weight_grad_ok``."""
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(1, 24, 32, 64, generator=gen).contiguous(memory_format=torch.channels_last)
    grad_out = torch.randn(1, 24, 32, 64, generator=gen).contiguous(memory_format=torch.channels_last) * 0.01
    weight = torch.randn(24, 24, 3, 3, generator=gen) * 0.1

    def weight_grad(dtype: torch.dtype) -> torch.Tensor:
        return torch.ops.aten.convolution_backward(
            grad_out.to(dtype), x.to(dtype), weight.to(dtype), None, [1, 1], [3, 3], [3, 3], False, [0, 0], 1,
            [False, True, False])[1].float()

    reference = weight_grad(torch.float32)
    return all(bool(torch.isfinite(g).all()) and float((g - reference).norm() / reference.norm()) < 0.05
               for g in (weight_grad(torch.bfloat16) for _ in range(3)))


#: What ``bf16_dilated_weight_grad_ok`` runs in its child process: exit status 0 where the kernel is right.
BF16_PROBE = "import sys; from training.train import bf16_dilated_weight_grad_matches as ok; sys.exit(0 if ok() else 3)"


def bf16_probe_status() -> int:
    """Exit status of ``BF16_PROBE`` run in a child process with this repository importable:
    0 right, 3 wrong, negative the signal that killed it (about 2 s, the child's torch import)."""
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, (root, os.environ.get("PYTHONPATH"))))}
    return subprocess.run([sys.executable, "-c", BF16_PROBE], env=env, cwd=root, capture_output=True).returncode


def bf16_dilated_weight_grad_ok() -> bool:
    """``bf16_dilated_weight_grad_matches`` in a child process, so that a kernel that crashes
    counts as wrong instead of ending the run."""
    return bf16_probe_status() == 0


def planar_dilated_conv_inputs(model: torch.nn.Module) -> int:
    """Make the input of every dilated ``Conv2d`` of ``model`` contiguous (NCHW), which avoids
    the wrong channels-last kernel that ``bf16_dilated_weight_grad_matches`` probes. Returns how many."""
    convs = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d) and max(m.dilation) > 1]
    for conv in convs:
        conv.register_forward_pre_hook(lambda module, args: (args[0].contiguous(),) + args[1:])
    return len(convs)


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed memory for reuse instead of handing it back to the kernel.

    A training pass allocates and frees tensors of hundreds of MB (the full-resolution disparity
    planes of the regression and their gradients). glibc serves blocks over 32 MB with a fresh
    ``mmap`` each time and unmaps them on free, so every pass page-faults them in again and the
    kernel zeroes them: on the 2-core Xeon VM of training/README.md (Model v13) that was 1.1-1.7
    million page faults and 4-10 s of system time per 384x768 pass. Turning off ``mmap`` for
    allocations (``M_MMAP_MAX`` 0) and never trimming the heap (``M_TRIM_THRESHOLD`` -1) lets
    freed blocks be reused, and the resident memory stays at its peak (about 6 GB at 448x896).
    Returns False (and changes nothing) where the C library is not glibc.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    m_trim_threshold, m_mmap_max = -1, -4  # <malloc.h>
    return bool(mallopt(m_mmap_max, 0)) and bool(mallopt(m_trim_threshold, -1))  # -1: never trim


def load_initial_weights(model: ICVP, state_dict: dict[str, torch.Tensor], seed: int) -> str:
    """Load ``state_dict`` (the authors' keys) into ``model``, widening it first (``widen``, with
    ``seed``) when it is a narrower network of the same family. Returns a note for the log
    ("" when nothing was widened)."""
    narrow_cfg = infer_config(state_dict)
    if narrow_cfg.replace(name=model.cfg.name) == model.cfg:
        load_state_dict(model, state_dict)
        return ""
    narrow = ICVP(narrow_cfg, model.max_disp, model.options)
    load_state_dict(narrow, state_dict)
    model.load_state_dict(widen(narrow, model.cfg, seed=seed).state_dict())
    return f"widened {narrow_cfg.name} ({narrow_cfg.channels_3d}, {narrow_cfg.channel_3d_last}) to {model.cfg.name}"


def set_training(model: torch.nn.Module, freeze_bn: bool) -> None:
    """Train mode, with BatchNorm layers left in eval mode (fixed statistics) if ``freeze_bn``."""
    model.train()
    if freeze_bn:
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
                m.eval()


def validation_epe(model: torch.nn.Module, batches: list[tuple[torch.Tensor, ...]]) -> float:
    """Mean EPE (px) over ``batches`` in eval mode; leaves the model in eval mode."""
    model.eval()
    errors = []
    with torch.no_grad():
        for left, right, gt in batches:
            errors.append((model(left, right) - gt).abs().mean().item())
    return float(np.mean(errors))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help="network configuration (default: that of the checkpoint the run starts from, "
                        "OUT/last.pt with --resume or --init, else tiny)")
    p.add_argument("--minutes", type=float, default=60.0)
    p.add_argument("--max-steps", type=int, default=0,
                   help="also stop once this many steps are applied in this run (0: no limit; a smoke test's)")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--height", type=int, default=192)
    p.add_argument("--width", type=int, default=288)
    p.add_argument("--max-disp", type=int, default=96)
    p.add_argument("--near-min", type=float, default=0.3,
                   help="smallest nearest-layer disparity, as a fraction of --max-disp")
    p.add_argument("--large-plain", type=float, default=SceneConfig.large_plain,
                   help="share of layered scenes made of large untextured objects (SceneConfig.large_plain)")
    p.add_argument("--init", type=Path, help="start from these weights (a fine-tune; ignored with --resume "
                                              "when OUT/last.pt exists)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--warmup-steps", type=int, default=0,
                   help="raise the learning rate linearly over this run's first N steps (Adam starts afresh)")
    p.add_argument("--clip", type=float, default=0.1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1, ...")
    p.add_argument("--workers", type=int, default=0, help="scene-generating processes (0: in the training process)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-every", type=int, default=200)
    p.add_argument("--freeze-bn", action="store_true", help="BatchNorm statistics fixed at the initial weights'")
    p.add_argument("--ema", type=float, default=0.0, help="decay of a moving average of the weights (0: off)")
    p.add_argument("--snapshot-minutes", type=float, default=0.0,
                   help="also keep OUT/step_N.pt every this many minutes (candidates for selection; 0: off)")
    p.add_argument("--distribution-loss", type=float, default=0.0, metavar="W",
                   help="add W x the cross-entropy against a unimodal target at the ground truth "
                        "(distribution_loss; 0: the paper's smooth L1 alone)")
    p.add_argument("--bf16", action="store_true",
                   help="bfloat16 autocast for the forward pass (mixed precision; fast with AMX or on CUDA)")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    ckpt_path, log_path = args.out / "last.pt", args.out / "log.txt"

    device = torch.device(args.device)
    if device.type == "cpu":
        keep_freed_memory()
    if args.batch == 1 and device.type == "cpu" and args.height < SLOW_BATCH1_BELOW_HEIGHT:
        print(f"note: at --batch 1 below {SLOW_BATCH1_BELOW_HEIGHT} px high PyTorch runs the top-level 3D "
              "convolutions on its slow native CPU kernels; --batch 2 trains about twice the scenes per second "
              "(training/README.md, Model v5)", file=sys.stderr)
    if args.bf16 and not native_bf16(device):
        print("note: this CPU has no native bfloat16 (avx512_bf16 or AMX): --bf16 is emulated and likely "
              "slower than float32", file=sys.stderr)
    resuming = args.resume and ckpt_path.exists()
    start = ckpt_path if resuming else args.init
    ck = torch.load(start, map_location=device, weights_only=True) if start else None
    if args.preset is None:
        args.preset = infer_config(ck["model_state_dict"]).name if ck else "tiny"
        if args.preset not in PRESETS:
            p.error(f"{start} is no preset's network: give --preset")
    model = build_model(args.preset, max_disp=args.max_disp).to(device)
    distribution = keep_log_probabilities(model) if args.distribution_loss else None
    regression_in_float32(model)
    if args.bf16 and device.type == "cpu" and not bf16_dilated_weight_grad_ok():
        n = planar_dilated_conv_inputs(model)
        print(f"note: this CPU's bfloat16 weight gradient of dilated channels-last convolutions is wrong; "
              f"the inputs of the {n} dilated 2D convolutions are made planar (training/README.md, Model v21)",
              file=sys.stderr)
    optim = torch.optim.Adam(model.parameters(), lr=args.lr)
    step, elapsed_before = 0, 0.0
    prior = {"steps": 0, "elapsed_s": 0.0}  # training of the weights an --init fine-tune started from
    ema = None
    if resuming:
        load_state_dict(model, ck["model_state_dict"])
        optim.load_state_dict(ck["optimizer"])
        step, elapsed_before = ck["step"], ck["elapsed_s"]
        prior = ck.get("prior", prior)
        ema = ck.get("ema_state_dict") if args.ema else None
    elif ck is not None:
        try:
            widened = load_initial_weights(model, ck["model_state_dict"], seed=args.seed)
        except (ValueError, CheckpointError) as e:  # another family, or a wider network than --preset
            p.error(f"--init {args.init}: {e}")
        if widened:
            print(f"note: {widened}", file=sys.stderr)
        prior = training_so_far(ck)
    if args.ema and ema is None:
        ema = {k: v.detach().clone() for k, v in model.state_dict().items()}
    # (average, live) tensor pairs, made once: state_dict() maps keys through hooks on every call
    live = model.state_dict()
    ema_pairs = [(ema[k], v) for k, v in live.items()] if ema is not None else []
    set_training(model, args.freeze_bn)

    photos = load_photographs()
    cfg = SceneConfig(height=args.height, width=args.width, max_disp=args.max_disp,
                      near_range=(args.near_min, 0.95), large_plain=args.large_plain)
    stream = SceneStream(cfg, seed=args.seed * 1_000_003 + step, batch=args.batch, photos=photos)
    # spawn, not fork: a forked child of a process whose OpenCV / OpenMP thread pools ran can deadlock
    batches = iter(torch.utils.data.DataLoader(stream, batch_size=None, num_workers=args.workers,
                                               multiprocessing_context="spawn" if args.workers else None))
    val_gen = SceneGenerator(cfg, seed=VAL_SEED, photos=photos)
    val_batches = [tuple(t.to(device) for t in to_batch([val_gen.sample() for _ in range(2)])) for _ in range(16)]

    budget = args.minutes * 60
    start, first_step = time.time(), step
    last_save = last_snapshot = start

    def save(path: Path = ckpt_path, ema_path: Path | None = None) -> None:
        weights = {k: v.detach().cpu() for k, v in model.state_dict().items()}
        ck = {"model_state_dict": weights, "epoch": step, "optimizer": optim.state_dict(),
              "step": step, "elapsed_s": elapsed_before + time.time() - start, "prior": prior,
              "train_args": {k: str(v) for k, v in vars(args).items()}}
        if ema is not None:
            ck["ema_state_dict"] = {k: v.cpu() for k, v in ema.items()}
        outputs = [(path, ck)]
        if ema_path is not None and ema is not None:
            averaged = {k: v for k, v in ck.items() if k not in ("optimizer", "ema_state_dict")}
            outputs.append((ema_path, averaged | {"model_state_dict": ck["ema_state_dict"], "ema": args.ema}))
        for out_path, content in outputs:
            tmp = out_path.with_suffix(".tmp")
            torch.save(content, tmp)
            tmp.replace(out_path)

    stop_requested = []

    def stop(signum: int, frame: object) -> None:
        stop_requested.append(signum)  # finish the current step (never half an optimizer step)

    signal.signal(signal.SIGTERM, stop)  # kill or Ctrl-C: finish the step, save, exit
    signal.signal(signal.SIGINT, stop)
    non_finite = 0  # passes in a row whose gradient was not finite (skipped)
    with log_path.open("a") as log:
        while time.time() - start < budget and not stop_requested and \
                not (args.max_steps and step - first_step >= args.max_steps):
            elapsed = elapsed_before + time.time() - start
            frac = (time.time() - start) / budget  # a resumed run restarts the schedule (warm restart)
            lr = args.lr * 0.5 ** sum(frac > m for m in (0.6, 0.75, 0.85, 0.93))
            if args.warmup_steps:
                lr *= min(1.0, (step - first_step + 1) / args.warmup_steps)
            for group in optim.param_groups:
                group["lr"] = lr
            left, right, gt = (t.to(device, non_blocking=True) for t in next(batches))
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16):
                pred = model(left, right)
            valid = gt < args.max_disp - 1
            loss = F.smooth_l1_loss(pred[valid], gt[valid])
            if distribution is not None:
                loss = loss + args.distribution_loss * distribution_loss(distribution.pop("log_p"), gt, valid)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip)
            if not torch.isfinite(grad_norm):  # an overflow or a wrong kernel: keep it out of the weights
                non_finite += 1
                log.write(json.dumps({"step": step, "skipped": "non-finite gradient"}) + "\n")
                if non_finite == MAX_NON_FINITE_STEPS:
                    print(f"error: {non_finite} passes in a row had non-finite gradients; stopped with the "
                          f"weights of step {step}", file=sys.stderr)
                    break
                continue
            non_finite = 0
            optim.step()
            step += 1
            with torch.no_grad():
                for average, current in ema_pairs:
                    if current.is_floating_point():
                        average.lerp_(current, 1.0 - args.ema)
                    else:
                        average.copy_(current)
            if step % 20 == 0:
                log.write(json.dumps({"step": step, "loss": round(loss.item(), 4), "lr": lr,
                                      "elapsed_s": round(elapsed)}) + "\n")
                log.flush()
            if step % args.val_every == 0:
                val = round(validation_epe(model, val_batches), 4)
                set_training(model, args.freeze_bn)
                log.write(json.dumps({"step": step, "val_epe": val}) + "\n")
                log.flush()
            if time.time() - last_save > 300:
                save()
                last_save = time.time()
            if args.snapshot_minutes and time.time() - last_snapshot > args.snapshot_minutes * 60:
                save(args.out / f"step_{step}.pt", args.out / f"ema_{step}.pt")
                last_snapshot = time.time()
        if stop_requested:
            log.write(json.dumps({"step": step, "interrupted": True}) + "\n")
        save(ema_path=args.out / "ema_last.pt")
        log.write(json.dumps({"step": step, "val_epe": round(validation_epe(model, val_batches), 4),
                              "done": True}) + "\n")
    if non_finite >= MAX_NON_FINITE_STEPS:
        sys.exit(1)


if __name__ == "__main__":
    main()
