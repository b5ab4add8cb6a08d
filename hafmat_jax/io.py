"""Image files: EXR and PNG/JPEG read & write, image headers, masks
(docs/conventions.md#stored-encodings, docs/data.md#dataset-layout, docs/conventions.md#public-api).

Everything here is NumPy on the host; arrays are channels-last float32 `[H, W, C]`.

- EXR (OpenEXR 3.x) holds linear HDR data: environment maps, or any map at full precision.
- PNG (8 or 16 bit), JPEG and the other formats Pillow reads hold values in [0, 1]: photos (sRGB)
  and the stored material encodings. PNGs are decoded and encoded by libpng through `imagecodecs`
  (Pillow would truncate 16-bit colour PNGs to 8 bit); JPEG and the rest are decoded by Pillow.
  Every file comes in upright (its EXIF orientation applied) as grey, grey + alpha, RGB or RGBA,
  with alpha only where the file has transparency: palette images become RGB(A), CMYK and YCbCr
  RGB (as Pillow's `convert("RGB")`), 1-bit grey 0/1; other modes (float, 32-bit integer, CIELAB)
  are refused naming the mode. docs/predict.md ("Which images predict reads") lists what each
  kind gives.
- `read_header` reads size, channels and format from a PNG or EXR header without decoding pixels.
- The stored encodings (normal `(n + 1) / 2`, diffuse sRGB, scalars linear) and the channel count
  of every file stem come from `hafmat_jax.schema`.

Every problem with a file raises `InputError` with one line naming the file and what is wrong; no
raw library exception escapes for a bad file. An image whose header claims more than `MAX_PIXELS`
pixels is refused before anything is allocated for it.
"""

import os
import pathlib
import struct
import warnings
import zlib
from typing import NamedTuple

import imagecodecs
import jax
import numpy as np
import OpenEXR
from PIL import Image

from bsdf.srgb import linear_to_srgb, srgb_to_linear
from hafmat_jax import schema
from hafmat_jax.errors import InputError

PNG_SUFFIXES = (".png",)
EXR_SUFFIXES = (".exr",)

MAX_PIXELS = 1 << 28
"""The largest image (H * W) read: 16384 x 16384; a bigger header is refused before decoding."""

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# A complete PNG ends with an empty IEND chunk and its fixed CRC: a cheap truncation test.
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
# PNG colour type -> channels (grey, RGB, grey + alpha, RGBA); 3 is a palette.
_PNG_COLOUR_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}
_HALF_MAX = float(np.finfo(np.float16).max)

# One compiled kernel per shape instead of one dispatch (and compile) per primitive.
_linear_to_srgb = jax.jit(linear_to_srgb)
_srgb_to_linear = jax.jit(srgb_to_linear)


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
    Negative pixels (ringing of lossy codecs such as DWA) are clamped to 0 (docs/conventions.md).

    Args:
        path: file path.

    Returns:
        [H, W, C] float32 array, C in {1, 3, 4}, values >= 0.

    Raises:
        InputError: missing, truncated or non-EXR file; channels that are not RGB(A) or a single
            one; NaN or inf pixels.
    """
    path = _existing_file(path)
    _exr_header(path)  # refuses a huge image before its pixels are allocated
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
# Headers, read without decoding pixels


class ImageHeader(NamedTuple):
    """What a file header says about an image.

    Attributes:
        height: rows.
        width: columns.
        channels: 1 grey, 2 grey + alpha, 3 RGB, 4 RGBA (EXR: the number of channels).
        format: "png8", "png16" or "exr".
    """

    height: int
    width: int
    channels: int
    format: str


def _check_pixel_count(path, height, width):
    """InputError for a header that claims more than MAX_PIXELS pixels (or none)."""
    if height < 1 or width < 1:
        raise InputError(f"{path}: image header claims {height}x{width} (HxW) pixels")
    if height * width > MAX_PIXELS:
        raise InputError(
            f"{path}: image header claims {height}x{width} (HxW) pixels, more than the "
            f"{MAX_PIXELS} this reader accepts"
        )


def _png_ihdr(path, head):
    """(height, width, bit depth, colour type) from the first 33 bytes of a PNG.

    Raises:
        InputError: not a PNG, a corrupt IHDR chunk, or an image over MAX_PIXELS.
    """
    if head[:8] != _PNG_SIGNATURE:
        raise InputError(f"{path}: not a PNG file (bad signature)")
    if len(head) < 33 or head[12:16] != b"IHDR" or struct.unpack(">I", head[8:12])[0] != 13:
        raise InputError(f"{path}: corrupt PNG (no IHDR chunk)")
    if zlib.crc32(head[12:29]) != struct.unpack(">I", head[29:33])[0]:
        raise InputError(f"{path}: corrupt PNG (IHDR checksum mismatch)")
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", head[16:26])
    _check_pixel_count(path, height, width)
    return height, width, bit_depth, colour_type


def _png_header(path):
    try:
        with open(path, "rb") as file:
            head = file.read(33)
            size = file.seek(0, os.SEEK_END)
            file.seek(max(size - len(_PNG_IEND), 0))
            tail = file.read()
    except OSError as error:
        raise InputError(f"{path}: cannot read ({error.strerror or error})") from None
    height, width, bit_depth, colour_type = _png_ihdr(path, head)
    if tail != _PNG_IEND:
        raise InputError(f"{path}: truncated PNG (file does not end with the IEND chunk)")
    if colour_type not in _PNG_COLOUR_CHANNELS:
        raise InputError(
            f"{path}: palette or unknown PNG colour type {colour_type}; use grey or RGB"
        )
    if bit_depth not in (8, 16):
        raise InputError(f"{path}: {bit_depth}-bit PNG; expected 8 or 16 bits per channel")
    return ImageHeader(height, width, _PNG_COLOUR_CHANNELS[colour_type], f"png{bit_depth}")


def _exr_header(path):
    try:
        # The header is only valid while the file is open: read what is needed inside.
        with OpenEXR.File(str(path), header_only=True) as exr_file:
            header = exr_file.header()
            (x_min, y_min), (x_max, y_max) = header["dataWindow"]
            channels = len(header["channels"])
    except Exception as error:  # the bindings raise RuntimeError for anything unreadable
        raise InputError(f"{path}: not a readable EXR file ({_one_line(error)})") from None
    height, width = int(y_max - y_min + 1), int(x_max - x_min + 1)
    _check_pixel_count(path, height, width)
    return ImageHeader(height, width, channels, "exr")


def read_header(path):
    """Size, channel count and format of a PNG or EXR file, from its header only.

    A PNG must be 8 or 16 bit, grey / grey+alpha / RGB / RGBA (not palette), and complete (ending
    with IEND). The size is the stored one: an EXIF orientation that turns the image (which
    `read_image` applies) is not looked at here. An EXR must be openable by OpenEXR. Neither may
    claim more than MAX_PIXELS pixels.

    Args:
        path: a ``.png`` or ``.exr`` file.

    Returns:
        Its `ImageHeader`.

    Raises:
        InputError: naming the file, for a missing, unreadable, truncated or unsupported file.
    """
    path = os.fspath(path)
    suffix = os.path.splitext(path)[1].lower()
    if suffix in PNG_SUFFIXES:
        return _png_header(path)
    if suffix in EXR_SUFFIXES:
        return _exr_header(path)
    raise InputError(f"{path}: not a PNG or EXR file")


# -------------------------------------------------------------------------------------------------
# PNG / JPEG / any image


# EXIF orientation (tag 0x0112): how the stored rows and columns become the picture the camera
# meant; value 1 (or none, or any other) is upright as stored.
_EXIF_ORIENTATION = 0x0112
_UPRIGHT = {
    2: lambda a: a[:, ::-1],  # mirrored left-right
    3: lambda a: a[::-1, ::-1],  # turned 180 degrees
    4: lambda a: a[::-1],  # mirrored top-bottom
    5: lambda a: a.transpose(1, 0, 2),  # mirrored along the main diagonal
    6: lambda a: np.rot90(a, -1),  # to be turned 90 degrees clockwise
    7: lambda a: a[::-1, ::-1].transpose(1, 0, 2),  # mirrored along the other diagonal
    8: lambda a: np.rot90(a, 1),  # to be turned 90 degrees counter-clockwise
}

# Pillow mode -> the Pillow mode its pixels are taken in: grey "L", grey + alpha "LA", "RGB",
# "RGBA", or 16-bit grey "I;16". "P" (palette) is RGB, or RGBA when it has transparency.
_PILLOW_MODES = {
    "1": "L",
    "L": "L",
    "LA": "LA",
    "La": "LA",  # premultiplied alpha: Pillow divides it out
    "RGB": "RGB",
    "RGBA": "RGBA",
    "RGBa": "RGBA",
    "RGBX": "RGB",  # X is padding, not alpha
    "CMYK": "RGB",  # as Pillow converts it (no ICC profile); K is ink, not alpha
    "YCbCr": "RGB",
    "PA": "RGBA",
    "I;16": "I;16",
    "I;16L": "I;16",
    "I;16B": "I;16",
    "I;16N": "I;16",
}
_PILLOW_MODE_NAMES = {
    "F": "32-bit float pixels: an unsupported bit depth; store float data as EXR",
    "I": "32-bit integer pixels: an unsupported bit depth; use 8 or 16 bits",
    "LAB": "CIELAB colour; convert it to sRGB first",
    "HSV": "HSV colour; convert it to sRGB first",
}


def _upright(image, orientation):
    """[H, W, C] pixels as stored -> as the EXIF orientation says they are seen."""
    turn = _UPRIGHT.get(orientation) if isinstance(orientation, int) else None
    return image if turn is None else np.ascontiguousarray(turn(image))


def _exif_orientation(source):
    """The EXIF orientation of an open Pillow image or of raw EXIF bytes (a PNG's eXIf chunk).

    1 (upright) when there is none or the EXIF cannot be parsed: odd or damaged EXIF, common in
    camera files, does not spoil the pixels.
    """
    try:
        if isinstance(source, Image.Image):
            exif = source.getexif()
        else:
            exif = Image.Exif()
            exif.load(source)
        return exif.get(_EXIF_ORIENTATION, 1)
    except Exception:
        return 1


def _png_exif(blob):
    """The payload of a PNG's eXIf chunk, or b"" (the chunks are walked by their lengths)."""
    offset = len(_PNG_SIGNATURE)
    while offset + 8 <= len(blob):
        length, kind = struct.unpack(">I4s", blob[offset : offset + 8])
        if kind == b"eXIf":
            return blob[offset + 8 : offset + 8 + length]
        if kind == b"IEND":
            break
        offset += 12 + length
    return b""


def _read_png(path):
    """A PNG as stored: [H, W, C] uint8 or uint16 (palette, tRNS and < 8-bit grey expanded by
    libpng to grey/grey+alpha/RGB/RGBA), and its EXIF orientation."""
    try:
        blob = path.read_bytes()
    except OSError as error:
        raise InputError(f"{path}: cannot read ({error.strerror or error})") from None
    _png_ihdr(path, blob[:33])
    try:
        image = np.asarray(imagecodecs.png_decode(blob))
    except Exception as error:  # libpng reports corrupt data as PngError, ValueError, ...
        raise InputError(f"{path}: truncated or corrupt PNG ({_one_line(error)})") from None
    exif = _png_exif(blob)
    return image, (_exif_orientation(exif) if exif else 1)


def _pillow_pixels(path, image):
    """The pixels of an opened Pillow image as [H, W] or [H, W, C] uint8 / uint16.

    Grey, grey + alpha, RGB and RGBA are kept; palette images become RGB (RGBA when they have
    transparency), CMYK and YCbCr become RGB, 1-bit becomes 0/255 grey, premultiplied alpha is
    divided out, 16-bit grey stays 16 bit.
    """
    mode = image.mode
    if mode == "P":
        transparent = "transparency" in image.info or getattr(image.palette, "mode", "") == "RGBA"
        target = "RGBA" if transparent else "RGB"
    elif mode == "I" and image.format == "PPM":
        target = "I;16"  # Pillow's 16-bit PGM: values scaled to 0..65535
    elif mode in _PILLOW_MODES:
        target = _PILLOW_MODES[mode]
        if mode in ("L", "RGB") and "transparency" in image.info:
            target += "A"  # a transparent grey level or colour becomes an alpha channel
    else:
        what = _PILLOW_MODE_NAMES.get(mode, "an image mode this reader does not take")
        raise InputError(
            f"{path}: {image.format or 'image'} in Pillow mode {mode} ({what}); "
            "use grey, grey+alpha, RGB, RGBA, palette or CMYK"
        )
    if target == "I;16":
        return np.asarray(image).astype(np.uint16)
    return np.asarray(image if target == mode else image.convert(target))


def _is_16_bit_colour_tiff(image):
    """A TIFF with 16-bit RGB(A) samples, of which Pillow keeps only the high 8 bits."""
    bits = image.tag_v2.get(258, ()) if image.format == "TIFF" else ()  # BitsPerSample
    return image.mode in ("RGB", "RGBA") and len(bits) > 0 and set(bits) == {16}


def _read_tiff16(path, image):
    """The stored (unturned) samples of a 16-bit RGB(A) TIFF, decoded by libtiff."""
    pixels = np.asarray(imagecodecs.tiff_decode(path.read_bytes()))
    channels = len(image.mode)
    if (
        pixels.dtype != np.uint16
        or pixels.ndim != 3
        or pixels.shape[-1] != channels
        or pixels.shape[0] * pixels.shape[1] != image.width * image.height
    ):
        raise InputError(
            f"{path}: 16-bit {image.mode} TIFF decoded as {pixels.dtype} {pixels.shape}"
        )
    return pixels


def _read_with_pillow(path):
    """Any other image file Pillow decodes (first frame): its pixels and EXIF orientation."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow warns about odd EXIF, palettes, sizes, ...
            with Image.open(path) as image:
                _check_pixel_count(path, image.height, image.width)
                frames = getattr(image, "n_frames", 1)
                if frames > 1 and image.format != "MPO":  # MPO: a camera JPEG + its previews
                    raise InputError(
                        f"{path}: {image.format} with {frames} frames (an animation or a "
                        "multi-page file); expected a single still image"
                    )
                stored_orientation = _exif_orientation(image)  # the file's own tag
                image.load()  # Pillow's TIFF reader turns the image here, dropping the tag
                if _is_16_bit_colour_tiff(image):
                    pixels, orientation = _read_tiff16(path, image), stored_orientation
                else:
                    pixels = _pillow_pixels(path, image)
                    orientation = _exif_orientation(image)  # what Pillow left undone
    except InputError:
        raise
    except Exception as error:  # Pillow raises OSError, ValueError, SyntaxError, ...
        raise InputError(f"{path}: not a readable image ({_one_line(error)})") from None
    return pixels, orientation


def _starts_with(path, signature):
    try:
        with open(path, "rb") as file:
            return file.read(len(signature)) == signature
    except OSError as error:
        raise InputError(f"{path}: cannot read ({error.strerror or error})") from None


def _read_integer_image(path):
    """An image file, upright, as [H, W, C] uint8 or uint16, C = 1 grey, 2 grey + alpha, 3 RGB or
    4 RGBA (alpha only where the file has transparency): PNG (by suffix or signature) through
    libpng, the rest through Pillow."""
    if path.suffix.lower() in PNG_SUFFIXES or _starts_with(path, _PNG_SIGNATURE):
        image, orientation = _read_png(path)
    else:
        image, orientation = _read_with_pillow(path)
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[-1] not in _PNG_COLOUR_CHANNELS.values():
        raise InputError(f"{path}: expected a single still image, got array shape {image.shape}")
    return _upright(image, orientation)


def read_image(path, channels=None, expected_size=None):
    """Read a PNG (8/16 bit), JPEG, any other image Pillow reads, or EXR as float32 in [0, 1].

    Integer images are scaled by their full range (255 or 65535); EXR values are clipped to [0, 1].
    No colour transfer is applied: a photo stays sRGB-encoded, a stored map stays in its encoding
    (an embedded ICC profile is not applied). The image is turned as its EXIF orientation says;
    palette, CMYK, YCbCr and 1-bit images come in as RGB(A) or grey (see the module docstring).

    Args:
        path: file path.
        channels: None keeps the stored channels; 3 repeats a grey image and drops an alpha
            channel; 1 keeps a grey image (dropping alpha) and accepts colour only when its channels
            are all equal.
        expected_size: optional (H, W) the image must have.

    Returns:
        [H, W, C] float32 array in [0, 1].

    Raises:
        InputError: missing/truncated/non-image file, unsupported bit depth or Pillow mode, an
            animation or multi-page file, channels that cannot be converted, wrong size.
    """
    path = _existing_file(path)
    if path.suffix.lower() in EXR_SUFFIXES:
        image = np.clip(read_exr(path), 0.0, 1.0)
    else:
        stored = _read_integer_image(path)
        if stored.dtype == np.uint8:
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
    if image.shape[-1] not in _PNG_COLOUR_CHANNELS.values():
        raise InputError(f"{path}: PNG needs 1 to 4 channels, got {image.shape[-1]}")
    scale = 2**bits - 1
    values = image.astype(np.float64)
    # NaN -> 0, then the clip takes +-inf to 1 and 0 (nan_to_num's +-inf checks cost a third of
    # the write of a large sheet).
    quantised = np.rint(np.clip(np.where(np.isnan(values), 0.0, values), 0.0, 1.0) * scale)
    pixels = quantised.astype(np.uint16 if bits == 16 else np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(
        imagecodecs.png_encode(pixels[..., 0] if pixels.shape[-1] == 1 else pixels, compress_level)
    )


# -------------------------------------------------------------------------------------------------
# maps (docs/conventions.md): the normal encoding is `schema.encode_normal` / `schema.decode_normal`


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
    """Channel count of a sample file stem ("normal", "mask", "hm_diffuse", "relit_syn", ...).

    Raises:
        InputError: a stem `schema.FILE_CHANNELS` does not list.
    """
    if kind not in schema.FILE_CHANNELS:
        known = ", ".join(schema.FILE_CHANNELS)
        raise InputError(f"kind: unknown map kind {kind!r} (known: {known})")
    return schema.FILE_CHANNELS[kind]


def read_map(path, kind, expected_size=None):
    """Read a stored map (PNG/JPEG/EXR) in its [0, 1] encoding, checking channels and size.

    Values are returned as stored (normal `(n+1)/2`, diffuse sRGB, scalars linear): decode them
    with `schema.decode_normal` / `decode_albedo` or `schema.materials_from_encoded`. Three-channel
    kinds ignore an alpha channel; one-channel kinds accept grey stored as equal RGB channels. A
    grey "image" (photo) is repeated to three channels. Masks are better read with `read_mask`.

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
    if channels == 3 and grey and kind != schema.IMAGE:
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
