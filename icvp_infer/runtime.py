"""StereoMatcher: the one class that owns inference of an exported ICVP graph.

It owns the engine (OpenVINO or ONNX Runtime, see ``backends``) and its providers, reads the
graph's contract from its metadata, normalises inputs (RGB order, grayscale, alpha, 16-bit),
pads to the model's multiple and crops back, optionally resizes (rescaling disparities), and
runs the left-right check and the confidence threshold.
"""

from __future__ import annotations

import math
import numbers
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .backends import OPENVINO, open_engine, resolve_backend
from .errors import (
    InputError,
    MemoryLimitError,
    ModelError,
    PairWarning,
    ProviderUnavailableError,
    UsageError,
    one_line,
)
from .io import decode_image, rgb_layout
from .limits import available_mb, usable_cpus
from .memory import AUTO_PROBE_MB, MemoryRule, rule_for, with_confidence
from .metadata import CONFIDENCE, DISPARITY, ModelInfo
from .models import resolve_model
from .views import same_colour_kind, to_float_pair, views_look_swapped, views_look_unrectified

__all__ = ["AUTO", "SCALE_RANGE", "InputError", "ModelError", "Padding", "Prediction", "ProviderUnavailableError",
           "StereoMatcher", "check_match_options", "left_right_consistent"]

#: Resize factors ``match`` accepts (and so the CLIs' ``--scale``).
SCALE_RANGE = (0.05, 8.0)
#: ``match(scale=AUTO)``: the pair is first matched at the smallest of ``AUTO_SCALES`` (a
#: quarter of its size, where the model reaches 4x its max disparity, for 1/16 of the pixels),
#: and then at the largest of them where the ``AUTO_PERCENTILE`` th percentile of that probe's
#: disparities is within ``AUTO_FIT`` of the max disparity. Chosen on generated scenes, before any
#: real pair (benchmarks/README.md, "Disparities beyond the model's reach").
AUTO = "auto"
AUTO_SCALES = (1.0, 0.75, 0.5, 0.375, 0.25)
AUTO_PERCENTILE = 99.0
AUTO_FIT = 0.8
#: The reach check of ``match`` without ``scale`` or ``size``: a pair whose disparity reaches
#: this share of the max disparity somewhere is matched at a quarter of its size too, and where
#: ``scale="auto"`` would match it smaller, a warning says so. On the 84 generated scenes of the
#: auto rule it warned for 19 of the 24 with disparities beyond the max and 4 of the 60 without
#: (auto matched those 4 smaller, and better).
REACH_CHECK_SHARE = 0.9
#: The reach check probes the first pair that reaches ``REACH_CHECK_SHARE``, then one in this many
#: such pairs, until it has warned once (``CheckSchedule``): a stream whose scene comes nearer later
#: is still warned of, and one that reaches the share on every pair and fits pays about 1.3 % more
#: time (a probe is 0.74 s at 540x960, its compiled model imported anew, against 1.9 s a pair;
#: bf16, Zen 5).
REACH_CHECK_EVERY = 30
#: The swap and row checks look at each pair until one gives them a verdict, then at one pair in
#: this many, until they have warned (``CheckSchedule``): a rig knocked during a stream, or a batch
#: of folders from several rigs, is still looked at, for about 0.01 % more time on a CPU (11-200 ms
#: every 100 pairs of 1-7 s each).
VIEW_CHECK_EVERY = 100
#: Looks in a row without a verdict (a textureless stream, or a lens's raw views, whose row offsets
#: no plane fits) after which a check looks at one pair in its ``every`` too, so that such a stream
#: does not pay the check on every pair.
CHECK_PATIENCE = 10


@dataclass
class CheckSchedule:
    """Which pairs one of ``match``'s checks looks at: each until one gives a verdict (or
    ``CHECK_PATIENCE`` in a row give none), then one in ``every`` (so that a stream whose scene or
    rig changes later is still looked at), until the check has warned once."""

    every: int
    skips: int = 0  # pairs to let by before the next look
    done: bool = False  # looks at no more pairs: it has warned (or the matcher's checks are off)
    misses: int = 0  # looks in a row without a verdict

    def due(self) -> bool:
        """Whether the check looks at this pair (asked once for each pair it could look at)."""
        if self.done:
            return False
        if self.skips:
            self.skips -= 1
            return False
        return True

    def verdict(self, warned: bool) -> None:
        """The check gave a verdict on the pair it looked at, with a warning or without."""
        self.skips, self.done, self.misses = self.every - 1, warned, 0

    def no_verdict(self) -> None:
        """The pair it looked at gave none: the next pair is looked at, unless ``CHECK_PATIENCE``
        looks in a row gave none (then one in ``every``, until a verdict)."""
        self.misses += 1
        if self.misses >= CHECK_PATIENCE:
            self.skips = self.every - 1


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
    ``valid``: (H, W) bool (all True without the left-right check or a confidence threshold).
    ``confidence``: (H, W) float32 in (0, 1], the probability within the regression window of
    the argmax (``GraphOptions.confidence``), also where invalid; None where the graph has no
    confidence output."""

    disparity: np.ndarray
    valid: np.ndarray
    confidence: np.ndarray | None = None
    #: Width the network matched at over the input's (1: as given; what ``scale="auto"`` chose).
    scale: float = 1.0


class Probe(NamedTuple):
    """``scale="auto"``'s probe of a pair: its (H', W', 3) float32 views as matched (left, right)
    and ``_matched``'s outputs at the input's (H, W) (disparity px, valid, confidence or None)."""

    views: tuple[np.ndarray, np.ndarray]
    outputs: tuple[np.ndarray, np.ndarray, np.ndarray | None]


class StereoMatcher:
    """Run an exported ICVP graph with OpenVINO or ONNX Runtime.

    ``model_path``: an ICVP ``.onnx`` graph; None: ``$ICVP_MODEL``, else the bundled default
    model (as ``icvp-infer`` without ``--model``).

    ``providers``: preference order of short names ('openvino', 'cuda', 'tensorrt', 'cpu') or
    ONNX Runtime provider names, e.g. ``("cuda", "cpu")``; 'openvino' is the OpenVINO runtime,
    'cpu' ONNX Runtime's CPU provider. A requested one that is missing warns, naming what runs
    instead. ``None`` (default): CUDA when ONNX Runtime has it, else OpenVINO (the fastest CPU
    path) when installed, else ONNX Runtime CPU, without warning. ``strict_providers``: raise
    instead of falling back. ``precision`` (OpenVINO): ``auto`` (bf16 where the CPU computes it
    natively, else int8 where the graph is calibrated for it, else f32), ``f32`` (the exported
    graph exactly), ``bf16`` or ``int8`` (f32 with the 3D network's top level in int8, for
    calibrated graphs: ``icvp_infer.int8``). ``threads``: intra-op threads (None: one per
    physical core). ``self.providers`` and ``self.precision`` are what actually runs.

    ``max_memory``: before a pair runs, its peak memory is estimated from the graph's measured
    rule (``icvp_infer.memory``, CPU engines). ``None``: a pair that does not fit the memory
    this process may use (RAM, cgroup, ``ulimit -v``) raises ``MemoryLimitError`` naming the
    estimate and a scale that fits; ``"auto"``: such a pair is downscaled to fit, with a
    warning; a number: the same within that many MB.

    ``confidence``: also compute the graph's confidence output (``Prediction.confidence``,
    ``match(min_confidence=)``); UsageError where the graph has none. Off, OpenVINO leaves it
    out of the compiled graph, which saves it an exponential of every disparity plane (1-2 %
    of the time) and some memory (67 MB at 576x960).

    ``checks``: ``match``'s looks at pairs for views given the wrong way round, rows that
    disagree and disparities beyond the max, each with a warning (``match``). Off, no pair is
    looked at: for a real-time stream whose latency must not jump (the row check takes 25-200 ms
    of CPU on a pair it looks at, the reach check a second network pass at a quarter of the size).
    """

    def __init__(self, model_path: str | os.PathLike[str] | None = None,
                 providers: str | Sequence[str] | None = None, *, strict_providers: bool = False,
                 threads: int | None = None, precision: str = "auto", max_memory: float | str | None = None,
                 confidence: bool = False, checks: bool = True) -> None:
        if not (max_memory is None or max_memory == "auto" or (isinstance(max_memory, (int, float))
                                                                 and max_memory > 0)):
            raise ValueError(f"max_memory must be None, 'auto' or a positive number of MB, got {max_memory!r}")
        if threads is not None and not (isinstance(threads, (int, np.integer)) and threads >= 1):
            raise ValueError(f"threads must be None (one per core) or at least 1, got {threads!r}")
        if threads is not None and threads > usable_cpus():
            warnings.warn(f"{threads} threads are more than the {usable_cpus()} CPUs this process may use; "
                          f"using {usable_cpus()}", RuntimeWarning, stacklevel=2)
            threads = usable_cpus()  # ONNX Runtime would start them all (10000 threads spun for minutes)
        self.model_path = resolve_model(model_path)[0]
        choice = resolve_backend(providers, strict_providers)
        self._engine = open_engine(self.model_path, choice, precision, threads,
                                   outputs=(DISPARITY, CONFIDENCE) if confidence else (DISPARITY,))
        try:
            self.info = ModelInfo.from_props(self._engine.props)
        except ValueError as exc:
            raise ModelError(f"{self.model_path}: {exc}") from None
        problem = _graph_problem(self._engine.inputs, self._engine.outputs)
        if problem:
            raise ModelError(f"{self.model_path}: not an ICVP graph: {problem}")
        if confidence and CONFIDENCE not in self._engine.outputs:
            raise UsageError(f"{self.model_path.name} has no confidence output (export one with icvp-export "
                             "--confidence)")
        self.confidence: bool = confidence
        self.engine: str = self._engine.engine
        self.providers: list[str] = list(self._engine.providers)
        self.max_memory = max_memory
        if self.on_cpu and self.info.precision == "fp16":
            warnings.warn(f"{self.model_path.name} is a half-precision graph, which is for GPUs: on a CPU it runs no "
                          "faster than its float32 export (ONNX Runtime: slower, with more memory)",
                          RuntimeWarning, stacklevel=2)
        self.memory_rule = self.memory_rule_on()
        # when match's checks look at a pair: views swapped, rows that disagree, disparities beyond the max
        self._swap_check = CheckSchedule(VIEW_CHECK_EVERY, done=not checks)
        self._rows_check = CheckSchedule(VIEW_CHECK_EVERY, done=not checks)
        self._reach_check = CheckSchedule(REACH_CHECK_EVERY, done=not checks)

    @property
    def precision(self) -> str:
        """What runs: ``fp32``/``fp16`` (ONNX Runtime, the graph's own), ``f32`` or ``bf16``
        (OpenVINO; read back from the compiled model once a pair has run), or ``int8`` (OpenVINO
        f32 with the 3D network's top level in int8, ``icvp_infer.int8``)."""
        return self._engine.precision

    @property
    def on_cpu(self) -> bool:
        """OpenVINO, or ONNX Runtime with its CPU provider first."""
        return self.engine == "openvino" or self.providers[0] == "CPUExecutionProvider"

    def describe(self) -> str:
        """One line: engine, providers and precision, e.g. ``openvino (OpenVINO CPU), bf16``."""
        return f"{self.engine} ({', '.join(self.providers)}), {self.precision}"

    @property
    def max_disp(self) -> int:
        return self.info.max_disp

    @property
    def min_size(self) -> int:
        """Smallest H and W (px) matched: one cell of the coarsest level. Smaller pairs would be
        mostly padding, so ``match`` refuses them."""
        return self.info.pad_multiple

    def check_size(self, height: int, width: int, what: str = "") -> None:
        """InputError when an (H, W) pair as matched is below ``min_size`` on a side; ``what``
        names it in the message (default: ``a WxH pair``)."""
        if min(height, width) < self.min_size:
            raise InputError(f"{what or f'a {width}x{height} pair'} is smaller than {self.min_size}x{self.min_size} "
                             "px, the smallest size the model matches")

    def check_confidence(self, what: str = "min_confidence") -> None:
        """UsageError unless this matcher computes the confidence, naming ``what`` needs it."""
        if not self.confidence:
            raise UsageError(f"{what} needs the confidence: StereoMatcher(..., confidence=True)")

    def _run(self, left: np.ndarray, right: np.ndarray, probe: bool = False) -> dict[str, np.ndarray]:
        """(B, H', W', 3) padded float32 RGB -> {output: (B, H', W')}: ``disparity``, and
        ``confidence`` where asked for (``confidence=True``). ``probe``: ``scale="auto"``'s."""
        try:
            out = self._engine.run(np.ascontiguousarray(left.transpose(0, 3, 1, 2)),
                                   np.ascontiguousarray(right.transpose(0, 3, 1, 2)), probe)
        except Exception as exc:  # engines raise their own types; allocation failures become MemoryError
            message = one_line(exc)
            if isinstance(exc, MemoryError) or "alloc" in message.lower():
                raise MemoryError(f"out of memory at {left.shape[2]}x{left.shape[1]} ({self.engine}: "
                                  f"{message[:160]}); try a smaller --scale") from None
            raise RuntimeError(f"{self.engine} failed: {message[:200]}") from None
        return {name: values[:, 0] for name, values in out.items()}

    def memory_rule_on(self, key: str | None = None) -> MemoryRule | None:
        """This graph's memory rule, with the confidence's term where this matcher computes it:
        on this CPU's engine, or with ``key`` on another machine's CPU engine of that rules' key
        (``memory.engine_key`` there: ``memory.CPU_ENGINE_KEYS``). None where nothing was
        measured, and with ``key`` None on GPU providers."""
        if key is None:
            if not self.on_cpu:
                return None
            engine, precision = self.engine, self.precision
        else:  # the key names the engine's rules; the graph's own precision scales ONNX Runtime's fp16 rule
            engine, precision = ("onnxruntime" if key == "onnxruntime" else "openvino"), self.info.precision
        rule = rule_for(self.info.variant, engine, precision, key=key)
        return with_confidence(rule, engine) if rule is not None and self.confidence else rule

    def estimate_memory_mb(self, height: int, width: int, batch: int = 1, key: str | None = None) -> float | None:
        """Estimated peak MB of matching an (H, W) pair (padded here), on this machine or with
        ``key`` on another's CPU engine (``memory_rule_on``); None without a rule (GPU)."""
        rule = self.memory_rule if key is None else self.memory_rule_on(key)
        if rule is None:
            return None
        return rule.estimate_mb(*Padding(height, width, self.info.pad_multiple).padded, self.max_disp, batch)

    def pair_memory_mb(self, height: int, width: int, *, scale: float | str | None = None,
                       size: tuple[int, int] | None = None, lr_check: float | None = None,
                       key: str | None = None) -> float | None:
        """Estimated peak MB of ``match`` on an (H, W) pair with these options (before any
        downscaling by ``max_memory``), here or with ``key`` on another machine's CPU engine
        (``memory_rule_on``); None without a rule (GPU providers)."""
        target = self._target_size(height, width, scale, size)
        need = self.estimate_memory_mb(*target, 2 if lr_check is not None else 1, key=key)
        return need + self._probe_held_mb(height, width, key) if need is not None and scale == AUTO else need

    def _probe_held_mb(self, height: int, width: int, key: str | None = None) -> float:
        """MB that ``scale="auto"``'s probe of an (H, W) pair holds while the pair is matched
        (``memory.AUTO_PROBE_MB``), here or with ``key`` on another machine's CPU engine."""
        engine = self.engine if key is None else ("onnxruntime" if key == "onnxruntime" else OPENVINO)
        size = self._probe_size(height, width)
        if engine not in AUTO_PROBE_MB or size is None:
            return 0.0
        probe = self.estimate_memory_mb(*size, key=key)
        if probe is None:
            return 0.0
        return probe - (self.memory_rule if key is None else self.memory_rule_on(key)).base_mb + AUTO_PROBE_MB[engine]

    def memory_budget_mb(self) -> float | None:
        """MB a match may take: ``max_memory`` where it is a number, else what is available now
        (``limits.available_mb``; None where that cannot be read)."""
        return self.max_memory if isinstance(self.max_memory, (int, float)) else available_mb()

    def _fit_memory(self, h: int, w: int, target: tuple[int, int], batch: int,
                    held_mb: float = 0.0) -> tuple[int, int]:
        """``target`` if its estimated peak fits the budget, else a smaller size that does
        (``max_memory`` given) or ``MemoryLimitError`` with the scale to use. ``held_mb``: held
        beside the match (``scale="auto"``'s probe), counted in its need."""
        def estimate(size: tuple[int, int]) -> float | None:
            need = self.estimate_memory_mb(*size, batch)
            return need + held_mb if need is not None else None

        need = estimate(target)
        auto = self.max_memory is not None
        budget = self.memory_budget_mb()
        if need is None or budget is None or need <= budget:
            return target
        fixed = self.memory_rule.base_mb + held_mb
        ratio = math.sqrt(max(budget - fixed, 0.0) / max(need - fixed, 1e-9))
        fitted = None
        while fitted is None:
            candidate = int(target[0] * ratio), int(target[1] * ratio)
            if min(candidate) < self.min_size:
                break
            if estimate(candidate) <= budget:
                fitted = candidate
            ratio *= 0.95
        where = f"{budget:.0f} MB " + ("allowed" if isinstance(self.max_memory, (int, float)) else "available")
        resized = f" resized to {target[1]}x{target[0]}" if target != (h, w) else ""
        check = ", left-right check" if batch > 1 else ""
        message = (f"a {w}x{h} pair{resized} needs about {need:.0f} MB (max disparity {self.max_disp}{check}); "
                   f"{where}")
        if fitted is None:
            raise MemoryLimitError(message + f": too little even at {self.min_size}x{self.min_size}, the smallest "
                                   "size the model matches")
        scale = fitted[1] / w
        if not auto:
            suggested = math.floor(scale * 100) / 100
            use = (f"--scale {suggested:.2f}" if suggested >= SCALE_RANGE[0]
                   else f"--size {fitted[0]}x{fitted[1]}")
            raise MemoryLimitError(message + f"; use {use} or less, or --max-memory auto")
        warnings.warn(message + f": matching at {fitted[1]}x{fitted[0]} (scale {scale:.2f})", PairWarning,
                      stacklevel=3)
        return fitted

    def warm_up(self, height: int, width: int, *, scale: float | str | None = None, size: tuple[int, int] | None = None,
                lr_check: float | None = None) -> float:
        """Match one blank (H, W) pair with these ``match`` options, so that the first real pair
        of that size runs at full speed (a camera's first frame): OpenVINO compiles the graph
        for each input shape and ONNX Runtime allocates on its first run, seconds either way.
        The same checks as ``match`` (size, memory) apply. With ``scale="auto"`` it compiles the
        probe and the match as given (a blank pair's probe says nothing of the scale real pairs
        will take). Returns the seconds it took."""
        if not all(isinstance(n, numbers.Integral) and n > 0 for n in (height, width)):
            raise InputError(f"warm_up needs a positive height and width in px, got {height!r}x{width!r}")
        check_match_options(scale, size, lr_check)
        h, w = int(height), int(width)
        blank = np.zeros((h, w, 3), np.uint8)
        start = time.perf_counter()
        # scale 1 is the size as given without match's reach check: a blank pair says nothing of it
        as_given = 1.0 if size is None else None
        self.match(blank, blank, scale=as_given if scale in (None, AUTO) else scale, size=size, lr_check=lr_check)
        if scale == AUTO and (probe_size := self._probe_size(h, w)) is not None:  # kept as an auto match keeps it
            small = np.zeros((*probe_size, 3), np.float32)
            self._matched(small, small, (h, w), None, probe=True)
        return time.perf_counter() - start

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity (H, W) float32 in pixels of the input images.

        left, right: (H, W, 3) **RGB** (or grey, RGBA), uint8, uint16 or float 0..255, same
        size. Use ``match_files`` for image files (it handles OpenCV's BGR order).
        """
        return self.match(left, right).disparity

    def match_files(self, left: str | os.PathLike[str], right: str | os.PathLike[str], *,
                    scale: float | str | None = None, size: tuple[int, int] | None = None,
                    lr_check: float | None = None, min_confidence: float | None = None) -> Prediction:
        """Read two image files (BGR on disk via OpenCV -> RGB) and ``match`` them."""
        return self.match(decode_image(left), decode_image(right), scale=scale, size=size, lr_check=lr_check,
                          min_confidence=min_confidence)

    def match(self, left: np.ndarray, right: np.ndarray, *, scale: float | str | None = None,
              size: tuple[int, int] | None = None, lr_check: float | None = None,
              min_confidence: float | None = None) -> Prediction:
        """Full pipeline. ``scale`` or ``size=(H, W)`` resize the pair before matching (for
        disparities beyond ``max_disp``); the result comes back at the input resolution with
        values multiplied by the width ratio. ``scale="auto"`` picks the scale from the pair matched
        at a quarter of its size first (``AUTO``; 5-7 % more time where the pair fits, which is
        then matched as given; ``Prediction.scale`` says which). ``lr_check``: max left-right
        disagreement in px; pixels beyond it (or matched outside the right image) become invalid.
        ``min_confidence`` (0..1, a graph with the confidence output): pixels whose confidence
        is below it become invalid. A pair smaller than ``min_size`` on a side, as matched,
        raises InputError. These checks, and the memory check, come before the images are
        converted to float32. A 10-, 12- or 14-bit camera's 16-bit views are scaled by their bit
        depth (``views.to_float_pair``); a grey view beside a colour one is matched with both in
        grey (``views.same_colour_kind``). Pairs are also checked for views given the wrong way
        round (``views.views_look_swapped``, 11-24 ms) and for rows that disagree
        (``views.views_look_unrectified``, 25-200 ms): each pair until one gives the check a
        verdict, then one in ``VIEW_CHECK_EVERY``, until it has warned once (as matched: a pair
        that ``scale="auto"`` keeps at its probe's size at that size). Without ``scale`` or
        ``size``, a pair whose disparity reaches ``REACH_CHECK_SHARE`` of the max (the first, then
        one in ``REACH_CHECK_EVERY``, until it has warned) is matched at a quarter of its size
        too, and a warning says so where ``scale="auto"`` would match it smaller."""
        check_match_options(scale, size, lr_check, min_confidence)
        if min_confidence is not None:
            self.check_confidence("min_confidence")
        left, right = rgb_layout(left), rgb_layout(right)  # their own type until the size checks pass
        check_same_size(left, right)
        h, w = left.shape[:2]
        batch = 2 if lr_check is not None else 1
        probe_size = self._probe_size(h, w) if scale == AUTO else None
        target = probe_size or self._target_size(h, w, scale, size)
        resized = f" resized to {target[1]}x{target[0]}" if target != (h, w) else ""
        self.check_size(*target, f"a {w}x{h} pair{resized}")
        target = self._fit_memory(h, w, target, 1 if probe_size else batch)
        left, right = same_colour_kind(*to_float_pair(left, right))
        probe = None  # scale="auto": the pair matched at probe_size, kept where that is the size chosen
        if scale != AUTO:
            self._engine.release_probe()  # held only while auto matches count it
        else:
            chosen = 1.0
            if probe_size is not None:
                probe = self._probe(left, right, target)
                chosen = self.fitting_scale(probe.outputs[0])
            chosen_size = self._target_size(h, w, chosen, None)
            if chosen_size != probe_size or lr_check is not None:
                held = self._probe_held_mb(h, w) if probe is not None else 0.0
                target = self._fit_memory(h, w, chosen_size, batch, held)
                probe = None
        if probe is None:
            matched = (left, right) if target == (h, w) else (_resize(left, target), _resize(right, target))
            self._check_views(*matched)
            disp, valid, confidence = self._matched(*matched, (h, w), lr_check)
            del matched
        else:
            self._check_views(*probe.views)
            disp, valid, confidence = probe.outputs
        if scale is None and size is None:
            self._check_reach(left, right, disp, target, batch)
        if min_confidence is not None:
            valid &= confidence >= min_confidence
        disp[~valid] = np.inf
        return Prediction(disp, valid, confidence, target[1] / w)

    def fitting_scale(self, probe: np.ndarray) -> float:
        """The largest of ``AUTO_SCALES`` at which a pair whose disparity at a smaller size,
        ``probe`` ((H, W) px of the input), has its ``probe_reach`` within ``AUTO_FIT`` x
        ``max_disp``; the smallest where none does."""
        reach = probe_reach(probe)
        return next((s for s in AUTO_SCALES if s * reach <= AUTO_FIT * self.max_disp), AUTO_SCALES[-1])

    def _probe_size(self, h: int, w: int) -> tuple[int, int] | None:
        """(H, W) of ``scale="auto"``'s probe of an (H, W) pair: at the smallest of ``AUTO_SCALES``
        that keeps it ``min_size``; None where only 1 does."""
        sizes = [self._target_size(h, w, s, None) for s in reversed(AUTO_SCALES[1:])]
        return next((size for size in sizes if min(size) >= self.min_size), None)

    def _probe(self, left: np.ndarray, right: np.ndarray, size: tuple[int, int]) -> Probe:
        """``scale="auto"``'s probe of the (H, W, 3) float32 views: matched at ``size`` (H', W')
        (``_matched``, in the probe's slot)."""
        views = _resize(left, size), _resize(right, size)
        return Probe(views, self._matched(*views, left.shape[:2], None, probe=True))

    def _check_views(self, left: np.ndarray, right: np.ndarray) -> None:
        """The swap and row checks, on one pair's (H', W', 3) float32 views as matched (once for
        each pair a match gives the network, a probe kept as the match included), where their
        ``CheckSchedule`` s give them this pair."""
        if self._swap_check.due():
            self._check_not_swapped(left, right)
        if self._rows_check.due():
            self._check_rectified(left, right)

    def _matched(self, left: np.ndarray, right: np.ndarray, input_size: tuple[int, int], lr_check: float | None,
                 probe: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(H', W', 3) float32 views, as matched -> disparity (H, W) float32 px of the input of
        ``input_size`` (H, W), valid (H, W) bool (the left-right check's), confidence (H, W)
        float32 or None, all at the input's size. ``probe``: ``scale="auto"``'s (``_run``)."""
        target, (h, w) = left.shape[:2], input_size
        pad = Padding(*target, self.info.pad_multiple)
        if lr_check is None:
            ran = self._run(pad.pad(left)[None], pad.pad(right)[None], probe)
            out = {name: pad.unpad(v) for name, v in ran.items()}
            disp = out[DISPARITY][0]
            valid = np.ones(disp.shape, bool)
        else:
            # Right-view disparity from the mirrored, swapped pair, in the same batch.
            batch_left = np.stack([pad.pad(left), pad.pad(right[:, ::-1])])
            batch_right = np.stack([pad.pad(right), pad.pad(left[:, ::-1])])
            out = {name: pad.unpad(v) for name, v in self._run(batch_left, batch_right).items()}
            disp, disp_right = out[DISPARITY][0], out[DISPARITY][1][:, ::-1]
            valid = left_right_consistent(disp, disp_right, lr_check)
        confidence = out[CONFIDENCE][0] if CONFIDENCE in out else None
        if target != (h, w):
            ratio = w / target[1]
            disp = _resize(disp, (h, w)) * ratio
            valid = _resize(valid.astype(np.float32), (h, w)) > 0.5
            confidence = _resize(confidence, (h, w)) if confidence is not None else None
        if confidence is not None:
            confidence = np.clip(confidence, 0.0, 1.0).astype(np.float32)  # resizing and float rounding stay inside
        return disp.astype(np.float32), valid, confidence

    def _check_reach(self, left: np.ndarray, right: np.ndarray, disp: np.ndarray, target: tuple[int, int],
                     batch: int) -> None:
        """Warn once where a pair matched without a scale, ``disp`` (H, W) px, reaches
        ``REACH_CHECK_SHARE`` of the max disparity and ``scale="auto"`` would match it smaller
        (its probe, run here for the pairs ``CheckSchedule`` gives it, where the memory allows it
        beside the match at ``target`` with ``batch`` pairs)."""
        h, w = disp.shape
        if not np.any(disp >= REACH_CHECK_SHARE * self.max_disp) or not self._reach_check.due():
            return
        size = self._probe_size(h, w)
        need, budget = self.estimate_memory_mb(*target, batch), self.memory_budget_mb()
        if size is None or (need is not None and budget is not None and need + self._probe_held_mb(h, w) > budget):
            self._reach_check.verdict(False)  # none here: the next look is a schedule's step away
            return
        probe = self._probe(left, right, size).outputs[0]
        chosen = self.fitting_scale(probe)
        self._engine.release_probe()
        self._reach_check.verdict(chosen < 1)
        if chosen < 1:
            warnings.warn(f"this pair's disparities look beyond what the model matches well at its size (max "
                          f"disparity {self.max_disp} px; matched at {size[1] / w:.3g} of the size, "
                          f"{100 - AUTO_PERCENTILE:g} % of them are above {probe_reach(probe):.0f} px): --scale "
                          f"auto would match it at {chosen:g}",
                          PairWarning, stacklevel=3)

    def _check_not_swapped(self, left: np.ndarray, right: np.ndarray) -> None:
        """Warn once where the views, as matched, look given right view first."""
        swapped = views_look_swapped(left, right, self.max_disp)
        if swapped is None:
            self._swap_check.no_verdict()
            return
        self._swap_check.verdict(swapped)
        if swapped:
            warnings.warn("the views look swapped: most of the pair matches at negative disparities, which a "
                          "rectified left-right pair never has; give the left camera's image as the left view",
                          PairWarning, stacklevel=4)

    def _check_rectified(self, left: np.ndarray, right: np.ndarray) -> None:
        """Warn once where the views' rows, as matched, look to disagree (not rectified)."""
        verdict = views_look_unrectified(left, right)
        if verdict is None:
            self._rows_check.no_verdict()
            return
        unrectified, offset = verdict
        self._rows_check.verdict(unrectified)
        if unrectified:
            warnings.warn(f"the views' rows look {offset:.1f} px apart (features matched between them, the median over "
                          "the image): the model matches along rows, and a pair whose rows disagree by more than about "
                          "1 px is matched worse; rectify the views (icvp-infer --rectify with the rig's calibration) "
                          "or, where they are rectified, calibrate the rig anew", PairWarning, stacklevel=4)

    @staticmethod
    def _target_size(h: int, w: int, scale: float | str | None, size: tuple[int, int] | None) -> tuple[int, int]:
        """The (H, W) an (H, W) pair is matched at; ``scale="auto"``: the largest it may be."""
        if scale == AUTO:
            return h, w
        if size is not None:
            return int(size[0]), int(size[1])
        if scale is not None:
            return max(1, round(h * scale)), max(1, round(w * scale))
        return h, w


def check_same_size(left: np.ndarray, right: np.ndarray) -> None:
    """InputError unless the (H, W[, C]) views have one height and width."""
    if left.shape[:2] != right.shape[:2]:
        raise InputError(f"left and right differ in size: {left.shape[1]}x{left.shape[0]} "
                         f"vs {right.shape[1]}x{right.shape[0]}")


def probe_reach(probe: np.ndarray) -> float:
    """The ``AUTO_PERCENTILE`` th percentile of a probe's finite disparities ((H, W) px of the
    input), 0 where none is finite: how far ``scale="auto"`` takes the pair to reach."""
    finite = probe[np.isfinite(probe)]
    return float(np.percentile(finite, AUTO_PERCENTILE)) if finite.size else 0.0


def check_match_options(scale: float | str | None = None, size: tuple[int, int] | None = None,
                        lr_check: float | None = None, min_confidence: float | None = None) -> None:
    """TypeError or InputError for ``match`` options that fail whatever the pair: a scale
    outside ``SCALE_RANGE`` (or ``AUTO``), a size that is not two positive whole numbers, both, a negative
    or non-finite ``lr_check``, a ``min_confidence`` outside 0..1. ``batch.PairOptions``
    checks with it before a batch starts."""
    if lr_check is not None and not isinstance(lr_check, numbers.Real):
        raise TypeError(f"lr_check must be a number of px, got {lr_check!r}")
    if lr_check is not None and not (np.isfinite(lr_check) and lr_check >= 0):
        raise InputError(f"lr_check must be a threshold of at least 0 px, got {lr_check}")
    if min_confidence is not None and not isinstance(min_confidence, numbers.Real):
        raise TypeError(f"min_confidence must be a number from 0 to 1, got {min_confidence!r}")
    if min_confidence is not None and not 0 <= min_confidence <= 1:
        raise InputError(f"min_confidence must be from 0 to 1, got {min_confidence}")
    if scale is not None and size is not None:
        raise InputError("give either scale or size, not both")
    if size is not None:
        pair = not isinstance(size, str) and hasattr(size, "__len__") and len(size) == 2
        if not (pair and all(isinstance(v, numbers.Integral) for v in size)):
            raise TypeError(f"size must be (height, width) in whole px, got {size!r}")
        if size[0] <= 0 or size[1] <= 0:
            raise InputError(f"size must be positive, got {size}")
    if scale is not None and scale != AUTO:
        if not isinstance(scale, numbers.Real):
            raise TypeError(f"scale must be a number or 'auto', got {scale!r}")
        if not SCALE_RANGE[0] <= scale <= SCALE_RANGE[1]:
            raise InputError(f"scale must be from {SCALE_RANGE[0]:g} to {SCALE_RANGE[1]:g}, got {scale}")


def _graph_problem(inputs: dict[str, tuple[str, list]], outputs: dict[str, list]) -> str | None:
    """What breaks the contract (inputs ``left``, ``right`` float32 (N, 3, H, W); output
    ``disparity`` (N, 1, H, W), and ``confidence`` (N, 1, H, W) where present), or None."""
    if set(inputs) != {"left", "right"}:
        return f"inputs are {', '.join(sorted(inputs)) or 'none'}, not left and right"
    for name, (dtype, shape) in sorted(inputs.items()):
        if dtype != "tensor(float)" or len(shape) != 4 or shape[1] != 3:
            return f"input {name} is {dtype} {shape}, not float32 (N, 3, H, W)"
    if DISPARITY not in outputs:
        return f"outputs are {', '.join(sorted(outputs)) or 'none'}, not disparity"
    for name in (DISPARITY, CONFIDENCE):
        if name in outputs and (len(outputs[name]) != 4 or outputs[name][1] != 1):
            return f"output {name} has shape {outputs[name]}, not (N, 1, H, W)"
    return None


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
