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

from .limits import cpu_model_and_flags

RULES_PATH = Path(__file__).with_name("memory_rules.json")


#: The rules of OpenVINO bf16 on a CPU that computes bf16 with AVX512-BF16 and has no AMX (AMD
#: Zen 4 and 5, Intel Cooper Lake): its kernels take less memory than AMX's (the bundled model
#: at 1104x1920: 1483 MB on a Zen 5 EPYC, 2013 MB on a Xeon with AMX), so it has rules of its
#: own. ``openvino-bf16`` is the AMX rule, used too where the CPU's flags cannot be read.
BF16_WITHOUT_AMX = "openvino-bf16-avx512"

#: Every key of the CPU engines' rules: what ``engine_key`` gives on some CPU.
CPU_ENGINE_KEYS = ("openvino-f32", "openvino-bf16", BF16_WITHOUT_AMX, "onnxruntime")


def engine_key(engine: str, precision: str) -> str:
    """The rules' key of an engine on this CPU: ``openvino-bf16`` (AMX, or flags unread),
    ``openvino-bf16-avx512`` (``BF16_WITHOUT_AMX``), ``openvino-f32`` (also for ``int8``) or
    ``onnxruntime`` (ONNX Runtime CPU)."""
    if engine != "openvino":
        return engine
    if precision == "int8":  # f32 with int8 convolutions at the top level: below the f32 rule (880 against 947 MB)
        return "openvino-f32"
    return BF16_WITHOUT_AMX if precision == "bf16" and _bf16_without_amx() else f"openvino-{precision}"


def same_engine_keys(keys: set[str] | None) -> set[str] | None:
    """Every key of ``CPU_ENGINE_KEYS`` of the engines ``keys`` name: what a CPU of any kind may
    have where these do (OpenVINO's precision, and so its key, follows the CPU; ONNX Runtime has
    one). None where ``keys`` is None or empty (unknown)."""
    if not keys:
        return None
    engines = {key.split("-")[0] for key in keys}  # the engine before the precision: engine_key's names
    return {key for key in CPU_ENGINE_KEYS if key.split("-")[0] in engines}


def _bf16_without_amx() -> bool:
    flags = set(cpu_model_and_flags()[1])
    return "avx512_bf16" in flags and "amx_bf16" not in flags


@dataclass(frozen=True)
class MemoryRule:
    """``base_mb + H * W / 1e6 * (mb_per_mpx + mb_per_mpx_disp * D)`` MB (see the module)."""

    base_mb: float
    mb_per_mpx: float
    mb_per_mpx_disp: float

    def estimate_mb(self, height: int, width: int, max_disp: int, batch: int = 1) -> float:
        """Peak MB for a padded (batch, 3, height, width) input."""
        return self.base_mb + batch * height * width / 1e6 * (self.mb_per_mpx + self.mb_per_mpx_disp * max_disp)


#: What computing the confidence output adds to a rule, by engine: (MB, MB per megapixel of
#: padded input). OpenVINO bf16 without AMX, the bundled model (2026-12-25, 2-core AMD EPYC Zen 5,
#: ``StereoMatcher`` in fresh processes, peak RSS above the level before the matcher, with and
#: without it): +31, +61 and +135 MB at 540x960, 768x1248 and 1080x1920, about 64 MB per
#: megapixel, which the tight rule of that kind does not hold (1708 MB against 1636 at 1080x1920
#: with the constant alone). OpenVINO f32 there: -64, -73 and -63 MB (OpenVINO packs each graph's
#: tensors into one arena, so the difference need not be positive or smooth); earlier graphs
#: added up to +137 MB at 768x1248 (Zen 3, before the two-pass regression). 50 MB + 64 MB per
#: megapixel covers every one of these.
#: ONNX Runtime CPU computes every output whatever is fetched: no change.
CONFIDENCE_MB = {"openvino": (50.0, 64.0)}


def with_confidence(rule: MemoryRule, engine: str) -> MemoryRule:
    """``rule`` for a run that also computes the confidence output on ``engine``."""
    fixed, per_mpx = CONFIDENCE_MB.get(engine, (0.0, 0.0))
    return MemoryRule(rule.base_mb + fixed, rule.mb_per_mpx + per_mpx, rule.mb_per_mpx_disp)


#: ``scale="auto"`` on OpenVINO keeps the compiled model of its probe (the pair at a quarter of
#: its size) beside the match's (``backends.OPENVINO_CACHED_SHAPES``): it holds the rule's
#: variable part at the probe's size and this many MB more of its own. The bundled ``small``
#: model, bf16, 2-core AMD EPYC Zen 5: peak 109 / 158 MB above scale 1's at 540x960 / 1080x1920,
#: 87 / 83 MB beyond the probe's term. ONNX Runtime keeps no model per shape: nothing is held.
AUTO_PROBE_MB = {"openvino": 90.0}


#: An fp16 graph on ONNX Runtime CPU holds both widths around the casts to its float32 layers:
#: the bundled ``small`` model's peak above the loaded model was 1.41x its float32 graph's at
#: 288x576 and 540x960 (406 / 1266 against 288 / 899 MB; 2-core AMD EPYC, one run each), so the
#: float32 rule's variable part is scaled by this. OpenVINO computes an fp16 graph in f32
#: (+3 to +9 %, within its f32 rule); GPUs have no rule.
FP16_ONNXRUNTIME_FACTOR = 1.45


@cache
def _rules() -> dict[str, dict]:
    return json.loads(RULES_PATH.read_text()) if RULES_PATH.is_file() else {}


def rule_for(variant: str | None, engine: str, precision: str, bound: str = "upper",
             key: str | None = None) -> MemoryRule | None:
    """The measured rule of a preset on an engine (for bf16, of this CPU's kind, ``engine_key``,
    or of ``key``'s where it runs on another machine, ``engine_key`` there; the AMX rules stand
    in where a CPU without AMX has none of its own); for other
    configurations (``variant`` None or not a preset) the largest of the presets' rules on that
    engine (an upper bound for anything not wider than ``paper`` or ``general``), or with
    ``bound="lower"`` a floor: the smallest of the presets' rules, each scaled down until it is
    under all of its measured peaks (a rule is above them). None where nothing was measured (GPU
    providers). An fp16 graph on ONNX Runtime: the float32 rule scaled
    (``FP16_ONNXRUNTIME_FACTOR``)."""
    key = key or engine_key(engine, precision)
    rules = _rules_of(key) or (_rules_of("openvino-bf16") if key == BF16_WITHOUT_AMX else {})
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


def _rules_of(key: str) -> dict[str, dict]:
    """Preset -> stored rule, of one engine key."""
    return {k.split("/")[0]: v for k, v in _rules().items() if k.endswith("/" + key)}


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
