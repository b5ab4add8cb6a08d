"""Relighting maps (hafmat_jax.relight): the tiled, batched renderer against the plain one, the
frames' lights, and the docs' example exposures (neither black nor clipped)."""

import pathlib
import re
import shlex

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bsdf
from hafmat_jax import io, predict, relight
from train import cli

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _maps(size=(40, 56), seed=0):
    """Random maps in stored encodings and a mask with a soft row and a hole."""
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=(*size, 3)) + np.array([0.0, 0.0, 2.0])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    maps = {
        "normal": ((normal + 1) / 2).astype(np.float32),
        "diffuse": rng.uniform(0.2, 0.8, (*size, 3)).astype(np.float32),
        "roughness": rng.uniform(0.2, 0.9, (*size, 1)).astype(np.float32),
        "specular": rng.uniform(0.02, 0.25, (*size, 1)).astype(np.float32),
        "sss": rng.uniform(0.0, 1.0, (*size, 1)).astype(np.float32),
    }
    mask = np.zeros((*size, 1), np.float32)
    mask[5:35, 10:50] = 1.0
    mask[5, 10:50] = 0.5
    mask[20:24, 20:24] = 0.0
    return maps, mask


def _one_frame(lights, frame):
    return type(lights)(*(leaf[frame] for leaf in lights))


def test_the_frames_lights_are_environment_lights_at_each_yaw():
    env = np.random.default_rng(1).uniform(0.1, 2.0, (16, 32, 3)).astype(np.float32)
    yaws = [0.0, 90.0, 200.0]
    frames = relight.environment_frames(env, yaws, samples=64, seed=3, exposure=1.5)
    assert frames.direction.shape == (3, 64, 3)
    for frame, yaw in enumerate(yaws):
        single = relight.environment_lights(env, samples=64, seed=3, yaw_deg=yaw, exposure=1.5)
        for got, want in zip(_one_frame(frames, frame), single):
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("kind", ["directional", "point"])
def test_tiled_frames_equal_the_plain_render_of_each_frame(monkeypatch, kind):
    maps, mask = _maps()
    materials = predict.materials_of(maps)
    if kind == "directional":
        env = np.random.default_rng(2).uniform(0.1, 2.0, (16, 32, 3)).astype(np.float32)
        lights = relight.environment_frames(env, [0.0, 120.0], samples=32)
    else:
        one = relight.point_lights(2.0)
        lights = bsdf.PointLights(*(jnp.stack([leaf, leaf * 0.5]) for leaf in one))
    # Small tiles and calls, so the image spans several of each and the last tile is padded.
    monkeypatch.setattr(relight, "TILE_PIXELS", 128)
    monkeypatch.setattr(relight, "TILES_PER_CALL", 3)
    tiled = relight.render_frames(materials, mask, lights)
    assert tiled.shape == (2, *mask.shape[:2], 3) and tiled.dtype == np.float32
    batch = jax.tree_util.tree_map(lambda leaf: leaf[None], materials)
    for frame in range(2):
        plain = relight.render_linear(batch, jnp.asarray(mask)[None], _one_frame(lights, frame))
        np.testing.assert_allclose(tiled[frame], np.asarray(plain)[0], rtol=1e-4, atol=1e-6)
    assert np.all(tiled[:, mask[..., 0] == 0] == 0)


def test_lights_in_reach_keep_every_light_some_pixel_faces():
    rng = np.random.default_rng(5)
    normals = rng.normal(size=(6, 50, 3))
    normals[:3] = normals[:3] * 0.1 + [0.0, 0.0, 1.0]  # three tiles facing the camera
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    normals[5] *= 1.7  # not unit: the bound holds for any length
    directions = rng.normal(size=(2, 300, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    order, count = relight.lights_in_reach(normals.astype(np.float32), directions)
    assert order.shape == (6, 2, 300) and count.shape == (6, 2)
    for tile in range(6):
        for frame in range(2):
            faced = np.flatnonzero((normals[tile] @ directions[frame].T > 0).any(axis=0))
            kept = order[tile, frame, : count[tile, frame]]
            assert np.all(np.diff(kept) > 0)  # in their order
            assert set(faced) <= set(kept)  # nothing that lights a pixel is dropped
            assert sorted(order[tile, frame]) == list(range(300))
    assert count[:3].max() < 240  # tiles facing one way drop most lights behind them


def test_by_normal_is_a_permutation_grouping_normals():
    rng = np.random.default_rng(6)
    normals = rng.normal(size=(2000, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    order = relight.by_normal(normals)
    assert sorted(order) == list(range(2000))
    steps = np.linalg.norm(np.diff(normals[order], axis=0), axis=-1)
    raster = np.linalg.norm(np.diff(normals, axis=0), axis=-1)
    assert np.median(steps) < 0.3 * np.median(raster)


def test_culled_frames_equal_the_frames_with_every_light(monkeypatch):
    """Skipping the lights a tile faces away from changes no bit of the frames."""
    maps, mask = _maps()
    maps["normal"][:20] = maps["normal"][:20, :, ::-1]  # tiles facing different ways
    materials = predict.materials_of(maps)
    env = np.random.default_rng(7).uniform(0.1, 2.0, (16, 32, 3)).astype(np.float32)
    lights = relight.environment_frames(env, [0.0, 90.0, 250.0], samples=64)
    monkeypatch.setattr(relight, "TILE_PIXELS", 128)
    culled = relight.render_frames(materials, mask, lights)
    seen = []

    def every_light(normals, directions):
        order, count = real(normals, directions)
        seen.append(count.mean() / directions.shape[1])
        return np.broadcast_to(np.arange(64, dtype=np.int32), order.shape), np.full_like(count, 64)

    real = relight.lights_in_reach
    monkeypatch.setattr(relight, "lights_in_reach", every_light)
    np.testing.assert_array_equal(culled, relight.render_frames(materials, mask, lights))
    assert min(seen) < 0.9  # the culled run did skip lights


def test_frame_batches_are_equal_and_bounded():
    for frames, pixels in [(8, 512 * 512), (36, 4000 * 3000), (1, 16), (5, 6000 * 4000)]:
        batches = relight.frame_batches(frames, pixels)
        sizes = {size for _, size in batches}
        assert len(sizes) == 1  # one compiled shape
        (size,) = sizes
        assert [first for first, _ in batches] == list(range(0, frames, size))
        assert batches[-1][0] + size >= frames
        assert size == 1 or size * pixels * 12 <= relight.FRAME_BATCH_BYTES


def _docs_relight_commands():
    """Every `hafmat relight pred/ ...` line of docs/predict.md, as argument lists."""
    text = (ROOT / "docs" / "predict.md").read_text()
    lines = re.findall(r"^hafmat relight pred/ .*$", text, flags=re.M)
    return [shlex.split(line.split("#")[0])[1:] for line in lines]


def test_the_docs_have_the_relight_examples_this_test_checks():
    commands = _docs_relight_commands()
    flags = [word for argv in commands for word in argv]
    assert len(commands) >= 5 and "--point" in flags and "--turntable" in flags
    assert "--exposure" in flags


@pytest.mark.slow
def test_the_docs_example_exposures_are_neither_black_nor_clipped(synth_dataset, tmp_path):
    """Each docs/predict.md relight example, on a dataset view's maps (a stand-in for a
    prediction): the mean sRGB value on the body is mid-range and few pixels clip."""
    views = sorted(synth_dataset.glob("test/*/view_*"))[:2]
    for argv in _docs_relight_commands():
        if any("pred/" in word for word in argv[1:]):
            continue  # pred/light.exr: the photo's own fitted light, not a fixed example
        argv = [word.replace("assets/", f"{ROOT}/assets/") for word in argv]
        if "--turntable" in argv:
            argv[argv.index("--turntable") + 1] = "2"  # the exposure, not the frame count
        for view in views:
            out = tmp_path / f"{view.parent.name}_{view.name}.png"
            run = ["relight", str(view), *argv[2:], "--samples", "256"]
            run[run.index("--out") + 1] = str(out)
            assert cli.main(run) == 0, run
            first = relight.turntable_paths(out, 2)["frames"][0] if "--turntable" in argv else out
            image = io.read_image(first)
            inside = io.read_image(view / "mask.png")[..., 0] > 0.5
            mean, clipped = image[inside].mean(), (image[inside] >= 1.0).any(axis=-1).mean()
            assert 0.25 < mean < 0.75 and clipped < 0.02, (argv, view.name, mean, clipped)
