"""The HM and AFHR priors of one view: what two material networks would predict from the photo.

The paper's priors are predictions of two pretrained estimators (HumanMaterial: all five maps,
globally right but smooth; AFHR: four maps, no SSS, sharper but more biased). Their errors are not
noise on the ground truth: shading and shadows leak into the albedo, normals are smooth body shapes
with detail invented from image gradients, and reflectance follows material classes with a bias
per class. Each map here is built that way, from the rendered photo and its lighting:

- diffuse: `D = GT^(1 - leak) * (photo / S)^leak`, where `S` is the shading the network would
  explain the photo with: the irradiance of a low-order (SH-9) fit of the photo's light, turned by
  a few degrees (a light misestimate), on the prior's own smooth normals. Everything the photo
  holds that this shading does not explain (cast shadows, highlights, subsurface glow, normal
  detail) leaks into the albedo with weight `leak`; then a global gain and colour cast, and a
  blur (HM) or none (AFHR).
- normal: the ground truth blurred to a smooth body shape, plus detail hallucinated from the
  photo's log-luminance gradient (texture edges become bumps), and for AFHR a small global tilt.
- roughness, specular, sss: per material class (skin, eye, top, trousers, shoes), the class mean
  with a per-class gain and offset plus a share `keep` of the within-class detail, smoothed inside
  each class (boundaries stay where the photo's colours put them); AFHR sometimes gives a garment
  another garment's value (class confusion); where the photo is nearly black or saturated the
  prediction drifts toward a generic value.

The settings are calibrated so that the prior rows of Table 1 on the default synthetic test split
land within 1.5 dB of the paper's HM and AFHR rows (docs/data.md, "How hard is the benchmark").
All numpy, per view, in stored encodings, 0 outside the body.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import scipy.ndimage

import bsdf
from bsdf import envmap
from hafmat_jax import body
from hafmat_jax.schema import encode_normal
from train.synth.look import CLASSES
from train.synth.maps import unit

GARMENTS = tuple(k for k, name in enumerate(CLASSES) if name in ("top", "trousers", "shoes"))
"""Class indices a network may confuse with each other."""
GENERIC_VALUE = {"roughness": 0.6, "specular": 0.05, "sss": 0.3}
"""What a network falls back to where the photo shows nothing (black or saturated pixels)."""


@dataclasses.dataclass(frozen=True)
class ScalarSettings:
    """How one prior predicts one scalar map (roughness, specular or sss) per material class."""

    keep: float  # share of the within-class detail kept
    gain_sd: float  # typical size of the per-class relative gain error (`signed`)
    offset_sd: float  # typical size of the per-class offset
    confuse: float  # probability that a garment takes another garment's value
    sigma: float  # blur (px at 256², scaled with the image) inside each class
    dark_weight: float  # how far a black/saturated pixel drifts toward GENERIC_VALUE


@dataclasses.dataclass(frozen=True)
class PriorSettings:
    """The error model of one prior network (sizes in pixels of a 256² image; they scale)."""

    leak: float  # share of unexplained photo shading that stays in the diffuse albedo
    diffuse_sigma: float  # blur of the diffuse prior
    gain_sd: float  # typical size of the diffuse prior's global gain error (`signed`)
    cast_sd: float  # typical size of its per-channel colour cast
    light_error_deg: float  # rotation of the fitted light
    shape_sigma: float  # blur of the GT normals that gives the smooth body shape (shading + normal)
    normal_sigma: float  # blur of the normal prior's body shape
    detail: float  # gain of the hallucinated normal detail (log-luminance gradient per px)
    tilt_deg: float  # global tilt of the normal prior
    roughness: ScalarSettings
    specular: ScalarSettings
    sss: ScalarSettings | None  # None: the network predicts no SSS


HM = PriorSettings(
    leak=0.3,
    diffuse_sigma=1.0,
    gain_sd=0.07,
    cast_sd=0.02,
    light_error_deg=5.0,
    shape_sigma=3.0,
    normal_sigma=1.6,
    detail=0.03,
    tilt_deg=0.0,
    roughness=ScalarSettings(0.5, 0.03, 0.004, 0.0, 2.0, 0.3),
    specular=ScalarSettings(0.5, 0.06, 0.002, 0.0, 2.0, 0.3),
    sss=ScalarSettings(0.95, 0.01, 0.002, 0.0, 0.7, 0.05),
)
"""HumanMaterial: smooth, accurate on average, all five maps."""

AFHR = PriorSettings(
    leak=0.45,
    diffuse_sigma=0.0,
    gain_sd=0.12,
    cast_sd=0.06,
    light_error_deg=10.0,
    shape_sigma=2.0,
    normal_sigma=1.0,
    detail=0.5,
    tilt_deg=10.0,
    roughness=ScalarSettings(0.8, 0.08, 0.012, 0.1, 0.5, 0.5),
    specular=ScalarSettings(0.8, 0.05, 0.002, 0.1, 0.5, 0.5),
    sss=None,
)
"""AFHR: sharp, more biased, no SSS."""


@dataclasses.dataclass(frozen=True)
class SharedSettings:
    """What both networks get wrong about a subject: the error component they share.

    Two networks trained on similar data make similar mistakes (the same skin tone read too
    bright, the same garment called glossy, the same light misjudged). So each prior's error is
    this shared part, drawn once per subject from its own stream, plus the prior's own part; a
    blend of the two priors then removes only the own parts.
    """

    light_error_deg: float  # a common rotation of the fitted light
    diffuse_gain_sd: float  # per-class relative albedo gain (`signed`)
    diffuse_cast_sd: float  # common per-channel colour cast
    tilt_deg: float  # common tilt of the normals
    shape_error: float  # size of a common smooth normal error field (tangent offset) at 256²
    shape_cells: int  # that field's cells across the image
    roughness: tuple[float, float]  # per-class (relative gain sd, offset sd)
    specular: tuple[float, float]
    sss: tuple[float, float]


SHARED = SharedSettings(
    light_error_deg=6.0,
    diffuse_gain_sd=0.05,
    diffuse_cast_sd=0.02,
    tilt_deg=4.0,
    shape_error=0.15,
    shape_cells=6,
    roughness=(0.065, 0.009),
    specular=(0.09, 0.003),
    sss=(0.02, 0.0033),
)
"""The shared part (calibrated with HM and AFHR, docs/data.md)."""


@dataclasses.dataclass(frozen=True)
class SharedError:
    """One subject's draw of the shared error (`draw_shared`); sizes follow SHARED."""

    light_rotation: np.ndarray  # [3, 3]
    diffuse_gain: np.ndarray  # [len(CLASSES)] relative gain per class
    diffuse_cast: np.ndarray  # [3]
    tilt: np.ndarray  # [3, 3]
    shape_field: np.ndarray  # [cells, cells, 2] tangent offsets (x, y)
    scalar: dict  # map name -> ([len(CLASSES)] relative gains, [len(CLASSES)] offsets)


def draw_shared(rng: np.random.Generator, settings: SharedSettings = SHARED) -> SharedError:
    """The shared error of one subject (a fixed number of draws, whatever the subject wears)."""
    count = len(CLASSES)
    light = body.axis_angle(rng.normal(size=3), np.radians(settings.light_error_deg))
    diffuse_gain = signed(rng, settings.diffuse_gain_sd, count)
    diffuse_cast = signed(rng, settings.diffuse_cast_sd, 3)
    tilt = body.axis_angle(rng.normal(size=3), np.radians(settings.tilt_deg))
    cells = settings.shape_cells
    field = settings.shape_error * rng.normal(size=(cells, cells, 2))
    scalar = {}
    for name in ("roughness", "specular", "sss"):
        gain_sd, offset_sd = getattr(settings, name)
        scalar[name] = (signed(rng, gain_sd, count), signed(rng, offset_sd, count))
    return SharedError(light, diffuse_gain, diffuse_cast, tilt, field, scalar)


def shape_error_field(shared: SharedError, size: int) -> np.ndarray:
    """The shared smooth normal error as [size, size, 3] tangent offsets (cubic upsampling).

    Its size grows as sqrt(256 / size): a GT normal map rasterised at 128² holds less fine detail
    than at 256², so the priors' blurs cost less there, and without this the normal rows would be
    about 2 dB easier at 128² than at 256² (docs/data.md).
    """
    cells = shared.shape_field.shape[0]
    field = shared.shape_field * np.sqrt(256.0 / size)
    planes = [
        scipy.ndimage.zoom(field[..., c], size / cells, order=3, mode="nearest") for c in range(2)
    ]
    offsets = np.stack([p[:size, :size] for p in planes], axis=-1)
    return np.concatenate([offsets, np.zeros((size, size, 1))], axis=-1)


# -------------------------------------------------------------------------------------------------
# Image helpers


def smooth(image: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian blur of std `sigma` px over the first two axes (`sigma` <= 0: unchanged).

    A true Gaussian, not box filters: a box of integer width cannot blur by less than ~0.6 px, so
    at 128² (sizes halve) the small blurs of version 2 vanished and the priors got sharper.
    """
    if sigma <= 0:
        return image
    sigmas = (sigma, sigma) + (0,) * (image.ndim - 2)
    return scipy.ndimage.gaussian_filter(image, sigmas, mode="nearest", truncate=3.0)


def masked_blur(image: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Blur that averages only the pixels of `mask` (no dark halo at its edge). [H, W, C]."""
    weight = smooth(mask.astype(np.float64), sigma)
    out = smooth(image * mask[..., None], sigma)
    return out / np.maximum(weight, 1e-6)[..., None]


def class_blur(values: np.ndarray, classes: np.ndarray, sigma: float) -> np.ndarray:
    """Blur [H, W] values inside each material class only, so class boundaries stay sharp."""
    out = np.zeros_like(values)
    for k in np.unique(classes[classes >= 0]):
        inside = classes == k
        out[inside] = masked_blur(values[..., None], inside, sigma)[..., 0][inside]
    return out


def signed(rng: np.random.Generator, spread: float, size=None):
    """A random error of typical size `spread`: |x| uniform in [0.5, 1.5] spread, random sign.

    Unlike a normal draw it has no tail, so the mean PSNR of a few dozen views varies little from
    split to split (the calibration band is 1.5 dB).
    """
    return spread * rng.choice([-1.0, 1.0], size) * rng.uniform(0.5, 1.5, size)


def _linear(srgb: np.ndarray) -> np.ndarray:
    return np.asarray(bsdf.srgb_to_linear(np.asarray(srgb, np.float32)), np.float64)


def _srgb(linear: np.ndarray) -> np.ndarray:
    return np.asarray(bsdf.linear_to_srgb(np.asarray(linear, np.float32)), np.float64)


# -------------------------------------------------------------------------------------------------
# The three kinds of map


def smooth_shape(gt_normal: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Unit normals of the body without its fine detail: the GT normals blurred. [H, W, 3]."""
    return unit(masked_blur(2 * gt_normal - 1, mask, sigma))


def fitted_shading(normals, photo_lights, rotation) -> np.ndarray:
    """Diffuse shading the network explains the photo with: SH-9 light, eq. 14 without albedo.

    Args:
        normals: [H, W, 3] unit normals (the prior's smooth shape).
        photo_lights: the photo's DirectionalLights (camera space).
        rotation: [3, 3] the light misestimate.

    Returns:
        [H, W, 3] `E(n) / pi * n_z` (the paper's f_r carries `* no`; wo = +z), floored at 1e-3.
    """
    directions = np.asarray(photo_lights.direction, np.float64) @ rotation.T
    radiance = np.asarray(photo_lights.radiance, np.float64)
    coeffs = np.asarray(envmap.sh9_basis(jnp.asarray(directions))).T @ radiance  # [9, 3]
    irradiance = np.asarray(
        envmap.sh9_irradiance(jnp.asarray(coeffs, jnp.float32), jnp.asarray(normals, jnp.float32))
    )
    return np.maximum(irradiance / np.pi * np.maximum(normals[..., 2:3], 0.15), 1e-3)


def diffuse_prior(gt, photo, mask, classes, photo_lights, settings, shared, scale, rng):
    """`GT^(1-leak) (photo / S)^leak`, with gains, cast and blur (see the module docstring).

    The light misestimate is the shared rotation then the prior's own; the albedo gain is the
    shared per-class gain times the prior's global one, the cast the shared one times its own.

    Returns:
        [H, W, 3] sRGB in [0, 1], 0 off the body.
    """
    own = body.axis_angle(rng.normal(size=3), np.radians(settings.light_error_deg))
    shape = smooth_shape(gt["normal"], mask, settings.shape_sigma * scale)
    shading = fitted_shading(shape, photo_lights, own @ shared.light_rotation)
    explained = np.clip(_linear(photo) / shading, 1e-3, 1.0)
    truth = np.maximum(_linear(gt["diffuse"]), 1e-3)
    albedo = truth ** (1 - settings.leak) * explained**settings.leak
    region_gain = np.where(classes >= 0, 1 + shared.diffuse_gain[np.maximum(classes, 0)], 1.0)
    albedo *= region_gain[..., None] * (1 + shared.diffuse_cast)
    albedo *= (1 + signed(rng, settings.gain_sd)) * (1 + signed(rng, settings.cast_sd, 3))
    albedo = masked_blur(np.clip(albedo, 0, 1), mask, settings.diffuse_sigma * scale)
    return np.where(mask[..., None], np.clip(_srgb(albedo), 0, 1), 0.0)


def normal_prior(gt, photo, mask, settings, shared, scale, rng) -> np.ndarray:
    """A smooth body shape with the shared shape error and tilt, plus hallucinated detail.

    Returns:
        [H, W, 3] stored encoding (n + 1) / 2, 0 off the body.
    """
    shape = smooth_shape(gt["normal"], mask, settings.normal_sigma * scale)
    shape = unit(shape + shape_error_field(shared, mask.shape[0])) @ shared.tilt.T
    log_luminance = smooth(np.log(_linear(photo).mean(axis=-1) + 1e-3), scale)
    rows, columns = np.gradient(log_luminance)
    # Gradients per pixel of a 256² image, so the invented relief does not depend on resolution.
    bumps = settings.detail * scale * np.stack([columns, -rows, np.zeros_like(rows)], axis=-1)
    normal = unit(shape + bumps)
    if settings.tilt_deg:
        normal = normal @ body.axis_angle(rng.normal(size=3), np.radians(settings.tilt_deg)).T
    return np.where(mask[..., None], encode_normal(unit(normal)), 0.0)


def scalar_prior(truth, classes, photo, mask, settings, shared, generic, scale, rng):
    """Per-class value with shared and own gain/offset, confusion and kept detail, smoothed.

    Args:
        truth: [H, W, 1] the GT map.
        classes: [H, W] material class index (-1 off the body).
        photo: [H, W, 3] sRGB photo.
        mask: [H, W] bool.
        settings: ScalarSettings (the prior's own part).
        shared: ([len(CLASSES)] gains, [len(CLASSES)] offsets), this map's shared part.
        generic: the value a network falls back to where the photo shows nothing.
        scale: image size / 256.
        rng: the view's generator.

    Returns:
        [H, W, 1] in [0, 1], 0 off the body.
    """
    shared_gain, shared_offset = shared
    value = truth[..., 0].astype(np.float64)
    present = [int(k) for k in np.unique(classes) if k >= 0]
    means = {k: float(value[classes == k].mean()) for k in present}
    out = np.zeros_like(value)
    for k in present:
        inside = classes == k
        source = k
        others = [g for g in GARMENTS if g in present and g != k]
        if k in GARMENTS and others and rng.uniform() < settings.confuse:
            source = others[int(rng.integers(len(others)))]
        gain = (1 + shared_gain[k]) * (1 + signed(rng, settings.gain_sd))
        offset = shared_offset[k] + signed(rng, settings.offset_sd)
        out[inside] = means[source] * gain + offset + settings.keep * (value[inside] - means[k])
    out = class_blur(out, classes, settings.sigma * scale)
    grey = photo.mean(axis=-1)
    unseen = np.clip(
        np.clip((0.06 - grey) / 0.06, 0, 1) + np.clip((grey - 0.95) / 0.05, 0, 1), 0, 1
    )
    out += unseen * settings.dark_weight * (generic - out)
    return np.where(mask, np.clip(out, 0, 1), 0.0)[..., None]


def prior_maps(prefix, settings, shared, gt, classes, photo, mask, photo_lights, rng) -> dict:
    """Every map of one prior network for one view.

    Args:
        prefix: "hm" or "afhr" (the guidance file prefix).
        settings: PriorSettings (the prior's own error).
        shared: the subject's SharedError (`draw_shared`), the same for both priors.
        gt: GT maps in stored encodings (as written).
        classes: [H, W] material class index (-1 off the body).
        photo: [H, W, 3] the photo, sRGB as written.
        mask: [H, W] bool body mask.
        photo_lights: the photo's DirectionalLights.
        rng: the view's generator for this prior's own error.

    Returns:
        dict "<prefix>_normal", "<prefix>_diffuse", "<prefix>_roughness", "<prefix>_specular"
        and, when the network predicts it, "<prefix>_sss".
    """
    scale = mask.shape[0] / 256.0
    out = {
        f"{prefix}_normal": normal_prior(gt, photo, mask, settings, shared, scale, rng),
        f"{prefix}_diffuse": diffuse_prior(
            gt, photo, mask, classes, photo_lights, settings, shared, scale, rng
        ),
    }
    for name in ("roughness", "specular", "sss"):
        scalar = getattr(settings, name)
        if scalar is not None:
            out[f"{prefix}_{name}"] = scalar_prior(
                gt[name],
                classes,
                photo,
                mask,
                scalar,
                shared.scalar[name],
                GENERIC_VALUE[name],
                scale,
                rng,
            )
    return out


def priors(gt, classes, photo, mask, photo_lights, rng, shared_rng) -> dict:
    """The HM prior (five maps) and the AFHR prior (four maps) of one view.

    Args:
        gt, classes, photo, mask, photo_lights: as `prior_maps`.
        rng: the view's generator of the priors' own errors.
        shared_rng: the subject's generator of the shared error (the same for all its views).
    """
    shared = draw_shared(shared_rng)
    return {
        **prior_maps("hm", HM, shared, gt, classes, photo, mask, photo_lights, rng),
        **prior_maps("afhr", AFHR, shared, gt, classes, photo, mask, photo_lights, rng),
    }
