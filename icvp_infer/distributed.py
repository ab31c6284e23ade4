"""The batch on Ray: the same jobs and the same per-pair steps as the local loop
(``batch.process_pair``), on a pool of actors that each load the model once and hold
``PAIRS_PER_WORKER`` pairs, so that one is read or written while another matches.

Needs the ``ray`` extra (``pip install "icvp-infer[ray]"``). Paths must be visible to every
worker (a shared filesystem). Without an address (``--ray-address`` or ``RAY_ADDRESS``) a local
Ray is started without dashboard and shut down at the end; an already initialised Ray (a
caller's) is used as it is and left running.
"""

from __future__ import annotations

import os
import socket
import warnings
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from types import ModuleType
from typing import NamedTuple

from .backends import OPENVINO, openvino_precision, resolve_backend
from .batch import (
    BatchReport,
    Job,
    PairOptions,
    done,
    needs_confidence,
    pipeline_mb,
    process_pair,
    read_pair,
)
from .errors import PAIR_ERRORS, InputError, OutputStorageError, UsageError, one_line, pair_failure, pair_warnings
from .memory import CPU_ENGINE_KEYS, engine_key, same_engine_keys
from .runtime import StereoMatcher
from .video import NOT_SHARED_OUT

#: Intra-op threads per CPU worker by default: conv networks scale sub-linearly with threads, so
#: several 4-thread workers outrun one worker with all cores.
THREADS_PER_CPU_WORKER = 4


@dataclass(frozen=True)
class RayOptions:
    """``workers`` None: one per GPU with CUDA, else as many as the nodes seat (cores //
    threads, and node memory // ``worker_mb``); ``threads`` None: the cores divided among the
    workers (CPU), so that workers x threads = cores. ``worker_mb``: the memory each CPU worker
    reserves on its node (Ray's ``memory`` resource), so that workers on one node never start
    more pairs at once than its memory holds: MB, or MB by the memory rules' key of the engine
    that runs them (``worker_memory_mb``), of which the largest among the keys of the cluster's
    nodes is reserved (``nodes_rules_keys``); None: none reserved."""

    address: str | None = None
    workers: int | None = None
    threads: int | None = None
    matcher_kwargs: dict = field(default_factory=dict)  # providers, precision, max_memory
    worker_mb: float | dict[str, float] | None = None


#: Pairs, spread over the batch, whose sizes decide what each Ray worker reserves.
MEMORY_SAMPLE_PAIRS = 8


def worker_memory_mb(matcher: StereoMatcher, jobs: list[Job], options: PairOptions) -> dict[str, float] | None:
    """By the memory rules' key of the CPU engine a worker runs (``memory.CPU_ENGINE_KEYS``: the
    nodes' CPUs need not be this one's), the largest peak memory of matching, as ``options``
    say, the pairs of a sample of ``MEMORY_SAMPLE_PAIRS`` spread over ``jobs`` (they stand for
    the batch; each worker still checks every pair), from ``matcher``'s graph's rule there, with
    the files of the worker's other pair beside it (``batch.pipeline_mb``), whatever engine the
    driver's ``matcher`` runs itself. None without jobs, or when no sampled image can be read
    (those pairs fail by name in the batch)."""
    sample = jobs[::max(1, len(jobs) // MEMORY_SAMPLE_PAIRS)][:MEMORY_SAMPLE_PAIRS]
    sizes = []
    for job in sample:
        try:
            sizes.append(read_pair(job.pair)[0].shape[:2])
        except (OSError, ValueError, MemoryError):  # its worker reports it
            continue
    peaks = {}
    for key in CPU_ENGINE_KEYS:
        matches = [(matcher.pair_memory_mb(h, w, scale=options.scale, size=options.size, lr_check=options.lr_check,
                                           key=key), h, w) for h, w in sizes]
        if sizes and all(match is not None for match, _, _ in matches):
            peaks[key] = max(match + pipeline_mb(h, w) for match, h, w in matches)
    return peaks or None


def rules_key_here(providers: list[str] | None, precision: str) -> str | None:
    """The memory rules' key (``memory.engine_key``) of the engine a CPU worker on this machine
    runs with these ``StereoMatcher`` arguments; None where it would not run on a CPU."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a missing provider: the workers warn
        choice = resolve_backend(providers or None)
    if not choice.on_cpu:
        return None
    return engine_key(choice.engine, openvino_precision(precision) if choice.engine == OPENVINO else "fp32")


#: Seconds the nodes are given to say their engines' rules keys before the largest estimate is reserved.
PROBE_TIMEOUT_S = 60


def nodes_rules_keys(ray, node_ids: list[str], matcher_kwargs: dict) -> set[str] | None:
    """The memory rules' keys (``rules_key_here``) of the CPU workers ``matcher_kwargs`` start on
    the nodes ``node_ids``, asked of each node by a task pinned there; None where a node does not
    answer within ``PROBE_TIMEOUT_S`` (then every key's estimate stands)."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    probe = ray.remote(rules_key_here)
    args = (matcher_kwargs.get("providers"), matcher_kwargs.get("precision", "auto"))
    refs = [probe.options(num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(node, soft=False))
            .remote(*args) for node in node_ids]
    try:
        return {key for key in ray.get(refs, timeout=PROBE_TIMEOUT_S) if key is not None}
    except Exception:  # a node gone or too slow, whatever Ray raises for it
        return None


def estimate_for_nodes(worker_mb: float | dict[str, float] | None, keys: set[str] | None) -> float | None:
    """What ``RayOptions.worker_mb`` asks a worker to reserve on nodes whose engines have the
    rules' ``keys``: a number as it is; by key, the largest of those keys' (of all keys where
    ``keys`` is None or names none of them)."""
    if not isinstance(worker_mb, dict):
        return worker_mb
    ours = [mb for key, mb in worker_mb.items() if keys and key in keys]
    return max(ours or worker_mb.values(), default=None)


def import_ray() -> ModuleType:
    try:
        import ray
    except ImportError:
        raise UsageError("--engine ray needs Ray: pip install \"icvp-infer[ray]\"") from None
    return ray


def check_address(address: str | None) -> None:
    """Before any work: UsageError for a Ray address (``address`` or ``$RAY_ADDRESS``) that is
    not ``auto``, ``HOST:PORT`` or ``ray://HOST:PORT``; InputError when nothing answers there
    within 5 s (Ray itself would retry for minutes)."""
    source = "--ray-address" if address else "$RAY_ADDRESS"
    address = address or os.environ.get("RAY_ADDRESS")
    if not address or address in ("auto", "local"):
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not (sep and host and port.isdigit() and 0 < int(port) < 65536):
        raise UsageError(f"{source} must be auto, HOST:PORT or ray://HOST:PORT, got {address!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as exc:
        raise InputError(f"cannot reach the Ray cluster at {address} ({source}): "
                         f"{exc.strerror or type(exc).__name__}") from None


def _seats(node_cpus: list[int], threads: int, node_mb: list[float] | None = None,
           worker_mb: float | None = None) -> int:
    """How many workers of ``threads`` CPUs (and ``worker_mb`` MB each) the nodes hold at once."""
    seats = [n // threads for n in node_cpus]
    if worker_mb and node_mb:
        seats = [min(s, int(m // worker_mb)) for s, m in zip(seats, node_mb)]
    return sum(seats)


def reservation_mb(node_mb: list[float], worker_mb: float | None) -> float | None:
    """What a CPU worker reserves: ``worker_mb``, but never more than the largest node offers
    (one worker there then, which checks or downscales its pairs itself, as in the local loop)."""
    if not worker_mb or not node_mb:
        return None
    return min(worker_mb, max(node_mb))


def plan_workers(node_cpus: list[int], gpus: int, cuda: bool, workers: int | None, threads: int | None,
                 node_mb: list[float] | None = None, worker_mb: float | None = None) -> tuple[int, int]:
    """(workers, intra-op threads per worker) for a cluster whose nodes have ``node_cpus`` cores
    (and ``node_mb`` MB of Ray's memory resource) and ``gpus`` GPUs in all. A worker's threads
    are its CPUs, so they never exceed one node's; CPU workers by default are as many as the
    nodes seat at ``THREADS_PER_CPU_WORKER`` threads each (fewer on smaller nodes) and
    ``worker_mb`` MB each, then given the most threads that still seat them all."""
    total, largest = sum(node_cpus), max(node_cpus, default=1)
    if cuda and gpus:
        workers = workers or gpus
    elif workers is None:
        base = threads or min(THREADS_PER_CPU_WORKER, largest)
        workers = max(1, _seats(node_cpus, base, node_mb, worker_mb))
        if threads is None:  # the most threads that still seat every worker (6 cores: one 6-thread worker)
            threads = max((t for t in range(base, largest + 1)
                           if _seats(node_cpus, t, node_mb, worker_mb) >= workers), default=base)
    return workers, threads or max(1, min(largest, total // workers))


def check_fits(node_cpus: list[int], cuda: bool, workers: int, threads: int, node_mb: list[float] | None = None,
               worker_mb: float | None = None) -> str | None:
    """UsageError when no node can hold one worker (Ray would wait for it forever); a warning
    text when not all workers fit the cluster as it is now (the rest wait for it to grow)."""
    if cuda:
        return None
    largest = max(node_cpus, default=0)
    if threads > largest:
        raise UsageError(f"a worker with {threads} threads needs a Ray node with {threads} CPUs; the largest has "
                         f"{largest}: use --threads {largest} or fewer")
    fit = _seats(node_cpus, threads, node_mb, worker_mb)
    if workers <= fit:
        return None
    if fit < _seats(node_cpus, threads):
        return (f"{workers} workers need about {worker_mb:.0f} MB each for pairs of this size, the Ray nodes' memory "
                f"holds {fit} at once: {fit} start now, the others only if the cluster grows")
    return (f"{workers} workers of {threads} threads need {workers * threads} CPUs, the Ray cluster has "
            f"{sum(node_cpus)}: {fit} start now, the others only if the cluster grows")


#: Pairs each worker holds at once: its matches run one at a time, and while one runs the other
#: pair is read or its files are written (as ``batch.run_batch`` does with its helper thread).
PAIRS_PER_WORKER = 2


class _PairWorker:
    """One actor (``PAIRS_PER_WORKER`` calls at once, on threads): the model loaded once, then
    any number of pairs."""

    def __init__(self, model_path: str, matcher_kwargs: dict, options: PairOptions) -> None:
        import threading

        from . import StereoMatcher

        self.matcher = StereoMatcher(model_path, **matcher_kwargs)
        self.options = options
        self.matching = threading.Lock()  # one match at a time: its memory is what the worker reserved

    def describe(self) -> str:
        return self.matcher.describe()

    def process(self, job: Job) -> tuple[str, tuple[float, float] | None, str, bool, tuple[str, ...]]:
        """(node id, (seconds, scale) or None, error, whether the batch should stop, the messages of
        the pair's ``PairWarning`` s, for the driver to show: Ray keeps a worker's output from it);
        the worker survives a failing pair."""
        import ray

        node = ray.get_runtime_context().get_node_id()
        given: list[str] = []
        try:
            matched = process_pair(self.matcher, job, self.options, matching=self._matching(given))
            return node, matched, "", False, tuple(given)
        except PAIR_ERRORS as exc:
            return node, None, one_line(exc), isinstance(exc, OutputStorageError), tuple(given)

    @contextmanager
    def _matching(self, given: list[str]) -> Iterator[None]:
        """The match's lock, and its warnings recorded in ``given`` (one block at a time, as
        ``pair_warnings`` needs)."""
        with self.matching, pair_warnings(given):
            yield


def run_batch_ray(model_path: str, jobs: list[Job], options: PairOptions, ray_options: RayOptions, *,
                  skip_existing: bool = False, problems: Iterable[str] = (),
                  progress: Callable[[Iterable], Iterator] = iter, report: BatchReport | None = None) -> BatchReport:
    """``batch.run_batch`` on a Ray actor pool (``report`` too); ``report.nodes`` counts the pairs each node ran.
    A pair that fails, or whose worker dies, is reported by name and the others go on.
    UsageError when no node can hold one worker or a job is a video's frame (``video.NOT_SHARED_OUT``);
    RuntimeError when Ray cannot start or join."""
    if any(job.pair.frame is not None for job in jobs):
        raise UsageError(f"video frames are not matched on Ray: {NOT_SHARED_OUT}")
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        address = ray_options.address or os.environ.get("RAY_ADDRESS")
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise RuntimeError(f"cannot {'join Ray at ' + address if address else 'start Ray'}: "
                               f"{one_line(exc)[:200]}") from None
    try:
        report = report if report is not None else BatchReport()
        report.failures += problems
        return _run(ray, model_path, jobs, options, ray_options, skip_existing, report, progress)
    finally:
        if started:
            ray.shutdown()


def _run(ray, model_path, jobs, options, ray_options, skip_existing, report, progress) -> BatchReport:
    todo = []
    for job in jobs:
        if skip_existing and done(job):
            report.skipped.append(job.pair.label)
        else:
            todo.append(job)
    if not todo:
        return report
    resources = ray.cluster_resources()
    alive_nodes = [n for n in ray.nodes() if n.get("Alive")]
    alive = [n["Resources"] for n in alive_nodes]
    node_cpus = [int(n.get("CPU", 0)) for n in alive]
    providers = ray_options.matcher_kwargs.get("providers") or ()
    cuda = bool(resources.get("GPU")) and (not providers or any(p in ("cuda", "tensorrt") for p in providers))
    node_mb = [n.get("memory", 0) / 2**20 for n in alive]
    worker_mb, keys = ray_options.worker_mb, None
    if isinstance(worker_mb, dict) and not cuda:
        seats = [n["NodeID"] for n in alive_nodes if n["Resources"].get("CPU", 0) >= 1]
        keys = nodes_rules_keys(ray, seats, ray_options.matcher_kwargs)
        worker_mb = estimate_for_nodes(worker_mb, keys)
    reserve = None if cuda else reservation_mb(node_mb, worker_mb)
    late = None if cuda else reservation_mb(node_mb, estimate_for_nodes(ray_options.worker_mb, same_engine_keys(keys)))
    workers, threads = plan_workers(node_cpus, int(resources.get("GPU", 0)), cuda, ray_options.workers,
                                    ray_options.threads, node_mb, reserve)
    workers = min(workers, len(todo))
    note = check_fits(node_cpus, cuda, workers, threads, node_mb, reserve)
    if note:
        warnings.warn(note, RuntimeWarning, stacklevel=3)
    kwargs = {**ray_options.matcher_kwargs, "threads": threads}
    kwargs["confidence"] = kwargs.get("confidence", False) or needs_confidence(jobs, options)
    actor = ray.remote(_PairWorker)
    pool = [_options(actor, threads, cuda, mb).remote(model_path, kwargs, options)
            for mb in reservations(workers, node_cpus, threads, node_mb, reserve, late)]
    try:
        for job, node, matched, error, stop, given in progress(_counted(_pairs_done(ray, pool, todo), len(todo))):
            if error == NOT_RUN:
                report.not_run.append(job.pair.label)
            elif matched is None:
                report.failures.append(f"{job.pair.label}: {error}")
                if stop:
                    report.stop(error)
            else:
                report.add_written(job.pair.label, *matched)
                report.nodes[node] = report.nodes.get(node, 0) + 1
            report.warn(job.pair.label, given)
    finally:
        for worker in pool:  # those still waiting for resources, too
            ray.kill(worker)
    return report


def reservations(workers: int, node_cpus: list[int], threads: int, node_mb: list[float], reserve: float | None,
                 late: float | None) -> list[float | None]:
    """The MB each of ``workers`` reserves: ``reserve`` (the estimate for the nodes' CPU kinds)
    for those the nodes seat now, ``late`` (the largest of any CPU kind's, ``memory.same_engine_keys``) for
    those that start only if the cluster grows, since a node that joins later may be of a kind
    whose rule needs more (an Intel Xeon with AMX beside AMD EPYCs)."""
    seated = _seats(node_cpus, threads, node_mb, reserve)
    return [reserve if i < seated or late is None or reserve is None else max(reserve, late) for i in range(workers)]


def _options(actor, threads: int, cuda: bool, reserve_mb: float | None):
    """``ray.remote(_PairWorker)`` for a worker of ``threads`` CPUs (or one GPU) that reserves
    ``reserve_mb`` MB."""
    memory = {"memory": int(reserve_mb * 2**20)} if reserve_mb else {}
    return actor.options(num_cpus=0 if cuda else threads, num_gpus=1 if cuda else 0, max_restarts=1,
                         max_task_retries=0, max_concurrency=PAIRS_PER_WORKER, **memory)


#: The error of a pair never handed out because the batch stopped (``BatchReport.stop``).
NOT_RUN = "not run"


class PairDone(NamedTuple):
    """A pair of a Ray batch that finished: as ``_PairWorker.process`` returns it, or failed
    without a worker's answer (no node then)."""

    job: Job
    node: str = ""
    matched: tuple[float, float] | None = None  # (seconds, scale); None: failed or not run
    error: str = ""
    stop: bool = False  # no pair should be handed out after it
    warnings: tuple[str, ...] = ()  # the messages of its PairWarnings


def _pairs_done(ray, pool: list, todo: list[Job]) -> Iterator[PairDone]:
    """Pairs as they finish. A worker takes pairs only once it has started (loaded the model),
    ``PAIRS_PER_WORKER`` at a time: a worker that waits for resources holds no pair, and one that
    fails to start takes none; one that dies is asked again and takes pairs only if Ray restarted
    it. If no worker is left, the remaining pairs fail with the reason. A pair that raises what no
    pair should (a bug) fails as ``internal error: TYPE: message`` and its worker goes on. After a
    pair that says stop (a full output filesystem), no pair is handed out: those running finish
    and the rest come back as ``NOT_RUN``."""
    queue = list(reversed(todo))
    starting = {worker.describe.remote(): worker for worker in pool}
    running: dict = {}  # pair ref -> (worker, job)
    held: dict = {}  # worker -> the pairs it holds
    ran: set = set()  # workers that have started
    last_error = ""
    stopped = False
    while queue or running:
        if not running and not starting:  # every worker failed to start or died
            while queue:
                yield PairDone(queue.pop(), error=f"no Ray worker could run it: {last_error}")
            return
        ready, _ = ray.wait([*starting, *running], num_returns=1)
        ref = ready[0]
        if ref in starting:
            worker = starting.pop(ref)
            try:
                ray.get(ref)
            except ray.exceptions.RayError as exc:
                if worker not in ran:  # a worker asked again after dying keeps its death as the reason
                    last_error = f"worker failed to start: {one_line(exc)[:200]}"
                continue
            ran.add(worker)
        else:
            worker, job = running.pop(ref)
            held[worker] -= 1
            try:
                finished = PairDone(job, *ray.get(ref))
            except ray.exceptions.RayTaskError as exc:  # the pair raised what no pair should; the worker lives
                yield PairDone(job, error=pair_failure(exc.cause)[:200])
            except ray.exceptions.RayError as exc:  # the worker died (killed, out of memory)
                last_error = f"worker failed: {one_line(exc)[:200]}"
                yield PairDone(job, error=last_error)
                if worker not in starting.values():  # takes pairs again only if Ray restarted it
                    starting[worker.describe.remote()] = worker
                continue
            else:
                yield finished
                stopped = stopped or finished.stop
        while queue and stopped:
            yield PairDone(queue.pop(), error=NOT_RUN)
        while queue and held.get(worker, 0) < PAIRS_PER_WORKER and worker not in starting.values():
            job = queue.pop()
            running[worker.process.remote(job)] = (worker, job)
            held[worker] = held.get(worker, 0) + 1


def _counted(items, total: int):
    """``items`` with a length, for progress bars."""

    class Sized:
        def __iter__(self):
            return iter(items)

        def __len__(self):
            return total

    return Sized()
