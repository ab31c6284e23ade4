"""The batch on Ray: the same jobs and the same per-pair pipeline as the local loop
(``batch.process_pair``), on a pool of actors that each load the model once.

Needs the ``ray`` extra (``pip install "icvp-infer[ray]"``). Paths must be visible to every
worker (a shared filesystem). Without an address (``--ray-address`` or ``RAY_ADDRESS``) a local
Ray is started without dashboard and shut down at the end; an already initialised Ray (a
caller's) is used as it is and left running.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

from .batch import BatchReport, Job, PairOptions, done, process_pair
from .errors import UsageError, one_line

#: Intra-op threads per CPU worker by default: conv networks scale sub-linearly with threads, so
#: several 4-thread workers outrun one worker with all cores.
THREADS_PER_CPU_WORKER = 4


@dataclass(frozen=True)
class RayOptions:
    """``workers`` None: one per GPU with CUDA, else cores // threads; ``threads`` None: the
    cores divided among the workers (CPU), so that workers x threads = cores."""

    address: str | None = None
    workers: int | None = None
    threads: int | None = None
    matcher_kwargs: dict = field(default_factory=dict)  # providers, precision, max_memory


def import_ray():
    try:
        import ray
    except ImportError:
        raise UsageError("--engine ray needs Ray: pip install \"icvp-infer[ray]\"") from None
    return ray


def plan_workers(cpus: int, gpus: int, cuda: bool, workers: int | None, threads: int | None) -> tuple[int, int]:
    """(workers, intra-op threads per worker) for a cluster of ``cpus`` cores and ``gpus`` GPUs."""
    if cuda and gpus:
        return workers or gpus, threads or max(1, cpus // (workers or gpus))
    workers = workers or max(1, cpus // (threads or THREADS_PER_CPU_WORKER))
    return workers, threads or max(1, cpus // workers)


class _PairWorker:
    """One actor: the model loaded once, then any number of pairs."""

    def __init__(self, model_path: str, matcher_kwargs: dict, options: PairOptions) -> None:
        from . import StereoMatcher

        self.matcher = StereoMatcher(model_path, **matcher_kwargs)
        self.options = options

    def describe(self) -> str:
        return self.matcher.describe()

    def process(self, job: Job) -> tuple[str, float | None, str]:
        """(node id, seconds or None, error); the worker survives a failing pair."""
        import ray

        node = ray.get_runtime_context().get_node_id()
        try:
            return node, process_pair(self.matcher, job, self.options), ""
        except (OSError, ValueError, MemoryError, RuntimeError) as exc:
            return node, None, one_line(exc)


def run_batch_ray(model_path: str, jobs: list[Job], options: PairOptions, ray_options: RayOptions, *,
                  skip_existing: bool = False, problems: Iterable[str] = (),
                  progress: Callable[[Iterable[Job]], Iterator[Job]] = iter) -> BatchReport:
    """``batch.run_batch`` on a Ray actor pool; ``report.nodes`` counts the pairs each node ran.
    A pair that fails, or whose worker dies, is reported by name and the others go on."""
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        address = ray_options.address or os.environ.get("RAY_ADDRESS")
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        return _run(ray, model_path, jobs, options, ray_options, skip_existing, problems, progress)
    finally:
        if started:
            ray.shutdown()


def _run(ray, model_path, jobs, options, ray_options, skip_existing, problems, progress) -> BatchReport:
    report = BatchReport(failures=list(problems))
    todo = []
    for job in jobs:
        if skip_existing and done(job):
            report.skipped.append(str(job.pair.left))
        else:
            todo.append(job)
    if not todo:
        return report
    resources = ray.cluster_resources()
    providers = ray_options.matcher_kwargs.get("providers") or ()
    cuda = bool(resources.get("GPU")) and (not providers or any(p in ("cuda", "tensorrt") for p in providers))
    workers, threads = plan_workers(int(resources.get("CPU", 1)), int(resources.get("GPU", 0)), cuda,
                                    ray_options.workers, ray_options.threads)
    workers = min(workers, len(todo))
    actor = ray.remote(_PairWorker).options(num_cpus=0 if cuda else threads, num_gpus=1 if cuda else 0,
                                            max_restarts=1, max_task_retries=0)
    kwargs = {**ray_options.matcher_kwargs, "threads": threads}
    pool = [actor.remote(model_path, kwargs, options) for _ in range(workers)]
    pending: dict = {}
    queue = iter(todo)

    def submit(worker) -> None:
        job = next(queue, None)
        if job is not None:
            pending[worker.process.remote(job)] = (worker, job)

    for worker in pool:
        submit(worker)
    finished = iter(lambda: _next_done(ray, pending), None)
    for ref in progress(_counted(finished, len(todo))):
        worker, job = pending.pop(ref)
        try:
            node, seconds, error = ray.get(ref)
        except ray.exceptions.RayError as exc:  # the worker died (killed, out of memory)
            node, seconds, error = "", None, f"worker failed: {one_line(exc)[:200]}"
        if seconds is None:
            report.failures.append(f"{job.pair.left}: {error}")
        else:
            report.seconds.append(seconds)
            report.written.append(str(job.pair.left))
            report.nodes[node] = report.nodes.get(node, 0) + 1
        submit(worker)
    return report


def _next_done(ray, pending: dict):
    if not pending:
        return None
    ready, _ = ray.wait(list(pending), num_returns=1)
    return ready[0]


def _counted(items, total: int):
    """``items`` with a length, for progress bars."""

    class Sized:
        def __iter__(self):
            return iter(items)

        def __len__(self):
            return total

    return Sized()
