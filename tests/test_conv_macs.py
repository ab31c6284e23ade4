"""The convolution MAC counter of benchmarks/README.md."""

import pytest

torch = pytest.importorskip("torch")

from icvp_infer.benchmarks.conv_macs import conv_macs, count_conv_macs  # noqa: E402


def test_counts_match_hand_counts_for_each_layer_type():
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, padding=1), torch.nn.ConvTranspose2d(8, 4, 2, stride=2))
    totals = count_conv_macs(net, torch.zeros(1, 3, 10, 10))
    assert totals["Conv2d"] * 1e9 == pytest.approx(8 * 10 * 10 * 3 * 9)  # outputs x inputs x taps
    assert totals["ConvTranspose2d"] * 1e9 == pytest.approx(8 * 10 * 10 * 4 * 4)  # inputs x outputs x taps
    grouped = count_conv_macs(torch.nn.Conv3d(4, 6, 3, padding=1, groups=2), torch.zeros(1, 4, 2, 3, 3))
    assert grouped["Conv3d"] * 1e9 == pytest.approx(6 * 18 * 2 * 27)
    assert grouped["all"] == pytest.approx(grouped["Conv3d"])


def test_preset_counts_scale_with_image_area_and_disparity_range():
    base = conv_macs("tiny", 96, 144, 96)
    area = conv_macs("tiny", 192, 288, 96)
    disp = conv_macs("tiny", 96, 144, 192)
    assert area["all"] == pytest.approx(4 * base["all"])  # every level doubles in both directions
    assert disp["Conv2d"] == pytest.approx(base["Conv2d"])  # 2D features do not see the range
    assert disp["Conv3d"] == pytest.approx(2 * base["Conv3d"])  # volumes are D / 3 planes deep
    assert conv_macs("small", 96, 144, 96)["Conv3d"] > base["Conv3d"]
