"""Procedural stereo scenes with exact ground truth.

A scene is a set of opaque planar layers in left-image coordinates, each with a texture, a
mask and a planar disparity d(x, y) = a + b*x + c*y (pixels). The right view of a layer maps
each right pixel back to its left coordinate, which for a plane is exact:
x_r = x_l - d(x_l, y)  =>  x_l = (x_r + a + c*y) / (1 - b). Both views are composited with a
z-buffer on disparity (the nearest surface wins in each view), so occlusions, intersections of
slanted layers and the ground truth are geometrically consistent.

Scene kinds:
- ``layered``: a slanted background and 3..9 shapes (ellipses, polygons, boxes, half of them
  see-through: lattices or holes; thin curved strips), sometimes a thin branching structure or
  a fine lattice in front at up to the full max disparity.
- ``driving``: a ground plane receding to a horizon, an untextured sky, side walls receding to
  the vanishing point, vertical poles and cars as slanted boxes, standing on the ground.

Textures: crops of the photographs that ship inside scikit-image (never its Middlebury
motorcycle pair, one of the held-out test pairs of ../shared/data and data/), procedural noise,
stripes and checks, smoothly shaded untextured surfaces and low-contrast versions of the others.
Glossy layers carry a specular highlight whose disparity differs from the surface's, so it sits
on different surface points in the two views. Photometric augmentation: exposure, white balance,
gamma, blur and sensor noise, different between the views; occlusion patches (HITNet).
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
    #: Share of ``driving`` scenes; the rest are ``layered``.
    driving: float = 0.2
    #: Share of layered scenes with a thin branching structure or fine lattice in front.
    thin_front: float = 0.3
    #: Share of layers with an untextured (smoothly shaded) or low-contrast texture.
    plain: float = 0.25
    #: Share of layers with a view-dependent specular highlight.
    glossy: float = 0.2
    #: Share of layered scenes made of 1..3 large untextured objects, mostly glossy, on an
    #: untextured background (only their outlines and highlights can be matched). At 0 no
    #: random number is drawn for it, so seeds give the scenes they gave before it existed.
    large_plain: float = 0.2
    #: Share of those large objects with a specular highlight.
    large_plain_glossy: float = 0.6


@dataclass
class Layer:
    """One opaque planar surface in left-image coordinates (the layer is ``margin`` px wider
    than the image, so the right view has content at its right border)."""

    texture: np.ndarray  # (H, W + margin, 3) float32 RGB, 0..255
    mask: np.ndarray  # (H, W + margin) float32, 1 inside
    plane: tuple[float, float, float]  # (a, b, c): d = a + b*x + c*y, px
    gloss: float = 0.0  # peak grey levels of the specular highlight added in each view (0: matte)


class SceneGenerator:
    """``sample()`` -> (left, right, disparity): (H, W, 3) uint8 RGB views and (H, W) float32
    left disparity in pixels (finite everywhere; in [0, max_disp - 1))."""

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
            tex = np.ascontiguousarray(tex[:, :, rng.permutation(3)])
        return tex

    def _shaded(self, h: int, w: int) -> np.ndarray:
        """An untextured surface: one colour under smooth shading (a linear ramp and a soft
        radial falloff), with faint grain only."""
        rng = self.rng
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        colour = rng.uniform(20, 235, 3).astype(np.float32)
        angle = rng.uniform(0, 2 * np.pi)
        ramp = (xx * np.cos(angle) + yy * np.sin(angle)) / max(h, w)
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.5, 2.0) * max(h, w)
        falloff = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / r**2)
        shade = 1 + rng.uniform(-0.4, 0.4) * ramp + rng.uniform(0, 0.4) * (falloff - 0.5)
        tex = colour * shade[..., None] + rng.normal(0, rng.uniform(0.3, 2.0), (h, w, 3))
        return np.clip(tex, 0, 255).astype(np.float32)

    def _textured(self, h: int, w: int) -> np.ndarray:
        r = self.rng.random()
        if r < 0.6:
            return self._photo(h, w)
        if r < 0.85:
            return self._noise(h, w)
        return self._pattern(h, w)

    def _texture(self, h: int, w: int) -> np.ndarray:
        return self._textured(h, w) if self.rng.random() >= self.cfg.plain else self._untextured(h, w)

    def _gloss(self, share: float | None = None) -> float:
        share = self.cfg.glossy if share is None else share
        return float(self.rng.uniform(60, 200)) if self.rng.random() < share else 0.0

    def _untextured(self, h: int, w: int) -> np.ndarray:
        """Mostly a smoothly shaded colour, else a texture at 5..30 % of its contrast."""
        rng = self.rng
        if rng.random() < 0.6:
            return self._shaded(h, w)
        tex = self._textured(h, w)
        mean = tex.mean(axis=(0, 1))
        return np.clip(mean + (tex - mean) * rng.uniform(0.05, 0.3), 0, 255).astype(np.float32)

    # -- shapes -----------------------------------------------------------------------
    def _mask(self, h: int, w: int, large: bool = False) -> np.ndarray:
        """A shape (ellipse, polygon, box, possibly see-through, or thin strips); ``large``: a
        solid ellipse, polygon or box 0.5..1.2 x the image height across."""
        rng = self.rng
        mask = np.zeros((h, w), np.uint8)
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        size = rng.uniform(*((0.35, 0.8) if large else (0.08, 0.45))) * min(h, w) * 1.5
        kind = rng.integers(3 if large else 5)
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
        if not large and kind < 3 and rng.random() < 0.5:
            self._cut_holes(mask)
        return mask.astype(np.float32)

    def _cut_holes(self, mask: np.ndarray, fine: bool = False) -> None:
        """See-through shapes (fences, chairs, spoked wheels): the background shows through holes
        or between the bars of a lattice, so occlusion boundaries are everywhere (in place).
        ``fine``: a lattice of 1..3 px bars every 4..14 px (mesh, grilles)."""
        rng = self.rng
        h, w = mask.shape
        if fine or rng.random() < 0.5:  # lattice: keep bars of width `bar` every `period` px, one or two ways
            period, bar = (rng.uniform(4, 14), rng.uniform(1, 3)) if fine else (rng.uniform(8, 40), rng.uniform(2, 10))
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

    def _branches(self, h: int, w: int) -> np.ndarray:
        """A thin branching structure (twigs, a bare tree, cables): a trunk that forks 3..5
        times, each fork thinner (down to 1 px) and shorter."""
        rng = self.rng
        mask = np.zeros((h, w), np.uint8)
        start = np.array([rng.uniform(0, w), rng.uniform(0.5, 1.1) * h])
        stack = [(start, rng.uniform(-np.pi * 0.85, -np.pi * 0.15), rng.uniform(0.25, 0.6) * h,
                  rng.uniform(2, 8), int(rng.integers(3, 6)))]
        while stack:
            p, ang, length, width, depth = stack.pop()
            q = p + length * np.array([np.cos(ang), np.sin(ang)])
            cv2.line(mask, tuple(int(v) for v in p), tuple(int(v) for v in q), 1, max(1, int(round(width))))
            if depth > 1:
                for _ in range(int(rng.integers(2, 4))):
                    stack.append((q, ang + rng.uniform(-0.9, 0.9), length * rng.uniform(0.5, 0.85),
                                  width * rng.uniform(0.55, 0.8), depth - 1))
        return mask.astype(np.float32)

    def _thin_front(self, h: int, w: int) -> np.ndarray:
        if self.rng.random() < 0.65:
            return self._branches(h, w)
        mask = np.zeros((h, w), np.uint8)
        x0, y0 = self.rng.uniform(0, 0.6, 2) * (w, h)
        x1, y1 = x0 + self.rng.uniform(0.3, 0.8) * w, y0 + self.rng.uniform(0.4, 1.0) * h
        cv2.rectangle(mask, (int(x0), int(y0)), (int(x1), int(y1)), 1, -1)
        self._cut_holes(mask, fine=True)
        return mask.astype(np.float32)

    def _plane(self, near: float, mask: np.ndarray) -> tuple[float, float, float]:
        """Planar disparity, ``near`` at the centre of ``mask`` (H x W), slanted up to 0.3 px/px."""
        rng = self.rng
        b = rng.uniform(-0.3, 0.3) if rng.random() < 0.6 else 0.0
        c = rng.uniform(-0.3, 0.3) if rng.random() < 0.6 else 0.0
        ys, xs = np.nonzero(mask)
        cy, cx = (ys.mean(), xs.mean()) if len(xs) else (mask.shape[0] / 2, mask.shape[1] / 2)
        a = near - b * cx - c * cy
        return a, b, c

    def _in_range(self, plane: tuple[float, float, float], mask: np.ndarray, near: float) -> tuple[float, float, float]:
        """``plane``, or the fronto-parallel plane at ``near`` where the visible part of the layer
        (``mask``, H x W) would leave [0, max_disp - 1)."""
        h, w = mask.shape
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        a, b, c = plane
        inside = (a + b * xx + c * yy)[mask > 0]
        if inside.size and (inside.min() < 0 or inside.max() >= self.cfg.max_disp - 1):
            return near, 0.0, 0.0
        return plane

    # -- scenes -----------------------------------------------------------------------
    def _layered(self) -> list[Layer]:
        cfg, rng = self.cfg, self.rng
        h, w = cfg.height, cfg.width
        lw = w + cfg.max_disp
        hi = cfg.max_disp * rng.uniform(*cfg.near_range)
        lo = rng.uniform(0, hi * 0.5)
        objects = cfg.large_plain > 0 and rng.random() < cfg.large_plain  # large untextured objects
        n_layers = int(rng.integers(1, 4)) if objects else int(rng.integers(cfg.min_layers, cfg.max_layers + 1))
        levels = np.sort(rng.uniform(lo, hi, n_layers))
        layers = []
        for i, near in enumerate([lo, *levels]):
            mask = np.ones((h, lw), np.float32) if i == 0 else self._mask(h, lw, large=objects)
            plane = self._in_range(self._plane(near, mask[:, :w]), mask[:, :w], near)
            if objects:
                texture, gloss = self._untextured(h, lw), self._gloss(share=cfg.large_plain_glossy)
            else:
                texture, gloss = self._texture(h, lw), self._gloss()
            layers.append(Layer(texture, mask, plane, gloss))
        if n_layers and rng.random() < cfg.thin_front:  # thin structure in front, up to the full range
            near = cfg.max_disp * rng.uniform(max(0.4, cfg.near_range[0]), 0.97)
            mask = self._thin_front(h, lw)
            plane = self._in_range(self._plane(near, mask[:, :w]), mask[:, :w], near)
            layers.append(Layer(self._textured(h, lw), mask, plane))
        return layers

    def _driving(self) -> list[Layer]:
        """A road scene: sky, ground plane, side walls, poles and cars (all planes)."""
        cfg, rng = self.cfg, self.rng
        h, w = cfg.height, cfg.width
        lw = w + cfg.max_disp
        top = cfg.max_disp - 1.5
        horizon = rng.uniform(0.25, 0.5) * h
        d_bottom = min(top, cfg.max_disp * rng.uniform(0.15, 0.5))
        slope = d_bottom / (h - horizon)  # ground: d = slope * (y - horizon), px per row
        vanish_x = rng.uniform(0.25, 0.75) * w
        rows = np.arange(h, dtype=np.float32)[:, None]
        full = np.ones((h, lw), np.float32)
        layers = [Layer(self._shaded(h, lw), full, (rng.uniform(0, 1.0), 0.0, 0.0))]  # sky at infinity
        if rng.random() < 0.7:  # a far skyline (buildings, trees) just above the horizon
            skyline = np.zeros((h, lw), np.float32)
            heights = cv2.resize(rng.uniform(0.05, 0.3, (1, 12)).astype(np.float32), (lw, 1))[0] * h
            skyline[rows[:, 0][:, None] > horizon - heights[None, :]] = 1
            layers.append(Layer(self._textured(h, lw), skyline, (rng.uniform(1, 3), 0.0, 0.0)))
        ground = np.broadcast_to((rows > horizon).astype(np.float32), (h, lw)).copy()
        road = self._textured(h, lw) * rng.uniform(0.3, 0.7) if rng.random() < 0.5 else self._shaded(h, lw)
        for _ in range(int(rng.integers(0, 4))):  # lane markings converging to the vanishing point
            x_bottom = vanish_x + rng.uniform(-1.5, 1.5) * w
            cv2.line(road, (int(vanish_x), int(horizon)), (int(x_bottom), h), (230, 230, 230), int(rng.integers(2, 6)))
        layers.append(Layer(road, ground, (-slope * horizon, 0.0, slope), self._gloss()))
        for side in (-1, 1):  # walls receding to the vanishing point: d = a + b*x
            if rng.random() < 0.5:
                continue
            edge = 0.0 if side < 0 else float(w - 1)
            d_edge = min(top, cfg.max_disp * rng.uniform(0.3, 0.7))
            d_far = rng.uniform(1, 8)
            inner = vanish_x + side * rng.uniform(0.03, 0.2) * w
            b = (d_far - d_edge) / (inner - edge)
            wall = np.zeros((h, lw), np.uint8)
            height = rng.uniform(0.3, 1.0)
            pts = np.array([[edge, -h], [inner, horizon - height * 0.3 * h], [inner, horizon + 4],
                            [edge, horizon + d_edge / slope]], np.int32)
            cv2.fillPoly(wall, [pts], 1)
            if side > 0:
                wall[:, w:] = wall[:, w - 1: w]  # the wall goes on beyond the right border
            plane = self._in_range((d_edge - b * edge, b, 0.0), wall[:, :w].astype(np.float32), d_edge)
            layers.append(Layer(self._texture(h, lw), wall.astype(np.float32), plane))
        for _ in range(int(rng.integers(0, 6))):  # poles and cars standing on the ground
            foot = rng.uniform(horizon + 3, h * 1.05)
            d = slope * (foot - horizon)
            if d >= top:
                continue
            x = rng.uniform(0, w)
            obj = np.zeros((h, lw), np.uint8)
            if rng.random() < 0.5:  # pole: 0.05..0.2 m wide, a few m tall (scaled with disparity)
                width = max(1, int(d * rng.uniform(0.05, 0.2)))
                cv2.rectangle(obj, (int(x), int(foot - d * rng.uniform(4, 12))), (int(x) + width, int(foot)), 1, -1)
                plane = (d, 0.0, 0.0)
                texture = self._texture(h, lw)
            else:  # car: a box 1.5 m tall, 2..4.5 m wide, slanted away from the camera
                bw, bh = d * rng.uniform(2, 4.5), d * rng.uniform(1.3, 1.7)
                cv2.rectangle(obj, (int(x - bw / 2), int(foot - bh)), (int(x + bw / 2), int(foot)), 1, -1)
                b = rng.uniform(-0.15, 0.15)
                plane = self._in_range((d - b * x, b, 0.0), obj[:, :w].astype(np.float32), d)
                texture = self._texture(h, lw)
            layers.append(Layer(texture, obj.astype(np.float32), plane, self._gloss()))
        return layers

    def sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfg, rng = self.cfg, self.rng
        left, right, disp, _ = self.render(self.layers())
        if not cfg.augment:
            left, right = (np.clip(np.rint(v), 0, 255).astype(np.uint8) for v in (left, right))
            return left, right, disp
        left, right = self._photometric(left), self._photometric(right, partner=True)
        if rng.random() < 0.5:
            right = self._occlusion_patch(right)
        return left, right, disp

    def layers(self) -> list[Layer]:
        """The layers of one scene (no rendering)."""
        return self._driving() if self.rng.random() < self.cfg.driving else self._layered()

    def render(self, layers: list[Layer]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(left, right, left disparity, right disparity): float32 RGB views 0..255 (H, W, 3) and
        disparities (H, W) px, z-buffered on disparity (the nearest surface wins in each view)."""
        h, w = self.cfg.height, self.cfg.width
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        left = np.zeros((h, w, 3), np.float32)
        right = np.zeros((h, w, 3), np.float32)
        disp = np.full((h, w), -np.inf, np.float32)
        disp_right = np.full((h, w), -np.inf, np.float32)
        for layer in layers:
            a, b, c = layer.plane
            d_left = (a + b * xx + c * yy).astype(np.float32)
            map_x_right = ((xx + a + c * yy) / (1 - b)).astype(np.float32)  # left x seen at each right pixel
            d_right = (a + b * map_x_right + c * yy).astype(np.float32)
            m_l = (layer.mask[:, :w] > 0) & (d_left > disp)
            seen_right = cv2.remap(layer.mask, map_x_right, yy, cv2.INTER_NEAREST, borderValue=0) > 0
            m_r = seen_right & (d_right > disp_right)
            t_l = layer.texture[:, :w]
            t_r = cv2.remap(layer.texture, map_x_right, yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            if layer.gloss:
                t_l, t_r = self._highlight(layer, d_left, t_l, t_r)
            left[m_l], right[m_r] = t_l[m_l], t_r[m_r]
            disp[m_l], disp_right[m_r] = d_left[m_l], d_right[m_r]
        return left, right, disp, disp_right

    def _highlight(self, layer: Layer, d_left: np.ndarray, t_l: np.ndarray,
                   t_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A specular highlight (soft ellipse, saturating) at the disparity of what it mirrors
        (0.2..1.0 x the surface's at that point), so it lands on different surface points in
        the two views."""
        rng = self.rng
        h, w = d_left.shape
        ys, xs = np.nonzero(layer.mask[:, :w])
        if not len(xs):
            return t_l, t_r
        i = rng.integers(len(xs))
        hx, hy = float(xs[i]), float(ys[i])
        d_mirror = d_left[ys[i], xs[i]] * rng.uniform(0.2, 1.0)
        sx, sy = rng.uniform(3, 0.15 * w), rng.uniform(3, 0.15 * h)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)

        def blob(cx: float) -> np.ndarray:
            return (layer.gloss * np.exp(-0.5 * (((xx - cx) / sx) ** 2 + ((yy - hy) / sy) ** 2)))[..., None]

        return np.minimum(t_l + blob(hx), 255), np.minimum(t_r + blob(hx - d_mirror), 255)

    def _photometric(self, img: np.ndarray, partner: bool = False) -> np.ndarray:
        """Exposure, contrast, gamma, white balance, blur and sensor noise (read and shot noise).
        The right view (``partner``) takes the left's settings with an exposure and white-balance
        difference, and now and then entirely different ones; blur and noise are per view."""
        rng = self.rng
        if not partner or rng.random() < 0.2:
            self._photo_params = (rng.uniform(0.7, 1.3), rng.uniform(0.7, 1.3), rng.uniform(0.75, 1.35),
                                  rng.uniform(0.9, 1.1, 3))
        bright, contrast, gamma, colour = self._photo_params
        if partner and rng.random() < 0.5:
            bright, colour = bright * rng.uniform(0.85, 1.15), colour * rng.uniform(0.95, 1.05, 3)
        x = img / 255.0
        x = (x - x.mean()) * contrast + x.mean()
        x = np.clip(x * bright * colour, 0, 1) ** gamma
        if rng.random() < 0.3:
            k = int(rng.choice([3, 5, 7]))
            x = cv2.GaussianBlur(x.astype(np.float32), (k, k), 0)
        shot = rng.uniform(0, 0.03) if rng.random() < 0.5 else 0.0
        x = x + rng.normal(0, 1, x.shape) * (rng.uniform(0, 0.03) + shot * np.sqrt(np.clip(x, 0, 1)))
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
