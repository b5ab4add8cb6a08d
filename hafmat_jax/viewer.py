"""The interactive relighting viewer: one self-contained HTML page for a folder of material maps.

`write_viewer` reads the five maps as `predict` (or a dataset view, docs/data.md#dataset-layout)
stores them and writes a page that renders them in a WebGL2 fragment shader with the same BSDF as
`bsdf.render` (docs/conventions.md#the-bsdf, `hafmat_bsdf`), under a point light the user drags or
under the relighting environments as the same importance-sampled directional lights
`bsdf.envmap_lights` gives (computed here, embedded in the page). The page needs no network: the
maps are embedded as zlib-compressed arrays of their stored values (8-bit, 16-bit or float32,
whichever holds them exactly), the photo and the environment previews as PNG data URIs, the script
and shader inline (`viewer.html`, beside this module). docs/viewer.md describes the page and its
query contract.
"""

from __future__ import annotations

import base64
import importlib.resources
import json
import pathlib
import zlib
from collections.abc import Mapping
from typing import NamedTuple

import imageio.v3
import numpy as np
from skimage.transform import resize

import bsdf
from hafmat_jax import io, relight
from hafmat_jax.errors import InputError
from hafmat_jax.predict import read_material_maps, resample, unit_normals
from hafmat_jax.schema import DATASET_FORMAT, ENVMAP_NAMES, IMAGE, MAP_NAMES, META_FILE
from hafmat_jax.weights import atomic_write

TEMPLATE = "viewer.html"
DATA_TOKEN = "/*VIEWER_DATA*/"
PREVIEW_HEIGHT = 64  # environment previews in the panel: [64, 128] sRGB
MAX_PAGE_SIDE = 1024
"""The longest side of the maps `write_viewer` embeds: larger maps are shrunk to it (bilinear,
kept at 8 bits), so a 4000 x 3000 folder's page is a few MB, not 40."""


def page_size(height: int, width: int) -> tuple[int, int]:
    """The size `write_viewer` embeds maps of `height` x `width` at (aspect kept)."""
    longer = max(height, width)
    if longer <= MAX_PAGE_SIDE:
        return height, width
    factor = MAX_PAGE_SIDE / longer
    return max(1, round(height * factor)), max(1, round(width * factor))


def _shrunk(maps: Mapping[str, np.ndarray], mask: np.ndarray, size: tuple[int, int]):
    """The maps (bilinear, re-quantised to 8 bits as their PNGs are; normals re-normalised) and
    the mask (nearest) at `size`."""
    eight_bit = lambda array: np.round(np.clip(array, 0.0, 1.0) * 255) / np.float32(255)  # noqa: E731
    small = {name: resample(array, size) for name, array in maps.items()}
    small["normal"] = unit_normals(small["normal"])
    small_mask = resample(mask, size, order=0)
    small = {name: eight_bit(array) * small_mask for name, array in small.items()}
    return {name: array.astype(np.float32) for name, array in small.items()}, small_mask


class Environment(NamedTuple):
    """One relighting environment as the page gets it.

    Attributes:
        lights: DirectionalLights with [K, 3] leaves at yaw 0 (exposure applied); the page turns
            the directions by its yaw exactly as `bsdf.envmap.rotate_yaw` does.
        yaw_deg: the yaw the page starts at (the dataset's setting for this environment).
        preview: [h, 2h, 3] sRGB picture of the map (exposure applied) for the panel.
    """

    lights: bsdf.DirectionalLights
    yaw_deg: float
    preview: np.ndarray


def dataset_root(folder) -> pathlib.Path | None:
    """The dataset folder above a view folder (ROOT/SPLIT/SUBJECT/VIEW), or None.

    A folder counts when it holds a `meta.json` whose "format" is the dataset format.
    """
    folder = pathlib.Path(folder).resolve()
    for candidate in [folder, *folder.parents][:4]:
        meta_path = candidate / META_FILE
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(meta, dict) and meta.get("format") == DATASET_FORMAT:
                return candidate
    return None


def _preview(env: np.ndarray, exposure: float) -> np.ndarray:
    """A small sRGB picture of an equirect map, area-averaged to about PREVIEW_HEIGHT rows."""
    height = env.shape[0]
    factor = max(1, height // PREVIEW_HEIGHT)
    rows, columns = height // factor, env.shape[1] // factor
    small = env[: rows * factor, : columns * factor].reshape(rows, factor, columns, factor, 3)
    return np.asarray(bsdf.linear_to_srgb(small.mean(axis=(1, 3)) * exposure), np.float32)


def load_environments(root, meta: Mapping | None = None, *, samples: int | None = None):
    """The relighting environments a dataset's meta.json names (docs/data.md#dataset-layout), as the
    page gets them.

    The lights are those `relight.environment_lights` gives for each entry (its file, exposure,
    sample count and seed) at yaw 0; the entry's yaw is where the page starts.

    Args:
        root: the folder the entries' files are relative to (a dataset root).
        meta: the parsed meta.json; read from `root/meta.json` when None.
        samples: the number of lights K per environment; None keeps each entry's count.

    Returns:
        {name: Environment} for the names of ENVMAP_NAMES the meta has, in that order.

    Raises:
        InputError: meta.json missing or malformed, an envmap file unreadable.
    """
    root = pathlib.Path(root)
    if meta is None:
        meta_path = root / META_FILE
        try:
            meta = json.loads(meta_path.read_text())
        except OSError as error:
            raise InputError(f"{meta_path}: cannot read ({error.strerror})") from None
        except ValueError as error:
            raise InputError(f"{meta_path}: not JSON ({error})") from None
    entries = meta.get("envmaps", {}) if isinstance(meta, Mapping) else None
    if not isinstance(entries, Mapping):
        raise InputError(f"{root / META_FILE}: 'envmaps' must be an object")
    environments = {}
    for name in ENVMAP_NAMES:
        if name not in entries:
            continue
        entry = entries[name]
        try:
            file = root / entry["file"]
            exposure = float(entry.get("exposure", 1.0))
            count = int(samples or entry.get("samples", relight.DEFAULT_ENV_SAMPLES))
            seed = int(entry.get("seed", 0))
            yaw_deg = float(entry.get("yaw_deg", 0.0))
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"{root / META_FILE}: envmaps.{name} is malformed ({error})") from None
        env = io.read_exr(file)[..., :3]
        if env.shape[1] != 2 * env.shape[0]:
            raise InputError(
                f"{file}: an equirect map is H x 2H, got {env.shape[0]}x{env.shape[1]}"
            )
        lights = relight.environment_lights(
            env, samples=count, seed=seed, yaw_deg=0.0, exposure=exposure
        )
        lights = bsdf.DirectionalLights(*(np.asarray(leaf, np.float32) for leaf in lights))
        environments[name] = Environment(lights, yaw_deg, _preview(env, exposure))
    return environments


def pack_array(array: np.ndarray) -> dict:
    """An array of values in [0, 1] as the page unpacks it, losslessly and compactly.

    Values that are exactly `k/255` (8-bit files) travel as uint8, exactly `k/65535` as uint16,
    anything else as float32; the page divides back in float32, so it gets the very float32
    values `hafmat_jax.io.read_image` gave.

    Returns:
        {"dtype", "shape", "data": base64 of the zlib-compressed little-endian bytes}.
    """
    array = np.ascontiguousarray(array, np.float32)
    stored = array
    for dtype, scale in ((np.uint8, 255), (np.uint16, 65535)):
        quantised = np.rint(np.clip(array, 0.0, 1.0) * scale)
        if np.array_equal(quantised.astype(np.float32) / np.float32(scale), array):
            stored = quantised.astype(np.dtype(dtype).newbyteorder("<"))
            break
    else:
        stored = array.astype("<f4")
    return {
        "dtype": stored.dtype.name,
        "shape": list(array.shape),
        "data": base64.b64encode(zlib.compress(stored.tobytes(), 6)).decode("ascii"),
    }


def _float32_base64(array) -> str:
    return base64.b64encode(np.ascontiguousarray(array, "<f4").tobytes()).decode("ascii")


def png_data_uri(image: np.ndarray) -> str:
    """An sRGB [H, W, 3] image in [0, 1] as an 8-bit PNG data URI."""
    pixels = np.rint(np.clip(np.asarray(image, np.float64), 0.0, 1.0) * 255).astype(np.uint8)
    data = imageio.v3.imwrite("<bytes>", pixels, extension=".png")
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _photo(path, size: tuple[int, int]) -> np.ndarray:
    """The photo (sRGB [H, W, 3]) resampled to the maps' size when it differs."""
    image = io.read_image(path, channels=3)
    if image.shape[:2] != tuple(size):
        image = resize(image, size, order=1, anti_aliasing=True, preserve_range=True)
    return np.clip(image, 0.0, 1.0).astype(np.float32)


def viewer_data(
    maps: Mapping[str, np.ndarray],
    mask: np.ndarray,
    *,
    photo: np.ndarray | None = None,
    environments: Mapping[str, Environment] | None = None,
    point=None,
    title: str = "",
) -> dict:
    """The JSON the page reads: maps, mask, photo, environments and the starting point light.

    Args:
        maps: {name: [H, W, C]} the five maps in stored encodings (docs/conventions.md).
        mask: [H, W, 1] foreground mask.
        photo: optional [H, W, 3] sRGB photo.
        environments: {name: Environment}.
        point: the starting point light position (3 floats); default the Table 1 light.
        title: shown as the page's title.
    """
    height, width = mask.shape[:2]
    normal_roughness = np.concatenate([maps["normal"], maps["roughness"]], axis=-1)
    diffuse_specular = np.concatenate([maps["diffuse"], maps["specular"]], axis=-1)
    zeros = np.zeros_like(mask)
    sss_mask = np.concatenate([maps["sss"], mask, zeros, zeros], axis=-1)
    if point is None:
        point = np.asarray(bsdf.eval_point_light().position)[0]
    envs = {}
    for name, environment in (environments or {}).items():
        envs[name] = {
            "direction": _float32_base64(environment.lights.direction),
            "radiance": _float32_base64(environment.lights.radiance),
            "yaw_deg": float(environment.yaw_deg),
            "preview": png_data_uri(environment.preview),
        }
    return {
        "title": title,
        "width": int(width),
        "height": int(height),
        "maps": {
            "normal_roughness": pack_array(normal_roughness),
            "diffuse_specular": pack_array(diffuse_specular),
            "sss_mask": pack_array(sss_mask),
        },
        "photo": None if photo is None else png_data_uri(photo),
        "environments": envs,
        "point": [float(v) for v in point],
    }


def render_html(data: Mapping) -> str:
    """The page: the template with `data` embedded as JSON."""
    template = importlib.resources.files("hafmat_jax").joinpath(TEMPLATE).read_text("utf-8")
    # "</" would end the <script> element that holds the JSON.
    embedded = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    title = json.dumps(data.get("title", ""))[1:-1].replace("<", "&lt;")
    html = template.replace(DATA_TOKEN, embedded, 1)
    return html.replace("<title>hafmat viewer</title>", f"<title>hafmat viewer {title}</title>", 1)


def write_viewer(
    materials_dir,
    out_html,
    photo=None,
    *,
    environments: Mapping[str, Environment] | None = None,
    point=None,
    samples: int | None = None,
) -> pathlib.Path:
    """Write one self-contained HTML viewer for a folder of material maps.

    Args:
        materials_dir: a folder with normal.png, diffuse.png, roughness.png, specular.png and
            sss.png (and optionally mask.png), as `hafmat predict` writes it, or a dataset view.
        out_html: the page to write (its folder is created).
        photo: the photo shown beside the maps or under the wipe; default the folder's
            image.png when it has one (a dataset view), else none.
        environments: {name: Environment}; default those of the dataset the folder belongs to
            (`dataset_root`, `load_environments`), else none (point light only). For a folder
            outside a dataset, build them with `load_environments(root, {"envmaps":
            train.synth.write_envmaps(root)})` as `hafmat view` does.
        point: the starting point light position; default the Table 1 light.
        samples: lights per environment when the default environments are loaded.

    Maps larger than `MAX_PAGE_SIDE` on their longer side are embedded shrunk to it
    (`page_size`).

    Returns:
        The path written.

    Raises:
        InputError: a missing or malformed map, photo or environment.
    """
    materials_dir = pathlib.Path(materials_dir)
    maps, mask = read_material_maps(materials_dir)
    size = page_size(*mask.shape[:2])
    if size != mask.shape[:2]:
        maps, mask = _shrunk(maps, mask, size)
    if photo is None and (materials_dir / f"{IMAGE}.png").is_file():
        photo = materials_dir / f"{IMAGE}.png"
    photo_image = None if photo is None else _photo(photo, size)
    if environments is None:
        root = dataset_root(materials_dir)
        environments = {} if root is None else load_environments(root, samples=samples)
    data = viewer_data(
        {name: maps[name] for name in MAP_NAMES},
        mask,
        photo=photo_image,
        environments=environments,
        point=point,
        title=materials_dir.resolve().name,
    )
    out_html = pathlib.Path(out_html)
    out_html.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out_html, render_html(data))
    return out_html
