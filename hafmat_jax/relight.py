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
from hafmat_jax import io
from hafmat_jax.errors import InputError

#: The relit conditions of Table 1, in column order: dataset name -> column name.
RELIT_CONDITIONS = {
    "point": "Point",
    "real_1": "Real_1",
    "real_2": "Real_2",
    "real_3": "Real_3",
    "real_4": "Real_4",
    "syn": "Syn",
}

DEFAULT_ENV_SAMPLES = 1024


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
    return bsdf.envmap_lights(env, samples, jax.random.key(seed), yaw=math.radians(yaw_deg))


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
    for name in RELIT_CONDITIONS:
        if name == "point":
            continue
        if name not in envmaps:
            raise InputError(f"{root / 'meta.json'}: envmaps has no entry '{name}'")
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
def render_srgb(materials: bsdf.Materials, mask: jnp.ndarray, lights, brdf=bsdf.hafmat_bsdf):
    """Render shader-ready materials under `lights` to masked sRGB in [0, 1].

    Args:
      materials: Materials with [B, H, W, C] leaves (unit normals, linear albedo).
      mask: [B, H, W, 1].
      lights: PointLights or DirectionalLights with [K, 3] leaves.
      brdf: the BSDF (static).

    Returns:
      [B, H, W, 3] sRGB-encoded, clamped to [0, 1], zero outside the mask.
    """
    radiance = bsdf.render(materials, lights, brdf=brdf)
    return bsdf.linear_to_srgb(radiance * mask)
