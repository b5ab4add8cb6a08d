"""Fixed per-map blends of the priors, fitted on a training split: the residual head's base.

For each map with two sources (HM and AFHR), the weight `w` of `w hm + (1 - w) afhr` is the one
of a grid (steps of 1/20) with the best mean masked PSNR over the split's views, scored exactly as
Table 1 scores a prediction (normals renormalised). A map with one source takes it whole. The same
function gives the benchmark's "best fixed weighted average" row (tools/benchmark_difficulty.py),
so the learning-free row and the residual head's starting point are one definition.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from hafmat_jax import prior_head, schema
from hafmat_jax.metrics import masked_psnr
from train import data
from train.console import Console

GRID_STEPS = 20
"""The weight grid: 0, 1/20, ..., 1."""


def blend_maps(name: str, weights: Sequence[float], priors: Sequence[np.ndarray], inside):
    """The blend of stored-encoding maps, as the residual head's base (normals renormalised).

    Args:
        name: the map name.
        weights: one weight per prior.
        priors: [H, W, C] arrays (stored encodings).
        inside: [H, W] bool, the body (normals are zero outside it).

    Returns:
        [H, W, C] float64.
    """
    base = sum(w * np.asarray(p, np.float64) for w, p in zip(weights, priors, strict=True))
    if name != "normal":
        return np.clip(base, 0.0, 1.0)
    vectors = 2.0 * base - 1.0
    vectors /= np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-8)
    return np.where(inside[..., None], schema.encode_normal(vectors), 0.0)


def candidate_weights(count: int) -> list[tuple[float, ...]]:
    """The weight vectors tried for `count` sources (1 or 2)."""
    if count == 1:
        return [(1.0,)]
    if count == 2:
        return [(k / GRID_STEPS, 1.0 - k / GRID_STEPS) for k in range(GRID_STEPS + 1)]
    raise ValueError(f"blend over {count} sources: only 1 or 2 are supported")


def score_candidates(views: Sequence[Mapping[str, np.ndarray]], name: str, sources) -> np.ndarray:
    """PSNR of every candidate blend of one map on every view: [candidates, views]."""
    candidates = candidate_weights(len(sources))
    scores = np.empty((len(candidates), len(views)))
    for v, view in enumerate(views):
        mask = view[schema.MASK]
        inside = mask[..., 0] > 0.5
        priors = [view[s] for s in sources]
        for c, weights in enumerate(candidates):
            scores[c, v] = masked_psnr(view[name], blend_maps(name, weights, priors, inside), mask)
    return scores


SCALE_FLOOR = 1e-3
"""The smallest correction scale (a blend that is exact on the training split)."""


def correction_scale(views, name: str, sources, weights) -> float:
    """The blend's RMS error on these views, in the residual head's correction units.

    Stored-encoding units for scalar maps and the albedo; vector units (twice the encoding's) for
    normals, whose correction is added to `2 base - 1`. Floored at SCALE_FLOOR.
    """
    total, count = 0.0, 0
    for view in views:
        inside = view[schema.MASK][..., 0] > 0.5
        blended = blend_maps(name, weights, [view[s] for s in sources], inside)
        error = (blended - np.asarray(view[name], np.float64))[inside]
        total += float(np.sum(error**2))
        count += error.size
    rms = np.sqrt(total / max(count, 1)) * (2.0 if name == "normal" else 1.0)
    return max(float(rms), SCALE_FLOOR)


def fit_weights(views: Sequence[Mapping[str, np.ndarray]], sources: Mapping[str, Sequence[str]]):
    """The best fixed blend of each map on these views.

    Args:
        views: samples with the GT maps, "mask" and the source components ([H, W, C] each).
        sources: {map name: component names} (`prior_head.blend_sources`).

    Returns:
        {map name: tuple of weights, one per source}.
    """
    if not views:
        raise ValueError("fit_weights: no views")
    fitted = {}
    for name, found in sources.items():
        scores = score_candidates(views, name, found)
        fitted[name] = candidate_weights(len(found))[int(np.argmax(scores.mean(axis=1)))]
    return fitted


def load_views(
    root, split: str, components: Sequence[str], console: Console | None = None
) -> list[dict[str, np.ndarray]]:
    """Every view of a split with its GT maps, mask and the given components (float arrays)."""
    with data.Dataset(root, split, components=tuple(components), console=console) as dataset:
        return [
            {k: np.asarray(v) for k, v in dataset.load(i).items() if isinstance(v, np.ndarray)}
            for i in range(len(dataset))
        ]


def fit_for_config(root, cfg, split: str = "train", console: Console | None = None) -> dict:
    """The residual head's blend for a model config, fitted on a dataset split.

    Returns:
        {"weights": {map: weights}, "scale": {map: correction scale}} for the maps with sources
        ({} for the paper head).
    """
    sources = prior_head.blend_sources(cfg)
    if not sources:
        return {}
    components = sorted({c for found in sources.values() for c in found})
    views = load_views(root, split, components, console)
    weights = fit_weights(views, sources)
    scale = {name: correction_scale(views, name, sources[name], weights[name]) for name in sources}
    return {"weights": weights, "scale": scale}


def describe(fitted: Mapping[str, Mapping], cfg) -> str:
    """ "normal hm 0.55 / afhr 0.45 (scale 0.21), ..." (what a run says at its start)."""
    sources = prior_head.blend_sources(cfg)
    parts = []
    for name, values in fitted["weights"].items():
        terms = " / ".join(
            f"{c.split('_')[0]} {w:.2f}" for c, w in zip(sources[name], values, strict=True)
        )
        parts.append(f"{name} {terms} (scale {fitted['scale'][name]:.3g})")
    return ", ".join(parts)
