"""Environment maps of the synthetic data: the photos' HDRIs, the five relighting maps, backdrops.

The vendored HDRIs (`assets/hdri/`) split in two: four light the relit ground truth (RELIT_ENVMAPS,
stored in the dataset's `envmaps/` with the synthetic "syn" sky), all others light the photos, so
relit evaluation is under lighting no photo was taken in. Every map is area-downsampled to
ENV_HEIGHT x 2 ENV_HEIGHT; a photo's backdrop is looked up in a sharper BACKGROUND_HEIGHT copy.
"""

from __future__ import annotations

import functools
import math
import pathlib

import numpy as np

import bsdf
from hafmat_jax import io
from hafmat_jax.errors import InputError
from hafmat_jax.schema import ENVMAP_DIR, ENVMAP_NAMES

ROOT = pathlib.Path(__file__).resolve().parents[2]
HDRI_DIR = ROOT / "assets" / "hdri"

ENV_HEIGHT = 128  # stored envmaps and the photo's light sampling: 128 x 256
BACKGROUND_HEIGHT = 256  # the photo's background is looked up in a 256 x 512 copy
# Directional lights sampled from each environment: the photo's HDRI and each relit map (recorded
# in meta.json). One count for all six lets one vmapped render serve them (render.shade_block).
ENV_SAMPLES = 128
BACKGROUND_FOV_DEG = 60.0  # field of view of the virtual pinhole that sees the background

# The four "real" relighting environments and their fixed settings (exposure is normalised):
# name -> (HDRI under assets/hdri, yaw in degrees, sampling seed).
RELIT_ENVMAPS = {
    "real_1": ("pmndrs/park.exr", 30.0, 7),
    "real_2": ("blender/interior.exr", 120.0, 8),
    "real_3": ("blender/sunset.exr", 250.0, 9),
    "real_4": ("pmndrs/warehouse.exr", 300.0, 10),
}
SYN_SOURCE = (
    "synthetic: blue sky gradient over a brown ground with a warm sun disc "
    "(radius 3 deg, elevation 35 deg, azimuth 50 deg)"
)
SYN_SEED = 11


def _downsample(env: np.ndarray, height: int) -> np.ndarray:
    """Area-average an [H, 2H, 3] map to [height, 2 height, 3] (H a multiple of height)."""
    factor = env.shape[0] // height
    if factor * height != env.shape[0]:
        raise InputError(f"envmap height {env.shape[0]} is not a multiple of {height}")
    return env.reshape(height, factor, 2 * height, factor, 3).mean(axis=(1, 3))


def _mean_luminance(env: np.ndarray) -> float:
    """Solid-angle weighted mean luminance of an equirect map (the uniform-sky equivalent)."""
    weights = np.asarray(bsdf.envmap_solid_angles(env.shape[0], env.shape[1]), np.float64)
    lum = env[..., :3] @ np.asarray([0.2126, 0.7152, 0.0722])
    return float((lum * weights).sum() / weights.sum())


def synthetic_envmap(height: int = ENV_HEIGHT) -> np.ndarray:
    """The "syn" relighting environment (SYN_SOURCE): [height, 2 height, 3] linear radiance."""
    directions = np.asarray(bsdf.envmap_directions(height, 2 * height), np.float64)
    up = directions[..., 1:2]
    sky = np.where(
        up > 0,
        np.asarray([0.35, 0.55, 1.0]) * (1 - up) ** 2 + np.asarray([0.1, 0.25, 0.8]) * up,
        np.asarray([0.22, 0.16, 0.1]) * (1 + 0.5 * up),
    )
    elevation, azimuth = np.radians(35.0), np.radians(50.0)
    sun = np.asarray(
        [
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
            np.cos(elevation) * np.cos(azimuth),
        ]
    )
    in_sun = directions @ sun > np.cos(np.radians(3.0))
    return (sky + in_sun[..., None] * np.asarray([60.0, 48.0, 33.0])).astype(np.float32)


@functools.lru_cache(maxsize=1)
def photo_hdris() -> tuple[tuple[str, np.ndarray, np.ndarray, float], ...]:
    """The HDRIs the photos are lit with (all vendored ones but the relighting four).

    Returns:
        tuple of (source path relative to the repo, lights map [128, 256, 3], background map
        [256, 512, 3], mean luminance of the lights map).
    """
    reserved = {source for source, _, _ in RELIT_ENVMAPS.values()}
    out = []
    for path in sorted(HDRI_DIR.glob("*/*.exr")):
        relative = f"{path.parent.name}/{path.name}"
        if relative in reserved:
            continue
        env = io.read_exr(path)[..., :3]
        lights_map = _downsample(env, ENV_HEIGHT).astype(np.float32)
        background = _downsample(env, BACKGROUND_HEIGHT).astype(np.float32)
        source = str(path.relative_to(ROOT))
        out.append((source, lights_map, background, _mean_luminance(lights_map)))
    return tuple(out)


def write_envmaps(root: pathlib.Path) -> dict:
    """Write envmaps/real_1..4.exr and syn.exr (128 x 256, float32) and their meta.json entries.

    Each exposure makes the map's mean luminance 1, so a white Lambertian surface under any of
    them reflects about its albedo.

    Returns:
        the meta.json "envmaps" object, keyed by schema.ENVMAP_NAMES in order.
    """
    maps = {}
    for name, (source, yaw_deg, seed) in RELIT_ENVMAPS.items():
        env = _downsample(io.read_exr(HDRI_DIR / source)[..., :3], ENV_HEIGHT)
        maps[name] = (env, f"assets/hdri/{source}", yaw_deg, seed)
    maps["syn"] = (synthetic_envmap(), SYN_SOURCE, 0.0, SYN_SEED)
    entries = {}
    for name in ENVMAP_NAMES:
        env, source, yaw_deg, seed = maps[name]
        file = f"{ENVMAP_DIR}/{name}.exr"
        io.write_exr(root / file, env.astype(np.float32))
        stored = io.read_exr(root / file)
        entries[name] = {
            "file": file,
            "source": source,
            "yaw_deg": yaw_deg,
            "exposure": float(f"{1.0 / _mean_luminance(stored):.6g}"),
            "samples": ENV_SAMPLES,
            "seed": seed,
        }
    return entries


def background(env: np.ndarray, exposure: float, yaw: float, size: int) -> np.ndarray:
    """What a pinhole behind the orthographic view sees of the HDRI: [size, size, 3] linear.

    The body is orthographic, but a constant background (the one pixel straight behind) would look
    wrong, so the backdrop is the map seen through a BACKGROUND_FOV_DEG pinhole looking along -z,
    with the map turned by the same yaw as its lights (bilinear lookup).

    Args:
        env: [h, 2h, 3] linear equirect map.
        exposure: radiance scale.
        yaw: radians the map is turned by (as `bsdf.envmap_lights` turns its lights).
        size: output side in pixels.
    """
    positions = np.asarray(bsdf.pixel_positions(size, size), np.float64)
    half = math.tan(math.radians(BACKGROUND_FOV_DEG) / 2)
    rays = np.stack(
        [positions[..., 0] * half, positions[..., 1] * half, -np.ones((size, size))], -1
    )
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    # Undo the yaw (bsdf.envmap.rotate_yaw turns phi into phi + yaw) to look the map up.
    cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
    x = rays[..., 0] * cos_yaw - rays[..., 2] * sin_yaw
    z = rays[..., 2] * cos_yaw + rays[..., 0] * sin_yaw
    theta = np.arccos(np.clip(rays[..., 1], -1, 1))
    phi = np.arctan2(x, z)
    height, width = env.shape[:2]
    row = theta / math.pi * height - 0.5
    column = (phi + math.pi) / (2 * math.pi) * width - 0.5
    r0 = np.clip(np.floor(row).astype(np.int64), 0, height - 1)
    r1 = np.clip(r0 + 1, 0, height - 1)
    c0 = np.floor(column).astype(np.int64)
    fr = np.clip(row - r0, 0, 1)[..., None]
    fc = (column - c0)[..., None]
    c1 = (c0 + 1) % width
    c0 = c0 % width
    top = env[r0, c0] * (1 - fc) + env[r0, c1] * fc
    bottom = env[r1, c0] * (1 - fc) + env[r1, c1] * fc
    return (top * (1 - fr) + bottom * fr) * exposure


def relighting_environments(samples: int | None = None) -> dict:
    """The viewer's environments (`hafmat_jax.viewer.load_environments`) of the five relighting
    maps a dataset's envmaps/ holds, for maps that come with no dataset (`hafmat view` of a
    prediction).

    Args:
        samples: lights per environment (None: each entry's own count).
    """
    import tempfile

    from hafmat_jax import viewer

    with tempfile.TemporaryDirectory() as tmp:
        root = pathlib.Path(tmp)
        return viewer.load_environments(root, {"envmaps": write_envmaps(root)}, samples=samples)
