"""Engine choice (OpenVINO by default on CPU, ONNX Runtime one option away), precision, and the
OpenVINO engine's agreement with ONNX Runtime and its per-shape compilation."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

from icvp_infer import StereoMatcher, backends
from icvp_infer.backends import BackendChoice, ProviderUnavailableError, resolve_backend
from icvp_infer.errors import UsageError

pytest.importorskip("openvino")


@pytest.fixture
def no_cuda(monkeypatch):
    monkeypatch.setattr(backends, "ort_available_providers", lambda: ["CPUExecutionProvider"])


def test_default_is_openvino_on_cpu(no_cuda):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning when nothing was asked for
        assert resolve_backend(None) == BackendChoice("openvino")


def test_default_is_cuda_where_onnxruntime_has_it(monkeypatch):
    monkeypatch.setattr(backends, "ort_available_providers", lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert resolve_backend(None) == BackendChoice("onnxruntime", ("CUDAExecutionProvider", "CPUExecutionProvider"))


def test_default_without_openvino_is_onnxruntime_cpu(no_cuda, monkeypatch):
    monkeypatch.setattr(backends, "openvino_installed", lambda: False)
    assert resolve_backend(None) == BackendChoice("onnxruntime", ("CPUExecutionProvider",))


def test_named_providers(no_cuda):
    assert resolve_backend(["cpu"]) == BackendChoice("onnxruntime", ("CPUExecutionProvider",))
    assert resolve_backend("cpu") == BackendChoice("onnxruntime", ("CPUExecutionProvider",))  # not c, p, u
    assert resolve_backend(["openvino", "cpu"]) == BackendChoice("openvino")
    assert resolve_backend(["cpu", "openvino"]) == BackendChoice("onnxruntime", ("CPUExecutionProvider",))


def test_unknown_provider_name_is_refused_not_replaced(no_cuda):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # refused outright: no "not available; running on ..." warning
        with pytest.raises(UsageError, match="unknown provider 'openvno': use openvino, cpu, cuda"):
            resolve_backend(["openvno", "cpu"])
        with pytest.raises(UsageError, match="providers is empty"):
            resolve_backend([])
    assert resolve_backend(["CPUExecutionProvider", "OpenVINO"]) == BackendChoice("onnxruntime",
                                                                                  ("CPUExecutionProvider",))


def test_missing_provider_warns_or_raises(no_cuda):
    with pytest.warns(RuntimeWarning, match="CUDAExecutionProvider not available; running on OpenVINO"):
        assert resolve_backend(["cuda", "openvino"]) == BackendChoice("openvino")
    with pytest.warns(RuntimeWarning, match="running on CPUExecutionProvider"):
        assert resolve_backend(["cuda"]) == BackendChoice("onnxruntime", ("CPUExecutionProvider",))
    with pytest.raises(ProviderUnavailableError) as info:
        resolve_backend(["cuda", "cpu"], strict=True)
    assert "CUDAExecutionProvider" in str(info.value) and "running on" not in str(info.value)


def test_auto_precision_follows_the_cpu(reference_onnx, monkeypatch):
    monkeypatch.setattr(backends, "cpu_has_native_bf16", lambda: False)
    assert StereoMatcher(reference_onnx["paper"], providers=["openvino"]).precision == "f32"
    monkeypatch.setattr(backends, "cpu_has_native_bf16", lambda: True)
    assert StereoMatcher(reference_onnx["paper"], providers=["openvino"]).precision == "bf16"
    m = StereoMatcher(reference_onnx["paper"], providers=["openvino"], precision="f32")
    assert (m.engine, m.providers, m.precision) == ("openvino", ["OpenVINO CPU"], "f32")
    assert m.describe() == "openvino (OpenVINO CPU), f32"


def test_precision_reported_is_what_openvino_runs(reference_onnx, reference_pair):
    """bf16 on a CPU without native bf16 ran f32 while the matcher said bf16 (OpenVINO ignores the
    hint there): it now warns and says f32; on a bf16 CPU it says bf16. Either way ``precision``
    is the compiled model's own after a pair has run."""
    left, right = reference_pair
    if backends.cpu_has_native_bf16():
        m = StereoMatcher(reference_onnx["general"], providers=["openvino"], precision="bf16")
        expected = "bf16"
    else:
        with pytest.warns(RuntimeWarning, match="no bf16 natively .*OpenVINO runs f32 instead"):
            m = StereoMatcher(reference_onnx["general"], providers=["openvino"], precision="bf16")
        expected = "f32"
    assert m.precision == expected
    m.predict(left, right)
    compiled = m._engine.core.compile_model(m._engine.model, "CPU", m._engine.config)
    assert m.precision == expected == compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()
    assert m.describe().endswith(f", {expected}")


@pytest.mark.parametrize("provider", ["openvino", "cpu"])
def test_one_matcher_shared_by_threads(reference_onnx, reference_pair, provider):
    """A matcher shared by two threads (two camera callbacks) gives each its own right answer;
    OpenVINO had failed half the calls with "Infer Request is busy"."""
    import threading

    left, right = reference_pair
    m = StereoMatcher(reference_onnx["general"], providers=[provider])
    pairs = [(left, right), (np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))]
    expected = [m.predict(*pair) for pair in pairs]
    outcomes: list[object] = []

    def work(index: int) -> None:
        for _ in range(4):
            try:
                outcomes.append(np.array_equal(m.predict(*pairs[index]), expected[index]))
            except Exception as exc:  # noqa: BLE001  (the failure is the finding)
                outcomes.append(repr(exc))

    threads = [threading.Thread(target=work, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert outcomes == [True] * 8


def test_precision_errors(reference_onnx):
    with pytest.raises(ValueError, match="needs the openvino provider"):
        StereoMatcher(reference_onnx["paper"], providers=["cpu"], precision="bf16")
    with pytest.raises(ValueError, match="precision must be one of"):
        StereoMatcher(reference_onnx["paper"], providers=["openvino"], precision="int4")


def test_openvino_matches_onnxruntime(reference_onnx, reference_pair):
    """Same file, two engines: f32 agrees to float rounding, at the reference size and an odd one
    (padded by the matcher), and with the left-right check (batch of two)."""
    left, right = reference_pair
    ort_m = StereoMatcher(reference_onnx["general"], providers=["cpu"])
    ov_m = StereoMatcher(reference_onnx["general"], providers=["openvino"], precision="f32")
    for crop in (np.s_[:, :], np.s_[5:90, 3:131]):
        a, b = ort_m.predict(left[crop], right[crop]), ov_m.predict(left[crop], right[crop])
        assert a.shape == b.shape and np.abs(a - b).max() < 1e-2
    a, b = ort_m.match(left, right, lr_check=1.0), ov_m.match(left, right, lr_check=1.0)
    assert (a.valid != b.valid).mean() < 1e-3


def test_openvino_compiles_once_per_shape(reference_onnx, reference_pair, monkeypatch):
    monkeypatch.setenv(backends.OPENVINO_CACHE_ENV, "off")  # every compilation counted: none loaded from the cache
    m = StereoMatcher(reference_onnx["paper"], providers=["openvino"], precision="f32")
    compiled = []
    real = m._engine.core.compile_model
    monkeypatch.setattr(m._engine.core, "compile_model", lambda *a, **k: compiled.append(1) or real(*a, **k))
    left, right = reference_pair
    first = m.predict(left, right)
    for _ in range(3):
        assert np.array_equal(m.predict(left, right), first)  # a video of same-size frames
    assert len(compiled) == 1
    m.predict(left[:48], right[:48])  # a new size compiles once...
    m.predict(left[:48], right[:48])
    assert len(compiled) == 2
    m.predict(left, right)  # ...and only the latest size stays compiled (memory)
    assert len(compiled) == 3


def test_tensorrt_keeps_its_engines_in_a_cache(tmp_path, monkeypatch):
    """TensorRT's engine and timing caches in $ICVP_TENSORRT_CACHE (else the user's cache
    folder), made when missing; a folder that cannot be made leaves TensorRT without them."""
    from icvp_infer.backends import TENSORRT_CACHE_ENV, provider_entries

    trt, cuda, cpu = "TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"
    monkeypatch.setenv(TENSORRT_CACHE_ENV, str(tmp_path / "trt"))
    entries = provider_entries([trt, cuda, cpu])
    assert entries[1:] == [cuda, cpu] and entries[0][0] == trt and (tmp_path / "trt").is_dir()
    assert entries[0][1] == {"trt_engine_cache_enable": "True", "trt_engine_cache_path": str(tmp_path / "trt"),
                             "trt_timing_cache_enable": "True", "trt_timing_cache_path": str(tmp_path / "trt")}
    monkeypatch.delenv(TENSORRT_CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert provider_entries([trt])[0][1]["trt_engine_cache_path"] == str(tmp_path / "xdg" / "icvp-infer" / "tensorrt")
    (tmp_path / "file").write_text("")
    monkeypatch.setenv(TENSORRT_CACHE_ENV, str(tmp_path / "file" / "trt"))
    with pytest.warns(RuntimeWarning, match="TensorRT builds its engines anew in every process: cannot make"):
        assert provider_entries([trt, cpu]) == [trt, cpu]
    assert provider_entries([cpu]) == [cpu]  # no folder asked for without TensorRT


def test_openvino_keeps_compiled_models_in_a_cache(reference_onnx, reference_pair, tmp_path, monkeypatch):
    """A later process (here a fresh matcher) loads what OpenVINO compiled for a shape from
    $ICVP_OPENVINO_CACHE instead of compiling it again, with the same output; ``off`` keeps
    none; a folder that cannot be made leaves OpenVINO without one, with a warning."""
    from icvp_infer.backends import OPENVINO_CACHE_ENV

    left, right = reference_pair
    monkeypatch.setenv(OPENVINO_CACHE_ENV, str(tmp_path / "ov"))

    def disparity(crop=np.s_[:, :]) -> np.ndarray:
        return StereoMatcher(reference_onnx["paper"], providers=["openvino"], precision="f32").predict(left[crop],
                                                                                                        right[crop])

    first = disparity()
    blobs = {p: p.stat().st_mtime_ns for p in (tmp_path / "ov").glob("*.blob")}
    assert len(blobs) == 1
    assert np.array_equal(disparity(), first)
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "ov").glob("*.blob")} == blobs  # loaded, not compiled anew
    disparity(np.s_[:48])
    assert len(list((tmp_path / "ov").glob("*.blob"))) == 2  # one per input shape
    blob = next(iter(blobs))
    blob.write_bytes(blob.read_bytes()[:100000])  # damaged (a full disk, another tool): compiled and written anew
    assert np.array_equal(disparity(), first) and blob.stat().st_size > 100000
    assert not [p for p in (tmp_path / "ov").iterdir() if p.name.startswith(".")]  # no temporary file left
    monkeypatch.setenv(OPENVINO_CACHE_ENV, "off")
    matcher = StereoMatcher(reference_onnx["paper"], providers=["openvino"], precision="f32")
    assert matcher._engine.cache is None and np.array_equal(matcher.predict(left, right), first)
    (tmp_path / "file").write_text("")
    monkeypatch.setenv(OPENVINO_CACHE_ENV, str(tmp_path / "file" / "ov"))
    with pytest.warns(RuntimeWarning, match="OpenVINO compiles the graph anew in every process: cannot make the cache"):
        assert np.array_equal(disparity(), first)
    monkeypatch.delenv(OPENVINO_CACHE_ENV)  # the default folder, which cannot be made here: no warning
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "file"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.array_equal(disparity(), first)


def test_a_cache_is_pruned_oldest_first(tmp_path):
    from icvp_infer.backends import prune_cache

    for k in range(4):
        (tmp_path / f"{k}.blob").write_bytes(bytes(2**20))
        os.utime(tmp_path / f"{k}.blob", (1000 + 100 * k, 1000 + 100 * k))
    (tmp_path / "notes.txt").write_bytes(bytes(2**22))  # not the cache's
    prune_cache(tmp_path, 2.5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["2.blob", "3.blob", "notes.txt"]
    prune_cache(tmp_path, 2.5)
    assert len(list(tmp_path.glob("*.blob"))) == 2
