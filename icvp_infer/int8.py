"""The top level of the 3D network in int8 on OpenVINO (precision ``int8``), for CPUs without native bf16.

The top decoder level of the 3D network (its transposed convs, fusion and last conv, at 1/3 of
the input resolution) takes most of the network's arithmetic. A graph calibrated for it
(``icvp-export --int8-calibration``) carries in its metadata (``metadata.INT8_TOP``) the int8 scale of
each of those convolutions' inputs and weights, found by ONNX Runtime's static quantizer (QDQ,
symmetric int8, weights per output channel, ranges from the calibration pairs). At load the
runtime puts an OpenVINO FakeQuantize with those ranges on each of them, which OpenVINO compiles
to int8 convolutions (VNNI where the CPU has it); everything else stays float32. On the bundled
model this moved 1.1 % of the pixels by more than 1 px from float32 (bf16: 2.2 %) with the same
EPE on generated scenes, and ran 1.4x faster than f32 on an AMD EPYC Zen 5 with AVX512-VNNI
(benchmarks/README.md, "int8 top level").
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from .errors import ModelError
from .metadata import INT8_TOP


@dataclass(frozen=True)
class Int8Conv:
    """One convolution's int8 scales: ``input`` (per tensor) and ``weight`` (one per output
    channel, or one), ``axis`` the weight's output-channel axis (0: Conv, 1: ConvTranspose)."""

    input: float
    weight: tuple[float, ...]
    axis: int


@dataclass(frozen=True)
class Int8Table:
    """The int8 scales of a graph's top-level convolutions, by ONNX node name, and what they
    were calibrated on (``source``, a line)."""

    convs: dict[str, Int8Conv]
    source: str

    def to_json(self) -> str:
        return json.dumps({"source": self.source, "convs": {
            name: {"input": c.input, "weight": list(c.weight), "axis": c.axis} for name, c in self.convs.items()}})

    @classmethod
    def from_props(cls, props: dict[str, str]) -> Int8Table | None:
        """The table in a graph's metadata, None where it has none; ModelError where it is malformed."""
        text = props.get(INT8_TOP)
        if text is None:
            return None
        try:
            data = json.loads(text)
            convs = {name: Int8Conv(float(c["input"]), tuple(float(s) for s in c["weight"]), int(c["axis"]))
                     for name, c in data["convs"].items()}
            return cls(convs, str(data.get("source", "")))
        except (ValueError, KeyError, TypeError) as exc:
            raise ModelError(f"malformed {INT8_TOP} metadata: {exc}") from None


def quantize_top_level(model, table: Int8Table) -> int:
    """Put FakeQuantize ops with ``table``'s ranges on the inputs and weights of its convolutions
    in the OpenVINO ``model`` (in place): activations on 256 levels over [-128, 127] x scale,
    weights on 255 over [-127, 127] x scale. Returns how many convolutions were quantized;
    ModelError where one is not in the model (OpenVINO names a conv with a bias
    ``NAME/WithoutBiases``)."""
    import numpy as np
    import openvino.opset13 as ops

    by_name = {}
    for op in model.get_ordered_ops():
        if op.get_type_name() in ("Convolution", "ConvolutionBackpropData"):
            by_name[op.get_friendly_name().removesuffix("/WithoutBiases")] = op
    missing = sorted(set(table.convs) - set(by_name))
    if missing:
        raise ModelError(f"{INT8_TOP} names {len(missing)} convolution(s) the graph does not have, e.g. {missing[0]}")

    def fake_quantize(source, scale, low, high, levels):
        lo, hi = (np.asarray(scale, np.float32) * low), (np.asarray(scale, np.float32) * high)
        return ops.fake_quantize(source, lo, hi, lo, hi, levels).output(0)

    for name, conv in table.convs.items():
        op = by_name[name]
        op.input(0).replace_source_output(fake_quantize(op.input_value(0), np.float32(conv.input), -128, 127, 256))
        rank = len(op.input_value(1).get_partial_shape())
        scale = np.asarray(conv.weight, np.float32)
        if scale.size > 1:
            scale = scale.reshape([-1 if d == conv.axis else 1 for d in range(rank)])
        op.input(1).replace_source_output(fake_quantize(op.input_value(1), scale, -127, 127, 255))
    model.validate_nodes_and_infer_types()
    return len(table.convs)
