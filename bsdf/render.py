"""Shading (eq. 12) and rendering under many lights.

Conventions (DESIGN §3): orthographic camera, `wo = (0, 0, 1)` at every pixel; pixel (i, j) of an
H x W image sits at `(2(j + 0.5)/W - 1, 1 - 2(i + 0.5)/H, 0)`. `render` sums lights inside a
`lax.scan`, each light rematerialised in the backward pass, so neither the forward nor the backward
pass holds per-light intermediates for more than one chunk of lights, whatever the light count.
"""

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
        brdf: `brdf(m, wi, wo) -> [..., 3]`, `hafmat_bsdf` or `disney_bsdf`.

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


def _generic_light_radiance(m, is_point, positions, view, brdf):
    """One light's radiance `shade(...)` for any `brdf(m, wi, wo)`: [..., H, W, 3]."""

    def light_radiance(light):
        if is_point:
            wi, irradiance = lights_lib.point_light_incidence(*light, positions)
        else:
            wi, irradiance = lights_lib.directional_light_incidence(*light)
        return shade(m, wi, view, irradiance, brdf)

    return light_radiance


def _plane_light_radiance(m, is_point, positions, view, lobes):
    """One light's radiance on channel planes for a BSDF's grey-weight form `lobes`.

    Eq. 12 with `f_r = d * diffuse + specular` (disney.hafmat_lobes / disney_lobes): every
    quantity is a whole [..., H, W] plane, so the forward and backward passes of one light are
    elementwise and XLA fuses them into a few kernels (the vector form's narrow minor axes split
    its backward pass into hundreds). Returns a function of one light -> a plane per channel.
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


def render(m, lights, positions=None, brdf=hafmat_bsdf, chunk=1):
    """Linear radiance of the materials under a set of lights, seen by the orthographic camera.

    Sums eq. 12 over the K lights in a `lax.scan` whose body evaluates `chunk` lights (the scan is
    unrolled `chunk` times; K need not be a multiple of it), so memory does not grow with K. Each
    light is evaluated on its own, not broadcast along a light axis: that keeps the backward pass
    free of reductions over lights, and it is rematerialised, so no per-light intermediate is kept.
    For `hafmat_bsdf` and `disney_bsdf` the shading runs on channel planes (`[..., H, W]` arrays,
    one per channel) through their grey-weight forms `disney.hafmat_lobes`/`disney_lobes`, which
    makes forward + backward several times faster on CPU; any other `brdf` is called on vectors.

    Args:
        m: Materials with leaves [..., H, W, C].
        lights: PointLights or DirectionalLights with K lights.
        positions: [..., H, W, 3] camera-space points, only used by PointLights; defaults to
            `pixel_positions(H, W)`.
        brdf: `brdf(m, wi, wo) -> [..., 3]`, `hafmat_bsdf` (default) or `disney_bsdf`, or any
            function of that signature.
        chunk: number of lights per scan iteration (a positive int): the scan's unroll. On CPU,
            1 is fastest for forward + backward (unrolled lights fuse into larger kernels that
            recompute more in the backward pass); 2 is ~13% faster for the forward pass alone
            (bench/README.md).

    Returns:
        [..., H, W, 3] linear radiance (the broadcast batch shape of the material maps).
    """
    _check_positive_int(chunk, "chunk")
    first, second = _light_arrays(lights)
    normal = jnp.asarray(m.normal)
    if normal.ndim < 3 or normal.shape[-1] != 3:
        raise ValueError(f"m.normal must have shape [..., H, W, 3], got {normal.shape}")
    dtype = jnp.result_type(*jax.tree_util.tree_leaves(m))
    is_point = isinstance(lights, lights_lib.PointLights)
    if is_point and positions is None:
        positions = pixel_positions(normal.shape[-3], normal.shape[-2]).astype(dtype)
    # By identity: `brdf` may be any callable, hashable or not.
    lobes = next((form for known, form in disney.LOBES.items() if known is brdf), None)
    if lobes is None:
        view = jnp.asarray(VIEW_DIRECTION, dtype=dtype)
        light_radiance = _generic_light_radiance(m, is_point, positions, view, brdf)
    else:
        light_radiance = _plane_light_radiance(m, is_point, positions, VIEW_DIRECTION, lobes)

    # Rematerialised in the backward pass, so the only per-light residual is the light itself.
    light_radiance = jax.checkpoint(light_radiance)
    one_light = tuple(jax.ShapeDtypeStruct(a.shape[1:], a.dtype) for a in (first, second))
    output = jax.eval_shape(light_radiance, one_light)
    zeros = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), output)
    total, _ = lax.scan(
        lambda acc, light: (jax.tree_util.tree_map(jnp.add, acc, light_radiance(light)), None),
        zeros,
        (first, second),
        unroll=chunk,
    )
    return total if lobes is None else jnp.stack(total, axis=-1)


__all__ = ["pixel_positions", "render", "shade"]
