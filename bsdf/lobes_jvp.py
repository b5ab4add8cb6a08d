"""Tangents of the BSDF's grey weights (eq. 13-24), written out for `render`'s derivative rule.

`render` differentiates a `Bsdf` by a loop over lights that pushes the maps' tangents through each
light's shading (bsdf/render.py); JAX transposes that loop into the backward pass. For the paper's
two BSDFs the tangents through `hafmat_lobes` / `disney_lobes` come from the functions below,
not from `jax.jvp`: the same chain rule, but each reciprocal and square root is taken once and its
derivative reuses it (`d(1/v) = -(1/v)^2 dv`), where JAX's rule for a division divides again in the
tangent (and so in the backward pass, where XLA:CPU gives every such division with several users a
kernel of its own).

Each function mirrors one term of `bsdf.disney` (the same equation, clamps and floors) on `Dual`
numbers, a value and its tangent (None: zero). Derivatives at the clamps follow JAX's convention
for `jnp.maximum` / `jnp.clip` (1/2 at a tie), so every tangent equals `jax.jvp` of the term;
values may differ from `bsdf.disney`'s in the last bits (a product with a reciprocal for a
quotient), which only scales tangents. Shapes: any that broadcast ([..., H, W] planes in
`render`, with per-light values of shape [K, 1, ..., 1] or scalars).
"""

import math

import jax
import jax.numpy as jnp

from bsdf import disney, vec

_INV_PI = 1.0 / math.pi


def _add(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return a + b


def _scale(tangent, factor):
    return None if tangent is None else tangent * factor


def _tie_slope(x, bound, above):
    """d max(x, bound)/dx (`above`) or d min(x, bound)/dx: 1 on the free side, 1/2 at a tie."""
    free = x > bound if above else x < bound
    return jnp.where(free, 1.0, jnp.where(x == bound, 0.5, 0.0)).astype(jnp.result_type(x))


class Dual:
    """A value and its tangent (None: identically zero); +, -, * follow the chain rule.

    Attributes:
        value: array (or Python float) of the broadcast shape.
        tangent: array of a shape broadcasting against `value`, or None.
    """

    __slots__ = ("tangent", "value")

    def __init__(self, value, tangent=None):
        self.value = value
        self.tangent = tangent

    @staticmethod
    def _parts(x):
        return (x.value, x.tangent) if isinstance(x, Dual) else (x, None)

    def __add__(self, other):
        b, db = Dual._parts(other)
        return Dual(self.value + b, _add(self.tangent, db))

    __radd__ = __add__

    def __neg__(self):
        return Dual(-self.value, _scale(self.tangent, -1.0))

    def __sub__(self, other):
        b, db = Dual._parts(other)
        return Dual(self.value - b, _add(self.tangent, _scale(db, -1.0)))

    def __rsub__(self, other):
        return Dual(other - self.value, _scale(self.tangent, -1.0))

    def __mul__(self, other):
        b, db = Dual._parts(other)
        return Dual(self.value * b, _add(_scale(self.tangent, b), _scale(db, self.value)))

    __rmul__ = __mul__

    def unary(self, value, slope):
        """`f(self)` given `f(self.value)` and `f'(self.value)`."""
        return Dual(value, _scale(self.tangent, slope))


def reciprocal(x):
    """`1/x` and its tangent `-(1/x)^2 dx` from one division."""
    inverse = 1.0 / x.value
    return x.unary(inverse, -(inverse * inverse))


def maximum(x, floor):
    """`jnp.maximum(x, floor)` for a constant floor."""
    return x.unary(jnp.maximum(x.value, floor), _tie_slope(x.value, floor, above=True))


def clip_unit(x):
    """`jnp.clip(x, 0, 1)` (JAX's `minimum(1, maximum(0, x))`, so each bound ties at 1/2)."""
    low = _tie_slope(x.value, 0.0, above=True)
    high = _tie_slope(jnp.maximum(x.value, 0.0), 1.0, above=False)
    return x.unary(jnp.clip(x.value, 0.0, 1.0), low * high)


def sqrt(x):
    """`sqrt(x)` for x >= 1 (Lambda's argument, eq. 24), tangent `dx / (2 sqrt(x))`."""
    root = jnp.sqrt(x.value)
    return x.unary(root, 0.5 / root)


def safe_rsqrt(x):
    """`vec.safe_rsqrt(x)`: `1/sqrt(x)`, 0 (and a zero tangent) where x is (numerically) <= 0."""
    inverse = vec.safe_rsqrt(x.value)
    return x.unary(inverse, -0.5 * inverse * inverse * inverse)


def schlick_weight(cosine):
    """`(1 - x)^5` (eq. 15, 19, 20), tangent `-5 (1 - x)^4 dx`."""
    one_minus = 1.0 - cosine.value
    squared = one_minus * one_minus
    fourth = squared * squared
    return cosine.unary(fourth * one_minus, -5.0 * fourth)


def schlick_blend(at_normal, at_grazing, cosine):
    """`F0 + (F90 - F0)(1 - x)^5` (eq. 15, 19, 20), `disney.schlick_blend`."""
    return at_normal + (at_grazing - at_normal) * schlick_weight(cosine)


def half_vector_cosines(cos_in_signed, cos_out_signed, cos_in_out):
    """`h.wo` and `n.h` from the dot products (eq. 17), `disney.half_vector_cosines`."""
    inverse_length = safe_rsqrt(2.0 + 2.0 * cos_in_out)
    cos_half_out = clip_unit((1.0 + cos_in_out) * inverse_length)
    cos_normal_half = clip_unit((cos_in_signed + cos_out_signed) * inverse_length)
    return cos_half_out, cos_normal_half


def subsurface(fresnel_in, fresnel_out, cos_in, cos_out):
    """Lommel-Seeliger `f_sss / d` (eq. 18), `disney.subsurface`."""
    inverse_sum = reciprocal(maximum(cos_in + cos_out, disney.SUBSURFACE_COSINE_SUM_FLOOR))
    return (1.25 * _INV_PI) * (fresnel_in * fresnel_out * (inverse_sum - 0.5) + 0.5)


def ggx_alpha(roughness):
    """`alpha = max(1e-4, r^2)` (eq. 21, 24), `disney.ggx_alpha`."""
    return maximum(roughness * roughness, disney.ALPHA_FLOOR)


def ggx_distribution(roughness, cos_normal_half):
    """GGX `D_m` (eq. 21) in the cancellation-free form of `disney.ggx_distribution`."""
    alpha = ggx_alpha(roughness)
    alpha_squared = alpha * alpha
    cos_squared = cos_normal_half * cos_normal_half
    denominator = (1.0 - cos_normal_half) * (1.0 + cos_normal_half) + cos_squared * alpha_squared
    inverse = reciprocal(denominator)
    return alpha_squared * _INV_PI * (inverse * inverse)


def smith_lambda(alpha_squared, cosine):
    """`Lambda(w)` of eq. 24, `disney.smith_lambda`."""
    cos_squared = cosine * cosine
    inverse = reciprocal(maximum(cos_squared, disney.LAMBDA_COSINE_SQUARED_FLOOR))
    tan_squared = (1.0 - cos_squared) * inverse
    return 0.5 * (sqrt(1.0 + alpha_squared * tan_squared) - 1.0)


def smith_masking(roughness, cos_in, cos_out):
    """`G_m = G(wi) G(wo)` with the remapped roughness (eq. 22-24), `disney.smith_masking`."""
    alpha = ggx_alpha(0.5 * (roughness + 1.0))
    alpha_squared = alpha * alpha
    lambda_in = smith_lambda(alpha_squared, cos_in)
    lambda_out = smith_lambda(alpha_squared, cos_out)
    return reciprocal((1.0 + lambda_in) * (1.0 + lambda_out))


def _lobes(roughness, specular, sss, cos_in_signed, cos_out_signed, cos_in_out):
    """`disney._lobes` on duals: (visible, ni, no, diffuse weight, F_m D_m G_m), eq. 13-24."""
    visible = (cos_in_signed.value > 0.0) & (cos_out_signed.value > 0.0)
    cos_in = clip_unit(cos_in_signed)
    cos_out = clip_unit(cos_out_signed)
    cos_half_out, cos_normal_half = half_vector_cosines(cos_in_signed, cos_out_signed, cos_in_out)
    half_squared = cos_half_out * cos_half_out
    diffuse_90 = 0.5 + 2.0 * roughness * half_squared  # eq. 16
    base = _INV_PI * (
        schlick_blend(1.0, diffuse_90, cos_in) * schlick_blend(1.0, diffuse_90, cos_out)
    )  # eq. 14-15
    subsurface_90 = roughness * half_squared  # eq. 19
    fake_subsurface = subsurface(
        schlick_blend(1.0, subsurface_90, cos_in),
        schlick_blend(1.0, subsurface_90, cos_out),
        cos_in,
        cos_out,
    )
    diffuse_weight = base + sss * (fake_subsurface - base)
    microfacet = (
        schlick_blend(specular, 1.0, cos_half_out)  # eq. 20
        * ggx_distribution(roughness, cos_normal_half)
        * smith_masking(roughness, cos_in, cos_out)
    )
    return visible, cos_in, cos_out, diffuse_weight, microfacet


def _visible_only(visible, x):
    """`jnp.where(visible, x, 0)` of a dual."""
    tangent = None if x.tangent is None else jnp.where(visible, x.tangent, 0.0)
    return Dual(jnp.where(visible, x.value, 0.0), tangent)


def hafmat_lobes(roughness, specular, sss, cos_in_signed, cos_out_signed, cos_in_out):
    """`disney.hafmat_lobes` (eq. 13, the paper's form) on duals: (diffuse, specular)."""
    visible, cos_in, cos_out, diffuse_weight, microfacet = _lobes(
        roughness, specular, sss, cos_in_signed, cos_out_signed, cos_in_out
    )
    specular_weight = microfacet * reciprocal(4.0 * maximum(cos_in, disney.COSINE_FLOOR))
    diffuse = diffuse_weight * cos_out
    return _visible_only(visible, diffuse), _visible_only(visible, specular_weight)


def disney_lobes(roughness, specular, sss, cos_in_signed, cos_out_signed, cos_in_out):
    """`disney.disney_lobes` (the reciprocal Disney BRDF) on duals: (diffuse, specular)."""
    visible, cos_in, cos_out, diffuse_weight, microfacet = _lobes(
        roughness, specular, sss, cos_in_signed, cos_out_signed, cos_in_out
    )
    specular_weight = microfacet * reciprocal(
        4.0 * maximum(cos_in, disney.COSINE_FLOOR) * maximum(cos_out, disney.COSINE_FLOOR)
    )
    return _visible_only(visible, diffuse_weight), _visible_only(visible, specular_weight)


DUAL_LOBES = {disney.hafmat_lobes: hafmat_lobes, disney.disney_lobes: disney_lobes}
"""The lobes of `bsdf.disney` that have a written-out tangent here, keyed by the array version."""


def lobes_jvp(lobes, primals, tangents):
    """Values and tangents of a BSDF's grey weights `lobes(r, s, sss, n.wi, n.wo, wi.wo)`.

    Args:
        lobes: a `Bsdf.lobes` function; `bsdf.disney`'s two take the written-out tangents above,
            any other is differentiated by `jax.jvp`.
        primals: the six arguments (arrays that broadcast against each other).
        tangents: their tangents, None where zero.

    Returns:
        ((diffuse, specular), (d diffuse, d specular)): arrays (a tangent may be a scalar 0).
    """
    dual_lobes = DUAL_LOBES.get(lobes)
    if dual_lobes is not None:
        outputs = dual_lobes(*(Dual(p, t) for p, t in zip(primals, tangents, strict=True)))
        values = tuple(out.value for out in outputs)
        return values, tuple(0.0 if out.tangent is None else out.tangent for out in outputs)
    live = [i for i, t in enumerate(tangents) if t is not None]

    def along(*live_primals):
        args = list(primals)
        for i, x in zip(live, live_primals):
            args[i] = x
        return lobes(*args)

    if not live:
        return lobes(*primals), (0.0, 0.0)
    return jax.jvp(along, tuple(primals[i] for i in live), tuple(tangents[i] for i in live))
