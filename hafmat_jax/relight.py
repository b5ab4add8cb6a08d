"""Relighting: rendering material maps under the lights a dataset or a user names.

One place builds the lights of a dataset's `meta.json` (DESIGN §6) and renders shader-ready
materials to sRGB, so the generator's stored relit images, the evaluation of Table 1 and
`hafmat relight` all render the same way.
"""

from __future__ import annotations

import functools
import math
import pathlib
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

import bsdf
from hafmat_jax import io, schema
from hafmat_jax.errors import InputError
from hafmat_jax.weights import atomic_write

DEFAULT_ENV_SAMPLES = 1024

sample_envmap = jax.jit(bsdf.envmap_lights, static_argnums=1, static_argnames="detach_pdf")
"""`bsdf.envmap_lights(env, num, key, yaw)`, jitted (num static): one compile per map size, where
the op-by-op version compiles each of its ~50 operations per size (seconds per process)."""


def environment_lights(
    env: np.ndarray,
    *,
    samples: int = DEFAULT_ENV_SAMPLES,
    seed: int = 0,
    yaw_deg: float = 0.0,
    exposure: float = 1.0,
) -> bsdf.DirectionalLights:
    """Directional lights importance-sampled from an equirect map (DESIGN §4), fixed per seed.

    Args:
      env: [H, 2H, 3] linear radiance.
      samples: number of lights K.
      seed: the key of the stratified sampling.
      yaw_deg: rotation of the map about +y, degrees.
      exposure: a scale applied to the radiance.

    Returns:
      DirectionalLights with [K, 3] leaves.
    """
    env = jnp.asarray(env, jnp.float32) * exposure
    return sample_envmap(env, samples, jax.random.key(seed), math.radians(yaw_deg))


def point_light_from_meta(entry: Mapping) -> bsdf.PointLights:
    """The `point_light` entry of meta.json -> PointLights with one light."""
    try:
        position = np.asarray(entry["position"], np.float32).reshape(1, 3)
        intensity = np.asarray(entry["intensity"], np.float32).reshape(1, 3)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(
            f"meta.json: point_light must hold 3-vectors position, intensity ({e})"
        ) from e
    return bsdf.PointLights(jnp.asarray(position), jnp.asarray(intensity))


def lights_from_meta(root: str | pathlib.Path, meta: Mapping) -> dict[str, object]:
    """Every relit condition of a dataset as lights: {"point": PointLights, "real_1": ...}.

    The keys are `schema.RELIT_NAMES`, in Table 1 order.

    Args:
      root: the dataset folder (envmap files are relative to it).
      meta: the parsed meta.json.
    """
    root = pathlib.Path(root)
    lights: dict[str, object] = {}
    if "point_light" in meta:
        lights["point"] = point_light_from_meta(meta["point_light"])
    else:
        lights["point"] = bsdf.eval_point_light()
    envmaps = meta.get("envmaps", {})
    for name in schema.ENVMAP_NAMES:
        if name not in envmaps:
            raise InputError(f"{root / schema.META_FILE}: envmaps has no entry '{name}'")
        entry = envmaps[name]
        env = io.read_exr(root / entry["file"])
        lights[name] = environment_lights(
            env[..., :3],
            samples=int(entry.get("samples", DEFAULT_ENV_SAMPLES)),
            seed=int(entry.get("seed", 0)),
            yaw_deg=float(entry.get("yaw_deg", 0.0)),
            exposure=float(entry.get("exposure", 1.0)),
        )
    return lights


@functools.partial(jax.jit, static_argnames=("brdf",))
def render_linear(materials: bsdf.Materials, mask: jnp.ndarray, lights, brdf=bsdf.hafmat_bsdf):
    """Render shader-ready materials under `lights`: masked linear radiance.

    Args:
      materials: Materials with [B, H, W, C] leaves (unit normals, linear albedo).
      mask: [B, H, W, 1].
      lights: PointLights or DirectionalLights with [K, 3] leaves.
      brdf: the BSDF (static).

    Returns:
      [B, H, W, 3] linear radiance, zero outside the mask.
    """
    return bsdf.render(materials, lights, brdf=brdf) * mask


def render_srgb(materials: bsdf.Materials, mask: jnp.ndarray, lights, brdf=bsdf.hafmat_bsdf):
    """`render_linear`, sRGB-encoded and clamped to [0, 1]: [B, H, W, 3]."""
    return bsdf.linear_to_srgb(render_linear(materials, mask, lights, brdf))


def relight_files(
    materials: bsdf.Materials,
    mask: np.ndarray,
    out,
    *,
    envmap=None,
    yaw: float = 0.0,
    exposure: float = 1.0,
    samples: int = DEFAULT_ENV_SAMPLES,
    seed: int = 0,
    turntable: int = 0,
) -> list[pathlib.Path]:
    """Relight materials and write sRGB PNG + linear EXR (one pair, or one per turntable frame).

    Args:
      materials: Materials with [1, H, W, C] leaves.
      mask: [H, W, 1].
      out: the PNG path; the EXR gets the same stem. A turntable writes `turntable_paths`: frames
        OUT_NNN.png / .exr, the strip OUT_strip.png and the animation OUT.gif.
      envmap: an equirect .exr, or None for the Table 1 point light.
      yaw: environment rotation in degrees (the first frame of a turntable).
      exposure: environment radiance scale.
      samples: environment light samples.
      seed: sampling key.
      turntable: number of frames turning the environment through 360 degrees (0: one image).

    Returns:
      The PNG paths written (a turntable's frames, then its strip and GIF).
    """
    out = pathlib.Path(out)
    if out.suffix.lower() != ".png":
        raise InputError(f"--out {out}: must be a .png path (an .exr is written beside it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    env = None if envmap is None else io.read_exr(envmap)[..., :3]
    if env is not None and env.shape[1] != 2 * env.shape[0]:
        raise InputError(f"{envmap}: an equirect map is H x 2H, got {env.shape[0]}x{env.shape[1]}")
    frames = max(turntable, 1)
    mask = jnp.asarray(mask, jnp.float32)[None]
    written, images, angles = [], [], []
    for frame in range(frames):
        angle = yaw + 360.0 * frame / frames
        if env is None:
            lights = bsdf.eval_point_light()
        else:
            lights = environment_lights(
                env, samples=samples, seed=seed, yaw_deg=angle, exposure=exposure
            )
        linear = np.asarray(render_linear(materials, mask, lights))[0]
        path = out if not turntable else turntable_paths(out, frames)["frames"][frame]
        images.append(np.asarray(bsdf.linear_to_srgb(linear)))
        angles.append(angle)
        io.write_png(path, images[-1])
        io.write_exr(path.with_suffix(".exr"), linear)
        written.append(path)
    if turntable:
        paths = turntable_paths(out, frames)
        write_turntable_strip(paths["strip"], images, angles)
        write_gif(paths["gif"], images)
        written += [paths["strip"], paths["gif"]]
    return written


#: Frames per row of a turntable strip.
STRIP_COLUMNS = 8
#: Seconds a turntable GIF shows each frame.
GIF_FRAME_SECONDS = 0.1


def turntable_paths(out, frames: int) -> dict:
    """The files of an N-frame turntable written for `--out OUT.png`.

    Returns:
        {"frames": [OUT_000.png, ...] (each with an .exr beside it), "strip": OUT_strip.png (every
        frame in a labelled grid), "gif": OUT.gif (the frames as a looping animation)}.
    """
    out = pathlib.Path(out)
    return {
        "frames": [out.with_name(f"{out.stem}_{frame:03d}.png") for frame in range(frames)],
        "strip": out.with_name(f"{out.stem}_strip.png"),
        "gif": out.with_suffix(".gif"),
    }


def write_turntable_strip(path, images, angles) -> pathlib.Path:
    """Every frame [H, W, 3] sRGB in rows of `STRIP_COLUMNS`, each labelled with its yaw."""
    from hafmat_jax import figures

    columns = min(len(images), STRIP_COLUMNS)
    cells = [(image, f"yaw {angle % 360:.0f}") for image, angle in zip(images, angles)]
    rows = [cells[i : i + columns] for i in range(0, len(cells), columns)]
    sheet = figures.labelled_grid(rows)
    io.write_png(path, sheet)
    return pathlib.Path(path)


def write_gif(path, images, seconds_per_frame: float = GIF_FRAME_SECONDS) -> pathlib.Path:
    """The frames [H, W, 3] sRGB in [0, 1] as a looping animated GIF."""
    import imageio.v3

    frames = np.stack([np.round(np.clip(image, 0, 1) * 255) for image in images]).astype(np.uint8)
    encoded = imageio.v3.imwrite(
        "<bytes>", frames, extension=".gif", duration=seconds_per_frame * 1000, loop=0
    )
    atomic_write(path, encoded)
    return pathlib.Path(path)
