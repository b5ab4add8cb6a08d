"""P-Nor and DensePose maps of a posed MakeHuman body (paper §3 "Guidance Maps";
docs/model.md#guidance-components, docs/data.md#guidance).

One definition of both guidance maps of a body, for the synthetic-data generator
(`train.synth.guidance`, which poses a jittered copy of the true body) and for a photo's body fit
(`hafmat_jax.body_fit.guidance_maps`), so both write the same encodings:

- P-Nor: the smooth vertex normals of the body seen by an orthographic camera, stored
  `(n + 1) / 2` (`schema.encode_normal`), 0 outside the body's own silhouette;
- DensePose: (I / 24, U, V) with I the 24 DensePose-style parts of `body.COARSE_PARTS` (1..24,
  0 = background) and U, V the part's chart coordinates in [0, 1].

All numpy (`hafmat_jax.raster`), [H, W, 3] float64 in [0, 1].
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from bsdf import vec
from hafmat_jax import body, raster
from hafmat_jax.schema import encode_normal

_safe_normalize = jax.jit(vec.safe_normalize)


def unit(vectors: np.ndarray) -> np.ndarray:
    """`bsdf.vec.safe_normalize` on a numpy array (zero vectors stay zero). [..., 3] float64."""
    return np.asarray(_safe_normalize(np.asarray(vectors, np.float32)), np.float64)


def pnor_map(points: np.ndarray, normals: np.ndarray, height: int, width: int) -> np.ndarray:
    """P-Nor of a posed body: its interpolated vertex normals where it covers a pixel.

    Args:
        points: [V, 3] camera-space vertices (docs/conventions.md: x, y span the image as [-1, 1]^2,
        z toward
            the viewer) of the whole mesh, in `body.load_assets().vertices` order.
        normals: [V, 3] camera-space unit vertex normals (`body.vertex_normals`, turned by the
            camera's rotation).
        height: image rows H.
        width: image columns W.

    Returns:
        [H, W, 3] stored normals, 0 outside the body's silhouette.
    """
    triangles = body.load_assets().triangles
    fragments = raster.rasterize(points, triangles, height, width)
    covered = fragments.triangle >= 0
    normal = np.zeros((height, width, 3))
    normal[covered] = raster.interpolate_vertices(fragments, triangles, normals)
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
        fragments: rasteriser output of the body (`raster.rasterize` of its camera-space vertices
            with `body.load_assets().triangles`).

    Returns:
        [H, W, 3] in [0, 1].
    """
    index, uv = densepose_tables()
    covered = fragments.triangle >= 0
    part = np.where(covered, index[np.maximum(fragments.triangle, 0)], 0)
    chart = raster.interpolate(fragments, uv)
    return np.concatenate([(part / 24.0)[..., None], np.clip(chart, 0, 1)], axis=-1)
