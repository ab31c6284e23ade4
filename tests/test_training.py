"""The default model's training data: generated scenes have exact ground truth; the second test pair."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from icvp_infer.io import read_image, read_pfm
from training.prepare_aloe import third_size
from training.scenes import Layer, SceneConfig, SceneGenerator

ALOE = Path(__file__).resolve().parents[1] / "data" / "middlebury2006_aloe_third"
#: Layered scenes of textured matte layers only: the ones a warp test can check everywhere.
TEXTURED = {"driving": 0.0, "plain": 0.0, "glossy": 0.0, "large_plain": 0.0}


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
    cfg = SceneConfig(height=64, width=96, max_disp=32, min_layers=0, max_layers=0, augment=False, **TEXTURED)
    gen = SceneGenerator(cfg, seed=7, photos=_photo())
    for _ in range(8):
        left, right, disp = gen.sample()
        exact = np.nanmedian(_warp_error(left, right, disp))
        half = np.nanmedian(_warp_error(left, right, disp + 0.5))
        off = np.nanmedian(_warp_error(left, right, disp + 2.0))
        # 4 grey levels: the right view is interpolated once when rendered and once when warped back
        assert exact < 4.0 and exact < 0.75 * half and off > 2 * exact + 2.0, (exact, half, off)


def _visible(disp: np.ndarray, disp_right: np.ndarray) -> np.ndarray:
    """Left pixels the right view sees: the right disparity at x - d is d (within 1 px)."""
    h, w = disp.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    seen = cv2.remap(disp_right, xx - disp, yy, cv2.INTER_NEAREST, borderValue=-1)
    return (np.abs(seen - disp) < 1.0) & (xx - disp >= 0)


def test_nearest_surface_wins_in_both_views():
    """Z-buffer: two crossing planes, either drawing order; each view shows the nearer one."""
    cfg = SceneConfig(height=32, width=64, max_disp=32, augment=False)
    gen = SceneGenerator(cfg, seed=0, photos=_photo())
    h, lw = 32, 64 + 32
    full = np.ones((h, lw), np.float32)
    flat = Layer(np.full((h, lw, 3), 50, np.float32), full, (10.0, 0.0, 0.0))
    slanted = Layer(np.full((h, lw, 3), 200, np.float32), full, (4.0, 0.2, 0.0))  # crosses d = 10 at x = 30
    yy, xx = np.mgrid[0:h, 0:64].astype(np.float32)
    for layers in ([flat, slanted], [slanted, flat]):
        left, right, disp, disp_right = gen.render(layers)
        np.testing.assert_allclose(disp, np.maximum(10.0, 4.0 + 0.2 * xx), atol=1e-4)
        off_tie = np.abs(4.0 + 0.2 * xx - 10.0) > 1e-3
        assert (left[..., 0] == np.where(4.0 + 0.2 * xx > 10.0, 200, 50))[off_tie].all()
        # right view: the slanted plane at right x has d = (4 + 0.2 x_r) / 0.8
        np.testing.assert_allclose(disp_right, np.maximum(10.0, (4.0 + 0.2 * xx) / 0.8), atol=1e-3)


def test_driving_scenes_are_exact_where_visible():
    """Road scenes (ground plane, walls, poles, cars, sky): where the right view sees a left pixel,
    the right view warped by the ground truth reproduces it; the ground recedes to a horizon."""
    cfg = SceneConfig(height=96, width=160, max_disp=64, augment=False, driving=1.0, plain=0.0, glossy=0.0)
    gen = SceneGenerator(cfg, seed=5, photos=_photo())
    exact, shifted = [], []
    for _ in range(4):
        left, right, disp, disp_right = gen.render(gen.layers())
        assert np.isfinite(disp).all() and disp.min() >= 0 and disp.max() < 63
        visible = _visible(disp, disp_right)
        err = _warp_error(left, right, disp)[visible]
        # below 4 grey levels off the edges of strongly slanted, aliased textures (walls)
        assert visible.mean() > 0.5 and np.nanmedian(err) < 1.5 and np.nanmean(err < 4.0) > 0.75
        exact.append(np.nanmedian(err))
        shifted.append(np.nanmedian(_warp_error(left, right, disp + 3.0)[visible]))
        rows = np.median(disp, axis=1)
        assert rows[-1] > rows[len(rows) // 4] + 5  # the bottom of the image is the nearest ground
    assert np.mean(shifted) > 2 * np.mean(exact) + 1.0, (exact, shifted)


def test_layered_scenes_are_exact_where_visible():
    """Layered scenes with thin structures in front: exact on every pixel the right view sees."""
    cfg = SceneConfig(height=96, width=128, max_disp=48, min_layers=6, max_layers=9, augment=False,
                      thin_front=1.0, **TEXTURED)
    gen = SceneGenerator(cfg, seed=2, photos=_photo())
    for _ in range(4):
        left, right, disp, disp_right = gen.render(gen.layers())
        visible = _visible(disp, disp_right)
        err = _warp_error(left, right, disp)[visible]
        assert np.nanmedian(err) < 3.0 and np.nanmean(err < 4.0) > 0.8
        assert np.nanmedian(_warp_error(left, right, disp + 3.0)[visible]) > np.nanmedian(err) + 5.0


def test_thin_structures_reach_large_disparities():
    """With far layers only (near_range 0.15..0.3), the thin structure in front lies at 0.4..0.97 x
    max disparity, and it is thin: most of it is within 3 px of its edge."""
    cfg = SceneConfig(height=96, width=160, max_disp=96, near_range=(0.15, 0.3), thin_front=1.0, driving=0.0)
    gen = SceneGenerator(cfg, seed=4, photos=_photo())
    found = 0
    for _ in range(8):
        near = gen.sample()[2] > 0.35 * 96
        if near.sum() > 20:
            found += 1
            eroded = cv2.erode(near.astype(np.uint8), np.ones((7, 7), np.uint8))
            assert eroded.sum() < 0.5 * near.sum()
    assert found >= 4


def test_large_untextured_objects():
    """``large_plain`` scenes: 1..3 large objects on a background, all untextured or of low
    contrast (little image gradient), the objects covering a good part of the view."""
    cfg = SceneConfig(height=96, width=160, max_disp=64, augment=False, driving=0.0, thin_front=0.0,
                      large_plain=1.0)
    gen = SceneGenerator(cfg, seed=6, photos=_photo())
    cover, gradient = [], []
    for _ in range(8):
        layers = gen.layers()
        assert 2 <= len(layers) <= 4
        left, right, disp, disp_right = gen.render(layers)
        assert np.isfinite(disp).all() and disp.min() >= 0 and disp.max() < 63
        objects = np.any([layer.mask[:, :160] > 0 for layer in layers[1:]], axis=0)
        cover.append(objects.mean())
        grey = left.mean(axis=2)
        gradient.append(np.median(np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))))
    assert np.mean(cover) > 0.25 and np.median(gradient) < 8.0, (cover, gradient)


def test_specular_highlight_follows_its_own_disparity():
    """A glossy plane: the highlight changes the views, not the ground truth, and it sits at a
    smaller disparity than the surface under it (0.2..1.0 x), so on other surface points."""
    cfg = SceneConfig(height=64, width=128, max_disp=64, augment=False)
    h, lw = 64, 128 + 64
    full = np.ones((h, lw), np.float32)
    texture = np.full((h, lw, 3), 40, np.float32)
    for seed in range(4):
        matte = SceneGenerator(cfg, seed=seed, photos=_photo()).render([Layer(texture, full, (30.0, 0.0, 0.0))])
        glossy = SceneGenerator(cfg, seed=seed, photos=_photo()).render(
            [Layer(texture, full, (30.0, 0.0, 0.0), gloss=150.0)])
        np.testing.assert_array_equal(glossy[2], matte[2])
        bump_l, bump_r = (glossy[i][..., 0] - matte[i][..., 0] for i in (0, 1))
        assert bump_l.max() > 50 and bump_r.max() > 50
        x_l = np.unravel_index(bump_l.argmax(), bump_l.shape)[1]
        x_r = np.unravel_index(bump_r.argmax(), bump_r.shape)[1]
        if 0 < x_r < 127:  # peak inside the right view
            assert 0.2 * 30 - 1 <= x_l - x_r <= 30 + 1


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


def test_fine_tune_records_the_training_it_started_from(monkeypatch, tmp_path, capsys):
    first = _train(monkeypatch, "--out", str(tmp_path / "a"))
    assert "--batch 2 trains about twice" in capsys.readouterr().err  # the tests train at batch 1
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


#: The trainer with the stand-in photograph, in a process of its own (arguments after the script's).
_TRAIN_IN_A_SUBPROCESS = """
import sys
from tests.test_training import _photo
from training import train
train.load_photographs = _photo
sys.argv = ["train", "--minutes", "0.002", "--height", "48", "--width", "96", "--max-disp", "48", "--batch", "1",
            "--threads", "1", *sys.argv[1:]]
train.main()
"""


def test_scene_workers_feed_the_trainer(tmp_path):
    """``--workers 1``: scenes come from a DataLoader process; the checkpoint holds CPU weights.
    In a subprocess: the DataLoader leaves a SIGCHLD handler in the process that ran it, and after
    OpenVINO had run in this one, a later child's exit crashed it there (SIGSEGV)."""
    torch = pytest.importorskip("torch")
    root = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, "-c", _TRAIN_IN_A_SUBPROCESS, "--out", str(tmp_path / "w"), "--workers",
                          "1"], capture_output=True, text=True, cwd=root, env={**os.environ, "PYTHONPATH": str(root)},
                         timeout=300)
    assert run.returncode == 0, run.stderr
    ck = torch.load(tmp_path / "w" / "last.pt", weights_only=True)
    assert ck["step"] >= 1 and all(v.device.type == "cpu" for v in ck["model_state_dict"].values())


def test_gpu_visit_script_runs_end_to_end(tmp_path: Path):
    """training/gpu_train.sh, the one-shot device visit, on the CPU: a stand-in nvidia-smi and a
    stand-in scikit-image (one photograph), and arguments after OUT_DIR overriding the recipe's
    device, workers and crop size, and a wider preset, whose weights come back as float16 (under the
    device's 16 MB a file)."""
    torch = pytest.importorskip("torch")
    root = Path(__file__).resolve().parents[1]
    bin_dir, site, out = tmp_path / "bin", tmp_path / "site", tmp_path / "out"
    bin_dir.mkdir()
    (bin_dir / "nvidia-smi").write_text("#!/bin/sh\necho 'stand-in GPU, 0 MiB'\n")
    (bin_dir / "nvidia-smi").chmod(0o755)
    (site / "skimage" / "data").mkdir(parents=True)
    (site / "skimage" / "__init__.py").write_text("")
    cv2.imwrite(str(site / "skimage" / "data" / "photo.png"), _photo()[0][:, :, ::-1])
    run = subprocess.run(["bash", "training/gpu_train.sh", "icvp_infer/models/icvp_small_synthetic.pt", "0.002",
                          str(out), "--device", "cpu", "--workers", "0", "--threads", "1", "--batch", "1",
                          "--height", "48", "--width", "96", "--max-disp", "48", "--preset", "medium"],
                         capture_output=True, text=True, cwd=root, timeout=300,
                         env={**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
                              "PYTHONPATH": str(site)})
    assert run.returncode == 0, run.stderr
    assert (out / "gpu_device.txt").read_text().strip() == "stand-in GPU, 0 MiB"
    assert json.loads((out / "gpu_log.txt").read_text().splitlines()[-1])["done"]
    weights = torch.load(out / "gpu_weights.pt", weights_only=True)
    assert "optimizer" not in weights and "ema_state_dict" not in weights  # small enough to come back
    assert weights["train_args"]["max_disp"] == "48"  # str()ed by the trainer; the override reached the trainer
    averaged = torch.load(out / "gpu_weights_ema.pt", weights_only=True)
    assert averaged["model_state_dict"].keys() == weights["model_state_dict"].keys()
    assert weights["model_state_dict"]["encoder3d_downs.3.0.conv.weight"].shape[0] == 80  # medium
    assert all(v.dtype == torch.float16 for ck in (weights, averaged) for v in ck["model_state_dict"].values()
               if v.is_floating_point())
    assert max((out / name).stat().st_size for name in ("gpu_weights.pt", "gpu_weights_ema.pt")) < 16 * 2**20
    assert sorted(p.name for p in out.iterdir()) == ["gpu_device.txt", "gpu_log.txt", "gpu_weights.pt",
                                                     "gpu_weights_ema.pt"]


def test_selection_rule_guards_every_subset():
    """A candidate better over all scenes ships only if no subset got more than 5 % worse."""
    from training.validate import select

    def scores(layered: float, driving: float) -> dict[str, dict[str, float]]:
        return {"layered": {"epe": layered, "bad_3": 30.0}, "driving": {"epe": driving, "bad_3": 30.0},
                "all": {"epe": (layered + driving) / 2, "bad_3": 29.0 if layered + driving < 20 else 31.0}}

    def pick(results: dict) -> str:
        return select(results, "v1", guard=results)  # the guard set as the deciding one: it holds

    base = {"v1": scores(10.0, 10.0)}
    assert pick({**base, "good": scores(9.5, 9.0), "better": scores(9.0, 8.0)}) == "better"
    assert pick({**base, "lopsided": scores(10.6, 8.0)}) == "v1"  # layered 6 % worse
    assert pick({**base, "worse": scores(10.2, 10.4)}) == "v1"
    assert pick(base) == "v1"


def test_selection_rule_asks_the_objects_subset_to_improve():
    """A candidate better over all scenes ships only if it is also better, in EPE and bad-3, on
    the large untextured objects (the kind the shipped model loses on)."""
    from training.validate import select

    def scores(layered: float, objects: float, objects_bad_3: float) -> dict[str, dict[str, float]]:
        return {"layered": {"epe": layered, "bad_3": 30.0}, "objects": {"epe": objects, "bad_3": objects_bad_3},
                "all": {"epe": (layered + objects) / 2, "bad_3": (30.0 + objects_bad_3) / 2}}

    base = {"v18": scores(8.5, 17.2, 57.2)}
    assert select({**base, "a": scores(8.0, 17.1, 57.0)}, "v18", guard=base | {"a": scores(8.0, 17.1, 57.0)}) == "a"
    # v21's pattern: the total improves through the layered scenes while the objects get worse
    v21 = scores(8.0, 17.3, 57.0)
    assert select({**base, "v21": v21}, "v18", guard=base | {"v21": v21}) == "v18"
    lower_epe_only = scores(8.0, 17.1, 57.5)  # objects EPE lower, bad-3 higher
    assert select({**base, "c": lower_epe_only}, "v18", guard=base | {"c": lower_epe_only}) == "v18"


def test_selection_rule_guards_the_small_validation_set():
    """The 384x768 scores pick; the pick ships only if its EPE over all 192x384 scenes is at most
    5 % above the baseline's there."""
    from training.validate import select

    def scores(epe: float, bad_3: float) -> dict[str, dict[str, float]]:
        return {"layered": {"epe": epe, "bad_3": bad_3}, "all": {"epe": epe, "bad_3": bad_3}}

    large = {"v8": scores(11.0, 41.0), "a": scores(10.5, 40.0), "b": scores(10.8, 40.5)}
    assert select(large, "v8", guard={"v8": scores(8.8, 39.0), "a": scores(9.2, 40.0), "b": scores(8.0, 38.0)}) == "a"
    # "a" picks (lowest 384x768 EPE) but is 6 % worse at 192x384: nothing ships, not the runner-up
    assert select(large, "v8", guard={"v8": scores(8.8, 39.0), "a": scores(9.33, 40.0), "b": scores(8.0, 38.0)}) == "v8"


def test_validation_score_does_not_depend_on_the_batch():
    """Scenes scored two at a time (the fast path) score as one at a time, per subset and overall
    (the bundled weights, so that each prediction depends on its scene)."""
    pytest.importorskip("torch")
    from icvp_infer.models import BUNDLED_DIR, DEFAULT_CHECKPOINT_NAME
    from training.validate import Subset, ValidationSet, scenes, score

    vset = ValidationSet(height=96, width=144, max_disp=48, subsets=(Subset("layered", 3, 7), Subset("driving", 2, 8,
                                                                                                   driving=1.0)))
    data = scenes(vset, photos=_photo())
    checkpoint = str(BUNDLED_DIR / DEFAULT_CHECKPOINT_NAME)
    one, two = score(checkpoint, data, vset, batch=1), score(checkpoint, data, vset, batch=2)
    assert set(one) == {"layered", "driving", "all"} and one["all"]["epe"] > 0
    for name in one:
        assert one[name]["epe"] == pytest.approx(two[name]["epe"], abs=1e-3), name
        assert one[name]["bad_3"] == pytest.approx(two[name]["bad_3"], abs=0.05), name


def test_frozen_batchnorm_and_weight_average(monkeypatch, tmp_path):
    """``--freeze-bn`` keeps the start weights' BatchNorm statistics while the weights train;
    ``--ema`` writes the averaged weights beside the run, near the start for a slow average."""
    torch = pytest.importorskip("torch")
    start = _train(monkeypatch, "--out", str(tmp_path / "a"))
    tuned = _train(monkeypatch, "--out", str(tmp_path / "b"), "--init", str(tmp_path / "a" / "last.pt"),
                   "--freeze-bn", "--ema", "0.999", "--lr", "1e-2")
    before, after = start["model_state_dict"], tuned["model_state_dict"]
    stats = [k for k in before if k.endswith(("running_mean", "running_var"))]
    weights = [k for k in before if k.endswith("weight")]
    assert stats and all(torch.equal(before[k], after[k]) for k in stats)
    assert any(not torch.equal(before[k], after[k]) for k in weights)
    averaged = torch.load(tmp_path / "b" / "ema_last.pt", weights_only=True)
    assert averaged["ema"] == 0.999 and "optimizer" not in averaged
    ema = averaged["model_state_dict"]

    def distance(a: dict, b: dict) -> float:
        return sum(float((a[k] - b[k]).norm()) for k in weights)

    assert 0 < distance(ema, before) < 0.1 * distance(after, before)


def test_bf16_training_keeps_the_regression_in_float32(monkeypatch, tmp_path, capsys):
    """Under bfloat16 autocast the cost volume is bfloat16 but the disparity comes out of a float32
    regression, within a fraction of a pixel of the float32 pass (bundled weights, a generated
    scene); without ``regression_in_float32`` it would be bfloat16. ``--bf16`` trains."""
    torch = pytest.importorskip("torch")
    from icvp_infer.export import load_checkpoint
    from icvp_infer.models import BUNDLED_DIR, DEFAULT_CHECKPOINT_NAME
    from training import train

    left, right, gt = train.to_batch([SceneGenerator(SceneConfig(height=64, width=128, max_disp=48), seed=5,
                                                     photos=_photo()).sample()])  # emulated bf16 is slow wider
    predictions = {}
    for wrapped in (False, True):
        model = load_checkpoint(BUNDLED_DIR / DEFAULT_CHECKPOINT_NAME, max_disp=96)  # whichever preset it is
        with torch.no_grad():
            if wrapped:
                train.regression_in_float32(model)
            else:
                reference = model(left, right)  # float32, once
            with torch.autocast("cpu", dtype=torch.bfloat16):
                predictions[wrapped] = model(left, right)
    assert predictions[False].dtype == torch.bfloat16 and predictions[True].dtype == torch.float32
    assert float((reference - gt).abs().mean()) < 10  # the weights see the scene
    assert float((predictions[True] - reference).abs().mean()) < 0.25

    monkeypatch.setattr(train, "native_bf16", lambda device: False)  # as on a CPU without avx512_bf16 / AMX
    # until one step is applied: on a Zen 5 CPU some passes at this tiny size have non-finite bf16
    # gradients (3D convolutions over 2x2x4 volumes, training/README.md, Model v21) and are skipped,
    # so a time limit of a few seconds had sometimes ended before any step
    ck = _train(monkeypatch, "--out", str(tmp_path / "bf16"), "--bf16", "--minutes", "3", "--max-steps", "1")
    assert ck["step"] == 1 and ck["train_args"]["bf16"] == "True"
    assert "--bf16 is emulated" in capsys.readouterr().err
    assert all(v.dtype != torch.bfloat16 for v in ck["model_state_dict"].values())


def test_distribution_loss_is_least_at_its_unimodal_target():
    """The cross-entropy's logit gradient is zero where the softmax equals the Laplace target
    (there it is the target's entropy), and the loss is higher for a second mode or a shifted one;
    invalid pixels do not count."""
    torch = pytest.importorskip("torch")
    from training import train

    gt = torch.tensor([[[[3.0, 10.25], [20.5, 40.0]]]])  # (1, 1, 2, 2) px
    valid = torch.tensor([[[[True, True], [True, False]]]])
    planes = torch.arange(48.0)[None, :, None, None]
    logits = (-(planes - gt).abs() / train.TARGET_SCALE_PX).requires_grad_()
    best = train.distribution_loss(torch.log_softmax(logits, dim=1), gt, valid)
    (gradient,) = torch.autograd.grad(best, logits)
    best = float(best.detach())
    assert float(gradient.abs().max()) < 1e-6
    target = torch.softmax(logits.detach(), dim=1)
    entropy = -(target * target.log()).sum(dim=1, keepdim=True)[valid].mean()
    assert best == pytest.approx(float(entropy), rel=1e-5)
    two_modes = torch.logsumexp(torch.stack([logits.detach(), logits.detach().roll(12, dims=1)]), dim=0)
    shifted = logits.detach().roll(2, dims=1)
    for worse in (two_modes, shifted):
        assert float(train.distribution_loss(torch.log_softmax(worse, dim=1), gt, valid)) > best + 0.3
    garbage = torch.where(valid, logits.detach(), torch.randn(1, 48, 2, 2) * 50)  # only the invalid pixel changes
    assert float(train.distribution_loss(torch.log_softmax(garbage, dim=1), gt, valid)) == pytest.approx(best)


def test_log_probabilities_give_the_authors_disparity_and_train(monkeypatch, tmp_path):
    """``keep_log_probabilities`` computes the same disparity as the model's own regression (window
    0) from the log-softmax it keeps in training mode only; ``--distribution-loss`` trains."""
    torch = pytest.importorskip("torch")
    from icvp_infer.export import load_checkpoint
    from icvp_infer.models import BUNDLED_DIR, DEFAULT_CHECKPOINT_NAME
    from training import train

    left, right, _ = train.to_batch([SceneGenerator(SceneConfig(height=48, width=96, max_disp=48), seed=6,
                                                    photos=_photo()).sample()])
    model = load_checkpoint(BUNDLED_DIR / DEFAULT_CHECKPOINT_NAME, max_disp=48)
    model.eval()
    with torch.no_grad():
        reference = model(left, right)
        store = train.keep_log_probabilities(model)
        evaluated = model(left, right)
        assert not store  # eval mode keeps nothing
        train.set_training(model, freeze_bn=True)
        trained = model(left, right)
    assert float((evaluated - reference).abs().max()) < 1e-3 and torch.equal(evaluated, trained)
    log_p = store["log_p"]
    assert log_p.shape == (1, 48, 48, 96)
    assert float((log_p.exp().sum(dim=1) - 1).abs().max()) < 1e-5

    ck = _train(monkeypatch, "--out", str(tmp_path / "d"), "--distribution-loss", "1")
    assert ck["step"] >= 1 and ck["train_args"]["distribution_loss"] == "1.0"
    losses = [json.loads(line) for line in (tmp_path / "d" / "log.txt").read_text().splitlines()]
    assert all(np.isfinite(e["val_epe"]) for e in losses if "val_epe" in e)


def test_planar_inputs_give_dilated_convolutions_a_right_bf16_weight_gradient():
    """With ``planar_dilated_conv_inputs`` the bfloat16 weight gradient of a dilated convolution fed
    channels-last (as ``to_batch``'s permuted images are) is finite and within bfloat16's rounding
    of float32's, every time; on a Zen 5 EPYC (avx512_bf16, no AMX) without it, it was not
    (``bf16_dilated_weight_grad_ok`` is False there)."""
    torch = pytest.importorskip("torch")
    from training import train

    gen = torch.Generator().manual_seed(1)
    conv = torch.nn.Conv2d(24, 24, 3, padding=3, dilation=3, bias=False)
    x = torch.randn(1, 32, 64, 24, generator=gen).permute(0, 3, 1, 2)  # channels-last strides
    target = torch.randn(1, 24, 32, 64, generator=gen)
    loss = lambda: (conv(x) * target).sum()  # noqa: E731
    loss().backward()
    reference = conv.weight.grad.clone()
    assert train.planar_dilated_conv_inputs(torch.nn.Sequential(conv, torch.nn.Conv2d(24, 1, 3))) == 1
    for _ in range(5):
        conv.weight.grad = None
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss().backward()
        grad = conv.weight.grad
        assert bool(torch.isfinite(grad).all()) and float((grad - reference).norm() / reference.norm()) < 0.05


def test_bf16_kernel_probe_counts_a_crash_as_wrong(monkeypatch):
    """The bfloat16 kernel probe runs in a child process: a child killed by SIGSEGV (as the real
    probe was on a Zen 5 EPYC) or exiting non-zero means wrong, exit status 0 means right, and the
    real probe runs in the child to a verdict (right, wrong, or that crash), not an import error."""
    pytest.importorskip("torch")
    from training import train

    real = train.BF16_PROBE
    monkeypatch.setattr(train, "BF16_PROBE", "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)")
    assert train.bf16_dilated_weight_grad_ok() is False
    monkeypatch.setattr(train, "BF16_PROBE", "import sys; sys.exit(3)")
    assert train.bf16_dilated_weight_grad_ok() is False
    monkeypatch.setattr(train, "BF16_PROBE", "import training.train")
    assert train.bf16_dilated_weight_grad_ok() is True
    monkeypatch.setattr(train, "BF16_PROBE", real)
    assert train.bf16_probe_status() in (0, 3, -signal.SIGSEGV)


def test_training_skips_non_finite_gradients_and_stops_after_many(monkeypatch, tmp_path, capsys):
    """A pass whose gradient is not finite never reaches the weights or their average; after
    ``MAX_NON_FINITE_STEPS`` in a row the run stops with exit status 1, saving the weights it
    started from."""
    torch = pytest.importorskip("torch")
    from training import train

    start = _train(monkeypatch, "--out", str(tmp_path / "a"))
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", lambda params, clip: torch.tensor(float("nan")))
    with pytest.raises(SystemExit) as stopped:
        _train(monkeypatch, "--out", str(tmp_path / "b"), "--init", str(tmp_path / "a" / "last.pt"),
               "--freeze-bn", "--ema", "0.9", "--minutes", "5")
    assert stopped.value.code == 1
    assert f"{train.MAX_NON_FINITE_STEPS} passes in a row had non-finite gradients" in capsys.readouterr().err
    ck = torch.load(tmp_path / "b" / "last.pt", weights_only=True)
    assert ck["step"] == 0
    averaged = torch.load(tmp_path / "b" / "ema_last.pt", weights_only=True)["model_state_dict"]
    for weights in (ck["model_state_dict"], averaged):
        assert all(torch.equal(weights[k], v) for k, v in start["model_state_dict"].items())
    log = [json.loads(line) for line in (tmp_path / "b" / "log.txt").read_text().splitlines()]
    assert sum("skipped" in e for e in log) == train.MAX_NON_FINITE_STEPS


#: In a fresh interpreter: allocate, touch and free a 256 MB tensor four times and count the page
#: faults of the last time (the first ones may grow the heap: each aligned allocation asks glibc
#: for a few bytes more than the block last freed). Prints "<keep_freed_memory's result> <faults>".
_REFAULT_PROBE = """
import resource, sys, torch
from training.train import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else None
def touch():
    torch.ones(64 * 2**20).sum()
for _ in range(3):
    touch()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
touch()
print(kept, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc only")
def test_keep_freed_memory_stops_large_tensors_being_faulted_in_again():
    """After ``keep_freed_memory`` a freed 256 MB tensor's memory serves the next ones: their 65536
    pages are not faulted in (and zeroed by the kernel) every time; 1 % of them is the bar. (Without
    it, all 65536 are, on the Xeon VM of training/README.md's Model v13; not asserted, since a
    kernel with transparent huge pages always on would fault far fewer.)"""
    pytest.importorskip("torch")
    root = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, "-c", _REFAULT_PROBE, "keep"], capture_output=True, text=True,
                         cwd=root, env={**os.environ, "PYTHONPATH": str(root)}, timeout=120)
    assert run.returncode == 0, run.stderr
    kept, faults = run.stdout.split()
    if kept != "True":
        pytest.skip("the C library is not glibc")
    assert int(faults) < 655, f"{faults} page faults for a tensor whose memory should have been reused"


def test_packaging_with_float16_weights(tmp_path):
    """training.package --float16-weights: the bundled checkpoint holds the weights rounded to
    float16 (half the file), keeps the trainer's record, and --reexport then stores them so again."""
    torch = pytest.importorskip("torch")
    from icvp_infer.export import build_model
    from training.package import is_float16, package_checkpoint

    model = build_model("tiny", max_disp=48)
    trainer_ck = tmp_path / "last.pt"
    torch.save({"model_state_dict": model.state_dict(), "step": 7, "elapsed_s": 60.0}, trainer_ck)
    full, half = tmp_path / "full.pt", tmp_path / "half.pt"
    record = package_checkpoint(trainer_ck, "note", full)
    assert package_checkpoint(trainer_ck, "note", half, float16_weights=True) == record
    assert record["steps"] == 7 and not is_float16(full) and is_float16(half)
    assert record["loss"] == "smooth L1"
    assert half.stat().st_size < 0.6 * full.stat().st_size
    stored = torch.load(half, weights_only=True)["model_state_dict"]
    for key, value in model.state_dict().items():
        expected = value.half() if value.is_floating_point() else value
        assert torch.equal(stored[key], expected), key
    # the card names the loss of the run that made the weights: --distribution-loss is a second term
    torch.save({"model_state_dict": model.state_dict(), "train_args": {"distribution_loss": "1.0"}}, trainer_ck)
    assert package_checkpoint(trainer_ck, "", full)["loss"].startswith("smooth L1 + 1 x cross-entropy")
