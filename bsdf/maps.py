"""The five material maps and their stored encodings (docs/conventions.md), defined once for every
layer.

`bsdf` is the bottom layer and must decode stored maps itself (`materials_from_encoded`), so the
names, channel counts and the encode/decode pairs live here; `hafmat_jax.schema` re-exports them
beside the guidance components and the dataset's file names. Every function works on NumPy and
JAX arrays alike (shapes `[..., C]`).

Stored encodings: normal `(n + 1) / 2` (linear, not sRGB), diffuse albedo sRGB, roughness, specular
and sss linear; all in [0, 1].
"""

from typing import NamedTuple

import jax.numpy as jnp

from bsdf import vec
from bsdf.srgb import linear_to_srgb, srgb_to_linear


class Materials(NamedTuple):
    """Shader-ready material maps (a pytree; leaves broadcast against each other).

    Attributes:
        normal: [..., 3] unit camera-space normal.
        diffuse: [..., 3] linear diffuse albedo.
        roughness: [..., 1].
        specular: [..., 1] specular albedo (the Fresnel F0).
        sss: [..., 1] subsurface weight.
    """

    normal: jnp.ndarray
    diffuse: jnp.ndarray
    roughness: jnp.ndarray
    specular: jnp.ndarray
    sss: jnp.ndarray


MAP_NAMES: tuple[str, ...] = Materials._fields
"""The five material maps, in eq. 10 order (L_n, L_d, L_r, L_s, L_sss)."""

MAP_CHANNELS: dict[str, int] = dict(zip(MAP_NAMES, (3, 3, 1, 1, 1), strict=True))
"""Channels of each material map."""


def encode_normal(normal):
    """Unit normal -> stored encoding `(n + 1) / 2`.

    Args:
        normal: [..., 3] unit vectors (NumPy or JAX).

    Returns:
        [..., 3] in [0, 1], the same array type.
    """
    return (normal + 1.0) * 0.5


def decode_normal(encoded):
    """Stored encoding -> unit normal `normalize(2 x - 1)`; 0.5 grey decodes to zero (no NaN).

    Args:
        encoded: [..., 3] values in [0, 1].

    Returns:
        [..., 3] JAX array of unit (or zero) vectors.
    """
    return vec.safe_normalize(2.0 * jnp.asarray(encoded) - 1.0)


def check_map_channels(maps):
    """Raises ValueError naming the map whose last axis is not its channel count."""
    for name, value in maps.items():
        channels = MAP_CHANNELS[name]
        if value.ndim == 0 or value.shape[-1] != channels:
            raise ValueError(
                f"{name} must have {channels} channel(s) on its last axis, got shape {value.shape}"
            )


def materials_from_encoded(normal, diffuse, roughness, specular, sss):
    """Stored encodings (docs/conventions.md) to shader-ready Materials.

    Args:
        normal: [..., 3] normal encoded as `(n + 1)/2`; decoded as `safe_normalize(2x - 1)`.
        diffuse: [..., 3] sRGB-encoded albedo; decoded to linear.
        roughness: [..., 1], linear (unchanged).
        specular: [..., 1], linear (unchanged).
        sss: [..., 1], linear (unchanged).

    Returns:
        Materials with unit normals and linear albedo.
    """
    maps = dict(zip(MAP_NAMES, (normal, diffuse, roughness, specular, sss), strict=True))
    maps = {name: jnp.asarray(value) for name, value in maps.items()}
    check_map_channels(maps)
    return Materials(
        normal=decode_normal(maps["normal"]),
        diffuse=srgb_to_linear(maps["diffuse"]),
        roughness=maps["roughness"],
        specular=maps["specular"],
        sss=maps["sss"],
    )


def encoded_from_materials(materials):
    """Shader-ready Materials -> the stored encodings, the inverse of `materials_from_encoded`.

    Args:
        materials: Materials (unit normals, linear albedo).

    Returns:
        {name: [..., C]} in MAP_NAMES order: normal `(n + 1)/2`, diffuse sRGB (clamped to [0, 1]),
        roughness, specular and sss unchanged.
    """
    return {
        "normal": encode_normal(materials.normal),
        "diffuse": linear_to_srgb(materials.diffuse),
        "roughness": materials.roughness,
        "specular": materials.specular,
        "sss": materials.sss,
    }


def materials_from_maps(maps):
    """`materials_from_encoded` of a {name: stored map} dict (extra keys ignored).

    Raises:
        KeyError: a material map is missing.
    """
    return materials_from_encoded(*(maps[name] for name in MAP_NAMES))
