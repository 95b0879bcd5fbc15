"""One exported graph for any frame count: export_vggt (torch.export), ONNX through onnxruntime, what is refused."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest
import torch
from conftest import KEYS, assert_close, make_images, make_model, run

from flash_descriptor_attn import keyframe_slots, num_keyframes, select_keyframes
from patch_vggt import OUTPUTS, export_vggt, infer_vggt, patch_vggt, stream_vggt

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
EXPORTS = hasattr(torch.compiler, "is_exporting")  # (torch 2.3.1 cannot say it is exporting)
needs_export = pytest.mark.skipif(
    not EXPORTS, reason=f"export_vggt needs a newer torch.export than {torch.__version__}"
)
ONNX = all(importlib.util.find_spec(name) for name in ("onnx", "onnxruntime", "onnxscript"))
needs_onnx = pytest.mark.skipif(not ONNX, reason="onnx, onnxruntime and onnxscript are installed with the newest torch")

# keyframe_every 3, frames 2..9: the paper's rule (min_keyframes 1) gives k = 0, 1, 1, 1, 2, 2, 2, 3 (one graph
# across three boundaries), the release's (min_keyframes 2) none below 6 frames, then 2, 2, 2, 3
CONFIGS = {"paper": dict(keyframe_every=3), "release": dict(preset="release", layers=[1], keyframe_every=3)}
COUNTS = (2, 3, 5, 6, 9)


def patched(name: str, **kw):
    return patch_vggt(make_model(depth=2, **kw), **CONFIGS[name])


def test_keyframe_slots_hold_as_many_keyframes_as_the_rule_gives():
    for every, least in ((1, 1), (2, 1), (3, 1), (3, 2), (5, 2), (200, 1)):
        for most in (2, 7, 16, 400):
            K = num_keyframes(most, every, least)
            for S in range(1, most + 1):
                slots = keyframe_slots(S, most, every, least)
                k = num_keyframes(S, every, least)
                assert slots.shape == (K,) and slots.dtype == torch.bool
                assert slots.tolist() == [True] * k + [False] * (K - k), (every, least, most, S)


def test_k_means_in_slots_is_k_means_of_the_active_count():
    g = torch.Generator().manual_seed(0)
    for S in (2, 3, 6, 9):
        features = torch.randn(2, S, 8, generator=g, dtype=torch.float64)
        for count in range(0, min(4, S - 1) + 1):
            active = torch.arange(4) < count
            got = select_keyframes(features, 4, active=active)
            assert got.shape == (2, 4)
            assert torch.equal(got[:, :count], select_keyframes(features, count)), (S, count)
            assert bool((got[:, count:] == S).all())  # empty slots hold S, after the keyframes
    with pytest.raises(ValueError, match=r"active must be a \(4,\) bool tensor"):
        select_keyframes(features, 4, active=torch.ones(3, dtype=torch.bool))


@needs_export
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_one_export_runs_at_every_frame_count_as_eager(name):
    """Exported once; run on both sides of each keyframe boundary (k = 0, then 1, 2, 3 keyframes) and at other batch
    sizes: as model(images) within 1e-5 of each output's largest value, batch items with keyframes of their own."""
    model = patched(name)
    program = export_vggt(model, make_images(2, 4), max_frames=9)
    for B, S in [(2, S) for S in COUNTS] + [(1, 6), (3, 9)]:
        images = make_images(B, S, seed=S)
        got = program.module()(images)
        assert set(got) == set(OUTPUTS) == set(KEYS)
        assert_close(got, run(model, images), tol=1e-5)


@needs_export
def test_the_exported_program_has_no_guard_on_the_frame_count():
    """The frame count's only constraint is the range asked for: no specialisation, no runtime assertion of a size
    (torch.export writes a data-dependent guard as one), no graph per keyframe count."""
    program = export_vggt(patched("paper"), make_images(1, 4), min_frames=2, max_frames=9)
    (images,) = [n for n in program.graph.nodes if n.op == "placeholder" and n.name == "images"]
    batch, frames = (program.range_constraints[size.node.expr] for size in images.meta["val"].shape[:2])
    assert (int(frames.lower), int(frames.upper)) == (2, 9) and int(batch.lower) == 1 and "oo" in str(batch.upper)
    assert len(program.range_constraints) == 2  # H and W static, nothing else symbolic
    calls = {str(n.target) for n in program.graph.nodes if n.op == "call_function"}
    size_checks = {"aten._assert_scalar.default", "aten.sym_constrain_range.default", "aten._assert_async.msg"}
    assert "aten.sym_size.int" in calls and not calls & size_checks  # (_assert_tensor_metadata: a dtype's check)
    with pytest.raises(AssertionError, match=r"images.size\(\)\[1\] <= 9"):  # outside the range: refused
        program.module()(make_images(1, 10))
    unchecked = export_vggt(patch_vggt(make_model(depth=2), keyframes=False), make_images(1, 4), max_frames=9)
    with torch.no_grad():  # (torch.export does not check sizes 0 and 1: the graph returns NaN, never a wrong answer)
        assert all(bool(value.isnan().all()) for value in unchecked.module()(make_images(1, 1)).values())


@needs_export
def test_export_leaves_the_model_as_it_was():
    model = patched("paper")
    images = make_images(1, 6)
    before, state = run(model, images), {k: v.clone() for k, v in model.state_dict().items()}
    export_vggt(model, make_images(1, 4), max_frames=9)
    assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())
    after = run(model, images)
    assert all(torch.equal(after[k], before[k]) for k in KEYS)


@needs_export
def test_what_does_not_export_is_refused_with_a_reason():
    images = make_images(1, 4)
    with pytest.raises(ValueError, match="patch_vggt"):
        export_vggt(make_model(depth=2), images, max_frames=9)  # not patched
    with pytest.raises(ValueError, match="chunk_size"):
        export_vggt(patch_vggt(make_model(depth=2), preset="release-stream", layers=[1]), images, max_frames=9)
    selector = patch_vggt(make_model(depth=2), keyframe_every=3, keyframe_selector=lambda f, k: f[..., 0].topk(k)[1])
    with pytest.raises(ValueError, match="keyframe_selector"):
        export_vggt(selector, images, max_frames=9)
    for bad, match in (
        (dict(max_frames=1), "max_frames"),
        (dict(max_frames=9, min_frames=1), "min_frames"),
        (dict(max_frames=3), "min_frames..max_frames"),
    ):
        with pytest.raises(ValueError, match=match):
            export_vggt(patched("paper"), images, **bad)

    class Streams(torch.nn.Module):
        def __init__(self, model, call):
            super().__init__()
            self.model, self.call = model, call

        def forward(self, images):
            return self.call(self.model, images)["depth"]

    model = patched("paper")
    for call, match in (
        (lambda m, x: stream_vggt(m, x, chunk_size=2), "stream_vggt does not export"),
        (lambda m, x: infer_vggt(m, x, frames_per_chunk=2), "infer_vggt does not export"),
    ):
        with pytest.raises(ValueError, match=match):
            torch.export.export(Streams(model, call), (images,), strict=False)


@needs_export
def test_sequence_parallelism_is_refused():
    """A model patched with a process group (a one-process gloo group, in a fresh process)."""
    code = (
        "import tempfile, torch, pytest\n"
        "from patch_vggt import patch_vggt, export_vggt\nfrom conftest import make_model, make_images\n"
        "init = 'file://' + tempfile.mktemp()\n"
        "torch.distributed.init_process_group('gloo', init_method=init, rank=0, world_size=1)\n"
        "model = patch_vggt(make_model(depth=2), process_group=torch.distributed.group.WORLD)\n"
        "with pytest.raises(ValueError, match='sequence parallelism'):\n"
        "    export_vggt(model, make_images(1, 4), max_frames=9)\n"
        "torch.distributed.destroy_process_group()\n"
        "print('refused')\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, HERE]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0 and "refused" in out.stdout, out.stderr[-2000:]


@pytest.mark.skipif(EXPORTS, reason="this torch can export")
def test_an_old_torch_is_told_what_export_needs():
    with pytest.raises(RuntimeError, match="export_vggt needs"):
        export_vggt(patched("paper"), make_images(1, 4), max_frames=9)


@needs_export
@needs_onnx
@pytest.mark.parametrize("kmeans", [torch.float64, torch.float32])
def test_one_onnx_file_runs_in_onnxruntime_at_every_frame_count(tmp_path, kmeans):
    """Checked by onnx's checker, run at every count from one file within 1e-4 of PyTorch; with the k-means in float32
    (for TensorRT) the file casts nothing to float64."""
    import numpy as np
    import onnx
    import onnxruntime

    model = patched("paper")
    program = export_vggt(model, make_images(1, 4), max_frames=9, kmeans_dtype=kmeans)
    path = str(tmp_path / "model.onnx")
    torch.onnx.export(program, (make_images(1, 4),), path, dynamo=True, input_names=["images"], output_names=OUTPUTS)
    graph = onnx.load(path)
    onnx.checker.check_model(graph, full_check=True)
    (images,) = graph.graph.input
    assert images.type.tensor_type.shape.dim[1].dim_param  # the frame count symbolic: one file
    doubles = [n for n in graph.graph.node if n.op_type == "Cast" and n.attribute[0].i == onnx.TensorProto.DOUBLE]
    assert bool(doubles) == (kmeans == torch.float64)
    session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
    for B, S in [(1, S) for S in COUNTS] + [(2, 6)]:  # (any batch size too)
        images = make_images(B, S, seed=S)
        ref = run(model, images)
        for key, value in zip(OUTPUTS, session.run(None, {"images": images.numpy()})):
            scale = float(ref[key].abs().max())
            assert float(np.abs(value - ref[key].numpy()).max()) <= 1e-4 * scale, (S, key)
    for value in session.run(None, {"images": make_images(1, 10).numpy()}):  # beyond max_frames: NaN, not wrong
        assert np.isnan(value).all()


def _small_upstream_vggt():
    """Upstream VGGT's own classes, at a size for a CPU: an Aggregator of two layers and small heads."""
    from vggt.heads.camera_head import CameraHead
    from vggt.heads.dpt_head import DPTHead
    from vggt.models.aggregator import Aggregator
    from vggt.models.vggt import VGGT

    torch.manual_seed(0)
    model = VGGT.__new__(VGGT)
    torch.nn.Module.__init__(model)
    model.aggregator = Aggregator(img_size=56, patch_size=14, embed_dim=64, depth=2, num_heads=4, patch_embed="conv")
    model.camera_head = CameraHead(dim_in=128, trunk_depth=1, num_heads=4)
    heads = dict(
        dim_in=128, patch_size=14, features=16, out_channels=[8, 16, 32, 32], intermediate_layer_idx=[0, 0, 1, 1]
    )
    model.depth_head = DPTHead(output_dim=2, activation="exp", conf_activation="expp1", **heads)
    model.point_head = DPTHead(output_dim=4, activation="inv_log", conf_activation="expp1", **heads)
    model.track_head = None
    return model.eval()


@needs_export
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_upstream_vggt_exports_unedited(name):
    """Upstream VGGT as published (its rope reads positions.max() on the host and does not trace): the export rotates
    through the patch's per-position map. Runs where `import vggt` works."""
    pytest.importorskip("vggt.models.vggt", reason="upstream VGGT is not installed (it is not a dependency)")
    model = patch_vggt(_small_upstream_vggt(), **CONFIGS[name])
    program = export_vggt(model, torch.rand(1, 4, 3, 56, 56), max_frames=9)
    for S in COUNTS:
        images = torch.rand(1, S, 3, 56, 56, generator=torch.Generator().manual_seed(S))
        assert_close(program.module()(images), run(model, images), tol=1e-5)


@needs_export
def test_dense_vggt_exports_as_ratio_1():
    """VGGT's own dense global attention in one graph: patched at r = 1, as the unpatched model within 1e-5."""
    model = make_model(depth=2)
    dense = {S: run(model, make_images(1, S, seed=S)) for S in (2, 5, 9)}
    program = export_vggt(patch_vggt(model, ratio=1), make_images(1, 4), max_frames=9)
    for S, expected in dense.items():
        assert_close(program.module()(make_images(1, S, seed=S)), expected, tol=1e-5)


def test_float32_k_means_ties_as_float64_does():
    """Duplicated frames tie in float32 as in float64 (distances from differences: no cancellation to break ties)."""
    for seed in range(10):
        g = torch.Generator().manual_seed(seed)
        repeated = torch.randn(1, 2, 32, generator=g).repeat(1, 4, 1)[:, :7]  # frames A, B, A, B, A, B, A
        spread = torch.randn(2, 9, 16, generator=g)
        for features, k in ((repeated, 3), (spread, 1), (spread, 3), (spread, 5)):
            assert torch.equal(select_keyframes(features, k, work=torch.float32), select_keyframes(features, k))


@needs_export
def test_hooks_on_the_aggregator_run_and_hooks_on_the_model_are_refused():
    model = patched("paper")
    model.aggregator.register_forward_pre_hook(lambda module, args: (args[0] * 0.5,))
    model.aggregator.register_forward_hook(lambda module, args, out: ([t * 2 for t in out[0]], out[1]))
    program = export_vggt(model, make_images(1, 4), max_frames=9)
    for S in (2, 6):
        assert_close(program.module()(make_images(1, S, seed=S)), run(model, make_images(1, S, seed=S)), tol=1e-5)
    model.register_forward_hook(lambda module, args, out: out)
    with pytest.raises(ValueError, match="hooks on the model's own forward"):
        export_vggt(model, make_images(1, 4), max_frames=9)


@needs_export
def test_a_hook_the_rope_map_cannot_keep_is_named():
    model = patched("paper")
    model.aggregator.global_blocks[1].register_forward_pre_hook(lambda module, args: None)
    with pytest.raises(ValueError, match=r"global_blocks\.1 has forward pre-hooks"):
        export_vggt(model, make_images(1, 4), max_frames=9)


@needs_export
def test_a_compiled_model_exports_its_own_model():
    model = patched("paper")
    program = export_vggt(torch.compile(model), make_images(1, 4), max_frames=9)
    assert_close(program.module()(make_images(1, 6)), run(model, make_images(1, 6)), tol=1e-5)
