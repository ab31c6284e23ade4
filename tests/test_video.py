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
])
def test_video_misuse_is_one_line(tmp_path, model, views, case, message, code):
    video = write_video(tmp_path / "v.avi", views[0])
    args = {"image_right": [video, RIGHT], "video_right": [LEFT, video], "same": [video, video],
            "ray": [video, video, "--engine", "ray"], "shard": [video, video, "--shard", "0/2"]}.get(case)
    if case == "not_a_video":
        (tmp_path / "notes.mp4").write_text("not a video")
        args = [tmp_path / "notes.mp4", video]
    r = invoke(*args, "-o", tmp_path / "out", "--model", model)
    assert r.exit_code == code and message in r.output and "Traceback" not in r.output, r.output
    assert not (tmp_path / "out").exists()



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
