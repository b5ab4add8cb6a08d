"""The `hafmat` command line's persistent compilation cache (train.training.devices)."""

import os
import pathlib
import subprocess
import sys

import numpy as np

from hafmat_jax import io
from train.training import devices

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_the_cache_folder_follows_the_environment(tmp_path):
    assert devices.compilation_cache_dir({"HAFMAT_CACHE_DIR": str(tmp_path)}) == tmp_path
    assert devices.compilation_cache_dir({"HAFMAT_CACHE_DIR": "off"}) is None
    assert devices.compilation_cache_dir({"HAFMAT_CACHE_DIR": ""}) is None
    xdg = devices.compilation_cache_dir({"XDG_CACHE_HOME": str(tmp_path)})
    assert xdg == tmp_path / "hafmat_jax" / "xla"
    home = devices.compilation_cache_dir({})
    assert home == pathlib.Path.home() / ".cache" / "hafmat_jax" / "xla"


def _relight(maps: pathlib.Path, out: pathlib.Path, cache: pathlib.Path):
    """`hafmat relight` in a fresh process whose cache folder is set by HAFMAT_CACHE_DIR."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_PERSISTENT_CACHE")}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # the test run's own cache (conftest)
    env["HAFMAT_CACHE_DIR"] = str(cache)
    # Every program, however fast it compiles (these are small; the default keeps those >= 0.3 s).
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    argv = ["relight", str(maps), "--out", str(out), "--point"]
    return subprocess.run(
        [sys.executable, "-c", "import sys; from train.cli import main; sys.exit(main())", *argv],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=ROOT,
    )


def _write_maps(folder: pathlib.Path):
    rng = np.random.default_rng(0)
    normal = rng.normal(size=(24, 20, 3)) + np.array([0.0, 0.0, 3.0])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    io.write_png(folder / "normal.png", (normal + 1) / 2)
    io.write_png(folder / "diffuse.png", rng.uniform(0.2, 0.8, (24, 20, 3)))
    for name in ("roughness", "specular", "sss"):
        io.write_png(folder / f"{name}.png", rng.uniform(0.1, 0.9, (24, 20)))
    io.write_png(folder / "mask.png", np.ones((24, 20)))


def test_a_second_run_reads_the_cache_and_replaces_a_damaged_entry(tmp_path):
    maps, cache = tmp_path / "maps", tmp_path / "cache"
    _write_maps(maps)
    first = _relight(maps, tmp_path / "a.png", cache)
    assert first.returncode == 0, first.stderr
    entries = sorted(cache.glob("*-cache"))
    assert entries, "nothing was cached"

    damaged = max(entries, key=lambda entry: entry.stat().st_size)
    size = damaged.stat().st_size
    damaged.write_bytes(damaged.read_bytes()[:100])  # as if killed while it was written
    second = _relight(maps, tmp_path / "b.png", cache)
    assert second.returncode == 0, second.stderr
    # Read back: JAX found the entry (and could not decode it), then compiled and wrote it whole.
    assert "note: removed an unreadable compiled program" in second.stderr, second.stderr
    assert "Warning" not in second.stderr and "Traceback" not in second.stderr, second.stderr
    assert damaged.stat().st_size == size
    assert sorted(cache.glob("*-cache")) == entries  # the others were loaded, not written again
    a, b = (io.read_exr(tmp_path / f"{name}.exr") for name in "ab")
    np.testing.assert_array_equal(a, b)  # cached programs compute what compiled ones do


def test_an_unwritable_cache_folder_is_a_note_not_a_failure(tmp_path):
    maps = tmp_path / "maps"
    _write_maps(maps)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    done = _relight(maps, tmp_path / "a.png", blocker / "cache")
    assert done.returncode == 0, done.stderr
    assert "note: compiled programs are not cached: cannot make" in done.stderr, done.stderr
