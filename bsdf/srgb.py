"""The sRGB transfer curve (IEC 61966-2-1, piecewise: linear toe, 2.4 power;
docs/conventions.md)."""

import jax.numpy as jnp

from bsdf import vec

SRGB_LINEAR_KNEE = 0.0031308
SRGB_ENCODED_KNEE = 0.04045


def srgb_to_linear(x):
    """The IEC 61966-2-1 sRGB decoding curve (piecewise: linear toe, 2.4 power).

    Args:
        x: array of sRGB-encoded values (nominally in [0, 1]).

    Returns:
        array of the same shape, linear.
    """
    x = jnp.asarray(x)
    power = vec.safe_pow((x + 0.055) / 1.055, 2.4)
    return jnp.where(x <= SRGB_ENCODED_KNEE, x / 12.92, power)


def linear_to_srgb(x):
    """The IEC 61966-2-1 sRGB encoding curve; clamps to [0, 1] first.

    Args:
        x: array of linear values.

    Returns:
        array of the same shape in [0, 1], sRGB-encoded.
    """
    x = jnp.clip(jnp.asarray(x), 0.0, 1.0)
    power = 1.055 * vec.safe_pow(x, 1.0 / 2.4) - 0.055
    return jnp.where(x <= SRGB_LINEAR_KNEE, 12.92 * x, power)
