"""Light estimation (hafmat_jax.lighting), test-time refinement (hafmat_jax.refine) and the
Fibonacci directions they and the training rig share (bsdf.lights).

References are independent of the fit: the known light that made a synthetic photo, the SH
irradiance of Ramamoorthi & Hanrahan (bsdf.sh9_irradiance), scipy's NNLS, a photo rendered by
importance sampling a real vendored HDRI (bsdf.envmap_lights), a different light model, and the
closed form of docs/conventions.md#lights for the directions.
"""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT
from scipy.optimize import nnls

import bsdf
from bsdf import lights
from hafmat_jax import io, lighting
from hafmat_jax.errors import InputError
from hafmat_jax.refine import apply_corrections, refine, zero_corrections

HDRI = ROOT / "assets" / "hdri" / "blender" / "courtyard.exr"


def sphere(size, dtype=jnp.float32):
    """A sphere of camera-facing normals with a varied albedo: (Materials [H, W, C], mask)."""
    positions = np.asarray(bsdf.pixel_positions(size, size), np.float64)
    x, y = positions[..., 0] * 1.1, positions[..., 1] * 1.1
    radius2 = x * x + y * y
    mask = (radius2 < 1.0)[..., None].astype(np.float64)
    normal = np.stack([x, y, np.sqrt(np.clip(1.0 - radius2, 0.0, 1.0))], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    albedo = np.stack([0.5 + 0.3 * x, 0.4 + 0.2 * y, 0.3 + 0.2 * x * y], axis=-1)
    ones = np.ones_like(x)[..., None]
    materials = bsdf.Materials(
        normal=normal,
        diffuse=np.clip(albedo, 0.05, 0.95),
        roughness=0.5 + 0.2 * x[..., None],
        specular=0.04 * ones,
        sss=0.3 * ones,
    )
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), materials), jnp.asarray(
        mask, dtype
    )


def known_sh_light():
    rng = np.random.default_rng(0)
    coeffs = np.zeros((9, 3))
    coeffs[0] = [2.4, 2.0, 1.8]
    coeffs[1:] = rng.normal(0.0, 0.5, (8, 3))
    return coeffs


@pytest.fixture(scope="module")
def hdri_case():
    """A float32 photo of the sphere under the courtyard HDRI, and its "sh9" estimate."""
    materials, mask = sphere(24)
    env = jnp.asarray(io.read_exr(HDRI), jnp.float32)
    lights = bsdf.envmap_lights(env, 2048, jax.random.key(0))
    linear = bsdf.render(materials, lights)
    # Exposure so the brightest pixels sit near 0.6 linear: no clipping in the photo.
    exposure = 0.6 / float(np.percentile(np.asarray(linear)[np.asarray(mask)[..., 0] > 0.5], 95))
    photo = bsdf.linear_to_srgb(linear * exposure) * mask
    estimate = lighting.estimate(materials, photo, mask, num_samples=128)
    return materials, photo, mask, estimate


@pytest.mark.slow
def test_sh9_fit_recovers_known_coefficients(x64):
    materials, mask = sphere(16, jnp.float64)
    coeffs = known_sh_light()
    linear = lighting.render_sh9(materials, coeffs, num_samples=64)
    assert 0.0 <= float(jnp.min(linear)) and float(jnp.max(linear)) < 1.0  # nothing clipped
    photo = bsdf.linear_to_srgb(linear) * mask
    batched = jax.tree_util.tree_map(lambda a: a[None], materials)  # [1, H, W, C] is accepted
    estimate = lighting.estimate(batched, photo[None], mask, num_samples=64)
    assert bool(estimate.success), estimate.message
    error = np.abs(np.asarray(estimate.light) - coeffs).max() / np.abs(coeffs).max()
    assert error < 1e-3
    assert float(estimate.psnr) > 60.0
    np.testing.assert_allclose(
        estimate.albedo_mean,
        np.asarray(materials.diffuse)[np.asarray(mask)[..., 0] > 0.5].mean(axis=0),
        rtol=1e-12,
    )


@pytest.mark.slow
def test_sh9_quadrature_matches_sh_irradiance(x64):
    # A Lambertian BRDF reflects albedo/pi * E(n); E from Ramamoorthi & Hanrahan's closed form.
    materials, mask = sphere(8, jnp.float64)
    coeffs = known_sh_light()

    def lambertian(m, wi, wo):
        return m.diffuse / math.pi

    rendered = lighting.render_sh9(materials, coeffs, num_samples=4096, brdf=lambertian)
    expected = materials.diffuse / math.pi * bsdf.sh9_irradiance(coeffs, materials.normal)
    inside = np.asarray(mask)[..., 0] > 0.5
    np.testing.assert_allclose(
        np.asarray(rendered)[inside], np.asarray(expected)[inside], rtol=0, atol=2e-3
    )


@pytest.mark.slow
def test_hdri_rerender_psnr_above_35db(hdri_case):
    _, _, _, estimate = hdri_case
    assert bool(estimate.success), estimate.message
    assert float(estimate.psnr) > 35.0
    assert estimate.render.shape == (24, 24, 3)


@pytest.mark.slow
def test_refine_does_not_lower_psnr(hdri_case):
    materials, photo, mask, estimate = hdri_case
    # Perturb the albedo so there is something to correct.
    darker = materials._replace(diffuse=materials.diffuse * 0.8)
    refinement = refine(darker, photo, mask, estimate, steps=4)
    assert bool(refinement.success), refinement.message
    assert float(refinement.psnr_after) >= float(refinement.psnr_before)
    assert float(refinement.psnr_after) > float(refinement.psnr_before) + 1.0
    # The albedo gain moved toward 1/0.8: its constant term is positive.
    assert np.all(np.asarray(refinement.corrections["albedo"][0]) > 0.0)


@pytest.mark.slow
def test_refine_keeps_the_maps_form(hdri_case):
    materials, photo, mask, estimate = hdri_case
    maps = {
        "normal": (np.asarray(materials.normal) + 1.0) / 2.0,
        "diffuse": np.asarray(bsdf.linear_to_srgb(materials.diffuse)),
        "roughness": np.asarray(materials.roughness),
        "specular": np.asarray(materials.specular),
        "sss": np.asarray(materials.sss),
    }
    refinement = refine(maps, photo, mask, estimate, steps=4, prior_weight=1e6)
    assert set(refinement.refined) == set(maps)
    np.testing.assert_array_equal(refinement.refined["normal"], maps["normal"])  # not corrected
    # A huge prior keeps the maps where they were.
    np.testing.assert_allclose(refinement.refined["diffuse"], maps["diffuse"], atol=1e-3)
    assert float(refinement.psnr_after) >= float(refinement.psnr_before)


@pytest.mark.slow
def test_dirs_objective_matches_nnls(x64):
    materials, mask = sphere(16, jnp.float64)
    photo = bsdf.linear_to_srgb(lighting.render_sh9(materials, known_sh_light(), 64)) * mask
    estimate = lighting.estimate(materials, photo, mask, model="dirs", num_dirs=8)
    light = np.asarray(estimate.light)
    assert light.shape == (8, 3) and np.all(light >= 0.0)
    np.testing.assert_array_equal(estimate.directions, lights.fibonacci_sphere(8))
    # The same weighted least squares, solved by scipy's active-set NNLS.
    weights = np.sqrt(np.asarray(lighting._fit_weights(photo, mask)))
    renders = np.asarray(lighting.dirs_renders(materials, estimate.directions)) * weights
    target = np.asarray(bsdf.srgb_to_linear(photo)) * weights
    ours, best = 0.0, 0.0
    for c in range(3):
        matrix = renders[..., c].reshape(8, -1).T
        solution, _ = nnls(matrix, target[..., c].ravel())
        best += np.sum((matrix @ solution - target[..., c].ravel()) ** 2)
        ours += np.sum((matrix @ light[:, c] - target[..., c].ravel()) ** 2)
    assert ours <= best * 1.05 + 1e-12


@pytest.mark.slow
def test_envmap_and_json_exports(x64):
    materials, mask = sphere(16, jnp.float64)
    coeffs = known_sh_light()
    coeffs[1:] *= 0.3  # a positive radiance everywhere, so the map's clamp changes nothing
    photo = bsdf.linear_to_srgb(lighting.render_sh9(materials, coeffs, 64)) * mask
    estimate = lighting.estimate(materials, photo, mask, num_samples=64)
    env = lighting.light_to_envmap(estimate, height=64)
    assert env.shape == (64, 128, 3) and env.dtype == np.float32 and env.min() > 0.0
    # Projecting the map back onto SH-9 gives the coefficients (an independent round trip).
    np.testing.assert_allclose(bsdf.sh9_project(env.astype(np.float64)), coeffs, atol=2e-3)
    entry = json.loads(json.dumps(lighting.light_to_json(estimate)))
    np.testing.assert_allclose(entry["sh9_coefficients"], estimate.light)
    assert entry["model"] == "sh9" and entry["success"] is True

    dirs = lighting.estimate(materials, photo, mask, model="dirs", num_dirs=8)
    env = lighting.light_to_envmap(dirs, height=32)
    solid_angles = np.asarray(bsdf.envmap_solid_angles(32, 64))
    # Each light spread over its cell keeps its irradiance: the map's total is the lights' sum.
    np.testing.assert_allclose(
        np.einsum("hwc,hw->c", env, solid_angles), np.asarray(dirs.light).sum(axis=0), rtol=1e-5
    )
    entry = json.loads(json.dumps(lighting.light_to_json(dirs)))
    assert np.asarray(entry["directions"]).shape == (8, 3)
    assert entry["success"] == bool(dirs.success)


@pytest.mark.slow
def test_gradients_through_estimate_are_finite(x64):
    materials, mask = sphere(16, jnp.float64)
    photo = bsdf.linear_to_srgb(lighting.render_sh9(materials, known_sh_light(), 64)) * mask

    def light_energy(photo, diffuse):
        fitted = lighting.estimate(materials._replace(diffuse=diffuse), photo, mask, num_samples=64)
        return jnp.sum(fitted.light**2) + fitted.psnr

    photo_grad, diffuse_grad = jax.grad(light_energy, argnums=(0, 1))(photo, materials.diffuse)
    assert np.all(np.isfinite(photo_grad)) and np.abs(photo_grad).max() > 0.0
    assert np.all(np.isfinite(diffuse_grad)) and np.abs(diffuse_grad).max() > 0.0


def test_bad_inputs_raise_input_error():
    materials, mask = sphere(8)
    photo = jnp.full((8, 8, 3), 0.5)
    with pytest.raises(InputError, match="black inside the mask"):
        lighting.estimate(materials, jnp.zeros((8, 8, 3)), mask)
    with pytest.raises(InputError, match="mask is empty"):
        lighting.estimate(materials, photo, jnp.zeros((8, 8, 1)))
    with pytest.raises(InputError, match="model"):
        lighting.estimate(materials, photo, mask, model="sh4")
    with pytest.raises(InputError, match="photo must have shape"):
        lighting.estimate(materials, photo[..., :2], mask)
    with pytest.raises(InputError, match="photo is"):
        lighting.estimate(materials, jnp.full((4, 4, 3), 0.5), mask)
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        lighting.estimate(materials, photo * 3.0, mask)
    with pytest.raises(InputError, match="num_dirs"):
        lighting.estimate(materials, photo, mask, model="dirs", num_dirs=0)


def test_zero_corrections_change_nothing():
    materials, _ = sphere(8)
    same = apply_corrections(materials, zero_corrections())
    np.testing.assert_array_equal(same.diffuse, materials.diffuse)
    np.testing.assert_array_equal(same.normal, materials.normal)
    for name in ("roughness", "specular", "sss"):  # through logit and sigmoid
        np.testing.assert_allclose(getattr(same, name), getattr(materials, name), rtol=1e-5)


# --------------------------------------------------------------------------------------------
# The Fibonacci directions (bsdf.lights), against the closed form of docs/conventions.md#lights


def _closed_form(num, hemisphere):
    """docs/conventions.md#lights term by term in scalar math: z_k, phi_k, u_k (s = 1 hemisphere, 2
    sphere)."""
    rows = []
    for k in range(num):
        z = 1.0 - (1.0 if hemisphere else 2.0) * (k + 0.5) / num
        phi = k * math.pi * (3.0 - math.sqrt(5.0))
        ring = math.sqrt(1.0 - z * z)
        rows.append((ring * math.cos(phi), ring * math.sin(phi), z))
    return np.array(rows)


@pytest.mark.parametrize("num, hemisphere", [(1, True), (37, True), (5, False), (256, False)])
def test_fibonacci_directions_match_the_closed_form(num, hemisphere):
    directions = lights.fibonacci_directions(num, hemisphere=hemisphere)
    assert directions.shape == (num, 3) and directions.dtype == np.float64
    np.testing.assert_allclose(directions, _closed_form(num, hemisphere), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0, rtol=1e-14)
    # equal steps in z: every direction covers the same solid angle (Archimedes)
    np.testing.assert_allclose(np.diff(directions[:, 2]), -(1 if hemisphere else 2) / num)
    if hemisphere:
        assert np.all(directions[:, 2] > 0.0)


def test_rig_and_fit_directions_come_from_the_one_generator():
    rig = lights.fibonacci_hemisphere(37)
    np.testing.assert_array_equal(rig, lights.fibonacci_directions(37, hemisphere=True))
    position = np.asarray(bsdf.hemisphere_rig(37, radius=3.0).position)
    np.testing.assert_allclose(position, 3.0 * _closed_form(37, True), rtol=1e-6, atol=1e-7)
    # the fits' sphere: the same spiral with its pole on +y (the axes cycled)
    sphere_directions = lights.fibonacci_sphere(256)
    spiral = lights.fibonacci_directions(256)
    np.testing.assert_array_equal(sphere_directions, spiral[:, [1, 2, 0]])
    k = np.arange(256)
    np.testing.assert_allclose(sphere_directions[:, 1], 1.0 - 2.0 * (k + 0.5) / 256, rtol=1e-14)
    assert np.linalg.norm(sphere_directions.mean(axis=0)) < 1e-2  # near-uniform over the sphere
    for bad in (0, -3, 2.0, True):
        with pytest.raises(ValueError, match="num"):
            lights.fibonacci_directions(bad)
