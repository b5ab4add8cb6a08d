"""Test-time refinement: correct predicted maps under the light estimated from the photo.

`hafmat_jax.lighting.estimate` fits the light that best re-renders a photo from its predicted
materials; `refine` then nudges the maps through a few low-dimensional corrections (21 numbers:
a smooth albedo gain and logit shifts of the scalar maps) that lower the re-render error under that
light, while a prior keeps them near the network's output. The light is held fixed, so the gauge
of the estimate (the albedo sets the scale) stands. docs/lighting.md has the measurements.
"""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import bsdf
from hafmat_jax import lighting
from hafmat_jax.errors import InputError
from hafmat_jax.metrics import masked_psnr
from hafmat_jax.schema import MAP_CHANNELS, MAP_NAMES, encoded_from_materials, materials_from_maps

DEFAULT_PRIOR_WEIGHT = 1e-3
DEFAULT_STEPS = 20
#: The single-channel maps, each corrected by one logit shift: roughness, specular, sss.
SHIFTED_MAPS = tuple(name for name in MAP_NAMES if MAP_CHANNELS[name] == 1)
#: Refinement stops that are not failures: converged, or used up its `steps`.
NORMAL_STOPS = (optx.RESULTS.successful, optx.RESULTS.nonlinear_max_steps_reached)
# Keeps the logit of a [0, 1] map finite where the network outputs exactly 0 or 1.
_LOGIT_EPS = 1e-4


class Refinement(NamedTuple):
    """Test-time refinement of the maps under an estimated light.

    Attributes:
        refined: the corrected maps, in the form given to `refine` (Materials or stored encodings).
        materials: the corrected shader-ready Materials ([H, W, C] leaves).
        render_before: [H, W, 3] sRGB re-render of the uncorrected maps, zero outside the mask.
        render_after: [H, W, 3] sRGB re-render of the corrected maps.
        psnr_before: masked PSNR (dB) against the photo before refinement.
        psnr_after: after.
        corrections: {"albedo": [6, 3] log-gain polynomial coefficients over (1, x, y, x^2, xy,
            y^2), "roughness", "specular", "sss": scalar logit shifts}.
        success: bool, the solver converged or used up its `steps` (a normal stop here).
        result: the optimistix RESULTS item.
        message: "" on success, else the solver's message.
        num_steps: solver steps taken.
    """

    refined: object
    materials: bsdf.Materials
    render_before: jnp.ndarray
    render_after: jnp.ndarray
    psnr_before: jnp.ndarray
    psnr_after: jnp.ndarray
    corrections: dict
    success: jnp.ndarray
    result: optx.RESULTS
    message: str
    num_steps: jnp.ndarray


def _logit(x):
    x = jnp.clip(x, _LOGIT_EPS, 1.0 - _LOGIT_EPS)
    return jnp.log(x) - jnp.log1p(-x)


def albedo_field_basis(height, width, dtype=jnp.float32):
    """The low-frequency albedo correction's basis over the image: (1, x, y, x^2, xy, y^2).

    Args:
        height: H.
        width: W.
        dtype: float dtype.

    Returns:
        [H, W, 6] with x, y the pixel positions of docs/conventions.md (in [-1, 1]).
    """
    positions = bsdf.pixel_positions(height, width).astype(dtype)
    x, y = positions[..., 0], positions[..., 1]
    return jnp.stack([jnp.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)


def zero_corrections(dtype=jnp.float32):
    """The corrections that change nothing: the solver's start (see `Refinement.corrections`)."""
    return {
        "albedo": jnp.zeros((6, 3), dtype),
        **{name: jnp.zeros((), dtype) for name in SHIFTED_MAPS},
    }


def apply_corrections(materials, corrections):
    """Corrected materials: albedo times `exp(field)`, logit shifts of roughness/specular/sss.

    Args:
        materials: Materials with [H, W, C] leaves.
        corrections: dict as in `Refinement.corrections` (all zeros: no change).

    Returns:
        Materials with the same shapes.
    """
    height, width = materials.normal.shape[:2]
    basis = albedo_field_basis(height, width, materials.diffuse.dtype)
    gain = jnp.exp(basis @ corrections["albedo"])  # [H, W, 3]
    shifted = {
        name: jax.nn.sigmoid(_logit(getattr(materials, name)) + corrections[name])
        for name in SHIFTED_MAPS
    }
    return materials._replace(diffuse=jnp.clip(materials.diffuse * gain, 0.0, 1.0), **shifted)


@functools.partial(jax.jit, static_argnames=("brdf", "steps"))
def _refine(materials, photo, mask, lights, prior_weight, *, brdf, steps):
    dtype = photo.dtype
    inside = (mask > 0.5).astype(dtype)
    data_weight = jnp.sqrt(inside / jnp.maximum(3.0 * jnp.sum(inside), 1.0))

    def rendered(corrections):
        corrected = apply_corrections(materials, corrections)
        return bsdf.linear_to_srgb(bsdf.render(corrected, lights, brdf=brdf)) * (mask > 0.5)

    def residuals(corrections, args):
        photo, prior_weight = args
        data = (data_weight * (rendered(corrections) - photo)).reshape(-1)
        prior = jnp.sqrt(prior_weight) * jnp.concatenate(
            [jnp.ravel(leaf) for leaf in jax.tree_util.tree_leaves(corrections)]
        )
        return jnp.concatenate([data, prior])

    zero = zero_corrections(dtype)
    solver = lighting.levenberg_marquardt(dtype)
    sol = optx.least_squares(
        residuals, solver, zero, (photo, prior_weight), max_steps=steps, throw=False
    )
    before, after = rendered(zero), rendered(sol.value)
    psnrs = masked_psnr(photo, before, mask), masked_psnr(photo, after, mask)
    outcome = (sol.value, sol.result, sol.stats["num_steps"])
    return outcome, apply_corrections(materials, sol.value), before, after, psnrs


def _materials_of_maps(maps):
    """Shader-ready Materials of the five stored-encoding maps (docs/conventions.md), or an
    InputError."""
    missing = [name for name in MAP_NAMES if name not in maps]
    if missing:
        raise InputError(f"maps lack {', '.join(missing)}")
    try:
        return materials_from_maps(
            {name: jnp.asarray(maps[name], jnp.float32) for name in MAP_NAMES}
        )
    except ValueError as error:
        raise InputError(f"maps: {error}") from None


def refine(
    materials_or_maps,
    photo,
    mask,
    estimate,
    *,
    steps=DEFAULT_STEPS,
    prior_weight=DEFAULT_PRIOR_WEIGHT,
    brdf=bsdf.hafmat_bsdf,
):
    """Test-time refinement: low-dimensional map corrections that lower the re-render error.

    Under the estimated light (held fixed, so the gauge of `estimate` stands), Levenberg-Marquardt
    minimises the masked sRGB MSE of the re-render against the photo plus
    `prior_weight * |corrections|^2`, the prior added as extra residuals. The corrections are a
    low-frequency albedo gain `exp(a . (1, x, y, x^2, xy, y^2))` per channel (18 numbers) and
    logit shifts of roughness, specular and sss (3 numbers). The solver starts at zero
    corrections and accepts only steps that lower the objective, so the PSNR cannot drop.

    Args:
        materials_or_maps: bsdf.Materials ([H, W, C] or [1, H, W, C] leaves) or a mapping of the
            five stored-encoding maps (docs/conventions.md: normal (n+1)/2, sRGB diffuse, ...).
        photo: [H, W, 3] sRGB in [0, 1].
        mask: [H, W, 1].
        estimate: the `lighting.Estimate` of `lighting.estimate` for these materials and photo.
        steps: Levenberg-Marquardt steps at most.
        prior_weight: weight of the prior (>= 0): larger keeps the maps nearer the input.
        brdf: the BSDF.

    Returns:
        Refinement; `refined` has the input's form (stored encodings for maps; the normal map,
        which is not corrected, is handed back as given).

    Raises:
        InputError: bad shapes or arguments, as for `lighting.estimate`.
    """
    is_maps = isinstance(materials_or_maps, Mapping)
    materials = _materials_of_maps(materials_or_maps) if is_maps else materials_or_maps
    if not isinstance(estimate, lighting.Estimate):
        raise InputError(f"estimate must be an Estimate, got {type(estimate).__name__}")
    steps = lighting.check_int(steps, "steps")
    if not (isinstance(prior_weight, numbers.Real) and 0.0 <= prior_weight < math.inf):
        raise InputError(f"prior_weight must be a finite number >= 0, got {prior_weight!r}")
    materials = lighting.check_materials(materials)
    photo, mask = lighting.check_photo_and_mask(photo, mask, materials.normal.shape[:2])
    dtype = materials.normal.dtype
    lights = jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, dtype), lighting.estimate_lights(estimate)
    )
    outcome, refined_materials, before, after, (psnr_before, psnr_after) = _refine(
        materials,
        photo.astype(dtype),
        mask.astype(dtype),
        lights,
        jnp.asarray(prior_weight, dtype),
        brdf=brdf,
        steps=steps,
    )
    corrections, result, num_steps = outcome
    refined = refined_materials
    if is_maps:
        encoded = encoded_from_materials(refined_materials)
        refined = {**materials_or_maps, "diffuse": encoded["diffuse"]}
        refined.update({name: encoded[name] for name in SHIFTED_MAPS})
        refined = {name: np.asarray(value) for name, value in refined.items()}
    return Refinement(
        refined=refined,
        materials=refined_materials,
        render_before=before,
        render_after=after,
        psnr_before=psnr_before,
        psnr_after=psnr_after,
        corrections=corrections,
        success=(result == NORMAL_STOPS[0]) | (result == NORMAL_STOPS[1]),
        result=result,
        message=lighting.solver_message(result, NORMAL_STOPS),
        num_steps=num_steps,
    )


__all__ = [
    "DEFAULT_PRIOR_WEIGHT",
    "Refinement",
    "albedo_field_basis",
    "apply_corrections",
    "refine",
    "zero_corrections",
]
