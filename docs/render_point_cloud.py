"""Render a PLY point cloud of icvp-infer to a PNG: an orthographic splat, seen from the side.

    icvp-infer left.png right.png -o disp.pfm --calib calib.txt --ply cloud.ply --max-depth 8
    python docs/render_point_cloud.py cloud.ply docs/point_cloud.png [--yaw 35] [--pitch 20]

Points are rotated about their median by ``yaw`` (about the camera's y axis) and ``pitch``
(about its x axis), projected orthographically and drawn far to near, 2x2 px each.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from icvp_infer.geometry import read_ply


def render(points: np.ndarray, bgr: np.ndarray, yaw: float, pitch: float, size: tuple[int, int]) -> np.ndarray:
    a, b = np.radians(yaw), np.radians(pitch)
    rot_y = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rot_x = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    p = (points - np.median(points, 0)) @ (rot_x @ rot_y).T
    h, w = size
    lo, hi = np.percentile(p[:, :2], 0.5, 0), np.percentile(p[:, :2], 99.5, 0)
    scale = 0.9 * min(w / (hi[0] - lo[0]), h / (hi[1] - lo[1]))
    centre = (lo + hi) / 2
    u = np.round((p[:, 0] - centre[0]) * scale + w / 2).astype(int)
    v = np.round((p[:, 1] - centre[1]) * scale + h / 2).astype(int)
    order = np.argsort(-p[:, 2])  # far first, near drawn last
    img = np.full((h, w, 3), 255, np.uint8)
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u[order] + du, v[order] + dv
            inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            img[vv[inside], uu[inside]] = bgr[order][inside]
    return img


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("ply", type=Path)
    p.add_argument("png", type=Path)
    p.add_argument("--yaw", type=float, default=35.0)
    p.add_argument("--pitch", type=float, default=20.0)
    p.add_argument("--size", type=int, nargs=2, default=(480, 720), metavar=("H", "W"))
    args = p.parse_args()
    points, rgb = read_ply(args.ply)
    cv2.imwrite(str(args.png), render(points, rgb[:, ::-1], args.yaw, args.pitch, tuple(args.size)),
                [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {args.png}: {len(points)} points")


if __name__ == "__main__":
    main()
