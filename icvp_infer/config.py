"""Model configurations (one frozen dataclass per ICVP preset) and graph options.

A config fully determines the network topology; together with ``max_disp`` and the
``GraphOptions`` it determines the exported graph. Both travel into the ONNX metadata.
Torch-free, so the runtime, the CLIs and the benchmarks read the same registry.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

#: Number of UNet levels of the 2D and 3D propagation parts.
NUM_LEVELS = 4
#: Input H and W: the stride-3 stem followed by NUM_LEVELS stride-2 levels.
PAD_MULTIPLE = 3 * 2**NUM_LEVELS
#: Max disparity: the cost volume has max_disp / 3 planes, halved at each of the NUM_LEVELS
#: levels. Equal to PAD_MULTIPLE only because both are 3 * 2^4.
MAX_DISP_MULTIPLE = 3 * 2**NUM_LEVELS


@dataclass(frozen=True)
class ICVPConfig:
    """Topology of one ICVP network.

    ``channels_3d`` are the cost-volume channels of the four UNet levels (1/6 to
    1/48 of the input resolution); the 2D propagation uses the same widths.
    ``channel_3d_last`` is the width at 1/3 resolution, just before regression.
    """

    name: str
    channels_3d: tuple[int, int, int, int]
    channel_3d_last: int
    feature_channels: tuple[int, int, int] = (32, 64, 128)
    feature_out_channels: int = 128
    gwc_groups: int = 16
    #: True: the authors' ``ICVP`` (atrous blocks followed by NA + 1x1 conv).
    #: False: ``ICVP_wo_1x1`` (bare atrous blocks, 3x wider intermediate volumes).
    use_1x1: bool = True
    # Ablation switches of the paper's Table 1 (no checkpoint compatibility needed).
    use_2d_propagation: bool = True
    #: False: a single full-correlation channel instead of group-wise correlation.
    use_groupwise_correlation: bool = True
    #: False: one plain 3x3 conv instead of three dilated convs in each atrous block.
    use_atrous: bool = True

    def __post_init__(self) -> None:
        if len(self.channels_3d) != NUM_LEVELS:
            raise ValueError(f"channels_3d needs {NUM_LEVELS} entries, got {self.channels_3d}")
        if self.feature_out_channels % self.gwc_groups:
            raise ValueError("feature_out_channels must be divisible by gwc_groups")

    @property
    def correlation_channels(self) -> int:
        """Channels of the initial cost volume."""
        return self.gwc_groups if self.use_groupwise_correlation else 1

    @property
    def atrous_branches(self) -> int:
        return 3 if self.use_atrous else 1

    @property
    def pad_multiple(self) -> int:
        """Input H and W are padded to a multiple of this (3 * 2^levels)."""
        return PAD_MULTIPLE

    def replace(self, **changes: object) -> ICVPConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


PAPER = ICVPConfig(name="paper", channels_3d=(32, 64, 128, 256), channel_3d_last=32, use_1x1=True)
GENERAL = ICVPConfig(name="general", channels_3d=(32, 32, 64, 64), channel_3d_last=32, use_1x1=False)
TINY = ICVPConfig(
    name="tiny",
    channels_3d=(16, 24, 32, 48),
    channel_3d_last=16,
    feature_channels=(16, 32, 64),
    feature_out_channels=64,
    gwc_groups=16,
    use_1x1=True,
)

#: ``tiny`` with wider propagation levels at the fine end (1.5x at 1/3 and 1/6, down to 1x at
#: 1/48): 2.35 M parameters, a 9.8 MB float32 ONNX file (the bundled model's bar is 10 MB).
#: Trained by widening a trained ``tiny`` (training/widen.py).
SMALL = TINY.replace(name="small", channels_3d=(24, 32, 40, 48), channel_3d_last=24)

#: ``small`` with wider coarse levels (1/12 to 1/48: 40, 56, 80 channels instead of 32, 40, 48),
#: where the volumes are small, so more parameters (4.12 M) at about ``small``'s compute. Its
#: float32 weights (16.5 MB) are over the bundled model's 10 MB bar, so a bundled file stores them
#: as float16. Trained by widening a trained ``small`` (training/widen.py).
MEDIUM = SMALL.replace(name="medium", channels_3d=(24, 40, 56, 80))

PRESETS: dict[str, ICVPConfig] = {c.name: c for c in (PAPER, GENERAL, MEDIUM, SMALL, TINY)}


def get_preset(name: str) -> ICVPConfig:
    """The preset named ``name`` (``PRESETS``); ValueError listing them otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown variant {name!r}; choose one of {', '.join(PRESETS)}") from None


@dataclass(frozen=True)
class GraphOptions:
    """What changes how the graph computes, never its weights; passed at construction.

    Only ``regression_window`` changes the output (it is not the authors' regression), and
    ``confidence`` adds one; the other fields trade memory for nothing but float rounding, and
    are tested to be exact.
    """

    #: 0: the authors' soft-argmax over all planes. r > 0: soft-argmax over the planes within
    #: r px of each pixel's argmax (see ``regress_disparity``).
    regression_window: int = 0
    #: True: a second output, ``confidence`` (N, 1, H, W) in (0, 1]: the share of each pixel's
    #: softmax probability that lies within ``regression_window`` px of its argmax, which is the
    #: mass the windowed soft-argmax averages (low where the cost has several modes or none).
    #: Needs ``regression_window`` > 0.
    confidence: bool = False
    #: Full-resolution disparity planes resized and reduced at a time (0 = all at once).
    regression_chunk: int = 0
    #: Output channels per 3D transposed-conv call (0 = all at once).
    deconv_chunk: int = 0
    #: True when H and W are multiples of the pad multiple (the exported graph, whose runtime
    #: pads): every upsampled map then has its skip's size, and the no-op crops are left out.
    exact_sizes: bool = False
    #: Horizontal strips in which the top 3D level (1/3 resolution) is computed, with halos
    #: that make the result equal to the whole-image computation (1 = whole image).
    strips: int = 1
    #: True: the top level's fusion, a 3D conv over the upsampled volume concatenated with the
    #: correlation volume, as the sum of a conv over each (the weight split by input channels,
    #: the bias added after), so that the concatenation never exists.
    split_top_fusion: bool = False
    #: The authors' own regression code path: a 5-D trilinear resize of the whole volume and a
    #: softmax (same values; eager benchmarks of their code; slow in ONNX Runtime, not exported).
    authors_regression: bool = False

    def __post_init__(self) -> None:
        for name in ("regression_window", "regression_chunk", "deconv_chunk"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.confidence and self.regression_window <= 0:
            raise ValueError("the confidence output needs a regression window > 0 (the mass within it of the argmax)")
        if not 1 <= self.strips <= MAX_STRIPS:
            raise ValueError(f"strips must be in [1, {MAX_STRIPS}], got {self.strips}")

    def replace(self, **changes: object) -> GraphOptions:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


#: The smallest padded input (48 rows) has 8 rows at 1/6 resolution: one per strip at most.
MAX_STRIPS = PAD_MULTIPLE // 6


def check_max_disp(max_disp: int) -> int:
    """``max_disp`` if it is a positive multiple of MAX_DISP_MULTIPLE, else ValueError."""
    if max_disp <= 0 or max_disp % MAX_DISP_MULTIPLE:
        raise ValueError(f"max disparity must be a positive multiple of {MAX_DISP_MULTIPLE}, got {max_disp}")
    return max_disp
