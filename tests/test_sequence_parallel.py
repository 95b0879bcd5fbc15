"""Sequence parallelism with torch.distributed (gloo, CPU): 2 and 3 processes, uneven slices.

The ranks are separate processes started once for the whole module (tests/seqpar_worker.py); each
runs every case and reports; the tests below read the reports. A gloo timeout of 60 s turns a
hang into an error, and the processes themselves are killed after 300 s.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import KEYS

HERE = os.path.dirname(os.path.abspath(__file__))

WORLDS = (2, 3)


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    """{world: [rank 0's report, rank 1's, ...]}; both groups run at the same time."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    procs = {}
    for world in WORLDS:
        # file rendezvous: no port to race for
        rendezvous = str(tmp_path_factory.mktemp(f"world{world}") / "rendezvous")
        procs[world] = [
            subprocess.Popen(
                [sys.executable, os.path.join(HERE, "seqpar_worker.py"), str(r), str(world), rendezvous],
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            for r in range(world)
        ]
    out = {}
    try:
        for world, ranks in procs.items():
            out[world] = []
            for p in ranks:
                stdout, stderr = p.communicate(timeout=900)
                assert p.returncode == 0, stderr[-3000:]
                out[world].append(json.loads(stdout.strip().splitlines()[-1]))
    finally:
        for ranks in procs.values():
            for p in ranks:
                if p.poll() is None:
                    p.kill()
    return out


def cases(reports, name):
    for world, ranks in reports.items():
        for rank, report in enumerate(ranks):
            result = report[name]
            assert not (isinstance(result, dict) and "error" in result), f"world {world} rank {rank}: {result}"
            yield world, rank, result


@pytest.mark.parametrize(
    "name",
    [
        "forward_B1",
        "forward_B2",
        "forward_f64_flags",
        "forward_release_layers",
        "forward_dense_layers",
        "forward_chunked",
        "forward_frames_per_chunk",
    ],
)
def test_outputs_equal_the_single_process_forward(reports, name):
    """Concatenating the ranks' outputs gives the single-process forward: each rank's own frames
    match (float32 <= 1e-5 relative, float64 <= 1e-10), for uneven slices, B in {1, 2}, keyframes
    on, the release preset with frame-local layers, dense layers, the streaming-equivalent mode,
    each rank's blocks one frame at a time (frames_per_chunk=1)."""
    tol = 1e-5 if name in ("forward_B1", "forward_B2") else 1e-10
    for world, rank, result in cases(reports, name):
        assert result["shapes_ok"]
        for key in KEYS:
            assert result[f"out_{key}"] <= tol, (world, rank, key, result)


@pytest.mark.parametrize(
    "name", ["train_checkpointing", "train_no_checkpointing", "train_chunked", "train_frames_per_chunk"]
)
def test_summed_gradients_equal_the_single_process_gradient(reports, name):
    for world, rank, result in cases(reports, name):
        assert result["grad"] <= 1e-10, (world, rank, result)


def test_a_group_of_size_one_equals_the_plain_patch(reports):
    for _world, _rank, result in cases(reports, "size_one"):
        assert all(result[f"out_{k}"] == 0.0 for k in KEYS), result


def test_frame_local_layers_communicate_nothing(reports):
    for _world, _rank, result in cases(reports, "collectives"):
        # the aggregator's size exchange, and the camera head's (frame counts) and gather, are all that is left
        assert result["frame_only"] == {
            "all_gather_into_tensor": 3,
            "reduce_scatter_tensor": 0,
            "all_reduce": 0,
            "broadcast": 0,
        }
        # two descriptor layers: units + their positions gathered, frame 0's patches + positions from its owner
        assert result["descriptor"] == {
            "all_gather_into_tensor": 3 + 2 * 2,
            "reduce_scatter_tensor": 0,
            "all_reduce": 2 * 2,
            "broadcast": 0,
        }


def test_distributed_data_parallel_is_looked_through(reports):
    for _world, _rank, result in cases(reports, "ddp"):
        assert result == {"patched": True, "same": True}


@pytest.mark.parametrize(
    "name,match",
    [
        ("bad_no_frames", "needs at least one frame"),
        ("bad_batch", "agree in batch size and resolution"),
        ("bad_resolution", "agree in batch size and resolution"),
        ("bad_not_a_tensor", "passed no"),
        ("bad_query_points", "query_points"),
        ("bad_group", "ProcessGroup"),
        ("bad_selector_failing", "keyframe selection failed on rank(s) [1]"),
        ("bad_selector_misshapen", "keyframe selection failed on rank(s) [0]"),
    ],
)
def test_bad_input_raises_the_same_error_on_every_rank(reports, name, match):
    for ranks in reports.values():
        messages = [report[name] for report in ranks]
        assert all(m.startswith(("ValueError", "TypeError")) and match in m for m in messages), messages
        assert len(set(messages)) == 1, messages  # the same words on every rank
        assert all(report["after_errors"] for report in ranks)  # and the ranks are still in step afterwards


def test_a_copy_runs_single_process_and_says_so(reports):
    for _world, _rank, result in cases(reports, "copy"):
        assert result["warned"] and result["patched"], result
        assert all(result[f"out_{k}"] == 0.0 for k in KEYS), result


def test_fsdp2_fully_shard_around_a_patched_model(reports):
    """fully_shard on every block and on the model (gloo, CPU): the plain patch's outputs and
    gradients. torch < 2.6 has no public fully_shard (its composable FSDP2 needs CUDA): skipped."""
    results = list(cases(reports, "fsdp2"))
    if "skipped" in results[0][2]:
        pytest.skip(results[0][2]["skipped"])
    for _world, _rank, result in results:
        assert result["grad"] <= 1e-10, result
        assert all(result[f"out_{k}"] <= 1e-12 for k in KEYS), result
        assert result["stream_same"] and result["infer_same"], result  # stream_vggt / infer_vggt on sharded blocks
        assert result["unpatch"] is True, result  # sharded after patching: unpatching says so and changes nothing


def test_bad_group_type_outside_distributed():
    """In a fresh process, where torch.distributed is not initialised (the worker processes check
    the initialised case: bad_group above)."""
    code = (
        "import torch, pytest\nfrom patch_vggt import patch_vggt\nfrom conftest import make_model\n"
        "assert not torch.distributed.is_initialized()\n"
        "with pytest.raises(ValueError, match='not initialised'):\n"
        "    patch_vggt(make_model(), process_group=object())\n"
        "print('raised')\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(HERE), HERE]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0 and "raised" in out.stdout, out.stderr[-2000:]
