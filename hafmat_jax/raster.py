"""A vectorised numpy z-buffer rasteriser for orthographic views (docs/conventions.md camera space).

Triangles are binned by the size of their pixel bounding box; each bin tests every pixel centre of
every box at once (edge functions give barycentrics and depth), and the nearest hit per pixel wins
through one sort. No loop runs over triangles or pixels, so a 27k-triangle body takes a few tens of
milliseconds at 512².
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Fragments(NamedTuple):
    """The nearest triangle at every pixel.

    Attributes:
        triangle: [H, W] int64 triangle index, -1 where no triangle covers the pixel centre.
        barycentric: [H, W, 3] barycentric coordinates of the pixel centre in that triangle (0 where
            empty).
        depth: [H, W] camera-space z of the hit (larger is nearer the camera; -inf where empty).
    """

    triangle: np.ndarray
    barycentric: np.ndarray
    depth: np.ndarray


def to_pixels(points: np.ndarray, height: int, width: int) -> np.ndarray:
    """Camera-space x, y (the image spans [-1, 1]^2) to continuous (column, row) pixel coordinates.

    Pixel (i, j) has its centre at column j, row i, i.e. at x = 2(j+0.5)/W - 1, y = 1 - 2(i+0.5)/H.

    Args:
        points: [..., >=2] camera-space positions.
        height: image rows H.
        width: image columns W.

    Returns:
        [..., 2] (column, row).
    """
    column = (points[..., 0] + 1) * width / 2 - 0.5
    row = (1 - points[..., 1]) * height / 2 - 0.5
    return np.stack([column, row], axis=-1)


def _candidates(corners, depths, first, box, height, width):
    """Triangle hits of one box size (columns, rows): pixel, depth, triangle index, weights."""
    offsets_col, offsets_row = np.meshgrid(np.arange(box[0]), np.arange(box[1]), indexing="xy")
    columns = first[:, None, 0] + offsets_col.reshape(1, -1)  # [T, box]
    rows = first[:, None, 1] + offsets_row.reshape(1, -1)
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]  # [T, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])

    def edge(p, q):  # twice the signed area of (p, q, pixel), [T, box]
        return (q[:, None, 0] - p[:, None, 0]) * (rows - p[:, None, 1]) - (
            q[:, None, 1] - p[:, None, 1]
        ) * (columns - p[:, None, 0])

    inverse_area = 1.0 / area[:, None]
    weights = np.stack([edge(b, c), edge(c, a), edge(a, b)], axis=-1) * inverse_area[..., None]
    # Power-of-two boxes overhang the image where a triangle is clipped by its border.
    inside = (weights.min(axis=-1) >= -1e-9) & (columns < width) & (rows < height)
    depth = np.einsum("tbk,tk->tb", weights, depths)
    triangle = np.broadcast_to(np.arange(len(corners))[:, None], inside.shape)
    return (
        (rows * width + columns)[inside],
        depth[inside],
        triangle[inside],
        weights[inside],
    )


def rasterize(vertices: np.ndarray, triangles: np.ndarray, height: int, width: int) -> Fragments:
    """Rasterise a triangle mesh seen by the orthographic camera (view direction -z).

    A pixel is covered when its centre lies inside a triangle (no anti-aliasing, no back-face
    culling: the nearest surface wins, whichever way it faces).

    Args:
        vertices: [V, 3] camera-space positions (x, y in [-1, 1] are inside the image; z toward the
            viewer).
        triangles: [F, 3] vertex indices.
        height: image rows H.
        width: image columns W.

    Returns:
        Fragments with [H, W] maps.
    """
    pixels = to_pixels(vertices, height, width)
    corners = pixels[triangles]  # [F, 3, 2]
    depths = vertices[triangles, 2]  # [F, 3]
    first = np.ceil(corners.min(axis=1)).astype(np.int64)
    last = np.floor(corners.max(axis=1)).astype(np.int64)
    first = np.maximum(first, 0)
    last = np.minimum(last, [width - 1, height - 1])
    extent = last - first + 1  # [F, 2] pixel centres spanned by the box
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    visible = np.all(extent > 0, axis=1) & (np.abs(area) > 1e-12)
    # Bin boxes by their power-of-two size so each bin is one dense [T, box] test.
    log_size = np.ceil(np.log2(np.maximum(extent, 1))).astype(np.int64)  # [F, 2]
    bin_id = np.where(visible, log_size[:, 0] * 64 + log_size[:, 1], -1)
    order = np.argsort(bin_id, kind="stable")
    order = order[bin_id[order] >= 0]
    bin_ids, starts = np.unique(bin_id[order], return_index=True)
    hits = []
    for k, key in enumerate(bin_ids):
        chosen = order[starts[k] : starts[k + 1] if k + 1 < len(starts) else len(order)]
        box = (1 << int(key // 64), 1 << int(key % 64))
        pixel, hit_depth, local, weights = _candidates(
            corners[chosen], depths[chosen], first[chosen], box, height, width
        )
        hits.append((pixel, hit_depth, chosen[local], weights))
    triangle = np.full(height * width, -1, np.int64)
    barycentric = np.zeros((height * width, 3))
    depth = np.full(height * width, -np.inf)
    if hits:
        pixel, hit_depth, hit_triangle, hit_weights = (np.concatenate(h) for h in zip(*hits))
        # One sort on (pixel, nearest first): depth quantised to 31 bits below the pixel index.
        # Hits come in a fixed order and the sort is stable, so ties resolve the same every run.
        near, far = hit_depth.max(initial=0.0), hit_depth.min(initial=0.0)
        rank = ((near - hit_depth) / max(near - far, 1e-30) * (2**31 - 1)).astype(np.int64)
        order = np.argsort(pixel * 2**31 + rank, kind="stable")
        pixel = pixel[order]
        keep = np.ones(len(pixel), bool)
        keep[1:] = pixel[1:] != pixel[:-1]
        chosen = order[keep]
        triangle[pixel[keep]] = hit_triangle[chosen]
        barycentric[pixel[keep]] = hit_weights[chosen]
        depth[pixel[keep]] = hit_depth[chosen]
    return Fragments(
        triangle.reshape(height, width),
        barycentric.reshape(height, width, 3),
        depth.reshape(height, width),
    )


def interpolate(fragments: Fragments, corner_values: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-corner attributes at every covered pixel.

    Args:
        fragments: the rasteriser's output.
        corner_values: [F, 3, C] attribute of each triangle corner.

    Returns:
        [H, W, C] interpolated values (0 where no triangle covers the pixel).
    """
    covered = fragments.triangle >= 0
    # Only covered pixels are gathered: the body is a small part of the frame.
    values = corner_values[fragments.triangle[covered]]  # [N, 3, C]
    out = np.zeros((*covered.shape, corner_values.shape[-1]))
    out[covered] = np.einsum("nk,nkc->nc", fragments.barycentric[covered], values)
    return out


def interpolate_vertices(
    fragments: Fragments, triangles: np.ndarray, vertex_values: np.ndarray
) -> np.ndarray:
    """Barycentric interpolation of per-vertex attributes at the covered pixels only.

    Args:
        fragments: the rasteriser's output.
        triangles: [F, 3] the vertex indices the mesh was rasterised with.
        vertex_values: [V, C] attribute of each vertex.

    Returns:
        [N, C] values at the N covered pixels, in row-major pixel order (`image[triangle >= 0]`).
    """
    covered = fragments.triangle >= 0
    values = vertex_values[triangles[fragments.triangle[covered]]]  # [N, 3, C]
    return np.einsum("nk,nkc->nc", fragments.barycentric[covered], values)
