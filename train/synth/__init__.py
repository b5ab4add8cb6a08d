"""`hafmat synth`: the synthetic human dataset generator (docs/data.md).

A subject is one MakeHuman body (macro shape, skin, clothes, pose); each of its views turns the body
(yaw within ±45°) in front of the orthographic camera and lights it with a random vendored HDRI.
The relit images are `bsdf.render` of the GT maps *as written* under the lights that
`hafmat_jax.relight.lights_from_meta` builds from meta.json, so anyone can re-render them.

Modules, in the order a sample is made:

The MakeHuman body (`hafmat_jax.body`), the rasteriser (`hafmat_jax.raster`) and the P-Nor /
DensePose drawing (`hafmat_jax.body_guidance`) live in `hafmat_jax`, which a photo's body fit
(`hafmat_jax.body_fit`) shares.

- `subjects`: random shape, pose and skin tone of a subject; the camera framing of a view.
- `look`: what a subject wears (skin, garments, patterns) and where the clothes end.
- `maps`: the five ground-truth material maps of a view.
- `guidance`: P-Nor's imperfect body fit; `priors`: the HM / AFHR priors.
- `envmaps`: the photos' HDRIs, the relighting maps in `envmaps/`, photo backdrops.
- `render`: the photo and the six relit images (`bsdf.render`).
- `view`: one sample, every map of it.
- `writer`: the output folder (checks, staging, overwrite), the PNGs and meta.json.
- `generator`: `generate`, the whole dataset.
- `preview`: the contact sheet of a few views.

    from train import synth
    synth.generate("data/synth", subjects=8, views=2, resolution=256, seed=0)
    synth.preview_sheet("data/synth", "sheet.png", count=4, split="train")
"""

from train.synth.envmaps import ENV_SAMPLES, photo_hdris, relighting_environments, write_envmaps
from train.synth.generator import (
    TEST_FRACTION,
    check_arguments,
    describe_split,
    generate,
    presets_for,
    split_subjects,
)
from train.synth.preview import PREVIEW_COLUMNS, preview_sheet
from train.synth.render import render_view
from train.synth.subjects import Subject, frame_camera, sample_subject
from train.synth.view import SubjectBody, build_subject, make_view

__all__ = [
    "ENV_SAMPLES",
    "PREVIEW_COLUMNS",
    "TEST_FRACTION",
    "Subject",
    "SubjectBody",
    "build_subject",
    "check_arguments",
    "describe_split",
    "frame_camera",
    "generate",
    "make_view",
    "photo_hdris",
    "presets_for",
    "preview_sheet",
    "relighting_environments",
    "render_view",
    "sample_subject",
    "split_subjects",
    "write_envmaps",
]
