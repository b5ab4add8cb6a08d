"""The simulated guidance maps of one view (paper §3 "Guidance Maps"; DESIGN §5, §7).

P-Nor is the normal map of an imperfect body fit (the same camera on a body with a slightly wrong
shape and pose, without clothing detail), DensePose the IUV of the GT body, and the two priors are
degraded copies of the ground truth: HumanMaterial all five maps, right but blurry; AFHR four maps
(no SSS), sharp but biased. All are numpy, in stored encodings, 0 outside their silhouette.
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.ndimage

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


# -------------------------------------------------------------------------------------------------
# Priors


def _smooth(image: np.ndarray, sigma: float) -> np.ndarray:
    """A near-Gaussian blur of std `sigma` px over the first two axes: two box filters.

    Box filters cost the same per pixel whatever their width (running sums), unlike a Gaussian
    kernel; two passes of width w have variance 2 (w^2 - 1)/12 = sigma^2.
    """
    width = max(1, round(np.sqrt(6 * sigma * sigma + 1)))
    size = (width, width) + (1,) * (image.ndim - 2)
    return scipy.ndimage.uniform_filter(scipy.ndimage.uniform_filter(image, size), size)


def _masked_blur(image: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Blur that averages only body pixels (no dark halo at the silhouette). [H, W, C]."""
    weight = _smooth(mask.astype(np.float32), sigma)
    out = _smooth((image * mask[..., None]).astype(np.float32), sigma)
    return out / np.maximum(weight, 1e-6)[..., None]


def _renormalised(encoded: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A stored normal map whose vectors blur or noise shortened, made unit again; 0 off `mask`.

    `2 x - 1` stays numpy (float64 for AFHR) rather than `schema.decode_normal`, which works in
    float32 JAX: the priors keep the bytes they had.
    """
    return np.where(mask[..., None], encode_normal(unit(2 * encoded - 1)), 0.0)


def hm_prior(maps: dict, mask: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The HumanMaterial prior: all five maps, globally right but blurry, with mild noise.

    Args:
        maps: ground-truth maps (stored encodings).
        mask: [H, W] bool body mask.
        rng: numpy random generator.

    Returns:
        dict "hm_normal", "hm_diffuse", "hm_roughness", "hm_specular", "hm_sss".
    """
    size = mask.shape[0]
    sigma = size * rng.uniform(0.008, 0.016)
    names = list(maps)
    stacked = np.concatenate([maps[name] for name in names], axis=-1).astype(np.float32)
    blurred = _masked_blur(stacked, mask, sigma)  # one blur for all five maps
    noisy = blurred + 0.015 * rng.standard_normal(blurred.shape, dtype=np.float32)
    out, start = {}, 0
    for name in names:
        value = noisy[..., start : start + maps[name].shape[-1]]
        start += maps[name].shape[-1]
        if name == "normal":
            out["hm_normal"] = _renormalised(value, mask)
        else:
            out[f"hm_{name}"] = np.where(mask[..., None], np.clip(value, 0, 1), 0.0)
    return out


def afhr_prior(maps: dict, mask: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The AFHR prior: four maps (no SSS), sharp but biased (gain, offset, colour cast, tilt).

    Args:
        maps: ground-truth maps (stored encodings).
        mask: [H, W] bool body mask.
        rng: numpy random generator.

    Returns:
        dict "afhr_normal", "afhr_diffuse", "afhr_roughness", "afhr_specular".
    """
    m = mask[..., None]
    normal = 2 * maps["normal"] - 1
    tilt = body.axis_angle(rng.normal(size=3), np.radians(rng.uniform(2, 6)))
    detail = normal - _masked_blur(normal, mask, 2.0)  # exaggerate the fine detail a little
    normal = (normal + rng.uniform(0.2, 0.6) * detail) @ tilt.T
    cast = rng.uniform(0.8, 1.2, 3)
    diffuse = maps["diffuse"] * cast * rng.uniform(0.85, 1.15) + rng.uniform(-0.05, 0.05)

    def scalar(value, spread):
        return value * rng.uniform(1 - spread, 1 + spread) + rng.uniform(-0.08, 0.08)

    return {
        "afhr_normal": _renormalised(encode_normal(normal), mask),
        "afhr_diffuse": np.where(m, np.clip(diffuse, 0, 1), 0.0),
        "afhr_roughness": np.where(m, np.clip(scalar(maps["roughness"], 0.3), 0, 1), 0.0),
        "afhr_specular": np.where(m, np.clip(scalar(maps["specular"], 0.5), 0, 1), 0.0),
    }
