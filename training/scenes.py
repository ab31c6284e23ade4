"""Procedural stereo scenes with exact ground truth.

A scene is a stack of layers in left-image coordinates: a slanted background plane and
textured shapes, each with a planar disparity d(x, y) = a + b*x + c*y (pixels). Layers are
composited far to near (painter's algorithm). The right view is rendered by mapping each
right pixel back to its left coordinate, which for a planar layer is exact:
x_r = x_l - d(x_l, y)  =>  x_l = (x_r + a + c*y) / (1 - b). Near layers drawn later
occlude far ones in both views, so occlusions are geometrically consistent.

Shapes: ellipses, polygons, boxes (half of them see-through: lattices or holes) and thin
curved strips. Textures: crops of the photographs that ship inside scikit-image (never its
Middlebury motorcycle pair, one of the held-out test pairs of ../shared/data and data/) and
procedural noise, stripes and checks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

#: Files of skimage/data never used: its copy of a held-out test pair (Middlebury Motorcycle).
EXCLUDED = {"motorcycle_left.png", "motorcycle_right.png", "motorcycle_disp.npz"}


def load_photographs(min_side: int = 256) -> list[np.ndarray]:
    """Colour and grey photographs shipped with scikit-image, as (H, W, 3) uint8 RGB."""
    import skimage

    data_dir = Path(skimage.__file__).parent / "data"
    photos = []
    for path in sorted(data_dir.iterdir()):
        if path.name in EXCLUDED or path.suffix.lower() not in {".png", ".jpg"}:
            continue
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None or min(img.shape[:2]) < min_side:
            continue
        photos.append(img[:, :, ::-1].copy())
    if not photos:
        raise RuntimeError("no photographs found in scikit-image's data folder")
    return photos


@dataclass
class SceneConfig:
    height: int = 192
    width: int = 288
    max_disp: int = 96
    min_layers: int = 3
    max_layers: int = 9
    #: The nearest layer's disparity is drawn from (lo, hi) x max_disp: a model trained at
    #: max disparity 192 should mostly see the smaller disparities of real scenes too.
    near_range: tuple[float, float] = (0.3, 0.95)
    augment: bool = True  # photometric and occlusion-patch augmentation (off: views exactly consistent)


class SceneGenerator:
    """``sample()`` -> (left, right, disparity): (H, W, 3) uint8 RGB views and (H, W) float32
    left disparity in pixels (finite everywhere; < max_disp)."""

    def __init__(self, cfg: SceneConfig, seed: int, photos: list[np.ndarray] | None = None) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self.photos = photos if photos is not None else load_photographs()

    # -- textures ---------------------------------------------------------------------
    def _noise(self, h: int, w: int) -> np.ndarray:
        rng = self.rng
        out = np.zeros((h, w, 3), np.float32)
        for octave in range(rng.integers(2, 6)):
            cells = int(rng.integers(2, 8)) * 2**octave
            small = rng.random((max(2, h * cells // w + 1), cells, 3)).astype(np.float32)
            out += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) / 2**octave
        out -= out.min()
        out /= max(out.max(), 1e-6)
        tint = rng.random(3).astype(np.float32) * 0.6 + 0.4
        return np.clip(out * tint * 255, 0, 255)

    def _pattern(self, h: int, w: int) -> np.ndarray:
        rng = self.rng
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        angle = rng.uniform(0, np.pi)
        period = rng.uniform(4, 40)
        u = xx * np.cos(angle) + yy * np.sin(angle)
        if rng.random() < 0.5:
            base = 0.5 + 0.5 * np.sin(2 * np.pi * u / period)
        else:
            v = -xx * np.sin(angle) + yy * np.cos(angle)
            base = ((np.floor(u / period) + np.floor(v / period)) % 2).astype(np.float32)
        c0, c1 = rng.random((2, 3)).astype(np.float32) * 255
        tex = c0 + base[..., None] * (c1 - c0)
        return np.clip(tex + rng.normal(0, 6, tex.shape), 0, 255).astype(np.float32)

    def _photo(self, h: int, w: int) -> np.ndarray:
        rng = self.rng
        img = self.photos[rng.integers(len(self.photos))]
        scale = rng.uniform(0.5, 2.0)
        ih, iw = img.shape[:2]
        ch, cw = min(ih, int(h / scale) + 1), min(iw, int(w / scale) + 1)
        y0, x0 = rng.integers(0, ih - ch + 1), rng.integers(0, iw - cw + 1)
        crop = img[y0: y0 + ch, x0: x0 + cw]
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        tex = cv2.resize(crop, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32)
        if rng.random() < 0.3:
            tex = tex[:, :, rng.permutation(3)]
        return tex

    def _texture(self, h: int, w: int) -> np.ndarray:
        r = self.rng.random()
        if r < 0.6:
            return self._photo(h, w)
        if r < 0.85:
            return self._noise(h, w)
        return self._pattern(h, w)

    # -- shapes -----------------------------------------------------------------------
    def _mask(self, h: int, w: int) -> np.ndarray:
        rng = self.rng
        mask = np.zeros((h, w), np.uint8)
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        size = rng.uniform(0.08, 0.45) * min(h, w) * 1.5
        kind = rng.integers(5)
        if kind >= 3:  # thin strips (leaves, poles, wires): a curved polyline, 2..14 px wide
            for _ in range(int(rng.integers(1, 5))):
                n = int(rng.integers(2, 5))
                length = rng.uniform(0.3, 1.2) * min(h, w)
                ang = rng.uniform(0, np.pi) + np.cumsum(rng.normal(0, 0.35, n))
                steps = np.stack([np.cos(ang), np.sin(ang)], 1) * length / n
                pts = np.vstack([[cx, cy], [cx, cy] + np.cumsum(steps, 0)]).astype(np.int32)
                cv2.polylines(mask, [pts], False, 1, int(rng.integers(2, 15)))
                cx, cy = cx + rng.normal(0, 15), cy + rng.normal(0, 15)
        elif kind == 0:
            axes = (int(size * rng.uniform(0.3, 1)), int(size * rng.uniform(0.3, 1)))
            cv2.ellipse(mask, (int(cx), int(cy)), axes, rng.uniform(0, 180), 0, 360, 1, -1)
        elif kind == 1:
            n = rng.integers(3, 9)
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            rad = size * rng.uniform(0.3, 1, n)
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
            cv2.fillPoly(mask, [pts], 1)
        else:
            rw, rh = size * rng.uniform(0.2, 1), size * rng.uniform(0.2, 1)
            box = cv2.boxPoints(((cx, cy), (rw * 2, rh * 2), rng.uniform(0, 90))).astype(np.int32)
            cv2.fillPoly(mask, [box], 1)
        if kind < 3 and rng.random() < 0.5:
            self._cut_holes(mask)
        return mask.astype(np.float32)

    def _cut_holes(self, mask: np.ndarray) -> None:
        """See-through shapes (fences, chairs, spoked wheels): the background shows through holes
        or between the bars of a lattice, so occlusion boundaries are everywhere (in place)."""
        rng = self.rng
        h, w = mask.shape
        if rng.random() < 0.5:  # lattice: keep bars of width `bar` every `period` px, one or two ways
            period, bar = rng.uniform(8, 40), rng.uniform(2, 10)
            angle = rng.uniform(0, np.pi)
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            u = xx * np.cos(angle) + yy * np.sin(angle)
            keep = (u % period) < bar
            if rng.random() < 0.5:
                v = -xx * np.sin(angle) + yy * np.cos(angle)
                keep |= (v % period) < bar
            mask &= keep.astype(np.uint8)
        else:  # perforation: random elliptical holes inside the shape
            ys, xs = np.nonzero(mask)
            if not len(xs):
                return
            for _ in range(int(rng.integers(1, 8))):
                i = rng.integers(len(xs))
                axes = (int(rng.integers(3, 25)), int(rng.integers(3, 25)))
                cv2.ellipse(mask, (int(xs[i]), int(ys[i])), axes, rng.uniform(0, 180), 0, 360, 0, -1)

    def _plane(self, near: float, mask: np.ndarray) -> tuple[float, float, float]:
        """Planar disparity, ``near`` at the centre of ``mask`` (H x W), slanted up to 0.3 px/px."""
        rng = self.rng
        b = rng.uniform(-0.3, 0.3) if rng.random() < 0.6 else 0.0
        c = rng.uniform(-0.3, 0.3) if rng.random() < 0.6 else 0.0
        ys, xs = np.nonzero(mask)
        cy, cx = (ys.mean(), xs.mean()) if len(xs) else (mask.shape[0] / 2, mask.shape[1] / 2)
        a = near - b * cx - c * cy
        return a, b, c

    # -- scene ------------------------------------------------------------------------
    def sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfg, rng = self.cfg, self.rng
        h, w = cfg.height, cfg.width
        # Layers extend beyond the right border so the right view has content there.
        margin = cfg.max_disp
        lw = w + margin
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        hi = cfg.max_disp * rng.uniform(*cfg.near_range)
        lo = rng.uniform(0, hi * 0.5)
        n_layers = int(rng.integers(cfg.min_layers, cfg.max_layers + 1))
        levels = np.sort(rng.uniform(lo, hi, n_layers))
        left = np.zeros((h, w, 3), np.float32)
        right = np.zeros((h, w, 3), np.float32)
        disp = np.zeros((h, w), np.float32)
        for i, near in enumerate([lo, *levels]):
            tex = self._texture(h, lw)
            mask = np.ones((h, lw), np.float32) if i == 0 else self._mask(h, lw)
            a, b, c = self._plane(near, mask[:, :w])
            d_left = (a + b * xx + c * yy).astype(np.float32)
            inside = d_left[mask[:, :w] > 0]  # only the visible part of the layer must be in range
            if inside.size and (inside.min() < 0 or inside.max() >= cfg.max_disp - 1):
                b = c = 0.0
                d_left = np.full_like(xx, near)
                a = near
            # Left view: identity mapping. Right view: x_l = (x_r + a + c*y) / (1 - b).
            map_x_right = ((xx + a + c * yy) / (1 - b)).astype(np.float32)
            m_l = mask[:, :w]
            m_r = cv2.remap(mask, map_x_right, yy, cv2.INTER_NEAREST, borderValue=0)
            t_r = cv2.remap(tex, map_x_right, yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            left = np.where(m_l[..., None] > 0, tex[:, :w], left)
            right = np.where(m_r[..., None] > 0, t_r, right)
            disp = np.where(m_l > 0, d_left, disp)
        if not cfg.augment:
            left, right = (np.clip(np.rint(v), 0, 255).astype(np.uint8) for v in (left, right))
            return left, right, disp
        left, right = self._photometric(left), self._photometric(right, partner=True)
        if rng.random() < 0.5:
            right = self._occlusion_patch(right)
        return left, right, disp.astype(np.float32)

    def _photometric(self, img: np.ndarray, partner: bool = False) -> np.ndarray:
        """Brightness, contrast, gamma, noise and blur; asymmetric between the views."""
        rng = self.rng
        if not partner or rng.random() < 0.2:
            self._photo_params = (rng.uniform(0.7, 1.3), rng.uniform(0.7, 1.3), rng.uniform(0.75, 1.35),
                                  rng.uniform(0.9, 1.1, 3))
        bright, contrast, gamma, colour = self._photo_params
        x = img / 255.0
        x = (x - x.mean()) * contrast + x.mean()
        x = np.clip(x * bright * colour, 0, 1) ** gamma
        if rng.random() < 0.3:
            k = int(rng.choice([3, 5]))
            x = cv2.GaussianBlur(x.astype(np.float32), (k, k), 0)
        x = x + rng.normal(0, rng.uniform(0, 0.03), x.shape)
        return np.clip(x * 255, 0, 255).astype(np.uint8)

    def _occlusion_patch(self, img: np.ndarray) -> np.ndarray:
        """Replace a random 50..100 px patch of the right view by its mean colour (HITNet)."""
        rng = self.rng
        h, w = img.shape[:2]
        ph, pw = int(rng.integers(min(50, h // 2), min(100, h) + 1)), int(rng.integers(50, min(100, w) + 1))
        y0, x0 = rng.integers(0, h - ph + 1), rng.integers(0, w - pw + 1)
        img = img.copy()
        img[y0: y0 + ph, x0: x0 + pw] = img.reshape(-1, 3).mean(0).astype(np.uint8)
        return img
