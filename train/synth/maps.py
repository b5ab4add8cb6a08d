"""The five ground-truth material maps of one view (docs/data.md), in their stored encodings.

All numpy, per view. Maps are returned in their stored encodings (docs/conventions.md,
`hafmat_jax.schema`): normal `encode_normal`, diffuse sRGB, roughness / specular / sss linear, all
in [0, 1], and 0 outside the body. Which class covers a pixel follows `look.vertex_fields`; cloth
patterns are solid textures of the rest-pose surface point (decimetres), so they stick to the body
whatever the pose, and their height field bumps the normal.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import skimage.io

import bsdf
from hafmat_jax import body, raster
from hafmat_jax.body_guidance import unit
from hafmat_jax.schema import encode_normal
from train.synth.look import Garment, Look

_linear_to_srgb = jax.jit(bsdf.linear_to_srgb)


# -------------------------------------------------------------------------------------------------
# Textures


@functools.lru_cache(maxsize=1)
def skin_sss_texture() -> np.ndarray:
    """MakeHuman's skin SSS map (`sss.png`, UV space) at 512², normalised to mean 1: [512, 512]."""
    image = skimage.io.imread(body.MAKEHUMAN / "sss.png")[..., 0].astype(np.float64)
    small = image.reshape(512, 4, 512, 4).mean(axis=(1, 3))
    return small / small.mean()


def _sample_uv(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest lookup of a [T, T] texture at uv [N, 2] (v = 0 is the bottom row, as in obj)."""
    size = texture.shape[0]
    column = np.clip((uv[:, 0] * size).astype(np.int64), 0, size - 1)
    row = np.clip(((1 - uv[:, 1]) * size).astype(np.int64), 0, size - 1)
    return texture[row, column]


def _noise(points: np.ndarray, waves: np.ndarray, scale: float) -> np.ndarray:
    """Smooth band-limited noise in about [-1, 1]: a sum of random plane waves. [N]."""
    phase = (points @ waves[:, :3].T) * waves[:, 3] * scale + waves[:, 4]
    return np.sin(phase).sum(axis=1) / np.sqrt(len(waves) / 2)


def _pattern(garment: Garment, points: np.ndarray, waves: np.ndarray):
    """Colour mix (0 = colour, 1 = second) and bump height of a garment at rest points [N, 3]."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    frequency = 2 * np.pi / garment.period
    fine = _noise(points, waves, 3.0)
    if garment.pattern == "stripes":
        mix = 0.5 + 0.5 * np.tanh(4 * np.sin(frequency * y))
        height = 0.2 * fine
    elif garment.pattern == "checks":
        mix = 0.5 + 0.5 * np.tanh(4 * np.sin(frequency * x) * np.sin(frequency * y))
        height = 0.2 * fine
    elif garment.pattern == "denim":  # diagonal twill ridges
        ridges = np.sin(frequency * (x + y + z))
        mix = 0.5 + 0.3 * ridges + 0.2 * fine
        height = ridges
    elif garment.pattern == "knit":  # vertical ribs
        angle = np.arctan2(x, z)
        ridges = np.abs(np.sin(frequency * 10 * angle / (2 * np.pi) * 2 + 0.3 * fine)) * 2 - 1
        mix = 0.3 + 0.3 * ridges
        height = ridges
    else:
        mix = 0.15 + 0.15 * fine
        height = fine
    folds = _noise(points, waves, 0.6)  # broad folds and wrinkles
    return np.clip(mix, 0, 1), height + 2.0 * folds


# -------------------------------------------------------------------------------------------------
# Ground truth


def _bumped_normals(normal: np.ndarray, height: np.ndarray, same: np.ndarray, pixel: float):
    """Perturb unit normals [H, W, 3] by the screen-space gradient of a height image [H, W].

    Differences are taken only between neighbours of the same class (`same` [H, W] class ids), so
    silhouettes and garment edges do not crease.
    """
    grad_x = np.zeros_like(height)
    grad_y = np.zeros_like(height)
    right_ok = same[:, 1:] == same[:, :-1]
    down_ok = same[1:, :] == same[:-1, :]
    dx = np.where(right_ok, height[:, 1:] - height[:, :-1], 0.0)
    dy = np.where(down_ok, height[1:, :] - height[:-1, :], 0.0)
    grad_x[:, :-1] += dx
    grad_x[:, 1:] += dx
    grad_y[:-1, :] += dy
    grad_y[1:, :] += dy
    # Central differences (halved sums) over 2 pixels; rows grow downward while y grows upward.
    slope_x = grad_x / (2 * pixel)
    slope_y = -grad_y / (2 * pixel)
    return unit(normal - np.stack([slope_x, slope_y, np.zeros_like(slope_x)], axis=-1))


def material_maps(
    assets: body.BodyAssets,
    fields: dict,
    look: Look,
    fragments: raster.Fragments,
    vertex_normals: np.ndarray,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The five ground-truth maps of one view, in stored encodings.

    Args:
        assets: body assets (triangles, uvs, eye flags).
        fields: `vertex_fields` of the subject.
        look: the subject's appearance.
        fragments: rasteriser output of the posed body in camera space.
        vertex_normals: [V, 3] camera-space unit normals of the posed body.

    Returns:
        (maps, classes): maps "normal" [H, W, 3], "diffuse" [H, W, 3], "roughness", "specular",
        "sss" [H, W, 1], zero outside the body; classes [H, W] index into look.CLASSES (-1 outside).
    """
    height, width = fragments.triangle.shape
    covered = fragments.triangle >= 0
    triangles = assets.triangles

    def at_pixels(vertex_values):
        return raster.interpolate_vertices(fragments, triangles, vertex_values)

    rest = at_pixels(fields["rest"])
    region = at_pixels(fields["region"]).argmax(axis=1)
    limbs = at_pixels(np.stack([fields["arm"], fields["leg"]], axis=1))
    arm, leg = limbs[:, 0], limbs[:, 1]
    uv = raster.interpolate(fragments, assets.triangle_uv)[covered]
    normal = np.zeros((height, width, 3))
    normal[covered] = at_pixels(vertex_normals)
    normal = unit(normal)
    eye = assets.triangle_is_eye[np.maximum(fragments.triangle, 0)][covered]

    torso, _, is_arm, is_leg = (region == k for k in range(4))
    y = rest[:, 1]
    klass = np.zeros(len(rest), np.int64)  # skin
    top = (torso & (y >= look.waist) & (y < look.neckline)) | (is_arm & (arm < look.sleeve))
    trousers = (torso & (y < look.waist)) | (is_leg & (leg < look.trouser))
    shoes = is_leg & (leg > 1.93)
    klass[top] = 2
    klass[trousers] = 3
    klass[shoes] = 4
    klass[eye] = 1

    diffuse = np.zeros((len(rest), 3))
    roughness = np.zeros(len(rest))
    specular = np.zeros(len(rest))
    sss = np.zeros(len(rest))
    bump = np.zeros(len(rest))

    skin = klass == 0
    variation = _noise(rest[skin], look.noise, 1.0)
    diffuse[skin] = look.skin * (1 + 0.06 * variation)[:, None]
    roughness[skin] = look.skin_roughness + 0.04 * variation
    specular[skin] = look.skin_specular
    sss_texture = _sample_uv(skin_sss_texture(), uv[skin])
    sss[skin] = look.skin_sss * sss_texture

    eyes = klass == 1
    diffuse[eyes] = 0.7
    roughness[eyes] = 0.1
    specular[eyes] = 0.05
    sss[eyes] = 0.2

    for k, garment in ((2, look.top), (3, look.trousers), (4, look.shoes)):
        chosen = klass == k
        mix, relief = _pattern(garment, rest[chosen], look.noise)
        diffuse[chosen] = garment.colour + mix[:, None] * (garment.second - garment.colour)
        roughness[chosen] = garment.roughness + 0.05 * (relief / 3)
        specular[chosen] = garment.specular
        bump[chosen] = garment.bump * relief

    class_image = np.full((height, width), -1, np.int64)
    class_image[covered] = klass
    bump_image = np.zeros((height, width))
    bump_image[covered] = bump
    normal = _bumped_normals(normal, bump_image, class_image, 2.0 / width)

    def image(values, channels):
        out = np.zeros((height, width, channels))
        out[covered] = values.reshape(len(values), channels)
        return out

    # sRGB on the whole (fixed-shape) image so the jitted curve compiles once per resolution.
    srgb = np.asarray(_linear_to_srgb(image(diffuse, 3).astype(np.float32)), np.float64)
    maps = {
        "normal": np.where(covered[..., None], encode_normal(normal), 0.0),
        "diffuse": np.where(covered[..., None], srgb, 0.0),
        "roughness": image(np.clip(roughness, 0.02, 1), 1),
        "specular": image(np.clip(specular, 0, 1), 1),
        "sss": image(np.clip(sss, 0, 1), 1),
    }
    return maps, class_image
