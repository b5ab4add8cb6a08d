"""float64 gradient checks (forward and reverse mode) of the BSDF terms, the BSDFs and render."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import bsdf
from bsdf import disney

ARGUMENTS = ("normal", "diffuse", "roughness", "specular", "sss", "wi", "wo")


def _away_from_clamps(count, seed):
    """Random configurations with every clamp of DESIGN §4 inactive (and some margin)."""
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


# Second order, both modes, for every term of eq. 13-24 on its own (small graphs, eager). For
# the composed BSDFs and render the checks are first order: an order-2 check of the composed
# graph compiles for minutes on the 2-core CI machine.
TERMS = [
    (disney.schlick_weight, (0.3,)),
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
def test_term_gradients_second_order(x64, term, point):
    rng = np.random.default_rng(5)
    args = tuple(jnp.asarray(x + rng.uniform(-0.02, 0.02, size=(4, 1))) for x in point)
    check_grads(term, args, order=2, modes=("fwd", "rev"), eps=1e-5, atol=1e-6, rtol=1e-5)


def _both_bsdfs(*args):
    m = bsdf.Materials(*args[:5])
    return jnp.concatenate(
        [bsdf.hafmat_bsdf(m, args[5], args[6]), bsdf.disney_bsdf(m, args[5], args[6])], axis=-1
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
    rng = np.random.default_rng(3)
    eps = 1e-6
    for name in (*ARGUMENTS, "all"):
        direction = [
            jnp.asarray(rng.normal(size=a.shape)) if name in (k, "all") else jnp.zeros_like(a)
            for k, a in zip(ARGUMENTS, args)
        ]
        plus = value([a + eps * d for a, d in zip(args, direction)])
        minus = value([a - eps * d for a, d in zip(args, direction)])
        numeric = float(plus - minus) / (2 * eps)
        reverse = sum(float(jnp.sum(g * d)) for g, d in zip(gradient, direction))
        forward = float(jvp(args, direction))
        np.testing.assert_allclose(reverse, numeric, rtol=1e-6, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(forward, numeric, rtol=1e-6, atol=1e-9, err_msg=name)


def _scene(height=3, width=4, seed=3):
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=(height, width, 3)) + np.array([0.0, 0.0, 2.5])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return bsdf.Materials(
        jnp.asarray(normal),
        jnp.asarray(rng.uniform(0.1, 0.9, size=(height, width, 3))),
        jnp.asarray(rng.uniform(0.3, 0.9, size=(height, width, 1))),
        jnp.asarray(rng.uniform(0.1, 0.9, size=(height, width, 1))),
        jnp.asarray(rng.uniform(0.1, 0.9, size=(height, width, 1))),
    )


def _lights(kind):
    if kind == "point":
        return bsdf.hemisphere_rig(num=3)
    directions = np.array([[0.3, 0.2, 0.9], [-0.4, 0.1, 0.8], [0.1, -0.5, 0.7]])
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    return bsdf.DirectionalLights(jnp.asarray(directions), jnp.asarray([[1.0, 0.5, 2.0]] * 3))


def _directional_derivative_check(f, args, seed, forward_mode=True):
    """Reverse-mode gradient of `sum(sin(f))` (and forward-mode jvp) against central differences."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    rng = np.random.default_rng(seed)
    direction = [jnp.asarray(rng.normal(size=np.shape(leaf))) for leaf in leaves]

    def scalar(leaves):
        return jnp.sum(jnp.sin(f(*jax.tree_util.tree_unflatten(treedef, leaves))))

    gradient = jax.jit(jax.grad(scalar))(leaves)
    reverse = sum(float(jnp.sum(g * d)) for g, d in zip(gradient, direction))
    eps = 1e-6
    value = jax.jit(scalar)
    numeric = (
        float(value([x + eps * d for x, d in zip(leaves, direction)]))
        - float(value([x - eps * d for x, d in zip(leaves, direction)]))
    ) / (2 * eps)
    np.testing.assert_allclose(reverse, numeric, rtol=1e-6, atol=1e-9)
    if forward_mode:
        forward = float(jax.jit(lambda x, v: jax.jvp(scalar, (x,), (v,))[1])(leaves, direction))
        np.testing.assert_allclose(forward, numeric, rtol=1e-6, atol=1e-9)


def test_render_gradients(x64):
    # Materials and both light types at once (positions, intensities, directions, radiances).
    def f(m, point, directional):
        return bsdf.render(m, point) + bsdf.render(m, directional)

    args = (_scene(), _lights("point"), _lights("directional"))
    # Reverse mode only: the forward-mode check of the scan compiles for long on 2 cores, and
    # jvp of the BSDF itself is checked above.
    _directional_derivative_check(f, args, seed=0, forward_mode=False)
