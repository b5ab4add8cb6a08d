"""How hard the synthetic benchmark is: photo-dependent priors and cast shadows (issue 13).

These pin properties, not decimals: the priors are predictions from the photo (they change with
its lighting, and their albedo error follows its shading), the relit ground truth has cast shadows
that a shadowless render lacks, and the prior rows of Table 1 stay inside the calibration band.
"""

import json

import numpy as np
import pytest

import bsdf
from hafmat_jax import body, raster, relight
from hafmat_jax.schema import ENVMAP_NAMES, GUIDANCE_DIR, IMAGE, MAP_NAMES
from train import synth
from train.synth import envmaps, maps, render, shadows, view

SIZE = 128


@pytest.fixture(scope="module")
def relit_lights(synth_dataset):
    meta = json.loads((synth_dataset / "meta.json").read_text())
    return relight.lights_from_meta(synth_dataset, meta)


@pytest.fixture(scope="module")
def subject():
    chosen = synth.sample_subject(3, 0)
    return chosen, synth.build_subject(chosen)


def _view_under(monkeypatch, subject, relit_lights, hdri_index):
    """make_view of subject 0, view 0 with the photo lit by one chosen HDRI (nothing else moves)."""
    chosen = envmaps.photo_hdris()[hdri_index]
    monkeypatch.setattr(envmaps, "photo_hdris", lambda: (chosen,))
    files, _ = view.make_view(*subject, 3, 0, SIZE, relit_lights)
    monkeypatch.undo()
    return files


def _linear(srgb):
    return np.asarray(bsdf.srgb_to_linear(np.asarray(srgb, np.float32)), np.float64)


@pytest.mark.slow
def test_priors_change_when_only_the_photo_lighting_changes(monkeypatch, subject, relit_lights):
    first = _view_under(monkeypatch, subject, relit_lights, 0)
    second = _view_under(monkeypatch, subject, relit_lights, 1)
    mask = first["mask"][..., 0] > 0.5
    for name in MAP_NAMES:  # the same body, the same ground truth
        np.testing.assert_array_equal(first[name], second[name])
    assert np.abs(first[IMAGE] - second[IMAGE])[mask].mean() > 0.02
    for prefix in ("hm", "afhr"):
        # HM hallucinates little normal detail, so its normals move less than its albedo.
        for name, least in (("normal", 2e-4), ("diffuse", 2e-3)):
            key = f"{GUIDANCE_DIR}/{prefix}_{name}"
            assert np.abs(first[key] - second[key])[mask].mean() > least, key


@pytest.mark.slow
def test_the_diffuse_priors_error_follows_the_photos_shading(monkeypatch, subject, relit_lights):
    files = _view_under(monkeypatch, subject, relit_lights, 0)
    mask = files["mask"][..., 0] > 0.5
    truth = np.maximum(_linear(files["diffuse"]), 1e-3)
    shading = np.log(np.maximum(_linear(files[IMAGE]), 1e-4) / truth).mean(axis=-1)[mask]
    for prefix in ("hm", "afhr"):
        prior = np.maximum(_linear(files[f"{GUIDANCE_DIR}/{prefix}_diffuse"]), 1e-3)
        error = np.log(prior / truth).mean(axis=-1)[mask]
        assert np.corrcoef(error, shading)[0, 1] > 0.3, prefix


@pytest.mark.slow
def test_relit_point_is_darker_where_the_body_shadows_itself(subject, relit_lights):
    _, built = subject
    rng = np.random.default_rng([3, 1, 0, 0])
    camera = synth.frame_camera(built.posed, float(rng.uniform(-45, 45)), rng)
    assets = body.load_assets()
    normals = camera.directions(body.vertex_normals(built.posed, assets.triangles))
    fragments = raster.rasterize(camera.points(built.posed), assets.triangles, SIZE, SIZE)
    mask = fragments.triangle >= 0
    gt, _ = maps.material_maps(assets, built.fields, built.look, fragments, normals)
    gt = {name: render.quantise(value) for name, value in gt.items()}
    photo_lights = relit_lights["real_1"]  # any six same-sized sets will do
    environments = [photo_lights] + [relit_lights[name] for name in ENVMAP_NAMES]
    visibility = view.view_visibility(
        built, camera, fragments, mask, environments, relit_lights["point"]
    )
    background = np.zeros((SIZE, SIZE, 3))
    lit = render.render_view(gt, mask, photo_lights, relit_lights, background, visibility)
    bare = render.render_view(gt, mask, photo_lights, relit_lights, background)
    point = visibility[1]
    shadowed, shadowless = lit["relit_point"][mask], bare["relit_point"][mask]
    assert np.all(shadowed <= shadowless + 1e-6)
    np.testing.assert_array_equal(shadowed[point == 1.0], shadowless[point == 1.0])
    assert np.mean(point == 1.0) > 0.1  # much of the body sees all of the light
    occluded = point < 0.5
    assert occluded.mean() > 0.005  # and some of it is in the body's own shadow
    # Under half the light in linear radiance: under 0.75 of the value in sRGB.
    seen = shadowless[occluded].mean(-1) > 0
    assert np.all(shadowed[occluded].mean(-1)[seen] < 0.75 * shadowless[occluded].mean(-1)[seen])
    for name in ENVMAP_NAMES:  # environments: occlusion only ever darkens
        assert np.all(lit[f"relit_{name}"][mask] <= bare[f"relit_{name}"][mask] + 1e-6)


def test_visibility_of_a_lone_convex_body_is_one():
    """A convex mesh (an octahedron) casts no shadow on itself: every facing vertex sees all."""
    vertices = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    triangles = np.array(
        [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
    )
    directions = np.asarray(shadows.fibonacci_sphere(16), np.float64)
    visibility = shadows.vertex_visibility(vertices, vertices, triangles, directions)
    np.testing.assert_array_equal(visibility, 1.0)
    weights = shadows.direction_weights(directions[:3], directions)
    np.testing.assert_allclose(weights.sum(-1), 1.0, rtol=1e-12)
    assert np.all(weights.argmax(-1) == np.arange(3))


def test_a_blocker_between_a_vertex_and_the_light_shadows_it():
    """A small plate above a floor vertex hides it from straight above, not from the side."""
    plate = np.array([[-0.3, 1.0, -0.3], [0.3, 1.0, -0.3], [0.3, 1.0, 0.3], [-0.3, 1.0, 0.3]])
    floor = np.array([[0.0, 0.0, 0.0], [-1.5, 0.0, -1.5], [1.5, 0.0, -1.5], [0.0, 0.0, 1.5]])
    vertices = np.concatenate([plate, floor])
    triangles = np.array([[0, 1, 2], [0, 2, 3], [5, 6, 7]])
    normals = np.tile([0.0, 1.0, 0.0], (len(vertices), 1))
    up, side = np.array([0.0, 1.0, 0.0]), np.array([0.6, 0.8, 0.0])
    visibility = shadows.vertex_visibility(vertices, normals, triangles, np.stack([up, side]))
    assert visibility[4, 0] < 0.5  # the floor's centre, under the plate, seen from above
    assert visibility[4, 1] == 1.0  # and lit from the side
    assert np.all(visibility[:4] == 1.0)  # the plate itself is lit


@pytest.mark.slow
def test_prior_rows_stay_near_the_paper_and_the_priors_share_their_errors(tmp_path):
    """On a small fixed-seed split (24 subjects, one view each, 128²): the prior rows of Table 1
    near the paper's, the two priors' errors correlated, and neither the 50/50 average nor the
    best fixed blend (fitted on the train split) far above the better prior.

    A subject's shared error moves a split's mean PSNR by up to 2 dB at 12-16 test subjects, so the
    bounds here are wider than the calibration targets (1.5 dB band, 1 dB gain), which
    docs/data.md measures on 64 test subjects (tools/benchmark_difficulty.py)."""
    from hafmat_jax.metrics import masked_psnr
    from train.experiments import evaluate, table1
    from train.training import blend

    root = synth.generate(
        tmp_path / "d",
        subjects=24,
        views=1,
        resolution=128,
        seed=0,
        test_fraction=0.5,
        progress=False,
    )
    rows = table1.evaluate_priors(root, "test", progress=False, with_blend=True)
    for prior, paper in evaluate.PAPER_PRIOR_ROWS.items():
        for column, value in paper.items():
            if column in evaluate.MATERIAL_COLUMNS:
                assert abs(rows[prior][column] - value) <= 3.0, (prior, column)
    components = [f"{p}_{n}" for p in ("hm", "afhr") for n in MAP_NAMES if n != "sss"]
    views = blend.load_views(root, "test", components)
    columns = {name: column for column, name in evaluate.MATERIAL_COLUMNS.items()}
    for name in ("normal", "diffuse", "roughness", "specular"):
        column = columns[name]
        better = max(rows["HM"][column], rows["AFHR"][column])
        assert rows[table1.BLEND_ROW][column] - better <= 1.5, column
        average = np.mean(
            [
                masked_psnr(
                    v[name],
                    blend.blend_maps(
                        name,
                        (0.5, 0.5),
                        (v[f"hm_{name}"], v[f"afhr_{name}"]),
                        v["mask"][..., 0] > 0.5,
                    ),
                    v["mask"],
                )
                for v in views
            ]
        )
        assert average - better <= 1.5, column
        if name in ("normal", "roughness"):
            # The shared part: across views, the two priors' mean errors go the same way (v2
            # drew them independently). Measured on 128 views: normal 0.70, roughness 0.51; the
            # view means of diffuse and specular are dominated by each prior's own global gain.
            errors = [
                [
                    float(np.mean((v[f"{p}_{name}"] - v[name])[v["mask"][..., 0] > 0.5]))
                    for v in views
                ]
                for p in ("hm", "afhr")
            ]
            assert np.corrcoef(*errors)[0, 1] > 0.3, name


def test_the_reader_says_when_a_dataset_predates_the_calibrated_generator(
    synth_dataset, tmp_path, capsys
):
    from train import data
    from train.console import Console

    meta = json.loads((synth_dataset / "meta.json").read_text())
    assert meta["generator"]["version"] == str(data.CALIBRATED_GENERATOR)
    assert data.generator_note(meta) is None
    old = {**meta, "generator": {**meta["generator"], "version": "1"}}
    assert "version 1" in data.generator_note(old)
    assert data.generator_note({"format": meta["format"]}) is None  # not written by hafmat synth
    root = tmp_path / "old"
    (root / "envmaps").mkdir(parents=True)
    for name in (synth_dataset / "envmaps").iterdir():
        (root / "envmaps" / name.name).write_bytes(name.read_bytes())
    (root / "meta.json").write_text(json.dumps(old))
    console = Console()
    data.read_meta(root, console)
    data.read_meta(root, console)
    notes = [line for line in capsys.readouterr().err.splitlines() if "generator version 1" in line]
    assert len(notes) == 1  # said once per console, and the dataset still loads
