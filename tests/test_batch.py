"""The batch loop (``batch.run_batch``): pairs read and written on a helper thread while the
network matches, and a report in the jobs' order whatever fails where."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from icvp_infer import batch
from icvp_infer.batch import BatchReport, Outputs, PairOptions, plan, run_batch
from icvp_infer.io import read_disparity
from icvp_infer.runtime import Prediction

from .conftest import write_rgb

WAIT = 10.0  # s; what a test waits for the helper thread before it calls the overlap missing


class FakeMatcher:
    """``StereoMatcher``'s part ``run_batch`` uses: the disparity is the left view's first
    channel; ``before_match(label)`` runs at the start of each match."""

    max_disp = 192

    def memory_budget_mb(self) -> float:
        return 1000.0  # MB

    def __init__(self, before_match=lambda label: None, need_mb: float | None = None) -> None:
        self.before_match = before_match
        self.need_mb = need_mb  # every pair's estimated match memory (None: no estimate, as on a GPU)
        self.threads: list[str] = []

    def pair_memory_mb(self, height, width, **options) -> float | None:
        return self.need_mb

    def check_confidence(self, what: str) -> None:
        raise AssertionError("no confidence asked")

    def match(self, left, right, **options) -> Prediction:
        self.threads.append(threading.current_thread().name)
        self.before_match(int(left[0, 0, 0]))
        disparity = left[..., 0].astype(np.float32)
        return Prediction(disparity, np.ones(disparity.shape, bool))


def folders(tmp_path, count: int, corrupt: tuple[int, ...] = ()) -> list:
    """``count`` pairs L/NN.png, R/NN.png, pair k's left view all k (so its disparity is k);
    those in ``corrupt`` not images. Returns the planned jobs (disparity into out/)."""
    for side in "LR":
        (tmp_path / side).mkdir()
        for k in range(count):
            path = tmp_path / side / f"{k:02d}.png"
            if k in corrupt:
                path.write_bytes(b"not a png")
            else:
                write_rgb(path, np.full((8, 12, 3), k, np.uint8))
    jobs, problems = plan(str(tmp_path / "L"), str(tmp_path / "R"), Outputs(tmp_path / "out"))
    assert not problems
    return jobs


def labels(jobs, ks) -> list[str]:
    return [jobs[k].pair.label for k in ks]


def test_the_next_pair_is_read_and_the_last_written_while_one_matches(tmp_path, monkeypatch):
    """Pair k's match waits until the helper thread has read pair k+1, and pair k's write waits
    until pair k+1's match has begun: run one after another, either would wait in vain."""
    jobs = folders(tmp_path, 4)
    read, matching = {}, {}
    real_read, real_write = batch.prepare_pair, batch.write_outputs

    def event(events, k):
        return events.setdefault(k, threading.Event())

    def read_pair(job, options):
        pair = real_read(job, options)
        event(read, int(pair.left[0, 0, 0])).set()
        return pair

    def write_outputs(pair, pred, options, max_disp):
        k = int(pair.left[0, 0, 0])
        if k + 1 < len(jobs):
            assert event(matching, k + 1).wait(WAIT), f"pair {k} written before pair {k + 1} began to match"
        real_write(pair, pred, options, max_disp)

    def before_match(k):
        event(matching, k).set()
        if k + 1 < len(jobs):
            assert event(read, k + 1).wait(WAIT), f"pair {k + 1} not read while pair {k} matched"

    monkeypatch.setattr(batch, "prepare_pair", read_pair)
    monkeypatch.setattr(batch, "write_outputs", write_outputs)
    matcher = FakeMatcher(before_match)
    report = run_batch(matcher, jobs, PairOptions())
    assert report.ok and report.written == labels(jobs, range(4)) and len(report.seconds) == 4
    assert set(matcher.threads) == {threading.current_thread().name}  # the network runs in the caller's thread
    for k, job in enumerate(jobs):
        assert np.array_equal(read_disparity(job.outputs.disparity), np.full((8, 12), k, np.float32))


def logged_steps(monkeypatch, events: list) -> None:
    """``events`` gets ("read", label) as each read begins and ("written", label) as each write ends."""
    real_read, real_write = batch.prepare_pair, batch.write_outputs
    monkeypatch.setattr(batch, "prepare_pair", lambda job, o: events.append(("read", job.pair.label)) or
                        real_read(job, o))
    monkeypatch.setattr(batch, "write_outputs", lambda pair, *a: real_write(pair, *a) or
                        events.append(("written", pair.job.pair.label)))


def test_a_pair_that_needs_the_memory_runs_alone(tmp_path, monkeypatch):
    """Of a memory budget of 1000 MB, a match estimated at 999.999 MB leaves less than the files' 0.009
    MB (``pipeline_mb`` of 8x12 pairs): each pair starts only once the last one is written, and
    the next is read after it."""
    jobs = folders(tmp_path, 3)
    events = []
    logged_steps(monkeypatch, events)

    def before_match(k):
        threading.Event().wait(0.2)  # time for the helper to do what it must not do beside the match
        events.append(("matched", jobs[k].pair.label))

    assert batch.pipeline_mb(8, 12) == pytest.approx(0.00916, abs=1e-5)
    assert run_batch(FakeMatcher(before_match, need_mb=999.999), jobs, PairOptions()).ok
    a, b, c = labels(jobs, range(3))
    assert events == [("read", a), ("matched", a), ("read", b), ("written", a), ("matched", b), ("read", c),
                      ("written", b), ("matched", c), ("written", c)]


@pytest.mark.parametrize("need_mb", [None, 999.9])
def test_a_pair_that_leaves_room_for_the_files_has_them_beside_it(tmp_path, monkeypatch, need_mb):
    """Of a memory budget of 1000 MB, a match estimated at 999.9 MB (or not estimated, as on a GPU) has
    the next pair read beside it."""
    jobs = folders(tmp_path, 2)
    events = []
    logged_steps(monkeypatch, events)
    read_b = threading.Event()
    real_read = batch.prepare_pair

    def read(job, options):
        pair = real_read(job, options)
        if job is jobs[1]:
            read_b.set()
        return pair

    monkeypatch.setattr(batch, "prepare_pair", read)

    def before_match(k):
        if k == 0:
            assert read_b.wait(WAIT), "the next pair was not read beside the match"

    assert run_batch(FakeMatcher(before_match, need_mb=need_mb), jobs, PairOptions()).ok
    assert events.count(("written", jobs[0].pair.label)) == 1


def test_failures_are_reported_in_the_jobs_order_and_the_batch_goes_on(tmp_path):
    """A pair that cannot be read (1), one whose match fails (3) and one whose write fails (4, its
    output path a folder): each fails alone, and every list of the report is in the jobs' order."""
    jobs = folders(tmp_path, 6, corrupt=(1,))
    jobs[4].outputs.disparity.mkdir(parents=True)

    def before_match(k):
        if k == 3:
            raise MemoryError("out of memory for pair 3")

    report = run_batch(FakeMatcher(before_match), jobs, PairOptions())
    assert report.written == labels(jobs, (0, 2, 5)) and len(report.seconds) == 3
    assert [f.split(": ")[0] for f in report.failures] == labels(jobs, (1, 3, 4)), report.failures
    assert "out of memory for pair 3" in report.failures[1] and not report.not_run and not report.stopped
    assert not jobs[3].outputs.disparity.exists()


def test_a_bug_fails_its_pair_alone_as_on_ray(tmp_path, monkeypatch):
    """An exception no check foresaw (a bug: KeyError, TypeError) in a pair's read (1), match (2)
    or write (4) fails that pair as ``internal error: TYPE: message``, the Ray batch's words, and
    the batch goes on."""
    jobs = folders(tmp_path, 6)
    real_read, real_write = batch.prepare_pair, batch.write_outputs

    def read(job, options):
        if job is jobs[1]:
            raise TypeError("unsupported operand")
        return real_read(job, options)

    def write(pair, *args):
        if pair.job is jobs[4]:
            raise AttributeError("'NoneType' object has no attribute 'shape'")
        real_write(pair, *args)

    def before_match(k):
        if k == 2:
            raise KeyError("right")

    monkeypatch.setattr(batch, "prepare_pair", read)
    monkeypatch.setattr(batch, "write_outputs", write)
    report = run_batch(FakeMatcher(before_match), jobs, PairOptions())
    assert report.written == labels(jobs, (0, 3, 5)) and not report.not_run and not report.stopped
    assert report.failures == [f"{jobs[1].pair.label}: internal error: TypeError: unsupported operand",
                               f"{jobs[2].pair.label}: internal error: KeyError: 'right'",
                               f"{jobs[4].pair.label}: internal error: AttributeError: 'NoneType' object has no "
                               "attribute 'shape'"]


def test_skipped_pairs_are_not_read(tmp_path, monkeypatch):
    jobs = folders(tmp_path, 4)
    for k in (0, 2):
        jobs[k].outputs.disparity.parent.mkdir(exist_ok=True)
        jobs[k].outputs.disparity.write_bytes(b"earlier result")
    read = []
    real_read = batch.prepare_pair
    monkeypatch.setattr(batch, "prepare_pair",
                        lambda job, options: read.append(job.pair.label) or real_read(job, options))
    report = run_batch(FakeMatcher(), jobs, PairOptions(), skip_existing=True)
    assert report.skipped == labels(jobs, (0, 2)) and report.written == labels(jobs, (1, 3))
    assert read == labels(jobs, (1, 3)) and jobs[0].outputs.disparity.read_bytes() == b"earlier result"


def test_an_interrupt_during_a_match_still_records_the_write_under_way(tmp_path, monkeypatch):
    """Ctrl-C while pair 2 matches: pair 1's write, started before, is waited for and reported
    as written; pair 2 and the rest are left to ``BatchReport.interrupted``."""
    jobs = folders(tmp_path, 4)
    real_write = batch.write_outputs
    started = threading.Event()

    def write_outputs(pair, pred, options, max_disp):
        if int(pair.left[0, 0, 0]) == 1:
            started.set()
            threading.Event().wait(0.3)  # still writing when the interrupt comes
        real_write(pair, pred, options, max_disp)

    def before_match(k):
        if k == 2:
            assert started.wait(WAIT)
            raise KeyboardInterrupt

    monkeypatch.setattr(batch, "write_outputs", write_outputs)
    report = BatchReport()
    with pytest.raises(KeyboardInterrupt):
        run_batch(FakeMatcher(before_match), jobs, PairOptions(), report=report)
    assert report.written == labels(jobs, (0, 1)) and jobs[1].outputs.disparity.is_file()
    report.interrupted(jobs, "interrupted")
    assert report.not_run == labels(jobs, (2, 3)) and not jobs[2].outputs.disparity.exists()


def test_an_interrupted_wait_for_a_write_leaves_it_to_be_recorded(tmp_path):
    """Ctrl-C while the loop waits for a write: the write stays pending, and the wait when the
    pipeline closes records it."""
    jobs = folders(tmp_path, 1)

    class Write:  # a write whose first wait is interrupted
        waits = 0

        def result(self):
            self.waits += 1
            if self.waits == 1:
                raise KeyboardInterrupt

    report = BatchReport()
    with pytest.raises(KeyboardInterrupt), batch.BatchPipeline(FakeMatcher(), jobs, [True], PairOptions(),
                                                               report) as pipeline:
        pipeline.writing = (jobs[0].pair.label, 0.5, 1.0, Write())
        pipeline.finish_writing()
    assert report.written == labels(jobs, [0]) and report.seconds == [0.5] and report.scales == [1.0]


def test_a_single_pair_is_decoded_once(tmp_path, model, monkeypatch):
    """icvp-infer reads a single pair before it loads the model (to check it) and matches what
    it read: each image is decoded once."""
    from icvp_infer import io

    from .conftest import LEFT, RIGHT, invoke_infer

    decoded = []
    real_decode = io.decode_image
    monkeypatch.setattr(batch, "decode_image", lambda path: decoded.append(str(path)) or real_decode(path))
    r = invoke_infer(LEFT, RIGHT, "-o", tmp_path / "d.pfm", "--model", model)
    assert r.exit_code == 0, r.output
    assert sorted(decoded) == sorted([LEFT, RIGHT]) and read_disparity(tmp_path / "d.pfm").shape == (96, 144)


def test_a_pairs_warnings_are_recorded_and_named_once_per_batch():
    """``pair_warnings`` takes a match's PairWarnings, a failing one's too, and lets any other
    warning through as it is; ``BatchReport.warn`` shows each message once, named after the
    first pair that gave it, and keeps it for the report."""
    import warnings

    from icvp_infer import PairWarning
    from icvp_infer.errors import pair_warnings

    given: list[str] = []
    with pytest.warns(UserWarning, match="^not about a pair$") as other, pytest.raises(KeyError):
        with pair_warnings(given):
            warnings.warn("the views look swapped", PairWarning, stacklevel=1)
            warnings.warn("not about a pair", UserWarning, stacklevel=1)
            raise KeyError("the match failed")
    assert given == ["the views look swapped"] and not [w for w in other if w.category is PairWarning]
    report = BatchReport()
    with pytest.warns(PairWarning) as shown:
        report.warn("L/a.png", ["the views look swapped", "fitted to the memory"])
        report.warn("L/b.png", ["the views look swapped", "grey"])
    assert report.warnings == ["L/a.png: the views look swapped", "L/a.png: fitted to the memory", "L/b.png: grey"]
    assert [str(w.message) for w in shown] == report.warnings == report.to_dict()["warnings"]
    report.add_written("L/a.png", 1.0, 1.0)
    report.add_written("L/b.png", 1.0, 1.0)
    report.add_written("L/c.png", 1.0, 1.0)
    report.warn("L/c.png", [])  # a pair without warnings has none listed
    written = {entry["left"]: entry["warnings"] for entry in report.to_dict()["written"]}
    assert written == {"L/a.png": ["the views look swapped", "fitted to the memory"],
                       "L/b.png": ["the views look swapped", "grey"], "L/c.png": []}
    assert report.summary(Path("out")).endswith("3 of 3 pairs written to out, 1.000 s/pair, 2 with warnings")
