"""Relighting: rendering material maps under the lights a dataset or a user names.

One place builds the lights of a dataset's `meta.json` (docs/data.md#dataset-layout) and renders
shader-ready materials to sRGB, so the generator's stored relit images, the evaluation of Table 1
and `hafmat relight` all render the same way.

`render_frames` renders one set of maps under several sets of lights (the frames of a turntable)
with one compiled program: only the pixels inside the mask, in tiles small enough to stay in the
CPU's cache while every light of every frame passes over them (`bsdf.render` on each tile, so the
values are `render_linear`'s). Whole large images do not fit in the cache and shade several times
slower per pixel (bench/README.md, "relight").
"""

from __future__ import annotations

import functools
import math
import os
import pathlib
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

import bsdf
from hafmat_jax import io, schema
from hafmat_jax.errors import InputError
from hafmat_jax.weights import atomic_write

DEFAULT_ENV_SAMPLES = 1024
#: zlib level of the PNGs a turntable writes many of: twice as fast as level 6, files 9% larger.
BULK_PNG_LEVEL = 3

sample_envmap = jax.jit(bsdf.envmap_lights, static_argnums=1, static_argnames="detach_pdf")
"""`bsdf.envmap_lights(env, num, key, yaw)`, jitted (num static): one compile per map size, where
the op-by-op version compiles each of its ~50 operations per size (seconds per process)."""


def environment_lights(
    env: np.ndarray,
    *,
    samples: int = DEFAULT_ENV_SAMPLES,
    seed: int = 0,
    yaw_deg: float = 0.0,
    exposure: float = 1.0,
) -> bsdf.DirectionalLights:
    """Directional lights importance-sampled from an equirect map (docs/conventions.md#lights),
    fixed per seed.

    Args:
      env: [H, 2H, 3] linear radiance.
      samples: number of lights K.
      seed: the key of the stratified sampling.
      yaw_deg: rotation of the map about +y, degrees.
      exposure: a scale applied to the radiance.

    Returns:
      DirectionalLights with [K, 3] leaves.
    """
    scaled = jnp.asarray(env, jnp.float32) * exposure
    return sample_envmap(scaled, samples, jax.random.key(seed), math.radians(yaw_deg))


@functools.partial(jax.jit, static_argnums=1)
def _envmap_frames(env, num, seed, yaws_deg, exposure):
    key = jax.random.key(seed)
    return jax.vmap(lambda yaw: bsdf.envmap_lights(env * exposure, num, key, yaw))(
        jnp.radians(yaws_deg)
    )


def environment_frames(
    env: np.ndarray,
    yaws_deg,
    *,
    samples: int = DEFAULT_ENV_SAMPLES,
    seed: int = 0,
    exposure: float = 1.0,
) -> bsdf.DirectionalLights:
    """`environment_lights` at each of several yaws, in one compiled program.

    Args:
      env: [H, 2H, 3] linear radiance.
      yaws_deg: F rotations of the map about +y, degrees.
      samples: lights K per yaw.
      seed: the key of the stratified sampling (the same for every yaw, so the frames differ
        only by the turn).
      exposure: a scale applied to the radiance.

    Returns:
      DirectionalLights with [F, K, 3] leaves.
    """
    yaws = np.asarray(yaws_deg, np.float32).reshape(-1)
    return _envmap_frames(np.asarray(env, np.float32), samples, seed, yaws, np.float32(exposure))


def point_light_from_meta(entry: Mapping) -> bsdf.PointLights:
    """The `point_light` entry of meta.json -> PointLights with one light."""
    try:
        position = np.asarray(entry["position"], np.float32).reshape(1, 3)
        intensity = np.asarray(entry["intensity"], np.float32).reshape(1, 3)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(
            f"meta.json: point_light must hold 3-vectors position, intensity ({e})"
        ) from e
    return bsdf.PointLights(jnp.asarray(position), jnp.asarray(intensity))


def lights_from_meta(root: str | pathlib.Path, meta: Mapping) -> dict[str, object]:
    """Every relit condition of a dataset as lights: {"point": PointLights, "real_1": ...}.

    The keys are `schema.RELIT_NAMES`, in Table 1 order.

    Args:
      root: the dataset folder (envmap files are relative to it).
      meta: the parsed meta.json.
    """
    root = pathlib.Path(root)
    lights: dict[str, object] = {}
    if "point_light" in meta:
        lights["point"] = point_light_from_meta(meta["point_light"])
    else:
        lights["point"] = bsdf.eval_point_light()
    envmaps = meta.get("envmaps", {})
    for name in schema.ENVMAP_NAMES:
        if name not in envmaps:
            raise InputError(f"{root / schema.META_FILE}: envmaps has no entry '{name}'")
        entry = envmaps[name]
        env = io.read_exr(root / entry["file"])
        lights[name] = environment_lights(
            env[..., :3],
            samples=int(entry.get("samples", DEFAULT_ENV_SAMPLES)),
            seed=int(entry.get("seed", 0)),
            yaw_deg=float(entry.get("yaw_deg", 0.0)),
            exposure=float(entry.get("exposure", 1.0)),
        )
    return lights


@functools.partial(jax.jit, static_argnames=("brdf",))
def render_linear(materials: bsdf.Materials, mask: jnp.ndarray, lights, brdf=bsdf.hafmat_bsdf):
    """Render shader-ready materials under `lights`: masked linear radiance.

    Args:
      materials: Materials with [B, H, W, C] leaves (unit normals, linear albedo).
      mask: [B, H, W, 1].
      lights: PointLights or DirectionalLights with [K, 3] leaves.
      brdf: the BSDF (static).

    Returns:
      [B, H, W, 3] linear radiance, zero outside the mask.
    """
    return bsdf.render(materials, lights, brdf=brdf) * mask


def render_srgb(materials: bsdf.Materials, mask: jnp.ndarray, lights, brdf=bsdf.hafmat_bsdf):
    """`render_linear`, sRGB-encoded and clamped to [0, 1]: [B, H, W, 3]."""
    return bsdf.linear_to_srgb(render_linear(materials, mask, lights, brdf))


#: Pixels `render_frames` shades together: a tile's maps and sums (about 60 bytes a pixel) stay in
#: the CPU's cache while every light passes over them.
TILE_PIXELS = 4096
#: Most tiles one call of the compiled program shades (bounds its memory for any image size).
TILES_PER_CALL = 64


#: Grid step the normals of a tile are rounded to when `lights_in_reach` bounds what they face.
REACH_GRID = 1.0 / 16.0
#: Cells per side of the octahedral map of normals `by_normal` groups pixels in.
NORMAL_CELLS = 16


def by_normal(normals: np.ndarray) -> np.ndarray:
    """A permutation of P pixels [P, 3] that groups similar normals: by cell of the octahedral map
    of directions (`NORMAL_CELLS`^2 cells, column by column, alternate columns reversed so that
    neighbouring cells follow each other), raster order within a cell. Tiles of consecutive
    pixels then face few directions, so `lights_in_reach` can drop about a third of an
    environment's lights; in raster order nearly every tile spans a silhouette and keeps all."""
    v = normals / np.maximum(np.abs(normals).sum(axis=1, keepdims=True), 1e-12)
    x, y, back = v[:, 0], v[:, 1], v[:, 2] < 0
    x, y = (
        np.where(back, (1 - np.abs(y)) * np.sign(x), x),
        np.where(back, (1 - np.abs(x)) * np.sign(y), y),
    )
    column = np.clip(((x + 1) / 2 * NORMAL_CELLS).astype(np.int64), 0, NORMAL_CELLS - 1)
    row = np.clip(((y + 1) / 2 * NORMAL_CELLS).astype(np.int64), 0, NORMAL_CELLS - 1)
    row = np.where(column % 2 == 1, NORMAL_CELLS - 1 - row, row)
    return np.argsort(column * NORMAL_CELLS + row, kind="stable")


def _shade_tiles(tiles, positions, lights, reach, brdf):
    """Materials [N, 1, T, C] (positions [N, 1, T, 3] or None) under lights with [F, K, 3] leaves:
    [N, F, 1, T, 3], tile by tile and frame by frame.

    `reach` None: each frame a `bsdf.render`. Else (directional lights) `(order [N, F, K],
    count [N, F])`: each tile and frame renders its first `count` lights of `order`
    (`bsdf.render_first`), the lights that reach it (`lights_in_reach`).
    """
    kind = type(lights)

    def one_tile(arrays):
        tile, points, tile_reach = arrays
        if tile_reach is None:
            return lax.map(
                lambda light: bsdf.render(tile, kind(*light), positions=points, brdf=brdf),
                tuple(lights),
            )

        def one_frame(frame):
            first, second, order, count = frame
            return bsdf.render_first(tile, kind(first[order], second[order]), count, brdf=brdf)

        return lax.map(one_frame, (*lights, *tile_reach))

    return lax.map(one_tile, (tiles, positions, reach))


@functools.lru_cache(maxsize=8)
def _tile_renderer(devices: tuple):
    """`_shade_tiles`, compiled, with the tiles split evenly between `devices` (XLA runs one
    program per device at a time, so this is what puts several CPU cores to work)."""
    if len(devices) == 1:
        return jax.jit(_shade_tiles, static_argnames="brdf")
    mesh = jax.sharding.Mesh(np.array(devices), ("tiles",))
    split = jax.sharding.PartitionSpec("tiles")

    @functools.partial(jax.jit, static_argnames="brdf")
    def render(tiles, positions, lights, reach, brdf):
        # check_vma=False: bsdf.render's scan starts its sums from constants (not per device).
        per_device = jax.shard_map(
            functools.partial(_shade_tiles, brdf=brdf),
            mesh=mesh,
            in_specs=(split, split, jax.sharding.PartitionSpec(), split),
            out_specs=split,
            check_vma=False,
        )
        return per_device(tiles, positions, lights, reach)

    return render


def lights_in_reach(normals: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per tile of pixels and frame, the directional lights some pixel can face, put first.

    A light that every normal of a tile faces away from (n.l < 0) adds exactly 0 to each of its
    pixels (eq. 12's cosine and the BSDF's visibility), so rendering only the others, in their
    order, gives the same sums bit for bit (`bsdf.render_first`). Bound without testing every
    pixel: a normal n rounded to the grid point c of step q (`REACH_GRID`) has |n - c| <= q
    sqrt(3) / 2, so n.l <= c.l + q sqrt(3) / 2 for a unit l; a light is kept when that bound
    (plus a margin for float32 rounding) is positive at a grid point of the tile. For a person
    facing the camera under a vendored HDRI that leaves about two thirds of the lights.

    Args:
      normals: [N, T, 3] the tiles' normals (any length).
      directions: [F, K, 3] unit directions towards the lights of each frame.

    Returns:
      (order [N, F, K] int32: the kept lights first, in their order; count [N, F] int32).
    """
    tiles, pixels = normals.shape[:2]
    frames, lights = directions.shape[:2]
    codes = np.round(normals.reshape(-1, 3) / REACH_GRID).astype(np.int64)
    # One int64 key per grid point (21 bits a coordinate): a 1-D unique is several times faster.
    offset, base = 1 << 20, 1 << 21
    keys = ((codes[:, 0] + offset) * base + codes[:, 1] + offset) * base + codes[:, 2] + offset
    unique_keys, cell_of = np.unique(keys, return_inverse=True)
    cells = (
        np.stack(
            [unique_keys // (base * base), unique_keys // base % base, unique_keys % base], axis=1
        )
        - offset
    )
    flat = directions.reshape(-1, 3).T.astype(np.float32)
    slack = REACH_GRID * math.sqrt(3.0) / 2.0 + 1e-4
    reach = np.packbits((cells.astype(np.float32) * REACH_GRID) @ flat > -slack, axis=1)
    cell_of = cell_of.reshape(tiles, pixels)
    lit = np.stack([np.bitwise_or.reduce(reach[np.unique(row)], axis=0) for row in cell_of])
    lit = np.unpackbits(lit, axis=1, count=frames * lights).astype(bool)
    lit = lit.reshape(tiles, frames, lights)
    order = np.argsort(~lit, axis=-1, kind="stable").astype(np.int32)
    return order, lit.sum(axis=-1).astype(np.int32)


def render_frames(materials: bsdf.Materials, mask, lights, brdf=bsdf.hafmat_bsdf) -> np.ndarray:
    """Render one set of maps under F sets of lights: masked linear radiance [F, H, W, 3].

    Frame f equals `render_linear(materials, mask, lights[f])` (the same `bsdf.render`, on tiles
    of `TILE_PIXELS` pixels): only pixels where the mask is non-zero are shaded, every frame and
    light of a tile in one compiled program, at most `TILES_PER_CALL` tiles per call, the tiles
    split between the local devices (`hafmat relight` asks for one CPU device per core). Under
    directional lights each tile renders only the lights some of its normals face
    (`lights_in_reach`; the others add exactly 0): the same sums, about 1.5x faster for a person
    lit by an environment.

    Args:
      materials: Materials with [H, W, C] (or [1, H, W, C]) leaves: unit normals, linear albedo.
      mask: [H, W, 1] (or [1, H, W, 1]); the result is multiplied by it.
      lights: PointLights or DirectionalLights with [F, K, 3] leaves.
      brdf: the BSDF (as in `bsdf.render`).

    Returns:
      [F, H, W, 3] float32 numpy array.
    """
    leaves = [np.asarray(leaf, np.float32) for leaf in materials]
    height, width = leaves[0].shape[-3:-1]
    flat = [leaf.reshape(height * width, leaf.shape[-1]) for leaf in leaves]
    weight = np.asarray(mask, np.float32).reshape(height * width)
    inside = np.flatnonzero(weight)
    frames = np.asarray(lights[0]).shape[0]
    out = np.zeros((frames, height * width, 3), np.float32)
    if inside.size == 0:
        return out.reshape(frames, height, width, 3)
    positions = None
    if isinstance(lights, bsdf.PointLights):
        positions = np.asarray(bsdf.pixel_positions(height, width), np.float32).reshape(-1, 3)
    tile = min(TILE_PIXELS, inside.size)
    tiles = -(-inside.size // tile)
    devices = tuple(jax.local_devices()[: min(tiles, len(jax.local_devices()))])
    calls = -(-tiles // TILES_PER_CALL)
    per_device = -(-tiles // (calls * len(devices)))
    per_call = per_device * len(devices) * tile  # every call the same shape: one compile
    render = _tile_renderer(devices)
    directions = np.asarray(lights[0]) if isinstance(lights, bsdf.DirectionalLights) else None
    if directions is not None:  # culled: pixels grouped by normal first
        inside = inside[by_normal(flat[0][inside])]
    # Tile t of a call goes to device t % D, so that each device gets tiles of every direction
    # (tiles facing the lights take longer).
    interleave = np.arange(per_call // tile).reshape(-1, len(devices)).T.reshape(-1)
    for start in range(0, inside.size, per_call):
        index = inside[start : start + per_call]
        padded = np.pad(index, (0, per_call - index.size), mode="edge")
        padded = padded.reshape(-1, tile)[interleave].reshape(-1)

        def gather(array, padded=padded):
            return array[padded].reshape(-1, 1, tile, array.shape[-1])

        reach = None
        if directions is not None:
            reach = lights_in_reach(gather(flat[0]).reshape(-1, tile, 3), directions)
        shaded = render(
            bsdf.Materials(*(gather(a) for a in flat)),
            None if positions is None else gather(positions),
            lights,
            reach,
            brdf,
        )
        shaded = np.asarray(shaded).transpose(1, 0, 2, 3, 4).reshape(frames, per_call, 3)
        out[:, padded] = shaded * weight[padded, None]  # padding repeats a pixel: same value
    return out.reshape(frames, height, width, 3)


_linear_to_srgb = jax.jit(bsdf.linear_to_srgb)


def srgb_frames(linear: np.ndarray) -> np.ndarray:
    """Linear frames [..., 3] -> sRGB in [0, 1] (one compiled kernel), float32 numpy."""
    return np.asarray(_linear_to_srgb(jnp.asarray(linear)), np.float32)


def point_lights(exposure: float = 1.0) -> bsdf.PointLights:
    """Table 1's point light (`bsdf.eval_point_light`) with its intensity times `exposure`."""
    light = bsdf.eval_point_light()
    return bsdf.PointLights(light.position, light.intensity * exposure)


def relight_files(
    materials: bsdf.Materials,
    mask: np.ndarray,
    out,
    *,
    envmap=None,
    yaw: float = 0.0,
    exposure: float = 1.0,
    samples: int = DEFAULT_ENV_SAMPLES,
    seed: int = 0,
    turntable: int = 0,
) -> list[pathlib.Path]:
    """Relight materials and write sRGB PNG + linear EXR (one pair, or one per turntable frame).

    Every frame is rendered by one `render_frames` call (one compiled program, the frames' lights
    sampled together by `environment_frames`).

    Args:
      materials: Materials with [1, H, W, C] leaves.
      mask: [H, W, 1].
      out: the PNG path; the EXR gets the same stem. A turntable writes `turntable_paths`: frames
        OUT_NNN.png / .exr, the strip OUT_strip.png and the animation OUT.gif.
      envmap: an equirect .exr, or None for the Table 1 point light.
      yaw: environment rotation in degrees (the first frame of a turntable).
      exposure: radiance scale of the environment (or intensity scale of the point light).
      samples: environment light samples.
      seed: sampling key.
      turntable: number of frames turning the environment through 360 degrees (0: one image).

    Returns:
      The PNG paths written (a turntable's frames, then its strip and GIF).
    """
    out = pathlib.Path(out)
    if out.suffix.lower() != ".png":
        raise InputError(f"--out {out}: must be a .png path (an .exr is written beside it)")
    env = None if envmap is None else io.read_exr(envmap)[..., :3]
    if env is not None and env.shape[1] != 2 * env.shape[0]:
        raise InputError(f"{envmap}: an equirect map is H x 2H, got {env.shape[0]}x{env.shape[1]}")
    from hafmat_jax import figures

    out.parent.mkdir(parents=True, exist_ok=True)
    frames = max(turntable, 1)
    angles = [yaw + 360.0 * frame / frames for frame in range(frames)]
    lights: bsdf.PointLights | bsdf.DirectionalLights
    if env is None:
        lights = bsdf.PointLights(*(leaf[None] for leaf in point_lights(exposure)))
    else:
        lights = environment_frames(env, angles, samples=samples, seed=seed, exposure=exposure)
    paths = turntable_paths(out, frames)["frames"] if turntable else [out]
    height, width = np.shape(mask)[-3:-1]
    shown = figures.display_size(height, width, min_side=1)  # large frames shrunk, small kept
    previews = []  # the frames for the strip and the GIF
    write_png = functools.partial(io.write_png, compress_level=BULK_PNG_LEVEL)
    # The files are encoded on threads, one per core (PNG and EXR compression let go of the GIL):
    # one after another, writing eight 512² frames took about as long as rendering them.
    with ThreadPoolExecutor(max_workers=len(os.sched_getaffinity(0))) as writer:
        for first, count in frame_batches(frames, height * width):
            batch = type(lights)(*(np.asarray(leaf)[first : first + count] for leaf in lights))
            linear = render_frames(materials, mask, _pad_frames(batch, count))[: frames - first]
            images = srgb_frames(linear)
            files = [
                writer.submit(write, paths[first + offset].with_suffix(suffix), array)
                for offset in range(len(linear))
                for write, suffix, array in (
                    (write_png, ".png", images[offset]),
                    (io.write_exr, ".exr", linear[offset]),
                )
            ]
            if turntable:
                previews += [figures.fit_cell(image, shown) for image in images]
            for done in files:  # this batch's files are written (or their error raised)
                done.result()
        if not turntable:
            return list(paths)
        extra = turntable_paths(out, frames)
        sheets = [
            writer.submit(write_turntable_strip, extra["strip"], previews, angles),
            writer.submit(write_gif, extra["gif"], previews),
        ]
        for done in sheets:
            done.result()
    return [*paths, extra["strip"], extra["gif"]]


#: Most bytes of rendered frames `relight_files` holds at once (a long turntable of large maps is
#: rendered in batches of equal size, so one compiled program serves every batch).
FRAME_BATCH_BYTES = 1 << 29


def frame_batches(frames: int, pixels: int) -> list[tuple[int, int]]:
    """(first frame, batch size) of each batch: as few equal batches as keep each one's linear
    RGB float32 output within `FRAME_BATCH_BYTES` (the last may run past `frames`: padding)."""
    most = max(1, FRAME_BATCH_BYTES // (pixels * 3 * 4))
    batches = -(-frames // most)
    size = -(-frames // batches)
    return [(first, size) for first in range(0, frames, size)]


def _pad_frames(lights, count: int):
    """Lights with [F, K, 3] leaves padded to `count` frames by repeating the last one."""
    missing = count - np.shape(lights[0])[0]
    if missing <= 0:
        return lights
    return type(lights)(
        *(np.concatenate([leaf, np.repeat(leaf[-1:], missing, axis=0)]) for leaf in lights)
    )


#: Frames per row of a turntable strip.
STRIP_COLUMNS = 8
#: Seconds a turntable GIF shows each frame.
GIF_FRAME_SECONDS = 0.1


def turntable_paths(out, frames: int) -> dict:
    """The files of an N-frame turntable written for `--out OUT.png`.

    Returns:
        {"frames": [OUT_000.png, ...] (each with an .exr beside it), "strip": OUT_strip.png (every
        frame in a labelled grid), "gif": OUT.gif (the frames as a looping animation)}.
    """
    out = pathlib.Path(out)
    return {
        "frames": [out.with_name(f"{out.stem}_{frame:03d}.png") for frame in range(frames)],
        "strip": out.with_name(f"{out.stem}_strip.png"),
        "gif": out.with_suffix(".gif"),
    }


def write_turntable_strip(path, images, angles) -> pathlib.Path:
    """Every frame [H, W, 3] sRGB in rows of `STRIP_COLUMNS`, each labelled with its yaw, at
    `figures.display_size` (large frames shrunk, tiny ones enlarged)."""
    from hafmat_jax import figures

    columns = min(len(images), STRIP_COLUMNS)
    cells = [(image, f"yaw {angle % 360:.0f}") for image, angle in zip(images, angles)]
    rows = [cells[i : i + columns] for i in range(0, len(cells), columns)]
    size = figures.display_size(*np.shape(images[0])[:2])
    sheet = figures.labelled_grid(rows, cell_size=size)
    io.write_png(path, sheet, compress_level=BULK_PNG_LEVEL)
    return pathlib.Path(path)


def write_gif(path, images, seconds_per_frame: float = GIF_FRAME_SECONDS) -> pathlib.Path:
    """The frames [H, W, 3] sRGB in [0, 1] as a looping animated GIF, frames larger than
    `figures.MAX_CELL_SIDE` shrunk to it; each frame gets its own 256-colour palette (Pillow's
    fast octree quantiser: 30x faster than median cut, within 0.06 of the frame everywhere)."""
    import io as bytes_io

    from PIL import Image

    from hafmat_jax import figures

    height, width = np.shape(images[0])[:2]
    size = figures.display_size(height, width, min_side=1)
    frames = []
    for image in images:
        pixels = np.round(np.clip(figures.fit_cell(image, size), 0, 1) * 255).astype(np.uint8)
        frames.append(
            Image.fromarray(pixels).quantize(
                256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE
            )
        )
    encoded = bytes_io.BytesIO()
    frames[0].save(
        encoded,
        format="GIF",
        save_all=True,
        append_images=frames[1:],
        loop=0,
        duration=round(seconds_per_frame * 1000),
    )
    atomic_write(path, encoded.getvalue())
    return pathlib.Path(path)
