"""One sample of the synthetic data: a subject's view with every map of DESIGN §6.

A view turns the subject's body, frames it, rasterises it, builds the GT maps (quantised as their
PNGs will store them), the guidance and the photo under a random vendored HDRI, and renders the six
relit images. Its random streams are keyed by (seed, stream, subject, view): stream 1 draws the
framing, priors and lighting, stream 3 the P-Nor body fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from hafmat_jax.schema import GUIDANCE_DIR, MASK
from train.synth import body, envmaps, guidance, look, maps, raster, render, subjects


@dataclass(frozen=True)
class SubjectBody:
    """A subject's posed body and appearance, shared by its views."""

    posed: np.ndarray  # [V, 3] posed vertices (MakeHuman coordinates)
    fields: dict  # look.vertex_fields
    look: look.Look


def build_subject(subject: subjects.Subject) -> SubjectBody:
    """Shape, pose and dress a subject (once; its views reuse it)."""
    assets = body.load_assets()
    shaped, heads, posed = subjects.posed_body(subject.shape, subject.pose)
    heights = {
        "hip": float(heads[assets.bone_index("root")][1]),
        "neck": float(heads[assets.bone_index("neck01")][1]),
    }
    appearance = look.sample_look(
        np.random.default_rng(subject.look_seed), subject.melanin, heights
    )
    return SubjectBody(posed, look.vertex_fields(assets, shaped, heads), appearance)


def make_view(
    subject: subjects.Subject,
    built: SubjectBody,
    seed: int,
    view_index: int,
    size: int,
    relit_lights: dict,
) -> tuple[dict[str, np.ndarray], dict]:
    """Every map of one view, and what was drawn for it.

    Args:
        subject: the subject's random choices.
        built: `build_subject(subject)`.
        seed: the dataset seed.
        view_index: which view of the subject.
        size: resolution.
        relit_lights: dict RELIT_NAMES -> lights (relight.lights_from_meta).

    Returns:
        (maps, info): maps file stem -> [H, W, C] arrays in [0, 1] (the DESIGN §6 file names
        without suffix, guidance under "guidance/"); info a JSON-able dict.
    """
    assets = body.load_assets()
    rng = np.random.default_rng([seed, 1, subject.index, view_index])

    body_yaw = float(rng.uniform(-45, 45))
    camera = subjects.frame_camera(built.posed, body_yaw, rng)
    normals = camera.directions(body.vertex_normals(built.posed, assets.triangles))
    fragments = raster.rasterize(camera.points(built.posed), assets.triangles, size, size)
    mask = fragments.triangle >= 0
    gt, _ = maps.material_maps(assets, built.fields, built.look, fragments, normals)
    gt = {name: render.quantise(value) for name, value in gt.items()}

    fit_rng = np.random.default_rng([seed, 3, subject.index, view_index])
    guides = {
        "pnor": guidance.pnor_map(subject, camera, size, fit_rng),
        "densepose": guidance.densepose_map(fragments),
    }
    guides.update(guidance.hm_prior(gt, mask, rng))
    guides.update(guidance.afhr_prior(gt, mask, rng))

    hdris = envmaps.photo_hdris()
    source, lights_map, background_map, luminance = hdris[int(rng.integers(len(hdris)))]
    exposure = float(rng.uniform(0.6, 1.3) / luminance)
    env_yaw = float(rng.uniform(0, 360))
    photo_lights = render.photo_lights(
        jnp.asarray(lights_map * np.float32(exposure)),
        envmaps.ENV_SAMPLES,
        jax.random.key(int(rng.integers(2**31))),
        math.radians(env_yaw),
    )
    background = envmaps.background(background_map, exposure, math.radians(env_yaw), size)
    rendered = render.render_view(gt, mask, photo_lights, relit_lights, background)

    files = {MASK: mask[..., None].astype(np.float32), **gt, **rendered}
    files.update({f"{GUIDANCE_DIR}/{name}": value for name, value in guides.items()})
    info = {
        "body_yaw_deg": round(body_yaw, 4),
        "hdri": source,
        "hdri_yaw_deg": round(env_yaw, 4),
        "exposure": round(exposure, 6),
        "coverage": round(float(mask.mean()), 4),
    }
    return files, info
