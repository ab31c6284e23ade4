"""StereoMatcher: the one class that owns ONNX Runtime inference of an ICVP graph.

It owns the session and its providers, reads the graph's contract from its metadata,
normalises inputs (RGB order, grayscale, alpha, 16-bit), pads to the model's multiple and
crops back, optionally resizes (rescaling disparities), and runs the left-right check.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import read_image, to_rgb_float
from .metadata import ModelInfo

PROVIDER_ALIASES = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "trt": "TensorrtExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
    "coreml": "CoreMLExecutionProvider",
    "dml": "DmlExecutionProvider",
    "rocm": "ROCMExecutionProvider",
}


class ModelError(ValueError):
    """A file that is not an ONNX model, or not an ICVP graph; one-line message."""


class ProviderUnavailableError(RuntimeError):
    """A requested execution provider is not available (strict mode)."""


class InputError(ValueError):
    """Images that cannot be matched (size mismatch, bad shape); one-line message."""


AUTO_ORDER = ("CUDAExecutionProvider", "CPUExecutionProvider")


def session_options(threads: int | None = None):
    """ONNX Runtime session options used for ICVP graphs (also by icvp-bench).

    Memory-pattern planning is off: with dynamic shapes it doubled the CPU peak from the
    second run on (3.8 -> 7.8 GB for ``general`` at 576x960) and made runs no faster.
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.enable_mem_pattern = False
    if threads:
        options.intra_op_num_threads = threads
    options.log_severity_level = 3
    return options


def resolve_providers(requested: Sequence[str] | None, available: Sequence[str], strict: bool = False) -> list[str]:
    """Map short names ('cuda', 'cpu', ...) to ONNX Runtime names and keep the available
    ones, in order. A missing one warns loudly (or raises with ``strict``); CPU is the
    last resort when nothing requested is available. ``None``: CUDA if present, else CPU,
    silently."""
    if requested is None:
        return [p for p in AUTO_ORDER if p in available] or ["CPUExecutionProvider"]
    names = [PROVIDER_ALIASES.get(p.lower(), p) for p in requested]
    chosen = [n for n in names if n in available]
    missing = [n for n in names if n not in available]
    if missing:
        fallback = chosen or ["CPUExecutionProvider"]
        msg = (f"execution provider(s) {', '.join(missing)} not available in this onnxruntime "
               f"(available: {', '.join(available)}); running on {', '.join(fallback)}")
        if strict:
            raise ProviderUnavailableError(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
        chosen = fallback
    return chosen


@dataclass(frozen=True)
class Padding:
    """Right/bottom padding to a multiple: pixel coordinates (and so disparities) of the
    original image are unchanged, and unpadding is a plain crop."""

    height: int
    width: int
    multiple: int

    @property
    def padded(self) -> tuple[int, int]:
        m = self.multiple
        return -(-self.height // m) * m, -(-self.width // m) * m

    def pad(self, img: np.ndarray) -> np.ndarray:
        """(H, W, C) -> (H', W', C), edge-replicated."""
        ph, pw = self.padded
        return np.pad(img, ((0, ph - self.height), (0, pw - self.width), (0, 0)), mode="edge")

    def unpad(self, disp: np.ndarray) -> np.ndarray:
        return disp[..., : self.height, : self.width]


@dataclass
class Prediction:
    """``disparity``: (H, W) float32 px of the input images, ``inf`` where invalid.
    ``valid``: (H, W) bool (all True without the left-right check)."""

    disparity: np.ndarray
    valid: np.ndarray


class StereoMatcher:
    """Run an exported ICVP graph with ONNX Runtime.

    ``providers``: preference order, short names ('cuda', 'tensorrt', 'cpu') or ONNX Runtime
    names, e.g. ``("cuda", "cpu")``; a requested one that is missing warns, naming what runs
    instead. ``None`` (default): CUDA when available, else CPU, without warning.
    ``strict_providers``: raise instead of falling back. ``threads``: intra-op
    threads (None: ONNX Runtime's default, one per physical core).
    ``self.providers`` is what the session actually runs on.
    """

    def __init__(self, model_path: str | os.PathLike[str], providers: Sequence[str] | None = None, *,
                 strict_providers: bool = False, threads: int | None = None,
                 provider_options: dict[str, dict[str, str]] | None = None) -> None:
        import onnxruntime as ort

        self.model_path = Path(model_path)
        if not self.model_path.is_file():
            raise ModelError(f"model not found: {self.model_path}")
        chosen = resolve_providers(providers, ort.get_available_providers(), strict_providers)
        options = session_options(threads)
        provider_list = [(p, (provider_options or {}).get(p, {})) for p in chosen]
        try:
            self.session = ort.InferenceSession(str(self.model_path), options, providers=provider_list)
        except Exception as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelError(f"not a loadable ONNX model: {self.model_path} ({first[:200]})") from exc
        props = self.session.get_modelmeta().custom_metadata_map
        try:
            self.info = ModelInfo.from_props(props)
        except ValueError as exc:
            raise ModelError(f"{self.model_path}: {exc}") from None
        names = {i.name for i in self.session.get_inputs()}
        if names != {"left", "right"}:
            raise ModelError(f"{self.model_path}: not an ICVP graph (inputs {sorted(names)})")
        self.providers: list[str] = self.session.get_providers()

    @property
    def max_disp(self) -> int:
        return self.info.max_disp

    def _run(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(B, H', W', 3) padded float32 RGB -> (B, H', W') disparity."""
        feed = {"left": np.ascontiguousarray(left.transpose(0, 3, 1, 2)),
                "right": np.ascontiguousarray(right.transpose(0, 3, 1, 2))}
        return self.session.run(["disparity"], feed)[0][:, 0]

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity (H, W) float32 in pixels of the input images.

        left, right: (H, W, 3) **RGB** (or grey, RGBA), uint8, uint16 or float 0..255, same
        size. Use ``predict_files`` for image files (it handles OpenCV's BGR order).
        """
        return self.match(left, right).disparity

    def predict_files(self, left: str | os.PathLike[str], right: str | os.PathLike[str], **kwargs) -> Prediction:
        """Read two image files (BGR on disk via OpenCV -> RGB) and ``match`` them."""
        return self.match(read_image(left), read_image(right), **kwargs)

    def match(self, left: np.ndarray, right: np.ndarray, *, scale: float | None = None,
              size: tuple[int, int] | None = None, lr_check: float | None = None) -> Prediction:
        """Full pipeline. ``scale`` or ``size=(H, W)`` resize the pair before matching (for
        disparities beyond ``max_disp``); the result comes back at the input resolution with
        values multiplied by the width ratio. ``lr_check``: max left-right disagreement in
        px; pixels beyond it (or matched outside the right image) become invalid."""
        left, right = to_rgb_float(left), to_rgb_float(right)
        if left.shape != right.shape:
            raise InputError(f"left and right differ in size: {left.shape[1]}x{left.shape[0]} "
                             f"vs {right.shape[1]}x{right.shape[0]}")
        h, w = left.shape[:2]
        target = self._target_size(h, w, scale, size)
        if target != (h, w):
            left, right = _resize(left, target), _resize(right, target)
        pad = Padding(*target, self.info.pad_multiple)
        if lr_check is None:
            disp = pad.unpad(self._run(pad.pad(left)[None], pad.pad(right)[None]))[0]
            valid = np.ones(disp.shape, bool)
        else:
            # Right-view disparity from the mirrored, swapped pair, in the same batch.
            batch_left = np.stack([pad.pad(left), pad.pad(right[:, ::-1])])
            batch_right = np.stack([pad.pad(right), pad.pad(left[:, ::-1])])
            out = pad.unpad(self._run(batch_left, batch_right))
            disp, disp_right = out[0], out[1][:, ::-1]
            valid = left_right_consistent(disp, disp_right, lr_check)
        if target != (h, w):
            ratio = w / target[1]
            disp = _resize(disp, (h, w)) * ratio
            valid = _resize(valid.astype(np.float32), (h, w)) > 0.5
        disp = disp.astype(np.float32)
        disp[~valid] = np.inf
        return Prediction(disp, valid)

    @staticmethod
    def _target_size(h: int, w: int, scale: float | None, size: tuple[int, int] | None) -> tuple[int, int]:
        if scale is not None and size is not None:
            raise InputError("give either scale or size, not both")
        if size is not None:
            if size[0] <= 0 or size[1] <= 0:
                raise InputError(f"size must be positive, got {size}")
            return int(size[0]), int(size[1])
        if scale is not None:
            if not 0 < scale <= 8:
                raise InputError(f"scale must be in (0, 8], got {scale}")
            return max(1, round(h * scale)), max(1, round(w * scale))
        return h, w


def _resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    h, w = size
    shrink = h < img.shape[0] or w < img.shape[1]
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def left_right_consistent(disp_left: np.ndarray, disp_right: np.ndarray, threshold: float) -> np.ndarray:
    """Valid where the right view's disparity at x - d_left(x) agrees within ``threshold`` px.

    disp_left, disp_right: (H, W) in px, left matches right at x - d. Pixels whose match
    falls outside the right image are invalid.
    """
    h, w = disp_left.shape
    xs = np.arange(w, dtype=np.float32)[None, :] - disp_left
    inside = xs >= 0
    xi = np.clip(np.round(xs).astype(np.int64), 0, w - 1)
    rows = np.arange(h)[:, None]
    return inside & (np.abs(disp_left - disp_right[rows, xi]) <= threshold)
