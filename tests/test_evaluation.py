"""Metrics against hand-computed values, every dataset reader on fixtures in its format, icvp-eval."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from icvp_infer import io as sio
from icvp_infer import metrics
from icvp_infer.cli.evaluate import app
from icvp_infer.datasets import iter_dataset
from icvp_infer.evaluation import evaluate, fill_holes

from .conftest import FIXTURES, write_png_declaring

MIDDLEBURY = Path(__file__).resolve().parents[2] / "shared" / "data" / "middlebury2014_motorcycle_q"


def test_metrics_by_hand():
    gt = np.array([[1.0, 2.0, 10.0, np.inf], [0.0, np.nan, 100.0, 4.0]])
    pred = np.array([[1.5, 5.0, 10.2, 3.0], [7.0, 1.0, 90.0, np.inf]])
    valid = metrics.valid_gt(gt)
    assert valid.tolist() == [[True, True, True, False], [False, False, True, True]]
    # errors on valid px: 0.5, 3, 0.2, 10, (hole)
    assert metrics.epe(pred, gt) == pytest.approx((0.5 + 3 + 0.2 + 10) / 4)
    assert metrics.bad_pixel_rate(pred, gt, 1.0) == pytest.approx(100 * 3 / 5)
    assert metrics.bad_pixel_rate(pred, gt, 3.0) == pytest.approx(100 * 2 / 5)  # 10 and the hole; 3 is not > 3
    # D1: > 3 px and > 5 %: 10 px on gt 100 is 10 % -> bad; the hole is bad.
    assert metrics.d1(pred, gt) == pytest.approx(100 * 2 / 5)
    assert metrics.density(pred, valid) == pytest.approx(80.0)
    cut = metrics.pair_metrics(pred, gt, max_disp=50)
    assert cut["valid_px"] == 4 and cut["bad_0.5"] == pytest.approx(100 * 2 / 4)
    noc = metrics.pair_metrics(pred, gt, noc_mask=np.array([[1, 0, 1, 1], [1, 1, 1, 0]], bool))
    assert noc["epe_noc"] == pytest.approx((0.5 + 0.2 + 10) / 3) and noc["valid_px_noc"] == 3


def test_d1_relative_threshold():
    gt = np.array([[80.0, 80.0]])
    pred = np.array([[83.5, 84.5]])  # 3.5 px < 5 % of 80 (4 px); 4.5 px > 4 px
    assert metrics.d1(pred, gt) == pytest.approx(50.0)


def test_fill_holes_prefers_background():
    disp = np.array([[5.0, np.inf, np.inf, 20.0, np.inf], [np.inf, np.inf, np.inf, np.inf, np.inf]], np.float32)
    filled = fill_holes(disp)
    assert filled[0].tolist() == [5.0, 5.0, 5.0, 20.0, 20.0]
    assert filled[1].tolist() == [0.0] * 5


def _pair(folder: Path, names: tuple[str, str], size=(20, 30)):
    img = (np.random.default_rng(0).random((*size, 3)) * 255).astype(np.uint8)
    for n in names:
        (folder / n).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / n), img)


def _gt(size=(20, 30)):
    gt = np.full(size, 12.5, np.float32)
    gt[0, 0] = np.inf
    return gt


def test_reader_kitti2015(tmp_path):
    base = tmp_path / "training"
    _pair(base, ("image_2/000001_10.png", "image_3/000001_10.png"))
    (base / "disp_occ_0").mkdir()
    (base / "disp_noc_0").mkdir()
    sio.write_png16(base / "disp_occ_0/000001_10.png", _gt())
    noc = _gt()
    noc[5, 5] = np.inf
    sio.write_png16(base / "disp_noc_0/000001_10.png", noc)
    (s,) = iter_dataset("kitti2015", tmp_path)
    assert s.name == "000001_10" and s.right.name == "000001_10.png" and s.right.parent.name == "image_3"
    gt, noc_mask = s.read_gt(), s.read_noc_mask()
    assert np.isinf(gt[0, 0]) and gt[1, 1] == 12.5
    assert not noc_mask[5, 5] and noc_mask[1, 1]


def test_reader_kitti2012(tmp_path):
    _pair(tmp_path, ("colored_0/000002_10.png", "colored_1/000002_10.png"))
    (tmp_path / "disp_occ").mkdir()
    sio.write_png16(tmp_path / "disp_occ/000002_10.png", _gt())
    (s,) = iter_dataset("kitti2012", tmp_path)
    assert s.read_gt().shape == (20, 30) and s.read_noc_mask() is None


@pytest.mark.parametrize("layout", ["middlebury", "eth3d"])
def test_reader_middlebury_eth3d(tmp_path, layout):
    scene = tmp_path / "Scene"
    _pair(scene, ("im0.png", "im1.png"))
    sio.write_pfm(scene / "disp0GT.pfm", _gt())
    mask = np.full((20, 30), 255, np.uint8)
    mask[3, 3] = 128
    cv2.imwrite(str(scene / "mask0nocc.png"), mask)
    (scene / "calib.txt").write_text("cam0=[1 0 0; 0 1 0; 0 0 1]\nndisp=64\nbaseline=100\n")
    (s,) = iter_dataset(layout, tmp_path)
    assert s.name == "Scene" and s.info["ndisp"] == "64"
    gt, noc_mask = s.read_gt(), s.read_noc_mask()
    assert np.isinf(gt[0, 0]) and not noc_mask[3, 3] and noc_mask[0, 1]


def test_reader_sceneflow(tmp_path):
    _pair(tmp_path, ("frames_finalpass/TEST/A/0000/left/0006.png", "frames_finalpass/TEST/A/0000/right/0006.png"))
    (tmp_path / "disparity/TEST/A/0000/left").mkdir(parents=True)
    sio.write_pfm(tmp_path / "disparity/TEST/A/0000/left/0006.pfm", _gt())
    (s,) = iter_dataset("sceneflow", tmp_path)
    assert s.name == "TEST_A_0000_0006" and s.right.parent.name == "right" and s.right.is_file()
    assert s.read_gt().shape == (20, 30)


@pytest.mark.parametrize("ext", [".pfm", ".npy", ".png"])
def test_reader_folder(tmp_path, ext):
    for scene in ("a", "b"):
        _pair(tmp_path / scene, ("left.png", "right.png"))
        sio.write_disparity(tmp_path / scene / f"disp{ext}", _gt())
    samples = list(iter_dataset("folder", tmp_path))
    assert [s.name for s in samples] == ["a", "b"]
    gt = samples[0].read_gt()
    assert np.isinf(gt[0, 0]) and abs(gt[1, 1] - 12.5) < 1 / 256


def test_a_bad_ground_truth_fails_its_pair_and_the_others_go_on(tmp_path):
    """Listing reads no disparity file; a truncated, a wrong-size, an 8-bit ground truth and one
    whose header OpenCV refuses (cv2.error) each fail their own pair, by name, and the good pair is
    scored (exit 1)."""
    for scene in ("good", "truncated", "small", "eightbit", "huge"):
        _pair(tmp_path / scene, ("left.png", "right.png"))
    sio.write_pfm(tmp_path / "good/disp.pfm", _gt())
    (tmp_path / "truncated/disp.pfm").write_bytes(b"Pf\n30 20\n-1\n")
    sio.write_pfm(tmp_path / "small/disp.pfm", _gt()[:10])
    cv2.imwrite(str(tmp_path / "eightbit/disp.png"), np.full((20, 30), 5, np.uint8))
    write_png_declaring(tmp_path / "huge/disp.png", 40000, 40000, np.uint16)
    r = runner.invoke(app, ["--dataset", "folder", "--root", str(tmp_path), "--baseline", "sgbm", "--only-baseline",
                            "--json", str(tmp_path / "results" / "r.json")])  # a folder the run makes
    assert r.exit_code == 1 and "Traceback" not in r.output
    failed = sorted(line.split(": ")[2] for line in r.output.splitlines() if "failed:" in line)
    assert failed == ["eightbit", "eightbit", "huge", "huge", "small", "small", "truncated", "truncated"]  # raw, filled
    assert "huge/disp.png: its header declares more pixels than OpenCV decodes" in r.output
    assert "ground truth is 30x10, the images 30x20" in r.output
    scored = json.loads((tmp_path / "results" / "r.json").read_text())["SGBM raw"]["pairs"]
    assert [p["name"] for p in scored] == ["good"]


def test_an_sgbm_range_beyond_the_width_fails_its_pair_in_one_line(tmp_path, monkeypatch):
    """--sgbm-disparities 100000 made OpenCV raise cv2.error (not a Python error type), which
    escaped as a traceback; now it is the pair's one-line failure, as is any OpenCV error."""
    from icvp_infer.evaluation import sgbm_disparity

    _pair(tmp_path / "a", ("left.png", "right.png"))
    sio.write_pfm(tmp_path / "a/disp.pfm", _gt())
    r = runner.invoke(app, ["--dataset", "folder", "--root", str(tmp_path), "--baseline", "sgbm", "--only-baseline",
                            "--sgbm-disparities", "100000"])
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert r.output.count("failed: a: SGBM disparity range 100000 is not below the image width 30") == 2

    class Broken:
        def compute(self, left, right):
            raise cv2.error("OpenCV(5.1.0) alloc.cpp:73: error: (-4:Insufficient memory) Failed to allocate")

    monkeypatch.setattr(cv2, "StereoSGBM_create", lambda **kw: Broken())
    image = np.zeros((20, 30, 3), np.float32)
    with pytest.raises(RuntimeError, match=r"OpenCV SGBM failed: .*Insufficient memory"):
        sgbm_disparity(image, image, 16)


def test_eval_max_memory_auto_downscales_a_pair_beyond_memory(tmp_path, monkeypatch):
    """icvp-eval's refusal suggested --max-memory auto, which it did not have; now it does, and
    its warnings are one line like icvp-infer's."""
    import icvp_infer.runtime as runtime
    from icvp_infer import StereoMatcher
    from icvp_infer.models import bundled_model

    _pair(tmp_path / "a", ("left.png", "right.png"), size=(192, 288))
    sio.write_pfm(tmp_path / "a/disp.pfm", _gt((192, 288)))
    budget = StereoMatcher(bundled_model()).estimate_memory_mb(120, 180)
    monkeypatch.setattr(runtime, "available_mb", lambda: budget)
    args = ["--dataset", "folder", "--root", str(tmp_path)]
    refused = runner.invoke(app, args)
    assert refused.exit_code == 1 and "a: a 288x192 pair needs about" in refused.output
    assert "--max-memory auto" in refused.output
    fitted = runner.invoke(app, [*args, "--max-memory", "auto", "--json", str(tmp_path / "r.json")])
    assert fitted.exit_code == 0, fitted.output
    assert "icvp-eval: warning: a: a 288x192 pair needs about" in fitted.output and "matching at" in fitted.output
    scored = json.loads((tmp_path / "r.json").read_text())
    assert [p["name"] for r in scored.values() for p in r["pairs"]] == ["a"]
    bad = runner.invoke(app, [*args, "--max-memory", "lots"])
    assert bad.exit_code == 2 and "--max-memory must be auto or a size" in bad.output


def test_reader_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        list(iter_dataset("folder", tmp_path / "none"))
    with pytest.raises(FileNotFoundError):
        list(iter_dataset("kitti2015", tmp_path))
    with pytest.raises(ValueError, match="unknown dataset"):
        iter_dataset("nyu", tmp_path)


runner = CliRunner()


@pytest.mark.skipif(not MIDDLEBURY.is_dir(), reason="shared Middlebury pair not present")
def test_eval_middlebury_sgbm_end_to_end(tmp_path):
    out = tmp_path / "r.json"
    r = runner.invoke(app, ["--dataset", "folder", "--root", str(MIDDLEBURY), "--baseline", "sgbm",
                            "--only-baseline", "--json", str(out)])
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    raw, filled = res["SGBM raw"]["mean"], res["SGBM hole-filled"]["mean"]
    assert res["SGBM raw"]["pairs"][0]["name"] == "middlebury2014_motorcycle_q"
    assert raw["valid_px"] == pytest.approx(500 * 741 * (1 - 0.073), rel=0.01)  # 7.3 % has no ground truth
    assert filled["density"] == 100.0 and raw["density"] < 95
    assert 5 < filled["bad_3"] < 12 and filled["bad_3"] < raw["bad_3"]
    assert "| SGBM raw | 1 |" in r.output


@pytest.mark.skipif(not MIDDLEBURY.is_dir(), reason="shared Middlebury pair not present")
def test_eval_with_model_and_submission(tmp_path, reference_onnx):
    r = runner.invoke(app, ["--dataset", "folder", "--root", str(MIDDLEBURY), "--model", str(reference_onnx["general"]),
                            "--submission", "eth3d", "--submission-dir", str(tmp_path / "sub")])
    assert r.exit_code == 0, r.output
    assert "EPE" in r.output and "bad-3" in r.output
    pfm = tmp_path / "sub/low_res_two_view/middlebury2014_motorcycle_q.pfm"
    assert sio.read_pfm(pfm).shape == (500, 741)
    assert pfm.with_suffix(".txt").read_text().startswith("runtime ")


def test_eval_refuses_bad_options_before_listing_the_dataset(tmp_path):
    """A dataset root that does not exist would be the next error: these come first, exit 2."""
    missing = str(tmp_path / "none")
    r = runner.invoke(app, ["--dataset", "folder", "--root", missing, "--provider", "openvno"])
    assert r.exit_code == 2 and "unknown provider 'openvno'" in r.output and "not found" not in r.output
    r = runner.invoke(app, ["--dataset", "folder", "--root", missing, "--only-baseline"])
    assert r.exit_code == 2 and "--only-baseline needs --baseline sgbm" in r.output
    r = runner.invoke(app, ["--dataset", "folder", "--root", missing, "--baseline", "sgbm", "--only-baseline",
                            "--submission", "kitti", "--submission-dir", str(tmp_path / "sub")])
    assert r.exit_code == 2 and "with --only-baseline there are none" in r.output and not (tmp_path / "sub").exists()
    for args, message in [  # options that would change nothing
        (["--baseline", "sgbm", "--only-baseline", "--scale", "0.5", "--provider", "cpu"],
         "--provider, --scale set up the network; --only-baseline runs none"),
        (["--sgbm-disparities", "64"], "--sgbm-disparities is the range of --baseline sgbm: give --baseline sgbm too"),
        (["--submission-dir", str(tmp_path / "sub")], "--submission-dir is the folder of --submission"),
    ]:
        r = runner.invoke(app, ["--dataset", "folder", "--root", missing, *args])
        assert r.exit_code == 2 and message in r.output and "Traceback" not in r.output, r.output
    assert not (tmp_path / "sub").exists()
    checkpoint = tmp_path / "ft.pt"
    checkpoint.write_bytes(b"PK\x03\x04" + bytes(60))  # a torch.save zip file
    r = runner.invoke(app, ["--dataset", "folder", "--root", missing, "--model", str(checkpoint)])
    assert r.exit_code == 1 and "icvp-export" in r.output and "not found" not in r.output


def test_eval_errors(tmp_path):
    sgbm = ["--baseline", "sgbm", "--only-baseline"]
    r = runner.invoke(app, ["--dataset", "folder", "--root", str(tmp_path / "none"), *sgbm])
    assert r.exit_code == 1 and "not found" in r.output
    r = runner.invoke(app, ["--dataset", "folder", "--root", str(tmp_path), *sgbm])
    assert r.exit_code == 1 and "no left.png" in r.output


def _kitti_split(root: Path, names_with_gt: tuple[str, ...], names_without: tuple[str, ...]) -> None:
    """A KITTI 2015 folder of 96x144 pairs (the reference pair), ground truth for some."""
    for name in (*names_with_gt, *names_without):
        for side, image in (("image_2", FIXTURES / "left.png"), ("image_3", FIXTURES / "right.png")):
            (root / side).mkdir(parents=True, exist_ok=True)
            (root / side / f"{name}_10.png").write_bytes(image.read_bytes())
    for name in names_with_gt:
        (root / "disp_occ_0").mkdir(exist_ok=True)
        sio.write_png16(root / "disp_occ_0" / f"{name}_10.png", np.full((96, 144), 20.0, np.float32))


def test_a_test_split_without_ground_truth_gets_its_submission(tmp_path, reference_onnx):
    """KITTI's test split has no ground truth: every pair is predicted in the submission layout,
    none scored; without --submission that is one line saying what to do."""
    _kitti_split(tmp_path / "testing", (), ("000000", "000001"))
    args = ["--dataset", "kitti2015", "--root", str(tmp_path / "testing"), "--model", str(reference_onnx["general"])]
    r = runner.invoke(app, [*args, "--submission", "kitti", "--submission-dir", str(tmp_path / "sub")])
    assert r.exit_code == 0, r.output
    assert "2 of 2 pairs have no ground truth: predicted for the submission, not scored" in r.output
    assert f"2 of 2 predictions written to {tmp_path / 'sub'} (kitti layout)" in r.output
    for name in ("000000_10", "000001_10"):
        disp = sio.read_disparity(tmp_path / "sub" / "disp_0" / f"{name}.png")
        assert disp.shape == (96, 144) and np.isfinite(disp).mean() > 0.9
    r = runner.invoke(app, args)
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert ("no pairs with ground truth found in" in r.output and "2 without; --submission writes the network's "
            "predictions for them" in r.output), r.output


def test_a_model_that_fails_to_load_leaves_no_submission_folder(tmp_path):
    _kitti_split(tmp_path / "testing", (), ("000000",))
    fake = tmp_path / "fake.onnx"
    fake.write_text("not a graph")
    r = runner.invoke(app, ["--dataset", "kitti2015", "--root", str(tmp_path / "testing"), "--model", str(fake),
                            "--submission", "kitti", "--submission-dir", str(tmp_path / "sub" / "run1")])
    assert r.exit_code == 1 and "not a loadable ONNX model" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "sub").exists()


def test_pairs_without_ground_truth_are_named_not_dropped(tmp_path):
    _kitti_split(tmp_path, ("000000",), ("000001", "000002"))
    r = runner.invoke(app, ["--dataset", "kitti2015", "--root", str(tmp_path), "--baseline", "sgbm",
                            "--only-baseline", "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    assert "2 of 3 pairs have no ground truth: not scored" in r.output
    raw = json.loads((tmp_path / "r.json").read_text())["SGBM raw"]
    assert [p["name"] for p in raw["pairs"]] == ["000000_10"] and raw["unscored"] == ["000001_10", "000002_10"]


def test_middlebury_submission_layout(tmp_path, reference_onnx):
    """MiddEval3's layout: SCENE/disp0ICVP.pfm and SCENE/timeICVP.txt (seconds), here for a test
    scene without ground truth."""
    scene = tmp_path / "test" / "Australia"
    scene.mkdir(parents=True)
    (scene / "im0.png").write_bytes((FIXTURES / "left.png").read_bytes())
    (scene / "im1.png").write_bytes((FIXTURES / "right.png").read_bytes())
    r = runner.invoke(app, ["--dataset", "middlebury", "--root", str(tmp_path / "test"), "--model",
                            str(reference_onnx["general"]), "--submission", "middlebury", "--submission-dir",
                            str(tmp_path / "sub")])
    assert r.exit_code == 0, r.output
    assert sio.read_pfm(tmp_path / "sub" / "Australia" / "disp0ICVP.pfm").shape == (96, 144)
    assert float((tmp_path / "sub" / "Australia" / "timeICVP.txt").read_text()) > 0


def test_eval_runs_the_network_as_icvp_infer_does(tmp_path, reference_onnx):
    """--lr-check makes the network's result sparse (holes scored as bad, density below 100);
    --precision and --threads reach the engine; bf16 on ONNX Runtime is refused first."""
    _kitti_split(tmp_path, ("000000",), ())
    args = ["--dataset", "kitti2015", "--root", str(tmp_path), "--model", str(reference_onnx["general"])]
    r = runner.invoke(app, [*args, "--provider", "openvino", "--precision", "f32", "--threads", "1", "--lr-check",
                            "1", "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    (name, result), = json.loads((tmp_path / "r.json").read_text()).items()
    assert name.startswith("ICVP ") and name.endswith("(general.onnx), left-right check 1 px")
    assert 0 < result["mean"]["density"] < 100
    r = runner.invoke(app, [*args, "--provider", "cpu", "--precision", "bf16"])
    assert r.exit_code == 2 and "precision bf16 needs the openvino provider" in r.output


def test_a_matcher_gets_the_pairs_largest_disparity_never_its_ground_truth(tmp_path):
    """SGBM's oracle range needs only the largest ground-truth disparity: that is all a matcher
    is given (None for a pair without ground truth), so no method can peek at the answer."""
    from icvp_infer.evaluation import largest_disparity, tightest_range

    _kitti_split(tmp_path, ("000000",), ("000001",))
    seen = []
    result = evaluate(lambda left, right, top: seen.append(top) or np.full(left.shape[:2], 20.0, np.float32),
                      iter_dataset("kitti2015", tmp_path), submission=("kitti", tmp_path / "sub"))
    assert seen == [20.0, None] and result.pairs[0].metrics["epe"] == 0.0
    assert largest_disparity(np.array([[np.inf, 3.5], [80.25, 0.0]])) == 80.25
    assert [tightest_range(t) for t in (0.0, 14.9, 15.0, 80.25)] == [16, 16, 16, 96]


def test_the_next_pair_is_read_while_one_is_matched_and_failures_keep_their_place(tmp_path, monkeypatch):
    """The matcher of pair k waits until pair k+1 has been read (without the read-ahead it would
    wait in vain); a pair whose ground truth has another size fails alone, in its place."""
    import threading

    from icvp_infer import evaluation

    for scene in ("a", "b", "c", "d"):
        _pair(tmp_path / scene, ("left.png", "right.png"))
        sio.write_pfm(tmp_path / scene / "disp.pfm", _gt()[:10] if scene == "c" else _gt())
    samples = list(iter_dataset("folder", tmp_path))
    assert [s.name for s in samples] == ["a", "b", "c", "d"]
    read = {s.name: threading.Event() for s in samples}
    real_read = evaluation.read_stored_sample

    def read_stored_sample(sample):
        try:
            return real_read(sample)
        finally:
            read[sample.name].set()

    matched, matches = [], iter(["a", "b", "d"])  # c fails on reading: its images never reach the matcher
    following = {"a": "b", "b": "c", "d": None}

    def matcher(left, right, top):
        matched.append(next(matches))
        after = following[matched[-1]]
        assert after is None or read[after].wait(10.0), f"{after} not read while {matched[-1]} was matched"
        return np.full(left.shape[:2], 12.5, np.float32)

    monkeypatch.setattr(evaluation, "read_stored_sample", read_stored_sample)
    result = evaluation.evaluate(matcher, samples)
    assert [p.name for p in result.pairs] == ["a", "b", "d"] and matched == ["a", "b", "d"]
    assert [(f.name, f.error) for f in result.failed] == [("c", "ground truth is 30x10, the images 30x20")]


def test_a_bug_in_one_pairs_match_fails_that_pair_alone(tmp_path):
    """An exception no check foresaw fails its pair as ``internal error: TYPE: message`` (as the
    batches report it) and the other pairs are scored."""
    for scene in ("a", "b", "c"):
        _pair(tmp_path / scene, ("left.png", "right.png"))
        sio.write_pfm(tmp_path / scene / "disp.pfm", _gt())
    samples = list(iter_dataset("folder", tmp_path))
    calls = iter(range(3))

    def matcher(left, right, top):
        if next(calls) == 1:
            raise KeyError("right")
        return np.full(left.shape[:2], 12.5, np.float32)

    result = evaluate(matcher, samples)
    assert [p.name for p in result.pairs] == ["a", "c"]
    assert [(f.name, f.error) for f in result.failed] == [("b", "internal error: KeyError: 'right'")]


def test_a_failed_pair_keeps_the_warnings_it_gave_in_the_json(tmp_path):
    """A pair whose match warns and then fails lists that warning beside its error, and the
    pairs scored list theirs (none here)."""
    import warnings

    from icvp_infer import PairWarning

    for scene in ("a", "b"):
        _pair(tmp_path / scene, ("left.png", "right.png"))
        sio.write_pfm(tmp_path / scene / "disp.pfm", _gt())
    calls = iter(range(2))

    def matcher(left, right, top):
        if next(calls) == 1:
            warnings.warn("fitted to the memory", PairWarning, stacklevel=1)
            raise MemoryError("out of memory")
        return np.full(left.shape[:2], 12.5, np.float32)

    with pytest.warns(PairWarning, match="^b: fitted to the memory$"):
        result = evaluate(matcher, list(iter_dataset("folder", tmp_path))).to_dict()
    assert [(p["name"], p["warnings"]) for p in result["pairs"]] == [("a", [])]
    assert [(f["name"], f["warnings"]) for f in result["failed"]] == [("b", ["fitted to the memory"])]
    assert result["warnings"] == ["b: fitted to the memory"]


def test_a_12_bit_cameras_16_bit_files_are_read_at_their_bit_depth_for_both_matchers(tmp_path):
    """``read_sample`` gives SGBM and the network the same views: a pair of 16-bit files with
    12-bit values scaled by 255 / 4095, as ``StereoMatcher`` scales them."""
    from icvp_infer.evaluation import read_sample

    img = (np.random.default_rng(0).random((20, 30, 3)) * 4095).astype(np.uint16)
    for name in ("left.png", "right.png"):
        (tmp_path / "a").mkdir(exist_ok=True)
        cv2.imwrite(str(tmp_path / "a" / name), img)
    with pytest.warns(RuntimeWarning, match="taken as a 12-bit camera's"):
        left, right, gt, _ = read_sample(next(iter_dataset("folder", tmp_path)))
    assert gt is None and left.dtype == np.float32
    np.testing.assert_allclose(left, img[:, :, ::-1] * (255 / 4095), rtol=1e-5, atol=1e-3)


def test_eval_names_the_pair_a_warning_is_about(tmp_path, reference_onnx):
    """A pair whose rows disagree (the fixture pair, its right view 3 px down) is warned about by
    its name, on the command line and in the JSON results; the pair after it, as given, is not."""
    from icvp_infer.io import read_image

    from .conftest import LEFT, RIGHT, write_rgb
    from .test_views import ROWS_WARNING, moved

    left, right = read_image(LEFT), read_image(RIGHT)
    for scene, view in (("a_down", moved(right, 3)), ("b_given", right)):
        (tmp_path / scene).mkdir()
        write_rgb(tmp_path / scene / "left.png", left.astype(np.uint8))
        write_rgb(tmp_path / scene / "right.png", view.round().clip(0, 255).astype(np.uint8))
        sio.write_pfm(tmp_path / scene / "disp.pfm", np.full(left.shape[:2], 10, np.float32))
    r = runner.invoke(app, ["--dataset", "folder", "--root", str(tmp_path), "--model", str(reference_onnx["general"]),
                            "--provider", "cpu", "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    assert r.output.count(ROWS_WARNING) == 1 and "warning: a_down: the views' rows look 3." in r.output, r.output
    results = json.loads((tmp_path / "r.json").read_text())
    model = next(v for k, v in results.items() if "SGBM" not in k)
    rows = [w for w in model["warnings"] if ROWS_WARNING in w]
    assert len(rows) == 1 and rows[0].startswith("a_down: the views' rows look 3."), model["warnings"]
    by_pair = {pair["name"]: [w for w in pair["warnings"] if "rows look" in w] != [] for pair in model["pairs"]}
    assert by_pair == {"a_down": True, "b_given": False}, model["pairs"]
