"""The masked PSNR of Table 1 (docs/training.md#metrics), also the self-consistency score of light
estimation.

One definition serves both readers: `train.experiments.evaluate` scores stored [0, 1] encodings (and
sRGB relit images) per image in float64 NumPy, while `hafmat_jax.lighting` and `hafmat_jax.refine`
score re-renders inside jitted, differentiated solvers. The function picks its array library from
its inputs, so the formula is written once.
"""

import jax
import jax.numpy as jnp
import numpy as np

from hafmat_jax.errors import InputError

PSNR_CAP = 100.0
"""PSNR of identical images is infinite; capped so that means stay finite (MSE floor 1e-10)."""

_MSE_FLOOR = 10.0 ** (-PSNR_CAP / 10.0)


def masked_psnr(reference, estimate, mask):
    """PSNR in dB over the masked pixels of two [0, 1] images (data range 1), capped at PSNR_CAP.

    `min(PSNR_CAP, -10 log10(max(mse, 1e-10)))`, with `mse` the mean of
    `(clip(reference, 0, 1) - clip(estimate, 0, 1))^2` over the C channels of the pixels whose mask
    is > 0.5 (docs/training.md#metrics: per image, on the stored encodings; relit images sRGB,
    clamped).

    NumPy inputs are scored in float64 and give a Python float (Table 1). JAX arrays give a 0-d
    array in their dtype; then the function is jit-able and differentiable (light estimation).

    Args:
        reference: [H, W, C] ground truth (or the photo).
        estimate: [H, W, C] prediction (or the re-render).
        mask: [H, W, 1] or [H, W]; pixels with mask > 0.5 count.

    Returns:
        The PSNR of the masked pixels: a float (NumPy inputs) or a 0-d JAX array.

    Raises:
        InputError: the mask selects no pixel (checked wherever the mask is not traced; under
            jit an empty mask scores PSNR_CAP).
    """
    use_jax = any(isinstance(array, jax.Array) for array in (reference, estimate, mask))
    xp = jnp if use_jax else np
    if not use_jax:
        reference = np.asarray(reference, np.float64)
        estimate = np.asarray(estimate, np.float64)
    mask = xp.asarray(mask)
    inside = mask.reshape(*mask.shape[:2], 1) > 0.5
    if not isinstance(inside, jax.core.Tracer) and not bool(xp.any(inside)):
        raise InputError("masked PSNR of an empty mask")
    error = xp.clip(reference, 0.0, 1.0) - xp.clip(estimate, 0.0, 1.0)
    weight = inside.astype(error.dtype)
    count = xp.sum(weight) * error.shape[-1]
    mse = xp.sum(weight * error**2) / xp.maximum(count, 1.0)
    psnr = xp.minimum(-10.0 * xp.log10(xp.maximum(mse, _MSE_FLOOR)), PSNR_CAP)
    return psnr if use_jax else float(psnr)
