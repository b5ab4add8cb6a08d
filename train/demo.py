"""`hafmat demo`: the README's main job, end to end on a CPU in a few minutes.

1. synthesise a small dataset from the vendored body and HDRIs (`hafmat synth`),
2. train the small preset on it (`hafmat train`) as the shipped model is trained: w/o material
   priors (image, P-Nor and DensePose guidance: what a real photo can be given, since no material
   estimator's maps exist for it) with the prior-residual head (its normal map a correction on
   P-Nor; a labelled deviation from the paper, docs/model.md),
3. print Table 1 on its test split (`hafmat eval`),
4. predict the materials of scikit-image's astronaut photo (a real person) as `hafmat predict`
   does by default: the person's mask found and the body fitted to make P-Nor and DensePose,
5. relight them under two vendored HDRIs (`hafmat relight`),
6. write a figure of it all (demo.png).
"""

from __future__ import annotations

import functools
import pathlib
from typing import Any

import numpy as np

from hafmat_jax import figures, guidance, io, photo_guidance, predict
from hafmat_jax.errors import InputError
from hafmat_jax.relight import environment_frames, render_frames, srgb_frames
from train import synth
from train.console import Console
from train.experiments import evaluate, table1
from train.training import checkpoint, loop
from train.training.config import TrainConfig

ASSETS = pathlib.Path(__file__).resolve().parents[1] / "assets"
#: What the demo trains: the shipped model's recipe (assets/models/README.md), shorter.
DEMO_MODEL: dict[str, Any] = {
    "ablation": "wo_mprior",
    "prior_head": "residual",
    "schedule": "cosine",
}
#: Warmup steps of the demo's schedule (at most a fifth of --steps, so short runs work too).
DEMO_WARMUP = 20
#: The two HDRIs the astronaut is relit under.
RELIGHT_HDRIS = ("hdri/pmndrs/sunset.exr", "hdri/blender/studio.exr")
DEFAULTS = {"subjects": 10, "views": 2, "resolution": 128, "steps": 200, "seed": 0}
#: L_relit renders an 8-light Fibonacci rig in the demo instead of the paper's 37 (rendering
#: dominates a small-preset step on a CPU); `hafmat train` uses 37 by default.
DEMO_RELIT_LIGHTS = 8


def demo(
    out="demo_out",
    *,
    steps: int = DEFAULTS["steps"],
    subjects: int = DEFAULTS["subjects"],
    views: int = DEFAULTS["views"],
    resolution: int = DEFAULTS["resolution"],
    seed: int = DEFAULTS["seed"],
    progress: bool = True,
) -> dict[str, pathlib.Path]:
    """Run the whole demo; returns the paths of what it wrote, by name."""
    if resolution % 128:
        raise InputError(f"--resolution {resolution} is not a multiple of 128")
    out = pathlib.Path(out)
    data_dir, run_dir = out / "data", out / "run"
    # Built first, so a bad setting is refused before anything is written.
    config = TrainConfig(
        data=data_dir,
        out=run_dir,
        preset="small",
        **DEMO_MODEL,
        warmup=min(DEMO_WARMUP, steps // 5),
        steps=steps,
        seed=seed,
        checkpoint_every=steps,
        eval_every=0,
        relit_lights=DEMO_RELIT_LIGHTS,
        lr=1e-3,
        log_every=10,
        progress=progress,
        resume=checkpoint.latest_checkpoint(run_dir) is not None,
    )
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, pathlib.Path] = {}
    console = Console()
    timed = functools.partial(console.timed, tag="demo")

    with timed(f"synthesising {subjects} subjects x {views} views -> {data_dir}"):
        synth.generate(
            data_dir,
            subjects=subjects,
            views=views,
            resolution=resolution,
            seed=seed,
            overwrite=True,
            progress=progress,
            console=console,
        )
        written["data_preview"] = synth.preview_sheet(data_dir, out / "data_preview.png", count=4)
        console.say(f"[demo] wrote {written['data_preview']}")

    label = evaluate.model_label(config.preset, config.ablation)
    head = "the prior-residual head (normal: a correction on P-Nor; not the paper's heads)"
    with timed(f"training {label} with {head} for {steps} steps -> {run_dir}"):
        loop.train_or_raise(config, console)
    params, cfg, _ = checkpoint.load_model(run_dir)

    with timed("evaluating on the test split (Table 1)"):
        row = table1.evaluate_model(params, cfg, data_dir, progress=progress, console=console)
        table = evaluate.format_table({label: row}, f"Table 1: {split_title(data_dir)}")
        print(table)
        written["table1"] = out / "table1.json"
        evaluate.write_results(written["table1"], {label: row})

    with timed("predicting the materials of the astronaut photo"):
        image, mask, maps = predict_astronaut(params, cfg, out, resolution, console)
        written["astronaut"] = out / "astronaut"

    with timed("relighting the astronaut under two vendored HDRIs"):
        relit = relight_astronaut(maps, mask, out, seed)
        written.update({f"relit_{name}": out / f"astronaut_relit_{name}.png" for name in relit})

    with timed("writing an interactive viewer of the astronaut's materials"):
        from hafmat_jax import viewer

        environments = viewer.load_environments(data_dir)
        written["viewer"] = viewer.write_viewer(
            out / "astronaut", out / "astronaut" / "viewer.html", environments=environments
        )

    written["figure"] = out / "demo.png"
    io.write_png(written["figure"], demo_figure(image, maps, relit, out / "data_preview.png", mask))
    for name, path in written.items():
        console.say(f"[demo] {name}: {path}")
    return written


def predict_astronaut(params, cfg, out: pathlib.Path, resolution: int, console: Console):
    """scikit-image's astronaut predicted as `hafmat predict` does by default (the person's mask
    found, the body fitted for the guidance the model needs), written to `out/astronaut/`.

    Returns:
      (image [h, w, 3], mask [h, w, 1], maps): at the model's size.
    """
    from skimage import data as skimage_data

    photo_path = out / "astronaut.png"
    io.write_png(photo_path, skimage_data.astronaut() / 255.0)
    image, _ = predict.read_photo(photo_path)
    height, width = image.shape[:2]
    layout = predict.plan_layout(height, width, resolution)
    size = predict.model_size(layout)
    made = photo_guidance.make_guidance(
        image, guidance.components_for(cfg), size, name=str(photo_path)
    )
    for line in made.notes:
        console.say(f"[demo] {line}")
    for line in made.warnings:
        console.warn(line)
    maps = predict.predict_photo(params, cfg, image, made.mask, made.maps, resolution)
    image, mask = predict.at_size(image, made.mask, size)
    predict.write_prediction(
        out / "astronaut",
        image,
        mask,
        maps,
        overwrite=True,
        layout=layout,
        guidance_maps=made.maps,
        record={"guidance": {"source": "auto", **made.record}},
    )
    console.say(f"[demo] {predict.size_note(layout, maps['normal'].shape[:2])}")
    return image, mask, maps


def relight_astronaut(maps, mask, out: pathlib.Path, seed: int) -> dict[str, np.ndarray]:
    """The maps relit under each of `RELIGHT_HDRIS` (its mean radiance scaled to 0.6, a comparable
    exposure for both), written as `out/astronaut_relit_NAME.png`; {NAME: [h, w, 3] sRGB}."""
    relit = {}
    materials = predict.materials_of(maps)
    for relative in RELIGHT_HDRIS:
        env = io.read_exr(ASSETS / relative)[..., :3]
        env = env / max(float(np.mean(env)), 1e-6) * 0.6
        lights = environment_frames(env, [0.0], samples=512, seed=seed)
        name = pathlib.Path(relative).stem
        relit[name] = srgb_frames(render_frames(materials, mask, lights)[0])
        io.write_png(out / f"astronaut_relit_{name}.png", relit[name])
    return relit


#: The headings of demo.png's two halves.
FIGURE_TITLES = (
    "a real photo (scikit-image astronaut): its predicted maps and relit images",
    "the synthetic training data (data_preview.png): photo, mask, true maps, guidance, relit",
)


def split_title(data_dir) -> str:
    """`DATA, split test: N samples (M subjects)`: what a Table 1 of the demo was scored on."""
    from train import data

    with data.Dataset(data_dir, "test", validate=False) as dataset:
        samples = len(dataset)
        subjects = len(dataset.meta.get("splits", {}).get("test", ()))
    return (
        f"{data_dir}, split test: {samples} sample{'s' * (samples != 1)} "
        f"({subjects} subject{'s' * (subjects != 1)})"
    )


def demo_figure(image, maps, relit, preview_path, mask=None) -> np.ndarray:
    """The astronaut, its five maps (scalar maps in viridis with their colour bars, black outside
    `mask` [H, W, 1] when given) and relit images, above the data preview; each half under its
    heading (`FIGURE_TITLES`)."""
    size = figures.display_size(*np.shape(image)[:2])
    top = figures.contact_sheet(
        [[image, *figures.map_cells(maps, mask), *relit.values()]],
        ["astronaut", *figures.MAP_LABELS.values(), *(f"relit {n}" for n in relit)],
        cell_size=size,
    )
    preview = io.read_image(preview_path)[..., :3]
    width = max(top.shape[1], preview.shape[1])
    pad = lambda a: np.pad(a, ((0, 0), (0, width - a.shape[1]), (0, 0)), constant_values=0.12)  # noqa: E731
    halves = zip((top, preview), FIGURE_TITLES)
    return np.concatenate([figures.titled(pad(half), title) for half, title in halves], axis=0)
