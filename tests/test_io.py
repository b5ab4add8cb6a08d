"""hafmat_jax.io: EXR/PNG round trips, PNG filters, headers, map encodings and bad-file errors.

References are independent of the code under test: exact quantisation arithmetic, Pillow's own PNG
encoder/decoder, filter encoders written here from the PNG spec, and closed-form sRGB values.
"""

import pathlib
import struct
import zlib

import imagecodecs
import numpy as np
import OpenEXR
import pytest
import tifffile
from PIL import Image, ImageOps

from hafmat_jax import io, predict, schema
from hafmat_jax.errors import InputError

ROOT = pathlib.Path(__file__).resolve().parents[1]

HDRIS = sorted((ROOT / "assets" / "hdri").glob("*/*.exr"))


def _random_image(shape, seed=0):
    return np.random.default_rng(seed).random(shape).astype(np.float32)


def _assert_input_error(path, call, *fragments):
    """`call()` raises InputError with a one-line message naming `path` (and each fragment)."""
    with pytest.raises(InputError) as caught:
        call()
    message = str(caught.value)
    assert str(path) in message
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message
    return message


# ------------------------------------------------------------------------------------------ EXR


@pytest.mark.parametrize("shape", [(7, 9, 3), (7, 9, 4), (7, 9, 1), (7, 9)])
def test_exr_float32_round_trip_is_bit_exact(tmp_path, shape):
    image = _random_image(shape) * 100.0
    path = tmp_path / "a.exr"
    io.write_exr(path, image)
    back = io.read_exr(path)
    expected = image if len(shape) == 3 else image[..., None]
    assert back.dtype == np.float32
    assert back.shape == expected.shape
    np.testing.assert_array_equal(back, expected)


def test_exr_half_within_half_precision(tmp_path):
    image = _random_image((5, 6, 3)) * 1000.0 + 1e-3
    path = tmp_path / "half.exr"
    io.write_exr(path, image, half=True)
    back = io.read_exr(path)
    assert back.dtype == np.float32
    # float16 has an 11-bit significand: round-to-nearest error <= 2^-11 relative (normal range).
    np.testing.assert_array_less(np.abs(back - image), image * 2.0**-11 + 1e-7)
    with OpenEXR.File(str(path)) as exr_file:
        assert exr_file.channels()["RGB"].pixels.dtype == np.float16


def test_exr_negative_pixels_are_clamped_on_read(tmp_path):
    image = _random_image((4, 5, 3)) - 0.5
    path = tmp_path / "neg.exr"
    io.write_exr(path, image)
    np.testing.assert_array_equal(io.read_exr(path), np.maximum(image, 0.0))


def test_exr_separate_channels_are_ordered_rgb(tmp_path):
    image = _random_image((4, 5, 4))
    path = tmp_path / "sep.exr"
    planes = {name: np.ascontiguousarray(image[..., k]) for k, name in enumerate("RGBA")}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, planes) as exr_file:
        exr_file.write(str(path))
    np.testing.assert_array_equal(io.read_exr(path), image)


@pytest.mark.parametrize("hdri", HDRIS[:1] + HDRIS[-1:], ids=lambda p: f"{p.parent.name}/{p.name}")
def test_vendored_hdri_loads_as_equirect(hdri):
    env = io.read_exr(hdri)
    height, width, channels = env.shape
    assert (width, channels) == (2 * height, 3)
    assert env.dtype == np.float32
    assert env.min() >= 0.0 and np.all(np.isfinite(env)) and env.max() > 0.0


def test_exr_nan_is_an_error(tmp_path):
    image = _random_image((4, 4, 3))
    image[1, 2, 0] = np.nan
    path = tmp_path / "nan.exr"
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": image}) as exr_file:
        exr_file.write(str(path))
    _assert_input_error(path, lambda: io.read_exr(path), "NaN")
    _assert_input_error(path, lambda: io.write_exr(path, image), "NaN")


def test_exr_with_unknown_channel_layout_is_an_error(tmp_path):
    path = tmp_path / "xy.exr"
    planes = {"X": np.zeros((3, 3), np.float32), "Z": np.zeros((3, 3), np.float32)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, planes) as exr_file:
        exr_file.write(str(path))
    _assert_input_error(path, lambda: io.read_exr(path), "channels")


# ------------------------------------------------------------------------------------------ PNG


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
def test_png_8bit_round_trip_is_exact_on_the_grid(tmp_path, channels):
    levels = np.random.default_rng(channels).integers(0, 256, (6, 7, channels))
    path = tmp_path / "a.png"
    io.write_png(path, levels / 255.0)
    back = io.read_image(path)
    assert back.dtype == np.float32 and back.shape == levels.shape
    np.testing.assert_array_equal(np.rint(back * 255.0), levels)
    np.testing.assert_allclose(back, levels / 255.0, atol=1e-7)


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
def test_png_16bit_round_trip_exact_to_1_over_65535(tmp_path, channels):
    image = _random_image((9, 11, channels), seed=channels)
    path = tmp_path / "a16.png"
    io.write_png(path, image, bits=16)
    back = io.read_image(path)
    assert back.shape == image.shape
    np.testing.assert_array_equal(
        np.rint(back * 65535.0), np.rint(image.astype(np.float64) * 65535)
    )
    assert np.abs(back - image).max() <= 0.5 / 65535 + 1e-7


def test_png_16bit_grey_from_pillow_matches_pillow(tmp_path):
    levels = np.random.default_rng(3).integers(0, 65536, (13, 17)).astype(np.uint16)
    path = tmp_path / "pillow16.png"
    Image.fromarray(levels).save(path)
    np.testing.assert_array_equal(np.rint(io.read_image(path)[..., 0] * 65535), levels)


@pytest.mark.parametrize("bits", [8, 16])
def test_png_written_here_decodes_in_pillow(tmp_path, bits):
    levels = np.random.default_rng(bits).integers(0, 2**bits, (13, 17))
    path = tmp_path / f"grey{bits}.png"
    io.write_png(path, levels / (2**bits - 1), bits=bits)
    np.testing.assert_array_equal(np.asarray(Image.open(path)), levels)
    colour = np.random.default_rng(1).integers(0, 256, (5, 6, 3))
    io.write_png(tmp_path / "colour.png", colour / 255.0)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "colour.png")), colour)


def test_palette_png_reads_as_rgb(tmp_path):
    colour = np.random.default_rng(2).integers(0, 256, (6, 7, 3)).astype(np.uint8)
    palette = Image.fromarray(colour).convert("P")
    palette.save(tmp_path / "palette.png")
    expected = np.asarray(palette.convert("RGB")) / 255.0
    np.testing.assert_allclose(io.read_image(tmp_path / "palette.png"), expected, atol=1e-7)


def test_png_write_clips_to_unit_range(tmp_path):
    path = tmp_path / "clip.png"
    io.write_png(path, np.array([[-0.5, 0.25, 2.0]], np.float32))
    np.testing.assert_array_equal(np.rint(io.read_image(path)[0, :, 0] * 255), [0, 64, 255])


def _filtered_scanlines(rows, kind, bytes_per_pixel):
    """PNG filter `kind` applied to [H, stride] bytes, written from the spec (encoder side)."""
    rows = rows.astype(np.int64)
    above = np.vstack([np.zeros_like(rows[:1]), rows[:-1]])
    left = np.hstack([np.zeros_like(rows[:, :bytes_per_pixel]), rows[:, :-bytes_per_pixel]])
    corner = np.hstack([np.zeros_like(above[:, :bytes_per_pixel]), above[:, :-bytes_per_pixel]])
    if kind == 0:
        predictor = np.zeros_like(rows)
    elif kind == 1:
        predictor = left
    elif kind == 2:
        predictor = above
    elif kind == 3:
        predictor = (left + above) // 2
    else:
        estimate = left + above - corner
        to_left, to_up, to_corner = (np.abs(estimate - v) for v in (left, above, corner))
        predictor = np.where(
            (to_left <= to_up) & (to_left <= to_corner),
            left,
            np.where(to_up <= to_corner, above, corner),
        )
    return ((rows - predictor) % 256).astype(np.uint8)


@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("filter_kind", [0, 1, 2, 3, 4])
def test_png_decoder_undoes_each_filter(tmp_path, bits, filter_kind):
    height, width, channels = 5, 6, 3
    dtype = ">u2" if bits == 16 else np.uint8
    pixels = np.random.default_rng(filter_kind).integers(0, 2**bits, (height, width, channels))
    rows = pixels.astype(dtype).view(np.uint8).reshape(height, -1)
    scanlines = _filtered_scanlines(rows, filter_kind, channels * bits // 8)
    raw = np.hstack([np.full((height, 1), filter_kind, np.uint8), scanlines]).tobytes()

    def chunk(kind, data):
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    header = struct.pack(">IIBBBBB", width, height, bits, 2, 0, 0, 0)
    path = tmp_path / "filtered.png"
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )
    np.testing.assert_array_equal(np.rint(io.read_image(path) * (2**bits - 1)), pixels)
    if bits == 8:  # Pillow decodes the same file independently
        np.testing.assert_array_equal(np.asarray(Image.open(path)), pixels)


def test_jpeg_reads_as_unit_range_rgb(tmp_path):
    path = tmp_path / "photo.jpg"
    Image.fromarray((_random_image((16, 24, 3)) * 255).astype(np.uint8)).save(path, quality=95)
    image = io.read_image(path)
    assert image.shape == (16, 24, 3) and image.dtype == np.float32
    assert 0.0 <= image.min() and image.max() <= 1.0


def test_read_image_channel_conversion(tmp_path):
    grey, rgba = tmp_path / "grey.png", tmp_path / "rgba.png"
    io.write_png(grey, _random_image((4, 5, 1)))
    io.write_png(rgba, _random_image((4, 5, 4)))
    as_rgb = io.read_image(grey, channels=3)
    assert as_rgb.shape == (4, 5, 3)
    np.testing.assert_array_equal(as_rgb[..., 0], as_rgb[..., 2])
    np.testing.assert_array_equal(io.read_image(rgba, channels=3), io.read_image(rgba)[..., :3])
    _assert_input_error(rgba, lambda: io.read_image(rgba, channels=1), "4 channels")


# --------------------------------------------------------------------------------------- headers


def test_read_header_png_and_exr(tmp_path):
    for bits, channels in ((8, 1), (8, 3), (16, 3), (16, 2), (8, 4)):
        path = tmp_path / f"h{bits}_{channels}.png"
        io.write_png(path, np.zeros((3, 5, channels)), bits=bits)
        assert io.read_header(path) == io.ImageHeader(3, 5, channels, f"png{bits}")
    io.write_exr(tmp_path / "env.exr", np.zeros((4, 8, 3)))
    assert io.read_header(tmp_path / "env.exr") == io.ImageHeader(4, 8, 3, "exr")
    io.write_exr(tmp_path / "grey.exr", np.zeros((2, 3, 1)))
    assert io.read_header(tmp_path / "grey.exr") == io.ImageHeader(2, 3, 1, "exr")


def _png_with_ihdr(path, width, height, bits=8, colour_type=2):
    """A PNG whose IHDR claims width x height, followed by a tiny (inconsistent) body."""

    def chunk(kind, data):
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    header = struct.pack(">IIBBBBB", width, height, bits, colour_type, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\x00" * 16))
        + chunk(b"IEND", b"")
    )


def test_huge_header_is_refused_before_decoding(tmp_path):
    path = tmp_path / "huge.png"
    _png_with_ihdr(path, 50000, 50000)
    _assert_input_error(path, lambda: io.read_header(path), "50000x50000")
    _assert_input_error(path, lambda: io.read_image(path), "50000x50000")
    _assert_input_error(path, lambda: io.read_mask(path), "50000x50000")


def test_header_errors(tmp_path):
    good = tmp_path / "good.png"
    io.write_png(good, _random_image((8, 8, 3)))
    cut = tmp_path / "cut.png"
    cut.write_bytes(good.read_bytes()[:-4])
    _assert_input_error(cut, lambda: io.read_header(cut), "IEND")
    bad_crc = tmp_path / "crc.png"
    blob = bytearray(good.read_bytes())
    blob[20] ^= 1  # inside IHDR's width
    bad_crc.write_bytes(bytes(blob))
    _assert_input_error(bad_crc, lambda: io.read_header(bad_crc), "IHDR checksum")
    _assert_input_error(bad_crc, lambda: io.read_image(bad_crc), "IHDR checksum")
    text = tmp_path / "text.png"
    text.write_text("not a png")
    _assert_input_error(text, lambda: io.read_header(text), "signature")
    palette = tmp_path / "palette.png"
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).convert("P").save(palette)
    _assert_input_error(palette, lambda: io.read_header(palette), "palette")
    jpeg = tmp_path / "photo.jpg"
    _assert_input_error(jpeg, lambda: io.read_header(jpeg), "not a PNG or EXR")
    missing = tmp_path / "missing.exr"
    _assert_input_error(missing, lambda: io.read_header(missing), "EXR")


# ------------------------------------------------------------------------------------- bad files


def test_missing_file_errors(tmp_path):
    path = tmp_path / "nowhere.png"
    for read in (io.read_image, io.read_exr, io.read_mask, lambda p: io.read_map(p, "normal")):
        _assert_input_error(path, lambda read=read: read(path), "no such file")


@pytest.mark.parametrize("bits", [8, 16])
def test_truncated_png_errors(tmp_path, bits):
    path = tmp_path / f"cut{bits}.png"
    io.write_png(path, _random_image((32, 32, 3)), bits=bits)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    _assert_input_error(path, lambda: io.read_image(path))


def test_truncated_exr_errors(tmp_path):
    path = tmp_path / "cut.exr"
    io.write_exr(path, _random_image((64, 64, 3)))
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.8)])
    _assert_input_error(path, lambda: io.read_exr(path), "EXR")


def test_corrupt_png_pixel_data_errors(tmp_path):
    path = tmp_path / "corrupt.png"
    io.write_png(path, _random_image((32, 32, 3)), bits=16)
    blob = bytearray(path.read_bytes())
    middle = len(blob) // 2
    blob[middle : middle + 64] = bytes(64)  # zeroes inside the compressed pixel data
    path.write_bytes(bytes(blob))
    _assert_input_error(path, lambda: io.read_image(path), "PNG")


@pytest.mark.parametrize("name", ["notes.png", "notes.jpg", "notes.exr"])
def test_text_file_with_image_suffix_errors(tmp_path, name):
    path = tmp_path / name
    path.write_text("this is not an image\n")
    _assert_input_error(path, lambda: io.read_image(path))


def test_wrong_channels_errors(tmp_path):
    grey, colour = tmp_path / "grey.png", tmp_path / "colour.png"
    io.write_png(grey, _random_image((8, 8, 1)))
    io.write_png(colour, _random_image((8, 8, 3)))
    _assert_input_error(grey, lambda: io.read_map(grey, "normal"), "3 channels")
    _assert_input_error(colour, lambda: io.read_map(colour, "roughness"), "1 channel")
    _assert_input_error(colour, lambda: io.write_map(colour, _random_image((8, 8, 1)), "diffuse"))
    _assert_input_error(colour, lambda: io.write_exr(colour, _random_image((8, 8, 2))), "channels")


def test_wrong_size_errors(tmp_path):
    path = tmp_path / "normal.png"
    io.write_map(path, _random_image((8, 6, 3)), "normal")
    _assert_input_error(path, lambda: io.read_map(path, "normal", expected_size=(8, 8)), "8x6")
    _assert_input_error(path, lambda: io.read_mask(path, expected_size=(6, 8)), "8x6")


def test_unsupported_bit_depth_and_kind_errors(tmp_path):
    path = tmp_path / "deep.png"
    _assert_input_error(path, lambda: io.write_png(path, _random_image((4, 4)), bits=12), "12")
    float_tiff = tmp_path / "deep.tif"
    Image.fromarray(_random_image((4, 4))).save(float_tiff)  # 32-bit float pixels
    _assert_input_error(float_tiff, lambda: io.read_image(float_tiff), "bit depth")
    with pytest.raises(InputError, match="unknown map kind"):
        io.map_channels("albedo")


# ------------------------------------------------------------------------------------- encodings


def test_normal_encoding_round_trip_and_zero_safety():
    normal = np.random.default_rng(0).normal(size=(50, 3))
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    encoded = schema.encode_normal(normal.astype(np.float32))
    assert encoded.min() >= 0.0 and encoded.max() <= 1.0
    np.testing.assert_allclose(schema.decode_normal(encoded), normal, atol=1e-6)
    np.testing.assert_array_equal(schema.encode_normal(np.array([0.0, 0.0, 1.0])), [0.5, 0.5, 1.0])
    zero = schema.decode_normal(np.full((2, 3), 0.5, np.float32))
    np.testing.assert_array_equal(zero, np.zeros((2, 3)))
    # An 8-bit stored normal is not unit length; decoding renormalises it.
    np.testing.assert_allclose(
        np.linalg.norm(schema.decode_normal(np.array([0.2, 0.7, 0.9], np.float32)), axis=-1),
        1.0,
        rtol=1e-6,
    )


def test_srgb_albedo_encoding_matches_iec_61966_2_1():
    linear = np.array([0.0, 0.0031308, 0.18, 0.5, 1.0, 1.5, -0.2], np.float64)
    # Closed form of the piecewise curve, computed here in float64.
    clamped = np.clip(linear, 0.0, 1.0)
    expected = np.where(clamped <= 0.0031308, 12.92 * clamped, 1.055 * clamped ** (1 / 2.4) - 0.055)
    np.testing.assert_allclose(io.encode_albedo(linear), expected, atol=2e-6)
    assert abs(float(io.encode_albedo(0.5)) - 0.735356983) < 2e-6
    values = np.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose(io.decode_albedo(io.encode_albedo(values)), values, atol=2e-6)


def test_map_round_trip_png_and_exr(tmp_path):
    diffuse = _random_image((6, 5, 3))
    roughness = _random_image((6, 5, 1), seed=1)
    io.write_map(tmp_path / "diffuse.exr", diffuse, "diffuse")
    np.testing.assert_array_equal(io.read_map(tmp_path / "diffuse.exr", "diffuse"), diffuse)
    io.write_map(tmp_path / "roughness.png", roughness, "hm_roughness", bits=16)
    back = io.read_map(tmp_path / "roughness.png", "hm_roughness", expected_size=(6, 5))
    assert back.shape == (6, 5, 1) and np.abs(back - roughness).max() <= 0.5 / 65535 + 1e-7
    # A scalar map saved as grey-in-RGB is accepted; a grey photo becomes three channels.
    io.write_png(tmp_path / "grey_rgb.png", np.repeat(roughness, 3, axis=-1))
    assert io.read_map(tmp_path / "grey_rgb.png", "specular").shape == (6, 5, 1)
    assert io.read_map(tmp_path / "roughness.png", "image").shape == (6, 5, 3)
    assert io.map_channels("afhr_diffuse") == 3 and io.map_channels("relit_real_2") == 3


def test_read_mask_rules(tmp_path):
    soft = np.zeros((4, 6, 1), np.float32)
    soft[1:3, 2:5] = 1.0
    soft[0, 0] = 0.4
    io.write_png(tmp_path / "grey.png", soft)
    np.testing.assert_allclose(io.read_mask(tmp_path / "grey.png"), np.rint(soft * 255) / 255)
    rgba = np.concatenate([np.ones((4, 6, 3), np.float32), soft], axis=-1)  # alpha carries the mask
    io.write_png(tmp_path / "rgba.png", rgba)
    np.testing.assert_allclose(io.read_mask(tmp_path / "rgba.png"), np.rint(soft * 255) / 255)
    label = np.zeros((4, 6, 3), np.float32)
    label[..., 1] = soft[..., 0]  # any non-black channel is foreground
    io.write_png(tmp_path / "label.png", label)
    binary = io.read_mask(tmp_path / "label.png", threshold=0.5)
    np.testing.assert_array_equal(binary, (soft >= 0.5).astype(np.float32))
    assert binary.shape == (4, 6, 1) and binary.dtype == np.float32


# ----------------------------------------------------------------------------------- image kinds
# Every kind of file Pillow writes comes in as the right grey / grey+alpha / RGB / RGBA, upright;
# the references are Pillow's own decoding, conversion and EXIF transpose of the same file.

HEIGHT, WIDTH = 16, 24  # stored size of the files below (not square: a wrong turn shows)


def _photo(seed=0):
    """[16, 24, 3] uint8: smooth colour ramps plus a little noise (JPEG keeps it close)."""
    rows, columns = np.mgrid[0:HEIGHT, 0:WIDTH]
    ramps = np.stack([columns / WIDTH, rows / HEIGHT, 1 - columns / WIDTH], axis=-1) * 200 + 20
    noise = np.random.default_rng(seed).integers(-20, 21, ramps.shape)
    return np.clip(ramps + noise, 0, 255).astype(np.uint8)


def _alpha(seed=1):
    """[16, 24] uint8 alpha: a transparent left third, opaque right, soft values between."""
    alpha = np.full((HEIGHT, WIDTH), 255, np.uint8)
    alpha[:, : WIDTH // 3] = 0
    alpha[:, WIDTH // 3 : WIDTH // 2] = np.random.default_rng(seed).integers(1, 255, (HEIGHT, 4))
    return alpha


KEY = (0, 255, 0)  # the transparent colour of an RGB PNG with tRNS


def _keyed():
    """`_photo` with its left third the key colour KEY."""
    photo = _photo()
    photo[:, : WIDTH // 3] = KEY
    return photo


def _palette(transparent):
    """A 16-colour palette image of `_photo`; index 0 transparent when asked."""
    image = Image.fromarray(_photo()).quantize(16)
    if transparent:
        image.info["transparency"] = 0
    return image


def _exif(orientation):
    exif = Image.Exif()
    exif[0x0112] = orientation
    return exif.tobytes()


def _pillow_reference(path, mode):
    """Pillow's own reading of `path`: EXIF-transposed, converted to `mode`, in [0, 1]."""
    with Image.open(path) as image:
        upright = ImageOps.exif_transpose(image).convert(mode)
        pixels = np.asarray(upright, np.float64)
    return pixels / (65535.0 if mode.startswith("I") else 255.0)


def _write_png16(path, pixels):
    """A 16-bit PNG of uint16 `pixels` ([H, W] grey or [H, W, C]), encoded by libpng."""
    path.write_bytes(imagecodecs.png_encode(pixels))


def _grey16():
    return np.random.default_rng(7).integers(0, 65536, (HEIGHT, WIDTH)).astype(np.uint16)


def _rgb16(channels=3):
    shape = (HEIGHT, WIDTH, channels)
    return np.random.default_rng(channels).integers(0, 65536, shape).astype(np.uint16)


# (file name, how it is written, writer(path)) for the table of docs/predict.md.
IMAGE_KINDS = [
    ("rgb.jpg", "JPEG", lambda p: Image.fromarray(_photo()).save(p, quality=95)),
    (
        "cmyk.jpg",
        "JPEG, CMYK (Adobe, inverted, as Photoshop saves it)",
        lambda p: Image.fromarray(_photo()).convert("CMYK").save(p, quality=95),
    ),
    ("cmyk.tif", "TIFF, CMYK", lambda p: Image.fromarray(_photo()).convert("CMYK").save(p)),
    ("grey.jpg", "JPEG, grey", lambda p: Image.fromarray(_photo()[..., 1]).save(p)),
    ("grey.png", "PNG, 8-bit grey", lambda p: Image.fromarray(_photo()[..., 1]).save(p)),
    ("grey16.png", "PNG, 16-bit grey", lambda p: _write_png16(p, _grey16())),
    ("grey16.tif", "TIFF, 16-bit grey", lambda p: Image.fromarray(_grey16()).save(p)),
    ("grey16.pgm", "PGM, 16-bit (maxval 65535)", lambda p: Image.fromarray(_grey16()).save(p)),
    (
        "bilevel.png",
        "PNG, 1-bit",
        lambda p: Image.fromarray(_photo()[..., 0] > 128).convert("1").save(p),
    ),
    (
        "bilevel.bmp",
        "BMP, 1-bit",
        lambda p: Image.fromarray(_photo()[..., 0] > 128).convert("1").save(p),
    ),
    (
        "grey_alpha.png",
        "PNG, grey + alpha",
        lambda p: Image.fromarray(np.dstack([_photo()[..., 1], _alpha()]), "LA").save(p),
    ),
    (
        "grey_alpha.tif",
        "TIFF, grey + alpha",
        lambda p: Image.fromarray(np.dstack([_photo()[..., 1], _alpha()]), "LA").save(p),
    ),
    ("palette.png", "PNG, 16-colour palette", lambda p: _palette(False).save(p)),
    (
        "palette_trns.png",
        "PNG, palette, index 0 transparent (tRNS)",
        lambda p: _palette(True).save(p, transparency=0),
    ),
    ("palette.gif", "GIF", lambda p: _palette(False).save(p)),
    (
        "palette_trns.gif",
        "GIF, index 0 transparent",
        lambda p: _palette(True).save(p, transparency=0),
    ),
    ("rgb.png", "PNG, 8-bit RGB", lambda p: Image.fromarray(_photo()).save(p)),
    (
        "rgb_trns.png",
        "PNG, RGB, one colour transparent (tRNS)",
        lambda p: Image.fromarray(_keyed()).save(p, transparency=KEY),
    ),
    (
        "rgba.png",
        "PNG, 8-bit RGBA",
        lambda p: Image.fromarray(np.dstack([_photo(), _alpha()])).save(p),
    ),
    ("rgb16.png", "PNG, 16-bit RGB", lambda p: _write_png16(p, _rgb16(3))),
    ("rgba16.png", "PNG, 16-bit RGBA", lambda p: _write_png16(p, _rgb16(4))),
    ("rgb16.tif", "TIFF, 16-bit RGB", lambda p: p.write_bytes(imagecodecs.tiff_encode(_rgb16(3)))),
    ("rgb.bmp", "BMP", lambda p: Image.fromarray(_photo()).save(p)),
    (
        "rgba.webp",
        "WebP, lossless RGBA",
        lambda p: Image.fromarray(np.dstack([_photo(), _alpha()])).save(
            p, lossless=True, exact=True
        ),
    ),
    (
        "rgba.tga",
        "TGA, RGBA",
        lambda p: Image.fromarray(np.dstack([_photo(), _alpha()])).save(p),
    ),
    (
        "exif6.jpg",
        "JPEG, EXIF orientation 6 (turn 90° clockwise)",
        lambda p: Image.fromarray(_photo()).save(p, quality=95, exif=_exif(6)),
    ),
    (
        "exif3.jpg",
        "JPEG, EXIF orientation 3 (upside down)",
        lambda p: Image.fromarray(_photo()).save(p, quality=95, exif=_exif(3)),
    ),
    (
        "exif8.png",
        "PNG, eXIf orientation 8 (turn 90° counter-clockwise)",
        lambda p: Image.fromarray(_photo()).save(p, exif=_exif(8)),
    ),
    (
        "float.tif",
        "TIFF, 32-bit float grey",
        lambda p: Image.fromarray(_photo()[..., 0].astype(np.float32) / 255).save(p),
    ),
    (
        "int32.tif",
        "TIFF, 32-bit integer grey",
        lambda p: Image.fromarray(_photo()[..., 0].astype(np.int32) * 1000).save(p),
    ),
    ("lab.tif", "TIFF, CIELAB", lambda p: Image.fromarray(_photo()).convert("LAB").save(p)),
    (
        "animated.gif",
        "GIF, 2 frames",
        lambda p: _palette(False).save(
            p, save_all=True, append_images=[_palette(False).rotate(90)]
        ),
    ),
]
KINDS = {name: write for name, _, write in IMAGE_KINDS}


def _kind(tmp_path, name):
    path = tmp_path / name
    KINDS[name](path)
    return path


@pytest.mark.parametrize("name", ["cmyk.jpg", "cmyk.tif"])
def test_cmyk_reads_as_pillows_rgb(tmp_path, name):
    """C, M, Y are not R, G, B and K is not alpha: the image is Pillow's convert("RGB")."""
    path = _kind(tmp_path, name)
    image = io.read_image(path)
    assert image.shape == (HEIGHT, WIDTH, 3)
    np.testing.assert_allclose(image, _pillow_reference(path, "RGB"), atol=1e-7)
    # Pillow's CMYK is 255 - RGB with K = 0, so the picture is the one written (JPEG: nearly).
    error = np.abs(image * 255 - _photo()).mean()
    assert error == 0 if name.endswith(".tif") else error < 3
    predicted, mask = predict.photo_and_mask(path, warn=lambda message: None)
    assert predicted.shape == (HEIGHT, WIDTH, 3) and np.all(mask == 1)  # no alpha: whole frame


@pytest.mark.parametrize(
    ("name", "mode"),
    [
        ("palette.png", "RGB"),
        ("palette.gif", "RGB"),
        ("palette_trns.png", "RGBA"),
        ("palette_trns.gif", "RGBA"),
        ("rgb_trns.png", "RGBA"),
        ("grey.jpg", "L"),
        ("grey.png", "L"),
        ("bilevel.png", "L"),
        ("bilevel.bmp", "L"),
        ("grey_alpha.png", "LA"),
        ("grey_alpha.tif", "LA"),
        ("grey16.tif", "I;16"),
        ("grey16.pgm", "I"),
        ("rgb.bmp", "RGB"),
        ("rgba.webp", "RGBA"),
        ("rgba.tga", "RGBA"),
        ("rgba.png", "RGBA"),
    ],
)
def test_each_kind_reads_as_pillow_converts_it(tmp_path, name, mode):
    path = _kind(tmp_path, name)
    image = io.read_image(path)
    expected = _pillow_reference(path, mode)
    expected = expected[..., None] if expected.ndim == 2 else expected
    assert image.shape == expected.shape and image.dtype == np.float32
    np.testing.assert_allclose(image, expected, atol=1e-7)
    if mode in ("RGBA", "LA"):  # the transparent pixels are the ones the file says
        assert 0 < np.mean(image[..., -1] == 0) < 1


def test_a_png_named_jpg_is_still_read_by_libpng(tmp_path):
    path = tmp_path / "really_a_png.jpg"
    _write_png16(path, _rgb16(3))
    np.testing.assert_array_equal(np.rint(io.read_image(path) * 65535.0), _rgb16(3))


def test_16_bit_files_keep_16_bits(tmp_path):
    for name, stored in (
        ("grey16.png", _grey16()[..., None]),
        ("grey16.tif", _grey16()[..., None]),
        ("grey16.pgm", _grey16()[..., None]),
        ("rgb16.png", _rgb16(3)),
        ("rgba16.png", _rgb16(4)),
        ("rgb16.tif", _rgb16(3)),
    ):
        image = io.read_image(_kind(tmp_path, name))
        np.testing.assert_array_equal(np.rint(image * 65535.0), stored, err_msg=name)


@pytest.mark.parametrize("orientation", range(1, 9))
@pytest.mark.parametrize("suffix", [".jpg", ".png", ".tif", ".webp"])
def test_exif_orientation_turns_the_image_as_the_camera_says(tmp_path, orientation, suffix):
    path = tmp_path / f"oriented{suffix}"
    picture = Image.fromarray(_photo())
    if suffix == ".tif":
        picture.save(path, tiffinfo={0x0112: orientation})
    else:
        options = {".jpg": {"quality": 95}, ".webp": {"lossless": True}}.get(suffix, {})
        picture.save(path, exif=_exif(orientation), **options)
    image = io.read_image(path)
    expected = _pillow_reference(path, "RGB")
    turned = orientation >= 5
    assert image.shape == ((WIDTH, HEIGHT, 3) if turned else (HEIGHT, WIDTH, 3))
    np.testing.assert_allclose(image, expected, atol=1e-7)
    if suffix != ".jpg":  # lossless: the stored pixels, moved
        assert sorted(map(tuple, np.rint(image * 255).reshape(-1, 3))) == sorted(
            map(tuple, _photo().reshape(-1, 3))
        )
    # A mask written upright beside it fits the upright photo.
    mask = tmp_path / "mask.png"
    io.write_png(mask, np.ones(image.shape[:2]))
    predicted, _ = predict.photo_and_mask(path, mask)
    assert predicted.shape == image.shape


@pytest.mark.parametrize("orientation", [3, 6, 7])
def test_a_16_bit_tiff_is_turned_too(tmp_path, orientation):
    """16-bit RGB TIFFs are decoded by libtiff (Pillow keeps 8 bits): the same turn as Pillow's."""
    path = tmp_path / "oriented16.tif"
    tifffile.imwrite(path, _rgb16(3), photometric="rgb", extratags=[(0x0112, "H", 1, orientation)])
    image = io.read_image(path)
    # Pillow's own reading keeps the high byte of each sample, turned by its exif_transpose.
    np.testing.assert_allclose(image, _pillow_reference(path, "RGB"), atol=1 / 255 + 1e-6)
    assert len(np.unique(np.rint(image * 65535))) > 256  # and all 16 bits are there


@pytest.mark.parametrize(
    ("name", "fragment"),
    [
        ("float.tif", "mode F"),
        ("int32.tif", "mode I"),
        ("lab.tif", "mode LAB"),
        ("animated.gif", "2 frames"),
    ],
)
def test_other_kinds_are_one_line_errors_naming_the_mode(tmp_path, name, fragment):
    path = _kind(tmp_path, name)
    _assert_input_error(path, lambda: io.read_image(path), fragment)
    _assert_input_error(path, lambda: predict.photo_and_mask(path), fragment)


def _channels_name(image):
    return {1: "grey", 2: "grey + alpha", 3: "RGB", 4: "RGBA"}[image.shape[-1]]


def _bits(image):
    on_8_bit_grid = np.array_equal((np.rint(image * 255.0) / 255.0).astype(np.float32), image)
    return "8-bit" if on_8_bit_grid else "16-bit"


def image_kinds_table(folder):
    """The markdown table of docs/predict.md: each kind written into `folder` and read back."""
    lines = [
        "| file | written as | Pillow mode | stored H x W | `io.read_image` gives "
        "| `hafmat predict` uses |",
        "|---|---|---|---|---|---|",
    ]
    for name, written_as, write in IMAGE_KINDS:
        path = folder / name
        write(path)
        with Image.open(path) as image:
            mode, (width, height) = image.mode, image.size
        warned = []
        try:
            image = io.read_image(path)
        except InputError as error:
            message = str(error).replace(f"{folder}/", "")
            gives, uses = f"error: {message}", "the same error"
        else:
            gives = f"{_channels_name(image)}, {_bits(image)}, {image.shape[0]} x {image.shape[1]}"
            try:
                photo, mask = predict.photo_and_mask(path, warn=warned.append)
            except InputError as error:
                uses = "error: " + str(error).replace(f"{folder}/", "")
            else:
                source = "grey repeated" if image.shape[-1] in (1, 2) else "RGB"
                where = "whole frame (warns)" if warned else f"alpha > 0.5 ({mask.mean():.0%})"
                uses = f"{source}; mask: {where}"
                assert photo.shape == (*image.shape[:2], 3)
        lines.append(
            f"| `{name}` | {written_as} | {mode} | {height} x {width} | {gives} | {uses} |"
        )
    return "\n".join(lines) + "\n"


def test_the_image_kinds_table_is_the_one_in_docs_predict(tmp_path):
    """docs/predict.md ("Which images predict reads") shows what this table says, as it is."""
    table = image_kinds_table(tmp_path)
    docs = (ROOT / "docs" / "predict.md").read_text()
    assert table in docs, "docs/predict.md needs this table (paste it):\n" + table
