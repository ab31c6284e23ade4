from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures"
_CACHES: list[Path] = []


def pytest_configure(config) -> None:
    """The engines' caches (OpenVINO's compiled models, TensorRT's engines) in one folder per
    run, for the subprocesses too: the suite neither reads what an earlier run left in the
    user's ~/.cache nor leaves anything there."""
    import os
    import tempfile

    from icvp_infer.backends import OPENVINO_CACHE_ENV, TENSORRT_CACHE_ENV

    folder = Path(tempfile.mkdtemp(prefix="icvp-test-caches-"))
    _CACHES.append(folder)
    os.environ[OPENVINO_CACHE_ENV] = str(folder / "openvino")
    os.environ[TENSORRT_CACHE_ENV] = str(folder / "tensorrt")


def pytest_unconfigure(config) -> None:
    import shutil

    for folder in _CACHES:
        shutil.rmtree(folder, ignore_errors=True)
MANIFEST = json.loads((FIXTURES / "manifest.json").read_text())
REFERENCE_MAX_DISP = MANIFEST["max_disp"]


def read_rgb(path: Path) -> np.ndarray:
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_COLOR)[:, :, ::-1].copy()


@pytest.fixture(scope="session")
def reference_pair() -> tuple[np.ndarray, np.ndarray]:
    """The reference 96x144 pair as (H, W, 3) uint8 RGB."""
    return read_rgb(FIXTURES / "left.png"), read_rgb(FIXTURES / "right.png")


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return FIXTURES


@pytest.fixture(scope="session")
def reference_onnx(tmp_path_factory) -> dict[str, Path]:
    """The reference checkpoints exported to ONNX once per session (max disparity 96)."""
    pytest.importorskip("torch")
    from icvp_infer.export import export_onnx, load_checkpoint

    folder = tmp_path_factory.mktemp("reference_onnx")
    out = {}
    for variant, spec in MANIFEST["variants"].items():
        model = load_checkpoint(FIXTURES / spec["checkpoint"], max_disp=REFERENCE_MAX_DISP)
        out[variant] = folder / f"{variant}.onnx"
        export_onnx(model, out[variant], verify=False)
    return out


@pytest.fixture(scope="session")
def confidence_export(tmp_path_factory):
    """The reference ``paper`` checkpoint with the windowed regression (4 px) and the confidence
    output, exported and validated on every engine once per session: the ``ExportReport``
    (``.path`` is the graph)."""
    pytest.importorskip("torch")
    from icvp_infer.export import GraphOptions, export_onnx, load_checkpoint

    path = tmp_path_factory.mktemp("confidence_onnx") / "paper_confidence.onnx"
    model = load_checkpoint(FIXTURES / "paper_small.pt", max_disp=REFERENCE_MAX_DISP,
                            options=GraphOptions(regression_window=4, confidence=True))
    return export_onnx(model, path)


@pytest.fixture(scope="session")
def model(reference_onnx) -> str:
    """The small ``general`` reference graph: the CLI tests' model (fast, max disparity 96)."""
    return str(reference_onnx["general"])


LEFT, RIGHT = str(FIXTURES / "left.png"), str(FIXTURES / "right.png")


def invoke_infer(*args):
    """``icvp-infer`` in process (Typer's CliRunner), every argument as a string."""
    from typer.testing import CliRunner

    from icvp_infer.cli.infer import app

    return CliRunner().invoke(app, [str(a) for a in args])


def write_rgb(path: Path, rgb: np.ndarray) -> Path:
    import cv2

    cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1]))
    return path


def write_png_declaring(path: Path, width: int, height: int, dtype=np.uint8) -> Path:
    """A valid 8x8 PNG whose header (IHDR, its CRC mended) declares ``width`` x ``height``: a
    file of a few bytes that OpenCV refuses before decoding when that is over its pixel limit."""
    import struct
    import zlib

    import cv2

    data = bytearray(cv2.imencode(".png", np.zeros((8, 8), dtype))[1].tobytes())
    struct.pack_into(">II", data, 16, width, height)  # after the signature (8), IHDR's length and type (8)
    struct.pack_into(">I", data, 29, zlib.crc32(bytes(data[12:29])))  # over IHDR's type and 13 bytes of data
    path.write_bytes(bytes(data))
    return path
