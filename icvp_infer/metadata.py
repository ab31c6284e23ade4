"""Keys of the ONNX ``metadata_props`` that the exporter writes and the runtime reads.

The runtime never guesses the model's contract from shapes or node names.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

PREFIX = "icvp."
VARIANT = PREFIX + "variant"
MAX_DISP = PREFIX + "max_disp"
PAD_MULTIPLE = PREFIX + "pad_multiple"
INPUT = PREFIX + "input"
OUTPUT = PREFIX + "output"
CONFIG = PREFIX + "config"
VERSION = PREFIX + "package_version"
SOURCE_SHA256 = PREFIX + "source_sha256"
TRAINED = PREFIX + "trained"
PRECISION = PREFIX + "precision"
BATCH = PREFIX + "batch"
TRAINING_INFO = PREFIX + "training"
REGRESSION = PREFIX + "regression"
OPTIONS = PREFIX + "options"
#: How the weights are stored: float32, or float16 (rounded, read back to float32 by Casts).
WEIGHTS = PREFIX + "weights"
FLOAT32_WEIGHTS, FLOAT16_WEIGHTS = "float32", "float16"
#: The int8 scales of the 3D network's top-level convolutions (JSON, ``icvp_infer.int8.Int8Table``),
#: in a graph calibrated for precision ``int8``.
INT8_TOP = PREFIX + "int8_top"

INPUT_CONTRACT = "left,right: float32 (N, 3, H, W), RGB, 0..255; H, W multiples of icvp.pad_multiple"
#: The graph's output names: the disparity, and the optional confidence (GraphOptions.confidence).
DISPARITY, CONFIDENCE = "disparity", "confidence"
OUTPUT_CONTRACT = "disparity: float32 (N, 1, H, W), pixels of the input resolution, >= 0"
#: Added to OUTPUT_CONTRACT where the graph has the confidence output (GraphOptions.confidence).
CONFIDENCE_CONTRACT = "confidence: float32 (N, 1, H, W), in (0, 1], the probability within the regression window"
SOFT_ARGMAX = "soft-argmax"  # the authors' regression over all disparity planes
REQUIRED = (VARIANT, MAX_DISP, PAD_MULTIPLE, INPUT)


@dataclass(frozen=True)
class ModelInfo:
    """What the runtime needs to know about an exported ICVP graph."""

    variant: str
    max_disp: int
    pad_multiple: int
    trained: bool
    precision: str
    props: dict[str, str]

    @classmethod
    def from_props(cls, props: dict[str, str]) -> ModelInfo:
        missing = [k for k in REQUIRED if k not in props]
        if missing:
            raise ValueError(f"not an ICVP graph: metadata lacks {', '.join(missing)}")
        numbers = {}
        for key in (MAX_DISP, PAD_MULTIPLE):
            try:
                numbers[key] = int(props[key])
            except ValueError:
                raise ValueError(f"not an ICVP graph: {key} is {props[key]!r}, not an integer") from None
            if numbers[key] <= 0:
                raise ValueError(f"not an ICVP graph: {key} must be positive, got {numbers[key]}")
        return cls(
            variant=props[VARIANT],
            max_disp=numbers[MAX_DISP],
            pad_multiple=numbers[PAD_MULTIPLE],
            trained=props.get(TRAINED, "true") == "true",
            precision=props.get(PRECISION, "fp32"),
            props=dict(props),
        )

    @property
    def regression(self) -> str:
        """``soft-argmax`` (the authors') or ``soft-argmax within R px of the argmax``."""
        return self.props.get(REGRESSION, SOFT_ARGMAX)

    @property
    def config(self) -> dict[str, object]:
        return json.loads(self.props.get(CONFIG, "{}"))

    @property
    def options(self) -> dict[str, object]:
        """The graph's ``GraphOptions`` (empty for graphs exported before they were recorded)."""
        return json.loads(self.props.get(OPTIONS, "{}"))
