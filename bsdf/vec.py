"""Numerically safe vector math, in one place.

Every helper here is finite in value *and* gradient (first and second order) for every finite
input, including zero vectors and zero arguments, so the shader never makes NaN/inf in the backward
pass. The pattern is the "double where": the unsafe operation only ever sees a benign argument and
the outer `jnp.where` picks the intended value, so the discarded branch adds an exact zero gradient.

All vector helpers work on the last axis and keep it (`[..., 3] -> [..., 1]`), so results broadcast
against per-channel arrays without reshaping.
"""

import functools

import jax
import jax.numpy as jnp
from jax import lax

# Squared lengths below this count as zero vectors: |x| < 1e-10 has no usable direction.
_TINY_SQUARED_LENGTH = 1e-20


def dot(a, b):
    """Dot product over the last axis.

    Args:
        a: [..., N] array.
        b: [..., N] array (broadcast against `a`).

    Returns:
        [..., 1] array.
    """
    a = jnp.asarray(a)
    b = jnp.asarray(b)
    if a.shape[-1:] == b.shape[-1:] == (3,):
        # Written out: XLA fuses it into the surrounding elementwise code, where a reduction over a
        # 3-wide minor axis would become its own (slow, materialised) kernel.
        return a[..., 0:1] * b[..., 0:1] + a[..., 1:2] * b[..., 1:2] + a[..., 2:3] * b[..., 2:3]
    return jnp.sum(a * b, axis=-1, keepdims=True)


def clamped_dot(a, b):
    """`max(a . b, 0)`: the cosine of an angle, zero below the horizon.

    Args:
        a: [..., N] array.
        b: [..., N] array (broadcast against `a`).

    Returns:
        [..., 1] array, >= 0.
    """
    return jnp.maximum(dot(a, b), 0.0)


def squared_length(x):
    """`|x|^2` over the last axis.

    Args:
        x: [..., N] array.

    Returns:
        [..., 1] array.
    """
    return dot(x, x)


def safe_rsqrt(x):
    """`1 / sqrt(x)` for x > 0, and 0 where x is (numerically) zero or negative.

    Args:
        x: array.

    Returns:
        array of the same shape; finite value and gradients everywhere.
    """
    positive = x > _TINY_SQUARED_LENGTH
    return jnp.where(positive, lax.rsqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_normalize(x):
    """`x / |x|` over the last axis; a zero vector maps to the zero vector.

    Args:
        x: [..., N] array.

    Returns:
        [..., N] array of unit length, or zeros where `|x|` is (numerically) zero.
    """
    return x * safe_rsqrt(squared_length(x))


def safe_normalize_and_inverse_square(x):
    """`x / |x|` and `1 / |x|^2` from one reciprocal square root (a point light's wi and falloff).

    Args:
        x: [..., N] array.

    Returns:
        (unit, inverse_square): [..., N] unit vectors and [..., 1] `1/|x|^2`; both zero where
        `|x|` is (numerically) zero.
    """
    inverse_length = safe_rsqrt(squared_length(x))
    return x * inverse_length, inverse_length * inverse_length


def safe_sqrt(x):
    """`sqrt(max(x, 0))` with a zero (not infinite) gradient at and below 0.

    Args:
        x: array.

    Returns:
        array of the same shape.
    """
    positive = x > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_div(numerator, denominator):
    """`numerator / denominator`, and 0 where the denominator is exactly 0.

    Args:
        numerator: array.
        denominator: array (broadcast against `numerator`).

    Returns:
        the broadcast quotient; finite value and gradients wherever the inputs are finite.
    """
    nonzero = denominator != 0.0
    return jnp.where(nonzero, numerator / jnp.where(nonzero, denominator, 1.0), 0.0)


def safe_pow(x, exponent):
    """`max(x, 0) ** exponent` for exponent > 0, with finite gradients at 0 (e.g. the sRGB curve).

    Args:
        x: array.
        exponent: positive Python float or array (broadcast against `x`).

    Returns:
        array of the broadcast shape; 0 where x <= 0.
    """
    positive = x > 0.0
    # exp(e log x) rather than jnp.power: XLA:CPU lowers a float power to a scalar libm call per
    # element, while exp and log are vectorised polynomials; the results agree to a few float32
    # ulps (bench/README.md `## step`: the sRGB curves made L_relit 0.6x as fast).
    return jnp.where(positive, jnp.exp(exponent * jnp.log(jnp.where(positive, x, 1.0))), 0.0)


def broadcast_channels(x, channels):
    """Repeat a `[..., 1]` array along its last axis (a grey value applied to every channel).

    Written as a concatenation rather than an implicit broadcast: its transpose in the backward
    pass is slicing, which XLA fuses into the surrounding code, where an implicit broadcast's
    transpose is a reduction over a narrow minor axis that becomes its own slow kernel on CPU.

    Args:
        x: [..., 1] array.
        channels: the number of channels C (a Python int).

    Returns:
        [..., C] array.
    """
    x = jnp.asarray(x)
    if channels == 1:
        return x
    return jnp.concatenate([x] * channels, axis=-1)


def planes(x):
    """Split a vector array into its channel planes (structure of arrays).

    Elementwise code on planes has an elementwise backward pass too: no reductions over, or
    broadcasts along, a narrow minor axis, which XLA cannot fuse into the surrounding kernels.

    Args:
        x: [..., N] array.

    Returns:
        tuple of N arrays [...].
    """
    x = jnp.asarray(x)
    return tuple(x[..., i] for i in range(x.shape[-1]))


def plane_dot(a, b):
    """Dot product of two vectors given as planes; components may be Python floats.

    A Python-float component of 0 drops its product and 1 keeps the other factor as is, so a dot
    with a constant axis (the view direction (0, 0, 1)) costs nothing.

    Args:
        a: sequence of N arrays (or Python floats), broadcast against each other.
        b: sequence of N arrays (or Python floats).

    Returns:
        the broadcast dot product.
    """
    terms = []
    for x, y in zip(a, b, strict=True):
        if isinstance(y, float):
            x, y = y, x  # the constant (if any) first
        if isinstance(x, float) and not isinstance(y, float):
            if x != 0.0:
                terms.append(y if x == 1.0 else x * y)
        else:
            terms.append(x * y)
    return sum(terms[1:], terms[0]) if terms else 0.0


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def clip_inward(x, low=0.0, high=1.0):
    """`clip(x, low, high)` whose gradient does not die at a bound but never pushes further out.

    Inside the range the gradient is the identity. Beyond a bound it passes only the part that
    moves `x` back toward the range under gradient descent (positive above `high`, negative below
    `low`) and is zero otherwise. A plain clip gives zero gradient outside, so a head that learns
    a correction on top of a base map would leave such pixels stuck; a straight-through clip
    passes every gradient, so a loss that wants a clipped pixel further out (e.g. darker than
    black) keeps pushing its value away without bound, invisibly, until it drags its neighbours
    (measured: SSS errors of 0.9 at a few pixels).

    Args:
        x: array of any shape.
        low, high: the bounds (Python floats).

    Returns:
        Same shape as `x`, values in [low, high].
    """
    return jnp.clip(x, low, high)


def _clip_inward_fwd(x, low, high):
    return jnp.clip(x, low, high), x


def _clip_inward_bwd(low, high, x, cotangent):
    inward = (
        ((x >= low) & (x <= high)) | ((x > high) & (cotangent > 0)) | ((x < low) & (cotangent < 0))
    )
    return (jnp.where(inward, cotangent, 0.0),)


clip_inward.defvjp(_clip_inward_fwd, _clip_inward_bwd)
