"""The relighting viewer (hafmat_jax.viewer): the page renders what bsdf.render renders.

The page is opened in headless Chromium (Debian's `chromium`, WebGL2 through SwiftShader): once
from the command line exactly as docs/viewer.md says (`--screenshot`), and through the DevTools
protocol (tools.headless) to drive its controls with real mouse events. Every comparison is
against `bsdf.render` of the same maps and lights, sRGB-encoded by `bsdf.linear_to_srgb`.
"""

import base64
import json
import math
import pathlib
import re
import subprocess
import zlib

import imageio.v3
import jax.numpy as jnp
import numpy as np
import pytest

import bsdf
from hafmat_jax import io, relight, viewer
from hafmat_jax.errors import InputError
from hafmat_jax.predict import read_material_maps
from hafmat_jax.schema import MAP_NAMES
from tools import headless

CHROMIUM = headless.find_chromium()
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None,
    reason="chromium is not installed (apt-get install chromium; .ci/run installs it)",
)
PANEL = 300  # room right of the canvas (photo and panel) in the browser window
TOLERANCE = 2  # of 255, on each channel
AGREEMENT = 0.99  # the fraction of body pixels that must be within TOLERANCE


# -------------------------------------------------------------------------------------------------
# helpers


def reference_srgb(maps, mask, lights):
    """bsdf.render of the stored maps under `lights`, masked, sRGB, as 0..255 integers."""
    materials = bsdf.materials_from_maps({name: jnp.asarray(maps[name]) for name in MAP_NAMES})
    linear = bsdf.render(materials, lights) * jnp.asarray(mask)
    return np.rint(np.asarray(bsdf.linear_to_srgb(linear)) * 255).astype(np.int64)


def agreement(page, reference, mask):
    """Fraction of body pixels whose three channels are all within TOLERANCE/255."""
    body = mask[..., 0] > 0.5
    within = np.all(np.abs(page.astype(np.int64) - reference) <= TOLERANCE, axis=-1)
    return float(within[body].mean())


def point_lights(position):
    """One point light at `position` carrying |P|^2 (the Table 1 convention)."""
    position = np.asarray(position, np.float32)
    intensity = np.float32(position @ position)
    return bsdf.PointLights(jnp.asarray(position[None]), jnp.full((1, 3), intensity, jnp.float32))


def environment(root, name, yaw_deg):
    """The lights of the dataset's environment `name` turned to `yaw_deg` (relight's sampler)."""
    entry = json.loads((root / "meta.json").read_text())["envmaps"][name]
    env = io.read_exr(root / entry["file"])[..., :3]
    return relight.environment_lights(
        env,
        samples=entry["samples"],
        seed=entry["seed"],
        yaw_deg=yaw_deg,
        exposure=entry["exposure"],
    )


def settled(browser):
    """Wait until the page has drawn every pass of its current state; screenshot the canvas."""
    browser.wait_for(
        "viewer.settled() && getComputedStyle(document.getElementById('marker')).display == 'none'"
    )
    height, width = browser.evaluate("[viewer.height, viewer.width]")
    return browser.screenshot(width, height)


def embedded_data(page):
    """The JSON a viewer page embeds."""
    html = pathlib.Path(page).read_text()
    return json.loads(re.search(r'type="application/json">(.*?)</script>', html, re.S)[1])


# -------------------------------------------------------------------------------------------------
# fixtures


@pytest.fixture(scope="module")
def view_dir(synth_dataset):
    return next(iter(sorted((synth_dataset / "train").glob("*/view_*"))))


@pytest.fixture(scope="module")
def page(view_dir, tmp_path_factory):
    return viewer.write_viewer(view_dir, tmp_path_factory.mktemp("viewer") / "view.html")


@pytest.fixture(scope="module")
def stored(view_dir):
    return read_material_maps(view_dir)


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (apt-get install chromium; .ci/run installs it)")
    with headless.Chromium(128 * 2 + PANEL, 128 + 200) as chromium:
        yield chromium


# -------------------------------------------------------------------------------------------------
# the file


def test_pack_array_is_lossless_and_picks_the_smallest_exact_type():
    rng = np.random.default_rng(0)
    eight = (rng.integers(0, 256, (5, 7, 3)) / 255).astype(np.float32)
    sixteen = (rng.integers(0, 65536, (5, 7, 1)) / 65535).astype(np.float32)
    floats = rng.uniform(0, 1, (5, 7, 4)).astype(np.float32)
    for array, dtype in ((eight, "uint8"), (sixteen, "uint16"), (floats, "float32")):
        packed = viewer.pack_array(array)
        assert packed["dtype"] == dtype and packed["shape"] == list(array.shape)
        raw = np.frombuffer(
            zlib.decompress(base64.b64decode(packed["data"])), np.dtype(dtype).newbyteorder("<")
        )
        scale = {"uint8": 255, "uint16": 65535, "float32": 1}[dtype]
        # The page divides in float32 exactly as hafmat_jax.io.read_image does.
        decoded = (raw.astype(np.float32) / np.float32(scale)).reshape(array.shape)
        np.testing.assert_array_equal(decoded, array)


def test_the_page_is_one_self_contained_file(page, synth_dataset):
    html = page.read_text()
    # Nothing is fetched: no external script, style, font or image, no URL but data: URIs.
    assert not re.search(r"<script[^>]+src=", html)
    assert "<link" not in html and "@import" not in html and "@font-face" not in html
    assert not re.search(r"(?:https?|ftp)://", html)
    data = embedded_data(page)
    assert (data["width"], data["height"]) == (128, 128)
    # A dataset view brings its photo and the dataset's five relighting environments.
    assert data["photo"].startswith("data:image/png;base64,")
    assert list(data["environments"]) == ["real_1", "real_2", "real_3", "real_4", "syn"]
    meta = json.loads((synth_dataset / "meta.json").read_text())
    for name, env in data["environments"].items():
        direction = np.frombuffer(base64.b64decode(env["direction"]), "<f4").reshape(-1, 3)
        assert len(direction) == meta["envmaps"][name]["samples"]
        np.testing.assert_allclose(np.linalg.norm(direction, axis=-1), 1.0, rtol=1e-5)
        assert env["yaw_deg"] == meta["envmaps"][name]["yaw_deg"]
    np.testing.assert_allclose(data["point"], np.asarray(bsdf.eval_point_light().position)[0])


def test_bad_folders_are_one_line_errors(tmp_path, view_dir):
    with pytest.raises(InputError, match="not a folder"):
        viewer.write_viewer(tmp_path / "nothing", tmp_path / "v.html")
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "normal.png").write_bytes((view_dir / "normal.png").read_bytes())
    with pytest.raises(InputError, match=r"missing diffuse\.png"):
        viewer.write_viewer(partial, tmp_path / "v.html")
    with pytest.raises(InputError, match="no such file"):
        viewer.write_viewer(view_dir, tmp_path / "v.html", photo=tmp_path / "missing.png")
    assert not (tmp_path / "v.html").exists()


@pytest.mark.slow
def test_a_folder_outside_a_dataset_gets_the_environments_it_is_given(tmp_path, view_dir):
    folder = tmp_path / "prediction"
    folder.mkdir()
    for name in (*MAP_NAMES, "mask"):
        (folder / f"{name}.png").write_bytes((view_dir / f"{name}.png").read_bytes())
    assert viewer.dataset_root(folder) is None
    assert viewer.dataset_root(view_dir) == view_dir.parents[2]
    alone = viewer.write_viewer(folder, tmp_path / "alone.html")
    data = embedded_data(alone)
    assert data["environments"] == {} and data["photo"] is None
    environments = viewer.load_environments(view_dir.parents[2], samples=8)
    given = viewer.write_viewer(folder, tmp_path / "given.html", environments=environments)
    data = embedded_data(given)
    assert len(base64.b64decode(data["environments"]["syn"]["radiance"])) == 8 * 3 * 4


def test_maps_larger_than_the_page_limit_are_embedded_shrunk(tmp_path, capsys):
    from train import cli

    size = (1200, 1600)
    folder = tmp_path / "big"
    folder.mkdir()
    normal = np.zeros((*size, 3), np.float32)
    normal[..., 2] = 1.0
    io.write_png(folder / "normal.png", (normal + 1) / 2)
    ramp = np.linspace(0.1, 0.9, size[1], dtype=np.float32)[None, :, None]  # compresses well
    for name, channels in (("diffuse", 3), ("roughness", 1), ("specular", 1), ("sss", 1)):
        io.write_png(folder / f"{name}.png", np.repeat(np.repeat(ramp, size[0], 0), channels, 2))
    assert viewer.page_size(*size) == (768, 1024) and viewer.page_size(512, 300) == (512, 300)
    page = viewer.write_viewer(folder, tmp_path / "big.html")
    data = embedded_data(page)
    assert (data["height"], data["width"]) == (768, 1024)
    assert all(entry["dtype"] == "uint8" for entry in data["maps"].values())  # still 8-bit
    assert page.stat().st_size < 5e6
    assert cli.main(["view", str(folder), "--out", str(tmp_path / "v.html")]) == 0
    said = capsys.readouterr().out
    assert "the page shows the maps at 768x1024 (the folder's are 1200x1600" in said


# -------------------------------------------------------------------------------------------------
# the page in headless Chromium


@needs_chromium
@pytest.mark.slow
@pytest.mark.parametrize(
    ("query", "light"),
    [
        ("point=0.4,-0.2,1.5&zoom=1", ("point", (0.4, -0.2, 1.5))),
        ("env=real_1&yaw=45&zoom=1", ("real_1", 45.0)),
    ],
)
def test_the_canvas_matches_bsdf_render(page, stored, synth_dataset, tmp_path, query, light):
    """The documented command line: at ?zoom=1 the canvas is the screenshot's top-left W x H."""
    shot = tmp_path / "shot.png"
    command = [
        CHROMIUM,
        *headless.CHROMIUM_FLAGS,
        f"--user-data-dir={tmp_path / 'profile'}",
        f"--window-size={128 + PANEL},{128 + 100}",
        "--virtual-time-budget=10000",
        f"--screenshot={shot}",
        headless.file_url(page, query),
    ]
    subprocess.run(command, check=True, capture_output=True, timeout=120)
    canvas = imageio.v3.imread(shot)[:128, :128, :3]
    maps, mask = stored
    kind, setting = light
    lights = point_lights(setting) if kind == "point" else environment(synth_dataset, kind, setting)
    assert agreement(canvas, reference_srgb(maps, mask, lights), mask) >= AGREEMENT


@needs_chromium
@pytest.mark.slow
def test_dragging_the_light_and_turning_the_environment(page, stored, synth_dataset, browser):
    maps, mask = stored
    browser.open(headless.file_url(page, "point=-0.5,0.5,1&zoom=1"))
    before = settled(browser)
    assert (
        agreement(before, reference_srgb(maps, mask, point_lights((-0.5, 0.5, 1))), mask)
        >= AGREEMENT
    )

    # Drag the light across the image with real mouse events; the pointer's canvas position is
    # the light's camera-space x, y (z stays at the depth slider's value).
    browser.drag((20, 30), (100, 90))
    browser.mouse("mouseMoved", 128 + PANEL - 1, 127)  # off the canvas: the marker hides
    after = settled(browser)
    moved = (2 * 100 / 128 - 1, 1 - 2 * 90 / 128, 1.0)
    np.testing.assert_allclose(browser.evaluate("viewer.state.point"), moved, rtol=1e-12)
    reference_after = reference_srgb(maps, mask, point_lights(moved))
    assert agreement(after, reference_after, mask) >= AGREEMENT
    # The image changed, as bsdf.render says it does.
    body = mask[..., 0] > 0.5
    change = np.abs(after.astype(np.int64) - before)[body].mean()
    assert change > 5
    reference_before = reference_srgb(maps, mask, point_lights((-0.5, 0.5, 1)))
    expected_change = (reference_after - reference_before)[body]
    np.testing.assert_allclose(
        (after.astype(np.int64) - before)[body].mean(axis=0), expected_change.mean(axis=0), atol=0.2
    )

    # An environment: drag the yaw slider with the mouse.
    browser.open(headless.file_url(page, "env=real_1&yaw=30&zoom=1"))
    turned_from = settled(browser)
    rect = browser.evaluate(
        "(() => { const r = document.getElementById('yaw').getBoundingClientRect();"
        " return [r.left, r.top, r.width, r.height]; })()"
    )
    left, top, width, height = rect
    # Drag the yaw slider's thumb from its place (value 30 of 0..360) to the right.
    thumb = left + width * 30 / 360
    browser.drag((thumb, top + height / 2), (thumb + width / 4, top + height / 2))
    turned = settled(browser)
    yaw = browser.evaluate("viewer.state.yaw")
    assert yaw == float(browser.evaluate("document.getElementById('yaw').value"))
    assert 90 < yaw < 150  # about a quarter of the slider further
    reference_turned = reference_srgb(maps, mask, environment(synth_dataset, "real_1", yaw))
    assert agreement(turned, reference_turned, mask) >= AGREEMENT
    assert np.abs(turned.astype(np.int64) - turned_from)[body].mean() > 1
    reference_from = reference_srgb(maps, mask, environment(synth_dataset, "real_1", 30.0))
    np.testing.assert_allclose(
        (turned.astype(np.int64) - turned_from)[body].mean(axis=0),
        (reference_turned - reference_from)[body].mean(axis=0),
        atol=0.2,
    )

    # Dragging sideways on the image turns the environment by 360 degrees per image width.
    browser.drag((10, 64), (42, 64))
    browser.mouse("mouseMoved", 128 + PANEL - 1, 127)
    spun = settled(browser)
    assert browser.evaluate("viewer.state.yaw") == pytest.approx(yaw + 32 / 128 * 360)
    reference_spun = reference_srgb(maps, mask, environment(synth_dataset, "real_1", yaw + 90))
    assert agreement(spun, reference_spun, mask) >= AGREEMENT


@needs_chromium
@pytest.mark.slow
def test_views_wipe_and_query_errors(page, stored, view_dir, browser):
    maps, mask = stored
    for name in MAP_NAMES:
        browser.open(headless.file_url(page, f"view={name}&zoom=1"))
        shot = settled(browser).astype(np.int64)
        expected = np.rint(np.broadcast_to(maps[name] * mask, (128, 128, 3)) * 255)
        np.testing.assert_array_equal(shot, expected, err_msg=name)
    # The wipe: the photo left of the line, the relit image right of it.
    browser.open(headless.file_url(page, "point=0.3,0.5,1&photo=wipe&wipe=0.5&zoom=1"))
    shot = settled(browser).astype(np.int64)
    photo = np.rint(io.read_image(view_dir / "image.png", channels=3) * 255)
    np.testing.assert_array_equal(shot[:, :64], photo[:, :64])
    assert np.all(shot[:, 64] == 255)
    relit = reference_srgb(maps, mask, point_lights((0.3, 0.5, 1)))
    assert agreement(shot[:, 65:], relit[:, 65:], mask[:, 65:]) >= AGREEMENT
    for query, message in (
        ("env=nowhere", "unknown environment"),
        ("point=1,2", "expected X,Y,Z"),
        ("view=albedo", "expected one of"),
        ("zoom=big", "expected fit or a number"),
        ("ev=", "not a number"),
    ):
        with pytest.raises(RuntimeError, match=message):
            browser.open(headless.file_url(page, query))


@needs_chromium
@pytest.mark.slow
def test_16_bit_and_float_maps_render_like_bsdf(tmp_path):
    """Maps built here (a sphere with varied materials): 16-bit PNGs, and unquantised floats."""
    size = 64
    positions = np.asarray(bsdf.pixel_positions(size, size))
    x, y = positions[..., 0], positions[..., 1]
    inside = (x * x + y * y < 0.8)[..., None]
    z = np.sqrt(np.clip(1.0 - x * x - y * y, 0.0, 1.0))
    normal = np.where(inside, np.stack([x, y, z], axis=-1), [0.0, 0.0, 1.0])
    rng = np.random.default_rng(5)
    maps = {
        "normal": (normal + 1) / 2,
        "diffuse": np.stack([0.5 + 0.4 * x, 0.4 + 0.3 * y, np.full_like(x, 0.6)], axis=-1),
        "roughness": (0.2 + 0.3 * (x + 1))[..., None],
        "specular": rng.uniform(0.02, 0.08, (size, size, 1)),
        "sss": ((y + 1) / 2)[..., None],
    }
    maps = {name: np.clip(value, 0, 1).astype(np.float32) for name, value in maps.items()}
    mask = inside.astype(np.float32)
    for name, value in maps.items():
        io.write_png(tmp_path / f"{name}.png", value, bits=16)
    io.write_png(tmp_path / "mask.png", mask)
    sixteen = viewer.write_viewer(tmp_path, tmp_path / "sixteen.html")
    assert embedded_data(sixteen)["maps"]["normal_roughness"]["dtype"] == "uint16"
    floats = tmp_path / "floats.html"
    floats.write_text(viewer.render_html(viewer.viewer_data(maps, mask)))
    assert embedded_data(floats)["maps"]["diffuse_specular"]["dtype"] == "float32"
    position = (0.6 * math.sqrt(2), 0.6, 0.8)
    query = "point={},{},{}&zoom=1".format(*position)
    with headless.Chromium(size + PANEL, size + 300) as browser:
        for page, (stored, stored_mask) in (
            (sixteen, read_material_maps(tmp_path)),
            (floats, (maps, mask)),
        ):
            browser.open(headless.file_url(page, query))
            reference = reference_srgb(stored, stored_mask, point_lights(position))
            assert agreement(settled(browser), reference, stored_mask) >= AGREEMENT


# -------------------------------------------------------------------------------------------------
# the layout: the canvas fits the window, the controls stay in view

FIT_WINDOW = (1000, 700)
LAYOUT = """(() => {
  const box = (element) => {
    const r = element.getBoundingClientRect();
    return [r.left, r.top, r.right, r.bottom];
  };
  const shown = [...document.querySelectorAll("#panel select, #panel input, #panel legend")]
    .filter((element) => element.getClientRects().length > 0);
  const byId = (id) => box(document.getElementById(id));
  return {canvas: byId("view"), photo: byId("photo"), panel: byId("panel"), notes: byId("notes"),
          controls: shown.map(box), viewport: [innerWidth, innerHeight],
          scale: viewer.scale(),
          rendering: getComputedStyle(document.getElementById("view")).imageRendering};
})()"""


def within(rect, viewport):
    left, top, right, bottom = rect
    return 0 <= left < right <= viewport[0] and 0 <= top < bottom <= viewport[1]


def assert_fits(layout):
    """The canvas (and the photo when shown) left of the panel, everything inside the window."""
    viewport = layout["viewport"]
    assert layout["canvas"][:2] == [0, 0]
    assert within(layout["canvas"], viewport) and within(layout["panel"], viewport)
    assert layout["canvas"][2] <= layout["panel"][0]
    if layout["photo"][2] > 0:
        assert within(layout["photo"], viewport) and layout["photo"][2] <= layout["panel"][0]
    assert len(layout["controls"]) >= 5
    for rect in layout["controls"]:
        assert within(rect, viewport), rect


@needs_chromium
@pytest.mark.slow
def test_a_small_prediction_is_scaled_up_to_the_window_with_crisp_pixels(page, tmp_path):
    """The 128² view fills the window left of the panel; each map pixel is a sharp square."""
    query = "point=0.3,0.5,1"
    with headless.Chromium(*FIT_WINDOW) as browser:
        browser.open(headless.file_url(page, query + "&zoom=1"))
        one_to_one = settled(browser)
        browser.open(headless.file_url(page, query))
        settled(browser)
        shot = browser.screenshot()
        layout = browser.evaluate(LAYOUT)
        imageio.v3.imwrite(tmp_path / "fit.png", shot)

        assert_fits(layout)
        scale = layout["scale"]
        left, top, right, bottom = layout["canvas"]
        assert right - left == bottom - top == pytest.approx(128 * scale)
        # It is as large as the room beside the panel allows (canvas + 8 px + photo + 8 px).
        room = FIT_WINDOW[0] - layout["panel"][2] + layout["panel"][0] - 16
        assert scale == pytest.approx(min(room / 256, FIT_WINDOW[1] / 128))
        assert 2 < scale and layout["rendering"] == "pixelated"
        # The screenshot holds the whole prediction: the centre of each map pixel's square on
        # screen is that pixel of the 1:1 canvas, exactly (nearest neighbour, no smoothing).
        centres = ((np.arange(128) + 0.5) * scale).astype(int)
        np.testing.assert_array_equal(shot[np.ix_(centres, centres)], one_to_one)

        # The light follows the pointer on the scaled canvas (camera x, y from its shown size).
        x, y = 0.25 * right, 0.75 * bottom
        browser.mouse("mousePressed", x, y)
        browser.mouse("mouseReleased", x, y)
        np.testing.assert_allclose(browser.evaluate("viewer.state.point")[:2], (-0.5, -0.5))

        # A smaller window: the canvas shrinks with it, the controls stay in view.
        browser.call(
            "Emulation.setDeviceMetricsOverride",
            width=640,
            height=400,
            deviceScaleFactor=1,
            mobile=False,
        )
        browser.wait_for(f"viewer.scale() < {scale}")
        smaller = browser.evaluate(LAYOUT)
        assert smaller["viewport"] == [640, 400]
        assert_fits(smaller)
        assert smaller["scale"] == pytest.approx((640 - 270 - 16) / 256)


@needs_chromium
@pytest.mark.slow
def test_a_4000x3000_prediction_is_scaled_down_to_the_window(tmp_path):
    height, width = 3000, 4000
    maps = {
        name: np.broadcast_to(np.float32(value / 255), (height, width, len(value)))
        for name, value in (
            ("normal", np.array([128, 128, 255])),
            ("diffuse", np.array([200, 150, 120])),
            ("roughness", np.array([128])),
            ("specular", np.array([10])),
            ("sss", np.array([100])),
        )
    }
    mask = np.zeros((height, width, 1), np.float32)
    mask[1000:2000, 1500:2500] = 1
    big = tmp_path / "big.html"
    big.write_text(viewer.render_html(viewer.viewer_data(maps, mask)))
    with headless.Chromium(*FIT_WINDOW, timeout=300) as browser:
        browser.open(headless.file_url(big, "view=normal"))
        layout = browser.evaluate(LAYOUT)
    assert_fits(layout)
    assert layout["scale"] == pytest.approx(min((FIT_WINDOW[0] - 270 - 8) / width, 700 / height))
    assert layout["rendering"] != "pixelated"  # scaled down: smoothed, not sampled
    assert layout["photo"][2] == 0  # no photo in this page


@needs_chromium
@pytest.mark.slow
def test_out_of_range_query_values_are_clamped_with_a_note(page, browser):
    browser.open(headless.file_url(page, "env=real_1&pass=64&ev=9&wipe=2&photo=wipe&zoom=0.01"))
    notes = browser.evaluate("document.body.dataset.notes").split("\n")
    assert notes == [
        "?ev=9: outside -4 .. 4; using 4",
        "?wipe=2: outside 0 .. 1; using 1",
        "?pass=64: outside 1 .. 32; using 32",
        "?zoom=0.01: outside 0.1 .. 16; using 0.1",
    ]
    browser.wait_for("viewer.settled()")
    state = browser.evaluate("viewer.state")
    assert (state["ev"], state["wipe"]) == (4, 1)
    assert browser.evaluate("[viewer.progress.passes, viewer.scale()]") == [128 // 32, 0.1]
    layout = browser.evaluate(LAYOUT)
    assert within(layout["notes"], layout["viewport"])  # shown on the page, in view
    assert browser.evaluate("document.getElementById('notes').textContent") == "\n".join(notes)
    browser.open(headless.file_url(page, "point=0.1,0.2,9&pass=2.5&zoom=1"))
    assert browser.evaluate("document.body.dataset.notes").split("\n") == [
        "?point=0.1,0.2,9 (z): outside 0.05 .. 6; using 6",
        "?pass=2.5: a whole number; using 3",
    ]
    assert browser.evaluate("viewer.state.point") == [0.1, 0.2, 6]
    browser.open(headless.file_url(page, "point=0.1,0.2,1&zoom=1"))
    assert browser.evaluate("document.body.dataset.notes") is None
