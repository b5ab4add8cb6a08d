"""Image files: EXR and PNG/JPEG read & write, the stored map encodings, masks (DESIGN §3, §6, §9).

Everything here is NumPy on the host; arrays are channels-last float32 `[H, W, C]`.

- EXR (OpenEXR 3.x) holds linear HDR data: environment maps, or any map at full precision.
- PNG (8 or 16 bit) and JPEG hold values in [0, 1]: photos (sRGB) and the stored material encodings.
  Pillow (behind scikit-image) reads 16-bit colour PNGs as 8 bit, so those are decoded here, and all
  16-bit PNGs are written here (a few lines of zlib); everything else goes through `skimage.io`.
- Stored encodings (DESIGN §3): normal `(n + 1) / 2`, diffuse albedo sRGB, scalar maps linear.

Every problem with a file raises `InputError` with one line naming the file and what is wrong; no
raw library exception escapes for a bad file.
"""

import pathlib
import struct
import warnings
import zlib

import imageio.v3
import jax
import numpy as np
import OpenEXR
import skimage.io

import bsdf
from bsdf import vec
from hafmat_jax.errors import InputError

PNG_SUFFIXES = (".png",)
JPEG_SUFFIXES = (".jpg", ".jpeg")
EXR_SUFFIXES = (".exr",)

# Channel count of each stored map kind. Guidance priors ("hm_*", "afhr_*") take the count of the
# map they imitate; relit images ("relit_*") are colour images.
MAP_CHANNELS = {
    "normal": 3,
    "diffuse": 3,
    "roughness": 1,
    "specular": 1,
    "sss": 1,
    "image": 3,
    "mask": 1,
    "densepose": 3,
    "pnor": 3,
    "relit": 3,
}
_PRIOR_PREFIXES = ("hm_", "afhr_")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# PNG colour type -> channels (grey, RGB, grey + alpha, RGBA); palette images go through Pillow.
_PNG_COLOUR_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}
_CHANNELS_PNG_COLOUR = {v: k for k, v in _PNG_COLOUR_CHANNELS.items()}
_HALF_MAX = float(np.finfo(np.float16).max)

# One compiled kernel per shape instead of one dispatch (and compile) per primitive.
_safe_normalize = jax.jit(vec.safe_normalize)
_linear_to_srgb = jax.jit(bsdf.linear_to_srgb)
_srgb_to_linear = jax.jit(bsdf.srgb_to_linear)


# -------------------------------------------------------------------------------------------------
# helpers


def _one_line(error):
    """The first line of an exception's message, for a one-line InputError."""
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__


def _existing_file(path):
    """`path` as a Path, or InputError if there is no such file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    return path


def _as_hwc(path, array):
    """[H, W] or [H, W, C] -> float [H, W, C]; InputError naming `path` for any other shape."""
    array = np.asarray(array)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[0] == 0 or array.shape[1] == 0:
        raise InputError(
            f"{path}: expected an [H, W] or [H, W, C] image array, got shape {array.shape}"
        )
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise InputError(f"{path}: expected a numeric image array, got dtype {array.dtype}")
    return array


def _check_size(path, array, expected_size):
    """InputError unless `array` is [H, W, C] with (H, W) == expected_size (None: no check)."""
    if expected_size is not None and tuple(array.shape[:2]) != tuple(expected_size):
        height, width = expected_size
        raise InputError(
            f"{path}: image is {array.shape[0]}x{array.shape[1]} (HxW), expected {height}x{width}"
        )


# -------------------------------------------------------------------------------------------------
# EXR


def read_exr(path):
    """Read an OpenEXR file (first part) as linear float32.

    Channels are taken as R, G, B (and A when present) if the file has them, whether stored as one
    "RGB(A)" array or as separate channels; a file with exactly one channel (e.g. "Y") gives C = 1.
    Negative pixels (ringing of lossy codecs such as DWA) are clamped to 0 (DESIGN §3).

    Args:
        path: file path.

    Returns:
        [H, W, C] float32 array, C in {1, 3, 4}, values >= 0.

    Raises:
        InputError: missing, truncated or non-EXR file; channels that are not RGB(A) or a single
            one; NaN or inf pixels.
    """
    path = _existing_file(path)
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr_file:
            channels = {name: np.asarray(c.pixels) for name, c in exr_file.channels().items()}
    except Exception as error:  # the bindings raise RuntimeError/ValueError/TypeError for bad files
        raise InputError(f"{path}: not a readable EXR file ({_one_line(error)})") from None
    names = sorted(channels)
    if {"R", "G", "B"} <= set(channels):
        names = ["R", "G", "B", "A"] if "A" in channels else ["R", "G", "B"]
    elif len(channels) != 1:
        raise InputError(
            f"{path}: EXR channels {names} are neither R, G, B(, A) nor a single channel"
        )
    planes = [channels[name] for name in names]
    if any(plane.ndim != 2 or plane.shape != planes[0].shape for plane in planes):
        raise InputError(f"{path}: EXR channels {names} have subsampled or mismatched sizes")
    image = np.stack(planes, axis=-1).astype(np.float32)
    if not np.all(np.isfinite(image)):
        raise InputError(f"{path}: EXR has {int(np.sum(~np.isfinite(image)))} NaN or inf values")
    return np.maximum(image, 0.0)


def write_exr(path, array, half=False):
    """Write a float image as a ZIP-compressed OpenEXR file.

    One channel is stored as "Y", three as "RGB", four as "RGBA". With `half=True` values are stored
    as float16; magnitudes above the largest half (65504) are clipped to it (not inf).

    Args:
        path: file path (parent folders are created).
        array: [H, W] or [H, W, C] float array, C in {1, 3, 4}, finite.
        half: store float16 instead of float32.

    Raises:
        InputError: wrong shape or channel count, NaN or inf values.
    """
    path = pathlib.Path(path)
    image = _as_hwc(path, array)
    channels = image.shape[-1]
    if channels not in (1, 3, 4):
        raise InputError(f"{path}: EXR needs 1, 3 or 4 channels, got {channels}")
    image = image.astype(np.float32)
    if not np.all(np.isfinite(image)):
        raise InputError(f"{path}: refusing to write NaN or inf values to an EXR")
    if half:
        image = np.clip(image, -_HALF_MAX, _HALF_MAX).astype(np.float16)
    name = {1: "Y", 3: "RGB", 4: "RGBA"}[channels]
    pixels = np.ascontiguousarray(image[..., 0] if channels == 1 else image)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    path.parent.mkdir(parents=True, exist_ok=True)
    with OpenEXR.File(header, {name: pixels}) as exr_file:
        exr_file.write(str(path))


# -------------------------------------------------------------------------------------------------
# PNG chunks and scanlines (16-bit colour PNGs, which Pillow would truncate to 8 bit)


def _png_chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_header(path):
    """(bit depth, colour type, interlace) from the IHDR chunk, or None if not a PNG."""
    with open(path, "rb") as file:
        head = file.read(33)
    if len(head) < 33 or not head.startswith(_PNG_SIGNATURE) or head[12:16] != b"IHDR":
        return None
    bit_depth, colour_type, _, _, interlace = struct.unpack(">BBBBB", head[24:29])
    return bit_depth, colour_type, interlace


def _png_chunks(path):
    """[(kind, data)] of a PNG file, checking lengths and CRCs."""
    blob = pathlib.Path(path).read_bytes()
    chunks, offset = [], len(_PNG_SIGNATURE)
    while offset < len(blob):
        if offset + 8 > len(blob):
            raise InputError(f"{path}: truncated PNG (cut inside a chunk header)")
        (length,) = struct.unpack(">I", blob[offset : offset + 4])
        kind = blob[offset + 4 : offset + 8]
        end = offset + 12 + length
        if end > len(blob):
            raise InputError(f"{path}: truncated PNG (chunk {kind!r} is cut short)")
        data = blob[offset + 8 : offset + 8 + length]
        if struct.unpack(">I", blob[end - 4 : end])[0] != zlib.crc32(kind + data):
            raise InputError(f"{path}: corrupt PNG (bad CRC in chunk {kind!r})")
        chunks.append((kind, data))
        offset = end
        if kind == b"IEND":
            break
    if not chunks or chunks[-1][0] != b"IEND":
        raise InputError(f"{path}: truncated PNG (no IEND chunk)")
    return chunks


def _unfilter_scanlines(path, raw, height, stride, bytes_per_pixel):
    """Undo PNG scanline filters (PNG spec §9: None, Sub, Up, Average, Paeth).

    Args:
        path: file path, for error messages.
        raw: decompressed IDAT bytes, height * (1 + stride) long.
        height: number of scanlines.
        stride: bytes per scanline, without the filter byte.
        bytes_per_pixel: filter distance in bytes.

    Returns:
        [height, stride] uint8 array of reconstructed bytes.
    """
    if len(raw) != height * (stride + 1):
        raise InputError(f"{path}: truncated or corrupt PNG (pixel data has the wrong length)")
    rows = np.frombuffer(raw, np.uint8).reshape(height, stride + 1)
    out = np.zeros((height, stride), np.int32)
    previous = np.zeros(stride, np.int32)
    for y in range(height):
        kind, line = rows[y, 0], rows[y, 1:].astype(np.int32)
        if kind == 0:
            current = line
        elif kind == 1:  # Sub: a running sum per byte lane, modulo 256
            current = np.cumsum(line.reshape(-1, bytes_per_pixel), axis=0).reshape(-1) & 255
        elif kind == 2:  # Up
            current = (line + previous) & 255
        elif kind in (3, 4):  # Average / Paeth depend on the pixel just decoded: go pixel by pixel
            current = _unfilter_sequential(kind, line, previous, bytes_per_pixel)
        else:
            raise InputError(f"{path}: corrupt PNG (unknown filter type {kind} on row {y})")
        out[y] = previous = current
    return out.astype(np.uint8)


def _unfilter_sequential(kind, line, previous, bytes_per_pixel):
    """Average (3) or Paeth (4) reconstruction of one scanline.

    Each byte depends on the one just decoded, so this is a plain loop; on Python ints it is several
    times faster than NumPy calls on one pixel at a time.
    """
    line, above = line.tolist(), previous.tolist()
    current = [0] * len(line)
    for i, value in enumerate(line):
        left = current[i - bytes_per_pixel] if i >= bytes_per_pixel else 0
        up = above[i]
        if kind == 3:
            predictor = (left + up) >> 1
        else:
            upper_left = above[i - bytes_per_pixel] if i >= bytes_per_pixel else 0
            estimate = left + up - upper_left
            to_left, to_up = abs(estimate - left), abs(estimate - up)
            to_corner = abs(estimate - upper_left)
            if to_left <= to_up and to_left <= to_corner:
                predictor = left
            elif to_up <= to_corner:
                predictor = up
            else:
                predictor = upper_left
        current[i] = (value + predictor) & 255
    return np.asarray(current, np.int32)


def _read_png_direct(path):
    """Decode a non-interlaced 8/16-bit grey/RGB/grey+alpha/RGBA PNG without Pillow.

    Returns:
        [H, W, C] uint8 or uint16 array.
    """
    chunks = _png_chunks(path)
    width, height, bit_depth, colour_type, _, _, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    if colour_type not in _PNG_COLOUR_CHANNELS or bit_depth not in (8, 16) or interlace:
        raise InputError(
            f"{path}: unsupported PNG (bit depth {bit_depth}, colour type {colour_type}, "
            f"interlace {interlace}) for direct decoding"
        )
    channels = _PNG_COLOUR_CHANNELS[colour_type]
    bytes_per_pixel = channels * bit_depth // 8
    try:
        raw = zlib.decompress(b"".join(data for kind, data in chunks if kind == b"IDAT"))
    except zlib.error as error:
        raise InputError(f"{path}: corrupt PNG pixel data ({_one_line(error)})") from None
    rows = _unfilter_scanlines(path, raw, height, width * bytes_per_pixel, bytes_per_pixel)
    if bit_depth == 8:
        return rows.reshape(height, width, channels)
    return rows.view(">u2").reshape(height, width, channels).astype(np.uint16)


def _write_png16(path, image, compress_level=6):
    """Write a [H, W, C] uint16 array (C in 1..4) as a 16-bit PNG, Up filter on every row."""
    height, width, channels = image.shape
    rows = image.astype(">u2").view(np.uint8).reshape(height, width * channels * 2)
    # Up filter: each byte minus the byte above (mod 256); smooth images compress much better.
    filtered = (rows.astype(np.int16) - np.vstack([np.zeros_like(rows[:1]), rows[:-1]])) & 255
    scanlines = np.hstack([np.full((height, 1), 2, np.uint8), filtered.astype(np.uint8)])
    header = struct.pack(">IIBBBBB", width, height, 16, _CHANNELS_PNG_COLOUR[channels], 0, 0, 0)
    blob = (
        _PNG_SIGNATURE
        + _png_chunk(b"IHDR", header)
        + _png_chunk(b"IDAT", zlib.compress(scanlines.tobytes(), compress_level))
        + _png_chunk(b"IEND", b"")
    )
    path.write_bytes(blob)


# -------------------------------------------------------------------------------------------------
# PNG / JPEG / any image


def _read_integer_image(path):
    """A PNG or JPEG as stored: [H, W, C] bool, uint8 or uint16."""
    header = _png_header(path) if path.suffix.lower() in PNG_SUFFIXES else None
    if header is not None and header[0] == 16 and header[1] in (2, 4, 6) and not header[2]:
        return _read_png_direct(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            image = np.asarray(skimage.io.imread(str(path)))
    except Exception as error:  # Pillow/imageio raise OSError, ValueError, SyntaxError, ...
        raise InputError(f"{path}: not a readable image ({_one_line(error)})") from None
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3:
        raise InputError(f"{path}: expected a single still image, got array shape {image.shape}")
    return image


def read_image(path, channels=None, expected_size=None):
    """Read a PNG (8/16 bit), JPEG or EXR as float32 values in [0, 1].

    Integer images are scaled by their full range (255 or 65535); EXR values are clipped to [0, 1].
    No colour transfer is applied: a photo stays sRGB-encoded, a stored map stays in its encoding.

    Args:
        path: file path.
        channels: None keeps the stored channels; 3 repeats a grey image and drops an alpha
            channel; 1 keeps a grey image (dropping alpha) and accepts colour only when its channels
            are all equal.
        expected_size: optional (H, W) the image must have.

    Returns:
        [H, W, C] float32 array in [0, 1].

    Raises:
        InputError: missing/truncated/non-image file, unsupported bit depth, channels that cannot be
            converted, wrong size.
    """
    path = _existing_file(path)
    if path.suffix.lower() in EXR_SUFFIXES:
        image = np.clip(read_exr(path), 0.0, 1.0)
    else:
        stored = _read_integer_image(path)
        if stored.dtype == np.bool_:
            image = stored.astype(np.float32)
        elif stored.dtype == np.uint8:
            image = stored.astype(np.float32) / 255.0
        elif stored.dtype == np.uint16:
            image = stored.astype(np.float32) / 65535.0
        else:
            raise InputError(f"{path}: unsupported bit depth (pixel type {stored.dtype})")
    _check_size(path, image, expected_size)
    return _convert_channels(path, image, channels)


def _convert_channels(path, image, channels):
    """Grey/grey+alpha/RGB/RGBA [H, W, C] -> [H, W, channels] by the rules of `read_image`."""
    stored = image.shape[-1]
    if channels is None or channels == stored:
        return np.ascontiguousarray(image, np.float32)
    colour = image[..., :-1] if stored in (2, 4) else image  # drop alpha
    if channels == 3 and colour.shape[-1] in (1, 3):
        return np.ascontiguousarray(np.broadcast_to(colour, (*image.shape[:2], 3)), np.float32)
    if channels == 1 and colour.shape[-1] == 1:
        return np.ascontiguousarray(colour, np.float32)
    if channels == 1 and np.array_equal(colour.min(axis=-1), colour.max(axis=-1)):
        return np.ascontiguousarray(colour[..., :1], np.float32)
    raise InputError(f"{path}: has {stored} channels, cannot use it as {channels}-channel data")


def write_png(path, array, bits=8, compress_level=6):
    """Write values in [0, 1] as an 8- or 16-bit PNG (grey, grey+alpha, RGB or RGBA).

    Args:
        path: file path (parent folders are created).
        array: [H, W] or [H, W, C] float array, C in 1..4; clipped to [0, 1], NaN written as 0.
        bits: 8 or 16.
        compress_level: zlib level 0-9 (1 is several times faster than 6 for bulk writes).

    Raises:
        InputError: wrong shape or channel count, unsupported bit depth.
    """
    path = pathlib.Path(path)
    if bits not in (8, 16):
        raise InputError(f"{path}: unsupported PNG bit depth {bits} (use 8 or 16)")
    image = _as_hwc(path, array)
    if image.shape[-1] not in _CHANNELS_PNG_COLOUR:
        raise InputError(f"{path}: PNG needs 1 to 4 channels, got {image.shape[-1]}")
    scale = 2**bits - 1
    quantised = np.rint(np.clip(np.nan_to_num(image.astype(np.float64)), 0.0, 1.0) * scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    if bits == 16:
        _write_png16(path, quantised.astype(np.uint16), compress_level)
        return
    pixels = quantised.astype(np.uint8)
    # imageio is scikit-image's I/O backend; it is called directly because skimage.io no longer
    # forwards writer options such as the zlib level.
    imageio.v3.imwrite(
        str(path), pixels[..., 0] if pixels.shape[-1] == 1 else pixels, extension=".png",
        compress_level=compress_level,
    )  # fmt: skip


# -------------------------------------------------------------------------------------------------
# map encodings (DESIGN §3)


def encode_normal(normal):
    """Unit normal -> stored encoding `(n + 1) / 2` (linear, not sRGB).

    Args:
        normal: [..., 3] unit vectors.

    Returns:
        [..., 3] float32 in [0, 1].
    """
    return ((np.asarray(normal, np.float32) + 1.0) * 0.5).astype(np.float32)


def decode_normal(encoded):
    """Stored encoding -> unit normal `normalize(2 x - 1)`; a zero vector stays zero (no NaN).

    Args:
        encoded: [..., 3] values in [0, 1].

    Returns:
        [..., 3] float32 unit vectors (zero where the encoding is exactly 0.5 gray).
    """
    return np.asarray(_safe_normalize(2.0 * np.asarray(encoded, np.float32) - 1.0), np.float32)


def encode_albedo(linear):
    """Linear diffuse albedo -> stored sRGB encoding (clamped to [0, 1] first).

    Args:
        linear: [..., 3] linear albedo.

    Returns:
        [..., 3] float32 in [0, 1].
    """
    return np.asarray(_linear_to_srgb(np.asarray(linear, np.float32)), np.float32)


def decode_albedo(encoded):
    """Stored sRGB diffuse albedo -> linear albedo.

    Args:
        encoded: [..., 3] sRGB values in [0, 1].

    Returns:
        [..., 3] float32 linear albedo.
    """
    return np.asarray(_srgb_to_linear(np.asarray(encoded, np.float32)), np.float32)


def map_channels(kind):
    """Channel count of a stored map kind ("normal", "roughness", "hm_diffuse", "relit_syn", ...).

    Raises:
        InputError: unknown kind.
    """
    base = kind
    for prefix in _PRIOR_PREFIXES:
        if kind.startswith(prefix):
            base = kind[len(prefix) :]
    if base.startswith("relit"):
        base = "relit"
    if base not in MAP_CHANNELS:
        raise InputError(f"kind: unknown map kind {kind!r} (known: {', '.join(MAP_CHANNELS)})")
    return MAP_CHANNELS[base]


def read_map(path, kind, expected_size=None):
    """Read a stored map (PNG/JPEG/EXR) in its [0, 1] encoding, checking channels and size.

    Values are returned as stored (normal `(n+1)/2`, diffuse sRGB, scalars linear): decode them
    with `decode_normal` / `decode_albedo` or `bsdf.materials_from_encoded`. Three-channel kinds
    ignore an alpha channel; one-channel kinds accept grey stored as equal RGB channels. A grey
    "image" (photo) is repeated to three channels. Masks are better read with `read_mask`.

    Args:
        path: file path.
        kind: map kind, see `map_channels`.
        expected_size: optional (H, W) the map must have.

    Returns:
        [H, W, C] float32 in [0, 1], C = map_channels(kind).

    Raises:
        InputError: bad file, unknown kind, wrong channel count, wrong size, EXR values outside
            [0, 1].
    """
    channels = map_channels(kind)
    path = _existing_file(path)
    if path.suffix.lower() in EXR_SUFFIXES:
        stored = read_exr(path)
        if stored.max(initial=0.0) > 1.0 + 1e-3:
            raise InputError(
                f"{path}: {kind} map has values up to {stored.max():.4g}, expected [0, 1]"
            )
        stored = np.minimum(stored, 1.0)
    else:
        stored = read_image(path)
    _check_size(path, stored, expected_size)
    stored_channels = stored.shape[-1]
    grey = stored_channels in (1, 2)
    if channels == 3 and grey and kind != "image":
        raise InputError(f"{path}: {kind} map needs 3 channels, file has {stored_channels}")
    try:
        return _convert_channels(path, stored, channels)
    except InputError:
        raise InputError(
            f"{path}: {kind} map needs {channels} channel(s), file has {stored_channels} "
            "(colour channels that differ)"
        ) from None


def write_map(path, array, kind, bits=8):
    """Write a map in its stored [0, 1] encoding: PNG (8/16 bit) or, by suffix, EXR (float32).

    Args:
        path: file path ending in .png or .exr.
        array: [H, W, C] (or [H, W] for one-channel kinds) float in [0, 1], C = map_channels(kind).
        kind: map kind, see `map_channels`.
        bits: PNG bit depth, 8 or 16.

    Raises:
        InputError: unknown kind or suffix, wrong channel count.
    """
    path = pathlib.Path(path)
    channels = map_channels(kind)
    image = _as_hwc(path, array)
    if image.shape[-1] != channels:
        raise InputError(
            f"{path}: {kind} map needs {channels} channel(s), array has {image.shape[-1]}"
        )
    suffix = path.suffix.lower()
    if suffix in EXR_SUFFIXES:
        write_exr(path, np.clip(image.astype(np.float32), 0.0, 1.0))
    elif suffix in PNG_SUFFIXES:
        write_png(path, image, bits=bits)
    else:
        raise InputError(f"{path}: maps are written as .png or .exr, not {suffix or 'no suffix'!r}")


def read_mask(path, expected_size=None, threshold=None):
    """Read a foreground mask as one float channel.

    Rule: if the file has an alpha channel (grey+alpha or RGBA) that is not constant, the alpha is
    the mask; otherwise the mask is the maximum over the colour channels (so a grey, RGB or
    coloured-label mask all work: any non-black pixel is foreground).

    Args:
        path: file path (PNG, JPEG or EXR).
        expected_size: optional (H, W) the mask must have.
        threshold: None keeps soft edges; a number returns `mask >= threshold` as 0/1.

    Returns:
        [H, W, 1] float32 in [0, 1].

    Raises:
        InputError: bad file or wrong size.
    """
    image = read_image(path, expected_size=expected_size)
    channels = image.shape[-1]
    alpha = image[..., -1:] if channels in (2, 4) else None
    if alpha is not None and alpha.min() != alpha.max():
        mask = alpha
    else:
        colour = image[..., :-1] if alpha is not None else image
        mask = colour.max(axis=-1, keepdims=True)
    if threshold is not None:
        mask = (mask >= threshold).astype(np.float32)
    return np.ascontiguousarray(mask, np.float32)
