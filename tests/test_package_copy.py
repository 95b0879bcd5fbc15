"""The two library files work copied anywhere: at a project's top level and inside a package."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TESTS = os.path.join(ROOT, "tests")

SCRIPT = """
import sys, torch
sys.path.append({tests!r})  # the reference VGGT only
from reference_vggt import tiny_vggt
{imports}
torch.manual_seed(0)
model = tiny_vggt(init_values=1.0).eval()
images = torch.rand(1, 5, 3, 42, 56)
with torch.no_grad():
    dense = model(images)["depth"]
    patch_vggt(model, ratio=2, keyframe_every=2)
    patched = model(images)["depth"]
    streamed = stream_vggt(model, images, chunk_size=2)["depth"]
    unpatch_vggt(model)
    again = model(images)["depth"]
assert isinstance(model.aggregator.global_blocks[0].attn, torch.nn.Module)
assert ((patched - dense).norm() / dense.norm()).item() > 1e-4  # compression changes depth, far above rounding
assert torch.equal(again, dense) and streamed.shape == dense.shape
print("ok", DescriptorAttention.__module__)
"""


def run_in(tmp_path, imports):
    code = SCRIPT.format(tests=TESTS, imports=imports)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.split()[-1]


def test_copied_into_a_package_and_to_the_top_level(tmp_path):
    package = tmp_path / "mypkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    for name in ("flash_descriptor_attn.py", "patch_vggt.py"):
        shutil.copy(os.path.join(ROOT, name), package / name)
        shutil.copy(os.path.join(ROOT, name), tmp_path / name)
    # inside the package, the relative import wins even though a top-level copy is importable too
    module = run_in(
        tmp_path,
        "from mypkg.patch_vggt import patch_vggt, unpatch_vggt, stream_vggt\n"
        "from mypkg.flash_descriptor_attn import DescriptorAttention\n"
        "import mypkg.patch_vggt as pv; assert pv.DescriptorAttention is DescriptorAttention",
    )
    assert module == "mypkg.flash_descriptor_attn"
    module = run_in(
        tmp_path,
        "from patch_vggt import patch_vggt, unpatch_vggt, stream_vggt\n"
        "from flash_descriptor_attn import DescriptorAttention",
    )
    assert module == "flash_descriptor_attn"
