"""Write tiny valid datasets in the layout of docs/data.md#dataset-layout for the reader's tests.

The maps are random but valid (unit normals through `encode_normal`, a disc mask, DensePose I/24,
values in [0, 1]) and every value lies on the file's quantisation grid (k / 255, k / 65535, or
float32 for EXR), so what a correct reader decodes is known exactly: `write_dataset` returns it.
Pixel (1, 2) of every map except the mask is the known colour `KNOWN_PIXEL` (first C channels).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from hafmat_jax import io
from hafmat_jax.schema import (
    DATASET_FORMAT,
    ENVMAP_DIR,
    ENVMAP_NAMES,
    FILE_CHANNELS,
    GUIDANCE_COMPONENTS,
    GUIDANCE_DIR,
    GUIDANCE_FILES,
    MASK,
    META_FILE,
    encode_normal,
)

GUIDANCE = {name: GUIDANCE_COMPONENTS[name] for name in GUIDANCE_FILES}
# Exactly representable on both the 8-bit and the 16-bit grid (51/255 = 13107/65535, ...).
KNOWN_PIXEL = (0.2, 0.4, 0.6)
KNOWN_AT = (1, 2)


def _quantise(values: np.ndarray, bits: int | None) -> np.ndarray:
    if bits is None:  # EXR float32 holds the float32 value itself
        return values.astype(np.float32)
    scale = 2**bits - 1
    return (np.round(values * scale) / scale).astype(np.float32)


def random_map(name: str, channels: int, resolution: int, rng: np.random.Generator) -> np.ndarray:
    """A random valid map for `name` in its stored encoding, float64 [R, R, C]."""
    shape = (resolution, resolution)
    if name == MASK:
        rows, cols = np.mgrid[:resolution, :resolution] + 0.5
        radius = resolution * rng.uniform(0.3, 0.45)
        return ((rows - resolution / 2) ** 2 + (cols - resolution / 2) ** 2 < radius**2)[
            ..., None
        ].astype(np.float64)
    if name.endswith("normal") or name == "pnor":
        n = rng.normal(size=(*shape, 3))
        n[..., 2] = np.abs(n[..., 2]) + 0.1  # facing the camera, as normals in a photo do
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        return encode_normal(n)
    if name == "densepose":
        part = rng.integers(0, 25, size=shape) / 24
        return np.stack([part, rng.uniform(size=shape), rng.uniform(size=shape)], axis=-1)
    return rng.uniform(size=(*shape, channels))


def write_map(path: pathlib.Path, values: np.ndarray, bits: int | None) -> np.ndarray:
    """Write `values` as PNG (bits 8 or 16) or EXR (bits None); returns what a reader decodes."""
    stored = _quantise(values, bits)
    if bits is None:
        io.write_exr(path, stored)
    else:
        io.write_png(path, stored, bits=bits)
    return stored


def write_envmaps(root: pathlib.Path, height: int = 4, seed: int = 0) -> dict:
    """envmaps/*.exr (H x 2H x 3, positive) and their meta.json entries."""
    rng = np.random.default_rng(seed)
    entries = {}
    for k, name in enumerate(ENVMAP_NAMES):
        file = f"{ENVMAP_DIR}/{name}.exr"
        io.write_exr(root / file, rng.uniform(0.0, 4.0, (height, 2 * height, 3)))
        entries[name] = {
            "file": file,
            "source": "synthetic: uniform noise for tests",
            "yaw_deg": 30.0 * k,
            "exposure": 1.0,
            "samples": 16,
            "seed": k,
        }
    return entries


def write_meta(root: pathlib.Path, meta: dict) -> None:
    (root / META_FILE).write_text(json.dumps(meta, indent=1))


def write_dataset(
    root,
    *,
    resolution: int = 16,
    subjects: dict[str, tuple[str, ...]] | None = None,
    views: int = 2,
    bits: int = 8,
    exr_maps: tuple[str, ...] = (),
    seed: int = 0,
) -> dict[str, dict[str, np.ndarray]]:
    """Write a complete dataset (every map, all guidance and relit images) under `root`.

    Args:
        root: folder to create.
        resolution: image size R (maps are R x R).
        subjects: split -> subject names (default: train s0, s1, s2; test t0).
        views: view folders per subject (v0, v1, ...).
        bits: PNG bit depth for every map not in `exr_maps`.
        exr_maps: map names stored as EXR instead (e.g. ("normal", "pnor", "mask")).
        seed: random seed.

    Returns:
        VIEW folder (str) -> map name -> the float32 [R, R, C] values a reader must decode.
    """
    root = pathlib.Path(root)
    subjects = subjects or {"train": ("s0", "s1", "s2"), "test": ("t0",)}
    rng = np.random.default_rng(seed)
    meta = {
        "format": DATASET_FORMAT,
        "resolution": resolution,
        "envmaps": write_envmaps(root, seed=seed),
        "point_light": {"position": [0.9, 1.5, 3.0], "intensity": [9.0, 9.0, 9.0]},
        "splits": {split: list(names) for split, names in subjects.items()},
        "generator": {"name": "tests/datasets.py", "version": "1", "seed": seed, "views": views},
    }
    write_meta(root, meta)
    written = {}
    # Every file stem of a view folder, guidance files under guidance/ (schema.FILE_CHANNELS order).
    layout = {
        (f"{GUIDANCE_DIR}/{name}" if name in GUIDANCE else name): channels
        for name, channels in FILE_CHANNELS.items()
    }
    for split, names in subjects.items():
        (root / split).mkdir(parents=True, exist_ok=True)
        for subject in names:
            for v in range(views):
                view = root / split / subject / f"v{v}"
                maps = {}
                for stem, channels in layout.items():
                    name = stem.removeprefix(f"{GUIDANCE_DIR}/")
                    values = random_map(name, channels, resolution, rng)
                    if name != MASK:
                        values[KNOWN_AT] = KNOWN_PIXEL[:channels]
                    exr = name in exr_maps
                    path = view / (stem + (".exr" if exr else ".png"))
                    maps[name] = write_map(path, values, None if exr else bits)
                written[str(view)] = maps
    return written
