"""One sample of the synthetic data: a subject's view with every map of docs/data.md#dataset-layout.

A view turns the subject's body, frames it, rasterises it, builds the GT maps (quantised as their
PNGs will store them), the guidance and the photo under a random vendored HDRI, and renders the six
relit images. The photo and the relit images carry the posed body's cast shadows (`shadows`); the
HM and AFHR priors are predicted from the photo (`priors`). Its random streams are keyed by (seed,
stream, subject, view): stream 1 draws the framing and lighting, stream 3 the P-Nor body fit,
stream 4 the priors' own errors, stream 5 (per subject, not per view) the error both priors share.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

import bsdf
from hafmat_jax import body, body_guidance, raster, relight
from hafmat_jax.schema import ENVMAP_NAMES, GUIDANCE_DIR, IMAGE, MASK
from train.synth import envmaps, guidance, look, maps, priors, render, shadows, subjects


@dataclass(frozen=True)
class SubjectBody:
    """A subject's posed body and appearance, shared by its views."""

    posed: np.ndarray  # [V, 3] posed vertices (MakeHuman coordinates)
    fields: dict  # look.vertex_fields
    look: look.Look
    directions: np.ndarray  # [D, 3] shadows.subject_visibility directions (body frame)
    visibility: np.ndarray  # [V, D] each vertex's visibility toward them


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
    normals = body.vertex_normals(posed, assets.triangles)
    directions, visibility = shadows.subject_visibility(posed, normals, assets.triangles)
    fields = look.vertex_fields(assets, shaped, heads)
    return SubjectBody(posed, fields, appearance, directions, visibility)


def view_visibility(built, camera, fragments, mask, environments, point_light):
    """Visibility of a view's body pixels toward every light (see `shadows`).

    Args:
        built: the subject's SubjectBody.
        camera: the view's camera (turns body-frame directions into camera space).
        fragments: the view's rasterised GT body.
        mask: [H, W] bool.
        environments: the six DirectionalLights (the photo's, then real_1..4, syn), camera space.
        point_light: PointLights of relit_point.

    Returns:
        (environment [6, N, K], point [N]) for `render.render_view`.
    """
    assets = body.load_assets()
    pixels = raster.interpolate_vertices(fragments, assets.triangles, built.visibility)  # [N, D]
    to_body = camera.yaw  # camera-space direction w is w @ yaw in the body frame
    environment = np.stack(
        [
            shadows.light_visibility(pixels, built.directions, np.asarray(e.direction) @ to_body)
            for e in environments
        ]
    )
    size = mask.shape[0]
    positions = np.asarray(bsdf.pixel_positions(size, size), np.float64)[mask]
    toward = np.asarray(point_light.position, np.float64)[0] - positions
    toward /= np.linalg.norm(toward, axis=-1, keepdims=True)
    point = shadows.point_visibility(pixels, built.directions, toward @ to_body)
    return environment, point


def view_camera(
    posed: np.ndarray, seed: int, subject_index: int, view_index: int
) -> tuple[np.random.Generator, float, subjects.Camera]:
    """The framing of one view: the body's yaw and the camera (what a view's truth needs).

    Args:
        posed: [V, 3] the subject's posed vertices (`SubjectBody.posed`).
        seed: the dataset seed.
        subject_index: `Subject.index`.
        view_index: which view of the subject.

    Returns:
        (rng, body yaw in degrees, camera): rng is the view's stream 1, which goes on to draw the
        photo's lighting (`make_view`).
    """
    rng = np.random.default_rng([seed, 1, subject_index, view_index])
    body_yaw = float(rng.uniform(-45, 45))
    return rng, body_yaw, subjects.frame_camera(posed, body_yaw, rng)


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
        (maps, info): maps file stem -> [H, W, C] arrays in [0, 1] (the docs/data.md#dataset-layout
        file names without suffix, guidance under "guidance/"); info a JSON-able dict.
    """
    assets = body.load_assets()
    rng, body_yaw, camera = view_camera(built.posed, seed, subject.index, view_index)
    normals = camera.directions(body.vertex_normals(built.posed, assets.triangles))
    fragments = raster.rasterize(camera.points(built.posed), assets.triangles, size, size)
    mask = fragments.triangle >= 0
    gt, classes = maps.material_maps(assets, built.fields, built.look, fragments, normals)
    gt = {name: render.quantise(value) for name, value in gt.items()}

    fit_rng = np.random.default_rng([seed, 3, subject.index, view_index])
    guides = {
        "pnor": guidance.jittered_pnor_map(subject, camera, size, fit_rng),
        "densepose": body_guidance.densepose_map(fragments),
    }

    hdris = envmaps.photo_hdris()
    source, lights_map, background_map, luminance = hdris[int(rng.integers(len(hdris)))]
    exposure = float(rng.uniform(0.6, 1.3) / luminance)
    env_yaw = float(rng.uniform(0, 360))
    photo_lights = relight.sample_envmap(
        jnp.asarray(lights_map * np.float32(exposure)),
        envmaps.ENV_SAMPLES,
        jax.random.key(int(rng.integers(2**31))),
        math.radians(env_yaw),
    )
    background = envmaps.background(background_map, exposure, math.radians(env_yaw), size)
    environments = [photo_lights] + [relit_lights[name] for name in ENVMAP_NAMES]
    visibility = view_visibility(
        built, camera, fragments, mask, environments, relit_lights["point"]
    )
    rendered = render.render_view(gt, mask, photo_lights, relit_lights, background, visibility)
    # The priors see the photo as written (8-bit), like a network would.
    photo = render.quantise(rendered[IMAGE])
    prior_rng = np.random.default_rng([seed, 4, subject.index, view_index])
    shared_rng = np.random.default_rng([seed, 5, subject.index])  # the same for every view
    guides.update(priors.priors(gt, classes, photo, mask, photo_lights, prior_rng, shared_rng))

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
