"""Count the multiply-accumulates of each preset's convolutions, by layer type.

    python -m icvp_infer.benchmarks.conv_macs [--size 576x960] [--max-disp 192] [--variant tiny ...]

Runs one forward pass on PyTorch's ``meta`` device (shapes only, no arithmetic, no memory) with a
hook on every convolution and transposed convolution, and prints giga-MACs per layer type and in
all for the padded input size. Convolutions are nearly all of ICVP's arithmetic, and on a CPU
the 3D ones dominate: this is what explains the time ratio between presets on a compute-bound
engine (``benchmarks/README.md``).
"""

from __future__ import annotations

import argparse

import torch

from icvp_infer.batch import parse_size
from icvp_infer.config import PRESETS
from icvp_infer.errors import UsageError
from icvp_infer.export import build_model

CONV_TYPES = (torch.nn.Conv2d, torch.nn.Conv3d, torch.nn.ConvTranspose2d, torch.nn.ConvTranspose3d)


def count_conv_macs(model: torch.nn.Module, *inputs: torch.Tensor) -> dict[str, float]:
    """Giga-MACs of ``model(*inputs)`` per convolution type (class name) and under ``"all"``.
    Runs the model once as it is (on ``meta`` tensors it computes nothing)."""
    totals = {cls.__name__: 0.0 for cls in CONV_TYPES}

    def count(module: torch.nn.Module, args: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        kernel_taps = module.weight[0, 0].numel()  # per (input, output) channel pair
        if isinstance(module, (torch.nn.ConvTranspose2d, torch.nn.ConvTranspose3d)):
            # every input element is scattered into out_channels / groups x kernel taps outputs
            macs = args[0].numel() * module.out_channels // module.groups * kernel_taps
        else:
            macs = output.numel() * module.in_channels // module.groups * kernel_taps
        totals[type(module).__name__] += macs / 1e9

    hooks = [m.register_forward_hook(count) for m in model.modules() if isinstance(m, CONV_TYPES)]
    try:
        with torch.no_grad():
            model(*inputs)
    finally:
        for hook in hooks:
            hook.remove()
    return totals | {"all": sum(totals.values())}


def conv_macs(variant: str, height: int, width: int, max_disp: int) -> dict[str, float]:
    """``count_conv_macs`` of preset ``variant`` for one ``1 x 3 x height x width`` pair (a
    padded size: multiples of 48), on the ``meta`` device."""
    model = build_model(variant, max_disp=max_disp).eval().to("meta")
    pair = torch.empty(1, 3, height, width, device="meta")
    return count_conv_macs(model, pair, pair)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="576x960", help="padded input HxW")
    p.add_argument("--max-disp", type=int, default=192)
    p.add_argument("--variant", action="append", choices=sorted(PRESETS), help="repeatable (default: all presets)")
    args = p.parse_args()
    try:
        height, width = parse_size(args.size)
    except UsageError as e:
        p.error(str(e))
    variants = args.variant or sorted(PRESETS)
    rows = {v: conv_macs(v, height, width, args.max_disp) for v in variants}
    columns = ["Conv3d", "ConvTranspose3d", "Conv2d", "ConvTranspose2d", "all"]
    print(f"giga-MACs at {height}x{width}, max disparity {args.max_disp}\n")
    print("| preset | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for variant, totals in rows.items():
        print(f"| {variant} | " + " | ".join(f"{totals[c]:.1f}" for c in columns) + " |")


if __name__ == "__main__":
    main()
