"""The prior-residual head: each map a zero-initialised correction on a fixed blend of its priors.

**A labelled deviation from the paper** (`ModelConfig.prior_head="residual"`; docs/model.md). The
paper's heads are a conv3x3 and a sigmoid (a normalisation for normals): a prior reaches the output
only through the guidance encoder, the fusion modules and the decoder, so a network starts far
below its own inputs and must learn to copy them. Here a map with priors starts *at* a blend of
them and learns what to change:

    base_m = sum_k w_{m,k} prior_{m,k}                  (stored encodings; fixed weights)
    normal = normalize((2 base - 1) + s_m head)         (the correction in vector space)
    other  = clip(base + s_m head, 0, 1)                (the gradient passes where it points inward)

with `head` the decoder's conv3x3 output, zero-initialised on these channels, so at step 0 the
network outputs the blend exactly. The weights `w_{m,k}` (one set per map, summing to 1) are fitted
on the training split when a run starts (`train.training.blend`), and so is `s_m`, the blend's RMS
error on that split (in the correction's units): the head learns its correction in units of the
error it has to fix. Without it AdamW's per-parameter steps of about `lr` turn into random
corrections of the same size for every map, which for SSS and specular (blend errors under 0.01) is
far more than the error itself (measured: SSS fell from 44 to 15 dB in 750 steps at lr 1e-3). Both
are kept in
the params under "prior_blend" (frozen: no gradient, no optimiser state, no weight decay) and used
unchanged by eval and predict.

A map with no prior in the config (SSS without HM; every map in w/o Guid and w/o P-Guid) keeps the
paper's head for that map.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from bsdf import vec
from hafmat_jax import guidance, schema

BLEND_KEY = "prior_blend"
"""Where the params keep the blend: {"weights": {map: [K], one per source}, "scale": {map: []}}."""
NORMAL_FALLBACK = "pnor"
"""The normal map's base when the config has no material prior (w/o material priors)."""


def blend_sources(cfg) -> dict[str, tuple[str, ...]]:
    """Map name -> the guidance components the residual head blends for it (only maps with any).

    The material priors that predict the map (`hm_<map>`, `afhr_<map>`, those the config has);
    for the normal map with neither, P-Nor when the config has it. Empty for the paper head.

    Args:
        cfg: a `hafmat_jax.config.ModelConfig`.

    Returns:
        {map name: component names in `guidance.COMPONENTS` order}.
    """
    if cfg.prior_head != "residual":
        return {}
    available = guidance.components_for(cfg)
    sources = {}
    for name in schema.MAP_NAMES:
        found = tuple(
            f"{prefix}_{name}" for prefix in schema.PRIOR_SOURCES if f"{prefix}_{name}" in available
        )
        if not found and name == "normal" and NORMAL_FALLBACK in available:
            found = (NORMAL_FALLBACK,)
        if found:
            sources[name] = found
    return sources


def init_blend(cfg, dtype=jnp.float32) -> dict:
    """Equal weights and unit scales for every map with sources (a run fits both at its start)."""
    sources = blend_sources(cfg)
    if not sources:
        return {}
    return {
        "weights": {
            name: jnp.full((len(found),), 1.0 / len(found), dtype)
            for name, found in sources.items()
        },
        "scale": {name: jnp.ones((), dtype) for name in sources},
    }


def blend_base(weights, priors):
    """The blend `sum_k w_k prior_k` of stored-encoding maps.

    Args:
        weights: [K] blend weights.
        priors: K arrays [B, H, W, C] (stored encodings).

    Returns:
        [B, H, W, C].
    """
    return sum(weights[k] * prior for k, prior in enumerate(priors))


def residual_map(name: str, base, correction, scale=1.0):
    """One map from its base blend and the head's correction (stored encoding, in [0, 1]).

    Args:
        name: a `schema.MAP_NAMES` entry.
        base: [B, H, W, C] the blend (stored encoding).
        correction: [B, H, W, C] the head's output for this map.
        scale: the map's correction scale `s_m` (scalar).

    Returns:
        [B, H, W, C]: normals `encode(normalize(2 base - 1 + s correction))`; other maps
        `clip(base + s correction, 0, 1)` with `bsdf.vec.clip_inward`'s gradient.
    """
    if name == "normal":
        return schema.encode_normal(vec.safe_normalize(2.0 * base - 1.0 + scale * correction))
    return vec.clip_inward(base + scale * correction)


def paper_map(name: str, raw):
    """One map as the paper's head gives it: a normalised vector (normals) or a sigmoid."""
    if name == "normal":
        return schema.encode_normal(vec.safe_normalize(raw))
    return jax.nn.sigmoid(raw)


def maps_from_heads(head_maps: dict, inputs: dict, blend: dict | None, cfg) -> dict:
    """Every output map from the per-map head outputs: the residual form where a map has sources.

    Args:
        head_maps: {map name: [B, H, W, C] raw head output} (the decoders' channels split by map).
        inputs: the model inputs (the prior components, stored encodings).
        blend: params[BLEND_KEY] (None or {} for the paper head).
        cfg: the model config.

    Returns:
        {map name: [B, H, W, C]} stored encodings in [0, 1].
    """
    sources = blend_sources(cfg)
    maps = {}
    for name, raw in head_maps.items():
        if name in sources:
            assert blend is not None  # model.apply checks params have it when maps have sources
            priors = [jnp.asarray(inputs[c], raw.dtype) for c in sources[name]]
            fixed = jax.lax.stop_gradient(blend)
            base = blend_base(fixed["weights"][name].astype(raw.dtype), priors)
            maps[name] = residual_map(name, base, raw, fixed["scale"][name].astype(raw.dtype))
        else:
            maps[name] = paper_map(name, raw)
    return maps
