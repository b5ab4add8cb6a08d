"""Inference plumbing: fitting photos of any size to the model and back, guidance lookup, errors."""

import json

import numpy as np
import pytest

from hafmat_jax import config, io, predict, schema
from hafmat_jax.errors import InputError


@pytest.mark.parametrize("size", [(512, 512), (300, 200), (97, 640), (128, 129)])
def test_layout_fits_multiples_of_128_and_keeps_aspect(size):
    layout = predict.plan_layout(*size, resolution=256)
    assert layout.canvas_height % 128 == 0 and layout.canvas_width % 128 == 0
    assert max(layout.scaled_height, layout.scaled_width) == 256
    assert layout.scaled_height / layout.scaled_width == pytest.approx(size[0] / size[1], rel=0.02)
    assert 0 <= layout.top and layout.top + layout.scaled_height <= layout.canvas_height
    assert 0 <= layout.left and layout.left + layout.scaled_width <= layout.canvas_width


def test_canvas_round_trip_restores_a_smooth_image():
    h, w = 90, 150
    yy, xx = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    image = np.stack([yy, xx, 0.5 * (yy + xx)], axis=-1).astype(np.float32)
    layout = predict.plan_layout(h, w, resolution=128)
    canvas = predict.to_canvas(image, layout)
    assert canvas.shape == (128, 128, 3)
    assert np.all(canvas[: layout.top] == 0)  # padding is empty
    back = predict.from_canvas(canvas, layout)
    assert back.shape == image.shape
    assert np.abs(back - image)[2:-2, 2:-2].max() < 0.02


def test_tiny_images_and_bad_resolutions_are_input_errors():
    with pytest.raises(InputError, match="1x1"):
        predict.plan_layout(1, 1, resolution=128)
    with pytest.raises(InputError, match="multiple of 128"):
        predict.plan_layout(64, 64, resolution=100)


def test_missing_guidance_names_components_and_ablations(tmp_path):
    cfg = config.preset("tiny")
    (tmp_path / "pnor.png").write_bytes(b"")  # present (content is not read before the check)
    with pytest.raises(InputError) as excinfo:
        predict.load_guidance(tmp_path, cfg, (32, 32))
    message = str(excinfo.value)
    assert "densepose" in message and "hm_normal" in message
    assert "pnor," not in message.split("configs")[0]  # present components are not called missing
    assert "wo_pguid" in message and "\n" not in message


def test_image_only_guidance_needs_no_folder():
    cfg = config.ablation(config.preset("tiny"), "wo_pguid")
    assert predict.load_guidance(None, cfg, (32, 32)) == {}


# --------------------------------------------------------------------------------------------------
# Writing a prediction: one consistent folder, maps zero outside the mask


SIZE = (12, 16)


def _prediction(seed=0):
    """A photo, a soft-edged mask and five random maps in stored encodings, at SIZE."""
    rng = np.random.default_rng(seed)
    image = rng.random((*SIZE, 3)).astype(np.float32)
    mask = np.zeros((*SIZE, 1), np.float32)
    mask[2:10, 3:13] = 1.0
    mask[2, 3:13] = 0.4  # a soft edge below the threshold counts as background
    normal = rng.normal(size=(*SIZE, 3)) + np.array([0.0, 0.0, 2.0])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    maps = {"normal": ((normal + 1) / 2).astype(np.float32)}
    for name, channels in schema.MAP_CHANNELS.items():
        if name != "normal":
            maps[name] = rng.uniform(0.2, 0.9, (*SIZE, channels)).astype(np.float32)
    return image, mask, maps


def _files(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _siblings(folder):
    return sorted(p.name for p in folder.parent.iterdir())


@pytest.fixture(scope="module")
def light_fit():
    image, mask, maps = _prediction()
    return predict.fit_light(maps, image, mask, fit_size=16, refine_steps=1)


@pytest.mark.slow
def test_maps_are_zero_outside_the_mask_and_the_mask_is_written(tmp_path):
    image, mask, maps = _prediction()
    out = tmp_path / "pred"
    written = predict.write_prediction(out, image, mask, maps)
    assert all(path.is_file() and path.parent == out for path in written)
    (tmp_path / "reference").mkdir()  # the swapped-in folder has the permissions mkdir gives
    assert out.stat().st_mode == (tmp_path / "reference").stat().st_mode
    inside = mask > 0.5
    stored_mask = io.read_image(out / "mask.png")
    np.testing.assert_array_equal(stored_mask, inside.astype(np.float32))
    for name in schema.MAP_NAMES:
        png = io.read_image(out / f"{name}.png")
        assert np.all(png[~inside[..., 0]] == 0), name
        np.testing.assert_allclose(png[inside[..., 0]], maps[name][inside[..., 0]], atol=0.5 / 255)
        exr = io.read_exr(out / f"{name}.exr")
        assert np.all(exr[~inside[..., 0]] == 0), name
    record = json.loads((out / "prediction.json").read_text())
    assert record["format"] == predict.PREDICTION_FORMAT
    assert sorted([*record["files"], "prediction.json"]) == _files(out)

    back, back_mask = predict.read_material_maps(out)
    np.testing.assert_array_equal(back_mask, inside.astype(np.float32))
    for name in schema.MAP_NAMES:
        np.testing.assert_allclose(back[name], io.read_image(out / f"{name}.png"))
    # Without mask.png the mask is where the stored normal is non-zero (the dataset convention).
    (out / "mask.png").unlink()
    _, derived = predict.read_material_maps(out)
    np.testing.assert_array_equal(derived, inside.astype(np.float32))


@pytest.mark.slow
def test_rerun_leaves_no_stale_files(tmp_path, light_fit):
    image, mask, maps = _prediction()
    out = tmp_path / "pred"
    predict.write_prediction(out, image, mask, maps, light_fit=light_fit)
    with_light = _files(out)
    assert {"light.json", "light.exr", "rerender.png", "rerender_refined.png"} <= set(with_light)
    assert "refined/diffuse.png" in with_light and "refined/mask.png" in with_light
    refined = io.read_image(out / "refined" / "roughness.png")
    assert np.all(refined[mask[..., 0] <= 0.5] == 0)

    _, _, other_maps = _prediction(seed=1)
    predict.write_prediction(out, image, mask, other_maps, overwrite=True)
    plain = _files(out)
    assert not {"light.json", "light.exr", "rerender.png", "refined"} & set(plain)
    assert set(plain) < set(with_light)
    np.testing.assert_allclose(
        io.read_image(out / "sss.png"), other_maps["sss"] * (mask > 0.5), atol=0.5 / 255
    )
    assert _siblings(out) == ["pred"]  # no temporary or old folder is left behind


def test_non_empty_folders_are_refused_and_left_intact(tmp_path):
    image, mask, maps = _prediction()
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("precious")
    for overwrite in (False, True):
        with pytest.raises(InputError) as caught:
            predict.write_prediction(foreign, image, mask, maps, overwrite=overwrite)
        message = str(caught.value)
        assert str(foreign) in message and "--overwrite" in message and "\n" not in message
    assert _files(foreign) == ["thesis.tex"] and (foreign / "thesis.tex").read_text() == "precious"

    previous = tmp_path / "pred"
    predict.write_prediction(previous, image, mask, maps)
    before = {name: (previous / name).read_bytes() for name in _files(previous)}
    _, _, other_maps = _prediction(seed=1)
    with pytest.raises(InputError, match=r"pass --overwrite"):
        predict.write_prediction(previous, image, mask, other_maps)
    assert {name: (previous / name).read_bytes() for name in _files(previous)} == before

    empty = tmp_path / "empty"
    empty.mkdir()
    predict.write_prediction(empty, image, mask, maps)  # an empty folder is fine
    assert (empty / "prediction.json").is_file()
    assert _siblings(previous) == ["empty", "notes", "pred"]


def test_a_failed_write_keeps_the_previous_prediction(tmp_path, monkeypatch):
    image, mask, maps = _prediction()
    out = tmp_path / "pred"
    predict.write_prediction(out, image, mask, maps)
    before = {name: (out / name).read_bytes() for name in _files(out)}

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(predict.io, "write_exr", disk_full)
    _, _, other_maps = _prediction(seed=1)
    with pytest.raises(OSError, match="No space"):
        predict.write_prediction(out, image, mask, other_maps, overwrite=True)
    assert {name: (out / name).read_bytes() for name in _files(out)} == before
    assert _siblings(out) == ["pred"]


def _random_prediction(size, seed=0):
    """A photo, a mask and five maps in stored encodings at `size`, zero outside the mask."""
    rng = np.random.default_rng(seed)
    image = rng.random((*size, 3)).astype(np.float32)
    mask = np.zeros((*size, 1), np.float32)
    mask[size[0] // 8 : -size[0] // 8, size[1] // 8 : -size[1] // 8] = 1.0
    maps = {"normal": np.broadcast_to(np.float32([0.5, 0.5, 1.0]), (*size, 3)).copy()}
    for name, channels in schema.MAP_CHANNELS.items():
        if name != "normal":
            maps[name] = rng.uniform(0.2, 0.9, (*size, channels)).astype(np.float32)
    return image, mask, maps


@pytest.mark.parametrize(
    ("size", "cell"), [((20, 20), (140, 140)), ((96, 128), (96, 128)), ((750, 1000), (384, 512))]
)
def test_sheet_cells_are_enlarged_for_tiny_photos_and_shrunk_for_large_ones(tmp_path, size, cell):
    from hafmat_jax import figures

    assert figures.display_size(*size) == cell
    image, mask, maps = _random_prediction(size)
    predict.write_prediction(tmp_path / "pred", image, mask, maps)
    sheet = io.read_image(tmp_path / "pred" / predict.SHEET)
    columns = 8  # input, mask, N, D, R, S, SSS, relit point
    assert columns * cell[1] < sheet.shape[1] <= columns * (cell[1] + 4) + 4
    assert cell[0] < sheet.shape[0] < cell[0] + 120  # labels, colour bars and the notes
    assert io.read_image(tmp_path / "pred" / "normal.png").shape == (*size, 3)


def test_the_photo_is_brought_to_the_maps_size_and_the_sizes_are_recorded(tmp_path):
    image, mask, _ = _random_prediction((300, 400))
    _, _, maps = _random_prediction((96, 128))
    layout = predict.plan_layout(300, 400, resolution=128)
    assert predict.model_size(layout) == (96, 128)
    predict.write_prediction(tmp_path / "pred", image, mask, maps, layout=layout)
    assert io.read_image(tmp_path / "pred" / "mask.png").shape == (96, 128, 1)
    record = json.loads((tmp_path / "pred" / predict.PREDICTION_FILE).read_text())
    assert record["sizes"] == {"photo": [300, 400], "model": [96, 128], "maps": [96, 128]}
    assert record["size_note"] == predict.size_note(layout, (96, 128))
    assert "96x128, the model's resolution for this 300x400 photo" in record["size_note"]
    upsampled = predict.size_note(layout, (300, 400))
    assert upsampled.startswith("maps upsampled 3.12x (bilinear) from the model's 96x128")


def test_resample_keeps_range_and_values_one_channel_at_a_time():
    rng = np.random.default_rng(3)
    image = rng.random((60, 90, 4)).astype(np.float32)
    small = predict.resample(image, (20, 30))
    assert small.shape == (20, 30, 4) and small.dtype == np.float32
    assert 0 <= small.min() and small.max() <= 1
    # Shrinking by 3 averages 3 x 3 blocks (Pillow's bilinear filter, widened when shrinking).
    blocks = image.reshape(20, 3, 30, 3, 4).mean(axis=(1, 3))
    np.testing.assert_allclose(small[5:-5, 5:-5].mean(), blocks[5:-5, 5:-5].mean(), atol=0.01)
    labels = rng.integers(0, 5, (60, 90, 1)).astype(np.float32)
    assert set(np.unique(predict.resample(labels, (25, 41), order=0))) <= set(range(5))
    np.testing.assert_array_equal(predict.resample(image, (60, 90)), image)
