"""Model configurations: one frozen dataclass per ICVP preset.

A config fully determines the network topology; together with ``max_disp`` it
determines the exported graph. The same fields travel into the ONNX metadata.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

#: Number of UNet levels of the 2D and 3D propagation parts.
NUM_LEVELS = 4
#: The stride-3 stem followed by NUM_LEVELS stride-2 levels.
PAD_MULTIPLE = 3 * 2**NUM_LEVELS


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

PRESETS: dict[str, ICVPConfig] = {c.name: c for c in (PAPER, GENERAL, TINY)}


def get_preset(name: str) -> ICVPConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown variant {name!r}; choose one of {', '.join(PRESETS)}") from None


def check_max_disp(max_disp: int) -> int:
    """The cost volume has max_disp // 3 planes, halved at each of the 4 levels."""
    if max_disp <= 0 or max_disp % PAD_MULTIPLE:
        raise ValueError(f"max disparity must be a positive multiple of {PAD_MULTIPLE}, got {max_disp}")
    return max_disp
