from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures"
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
