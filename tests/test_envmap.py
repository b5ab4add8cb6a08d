"""bsdf.envmap: equirect geometry, importance-sampled lights and SH-9 irradiance.

References are independent of the code under test: closed forms (sums of sines, the clamped-cosine
Legendre gains by quadrature), brute-force sums over every pixel of a map, a Gauss-Legendre
quadrature of docs/conventions.md#the-bsdf re-implemented in numpy, and finite differences
(check_grads).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT
from jax.test_util import check_grads

import bsdf
from bsdf import envmap
from hafmat_jax import io

HDRI = ROOT / "assets" / "hdri"
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])

# One compiled program per shape: the tests share map sizes and light counts to keep compiles few.
_lights = jax.jit(bsdf.envmap_lights, static_argnums=1, static_argnames="detach_pdf")
_render = jax.jit(bsdf.render, static_argnames=("brdf", "chunk"))
_sh9_project = jax.jit(bsdf.sh9_project)
_sh9_irradiance = jax.jit(bsdf.sh9_irradiance)


def _downsample(env, rows):
    """Area-average an [H, 2H, 3] map to [rows, 2 rows, 3] (H a multiple of rows)."""
    factor = env.shape[0] // rows
    return env.reshape(rows, factor, 2 * rows, factor, 3).mean(axis=(1, 3))


def _hdri(name, rows):
    return _downsample(io.read_exr(HDRI / name).astype(np.float64), rows)


def _fibonacci_sphere(num):
    k = np.arange(num) + 0.5
    z = 1.0 - 2.0 * k / num
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    ring = np.sqrt(1.0 - z * z)
    return np.stack([ring * np.cos(phi), ring * np.sin(phi), z], axis=-1)


def _sphere_of_normals(size):
    """Normals of a sphere seen head-on: n = (x, y, sqrt(1 - x^2 - y^2)) on the unit disc."""
    x = 2.0 * (np.arange(size) + 0.5) / size - 1.0
    x, y = np.meshgrid(x, -x)
    inside = x * x + y * y < 0.95
    z = np.sqrt(np.clip(1.0 - x * x - y * y, 0.0, None))
    normal = np.where(inside[..., None], np.stack([x, y, z], axis=-1), [0.0, 0.0, 1.0])
    return normal, inside


def _materials(normal, diffuse, roughness, specular, sss):
    shape = normal.shape[:-1]

    def channel(value, count):
        return jnp.broadcast_to(jnp.asarray(value, dtype=float), (*shape, count))

    return bsdf.Materials(
        normal=jnp.asarray(normal, dtype=float),
        diffuse=channel(diffuse, 3),
        roughness=channel(roughness, 1),
        specular=channel(specular, 1),
        sss=channel(sss, 1),
    )


def _brute_force_lights(env):
    """Every pixel as a directional light along its centre, carrying L * solid angle."""
    height, width, _ = env.shape
    direction = np.asarray(bsdf.envmap_directions(height, width)).reshape(-1, 3)
    solid_angle = np.asarray(bsdf.envmap_solid_angles(height, width)).reshape(-1, 1)
    return bsdf.DirectionalLights(
        jnp.asarray(direction), jnp.asarray(env.reshape(-1, 3) * solid_angle)
    )


def _pixel_of(direction, height, width):
    """(row, column) of the equirect pixel a direction falls in (docs/conventions.md, inverted)."""
    theta = np.arccos(np.clip(direction[..., 1], -1.0, 1.0))
    phi = np.arctan2(direction[..., 0], direction[..., 2])
    row = np.floor(theta * height / math.pi).astype(int)
    column = np.floor((phi + math.pi) * width / (2.0 * math.pi)).astype(int) % width
    return row, column


# --------------------------------------------------------------------------------------------------
# Geometry


def test_solid_angles_sum_to_four_pi(x64):
    for height in (8, 64, 256):
        total = float(jnp.sum(bsdf.envmap_solid_angles(height, 2 * height)))
        # sum_v sin(pi (v + 0.5)/H) = 1 / sin(pi / 2H) exactly, so the docs/conventions.md midpoint
        # formula sums to 2 pi^2 / (H sin(pi / 2H)) = 4 pi (1 + pi^2 / (24 H^2) + ...).
        closed_form = 2.0 * math.pi**2 / (height * math.sin(math.pi / (2 * height)))
        assert total == pytest.approx(closed_form, rel=1e-13)
        assert abs(total / (4.0 * math.pi) - 1.0) <= 1.01 * math.pi**2 / (24 * height**2)
    assert total == pytest.approx(4.0 * math.pi, rel=1e-5)  # H = 256


def test_directions_are_unit_and_follow_the_convention(x64):
    height, width = 6, 12
    directions = np.asarray(bsdf.envmap_directions(height, width))
    assert directions.shape == (height, width, 3)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0, atol=1e-14)
    for row, column in [(0, 0), (2, 7), (5, 11), (3, 3)]:
        theta = math.pi * (row + 0.5) / height
        phi = 2.0 * math.pi * (column + 0.5) / width - math.pi
        expected = [
            math.sin(theta) * math.sin(phi),
            math.cos(theta),
            math.sin(theta) * math.cos(phi),
        ]
        np.testing.assert_allclose(directions[row, column], expected, atol=1e-14)
    # Row 0 is near the zenith +y, the last row near the nadir.
    assert np.all(directions[0, :, 1] > 0.96) and np.all(directions[-1, :, 1] < -0.96)
    # The two centre columns straddle +z at the equator: their mean points toward the camera.
    equator = directions[height // 2 - 1 : height // 2 + 1, width // 2 - 1 : width // 2 + 1]
    mean = equator.mean(axis=(0, 1))
    np.testing.assert_allclose(mean / np.linalg.norm(mean), [0.0, 0.0, 1.0], atol=1e-14)
    # phi grows toward +x: the column right of centre leans to +x.
    assert directions[height // 2, width // 2, 0] > 0.0


def test_bad_inputs_raise_value_errors():
    with pytest.raises(ValueError, match="env"):
        bsdf.envmap_lights(jnp.ones((4, 4, 3)), 8, jax.random.key(0))
    with pytest.raises(ValueError, match="env"):
        bsdf.sh9_project(jnp.ones((4, 8)))
    with pytest.raises(ValueError, match="num"):
        bsdf.envmap_lights(jnp.ones((4, 8, 3)), 0, jax.random.key(0))
    with pytest.raises(ValueError, match="height"):
        bsdf.envmap_directions(0, 8)
    with pytest.raises(ValueError, match="coeffs"):
        bsdf.sh9_irradiance(jnp.ones((4, 3)), jnp.array([0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="normal"):
        bsdf.sh9_irradiance(jnp.ones((9, 3)), jnp.ones((5, 2)))


# --------------------------------------------------------------------------------------------------
# Importance sampling (one 16 x 32 map size and K = 256 for all of these: one compile)

SAMPLER_ROWS, SAMPLER_NUM = 16, 256


def test_lights_are_deterministic_per_key_and_differ_across_keys(x64):
    env = jnp.asarray(_hdri("pmndrs/venice.exr", SAMPLER_ROWS))
    first = _lights(env, SAMPLER_NUM, jax.random.key(3))
    again = _lights(env, SAMPLER_NUM, jax.random.key(3))
    other = _lights(env, SAMPLER_NUM, jax.random.key(4))
    np.testing.assert_array_equal(first.direction, again.direction)
    np.testing.assert_array_equal(first.radiance, again.radiance)
    assert not np.allclose(first.direction, other.direction)
    assert first.direction.shape == first.radiance.shape == (SAMPLER_NUM, 3)
    # vmap over keys gives each key's lights.
    keys = jnp.stack([jax.random.key(3), jax.random.key(4)])
    batched = jax.jit(jax.vmap(lambda key: bsdf.envmap_lights(env, SAMPLER_NUM, key)))(keys)
    np.testing.assert_allclose(batched.direction[0], first.direction, atol=1e-14)
    np.testing.assert_allclose(batched.radiance[1], other.radiance, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(first.direction, axis=-1), 1.0, atol=1e-14)
    assert np.all(np.isfinite(first.radiance)) and np.all(np.asarray(first.radiance) >= 0.0)


def test_stratified_sample_counts_track_the_pixel_probabilities(x64):
    rows, num = SAMPLER_ROWS, SAMPLER_NUM
    env = _hdri("blender/courtyard.exr", rows)
    lights = _lights(jnp.asarray(env), num, jax.random.key(0))
    row, column = _pixel_of(np.asarray(lights.direction), rows, 2 * rows)
    counts = np.zeros((rows, 2 * rows))
    np.add.at(counts, (row, column), 1)
    weights = (env @ LUMINANCE) * np.sin(math.pi * (np.arange(rows) + 0.5) / rows)[:, None]
    expected = num * weights / weights.sum()
    # One jittered point per stratum: a pixel's CDF interval of length p holds num p +- 1 of them
    # (a partial stratum at each end); i.i.d. sampling would scatter by sqrt(num p) instead.
    assert np.max(np.abs(counts - expected)) < 2.0
    # Each light carries L / (pdf num) with pdf = p / solid_angle.
    solid_angle = np.asarray(bsdf.envmap_solid_angles(rows, 2 * rows))
    pdf = weights / weights.sum() / solid_angle
    np.testing.assert_allclose(
        lights.radiance, env[row, column] / (pdf[row, column, None] * num), rtol=1e-10
    )


def test_yaw_turns_the_samples_of_a_single_bright_pixel(x64):
    rows, num = SAMPLER_ROWS, SAMPLER_NUM
    env = np.zeros((rows, 2 * rows, 3))
    env[5, 11] = [3.0, 2.0, 1.0]
    key = jax.random.key(7)
    lights = _lights(jnp.asarray(env), num, key)
    # Every sample lies in the only lit pixel and carries L * solid_angle / K.
    row, column = _pixel_of(np.asarray(lights.direction), rows, 2 * rows)
    assert np.all(row == 5) and np.all(column == 11)
    solid_angle = float(bsdf.envmap_solid_angles(rows, 2 * rows)[5, 11])
    np.testing.assert_allclose(lights.radiance, np.tile(env[5, 11] * solid_angle / num, (num, 1)))
    # A quarter turn moves phi by W/4 = 8 columns, and the directions rotate about +y exactly.
    turned = _lights(jnp.asarray(env), num, key, math.pi / 2)
    row, column = _pixel_of(np.asarray(turned.direction), rows, 2 * rows)
    assert np.all(row == 5) and np.all(column == 19)
    x, y, z = np.asarray(lights.direction).T
    np.testing.assert_allclose(turned.direction, np.stack([z, y, -x], axis=-1), atol=1e-14)
    np.testing.assert_allclose(turned.radiance, lights.radiance, rtol=1e-14)
    full_turn = _lights(jnp.asarray(env), num, key, 2.0 * math.pi)
    np.testing.assert_allclose(full_turn.direction, lights.direction, atol=1e-14)
    np.testing.assert_allclose(full_turn.radiance, lights.radiance, rtol=1e-14)


def test_black_map_gives_finite_zero_lights(x64):
    env = jnp.zeros((SAMPLER_ROWS, 2 * SAMPLER_ROWS, 3))
    lights = _lights(env, SAMPLER_NUM, jax.random.key(0))
    np.testing.assert_array_equal(lights.radiance, 0.0)
    np.testing.assert_allclose(np.linalg.norm(lights.direction, axis=-1), 1.0, atol=1e-14)
    gradient = jax.grad(lambda env: jnp.sum(_lights(env, SAMPLER_NUM, jax.random.key(0)).radiance))
    assert np.all(np.isfinite(gradient(env)))


def test_float32_map_gives_float32_lights():
    env = jnp.asarray(_hdri("pmndrs/venice.exr", SAMPLER_ROWS), dtype=jnp.float16)
    lights = _lights(env, SAMPLER_NUM, jax.random.key(0))
    assert lights.direction.dtype == lights.radiance.dtype == jnp.float32
    assert np.all(np.isfinite(lights.radiance))


# --------------------------------------------------------------------------------------------------
# Constant environment map (sampled from a 16 x 32 map with K = 16384 in both tests)

CONSTANT_ROWS, CONSTANT_NUM = 16, 16384


def _lambertian(m, wi, wo):
    """albedo / pi: the BRDF whose cosine-weighted integral is the albedo."""
    return m.diffuse / math.pi * jnp.ones_like(wi[..., :1])


def test_constant_map_lambertian_gives_albedo_times_radiance(x64):
    radiance = 1.7
    albedo = np.array([0.8, 0.5, 0.2])
    normals = _fibonacci_sphere(12).reshape(3, 4, 3)
    m = _materials(normals, albedo, roughness=0.5, specular=0.0, sss=0.0)
    exact = np.broadcast_to(albedo * radiance, (3, 4, 3))  # the cosine integrates to pi
    # Importance sampling (uniform over the sphere for a constant map), any normal; measured error
    # 0.2% at K = 16384.
    env = jnp.full((CONSTANT_ROWS, 2 * CONSTANT_ROWS, 3), radiance)
    lights = _lights(env, CONSTANT_NUM, jax.random.key(0))
    sampled = _render(m, lights, brdf=_lambertian)
    np.testing.assert_allclose(sampled, exact, rtol=5e-3)
    # The SH path: exact up to the projection's midpoint rule in theta, O(H^-2); 1.3e-5 measured at
    # H = 256 (the solid angles alone give pi^2 / (24 H^2) = 6.3e-6).
    coeffs = _sh9_project(jnp.full((256, 512, 3), radiance))
    irradiance = _sh9_irradiance(coeffs, jnp.asarray(normals))
    np.testing.assert_allclose(albedo / math.pi * np.asarray(irradiance), exact, rtol=3e-5)


def _design_hafmat_bsdf(n, d, r, s, sss, wi, wo):
    """docs/conventions.md#the-bsdf, written out again in numpy (independent of bsdf.disney). Shapes
    [N, 3]."""
    ni = np.maximum(np.sum(n * wi, -1, keepdims=True), 0.0)
    no = np.maximum(np.sum(n * wo, -1, keepdims=True), 0.0)
    h = wi + wo
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    ho = np.maximum(np.sum(h * wo, -1, keepdims=True), 0.0)
    nh = np.maximum(np.sum(n * h, -1, keepdims=True), 0.0)
    fd90 = 0.5 + 2.0 * r * ho**2
    fss90 = r * ho**2
    fd_in, fd_out = 1.0 + (fd90 - 1.0) * (1.0 - ni) ** 5, 1.0 + (fd90 - 1.0) * (1.0 - no) ** 5
    fss_in, fss_out = 1.0 + (fss90 - 1.0) * (1.0 - ni) ** 5, 1.0 + (fss90 - 1.0) * (1.0 - no) ** 5
    base = d / np.pi * fd_in * fd_out * no
    fsss = (
        1.25 * d / np.pi * (fss_in * fss_out * (1.0 / np.maximum(ni + no, 1e-4) - 0.5) + 0.5) * no
    )
    fresnel = s + (1.0 - s) * (1.0 - ho) ** 5
    alpha = np.maximum(1e-4, r**2)
    ggx = alpha**2 / (np.pi * (nh**2 * (alpha**2 - 1.0) + 1.0) ** 2)
    alpha_g = np.maximum(1e-4, ((r + 1.0) / 2.0) ** 2)

    def smith_lambda(x):
        return (np.sqrt(1.0 + alpha_g**2 * (1.0 - x**2) / np.maximum(x**2, 1e-8)) - 1.0) / 2.0

    masking = 1.0 / (1.0 + smith_lambda(ni)) / (1.0 + smith_lambda(no))
    spec = fresnel * ggx * masking / (4.0 * np.maximum(ni, 1e-4))
    f = (1.0 - sss) * base + sss * fsss + spec
    return np.where((ni > 0) & (no > 0), f, 0.0)


def _quadrature_under_constant_map(n, d, r, s, sss, radiance, nodes=256):
    """Integral over the hemisphere around n of f_r max(n.wi, 0) L0.

    Gauss-Legendre in the cosine, the trapezoid rule (spectral for a periodic integrand) in the
    azimuth about n.
    """
    mu, mu_weights = np.polynomial.legendre.leggauss(nodes)
    mu, mu_weights = 0.5 * (mu + 1.0), 0.5 * mu_weights  # [0, 1]
    azimuth = 2.0 * np.pi * np.arange(2 * nodes) / (2 * nodes)
    tangent = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    tangent /= np.linalg.norm(tangent)
    bitangent = np.cross(n, tangent)
    sin_theta = np.sqrt(1.0 - mu**2)
    wi = (
        sin_theta[:, None, None] * np.cos(azimuth)[None, :, None] * tangent
        + sin_theta[:, None, None] * np.sin(azimuth)[None, :, None] * bitangent
        + mu[:, None, None] * n
    ).reshape(-1, 3)
    wo = np.array([[0.0, 0.0, 1.0]])
    f = _design_hafmat_bsdf(n[None], np.asarray(d)[None], r, s, sss, wi, wo)
    weights = (mu_weights[:, None] * np.full(2 * nodes, 2.0 * np.pi / (2 * nodes))).reshape(-1, 1)
    return np.sum(f * mu.repeat(2 * nodes)[:, None] * weights, axis=0) * radiance


def test_constant_map_full_bsdf_matches_quadrature(x64):
    radiance = 0.9
    pixels = [  # normal, albedo, roughness, specular, sss
        ((0.0, 0.0, 1.0), (0.7, 0.5, 0.3), 0.6, 0.5, 0.0),
        ((0.5, 0.3, 0.81), (0.3, 0.6, 0.8), 0.8, 0.2, 0.7),
        ((-0.6, -0.2, 0.77), (0.9, 0.9, 0.9), 1.0, 0.04, 0.3),
        ((0.1, -0.7, 0.7), (0.5, 0.2, 0.1), 0.45, 0.8, 1.0),
    ]
    normals = np.array([p[0] for p in pixels])
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    m = bsdf.Materials(
        normal=jnp.asarray(normals).reshape(1, 4, 3),
        diffuse=jnp.asarray([p[1] for p in pixels]).reshape(1, 4, 3),
        roughness=jnp.asarray([p[2] for p in pixels]).reshape(1, 4, 1),
        specular=jnp.asarray([p[3] for p in pixels]).reshape(1, 4, 1),
        sss=jnp.asarray([p[4] for p in pixels]).reshape(1, 4, 1),
    )
    expected = np.stack(
        [
            _quadrature_under_constant_map(n, d, r, s, sss, radiance)
            for n, (_, d, r, s, sss) in zip(normals, pixels)
        ]
    )
    # Dense brute force: every pixel of a 128 x 256 constant map as a light. Its error is the
    # midpoint rule's O(H^-2): measured 8e-4, 2.8e-4, 7e-5 relative at H = 64, 128, 256.
    env = np.full((128, 256, 3), radiance)
    dense = _render(m, _brute_force_lights(env), brdf=bsdf.hafmat_bsdf)[0]
    np.testing.assert_allclose(dense, expected, rtol=5e-4)
    # Importance sampling (uniform over the sphere for a constant map): a stratified Monte Carlo
    # estimate; measured errors are below 0.5%.
    env = jnp.full((CONSTANT_ROWS, 2 * CONSTANT_ROWS, 3), radiance)
    lights = _lights(env, CONSTANT_NUM, jax.random.key(1))
    sampled = _render(m, lights, brdf=bsdf.hafmat_bsdf)[0]
    np.testing.assert_allclose(sampled, expected, rtol=1.5e-2)


# --------------------------------------------------------------------------------------------------
# A real HDRI: importance sampling converges to the sum over every pixel


def _padded(lights, num):
    """Pad lights with zero-radiance ones to `num`, so every light count shares one render."""
    pad = num - lights.direction.shape[0]
    direction = jnp.concatenate(
        [lights.direction, jnp.tile(jnp.asarray([[0.0, 0.0, 1.0]]), (pad, 1))]
    )
    return bsdf.DirectionalLights(direction, jnp.pad(lights.radiance, ((0, pad), (0, 0))))


@pytest.mark.parametrize("name", ["blender/courtyard.exr", "pmndrs/park.exr"])
@pytest.mark.slow
def test_sampled_rendering_of_a_real_hdri_converges_to_the_brute_force_sum(x64, name):
    env = jnp.asarray(_hdri(name, 32))
    normal, inside = _sphere_of_normals(16)
    m = _materials(normal[None], (0.6, 0.45, 0.35), roughness=0.55, specular=0.3, sss=0.3)
    reference = _render(m, _padded(_brute_force_lights(np.asarray(env)), 4096))
    reference = np.asarray(reference)[0][inside]
    errors = []
    for num in (64, 512, 4096):
        lights = _padded(_lights(env, num, jax.random.key(0)), 4096)
        estimate = np.asarray(_render(m, lights))[0][inside]
        errors.append(np.linalg.norm(estimate - reference) / np.linalg.norm(reference))
    assert errors[0] > errors[1] > errors[2], errors
    # Measured (3 keys, 4 maps): 4-6% at K = 64, 0.5-1.1% at 512, 0.12-0.24% at 4096.
    assert errors[2] < 0.01, errors


# --------------------------------------------------------------------------------------------------
# SH-9 irradiance


def test_cosine_band_gains_match_the_legendre_projection_of_the_clamped_cosine(x64):
    # A_l = 2 pi integral_0^1 t P_l(t) dt (Funk-Hecke), by Gauss-Legendre quadrature.
    t, w = np.polynomial.legendre.leggauss(32)
    t, w = 0.5 * (t + 1.0), 0.5 * w
    legendre = [np.ones_like(t), t, 0.5 * (3.0 * t * t - 1.0)]
    gains = [2.0 * np.pi * np.sum(w * t * p) for p in legendre]
    # sh9_irradiance of a single coefficient returns A_l Y_lm(n); sh9_basis gives Y_lm(n).
    normal = jnp.asarray(_fibonacci_sphere(7))
    basis = np.asarray(envmap.sh9_basis(normal))
    for index, band in enumerate([0, 1, 1, 1, 2, 2, 2, 2, 2]):
        coeffs = jnp.zeros((9, 3)).at[index].set(1.0)
        np.testing.assert_allclose(
            bsdf.sh9_irradiance(coeffs, normal),
            gains[band] * basis[:, index : index + 1] * [1, 1, 1],
            atol=1e-12,
        )


def test_sh_basis_is_orthonormal(x64):
    # Brute-force inner products over a fine map: identity up to the O(H^-2) quadrature error.
    basis = np.asarray(envmap.sh9_basis(bsdf.envmap_directions(256, 512)))
    solid_angle = np.asarray(bsdf.envmap_solid_angles(256, 512))
    gram = np.einsum("hwk,hwl,hw->kl", basis, basis, solid_angle)
    np.testing.assert_allclose(gram, np.eye(9), atol=5e-5)


def _band_limited_irradiance_error(height, coeffs, normals):
    gains = np.array([np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5)
    env = np.asarray(envmap.sh9_basis(bsdf.envmap_directions(height, 2 * height))) @ coeffs
    irradiance = np.asarray(_sh9_irradiance(_sh9_project(jnp.asarray(env)), normals))
    exact = np.asarray(envmap.sh9_basis(normals)) @ (gains[:, None] * coeffs)
    return irradiance, exact


def test_sh_irradiance_is_exact_for_a_band_limited_map(x64):
    rng = np.random.default_rng(0)
    coeffs = rng.normal(size=(9, 3))
    coeffs[0] += 4.0
    normals = jnp.asarray(_fibonacci_sphere(100))
    coarse, exact = _band_limited_irradiance_error(256, coeffs, normals)
    fine, _ = _band_limited_irradiance_error(512, coeffs, normals)
    scale = np.mean(np.abs(exact))
    # The only error is the midpoint rule in theta of the projection, O(H^-2): measured 2e-5 of the
    # mean at H = 256, 5e-6 at H = 512. Richardson extrapolation (4 fine - coarse)/3 cancels it and
    # leaves O(H^-4), so the SH algebra itself is exact to 1e-6.
    assert np.max(np.abs(fine - exact)) / scale < 1e-5
    extrapolated = (4.0 * fine - coarse) / 3.0
    assert np.max(np.abs(extrapolated - exact)) / scale < 1e-6


@pytest.mark.parametrize(
    "name, mean_tolerance",
    [
        # Ramamoorthi & Hanrahan (2001) report average SH-9 irradiance errors under 3% on light
        # probes; the measured average here is 3.5% (courtyard: a bright low sun) and 0.9% (venice).
        ("blender/courtyard.exr", 0.05),
        ("pmndrs/venice.exr", 0.02),
    ],
)
def test_sh_irradiance_of_a_real_hdri_matches_brute_force_convolution(x64, name, mean_tolerance):
    env = _hdri(name, 64)
    normals = _fibonacci_sphere(400)
    directions = np.asarray(bsdf.envmap_directions(64, 128))
    solid_angle = np.asarray(bsdf.envmap_solid_angles(64, 128))
    cosines = np.maximum(np.einsum("nk,hwk->nhw", normals, directions), 0.0)
    brute_force = np.einsum("nhw,hw,hwc->nc", cosines, solid_angle, env)
    sh = np.asarray(_sh9_irradiance(_sh9_project(jnp.asarray(env)), normals))
    error = np.abs(sh - brute_force)
    assert np.mean(error) / np.mean(brute_force) < mean_tolerance
    # A hard bound for any map L >= 0: E - E_9 = integral of L(w) (max(t, 0) - K_2(t)) with t = n.w
    # and the l <= 2 kernel K_2(t) = 1/4 + t/2 + 5/32 (3t^2 - 1), whose largest deviation from the
    # clamped cosine is 3/32 (at t = 0).
    total = np.einsum("hw,hwc->c", solid_angle, env)
    assert np.all(error <= 3.0 / 32.0 * total)


# --------------------------------------------------------------------------------------------------
# Gradients


@pytest.mark.slow
def test_sh_irradiance_gradients(x64):
    rng = np.random.default_rng(1)
    coeffs = jnp.asarray(rng.normal(size=(9, 3)))
    normal = jnp.asarray(_fibonacci_sphere(5))
    check_grads(_sh9_irradiance, (coeffs, normal), order=2, modes=("fwd", "rev"))


def _small_scene():
    rng = np.random.default_rng(2)
    env = jnp.asarray(rng.uniform(0.2, 2.0, size=(4, 8, 3)))
    normal = np.array(
        [[[0.0, 0.0, 1.0], [0.4, 0.3, 0.866]], [[-0.5, 0.1, 0.86], [0.2, -0.6, 0.77]]]
    )
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    m = _materials(normal, (0.6, 0.4, 0.3), roughness=0.6, specular=0.3, sss=0.4)
    return env, m


@pytest.mark.slow
def test_rendering_gradient_with_respect_to_the_map_is_exact_without_detaching(x64):
    env, m = _small_scene()
    key = jax.random.key(5)

    @jax.jit
    def image(env):
        return bsdf.render(m, bsdf.envmap_lights(env, 16, key, detach_pdf=False))

    check_grads(image, (env,), order=2, modes=("rev",))


def test_detached_gradient_reaches_only_the_sampled_pixels(x64):
    env, m = _small_scene()
    key = jax.random.key(5)
    lights = _lights(env, 16, key)
    gradient = jax.jit(
        jax.grad(lambda env: jnp.sum(bsdf.render(m, bsdf.envmap_lights(env, 16, key))))
    )
    gradient = np.asarray(gradient(env))

    # Reference: light k carries L_ij / (pdf_k K) with the pdf held fixed, so d/dL_ij of the image
    # sum is the sum over the lights drawn from pixel ij of (image per unit radiance) / (pdf_k K).
    @jax.vmap
    def unit_response(direction):
        one = bsdf.DirectionalLights(direction[None], jnp.ones((1, 3)))
        return jnp.sum(bsdf.render(m, one), axis=(0, 1))

    response = np.asarray(jax.jit(unit_response)(lights.direction))
    row, column = _pixel_of(np.asarray(lights.direction), 4, 8)
    expected = np.zeros((4, 8, 3))
    per_unit = np.asarray(lights.radiance) / np.asarray(env)[row, column]
    np.add.at(expected, (row, column), response * per_unit)
    np.testing.assert_allclose(gradient, expected, rtol=1e-10, atol=1e-14)
    assert np.count_nonzero(gradient.sum(-1)) <= 16
