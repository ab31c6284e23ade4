"""Build ``data/middlebury2006_aloe_third/``: a second real test pair, held out like Motorcycle.

    python -m training.prepare_aloe [--deb opencv-doc_*.deb | --src DIR] [--out data/middlebury2006_aloe_third]

Source: Middlebury 2006 "Aloe" (Hirschmüller & Scharstein, CVPR 2007), full size, as OpenCV ships it
in its samples (``samples/data/aloeL.jpg``, ``aloeR.jpg``, ``aloeGT.png``; Debian package
``opencv-doc``, ``/usr/share/doc/opencv-doc/examples/data/``). ``aloeGT.png``: uint8 left-view
disparity in full-size pixels, 0 = unknown.

Made third size like Middlebury's own third-size sets: crop to 1281 x 1110 (a multiple of 3), mean
over 3x3 blocks for the images, the block-centre ground-truth sample divided by 3 (so image pixel
centres and ground-truth samples coincide). Output in the ``folder`` layout: ``left.png``,
``right.png`` (RGB, 370 x 427), ``disp.pfm`` (float32 px, +inf unknown), ``meta.json``.
Never train or tune on it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
from pathlib import Path

import cv2
import numpy as np

from icvp_infer.io import sha256_file, write_pfm

FILES = ("aloeL.jpg", "aloeR.jpg", "aloeGT.png")
DEB_DIR = "usr/share/doc/opencv-doc/examples/data"


def third_size(image: np.ndarray) -> np.ndarray:
    """HxWxC uint8 -> (H/3)x(W/3)xC uint8 by 3x3 block mean (H, W multiples of 3)."""
    h, w = image.shape[:2]
    blocks = image.reshape(h // 3, 3, w // 3, 3, -1).astype(np.float64)
    return np.clip(np.rint(blocks.mean(axis=(1, 3))), 0, 255).astype(np.uint8)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--src", type=Path, help="folder holding aloeL.jpg, aloeR.jpg, aloeGT.png")
    p.add_argument("--deb", type=Path, help="opencv-doc .deb (default: apt-get download opencv-doc)")
    p.add_argument("--out", type=Path, default=Path("data/middlebury2006_aloe_third"))
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        src = args.src
        if src is None:
            deb = args.deb
            if deb is None:
                subprocess.run(["apt-get", "download", "opencv-doc"], cwd=tmp, check=True)
                deb = next(Path(tmp).glob("opencv-doc_*.deb"))
            subprocess.run(["dpkg-deb", "-x", str(deb), str(Path(tmp) / "x")], check=True)
            src = Path(tmp) / "x" / DEB_DIR
        left_bgr, right_bgr = (cv2.imread(str(src / f), cv2.IMREAD_COLOR) for f in FILES[:2])
        gt_full = cv2.imread(str(src / FILES[2]), cv2.IMREAD_UNCHANGED)
        sources = {f: sha256_file(src / f) for f in FILES}

    h, w = (s - s % 3 for s in gt_full.shape)
    left = third_size(left_bgr[:h, :w, ::-1])
    right = third_size(right_bgr[:h, :w, ::-1])
    centre = gt_full[1:h:3, 1:w:3].astype(np.float32)
    disp = np.where(centre > 0, centre / 3.0, np.inf).astype(np.float32)

    args.out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out / "left.png"), left[:, :, ::-1])
    cv2.imwrite(str(args.out / "right.png"), right[:, :, ::-1])
    write_pfm(args.out / "disp.pfm", disp)
    valid = np.isfinite(disp)
    meta = {
        "source": "OpenCV samples/data aloeL.jpg, aloeR.jpg, aloeGT.png (Debian opencv-doc "
                  f"{DEB_DIR}); sha256 {sources}",
        "scene": "Middlebury 2006 Aloe, full size 1282x1110 JPEG -> third size (crop 1281x1110, 3x3 mean; "
                 "GT block centre / 3)",
        "size_hw": list(disp.shape),
        "disp_range": [round(float(disp[valid].min()), 2), round(float(disp[valid].max()), 2)],
        "invalid": f"+inf ({int((~valid).sum())} px, {100 * (~valid).mean():.1f}%)",
        "convention": "left(x) <-> right(x - d)",
        "license": "Middlebury data: cite Hirschmüller & Scharstein, CVPR 2007; redistributed by OpenCV (BSD)",
    }
    (args.out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"wrote {args.out}: {disp.shape[1]}x{disp.shape[0]}, disparity {meta['disp_range']}, {meta['invalid']}")


if __name__ == "__main__":
    main()
