"""float64 gradient checks of `render`: second order under point and environment lights, first
order through the jitted scan, and the channel-plane path against the vector (generic) path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from test_bsdf_grads import second_derivative_check

import bsdf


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


def _environment_lights(num, seed=4):
    """K lights importance-sampled from a small random HDR map (the env-light path of render)."""
    rng = np.random.default_rng(seed)
    env = jnp.asarray(rng.uniform(0.2, 3.0, size=(4, 8, 3)))
    lights = bsdf.envmap_lights(env, num, jax.random.key(seed))
    # Keep lights that light the scene from the front: sampled directions below the horizon
    # give exactly zero (and a zero gradient), which would make the check vacuous.
    direction = np.array(lights.direction)
    direction[:, 2] = np.abs(direction[:, 2]) + 0.3
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    return bsdf.DirectionalLights(jnp.asarray(direction), lights.radiance)


def _lights(kind):
    if kind == "point":
        return bsdf.hemisphere_rig(num=3)
    return _environment_lights(3)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["point", "environment"])
def test_render_gradients_second_order(x64, kind):
    # check_grads at order 2, forward and reverse, with respect to all five maps and the lights'
    # arrays (and the shaded points for point lights), on a 2x2 image under 2 lights. Eager
    # with jit disabled: scan then runs as a Python loop, which is ~5x faster to check than
    # compiling every transformed scan; the jitted scan is checked at first order below.
    m = _scene(2, 2)
    lights = jax.tree_util.tree_map(lambda x: x[:2], _lights(kind))
    if kind == "point":
        positions = bsdf.pixel_positions(2, 2) + jnp.asarray([0.05, -0.03, 0.1])
        args = (m, lights, positions)
    else:
        args = (m, lights)

    def image(m, lights, positions=None):
        return bsdf.render(m, lights, positions)

    with jax.disable_jit():
        check_grads(image, args, order=2, modes=("fwd", "rev"), eps=1e-5, atol=1e-6, rtol=1e-5)


def _scalar_of(f, args):
    leaves, treedef = jax.tree_util.tree_flatten(args)

    def scalar(leaves):
        return jnp.sum(jnp.sin(f(*jax.tree_util.tree_unflatten(treedef, leaves))))

    return scalar, leaves


@pytest.mark.slow
def test_render_gradients(x64):
    # First order through the jitted scan (both modes), materials and both light types at once
    # (positions, intensities, directions, radiances), against central differences.
    def f(m, point, environment):
        return bsdf.render(m, point) + bsdf.render(m, environment, chunk=2)

    scalar, leaves = _scalar_of(f, (_scene(), _lights("point"), _lights("environment")))
    rng = np.random.default_rng(0)
    direction = [jnp.asarray(rng.normal(size=np.shape(leaf))) for leaf in leaves]
    eps = 1e-6
    value = jax.jit(scalar)
    numeric = (
        float(value([x + eps * d for x, d in zip(leaves, direction)]))
        - float(value([x - eps * d for x, d in zip(leaves, direction)]))
    ) / (2 * eps)
    gradient = jax.jit(jax.grad(scalar))(leaves)
    reverse = sum(float(jnp.sum(g * d)) for g, d in zip(gradient, direction))
    forward = float(jax.jit(lambda x, v: jax.jvp(scalar, (x,), (v,))[1])(leaves, direction))
    np.testing.assert_allclose(reverse, numeric, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(forward, numeric, rtol=1e-6, atol=1e-9)


@pytest.mark.slow
def test_render_second_derivatives_per_map(x64):
    # Hessian-vector products through the jitted scan, per material map and per light array
    # (forward over reverse; both modes jointly are in the order-2 check_grads above).
    def f(m, lights):
        return bsdf.render(m, lights)

    scalar, leaves = _scalar_of(f, (_scene(2, 3), _lights("point")))
    names = [*bsdf.Materials._fields, "position", "intensity"]
    second_derivative_check(scalar, leaves, names, seed=1, modes=("fwd-over-rev",))


def _vector_form(brdf):
    # Any callable that is not a bsdf.Bsdf takes render's vector (generic) path.
    def wrapped(m, wi, wo):
        return brdf(m, wi, wo)

    return wrapped


@pytest.mark.slow
@pytest.mark.parametrize(
    "brdf, kind",
    [(bsdf.hafmat_bsdf, "point"), (bsdf.disney_bsdf, "environment")],
    ids=["hafmat-point", "disney-environment"],
)
def test_plane_path_matches_vector_path(x64, brdf, kind):
    # Batched, broadcast maps (roughness shared by the batch) and explicit positions.
    rng = np.random.default_rng(8)
    m = _scene(3, 4, seed=9)
    m = m._replace(
        normal=jnp.stack([m.normal, m.normal[::-1]]),
        diffuse=jnp.stack([m.diffuse, m.diffuse[:, ::-1]]),
    )
    positions = bsdf.pixel_positions(3, 4) + jnp.asarray(rng.normal(scale=0.1, size=(3, 4, 3)))
    lights = _lights(kind)

    def images(m, lights):
        plane = bsdf.render(m, lights, positions, brdf=brdf)
        vector = bsdf.render(m, lights, positions, brdf=_vector_form(brdf))
        return plane, vector

    plane, vector = jax.jit(images)(m, lights)
    assert plane.shape == vector.shape == (2, 3, 4, 3)
    np.testing.assert_allclose(plane, vector, rtol=1e-13, atol=1e-15)

    def loss(which):
        return lambda m, lights: jnp.sum(jnp.sin(images(m, lights)[which]))

    # Both gradients in one program: one compile (two would each trace and compile both renders).
    grads = jax.jit(
        lambda m, lights: [jax.grad(loss(which), argnums=(0, 1))(m, lights) for which in (0, 1)]
    )(m, lights)
    for got, expected in zip(*(jax.tree_util.tree_leaves(g) for g in grads)):
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-14)
