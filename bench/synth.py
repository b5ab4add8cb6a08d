"""Synthetic-data generator benchmark (issue 4): samples per second of `hafmat synth`.

For each resolution, a warm-up generation (1 subject x 1 view) pays for loading the assets and for
jit compilation; then `train.synth.generate` writes `--subjects` x `--views` samples (all maps, all
seven renders, PNG writing included) and the wall time gives samples/s. The CPU time the process
used (all threads) per sample is printed too: on a shared, oversubscribed machine the wall rate
says more about the neighbours than about the generator, and `1 / (CPU s per sample)` is the rate
one idle core would give. A per-stage breakdown of one
view (rasterising, maps and priors, rendering, writing) follows, from direct calls of the stages.

Run from the repository root:

    .venv/bin/python -m bench.synth                         # 256² and 512²
    .venv/bin/python -m bench.synth --sizes 128 --subjects 2 --views 2 --json /tmp/synth.json
"""

import argparse
import os
import pathlib
import tempfile
import time

import numpy as np

from bench import _common
from hafmat_jax import body, body_guidance, raster, relight
from hafmat_jax.schema import ENVMAP_NAMES, IMAGE, MAP_NAMES
from train import synth
from train.synth import (
    envmaps,
    maps,
    priors,
    render,
    shadows,
    subjects,
    view,
    writer,
)


def stage_times(size, repeats):
    """Median milliseconds of each stage of one view at `size`² (after a warm-up view)."""
    with tempfile.TemporaryDirectory() as folder:
        root = pathlib.Path(folder)
        meta = {"envmaps": envmaps.write_envmaps(root)}
        lights = relight.lights_from_meta(root, meta)
        subject = synth.sample_subject(0, 0)
        built = synth.build_subject(subject)
        files, _ = synth.make_view(subject, built, 0, 0, size, lights)
        assets = body.load_assets()
        rng = np.random.default_rng(0)
        shared_rng = np.random.default_rng(1)  # the subject's shared prior error (view.make_view)
        camera = subjects.frame_camera(built.posed, 20.0, rng)
        points = camera.points(built.posed)
        normals = camera.directions(body.vertex_normals(built.posed, assets.triangles))
        fragments = raster.rasterize(points, assets.triangles, size, size)
        mask = fragments.triangle >= 0
        gt = {name: files[name] for name in MAP_NAMES}
        environment = envmaps.photo_hdris()[0]
        photo_lights = relight.sample_envmap(environment[1], envmaps.ENV_SAMPLES, _key(), 0.0)
        background = envmaps.background(environment[2], 1.0, 0.0, size)

        classes = maps.material_maps(assets, built.fields, built.look, fragments, normals)[1]
        environments = [photo_lights] + [lights[name] for name in ENVMAP_NAMES]
        visibility = view.view_visibility(
            built, camera, fragments, mask, environments, lights["point"]
        )
        photo = files[IMAGE]
        vertex_normals = body.vertex_normals(built.posed, assets.triangles)

        stages = {
            "skin + normals (a view does 2)": lambda: body.vertex_normals(
                subjects.posed_body(subject.shape, subject.pose)[2], assets.triangles
            ),
            "rasterise (a view does 2)": lambda: raster.rasterize(
                points, assets.triangles, size, size
            ),
            "GT maps": lambda: maps.material_maps(
                assets, built.fields, built.look, fragments, normals
            ),
            "shadow visibility (once per subject)": lambda: shadows.subject_visibility(
                built.posed, vertex_normals, assets.triangles
            ),
            "visibility of the view's lights": lambda: view.view_visibility(
                built, camera, fragments, mask, environments, lights["point"]
            ),
            "DensePose + HM + AFHR priors": lambda: (
                body_guidance.densepose_map(fragments),
                priors.priors(gt, classes, photo, mask, photo_lights, rng, shared_rng),
            ),
            "render photo + 6 relit (shadowed)": lambda: render.render_view(
                gt, mask, photo_lights, lights, background, visibility
            ),
            "write 24 PNGs": lambda: writer.write_maps(root / "bench_view", files),
        }
        rows = []
        for name, function in stages.items():
            timing = _common.time_call(function, repeats=repeats, warmup=1)
            rows.append({"stage": name, "size": size, "ms": timing["median_ms"]})
        return rows, float(mask.mean())


def _key():
    import jax

    return jax.random.key(0)


def _cpu_seconds():
    """User + system CPU time of this process, all threads (XLA's, the PNG writers')."""
    times = os.times()
    return times.user + times.system


def throughput(size, subjects, views):
    """Samples per second of a whole `generate` call at `size`² after a warm-up generation."""
    with tempfile.TemporaryDirectory() as folder:
        root = pathlib.Path(folder)
        synth.generate(root / "warmup", subjects=1, views=1, resolution=size, progress=False)
        start, cpu_start = time.perf_counter(), _cpu_seconds()
        synth.generate(
            root / "data", subjects=subjects, views=views, resolution=size, progress=False
        )
        seconds = time.perf_counter() - start
        cpu = _cpu_seconds() - cpu_start
        megabytes = sum(p.stat().st_size for p in (root / "data").rglob("*") if p.is_file()) / 1e6
    samples = subjects * views
    return {
        "size": size,
        "samples": samples,
        "seconds": seconds,
        "samples_per_s": samples / seconds,
        "cpu_s_per_sample": cpu / samples,
        "cores_used": cpu / seconds,
        "MB_per_sample": megabytes / samples,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    parser.add_argument("--subjects", type=int, default=4)
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="repeats of each stage timing")
    parser.add_argument("--json", help="also write the numbers here")
    args = parser.parse_args(argv)

    info = _common.machine()
    info["load_average_at_start"] = os.getloadavg()
    print(f"machine: {info['cpu']}, {info['cores']} cores, jax {info['jax']}, {info['date_utc']}")
    print(f"load average at start: {info['load_average_at_start']}")
    results = {"machine": info, "throughput": [], "stages": []}
    for size in args.sizes:
        results["throughput"].append(throughput(size, args.subjects, args.views))
    print(
        _common.format_table(
            results["throughput"],
            [
                ("size", "size"),
                ("samples", "samples"),
                ("seconds", "wall s"),
                ("samples_per_s", "samples/s"),
                ("cpu_s_per_sample", "CPU s/sample"),
                ("cores_used", "cores busy"),
                ("MB_per_sample", "MB/sample"),
            ],
        )
    )
    for size in args.sizes:
        rows, coverage = stage_times(size, args.repeats)
        results["stages"] += rows
        print(
            f"\none view at {size}² (body covers {coverage:.0%} of the frame), median of repeats:"
        )
        print(_common.format_table(rows, [("stage", "stage"), ("ms", "ms")]))
    info["load_average_at_end"] = os.getloadavg()
    print(f"\nload average at end: {info['load_average_at_end']}")
    if args.json:
        _common.write_json(args.json, results)


if __name__ == "__main__":
    main()
