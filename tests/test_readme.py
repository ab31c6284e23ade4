"""The README's Python API example runs as written (on the bundled model, the test pair and a
small authors'-format checkpoint standing in for ``ft.pt``), so the user's document cannot rot."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from icvp_infer import io as sio
from icvp_infer.models import bundled_model

from .conftest import FIXTURES, LEFT, RIGHT

README = Path(__file__).parents[1] / "README.md"


def python_api_example() -> str:
    section = README.read_text().split("## Python API", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_python_api_example_runs(tmp_path, monkeypatch):
    torch = pytest.importorskip("torch")
    shutil.copy(bundled_model(), tmp_path / "icvp.onnx")
    shutil.copy(FIXTURES / "paper_small.pt", tmp_path / "ft.pt")
    for side, image in (("left", LEFT), ("right", RIGHT)):
        shutil.copy(image, tmp_path / f"{side}.png")
        (tmp_path / f"{side}_dir").mkdir()
        for name in ("a", "b"):
            shutil.copy(image, tmp_path / f"{side}_dir" / f"{name}.png")
    left_rgb, right_rgb = sio.read_image(LEFT), sio.read_image(RIGHT)
    frame = np.concatenate([sio.decode_image(LEFT), sio.decode_image(RIGHT)], 1)
    sio.write_image(tmp_path / "frame.png", frame)
    video = cv2.VideoWriter(str(tmp_path / "stereo.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, frame.shape[1::-1])
    for _ in range(2):
        video.write(np.ascontiguousarray(frame[:, :, ::-1]))
    video.release()
    for side, image in (("left", LEFT), ("right", RIGHT)):  # two cameras' videos of two frames
        camera = cv2.VideoWriter(str(tmp_path / f"{side}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10,
                                 left_rgb.shape[1::-1])
        for _ in range(2):
            camera.write(cv2.imread(image))
        camera.release()
    tensors = [torch.from_numpy(img).permute(2, 0, 1)[None].float() for img in (left_rgb, right_rgb)]
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ICVP_MODEL", raising=False)
    names = {"left_rgb": left_rgb, "right_rgb": right_rgb, "left": tensors[0], "right": tensors[1]}
    exec(compile(python_api_example(), "README.md (Python API)", "exec"), names)

    assert names["disp"].shape == (1, 1, *left_rgb.shape[:2])  # the last `disp` is the torch model's
    assert names["default"].model_path == bundled_model()
    assert names["video"].get(cv2.CAP_PROP_POS_FRAMES) == 2  # both frames of the video were matched
    assert names["pred"].disparity.shape == left_rgb.shape[:2] and names["pred"].valid.any()
    report = names["report"]
    assert names["problems"] == [] and [Path(p).name for p in names["batch"].written] == ["a.png", "b.png"]
    assert sio.read_pfm(tmp_path / "out" / "a.pfm").shape == left_rgb.shape[:2]
    assert sorted(Path(p).name for p in names["on_ray"].written) == ["a.png", "b.png"]  # in the order they ended
    assert set(names["reserve"]) >= {"openvino-f32", "onnxruntime"}
    assert [w["left"] for w in names["outcome"]["written"]] == names["batch"].written
    assert (tmp_path / "out_color" / "b.png").is_file()
    assert len(names["matched"].written) == 2 and (tmp_path / "frames_out" / "000001.pfm").is_file()
    colour = cv2.VideoCapture(str(tmp_path / "disparity.mp4"))
    assert colour.get(cv2.CAP_PROP_FRAME_COUNT) == 2 and colour.get(cv2.CAP_PROP_FPS) == 10
    assert report.summary() and (tmp_path / "icvp.onnx").stat().st_size > 0
    assert np.isfinite(names["disp"].detach().numpy()).all()


CLIS = {"icvp-infer": "infer", "icvp-export": "export", "icvp-bench": "bench", "icvp-eval": "evaluate"}


def documented_commands() -> list[tuple[str, list[str]]]:
    """(program, options) of every icvp-* line in the READMEs' shell blocks, continuations joined."""
    commands = []
    for readme in (README, README.parent / "benchmarks" / "README.md"):
        for block in re.findall(r"```bash\n(.*?)```", readme.read_text(), re.S):
            for line in block.replace("\\\n", " ").splitlines():
                words = line.split("#", 1)[0].split()
                if words and words[0] in CLIS:
                    commands.append((words[0], [w.split("=", 1)[0] for w in words if w.startswith("-")]))
    return commands


def test_every_documented_option_exists():
    import importlib

    import typer

    commands = documented_commands()
    assert {program for program, _ in commands} == set(CLIS)
    for program, options in commands:
        app = importlib.import_module(f"icvp_infer.cli.{CLIS[program]}").app
        known = {o for p in typer.main.get_command(app).params for o in (*p.opts, *p.secondary_opts)}
        assert not set(options) - known, (program, sorted(set(options) - known))
