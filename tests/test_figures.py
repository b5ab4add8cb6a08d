"""Figures people look at: colour bars on scalar maps, relit labels, turntable strip and GIF,
`eval --figures` sheets and per-sample CSV, the demo figure."""

import csv

import imageio.v3
import numpy as np
import pytest

from hafmat_jax import figures, io, predict, relight, schema
from train import cli, demo, synth

SIZE = (32, 24)


def _maps(rng, size=SIZE):
    """A body-shaped mask and maps with the dataset's ranges (specular 0.02-0.25)."""
    mask = np.zeros((*size, 1), np.float32)
    mask[4:-4, 6:-6] = 1.0
    normal = np.zeros((*size, 3), np.float32)
    normal[..., 2] = 1.0
    maps = {
        "normal": np.asarray(schema.encode_normal(normal)),
        "diffuse": rng.uniform(0.3, 0.8, (*size, 3)).astype(np.float32),
        "roughness": rng.uniform(0.5, 0.9, (*size, 1)).astype(np.float32),
        "specular": rng.uniform(0.02, 0.25, (*size, 1)).astype(np.float32),
        "sss": rng.uniform(0.3, 0.9, (*size, 1)).astype(np.float32),
    }
    return mask, {name: array * mask for name, array in maps.items()}


def _cell(sheet, left, top, size):
    return sheet[top : top + size[0], left : left + size[1]]


def test_a_scalar_map_is_drawn_in_viridis_with_its_stated_colour_bar():
    rng = np.random.default_rng(0)
    mask, maps = _maps(rng)
    sheet = figures.contact_sheet([[figures.scalar_map("specular", maps["specular"], mask)]])
    body = _cell(sheet, 4, 4, SIZE)[mask[..., 0] > 0]
    # Specular 0.02-0.25 stored: as grey it is nearly black; stretched over 0..0.3 it is not.
    assert body.mean() > 0.25 and maps["specular"][mask[..., 0] > 0].mean() < 0.15
    outside = _cell(sheet, 4, 4, SIZE)[mask[..., 0] == 0]
    assert np.all(outside == 0)  # black outside the body
    bar = sheet[4 + SIZE[0] : 4 + SIZE[0] + figures.bar_height(1), 4 : 4 + SIZE[1]]
    np.testing.assert_allclose(bar[0, 3], figures.VIRIDIS[0], atol=0.02)  # the ramp's low end
    np.testing.assert_allclose(bar[0, SIZE[1] - 4], figures.VIRIDIS[-1], atol=0.05)
    assert (bar[5:] == 1.0).all(-1).sum() > 10  # white tick labels ("0", "0.3")
    np.testing.assert_array_equal(
        bar[5:] == 1.0,
        figures.colour_bar(SIZE[1], 1, 0.0, 0.3)[5:] == 1.0,
    )


def test_colorize_clips_and_is_monotone_in_luminance():
    values = np.linspace(-0.1, 1.1, 50)[None]
    rgb = figures.colorize(values, 0.0, 1.0)[0]
    np.testing.assert_allclose(rgb[0], figures.VIRIDIS[0], atol=1e-6)
    np.testing.assert_allclose(rgb[-1], figures.VIRIDIS[-1], atol=1e-6)
    luminance = rgb @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(luminance) >= -1e-6)


def test_relit_panels_name_their_light_and_the_point_light_exposure():
    srgb = np.full((4, 4, 3), 0.2, np.float32)
    shown, label = figures.relit_cell("point", srgb)
    assert label == f"relit point \u00d7{figures.POINT_LIGHT_EXPOSURE:g}"
    assert shown.mean() > 0.35  # brighter, by the stated factor in linear light
    assert figures.relit_cell("real_1", srgb)[1] == "relit real_1"
    labels = [label for _, label in synth.PREVIEW_COLUMNS]
    assert {f"relit {n}" for n in schema.ENVMAP_NAMES} <= set(labels)
    assert labels.count("relit point \u00d74") == 1
    assert figures.text_mask("\u00d7").any()  # the multiplication sign has a glyph


@pytest.mark.slow
def test_predict_sheet_shows_mask_rerender_light_and_colour_bars(tmp_path):
    rng = np.random.default_rng(1)
    mask, maps = _maps(rng)
    image = rng.uniform(0, 1, (*SIZE, 3)).astype(np.float32)
    light_fit = predict.fit_light(maps, image, mask, fit_size=16)
    cells, labels = predict.sheet_cells(image, mask, maps, maps["diffuse"], light_fit)
    assert labels[:4] == ["input", "rerender", "light (max=1)", "mask"]
    assert labels[-1].startswith("relit point")
    scalars = [label for cell, label in zip(cells, labels) if isinstance(cell, figures.ScalarMap)]
    assert scalars == ["R", "S", "SSS"]
    assert cells[2].shape == (*SIZE, 3) and cells[2].max() == pytest.approx(1.0, abs=1e-3)
    predict.write_prediction(tmp_path / "pred", image, mask, maps, light_fit=light_fit)
    sheet = io.read_image(tmp_path / "pred" / predict.SHEET)
    assert sheet.shape[0] >= SIZE[0] + figures.bar_height(1)  # the colour bars below the cells
    assert sheet.shape[1] > len(labels) * SIZE[1]


def test_preview_sheet_scalar_columns_are_not_black(synth_dataset, tmp_path):
    sheet = io.read_image(synth.preview_sheet(synth_dataset, tmp_path / "p.png", count=1))
    cell, gap = 128, 4  # the fixture's resolution; contact_sheet's gap
    label_w = len("0000/00") * 6 + 4  # the row label ("subject/view")
    top = figures.GLYPH_HEIGHT + 4 + gap
    names = [name for name, _ in synth.PREVIEW_COLUMNS]
    for name in ("specular", f"{schema.GUIDANCE_DIR}/hm_specular", schema.relit_name("point")):
        left = label_w + gap + names.index(name) * (cell + gap)
        assert sheet[top : top + cell, left : left + cell].max() > 0.3, name


@pytest.mark.slow
def test_turntable_writes_frames_a_strip_and_a_gif(tmp_path, capsys):
    rng = np.random.default_rng(2)
    mask, maps = _maps(rng)
    folder = tmp_path / "maps"
    folder.mkdir()
    for name, array in maps.items():
        io.write_png(folder / f"{name}.png", array)
    io.write_png(folder / "mask.png", mask)
    env = tmp_path / "env.exr"
    io.write_exr(env, rng.uniform(0.2, 1.0, (8, 16, 3)).astype(np.float32))
    out = tmp_path / "turn.png"
    argv = ["relight", str(folder), "--out", str(out), "--envmap", str(env), "--turntable", "3"]
    assert cli.main([*argv, "--samples", "16"]) == 0
    printed = capsys.readouterr().out
    assert "turn_strip.png" in printed and "turn.gif" in printed and "3 frames" in printed
    paths = relight.turntable_paths(out, 3)
    assert all(p.is_file() and p.with_suffix(".exr").is_file() for p in paths["frames"])
    frames = imageio.v3.imread(paths["gif"], index=None)
    assert frames.shape == (3, *SIZE, 3)
    first = io.read_image(paths["frames"][0])
    np.testing.assert_allclose(frames[0] / 255.0, first, atol=0.2)  # GIF palette quantisation
    strip = io.read_image(paths["strip"])
    assert strip.shape[1] > 3 * SIZE[1] and strip.shape[0] > SIZE[0]


@pytest.fixture(scope="module")
def tiny_run(untrained_run):
    return untrained_run


@pytest.mark.slow
def test_eval_figures_writes_a_csv_row_per_view_and_n_sheets(
    synth_dataset, tiny_run, tmp_path, capsys
):
    out = tmp_path / "figs"
    argv = ["eval", "--data", str(synth_dataset), "--checkpoint", str(tiny_run), "--no-progress"]
    assert cli.main([*argv, "--figures", str(out), "--figures-count", "1"]) == 0
    with open(out / "per_sample.csv") as f:
        rows = list(csv.DictReader(f))
    views = sorted(synth_dataset.glob("test/*/view_*"))
    assert sorted((r["subject"], r["view"]) for r in rows) == [
        (v.parent.name, v.name) for v in views
    ]
    assert all(float(r["Total"]) > 0 and float(r["S"]) > 0 for r in rows)
    sheets = sorted(out.glob("*.png"))
    assert len(sheets) == 1 and sheets[0].name == f"{rows[0]['subject']}_{rows[0]['view']}.png"
    sheet = io.read_image(sheets[0])
    assert sheet.shape[0] > 3 * 128 and sheet.shape[1] > 12 * 128  # truth, pred, error rows
    assert sheet.std() > 0.05
    # A rerun replaces the previous figures (no stale sheet); a foreign folder is refused.
    assert cli.main([*argv, "--figures", str(out), "--figures-count", "0"]) == 0
    assert not list(out.glob("*.png")) and (out / "per_sample.csv").is_file()
    capsys.readouterr()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    assert cli.main([*argv, "--figures", str(tmp_path / "other")]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"


def test_eval_figures_needs_a_checkpoint(synth_dataset, tmp_path, capsys):
    argv = ["eval", "--data", str(synth_dataset), "--priors", "--figures", str(tmp_path / "f")]
    assert cli.main(argv) == 2
    assert "--figures" in capsys.readouterr().err


def test_demo_figure_has_colour_bars_and_relit_labels(tmp_path):
    rng = np.random.default_rng(4)
    mask, maps = _maps(rng)
    image = rng.uniform(0, 1, (*SIZE, 3)).astype(np.float32)
    io.write_png(tmp_path / "preview.png", np.full((10, 40, 3), 0.5, np.float32))
    relit = {"sunset": maps["diffuse"], "studio": maps["diffuse"]}
    figure = demo.demo_figure(image, maps, relit, tmp_path / "preview.png", mask)
    top = figure[:-10]
    assert top.shape[0] >= SIZE[0] + figures.bar_height(1)
    assert top.shape[1] > 8 * SIZE[1]
