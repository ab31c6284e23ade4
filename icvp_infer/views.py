"""Checks of a pair of views before the network matches them: a 10-, 12- or 14-bit camera's views
in 16-bit files (scaled by their bit depth), one grey view beside a colour one (both are then
matched in grey), left and right given the wrong way round, and views whose rows disagree (not
rectified; the last two warn).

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
#: The row check (``row_misalignment``): the width (px) it shrinks a wider pair to (a 1080x1920 pair
#: is checked as it is: 150-200 ms on a 2-core AMD EPYC Zen 5; 540x960 45-55 ms), the ORB features it takes from
#: each view, and its tolerance in px of the pair as given (a match's row offset within it of a model
#: counts as explained by the model).
ROWS_CHECK_WIDTH = 2048
ROWS_CHECK_FEATURES = 2000
ROWS_TOLERANCE = 1.0
#: Matches a verdict needs: at least this many explained by the fitted model, and at least this
#: share of the candidate matches (blank, textureless or repetitive pairs give none).
ROWS_MIN_INLIERS = 30
ROWS_MIN_INLIER_SHARE = 0.5
#: The views look unrectified where the fitted row offset, its median over the image, is at least
#: ``ROWS_MISALIGNED_PX`` and the rectified model (no offset) explains less than
#: ``ROWS_RECTIFIED_SHARE`` of the matches the fitted one does. On generated scenes a row offset of
#: 1.68 px (the right view turned 0.5 degrees at 768 px wide) raised the bundled model's EPE by 17 %,
#: 1 px by 5 %; with these values no generated pair as given warned (0 of 110 with a verdict, 384x768
#: to 1080x1920), 94 % of those offset by 1.68 px or more did at 384x768 (72 % of those turned by
#: 0.5 degrees) and 80 % at 1080x1920, and none of the seven real pairs as given did, all seven
#: shifted by 2 px did (benchmarks/README.md, "Views whose rows disagree").
ROWS_MISALIGNED_PX = 1.26
ROWS_RECTIFIED_SHARE = 0.7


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


def row_misalignment(left: np.ndarray, right: np.ndarray) -> tuple[float, float] | None:
    """How far the rows of the views disagree: ORB features of both (grey, shrunk to at most
    ``ROWS_CHECK_WIDTH``), matched both ways with Lowe's ratio test, those that a stereo pair can
    have kept (disparity from -16 px to half the width, row offset under 1/24 of it); a plane
    ``dy = a + b x + c y`` fitted to their row offsets by RANSAC (``ROWS_TOLERANCE``, 200 draws,
    fixed seed), then by least squares to its inliers. Returns (the median over the image of the
    plane's offset, px of the views as given; the matches the model of no offset explains, over
    the plane's inliers: near 1 for a rectified pair), or None without a verdict
    (``ROWS_MIN_INLIERS``, ``ROWS_MIN_INLIER_SHARE``). The plane is a rectification's first-order
    error: a vertical shift, a turn, a scale."""
    import cv2

    height, width = left.shape[:2]
    factor = max(1.0, width / ROWS_CHECK_WIDTH)
    size = (max(1, round(width / factor)), max(1, round(height / factor)))
    grey = [cv2.resize(np.clip(np.rint(luma(x)), 0, 255).astype(np.uint8), size, interpolation=cv2.INTER_AREA)
            for x in (left, right)]
    orb = cv2.ORB_create(nfeatures=ROWS_CHECK_FEATURES)
    (points_l, desc_l), (points_r, desc_r) = (orb.detectAndCompute(g, None) for g in grey)
    if desc_l is None or desc_r is None or min(len(points_l), len(points_r)) < ROWS_MIN_INLIERS:
        return None
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    back = {m.queryIdx: m.trainIdx for m in matcher.match(desc_r, desc_l)}
    pairs = [p for p in matcher.knnMatch(desc_l, desc_r, k=2) if len(p) == 2]
    good = [m for m, second in pairs if m.distance < 0.8 * second.distance and back.get(m.trainIdx) == m.queryIdx]
    if len(good) < ROWS_MIN_INLIERS:
        return None
    at = np.array([points_l[m.queryIdx].pt for m in good])
    to = np.array([points_r[m.trainIdx].pt for m in good])
    w, h = size
    dx, dy = at[:, 0] - to[:, 0], to[:, 1] - at[:, 1]
    stereo = (dx > -16) & (dx < w / 2) & (np.abs(dy) < w / 24)
    if stereo.sum() < ROWS_MIN_INLIERS:
        return None
    terms = np.c_[np.ones(stereo.sum()), at[stereo, 0] - w / 2, at[stereo, 1] - h / 2]
    dy = dy[stereo]
    tolerance = ROWS_TOLERANCE / factor  # px of the shrunk copy
    rng = np.random.default_rng(0)
    best = np.zeros(len(dy), bool)
    for _ in range(200):
        pick = rng.choice(len(dy), 3, replace=False)
        try:
            plane = np.linalg.solve(terms[pick], dy[pick])
        except np.linalg.LinAlgError:  # three points in a line
            continue
        inliers = np.abs(terms @ plane - dy) <= tolerance
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() < ROWS_MIN_INLIERS or best.mean() < ROWS_MIN_INLIER_SHARE:
        return None
    plane = np.linalg.lstsq(terms[best], dy[best], rcond=None)[0]
    grid_x, grid_y = np.meshgrid(np.linspace(-w / 2, w / 2, 33), np.linspace(-h / 2, h / 2, 17))
    offset = float(np.median(np.abs(plane[0] + plane[1] * grid_x + plane[2] * grid_y))) * factor
    unshifted = int((np.abs(dy) <= tolerance).sum())
    return offset, unshifted / int(best.sum())


def views_look_unrectified(left: np.ndarray, right: np.ndarray) -> tuple[bool, float] | None:
    """(whether the views' rows look to disagree: by ``ROWS_MISALIGNED_PX`` or more, beyond what no
    offset explains; the median row offset, px) from ``row_misalignment``; None without a verdict."""
    found = row_misalignment(left, right)
    if found is None:
        return None
    offset, unshifted = found
    return offset >= ROWS_MISALIGNED_PX and unshifted < ROWS_RECTIFIED_SHARE, offset
