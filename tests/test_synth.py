"""The synthetic dataset generator (train/synth.py, body.py, raster.py, synth_maps.py).

One tiny dataset (128², 3 subjects x 2 views) is generated per session and shared by the tests;
the determinism test adds two 1 x 1 generations.
"""

import argparse
import hashlib
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bsdf
from hafmat_jax import io, relight
from hafmat_jax.errors import InputError
from train import body, data, raster, synth, synth_maps

RESOLUTION = 128
SUBJECTS = 3
VIEWS = 2

MAP_CHANNELS = {
    "image": 3,
    "mask": 1,
    "normal": 3,
    "diffuse": 3,
    "roughness": 1,
    "specular": 1,
    "sss": 1,
    **{f"relit_{name}": 3 for name in synth.RELIT_NAMES},
    "guidance/pnor": 3,
    "guidance/densepose": 3,
    "guidance/hm_normal": 3,
    "guidance/hm_diffuse": 3,
    "guidance/hm_roughness": 1,
    "guidance/hm_specular": 1,
    "guidance/hm_sss": 1,
    "guidance/afhr_normal": 3,
    "guidance/afhr_diffuse": 3,
    "guidance/afhr_roughness": 1,
    "guidance/afhr_specular": 1,
}


@pytest.fixture(scope="module")
def dataset(synth_dataset):
    """The session's tiny dataset (tests/conftest.py: SUBJECTS x VIEWS at RESOLUTION, seed 3)."""
    return synth_dataset


def _meta(root):
    return json.loads((root / "meta.json").read_text())


def _views(root):
    meta = _meta(root)
    return [
        root / split / subject / f"view_{v:02d}"
        for split, subjects in meta["splits"].items()
        for subject in subjects
        for v in range(VIEWS)
    ]


def _hashes(folder):
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


# -------------------------------------------------------------------------------------------------
# The dataset


def test_layout_every_file_with_its_channels(dataset):
    meta = _meta(dataset)
    assert meta["format"] == "hafmat-dataset/1"
    assert meta["resolution"] == RESOLUTION
    for name in ("real_1", "real_2", "real_3", "real_4", "syn"):
        env = io.read_exr(dataset / meta["envmaps"][name]["file"])
        assert env.shape == (128, 256, 3)
    views = _views(dataset)
    assert len(views) == SUBJECTS * VIEWS
    for view in views:
        for name, channels in MAP_CHANNELS.items():
            image = io.read_image(view / f"{name}.png")
            assert image.shape == (RESOLUTION, RESOLUTION, channels), (view, name)
        mask = io.read_image(view / "mask.png")
        assert set(np.unique(mask)) <= {0.0, 1.0}
        assert 0.05 < mask.mean() < 0.6


def test_the_reader_accepts_it(dataset):
    meta = data.read_meta(dataset)
    assert set(meta["splits"]) == {"train", "test"}
    for split in ("train", "test"):
        ds = data.Dataset(
            dataset, split, components=(*synth.GUIDANCE_MAPS, "image"), with_relit=True
        )
        sample = ds.load(0)
        assert sample["pnor"].shape == (RESOLUTION, RESOLUTION, 3)
        assert sample["hm_sss"].shape == (RESOLUTION, RESOLUTION, 1)


def test_train_and_test_subjects_are_disjoint(dataset):
    splits = _meta(dataset)["splits"]
    assert set(splits["train"]).isdisjoint(splits["test"])
    assert sorted(splits["train"] + splits["test"]) == [f"subject_{i:04d}" for i in range(SUBJECTS)]
    assert len(splits["test"]) == 1  # round(3 * 0.25) = 1
    on_disk = {s: {p.name for p in (dataset / s).iterdir()} for s in ("train", "test")}
    assert on_disk == {s: set(splits[s]) for s in ("train", "test")}


def test_gt_normals_are_unit_inside_the_mask(dataset):
    for view in _views(dataset):
        mask = io.read_image(view / "mask.png")[..., 0] > 0.5
        normal = 2 * io.read_image(view / "normal.png") - 1
        length = np.linalg.norm(normal, axis=-1)
        # 8-bit quantisation moves each component by at most 1/255 of the [-1, 1] range.
        assert np.all(np.abs(length[mask] - 1) < 0.015)
        assert np.all(normal[~mask] == -1)  # background stored as 0
        assert np.mean(normal[mask][:, 2] > 0) > 0.97  # seen surfaces face the camera


def test_relit_images_re_render_from_meta(dataset):
    """Stored relit images == bsdf.render of the stored GT maps under the lights of meta.json."""
    meta = _meta(dataset)
    lights = relight.lights_from_meta(dataset, meta)
    view = _views(dataset)[0]
    maps = {name: io.read_image(view / f"{name}.png")[None] for name in synth.GT_MAPS}
    materials = bsdf.materials_from_encoded(*(maps[name] for name in synth.GT_MAPS))
    mask = io.read_image(view / "mask.png")[None]
    render = jax.jit(lambda m, lights: bsdf.linear_to_srgb(bsdf.render(m, lights) * mask))
    for name in synth.RELIT_NAMES:
        expected = np.asarray(render(materials, lights[name]))[0]
        stored = io.read_image(view / f"relit_{name}.png")
        assert np.max(np.abs(stored - expected)) <= 2 / 255 + 1e-6, name
        assert stored[mask[0, ..., 0] > 0].mean() > 0.02, name  # lit, not black


def test_photo_is_the_rendered_body_over_the_hdri(dataset):
    view = _views(dataset)[0]
    mask = io.read_image(view / "mask.png")[..., 0] > 0.5
    image = io.read_image(view / "image.png")
    assert image[mask].mean() > 0.05
    assert image[~mask].std() > 0.01  # a backdrop from the HDRI, not a flat colour


def test_samples_differ_in_shape_pose_and_lighting(dataset):
    info = _meta(dataset)["generator"]["subject_info"]
    subjects = list(info.values())
    shapes = {json.dumps(s["shape"], sort_keys=True) for s in subjects}
    poses = {json.dumps(s["pose_deg"], sort_keys=True) for s in subjects}
    lighting = {(v["hdri"], v["hdri_yaw_deg"]) for s in subjects for v in s["views"].values()}
    assert len(shapes) == SUBJECTS and len(poses) == SUBJECTS
    assert len(lighting) == SUBJECTS * VIEWS
    masks = [io.read_image(v / "mask.png") for v in _views(dataset)]
    for i in range(len(masks)):
        for j in range(i + 1, len(masks)):
            assert np.mean(masks[i] != masks[j]) > 0.01  # different silhouettes


def test_guidance_is_degraded_ground_truth(dataset):
    view = _views(dataset)[0]
    mask = io.read_image(view / "mask.png")[..., 0] > 0.5
    gt = io.read_image(view / "diffuse.png")[mask]
    hm = io.read_image(view / "guidance/hm_diffuse.png")[mask]
    afhr = io.read_image(view / "guidance/afhr_diffuse.png")[mask]
    for prior in (hm, afhr):
        error = np.abs(prior - gt).mean()
        assert 0.005 < error < 0.2  # close to the truth, but not equal
    densepose = io.read_image(view / "guidance/densepose.png")
    parts = np.unique(np.rint(densepose[..., 0] * 24)[mask])
    assert parts.min() >= 1 and parts.max() <= 24 and len(parts) >= 8
    pnor = 2 * io.read_image(view / "guidance/pnor.png") - 1
    normal = 2 * io.read_image(view / "normal.png") - 1
    both = mask & (np.linalg.norm(pnor, axis=-1) > 0.5)
    cosine = np.sum(pnor[both] * normal[both], axis=-1)
    assert 0.8 < np.median(cosine) < 0.9999  # the same body, slightly off


def test_same_seed_same_bytes(dataset, tmp_path):
    first = synth.generate(tmp_path / "a", subjects=1, views=1, resolution=RESOLUTION, seed=3)
    second = synth.generate(tmp_path / "b", subjects=1, views=1, resolution=RESOLUTION, seed=3)
    assert _hashes(first) == _hashes(second)
    # Subject 0 does not depend on how many subjects the dataset has.
    split = next(s for s, names in _meta(dataset)["splits"].items() if "subject_0000" in names)
    view = "subject_0000/view_00"
    assert _hashes(first / "train" / view) == _hashes(dataset / split / view)
    other = synth.generate(tmp_path / "c", subjects=1, views=1, resolution=RESOLUTION, seed=4)
    assert _hashes(other / "train" / view) != _hashes(first / "train" / view)


def test_preview_sheet(dataset, tmp_path):
    out = synth.preview_sheet(dataset, tmp_path / "sheet.png", count=2)
    sheet = io.read_image(out)
    columns = len(synth.PREVIEW_COLUMNS)
    assert sheet.shape[0] > 2 * RESOLUTION and sheet.shape[0] < 3 * RESOLUTION
    assert columns * RESOLUTION < sheet.shape[1] < columns * (RESOLUTION + 16) + 200
    assert sheet.std() > 0.05


# -------------------------------------------------------------------------------------------------
# Arguments and the command line


@pytest.mark.parametrize(
    "kwargs",
    [{"subjects": 0}, {"views": -1}, {"resolution": 16}, {"seed": -2}, {"test_fraction": 1.0}],
)
def test_bad_arguments_are_input_errors(tmp_path, kwargs):
    with pytest.raises(InputError):
        synth.generate(tmp_path / "out", **kwargs)
    assert not (tmp_path / "out").exists()


def test_refuses_a_non_empty_folder_that_is_not_a_dataset(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not a hafmat dataset"):
        synth.generate(tmp_path, subjects=1, views=1)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_command_line_flags():
    parser = argparse.ArgumentParser()
    synth.add_arguments(parser)
    args = parser.parse_args(["OUT", "--subjects", "5", "--views", "3", "--resolution", "64"])
    assert (args.out, args.subjects, args.views, args.resolution) == ("OUT", 5, 3, 64)
    assert args.seed == 0 and args.preview is None


# -------------------------------------------------------------------------------------------------
# Pieces, against independent references


def test_rasterizer_matches_brute_force_point_in_triangle():
    rng = np.random.default_rng(0)
    vertices = rng.uniform(-1.2, 1.2, (30, 3))
    triangles = rng.integers(0, 30, (25, 3))
    fragments = raster.rasterize(vertices, triangles, 24, 20)
    # Brute force: every pixel centre against every triangle, nearest z wins.
    ys = 1 - 2 * (np.arange(24) + 0.5) / 24
    xs = 2 * (np.arange(20) + 0.5) / 20 - 1
    expected = np.full((24, 20), -1)
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            best = -np.inf
            for t, (a, b, c) in enumerate(vertices[triangles]):
                m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
                if abs(np.linalg.det(m)) < 1e-9:
                    continue
                u, v = np.linalg.solve(m, [x - a[0], y - a[1]])
                if u >= -1e-12 and v >= -1e-12 and u + v <= 1 + 1e-12:
                    z = a[2] + u * (b[2] - a[2]) + v * (c[2] - a[2])
                    if z > best:
                        best, expected[i, j] = z, t
    assert np.array_equal(fragments.triangle, expected)
    covered = expected >= 0
    hit = vertices[triangles[fragments.triangle[covered]]]
    point = np.einsum("nk,nkc->nc", fragments.barycentric[covered], hit)
    grid = np.stack(np.meshgrid(xs, ys), axis=-1)[covered]
    np.testing.assert_allclose(point[:, :2], grid, atol=1e-9)


def test_macro_target_weights_partition_each_family():
    shape = body.Shape(gender=0.3, age=0.8, muscle=0.2, weight=0.9, african=2, asian=1, caucasian=1)
    weights = body.macro_target_weights(shape)
    universal = sum(w for name, w in weights.items() if name.startswith("universal"))
    ethnic = {
        r: sum(w for n, w in weights.items() if n.startswith(r)) for r in ("african", "asian")
    }
    assert universal == pytest.approx(1.0)
    assert ethnic == pytest.approx({"african": 0.5, "asian": 0.25})
    assert weights["universal-male-old-minmuscle-maxweight"] == pytest.approx(0.3 * 0.6 * 0.6 * 0.8)
    assert set(weights) <= set(body.load_assets().targets)


def test_skinning_rest_is_identity_and_a_rotation_moves_only_its_limb():
    assets = body.load_assets()
    heads, _ = body.joint_positions(assets, assets.vertices)
    rest = body.skin(assets, assets.vertices, body.bone_transforms(assets, heads, {}))
    np.testing.assert_allclose(rest, assets.vertices, atol=1e-5)  # float32 skin weights
    bend = {"lowerarm01.L": body.axis_angle([0, 0, 1], 0.5)}
    posed = body.skin(assets, assets.vertices, body.bone_transforms(assets, heads, bend))
    moved = np.linalg.norm(posed - assets.vertices, axis=1) > 1e-4
    parts = np.asarray(body.COARSE_PARTS)[assets.vertex_part[moved]]
    assert set(parts) <= {"lowerarm.L", "hand.L", "upperarm.L"}
    wrist = assets.bone_index("wrist.L")
    elbow = heads[assets.bone_index("lowerarm01.L")]
    # The elbow stays put, so distances to it are kept for vertices driven by the forearm only.
    forearm = assets.weights[:, wrist] > 0.999
    np.testing.assert_allclose(
        np.linalg.norm(posed[forearm] - elbow, axis=1),
        np.linalg.norm(assets.vertices[forearm] - elbow, axis=1),
        atol=1e-5,
    )


def test_background_looks_up_the_map_with_the_lights_yaw():
    """A bright spot in the map must appear where the sampled lights say it is."""
    env = np.full((128, 256, 3), 0.001, np.float32)
    env[62:66, 240:244] = 100.0  # a spot near phi = +160 deg on the horizon
    yaw = math.radians(40.0)  # a Python float, as the generator passes it
    # The generator's own jitted sampler (same shapes and types: compiled once per session).
    lights = synth._photo_lights(jnp.asarray(env), synth.ENV_SAMPLES, jax.random.key(0), yaw)
    # The spot holds ~99% of the power, so nearly every importance-sampled light aims at it.
    brightest = np.asarray(lights.direction).mean(axis=0)
    brightest /= np.linalg.norm(brightest)
    phi = np.arctan2(brightest[0], brightest[2])
    assert np.cos(phi) < -0.5  # behind the body, so the -z pinhole sees it
    background = synth._background(env, 1.0, yaw, 64)
    row, column = np.unravel_index(np.argmax(background[..., 0]), (64, 64))
    positions = np.asarray(bsdf.pixel_positions(64, 64))[row, column]
    half = np.tan(np.radians(synth.BACKGROUND_FOV_DEG) / 2)
    ray = np.asarray([positions[0] * half, positions[1] * half, -1.0])
    ray /= np.linalg.norm(ray)
    assert ray @ brightest > 0.98


def test_densepose_parts_follow_the_body_sides():
    """DensePose's left/right are the person's: MakeHuman's +x (the .L bones) is the body's left."""
    index, uv = synth_maps.densepose_tables()
    vertices = body.load_assets().vertices
    centroid = vertices[body.load_assets().triangles].mean(axis=1)
    left = {4, 5, 8, 10, 12, 14, 15, 17, 19, 21, 24}
    right = {3, 6, 7, 9, 11, 13, 16, 18, 20, 22, 23}
    assert set(np.unique(index)) == left | right | {1, 2}
    for i in left:
        assert np.all(centroid[index == i, 0] >= 0), i
    for i in right:
        assert np.all(centroid[index == i, 0] < 0.05), i  # a seam may straddle x = 0 a little
    assert centroid[index == 2, 2].mean() > centroid[index == 1, 2].mean()  # front before back
    assert uv.min() >= 0 and uv.max() <= 1
