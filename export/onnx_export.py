"""ONNX export with dynamic H and W (and batch), metadata, and validation against PyTorch.

The graph contract is fixed by ``StereoExportWrapper``: inputs ``left`` and ``right``
float32 (N, 3, H, W) RGB 0..255, output ``disparity`` float32 (N, 1, H, W), and with
``GraphOptions.confidence`` a second output ``confidence`` float32 (N, 1, H, W) in (0, 1]. The
normalisation is inside the graph; padding to ``pad_multiple`` is not (the runtime pads).
"""

from __future__ import annotations

import copy
import json
import os
import tempfile
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from icvp_infer import __version__
from icvp_infer import metadata as meta
from icvp_infer.config import MAX_DISP_MULTIPLE, GraphOptions
from icvp_infer.errors import MemoryLimitError, one_line
from icvp_infer.io import sha256_file  # noqa: F401  (re-exported by icvp_infer.export)
from icvp_infer.limits import available_mb
from icvp_infer.synthetic import textured_pair

from .checkpoint import float16_state_dict
from .model import ICVP

INPUT_NAMES = ["left", "right"]
DISPARITY, CONFIDENCE = meta.DISPARITY, meta.CONFIDENCE
#: Output channels per ConvTranspose3d node in the exported graph (memory; see CNA.deconv_chunk).
DECONV_CHUNK = 8
#: Disparity planes per soft-argmax chunk in the exported graph (see regress_disparity).
REGRESSION_CHUNK = 48
#: Horizontal strips of the top 3D level in the exported graph (see GraphOptions.strips).
STRIPS = 4
DEFAULT_OPSET = 17
FP32_OPS = ["Resize", "ReduceSum", "Mul", "Div", "Add", "Sub", "Gather"]


#: Share of the pixels at which an fp32 engine may exceed the max bound, its mean staying within
#: it: where the two best cost peaks nearly tie, the windowed soft-argmax follows the argmax to
#: the other peak under any float32 rounding change and moves by pixels (model v4: 1.4 px under
#: OpenVINO f32 at 96x144, 1.9 px under ONNX Runtime at 144x96, each at 1 pixel of 13,824).
#: A wrong graph moves most pixels.
NEAR_TIE_FRACTION = 1e-3


#: Peak MB of ``export_onnx`` with validation (tracing, then ``verify_onnx``'s float64 reference
#: and every engine), ``base + per_disp * max_disp``: the cost volumes grow with the max
#: disparity. Measured per preset with ``icvp-export --random-init P --max-disp D`` at D = 192
#: and 768 (2-core AMD EPYC, torch 2.13 CPU), one run each; repeated exports of one model peak
#: up to 17 % apart (tiny at D = 96: 956-1122 MB). Another config takes the largest of each.
EXPORT_MEMORY_MB = {"paper": (994.0, 6.99), "general": (565.0, 7.23), "small": (543.0, 6.02), "tiny": (501.0, 4.91)}
#: The same without validation (tracing only; paper: 1178 and 2062 MB at D = 192 and 768).
TRACE_MEMORY_MB = (884.0, 1.54)


def _export_rule(preset: str, verify: bool) -> tuple[float, float]:
    """(base MB, MB per disparity) of ``export_onnx`` for ``preset`` (see EXPORT_MEMORY_MB)."""
    if not verify:
        return TRACE_MEMORY_MB
    largest = (max(base for base, _ in EXPORT_MEMORY_MB.values()), max(d for _, d in EXPORT_MEMORY_MB.values()))
    return EXPORT_MEMORY_MB.get(preset, largest)


def export_memory_mb(preset: str, max_disp: int, verify: bool = True) -> float:
    """Estimated peak MB of exporting a ``preset`` network at ``max_disp`` (see EXPORT_MEMORY_MB)."""
    base, per_disp = _export_rule(preset, verify)
    return base + per_disp * max_disp


def check_export_memory(preset: str, max_disp: int, verify: bool = True) -> None:
    """MemoryLimitError, naming the largest max disparity that fits, when exporting would need
    more memory than this process may use (a mistyped ``--max-disp 4800`` needs about 35 GB)."""
    need, budget = export_memory_mb(preset, max_disp, verify), available_mb()
    if budget is None or need <= budget:
        return
    base, per_disp = _export_rule(preset, verify)
    fits = int(max(budget - base, 0.0) / per_disp) // MAX_DISP_MULTIPLE * MAX_DISP_MULTIPLE
    hint = f"; max disparity {fits} or less fits" if fits else ""
    raise MemoryLimitError(f"exporting the {preset} network at max disparity {max_disp} needs about {need:.0f} MB; "
                           f"{budget:.0f} MB available{hint}")


class ExportError(RuntimeError):
    """Export failed; the message is one line."""


class ExportRuntimeError(ExportError):
    """The exported file fails ``onnx.checker`` or an engine cannot load or run it."""


class ExportShapeError(ExportError):
    """An engine's output shape differs from PyTorch's."""


class ExportValidationError(ExportError):
    """An engine's output differs from PyTorch's beyond the tolerance."""

    def __init__(self, engine: str, size: tuple[int, int], diff: float, tolerance: float, kind: str = "max",
                 share: float | None = None, unit: str = "px") -> None:
        self.engine, self.size, self.diff, self.tolerance, self.kind = engine, size, diff, tolerance, kind
        self.share = share
        where = "" if share is None else (f" at {share:.2%} of the pixels (near ties may exceed it at "
                                          f"{NEAR_TIE_FRACTION:.1%})")
        unit = f" {unit}" if unit else ""
        super().__init__(f"{engine} differs from PyTorch at {size[0]}x{size[1]}: "
                         f"{kind} |diff| {diff:.3g}{unit} > tolerance {tolerance:.3g}{unit}{where}")


@dataclass(frozen=True)
class ExportCheck:
    """One engine against PyTorch fp32 at one size (px of the input resolution). ``kind``:
    which statistic is held to ``bound`` (``max`` for fp32 engines, at all but
    ``NEAR_TIE_FRACTION`` of the pixels; ``mean`` for half-width ones, where rounding moves
    isolated near-tie pixels of an untrained network by pixels). The mean is always held to it:
    for ``max`` the mean of all but the ``NEAR_TIE_FRACTION`` largest differences
    (``held_mean``), since one near tie between distant peaks moves a pixel by up to the max
    disparity (model v16: 69.6 px at 1 pixel of 13,824 under OpenVINO f32, the rest within 1e-5
    px). ``beyond``: share of the pixels with |diff| > ``bound``. ``fp32_noise``: max |torch
    fp32 - torch fp64| at this size. ``unit``: ``px`` for the disparity, none for the
    confidence (a probability)."""

    engine: str
    size: tuple[int, int]
    max_diff: float
    mean_diff: float
    bound: float
    kind: str
    fp32_noise: float
    beyond: float
    held_mean: float
    unit: str = "px"

    @classmethod
    def measure(cls, engine: str, size: tuple[int, int], diff: np.ndarray, bound: float, kind: str,
                fp32_noise: float, unit: str = "px") -> ExportCheck:
        """The check of ``diff`` = |engine - torch| (``unit``, any layout)."""
        flat = np.sort(diff, axis=None)
        ties = int(NEAR_TIE_FRACTION * flat.size) if kind == "max" else 0
        return cls(engine, size, float(flat[-1]), float(flat.mean()), bound, kind, fp32_noise,
                   float((flat > bound).mean()), float(flat[: flat.size - ties].mean()), unit)

    def failure(self) -> ExportValidationError | None:
        """Why this check fails, or None where it passes."""
        if self.held_mean > self.bound:
            return ExportValidationError(self.engine, self.size, self.held_mean, self.bound, "mean", unit=self.unit)
        if self.kind == "max" and self.beyond > NEAR_TIE_FRACTION:
            return ExportValidationError(self.engine, self.size, self.max_diff, self.bound, "max", self.beyond,
                                         self.unit)
        return None

    def line(self) -> str:
        beyond = f", beyond the bound at {self.beyond:.3%} of pixels" if self.kind == "max" and self.beyond else ""
        held = f" ({self.held_mean:.2e} without near ties)" if self.held_mean != self.mean_diff else ""
        unit = f" {self.unit}" if self.unit else ""
        return (f"  check {self.engine} {self.size[0]}x{self.size[1]}: |diff| max {self.max_diff:.2e}{unit}, "
                f"mean {self.mean_diff:.2e}{unit}{held}{beyond} ({self.kind} bound {self.bound:.1e}; "
                f"torch fp32 vs fp64 {self.fp32_noise:.1e})")


def output_names(options: GraphOptions) -> list[str]:
    """The graph's outputs, in order: ``disparity``, then ``confidence`` where ``options`` ask for it."""
    return [DISPARITY, CONFIDENCE] if options.confidence else [DISPARITY]


def export_options(options: GraphOptions) -> GraphOptions:
    """``options`` with the exported graph's memory settings (exact; see ``GraphOptions``):
    no-op crops left out (the runtime pads), 3D transposed convs 8 output channels at a time,
    the soft-argmax 48 disparity planes at a time, the top 3D level in 4 strips and its fusion
    split by inputs."""
    return options.replace(exact_sizes=True, deconv_chunk=DECONV_CHUNK, regression_chunk=REGRESSION_CHUNK,
                           strips=STRIPS, split_top_fusion=True)


class StereoExportWrapper(nn.Module):
    """Fixes the graph's contract: positional inputs ``left``, ``right`` -> ``disparity``
    (and ``confidence``, ``output_names``), H and W multiples of ``pad_multiple`` (the runtime
    pads). The network is rebuilt with ``export_options`` of the model's own options (same
    weights, less memory)."""

    def __init__(self, model: ICVP) -> None:
        super().__init__()
        self.model = model.with_options(export_options(model.options))

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        return self.model(left, right)


@dataclass
class ExportReport:
    path: Path
    variant: str
    max_disp: int
    opset: int
    precision: str
    trained: bool
    regression: str = meta.SOFT_ARGMAX
    weights: str = meta.FLOAT32_WEIGHTS
    file_bytes: int = 0
    export_seconds: float = 0.0
    checks: list[ExportCheck] = field(default_factory=list)
    int8: str = ""  # the int8 calibration's line, where the graph was calibrated

    def summary(self) -> str:
        lines = [f"exported {self.variant} (max disparity {self.max_disp}, opset {self.opset}, "
                 f"{self.precision}{'' if self.trained else ', untrained'}, {self.regression}"
                 f"{', weights stored as float16' if self.weights == meta.FLOAT16_WEIGHTS else ''}) to {self.path}",
                 f"  file size {self.file_bytes / 2**20:.1f} MiB, export {self.export_seconds:.1f} s"]
        lines += [f"  {self.int8}"] if self.int8 else []
        lines += [c.line() for c in self.checks]
        if not self.checks:
            lines.append("  validation skipped (--no-verify)")
        return "\n".join(lines)


def _metadata(model: ICVP, trained: bool, source_sha256: str, precision: str, weights: str,
              extra: dict[str, str] | None) -> dict[str, str]:
    props = {
        meta.VARIANT: model.cfg.name,
        meta.MAX_DISP: str(model.max_disp),
        meta.PAD_MULTIPLE: str(model.cfg.pad_multiple),
        meta.INPUT: meta.INPUT_CONTRACT,
        meta.OUTPUT: meta.OUTPUT_CONTRACT + ("; " + meta.CONFIDENCE_CONTRACT if model.options.confidence else ""),
        meta.CONFIG: json.dumps(model.cfg.to_dict()),
        meta.VERSION: __version__,
        meta.SOURCE_SHA256: source_sha256,
        meta.TRAINED: "true" if trained else "false",
        meta.PRECISION: precision,
        meta.WEIGHTS: weights,
        meta.BATCH: "dynamic",
        meta.REGRESSION: regression_name(model.options.regression_window),
        meta.OPTIONS: json.dumps(export_options(model.options).to_dict()),
    }
    props.update(extra or {})
    return props


def regression_name(window: int) -> str:
    """The ``icvp.regression`` value for ``GraphOptions.regression_window``."""
    return meta.SOFT_ARGMAX if window <= 0 else f"{meta.SOFT_ARGMAX} within {window} px of the argmax"


def _check_writable(path: Path) -> None:
    parent = path.parent  # Path("m.onnx").parent is Path(".")
    if not parent.is_dir():
        raise ExportError(f"cannot write {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ExportError(f"cannot write {path}: folder {parent} is not writable")
    if path.is_dir():
        raise ExportError(f"cannot write {path}: it is a folder")


def _trace(model: ICVP, path: Path, opset: int, fold: bool = True) -> None:
    """``fold``: constant folding, which also fuses BatchNorm into the convolution before it
    (engines fuse them at load anyway; unfolded, the initializers are the model's own weights)."""
    size = 2 * model.cfg.pad_multiple, 3 * model.cfg.pad_multiple
    example = (torch.rand(1, 3, *size) * 255, torch.rand(1, 3, *size) * 255)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # The TorchScript-based exporter: seconds instead of minutes for this graph, and
        # it keeps batch, height and width symbolic.
        outputs = output_names(model.options)
        torch.onnx.export(StereoExportWrapper(model).eval(), example, str(path), dynamo=False,
                          input_names=INPUT_NAMES, output_names=outputs,
                          dynamic_axes={name: {0: "batch", 2: "height", 3: "width"} for name in INPUT_NAMES + outputs},
                          opset_version=opset, do_constant_folding=fold)


def _to_fp16(path: Path) -> None:
    """Half precision for the convolutions (nearly all of the compute) and the layers
    between them; element-wise arithmetic, the correlation sums, the resize and the
    soft-argmax stay float32, as do the graph inputs and output."""
    import onnx
    from onnxconverter_common import float16

    model = onnx.load(str(path))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the converter warns about values clipped to fp16 range
        model = float16.convert_float_to_float16(model, keep_io_types=True, op_block_list=FP32_OPS)
    _retype_casts(model)
    _float32_outputs(model)
    onnx.save(model, str(path))


def _store_float16_weights(path: Path) -> None:
    """Store each float32 initializer whose values float16 holds exactly as float16, read back
    through a Cast to float32 (lossless: the graph computes what it did, in float32). The model's
    weights must have been rounded to float16 before tracing, and traced unfolded (``_trace``),
    for this to cover them."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model = onnx.load(str(path))
    casts, kept = [], []
    for init in model.graph.initializer:
        values = numpy_helper.to_array(init)
        if init.data_type != TensorProto.FLOAT or not np.array_equal(values.astype(np.float16), values):
            kept.append(init)
            continue
        stored = f"{init.name}_float16"
        kept.append(numpy_helper.from_array(values.astype(np.float16), stored))
        casts.append(helper.make_node("Cast", [stored], [init.name], to=TensorProto.FLOAT, name=f"{stored}_cast"))
    del model.graph.initializer[:]
    model.graph.initializer.extend(kept)
    nodes = casts + list(model.graph.node)
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    onnx.save(model, str(path))


def _retype_casts(model) -> None:
    """Give each Cast to a float type the type the converter declared for its output. With a
    regression window, onnxconverter-common (1.16) declares the casts of the argmax plane
    (0..max_disp, exact in float16) and of the window's mask half precision but leaves them
    casting to float32, and no engine loads the graph."""
    from onnx import TensorProto

    declared = {v.name: v.type.tensor_type.elem_type for v in model.graph.value_info}
    floats = {TensorProto.FLOAT, TensorProto.FLOAT16}
    for node in model.graph.node:
        if node.op_type == "Cast":
            to = next(a for a in node.attribute if a.name == "to")
            if to.i in floats and declared.get(node.output[0], to.i) in floats:
                to.i = declared.get(node.output[0], to.i)


def _float32_outputs(model) -> None:
    """A graph output the converter left half precision (the windowed regression's, whose
    last division is float32 and then cast down) gets a Cast back to float32, so that the
    I/O stays float32 as ``keep_io_types`` means."""
    from onnx import TensorProto, helper

    for output in model.graph.output:
        if output.type.tensor_type.elem_type != TensorProto.FLOAT16:
            continue
        half = f"{output.name}_float16"
        for node in model.graph.node:
            node.output[:] = [half if name == output.name else name for name in node.output]
            node.input[:] = [half if name == output.name else name for name in node.input]
        model.graph.node.append(helper.make_node("Cast", [half], [output.name], to=TensorProto.FLOAT,
                                                 name=f"{output.name}_to_float32"))
        output.type.tensor_type.elem_type = TensorProto.FLOAT


def _write_metadata(path: Path, props: dict[str, str]) -> None:
    import onnx

    model = onnx.load(str(path))
    del model.metadata_props[:]
    for k, v in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    model.producer_name = "icvp-infer"
    model.producer_version = __version__
    onnx.save(model, str(path))


def validation_sizes(model: ICVP) -> list[tuple[int, int]]:
    """The traced size and a transposed one (tall instead of wide)."""
    m = model.cfg.pad_multiple
    return [(2 * m, 3 * m), (3 * m, 2 * m)]


def synthetic_pair(rng: np.random.Generator, h: int, w: int, shift: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """``synthetic.textured_pair`` of disparity ``shift`` px as the network's inputs: (1, 3, H, W)
    float32 RGB 0..255 each."""
    return tuple(np.ascontiguousarray(view.transpose(2, 0, 1)[None]) for view in textured_pair(rng, h, w, shift))


#: Mean |diff| bound of the bf16 (and int8) OpenVINO checks, as a fraction of the max disparity
#: (1.92 px at 192). bf16 keeps 8 mantissa bits (fp16: 11). On the check's pairs the bundled
#: model moves by 0.012 px mean under bf16 and 0.008 under int8; random-weight presets by
#: 0.09-0.22 px under bf16, with perturbed BatchNorm statistics too (AMD EPYC Zen 5, AVX512-BF16).
BF16_MEAN_FRACTION = 0.01
#: Bounds of the confidence output (a probability): max |diff| of fp32 engines (or twice the
#: network's float32 noise floor), and mean |diff| of half-width runs. A ratio of sums of
#: exponentials, it moves more under bf16 than the disparity: the reference ``paper``
#: checkpoint with a 4 px window 0.025-0.026 mean with AVX512-BF16 (AMD EPYC, Zen 5; its
#: disparity 0.5 px of a 0.96 px bound), under 0.02 with AMX (Xeon); the bundled model 0.004.
CONFIDENCE_TOLERANCE = 1e-3
CONFIDENCE_MEAN_BOUND = 0.05


def _calibrate_int8(path: Path, pairs: Sequence[tuple[np.ndarray, np.ndarray]], source: str,
                    props: dict[str, str]) -> str:
    """Calibrate the graph at ``path`` (whose metadata is ``props``) for precision int8
    (``export.int8``), add the scales to its metadata, check it on the pairs, and say so in a line."""
    from .int8 import INT8_MOVED_LIMIT, calibrate, moved_share

    try:
        table = calibrate(path, pairs, source)
        _write_metadata(path, {**props, meta.INT8_TOP: table.to_json()})
        moved = moved_share(path, pairs[:INT8_CHECKED_PAIRS])
    except (ValueError, RuntimeError) as exc:
        raise ExportError(f"int8 calibration failed: {one_line(exc)}") from exc
    if moved > INT8_MOVED_LIMIT:
        raise ExportError(f"int8 calibration refused: it moves {moved:.1f} % of the calibration pairs' pixels by more "
                          f"than 1 px from float32 (at most {INT8_MOVED_LIMIT:g} %)")
    return (f"int8 top level: {len(table.convs)} convolutions calibrated on {table.source}; {moved:.2f} % of the "
            f"pixels of {min(len(pairs), INT8_CHECKED_PAIRS)} of them moved by more than 1 px from float32")


#: Calibration pairs the int8 path is checked on against float32.
INT8_CHECKED_PAIRS = 4


def validation_engines(precision: str, int8: bool = False) -> list[tuple[str, object, str]]:
    """(label, BackendChoice, precision) of each engine the export is checked on: ONNX Runtime
    CPU, and OpenVINO f32, bf16 (where the CPU computes bf16 natively) and int8 (``int8``: a
    graph calibrated for it) when installed."""
    from icvp_infer.backends import OPENVINO, BackendChoice, cpu_has_native_bf16, openvino_installed

    engines = [(f"onnxruntime {precision}", BackendChoice("onnxruntime", ("CPUExecutionProvider",)), "auto")]
    if openvino_installed():
        engines.append(("openvino f32", BackendChoice(OPENVINO), "f32"))
        if cpu_has_native_bf16():
            engines.append(("openvino bf16", BackendChoice(OPENVINO), "bf16"))
        if int8:
            engines.append(("openvino int8", BackendChoice(OPENVINO), "int8"))
    return engines


def verify_onnx(path: Path, model: ICVP, tolerance: float, sizes: list[tuple[int, int]], seed: int = 0,
                fp16: bool = False) -> list[ExportCheck]:
    """onnx.checker, then every engine of ``validation_engines`` against PyTorch fp32 on
    image-like pairs at each size.

    fp32 engines: |diff| within ``tolerance`` or twice the float32 noise floor of the
    network itself (torch float32 vs float64 on the same input), whichever is larger: with
    random or perturbed weights a few near-tie pixels move by ~1e-3 px under any float32
    rounding. Trained with the windowed regression, a near tie can move a pixel by pixels, so
    ``NEAR_TIE_FRACTION`` of the pixels may exceed the bound, the mean of the others staying
    within it.
    Half-width runs (an fp16 graph, OpenVINO bf16 or int8): mean |diff| within ``tolerance``
    (fp16) or ``BF16_MEAN_FRACTION`` of the max disparity. A confidence output is checked the same way,
    against ``CONFIDENCE_TOLERANCE`` and ``CONFIDENCE_MEAN_BOUND``.
    """
    import onnx

    from icvp_infer.backends import open_engine

    try:
        onnx.checker.check_model(str(path))
        int8 = any(p.key == meta.INT8_TOP for p in onnx.load(str(path), load_external_data=False).metadata_props)
        engines = [(label, open_engine(path, choice, precision)) for label, choice, precision
                   in validation_engines("fp16" if fp16 else "fp32", int8)]
    except Exception as exc:
        raise ExportRuntimeError(f"exported graph does not load: {type(exc).__name__}: {one_line(exc)}") from exc
    model64 = copy.deepcopy(model).double()
    rng = np.random.default_rng(seed)
    checks = []
    names = output_names(model.options)
    for h, w in sizes:
        left, right = synthetic_pair(rng, h, w)
        with torch.no_grad():
            expected = _outputs(model(torch.from_numpy(left), torch.from_numpy(right)), names)
            exact = _outputs(model64(torch.from_numpy(left).double(), torch.from_numpy(right).double()), names)
        for label, engine in engines:
            try:
                got = engine.run(left, right)
            except Exception as exc:
                raise ExportRuntimeError(f"{label} fails at {h}x{w}: {type(exc).__name__}: {one_line(exc)}") from exc
            if sorted(got) != sorted(names):
                raise ExportShapeError(f"{label} outputs {', '.join(sorted(got))}, not {', '.join(names)}")
            for name in names:
                if got[name].shape != expected[name].shape:
                    raise ExportShapeError(f"{label} {name} shape {got[name].shape} != torch "
                                           f"{expected[name].shape} at {h}x{w}")
                noise = float(np.abs(expected[name] - exact[name]).max())
                reduced = label.endswith(("bf16", "int8"))
                half = reduced or fp16
                if name == CONFIDENCE:
                    kind, bound = ("mean", CONFIDENCE_MEAN_BOUND) if half else ("max", max(CONFIDENCE_TOLERANCE,
                                                                                           2 * noise))
                elif half:
                    kind, bound = "mean", BF16_MEAN_FRACTION * model.max_disp if reduced else tolerance
                else:
                    kind, bound = "max", max(tolerance, 2 * noise)
                check = ExportCheck.measure(label if name == DISPARITY else f"{label} {name}", (h, w),
                                            np.abs(got[name] - expected[name]), bound, kind, noise,
                                            "px" if name == DISPARITY else "")
                if (failure := check.failure()) is not None:
                    raise failure
                checks.append(check)
    return checks


def _outputs(result: torch.Tensor | tuple[torch.Tensor, ...], names: list[str]) -> dict[str, np.ndarray]:
    """The network's output(s) by graph output name, as float arrays."""
    tensors = result if isinstance(result, tuple) else (result,)
    return {name: t.numpy() for name, t in zip(names, tensors, strict=True)}


def export_onnx(model: ICVP, output: str | os.PathLike[str], *, opset: int = DEFAULT_OPSET,
                fp16: bool = False, float16_weights: bool = False, verify: bool = True,
                tolerance: float | None = None, trained: bool = True, source_sha256: str = "none",
                extra_metadata: dict[str, str] | None = None,
                int8_calibration: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
                int8_source: str = "calibration pairs") -> ExportReport:
    """Export ``model`` to ``output`` atomically: nothing is left there unless the export
    (and, by default, validation on every engine, see ``verify_onnx``) succeeded. A model whose
    export would not fit the memory this process may use raises MemoryLimitError first.
    ``tolerance`` defaults to a max of 5e-3 px (fp32) or a mean of 0.2 px (fp16).
    ``float16_weights``: the weights rounded to float16 and stored so (half the file), the
    compute float32; the graph is validated against the rounded model, to float32 precision.
    ``int8_calibration``: pairs of (H, W, 3) RGB views in 0..255 to calibrate the graph for precision
    ``int8`` on (``export.int8``; ``int8_source`` says what they are, in the metadata); refused
    where that path moves more than ``INT8_MOVED_LIMIT`` % of their pixels by over 1 px."""
    output = Path(output)
    _check_writable(output)
    if fp16 and float16_weights:
        raise ExportError("the fp16 graph stores its weights in float16 already; float16 weights are for the "
                          "float32 graph")
    if fp16 and int8_calibration is not None:
        raise ExportError("int8 calibration is for the float32 graph (precision int8 runs it on OpenVINO's CPU)")
    check_export_memory(model.cfg.name, model.max_disp, verify)
    precision = "fp16" if fp16 else "fp32"
    tolerance = tolerance if tolerance is not None else (0.2 if fp16 else 5e-3)
    weights = meta.FLOAT16_WEIGHTS if float16_weights or fp16 else meta.FLOAT32_WEIGHTS
    report = ExportReport(output, model.cfg.name, model.max_disp, opset, precision, trained,
                          regression_name(model.options.regression_window), weights)
    model = model.eval()
    if float16_weights:
        model = copy.deepcopy(model)
        model.load_state_dict(float16_state_dict(model.state_dict()))
    start = time.time()
    with tempfile.TemporaryDirectory(dir=output.parent, prefix=".icvp-export-") as tmp:
        tmp_path = Path(tmp) / "model.onnx"
        try:
            _trace(model, tmp_path, opset, fold=not float16_weights)
            if fp16:
                _to_fp16(tmp_path)
            if float16_weights:
                _store_float16_weights(tmp_path)
            props = _metadata(model, trained, source_sha256, precision, weights, extra_metadata)
            _write_metadata(tmp_path, props)
        except ExportError:
            raise
        except Exception as exc:
            raise ExportError(f"export failed: {type(exc).__name__}: {one_line(exc)}") from exc
        report.export_seconds = time.time() - start
        if int8_calibration is not None:
            report.int8 = _calibrate_int8(tmp_path, int8_calibration, int8_source, props)
        if verify:
            report.checks = verify_onnx(tmp_path, model, tolerance, validation_sizes(model), fp16=fp16)
        os.replace(tmp_path, output)
    report.file_bytes = output.stat().st_size
    return report
