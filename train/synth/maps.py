"""Ground-truth material maps, DensePose IUV and the simulated guidance priors (DESIGN §7).

All numpy, per view. Maps are returned in their stored encodings (DESIGN §3): normal `(n+1)/2`,
diffuse sRGB, roughness / specular / sss linear, all in [0, 1], and 0 outside the body.

Material classes: skin, eye, top, trousers, shoes. Which garment covers a pixel is decided from
per-vertex "limb coordinates" interpolated over the surface (0 at the shoulder / hip, 1 at the
elbow / knee, 2 at the wrist / ankle), so sleeve and trouser lengths are per-subject thresholds
with clean, curved boundaries. Cloth patterns are solid textures of the rest-pose surface point
(decimetres), so they stick to the body whatever the pose; their height field bumps the normal.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import numpy as np
import scipy.ndimage
import skimage.io

import bsdf
from bsdf import vec
from hafmat_jax import io
from train import body, raster

CLASSES = ("skin", "eye", "top", "trousers", "shoes")
REGIONS = ("torso", "head", "arm", "leg")
PATTERNS = ("plain", "stripes", "checks", "denim", "knit")

# Linear skin albedo at the two ends of the melanin axis (measured skin reflectance is roughly
# 0.55/0.38/0.30 for light and 0.12/0.07/0.05 for dark skin in linear sRGB).
LIGHT_SKIN = np.asarray([0.56, 0.39, 0.31])
DARK_SKIN = np.asarray([0.11, 0.065, 0.045])


@dataclass(frozen=True)
class Garment:
    """One piece of clothing: colours (linear), pattern, and its reflectance."""

    colour: np.ndarray  # [3] linear albedo
    second: np.ndarray  # [3] linear albedo of the pattern's second colour
    pattern: str  # one of PATTERNS
    period: float  # pattern period in decimetres of the rest-pose body
    bump: float  # height of the bump field, in camera units per unit pattern height
    roughness: float
    specular: float


@dataclass(frozen=True)
class Look:
    """The appearance of one subject: skin, where the clothes end, and the three garments."""

    skin: np.ndarray  # [3] linear albedo
    skin_roughness: float
    skin_specular: float
    skin_sss: float
    sleeve: float  # the top covers arm coordinates below this (0 sleeveless .. 2 long sleeves)
    trouser: float  # trousers cover leg coordinates below this (0.6 shorts .. 2 long)
    waist: float  # rest-pose height (dm) where the top meets the trousers
    neckline: float  # rest-pose height (dm) above which the top leaves the skin bare
    top: Garment
    trousers: Garment
    shoes: Garment
    noise: np.ndarray  # [8, 5] random plane waves (direction 3, frequency, phase) for variation


def _random_colour(rng: np.random.Generator, dark: bool = False) -> np.ndarray:
    """A linear albedo drawn from a clothing-like palette (desaturated, sometimes vivid)."""
    hue = rng.uniform(0, 1)
    saturation = rng.uniform(0.0, 0.8) if not dark else rng.uniform(0.0, 0.3)
    value = rng.uniform(0.08, 0.75) if not dark else rng.uniform(0.03, 0.2)
    rgb = np.clip(np.abs(np.mod(hue * 6 + np.asarray([0, 4, 2]), 6) - 3) - 1, 0, 1)
    return io.decode_albedo(value * (1 - saturation + saturation * rgb)).astype(np.float64)


PATTERN_PERIODS = {  # decimetres of the rest-pose body: (low, high)
    "plain": (1.0, 1.0),
    "stripes": (0.3, 1.2),
    "checks": (0.4, 1.2),
    "denim": (0.12, 0.25),
    "knit": (0.12, 0.3),
}
PATTERN_BUMPS = {"plain": 0.004, "stripes": 0.002, "checks": 0.002, "denim": 0.003, "knit": 0.006}


def _garment(rng: np.random.Generator, kind: str) -> Garment:
    """A random garment of `kind` ("top", "trousers" or "shoes")."""
    if kind == "shoes":
        colour = _random_colour(rng, dark=rng.uniform() < 0.6)
        roughness, specular = rng.uniform(0.3, 0.7), rng.uniform(0.06, 0.25)
        return Garment(colour, colour * 0.8, "plain", 0.3, 0.002, roughness, specular)
    weights = [0.35, 0.2, 0.15, 0.15, 0.15] if kind == "trousers" else [0.35, 0.2, 0.15, 0.05, 0.25]
    pattern = str(rng.choice(PATTERNS, p=weights))
    colour = _random_colour(rng)
    if pattern in ("stripes", "checks"):
        second = _random_colour(rng)
    else:
        second = colour * rng.uniform(0.6, 0.9)
    period = rng.uniform(*PATTERN_PERIODS[pattern])
    bump = PATTERN_BUMPS[pattern] * rng.uniform(0.6, 1.4)
    roughness, specular = rng.uniform(0.65, 0.95), rng.uniform(0.02, 0.08)
    return Garment(colour, second, pattern, period, bump, roughness, specular)


def sample_look(rng: np.random.Generator, melanin: float, heights: dict[str, float]) -> Look:
    """Draw one subject's appearance.

    Args:
        rng: numpy random generator.
        melanin: 0 light .. 1 dark skin.
        heights: rest-pose heights (dm) of "hip" (pelvis), "chest" (top of the spine) and "neck"
            (neck base) of this subject.

    Returns:
        Look.
    """
    skin = (LIGHT_SKIN + (DARK_SKIN - LIGHT_SKIN) * melanin) * rng.uniform(0.92, 1.08, 3)
    directions = rng.normal(size=(8, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    noise = np.concatenate(
        [directions, rng.uniform(1.0, 6.0, (8, 1)), rng.uniform(0, 2 * np.pi, (8, 1))], axis=1
    )
    return Look(
        skin=skin,
        skin_roughness=rng.uniform(0.4, 0.65),
        skin_specular=rng.uniform(0.04, 0.14),
        skin_sss=rng.uniform(0.55, 0.9),
        sleeve=float(rng.choice([-0.05, 0.35, 0.6, 1.9])),
        trouser=float(rng.choice([0.55, 0.8, 1.5, 1.96], p=[0.2, 0.15, 0.15, 0.5])),
        waist=heights["hip"] + rng.uniform(0.3, 0.9),
        neckline=heights["neck"] - rng.uniform(0.1, 0.9),
        top=_garment(rng, "top"),
        trousers=_garment(rng, "trousers"),
        shoes=_garment(rng, "shoes"),
        noise=noise,
    )


_safe_normalize = jax.jit(vec.safe_normalize)
_linear_to_srgb = jax.jit(bsdf.linear_to_srgb)


def unit(vectors: np.ndarray) -> np.ndarray:
    """`bsdf.vec.safe_normalize` on a numpy array (zero vectors stay zero). [..., 3] float64."""
    return np.asarray(_safe_normalize(np.asarray(vectors, np.float32)), np.float64)


# -------------------------------------------------------------------------------------------------
# Per-vertex fields of a shaped (rest-pose) subject


def _chain_coordinate(points: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Position along a 3-joint chain: t in [0, 1] on the first segment, 1 + t on the second.

    Args:
        points: [N, 3].
        joints: [3, 3] the chain's joints (e.g. shoulder, elbow, wrist).

    Returns:
        [N] coordinate in [0, 2] (beyond the last joint it keeps growing with the distance).
    """
    best = None
    for k in range(2):
        start, end = joints[k], joints[k + 1]
        axis = end - start
        length2 = float(axis @ axis)
        t = (points - start) @ axis / length2
        distance = np.linalg.norm(points - (start + np.clip(t, 0, 1)[:, None] * axis), axis=1)
        value = k + np.clip(t, 0, 1 if k == 0 else None)
        if best is None:
            best, best_distance = value, distance
        else:
            closer = distance < best_distance
            best = np.where(closer, value, best)
            best_distance = np.where(closer, distance, best_distance)
    return best


def vertex_fields(assets: body.BodyAssets, shaped: np.ndarray, heads: np.ndarray) -> dict:
    """Per-vertex fields used to place clothes: region one-hot, arm and leg coordinates.

    Args:
        assets: the loaded body assets.
        shaped: [V, 3] rest-pose (shaped, unposed) positions.
        heads: [B, 3] bone heads on the shaped mesh.

    Returns:
        dict with "region" [V, 4] (REGIONS one-hot), "arm" [V], "leg" [V] (limb coordinate, -1 off
        the limb), "rest" [V, 3].
    """
    part_names = np.asarray(body.COARSE_PARTS)[assets.vertex_part]
    region = np.zeros((len(shaped), len(REGIONS)))
    arm = np.full(len(shaped), -1.0)
    leg = np.full(len(shaped), -1.0)
    region[part_names == "torso", 0] = 1
    region[part_names == "head", 1] = 1
    for side in ("L", "R"):
        arm_parts = np.isin(part_names, [f"upperarm.{side}", f"lowerarm.{side}", f"hand.{side}"])
        leg_parts = np.isin(part_names, [f"upperleg.{side}", f"lowerleg.{side}", f"foot.{side}"])
        region[arm_parts, 2] = 1
        region[leg_parts, 3] = 1
        arm_joints = heads[
            [assets.bone_index(f"{b}.{side}") for b in ("upperarm01", "lowerarm01", "wrist")]
        ]
        leg_joints = heads[
            [assets.bone_index(f"{b}.{side}") for b in ("upperleg01", "lowerleg01", "foot")]
        ]
        arm[arm_parts] = _chain_coordinate(shaped[arm_parts], arm_joints)
        leg[leg_parts] = _chain_coordinate(shaped[leg_parts], leg_joints)
        # Hands and feet sit past the chain's end whatever their distance to it.
        arm[part_names == f"hand.{side}"] = np.maximum(arm[part_names == f"hand.{side}"], 2.05)
        leg[part_names == f"foot.{side}"] = np.maximum(leg[part_names == f"foot.{side}"], 2.05)
    return {"region": region, "arm": arm, "leg": leg, "rest": shaped}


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
        "sss" [H, W, 1], zero outside the body; classes [H, W] index into CLASSES (-1 outside).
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
        "normal": np.where(covered[..., None], (normal + 1) / 2, 0.0),
        "diffuse": np.where(covered[..., None], srgb, 0.0),
        "roughness": image(np.clip(roughness, 0.02, 1), 1),
        "specular": image(np.clip(specular, 0, 1), 1),
        "sss": image(np.clip(sss, 0, 1), 1),
    }
    return maps, class_image


# -------------------------------------------------------------------------------------------------
# DensePose


@functools.lru_cache(maxsize=1)
def densepose_tables() -> tuple[np.ndarray, np.ndarray]:
    """Per-triangle DensePose index (1..24) and per-corner chart UV in [0, 1] of the base mesh.

    The index comes from the triangle's coarse part (largest skin weight of its first corner) and,
    for the parts DensePose splits, the side the rest-pose face looks to (back/front; for the head
    the body's right/left). Chart UVs are the MakeHuman UVs rescaled to fill [0, 1]^2 per index.

    Returns:
        index [F] int, uv [F, 3, 2].
    """
    assets = body.load_assets()
    vertices = assets.vertices
    tri = assets.triangles
    normals = np.cross(
        vertices[tri[:, 1]] - vertices[tri[:, 0]], vertices[tri[:, 2]] - vertices[tri[:, 0]]
    )
    centroid_x = vertices[tri].mean(axis=1)[:, 0]
    part = assets.vertex_part[tri[:, 0]]
    index = np.zeros(len(tri), np.int64)
    for p, name in enumerate(body.COARSE_PARTS):
        back, front = body.DENSEPOSE_INDEX[name]
        chosen = part == p
        # The second index of a pair: the front, or for the head its left half (+x).
        second = centroid_x >= 0 if name == "head" else normals[:, 2] >= 0
        index[chosen] = np.where(second[chosen], front, back)
    uv = assets.triangle_uv.copy()
    for i in np.unique(index):
        chosen = index == i
        low = uv[chosen].reshape(-1, 2).min(axis=0)
        high = uv[chosen].reshape(-1, 2).max(axis=0)
        uv[chosen] = (uv[chosen] - low) / np.maximum(high - low, 1e-9)
    return index, uv


def densepose_map(fragments: raster.Fragments) -> np.ndarray:
    """DensePose IUV of a view, stored as (I/24, U, V); 0 on the background.

    Args:
        fragments: rasteriser output of the (GT) body.

    Returns:
        [H, W, 3] in [0, 1].
    """
    index, uv = densepose_tables()
    covered = fragments.triangle >= 0
    part = np.where(covered, index[np.maximum(fragments.triangle, 0)], 0)
    chart = raster.interpolate(fragments, uv)
    return np.concatenate([(part / 24.0)[..., None], np.clip(chart, 0, 1)], axis=-1)


# -------------------------------------------------------------------------------------------------
# Priors


def _smooth(image: np.ndarray, sigma: float) -> np.ndarray:
    """A near-Gaussian blur of std `sigma` px over the first two axes: two box filters.

    Box filters cost the same per pixel whatever their width (running sums), unlike a Gaussian
    kernel; two passes of width w have variance 2 (w^2 - 1)/12 = sigma^2.
    """
    width = max(1, round(np.sqrt(6 * sigma * sigma + 1)))
    size = (width, width) + (1,) * (image.ndim - 2)
    return scipy.ndimage.uniform_filter(scipy.ndimage.uniform_filter(image, size), size)


def _masked_blur(image: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Blur that averages only body pixels (no dark halo at the silhouette). [H, W, C]."""
    weight = _smooth(mask.astype(np.float32), sigma)
    out = _smooth((image * mask[..., None]).astype(np.float32), sigma)
    return out / np.maximum(weight, 1e-6)[..., None]


def _normalised_normal_map(encoded: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return np.where(mask[..., None], (unit(2 * encoded - 1) + 1) / 2, 0.0)


def hm_prior(maps: dict, mask: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The HumanMaterial prior: all five maps, globally right but blurry, with mild noise.

    Args:
        maps: ground-truth maps (stored encodings).
        mask: [H, W] bool body mask.
        rng: numpy random generator.

    Returns:
        dict "hm_normal", "hm_diffuse", "hm_roughness", "hm_specular", "hm_sss".
    """
    size = mask.shape[0]
    sigma = size * rng.uniform(0.008, 0.016)
    names = list(maps)
    stacked = np.concatenate([maps[name] for name in names], axis=-1).astype(np.float32)
    blurred = _masked_blur(stacked, mask, sigma)  # one blur for all five maps
    noisy = blurred + 0.015 * rng.standard_normal(blurred.shape, dtype=np.float32)
    out, start = {}, 0
    for name in names:
        value = noisy[..., start : start + maps[name].shape[-1]]
        start += maps[name].shape[-1]
        if name == "normal":
            out["hm_normal"] = _normalised_normal_map(value, mask)
        else:
            out[f"hm_{name}"] = np.where(mask[..., None], np.clip(value, 0, 1), 0.0)
    return out


def afhr_prior(maps: dict, mask: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The AFHR prior: four maps (no SSS), sharp but biased (gain, offset, colour cast, tilt).

    Args:
        maps: ground-truth maps (stored encodings).
        mask: [H, W] bool body mask.
        rng: numpy random generator.

    Returns:
        dict "afhr_normal", "afhr_diffuse", "afhr_roughness", "afhr_specular".
    """
    m = mask[..., None]
    normal = 2 * maps["normal"] - 1
    tilt = body.axis_angle(rng.normal(size=3), np.radians(rng.uniform(2, 6)))
    detail = normal - _masked_blur(normal, mask, 2.0)  # exaggerate the fine detail a little
    normal = (normal + rng.uniform(0.2, 0.6) * detail) @ tilt.T
    cast = rng.uniform(0.8, 1.2, 3)
    diffuse = maps["diffuse"] * cast * rng.uniform(0.85, 1.15) + rng.uniform(-0.05, 0.05)

    def scalar(value, spread):
        return value * rng.uniform(1 - spread, 1 + spread) + rng.uniform(-0.08, 0.08)

    return {
        "afhr_normal": _normalised_normal_map((normal + 1) / 2, mask),
        "afhr_diffuse": np.where(m, np.clip(diffuse, 0, 1), 0.0),
        "afhr_roughness": np.where(m, np.clip(scalar(maps["roughness"], 0.3), 0, 1), 0.0),
        "afhr_specular": np.where(m, np.clip(scalar(maps["specular"], 0.5), 0, 1), 0.0),
    }
