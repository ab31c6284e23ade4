"""Image-like random stereo pairs of a known, constant disparity, for the export's checks and the
benchmarks (no real data, no torch)."""

from __future__ import annotations

import numpy as np


def textured_pair(rng: np.random.Generator, height: int, width: int, disparity: int = 6, cell: int = 6,
                  noise: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth random colour texture (cubic upsampling of random values on a grid of ``cell``
    px) with Gaussian noise of ``noise`` grey levels, as the left view, and the right view that
    sees it ``disparity`` px further left, as a rectified pair does: left pixel x matches right
    pixel x - ``disparity``. Each (H, W, 3) float32 RGB in 0..255. Image-like inputs keep the
    soft-argmax away from the near-ties that pure noise produces, where float rounding alone
    moves the output."""
    import cv2

    coarse = rng.random((height // cell + 2, (width + disparity) // cell + 2, 3)).astype(np.float32)
    texture = cv2.resize(coarse, (width + disparity, height), interpolation=cv2.INTER_CUBIC) * 255
    if noise:
        texture = texture + rng.normal(0, noise, texture.shape)
    texture = np.clip(texture, 0, 255).astype(np.float32)
    # the right view's column x shows the scene point at left column x + disparity
    return np.ascontiguousarray(texture[:, :width]), np.ascontiguousarray(texture[:, disparity:])
