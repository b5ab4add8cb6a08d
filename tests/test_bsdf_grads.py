"""float64 gradient checks (forward and reverse mode, first and second order) of the BSDF terms and
both BSDFs. `render` has its own file (tests/test_render_grads.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import bsdf
from bsdf import disney

ARGUMENTS = ("normal", "diffuse", "roughness", "specular", "sss", "wi", "wo")


def _away_from_clamps(count, seed):
    """Random configurations with every clamp of docs/conventions.md#the-bsdf inactive (and some
    margin)."""
    rng = np.random.default_rng(seed)
    rows = []
    while len(rows) < count:
        normal, wi, wo = (v / np.linalg.norm(v) for v in rng.normal(size=(3, 3)))
        half = (wi + wo) / np.linalg.norm(wi + wo)
        cosines = [normal @ wi, normal @ wo, half @ wo, normal @ half]
        if min(cosines) > 0.15 and max(cosines) < 0.98:
            rows.append((normal, wi, wo))
    normal, wi, wo = (np.stack(column) for column in zip(*rows))
    return {
        "normal": normal,
        "diffuse": rng.uniform(0.1, 0.9, size=(count, 3)),
        "roughness": rng.uniform(0.2, 0.9, size=(count, 1)),
        "specular": rng.uniform(0.1, 0.9, size=(count, 1)),
        "sss": rng.uniform(0.1, 0.9, size=(count, 1)),
        "wi": wi,
        "wo": wo,
    }


# Second order, both modes, for every term of eq. 13-24 on its own (small graphs, eager).
TERMS = [
    (disney.schlick_weight, (0.3,)),
    (disney.schlick_blend, (0.2, 0.9, 0.3)),
    (disney.half_vector_cosines, (0.6, 0.7, 0.2)),
    (disney.diffuse_fresnel_90, (0.4, 0.8)),
    (disney.diffuse_fresnel, (1.1, 0.6)),
    (disney.base_diffuse, (0.9, 1.2)),
    (disney.subsurface_fresnel_90, (0.4, 0.8)),
    (disney.subsurface_fresnel, (0.3, 0.6)),
    (disney.subsurface, (0.9, 1.1, 0.5, 0.7)),
    (disney.specular_fresnel, (0.2, 0.85)),
    (disney.ggx_alpha, (0.45,)),
    (disney.ggx_distribution, (0.45, 0.9)),
    (disney.remapped_roughness, (0.45,)),
    (disney.smith_lambda, (0.3, 0.6)),
    (disney.smith_masking, (0.45, 0.6, 0.8)),
]


@pytest.mark.parametrize("term, point", TERMS, ids=[t.__name__ for t, _ in TERMS])
@pytest.mark.slow
def test_term_gradients_second_order(x64, term, point):
    rng = np.random.default_rng(5)
    args = tuple(jnp.asarray(x + rng.uniform(-0.02, 0.02, size=(4, 1))) for x in point)
    check_grads(term, args, order=2, modes=("fwd", "rev"), eps=1e-5, atol=1e-6, rtol=1e-5)


def _both_bsdfs(*args):
    m = bsdf.Materials(*args[:5])
    return jnp.concatenate(
        [bsdf.hafmat_bsdf(m, args[5], args[6]), bsdf.disney_bsdf(m, args[5], args[6])], axis=-1
    )


def _directions(names, args, seed):
    """(name, direction) per argument alone, then "all": random normal there, 0 elsewhere."""
    rng = np.random.default_rng(seed)
    for name in (*names, "all"):
        yield (
            name,
            [
                jnp.asarray(rng.normal(size=a.shape)) if name in (k, "all") else jnp.zeros_like(a)
                for k, a in zip(names, args)
            ],
        )


def test_bsdf_gradients(x64):
    # Every material channel, n, wi and wo, in both BSDF forms: reverse-mode gradients and
    # forward-mode jvps against central differences, along a random direction in all arguments
    # jointly and in each argument alone (so one argument's error cannot hide).
    values = _away_from_clamps(8, seed=7)
    args = [jnp.asarray(values[k]) for k in ARGUMENTS]

    def scalar(args):
        return jnp.sum(jnp.sin(_both_bsdfs(*args)))

    value = jax.jit(scalar)
    gradient = jax.jit(jax.grad(scalar))(args)
    jvp = jax.jit(lambda x, v: jax.jvp(scalar, (x,), (v,))[1])
    eps = 1e-6
    for name, direction in _directions(ARGUMENTS, args, seed=3):
        plus = value([a + eps * d for a, d in zip(args, direction)])
        minus = value([a - eps * d for a, d in zip(args, direction)])
        numeric = float(plus - minus) / (2 * eps)
        reverse = sum(float(jnp.sum(g * d)) for g, d in zip(gradient, direction))
        forward = float(jvp(args, direction))
        np.testing.assert_allclose(reverse, numeric, rtol=1e-6, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(forward, numeric, rtol=1e-6, atol=1e-9, err_msg=name)


BSDFS = [bsdf.hafmat_bsdf, bsdf.disney_bsdf]


@pytest.mark.parametrize("brdf", BSDFS, ids=["hafmat", "disney"])
@pytest.mark.slow
def test_bsdf_gradients_second_order(x64, brdf):
    # check_grads at order 2, forward and reverse, with respect to every material channel, n, wi
    # and wo at once (random tangents over all seven arguments), at 4 points away from clamps.
    values = _away_from_clamps(4, seed=11)
    args = tuple(jnp.asarray(values[k]) for k in ARGUMENTS)

    def f(*args):
        return brdf(bsdf.Materials(*args[:5]), args[5], args[6])

    check_grads(f, args, order=2, modes=("fwd", "rev"), eps=1e-5, atol=1e-6, rtol=1e-5)


def second_derivative_check(
    scalar, args, names, seed, eps=1e-5, modes=("fwd-over-rev", "rev-over-rev")
):
    """Hessian-vector products of `scalar` against central differences of its gradient.

    For each argument alone (and all jointly), along a random direction v: forward-over-reverse
    `jvp(grad)(x; v)` and reverse-over-reverse `grad(<grad(x), v>)` must both equal
    `(grad(x + eps v) - grad(x - eps v)) / (2 eps)` in every component. Everything is jitted, so
    this is cheap enough to run per argument, where `check_grads` samples all arguments jointly.

    Args:
        scalar: function of a list of arrays -> scalar.
        args: list of float64 arrays.
        names: a name per argument (for the error message).
        seed: seed of the random directions.
        eps: the central differences' step.
        modes: which Hessian-vector products to check.
    """
    gradient = jax.jit(jax.grad(scalar))
    forward_over_reverse = jax.jit(lambda x, v: jax.jvp(jax.grad(scalar), (x,), (v,))[1])

    def projected(x, v):
        return sum(jnp.sum(g * d) for g, d in zip(jax.grad(scalar)(x), v))

    reverse_over_reverse = jax.jit(jax.grad(projected))
    for name, direction in _directions(names, args, seed):
        plus = gradient([a + eps * d for a, d in zip(args, direction)])
        minus = gradient([a - eps * d for a, d in zip(args, direction)])
        numeric = [(p - m) / (2 * eps) for p, m in zip(plus, minus)]
        scale = max(float(jnp.max(jnp.abs(n))) for n in numeric)
        products = {"fwd-over-rev": forward_over_reverse, "rev-over-rev": reverse_over_reverse}
        for mode in modes:
            got = products[mode](args, direction)
            for k, g, n in zip(names, got, numeric):
                np.testing.assert_allclose(
                    g, n, rtol=1e-5, atol=1e-7 * scale, err_msg=f"{mode}, d/d{name} of d/d{k}"
                )


@pytest.mark.slow
def test_bsdf_second_derivatives_per_argument(x64):
    values = _away_from_clamps(8, seed=13)
    args = [jnp.asarray(values[k]) for k in ARGUMENTS]

    def scalar(args):
        return jnp.sum(jnp.sin(_both_bsdfs(*args)))

    second_derivative_check(scalar, args, ARGUMENTS, seed=17)
