"""The guidance a photo gets by itself (`hafmat predict --guidance auto`, the default).

From the photo alone: the person's mask (`hafmat_jax.person.find_person`, mediapipe's pose
landmarker), and the fitted body's P-Nor and DensePose (`hafmat_jax.body_fit`, drawn by the code
that draws a dataset view's). The two material priors (HM, AFHR) come from networks this project
does not ship, so a model that needs them still needs `--guidance DIR`.

    made = make_guidance(image, needed=("pnor", "densepose"), size=(h, w))
    made.mask        # [H, W, 1] float32 {0, 1}: the given mask, else the person's
    made.maps        # {"pnor": [h, w, 3], "densepose": [h, w, 3]} float32, stored encodings
    made.notes       # lines saying what was done (`hafmat predict` prints them)
    made.record      # the same for prediction.json

A photo without one usable person (none, two, a close-up without a body) raises InputError with
one line naming the photo (`find_person`'s checks); a body fit that stops abnormally adds a
`warnings` entry instead (the maps are still drawn).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from PIL import Image

from hafmat_jax import schema
from hafmat_jax.errors import InputError

AUTO_COMPONENTS: tuple[str, ...] = ("pnor", "densepose")
"""The guidance components `make_guidance` draws from the fitted body."""

MASK_THRESHOLD = 0.5
"""A pixel is the person's where `find_person`'s soft mask exceeds this."""


class MadeGuidance(NamedTuple):
    """`make_guidance`'s result (see the module doc)."""

    mask: np.ndarray
    maps: dict
    notes: list
    warnings: list
    record: dict


def check_components(needed: Sequence[str], where: str = "--guidance auto") -> list[str]:
    """The components of `needed` (a model's, `guidance.components_for`) that `make_guidance`
    must draw (the photo excluded).

    Raises:
        InputError: `needed` holds components it cannot make (the material priors).
    """
    wanted = [name for name in needed if name != schema.IMAGE]
    missing = [name for name in wanted if name not in AUTO_COMPONENTS]
    if missing:
        raise InputError(
            f"{where} makes {' and '.join(AUTO_COMPONENTS)} from the photo, but the checkpoint "
            f"also needs {', '.join(missing)} (the material priors' maps): give them with "
            "--guidance DIR, or use a model without them (the default model, or a wo_mprior run)"
        )
    return wanted


def make_guidance(
    image: np.ndarray,
    needed: Sequence[str],
    size: tuple[int, int],
    mask: np.ndarray | None = None,
    *,
    name: str = "image",
) -> MadeGuidance:
    """The mask and the guidance maps a model needs, made from the photo.

    Args:
        image: [H, W, 3] sRGB photo in [0, 1].
        needed: the model's guidance components (`hafmat_jax.guidance.components_for(cfg)`).
        size: (h, w) to draw the maps at (the model's view of the photo, `predict.model_size`).
        mask: [H, W, 1] mask given with the photo (a file or its alpha), used as it is (and as
            the silhouette the body is fitted to); None: the person's mask from the photo.
        name: what messages call the photo.

    Returns:
        `MadeGuidance`.

    Raises:
        InputError: components it cannot make (`check_components`), no usable person in the
            photo (`find_person`), or the mediapipe extra missing.
    """
    from hafmat_jax import body_fit, person

    wanted = check_components(needed)
    notes: list[str] = []
    warned: list[str] = []
    record: dict[str, Any] = {"components": wanted}
    if not wanted and mask is not None:
        record["mask"] = "given"
        return MadeGuidance(mask, {}, notes, warned, record)
    started = time.perf_counter()
    found = person.find_person(image, name=name)
    if mask is None:
        mask = (found.mask > MASK_THRESHOLD)[..., None].astype(np.float32)
        share = float(mask.mean())
        notes.append(f"mask: the person found in the photo ({100 * share:.0f}% of the frame)")
        record["mask"] = "found"
        record["mask_share"] = share
    else:
        found = found._replace(mask=np.asarray(mask[..., 0], np.float32))
        record["mask"] = "given"
    record["find_person_s"] = time.perf_counter() - started
    maps = {}
    if wanted:
        started = time.perf_counter()
        fit = body_fit.fit_body(image, found, name=name)
        drawn = body_fit.guidance_maps(fit, size)
        maps = {component: np.asarray(drawn[component], np.float32) for component in wanted}
        seconds = time.perf_counter() - started
        error = float(np.nanmedian(fit.keypoint_error_px))
        covered = _overlap(drawn["mask"], mask, size)
        notes.append(
            f"guidance: fitted the body to the photo in {seconds:.1f} s (keypoints within "
            f"{error:.1f} px, median; silhouette IoU {covered:.2f} with the mask) and drew "
            f"{' and '.join(wanted)} at {size[0]}x{size[1]}"
        )
        if not fit.success:
            warned.append(
                f"{name}: the body fit stopped early (solver steps {fit.num_steps}); the "
                "P-Nor and DensePose guidance may be off"
            )
        record.update(
            fit_s=seconds,
            keypoint_error_px_median=error,
            silhouette_iou=covered,
            sliders=dict(zip(body_fit.SLIDERS, map(float, fit.sliders), strict=True)),
            fit_success=bool(fit.success),
            size=[int(size[0]), int(size[1])],
        )
    return MadeGuidance(mask, maps, notes, warned, record)


def _overlap(fitted: np.ndarray, mask: np.ndarray, size: tuple[int, int]) -> float:
    """IoU of the fitted body's silhouette ([h, w, 1] at `size`) and the photo's mask."""
    pixels = Image.fromarray(np.asarray(mask[..., 0] > 0.5, np.uint8))
    small = np.asarray(pixels.resize(size[::-1], Image.Resampling.NEAREST))[..., None] > 0
    drawn = np.asarray(fitted) > 0.5
    union = np.logical_or(small, drawn).sum()
    return float(np.logical_and(small, drawn).sum() / union) if union else 0.0
