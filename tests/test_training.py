"""The default model's training data: generated scenes have exact ground truth; the second test pair."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from icvp_infer.io import read_image, read_pfm
from training.prepare_aloe import third_size
from training.scenes import SceneConfig, SceneGenerator

ALOE = Path(__file__).resolve().parents[1] / "data" / "middlebury2006_aloe_third"


def _photo() -> list[np.ndarray]:
    """A stand-in photograph (smooth colour noise) so the test needs no scikit-image."""
    rng = np.random.default_rng(3)
    small = rng.integers(0, 256, (40, 60, 3)).astype(np.float32)
    return [cv2.resize(small, (600, 400), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)]


def _warp_error(left: np.ndarray, right: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """|left(x) - right(x - disp)| per pixel (grey levels), NaN where x - disp leaves the image."""
    h, w = disp.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    map_x = xx - disp
    warped = cv2.remap(right.astype(np.float32), map_x, yy, cv2.INTER_LINEAR)
    err = np.abs(warped - left.astype(np.float32)).mean(axis=2)
    err[map_x < 0] = np.nan
    return err


def test_scene_shapes_and_range():
    cfg = SceneConfig(height=64, width=96, max_disp=32)
    left, right, disp = SceneGenerator(cfg, seed=1, photos=_photo()).sample()
    assert left.shape == right.shape == (64, 96, 3) and left.dtype == right.dtype == np.uint8
    assert disp.shape == (64, 96) and disp.dtype == np.float32
    assert np.isfinite(disp).all() and disp.min() >= 0 and disp.max() < 32


def test_near_range_sets_how_near_scenes_are():
    """``near_range`` bounds the nearest layer: small fractions give small disparities."""
    def near_disp(near_range: tuple[float, float]) -> float:  # mean over scenes of the 90th percentile
        cfg = SceneConfig(height=64, width=96, max_disp=64, near_range=near_range)
        gen = SceneGenerator(cfg, seed=3, photos=_photo())
        return float(np.mean([np.percentile(gen.sample()[2], 90) for _ in range(8)]))

    far, near = near_disp((0.1, 0.2)), near_disp((0.7, 0.95))
    assert far < 0.2 * 64 + 4 and near > 2 * far + 10, (far, near)


def test_ground_truth_is_exact_for_a_single_plane():
    """One slanted, textured plane and no augmentation: the right view warped by the ground truth
    reproduces the left view (up to interpolation) better than disparities 0.5 or 2 px off."""
    cfg = SceneConfig(height=64, width=96, max_disp=32, min_layers=0, max_layers=0, augment=False)
    gen = SceneGenerator(cfg, seed=7, photos=_photo())
    for _ in range(8):
        left, right, disp = gen.sample()
        exact = np.nanmedian(_warp_error(left, right, disp))
        half = np.nanmedian(_warp_error(left, right, disp + 0.5))
        off = np.nanmedian(_warp_error(left, right, disp + 2.0))
        assert exact < 2.5 and exact < 0.75 * half and off > 2 * exact + 2.0, (exact, half, off)


def test_ground_truth_is_exact_off_occlusions_with_layers():
    """Many layers (occlusions, thin strips): most pixels match exactly under the ground truth."""
    cfg = SceneConfig(height=96, width=128, max_disp=48, min_layers=6, max_layers=9, augment=False)
    gen = SceneGenerator(cfg, seed=11, photos=_photo())
    left, right, disp = gen.sample()
    err = _warp_error(left, right, disp)
    good = np.nanmean(err < 4.0)
    assert good > 0.8, good
    assert np.nanmean(_warp_error(left, right, disp + 3.0) < 4.0) < good - 0.2


def test_third_size_block_mean():
    image = np.arange(6 * 9 * 3, dtype=np.uint8).reshape(6, 9, 3)
    small = third_size(image)
    assert small.shape == (2, 3, 3)
    assert small[1, 2, 0] == np.rint(image[3:6, 6:9, 0].mean())


@pytest.mark.skipif(not ALOE.is_dir(), reason="data/ not present")
def test_second_test_pair_is_consistent():
    """The committed Aloe pair: sizes agree, ground truth in range, and it explains the images."""
    left, right = read_image(ALOE / "left.png"), read_image(ALOE / "right.png")
    disp = read_pfm(ALOE / "disp.pfm")
    meta = json.loads((ALOE / "meta.json").read_text())
    assert left.shape == right.shape == (*meta["size_hw"], 3) and disp.shape == tuple(meta["size_hw"])
    valid = np.isfinite(disp)
    assert 0.9 < valid.mean() < 1.0
    assert disp[valid].min() == pytest.approx(meta["disp_range"][0], abs=0.01)
    gt = np.where(valid, disp, 0).astype(np.float32)
    exact = np.nanmedian(np.where(valid, _warp_error(left, right, gt), np.nan))
    shifted = np.nanmedian(np.where(valid, _warp_error(left, right, gt + 2.0), np.nan))
    assert exact < 0.5 * shifted, (exact, shifted)


def _train(monkeypatch: pytest.MonkeyPatch, *args: str) -> dict:
    """Run the trainer for a fraction of a second on 48x96 scenes; returns its checkpoint."""
    torch = pytest.importorskip("torch")
    from training import train

    monkeypatch.setattr(train, "load_photographs", _photo)
    monkeypatch.setattr("sys.argv", ["train", "--minutes", "0.002", "--height", "48", "--width", "96",
                                     "--max-disp", "48", "--batch", "1", "--threads", "1", *args])
    train.main()
    out = Path(args[args.index("--out") + 1])
    return torch.load(out / "last.pt", weights_only=True)


def test_fine_tune_records_the_training_it_started_from(monkeypatch, tmp_path):
    first = _train(monkeypatch, "--out", str(tmp_path / "a"))
    assert first["step"] >= 1 and first["prior"] == {"steps": 0, "elapsed_s": 0.0}
    assert set(first) >= {"model_state_dict", "epoch", "optimizer"}  # the authors' format

    tuned = _train(monkeypatch, "--out", str(tmp_path / "b"), "--init", str(tmp_path / "a" / "last.pt"))
    assert tuned["prior"] == {"steps": first["step"], "elapsed_s": first["elapsed_s"]}

    resumed = _train(monkeypatch, "--out", str(tmp_path / "b"), "--resume")
    assert resumed["prior"] == tuned["prior"] and resumed["step"] > tuned["step"]

    chained = _train(monkeypatch, "--out", str(tmp_path / "c"), "--init", str(tmp_path / "b" / "last.pt"))
    assert chained["prior"]["steps"] == first["step"] + resumed["step"]
    log = [json.loads(line) for line in (tmp_path / "b" / "log.txt").read_text().splitlines()]
    assert [e["done"] for e in log if "done" in e] == [True, True] and all(e["val_epe"] > 0 for e in log
                                                                          if "val_epe" in e)
