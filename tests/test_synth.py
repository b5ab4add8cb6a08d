"""The synthetic dataset generator (the train/synth/ package).

One tiny dataset (128², 3 subjects x 2 views) is generated per session and shared by the tests
(tests/conftest.py); the determinism, overwrite and split tests add small generations of their own.
"""

import hashlib
import json
import math
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bsdf
from hafmat_jax import body, body_guidance, io, raster, relight
from hafmat_jax.errors import InputError
from hafmat_jax.schema import (
    DATASET_FORMAT,
    ENVMAP_NAMES,
    FILE_CHANNELS,
    GUIDANCE_DIR,
    GUIDANCE_FILES,
    MAP_NAMES,
    RELIT_NAMES,
    relit_name,
)
from train import cli, data, synth
from train.synth import envmaps, render, writer

RESOLUTION = 128
SUBJECTS = 3
VIEWS = 2

# Every file of a view folder (docs/data.md#dataset-layout): stem -> channels; guidance files live
# in guidance/.
VIEW_FILES = {
    (f"{GUIDANCE_DIR}/{name}" if name in GUIDANCE_FILES else name): channels
    for name, channels in FILE_CHANNELS.items()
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
    assert meta["format"] == DATASET_FORMAT
    assert meta["resolution"] == RESOLUTION
    for name in ENVMAP_NAMES:
        env = io.read_exr(dataset / meta["envmaps"][name]["file"])
        assert env.shape == (128, 256, 3)
    views = _views(dataset)
    assert len(views) == SUBJECTS * VIEWS
    assert len(VIEW_FILES) == 24  # photo, mask, 5 maps, 6 relit, 11 guidance (docs/data.md)
    for folder in views:
        files = {str(p.relative_to(folder)) for p in folder.rglob("*.png")}
        assert files == {f"{stem}.png" for stem in VIEW_FILES}, folder
        for name, channels in VIEW_FILES.items():
            image = io.read_image(folder / f"{name}.png")
            assert image.shape == (RESOLUTION, RESOLUTION, channels), (folder, name)
        mask = io.read_image(folder / "mask.png")
        assert set(np.unique(mask)) <= {0.0, 1.0}
        assert 0.05 < mask.mean() < 0.6


def test_the_reader_accepts_it(dataset):
    meta = data.read_meta(dataset)
    assert set(meta["splits"]) == {"train", "test"}
    for split in ("train", "test"):
        ds = data.Dataset(dataset, split, components=(*GUIDANCE_FILES, "image"), with_relit=True)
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


@pytest.mark.slow
def test_relit_images_re_render_from_meta(dataset):
    """A shadowless bsdf.render of the stored GT maps under meta.json's lights bounds the stored
    relit images (cast shadows only darken) and equals them on much of the body."""
    meta = _meta(dataset)
    lights = relight.lights_from_meta(dataset, meta)
    folder = _views(dataset)[0]
    maps = {name: io.read_image(folder / f"{name}.png")[None] for name in MAP_NAMES}
    materials = bsdf.materials_from_maps(maps)
    mask = io.read_image(folder / "mask.png")[None]
    render = jax.jit(lambda m, lights: bsdf.linear_to_srgb(bsdf.render(m, lights) * mask))
    for name in RELIT_NAMES:
        expected = np.asarray(render(materials, lights[name]))[0]
        stored = io.read_image(folder / f"{relit_name(name)}.png")
        body = mask[0, ..., 0] > 0
        assert np.all(stored[body] <= expected[body] + 2 / 255 + 1e-6), name
        same = np.all(np.abs(stored - expected)[body] <= 2 / 255 + 1e-6, axis=-1)
        assert same.mean() > 0.2, name  # unoccluded pixels render exactly as without shadows
        assert stored[body].mean() > 0.02, name  # lit, not black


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


def test_guidance_is_close_to_the_truth_but_not_equal(dataset):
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
    stored_pnor = io.read_image(view / "guidance/pnor.png")
    # The fit's silhouette: P-Nor is 0 outside it (which decodes to norm 1.73, not to zero).
    fit_silhouette = stored_pnor.max(axis=-1) > 0
    assert 0.7 < np.mean(fit_silhouette[mask]) < 0.995  # nearly the GT body, not exactly
    both = mask & fit_silhouette
    pnor = 2 * stored_pnor - 1
    normal = 2 * io.read_image(view / "normal.png") - 1
    cosine = np.sum(pnor[both] * normal[both], axis=-1)
    assert 0.8 < np.median(cosine) < 0.9999  # the same body, slightly off


@pytest.mark.slow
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
    assert sorted(name for name, _ in synth.PREVIEW_COLUMNS) == sorted(VIEW_FILES)  # one each
    assert sheet.shape[0] > 2 * RESOLUTION and sheet.shape[0] < 3 * RESOLUTION
    assert columns * RESOLUTION < sheet.shape[1] < columns * (RESOLUTION + 16) + 200
    assert sheet.std() > 0.05


def test_preview_sheet_of_the_test_split_and_its_count(dataset, tmp_path):
    test_views = len(_meta(dataset)["splits"]["test"]) * VIEWS  # 2
    one = io.read_image(synth.preview_sheet(dataset, tmp_path / "1.png", count=1, split="test"))
    every = io.read_image(synth.preview_sheet(dataset, tmp_path / "n.png", count=99, split="test"))
    assert one.shape[1] == every.shape[1]
    assert RESOLUTION < one.shape[0] < 2 * RESOLUTION
    assert test_views * RESOLUTION < every.shape[0] < (test_views + 1) * RESOLUTION
    for kwargs in ({"split": "val"}, {"count": 0}, {"count": True}):
        with pytest.raises(InputError):
            synth.preview_sheet(dataset, tmp_path / "bad.png", **kwargs)
    assert not (tmp_path / "bad.png").exists()


# -------------------------------------------------------------------------------------------------
# Arguments, the output folder and the command line


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"subjects": 0}, "--subjects"),
        ({"subjects": True}, "--subjects"),
        ({"views": -1}, "--views"),
        ({"views": 1.5}, "--views"),
        ({"seed": -2}, "--seed"),
        ({"resolution": 16}, "--resolution"),
        ({"resolution": 100}, "--resolution"),
        ({"resolution": 200}, "--resolution"),
        ({"resolution": 0}, "--resolution"),
        ({"resolution": 8192}, "--resolution"),
        ({"test_fraction": 1.0}, "--test-fraction"),
        ({"test_fraction": 0.0}, "--test-fraction"),
        ({"test_fraction": -0.2}, "--test-fraction"),
        ({"test_fraction": math.nan}, "--test-fraction"),
        ({"test_fraction": "0.2"}, "--test-fraction"),
    ],
)
def test_bad_arguments_are_refused_before_anything_is_written(tmp_path, kwargs, named):
    with pytest.raises(InputError, match=named) as error:
        synth.generate(tmp_path / "out", **kwargs)
    assert "\n" not in str(error.value)
    assert not (tmp_path / "out").exists()


def test_a_resolution_no_preset_can_use_is_refused_in_an_existing_empty_folder(tmp_path):
    with pytest.raises(InputError, match="no preset") as error:
        synth.generate(tmp_path, resolution=100)
    assert "multiples of 128" in str(error.value)
    for name in ("paper", "small", "tiny"):
        assert name in str(error.value)
    assert list(tmp_path.iterdir()) == []


def test_presets_for_a_resolution():
    assert synth.presets_for(256) == ["paper", "small", "tiny"]
    assert synth.presets_for(384) == ["paper", "small", "tiny"]
    assert synth.presets_for(100) == []
    assert synth.presets_for(64) == []


def test_refuses_a_non_empty_folder_that_is_not_a_dataset(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    for overwrite in (False, True):
        with pytest.raises(InputError, match="not a hafmat dataset"):
            synth.generate(tmp_path, subjects=1, views=1, overwrite=overwrite)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_refuses_a_dataset_without_overwrite_and_leaves_it_intact(dataset, tmp_path):
    target = tmp_path / "data"
    shutil.copytree(dataset, target)
    before = _hashes(target)
    with pytest.raises(InputError, match="--overwrite") as error:
        synth.generate(target, subjects=1, views=1, resolution=RESOLUTION, seed=3)
    assert str(target) in str(error.value) and "\n" not in str(error.value)
    assert _hashes(target) == before


def test_a_failed_run_leaves_the_old_dataset_whole(dataset, tmp_path, monkeypatch):
    target = tmp_path / "data"
    shutil.copytree(dataset, target)
    before = _hashes(target)

    def fail(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(writer, "write_maps", fail)
    with pytest.raises(OSError, match="No space"):
        synth.generate(target, subjects=1, views=1, resolution=RESOLUTION, seed=3, overwrite=True)
    assert _hashes(target) == before
    assert not (target / writer.STAGING).exists()


def test_a_failed_run_in_a_new_folder_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(render, "render_view", lambda *args: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        synth.generate(tmp_path / "new", subjects=1, views=1, resolution=RESOLUTION, seed=3)
    assert not (tmp_path / "new").exists()


@pytest.mark.slow
def test_overwrite_replaces_the_dataset(dataset, tmp_path):
    target = tmp_path / "data"
    shutil.copytree(dataset, target)
    (target / "notes.txt").write_text("kept")  # not the dataset's: left alone
    (target / writer.STAGING).mkdir()  # a crashed run's leftovers: cleared
    (target / writer.STAGING / "junk.png").write_bytes(b"x")
    synth.generate(target, subjects=1, views=1, resolution=RESOLUTION, seed=3, overwrite=True)
    fresh = synth.generate(tmp_path / "fresh", subjects=1, views=1, resolution=RESOLUTION, seed=3)
    assert _hashes(target) == {**_hashes(fresh), "notes.txt": _hashes(target)["notes.txt"]}
    assert (target / "notes.txt").read_text() == "kept"
    assert _meta(target)["splits"] == {"train": ["subject_0000"], "test": []}


@pytest.mark.parametrize(
    ("count", "fraction", "test_count"),
    [
        (1, 0.25, 0),
        (2, 0.25, 1),
        (2, 0.9, 1),
        (4, 0.25, 1),
        (4, 0.5, 2),
        (4, 0.75, 3),
        (8, 0.25, 2),
        (10, 0.01, 1),
        (10, 0.99, 9),
    ],
)
def test_split_subjects(count, fraction, test_count):
    names = [f"subject_{i:04d}" for i in range(count)]
    splits = synth.split_subjects(names, 0, fraction)
    assert len(splits["test"]) == test_count
    assert sorted(splits["train"] + splits["test"]) == names
    assert splits == synth.split_subjects(names, 0, fraction)  # the seed decides


@pytest.mark.slow
def test_test_fraction_is_honoured_and_the_split_reported(tmp_path, capsys):
    root = synth.generate(
        tmp_path / "d", subjects=4, views=1, resolution=RESOLUTION, seed=1, test_fraction=0.75
    )
    meta = _meta(root)
    assert (len(meta["splits"]["train"]), len(meta["splits"]["test"])) == (1, 3)
    assert meta["generator"]["test_fraction"] == 0.75
    for split, names in meta["splits"].items():
        assert sorted(p.name for p in (root / split).iterdir()) == names
    assert "split: 1 train subjects, 3 test subjects" in capsys.readouterr().err
    assert synth.describe_split(meta["splits"]) == "split: 1 train subjects, 3 test subjects"


def test_command_line_flags():
    parser = cli.build_parser("synth")
    args = parser.parse_args(["synth", "OUT", "--subjects", "5", "--views", "3"])
    assert (args.out, args.subjects, args.views, args.resolution) == ("OUT", 5, 3, 256)
    assert args.seed == 0 and args.preview is None
    assert args.test_fraction == synth.TEST_FRACTION and args.overwrite is False
    assert (args.preview_count, args.preview_split) == (4, "train")
    args = parser.parse_args(["synth", "OUT", "--test-fraction", "0.5", "--overwrite"])
    assert args.test_fraction == 0.5 and args.overwrite is True


@pytest.mark.slow
def test_command_line_overwrite_test_fraction_and_preview(dataset, tmp_path, capsys):
    target = tmp_path / "data"
    shutil.copytree(dataset, target)
    sheet = tmp_path / "sheet.png"
    argv = ["synth", str(target), "--subjects", "3", "--views", "1", "--resolution", "128",
            "--seed", "5", "--test-fraction", "0.67", "--overwrite",
            "--preview", str(sheet), "--preview-count", "2", "--preview-split", "test"]  # fmt: skip
    assert cli.main(argv) == 0
    meta = _meta(target)
    assert (len(meta["splits"]["train"]), len(meta["splits"]["test"])) == (1, 2)
    assert meta["generator"]["seed"] == 5  # the old dataset was replaced
    assert io.read_image(sheet).shape[0] > 2 * RESOLUTION  # two sample rows and a header
    capsys.readouterr()
    bad_count = ["synth", str(tmp_path / "x"), "--preview", "p.png", "--preview-count", "0"]
    assert cli.main(bad_count) == 2
    assert "--preview-count" in capsys.readouterr().err


def test_command_line_refuses_a_dataset_without_overwrite(dataset, tmp_path, capsys):
    target = tmp_path / "data"
    shutil.copytree(dataset, target)
    before = _hashes(target)
    assert cli.main(["synth", str(target), "--subjects", "1", "--resolution", "128"]) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and "Traceback" not in err
    assert _hashes(target) == before
    assert cli.main(["synth", str(tmp_path / "new"), "--resolution", "100"]) == 2
    assert "no preset" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()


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
    extent = np.abs(assets.vertices).max()  # float32 skin weights: errors scale with the body
    np.testing.assert_allclose(rest, assets.vertices, rtol=1e-6, atol=1e-6 * extent)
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
        rtol=1e-6,
    )


def test_background_looks_up_the_map_with_the_lights_yaw():
    """A bright spot in the map must appear where the sampled lights say it is."""
    env = np.full((128, 256, 3), 0.001, np.float32)
    env[62:66, 240:244] = 100.0  # a spot near phi = +160 deg on the horizon
    yaw = math.radians(40.0)  # a Python float, as the generator passes it
    # The generator's own jitted sampler (same shapes and types: compiled once per session).
    lights = relight.sample_envmap(jnp.asarray(env), envmaps.ENV_SAMPLES, jax.random.key(0), yaw)
    # The spot holds ~99% of the power, so nearly every importance-sampled light aims at it.
    brightest = np.asarray(lights.direction).mean(axis=0)
    brightest /= np.linalg.norm(brightest)
    phi = np.arctan2(brightest[0], brightest[2])
    assert np.cos(phi) < -0.5  # behind the body, so the -z pinhole sees it
    background = envmaps.background(env, 1.0, yaw, 64)
    row, column = np.unravel_index(np.argmax(background[..., 0]), (64, 64))
    positions = np.asarray(bsdf.pixel_positions(64, 64))[row, column]
    half = np.tan(np.radians(envmaps.BACKGROUND_FOV_DEG) / 2)
    ray = np.asarray([positions[0] * half, positions[1] * half, -1.0])
    ray /= np.linalg.norm(ray)
    assert ray @ brightest > 0.98


def test_densepose_parts_follow_the_body_sides():
    """DensePose's left/right are the person's: MakeHuman's +x (the .L bones) is the body's left."""
    index, uv = body_guidance.densepose_tables()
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
