"""Cast shadows and occlusion of the posed body, for the photo and the relit ground truth.

The paper's images come from Blender, so its photos and relit ground truth have cast shadows that
a shadowless shader (the one HAFMat trains and is scored with) cannot reproduce. Here every light
that renders the photo or a relit image is weighted, per pixel, by the body's visibility toward it:

1. Per subject (its views share the pose; a view only turns the body): for each of `DIRECTIONS`
   Fibonacci directions on the sphere, an orthographic depth map of the posed body seen from that
   direction (`raster.rasterize` at `MAP_SIZE`²); a vertex is lit when a point pushed a little off
   the surface along its normal is not behind the map's nearest surface (normal-offset shadow
   mapping with a small depth bias, 3x3 percentage-closer filtering), which gives
   `[vertices, DIRECTIONS]` visibilities in [0, 1]. Vertices facing away from a direction get 1:
   their shading toward it is zero anyway, and 1 keeps the interpolation below from darkening
   the terminator.
2. Per view: the vertex visibilities interpolated to the body pixels (barycentric), and each
   light's direction, turned into body space, weighs the sampled directions with a von
   Mises-Fisher-like kernel (`SHARPNESS`), so a pixel's visibility toward a light is a smooth
   interpolation over the nearest sampled directions (soft shadows a few degrees wide). A point
   light uses each pixel's own direction toward it.

Visibility is exactly 1 wherever no sampled direction near the light is blocked, so unoccluded
pixels render exactly as without shadows.
"""

from __future__ import annotations

import numpy as np

from bsdf.lights import fibonacci_sphere
from hafmat_jax import raster

DIRECTIONS = 48
"""Sampled directions per subject."""
MAP_SIZE = 128
"""Side of each orthographic depth map."""
BIAS_PIXELS = 1.0
"""Depth bias, in depth-map pixels (grows with the PCF tap's distance)."""
NORMAL_OFFSET_PIXELS = 2.0
"""How far along its normal a vertex is pushed before its depth test, in depth-map pixels."""
SHARPNESS = 12.0
"""Kernel `exp(SHARPNESS (w . d - 1))` over the sampled directions d of a light direction w."""
CUTOFF = 6.0
"""Kernel weights below exp(-CUTOFF) of the largest are dropped."""


def _light_frame(direction: np.ndarray) -> np.ndarray:
    """[3, 3] rows: the depth map's x and y axes and the direction toward the light."""
    up = np.array([0.0, 1.0, 0.0]) if abs(direction[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, direction)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(direction, x), direction])


def vertex_visibility(
    vertices: np.ndarray, normals: np.ndarray, triangles: np.ndarray, directions: np.ndarray
) -> np.ndarray:
    """How much each vertex sees each direction (see the module docstring).

    Args:
        vertices: [V, 3] posed vertices (any frame; `directions` in the same frame).
        normals: [V, 3] unit vertex normals.
        triangles: [F, 3].
        directions: [D, 3] unit directions toward the light.

    Returns:
        [V, D] visibility in [0, 1].
    """
    used = np.unique(triangles)
    centre = vertices[used].mean(axis=0)
    radius = np.linalg.norm(vertices[used] - centre, axis=1).max() * 1.02
    local = (vertices - centre) / radius  # the body fits the depth map's [-1, 1]^2
    pixel = 2.0 / MAP_SIZE
    out = np.ones((len(vertices), len(directions)))
    # Normal-offset shadow mapping: look a vertex up from a point pushed off the surface, so a lit
    # surface never shadows itself at grazing angles (shadow acne) whatever its slope.
    probe = local + NORMAL_OFFSET_PIXELS * pixel * normals
    for j, direction in enumerate(directions):
        frame = _light_frame(direction)
        depth = raster.rasterize(local @ frame.T, triangles, MAP_SIZE, MAP_SIZE).depth
        seen = probe @ frame.T  # z: toward the light
        column, row = np.rint(raster.to_pixels(seen, MAP_SIZE, MAP_SIZE)).astype(np.int64).T
        lit = np.zeros(len(seen))
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                nearest = depth[
                    np.clip(row + dr, 0, MAP_SIZE - 1), np.clip(column + dc, 0, MAP_SIZE - 1)
                ]
                bias = BIAS_PIXELS * pixel * (1 + abs(dr) + abs(dc))
                lit += seen[:, 2] >= nearest - bias
        facing = normals @ direction > 0.05
        out[:, j] = np.where(facing, lit / 9.0, 1.0)
    return out


def subject_visibility(posed: np.ndarray, normals: np.ndarray, triangles: np.ndarray):
    """(directions [D, 3], visibility [V, D]) of a posed body, in its own (body) frame."""
    directions = np.asarray(fibonacci_sphere(DIRECTIONS), np.float64)
    return directions, vertex_visibility(posed, normals, triangles, directions)


def direction_weights(light_directions: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """[..., D] kernel weights (summing to 1) of light directions [..., 3] over `directions`."""
    logits = SHARPNESS * (light_directions @ directions.T - 1.0)
    logits -= logits.max(axis=-1, keepdims=True)
    # Truncated, so a light far from every blocked direction sees exactly 1.
    weights = np.where(logits > -CUTOFF, np.exp(logits), 0.0)
    return weights / weights.sum(axis=-1, keepdims=True)


def _snap(visibility: np.ndarray) -> np.ndarray:
    """Clamps to [0, 1]; a sum of weights that should be 1 but rounds below it becomes exactly 1."""
    return np.where(visibility > 1.0 - 1e-9, 1.0, np.maximum(visibility, 0.0))


def light_visibility(pixel_visibility, directions, light_directions_body) -> np.ndarray:
    """Per-pixel visibility toward each of K directional lights.

    Args:
        pixel_visibility: [N, D] the body pixels' visibility over the sampled directions.
        directions: [D, 3] the sampled directions (body frame).
        light_directions_body: [K, 3] unit directions toward the lights, in the body frame.

    Returns:
        [N, K] in [0, 1].
    """
    return _snap(pixel_visibility @ direction_weights(light_directions_body, directions).T)


def point_visibility(pixel_visibility, directions, toward_light_body) -> np.ndarray:
    """[N] visibility of each body pixel toward a point light ([N, 3] unit directions, body)."""
    weights = direction_weights(toward_light_body, directions)  # [N, D]
    return _snap(np.sum(pixel_visibility * weights, axis=-1))
