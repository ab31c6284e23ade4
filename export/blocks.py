"""Building blocks named as in the authors' state dict (``.conv``, ``.norm``, ``.convs``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

_CONV = {2: nn.Conv2d, 3: nn.Conv3d}
_DECONV = {2: nn.ConvTranspose2d, 3: nn.ConvTranspose3d}
_NORM = {2: nn.BatchNorm2d, 3: nn.BatchNorm3d}
NEGATIVE_SLOPE = 0.1


def crop_like(x: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Crop the trailing spatial axes of ``x`` to those of ``reference`` (bottom/right)."""
    if x.dim() == 4:
        return x[:, :, : reference.shape[2], : reference.shape[3]]
    return x[:, :, : reference.shape[2], : reference.shape[3], : reference.shape[4]]


class CNA(nn.Module):
    """Conv (no bias) -> BatchNorm -> LeakyReLU(0.1), 2D or 3D.

    With ``deconv=True`` it is a stride-2 transposed conv that upsamples to the size of
    a reference tensor. The authors size it with ``output_size``; here it always uses
    ``output_padding=1`` (output 2n) and crops to the reference (2n or 2n-1). The extra
    row/column is appended at the end, so the kept values are identical, and the graph
    needs no runtime-dependent attribute (exports with dynamic H, W).
    """

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int = 3, stride: int = 1,
                 dims: int = 2, deconv: bool = False, *, crop: bool = True, deconv_chunk: int = 0) -> None:
        super().__init__()
        if deconv and (kernel_size != 3 or stride != 1):
            raise ValueError("a transposed CNA is always kernel 3, stride 2")
        self.deconv = deconv
        #: False when inputs are known to be multiples of the pad multiple (the exported
        #: graph): every upsampled map then already has its skip's size, and skipping the
        #: no-op crop saves a full copy of the volume.
        self.crop = crop
        #: Output channels per transposed-conv call; 0 = all at once. ONNX Runtime's CPU
        #: ConvTranspose holds a column buffer of out_ch * 27 x input voxels (1.7 GB for the
        #: top 3D level at 576x960); computing 8 output channels at a time cuts it 4x.
        self.deconv_chunk = deconv_chunk
        if deconv:
            self.conv = _DECONV[dims](in_ch, out_ch, 3, stride=2, padding=1, output_padding=1, bias=False)
        else:
            self.conv = _CONV[dims](in_ch, out_ch, kernel_size, stride=stride,
                                    padding=kernel_size // 2, bias=False)
        self.norm = _NORM[dims](out_ch)
        self.act = nn.LeakyReLU(NEGATIVE_SLOPE)

    def forward(self, x: torch.Tensor, like: torch.Tensor | None = None) -> torch.Tensor:
        x = self._chunked_deconv(x) if self.deconv and 0 < self.deconv_chunk < self.conv.out_channels \
            else self.conv(x)
        if self.deconv and self.crop and like is not None:
            x = crop_like(x, like)
        return self.act(self.norm(x))

    def _chunked_deconv(self, x: torch.Tensor) -> torch.Tensor:
        """``self.conv`` (its own stride, padding, output padding), ``deconv_chunk`` output
        channels at a time."""
        conv, step = self.conv, self.deconv_chunk  # conv.weight: (in_ch, out_ch, 3, ...)
        upsample = F.conv_transpose3d if x.dim() == 5 else F.conv_transpose2d
        parts = [upsample(x, conv.weight[:, i: i + step], stride=conv.stride, padding=conv.padding,
                          output_padding=conv.output_padding)
                 for i in range(0, conv.out_channels, step)]
        return torch.cat(parts, dim=1)


class NA(nn.Module):
    """BatchNorm -> LeakyReLU(0.1); used right after a broadcast sum (paper's Psi)."""

    def __init__(self, ch: int, dims: int = 2) -> None:
        super().__init__()
        self.norm = _NORM[dims](ch)
        self.act = nn.LeakyReLU(NEGATIVE_SLOPE)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(x))


class ASBlock(nn.Module):
    """Atrous block: parallel 3x3 convs with dilations 1, 2, 3, concatenated on channels.

    In 3D the disparity axis is never dilated. ``branches=1`` is the plain-conv
    ablation. Output channels: ``branches * out_ch``.
    """

    def __init__(self, in_ch: int, out_ch: int, dims: int = 2, branches: int = 3) -> None:
        super().__init__()
        convs = []
        for dilation in range(1, branches + 1):
            dil = (dilation, dilation) if dims == 2 else (1, dilation, dilation)
            pad = dil
            convs.append(_CONV[dims](in_ch, out_ch, 3, padding=pad, dilation=dil, bias=False))
        self.convs = nn.ModuleList(convs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([conv(x) for conv in self.convs], dim=1)


def conv(in_ch: int, out_ch: int, kernel_size: int, dims: int) -> nn.Module:
    """Plain conv with bias (the 1x1 projections and the top-level convs)."""
    return _CONV[dims](in_ch, out_ch, kernel_size, padding=kernel_size // 2, bias=True)


def atrous_layers(in_ch: int, ch: int, dims: int, use_1x1: bool, branches: int) -> list[nn.Module]:
    """Gamma of the paper: atrous block, then (paper preset) NA and a 1x1 conv back to ``ch``.

    Output channels: ``ch`` with the 1x1 projection, ``branches * ch`` without.
    """
    layers: list[nn.Module] = [ASBlock(in_ch, ch, dims, branches)]
    if use_1x1:
        layers += [NA(branches * ch, dims), conv(branches * ch, ch, 1, dims)]
    return layers


def sequential(layers: list[nn.Module]) -> nn.Module:
    """A one-layer list stays a bare module, so its state-dict keys have no index."""
    return layers[0] if len(layers) == 1 else nn.Sequential(*layers)
