"""Tests of hafmat_jax.body_fit: the JAX body against the generator's numpy body, float64
gradients of the differentiable pieces (finite at the edges), the fit on synthetic views of known
truth (mask IoU, P-Nor error, one compile for every photo), the guidance maps' conventions and the
one-line input errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from hafmat_jax import body, body_fit, io
from hafmat_jax.errors import InputError
from hafmat_jax.person import Person, find_person
from hafmat_jax.predict import find_guidance_file
from hafmat_jax.schema import decode_normal

# Two fixed views of the session dataset (128², seed 3) and what the fit must reach on them
# (measured 2026-12-18 on a 2-core Xeon: fitted-silhouette IoU 0.925 / 0.919, P-Nor error vs the
# generator's 20.9° / 26.0°, keypoints' median distance 0.7 / 1.2 px; the margins allow for another
# CPU's float32 rounding; docs/predict.md "Guidance from a photo" has the 256² numbers).
VIEWS = ("test/subject_0000/view_00", "train/subject_0002/view_01")
MIN_FIT_IOU = 0.88
MAX_PNOR_DEG = 31.0
MAX_KEYPOINT_PX = 2.5


def _random_pose(rng, scale=0.4):
    """Solver unknowns with a random pose, shape and camera (float64)."""
    params = jax.tree.map(lambda x: np.asarray(x, np.float64), body_fit._zero_params())
    return {k: v + rng.normal(0, scale, v.shape) for k, v in params.items()}


def test_skinning_matches_the_generators_numpy_body(x64):
    """pose_points (12 collapsed groups) equals body.skin over all 163 bones, on every vertex."""
    assets = body.load_assets()
    rng = np.random.default_rng(0)
    shape = body.Shape(gender=0.3, age=body_fit.FIT_AGE, muscle=0.7, weight=0.2)
    shaped = body.shaped_vertices(assets, shape)
    heads, _ = body.joint_positions(assets, shaped)
    rotations = {
        n: body.axis_angle(rng.normal(size=3), rng.uniform(0.2, 1.2)) for n in body_fit.POSED_BONES
    }
    expected = body.skin(assets, shaped, body.bone_transforms(assets, heads, rotations))
    joints = heads[[assets.bone_index(n) for n in body_fit.POSED_BONES]]
    posed = body_fit.pose_points(
        jnp.asarray(shaped),
        jnp.asarray(joints),
        jnp.asarray(body_fit.vertex_groups()),
        jnp.asarray(np.stack([rotations[n] for n in body_fit.POSED_BONES])),
    )
    np.testing.assert_allclose(np.asarray(posed), expected, atol=1e-9)


def test_node_blend_is_makehuman_shape():
    """Blending the bodies shaped at the slider nodes is MakeHuman's macro blend exactly."""
    assets = body.load_assets()
    tables = body_fit._tables()
    chosen = body_fit.silhouette_vertices()
    for sliders in ((0.2, 0.35, 0.8), (0.9, 0.5, 0.1), (0.05, 0.95, 0.5)):
        expected = body.shaped_vertices(
            assets, body.Shape(age=body_fit.FIT_AGE, **dict(zip(body_fit.SLIDERS, sliders)))
        )[chosen]
        weights = np.asarray(body_fit.node_weights(jnp.asarray(sliders, jnp.float32)))
        blended = np.einsum("n,npc->pc", weights, tables.node_points[:, : len(chosen)])
        np.testing.assert_allclose(blended, expected, atol=2e-5)


def test_rotation_is_rodrigues_and_smooth_at_zero(x64):
    w = np.asarray([0.3, -1.1, 0.5])
    np.testing.assert_allclose(
        np.asarray(body_fit.rotation(jnp.asarray(w))),
        body.axis_angle(w, np.linalg.norm(w)),
        atol=1e-12,
    )
    rotation = jax.jit(body_fit.rotation)  # one compile per derivative, not one per op
    for point in (w, np.zeros(3), np.asarray([1e-5, 0.0, -2e-5]), np.asarray([0.0, 3.1, 0.0])):
        check_grads(rotation, (jnp.asarray(point),), order=2, modes=("fwd", "rev"))
    # At 0 the derivative is the cross-product generator: d R / d w_x is [[0,0,0],[0,0,-1],[0,1,0]].
    jac = np.asarray(jax.jacfwd(body_fit.rotation)(jnp.zeros(3)))
    np.testing.assert_allclose(jac[..., 0], [[0, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_skinning_gradients(x64):
    tables = body_fit._tables()
    rng = np.random.default_rng(1)
    points = jnp.asarray(tables.node_points[0, :40], jnp.float64)
    joints = jnp.asarray(tables.node_joints[0, : len(body_fit.POSED_BONES)], jnp.float64)
    weights = jnp.asarray(tables.group_weights[:40], jnp.float64)
    rotations = body_fit.rotation(jnp.asarray(rng.normal(0, 0.5, (11, 3))))

    @jax.jit  # one compile per derivative, not one per op
    def posed(points, joints, rotations):
        return body_fit.pose_points(points, joints, weights, rotations)

    check_grads(posed, (points, joints, rotations), order=1, modes=("fwd", "rev"))


def _person_from_view(folder):
    """A Person from a dataset view without mediapipe: the true mask, keypoints where the
    anchors land on the true body are unknown, so synthetic ones near the frame's centre."""
    mask = io.read_image(folder / "mask.png")[..., 0]
    rng = np.random.default_rng(2)
    size = mask.shape[0]
    keypoints = (0.5 + rng.normal(0, 0.15, (33, 2))) * size
    world = rng.normal(0, 0.3, (33, 3))
    return Person(
        mask,
        keypoints.astype(np.float32),
        np.full(33, 0.9, np.float32),
        world.astype(np.float32),
        1,
    )


def _residual_args(person, size, smooth=True):
    data = body_fit._photo_data(person, size, size)
    if smooth:
        # A linear distance field: bilinear lookups of it have no kinks at grid lines, so
        # finite differences see the same derivative as autodiff.
        rows, columns = np.mgrid[: data["distance"].shape[0], : data["distance"].shape[1]]
        data["distance"] = (0.3 * rows + 0.2 * columns).astype(np.float32)
        data["mask_weight"] = np.zeros_like(data["mask_weight"])  # coverage: checked below
    data = dict(data, scale=np.float32(14.0), offset=np.asarray([128.0, 120.0], np.float32))
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), data)


def test_residual_gradients(x64, synth_dataset):
    person = _person_from_view(synth_dataset / VIEWS[0])
    data = _residual_args(person, 128)
    stage = jnp.asarray(body_fit.STAGES[1], jnp.float64)
    params = jax.tree.map(jnp.asarray, _random_pose(np.random.default_rng(3), 0.3))
    # Hinges inside their range (their limits are kinks).
    params["elbow"] = jnp.asarray([0.4, 1.0])
    params["knee"] = jnp.asarray([0.3, 0.8])

    @jax.jit  # one compile per derivative, not one per op
    def f(params):
        return body_fit.residuals(params, (data, stage))

    check_grads(f, (params,), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)


def test_residual_jacobian_is_finite_at_the_edges(x64, synth_dataset):
    """Rest pose (every rotation at 0), sliders at their caps, residuals exactly 0, keypoints
    all dropped, the coverage term on: no NaN or inf in the Jacobian."""
    person = _person_from_view(synth_dataset / VIEWS[0])
    stage = jnp.asarray(body_fit.STAGES[1], jnp.float64)
    data = _residual_args(person, 128, smooth=False)
    zero = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), body_fit._zero_params())
    # Keypoints exactly where the rest body puts them: their residuals are exactly 0.
    on_body = body_fit._summary(zero, data)["grid"][body_fit.SILHOUETTE_POINTS :]
    capped = dict(zero, shape=jnp.asarray([40.0, -40.0, 40.0]))
    hidden = dict(data, keypoint_weight=jnp.zeros(33), direction_weight=jnp.zeros(14))
    jacobian = jax.jit(jax.jacfwd(body_fit.residuals))  # one compile for the three cases
    for params, args in ((zero, dict(data, keypoints=on_body)), (capped, data), (zero, hidden)):
        jac = jacobian(params, (args, stage))
        for name, block in jac.items():
            assert np.all(np.isfinite(np.asarray(block))), name


@pytest.fixture(scope="module")
def fitted(synth_dataset):
    """The two fixed views fitted: [(folder, person, fit)]."""
    out = []
    for name in VIEWS:
        folder = synth_dataset / name
        photo = io.read_image(folder / "image.png", channels=3)
        person = find_person(photo, name=name)
        out.append((folder, person, body_fit.fit_body(photo, person)))
    return out


def _pnor_error(a, b, inside):
    x, y = np.asarray(decode_normal(a))[inside], np.asarray(decode_normal(b))[inside]
    return float(np.degrees(np.arccos(np.clip(np.sum(x * y, -1), -1, 1))).mean())


@pytest.mark.slow
def test_fit_matches_synthetic_views(fitted):
    """Fitted silhouette against the true mask, fitted P-Nor against the generator's."""
    for folder, _, fit in fitted:
        assert fit.success
        maps = body_fit.guidance_maps(fit)
        mask = io.read_image(folder / "mask.png")[..., 0] > 0.5
        silhouette = maps["mask"][..., 0] > 0.5
        iou = (mask & silhouette).sum() / (mask | silhouette).sum()
        pnor = io.read_image(folder / "guidance" / "pnor.png", channels=3)
        both = mask & silhouette & np.any(pnor > 0, axis=-1)  # the generator's P-Nor is 0 off it
        error = _pnor_error(maps["pnor"], pnor, both)
        assert iou > MIN_FIT_IOU, (folder.name, iou)
        assert error < MAX_PNOR_DEG, (folder.name, error)
        assert np.nanmedian(fit.keypoint_error_px) < MAX_KEYPOINT_PX


@pytest.mark.slow
def test_one_compile_for_every_photo(fitted):
    """A photo with other keypoints hidden, out of frame, or of another size reuses the program."""
    folder, person, _ = fitted[0]
    photo = io.read_image(folder / "image.png", channels=3)
    visibility = person.visibility.copy()
    visibility[25:] = 0.0  # knees down hidden
    keypoints = person.keypoints.copy()
    keypoints[15] = (-20.0, 40.0)  # a wrist outside the frame
    wide = np.pad(photo, ((0, 0), (0, 64), (0, 0)))  # 128 x 192
    wide_person = person._replace(mask=np.pad(person.mask, ((0, 0), (0, 64))))
    before = body_fit.solve_stage._cache_size()
    fit = body_fit.fit_body(photo, person._replace(visibility=visibility, keypoints=keypoints))
    wide_fit = body_fit.fit_body(wide, wide_person)
    assert body_fit.solve_stage._cache_size() == before == 1
    assert np.isnan(fit.keypoint_error_px[[15, 25, 26, 27, 28]]).all()
    # The padded photo gives the same body at the same pixels.
    a = body_fit.guidance_maps(fitted[0][2])["mask"][..., 0]
    b = body_fit.guidance_maps(wide_fit)["mask"][:, :128, 0]
    assert (a * b).sum() / np.maximum(a, b).sum() > 0.9


@pytest.mark.slow
def test_guidance_maps_have_the_datasets_conventions(fitted, tmp_path):
    _, _, fit = fitted[0]
    maps = body_fit.guidance_maps(fit)
    inside = maps["mask"][..., 0] > 0.5
    assert maps["pnor"].shape == maps["densepose"].shape == (128, 128, 3)
    assert (maps["pnor"][~inside] == 0).all() and (maps["densepose"][~inside] == 0).all()
    normals = np.asarray(decode_normal(maps["pnor"][inside]))
    np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1, atol=1e-3)
    assert (normals[:, 2] > -0.2).mean() > 0.99  # camera space: the visible side faces +z
    index = maps["densepose"][..., 0] * 24
    np.testing.assert_allclose(index, np.rint(index), atol=1e-9)
    assert set(np.unique(np.rint(index[inside]))) <= set(range(1, 25))
    assert body_fit.guidance_maps(fit, 64)["pnor"].shape == (64, 64, 3)
    assert body_fit.guidance_maps(fit, (96, 48))["densepose"].shape == (96, 48, 3)
    written = body_fit.write_guidance(maps, tmp_path)
    assert [find_guidance_file(tmp_path, n) for n in ("pnor", "densepose")] == written
    np.testing.assert_allclose(io.read_image(written[0]), maps["pnor"], atol=0.5 / 255 + 1e-6)


def test_bad_input_is_one_line(synth_dataset):
    person = _person_from_view(synth_dataset / VIEWS[0])
    photo = np.zeros((128, 128, 3), np.float32)
    with pytest.raises(InputError, match=r"^person.mask: expected the photo's size 64 x 128"):
        body_fit.fit_body(photo[:64], person)
    with pytest.raises(InputError, match=r"^person.keypoints: expected finite \[33, 2\]"):
        body_fit.fit_body(photo, person._replace(keypoints=np.zeros((17, 2))))
    with pytest.raises(InputError, match=r"^person.mask: empty"):
        body_fit.fit_body(photo, person._replace(mask=np.zeros((128, 128))))
    with pytest.raises(InputError, match=r"^steps: expected a positive integer, got 0"):
        body_fit.fit_body(photo, person, steps=0)
    with pytest.raises(InputError, match=r"^image: expected an"):
        body_fit.fit_body(np.zeros(5), person)
    fit = body_fit.BodyFit(
        128, 128, np.full(3, 0.5), {}, np.eye(3), 10.0, np.zeros(2), np.zeros(33), (1, 1), True
    )
    with pytest.raises(InputError, match=r"^size: expected None, a positive int or"):
        body_fit.guidance_maps(fit, (0, 5))
