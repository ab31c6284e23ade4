"""--engine ray on a two-node cluster on this machine: each node is asked for its engine, and the work lands on
both nodes."""

from __future__ import annotations

import time

import pytest

from icvp_infer.batch import Outputs, PairOptions, plan
from icvp_infer.distributed import RayOptions, nodes_rules_keys, run_batch_ray

from .conftest import write_rgb

ray = pytest.importorskip("ray")
cluster_utils = pytest.importorskip("ray.cluster_utils")


def pause_after_the_first(results):
    """A pair goes only to a worker that has loaded the model, so on these tiny pairs the first
    worker up could take them all before the second starts; pausing after the first result
    (while the first worker waits for its next pair) lets the second start."""
    for i, result in enumerate(results):
        yield result
        if i == 0:
            time.sleep(8)


def test_work_lands_on_both_nodes(tmp_path, reference_onnx, reference_pair):
    cluster = cluster_utils.Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    cluster.add_node(num_cpus=1)
    try:
        ray.init(address=cluster.address, log_to_driver=False, configure_logging=False)
        for side, img in (("L", reference_pair[0]), ("R", reference_pair[1])):
            (tmp_path / side).mkdir()
            for i in range(6):
                write_rgb(tmp_path / side / f"{i}.png", img)
        nodes = [n["NodeID"] for n in ray.nodes() if n.get("Alive")]
        assert len(nodes) == 2 and nodes_rules_keys(ray, nodes, {"providers": ["cpu"]}) == {"onnxruntime"}
        jobs, problems = plan(str(tmp_path / "L"), str(tmp_path / "R"), Outputs(tmp_path / "out"))
        report = run_batch_ray(str(reference_onnx["general"]), jobs, PairOptions(),
                               RayOptions(workers=2, threads=1, matcher_kwargs={"providers": ["cpu"]}),
                               problems=problems, progress=pause_after_the_first)
    finally:
        ray.shutdown()
        cluster.shutdown()
    assert report.ok and len(report.written) == 6
    assert len(report.nodes) == 2 and all(n >= 1 for n in report.nodes.values()), report.nodes
