"""The paper's Disney BSDF (eq. 13-24), one small function per term, composed at the end.

Our exact reading is docs/conventions.md#the-bsdf: F0 of the specular Fresnel is the specular albedo
`s`; D is standard GGX with the paper's clamp `alpha = max(1e-4, r^2)`; the masking-shadowing term
uses the remapped roughness `(r + 1)/2`. `hafmat_bsdf` is the paper's form (every lobe carries a
trailing `|n.wo|`); `disney_bsdf` is the standard reciprocal BRDF, so `hafmat_bsdf = disney_bsdf *
max(n.wo, 0)`.

The term functions take cosines (already clamped to [0, 1]) rather than vectors, so the
composition computes each dot product once, and they are shape-agnostic: `hafmat_lobes` and
`disney_lobes` compose them from the three dot products n.wi, n.wo, wi.wo into the two grey weights
`f = d * diffuse + specular`; the vector forms (`hafmat_reflectance`, `disney_reflectance`) call
them on `[..., 1]` cosines and `render` on whole channel planes. `hafmat_bsdf` and `disney_bsdf`
are `Bsdf` values that hold both forms. Directions below the horizon (n.wi <= 0 or n.wo <= 0)
give exactly 0; the masking is a `jnp.where` over finite intermediates, so gradients stay finite.
"""

import dataclasses
import math
from collections.abc import Callable

import jax.numpy as jnp

from bsdf import vec

# The clamps printed in the paper (eq. 21-24) and the denominators' floors of
# docs/conventions.md#the-bsdf.
ALPHA_FLOOR = 1e-4
LAMBDA_COSINE_SQUARED_FLOOR = 1e-8
COSINE_FLOOR = 1e-4
SUBSURFACE_COSINE_SUM_FLOOR = 1e-4

_INV_PI = 1.0 / math.pi


def schlick_weight(cosine):
    """`(1 - x)^5`, the Schlick weight shared by eq. 15, 19 and 20 (as multiplications).

    Args:
        cosine: [..., 1] cosine in [0, 1].

    Returns:
        [..., 1] weight in [0, 1].
    """
    one_minus = 1.0 - cosine
    squared = one_minus * one_minus
    return squared * squared * one_minus


def schlick_blend(at_normal, at_grazing, cosine):
    """Schlick's blend `F0 + (F90 - F0)(1 - x)^5`, the one form of eq. 15, 19 and 20.

    The diffuse and subsurface Fresnel factors are `schlick_blend(1, F_90, x)`, the specular
    Fresnel is `schlick_blend(s, 1, x)`.

    Args:
        at_normal: F0, the value at x = 1 (an array or a Python float).
        at_grazing: F90, the value at x = 0 (an array or a Python float).
        cosine: [..., 1] cosine x in [0, 1].

    Returns:
        the broadcast blend.
    """
    return at_normal + (at_grazing - at_normal) * schlick_weight(cosine)


def half_vector_cosines(cos_in_signed, cos_out_signed, cos_in_out):
    """`h.wo` and `n.h` for `h = (wi + wo)/|wi + wo|` (eq. 17), from dot products alone.

    For unit wi, wo: `|wi + wo|^2 = 2 + 2 wi.wo`, `h.wo = (1 + wi.wo)/|wi + wo|` and
    `n.h = (n.wi + n.wo)/|wi + wo|`; both are 0 where wi = -wo (h undefined).

    Args:
        cos_in_signed: [..., 1] n.wi (unclamped).
        cos_out_signed: [..., 1] n.wo (unclamped).
        cos_in_out: [..., 1] wi.wo.

    Returns:
        (cos_half_out, cos_normal_half): [..., 1] each, clamped to [0, 1].
    """
    inverse_length = vec.safe_rsqrt(2.0 + 2.0 * cos_in_out)
    cos_half_out = jnp.clip((1.0 + cos_in_out) * inverse_length, 0.0, 1.0)
    cos_normal_half = jnp.clip((cos_in_signed + cos_out_signed) * inverse_length, 0.0, 1.0)
    return cos_half_out, cos_normal_half


def diffuse_fresnel_90(roughness, cos_half_out):
    """`F_D90 = 0.5 + 2 r (h.wo)^2` (eq. 16).

    Args:
        roughness: [..., 1] roughness r.
        cos_half_out: [..., 1] `max(h.wo, 0)`.

    Returns:
        [..., 1].
    """
    return 0.5 + 2.0 * roughness * (cos_half_out * cos_half_out)


def diffuse_fresnel(fresnel_90, cosine):
    """`F_D(w) = 1 + (F_D90 - 1)(1 - |n.w|)^5` (eq. 15): `schlick_blend(1, F_D90, |n.w|)`.

    Args:
        fresnel_90: [..., 1] F_D90 of eq. 16.
        cosine: [..., 1] `|n.w|` clamped to [0, 1].

    Returns:
        [..., 1].
    """
    return schlick_blend(1.0, fresnel_90, cosine)


def base_diffuse(fresnel_in, fresnel_out):
    """`F_baseDiff / d = F_D(wi) F_D(wo) / pi` (eq. 14 per unit albedo, without `|n.wo|`).

    The albedo d and the trailing `|n.wo|` are common to both diffuse lobes of eq. 13, so the
    composition applies them once.

    Args:
        fresnel_in: [..., 1] F_D(wi).
        fresnel_out: [..., 1] F_D(wo).

    Returns:
        [..., 1].
    """
    return _INV_PI * fresnel_in * fresnel_out


def subsurface_fresnel_90(roughness, cos_half_out):
    """`F_SS90 = r (h.wo)^2` (eq. 19).

    Args:
        roughness: [..., 1] roughness r.
        cos_half_out: [..., 1] `max(h.wo, 0)`.

    Returns:
        [..., 1].
    """
    return roughness * (cos_half_out * cos_half_out)


def subsurface_fresnel(fresnel_90, cosine):
    """`F_SS(w) = 1 + (F_SS90 - 1)(1 - |n.w|)^5` (eq. 19): `schlick_blend(1, F_SS90, |n.w|)`.

    Args:
        fresnel_90: [..., 1] F_SS90.
        cosine: [..., 1] `|n.w|` clamped to [0, 1].

    Returns:
        [..., 1].
    """
    return schlick_blend(1.0, fresnel_90, cosine)


def subsurface(fresnel_in, fresnel_out, cos_in, cos_out):
    """Lommel-Seeliger fake subsurface `f_sss / d` (eq. 18 per unit albedo, without `|n.wo|`).

    `1.25/pi (F_SS(wi) F_SS(wo) (1/max(ni + no, 1e-4) - 0.5) + 0.5)`.

    Args:
        fresnel_in: [..., 1] F_SS(wi).
        fresnel_out: [..., 1] F_SS(wo).
        cos_in: [..., 1] ni.
        cos_out: [..., 1] no.

    Returns:
        [..., 1].
    """
    inverse_sum = 1.0 / jnp.maximum(cos_in + cos_out, SUBSURFACE_COSINE_SUM_FLOOR)
    return (1.25 * _INV_PI) * (fresnel_in * fresnel_out * (inverse_sum - 0.5) + 0.5)


def specular_fresnel(specular, cos_half_out):
    """Schlick Fresnel `F_m = s + (1 - s)(1 - h.wo)^5` with F0 = specular albedo s (eq. 20).

    `schlick_blend(s, 1, h.wo)`.

    Args:
        specular: [..., 1] specular albedo s.
        cos_half_out: [..., 1] `max(h.wo, 0)`.

    Returns:
        [..., 1].
    """
    return schlick_blend(specular, 1.0, cos_half_out)


def ggx_alpha(roughness):
    """`alpha = max(1e-4, r^2)`, the clamp of eq. 21 and 24.

    Args:
        roughness: [..., 1] roughness (the remapped one for eq. 24).

    Returns:
        [..., 1].
    """
    return jnp.maximum(ALPHA_FLOOR, roughness * roughness)


def ggx_distribution(roughness, cos_normal_half):
    """GGX normal distribution `D_m = alpha^2 / (pi ((n.h)^2 (alpha^2 - 1) + 1)^2)` (eq. 21).

    Args:
        roughness: [..., 1] roughness r.
        cos_normal_half: [..., 1] `n.h` clamped to [0, 1].

    Returns:
        [..., 1].
    """
    alpha_squared = jnp.square(ggx_alpha(roughness))
    # (n.h)^2 (alpha^2 - 1) + 1 rearranged as (1 - n.h)(1 + n.h) + (n.h)^2 alpha^2: no cancellation
    # near n.h = 1 (in float32, 1e-8 - 1 rounds to -1 and the printed form divides by 0), and it is
    # >= alpha^2 > 0 for n.h in [0, 1], so no floor is needed.
    cos_squared = cos_normal_half * cos_normal_half
    denominator = (1.0 - cos_normal_half) * (1.0 + cos_normal_half) + cos_squared * alpha_squared
    return alpha_squared * _INV_PI / (denominator * denominator)


def remapped_roughness(roughness):
    """`r_g = (r + 1)/2`, used only by the masking-shadowing term (eq. 22).

    Args:
        roughness: [..., 1] roughness r.

    Returns:
        [..., 1].
    """
    return 0.5 * (roughness + 1.0)


def smith_lambda(alpha_squared, cosine):
    """`Lambda(w) = (sqrt(1 + alpha_g^2 (1 - x^2)/max(x^2, 1e-8)) - 1)/2`, x = n.w (eq. 24).

    Args:
        alpha_squared: [..., 1] `alpha_g^2` of the remapped roughness.
        cosine: [..., 1] x clamped to [0, 1] (so the square root's argument is >= 1).

    Returns:
        [..., 1].
    """
    cos_squared = cosine * cosine
    tan_squared = (1.0 - cos_squared) / jnp.maximum(cos_squared, LAMBDA_COSINE_SQUARED_FLOOR)
    return 0.5 * (jnp.sqrt(1.0 + alpha_squared * tan_squared) - 1.0)


def smith_masking(roughness, cos_in, cos_out):
    """`G_m = G(wi) G(wo)`, `G(w) = 1/(1 + Lambda(w))` with the remapped roughness (eq. 22-24).

    Args:
        roughness: [..., 1] roughness r (remapped here).
        cos_in: [..., 1] ni.
        cos_out: [..., 1] no.

    Returns:
        [..., 1].
    """
    alpha_squared = jnp.square(ggx_alpha(remapped_roughness(roughness)))
    lambda_in = smith_lambda(alpha_squared, cos_in)
    lambda_out = smith_lambda(alpha_squared, cos_out)
    return 1.0 / ((1.0 + lambda_in) * (1.0 + lambda_out))


def _lobes(roughness, specular, sss, cos_in_signed, cos_out_signed, cos_in_out):
    """Shared part of both BSDF forms, from the three dot products alone (shape-agnostic).

    Args:
        roughness, specular, sss: material scalars, broadcast against the cosines.
        cos_in_signed: n.wi (unclamped).
        cos_out_signed: n.wo (unclamped).
        cos_in_out: wi.wo.

    Returns:
        (visible, cos_in, cos_out, diffuse_weight, microfacet) of the broadcast shape: both
        directions above the horizon (bool), ni, no, the diffuse mix of eq. 13 per unit albedo
        without `|n.wo|`, and the specular numerator `F_m D_m G_m`.
    """
    visible = (cos_in_signed > 0.0) & (cos_out_signed > 0.0)
    # The upper clamp only removes rounding above 1 (and guards non-unit normals): it keeps every
    # Schlick weight in [0, 1], the GGX denominator positive and Lambda's square root >= 1.
    cos_in = jnp.clip(cos_in_signed, 0.0, 1.0)
    cos_out = jnp.clip(cos_out_signed, 0.0, 1.0)
    cos_half_out, cos_normal_half = half_vector_cosines(cos_in_signed, cos_out_signed, cos_in_out)

    diffuse_90 = diffuse_fresnel_90(roughness, cos_half_out)
    base = base_diffuse(diffuse_fresnel(diffuse_90, cos_in), diffuse_fresnel(diffuse_90, cos_out))
    subsurface_90 = subsurface_fresnel_90(roughness, cos_half_out)
    fake_subsurface = subsurface(
        subsurface_fresnel(subsurface_90, cos_in),
        subsurface_fresnel(subsurface_90, cos_out),
        cos_in,
        cos_out,
    )
    diffuse_weight = base + sss * (fake_subsurface - base)  # ((1 - sss) base + sss f_sss) / d
    microfacet = (
        specular_fresnel(specular, cos_half_out)
        * ggx_distribution(roughness, cos_normal_half)
        * smith_masking(roughness, cos_in, cos_out)
    )
    return visible, cos_in, cos_out, diffuse_weight, microfacet


def hafmat_lobes(roughness, specular, sss, cos_in_signed, cos_out_signed, cos_in_out):
    """The paper's BSDF (eq. 13) as two grey weights: `f_r = d * diffuse + specular`.

    `diffuse = ((1 - sss) F_baseDiff + sss f_sss) no / d`, `specular = F_m D_m G_m /
    (4 max(ni, 1e-4))`; both exactly 0 where n.wi <= 0 or n.wo <= 0. Shape-agnostic (every
    argument broadcasts): `hafmat_reflectance` calls it on `[..., 1]` cosines, `render` on whole
    `[..., H, W]` channel planes.

    Args:
        roughness, specular, sss: material scalars r, s, sss.
        cos_in_signed: n.wi (unclamped).
        cos_out_signed: n.wo (unclamped).
        cos_in_out: wi.wo.

    Returns:
        (diffuse, specular) of the broadcast shape.
    """
    visible, cos_in, cos_out, diffuse_weight, microfacet = _lobes(
        roughness, specular, sss, cos_in_signed, cos_out_signed, cos_in_out
    )
    specular_weight = microfacet / (4.0 * jnp.maximum(cos_in, COSINE_FLOOR))
    diffuse_weight = diffuse_weight * cos_out
    return jnp.where(visible, diffuse_weight, 0.0), jnp.where(visible, specular_weight, 0.0)


def disney_lobes(roughness, specular, sss, cos_in_signed, cos_out_signed, cos_in_out):
    """The standard, reciprocal Disney BRDF (docs/conventions.md#the-bsdf, note 3) as two grey
    weights.

    `diffuse = ((1 - sss) F_baseDiff + sss f_sss) / d` with eq. 14 and 18 taken without their
    trailing `|n.wo|`, `specular = F_m D_m G_m / (4 max(ni, 1e-4) max(no, 1e-4))`; both exactly 0
    where n.wi <= 0 or n.wo <= 0. Shape-agnostic; arguments and returns as in `hafmat_lobes`.
    """
    visible, cos_in, cos_out, diffuse_weight, microfacet = _lobes(
        roughness, specular, sss, cos_in_signed, cos_out_signed, cos_in_out
    )
    specular_weight = microfacet / (
        4.0 * jnp.maximum(cos_in, COSINE_FLOOR) * jnp.maximum(cos_out, COSINE_FLOOR)
    )
    return jnp.where(visible, diffuse_weight, 0.0), jnp.where(visible, specular_weight, 0.0)


def _reflectance(lobes, m, wi, wo):
    """`d * diffuse + specular` (eq. 13's sum of lobes) of `lobes` at vector arguments.

    Args:
        lobes: `hafmat_lobes` or `disney_lobes`.
        m: Materials with leaves [..., C] (unit normal, linear albedo).
        wi: [..., 3] unit direction toward the light.
        wo: [..., 3] unit direction toward the camera.

    Returns:
        [..., 3] reflectance (broadcast shape of the inputs).
    """
    cosines = (vec.dot(m.normal, wi), vec.dot(m.normal, wo), vec.dot(wi, wo))
    diffuse_weight, specular_weight = lobes(m.roughness, m.specular, m.sss, *cosines)
    channels = m.diffuse.shape[-1]
    return m.diffuse * vec.broadcast_channels(diffuse_weight, channels) + vec.broadcast_channels(
        specular_weight, channels
    )


def hafmat_reflectance(m, wi, wo):
    """The paper's BSDF `f_r` (eq. 13), in the form of docs/conventions.md#the-bsdf (every lobe
    times `|n.wo|`).

    `f_r = ((1 - sss) F_baseDiff + sss f_sss) no + F_m D_m G_m / (4 max(ni, 1e-4))`; zero where
    n.wi <= 0 or n.wo <= 0. `shade` multiplies by `ni E` (eq. 12).

    Args:
        m: Materials with leaves [..., C] (unit normal, linear albedo).
        wi: [..., 3] unit direction toward the light.
        wo: [..., 3] unit direction toward the camera.

    Returns:
        [..., 3] reflectance (broadcast shape of the inputs).
    """
    return _reflectance(hafmat_lobes, m, wi, wo)


def disney_reflectance(m, wi, wo):
    """The standard, reciprocal Disney BRDF with the same terms (docs/conventions.md#the-bsdf, note
    3).

    `f = (1 - sss) F_baseDiff + sss f_sss + F_m D_m G_m / (4 max(ni, 1e-4) max(no, 1e-4))`, with
    eq. 14 and 18 taken without their trailing `|n.wo|`; zero where n.wi <= 0 or n.wo <= 0.

    Args:
        m: Materials with leaves [..., C] (unit normal, linear albedo).
        wi: [..., 3] unit direction toward the light.
        wo: [..., 3] unit direction toward the camera.

    Returns:
        [..., 3] reflectance (broadcast shape of the inputs).
    """
    return _reflectance(disney_lobes, m, wi, wo)


@dataclasses.dataclass(frozen=True, slots=True, weakref_slot=True)
class Bsdf:
    """A BSDF in its two forms: a callable `f(m, wi, wo) -> [..., 3]` that also names its planes.

    `render` shades a `Bsdf` on channel planes through `lobes`; any other callable
    `brdf(m, wi, wo)` takes its (slower) vector path. Hashable, so it can be a static argument.

    Attributes:
        reflectance: `reflectance(m, wi, wo) -> [..., 3]` on vectors (Materials leaves [..., C]).
        lobes: the same BSDF as grey weights, `lobes(roughness, specular, sss, n.wi, n.wo, wi.wo)
            -> (diffuse, specular)` with `f_r = d * diffuse + specular`; shape-agnostic, so
            `render` calls it on whole `[..., H, W]` planes. Must agree with `reflectance`.
        name: what `repr` shows.
    """

    reflectance: Callable
    lobes: Callable
    name: str = "Bsdf"

    def __call__(self, m, wi, wo):
        """`reflectance(m, wi, wo)`: [..., 3] for Materials leaves [..., C] and unit wi, wo."""
        return self.reflectance(m, wi, wo)

    def __repr__(self):
        return f"bsdf.{self.name}"


hafmat_bsdf = Bsdf(hafmat_reflectance, hafmat_lobes, "hafmat_bsdf")
"""The paper's BSDF (eq. 13, docs/conventions.md#the-bsdf): `hafmat_bsdf(m, wi, wo)`, see
`hafmat_reflectance`."""

disney_bsdf = Bsdf(disney_reflectance, disney_lobes, "disney_bsdf")
"""The standard reciprocal Disney BRDF: `disney_bsdf(m, wi, wo)`, see `disney_reflectance`."""
