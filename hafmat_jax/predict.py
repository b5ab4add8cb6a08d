"""Inference on real photos: fit a photo of any size to the model, predict, map back, write.

A photo is resized so its longer side is the model resolution, padded (centred, mask 0) to
multiples of 128 and run through the network; the five maps are cropped out at the model's
resolution (`output_size="model"`, the default) or resampled to the photo's own size
(`output_size="original"`: bilinear, so they hold no more detail than the model's). Resampling
goes through Pillow one channel at a time (`resample`), so a 24-megapixel photo costs little more
memory than its own pixels.

An output folder holds one consistent result: `write_prediction` writes every file of a run (maps,
mask, sheet and, when given, the fitted light) into a temporary sibling folder and swaps it in
for the old one, so no file of an earlier run survives beside new maps. It refuses a non-empty
folder unless asked to overwrite, and even then one that is not a previous prediction. The maps
follow the dataset's convention: zero outside the mask, which is written as `mask.png`.
"""

from __future__ import annotations

import functools
import json
import os
import pathlib
import secrets
import shutil
import tempfile
import warnings
from collections.abc import Mapping
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

import bsdf
from hafmat_jax import config as config_lib
from hafmat_jax import figures, guidance, interrupts, io, model, schema
from hafmat_jax.errors import InputError
from hafmat_jax.relight import point_lights, render_frames, srgb_frames

if TYPE_CHECKING:  # imported where used: they import optimistix, seconds of start-up
    from hafmat_jax import lighting, refine

MULTIPLE = 128
MIN_SIZE = 16

PREDICTION_FILE = "prediction.json"
"""The record that marks a folder as `write_prediction`'s output (and lists its files)."""
PREDICTION_FORMAT = "hafmat-prediction/1"
LIGHT_FILES = ("light.json", "light.exr", "rerender.png")
REFINED_DIR = "refined"
REFINED_RERENDER = "rerender_refined.png"
SHEET = "sheet.png"
MASK_THRESHOLD = 0.5
OUTPUT_SIZES = ("model", "original")
"""`predict_photo`'s output sizes: the model's resolution for the photo, or the photo's own."""


class Layout(NamedTuple):
    """Where the photo sits inside the model's canvas: scaled size and top-left offset."""

    height: int  # the photo's own size
    width: int
    scaled_height: int  # its size inside the canvas
    scaled_width: int
    top: int
    left: int
    canvas_height: int
    canvas_width: int


class LightFit(NamedTuple):
    """The light fitted to a photo (`fit_light`), and the optional test-time refinement.

    Attributes:
        estimate: `hafmat_jax.lighting.Estimate`.
        refinement: `hafmat_jax.refine.Refinement`, or None without refinement.
        refined: the refined maps [H, W, C] in stored encodings, or None.
    """

    estimate: lighting.Estimate
    refinement: refine.Refinement | None
    refined: dict[str, np.ndarray] | None


def plan_layout(height: int, width: int, resolution: int, multiple: int = MULTIPLE) -> Layout:
    """Scale the longer side to `resolution`; pad sides to a multiple of `multiple`, centred."""
    if height < MIN_SIZE or width < MIN_SIZE:
        raise InputError(f"image is {height}x{width}; at least {MIN_SIZE}x{MIN_SIZE} is needed")
    if resolution % multiple:
        raise InputError(f"resolution {resolution} is not a multiple of {multiple}")
    scale = resolution / max(height, width)
    scaled_h = max(1, min(resolution, round(height * scale)))
    scaled_w = max(1, min(resolution, round(width * scale)))
    canvas_h = -(-scaled_h // multiple) * multiple
    canvas_w = -(-scaled_w // multiple) * multiple
    return Layout(
        height,
        width,
        scaled_h,
        scaled_w,
        (canvas_h - scaled_h) // 2,
        (canvas_w - scaled_w) // 2,
        canvas_h,
        canvas_w,
    )


def model_size(layout: Layout) -> tuple[int, int]:
    """(H, W) of the photo inside the model's canvas: the size of the maps at the model's
    resolution (`predict_photo(..., output_size="model")`)."""
    return layout.scaled_height, layout.scaled_width


def resample(image: np.ndarray, size: tuple[int, int], order: int = 1) -> np.ndarray:
    """[H, W, C] -> [size, C] float32: bilinear (`order=1`; area-weighted when shrinking) or
    nearest (`order=0`), one channel at a time through Pillow's float mode, so the only memory it
    takes is one channel's copy and the result."""
    image = np.asarray(image)
    height, width = size
    if image.shape[:2] == (height, width):
        return np.asarray(image, np.float32)
    method = Image.Resampling.BILINEAR if order else Image.Resampling.NEAREST
    out = np.empty((height, width, image.shape[-1]), np.float32)
    for c in range(image.shape[-1]):
        channel = Image.fromarray(np.ascontiguousarray(image[..., c], np.float32))
        out[..., c] = np.asarray(channel.resize((width, height), method))
    return out


def to_canvas(image: np.ndarray, layout: Layout, order: int = 1) -> np.ndarray:
    """[H, W, C] at the photo's size -> [canvas_h, canvas_w, C], zero padded."""
    scaled = resample(image, model_size(layout), order)
    canvas = np.zeros((layout.canvas_height, layout.canvas_width, image.shape[-1]), np.float32)
    canvas[
        layout.top : layout.top + layout.scaled_height,
        layout.left : layout.left + layout.scaled_width,
    ] = scaled
    return canvas


def from_canvas(
    canvas: np.ndarray, layout: Layout, order: int = 1, output_size: str = "original"
) -> np.ndarray:
    """[canvas_h, canvas_w, C] -> [H, W, C]: the photo's crop, at the photo's size ("original")
    or at the model's resolution ("model", `model_size`)."""
    crop = canvas[
        layout.top : layout.top + layout.scaled_height,
        layout.left : layout.left + layout.scaled_width,
    ]
    if output_size == "model":
        return np.array(crop, np.float32)
    return resample(crop, (layout.height, layout.width), order)


def size_note(layout: Layout, map_size: tuple[int, int]) -> str:
    """What the written maps' size is, against the photo's and the model's (said by `hafmat
    predict` and recorded in prediction.json)."""
    photo, inner = (layout.height, layout.width), model_size(layout)
    spell = lambda size: f"{size[0]}x{size[1]}"  # noqa: E731
    if tuple(map_size) == inner and inner == photo:
        return f"maps at {spell(inner)}, the photo's size and the model's resolution"
    if tuple(map_size) == inner:
        return (
            f"maps at {spell(inner)}, the model's resolution for this {spell(photo)} photo "
            "(--output-size original resamples them to the photo's size)"
        )
    factor = map_size[0] / inner[0]
    if factor > 1:
        return (
            f"maps upsampled {factor:.3g}x (bilinear) from the model's {spell(inner)} to the "
            f"photo's {spell(map_size)}: they hold no detail finer than {spell(inner)}"
        )
    return f"maps downsampled from the model's {spell(inner)} to the photo's {spell(map_size)}"


def at_size(image: np.ndarray, mask: np.ndarray, size: tuple[int, int]):
    """The photo (bilinear) and its mask (nearest, as the model gets it) resampled to `size`:
    what is shown and written beside maps of that size."""
    return resample(image, size), resample(mask, size, order=0)


def read_photo(image_path, mask_path=None) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a photo (PNG/JPEG/...) and its mask: `mask_path`, else the alpha channel, else None.

    Returns:
      (image [H, W, 3] sRGB in [0, 1], mask [H, W, 1] in {0, 1} or None).

    Raises:
      InputError: an unreadable or too small image, a mask of another size, an empty mask.
    """
    raw = io.read_image(image_path)
    if raw.shape[-1] not in (1, 2, 3, 4):
        raise InputError(
            f"{image_path}: expected a grey, grey + alpha, RGB or RGBA image, got "
            f"{raw.shape[-1]} channels"
        )
    if min(raw.shape[:2]) < MIN_SIZE:
        raise InputError(
            f"{image_path}: image is {raw.shape[0]}x{raw.shape[1]}; "
            f"at least {MIN_SIZE}x{MIN_SIZE} is needed"
        )
    has_alpha = raw.shape[-1] in (2, 4)
    colour = raw[..., :-1] if has_alpha else raw
    image = np.repeat(colour, 3, axis=-1) if colour.shape[-1] == 1 else colour
    mask = None
    if mask_path is not None:
        mask = io.read_mask(mask_path)
        if mask.shape[:2] != image.shape[:2]:
            raise InputError(
                f"{mask_path}: mask is {mask.shape[0]}x{mask.shape[1]} but the image is "
                f"{image.shape[0]}x{image.shape[1]}"
            )
    elif has_alpha:
        mask = (raw[..., -1:] > 0.5).astype(np.float32)
    if mask is not None and not mask.any():
        raise InputError(f"{mask_path or image_path}: the mask is empty")
    # No copy when the file was RGB: a 24-megapixel photo is 288 MB as float32.
    image = np.asarray(image, np.float32)
    return image, None if mask is None else np.asarray(mask, np.float32)


def photo_and_mask(image_path, mask_path=None, warn=None) -> tuple[np.ndarray, np.ndarray]:
    """`read_photo`, with the whole frame as the mask when there is none.

    `warn(message)` is told when the whole frame is used (default: `warnings.warn`).

    Returns:
      (image [H, W, 3] sRGB in [0, 1], mask [H, W, 1] in {0, 1}).
    """
    image, mask = read_photo(image_path, mask_path)
    if mask is None:
        message = f"{image_path}: no --mask and no alpha channel; the whole frame is the person"
        (warn or functools.partial(warnings.warn, stacklevel=2))(message)
        mask = np.ones((*image.shape[:2], 1), np.float32)
    return image, mask


def model_note(cfg: config_lib.ModelConfig, checkpoint, default: bool = False) -> str:
    """What `hafmat predict` says about the model it runs: name, head, where it is from."""
    head = "residual head" if cfg.prior_head == "residual" else "paper heads"
    components = model.guidance_inputs(cfg)
    needs = ", ".join(components) if components else "no guidance"
    where = f"the repository's model ({checkpoint})" if default else str(checkpoint)
    return f"{cfg.name}, {head}, {cfg.resolution} px, guidance: {needs}; {where}"


def model_record(checkpoint, meta: Mapping) -> dict:
    """prediction.json's note of the model: its folder and step (a run's or a packaged one's)."""
    return {"checkpoint": str(checkpoint), "step": meta.get("step"), "run": meta.get("run")}


def find_guidance_file(folder: pathlib.Path, name: str) -> pathlib.Path | None:
    """NAME.png / NAME.exr in `folder` or in `folder/guidance` (a dataset view), else None."""
    for candidate in (folder / name, folder / schema.GUIDANCE_DIR / name):
        for suffix in schema.MAP_EXTENSIONS:
            if candidate.with_suffix(suffix).is_file():
                return candidate.with_suffix(suffix)
    return None


def ablations_without(cfg: config_lib.ModelConfig, available: set[str]) -> list[str]:
    """The Table 2 ablations of `cfg` whose guidance needs only `available` components."""
    names = []
    for name in config_lib.ABLATIONS:
        needed = set(guidance.components_for(config_lib.ablation(cfg, name))) - {schema.IMAGE}
        if needed <= available:
            names.append(name)
    return names


def guidance_mask(folder, size: tuple[int, int], model_size: tuple[int, int]) -> np.ndarray | None:
    """`folder/mask.png` (a dataset view's or a prediction's) at the photo's `size`, or None when
    there is none; a mask at the photo's `model_size` is resampled (nearest) to `size`.

    Raises:
      InputError: the mask has another size or is empty.
    """
    path = pathlib.Path(folder) / f"{schema.MASK}.png"
    if not path.is_file():
        return None
    mask = io.read_mask(path)
    if mask.shape[:2] not in (tuple(size), tuple(model_size)):
        raise InputError(
            f"{path}: mask is {mask.shape[0]}x{mask.shape[1]}, the image {size[0]}x{size[1]} "
            f"(or {model_size[0]}x{model_size[1]})"
        )
    if not mask.any():
        raise InputError(f"{path}: the mask is empty")
    return resample(mask, size, order=0)


def load_guidance(
    folder, cfg: config_lib.ModelConfig, size: tuple[int, int], model_size: tuple | None = None
) -> dict[str, np.ndarray]:
    """The guidance maps `cfg` needs (other than the photo) from `folder`, at the photo's size
    `size` or (when given) at its size in the model `model_size` (as `hafmat predict` writes
    them beside its maps).

    Raises:
      InputError: components are missing; the message names them and the ablations without them.
    """
    needed = list(model.guidance_inputs(cfg))
    if not needed:
        return {}
    if folder is None:
        missing, found = needed, {}
    else:
        folder = pathlib.Path(folder)
        if not folder.is_dir():
            raise InputError(f"--guidance {folder}: not a folder")
        found = {name: find_guidance_file(folder, name) for name in needed}
        missing = [name for name, path in found.items() if path is None]
    if missing:
        available = {name for name, path in found.items() if path is not None}
        options = ablations_without(cfg, available) or ["wo_guid"]
        where = f"--guidance {folder}" if folder is not None else "--guidance none"
        raise InputError(
            f"{where}: the checkpoint needs guidance {', '.join(missing)}; "
            f"configs that do without them: {', '.join(options)} (see docs/predict.md)"
        )
    maps = {}
    for name, path in found.items():
        array = io.read_image(path)
        want = schema.GUIDANCE_COMPONENTS[name]
        if array.shape[-1] != want:
            raise InputError(
                f"{path}: guidance {name} needs {want} channels, got {array.shape[-1]}"
            )
        if array.shape[:2] not in (tuple(size), tuple(model_size or size)):
            also = f" (or {model_size[0]}x{model_size[1]})" if model_size else ""
            raise InputError(
                f"{path}: guidance is {array.shape[0]}x{array.shape[1]}, "
                f"the image {size[0]}x{size[1]}{also}"
            )
        maps[name] = array
    return maps


@functools.partial(jax.jit, static_argnames=("cfg",))
def _apply(params, inputs, cfg):
    out = model.apply(params, inputs, cfg)
    return out.maps


DINO_RANDOM_AT_INFERENCE = (
    "this checkpoint's DinoV2 branch has random weights (it was trained without --dino): its "
    "bottleneck features come from a random frozen network"
)


def dino_is_random(cfg: config_lib.ModelConfig, meta: dict) -> bool:
    """Whether a checkpoint runs a DinoV2 branch that never had pretrained weights.

    A run records its `--dino` (and `--init`) file in meta.json; with neither, DinoV2 kept its
    random initialisation.
    """
    return bool(cfg.use_dino) and not meta.get("dino") and not meta.get("init")


def predict_photo(
    params,
    cfg: config_lib.ModelConfig,
    image: np.ndarray,
    mask: np.ndarray,
    guidance_maps: Mapping[str, np.ndarray] | None = None,
    resolution: int | None = None,
    output_size: str = "model",
) -> dict[str, np.ndarray]:
    """The five maps (stored encodings) of one photo, at the model's resolution or the photo's.

    Args:
      params: the network's params.
      cfg: its ModelConfig.
      image: [H, W, 3] sRGB photo in [0, 1].
      mask: [H, W, 1] foreground mask.
      guidance_maps: {component: [H, W, C]} for the components `cfg` needs besides the photo,
        at the photo's size or at `model_size(plan_layout(H, W, resolution))`.
      resolution: the longer side inside the model (a multiple of 128; default cfg.resolution).
      output_size: "model": the maps as the network made them, `model_size(plan_layout(...))`
        (the photo scaled so its longer side is `resolution`); "original": resampled (bilinear) to
        the photo's H x W.

    Returns:
      {"normal": [h, w, 3], "diffuse": [h, w, 3], "roughness": [h, w, 1], ...} in [0, 1].
    """
    if output_size not in OUTPUT_SIZES:
        raise InputError(f"--output-size {output_size}: use {' or '.join(OUTPUT_SIZES)}")
    layout = plan_layout(image.shape[0], image.shape[1], resolution or cfg.resolution)
    inputs = {
        schema.IMAGE: to_canvas(image, layout)[None],
        schema.MASK: to_canvas(mask, layout, order=0)[None],
    }
    for name, array in (guidance_maps or {}).items():
        inputs[name] = to_canvas(array, layout, order=0 if name == "densepose" else 1)[None]
    maps = jax.device_get(_apply(params, inputs, cfg))
    result = {
        name: from_canvas(np.asarray(maps[name][0]), layout, output_size=output_size)
        for name in schema.MAP_NAMES
    }
    result["normal"] = unit_normals(result["normal"])
    return {name: np.clip(result[name], 0.0, 1.0) for name in schema.MAP_NAMES}


def unit_normals(stored: np.ndarray) -> np.ndarray:
    """Stored normals `(n + 1) / 2` re-normalised to unit n (resampling shortens them)."""
    return np.asarray(schema.encode_normal(schema.decode_normal(stored)), np.float32)


_materials_from_maps = jax.jit(schema.materials_from_maps)


def materials_of(maps: Mapping[str, np.ndarray]) -> bsdf.Materials:
    """Stored-encoding maps ([..., H, W, C]) -> shader-ready Materials (one compiled kernel, not
    one per operation)."""
    return _materials_from_maps({k: np.asarray(maps[k], np.float32) for k in schema.MAP_NAMES})


def preview_relit(maps: Mapping[str, np.ndarray], mask: np.ndarray, lights=None) -> np.ndarray:
    """An sRGB [H, W, 3] render of the maps under `lights` (default: the Table 1 point light),
    shaded in tiles (`relight.render_frames`), so any size takes bounded memory."""
    lights = point_lights() if lights is None else lights
    framed = type(lights)(*(jnp.asarray(leaf)[None] for leaf in lights))
    return srgb_frames(render_frames(materials_of(maps), mask, framed)[0])


def linear_map(name: str, stored: np.ndarray) -> np.ndarray:
    """One map's stored encoding -> its float form for EXR (see `linear_maps`)."""
    stored = np.asarray(stored, np.float32)
    if name == "normal":
        unit = np.asarray(schema.encode_normal(schema.decode_normal(stored)))
        return np.where(stored.any(axis=-1, keepdims=True), unit, 0.0).astype(np.float32)
    if name == "diffuse":
        return np.asarray(bsdf.srgb_to_linear(stored), np.float32)
    return stored


def linear_maps(maps: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Stored encodings -> float maps for EXR: linear albedo instead of sRGB; the rest as stored.

    Normals stay (n+1)/2 (a linear encoding, the usual one for normal maps; EXR readers here clamp
    negative pixels, docs/conventions.md), re-normalised to unit length. A pixel whose stored normal
    is zero (outside the mask) stays zero.
    """
    return {name: linear_map(name, maps[name]) for name in schema.MAP_NAMES}


def binary_mask(mask: np.ndarray) -> np.ndarray:
    """[H, W, 1] {0, 1} float32: the pixels where `mask` > MASK_THRESHOLD."""
    return (np.asarray(mask) > MASK_THRESHOLD).astype(np.float32)


def masked_maps(maps: Mapping[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """The five maps zeroed outside the mask (the dataset's convention), float32."""
    inside = binary_mask(mask)
    return {name: (np.asarray(maps[name]) * inside).astype(np.float32) for name in schema.MAP_NAMES}


def _is_previous_prediction(folder: pathlib.Path) -> bool:
    """True when `folder` holds a `write_prediction` record of the expected format."""
    try:
        record = json.loads((folder / PREDICTION_FILE).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(record, dict) and record.get("format") == PREDICTION_FORMAT


def check_output_folder(out_dir, overwrite: bool = False) -> pathlib.Path:
    """Where a prediction may be written: a new or empty folder, or with `overwrite` an old one.

    Called by `write_prediction` before anything is written; call it yourself to refuse a folder
    before the (slow) prediction runs.

    Args:
        out_dir: the output folder.
        overwrite: allow replacing a folder that holds a previous prediction.

    Returns:
        `out_dir` as a Path.

    Raises:
        InputError: `out_dir` is a file; it is not empty and `overwrite` is False; or it is not
            empty and not a previous prediction (no `prediction.json`), whatever `overwrite` says.
    """
    out = pathlib.Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    if not out.is_dir() or not any(out.iterdir()):
        return out
    if not _is_previous_prediction(out):
        raise InputError(
            f"--out {out}: folder is not empty and holds no previous prediction "
            f"({PREDICTION_FILE}); refusing to replace it even with --overwrite"
        )
    if not overwrite:
        raise InputError(
            f"--out {out}: folder holds a previous prediction; pass --overwrite to replace it"
        )
    return out


def _swap_in(staging: pathlib.Path, out: pathlib.Path) -> None:
    """Put the finished `staging` folder at `out`, replacing (and deleting) whatever was there.

    An empty or missing `out` is replaced by one rename. A previous result is first renamed aside,
    so a crash between the two renames leaves it whole under `.NAME.old-*` in the same parent.
    """
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        os.replace(staging, out)
        return
    old = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
    os.replace(out, old / out.name)
    try:
        os.replace(staging, out)
    except OSError:
        os.replace(old / out.name, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _write_light_files(out: pathlib.Path, mask: np.ndarray, light_fit: LightFit) -> list:
    """light.json, light.exr, rerender.png and, with refinement, refined/ and its re-render."""
    from hafmat_jax import lighting

    estimate, refinement, refined = light_fit
    light_json, light_exr, rerender = (out / name for name in LIGHT_FILES)
    light_json.write_text(json.dumps(lighting.light_to_json(estimate), indent=1) + "\n")
    io.write_exr(light_exr, lighting.light_to_envmap(estimate))
    io.write_png(rerender, np.asarray(estimate.render))
    written = [light_json, light_exr, rerender]
    if refinement is not None:
        assert refined is not None  # fit_light returns both or neither
        refined_dir = out / REFINED_DIR
        refined_dir.mkdir()
        for name, array in masked_maps(refined, mask).items():
            io.write_png(refined_dir / f"{name}.png", array)
            written.append(refined_dir / f"{name}.png")
        io.write_png(refined_dir / f"{schema.MASK}.png", binary_mask(mask))
        io.write_png(out / REFINED_RERENDER, np.asarray(refinement.render_after))
        written += [refined_dir / f"{schema.MASK}.png", out / REFINED_RERENDER]
    return written


def _light_preview(light_fit: LightFit, height: int, width: int) -> np.ndarray:
    """The fitted light as an sRGB equirect image scaled so its brightest pixel is white,
    letterboxed to [height, width, 3]."""
    from hafmat_jax import lighting

    env = np.asarray(lighting.light_to_envmap(light_fit.estimate))
    srgb = np.asarray(bsdf.linear_to_srgb(env / max(float(env.max()), 1e-12)))
    return figures.letterbox(srgb, height, width)


def sheet_cells(image, mask, maps, relit, light_fit=None, extra_rows=None) -> tuple[list, list]:
    """(cells, labels) of a prediction's sheet: photo, [re-render, fitted light,] mask, the five
    maps (roughness, specular, sss in viridis with a stated colour bar) and the point-lit preview
    (at `figures.POINT_LIGHT_EXPOSURE`, as its label says), then `extra_rows`."""
    relit_tile, relit_label = figures.relit_cell("point", relit)
    cells = [image, mask, *figures.map_cells(maps, mask), relit_tile]
    labels = ["input", "mask", *figures.MAP_LABELS.values(), relit_label]
    if light_fit is not None:
        preview = _light_preview(light_fit, *np.shape(image)[:2])
        cells[1:1] = [np.asarray(light_fit.estimate.render), preview]
        labels[1:1] = ["rerender", "light (max=1)"]
        if light_fit.refinement is not None:
            cells.insert(2, np.asarray(light_fit.refinement.render_after))
            labels.insert(2, "rerender refined")
    for label, tile in (extra_rows or {}).items():
        cells.append(tile)
        labels.append(label)
    return cells, labels


def sheet_notes(labels) -> list[str]:
    """The lines under a prediction's sheet that say what its less obvious labels mean."""
    notes = {
        "rerender": "rerender: the maps under the light fitted to the photo",
        "light (max=1)": "light (max=1): the fitted light as an equirect map, peak white",
        "rerender refined": "rerender refined: the same after test-time refinement (refined/)",
    }
    relit_label = figures.relit_cell("point", np.zeros((1, 1, 3)))[1]
    notes[relit_label] = (
        f"{relit_label}: the maps under the Table 1 point light, shown at "
        f"{figures.POINT_LIGHT_EXPOSURE:g}x its exposure ({schema.relit_name('point')}.png: 1x)"
    )
    return [notes[label] for label in labels if label in notes]


def prediction_sheet(image, mask, maps, relit, light_fit=None, extra_rows=None) -> np.ndarray:
    """The sheet of one prediction: `sheet_cells` shown at `figures.display_size` (at most
    `figures.MAX_CELL_SIDE`, at least `figures.MIN_CELL_SIDE` on the longer side), with
    `sheet_notes` below. [H', W', 3] float32."""
    size = figures.display_size(*np.shape(mask)[:2])
    shrink = lambda array: figures.fit_cell(array, size)  # noqa: E731
    small_maps = {name: shrink(maps[name]) for name in schema.MAP_NAMES}
    small_mask = (shrink(mask) > MASK_THRESHOLD).astype(np.float32)
    cells, labels = sheet_cells(
        shrink(image), small_mask, small_maps, shrink(relit), light_fit, extra_rows
    )
    sheet = figures.contact_sheet([cells], labels, cell_size=size)
    return figures.footnoted(sheet, sheet_notes(labels))


GUIDANCE_LABELS = {"pnor": "p-nor (guidance)", "densepose": "densepose (guidance)"}
"""Sheet labels of the guidance maps written beside a prediction."""


def _write_guidance(out, guidance_maps, size) -> tuple[list, dict]:
    """Guidance maps as `out/guidance/NAME.png` (as a dataset view keeps them, at their own
    size), and their sheet tiles at the maps' `size`."""
    written, tiles = [], {}
    for name, array in guidance_maps.items():
        path = out / guidance.path_in_view(name)
        path.parent.mkdir(exist_ok=True)
        io.write_png(path, np.asarray(array, np.float32))
        written.append(path)
        tiles[GUIDANCE_LABELS.get(name, name)] = resample(array, size, order=0)
    return written, tiles


def _write_files(
    out, image, mask, maps, extra_rows, light_fit, record, guidance_maps
) -> list[pathlib.Path]:
    """Every file of one prediction, written into the (new, empty) folder `out`; `record` is
    added to prediction.json."""
    inside = binary_mask(mask)
    io.write_png(out / f"{schema.IMAGE}.png", image)  # the photo, for the viewer and the sheet
    written = [out / f"{schema.IMAGE}.png"]
    guidance_files, guidance_tiles = _write_guidance(out, guidance_maps or {}, inside.shape[:2])
    written += guidance_files
    extra_rows = {**guidance_tiles, **(extra_rows or {})}
    for name in schema.MAP_NAMES:  # one map at a time: large maps are hundreds of MB each
        masked = (np.asarray(maps[name]) * inside).astype(np.float32)
        io.write_png(out / f"{name}.png", masked)
        io.write_exr(out / f"{name}.exr", linear_map(name, masked))
        written += [out / f"{name}.png", out / f"{name}.exr"]
        del masked
    io.write_png(out / f"{schema.MASK}.png", inside)
    written.append(out / f"{schema.MASK}.png")
    relit = preview_relit(maps, inside)
    relit_path = out / f"{schema.relit_name('point')}.png"
    io.write_png(relit_path, relit)
    written.append(relit_path)
    shown = {name: np.asarray(maps[name]) * inside for name in schema.MAP_NAMES}
    sheet = prediction_sheet(image, inside, shown, relit, light_fit, extra_rows)
    del shown
    io.write_png(out / SHEET, sheet)
    written.append(out / SHEET)
    if light_fit is not None:
        written += _write_light_files(out, inside, light_fit)
    record = {
        "format": PREDICTION_FORMAT,
        **record,
        "files": sorted(str(path.relative_to(out)) for path in written),
    }
    (out / PREDICTION_FILE).write_text(json.dumps(record, indent=1) + "\n")
    return [*written, out / PREDICTION_FILE]


def write_prediction(
    out_dir,
    image: np.ndarray,
    mask: np.ndarray,
    maps: Mapping[str, np.ndarray],
    extra_rows: Mapping[str, np.ndarray] | None = None,
    *,
    light_fit: LightFit | None = None,
    overwrite: bool = False,
    layout: Layout | None = None,
    guidance_maps: Mapping[str, np.ndarray] | None = None,
    record: Mapping | None = None,
) -> list[pathlib.Path]:
    """Write one prediction as a folder holding nothing else, swapped in when complete.

    Files: the five maps as PNG (stored encodings) and EXR (float, linear albedo), all zero outside
    the mask; `image.png` (the photo at the maps' size); `mask.png` ({0, 1}); with
    `guidance_maps`, `guidance/NAME.png` (as a dataset view holds them, so `hafmat predict
    --guidance OUT` reads them back); `relit_point.png`; `sheet.png` (`prediction_sheet`: photo,
    [re-render, fitted light,] mask, maps with colour bars, point-lit preview, at most
    `figures.MAX_CELL_SIDE` a cell); `prediction.json` (the list of files and the sizes); and with
    `light_fit` (from `fit_light`) `light.json`, `light.exr`, `rerender.png` and, after
    refinement, `refined/` (maps and mask) and `rerender_refined.png`. Everything is written into
    a temporary sibling folder first, so `out_dir` holds either the old result or the whole new
    one, never a mixture.

    Args:
        out_dir: the output folder: new, empty, or (with `overwrite`) a previous prediction.
        image: [H, W, 3] sRGB photo (resampled to the maps' size when it has another, `at_size`).
        mask: [H, W, 1] foreground mask (thresholded at 0.5; resampled as the photo).
        maps: the five maps [h, w, C] in stored encodings: their size is the folder's.
        extra_rows: more labelled tiles for the sheet.
        light_fit: the photo's fitted light (and refinement) to write beside the maps.
        overwrite: replace a previous prediction in `out_dir`.
        layout: the photo's `plan_layout`; prediction.json then records the photo's, the
            model's and the maps' sizes ("sizes", H x W) and `size_note` ("size_note").
        guidance_maps: {component: [h, w, C]} guidance the model was given, written beside the
            maps and shown on the sheet.
        record: more JSON-serialisable entries for prediction.json (e.g. what made the mask).

    Returns:
        The paths written (at their final place).

    Raises:
        InputError: as `check_output_folder`; nothing is written then.
    """
    out = check_output_folder(out_dir, overwrite)
    size = tuple(np.shape(maps["normal"])[:2])
    if tuple(np.shape(image)[:2]) != size or tuple(np.shape(mask)[:2]) != size:
        image, mask = at_size(image, mask, size)
    extra_record = dict(record or {})
    record = {"sizes": {"maps": list(size)}}
    if layout is not None:
        record = {
            "sizes": {
                "photo": [layout.height, layout.width],
                "model": list(model_size(layout)),
                "maps": list(size),
            },
            "size_note": size_note(layout, size),
        }
    record.update(extra_record)
    out.parent.mkdir(parents=True, exist_ok=True)
    # mkdir (not mkdtemp, which makes it private) so the folder gets the usual permissions.
    staging = out.parent / f".{out.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    staging.mkdir()
    # A signal that ends the process removes the half-written folder; none lands mid-swap.
    with interrupts.cleanup(lambda: shutil.rmtree(staging, ignore_errors=True)):
        try:
            written = _write_files(
                staging, image, mask, maps, extra_rows, light_fit, record, guidance_maps
            )
            with interrupts.critical():
                _swap_in(staging, out)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    return [out / path.relative_to(staging) for path in written]


def read_material_maps(folder) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The five maps (stored-encoding PNGs, as `predict` or a dataset writes them) and the mask.

    The mask is `mask.png` when present (thresholded at 0.5), else the pixels whose stored normal is
    not zero (the dataset's convention stores zero outside the body; a folder of maps without
    zeros is all foreground). The maps are returned zeroed outside the mask.

    Returns:
        ({name: [H, W, C] float32}, mask [H, W, 1] in {0, 1}).

    Raises:
        InputError: a missing or unreadable map, wrong channels or sizes that differ.
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder of material maps")
    maps = {}
    for name, channels in schema.MAP_CHANNELS.items():
        path = folder / f"{name}.png"
        if not path.is_file():
            raise InputError(f"{folder}: missing {name}.png")
        array = io.read_image(path)
        if array.shape[-1] != channels:
            raise InputError(f"{path}: {name} needs {channels} channels, got {array.shape[-1]}")
        maps[name] = array
    size = maps["normal"].shape[:2]
    for name, array in maps.items():
        if array.shape[:2] != size:
            raise InputError(
                f"{folder / (name + '.png')}: size {array.shape[:2]} differs from normal.png"
            )
    mask_path = folder / f"{schema.MASK}.png"
    if mask_path.is_file():
        mask = io.read_mask(mask_path, threshold=MASK_THRESHOLD)
        if mask.shape[:2] != size:
            raise InputError(
                f"{mask_path}: mask size {mask.shape[:2]} differs from the maps {size}"
            )
    else:
        mask = maps["normal"].any(axis=-1, keepdims=True).astype(np.float32)
        if not mask.any():
            raise InputError(f"{folder / 'normal.png'}: is zero everywhere (no foreground)")
    return masked_maps(maps, mask), mask


def _downsample_for_fit(array: np.ndarray, size: tuple[int, int], order: int = 1) -> np.ndarray:
    from skimage.transform import resize  # here: 0.3 s of imports `hafmat relight` skips

    return resize(array, size, order=order, anti_aliasing=order > 0, preserve_range=True).astype(
        np.float32
    )


def fit_light(
    maps: Mapping[str, np.ndarray],
    image: np.ndarray,
    mask: np.ndarray,
    *,
    fit_size: int = 128,
    model: str = "sh9",
    refine_steps: int = 0,
    light_steps: int | None = None,
):
    """Fit the photo's light to predicted maps on a copy shrunk to `fit_size`; optionally refine.

    The light is low-frequency and refinement renders the image ~20 times per step, so both run
    on the shrunk copy; the refinement's corrections are smooth fields over normalised image
    coordinates and are applied to the maps at their own size.

    Args:
      maps: the five maps [H, W, C] in stored encodings.
      image: [H, W, 3] sRGB photo.
      mask: [H, W, 1].
      fit_size: the longer side of the copy the fits run on.
      model: "sh9" or "dirs" (hafmat_jax.lighting).
      refine_steps: solver steps of test-time refinement (0: none).
      light_steps: the light fit's step limit (`hafmat predict --light-steps`; default
        `lighting.DEFAULT_MAX_STEPS`).

    Returns:
      LightFit(estimate, refinement or None, refined maps [H, W, C] in stored encodings or None).
    """
    from hafmat_jax import lighting, refine

    scale = fit_size / max(image.shape[:2])
    size = (max(8, round(image.shape[0] * scale)), max(8, round(image.shape[1] * scale)))
    small_maps = {name: _downsample_for_fit(maps[name], size) for name in schema.MAP_NAMES}
    small_image = _downsample_for_fit(image, size)
    small_mask = (_downsample_for_fit(mask, size, order=0) > 0.5).astype(np.float32)
    max_steps = lighting.DEFAULT_MAX_STEPS if light_steps is None else light_steps
    estimate = lighting.estimate(
        materials_of(small_maps), small_image, small_mask, model=model, max_steps=max_steps
    )
    if not refine_steps:
        return LightFit(estimate, None, None)
    refinement = refine.refine(small_maps, small_image, small_mask, estimate, steps=refine_steps)
    return LightFit(estimate, refinement, refined_maps(maps, refinement))


def refined_maps(maps: Mapping[str, np.ndarray], refinement) -> dict[str, np.ndarray]:
    """The maps (stored encodings, any size) with a refinement's corrections applied: smooth
    fields over normalised image coordinates, so they apply at any size (`fit_light` fits them on
    a shrunk copy)."""
    from hafmat_jax import refine

    full = refine.apply_corrections(materials_of(maps), refinement.corrections)
    # The corrections leave the normal alone: keep the stored one rather than re-encode it.
    refined = {
        name: np.asarray(value) for name, value in schema.encoded_from_materials(full).items()
    }
    refined["normal"] = np.asarray(maps["normal"])
    return refined


def light_report(light_fit: LightFit) -> dict:
    """What the command line says about a light fit.

    Returns:
      {"psnr": self-consistency PSNR (dB), "psnr_refined": after refinement (or None),
       "psnr_before_refinement" (with refinement), "success": bool, "message": str}.
    """
    estimate, refinement, _ = light_fit
    report = {
        "psnr": float(estimate.psnr),
        "psnr_refined": None,
        "success": bool(estimate.success),
        "message": estimate.message,
    }
    if refinement is not None:
        report["psnr_refined"] = float(refinement.psnr_after)
        report["psnr_before_refinement"] = float(refinement.psnr_before)
    return report
