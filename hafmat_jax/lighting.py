"""Light estimation of a photo from predicted materials (optimistix), and its exports.

A photo has no ground truth, but the predicted materials can be checked against it: fit the light
that best re-renders the photo from the materials (`estimate`), then compare the re-render with the
photo (its masked PSNR, `hafmat_jax.metrics.masked_psnr`, is the self-consistency score). The
light is exported as a small equirect map (`light_to_envmap`) or JSON (`light_to_json`);
`hafmat_jax.refine` then corrects the maps under it (test-time refinement).

Light models (both expressed in camera space, docs/conventions.md, and both rendered with the whole
`bsdf` BSDF, diffuse, subsurface and specular):

- `"sh9"`: radiance `L(w) = sum_k c_k Y_k(w)` with [9, 3] coefficients `c` in `bsdf.sh9_basis`
  order. The shading integral of eq. 12 is a fixed quadrature over `num_samples` Fibonacci
  directions on the sphere (`bsdf.lights.fibonacci_sphere`), each weighted by its solid angle
  `4 pi / num_samples`; the render is linear in `c`, so the fit is a linear least-squares problem.
- `"dirs"`: `num_dirs` fixed directional lights on a Fibonacci sphere with non-negative RGB
  intensities, `softplus(raw)` of the solver's unknowns (a smooth map, so no light gets stuck at
  the zero-gradient point a squaring parameterisation has).

Gauge: a photo only fixes the product of albedo and light. The materials are taken as given (the
masked mean linear albedo, `Estimate.albedo_mean`, sets the scale) and the light absorbs every
overall exposure; scaling the albedo by s scales the estimated light by 1/s.
"""

from __future__ import annotations

import functools
import math
import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import bsdf
from bsdf import envmap as envmap_lib
from bsdf.lights import fibonacci_sphere
from hafmat_jax.errors import InputError
from hafmat_jax.metrics import masked_psnr
from hafmat_jax.schema import MAP_CHANNELS

MODELS = ("sh9", "dirs")
DEFAULT_NUM_DIRS = 32
DEFAULT_NUM_SAMPLES = 256
DEFAULT_MAX_STEPS = 64
# Weight of the "dirs" model's ridge on its raw parameters (see `_fit`), against a data term whose
# squares are averaged over pixels: small enough to bias a lit light by ~1e-4 of its value.
DIRS_RIDGE = 1e-7

# Photo pixels this close to 1 in any channel are clipped highlights: their linear value is
# unknown, so they are left out of the light fit (they still count in the PSNR).
SATURATED = 0.999


class Estimate(NamedTuple):
    """The light fitted to a photo.

    Attributes:
        light: [9, 3] SH radiance coefficients ("sh9") or [K, 3] directional intensities ("dirs").
        directions: [K, 3] unit directions of the "dirs" lights; None for "sh9".
        model: "sh9" or "dirs".
        num_samples: the SH quadrature's sample count (the "sh9" render model); 0 for "dirs".
        render: [H, W, 3] sRGB re-render under the light, zero outside the mask.
        psnr: masked PSNR (dB) of `render` against the photo (sRGB, clamped to [0, 1]).
        albedo_mean: [3] masked mean linear albedo: the gauge the light's scale is tied to.
        success: bool, the solver converged.
        result: the optimistix RESULTS item.
        message: "" on success, else what went wrong in the user's terms (`fit_message`).
        num_steps: solver steps taken.
    """

    light: jnp.ndarray
    directions: jnp.ndarray | None
    model: str
    num_samples: int
    render: jnp.ndarray
    psnr: jnp.ndarray
    albedo_mean: jnp.ndarray
    success: jnp.ndarray
    result: optx.RESULTS
    message: str
    num_steps: jnp.ndarray


# --------------------------------------------------------------------------------------------
# The light models


def _unit_lights(directions):
    """Unit white directional lights toward `directions` ([K, 3])."""
    return bsdf.DirectionalLights(direction=directions, radiance=jnp.ones_like(directions))


def sh9_basis_renders(materials, num_samples=DEFAULT_NUM_SAMPLES, brdf=bsdf.hafmat_bsdf):
    """Renders under each SH-9 basis radiance: the "sh9" model is `einsum(basis, coeffs)`.

    `B_k = sum_s T(w_s) Y_k(w_s) 4 pi / num_samples`, the eq. 12 integral of the basis radiance
    `Y_k` by a fixed quadrature over Fibonacci directions `w_s` (T: the radiance reflected from
    a unit light at w_s), folded over the lights by `bsdf.render_reduce` (memory [9, H, W, 3]).

    Args:
        materials: Materials with [H, W, C] leaves.
        num_samples: quadrature directions (a static int).
        brdf: `brdf(m, wi, wo)`, `bsdf.hafmat_bsdf` by default.

    Returns:
        [9, H, W, 3] linear radiance per basis function.
    """
    dtype = jnp.result_type(*jax.tree_util.tree_leaves(materials))
    directions = jnp.asarray(fibonacci_sphere(num_samples), dtype)
    weights = envmap_lib.sh9_basis(directions) * (4.0 * math.pi / num_samples)  # [S, 9]
    return bsdf.render_reduce(
        materials,
        _unit_lights(directions),
        lambda k, radiance: weights[k][:, None, None, None] * radiance,
        brdf=brdf,
    )


def dirs_renders(materials, directions, brdf=bsdf.hafmat_bsdf):
    """Renders under each unit white directional light.

    Args:
        materials: Materials with [H, W, C] leaves.
        directions: [K, 3] unit directions toward the lights.
        brdf: the BSDF.

    Returns:
        [K, H, W, 3] linear radiance per light.
    """
    dtype = jnp.result_type(*jax.tree_util.tree_leaves(materials))
    return bsdf.render_each(materials, _unit_lights(jnp.asarray(directions, dtype)), brdf=brdf)


def render_sh9(materials, coeffs, num_samples=DEFAULT_NUM_SAMPLES, brdf=bsdf.hafmat_bsdf):
    """Linear render under SH-9 radiance coefficients: the "sh9" model of `estimate`.

    Args:
        materials: Materials with [H, W, C] leaves.
        coeffs: [9, 3] radiance coefficients (`bsdf.sh9_project` order).
        num_samples: quadrature directions.
        brdf: the BSDF.

    Returns:
        [H, W, 3] linear radiance.
    """
    basis = sh9_basis_renders(materials, num_samples, brdf)
    return jnp.einsum("khwc,kc->hwc", basis, jnp.asarray(coeffs, basis.dtype))


def sh9_lights(coeffs, num_samples=DEFAULT_NUM_SAMPLES):
    """SH-9 radiance as the directional lights of its quadrature (same render as `render_sh9`).

    Args:
        coeffs: [9, 3] radiance coefficients.
        num_samples: quadrature directions.

    Returns:
        DirectionalLights with [num_samples, 3] leaves; a radiance may be negative where the SH
        series rings below zero (the model is linear, so that is still exact).
    """
    coeffs = jnp.asarray(coeffs)
    directions = jnp.asarray(fibonacci_sphere(num_samples), coeffs.dtype)
    radiance = envmap_lib.sh9_basis(directions) @ coeffs * (4.0 * math.pi / num_samples)
    return bsdf.DirectionalLights(direction=directions, radiance=radiance)


def estimate_lights(estimate):
    """The estimated light as `bsdf.DirectionalLights` (the exact render model of `estimate`).

    Args:
        estimate: an Estimate.

    Returns:
        DirectionalLights: the SH quadrature ("sh9") or the K fitted lights ("dirs").
    """
    if estimate.model == "sh9":
        return sh9_lights(estimate.light, estimate.num_samples)
    return bsdf.DirectionalLights(direction=estimate.directions, radiance=estimate.light)


# --------------------------------------------------------------------------------------------
# Input checks and solver helpers (shared with hafmat_jax.refine)


def _concrete(x):
    """A NumPy copy of `x`, or None while it is being traced (value checks then do not apply)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _squeeze_batch(array, name, channels):
    """[1, H, W, C] or [H, W, C] (or [H, W] when channels is 1) -> [H, W, C]."""
    array = jnp.asarray(array)
    if array.ndim == 4 and array.shape[0] == 1:
        array = array[0]
    if array.ndim == 2 and channels == 1:
        array = array[..., None]
    if array.ndim != 3 or array.shape[-1] != channels:
        raise InputError(f"{name} must have shape [H, W, {channels}], got {tuple(array.shape)}")
    return array


def check_materials(materials):
    """Materials as [H, W, C] leaves of one size and one float dtype, or an InputError.

    A [1, H, W, C] batch is squeezed; the error names the bad map.
    """
    if not isinstance(materials, bsdf.Materials):
        raise InputError(f"materials must be bsdf.Materials, got {type(materials).__name__}")
    leaves = {}
    for name, channels in MAP_CHANNELS.items():
        leaves[name] = _squeeze_batch(getattr(materials, name), f"materials.{name}", channels)
    shapes = {leaf.shape[:2] for leaf in leaves.values()}
    if len(shapes) != 1:
        raise InputError(f"materials maps disagree on their size: {sorted(shapes)}")
    dtype = jnp.result_type(*leaves.values(), jnp.float32)
    return bsdf.Materials(**{k: v.astype(dtype) for k, v in leaves.items()})


def check_photo_and_mask(photo, mask, size):
    """The photo as [H, W, 3] and the mask as [H, W, 1], both of the materials' `size` (H, W).

    Outside jit the values are checked too: an empty mask, or a photo that is non-finite, outside
    [0, 1] or black inside the mask, is an InputError.
    """
    photo = _squeeze_batch(photo, "photo", 3)
    mask = _squeeze_batch(mask, "mask", 1)
    for name, array in (("photo", photo), ("mask", mask)):
        if array.shape[:2] != size:
            raise InputError(f"{name} is {array.shape[:2]} but the materials are {size}")
    photo_values, mask_values = _concrete(photo), _concrete(mask)
    inside = None
    if mask_values is not None:
        inside = mask_values[..., 0] > 0.5
        if not inside.any():
            raise InputError("mask is empty: no pixel above 0.5 to fit the light to")
    if photo_values is not None:
        if not np.all(np.isfinite(photo_values)):
            raise InputError("photo has non-finite pixels")
        if photo_values.min() < 0.0 or photo_values.max() > 1.0:
            raise InputError("photo must be sRGB in [0, 1]")
        region = photo_values if inside is None else photo_values[inside]
        if region.max() <= 0.0:
            raise InputError("photo is black inside the mask: there is no light to estimate")
    return photo, mask


def check_int(value, name, minimum=1):
    """`value` as an int, or an InputError naming the argument when it is no integer >= minimum."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise InputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _fit_weights(photo, mask):
    """[H, W, 1] residual weights: 1/N on unsaturated masked pixels (N of them), else 0."""
    saturated = jnp.any(photo >= SATURATED, axis=-1, keepdims=True)
    valid = jnp.logical_and(mask > 0.5, jnp.logical_not(saturated)).astype(photo.dtype)
    return jax.lax.stop_gradient(valid / jnp.maximum(jnp.sum(valid), 1.0))


def _inverse_softplus(x):
    return x + jnp.log(-jnp.expm1(-x))


def levenberg_marquardt(dtype):
    """The Levenberg-Marquardt solver of the fits, relative and absolute tolerance sqrt(eps)."""
    tolerance = float(np.sqrt(np.finfo(dtype).eps))
    return optx.LevenbergMarquardt(rtol=tolerance, atol=tolerance)


def solver_message(result, normal_stops=(optx.RESULTS.successful,)):
    """'' when `result` is one of `normal_stops` (or traced), else the solver's message."""
    try:
        if any(bool(result == stop) for stop in normal_stops):
            return ""
        return optx.RESULTS[result]
    except jax.errors.ConcretizationTypeError:
        return ""


#: What a failed light fit says, by optimistix outcome (others: `_OTHER_FAILURE`). Pairs, not a
#: dict: RESULTS items are not hashable.
_FAILURES = (
    (optx.RESULTS.nonlinear_max_steps_reached, "light fit did not converge in {max_steps}"),
    (optx.RESULTS.nonlinear_divergence, "light fit diverged after {num_steps}"),
    (
        optx.RESULTS.singular,
        "light fit stopped after {num_steps}: the fit is degenerate "
        "(too few lit pixels in the mask?)",
    ),
)
_OTHER_FAILURE = "light fit failed after {num_steps}"


def _steps(count) -> str:
    count = int(count)
    return f"{count} step" if count == 1 else f"{count} steps"


def fit_message(result, num_steps, max_steps) -> str:
    """The outcome of a light fit in the user's terms: '' when it converged (or while traced).

    The solver's own wording (optimistix's `RESULTS` text, which speaks of `max_steps` and lineax
    solvers) never reaches the user; a fit that ran out of steps says how many it had, so the
    caller can name its flag to raise them (`hafmat predict --light-steps`).

    Args:
        result: the optimistix RESULTS item of the solve.
        num_steps: the steps it took.
        max_steps: the step limit it ran under.

    Returns:
        e.g. "light fit did not converge in 64 steps", or "".
    """
    try:
        if bool(result == optx.RESULTS.successful):
            return ""
        template = next((text for item, text in _FAILURES if bool(result == item)), _OTHER_FAILURE)
        return template.format(num_steps=_steps(num_steps), max_steps=_steps(max_steps))
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerIntegerConversionError):
        return ""


def ran_out_of_steps(estimate) -> bool:
    """True when a light fit stopped at its step limit (more steps may let it converge)."""
    try:
        return bool(estimate.result == optx.RESULTS.nonlinear_max_steps_reached)
    except jax.errors.ConcretizationTypeError:
        return False


# --------------------------------------------------------------------------------------------
# estimate


def _masked_mean(values, mask):
    inside = (mask > 0.5).astype(values.dtype)
    return jnp.sum(values * inside, axis=(0, 1)) / jnp.maximum(jnp.sum(inside), 1.0)


def _scalar_fit(renders_sum, target, weights):
    """Per-channel s minimising sum w (s R - P)^2: [3] (a starting point for the solver)."""
    numerator = jnp.sum(weights * renders_sum * target, axis=(0, 1))
    denominator = jnp.sum(weights * renders_sum**2, axis=(0, 1))
    return numerator / jnp.maximum(denominator, jnp.finfo(target.dtype).tiny)


@functools.partial(
    jax.jit, static_argnames=("model", "num_dirs", "num_samples", "brdf", "max_steps")
)
def _fit(materials, photo, mask, *, model, num_dirs, num_samples, brdf, max_steps):
    """The jitted core of `estimate`: (light, directions, render, psnr, albedo mean, outcome)."""
    dtype = photo.dtype
    target = bsdf.srgb_to_linear(photo)
    weights = jnp.sqrt(_fit_weights(photo, mask))  # residuals carry sqrt so squares sum to w
    if model == "sh9":
        renders = sh9_basis_renders(materials, num_samples, brdf)
        directions = None

        def light_of(y):
            return y

        # Start from the constant (l = 0) light fitted in closed form.
        y0 = jnp.zeros((9, 3), dtype).at[0].set(_scalar_fit(renders[0], target, weights**2))
    else:
        directions = jnp.asarray(fibonacci_sphere(num_dirs), dtype)
        renders = dirs_renders(materials, directions, brdf)

        def light_of(y):
            return jax.nn.softplus(y)

        # Start from equal lights fitted in closed form (floored so softplus is invertible).
        level = _scalar_fit(jnp.sum(renders, axis=0), target, weights**2)
        level = jnp.maximum(level, 1e-3 * jnp.max(level) + jnp.finfo(dtype).tiny)
        y0 = jnp.broadcast_to(_inverse_softplus(level), (num_dirs, 3))

    def residuals(y, args):
        renders, target, weights = args
        rendered = jnp.einsum("khwc,kc->hwc", renders, light_of(y))
        data = (weights * (rendered - target)).reshape(-1)
        if model == "sh9":
            return data
        # A weak ridge toward the start gives every light a unique optimum: a light the photo
        # does not see (behind the body) stays put, and one that wants intensity 0 settles at
        # a finite raw value instead of drifting toward -inf, so the solver can converge.
        return jnp.concatenate([data, math.sqrt(DIRS_RIDGE) * (y - y0).reshape(-1)])

    solver = levenberg_marquardt(dtype)
    sol = optx.least_squares(
        residuals, solver, y0, (renders, target, weights), max_steps=max_steps, throw=False
    )
    light = light_of(sol.value)
    rendered = jnp.einsum("khwc,kc->hwc", renders, light)
    render = bsdf.linear_to_srgb(rendered) * (mask > 0.5)
    psnr = masked_psnr(photo, render, mask)
    outcome = (sol.result, sol.stats["num_steps"])
    return light, directions, render, psnr, _masked_mean(materials.diffuse, mask), outcome


def estimate(
    materials,
    photo,
    mask,
    *,
    model="sh9",
    num_dirs=DEFAULT_NUM_DIRS,
    num_samples=DEFAULT_NUM_SAMPLES,
    brdf=bsdf.hafmat_bsdf,
    max_steps=DEFAULT_MAX_STEPS,
):
    """Fit the light of a photo given its materials (optimistix Levenberg-Marquardt).

    Minimises `sum_p w_p |render_p(light) - srgb_to_linear(photo_p)|^2` over the light, with
    `w_p = 1/N` on the N masked (mask > 0.5), unsaturated pixels. Gradients flow to the photo and
    the materials through the solution (optimistix's implicit adjoint).

    Args:
        materials: bsdf.Materials with [H, W, C] (or [1, H, W, C]) leaves: unit normals, linear
            albedo.
        photo: [H, W, 3] (or [1, H, W, 3]) sRGB photo in [0, 1].
        mask: [H, W, 1] (or [H, W], [1, H, W, 1]) foreground mask.
        model: "sh9" (9 x 3 SH radiance coefficients) or "dirs" (`num_dirs` directional lights).
        num_dirs: K, the number of "dirs" lights on a Fibonacci sphere.
        num_samples: quadrature directions of the "sh9" model.
        brdf: the BSDF, `bsdf.hafmat_bsdf` (the losses' form) by default.
        max_steps: solver step limit (`hafmat predict --light-steps`).

    Returns:
        Estimate; a failed solve has `success` False and a `message` for the user (`fit_message`:
        e.g. "light fit did not converge in 64 steps").

    Raises:
        InputError: wrong shapes, an empty mask, a photo outside [0, 1] or black inside the mask.
    """
    if model not in MODELS:
        raise InputError(f"model must be one of {MODELS}, got {model!r}")
    num_dirs = check_int(num_dirs, "num_dirs")
    num_samples = check_int(num_samples, "num_samples")
    max_steps = check_int(max_steps, "max_steps")
    materials = check_materials(materials)
    photo, mask = check_photo_and_mask(photo, mask, materials.normal.shape[:2])
    dtype = materials.normal.dtype
    light, directions, render, psnr, albedo_mean, (result, num_steps) = _fit(
        materials,
        photo.astype(dtype),
        mask.astype(dtype),
        model=model,
        num_dirs=num_dirs,
        num_samples=num_samples,
        brdf=brdf,
        max_steps=max_steps,
    )
    return Estimate(
        light=light,
        directions=directions,
        model=model,
        num_samples=num_samples if model == "sh9" else 0,
        render=render,
        psnr=psnr,
        albedo_mean=albedo_mean,
        success=result == optx.RESULTS.successful,
        result=result,
        message=fit_message(result, num_steps, max_steps),
        num_steps=num_steps,
    )


# --------------------------------------------------------------------------------------------
# Exports of the light


def light_to_envmap(estimate, height=32):
    """The estimated light as a small equirect map (docs/conventions.md), for `hafmat relight
    --envmap`.

    "sh9": the SH radiance at each pixel, clamped at 0 (SH ringing). "dirs": each light spread
    over the pixels nearer to it than to any other light, at `intensity / cell solid angle`, so
    the map delivers the same irradiance to a surface facing the light.

    Args:
        estimate: an Estimate.
        height: H of the [H, 2H, 3] map.

    Returns:
        [H, 2H, 3] float32 NumPy linear radiance.
    """
    height = check_int(height, "height")
    directions = np.asarray(bsdf.envmap_directions(height, 2 * height), np.float64)
    if estimate.model == "sh9":
        basis = np.asarray(envmap_lib.sh9_basis(jnp.asarray(directions)), np.float64)
        radiance = basis @ np.asarray(estimate.light, np.float64)
    else:
        solid_angles = np.asarray(bsdf.envmap_solid_angles(height, 2 * height), np.float64)
        lights = np.asarray(estimate.directions, np.float64)
        nearest = np.argmax(directions @ lights.T, axis=-1)  # [H, 2H]
        cell_area = np.bincount(nearest.ravel(), solid_angles.ravel(), minlength=len(lights))
        per_pixel = np.asarray(estimate.light, np.float64) / np.maximum(cell_area, 1e-12)[:, None]
        radiance = per_pixel[nearest]
    return np.maximum(radiance, 0.0).astype(np.float32)


def light_to_json(estimate):
    """The estimate as a JSON-serialisable dict (light, model, solver outcome, gauge, PSNR).

    Args:
        estimate: an Estimate.

    Returns:
        dict of plain Python values.
    """
    entry = {
        "format": "hafmat-light/1",
        "model": estimate.model,
        "frame": "camera space: x right, y up, z toward the viewer",
        "psnr_db": float(estimate.psnr),
        "success": bool(estimate.success),
        "message": estimate.message,
        "num_steps": int(estimate.num_steps),
        "gauge": "albedo taken as given; the light absorbs the scale",
        "albedo_mean": np.asarray(estimate.albedo_mean, np.float64).tolist(),
    }
    if estimate.model == "sh9":
        entry["sh9_coefficients"] = np.asarray(estimate.light, np.float64).tolist()
        entry["sh9_order"] = [
            "Y00",
            "Y1-1 (y)",
            "Y10 (z)",
            "Y11 (x)",
            "Y2-2 (xy)",
            "Y2-1 (yz)",
            "Y20 (3z^2-1)",
            "Y21 (xz)",
            "Y22 (x^2-y^2)",
        ]
        entry["num_samples"] = estimate.num_samples
    else:
        entry["directions"] = np.asarray(estimate.directions, np.float64).tolist()
        entry["intensities"] = np.asarray(estimate.light, np.float64).tolist()
    return entry


__all__ = [
    "DEFAULT_MAX_STEPS",
    "DEFAULT_NUM_DIRS",
    "DEFAULT_NUM_SAMPLES",
    "MODELS",
    "Estimate",
    "dirs_renders",
    "estimate",
    "estimate_lights",
    "fit_message",
    "light_to_envmap",
    "light_to_json",
    "ran_out_of_steps",
    "render_sh9",
    "sh9_basis_renders",
    "sh9_lights",
]
