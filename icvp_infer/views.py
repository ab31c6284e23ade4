"""Checks of a pair of views before the network matches them: a 10-, 12- or 14-bit camera's views
in 16-bit files (scaled by their bit depth), one grey view beside a colour one (both are then
matched in grey), and left and right given the wrong way round (a warning).

Apart from ``to_float_pair``, they take the views as ``io.to_rgb_float`` gives them: (H, W, 3)
float32 RGB in 0..255.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from .errors import PairWarning
from .io import decode_image, to_rgb_float

#: Bit depths of cameras whose values 16-bit files hold as they are (Mono8 to Mono14, Bayer12 ...):
#: a 16-bit pair whose values all fit the smallest of these is scaled by it, not by 16 bits.
CAMERA_BITS = (8, 10, 12, 14)

#: Weights of R, G, B in a grey view's value (BT.601 luma, as OpenCV's RGB2GRAY and most camera
#: pipelines and image writers make grey from colour).
LUMA_WEIGHTS = np.array([0.299, 0.587, 0.114], np.float32)

#: Width (px) the swap check shrinks a pair to: 11-24 ms on 2 cores, whatever the input size.
SWAP_CHECK_WIDTH = 320
#: Share of the swap check's matches at negative disparity from which the views look swapped. On
#: 54 generated scenes (384x768 to 1080x1920) a pair as given reached at most 0.24, and swapped
#: all but one reached 0.88 or more (the one 0.68); on the seven real pairs at most 0.006 as
#: given and 1.0 swapped (benchmarks/README.md, "Views given the wrong way round").
SWAPPED_SHARE = 0.8
#: Share of the swap check's pixels that must find a match for a verdict: blank, textureless or
#: very dark pairs give none.
SWAP_CHECK_MIN_MATCHED = 0.1
#: Mean horizontal gradient (3x3 Sobel of the shrunk grey view, about 8 per grey level a pixel)
#: over a match's block below which the match is not counted: a block without texture costs the
#: same at every disparity, and SGBM then takes the first one, the most negative.
SWAP_CHECK_MIN_GRADIENT = 8.0


def camera_bits(left: np.ndarray, right: np.ndarray) -> int | None:
    """The bit depth (``CAMERA_BITS``) that a uint16 pair's values all fit, or None: another type,
    values beyond 14 bits, or all zero."""
    if left.dtype != np.uint16 or right.dtype != np.uint16:
        return None
    top = max(int(left.max()), int(right.max()))
    return next((bits for bits in CAMERA_BITS if 0 < top < 2**bits), None)


def to_float_pair(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both stored views (a layout and type ``io.to_rgb_float`` takes) as (H, W, 3) float32 RGB
    0..255. A uint16 pair whose values all fit 10, 12 or 14 bits (or 8) is a camera of that depth
    stored in 16-bit files: it is scaled by 255 / (2^bits - 1), not by 255 / 65535, with a
    warning. Taken as 16-bit it is dark, and matched far worse: on generated scenes EPE 18.8 px
    for 12-bit values, 22.4 for 10-bit, against 11.2 at full range (benchmarks/README.md,
    "A 12-bit camera's 16-bit files")."""
    bits = camera_bits(left, right)
    left, right = to_rgb_float(left), to_rgb_float(right)  # uint16: / 257, new arrays
    if bits is not None:
        article = "an" if bits == 8 else "a"
        warnings.warn(f"16-bit views with values below 2^{bits}: taken as {article} {bits}-bit camera's, "
                      f"0..{2**bits - 1} (a 16-bit pair is scaled by its bit depth when its values fit 8, 10, 12 or "
                      "14 bits)",
                      PairWarning, stacklevel=3)
        gain = np.float32(65535 / (2**bits - 1))
        left *= gain
        right *= gain
    return left, right


def read_views(left: str | os.PathLike[str], right: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Two image files as the network's views: ``io.decode_image``, then ``to_float_pair``."""
    return to_float_pair(decode_image(left), decode_image(right))


def luma(img: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB -> (H, W) float32 grey in the same range (``LUMA_WEIGHTS``)."""
    return img @ LUMA_WEIGHTS


def is_grey_rgb(img: np.ndarray) -> bool:
    """An (H, W, 3) image whose three channels are equal: a grey view, stored grey (``rgb_layout``
    repeats it) or as RGB. Every 8th row first, so a colour view is told in a fraction of a ms."""
    def equal_channels(part: np.ndarray) -> bool:
        return bool(np.array_equal(part[:, :, 0], part[:, :, 1]) and np.array_equal(part[:, :, 0], part[:, :, 2]))

    return equal_channels(img[::8]) and equal_channels(img)


def same_colour_kind(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pair the network should match: where one view is grey and the other colour (a mono
    and a colour camera, or one view converted by mistake), the colour one becomes grey too, its
    luma repeated to 3 channels, with a warning. A grey view beside a colour one is matched far
    worse: on generated scenes EPE 16.3 px, against 11.8 with both grey and 11.2 with both colour
    (benchmarks/README.md, "A grey and a colour view"). Other pairs come back as they are."""
    grey_left, grey_right = is_grey_rgb(left), is_grey_rgb(right)
    if grey_left == grey_right:
        return left, right
    warnings.warn(f"the {'left' if grey_left else 'right'} view is grey and the other colour: both are matched in "
                  "grey (a grey view beside a colour one matches far worse)", PairWarning, stacklevel=3)

    def grey(img: np.ndarray) -> np.ndarray:
        return np.repeat(luma(img)[:, :, None], 3, axis=2)

    return (left, grey(right)) if grey_left else (grey(left), right)


def negative_disparity_share(left: np.ndarray, right: np.ndarray, max_disp: int) -> tuple[float, float] | None:
    """OpenCV SGBM on the pair in grey, shrunk to ``SWAP_CHECK_WIDTH``, searching disparities on
    both sides of zero (+-``max_disp`` px of the input, at most a quarter of the shrunk width) ->
    (share of its matches at negative disparity, share of the searchable pixels it matched),
    counting only the matches of textured blocks (``SWAP_CHECK_MIN_GRADIENT``).
    A rectified pair as given has its disparities at 0 and above, so a share near 1 means the
    right view was given as the left one. None for a pair too narrow to search 16 px each way."""
    import cv2

    height, width = left.shape[:2]
    factor = max(1.0, width / SWAP_CHECK_WIDTH)
    size = (max(1, round(width / factor)), max(1, round(height / factor)))
    small = [cv2.resize(np.clip(luma(x), 0, 255).astype(np.uint8), size, interpolation=cv2.INTER_AREA)
             for x in (left, right)]
    search = min(int(np.ceil(max_disp / factor / 16)) * 16, size[0] // 64 * 16)  # SGBM's ranges are multiples of 16
    if search < 16:
        return None
    block = 5
    sgbm = cv2.StereoSGBM_create(minDisparity=-search, numDisparities=2 * search, blockSize=block,
                                 P1=8 * block**2, P2=32 * block**2, uniquenessRatio=15, disp12MaxDiff=1,
                                 speckleWindowSize=50, speckleRange=1)
    disp = sgbm.compute(*small)[:, search:-search].astype(np.float32) / 16  # the columns both signs can reach
    # where a block has no texture every disparity costs the same and SGBM takes the first, -search
    gradient = np.abs(cv2.Sobel(small[0], cv2.CV_32F, 1, 0, ksize=3))
    textured = (cv2.boxFilter(gradient, -1, (block, block)) >= SWAP_CHECK_MIN_GRADIENT)[:, search:-search]
    matched = textured & (disp > -search - 0.5)  # SGBM's value for no match is -search - 1
    negative, positive = int((matched & (disp < -0.5)).sum()), int((matched & (disp > 0.5)).sum())
    matched = negative + positive
    return negative / max(1, matched), matched / disp.size


def views_look_swapped(left: np.ndarray, right: np.ndarray, max_disp: int) -> bool | None:
    """Whether the pair looks given right view first (``negative_disparity_share`` at least
    ``SWAPPED_SHARE``); None without a verdict (fewer than ``SWAP_CHECK_MIN_MATCHED`` matched, or
    too narrow)."""
    shares = negative_disparity_share(left, right, max_disp)
    if shares is None or shares[1] < SWAP_CHECK_MIN_MATCHED:
        return None
    return shares[0] >= SWAPPED_SHARE
