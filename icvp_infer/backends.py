"""The engines that run an exported ICVP graph: OpenVINO and ONNX Runtime, behind one interface.

Both read the same ``.onnx`` file. ``StereoMatcher`` picks one with ``resolve_backend`` and
never touches an engine directly; an engine takes padded float32 (B, 3, H, W) RGB 0..255 and
returns (B, 1, H, W) disparity in px.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import threading
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import ImageError, ModelError, ProviderUnavailableError, UsageError, one_line
from .int8 import Int8Table, quantize_top_level
from .io import atomic_write, sha256_file
from .limits import cpu_model_and_flags, release_freed_memory

if TYPE_CHECKING:
    import onnxruntime

#: Short provider names -> ONNX Runtime execution providers. ``openvino`` is not among them:
#: it names the OpenVINO runtime itself (``OPENVINO``), which reads the same ONNX file.
ORT_PROVIDERS = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "trt": "TensorrtExecutionProvider",
    "coreml": "CoreMLExecutionProvider",
    "dml": "DmlExecutionProvider",
    "rocm": "ROCMExecutionProvider",
}
OPENVINO = "openvino"
#: OpenVINO inference precisions: ``auto`` is bf16 where the CPU computes bf16 natively
#: (AVX512-BF16 or AMX), else int8 where the graph is calibrated for it, else f32. ``int8``: f32
#: with the 3D network's top level in int8 (``icvp_infer.int8``).
PRECISIONS = ("auto", "f32", "bf16", "int8")
#: Compiled OpenVINO models kept per input shape (B, 3, H, W): a new shape compiles once (1-3 s
#: for the presets at 576x960), a batch or video of same-size pairs never recompiles. Each
#: compiled model holds its own activation memory, so only the latest is kept: the memory rule
#: (``icvp_infer.memory``) then holds, and going back to an earlier size compiles again. Besides
#: it, ``scale="auto"``'s probe (the pair at a quarter of its size) keeps its own in a slot of its
#: own, which the memory check counts (``memory.AUTO_PROBE_MB``), so that a stream of ``auto``
#: pairs never recompiles the probe and the match in turn.
OPENVINO_CACHED_SHAPES = 1
#: Where TensorRT keeps the engines it builds for a graph and input shape, and its timing cache,
#: so that a process after the first starts in seconds instead of rebuilding for minutes: this
#: variable's folder, else ~/.cache/icvp-infer/tensorrt ($XDG_CACHE_HOME where set).
TENSORRT_CACHE_ENV = "ICVP_TENSORRT_CACHE"
#: Where the OpenVINO engine keeps the models it compiles, one file per graph, input shape,
#: settings, OpenVINO version and CPU (``OpenVinoEngine.cache_key``), so that a later process
#: loads one instead of compiling it: the bundled model at 576x960 on a 2-core AMD EPYC, 1.5 ->
#: 0.6 s. Each file is written atomically, so processes sharing the folder (Ray workers, a job
#: array) never read a half-written one. This variable's folder, else
#: ~/.cache/icvp-infer/openvino ($XDG_CACHE_HOME where set); ``off``: no cache.
OPENVINO_CACHE_ENV = "ICVP_OPENVINO_CACHE"
#: The OpenVINO cache is pruned to this many MB, the oldest compiled models first (each is
#: about the size of its graph: 11 MB for the bundled model).
OPENVINO_CACHE_MB = 1024


def openvino_installed() -> bool:
    return importlib.util.find_spec("openvino") is not None


def ort_available_providers() -> list[str]:
    import onnxruntime as ort

    return list(ort.get_available_providers())


@dataclass(frozen=True)
class BackendChoice:
    """What to run: ``engine`` is ``openvino`` or ``onnxruntime``; ``ort_providers`` the ONNX
    Runtime providers in order (empty for OpenVINO)."""

    engine: str
    ort_providers: tuple[str, ...] = ()

    @property
    def on_cpu(self) -> bool:
        """OpenVINO (CPU), or ONNX Runtime with its CPU provider first."""
        return self.engine == OPENVINO or self.ort_providers[:1] == ("CPUExecutionProvider",)


def provider_names(requested: str | Sequence[str]) -> list[str]:
    """``OPENVINO`` or the ONNX Runtime provider name of each requested name, in order.
    UsageError for an empty list or a name that is neither a short name nor an ONNX Runtime
    provider name (``...ExecutionProvider``): a typo must not quietly run another engine."""
    names = [requested] if isinstance(requested, str) else list(requested)
    if not names:
        raise UsageError("providers is empty; give at least one name or None")
    unknown = [n for n in names if n.lower() != OPENVINO and n.lower() not in ORT_PROVIDERS
               and not n.endswith("ExecutionProvider")]
    if unknown:
        raise UsageError(f"unknown provider {unknown[0]!r}: use {OPENVINO}, {', '.join(ORT_PROVIDERS)} or an ONNX "
                         "Runtime provider name (...ExecutionProvider)")
    return [OPENVINO if n.lower() == OPENVINO else ORT_PROVIDERS.get(n.lower(), n) for n in names]


def check_providers(requested: str | Sequence[str] | None, precision: str = "auto") -> None:
    """Before any engine is opened: UsageError for an unknown provider name (``provider_names``)
    or for bf16 or int8 asked of providers none of which is OpenVINO (ONNX Runtime runs the graph's own
    precision). ``requested`` None: the default choice, always valid."""
    if requested is None:
        return
    names = provider_names(requested)
    if precision in ("bf16", "int8") and OPENVINO not in names:
        raise UsageError(f"precision {precision} needs the openvino provider (ONNX Runtime runs the graph's own)")


def resolve_backend(requested: str | Sequence[str] | None, strict: bool = False) -> BackendChoice:
    """Choose the engine from a preference list of short names ('openvino', 'cuda', 'cpu', ...)
    or ONNX Runtime provider names.

    ``None``: CUDA through ONNX Runtime when it is available, else OpenVINO (the fastest CPU
    path) when installed, else ONNX Runtime CPU. A list: its first available entry decides the
    engine; for ONNX Runtime every available requested provider is kept, in order. A missing one
    warns, naming what runs instead, or raises ``ProviderUnavailableError`` with ``strict``.
    """
    available = ort_available_providers()
    if requested is None:
        if "CUDAExecutionProvider" in available:
            return BackendChoice("onnxruntime", ("CUDAExecutionProvider", "CPUExecutionProvider"))
        if openvino_installed():
            return BackendChoice(OPENVINO)
        return BackendChoice("onnxruntime", ("CPUExecutionProvider",))
    wanted = provider_names(requested)
    usable = {n for n in wanted if (n == OPENVINO and openvino_installed()) or n in available}
    missing = [n for n in wanted if n not in usable]
    if missing:
        what = ", ".join("openvino (pip install openvino)" if n == OPENVINO else n for n in missing)
        if strict:
            raise ProviderUnavailableError(f"requested provider(s) not available: {what} "
                                           f"(onnxruntime has {', '.join(available)})")
    first = next((n for n in wanted if n in usable), None)
    if first == OPENVINO:
        choice = BackendChoice(OPENVINO)
    else:
        providers = tuple(n for n in wanted if n in usable and n != OPENVINO) or ("CPUExecutionProvider",)
        choice = BackendChoice("onnxruntime", providers)
    if missing:
        runs = "OpenVINO" if choice.engine == OPENVINO else ", ".join(choice.ort_providers)
        warnings.warn(f"provider(s) {what} not available; running on {runs}", RuntimeWarning, stacklevel=3)
    return choice


def openvino_precision(precision: str, int8_calibrated: bool = False) -> str:
    """The precision OpenVINO runs for a requested one: ``auto`` is bf16 where the CPU computes
    it natively, else int8 for a graph calibrated for it (``int8_calibrated``), else f32."""
    if precision != "auto":
        return precision
    return "bf16" if cpu_has_native_bf16() else "int8" if int8_calibrated else "f32"


@cache
def cpu_identity() -> tuple[str, tuple[str, ...], tuple[str, ...]]:
    """The CPU as OpenVINO's compiled models depend on it: OpenVINO's name for it, its
    optimization capabilities (``BF16`` where it computes bf16 natively), and the instruction-set
    flags (``limits.cpu_model_and_flags``)."""
    import openvino as ov

    core = ov.Core()
    return (core.get_property("CPU", "FULL_DEVICE_NAME"),
            tuple(sorted(core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))), cpu_model_and_flags()[1])


def cpu_has_native_bf16() -> bool:
    """True where OpenVINO's CPU plugin computes bf16 in hardware (AVX512-BF16 or AMX)."""
    return "BF16" in cpu_identity()[1]


def cache_folder(env: str, name: str) -> Path | None:
    """A cache's folder: ``$env``, else ``~/.cache/icvp-infer/NAME`` (``$XDG_CACHE_HOME`` where
    set); None where ``$env`` is ``off``."""
    value = os.environ.get(env, "")
    if value.strip().lower() == "off":
        return None
    if value:
        return Path(value)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "icvp-infer" / name


def tensorrt_cache() -> Path | None:
    """The folder of TensorRT's engine and timing caches (``TENSORRT_CACHE_ENV``)."""
    return cache_folder(TENSORRT_CACHE_ENV, "tensorrt")


def made_cache(folder: Path | None, what: str, env: str, quiet_by_default: bool = False) -> Path | None:
    """``folder``, made if missing; None where it cannot be made (or is None: switched off),
    with a warning naming ``what`` goes without it, unless ``quiet_by_default`` and the folder
    is the default one (``$env`` unset: a read-only home in a container is no reason to warn
    on every run)."""
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        if os.environ.get(env) or not quiet_by_default:
            warnings.warn(f"{what}: cannot make the cache folder {folder} ({exc.strerror}; set {env})",
                          RuntimeWarning, stacklevel=3)
        return None
    return folder


def prune_cache(folder: Path, limit_mb: float, pattern: str = "*.blob") -> None:
    """Remove the oldest files of ``folder`` matching ``pattern`` until they take at most
    ``limit_mb`` MB; files that vanish or cannot be removed (another process) are passed over,
    and so are hidden ones (being written, ``io.atomic_write``)."""
    files = []
    for path in folder.glob(pattern):
        if path.name.startswith("."):
            continue
        try:
            info = path.stat()
        except OSError:
            continue
        files.append((info.st_mtime, info.st_size, path))
    total = sum(size for _, size, _ in files)
    for _, size, path in sorted(files):
        if total <= limit_mb * 2**20:
            break
        try:
            path.unlink()
        except OSError:
            continue
        total -= size


def provider_entries(providers: Sequence[str]) -> list[str | tuple[str, dict[str, str]]]:
    """ONNX Runtime's providers with their options: TensorRT with its engine and timing caches
    in ``tensorrt_cache()`` (ONNX Runtime keys each engine by the graph and the input shapes),
    made if missing; without them, with a warning, where the folder cannot be made."""
    entries: list[str | tuple[str, dict[str, str]]] = []
    for name in providers:
        if name != ORT_PROVIDERS["tensorrt"]:
            entries.append(name)
            continue
        folder = made_cache(tensorrt_cache(), "TensorRT builds its engines anew in every process", TENSORRT_CACHE_ENV)
        if folder is None:
            entries.append(name)
            continue
        entries.append((name, {"trt_engine_cache_enable": "True", "trt_engine_cache_path": str(folder),
                               "trt_timing_cache_enable": "True", "trt_timing_cache_path": str(folder)}))
    return entries


class OrtEngine:
    """ONNX Runtime session on an ICVP graph."""

    engine = "onnxruntime"

    def __init__(self, path: Path, providers: Sequence[str], threads: int | None,
                 outputs: Sequence[str] | None = None) -> None:
        import onnxruntime as ort

        try:
            self.session = ort.InferenceSession(str(path), session_options(threads),
                                                providers=provider_entries(providers))
        except Exception as exc:
            raise ModelError(f"not a loadable ONNX model: {path} ({one_line(exc)[:200]})") from exc
        self.props = dict(self.session.get_modelmeta().custom_metadata_map)
        self.inputs = {i.name: (i.type, list(i.shape)) for i in self.session.get_inputs()}
        self.outputs = {o.name: list(o.shape) for o in self.session.get_outputs()}
        #: What ``run`` returns (ONNX Runtime computes every output whatever is fetched).
        self.fetched = [n for n in self.outputs if outputs is None or n in outputs]
        self.providers: list[str] = self.session.get_providers()
        self.precision = self.props.get("icvp.precision", "fp32")

    def run(self, left: np.ndarray, right: np.ndarray, probe: bool = False) -> dict[str, np.ndarray]:
        """(N, 3, H, W) float32 RGB pair -> {output name: (N, 1, H, W) float32} of ``fetched``
        (``probe``, ``scale="auto"``'s: the same; ONNX Runtime keeps nothing per shape)."""
        return dict(zip(self.fetched, self.session.run(self.fetched, {"left": left, "right": right})))

    def release_probe(self) -> None:
        """Nothing to drop (``OpenVinoEngine.release_probe``)."""


class OpenVinoEngine:
    """OpenVINO CPU on an ICVP graph, compiled for each input shape (static shapes are 1.5x
    faster and need 2.5x less memory than one dynamic-shape compilation here). ``outputs``: the
    graph outputs to compute (None: all); the others are left out of the compiled graph."""

    engine = OPENVINO

    def __init__(self, path: Path, precision: str, threads: int | None, outputs: Sequence[str] | None = None) -> None:
        import openvino as ov

        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.core = ov.Core()
        # Asked first, so that OpenVINO's other frontends never try (and log over stderr) a non-ONNX file.
        if not ov.frontend.FrontEndManager().load_by_framework("onnx").supported(str(path)):
            raise ModelError(f"not a loadable ONNX model: {path} (OpenVINO's ONNX reader does not accept it)")
        try:
            self.model = self.core.read_model(str(path))
        except Exception as exc:
            raise ModelError(f"not a loadable ONNX model: {path} ({openvino_message(exc)[:200]})") from exc
        # The ONNX frontend keeps metadata_props under rt_info["framework"].
        framework = self.model.get_rt_info()["framework"] if self.model.has_rt_info(["framework"]) else {}
        self.props = {k: str(v.astype(str)) for k, v in dict(framework).items()}
        self.inputs = {p.get_any_name(): (_ov_type(p.get_element_type()), _ov_shape(p.get_partial_shape()))
                       for p in self.model.inputs}
        self.outputs = {p.get_any_name(): _ov_shape(p.get_partial_shape()) for p in self.model.outputs}
        for result in list(self.model.get_results()):  # an unused output's nodes are then not compiled
            if outputs is not None and not result.output(0).get_names() & set(outputs):
                self.model.remove_result(result)
        self.fetched = [p.get_any_name() for p in self.model.outputs]
        table = Int8Table.from_props(self.props)
        if precision == "int8" and table is None:
            raise UsageError(f"precision int8 needs a graph calibrated for it: {path.name} is not (icvp-export "
                             "--int8-calibration)")
        self.precision = openvino_precision(precision, table is not None)
        if self.precision == "int8":
            quantize_top_level(self.model, table)
        self.config = {"INFERENCE_PRECISION_HINT": "f32" if self.int8_top else self.precision,
                       "PERFORMANCE_HINT": "LATENCY"}
        if self.precision == "bf16" and not cpu_has_native_bf16():
            warnings.warn("bf16 asked for, but this CPU computes no bf16 natively (no avx512_bf16 or amx_bf16): "
                          "OpenVINO runs f32 instead", RuntimeWarning, stacklevel=4)
            self.precision = "f32"  # what OpenVINO's CPU plugin does; read back from each compiled model
        if threads:
            self.config["INFERENCE_NUM_THREADS"] = int(threads)
        self.providers = ["OpenVINO CPU"]
        self.outputs_kept = outputs
        self.cache = made_cache(cache_folder(OPENVINO_CACHE_ENV, "openvino"),
                                "OpenVINO compiles the graph anew in every process", OPENVINO_CACHE_ENV,
                                quiet_by_default=True)
        self.graph_digest = sha256_file(path) if self.cache is not None else None  # of the file read above
        self._compiled: dict[tuple[int, ...], object] = {}  # infer requests by shape, most recently used last
        self._probe: dict[tuple[int, ...], object] = {}  # scale="auto"'s probe's (OPENVINO_CACHED_SHAPES)
        self._lock = threading.Lock()  # an infer request runs one inference at a time

    def _request(self, shape: tuple[int, ...], probe: bool = False):
        kept = self._probe if probe else self._compiled
        if shape in kept:
            kept[shape] = kept.pop(shape)  # most recently used last
            return kept[shape]
        while len(kept) >= OPENVINO_CACHED_SHAPES:
            kept.pop(next(iter(kept)))
        with _openvino_errors():
            compiled = self._compile(shape)
        if not self.int8_top:
            self.precision = compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()  # what runs
        kept[shape] = compiled.create_infer_request()
        return kept[shape]

    def release_probe(self) -> None:
        """Drop the probe's compiled model (a match without ``scale="auto"`` does not count it)."""
        with self._lock:
            self._probe.clear()

    def cache_key(self, shape: tuple[int, ...]) -> str:
        """What a compiled model depends on, hashed: the graph file and the outputs kept, the
        input shape, the compile settings, OpenVINO's version and the CPU (``cpu_identity``)."""
        import openvino as ov

        facts = [self.graph_digest, sorted(self.outputs_kept or ()), list(shape), sorted(self.config.items()),
                 ov.get_version(), cpu_identity(), self.int8_top]
        return hashlib.sha256(json.dumps(facts, default=str).encode()).hexdigest()[:40]

    @property
    def int8_top(self) -> bool:
        """Whether the top level runs in int8: compiled with the f32 hint, ``precision`` stays int8."""
        return self.precision == "int8"

    def _compile(self, shape: tuple[int, ...]):
        """The model compiled for ``shape``: from the cache where it holds it (a file that does
        not load is removed), else compiled and, with a cache, written to it (a cache that cannot
        be written warns once and is used no more)."""
        import io

        blob = self.cache / f"{self.cache_key(shape)}.blob" if self.cache is not None else None
        if blob is not None and blob.is_file():
            try:
                return self.core.import_model(io.BytesIO(blob.read_bytes()), "CPU", self.config)
            except (RuntimeError, OSError):  # damaged, or gone meanwhile (pruned): compiled anew below
                with suppress(OSError):
                    blob.unlink(missing_ok=True)
        self.model.reshape({"left": list(shape), "right": list(shape)})  # only for compiling
        compiled = self.core.compile_model(self.model, "CPU", self.config)
        if blob is not None:
            try:
                atomic_write(blob, lambda tmp: tmp.write_bytes(compiled.export_model().getvalue()))
                release_freed_memory()  # the export's buffers (else +25 MB on the next inference's peak)
            except (ImageError, RuntimeError) as exc:
                if os.environ.get(OPENVINO_CACHE_ENV):  # the default folder fails quietly, as in made_cache
                    warnings.warn(f"OpenVINO compiles the graph anew in every process: cannot write its cache "
                                  f"({one_line(exc)}; set {OPENVINO_CACHE_ENV})", RuntimeWarning, stacklevel=5)
                self.cache = None
            else:
                prune_cache(self.cache, OPENVINO_CACHE_MB)
        return compiled

    def run(self, left: np.ndarray, right: np.ndarray, probe: bool = False) -> dict[str, np.ndarray]:
        """(N, 3, H, W) float32 RGB pair -> {output name: (N, 1, H, W) float32} of ``fetched``.
        ``probe``: ``scale="auto"``'s probe, compiled in a slot of its own (``OPENVINO_CACHED_SHAPES``).
        Thread-safe: calls from several threads run one after another (two at once had
        failed with "Infer Request is busy")."""
        with self._lock:
            request = self._request(tuple(left.shape), probe)
            with _openvino_errors():
                request.infer({"left": left, "right": right})
            return {name: np.array(request.get_tensor(name).data, copy=True) for name in self.fetched}


def openvino_message(exc: BaseException) -> str:
    """What went wrong, in one line: OpenVINO's messages start with the C++ source line
    ("Exception from src/...") and end with it."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[-1] if lines and lines[0].startswith("Exception from src/") else one_line(exc)


@contextmanager
def _openvino_errors() -> Iterator[None]:
    """OpenVINO's RuntimeErrors re-raised with ``openvino_message``."""
    try:
        yield
    except RuntimeError as exc:
        raise RuntimeError(openvino_message(exc)) from exc


def session_options(threads: int | None = None) -> onnxruntime.SessionOptions:
    """ONNX Runtime session options used for ICVP graphs (also by icvp-bench).

    Memory-pattern planning is off: with dynamic shapes it doubled the CPU peak from the
    second run on (3.8 -> 7.8 GB for ``general`` at 576x960) and made runs no faster. The CPU
    memory arena stays on: without it the bundled model's peak rose 1.5-1.9x and runs took 1.9-3.2x
    as long (benchmarks/README.md, "Windowed regression in two passes").
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.enable_mem_pattern = False
    if threads:
        options.intra_op_num_threads = threads
    options.log_severity_level = 3
    return options


def open_engine(path: str | os.PathLike[str], choice: BackendChoice, precision: str = "auto",
                threads: int | None = None, outputs: Sequence[str] | None = None) -> OrtEngine | OpenVinoEngine:
    """The engine for ``choice`` on the graph at ``path``; ``outputs``: the graph outputs its
    ``run`` returns (None: all of them)."""
    path = Path(path)
    if choice.engine == OPENVINO:
        return OpenVinoEngine(path, precision, threads, outputs)
    if precision not in ("auto", "f32"):
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        raise ValueError(f"precision {precision} needs the openvino provider (ONNX Runtime runs the graph's own)")
    return OrtEngine(path, choice.ort_providers, threads, outputs)


def _ov_shape(shape) -> list[int | str]:
    return [d.get_length() if d.is_static else "?" for d in shape]


def _ov_type(element_type) -> str:
    return {"f32": "tensor(float)", "f16": "tensor(float16)"}.get(element_type.get_type_name(),
                                                                   element_type.get_type_name())
