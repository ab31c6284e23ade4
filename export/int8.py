"""Calibrating an exported graph for precision ``int8`` (``icvp_infer.int8``): the int8 scales of
the 3D network's top-level convolutions, found by ONNX Runtime's static quantizer on calibration
pairs, for the graph's metadata (``export_onnx`` writes them). The graph's nodes and weights are
left as they are."""

from __future__ import annotations

import json
import re
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from icvp_infer.int8 import Int8Conv, Int8Table
from icvp_infer.metadata import CONFIG, PAD_MULTIPLE

#: The largest calibration crop (H, W): the scales are ranges of activations, which a crop of a
#: pair shows at a fraction of the time its whole size would take.
CALIBRATION_CROP = (384, 768)
#: Share of the pixels (%) the int8 path may move by more than 1 px from float32 on the
#: calibration pairs before the calibration is refused (the bundled model: 2.0 %, bf16 2.2 %).
INT8_MOVED_LIMIT = 5.0


def top_level_convs(model) -> list[str]:
    """The ONNX node names of the 3D network's top decoder level: its transposed convs (in
    chunks and strips), its fusion (one conv over the concatenation, or the two of a split
    fusion) and its last conv."""
    top = len(json.loads(_props(model)[CONFIG])["channels_3d"]) - 1
    level = re.compile(rf"/model/propagation_3d/decoder3d_(ups|fusions|completes)\.{top}(_\d+)?/")
    split_fusion = re.compile(r"/model/propagation_3d/Conv(_\d+)?")
    return [n.name for n in model.graph.node if n.op_type in ("Conv", "ConvTranspose")
            and (level.match(n.name) or split_fusion.fullmatch(n.name))]


def calibrate(path: Path, pairs: Sequence[tuple[np.ndarray, np.ndarray]], source: str) -> Int8Table:
    """The int8 table of the graph at ``path`` from ``pairs`` of (H, W, 3) RGB views in 0..255, each
    centre-cropped to a multiple of the graph's pad multiple, at most ``CALIBRATION_CROP``.
    ValueError without pairs or where every pair is smaller than one cell."""
    import onnx
    from onnx import numpy_helper
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    model = onnx.load(str(path))
    multiple = int(_props(model)[PAD_MULTIPLE])
    inputs = [_crop(left, right, multiple) for left, right in pairs]
    inputs = [x for x in inputs if x is not None]
    if not inputs:
        raise ValueError(f"int8 calibration needs at least one pair of {multiple}x{multiple} px or more")
    names = top_level_convs(model)

    class Pairs(CalibrationDataReader):
        def __init__(self) -> None:
            self.left = iter(inputs)

        def get_next(self) -> dict[str, np.ndarray] | None:
            pair = next(self.left, None)
            return None if pair is None else {"left": pair[0], "right": pair[1]}

    with tempfile.TemporaryDirectory(prefix="icvp-int8-") as tmp:
        quantized = Path(tmp) / "qdq.onnx"
        quantize_static(str(path), str(quantized), Pairs(), quant_format=QuantFormat.QDQ,
                        op_types_to_quantize=["Conv", "ConvTranspose"], per_channel=True,
                        activation_type=QuantType.QInt8, weight_type=QuantType.QInt8, nodes_to_quantize=names,
                        extra_options={"ActivationSymmetric": True, "WeightSymmetric": True})
        qdq = onnx.load(str(quantized))
    made = {o: n for n in qdq.graph.node for o in n.output}
    values = {i.name: numpy_helper.to_array(i) for i in qdq.graph.initializer}
    convs = {}
    for node in qdq.graph.node:
        if node.name not in names:
            continue
        (x_scale, _), (w_scale, axis) = (_dequantized_scale(made[node.input[k]], values) for k in (0, 1))
        convs[node.name] = Int8Conv(float(x_scale[0]), tuple(float(s) for s in w_scale), axis)
    missing = sorted(set(names) - set(convs))
    if missing:
        raise ValueError(f"ONNX Runtime's quantizer left {len(missing)} top-level conv(s) as they were, e.g. "
                         f"{missing[0]}")
    return Int8Table(convs, f"{source}; {len(inputs)} pair{'s' if len(inputs) != 1 else ''}")


def moved_share(path: Path, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> float:
    """Share of the pixels (%) that precision ``int8`` moves by more than 1 px from float32, both
    on OpenVINO, over ``pairs`` (as they are, padded by the runtime)."""
    from icvp_infer import StereoMatcher

    exact = StereoMatcher(path, providers=["openvino"], precision="f32")
    int8 = StereoMatcher(path, providers=["openvino"], precision="int8")
    moved = [np.abs(int8.predict(left, right) - exact.predict(left, right)) > 1 for left, right in pairs]
    return float(np.mean(np.concatenate([m.ravel() for m in moved]))) * 100


def _props(model) -> dict[str, str]:
    return {p.key: p.value for p in model.metadata_props}


def _crop(left: np.ndarray, right: np.ndarray, multiple: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(1, 3, h, w) float32 centre crops of a pair, h and w multiples of ``multiple`` within
    ``CALIBRATION_CROP``; None for a pair smaller than one cell."""
    height, width = left.shape[:2]
    h = min(height, CALIBRATION_CROP[0]) // multiple * multiple
    w = min(width, CALIBRATION_CROP[1]) // multiple * multiple
    if not (h and w):
        return None
    top, start = (height - h) // 2, (width - w) // 2
    return tuple(np.ascontiguousarray(view[top:top + h, start:start + w].transpose(2, 0, 1)[None], np.float32)
                 for view in (left, right))


def _dequantized_scale(node, values: dict[str, np.ndarray]) -> tuple[np.ndarray, int]:
    """(scales, axis) of the DequantizeLinear that feeds a quantized conv's input."""
    if node.op_type != "DequantizeLinear":
        raise ValueError(f"expected a DequantizeLinear before a quantized conv, found {node.op_type}")
    axis = next((a.i for a in node.attribute if a.name == "axis"), 1)
    return np.atleast_1d(values[node.input[1]]), axis
