"""The README's and docs/' claims about the API, checked against the code; the README's code blocks run."""

from __future__ import annotations

import inspect
import os
import re
import subprocess
import sys

import pytest

from flash_descriptor_attn import DescriptorAttention
from patch_vggt import PRESETS, export_vggt, infer_vggt, load_checkpoint, patch_vggt, resolve_options, stream_vggt

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
DOCS = {
    name: open(os.path.join(ROOT, "docs", name), encoding="utf-8").read()
    for name in sorted(os.listdir(os.path.join(ROOT, "docs")))
}
API = DOCS["api.md"]
SEMANTICS = DOCS["semantics.md"]


def rendered(fn, name=None) -> str:
    """`name(a, b=1, *, c="x", **options)`: the signature without annotations, as the README writes it."""
    parts, star = [], False
    for p in inspect.signature(fn).parameters.values():
        if p.name == "self":
            continue
        if p.kind is p.KEYWORD_ONLY and not star:
            parts.append("*")
            star = True
        if p.kind is p.VAR_KEYWORD:
            parts.append(f"**{p.name}")
        elif p.default is p.empty:
            parts.append(p.name)
        else:
            default = p.default
            text = (
                getattr(default, "__module__", "") == "torch.nn.modules.normalization"
                and f"nn.{default.__name__}"
                or repr(default)
            )
            parts.append(f"{p.name}={text}".replace("'", '"'))
    return f"{name or fn.__name__}({', '.join(parts)})"


@pytest.mark.parametrize(
    "fn,name",
    [
        (patch_vggt, None),
        (stream_vggt, None),
        (load_checkpoint, None),
        (infer_vggt, None),
        (export_vggt, None),
        (DescriptorAttention.__init__, "DescriptorAttention"),
    ],
)
@pytest.mark.quick
def test_signatures_in_the_readme_are_the_code(fn, name):
    signature = rendered(fn, name).replace("process_group=<object object>", "process_group=<not given>")
    signature = re.sub(r"=<object object at 0x[0-9a-f]+>", "=<not given>", signature)
    assert any(f"`{signature}" in text for text in DOCS.values()), signature


@pytest.mark.quick
def test_options_table_lists_every_option_with_its_default():
    paper, _ = resolve_options(None, {}, 24)
    rows = dict(re.findall(r"^\| `(\w+)` \| ([^|]+) \|", API, flags=re.M))
    assert set(rows) >= set(paper), set(paper) - set(rows)
    for name, value in paper.items():
        shown = rows[name].strip()
        expected = f'"{value}"' if isinstance(value, str) else str(value)
        assert shown.strip("`") == expected.strip("`") or shown == f"`{expected}`", (name, shown, expected)


def test_presets_table_matches_the_presets():
    for name, preset in PRESETS.items():
        row = next(line for line in SEMANTICS.splitlines() if line.startswith(f'| `"{name}"`'))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[2] == str(preset["ratio"]) and cells[3] == preset["resize"], row
        layers = preset["layers"]
        assert cells[4] == ("all 24" if layers is None else f"{layers[0]}..{layers[-1]}"), row


def test_numpy_is_for_tests_and_examples_only():
    for name in ("flash_descriptor_attn.py", "patch_vggt.py"):
        source = open(os.path.join(ROOT, name)).read()
        assert not re.search(r"^\s*(import numpy|from numpy)", source, flags=re.M), name
    pyproject = open(os.path.join(ROOT, "pyproject.toml")).read()
    assert 'dependencies = ["torch>=2.3"]' in pyproject


def test_the_versions_tested_are_what_ci_runs():
    ci = open(os.path.join(ROOT, ".ci", "run")).read()
    assert '"torch==2.3.1"' in ci and "python3 -m pytest -q" in ci
    assert "torch 2.3.1" in README and "newest torch" in README


def test_scripts_write_no_committed_file_unless_asked(tmp_path):
    bench = os.path.join(ROOT, "benchmarks")
    before = {f: os.path.getmtime(os.path.join(bench, f)) for f in os.listdir(bench)}
    out = subprocess.run(
        [sys.executable, os.path.join(bench, "flops.py"), "--tiny", "--frames", "2", "--no-memory"],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    assert "wrote" not in out.stdout
    assert {f: os.path.getmtime(os.path.join(bench, f)) for f in os.listdir(bench)} == before
    sys.path.insert(0, os.path.join(ROOT, "examples"))
    try:
        import finetune

        default = os.path.abspath(finetune.parse_args([]).out)
    finally:
        sys.path.remove(os.path.join(ROOT, "examples"))
    assert not default.startswith(ROOT + os.sep)


def test_the_readme_is_a_short_guide_with_the_recipe_first():
    lines = README.splitlines()
    assert len(lines) <= 300, len(lines)
    first = "\n".join(lines[:60])
    assert "pip install" in first and "load_checkpoint(model" in first and 'preset="release"' in first


def _links(text: str) -> list[str]:
    return [t for t in re.findall(r"\]\(([^)#\s]+)", text) if not re.match(r"[a-z]+://", t)]


@pytest.mark.quick
def test_relative_links_resolve():
    pages = {
        "README.md": README,
        **{os.path.join("docs", n): t for n, t in DOCS.items()},
        os.path.join("benchmarks", "RESULTS.md"): open(
            os.path.join(ROOT, "benchmarks", "RESULTS.md"), encoding="utf-8"
        ).read(),
    }
    for page, text in pages.items():
        for target in _links(text):
            path = os.path.normpath(os.path.join(ROOT, os.path.dirname(page), target))
            assert os.path.exists(path), (page, target)


@pytest.mark.quick
def test_the_readme_code_blocks_that_need_no_weights_run(tmp_path):
    """Every python block of the README that does not need upstream VGGT or downloaded weights runs as written."""
    blocks = re.findall(r"```python\n(.*?)```", README, flags=re.S)
    runnable = [b for b in blocks if "vggt." not in b and "hf_hub_download" not in b]
    assert len(runnable) >= 2 and len(blocks) > len(runnable)
    env = {
        k: v for k, v in os.environ.items() if k != "PYTHONPATH"
    }  # verbatim, from the repository root: no path set up
    procs = []
    for block in runnable:  # side by side, each pasted into `python3 -` from the root
        proc = subprocess.Popen(
            [sys.executable, "-"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env=env,
        )
        procs.append((block, proc))
    for block, proc in procs:
        _, err = proc.communicate(block, timeout=600)
        assert proc.returncode == 0, (block, err[-2000:])


def test_the_readmes_reconstruct_command_keeps_the_frames_order_and_pads_mixed_shapes(tmp_path):
    """The README's reconstruct.py command, run on frames f0..f11 of three shapes (from the repository root, as the
    README says): frames in natural order, each depth map under its frame's name, and frames of other sizes padded with
    white to the largest, as the README states, in --mode crop and pad."""
    import json

    import numpy as np

    sys.path.insert(0, os.path.join(ROOT, "examples"))
    from _images import read_png, write_png

    bash = "\n".join(re.findall(r"```bash\n(.*?)```", README, flags=re.S))
    line = next(line for line in bash.splitlines() if "examples/reconstruct.py" in line)
    command = line.split("#")[0].split()
    assert command[:2] == ["python3", "examples/reconstruct.py"] and "my_frames/" in command and "/tmp/scene" in command
    frames = tmp_path / "my_frames"
    frames.mkdir()
    shapes = [(60, 80), (80, 60), (40, 80)]  # landscape, portrait, wide: 112 wide they are 84, 150 and 56 high
    for i in range(12):
        write_png(str(frames / f"f{i}.png"), np.full((*shapes[i % 3], 3), 20 * i, np.uint8))
    assert "natural order" in README and "padded with" in README and "never stretched" in README
    for mode in ("crop", "pad"):
        out = tmp_path / f"scene_{mode}"
        args = [str(frames) if a == "my_frames/" else str(out) if a == "/tmp/scene" else a for a in command[2:]]
        run = subprocess.run(
            [sys.executable, command[1], *args, "--mode", mode], capture_output=True, text=True, timeout=600, cwd=ROOT
        )
        assert run.returncode == 0, run.stderr[-2000:]
        assert "12 frames at 112x112" in run.stdout
        note = "frames of 3 sizes (80x40, 80x60, 60x80): each sized by --mode crop, then padded with white, centred"
        assert (note in run.stdout) == (mode == "crop")  # pad: every frame is its own white square already
        record = json.loads((out / "cameras.json").read_text())
        assert [f["image"] for f in record["frames"]] == [f"f{i}.png" for i in range(12)]  # f2 before f10
        assert [f["depth"] for f in record["frames"]] == [f"depth/f{i}.png" for i in range(12)]
        assert record["produced_by"]["mode"] == mode and (record["width"], record["height"]) == (112, 112)
        assert all(read_png(str(out / "depth" / f"f{i}.png")).shape == (112, 112, 1) for i in range(12))
