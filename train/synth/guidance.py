"""The simulated guidance maps of one view (paper §3 "Guidance Maps"; DESIGN §5, §7).

P-Nor is the normal map of an imperfect body fit (the same camera on a body with a slightly wrong
shape and pose, without clothing detail) and DensePose the IUV of the GT body. The HM and AFHR
priors, which are predicted from the photo, live in `priors`. All are numpy, in stored encodings, 0
outside their silhouette.
"""

from __future__ import annotations

import functools

import numpy as np

from hafmat_jax.schema import encode_normal
from train.synth import body, raster, subjects
from train.synth.maps import unit

# -------------------------------------------------------------------------------------------------
# P-Nor and DensePose


def pnor_map(
    subject: subjects.Subject, camera: subjects.Camera, size: int, rng: np.random.Generator
) -> np.ndarray:
    """P-Nor: the normals of a body fit that is slightly off, seen by the view's camera.

    An SMPL-like fit finds the shape and pose only roughly and no clothing detail, so the fit's
    body has every macro slider and joint angle jittered (`subjects.jitter_shape`, 4° per angle)
    and its normals are the smooth vertex normals.

    Args:
        subject: the subject (its true shape and pose).
        camera: the view's camera.
        size: resolution.
        rng: the view's fit stream (draws the pose offsets, then the shape's).

    Returns:
        [size, size, 3] stored normals, 0 outside the fit's silhouette (not the GT mask).
    """
    assets = body.load_assets()
    fit_pose = {k: v + rng.normal(0, 4.0) for k, v in subject.pose.items()}
    _, _, fit_posed = subjects.posed_body(subjects.jitter_shape(subject.shape, rng), fit_pose)
    fit_normals = camera.directions(body.vertex_normals(fit_posed, assets.triangles))
    fragments = raster.rasterize(camera.points(fit_posed), assets.triangles, size, size)
    covered = fragments.triangle >= 0
    normal = np.zeros((size, size, 3))
    normal[covered] = raster.interpolate_vertices(fragments, assets.triangles, fit_normals)
    return np.where(covered[..., None], encode_normal(unit(normal)), 0.0)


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
