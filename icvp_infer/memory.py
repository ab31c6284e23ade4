"""Peak-memory rule of an ICVP graph on a CPU engine, measured by ``benchmarks/memory_rule.py``.

Peak resident memory of one inference (model load and compilation included), for padded input
H x W and max disparity D: ``base + H * W / 1e6 * (per_mpx + per_mpx_disp * D)`` MB. The 2D
features grow with H * W, the cost volumes with H * W * D. Each rule is the tightest of that
form that no peak measured for it is above. A batch (the left-right check runs two pairs)
multiplies the variable part.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

RULES_PATH = Path(__file__).with_name("memory_rules.json")


def engine_key(engine: str, precision: str) -> str:
    """``openvino-bf16``, ``openvino-f32`` or ``onnxruntime`` (ONNX Runtime CPU)."""
    return f"openvino-{precision}" if engine == "openvino" else engine


@dataclass(frozen=True)
class MemoryRule:
    """``base_mb + H * W / 1e6 * (mb_per_mpx + mb_per_mpx_disp * D)`` MB (see the module)."""

    base_mb: float
    mb_per_mpx: float
    mb_per_mpx_disp: float

    def estimate_mb(self, height: int, width: int, max_disp: int, batch: int = 1) -> float:
        """Peak MB for a padded (batch, 3, height, width) input."""
        return self.base_mb + batch * height * width / 1e6 * (self.mb_per_mpx + self.mb_per_mpx_disp * max_disp)


#: What computing the confidence output adds to a rule's ``base_mb``, by engine. OpenVINO f32,
#: the bundled ``small`` model at D = 192 (2-core AMD EPYC, peak RSS in fresh processes, with
#: and without it): -2, +7, +67, +137 and +27 MB at 288x480, 384x768, 576x960, 768x1248 and
#: 1152x1920 (OpenVINO packs each graph's tensors into one arena, so the difference is not
#: smooth); with it, the peaks exceed the ``small`` rule by at most 48 MB, so a constant covers
#: them. (Before the normaliser moved into the first pass over the planes, the output added
#: +96, +300 and +529 MB at three of these sizes.) With the two-pass windowed regression
#: (2026-12-21, 2-core AMD EPYC Zen 5, ``StereoMatcher`` in fresh processes): bf16 +34 and +63
#: MB at 576x960 and 768x1248, f32 -62 and -69 MB; the peaks with it stay hundreds of MB under
#: the bf16 rules and under the f32 rule plus this constant (859 against 958 MB at 576x960; 990 with
#: the rule of 2026-12-25).
#: ONNX Runtime CPU computes every output whatever is fetched: no change.
CONFIDENCE_MB = {"openvino": 50.0}


def with_confidence(rule: MemoryRule, engine: str) -> MemoryRule:
    """``rule`` for a run that also computes the confidence output on ``engine``."""
    return MemoryRule(rule.base_mb + CONFIDENCE_MB.get(engine, 0.0), rule.mb_per_mpx, rule.mb_per_mpx_disp)


#: An fp16 graph on ONNX Runtime CPU holds both widths around the casts to its float32 layers:
#: the bundled ``small`` model's peak above the loaded model was 1.41x its float32 graph's at
#: 288x576 and 540x960 (406 / 1266 against 288 / 899 MB; 2-core AMD EPYC, one run each), so the
#: float32 rule's variable part is scaled by this. OpenVINO computes an fp16 graph in f32
#: (+3 to +9 %, within its f32 rule); GPUs have no rule.
FP16_ONNXRUNTIME_FACTOR = 1.45


@cache
def _rules() -> dict[str, dict]:
    return json.loads(RULES_PATH.read_text()) if RULES_PATH.is_file() else {}


def rule_for(variant: str | None, engine: str, precision: str, bound: str = "upper") -> MemoryRule | None:
    """The measured rule of a preset on an engine; for other configurations (``variant`` None
    or not a preset) the largest of the presets' rules on that engine (an upper bound for
    anything not wider than ``paper`` or ``general``), or with ``bound="lower"`` a floor: the
    smallest of the presets' rules, each scaled down until it is under all of its measured peaks
    (a rule is above them). None where nothing was measured (GPU providers). An fp16 graph on
    ONNX Runtime: the float32 rule scaled (``FP16_ONNXRUNTIME_FACTOR``)."""
    key = engine_key(engine, precision)
    rules = {k.split("/")[0]: v for k, v in _rules().items() if k.endswith("/" + key)}
    if not rules:
        return None
    fields = ("base_mb", "mb_per_mpx", "mb_per_mpx_disp")
    if variant in rules:
        rule = MemoryRule(*(rules[variant][f] for f in fields))
    elif bound == "upper":
        rule = MemoryRule(*(max(r[f] for r in rules.values()) for f in fields))
    else:
        floors = [_under_its_peaks(MemoryRule(*(r[f] for f in fields)), r["points"]) for r in rules.values()]
        rule = MemoryRule(*(min(getattr(f, name) for f in floors) for name in fields))
    if engine == "onnxruntime" and precision == "fp16" and bound == "upper":
        return MemoryRule(rule.base_mb, rule.mb_per_mpx * FP16_ONNXRUNTIME_FACTOR,
                          rule.mb_per_mpx_disp * FP16_ONNXRUNTIME_FACTOR)
    return rule


def _under_its_peaks(rule: MemoryRule, points: list) -> MemoryRule:
    """``rule`` scaled by the smallest ratio of a measured peak (h, w, d, MB) to its estimate."""
    shrink = min([1.0] + [peak / rule.estimate_mb(h, w, d) for h, w, d, peak in points])
    return MemoryRule(rule.base_mb * shrink, rule.mb_per_mpx * shrink, rule.mb_per_mpx_disp * shrink)


def parse_max_memory(text: str | None) -> float | str | None:
    """``None`` (check only), ``"auto"`` (fit what is available) or a budget in MB (``4000``,
    ``4000MB``, ``4GB``). ValueError otherwise."""
    if text is None or text == "auto":
        return text
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*(MB|M|GB|G)?\s*", text, flags=re.IGNORECASE)
    if not m or float(m.group(1)) <= 0:
        raise ValueError(f"max-memory must be auto or a size in MB or GB (e.g. 4000, 4GB), got {text!r}")
    return float(m.group(1)) * (1024 if (m.group(2) or "").upper().startswith("G") else 1)
