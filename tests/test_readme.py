"""README.md's promises: every ```python block runs as written, and the `cuda` extra it documents.

The blocks run in one subprocess, each in a fresh namespace (so a block that uses a name it does
not define fails), with the working directory laid out like the repository root after
`hafmat demo` and the README's `hafmat synth data/syn ...`: `assets/` (the vendored files),
`data/syn` (the session's synthetic set, made by that same command) and a tiny `demo_out/` (an
untrained checkpoint of the tiny preset, w/o material priors with the residual head as the demo
trains it, and one photo predicted with it, with P-Nor and DensePose guidance taken from a view of
the synthetic set instead of the body fit).
The paths the blocks use are the README's own; nothing else points them anywhere.
"""

import json
import os
import pathlib
import re
import subprocess
import sys
import tomllib

import pytest
from conftest import ROOT, TINY_RUN, save_untrained_run
from skimage import data as skimage_data
from skimage.transform import resize

from hafmat_jax import io, predict

README = ROOT / "README.md"

#: Runs each block given on stdin (JSON list) in a fresh namespace, saying which one failed.
RUNNER = """
import json, sys, traceback
for number, code in enumerate(json.load(sys.stdin), 1):
    print(f"--- block {number}", flush=True)
    try:
        exec(compile(code, f"README.md python block {number}", "exec"), {"__name__": "__main__"})
    except BaseException:
        traceback.print_exc()
        sys.exit(f"README.md python block {number} failed")
"""


def python_blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """A run folder with one checkpoint of the tiny preset as `hafmat demo` configures it
    (untrained weights)."""
    from train import demo

    return save_untrained_run(
        tmp_path_factory.mktemp("demo_run"),
        demo.DEMO_MODEL["ablation"],
        demo.DEMO_MODEL["prior_head"],
    )


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory, tiny_run_data, demo_run):
    """A folder laid out like the repository root after `hafmat demo` (tiny stand-ins)."""
    from hafmat_jax import model
    from train.training import checkpoint

    root = tmp_path_factory.mktemp("readme_root")
    (root / "assets").symlink_to(ROOT / "assets")
    (root / "data").mkdir()
    (root / "data" / "syn").symlink_to(tiny_run_data)
    demo = root / "demo_out"
    demo.mkdir()
    (demo / "data").symlink_to(tiny_run_data)
    (demo / "run").symlink_to(demo_run)
    photo = demo / "astronaut.png"
    size = (96, 80)
    io.write_png(photo, resize(skimage_data.astronaut() / 255.0, size, anti_aliasing=True))
    params, cfg, _ = checkpoint.load_model(demo / "run")
    image, mask = predict.photo_and_mask(photo, warn=lambda message: None)
    layout = predict.plan_layout(*size, cfg.resolution)
    seen = predict.model_size(layout)  # the demo makes its guidance at the model's size
    view = sorted((tiny_run_data / "test").glob("*/view_*"))[0]
    found = {
        name: predict.resample(io.read_image(predict.find_guidance_file(view, name)), seen, 0)
        for name in model.guidance_inputs(cfg)
    }
    maps = predict.predict_photo(params, cfg, image, mask, found)
    image, mask = predict.at_size(image, mask, seen)
    predict.write_prediction(
        demo / "astronaut", image, mask, maps, layout=layout, guidance_maps=found
    )
    return root


def test_readme_has_the_blocks_this_test_expects():
    blocks = python_blocks()
    assert len(blocks) >= 3
    joined = "\n".join(blocks)
    for needed in ("train.run(", "demo_out/astronaut", "demo_out/run", "exposure"):
        assert needed in joined, needed
    # The API example trains with the tests' one set-up, so it reuses their compiled step.
    for name, value in TINY_RUN.items():
        spelled = f'{name}="{value}"' if isinstance(value, str) else f"{name}={value}"
        assert spelled in joined, spelled


@pytest.mark.slow
def test_every_python_block_of_the_readme_runs_as_written(demo_root):
    blocks = python_blocks()
    environment = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    completed = subprocess.run(
        [sys.executable, "-c", RUNNER],
        input=json.dumps(blocks),
        cwd=demo_root,
        capture_output=True,
        text=True,
        timeout=600,
        env={**environment, "PYTHONPATH": str(ROOT)},
    )
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-6000:]
    out = completed.stdout
    assert out.count("--- block") == len(blocks)
    # Training from Python: 2 steps of the tiny preset into runs/api (it prints step, checkpoint).
    checkpoint = pathlib.Path("runs/api/checkpoints/step_00000002")
    assert f"2 {checkpoint}" in out
    assert (demo_root / checkpoint / "params.safetensors").is_file()
    # Library: the relit astronaut, and the network applied to the photo.
    relit = io.read_image(demo_root / "demo_out" / "astronaut_sunset.png")
    # predict writes its maps at the model's size (the photo's longer side scaled to 128).
    maps_size = io.read_image(demo_root / "demo_out" / "astronaut" / "normal.png").shape[:2]
    assert maps_size == (128, 107)
    assert relit.shape == (*maps_size, 3) and relit.max() > 0.0
    # The untrained stand-in, as the demo configures it:
    assert "tiny+wo_mprior step 0 guidance: ('image', 'pnor', 'densepose')" in out
    assert "'normal': (1, 128, 128, 3)" in out


def test_cuda_extra_is_jax_cuda12_under_the_jax_constraint():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    (jax_pin,) = [d for d in project["dependencies"] if re.match(r"jax\b(?!-)", d)]
    (cuda,) = project["optional-dependencies"]["cuda"]
    assert cuda == jax_pin.replace("jax", "jax[cuda12]", 1), (cuda, jax_pin)
    assert "pip install -e '.[cuda]'" in README.read_text()
