"""Inference plumbing: fitting photos of any size to the model and back, guidance lookup, errors."""

import numpy as np
import pytest

from hafmat_jax import config, predict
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
