"""Equirectangular environment maps: directions, solid angles, importance sampling, SH-9 lighting.

Conventions (docs/conventions.md): a map is [H, W, 3] linear radiance with W = 2H, row 0 at the
zenith (+y). Pixel (v, u) looks along `theta = pi (v + 0.5)/H`, `phi = 2 pi (u + 0.5)/W - pi`,
`(sin theta sin phi, cos theta, sin theta cos phi)`, so the centre column faces +z (the camera), and
covers the solid angle `(2 pi / W)(pi / H) sin theta`. A yaw turns phi (a rotation about +y).

Two ways to light with a map:

- `envmap_lights`: K directional lights by stratified importance sampling of
  `luminance * sin theta`; `bsdf.render` with them is an unbiased estimate of eq. 12 integrated
  over the map (any BSDF).
- `sh9_project` + `sh9_irradiance`: the irradiance E(n) of Ramamoorthi & Hanrahan (2001), exact
  for a band-limited map and within a few percent otherwise; enough for a Lambertian pixel,
  `albedo/pi * E`.
"""

import math
import numbers

import jax
import jax.numpy as jnp

from bsdf import vec
from bsdf.lights import DirectionalLights

# Linear Rec. 709 / sRGB primaries: the luminance the sampler is proportional to.
LUMINANCE_WEIGHTS = (0.2126, 0.7152, 0.0722)

# Floor on the sampled pdf (per steradian; a uniform sphere has 1/(4 pi) ~ 0.08) so a pixel that
# somehow gets picked with zero probability gives radiance 0/floor = 0, never inf or NaN.
_PDF_FLOOR = 1e-12

# Real SH normalisation constants, l <= 2 (Ramamoorthi & Hanrahan 2001, eq. 3).
_SH_C0 = math.sqrt(1.0 / (4.0 * math.pi))  # 0.282095
_SH_C1 = math.sqrt(3.0 / (4.0 * math.pi))  # 0.488603
_SH_C2 = math.sqrt(15.0 / (4.0 * math.pi))  # 1.092548
_SH_C20 = math.sqrt(5.0 / (16.0 * math.pi))  # 0.315392
_SH_C22 = math.sqrt(15.0 / (16.0 * math.pi))  # 0.546274

# The clamped-cosine kernel's band gains A_l (Ramamoorthi & Hanrahan 2001, eq. 8), per coefficient.
_COSINE_BAND_GAINS = (
    math.pi,
    2.0 * math.pi / 3.0,
    2.0 * math.pi / 3.0,
    2.0 * math.pi / 3.0,
    math.pi / 4.0,
    math.pi / 4.0,
    math.pi / 4.0,
    math.pi / 4.0,
    math.pi / 4.0,
)


def _float_dtype(dtype=None):
    """`dtype` if it is float32 or wider, float32 for half floats, else JAX's default float."""
    if dtype is not None and jnp.issubdtype(dtype, jnp.floating):
        # Half floats (e.g. EXR pixels) lack the precision for running sums over a whole map.
        return jnp.promote_types(dtype, jnp.float32)
    return jnp.zeros((), dtype=float).dtype


def _check_size(height, width):
    for name, value in (("height", height), ("width", width)):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")


def _check_envmap(env, argument="env"):
    """Raise ValueError unless `env` is an [H, 2H, 3] map."""
    shape = jnp.shape(env)
    if len(shape) != 3 or shape[-1] != 3 or shape[1] != 2 * shape[0]:
        raise ValueError(
            f"{argument} must be an equirectangular [H, 2H, 3] radiance map, got shape {shape}"
        )


def pixel_angles(height, width, dtype=None):
    """Polar and azimuthal angles of the pixel centres of an equirect map (docs/conventions.md).

    Args:
        height: H, rows (row 0 at the zenith).
        width: W, columns (2H for a full map).
        dtype: float dtype of the result; JAX's default float if None.

    Returns:
        (theta, phi): [H] `pi (v + 0.5)/H` and [W] `2 pi (u + 0.5)/W - pi`.
    """
    _check_size(height, width)
    height, width = int(height), int(width)
    dtype = _float_dtype(dtype)
    theta = math.pi * (jnp.arange(height, dtype=dtype) + 0.5) / height
    phi = 2.0 * math.pi * (jnp.arange(width, dtype=dtype) + 0.5) / width - math.pi
    return theta, phi


def spherical_to_direction(theta, phi):
    """Unit direction of polar angle theta (from +y) and azimuth phi (from +z toward +x).

    Args:
        theta: [...] polar angle.
        phi: [...] azimuth (broadcast against `theta`).

    Returns:
        [..., 3] `(sin theta sin phi, cos theta, sin theta cos phi)`.
    """
    theta, phi = jnp.broadcast_arrays(theta, phi)
    sin_theta = jnp.sin(theta)
    return jnp.stack([sin_theta * jnp.sin(phi), jnp.cos(theta), sin_theta * jnp.cos(phi)], axis=-1)


def envmap_directions(height, width, dtype=None):
    """The direction each pixel of an equirect map looks along (docs/conventions.md).

    Args:
        height: H (row 0 = zenith +y).
        width: W (2H for a full map; the centre column looks toward +z).
        dtype: float dtype of the result; JAX's default float if None.

    Returns:
        [H, W, 3] unit vectors.
    """
    theta, phi = pixel_angles(height, width, dtype)
    return spherical_to_direction(theta[:, None], phi[None, :])


def envmap_solid_angles(height, width, dtype=None):
    """Solid angle of each pixel, `(2 pi / W)(pi / H) sin theta` (docs/conventions.md).

    This is the exact area of a pixel's latitude band times `(pi/2H) / sin(pi/2H)`, the same factor
    for every row, so the whole map sums to `4 pi (1 + pi^2 / (24 H^2) + ...)`.

    Args:
        height: H.
        width: W.
        dtype: float dtype of the result; JAX's default float if None.

    Returns:
        [H, W] steradians.
    """
    theta, _ = pixel_angles(height, width, dtype)
    row = (2.0 * math.pi / width) * (math.pi / height) * jnp.sin(theta)
    return jnp.broadcast_to(row[:, None], (height, width))


def luminance(rgb):
    """Linear luminance (Rec. 709 primaries) of linear RGB.

    Args:
        rgb: [..., 3] linear RGB.

    Returns:
        [...] luminance.
    """
    return rgb @ jnp.asarray(LUMINANCE_WEIGHTS, dtype=_float_dtype(jnp.result_type(rgb)))


def rotate_yaw(directions, yaw):
    """Rotate directions about +y so that azimuth phi becomes phi + yaw.

    Args:
        directions: [..., 3] vectors.
        yaw: scalar angle in radians (may be traced).

    Returns:
        [..., 3] rotated vectors.
    """
    cos_yaw, sin_yaw = jnp.cos(yaw), jnp.sin(yaw)
    x, y, z = directions[..., 0], directions[..., 1], directions[..., 2]
    return jnp.stack([x * cos_yaw + z * sin_yaw, y, z * cos_yaw - x * sin_yaw], axis=-1)


def _stratified_uniforms(key, num, dtype):
    """One uniform per stratum, `(k + U_k) / num`, and two uniforms per sample inside its pixel."""
    stratum_key, pixel_key = jax.random.split(key)
    jitter = jax.random.uniform(stratum_key, (num,), dtype=dtype)
    strata = (jnp.arange(num, dtype=dtype) + jitter) / num
    in_pixel = jax.random.uniform(pixel_key, (num, 2), dtype=dtype)
    return strata, in_pixel


def _point_in_pixel(row, column, in_pixel, height, width):
    """A direction uniform in solid angle over pixel (row, column): uniform in phi and cos theta.

    Args:
        row: [K] integer rows.
        column: [K] integer columns.
        in_pixel: [K, 2] uniforms in [0, 1).
        height: H.
        width: W.

    Returns:
        [K, 3] unit directions.
    """
    dtype = in_pixel.dtype
    phi = 2.0 * math.pi * (column.astype(dtype) + in_pixel[:, 0]) / width - math.pi
    cos_top = jnp.cos(math.pi * row.astype(dtype) / height)
    cos_bottom = jnp.cos(math.pi * (row.astype(dtype) + 1.0) / height)
    cos_theta = jnp.clip(cos_top + in_pixel[:, 1] * (cos_bottom - cos_top), -1.0, 1.0)
    return spherical_to_direction(jnp.arccos(cos_theta), phi)


def envmap_lights(env, num, key, yaw=0.0, *, detach_pdf=True):
    """Directional lights by stratified importance sampling of an equirect map
    (docs/conventions.md#lights).

    Pixels are picked with probability `p_ij` proportional to `luminance * sin theta` (so the pdf
    over the sphere, `p_ij / solid_angle_ij`, is constant inside a pixel): one uniform per stratum,
    `(k + U_k)/num`, inverted through the CDF, then a point uniform in solid angle inside the pixel.
    Light k carries `L_k / (pdf_k num)`, so `sum_k f(w_k) max(n.w_k, 0) radiance_k` is an unbiased
    estimate of the integral of `f L cos` over the map (eq. 12 summed over the environment).
    An all-black map falls back to uniform sampling (every light then carries 0).

    Args:
        env: [H, 2H, 3] linear radiance, >= 0 (the sampling weights use max(env, 0)).
        num: K, the number of lights (a static Python int under jit).
        key: a jax.random key; the same key gives the same lights.
        yaw: radians; the map turns about +y so that phi becomes phi + yaw (may be traced).
        detach_pdf: if True (the default), the pdf is a constant for autodiff, so the gradient with
            respect to `env` is the unbiased estimate of the gradient of the integral (it reaches
            only the sampled pixels). If False, the gradient is the exact derivative of this
            function, including the pdf's dependence on every pixel through the normaliser.

    Returns:
        DirectionalLights with [K, 3] direction (unit, toward the light) and radiance.
    """
    _check_envmap(env)
    if isinstance(num, bool) or not isinstance(num, numbers.Integral) or num < 1:
        raise ValueError(f"num must be a positive Python integer, got {num!r}")
    num = int(num)
    env = jnp.asarray(env)
    dtype = _float_dtype(env.dtype)
    env = env.astype(dtype)
    height, width, _ = env.shape

    solid_angles = envmap_solid_angles(height, width, dtype).reshape(-1)
    pixel_sin_theta = jnp.sin(pixel_angles(height, width, dtype)[0])
    weights = luminance(jnp.maximum(env, 0.0)) * pixel_sin_theta[:, None]
    uniform_weights = jnp.broadcast_to(pixel_sin_theta[:, None], (height, width))
    weights = jnp.where(jnp.sum(weights) > 0.0, weights, uniform_weights).reshape(-1)
    cdf = jnp.cumsum(weights)
    total = cdf[-1]

    strata, in_pixel = _stratified_uniforms(key, num, dtype)
    targets = jax.lax.stop_gradient(strata * total)
    index = jnp.searchsorted(jax.lax.stop_gradient(cdf), targets, side="right")
    index = jnp.clip(index, 0, height * width - 1)

    # The probability is the CDF step actually inverted, so it matches the sampling even where
    # float32 rounding of the running sum swallows a dim pixel.
    cdf_before = jnp.where(index > 0, cdf[jnp.maximum(index - 1, 0)], 0.0)
    probability = vec.safe_div(cdf[index] - cdf_before, total)
    pdf = jnp.maximum(probability / solid_angles[index], _PDF_FLOOR)
    if detach_pdf:
        pdf = jax.lax.stop_gradient(pdf)

    radiance = env.reshape(-1, 3)[index] / (pdf[:, None] * num)
    row, column = index // width, index % width
    direction = rotate_yaw(_point_in_pixel(row, column, in_pixel, height, width), yaw)
    return DirectionalLights(direction=direction.astype(dtype), radiance=radiance)


def sh9_basis(directions):
    """Real spherical harmonics up to l = 2 at unit directions (Ramamoorthi & Hanrahan 2001, eq. 3).

    Order: Y00; Y1-1 (y), Y10 (z), Y11 (x); Y2-2 (xy), Y2-1 (yz), Y20 (3z^2 - 1), Y21 (xz),
    Y22 (x^2 - y^2), in camera-space x, y, z (any fixed orthonormal frame works, as long as
    projection and evaluation use the same one).

    Args:
        directions: [..., 3] unit vectors.

    Returns:
        [..., 9] basis values.
    """
    x, y, z = directions[..., 0], directions[..., 1], directions[..., 2]
    return jnp.stack(
        [
            jnp.full_like(x, _SH_C0),
            _SH_C1 * y,
            _SH_C1 * z,
            _SH_C1 * x,
            _SH_C2 * x * y,
            _SH_C2 * y * z,
            _SH_C20 * (3.0 * z * z - 1.0),
            _SH_C2 * x * z,
            _SH_C22 * (x * x - y * y),
        ],
        axis=-1,
    )


def sh9_project(env):
    """Radiance SH coefficients, `c_lm = sum over pixels of L Y_lm(w) solid_angle`, l <= 2.

    Args:
        env: [H, 2H, 3] linear radiance.

    Returns:
        [9, 3] coefficients per colour channel, in `sh9_basis` order.
    """
    _check_envmap(env)
    env = jnp.asarray(env)
    dtype = _float_dtype(env.dtype)
    height, width, _ = env.shape
    basis = sh9_basis(envmap_directions(height, width, dtype))
    solid_angles = envmap_solid_angles(height, width, dtype)
    return jnp.einsum("hwk,hw,hwc->kc", basis, solid_angles, env.astype(dtype))


def sh9_irradiance(coeffs, normal):
    """Irradiance `E(n) = integral of L(w) max(n.w, 0) dw` from SH-9 radiance coefficients.

    Ramamoorthi & Hanrahan (2001), eq. 7-8: `E(n) = sum_lm A_l c_lm Y_lm(n)` with the clamped
    cosine's gains A0 = pi, A1 = 2 pi/3, A2 = pi/4. A Lambertian pixel reflects `albedo/pi * E`.

    Args:
        coeffs: [9, 3] radiance coefficients (`sh9_project`).
        normal: [..., 3] unit normals.

    Returns:
        [..., 3] irradiance.
    """
    coeffs = jnp.asarray(coeffs)
    if coeffs.shape != (9, 3):
        raise ValueError(f"coeffs must have shape (9, 3), got {coeffs.shape}")
    if jnp.ndim(normal) < 1 or jnp.shape(normal)[-1] != 3:
        raise ValueError(f"normal must have shape [..., 3], got {jnp.shape(normal)}")
    gains = jnp.asarray(_COSINE_BAND_GAINS, dtype=_float_dtype(coeffs.dtype))
    return sh9_basis(normal) @ (gains[:, None] * coeffs)
