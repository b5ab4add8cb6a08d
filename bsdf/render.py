"""Shading (eq. 12) and rendering under many lights.

Conventions (DESIGN §3): orthographic camera, `wo = (0, 0, 1)` at every pixel; pixel (i, j) of an
H x W image sits at `(2(j + 0.5)/W - 1, 1 - 2(i + 0.5)/H, 0)`. `render` sums lights inside a
`lax.scan`, each light rematerialised in the backward pass, so neither the forward nor the backward
pass holds per-light intermediates for more than one chunk of lights, whatever the light count.
That one loop (`_scan_lights`) serves `render` (the sum over lights), `render_each` (every light's
image) and `render_reduce` (any per-light function of the images, summed inside the loop).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from bsdf import disney, vec
from bsdf import lights as lights_lib
from bsdf.disney import hafmat_bsdf

VIEW_DIRECTION = (0.0, 0.0, 1.0)


def _check_positive_int(value, name):
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


def pixel_positions(height, width):
    """Camera-space centres of an image's pixels (DESIGN §3); the image spans [-1, 1]^2 at z = 0.

    Args:
        height: H, number of rows.
        width: W, number of columns.

    Returns:
        [H, W, 3] array: `(2(j + 0.5)/W - 1, 1 - 2(i + 0.5)/H, 0)` at row i, column j.
    """
    _check_positive_int(height, "height")
    _check_positive_int(width, "width")
    x = 2.0 * (jnp.arange(width) + 0.5) / width - 1.0
    y = 1.0 - 2.0 * (jnp.arange(height) + 0.5) / height
    x_grid, y_grid = jnp.meshgrid(x, y)  # [H, W] each: x varies along columns, y along rows
    return jnp.stack([x_grid, y_grid, jnp.zeros_like(x_grid)], axis=-1)


def shade(m, wi, wo, irradiance, brdf=hafmat_bsdf):
    """Reflected radiance from one light: `f_r(wi, wo) max(n.wi, 0) E` (eq. 12).

    Args:
        m: Materials with leaves [..., C].
        wi: [..., 3] unit direction toward the light.
        wo: [..., 3] unit direction toward the camera.
        irradiance: [..., 3] (or [..., 1]) irradiance E of the light at the shaded point.
        brdf: `brdf(m, wi, wo) -> [..., 3]`: `hafmat_bsdf`, `disney_bsdf` or any such callable.

    Returns:
        [..., 3] linear radiance.
    """
    reflectance = brdf(m, wi, wo)
    cosine = vec.broadcast_channels(vec.clamped_dot(m.normal, wi), reflectance.shape[-1])
    return reflectance * cosine * irradiance


def _light_arrays(lights):
    if isinstance(lights, lights_lib.PointLights):
        arrays = (jnp.asarray(lights.position), jnp.asarray(lights.intensity))
    elif isinstance(lights, lights_lib.DirectionalLights):
        arrays = (jnp.asarray(lights.direction), jnp.asarray(lights.radiance))
    else:
        raise ValueError(
            f"lights must be PointLights or DirectionalLights, got {type(lights).__name__}"
        )
    for array, field in zip(arrays, lights._fields):
        if array.ndim != 2 or array.shape[-1] != 3:
            raise ValueError(f"lights.{field} must have shape [K, 3], got {array.shape}")
    if arrays[0].shape[0] != arrays[1].shape[0]:
        raise ValueError(
            f"lights.{lights._fields[0]} and lights.{lights._fields[1]} disagree on the number "
            f"of lights: {arrays[0].shape[0]} vs {arrays[1].shape[0]}"
        )
    return arrays


def _vector_light_radiance(m, is_point, positions, view, brdf):
    """One light's radiance `shade(...)` for any `brdf(m, wi, wo)`: light -> [..., H, W, 3]."""

    def light_radiance(light):
        if is_point:
            wi, irradiance = lights_lib.point_light_incidence(*light, positions)
        else:
            wi, irradiance = lights_lib.directional_light_incidence(*light)
        return shade(m, wi, view, irradiance, brdf)

    return light_radiance


def _plane_light_radiance(m, is_point, positions, view, lobes):
    """One light's radiance on channel planes for a BSDF's grey-weight form `lobes`.

    Eq. 12 with `f_r = d * diffuse + specular` (`disney.Bsdf.lobes`): every quantity is a whole
    [..., H, W] plane, so the forward and backward passes of one light are elementwise and XLA
    fuses them into a few kernels (the vector form's narrow minor axes split its backward pass
    into hundreds). Returns a function of one light -> a tuple of planes, one per channel.
    """
    normal = vec.planes(m.normal)
    albedo = vec.planes(m.diffuse)
    roughness, specular, sss = (jnp.asarray(x)[..., 0] for x in (m.roughness, m.specular, m.sss))
    view = tuple(float(v) for v in view)
    cos_out_signed = vec.plane_dot(normal, view)  # per pixel: the same for every light
    points = vec.planes(positions) if is_point else None

    def light_radiance(light):
        first, second = light
        if is_point:
            wi, falloff = lights_lib.point_light_incidence_planes(first, points)
        else:
            wi, falloff = tuple(first[i] for i in range(3)), None
        cos_in_signed = vec.plane_dot(normal, wi)
        diffuse, glossy = lobes(
            roughness, specular, sss, cos_in_signed, cos_out_signed, vec.plane_dot(wi, view)
        )
        cosine = jnp.maximum(cos_in_signed, 0.0)
        if falloff is not None:
            cosine = cosine * falloff
        channels = second.shape[-1]
        return tuple(
            (albedo[c % len(albedo)] * diffuse + glossy) * (cosine * second[c])
            for c in range(channels)
        )

    return light_radiance


def _as_image(radiance):
    """A light's radiance as an [..., H, W, 3] image (the plane path keeps channel planes)."""
    return jnp.stack(radiance, axis=-1) if isinstance(radiance, tuple) else radiance


class _LightLoop(NamedTuple):
    """The checked inputs of a loop over lights: the light arrays and one shader per scene."""

    lights: tuple  # ([K, 3], [K, 3]): positions and intensities, or directions and radiances
    radiance: tuple  # per scene: light -> that scene's radiance (planes or [..., H, W, 3])
    single: bool  # one Materials (radiance arrives bare) or a tuple of them


def _light_loop(m, lights, positions, brdf, chunk):
    """Checks the arguments of `render*` and builds each scene's one-light shader."""
    _check_positive_int(chunk, "chunk")
    first, second = _light_arrays(lights)
    single = hasattr(m, "normal")
    scenes = (m,) if single else tuple(m)
    if not scenes or not all(hasattr(scene, "normal") for scene in scenes):
        raise ValueError("m must be Materials or a non-empty tuple of Materials")
    image_size = None
    for scene in scenes:
        normal = jnp.asarray(scene.normal)
        if normal.ndim < 3 or normal.shape[-1] != 3:
            raise ValueError(f"m.normal must have shape [..., H, W, 3], got {normal.shape}")
        if image_size not in (None, normal.shape[-3:-1]):
            raise ValueError(
                f"every Materials of m must have the same H x W, got {image_size} and "
                f"{normal.shape[-3:-1]}"
            )
        image_size = normal.shape[-3:-1]
    is_point = isinstance(lights, lights_lib.PointLights)
    shaders = []
    for scene in scenes:
        dtype = jnp.result_type(*jax.tree_util.tree_leaves(scene))
        points = positions
        if is_point and points is None:
            points = pixel_positions(*image_size).astype(dtype)
        if isinstance(brdf, disney.Bsdf):
            shader = _plane_light_radiance(scene, is_point, points, VIEW_DIRECTION, brdf.lobes)
        else:
            view = jnp.asarray(VIEW_DIRECTION, dtype=dtype)
            shader = _vector_light_radiance(scene, is_point, points, view, brdf)
        shaders.append(shader)
    return _LightLoop((first, second), tuple(shaders), single)


def _scan_lights(loop, per_light, chunk, collect):
    """The one loop over lights: `per_light(k, radiances)` for each light k, summed or stacked.

    A `lax.scan` whose body is rematerialised in the backward pass (`jax.checkpoint`), so the
    only per-light residual is the light itself and memory does not grow with K (unless
    `collect` asks for every light's output). The body evaluates one light; `chunk` unrolls it.

    Args:
        loop: a _LightLoop.
        per_light: `(k [] int32, radiances) -> pytree`; radiances holds one entry per scene,
            channel planes or [..., H, W, 3] (see `_as_image`).
        chunk: the scan's unroll.
        collect: stack the per-light outputs along a new leading axis [K, ...] instead of
            summing them.

    Returns:
        the sum (or the stack) of `per_light` over the lights.
    """
    first, second = loop.lights

    def one(index, light):
        return per_light(index, tuple(shader(light) for shader in loop.radiance))

    def body(total, xs):
        out = one(*xs)
        if collect:
            return total, out
        return jax.tree_util.tree_map(jnp.add, total, out), None

    body = jax.checkpoint(body)
    if collect:
        total = ()
    else:
        index_shape = jax.ShapeDtypeStruct((), jnp.int32)
        light_shape = tuple(jax.ShapeDtypeStruct(a.shape[1:], a.dtype) for a in (first, second))
        output = jax.eval_shape(one, index_shape, light_shape)
        total = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), output)
    indices = jnp.arange(first.shape[0], dtype=jnp.int32)
    total, stacked = lax.scan(body, total, (indices, (first, second)), unroll=chunk)
    return stacked if collect else total


def render_reduce(m, lights, reduce_fn, positions=None, brdf=hafmat_bsdf, chunk=1):
    """`sum_k reduce_fn(k, radiance_k)`: fold a per-light function of the renders over the lights.

    The loop of `render` (eq. 12 per light, one light per scan step, rematerialised in the
    backward pass), with `reduce_fn` applied to each light's image inside the loop, so e.g. a
    per-pixel loss over K lights needs memory for one light, not K images. Several scenes (a
    tuple of Materials) are shaded under the same light in the same step.

    Args:
        m: Materials with leaves [..., H, W, C], or a tuple of them (same H x W).
        lights: PointLights or DirectionalLights with K lights.
        reduce_fn: `reduce_fn(k, radiance) -> pytree` of arrays: k is the light's index ([] int32,
            traced) and radiance its [..., H, W, 3] linear image (a tuple of them, one per scene,
            when m is a tuple). The outputs are summed over the lights. For speed, split the
            image into channel planes first (`vec.planes(radiance)` hands back the shader's own
            planes) and keep the per-pixel work elementwise on them: XLA:CPU runs work on an
            [..., 3] minor axis several times slower.
        positions: [..., H, W, 3] camera-space points, only used by PointLights; defaults to
            `pixel_positions(H, W)`.
        brdf: a `Bsdf` (`hafmat_bsdf`, the default, or `disney_bsdf`: shaded on channel planes)
            or any function `brdf(m, wi, wo) -> [..., 3]` (shaded on vectors, slower).
        chunk: lights per scan step (the scan's unroll), as in `render`.

    Returns:
        the pytree of `reduce_fn`, summed over the K lights.
    """
    loop = _light_loop(m, lights, positions, brdf, chunk)

    def per_light(index, radiances):
        images = tuple(_as_image(r) for r in radiances)
        return reduce_fn(index, images[0] if loop.single else images)

    return _scan_lights(loop, per_light, chunk, collect=False)


def render_each(m, lights, positions=None, brdf=hafmat_bsdf, chunk=1):
    """Each light's image on its own: the K terms that `render` sums.

    Args:
        m: Materials with leaves [..., H, W, C], or a tuple of them (same H x W).
        lights: PointLights or DirectionalLights with K lights.
        positions: as in `render`.
        brdf: as in `render_reduce`.
        chunk: lights per scan step, as in `render`.

    Returns:
        [K, ..., H, W, 3] linear radiance per light (a tuple of them when m is a tuple).
    """
    loop = _light_loop(m, lights, positions, brdf, chunk)

    def per_light(index, radiances):
        images = tuple(_as_image(r) for r in radiances)
        return images[0] if loop.single else images

    return _scan_lights(loop, per_light, chunk, collect=True)


def render(m, lights, positions=None, brdf=hafmat_bsdf, chunk=1):
    """Linear radiance of the materials under a set of lights, seen by the orthographic camera.

    Sums eq. 12 over the K lights in the loop of `render_reduce` (a `lax.scan` whose body
    evaluates `chunk` lights; K need not be a multiple of it), so memory does not grow with K.
    Each light is evaluated on its own, not broadcast along a light axis: that keeps the backward
    pass free of reductions over lights, and it is rematerialised, so no per-light intermediate is
    kept. A `Bsdf` (`hafmat_bsdf`, `disney_bsdf`) is shaded on channel planes (`[..., H, W]`
    arrays, one per channel) through its grey-weight form `Bsdf.lobes`, which makes forward +
    backward several times faster on CPU; any other `brdf` callable is called on vectors.

    Args:
        m: Materials with leaves [..., H, W, C].
        lights: PointLights or DirectionalLights with K lights.
        positions: [..., H, W, 3] camera-space points, only used by PointLights; defaults to
            `pixel_positions(H, W)`.
        brdf: a `Bsdf` (`hafmat_bsdf`, the default, or `disney_bsdf`) or any function
            `brdf(m, wi, wo) -> [..., 3]`.
        chunk: number of lights per scan iteration (a positive int): the scan's unroll. On CPU,
            1 is fastest for forward + backward (unrolled lights fuse into larger kernels that
            recompute more in the backward pass); 2 is ~13% faster for the forward pass alone
            (bench/README.md).

    Returns:
        [..., H, W, 3] linear radiance (the broadcast batch shape of the material maps).
    """
    if not hasattr(m, "normal"):
        raise ValueError(f"m must be Materials, got {type(m).__name__} (see render_reduce)")
    loop = _light_loop(m, lights, positions, brdf, chunk)
    # Summed as channel planes (plane path) and stacked once at the end.
    total = _scan_lights(loop, lambda index, radiances: radiances[0], chunk, collect=False)
    return _as_image(total)


__all__ = ["pixel_positions", "render", "render_each", "render_reduce", "shade"]
