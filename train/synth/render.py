"""Shading of one view: the photo over its HDRI backdrop and the six relit ground-truth images.

Everything is `bsdf.render` (the HAFMat BSDF) of the GT maps *as written*, i.e. after the 8-bit
quantisation of their PNGs, so anyone can re-render the relit images from the files and meta.json.
Body pixels are shaded in fixed-size blocks so the jitted renderer compiles once per process.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

import bsdf
from hafmat_jax.schema import ENVMAP_NAMES, IMAGE, MAP_CHANNELS, MAP_NAMES, RELIT_NAMES, relit_name

BLOCK = 2048  # body pixels shaded per call of the jitted renderer
# Where each material map lies in the stacked [N, 9] encodings (MAP_NAMES order).
_OFFSETS = tuple(itertools.accumulate((MAP_CHANNELS[name] for name in MAP_NAMES), initial=0))

_to_srgb = jax.jit(bsdf.linear_to_srgb)


def quantise(image: np.ndarray) -> np.ndarray:
    """The float32 values an 8-bit PNG of `image` decodes to (hafmat_jax.io round trip)."""
    return (np.rint(np.clip(image, 0, 1) * 255).astype(np.float32) / np.float32(255)).astype(
        np.float32
    )


def _each_light(m: bsdf.Materials, lights: bsdf.DirectionalLights) -> jnp.ndarray:
    """[K, N, 3] radiance of each of K directional lights on N pixels ([N, 1, C] maps)."""

    def one(direction, radiance):
        return bsdf.render(m, bsdf.DirectionalLights(direction[None], radiance[None]))[:, 0]

    return jax.vmap(one)(lights.direction, lights.radiance)


@jax.jit
def shade_block(
    encoded, positions, environment_lights, point_lights, environment_visibility, point_visibility
):
    """sRGB of body pixels under the photo's HDRI, the five relit environments and the point light.

    Each light's contribution is weighted by the pixel's visibility toward it (`shadows`): all
    ones render without shadows.

    Args:
        encoded: [N, 9] stored GT encodings (MAP_NAMES order: normal 3, diffuse 3, roughness,
            specular, sss).
        positions: [N, 3] camera-space pixel positions (only the point light uses them).
        environment_lights: DirectionalLights with [6, K, 3] leaves: the photo's, then real_1..4
            and syn (one vmapped render compiles once for all six).
        point_lights: PointLights of relit_point.
        environment_visibility: [6, N, K] visibility of each pixel toward each environment light.
        point_visibility: [N] visibility toward the point light.

    Returns:
        [7, N, 3] sRGB in [0, 1]: the photo, then RELIT_NAMES in order (the point light, then
        ENVMAP_NAMES).
    """
    m = bsdf.materials_from_encoded(
        *(encoded[:, None, start:end] for start, end in itertools.pairwise(_OFFSETS))
    )
    under_environments = jax.vmap(
        lambda lights, visibility: jnp.einsum("knc,nk->nc", _each_light(m, lights), visibility)
    )(environment_lights, environment_visibility)
    under_point = bsdf.render(m, point_lights, positions=positions[:, None], brdf=bsdf.hafmat_bsdf)
    under_point = under_point[:, 0] * point_visibility[:, None]
    radiance = jnp.concatenate([under_environments[:1], under_point[None], under_environments[1:]])
    return bsdf.linear_to_srgb(radiance)


def render_view(
    maps: dict,
    mask: np.ndarray,
    photo_lights,
    relit_lights,
    background: np.ndarray,
    visibility: tuple[np.ndarray, np.ndarray] | None = None,
):
    """The photo and the six relit images of one view from its (quantised) GT maps.

    Args:
        maps: GT maps in stored encodings, already quantised as written.
        mask: [H, W] bool.
        photo_lights: DirectionalLights of the photo's HDRI.
        relit_lights: dict RELIT_NAMES -> lights (relight.lights_from_meta).
        background: [H, W, 3] linear backdrop of the photo.
        visibility: (environment [6, N, K], point [N]) visibilities of the N body pixels (row-major
            `mask` order) toward the photo's lights, real_1..4 and syn, and the point light
            (`shadows`); None renders without shadows.

    Returns:
        dict "image" and "relit_NAME" -> [H, W, 3] sRGB.
    """
    size = mask.shape[0]
    encoded = np.concatenate([maps[name] for name in MAP_NAMES], axis=-1)[mask]
    positions = np.asarray(bsdf.pixel_positions(size, size), np.float32)[mask]
    count = len(encoded)
    padded = max(BLOCK, -(-count // BLOCK) * BLOCK)
    encoded = np.concatenate([encoded, np.zeros((padded - count, _OFFSETS[-1]), np.float32)])
    positions = np.concatenate([positions, np.zeros((padded - count, 3), np.float32)])
    environments = [photo_lights] + [relit_lights[name] for name in ENVMAP_NAMES]
    environment_lights = jax.tree.map(lambda *leaves: jnp.stack(leaves), *environments)
    lights_per_environment = environment_lights.direction.shape[1]
    if visibility is None:
        environment_visibility = np.ones((len(environments), count, lights_per_environment))
        point_visibility = np.ones(count)
    else:
        environment_visibility, point_visibility = visibility
    environment_visibility = np.concatenate(
        [
            environment_visibility,
            np.ones((len(environments), padded - count, lights_per_environment)),
        ],
        axis=1,
    ).astype(np.float32)
    point_visibility = np.concatenate([point_visibility, np.ones(padded - count)]).astype(
        np.float32
    )
    blocks = [
        shade_block(
            encoded[k : k + BLOCK],
            positions[k : k + BLOCK],
            environment_lights,
            relit_lights["point"],
            environment_visibility[:, k : k + BLOCK],
            point_visibility[k : k + BLOCK],
        )
        for k in range(0, padded, BLOCK)
    ]
    shaded = np.concatenate([np.asarray(b) for b in blocks], axis=1)[:, :count]
    photo = np.array(_to_srgb(jnp.asarray(background, jnp.float32)))
    photo[mask] = shaded[0]
    out = {IMAGE: photo}
    for k, name in enumerate(RELIT_NAMES):
        relit = np.zeros((size, size, 3), np.float32)
        relit[mask] = shaded[k + 1]
        out[relit_name(name)] = relit
    return out
