"""Torch side of icvp-infer: the ICVP model, checkpoint loading and ONNX export.

Installed as ``icvp_infer.export``; needs the ``export`` extra (torch, onnx).
"""

if __name__ != "icvp_infer.export":  # installed under icvp_infer; not a top-level package
    raise ImportError("this folder is the package icvp_infer.export: install the project (pip install -e .) and "
                      "import icvp_infer.export")

try:  # onnx itself is imported where it is used
    import torch  # noqa: F401
except ImportError:
    raise ImportError("icvp_infer.export needs torch (the export extra): pip install \"icvp-infer[export]\"",
                      name="torch") from None

from icvp_infer.config import GENERAL, PAPER, PRESETS, SMALL, TINY, GraphOptions, ICVPConfig, get_preset

from .checkpoint import CheckpointError, float16_state_dict, infer_config, load_checkpoint, load_state_dict
from .model import ICVP, build_model, count_parameters

__all__ = [
    "CheckpointError", "GENERAL", "GraphOptions", "ICVP", "ICVPConfig", "PAPER", "PRESETS", "SMALL", "TINY",
    "build_model", "count_parameters", "float16_state_dict", "get_preset", "infer_config", "load_checkpoint",
    "load_state_dict",
]

from .onnx_export import (  # noqa: E402
    ExportCheck,
    ExportError,
    ExportReport,
    ExportRuntimeError,
    ExportShapeError,
    ExportValidationError,
    export_onnx,
    output_names,
    sha256_file,
)

__all__ += ["ExportCheck", "ExportError", "ExportReport", "ExportRuntimeError", "ExportShapeError",
            "ExportValidationError", "export_onnx", "output_names", "sha256_file"]
