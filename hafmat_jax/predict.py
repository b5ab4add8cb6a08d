"""Inference on real photos: fit a photo of any size to the model, predict, map back, write.

A photo is resized so its longer side is the model resolution, padded (centred, mask 0) to
multiples of 128, run through the network, and the five maps are cropped and resized back to the
photo's own size.
"""

from __future__ import annotations

import functools
import pathlib
import warnings
from collections.abc import Mapping
from typing import NamedTuple

import jax
import numpy as np
from skimage.transform import resize

import bsdf
from hafmat_jax import config as config_lib
from hafmat_jax import figures, guidance, io, model
from hafmat_jax.errors import InputError
from hafmat_jax.relight import render_srgb

MAP_NAMES = ("normal", "diffuse", "roughness", "specular", "sss")
MAP_CHANNELS = {"normal": 3, "diffuse": 3, "roughness": 1, "specular": 1, "sss": 1}
MULTIPLE = 128
MIN_SIZE = 16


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
        height, width, scaled_h, scaled_w,
        (canvas_h - scaled_h) // 2, (canvas_w - scaled_w) // 2, canvas_h, canvas_w,
    )  # fmt: skip


def to_canvas(image: np.ndarray, layout: Layout, order: int = 1) -> np.ndarray:
    """[H, W, C] at the photo's size -> [canvas_h, canvas_w, C], zero padded."""
    scaled = resize(
        image, (layout.scaled_height, layout.scaled_width), order=order,
        anti_aliasing=order > 0, preserve_range=True,
    )  # fmt: skip
    canvas = np.zeros((layout.canvas_height, layout.canvas_width, image.shape[-1]), np.float32)
    canvas[layout.top : layout.top + layout.scaled_height,
           layout.left : layout.left + layout.scaled_width] = scaled  # fmt: skip
    return canvas


def from_canvas(canvas: np.ndarray, layout: Layout, order: int = 1) -> np.ndarray:
    """[canvas_h, canvas_w, C] -> [H, W, C] at the photo's size."""
    crop = canvas[layout.top : layout.top + layout.scaled_height,
                  layout.left : layout.left + layout.scaled_width]  # fmt: skip
    return resize(
        crop, (layout.height, layout.width), order=order, anti_aliasing=False, preserve_range=True
    ).astype(np.float32)


def photo_and_mask(image_path, mask_path=None, warn=None) -> tuple[np.ndarray, np.ndarray]:
    """Read a photo (PNG/JPEG) and its mask: `mask_path`, else the alpha channel, else all ones.

    `warn(message)` is told when the whole frame is used (default: `warnings.warn`).

    Returns:
      (image [H, W, 3] sRGB in [0, 1], mask [H, W, 1] in {0, 1}).
    """
    raw = io.read_image(image_path)
    if raw.shape[-1] not in (1, 3, 4):
        raise InputError(
            f"{image_path}: expected a grey, RGB or RGBA image, got {raw.shape[-1]} channels"
        )
    if min(raw.shape[:2]) < MIN_SIZE:
        raise InputError(
            f"{image_path}: image is {raw.shape[0]}x{raw.shape[1]}; "
            f"at least {MIN_SIZE}x{MIN_SIZE} is needed"
        )
    image = np.repeat(raw, 3, axis=-1) if raw.shape[-1] == 1 else raw[..., :3]
    if mask_path is not None:
        mask = io.read_mask(mask_path)
        if mask.shape[:2] != image.shape[:2]:
            raise InputError(
                f"{mask_path}: mask is {mask.shape[0]}x{mask.shape[1]} but the image is "
                f"{image.shape[0]}x{image.shape[1]}"
            )
    elif raw.shape[-1] == 4:
        mask = (raw[..., 3:4] > 0.5).astype(np.float32)
    else:
        message = f"{image_path}: no --mask and no alpha channel; the whole frame is the person"
        (warn or functools.partial(warnings.warn, stacklevel=2))(message)
        mask = np.ones((*image.shape[:2], 1), np.float32)
    if mask.sum() == 0:
        raise InputError(f"{mask_path or image_path}: the mask is empty")
    return image.astype(np.float32), mask.astype(np.float32)


def find_guidance_file(folder: pathlib.Path, name: str) -> pathlib.Path | None:
    """NAME.png / NAME.exr in `folder` or in `folder/guidance` (a dataset view), else None."""
    for candidate in (folder / name, folder / "guidance" / name):
        for suffix in (".png", ".exr"):
            if candidate.with_suffix(suffix).is_file():
                return candidate.with_suffix(suffix)
    return None


def ablations_without(cfg: config_lib.ModelConfig, available: set[str]) -> list[str]:
    """The Table 2 ablations of `cfg` whose guidance needs only `available` components."""
    names = []
    for name in config_lib.ABLATIONS:
        needed = set(guidance.components_for(config_lib.ablation(cfg, name))) - {"image"}
        if needed <= available:
            names.append(name)
    return names


def load_guidance(
    folder, cfg: config_lib.ModelConfig, size: tuple[int, int]
) -> dict[str, np.ndarray]:
    """The guidance maps `cfg` needs (other than the photo) from `folder`, at the photo's size.

    Raises:
      InputError: components are missing; the message names them and the ablations without them.
    """
    needed = [name for name in guidance.components_for(cfg) if name != "image"]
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
        where = f"--guidance {folder}" if folder is not None else "no --guidance folder"
        raise InputError(
            f"{where}: the checkpoint needs guidance {', '.join(missing)}; "
            f"configs that do without them: {', '.join(options)}"
        )
    maps = {}
    for name, path in found.items():
        array = io.read_image(path)
        want = guidance.COMPONENTS[name]
        if array.shape[-1] != want:
            raise InputError(
                f"{path}: guidance {name} needs {want} channels, got {array.shape[-1]}"
            )
        if array.shape[:2] != size:
            raise InputError(
                f"{path}: guidance is {array.shape[0]}x{array.shape[1]}, "
                f"the image {size[0]}x{size[1]}"
            )
        maps[name] = array
    return maps


@functools.partial(jax.jit, static_argnames=("cfg",))
def _apply(params, inputs, cfg):
    out = model.apply(params, inputs, cfg)
    return out.maps


def predict_photo(
    params,
    cfg: config_lib.ModelConfig,
    image: np.ndarray,
    mask: np.ndarray,
    guidance_maps: Mapping[str, np.ndarray] | None = None,
    resolution: int | None = None,
) -> dict[str, np.ndarray]:
    """The five maps (stored encodings) of one photo, at the photo's size.

    Args:
      params: the network's params.
      cfg: its ModelConfig.
      image: [H, W, 3] sRGB photo in [0, 1].
      mask: [H, W, 1] foreground mask.
      guidance_maps: {component: [H, W, C]} for the components `cfg` needs besides the photo.
      resolution: the longer side inside the model (a multiple of 128; default cfg.resolution).

    Returns:
      {"normal": [H, W, 3], "diffuse": [H, W, 3], "roughness": [H, W, 1], ...} in [0, 1].
    """
    layout = plan_layout(image.shape[0], image.shape[1], resolution or cfg.resolution)
    inputs = {
        "image": to_canvas(image, layout)[None],
        "mask": to_canvas(mask, layout, order=0)[None],
    }
    for name, array in (guidance_maps or {}).items():
        inputs[name] = to_canvas(array, layout, order=0 if name == "densepose" else 1)[None]
    maps = jax.device_get(_apply(params, inputs, cfg))
    result = {name: from_canvas(np.asarray(maps[name][0]), layout) for name in MAP_NAMES}
    normal = result["normal"] * 2.0 - 1.0  # resampling shortens normals: re-normalise
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-6)
    result["normal"] = (normal + 1.0) / 2.0
    return {name: np.clip(result[name], 0.0, 1.0) for name in MAP_NAMES}


def materials_of(maps: Mapping[str, np.ndarray]) -> bsdf.Materials:
    """Stored-encoding maps ([..., H, W, C]) -> shader-ready Materials."""
    return bsdf.materials_from_encoded(*(np.asarray(maps[name], np.float32) for name in MAP_NAMES))


def preview_relit(maps: Mapping[str, np.ndarray], mask: np.ndarray, lights=None) -> np.ndarray:
    """An sRGB [H, W, 3] render of the maps under `lights` (default: the Table 1 point light)."""
    lights = bsdf.eval_point_light() if lights is None else lights
    batch = {name: np.asarray(maps[name])[None] for name in MAP_NAMES}
    return np.asarray(render_srgb(materials_of(batch), np.asarray(mask)[None], lights))[0]


def linear_maps(maps: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Stored encodings -> float maps for EXR: linear albedo instead of sRGB; the rest as stored.

    Normals stay (n+1)/2 (a linear encoding, the usual one for normal maps; EXR readers here clamp
    negative pixels, DESIGN §3), re-normalised to unit length.
    """
    materials = materials_of(maps)
    return {
        "normal": (np.asarray(materials.normal) + 1.0) / 2.0,
        "diffuse": np.asarray(materials.diffuse),
        "roughness": np.asarray(maps["roughness"]), "specular": np.asarray(maps["specular"]),
        "sss": np.asarray(maps["sss"]),
    }  # fmt: skip


def write_prediction(
    out_dir,
    image: np.ndarray,
    mask: np.ndarray,
    maps: Mapping[str, np.ndarray],
    extra_rows: Mapping[str, np.ndarray] | None = None,
) -> list[pathlib.Path]:
    """Write the maps as PNG (stored encodings) and EXR (float, linear albedo), mask and sheet.

    Returns:
      The paths written.
    """
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name in MAP_NAMES:
        io.write_png(out / f"{name}.png", maps[name])
        written.append(out / f"{name}.png")
    for name, array in linear_maps(maps).items():
        io.write_exr(out / f"{name}.exr", array)
        written.append(out / f"{name}.exr")
    io.write_png(out / "mask.png", mask)
    written.append(out / "mask.png")
    relit = preview_relit(maps, mask)
    io.write_png(out / "relit_point.png", relit)
    written.append(out / "relit_point.png")
    tiles = [image, maps["normal"] * mask, maps["diffuse"] * mask, maps["roughness"] * mask,
             maps["specular"] * mask, maps["sss"] * mask, relit]  # fmt: skip
    labels = ["input", "N", "D", "R", "S", "SSS", "relit"]
    for label, tile in (extra_rows or {}).items():
        tiles.append(tile)
        labels.append(label)
    sheet = figures.contact_sheet([tiles], labels)
    io.write_png(out / "sheet.png", sheet)
    written.append(out / "sheet.png")
    return written


def read_material_maps(folder) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The five maps (stored-encoding PNG/EXR, as `predict` or a dataset writes them) and the mask.

    The mask is `mask.png` when present, else everything.
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder of material maps")
    maps = {}
    for name in MAP_NAMES:
        path = folder / f"{name}.png"
        if not path.is_file():
            raise InputError(f"{folder}: missing {name}.png")
        array = io.read_image(path)
        if array.shape[-1] != MAP_CHANNELS[name]:
            raise InputError(
                f"{path}: {name} needs {MAP_CHANNELS[name]} channels, got {array.shape[-1]}"
            )
        maps[name] = array
    size = maps["normal"].shape[:2]
    for name, array in maps.items():
        if array.shape[:2] != size:
            raise InputError(
                f"{folder / (name + '.png')}: size {array.shape[:2]} differs from normal.png"
            )
    mask_path = folder / "mask.png"
    mask = io.read_mask(mask_path) if mask_path.is_file() else np.ones((*size, 1), np.float32)
    if mask.shape[:2] != size:
        raise InputError(f"{mask_path}: mask size {mask.shape[:2]} differs from the maps {size}")
    return maps, mask


def _downsample_for_fit(array: np.ndarray, size: tuple[int, int], order: int = 1) -> np.ndarray:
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

    Returns:
      (estimate, refinement or None, refined maps [H, W, C] in stored encodings or None).
    """
    from hafmat_jax import lighting

    scale = fit_size / max(image.shape[:2])
    size = (max(8, round(image.shape[0] * scale)), max(8, round(image.shape[1] * scale)))
    small_maps = {name: _downsample_for_fit(maps[name], size) for name in MAP_NAMES}
    small_image = _downsample_for_fit(image, size)
    small_mask = (_downsample_for_fit(mask, size, order=0) > 0.5).astype(np.float32)
    estimate = lighting.estimate(materials_of(small_maps), small_image, small_mask, model=model)
    if not refine_steps:
        return estimate, None, None
    refinement = lighting.refine(small_maps, small_image, small_mask, estimate, steps=refine_steps)
    full = lighting.apply_corrections(materials_of(maps), refinement.corrections)
    refined = {
        "normal": np.asarray(maps["normal"]),
        "diffuse": np.asarray(bsdf.linear_to_srgb(full.diffuse)),
        "roughness": np.asarray(full.roughness),
        "specular": np.asarray(full.specular),
        "sss": np.asarray(full.sss),
    }
    return estimate, refinement, refined


def estimate_light_and_refine(
    out_dir,
    image: np.ndarray,
    mask: np.ndarray,
    maps: Mapping[str, np.ndarray],
    *,
    refine_steps: int = 0,
    fit_size: int = 128,
    model: str = "sh9",
) -> dict:
    """`fit_light`, writing `light.json`, `light.exr` (an equirect map usable by `hafmat relight
    --envmap`), `rerender.png`, and with refinement `refined/` and `rerender_refined.png`.

    Returns:
      {"psnr": self-consistency PSNR (dB), "psnr_refined": after refinement (or None),
       "psnr_before_refinement", "success": bool, "message": str}.
    """
    import json

    from hafmat_jax import lighting

    out = pathlib.Path(out_dir)
    estimate, refinement, refined = fit_light(
        maps, image, mask, fit_size=fit_size, model=model, refine_steps=refine_steps
    )
    (out / "light.json").write_text(json.dumps(lighting.light_to_json(estimate), indent=1) + "\n")
    io.write_exr(out / "light.exr", lighting.light_to_envmap(estimate))
    io.write_png(out / "rerender.png", np.asarray(estimate.render))
    report = {
        "psnr": float(estimate.psnr), "psnr_refined": None,
        "success": bool(estimate.success), "message": estimate.message,
    }  # fmt: skip
    if refinement is not None:
        report["psnr_refined"] = float(refinement.psnr_after)
        report["psnr_before_refinement"] = float(refinement.psnr_before)
        (out / "refined").mkdir(exist_ok=True)
        for name in MAP_NAMES:
            io.write_png(out / "refined" / f"{name}.png", refined[name])
        io.write_png(out / "refined" / "mask.png", mask)
        io.write_png(out / "rerender_refined.png", np.asarray(refinement.render_after))
    return report
