"""bsdf BSDF values: hand-derived closed forms, golden values, symmetries, NaN-freedom, sRGB."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bsdf

Z = (0.0, 0.0, 1.0)

# Jitted once per shape: eager op-by-op dispatch would dominate these tests' runtime.
hafmat_bsdf = jax.jit(bsdf.hafmat_bsdf)
disney_bsdf = jax.jit(bsdf.disney_bsdf)


def _materials(normal, diffuse, roughness, specular, sss):
    return bsdf.Materials(
        jnp.asarray(normal),
        jnp.asarray(diffuse),
        jnp.asarray([roughness]),
        jnp.asarray([specular]),
        jnp.asarray([sss]),
    )


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


# ---------------------------------------------------------------------------------------------
# Closed forms derived by hand.


@pytest.mark.parametrize("roughness", [0.0, 0.3, 0.5, 1.0])
@pytest.mark.parametrize("sss", [0.0, 0.4, 1.0])
def test_normal_incidence_closed_form(x64, roughness, sss):
    # wi = wo = n: ni = no = ho = nh = 1, so F_D = F_SS = 1, 1/(ni + no) - 0.5 = 0
    # (f_sss = 0.625 d/pi),
    # D = 1/(pi alpha^2), Lambda = 0 (G = 1), F = s; hafmat and disney agree because no = 1.
    diffuse = np.array([0.8, 0.5, 0.2])
    specular = 0.3
    m = _materials(Z, diffuse, roughness, specular, sss)
    alpha = max(1e-4, roughness**2)
    expected = (1 - sss) * diffuse / math.pi + sss * 0.625 * diffuse / math.pi
    expected = expected + specular / (math.pi * alpha**2) / 4.0
    n = jnp.asarray(Z)
    np.testing.assert_allclose(bsdf.hafmat_bsdf(m, n, n), expected, rtol=1e-12)
    np.testing.assert_allclose(bsdf.disney_bsdf(m, n, n), expected, rtol=1e-12)


@pytest.mark.parametrize("theta_degrees", [20.0, 60.0, 85.0])
def test_roughness_one_closed_form(x64, theta_degrees):
    # r = 1: alpha = 1 so D = 1/pi everywhere; alpha_g = 1 so Lambda(x) = (1/x - 1)/2 and
    # G(x) = 2x/(1 + x). With wo = n and ni = c = cos(theta): h.wo = cos(theta/2),
    # F_D90 = 0.5 + 2 cos^2(theta/2) = 1.5 + c, F_D(no) = 1, and the disney specular is
    # F D G_i G_o / (4 c) = F / (2 pi (1 + c)).
    c = math.cos(math.radians(theta_degrees))
    wi = jnp.asarray([math.sin(math.radians(theta_degrees)), 0.0, c])
    diffuse = np.array([0.6, 0.3, 0.9])
    specular = 0.2
    m = _materials(Z, diffuse, 1.0, specular, 0.0)
    fresnel = specular + (1 - specular) * (1 - math.cos(math.radians(theta_degrees) / 2)) ** 5
    expected = diffuse / math.pi * (1 + (0.5 + c) * (1 - c) ** 5) + fresnel / (
        2 * math.pi * (1 + c)
    )
    np.testing.assert_allclose(bsdf.disney_bsdf(m, wi, jnp.asarray(Z)), expected, rtol=1e-12)
    np.testing.assert_allclose(bsdf.hafmat_bsdf(m, wi, jnp.asarray(Z)), expected, rtol=1e-12)


def test_full_subsurface_at_normal_light_grazing_view(x64):
    # sss = 1, wi = n, wo at 60 degrees (no = 1/2): h.wo = cos 30 deg, F_SS90 = r 3/4,
    # F_SS(ni) = 1, F_SS(no) = 1 + (F_SS90 - 1)/32, f_sss = 1.25 d/pi (F_SS(no)(1/1.5 - 0.5) + 0.5).
    roughness, specular = 0.4, 0.0
    wo = jnp.asarray([math.sin(math.pi / 3), 0.0, 0.5])
    diffuse = np.array([0.7, 0.7, 0.7])
    m = _materials(Z, diffuse, roughness, specular, 1.0)
    f_ss_out = 1 + (roughness * 0.75 - 1) / 32
    fsss = 1.25 * diffuse / math.pi * (f_ss_out * (1 / 1.5 - 0.5) + 0.5)
    # specular with s = 0: F = (1 - cos 30 deg)^5; nh = cos 30 deg; Lambda(1) = 0.
    alpha2 = roughness**4
    nh = math.cos(math.pi / 6)
    distribution = alpha2 / (math.pi * (nh * nh * (alpha2 - 1) + 1) ** 2)
    alpha_g2 = ((roughness + 1) / 2) ** 4
    lambda_out = (math.sqrt(1 + alpha_g2 * (1 - 0.25) / 0.25) - 1) / 2
    spec_numerator = (1 - nh) ** 5 * distribution / (1 + lambda_out)
    np.testing.assert_allclose(
        bsdf.disney_bsdf(m, jnp.asarray(Z), wo), fsss + spec_numerator / (4 * 0.5), rtol=1e-12
    )
    np.testing.assert_allclose(
        bsdf.hafmat_bsdf(m, jnp.asarray(Z), wo), fsss * 0.5 + spec_numerator / 4, rtol=1e-12
    )


def test_directional_light_along_normal(x64):
    # One directional light along n = wo: radiance = f_r(n, n) * 1 * L (eq. 12), f_r as above.
    height, width = 2, 3
    diffuse = np.array([0.25, 0.5, 0.75])
    roughness, specular, sss = 0.6, 0.5, 0.2
    m = bsdf.Materials(
        jnp.broadcast_to(jnp.asarray(Z), (height, width, 3)),
        jnp.broadcast_to(jnp.asarray(diffuse), (height, width, 3)),
        jnp.full((height, width, 1), roughness),
        jnp.full((height, width, 1), specular),
        jnp.full((height, width, 1), sss),
    )
    radiance = np.array([2.0, 1.0, 0.5])
    lights = bsdf.DirectionalLights(jnp.asarray([Z]), jnp.asarray([radiance]))
    f_r = (1 - sss + 0.625 * sss) * diffuse / math.pi + specular / (4 * math.pi * roughness**4)
    np.testing.assert_allclose(
        bsdf.render(m, lights), np.broadcast_to(f_r * radiance, (height, width, 3)), rtol=1e-12
    )


def test_below_horizon_is_exactly_zero(x64):
    m = _materials(Z, [0.5, 0.5, 0.5], 0.5, 0.5, 0.5)
    up, down = jnp.asarray(_unit([0.3, 0.1, 1.0])), jnp.asarray(_unit([0.3, 0.1, -1.0]))
    grazing = jnp.asarray([1.0, 0.0, 0.0])
    for brdf in (bsdf.hafmat_bsdf, bsdf.disney_bsdf):
        for wi, wo in [(down, up), (up, down), (grazing, up), (up, grazing)]:
            assert np.all(np.asarray(brdf(m, wi, wo)) == 0.0)


# ---------------------------------------------------------------------------------------------
# Golden values from an independent scalar transcription (tools/make_bsdf_golden.py).


def test_golden_values(x64, fixtures_dir):
    records = json.loads((fixtures_dir / "bsdf_golden.json").read_text())["configurations"]
    assert len(records) == 20
    for record in records:
        m = _materials(
            record["normal"],
            record["diffuse"],
            record["roughness"],
            record["specular"],
            record["sss"],
        )
        wi, wo = jnp.asarray(record["wi"]), jnp.asarray(record["wo"])
        for name in ("hafmat_bsdf", "disney_bsdf"):
            got = np.asarray(getattr(bsdf, name)(m, wi, wo))
            np.testing.assert_allclose(got, record[name], rtol=1e-10, atol=1e-12, err_msg=name)


# ---------------------------------------------------------------------------------------------
# Symmetries on random configurations.


def _random_configurations(seed, count):
    rng = np.random.default_rng(seed)

    def unit():
        v = rng.normal(size=(count, 3))
        return jnp.asarray(v / np.linalg.norm(v, axis=-1, keepdims=True))

    m = bsdf.Materials(
        unit(),
        jnp.asarray(rng.uniform(size=(count, 3))),
        *(jnp.asarray(rng.uniform(size=(count, 1))) for _ in range(3)),
    )
    return m, unit(), unit()


def test_disney_reciprocity(x64):
    m, wi, wo = _random_configurations(1, 4096)
    forward = disney_bsdf(m, wi, wo)
    np.testing.assert_allclose(disney_bsdf(m, wo, wi), forward, rtol=1e-11, atol=1e-13)
    assert np.mean(np.asarray(forward[:, 0]) > 0) > 0.2  # the check is not vacuous


def test_hafmat_is_disney_times_cos_out(x64):
    m, wi, wo = _random_configurations(2, 4096)
    ni, no = jnp.sum(m.normal * wi, -1), jnp.sum(m.normal * wo, -1)
    keep = np.asarray((ni > 1e-4) & (no > 1e-4))
    assert keep.sum() > 500
    expected = disney_bsdf(m, wi, wo) * no[:, None]
    np.testing.assert_allclose(
        np.asarray(hafmat_bsdf(m, wi, wo))[keep], np.asarray(expected)[keep], rtol=1e-11
    )


# ---------------------------------------------------------------------------------------------
# No NaN/inf in values or gradients anywhere, edges included (one jitted call, float32).


def _edge_sweep(count, seed=0):
    rng = np.random.default_rng(seed)

    def unit(rows):
        v = rng.normal(size=(rows, 3))
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    normal, wi, wo = unit(count), unit(count), unit(count)
    case = np.arange(count) % 10
    wi[case == 0] = wo[case == 0]  # wi = wo
    wi[case == 1] = -wo[case == 1]  # wi = -wo (half vector undefined)
    normal[case == 2] = 0.0  # zero normal vector
    grazing = np.cross(normal, unit(count))
    grazing /= np.maximum(np.linalg.norm(grazing, axis=-1, keepdims=True), 1e-30)
    wi[case == 3] = grazing[case == 3]  # n.wi = 0 (up to rounding)
    wo[case == 4] = grazing[case == 4]  # n.wo = 0
    wi[case == 5] = normal[case == 5]  # wi = n
    wo[case == 6] = normal[case == 6]
    wi[case == 7] = wo[case == 7] = normal[case == 7]  # normal incidence
    nearly = unit(count)
    wi[case == 8] = _unit_rows(normal[case == 8] + 1e-4 * nearly[case == 8])  # nearly grazing h

    def scalar_channel():
        values = rng.uniform(size=(count, 1))
        pick = rng.integers(0, 3, size=(count, 1))
        return np.where(pick == 0, 0.0, np.where(pick == 1, 1.0, values))

    materials = dict(
        normal=normal,
        diffuse=rng.uniform(size=(count, 3)),
        roughness=scalar_channel(),
        specular=scalar_channel(),
        sss=scalar_channel(),
    )
    return materials, wi, wo


def _unit_rows(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_no_nan_or_inf_in_values_and_gradients():
    materials, wi, wo = _edge_sweep(100_000)
    args = {k: jnp.asarray(v, jnp.float32) for k, v in materials.items()}
    args["wi"], args["wo"] = jnp.asarray(wi, jnp.float32), jnp.asarray(wo, jnp.float32)

    def total(args):
        m = bsdf.Materials(*(args[k] for k in bsdf.Materials._fields))
        hafmat = bsdf.hafmat_bsdf(m, args["wi"], args["wo"])
        disney = bsdf.disney_bsdf(m, args["wi"], args["wo"])
        # (shade/render add only safe products; their gradients are checked in the render tests.)
        return jnp.sum(hafmat) + jnp.sum(disney), (hafmat, disney)

    (_, (hafmat, disney)), grads = jax.jit(jax.value_and_grad(total, has_aux=True))(args)
    for name, value in [("hafmat", hafmat), ("disney", disney), *grads.items()]:
        assert np.all(np.isfinite(np.asarray(value))), name
    # Where either direction is below the horizon the BSDF is exactly zero.
    ni = np.sum(materials["normal"] * wi, -1)
    no = np.sum(materials["normal"] * wo, -1)
    hidden = (ni.astype(np.float32) <= 0) | (no.astype(np.float32) <= 0)
    assert hidden.sum() > 10_000
    np.testing.assert_array_equal(np.asarray(hafmat)[hidden & ((ni < -1e-6) | (no < -1e-6))], 0)
    np.testing.assert_array_equal(np.asarray(disney)[materials["normal"][:, 0] == 0], 0)


# ---------------------------------------------------------------------------------------------
# sRGB and stored encodings.


def test_srgb_known_points(x64):
    linear = np.array([0.0, 0.001, 0.0031308, 0.01, 0.18, 0.5, 1.0])
    expected = np.where(
        linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055
    )  # IEC 61966-2-1
    np.testing.assert_allclose(bsdf.linear_to_srgb(linear), expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(bsdf.linear_to_srgb(0.5), 0.735356983052449, rtol=1e-12)
    np.testing.assert_allclose(bsdf.srgb_to_linear(0.5), 0.214041140482232, rtol=1e-12)
    np.testing.assert_allclose(bsdf.srgb_to_linear(0.04045), 0.04045 / 12.92, rtol=1e-12)
    np.testing.assert_allclose(bsdf.srgb_to_linear(1.0), 1.0, rtol=1e-12)


def test_srgb_round_trip_and_clamp(x64):
    x = jnp.linspace(0.0, 1.0, 1001)
    np.testing.assert_allclose(bsdf.srgb_to_linear(bsdf.linear_to_srgb(x)), x, atol=1e-12)
    np.testing.assert_allclose(bsdf.linear_to_srgb(bsdf.srgb_to_linear(x)), x, atol=1e-12)
    clamped = bsdf.linear_to_srgb(jnp.asarray([-1.0, -1e-30, 1.0, 2.0, 1e9]))
    np.testing.assert_allclose(clamped, [0, 0, 1, 1, 1], rtol=0, atol=1e-15)
    for f in (bsdf.linear_to_srgb, bsdf.srgb_to_linear):
        grads = jax.vmap(jax.grad(f))(jnp.asarray([-1.0, 0.0, 1e-30, 0.5, 1.0, 2.0]))
        assert np.all(np.isfinite(np.asarray(grads)))


def test_materials_from_encoded(x64):
    n = _unit([0.2, -0.5, 0.8])
    m = bsdf.materials_from_encoded(
        (n + 1) / 2 * 1.001,  # decoding renormalises
        np.array([0.5, 0.0, 1.0]),
        np.array([0.3]),
        np.array([0.4]),
        np.array([0.5]),
    )
    np.testing.assert_allclose(m.normal, _unit((n + 1) / 2 * 1.001 * 2 - 1), rtol=1e-12)
    np.testing.assert_allclose(m.diffuse, [0.214041140482232, 0.0, 1.0], rtol=1e-12)
    np.testing.assert_allclose(np.concatenate([m.roughness, m.specular, m.sss]), [0.3, 0.4, 0.5])
    flat = bsdf.materials_from_encoded(*(np.full((2, 2, c), 0.5) for c in (3, 3, 1, 1, 1)))
    assert np.all(np.asarray(flat.normal) == 0)  # the zero vector stays zero, no NaN
    with pytest.raises(ValueError, match="roughness"):
        bsdf.materials_from_encoded(*(np.zeros((2, c)) for c in (3, 3, 3, 1, 1)))
