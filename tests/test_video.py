"""Videos as input: one pair per frame of two synchronised videos, or of one side-by-side video."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from icvp_infer import StereoMatcher
from icvp_infer import io as sio
from icvp_infer.video import frame_count, read_frame

from .conftest import LEFT, RIGHT, read_rgb
from .conftest import invoke_infer as invoke


def write_video(path, frames_rgb) -> str:
    """Motion-JPEG frames (an encoder every OpenCV build has); decoding gives the same frames
    every time."""
    height, width = frames_rgb[0].shape[:2]
    video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (width, height))
    for frame in frames_rgb:
        video.write(np.ascontiguousarray(frame[:, :, ::-1]))
    video.release()
    return str(path)


@pytest.fixture(scope="module")
def views():
    left, right = read_rgb(LEFT), read_rgb(RIGHT)
    return [left, left[:, ::-1].copy(), left[::-1].copy()], [right, right[:, ::-1].copy()]


def test_two_videos_give_one_pair_per_frame_and_name_the_frames_one_lacks(tmp_path, model, views):
    left = write_video(tmp_path / "left.avi", views[0])  # one frame more than the right
    right = write_video(tmp_path / "right.avi", views[1])
    assert (frame_count(left), frame_count(right)) == (3, 2)
    r = invoke(left, right, "-o", tmp_path / "out", "--model", model, "--report", tmp_path / "run.json")
    assert r.exit_code == 1 and "left.avi: frame 2 has no frame of the other video" in r.output, r.output
    assert "2 of 3 pairs written" in r.output
    matcher = StereoMatcher(model, providers=["openvino"])
    for k in (0, 1):
        expected = matcher.predict(read_frame(left, k), read_frame(right, k))
        assert np.array_equal(sio.read_pfm(tmp_path / "out" / f"{k:06d}.pfm"), expected)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["000000.pfm", "000001.pfm"]
    report = json.loads((tmp_path / "run.json").read_text())
    assert [w["left"] for w in report["written"]] == [f"{left} frame 0", f"{left} frame 1"]
    (tmp_path / "out" / "000000.pfm").unlink()  # resumed: frame 0 again, frame 1 left alone
    r = invoke(left, right, "-o", tmp_path / "out", "--model", model, "--skip-existing")
    assert "1 of 3 pairs written" in r.output and (tmp_path / "out" / "000000.pfm").is_file(), r.output


def test_a_side_by_side_video_gives_the_disparity_of_its_halves(tmp_path, model, views):
    frames = [np.concatenate([left, right], axis=1) for left, right in zip(*views)]
    video = write_video(tmp_path / "stereo.avi", frames)
    dry = invoke(video, "--side-by-side", "-o", tmp_path / "out", "--dry-run")
    assert dry.exit_code == 0 and f"{video} frame 1 (side by side) -> {tmp_path / 'out' / '000001.pfm'}" in dry.output
    r = invoke(video, "--side-by-side", "-o", tmp_path / "out", "--model", model)
    assert r.exit_code == 0 and "2 of 2 pairs written" in r.output, r.output
    matcher = StereoMatcher(model, providers=["openvino"])
    frame = read_frame(video, 1)
    width = frame.shape[1] // 2
    expected = matcher.predict(frame[:, :width], frame[:, width:])
    assert np.array_equal(sio.read_pfm(tmp_path / "out" / "000001.pfm"), expected)


def test_frames_picks_a_videos_frames_by_number(tmp_path, model, views):
    from icvp_infer.errors import UsageError
    from icvp_infer.pairing import find_frames
    from icvp_infer.video import parse_frames

    frames = [np.concatenate([left, right], axis=1) for left, right in zip(views[0] * 2, views[1] * 3)]  # 6
    video = write_video(tmp_path / "stereo.avi", frames)
    numbers = {text: [p.frame for p in find_frames(video, None, parse_frames(text))[0]]
               for text in ("1:4", "::2", "4:", ":2", "1:100:3", " 2 : 5 ")}
    assert numbers == {"1:4": [1, 2, 3], "::2": [0, 2, 4], "4:": [4, 5], ":2": [0, 1], "1:100:3": [1, 4],
                       " 2 : 5 ": [2, 3, 4]}
    for bad, message in (("3", "must be START:STOP"), ("::0", "STEP at least 1"), ("5:2", "STOP must be above"),
                         ("-1:", "must be START:STOP"), ("a:b", "must be START:STOP")):
        with pytest.raises(UsageError, match=message):
            parse_frames(bad)
    r = invoke(video, "--side-by-side", "-o", tmp_path / "out", "--model", model, "--frames", "1::2")
    assert r.exit_code == 0 and "3 of 3 pairs written" in r.output, r.output
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["000001.pfm", "000003.pfm", "000005.pfm"]
    matcher = StereoMatcher(model, providers=["openvino"])
    frame = read_frame(video, 3)
    expected = matcher.predict(frame[:, : frame.shape[1] // 2], frame[:, frame.shape[1] // 2:])
    assert np.array_equal(sio.read_pfm(tmp_path / "out" / "000003.pfm"), expected)
    short = write_video(tmp_path / "short.avi", views[1])  # 2 frames beside the 3 of views[0]
    left = write_video(tmp_path / "left.avi", views[0] * 2)  # 6 frames
    pairs, problems = find_frames(left, short, parse_frames("::2"))
    assert [p.frame for p in pairs] == [0] and problems == [f"{left}: 2 frames from 2 to 4 have no frame of the "
                                                            "other video"]
    for args, code, message in (([LEFT, RIGHT, "--frames", "0:2"], 2, "--frames picks frames of a video, and"),
                                ([video, "--side-by-side", "--frames", "10:"], 1, "--frames selects none of the 6 "
                                                                                  "frames of"),
                                ([video, "--side-by-side", "--frames", "2"], 2, "--frames must be START:STOP")):
        r = invoke(*args, "-o", tmp_path / "other", "--model", model)
        assert r.exit_code == code and message in r.output and "Traceback" not in r.output, r.output
        assert not (tmp_path / "other").exists()


def test_a_video_replaced_under_its_name_is_read_anew(tmp_path, views):
    video = write_video(tmp_path / "v.avi", views[0])
    first = read_frame(video, 0)
    expected = cv2.cvtColor(cv2.VideoCapture(write_video(tmp_path / "new.avi", views[1])).read()[1], cv2.COLOR_BGR2RGB)
    (tmp_path / "new.avi").replace(video)  # another recording under the same name, while the first is open
    again = read_frame(video, 0)
    assert np.array_equal(again, expected) and not np.array_equal(again, first)
    (tmp_path / "v.avi").unlink()
    with pytest.raises(sio.ImageError, match="cannot open video: .*v.avi"):
        read_frame(video, 0)


def test_frames_read_out_of_order_are_the_frames_read_in_order(tmp_path, views):
    video = write_video(tmp_path / "v.avi", views[0])
    in_order = [read_frame(video, k) for k in range(3)]
    for k in (2, 0, 1, 1):
        assert np.array_equal(read_frame(video, k), in_order[k])
    colour = np.zeros((32, 48, 3), np.uint8) + np.array([200, 100, 30], np.uint8)  # RGB, flat: JPEG keeps it
    assert np.abs(read_frame(write_video(tmp_path / "c.avi", [colour]), 0).astype(int) - colour).max() <= 3


@pytest.mark.parametrize("case, message, code", [
    ("image_right", "is a video and", 2),
    ("video_right", "is a video and", 2),
    ("same", "is given as both the left and the right video", 2),
    ("ray", "--engine ray and --shard share a video's frames out among processes: each process would seek", 2),
    ("shard", "--engine ray and --shard share a video's frames out among processes", 2),
    ("not_a_video", "cannot open video", 1),
    ("webm_colour", "unknown colour video format '.webm' for", 2),
    ("colour_video_is_input", "is an input video: refusing to overwrite it", 2),
    ("colour_video_under_a_file", "v.avi is a file, not a folder", 1),
])
def test_video_misuse_is_one_line(tmp_path, model, views, case, message, code):
    video, right = write_video(tmp_path / "v.avi", views[0]), write_video(tmp_path / "w.avi", views[1])
    args = {"image_right": [video, RIGHT], "video_right": [LEFT, video], "same": [video, video],
            "ray": [video, video, "--engine", "ray"], "shard": [video, video, "--shard", "0/2"],
            "webm_colour": [video, right, "--color", tmp_path / "c.webm"],
            "colour_video_is_input": [video, right, "--color", right],
            "colour_video_under_a_file": [video, right, "--color", tmp_path / "v.avi" / "c.mp4"]}.get(case)
    if case == "not_a_video":
        (tmp_path / "notes.mp4").write_text("not a video")
        args = [tmp_path / "notes.mp4", video]
    r = invoke(*args, "-o", tmp_path / "out", "--model", model)
    assert r.exit_code == code and message in r.output and "Traceback" not in r.output, r.output
    assert not (tmp_path / "out").exists()
    assert {p.name for p in tmp_path.iterdir()} - {"v.avi", "w.avi", "notes.mp4"} == set()  # no colour video left


def test_the_library_refuses_video_frames_on_ray_before_ray_starts(tmp_path, views, monkeypatch):
    from icvp_infer import distributed
    from icvp_infer.batch import Outputs, PairOptions, plan
    from icvp_infer.errors import UsageError

    video = write_video(tmp_path / "v.avi", [np.concatenate([views[0][0], views[1][0]], axis=1)] * 2)  # side by side
    jobs, _ = plan(video, None, Outputs(disparity=tmp_path / "out"), make_folders=False)
    assert [job.pair.frame for job in jobs] == [0, 1]
    monkeypatch.setattr(distributed, "import_ray", lambda: pytest.fail("Ray was imported"))
    with pytest.raises(UsageError, match="video frames are not matched on Ray: each process would seek"):
        distributed.run_batch_ray("model.onnx", jobs, PairOptions(), distributed.RayOptions())


def read_video(path) -> tuple[list[np.ndarray], float]:
    """Every frame of a video (BGR uint8) and its frames per second."""
    capture = cv2.VideoCapture(str(path))
    frames = []
    while (frame := capture.read()[1]) is not None:
        frames.append(frame.astype(np.int16))
    return frames, capture.get(cv2.CAP_PROP_FPS)


def test_a_colour_video_holds_every_frames_colour_view_at_the_input_rate(tmp_path, model, views):
    left = write_video(tmp_path / "left.avi", views[0][:2])  # 10 frames per second
    right = write_video(tmp_path / "right.avi", views[1])
    r = invoke(left, right, "-o", tmp_path / "out", "--model", model, "--color", tmp_path / "disparity.mp4")
    assert r.exit_code == 0 and f"colour video {tmp_path / 'disparity.mp4'}: 2 frames at 10 fps" in r.output, r.output
    frames, fps = read_video(tmp_path / "disparity.mp4")
    views_expected = [sio.colorize(sio.read_pfm(tmp_path / "out" / f"{k:06d}.pfm"), 0, 96) for k in (0, 1)]
    assert fps == 10 and len(frames) == 2 and frames[0].shape == views_expected[0].shape
    errors = [[np.abs(frame - expected).mean() for expected in views_expected] for frame in frames]
    assert errors[0][1] > 1.5 * errors[0][0] and errors[1][0] > 1.5 * errors[1][1], errors  # each its own pair's
    # (lossy: the reference graph's disparity is noisy; the fidelity is checked on smooth views below)
    assert not list((tmp_path / "out").glob("*.png")), "no colour file per frame beside the video"
    before = (tmp_path / "disparity.mp4").stat().st_mtime_ns
    r = invoke(left, right, "-o", tmp_path / "out", "--model", model, "--color", tmp_path / "disparity.mp4",
               "--skip-existing")
    assert r.exit_code == 0 and "no frame was matched anew: left as it is" in r.output, r.output
    assert (tmp_path / "disparity.mp4").stat().st_mtime_ns == before
    (tmp_path / "out" / "000001.pfm").unlink()  # resumed: one frame matched again, the video made again of both
    r = invoke(left, right, "-o", tmp_path / "out", "--model", model, "--color", tmp_path / "disparity.avi",
               "--skip-existing", "--color-range", "0:48", "--frames", "::1")
    assert r.exit_code == 0 and "1 of 2 pairs written" in r.output and "2 frames at 10 fps" in r.output, r.output
    frames, _ = read_video(tmp_path / "disparity.avi")  # Motion JPEG, over the range asked for
    ranges = [np.abs(frames[0] - sio.colorize(sio.read_pfm(tmp_path / "out" / "000000.pfm"), 0, top)).mean()
              for top in (48, 96)]
    assert len(frames) == 2 and ranges[1] > 1.5 * ranges[0], ranges
    r = invoke(left, right, "-o", tmp_path / "every_other", "--model", model, "--color", tmp_path / "half.mkv",
               "--frames", "::2")
    assert r.exit_code == 0 and "1 frames at 5 fps" in r.output, r.output  # the duration kept
    r = invoke(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model, "--color", tmp_path / "c.mp4")
    assert r.exit_code == 2 and "a colour video (" in r.output and "and one pair is given" in r.output
    assert not (tmp_path / "d.pfm").exists() and not (tmp_path / "c.mp4").exists()
    r = invoke(left, right, "-o", tmp_path / "out", "--model", model, "--color", tmp_path / "c", "--color-fps", "5")
    assert r.exit_code == 2 and "--color-fps is the frame rate of a --color video" in r.output, r.output


def test_a_colour_video_of_an_image_sequence_in_name_order(tmp_path, model, views):
    for side, frames in (("left", views[0][:2]), ("right", views[1])):
        (tmp_path / side).mkdir()
        for k, frame in enumerate(frames):
            sio.write_image(tmp_path / side / f"{k:03d}.png", frame)
    r = invoke(tmp_path / "left", tmp_path / "right", "-o", tmp_path / "out", "--color", tmp_path / "seq.mp4",
               "--dry-run")
    assert r.exit_code == 0 and f"the colour views of all 2 pairs -> {tmp_path / 'seq.mp4'}" in r.output, r.output
    r = invoke(tmp_path / "left", tmp_path / "right", "-o", tmp_path / "out", "--model", model, "--color",
               tmp_path / "seq.mp4")
    assert r.exit_code == 0 and "seq.mp4: 2 frames at 10 fps" in r.output, r.output  # KITTI's rate by default
    frames, fps = read_video(tmp_path / "seq.mp4")
    views_expected = [sio.colorize(sio.read_pfm(tmp_path / "out" / f"{k:03d}.pfm"), 0, 96) for k in (0, 1)]
    errors = [[np.abs(frame - expected).mean() for expected in views_expected] for frame in frames]
    assert fps == 10 and errors[0][1] > 1.5 * errors[0][0] and errors[1][0] > 1.5 * errors[1][1], errors
    r = invoke(tmp_path / "left", tmp_path / "right", "-o", tmp_path / "out", "--model", model, "--color",
               tmp_path / "slow.avi", "--color-fps", "2.5", "--skip-existing")
    assert r.exit_code == 0 and "slow.avi: 2 frames at 2.5 fps" in r.output, r.output
    assert read_video(tmp_path / "slow.avi")[1] == 2.5
    for side in ("left", "right"):  # a third pair of another size: its disparity is written, the video cannot be
        sio.write_image(tmp_path / side / "002.png", sio.read_image(tmp_path / side / "000.png")[:48])
    r = invoke(tmp_path / "left", tmp_path / "right", "-o", tmp_path / "out", "--model", model, "--color",
               tmp_path / "mixed.mp4", "--skip-existing")
    assert r.exit_code == 1 and "1 of 3 pairs written" in r.output, r.output
    assert f"the disparity of {tmp_path / 'left' / '002.png'} is 144x48 and that of" in r.output, r.output
    assert (tmp_path / "out" / "002.pfm").is_file() and not (tmp_path / "mixed.mp4").exists()


def test_a_colour_video_keeps_its_timing_past_frames_that_failed(tmp_path):
    from icvp_infer.batch import BatchReport, Job, Outputs, write_color_video
    from icvp_infer.pairing import Pair

    disparity = np.tile(np.linspace(0, 60, 101, dtype=np.float32), (67, 1))  # odd width and height
    jobs = []
    for k in range(4):
        sio.write_pfm(tmp_path / f"{k}.pfm", disparity + 10 * k)
        jobs.append(Job(Pair(tmp_path / "v.avi", None, f"{k:06d}", frame=k), Outputs(tmp_path / f"{k}.pfm")))
    report = BatchReport(written=[jobs[1].pair.label, jobs[3].pair.label], skipped=[jobs[2].pair.label],
                         failures=[f"{jobs[0].pair.label}: cannot read frame 0"])
    black = write_color_video(tmp_path / "c.avi", jobs, report, 25.0, (0.0, 96.0))
    frames, fps = read_video(tmp_path / "c.avi")
    assert black == 1 and fps == 25 and len(frames) == 4 and frames[0].shape == (68, 102, 3)
    assert frames[0].max() < 16  # the failed first frame, black
    views = {k: sio.colorize(disparity + 10 * k, 0, 96) for k in (1, 2, 3)}
    for k in (1, 2, 3):  # the rest, in order, with one black row and column padding them to even sizes
        errors = {j: np.abs(frames[k][:67, :101] - view).mean() for j, view in views.items()}
        assert errors[k] < 4 and min(errors[j] for j in views if j != k) > 2 * errors[k], errors
        assert frames[k][67].mean() < frames[k][66].mean() / 3
        assert frames[k][:, 101].mean() < frames[k][:, 100].mean() / 3
    (tmp_path / "c.avi").write_bytes(b"an earlier video")
    report = BatchReport(failures=[f"{job.pair.label}: out of memory" for job in jobs])
    with pytest.raises(sio.ImageError, match="no frame to write into .*c.avi: none was matched"):
        write_color_video(tmp_path / "c.avi", jobs, report, 25.0, (0.0, 96.0))
    assert (tmp_path / "c.avi").read_bytes() == b"an earlier video"  # not clobbered, no temporary file left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0.pfm", "1.pfm", "2.pfm", "3.pfm", "c.avi"]
