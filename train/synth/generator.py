"""`hafmat synth`: the synthetic human dataset generator (DESIGN §6-7).

A subject is one MakeHuman body (macro shape, skin, clothes, pose); each of its views turns the body
(yaw within ±45°) in front of the orthographic camera and lights it with a random vendored HDRI.
Per view the generator rasterises the body (train/raster.py), builds the ground-truth maps and the
guidance (train/synth_maps.py), renders the photo and the six relit images with `bsdf`, and writes
the DESIGN §6 layout. docs/data.md explains the choices.

Reproducibility: the random streams are keyed by (seed, subject, view) only, so the same seed gives
the same bytes, and a subject does not change when more subjects are asked for. The relit images are
`bsdf.render` of the GT maps *as written* (decoded from their 8-bit values) under the lights that
`hafmat_jax.relight.lights_from_meta` builds from meta.json, so anyone can re-render them.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import functools
import json
import math
import pathlib
import shutil
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np

import bsdf
from hafmat_jax import figures, guidance, io, relight
from hafmat_jax.errors import InputError
from train import body, raster, synth_maps

VERSION = "1"
FORMAT = "hafmat-dataset/1"
ROOT = pathlib.Path(__file__).resolve().parents[1]
HDRI_DIR = ROOT / "assets" / "hdri"

ENV_HEIGHT = 128  # stored envmaps and the photo's light sampling: 128 x 256
BACKGROUND_HEIGHT = 256  # the photo's background is looked up in a 256 x 512 copy
# Directional lights sampled from each environment: the photo's HDRI and each relit map (recorded
# in meta.json). One count for all six lets one vmapped render serve them (see _shade_block).
ENV_SAMPLES = 128
BLOCK = 2048  # body pixels shaded per call of the jitted renderer
BACKGROUND_FOV_DEG = 60.0  # field of view of the virtual pinhole that sees the background

# The four "real" relighting environments and their fixed settings (exposure is normalised).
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

GT_MAPS = ("normal", "diffuse", "roughness", "specular", "sss")
GUIDANCE_MAPS = tuple(name for name in guidance.COMPONENTS if name != "image")
RELIT_NAMES = ("point", "real_1", "real_2", "real_3", "real_4", "syn")
POSE_JOINTS = ("spine", "neck", "shoulder", "elbow", "hip", "knee")


# -------------------------------------------------------------------------------------------------
# Environment maps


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
        the meta.json "envmaps" object.
    """
    entries = {}
    maps = {}
    for name, (source, yaw_deg, seed) in RELIT_ENVMAPS.items():
        env = _downsample(io.read_exr(HDRI_DIR / source)[..., :3], ENV_HEIGHT)
        maps[name] = (env, f"assets/hdri/{source}", yaw_deg, seed)
    maps["syn"] = (synthetic_envmap(), SYN_SOURCE, 0.0, SYN_SEED)
    for name, (env, source, yaw_deg, seed) in maps.items():
        file = f"envmaps/{name}.exr"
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


def _background(env: np.ndarray, exposure: float, yaw: float, size: int) -> np.ndarray:
    """What a pinhole behind the orthographic view sees of the HDRI: [size, size, 3] linear.

    The body is orthographic, but a constant background (the one pixel straight behind) would look
    wrong, so the backdrop is the map seen through a BACKGROUND_FOV_DEG pinhole looking along -z,
    with the map turned by the same yaw as its lights (bilinear lookup).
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


# -------------------------------------------------------------------------------------------------
# Subjects and views


@dataclass(frozen=True)
class Subject:
    """Everything random about one subject (its views add yaw, framing and lighting)."""

    index: int  # position in the dataset; keys the random streams of its views
    name: str
    shape: body.Shape
    pose: dict  # angle name -> degrees
    melanin: float
    look_seed: int


def sample_pose(rng: np.random.Generator) -> dict[str, float]:
    """Moderate random joint angles in degrees (spine, neck, shoulders, elbows, hips, knees)."""
    pose = {
        "spine_bend": rng.uniform(-8, 15),
        "spine_side": rng.uniform(-8, 8),
        "spine_twist": rng.uniform(-15, 15),
        "neck_bend": rng.uniform(-15, 20),
        "neck_side": rng.uniform(-12, 12),
        "neck_twist": rng.uniform(-25, 25),
    }
    for side in ("L", "R"):
        pose[f"shoulder_raise.{side}"] = rng.uniform(-25, 35)
        pose[f"shoulder_swing.{side}"] = rng.uniform(-25, 45)
        pose[f"elbow.{side}"] = rng.uniform(0, 80)
        pose[f"hip_swing.{side}"] = rng.uniform(-20, 35)
        pose[f"hip_spread.{side}"] = rng.uniform(-4, 14)
        pose[f"knee.{side}"] = rng.uniform(0, 55)
    return pose


def pose_rotations(heads: np.ndarray, pose: dict) -> dict[str, np.ndarray]:
    """Bone rotations (rest-pose world axes, about the bone heads) for a pose's joint angles.

    Axes: x is the body's left, y up, z forward. Flexion axes are `bone direction x forward`, so a
    positive angle swings the limb forward (knees: backward).

    Args:
        heads: [B, 3] bone heads of the shaped body.
        pose: angle name -> degrees (`sample_pose`).

    Returns:
        bone name -> [3, 3] rotation.
    """
    assets = body.load_assets()

    def head(name):
        return heads[assets.bone_index(name)]

    def euler(bend, side, twist):
        return (
            body.axis_angle([0, 0, 1], math.radians(side))
            @ body.axis_angle([1, 0, 0], math.radians(bend))
            @ body.axis_angle([0, 1, 0], math.radians(twist))
        )

    forward = np.asarray([0.0, 0.0, 1.0])
    half = {k: pose[k] / 2 for k in ("spine_bend", "spine_side", "spine_twist")}
    rotations = {
        "spine04": euler(half["spine_bend"], half["spine_side"], half["spine_twist"]),
        "spine02": euler(half["spine_bend"], half["spine_side"], half["spine_twist"]),
        "neck01": euler(pose["neck_bend"], pose["neck_side"], pose["neck_twist"]),
    }
    for side, sign in (("L", 1.0), ("R", -1.0)):
        upper = head(f"lowerarm01.{side}") - head(f"upperarm01.{side}")
        fore = head(f"wrist.{side}") - head(f"lowerarm01.{side}")
        thigh = head(f"lowerleg01.{side}") - head(f"upperleg01.{side}")
        shin = head(f"foot.{side}") - head(f"lowerleg01.{side}")
        rotations[f"upperarm01.{side}"] = body.axis_angle(
            np.cross(upper, forward), math.radians(pose[f"shoulder_swing.{side}"])
        ) @ body.axis_angle(forward, sign * math.radians(pose[f"shoulder_raise.{side}"]))
        rotations[f"lowerarm01.{side}"] = body.axis_angle(
            np.cross(fore, forward), math.radians(pose[f"elbow.{side}"])
        )
        rotations[f"upperleg01.{side}"] = body.axis_angle(
            np.cross(thigh, forward), math.radians(pose[f"hip_swing.{side}"])
        ) @ body.axis_angle(forward, sign * math.radians(pose[f"hip_spread.{side}"]))
        rotations[f"lowerleg01.{side}"] = body.axis_angle(
            np.cross(shin, -forward), math.radians(pose[f"knee.{side}"])
        )
    return rotations


def sample_subject(seed: int, index: int) -> Subject:
    """Subject `index` of a dataset with `seed` (independent of how many subjects there are)."""
    rng = np.random.default_rng([seed, 0, index])
    ethnic = rng.dirichlet([1.0, 1.0, 1.0])
    shape = body.Shape(
        gender=float(rng.uniform(0, 1)),
        age=float(0.5 + 0.5 * rng.uniform(0, 1) ** 2),
        muscle=float(rng.uniform(0.15, 0.85)),
        weight=float(rng.uniform(0.1, 0.9)),
        african=float(ethnic[0]),
        asian=float(ethnic[1]),
        caucasian=float(ethnic[2]),
    )
    melanin = float(np.clip(0.9 * ethnic[0] + 0.35 * ethnic[1] + rng.normal(0, 0.12), 0, 1))
    return Subject(
        index=index,
        name=f"subject_{index:04d}",
        shape=shape,
        pose=sample_pose(rng),
        melanin=melanin,
        look_seed=int(rng.integers(2**31)),
    )


def _jitter_shape(shape: body.Shape, rng: np.random.Generator) -> body.Shape:
    """The shape an SMPL-like fit would find: every macro slider off by a little."""
    values = asdict(shape)
    return body.Shape(
        **{k: float(np.clip(v + rng.normal(0, 0.06), 0, 1)) for k, v in values.items()}
    )


def _posed_body(shape: body.Shape, pose: dict):
    """Shaped rest vertices, bone heads and posed vertices of a body."""
    assets = body.load_assets()
    shaped = body.shaped_vertices(assets, shape)
    heads, _ = body.joint_positions(assets, shaped)
    transforms = body.bone_transforms(assets, heads, pose_rotations(heads, pose))
    return shaped, heads, body.skin(assets, shaped, transforms)


@dataclass(frozen=True)
class Camera:
    """Body yaw and the similarity that maps the turned body into the image's [-1, 1]^2."""

    yaw: np.ndarray  # [3, 3] rotation about +y
    pivot: np.ndarray  # [3] point the body turns about
    centre: np.ndarray  # [3] turned-body point that lands on `offset`
    scale: float
    offset: np.ndarray  # [3]

    def points(self, vertices: np.ndarray) -> np.ndarray:
        turned = (vertices - self.pivot) @ self.yaw.T + self.pivot
        return (turned - self.centre) * self.scale + self.offset

    def directions(self, normals: np.ndarray) -> np.ndarray:
        return normals @ self.yaw.T


def frame_camera(posed: np.ndarray, yaw_deg: float, rng: np.random.Generator) -> Camera:
    """An orthographic framing of the turned body: it fills 80-92% of the frame, jittered."""
    assets = body.load_assets()
    used = posed[np.unique(assets.triangles)]
    pivot = used.mean(axis=0)
    yaw = body.axis_angle([0, 1, 0], math.radians(yaw_deg))
    turned = (used - pivot) @ yaw.T + pivot
    low, high = turned.min(axis=0), turned.max(axis=0)
    fill = rng.uniform(0.8, 0.92)
    scale = 2 * fill / float(np.max((high - low)[:2]))
    slack = 1 - fill
    offset = np.asarray([rng.uniform(-slack, slack) * 0.5, rng.uniform(-slack, slack) * 0.5, 0.0])
    return Camera(yaw, pivot, (low + high) / 2, scale, offset)


# -------------------------------------------------------------------------------------------------
# Rendering


def _quantise(image: np.ndarray) -> np.ndarray:
    """The float32 values an 8-bit PNG of `image` decodes to (hafmat_jax.io round trip)."""
    return (np.rint(np.clip(image, 0, 1) * 255).astype(np.float32) / np.float32(255)).astype(
        np.float32
    )


@jax.jit
def _shade_block(encoded, positions, environment_lights, point_lights):
    """sRGB of body pixels under the photo's HDRI, the five relit environments and the point light.

    Args:
        encoded: [N, 9] stored GT encodings (normal 3, diffuse 3, roughness, specular, sss).
        positions: [N, 3] camera-space pixel positions (only the point light uses them).
        environment_lights: DirectionalLights with [6, K, 3] leaves: the photo's, then real_1..4
            and syn (one vmapped render compiles once for all six).
        point_lights: PointLights of relit_point.

    Returns:
        [7, N, 3] sRGB in [0, 1]: the photo, then RELIT_NAMES in order.
    """
    m = bsdf.materials_from_encoded(
        encoded[:, None, 0:3],
        encoded[:, None, 3:6],
        encoded[:, None, 6:7],
        encoded[:, None, 7:8],
        encoded[:, None, 8:9],
    )
    under_environments = jax.vmap(lambda lights: bsdf.render(m, lights, brdf=bsdf.hafmat_bsdf))(
        environment_lights
    )
    under_point = bsdf.render(m, point_lights, positions=positions[:, None], brdf=bsdf.hafmat_bsdf)
    radiance = jnp.concatenate([under_environments[:1], under_point[None], under_environments[1:]])
    return bsdf.linear_to_srgb(radiance[:, :, 0])


_photo_lights = jax.jit(bsdf.envmap_lights, static_argnums=1)
_to_srgb = jax.jit(bsdf.linear_to_srgb)


def render_view(maps: dict, mask: np.ndarray, photo_lights, relit_lights, background: np.ndarray):
    """The photo and the six relit images of one view from its (quantised) GT maps.

    Args:
        maps: GT maps in stored encodings, already quantised as written.
        mask: [H, W] bool.
        photo_lights: DirectionalLights of the photo's HDRI.
        relit_lights: dict name -> lights of the relit conditions.
        background: [H, W, 3] linear backdrop of the photo.

    Returns:
        dict "image" and "relit_NAME" -> [H, W, 3] sRGB.
    """
    size = mask.shape[0]
    encoded = np.concatenate([maps[name] for name in GT_MAPS], axis=-1)[mask]
    positions = np.asarray(bsdf.pixel_positions(size, size), np.float32)[mask]
    count = len(encoded)
    padded = max(BLOCK, -(-count // BLOCK) * BLOCK)
    encoded = np.concatenate([encoded, np.zeros((padded - count, 9), np.float32)])
    positions = np.concatenate([positions, np.zeros((padded - count, 3), np.float32)])
    environments = [photo_lights] + [relit_lights[name] for name in RELIT_NAMES[1:]]
    environment_lights = jax.tree.map(lambda *leaves: jnp.stack(leaves), *environments)
    blocks = [
        _shade_block(
            encoded[k : k + BLOCK],
            positions[k : k + BLOCK],
            environment_lights,
            relit_lights["point"],
        )
        for k in range(0, padded, BLOCK)
    ]
    shaded = np.concatenate([np.asarray(b) for b in blocks], axis=1)[:, :count]
    photo = np.array(_to_srgb(jnp.asarray(background, jnp.float32)))
    photo[mask] = shaded[0]
    out = {"image": photo}
    for k, name in enumerate(RELIT_NAMES):
        relit = np.zeros((size, size, 3), np.float32)
        relit[mask] = shaded[k + 1]
        out[f"relit_{name}"] = relit
    return out


# -------------------------------------------------------------------------------------------------
# One view


@dataclass(frozen=True)
class SubjectBody:
    """A subject's posed body and appearance, shared by its views."""

    posed: np.ndarray  # [V, 3] posed vertices (MakeHuman coordinates)
    fields: dict  # synth_maps.vertex_fields
    look: synth_maps.Look


def build_subject(subject: Subject) -> SubjectBody:
    """Shape, pose and dress a subject (once; its views reuse it)."""
    assets = body.load_assets()
    shaped, heads, posed = _posed_body(subject.shape, subject.pose)
    heights = {
        "hip": float(heads[assets.bone_index("root")][1]),
        "neck": float(heads[assets.bone_index("neck01")][1]),
    }
    look = synth_maps.sample_look(
        np.random.default_rng(subject.look_seed), subject.melanin, heights
    )
    return SubjectBody(posed, synth_maps.vertex_fields(assets, shaped, heads), look)


def make_view(
    subject: Subject, built: SubjectBody, seed: int, view_index: int, size: int, relit_lights
) -> tuple:
    """Every map of one view, and what was drawn for it.

    Args:
        subject: the subject's random choices.
        built: `build_subject(subject)`.
        seed: the dataset seed.
        view_index: which view of the subject.
        size: resolution.
        relit_lights: dict RELIT_NAMES -> lights (relight.lights_from_meta).

    Returns:
        (maps, info): maps name -> [H, W, C] arrays in [0, 1] (the DESIGN §6 file names without
        suffix, guidance under "guidance/"); info a JSON-able dict.
    """
    assets = body.load_assets()
    rng = np.random.default_rng([seed, 1, subject.index, view_index])
    posed, fields, look = built.posed, built.fields, built.look

    body_yaw = float(rng.uniform(-45, 45))
    camera = frame_camera(posed, body_yaw, rng)
    normals = camera.directions(body.vertex_normals(posed, assets.triangles))
    fragments = raster.rasterize(camera.points(posed), assets.triangles, size, size)
    mask = fragments.triangle >= 0
    gt, _ = synth_maps.material_maps(assets, fields, look, fragments, normals)
    gt = {name: _quantise(value) for name, value in gt.items()}

    # P-Nor: the same camera on a body with a slightly wrong shape and pose, without detail.
    fit_rng = np.random.default_rng([seed, 3, subject.index, view_index])
    fit_pose = {k: v + fit_rng.normal(0, 4.0) for k, v in subject.pose.items()}
    _, _, fit_posed = _posed_body(_jitter_shape(subject.shape, fit_rng), fit_pose)
    fit_normals = camera.directions(body.vertex_normals(fit_posed, assets.triangles))
    fit_fragments = raster.rasterize(camera.points(fit_posed), assets.triangles, size, size)
    fit_mask = fit_fragments.triangle >= 0
    fit_normal = np.zeros((size, size, 3))
    fit_normal[fit_mask] = raster.interpolate_vertices(fit_fragments, assets.triangles, fit_normals)
    pnor = np.where(fit_mask[..., None], (synth_maps.unit(fit_normal) + 1) / 2, 0.0)

    guidance = {"pnor": pnor, "densepose": synth_maps.densepose_map(fragments)}
    guidance.update(synth_maps.hm_prior(gt, mask, rng))
    guidance.update(synth_maps.afhr_prior(gt, mask, rng))

    hdris = photo_hdris()
    source, lights_map, background_map, luminance = hdris[int(rng.integers(len(hdris)))]
    exposure = float(rng.uniform(0.6, 1.3) / luminance)
    env_yaw = float(rng.uniform(0, 360))
    photo_lights = _photo_lights(
        jnp.asarray(lights_map * np.float32(exposure)),
        ENV_SAMPLES,
        jax.random.key(int(rng.integers(2**31))),
        math.radians(env_yaw),
    )
    background = _background(background_map, exposure, math.radians(env_yaw), size)
    rendered = render_view(gt, mask, photo_lights, relit_lights, background)

    maps = {"mask": mask[..., None].astype(np.float32), **gt, **rendered}
    maps.update({f"guidance/{name}": value for name, value in guidance.items()})
    info = {
        "body_yaw_deg": round(body_yaw, 4),
        "hdri": source,
        "hdri_yaw_deg": round(env_yaw, 4),
        "exposure": round(exposure, 6),
        "coverage": round(float(mask.mean()), 4),
    }
    return maps, info


# -------------------------------------------------------------------------------------------------
# The dataset


def _check_arguments(subjects, views, resolution, seed, test_fraction) -> None:
    for flag, value, low in (
        ("--subjects", subjects, 1),
        ("--views", views, 1),
        ("--resolution", resolution, 32),
        ("--seed", seed, 0),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise InputError(f"{flag} must be an integer >= {low}, got {value!r}")
    if resolution > 4096:
        raise InputError(f"--resolution must be at most 4096, got {resolution}")
    if not (isinstance(test_fraction, int | float) and 0 <= test_fraction < 1):
        raise InputError(f"test_fraction must be in [0, 1), got {test_fraction!r}")


def _prepare_output(out_dir: pathlib.Path) -> None:
    """Create OUT, or clear a previous dataset there; refuse a non-empty folder of other things."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        try:
            fmt = json.loads((out_dir / "meta.json").read_text()).get("format")
        except (OSError, ValueError, AttributeError):
            fmt = None
        if fmt != FORMAT:
            raise InputError(
                f"{out_dir}: not empty and not a hafmat dataset (no meta.json of format "
                f"{FORMAT}); choose an empty or new folder"
            )
        for name in ("train", "test", "envmaps"):
            shutil.rmtree(out_dir / name, ignore_errors=True)
        (out_dir / "meta.json").unlink()
    out_dir.mkdir(parents=True, exist_ok=True)


def split_subjects(names: list[str], seed: int, test_fraction: float) -> dict[str, list[str]]:
    """Disjoint train/test subject lists (at least one test subject when there are two or more)."""
    count = len(names)
    test_count = min(max(round(count * test_fraction), 1 if test_fraction > 0 else 0), count - 1)
    order = np.random.default_rng([seed, 2]).permutation(count)
    test = sorted(names[i] for i in order[:test_count])
    return {"train": [n for n in names if n not in test], "test": test}


def _write_png(path: pathlib.Path, image: np.ndarray) -> None:
    """An 8-bit PNG at zlib level 1: at 24 files per sample, level 6 costs a third of the time."""
    io.write_png(path, image, compress_level=1)


def _write_maps(view_dir: pathlib.Path, maps: dict) -> None:
    for name, value in maps.items():
        _write_png(view_dir / f"{name}.png", value)


def generate(
    out_dir,
    *,
    subjects: int = 8,
    views: int = 2,
    resolution: int = 256,
    seed: int = 0,
    test_fraction: float = 0.25,
    progress: bool = True,
) -> pathlib.Path:
    """Write a whole synthetic dataset in the DESIGN §6 layout.

    Args:
        out_dir: the dataset folder (created; an earlier dataset there is replaced; any other
            non-empty folder is refused).
        subjects: number of subjects.
        views: views per subject.
        resolution: image size (square).
        seed: the random seed; the same seed gives the same bytes.
        test_fraction: fraction of subjects in the test split.
        progress: show a tqdm progress bar.

    Returns:
        out_dir as a pathlib.Path.

    Raises:
        InputError: bad arguments or an unusable out_dir.
    """
    _check_arguments(subjects, views, resolution, seed, test_fraction)
    out_dir = pathlib.Path(out_dir)
    _prepare_output(out_dir)
    point = bsdf.eval_point_light()
    meta = {
        "format": FORMAT,
        "resolution": resolution,
        "envmaps": write_envmaps(out_dir),
        "point_light": {
            "position": [float(v) for v in np.asarray(point.position)[0]],
            "intensity": [float(v) for v in np.asarray(point.intensity)[0]],
        },
    }
    relit_lights = relight.lights_from_meta(out_dir, meta)
    names = [f"subject_{i:04d}" for i in range(subjects)]
    meta["splits"] = split_subjects(names, seed, test_fraction)
    split_of = {name: split for split, members in meta["splits"].items() for name in members}
    (out_dir / "train").mkdir(exist_ok=True)
    (out_dir / "test").mkdir(exist_ok=True)

    from tqdm import tqdm

    bar = tqdm(total=subjects * views, unit="sample", disable=not progress, desc="hafmat synth")
    subject_info = {}
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as writer:
        pending = []
        for index, name in enumerate(names):
            subject = sample_subject(seed, index)
            built = build_subject(subject)
            view_info = {}
            for view in range(views):
                maps, info = make_view(subject, built, seed, view, resolution, relit_lights)
                view_dir = out_dir / split_of[name] / name / f"view_{view:02d}"
                pending.append(writer.submit(_write_maps, view_dir, maps))
                view_info[f"view_{view:02d}"] = info
                bar.update(1)
            subject_info[name] = {
                "shape": {k: round(v, 6) for k, v in asdict(subject.shape).items()},
                "melanin": round(subject.melanin, 6),
                "pose_deg": {k: round(v, 4) for k, v in subject.pose.items()},
                "views": view_info,
            }
            while len(pending) > 4:
                pending.pop(0).result()
        for job in pending:
            job.result()
    bar.close()
    meta["generator"] = {
        "name": "hafmat synth",
        "version": VERSION,
        "seed": seed,
        "subjects": subjects,
        "views": views,
        "test_fraction": test_fraction,
        "image_samples": ENV_SAMPLES,
        "body": "MakeHuman hm08 base mesh (skin + eyeballs), macro targets, default rig, weights",
        "subject_info": subject_info,
    }
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out_dir


# -------------------------------------------------------------------------------------------------
# Preview


PREVIEW_COLUMNS = (
    ("image", "IMAGE"),
    ("mask", "MASK"),
    ("normal", "N"),
    ("diffuse", "D"),
    ("roughness", "R"),
    ("specular", "S"),
    ("sss", "SSS"),
    *((f"guidance/{name}", name.upper().replace("_", " ")) for name in GUIDANCE_MAPS),
    *((f"relit_{name}", name.upper().replace("_", " ")) for name in RELIT_NAMES),
)


def preview_sheet(dataset_dir, out_png, *, count: int = 4, split: str = "train") -> pathlib.Path:
    """A labelled PNG contact sheet of the first `count` views of a split (like the paper's Fig. 3).

    One row per view; columns: photo, mask, the five GT maps, the eleven guidance maps and the six
    relit images (PREVIEW_COLUMNS). Cells larger than 128 px are shrunk to 128 px.

    Args:
        dataset_dir: a dataset written by `generate`.
        out_png: where to write the sheet.
        count: number of views (rows).
        split: "train" or "test".

    Returns:
        out_png as a pathlib.Path.
    """
    dataset_dir = pathlib.Path(dataset_dir)
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise InputError(f"count must be a positive integer, got {count!r}")
    try:
        meta = json.loads((dataset_dir / "meta.json").read_text())
    except (OSError, ValueError):
        raise InputError(f"{dataset_dir}: not a hafmat dataset (no readable meta.json)") from None
    if split not in meta.get("splits", {}):
        raise InputError(f"{dataset_dir}/meta.json: no split {split!r}")
    view_dirs = [
        view
        for subject in meta["splits"][split]
        for view in sorted((dataset_dir / split / subject).glob("view_*"))
    ][:count]
    if not view_dirs:
        raise InputError(f"{dataset_dir / split}: holds no views")
    rows = []
    for view in view_dirs:
        row = []
        for name, _ in PREVIEW_COLUMNS:
            image = io.read_image(view / f"{name}.png")
            if image.shape[0] > 128:
                step = image.shape[0] // 128
                image = (
                    image[: step * 128, : step * 128].reshape(128, step, 128, step, -1).mean((1, 3))
                )
            row.append(image)
        rows.append(row)
    sheet = figures.contact_sheet(
        rows,
        column_labels=[label for _, label in PREVIEW_COLUMNS],
        row_labels=[f"{v.parent.name[-4:]}/{v.name[-2:]}" for v in view_dirs],
    )
    out_png = pathlib.Path(out_png)
    io.write_png(out_png, sheet)
    return out_png


# -------------------------------------------------------------------------------------------------
# Command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `hafmat synth`."""
    parser.add_argument("out", metavar="OUT", help="dataset folder to write (new or empty)")
    parser.add_argument("--subjects", type=int, default=8, help="number of subjects (default 8)")
    parser.add_argument("--views", type=int, default=2, help="views per subject (default 2)")
    parser.add_argument("--resolution", type=int, default=256, help="image size (default 256)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--preview", metavar="PNG", help="also write a contact sheet of samples")


def run(args: argparse.Namespace) -> int:
    """Handler of `hafmat synth`: writes the dataset (and the preview) and says where."""
    out = generate(
        args.out,
        subjects=args.subjects,
        views=args.views,
        resolution=args.resolution,
        seed=args.seed,
    )
    print(f"wrote {args.subjects * args.views} samples to {out}")
    if args.preview:
        print(f"wrote {preview_sheet(out, args.preview)}")
    return 0
