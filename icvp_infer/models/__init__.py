"""Model files shipped inside the package (the default model)."""

from __future__ import annotations

import os
from pathlib import Path

BUNDLED_DIR = Path(__file__).parent
DEFAULT_MODEL_NAME = "icvp_small_synthetic.onnx"
#: Its weights in the authors' checkpoint format, beside it (what training/package.py exported).
DEFAULT_CHECKPOINT_NAME = Path(DEFAULT_MODEL_NAME).stem + ".pt"
#: Its card (how it was trained, its regression, its statement), beside it.
DEFAULT_CARD_NAME = Path(DEFAULT_MODEL_NAME).stem + ".json"
ENV_VAR = "ICVP_MODEL"


def bundled_model() -> Path | None:
    path = BUNDLED_DIR / DEFAULT_MODEL_NAME
    return path if path.is_file() else None


def default_model() -> tuple[Path | None, str]:
    """The model to use without --model: ``$ICVP_MODEL``, else the bundled one.
    Returns (path or None, where it came from)."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env), f"${ENV_VAR}"
    path = bundled_model()
    return (path, "bundled default") if path else (None, "none")


def resolve_model(path: str | os.PathLike[str] | None) -> tuple[Path, str]:
    """``path`` if given, else ``default_model()``; (path, where it came from). ModelError when
    there is none."""
    from ..errors import ModelError

    if path is not None:
        return Path(path), "--model"
    found, source = default_model()
    if found is None:
        raise ModelError(f"no model: pass --model M.onnx, set ${ENV_VAR}, or export one with "
                         "`icvp-export CHECKPOINT -o M.onnx`")
    return found, source
