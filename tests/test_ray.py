"""--engine ray on a local Ray with 2 CPUs (one instance for the module): the same files as the
local engine, failures reported, --skip-existing rewrites nothing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from icvp_infer import PairWarning
from icvp_infer import io as sio
from icvp_infer.cli.infer import app

from .conftest import LEFT, RIGHT, write_rgb

ray = pytest.importorskip("ray")
runner = CliRunner()


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def pair_folders(root, reference_pair):
    """Four good pairs of three sizes, one corrupt right image, one left image without a right."""
    left, right = reference_pair
    (root / "L").mkdir()
    (root / "R").mkdir()
    crops = {"a": np.s_[:, :], "b": np.s_[:80, :120], "c": np.s_[10:90, :], "d": np.s_[:, 20:140],
             "bad": np.s_[:, :], "lonely": np.s_[:, :]}
    for name, crop in crops.items():
        write_rgb(root / "L" / f"{name}.png", left[crop])
        if name != "lonely":
            write_rgb(root / "R" / f"{name}.png", right[crop])
    (root / "R" / "bad.png").write_bytes(b"not a png")
    return root / "L", root / "R"


def test_ray_writes_what_local_writes(tmp_path, model, reference_pair, local_ray):
    left_dir, right_dir = pair_folders(tmp_path, reference_pair)
    common = [str(left_dir), str(right_dir), "--model", model, "--provider", "cpu", "--lr-check", "1"]
    local = runner.invoke(app, [*common, "-o", str(tmp_path / "local"), "--mask", str(tmp_path / "lm")])
    on_ray = runner.invoke(app, [*common, "-o", str(tmp_path / "ray"), "--mask", str(tmp_path / "rm"),
                                 "--engine", "ray", "--workers", "2", "--color", str(tmp_path / "ray.avi")])
    for r in (local, on_ray):
        assert r.exit_code == 1, r.output
        assert "bad.png: cannot decode" in r.output and "lonely.png: no right image" in r.output
        assert "4 of 6 pairs written" in r.output and "Traceback" not in r.output
    assert "on 1 Ray node" in on_ray.output
    # the colour video is made from what the workers wrote: here it fails by name, the pairs being of three sizes
    assert (f"ray.avi: the disparity of {left_dir / 'b.png'} is 120x80 and that of {left_dir / 'a.png'} 144x96"
            in on_ray.output and not (tmp_path / "ray.avi").exists()), on_ray.output
    names = sorted(p.name for p in (tmp_path / "local").iterdir())
    assert names == ["a.pfm", "b.pfm", "c.pfm", "d.pfm"] == sorted(p.name for p in (tmp_path / "ray").iterdir())
    for name in names:
        assert np.array_equal(sio.read_pfm(tmp_path / "local" / name), sio.read_pfm(tmp_path / "ray" / name),
                              equal_nan=True)
        png = name.replace(".pfm", ".png")
        assert (tmp_path / "lm" / png).read_bytes() == (tmp_path / "rm" / png).read_bytes()

    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "ray").iterdir()}
    again = runner.invoke(app, [*common, "-o", str(tmp_path / "ray"), "--mask", str(tmp_path / "rm"),
                                "--engine", "ray", "--skip-existing"])
    assert again.exit_code == 1 and "0 of 6 pairs written" in again.output and "4 already there" in again.output
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "ray").iterdir()} == before


def test_ray_writes_the_confidence(tmp_path, confidence_export, reference_pair, local_ray):
    """The workers compute the confidence when the jobs need it (run_batch_ray asks for it), and
    threshold it as the local engine does."""
    left_dir, right_dir = pair_folders(tmp_path, reference_pair)
    common = [str(left_dir), str(right_dir), "--model", str(confidence_export.path), "--provider", "cpu",
              "--min-confidence", "0.9"]
    local = runner.invoke(app, [*common, "-o", str(tmp_path / "local"), "--confidence", str(tmp_path / "lc")])
    on_ray = runner.invoke(app, [*common, "-o", str(tmp_path / "ray"), "--confidence", str(tmp_path / "rc"),
                                 "--engine", "ray", "--workers", "2"])
    for r in (local, on_ray):
        assert r.exit_code == 1 and "4 of 6 pairs written" in r.output, r.output
    for name in ("a.pfm", "b.pfm", "c.pfm", "d.pfm"):
        # 1 thread per worker against 2 locally: the sums may round differently
        assert np.abs(sio.read_pfm(tmp_path / "lc" / name) - sio.read_pfm(tmp_path / "rc" / name)).max() < 1e-4
        ray_disparity = sio.read_pfm(tmp_path / "ray" / name)
        assert np.array_equal(np.isfinite(ray_disparity), sio.read_pfm(tmp_path / "rc" / name) >= 0.9)


def test_ray_workers_rectify_as_the_local_loop_does(tmp_path, model, local_ray):
    """The rig travels to the workers without its remap tables and rectifies there; depth uses
    the rectified calibration on both engines."""
    from .test_rectification import make_rig, raw_pair_folders

    rig = make_rig()
    raw_pair_folders(tmp_path, rig, mirror_b=True)
    common = [str(tmp_path / "L"), str(tmp_path / "R"), "--model", model, "--provider", "cpu", "--rectify",
              str(tmp_path / "rig.yml")]
    local = runner.invoke(app, [*common, "-o", str(tmp_path / "local"), "--depth", str(tmp_path / "lz")])
    on_ray = runner.invoke(app, [*common, "-o", str(tmp_path / "ray"), "--depth", str(tmp_path / "rz"),
                                 "--engine", "ray", "--workers", "2"])
    for r in (local, on_ray):
        assert r.exit_code == 0 and "2 of 2 pairs written" in r.output, r.output
    for name in ("a.pfm", "b.pfm"):
        # 1 thread per worker against 2 locally: the sums may round differently
        ray_disparity = sio.read_pfm(tmp_path / "ray" / name)
        assert np.abs(sio.read_pfm(tmp_path / "local" / name) - ray_disparity).max() < 1e-3
        assert np.allclose(sio.read_pfm(tmp_path / "rz" / name), rig.calibration.depth(ray_disparity))


def test_ray_workers_split_side_by_side_images(tmp_path, model, local_ray, reference_pair):
    left, right = reference_pair
    (tmp_path / "in").mkdir()
    write_rgb(tmp_path / "in" / "a.png", np.concatenate([left, right], axis=1))
    write_rgb(tmp_path / "in" / "b.png", np.concatenate([left[:, ::-1], right[:, ::-1]], axis=1))
    common = [str(tmp_path / "in"), "--side-by-side", "--model", model, "--provider", "cpu"]
    local = runner.invoke(app, [*common, "-o", str(tmp_path / "local")])
    on_ray = runner.invoke(app, [*common, "-o", str(tmp_path / "ray"), "--engine", "ray", "--workers", "2"])
    for r in (local, on_ray):
        assert r.exit_code == 0 and "2 of 2 pairs written" in r.output, r.output
    for name in ("a.pfm", "b.pfm"):
        assert np.abs(sio.read_pfm(tmp_path / "local" / name) - sio.read_pfm(tmp_path / "ray" / name)).max() < 1e-3


def test_ray_workers_warnings_reach_the_driver_named_after_their_pair(tmp_path, model, local_ray):
    """Ray keeps a worker's output from the driver (``log_to_driver=False``): the swap warning of
    swapped folders comes back with its pair, once for the batch, as the local loop gives it."""
    import json

    from .test_views import SWAP_WARNING, swapped_folders

    left, right = swapped_folders(tmp_path)
    r = runner.invoke(app, [str(left), str(right), "-o", str(tmp_path / "out"), "--model", model, "--provider", "cpu",
                            "--engine", "ray", "--workers", "1", "--report", str(tmp_path / "report.json")])
    assert r.exit_code == 0 and "2 of 2 pairs written" in r.output, r.output
    # the worker holds both pairs at once: the one it matched first gives the verdict
    named = [f"warning: {left / name}: {SWAP_WARNING}" in r.output for name in ("a.png", "b.png")]
    assert r.output.count(SWAP_WARNING) == 1 and sum(named) == 1, r.output
    given = json.loads((tmp_path / "report.json").read_text())["warnings"]
    first = left / ("a.png" if named[0] else "b.png")
    assert [w for w in given if SWAP_WARNING in w] == [w for w in given if w.startswith(f"{first}: the views")] != []
    report = json.loads((tmp_path / "report.json").read_text())
    written = {entry["left"]: entry["warnings"] for entry in report["written"]}
    assert [SWAP_WARNING in " ".join(written[str(left / name)]) for name in ("a.png", "b.png")] == named


def test_ray_plan_fills_the_cores_without_oversubscribing():
    from icvp_infer.distributed import plan_workers

    assert plan_workers([2], 0, False, None, None) == (1, 2)
    assert plan_workers([64], 0, False, None, None) == (16, 4)
    assert plan_workers([16], 0, False, 2, None) == (2, 8)
    assert plan_workers([32], 4, True, None, None) == (4, 8)
    assert plan_workers([2, 2], 0, False, None, None) == (2, 2)  # not one 4-thread worker no node can hold
    assert plan_workers([2, 2], 0, False, 1, None) == (1, 2)
    assert plan_workers([6], 0, False, None, None) == (1, 6)  # all six cores, as before nodes were counted
    assert plan_workers([8, 6], 0, False, None, None) == (3, 4)


def test_workers_reserve_the_memory_of_a_pair_so_a_node_never_runs_more_than_it_holds(tmp_path, model,
                                                                                    reference_pair):
    """Each CPU worker reserves its pair's estimated peak (Ray's memory resource): the default
    count is what the nodes' memory seats, never more than a node offers (one worker there)."""
    from icvp_infer import StereoMatcher
    from icvp_infer.batch import Job, Outputs, PairOptions, pipeline_mb
    from icvp_infer.distributed import check_fits, plan_workers, reservation_mb, worker_memory_mb
    from icvp_infer.pairing import Pair

    assert plan_workers([64], 0, False, None, None, [16000.0], 4000.0) == (4, 16)  # memory seats 4, not 16
    assert plan_workers([8, 8], 0, False, None, None, [4000.0, 12000.0], 4000.0) == (3, 4)
    assert plan_workers([64], 0, False, None, None, [16000.0], None) == (16, 4)  # nothing reserved
    assert check_fits([64], False, 16, 4, [16000.0], 4000.0) == (
        "16 workers need about 4000 MB each for pairs of this size, the Ray nodes' memory holds 4 at once: 4 start "
        "now, the others only if the cluster grows")
    assert reservation_mb([3000.0, 8000.0], 20000.0) == 8000.0 and reservation_mb([3000.0], None) is None

    matcher = StereoMatcher(model, providers=["cpu"])
    here = matcher_key(matcher)
    h, w = reference_pair[0].shape[:2]
    job = Job(Pair(Path(LEFT), Path(RIGHT), "left"), Outputs(Path("o.pfm")))

    def reserved(height, width, batch=1, input_size=None):  # the match's estimate and the other pair's files
        return matcher.estimate_memory_mb(height, width, batch=batch) + pipeline_mb(*(input_size or (height, width)))

    assert worker_memory_mb(matcher, [job], PairOptions())[here] == reserved(h, w) > pipeline_mb(h, w) > 0
    checked = worker_memory_mb(matcher, [job], PairOptions(lr_check=1.0, scale=2.0))[here]
    assert checked == reserved(2 * h, 2 * w, batch=2, input_size=(h, w)) > reserved(h, w)
    assert worker_memory_mb(matcher, [], PairOptions()) is None
    big = write_rgb(tmp_path / "big.png", np.zeros((2 * h, 3 * w, 3), np.uint8))
    jobs = [job, Job(Pair(big, big, "big"), Outputs(Path("b.pfm"))), job]  # the largest sampled pair decides
    assert worker_memory_mb(matcher, jobs, PairOptions())[here] == reserved(2 * h, 3 * w)
    unreadable = Job(Pair(tmp_path / "gone.png", tmp_path / "gone.png", "gone"), Outputs(Path("g.pfm")))
    assert worker_memory_mb(matcher, [unreadable, job], PairOptions())[here] == reserved(h, w)
    assert worker_memory_mb(matcher, [unreadable], PairOptions()) is None


def matcher_key(matcher) -> str:
    """The memory rules' key of ``matcher``'s engine on this CPU."""
    from icvp_infer.memory import engine_key

    return engine_key(matcher.engine, matcher.precision)


def test_workers_reserve_what_their_nodes_cpus_need_not_what_the_drivers_does(model, reference_pair):
    """The driver's CPU need not be the workers': the estimate is made for every CPU engine's
    rule, and the largest of the kinds the nodes have is reserved (of all kinds where the nodes
    do not say)."""
    from icvp_infer import StereoMatcher
    from icvp_infer.batch import Job, Outputs, PairOptions, pipeline_mb
    from icvp_infer.distributed import estimate_for_nodes, worker_memory_mb
    from icvp_infer.memory import BF16_WITHOUT_AMX, CPU_ENGINE_KEYS, rule_for
    from icvp_infer.pairing import Pair
    from icvp_infer.runtime import Padding

    matcher = StereoMatcher(model, providers=["openvino"], precision="f32")
    h, w = reference_pair[0].shape[:2]
    peaks = worker_memory_mb(matcher, [Job(Pair(Path(LEFT), Path(RIGHT), "left"), Outputs(Path("o.pfm")))],
                             PairOptions())
    assert set(peaks) == set(CPU_ENGINE_KEYS)
    padded_h, padded_w = Padding(h, w, matcher.min_size).padded
    for key, precision in [("openvino-f32", "f32"), ("openvino-bf16", "bf16"), (BF16_WITHOUT_AMX, "bf16")]:
        rule = rule_for(matcher.info.variant, "openvino", precision, key=key)
        assert peaks[key] == pytest.approx(rule.estimate_mb(padded_h, padded_w, matcher.max_disp) + pipeline_mb(h, w))
    assert len(set(peaks.values())) == len(peaks)  # which kind runs it matters
    assert estimate_for_nodes(peaks, {BF16_WITHOUT_AMX}) == peaks[BF16_WITHOUT_AMX]
    mixed = {BF16_WITHOUT_AMX, "openvino-bf16"}
    assert estimate_for_nodes(peaks, mixed) == max(peaks[k] for k in mixed) > min(peaks[k] for k in mixed)
    assert estimate_for_nodes(peaks, None) == estimate_for_nodes(peaks, set()) == max(peaks.values())
    assert estimate_for_nodes(1234.0, {"openvino-f32"}) == 1234.0 and estimate_for_nodes(None, None) is None


def test_each_node_says_which_memory_rule_its_workers_run_under(local_ray, monkeypatch):
    """A task pinned to each node answers with its CPU engine's rules' key, as a worker started
    there with the same arguments would run; None where the workers would not run on a CPU."""
    from icvp_infer import StereoMatcher, distributed
    from icvp_infer.backends import BackendChoice
    from icvp_infer.distributed import nodes_rules_keys, rules_key_here

    nodes = [n["NodeID"] for n in ray.nodes() if n.get("Alive")]
    for kwargs in [dict(providers=["openvino"], precision="f32"), dict(providers=["openvino"]),
                   dict(providers=["cpu"])]:
        expected = matcher_key(StereoMatcher(providers=kwargs["providers"], precision=kwargs.get("precision", "auto")))
        assert nodes_rules_keys(ray, nodes, kwargs) == {expected}
    assert rules_key_here(["openvino"], "auto") == matcher_key(StereoMatcher(providers=["openvino"]))
    gpu = BackendChoice("onnxruntime", ("CUDAExecutionProvider", "CPUExecutionProvider"))
    monkeypatch.setattr(distributed, "resolve_backend", lambda providers: gpu)
    assert rules_key_here(["cuda"], "auto") is None


def test_a_pair_larger_than_any_node_still_runs_on_one_worker(tmp_path, model, reference_pair, local_ray,
                                                              monkeypatch):
    """A reservation beyond every node's memory would make Ray wait forever: it is cut to the
    largest node's, which then runs one worker (named in the warning)."""
    from icvp_infer import StereoMatcher

    monkeypatch.setattr(StereoMatcher, "pair_memory_mb", lambda self, *a, **k: 1e9)  # the driver's estimate
    left_dir, right_dir = pair_folders(tmp_path, reference_pair)
    r = runner.invoke(app, [str(left_dir), str(right_dir), "-o", str(tmp_path / "out"), "--model", model,
                            "--provider", "cpu", "--engine", "ray", "--workers", "2", "--threads", "1"])
    assert r.exit_code == 1 and "4 of 6 pairs written" in r.output, r.output
    assert "2 workers need about" in r.output and "the Ray nodes' memory holds 1 at once: 1 start now" in r.output


def test_workers_that_cannot_all_start_are_named():
    from icvp_infer.distributed import check_fits
    from icvp_infer.errors import UsageError

    with pytest.raises(UsageError, match="needs a Ray node with 4 CPUs; the largest has 2: use --threads 2"):
        check_fits([2, 2], False, 1, 4)
    assert check_fits([2], False, 3, 1) == ("3 workers of 1 threads need 3 CPUs, the Ray cluster has 2: 2 start now, "
                                            "the others only if the cluster grows")
    assert check_fits([2, 2], False, 2, 2) is None


def test_more_workers_than_cores_finish_instead_of_waiting_forever(tmp_path, model, reference_pair, local_ray):
    """On 2 CPUs, 3 one-thread workers: the third cannot start. It used to be handed a pair all
    the same, and the batch waited for it forever."""
    left_dir, right_dir = pair_folders(tmp_path, reference_pair)
    r = runner.invoke(app, [str(left_dir), str(right_dir), "-o", str(tmp_path / "out"), "--model", model,
                            "--provider", "cpu", "--engine", "ray", "--workers", "3"])
    assert r.exit_code == 1 and "4 of 6 pairs written" in r.output, r.output
    assert "3 workers of 1 threads need 3 CPUs, the Ray cluster has 2: 2 start now" in r.output
    r = runner.invoke(app, [str(left_dir), str(right_dir), "-o", str(tmp_path / "out2"), "--model", model,
                            "--engine", "ray", "--threads", "4"])
    assert r.exit_code == 2 and "needs a Ray node with 4 CPUs; the largest has 2" in r.output


def test_ray_addresses_are_checked_before_any_work(tmp_path, monkeypatch):
    import socket

    from icvp_infer.distributed import check_address
    from icvp_infer.errors import InputError, UsageError

    for bad in ("nonsense", "host:99999", "ray://:10001"):
        with pytest.raises(UsageError, match="--ray-address must be auto, HOST:PORT or ray://HOST:PORT"):
            check_address(bad)
    monkeypatch.setenv("RAY_ADDRESS", "foo")
    with pytest.raises(UsageError, match=r"\$RAY_ADDRESS must be"):
        check_address(None)
    with socket.socket() as listening:
        listening.bind(("127.0.0.1", 0))
        listening.listen()
        port = listening.getsockname()[1]
        check_address(f"127.0.0.1:{port}")  # something answers
        check_address(f"ray://127.0.0.1:{port}")
    with pytest.raises(InputError, match=f"cannot reach the Ray cluster at 127.0.0.1:{port} \\(--ray-address\\)"):
        check_address(f"127.0.0.1:{port}")  # closed now
    check_address("auto")


def test_missing_ray_names_the_extra(tmp_path, model, reference_pair, monkeypatch):
    import sys

    left_dir, right_dir = pair_folders(tmp_path, reference_pair)
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    r = runner.invoke(app, [str(left_dir), str(right_dir), "-o", str(tmp_path / "o"), "--model", model,
                            "--engine", "ray"])
    assert r.exit_code == 2 and 'pip install "icvp-infer[ray]"' in r.output and "Traceback" not in r.output
    assert not (tmp_path / "o").exists()  # checked before plan makes the output folders


class _FakeRay:
    """Just enough of Ray for ``_pairs_done``: refs that are ready or never are, and errors."""

    class exceptions:  # noqa: N801 (Ray's own spelling)
        class RayError(Exception):
            pass

        class RayTaskError(RayError):
            """What the task raised (``cause``) behind a first line that names only the call."""

            def __init__(self, cause):
                super().__init__("ray::_PairWorker.process() (pid=1, ip=192.0.2.2, repr=<_PairWorker>)")
                self.cause = cause

    @staticmethod
    def wait(refs, num_returns):
        ready = [r for r in refs if r.ready]
        assert ready, "every ref waits: the batch would hang here"
        return ready[:num_returns], [r for r in refs if r not in ready[:num_returns]]

    @staticmethod
    def get(ref):
        if isinstance(ref.value, Exception):
            raise ref.value
        return ref.value


class _Ref:
    def __init__(self, value=None, ready=True):
        self.value, self.ready = value, ready


class _FakeWorker:
    """'healthy'; 'warns' (healthy, and each pair gives a PairWarning); 'pending' (never gets
    resources); 'broken' (fails to start); 'dies' (its first pair kills it, and Ray does not
    restart it); 'full' (its first pair finds the output disk full, with a PairWarning); 'buggy'
    (each pair raises an exception no pair should, and the worker lives)."""

    def __init__(self, kind: str):
        self.kind, self.alive = kind, True
        worker = self

        class Method:
            def __init__(self, call):
                self.remote = call

        self.describe = Method(lambda: _Ref(ready=kind != "pending", value=(
            _FakeRay.exceptions.RayError("cannot load the model") if kind == "broken" else
            _FakeRay.exceptions.RayError("the actor died unexpectedly") if not worker.alive else "ok")))
        self.process = Method(self._process)

    def _process(self, job):
        if self.kind == "dies":
            self.alive = False
            return _Ref(_FakeRay.exceptions.RayError("the actor died unexpectedly"))
        if self.kind == "buggy":
            return _Ref(_FakeRay.exceptions.RayTaskError(KeyError("right")))
        if self.kind == "full":
            return _Ref((self.kind, None, "cannot write o/a.pfm: No space left on device", True, ("too big: fitted",)))
        return _Ref((self.kind, (0.5, 1.0), "", False, ("the views look swapped",) if self.kind == "warns" else ()))


@pytest.mark.parametrize("kinds,expected", [  # each worker holds PAIRS_PER_WORKER = 2 pairs at once
    (["healthy", "pending"], {"healthy": 5}),
    (["dies", "healthy"], {"healthy": 3, "worker failed: the actor died unexpectedly": 2}),
    (["broken", "healthy"], {"healthy": 5}),
    (["broken"], {"no Ray worker could run it: worker failed to start: cannot load the model": 5}),
    (["dies"], {"worker failed: the actor died unexpectedly": 2,
                "no Ray worker could run it: worker failed: the actor died unexpectedly": 3}),
    (["full", "healthy"], {"cannot write o/a.pfm: No space left on device": 2, "healthy": 2, "not run": 1}),
    (["buggy", "healthy"], {"internal error: KeyError: 'right'": 3, "healthy": 2}),
])
def test_pairs_go_only_to_workers_that_run(kinds, expected):
    """A worker waiting for resources, failing to start or dying takes no further pair (one that
    dies fails the two it held); the healthy ones take them all, and with none left the rest fail
    by name instead of waiting. A full disk stops the hand-out: the pairs already handed out
    finish, the rest are not run. A pair that raises what no pair should fails with the
    exception's own type and message, and its worker goes on taking pairs."""
    from collections import Counter

    from icvp_infer.distributed import _pairs_done

    jobs = [f"job{i}" for i in range(5)]
    results = list(_pairs_done(_FakeRay, [_FakeWorker(k) for k in kinds], jobs))
    assert sorted(r.job for r in results) == jobs
    assert Counter(r.node if r.matched is not None else r.error for r in results) == expected
    assert [r.stop for r in results].count(True) == (2 if "full" in kinds else 0)


def test_a_full_disk_stops_the_ray_batch(monkeypatch):
    """The report of a Ray batch whose first pair finds the disk full: the two pairs of that
    worker failed, the two already handed to the other worker written, the rest not run and the
    batch stopped."""
    from pathlib import Path

    from icvp_infer import distributed
    from icvp_infer.batch import BatchReport, Job, Outputs, PairOptions
    from icvp_infer.pairing import Pair

    kinds = iter(["full", "warns"])

    class Cluster(_FakeRay):
        cluster_resources = staticmethod(lambda: {"CPU": 2.0})
        nodes = staticmethod(lambda: [{"Alive": True, "Resources": {"CPU": 2.0}}])
        kill = staticmethod(lambda worker: None)

        @staticmethod
        def remote(cls):
            actor = type("Actor", (), {"remote": staticmethod(lambda *args: _FakeWorker(next(kinds)))})
            return type("Remote", (), {"options": staticmethod(lambda **kw: actor)})

    jobs = [Job(Pair(Path(f"L/{i}.png"), Path(f"R/{i}.png"), str(i)), Outputs(Path(f"o/{i}.pfm"))) for i in range(5)]
    with pytest.warns(PairWarning) as shown:
        report = distributed._run(Cluster, "m.onnx", jobs, PairOptions(), distributed.RayOptions(workers=2), False,
                                  BatchReport(), iter)
    assert report.failures == [f"L/{i}.png: cannot write o/a.pfm: No space left on device" for i in (0, 1)]
    assert report.written == ["L/2.png", "L/3.png"] and report.not_run == ["L/4.png"]
    assert not report.ok and report.stopped == "cannot write o/a.pfm: No space left on device"
    assert report.summary(Path("o")).endswith("; stopped (cannot write o/a.pfm: No space left on device), 1 pair "
                                              "not run: rerun with --skip-existing to resume")
    # the workers' warnings come back with their pairs: each message once, named after its first pair
    assert report.warnings == ["L/0.png: too big: fitted", "L/2.png: the views look swapped"]
    assert [str(w.message) for w in shown] == report.warnings


@pytest.mark.parametrize("worker_mb,reserved_mb,actors", [(5000.0, 5000.0, 1), (1e9, 8000.0, 1), (None, None, 2)])
def test_actors_reserve_the_pairs_memory_on_their_node(worker_mb, reserved_mb, actors):
    """What the pool asks Ray for: ``worker_mb`` of memory per actor, cut to the largest node's,
    and by default as many actors as the node's memory seats (8 CPUs, 8000 MB)."""
    from icvp_infer import distributed
    from icvp_infer.batch import BatchReport, Job, Outputs, PairOptions
    from icvp_infer.pairing import Pair

    asked, started = [], []

    class Cluster(_FakeRay):
        cluster_resources = staticmethod(lambda: {"CPU": 8.0, "memory": 8000.0 * 2**20})
        nodes = staticmethod(lambda: [{"Alive": True, "Resources": {"CPU": 8.0, "memory": 8000.0 * 2**20}}])
        kill = staticmethod(lambda worker: None)

        @staticmethod
        def remote(cls):
            start = staticmethod(lambda *args: started.append(1) or _FakeWorker("healthy"))
            actor = type("Actor", (), {"remote": start})
            return type("Remote", (), {"options": staticmethod(lambda **kw: asked.append(kw) or actor)})

    jobs = [Job(Pair(Path(f"L/{i}.png"), Path(f"R/{i}.png"), str(i)), Outputs(Path(f"o/{i}.pfm"))) for i in range(3)]
    report = distributed._run(Cluster, "m.onnx", jobs, PairOptions(), distributed.RayOptions(worker_mb=worker_mb),
                              False, BatchReport(), iter)
    assert report.ok and len(report.written) == 3
    assert asked[0].get("memory") == (int(reserved_mb * 2**20) if reserved_mb else None)
    assert len(started) == actors


def test_workers_that_wait_for_the_cluster_to_grow_reserve_what_any_cpu_kind_needs(monkeypatch):
    """The nodes seat two of three workers: those two reserve the estimate for the nodes' CPU
    kind (Zen 5 here), the third, which starts only on a node that joins later, the largest of
    any CPU kind's for the engine they run (a Xeon with AMX may join; ONNX Runtime's is not
    theirs), cut to the largest node's as any reservation is."""
    from icvp_infer import distributed
    from icvp_infer.batch import BatchReport, Job, Outputs, PairOptions
    from icvp_infer.distributed import reservations
    from icvp_infer.memory import BF16_WITHOUT_AMX, same_engine_keys
    from icvp_infer.pairing import Pair

    asked = []

    class Cluster(_FakeRay):
        cluster_resources = staticmethod(lambda: {"CPU": 8.0, "memory": 8000.0 * 2**20})
        nodes = staticmethod(lambda: [{"Alive": True, "NodeID": "n1", "Resources": {"CPU": 8.0,
                                                                                     "memory": 8000.0 * 2**20}}])
        kill = staticmethod(lambda worker: None)

        @staticmethod
        def remote(cls):
            actor = type("Actor", (), {"remote": staticmethod(lambda *args: _FakeWorker("healthy"))})
            return type("Remote", (), {"options": staticmethod(lambda **kw: asked.append(kw) or actor)})

    monkeypatch.setattr(distributed, "nodes_rules_keys", lambda ray, nodes, kwargs: {BF16_WITHOUT_AMX})
    by_kind = {BF16_WITHOUT_AMX: 3000.0, "openvino-bf16": 4000.0, "openvino-f32": 3500.0, "onnxruntime": 6000.0}
    jobs = [Job(Pair(Path(f"L/{i}.png"), Path(f"R/{i}.png"), str(i)), Outputs(Path(f"o/{i}.pfm"))) for i in range(3)]
    with pytest.warns(RuntimeWarning, match="holds 2 at once: 2 start now, the others only if the cluster grows"):
        report = distributed._run(Cluster, "m.onnx", jobs, PairOptions(),
                                  distributed.RayOptions(workers=3, worker_mb=by_kind), False, BatchReport(), iter)
    assert report.ok and len(report.written) == 3
    assert [kw["memory"] / 2**20 for kw in asked] == [3000.0, 3000.0, 4000.0]
    assert reservations(3, [8], 2, [8000.0], 3000.0, 3000.0) == [3000.0] * 3  # one kind: the same for all
    assert same_engine_keys({BF16_WITHOUT_AMX}) == {BF16_WITHOUT_AMX, "openvino-bf16", "openvino-f32"}
    assert same_engine_keys({"onnxruntime"}) == {"onnxruntime"} and same_engine_keys(None) is None
    assert reservations(2, [1, 1], 1, [], None, None) == [None, None]  # GPUs, or nothing to reserve


def test_a_worker_reads_and_writes_one_pair_while_it_matches_another(tmp_path, local_ray):
    """A worker's two calls at once (``PAIRS_PER_WORKER``): both pairs written, their matches
    one after another (the memory a worker reserves is one match's)."""
    import threading
    import time

    from icvp_infer.batch import PairOptions
    from icvp_infer.distributed import PAIRS_PER_WORKER, _PairWorker
    from icvp_infer.io import read_disparity

    from .test_batch import FakeMatcher, folders

    assert PAIRS_PER_WORKER == 2
    jobs = folders(tmp_path, 2)
    active, most = [], []

    def before_match(k):
        active.append(k)
        most.append(len(active))
        time.sleep(0.3)  # long enough for the other call to reach its match
        active.remove(k)

    worker = object.__new__(_PairWorker)  # its model replaced: __init__ would load one
    worker.matcher, worker.options, worker.matching = FakeMatcher(before_match), PairOptions(), threading.Lock()
    results = [None, None]
    calls = [threading.Thread(target=lambda k=k: results.__setitem__(k, worker.process(jobs[k]))) for k in (0, 1)]
    for call in calls:
        call.start()
    for call in calls:
        call.join()
    assert all(r[1] is not None and r[2:] == ("", False, ()) for r in results), results
    assert max(most) == 1, "two matches ran at once"
    for k, job in enumerate(jobs):
        assert np.array_equal(read_disparity(job.outputs.disparity), np.full((8, 12), k, np.float32))
