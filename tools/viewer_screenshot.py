"""The viewer's screenshot (docs/images/viewer.png) and its frame times (docs/viewer.md).

    python -m tools.viewer_screenshot [--out docs/images/viewer.png] [--resolution 256]
                                      [--timing-resolution 512] [--frames 5]

Makes a one-subject synthetic dataset (train.synth, seed 3) at each resolution, writes the viewer
for its view with `hafmat_jax.viewer.write_viewer`, and opens the page in headless Chromium
(WebGL2 through SwiftShader, `tools.headless`): a screenshot of the whole window at
`--resolution`, then, at `--timing-resolution`, the milliseconds per whole frame (every light) and
per progressive pass (what a drag redraws) for the point light and each environment, as a
Markdown table. Nothing here is edited by hand afterwards.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import statistics
import tempfile
import time

import imageio.v3

from hafmat_jax import viewer
from hafmat_jax.predict import read_material_maps
from hafmat_jax.schema import MAP_NAMES
from tools import headless
from train import synth

ROOT = pathlib.Path(__file__).resolve().parents[1]

PANEL = 290  # the control panel's width plus a margin
PANEL_HEIGHT = 440
SCREENSHOT_QUERY = "env=real_1&yaw=60"


def make_view(folder: pathlib.Path, resolution: int) -> pathlib.Path:
    """A one-view synthetic dataset at `resolution`; returns its view folder."""
    synth.generate(folder, subjects=1, views=1, resolution=resolution, seed=3, progress=False)
    return next(iter(sorted(folder.glob("*/*/view_*"))))


def window_size(resolution: int) -> tuple[int, int]:
    """Canvas, photo beside it and the panel (viewer.html's layout: 8 px gaps)."""
    return 2 * resolution + 16 + PANEL, max(resolution, PANEL_HEIGHT)


def screenshot(page: pathlib.Path, resolution: int, out: pathlib.Path) -> None:
    width, height = window_size(resolution)
    with headless.Chromium(width, height) as browser:
        browser.open(headless.file_url(page, SCREENSHOT_QUERY))
        browser.wait_for("viewer.settled()")
        image = browser.screenshot()
    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.v3.imwrite(out, image, extension=".png", compress_level=9)


PASS_TIMES = """(() => {
  const times = [];
  for (let i = 0; i < %d; ++i) { viewer.progress.key = ""; times.push(viewer.step()); }
  return times;
})()"""


def frame_times(page: pathlib.Path, resolution: int, frames: int) -> list[tuple]:
    """Rows (light, lights K, ms per whole frame, CPU ms per whole frame, ms per pass, CPU ms per
    pass) for the point light, each environment and a map view (no shading)."""
    width, height = window_size(resolution)
    rows = []
    with headless.Chromium(width, height, timeout=600) as browser:

        def timed(expression):
            cpu = browser.cpu_seconds()
            wall = browser.evaluate(expression)
            return wall, (browser.cpu_seconds() - cpu) * 1000 / frames

        browser.open(headless.file_url(page))
        for light in ["point", *browser.evaluate("viewer.environments"), "view=normal"]:
            if light == "point":
                query = ""  # the Table 1 light
            else:
                query = light if light.startswith("view=") else f"env={light}"
            browser.open(headless.file_url(page, query))
            browser.evaluate("viewer.benchmark(1)")  # warm: shader variants, uploads
            frame, frame_cpu = timed(f"viewer.benchmark({frames})")
            passes, pass_cpu = timed(PASS_TIMES % frames)
            count = browser.evaluate("viewer.state.view === 'relit' ? viewer.progress.count : 0")
            name = "view=normal (no shading)" if light.startswith("view=") else light
            rows.append((name, count, frame, frame_cpu, statistics.median(passes), pass_cpu))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "docs" / "images" / "viewer.png")
    parser.add_argument("--resolution", type=int, default=256, help="maps of the screenshot")
    parser.add_argument("--timing-resolution", type=int, default=512, help="maps that are timed")
    parser.add_argument("--frames", type=int, default=5, help="frames per timing")
    parser.add_argument("--no-timing", action="store_true")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="hafmat-viewer-") as tmp_name:
        tmp = pathlib.Path(tmp_name)
        view = make_view(tmp / "shot", args.resolution)
        page = viewer.write_viewer(view, tmp / "shot.html")
        screenshot(page, args.resolution, args.out)
        print(f"wrote {args.out} ({SCREENSHOT_QUERY}, {args.resolution}x{args.resolution} maps)")
        if args.no_timing:
            return 0
        view = make_view(tmp / "timing", args.timing_resolution)
        # The shader skips pixels outside the mask, so time the view as it is and with a mask
        # that covers the whole frame (a photo predicted without a mask: every pixel shaded).
        full = tmp / "full_mask"
        full.mkdir()
        for name in MAP_NAMES:
            shutil.copy(view / f"{name}.png", full / f"{name}.png")
        environments = viewer.load_environments(view.parents[2])
        pages = {}
        for label, folder in (("view", view), ("full", full)):
            pages[label] = viewer.write_viewer(
                folder, tmp / f"{label}.html", photo=view / "image.png", environments=environments
            )
        _, mask = read_material_maps(view)
        body = float((mask > 0.5).mean())
        size = f"{args.timing_resolution}x{args.timing_resolution}"
        for label, page in pages.items():
            started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
            rows = frame_times(page, args.timing_resolution, args.frames)
            load = os.getloadavg()[0]
            shaded = (
                f"{body:.0%} of the pixels in the mask" if label == "view" else "full-frame mask"
            )
            print(
                f"\n{size} maps ({shaded}, page {page.stat().st_size / 1e6:.2f} MB), {started}, "
                f"{os.cpu_count()} CPUs, load average {load:.1f}"
            )
            print("| light | lights | whole frame: ms | CPU ms | one pass (a drag): ms | CPU ms |")
            print("|---|---|---|---|---|---|")
            for light, count, frame, frame_cpu, one_pass, pass_cpu in rows:
                print(
                    f"| {light} | {count} | {frame:.0f} | {frame_cpu:.0f} | {one_pass:.0f} "
                    f"| {pass_cpu:.0f} |"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
