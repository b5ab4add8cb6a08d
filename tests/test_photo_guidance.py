"""The guidance a photo gets by itself (hafmat_jax.photo_guidance, `hafmat predict --guidance
auto`): which models it serves, the mask it keeps, and the body fit's maps on a real photo."""

import json

import numpy as np
import pytest

from hafmat_jax import config, guidance, io, packaged, person, photo_guidance
from hafmat_jax.errors import InputError
from train import cli


def components(variant):
    return guidance.components_for(config.ablation(config.preset("tiny"), variant))


def test_it_makes_pnor_and_densepose_and_refuses_the_material_priors():
    assert photo_guidance.check_components(components("wo_mprior")) == ["pnor", "densepose"]
    assert photo_guidance.check_components(components("wo_pguid")) == []
    assert photo_guidance.check_components(components("wo_guid")) == []
    with pytest.raises(InputError, match=r"also needs hm_normal, .*--guidance DIR"):
        photo_guidance.check_components(components("full"))


def test_a_given_mask_and_no_maps_needed_skips_the_person_finder(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("find_person ran")

    monkeypatch.setattr(person, "find_person", refuse)
    mask = np.ones((20, 30, 1), np.float32)
    made = photo_guidance.make_guidance(np.zeros((20, 30, 3)), ("image",), (20, 30), mask)
    assert made.mask is mask and made.maps == {} and made.record["mask"] == "given"


@pytest.fixture(scope="module")
def astronaut_model(tmp_path_factory):
    """scikit-image's astronaut (512²) and an untrained tiny model that needs P-Nor and
    DensePose, packaged."""
    import jax
    from skimage import data

    from hafmat_jax import model

    root = tmp_path_factory.mktemp("astronaut")
    io.write_png(root / "astronaut.png", data.astronaut() / 255.0)
    cfg = config.ablation(config.preset("tiny", with_dino=False), "wo_mprior")
    params = jax.device_get(model.init_params(jax.random.key(0), cfg))
    packaged.save_model(root / "model", params, cfg, {"step": 0})
    return root


@pytest.mark.slow
def test_predict_with_no_flags_runs_the_shipped_model_on_its_own_guidance(astronaut_model, capsys):
    root = astronaut_model
    out = root / "pred"
    argv = ["predict", str(root / "astronaut.png"), "--out", str(out)]
    assert cli.main(argv) == 0
    printed = capsys.readouterr()
    assert "whole frame" not in printed.err and "warning" not in printed.err
    assert "the repository's model" in printed.out
    assert "mask: the person found in the photo" in printed.out
    assert "guidance: fitted the body" in printed.out
    record = json.loads((out / "prediction.json").read_text())
    made = record["guidance"]
    assert made["source"] == "auto" and made["mask"] == "found" and made["fit_success"]
    assert record["model"]["checkpoint"] == str(packaged.DEFAULT_MODEL)
    # Face keypoints within about 9 px of mediapipe's at 512 px (60+ px when the fit goes wrong).
    assert made["keypoint_error_px_median"] < 20
    # The astronaut's suit and head: about 40% of the frame; the fitted body covers most of it.
    assert 0.3 < made["mask_share"] < 0.6 and made["silhouette_iou"] > 0.6
    size = tuple(record["sizes"]["maps"])
    for name in ("pnor", "densepose"):
        drawn = io.read_image(out / "guidance" / f"{name}.png")
        assert drawn.shape == (*size, 3) and drawn.max() > 0
        assert f"guidance/{name}.png" in record["files"]
    assert io.read_image(out / "image.png").shape == (*size, 3)  # the viewer shows the photo
    page = (out / "viewer.html").read_text()
    assert "relight it interactively: open file://" in printed.out
    assert '"photo":"data:image/png;base64,' in page
    stored = io.read_image(out / "guidance" / "pnor.png")
    on_body = stored.any(axis=-1)  # 0 outside the fitted body, as in a dataset view
    pnor = stored * 2 - 1
    # 8-bit stored normals: unit length to the PNG's rounding.
    np.testing.assert_allclose(np.linalg.norm(pnor[on_body], axis=-1), 1.0, atol=0.02)
    # The guidance written beside the maps reads back as a --guidance folder.
    again = root / "again"
    assert cli.main([*argv[:-1], str(again), "--guidance", str(out), "--no-viewer"]) == 0
    capsys.readouterr()
    for name in ("normal", "diffuse"):
        # The same inputs but 8-bit guidance: the maps agree but for PNG rounding, amplified at a
        # few pixels by the network.
        first, second = (io.read_image(folder / f"{name}.png") for folder in (out, again))
        difference = np.abs(first - second)
        assert difference.mean() < 2e-3 and np.mean(difference > 0.03) < 1e-3, name


def test_a_photo_without_a_person_is_one_error_line(astronaut_model, tmp_path, capsys):
    empty = tmp_path / "wall.png"
    io.write_png(empty, np.full((64, 48, 3), 0.5))
    argv = ["predict", str(empty), "--checkpoint", str(astronaut_model / "model"),
            "--out", str(tmp_path / "o")]  # fmt: skip
    assert cli.main(argv) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "wall.png: no person found" in err[0], err
    assert not (tmp_path / "o").exists()
