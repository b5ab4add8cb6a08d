"""Fig. 5 of the paper: the MAFFM fusion weights w_g (eq. 6) of each decoder, and what they weigh.

For a few test views this draws w_g of the three decoders at the shallow (H/2) and medium (H/16)
stage as one PNG, computes the mean w_g per decoder and stage over the body, and, because eq. 5-7
give one weight for all guidance together, a per-component reading: the change in mean w_g when
one guidance component (image, P-Nor, DensePose, HM, AFHR) is zeroed at inference. Zeroing is done
on the guidance encoder's input: the component's input channels of its first convolution are set
to zero, which equals feeding zeros for that component to the guidance branch only (the photo
still reaches the feature encoder). The paper's two claims are checked against both readings.

Command: ``hafmat fig5 --checkpoint RUN --data DIR --out docs/results [--views 4]`` writes
OUT/fig5.png and OUT/fig5.json.
"""

from __future__ import annotations

import json
import pathlib

import jax
import numpy as np

from hafmat_jax import guidance, model, schema
from hafmat_jax.errors import InputError
from hafmat_jax.figures import contact_sheet
from hafmat_jax.weights import atomic_write

STAGES = ("shallow", "medium")
DECODERS = tuple(model.DECODER_CHANNELS)
#: The guidance components of the per-component reading -> the dataset components they cover.
COMPONENT_GROUPS = {
    "image": ("image",),
    "P-Nor": ("pnor",),
    "DensePose": ("densepose",),
    "HM": schema.HM_COMPONENTS,
    "AFHR": schema.AFHR_COMPONENTS,
}
#: The paper's two claims about Fig. 5 (§3, "Guided Material Decoding"), as (decoder, group,
#: the stage that should weigh more, the other stage).
PAPER_CLAIMS = (
    (
        "P-Nor: the normal decoder weights it more at the shallow stage than at the medium stage",
        (("normal", "P-Nor", "shallow", "medium"),),
    ),
    (
        "image and DensePose: the diffuse and SSR decoders weight them more at the medium stage",
        tuple(
            (d, g, "medium", "shallow") for g in ("image", "DensePose") for d in ("diffuse", "ssr")
        ),
    ),
)


def _key(decoder: str, stage: str) -> str:
    return f"{decoder}/{stage}"


def zero_components(params: dict, cfg, names) -> dict:
    """Params whose guidance encoder ignores the components `names` (their input channels zeroed).

    The first guidance-encoder layer is a convolution of the concatenated components
    (`guidance.assemble`, in `components_for(cfg)` order) with zero padding, so zeroing a
    component's input-channel slice of its kernel equals feeding zeros for that component.
    """
    kernel = params["guidance_encoder"]["block1"]["conv"]["w"]  # [k, k, in, out]
    keep = np.ones(kernel.shape[2], np.float32)
    offset = 0
    for name in guidance.components_for(cfg):
        width = schema.GUIDANCE_COMPONENTS[name]
        if name in names:
            keep[offset : offset + width] = 0.0
        offset += width
    if offset != kernel.shape[2]:
        raise InputError(f"guidance encoder takes {kernel.shape[2]} channels, components {offset}")
    encoder = params["guidance_encoder"]
    block1 = {
        **encoder["block1"],
        "conv": {**encoder["block1"]["conv"], "w": kernel * keep[:, None]},
    }
    return {**params, "guidance_encoder": {**encoder, "block1": block1}}


def body_means(fusion_weights: dict, mask: np.ndarray) -> dict[str, list[float]]:
    """Mean w_g over the body of each view, per decoder and stage.

    Args:
        fusion_weights: Output.fusion_weights, {"<decoder>/<stage>": [B, h, w, 2]} ([w_g, w_d]).
        mask: [B, H, W, 1]; area-averaged to each stage's grid, pixels over half covered count.

    Returns:
        {"<decoder>/<stage>": [mean w_g of each view]}.
    """
    means = {}
    for key, weights in fusion_weights.items():
        w_g = np.asarray(weights)[..., 0]
        batch, height, width = w_g.shape
        factor = mask.shape[1] // height
        pooled = mask[..., 0].reshape(batch, height, factor, width, factor).mean(axis=(2, 4))
        body = pooled > 0.5
        means[key] = [
            float(w_g[b][body[b]].mean()) if body[b].any() else float("nan") for b in range(batch)
        ]
    return means


def _inputs(batch: dict, cfg) -> dict:
    names = model.input_names(cfg)
    return {name: np.asarray(batch[name]) for name in names}


def measure(params: dict, cfg, batch: dict) -> dict:
    """The Fig. 5 numbers of one batch of views.

    Returns:
        {"mean_w_g": {key: mean over views}, "per_view": {key: [per view]}, "change": {group:
        {key: mean w_g minus mean w_g with the group zeroed}} (groups the model uses), "claims"}.

    Raises:
        InputError: a model without MAFFM (no fusion weights).
    """
    if not (cfg.use_guidance and cfg.use_maffm):
        raise InputError("Fig. 5 needs a model with MAFFM guidance fusion (not w/o Guid/MAFFM)")
    inputs = _inputs(batch, cfg)
    mask = np.asarray(batch[schema.MASK])
    base = body_means(jax.device_get(model.apply(params, inputs, cfg).fusion_weights), mask)
    mean = {k: float(np.nanmean(v)) for k, v in base.items()}
    used = set(guidance.components_for(cfg))
    change = {}
    for group, names in COMPONENT_GROUPS.items():
        if not used.intersection(names):
            continue
        zeroed = model.apply(zero_components(params, cfg, names), inputs, cfg).fusion_weights
        means = body_means(jax.device_get(zeroed), mask)
        change[group] = {k: mean[k] - float(np.nanmean(v)) for k, v in means.items()}
    return {
        "mean_w_g": mean,
        "per_view": base,
        "change": change,
        "claims": check_claims(mean, change),
    }


def check_claims(mean: dict, change: dict) -> list[dict]:
    """The paper's two claims against the per-component reading and the raw mean w_g.

    Per component: the drop in mean w_g when the component is zeroed should be larger at the
    stage the claim names. Raw: the mean w_g itself should be larger there (what Fig. 5 shows).
    """
    claims = []
    for text, comparisons in PAPER_CLAIMS:
        checks = []
        for decoder, group, more, less in comparisons:
            entry = {
                "decoder": decoder,
                "component": group,
                "higher": more,
                "lower": less,
                "raw": [mean[_key(decoder, more)], mean[_key(decoder, less)]],
                "raw_agrees": mean[_key(decoder, more)] > mean[_key(decoder, less)],
            }
            if group in change:
                drop = [change[group][_key(decoder, more)], change[group][_key(decoder, less)]]
                entry.update(change=drop, agrees=drop[0] > drop[1])
            else:
                entry.update(change=None, agrees=None)
            checks.append(entry)
        decided = [c["agrees"] for c in checks if c["agrees"] is not None]
        claims.append(
            {
                "claim": text,
                "checks": checks,
                "agrees": all(decided) if decided else None,
                "raw_agrees": all(c["raw_agrees"] for c in checks),
            }
        )
    return claims


def _upsample(grid: np.ndarray, size: int) -> np.ndarray:
    """A [h, w] map blown up to [size, size] by pixel repetition (its cells stay visible)."""
    return np.kron(grid, np.ones((size // grid.shape[0], size // grid.shape[1]), grid.dtype))


def figure(batch: dict, fusion_weights: dict) -> np.ndarray:
    """One sheet like the paper's Fig. 5: per view the photo, then w_g of each decoder at the
    shallow and medium stage (grey: black 0, white 1; the last column is that scale)."""
    images = np.asarray(batch["image"])
    size = images.shape[1]
    scale = np.repeat(np.linspace(1.0, 0.0, size, dtype=np.float32)[:, None], size // 8, axis=1)
    rows = []
    for b in range(images.shape[0]):
        row = [images[b]]
        for decoder in DECODERS:
            for stage in STAGES:
                w_g = np.asarray(fusion_weights[_key(decoder, stage)])[b, ..., 0]
                row.append(_upsample(w_g, size)[..., None])
        row.append(
            np.pad(scale, ((0, 0), (0, size - scale.shape[1])), constant_values=0.12)[..., None]
        )
        rows.append(row)
    labels = [
        "INPUT",
        *(f"{d[:4].upper()} {s[0].upper()}" for d in DECODERS for s in STAGES),
        "0-1",
    ]
    return contact_sheet(rows, column_labels=labels)


def run(checkpoint_path, data_dir, out_dir, *, views: int = 4, split: str = "test") -> dict:
    """Fig. 5 of a checkpoint on the first `views` views of a split: OUT/fig5.png and fig5.json.

    Returns:
        The JSON's content (`measure`, plus the checkpoint, step, split and views).
    """
    from hafmat_jax import io
    from train import data
    from train.training.checkpoint import load_model

    if views < 1:
        raise InputError(f"--views must be >= 1, got {views}")
    params, cfg, meta = load_model(checkpoint_path)
    dataset = data.Dataset(data_dir, split, components=model.guidance_inputs(cfg))
    if len(dataset) == 0:
        raise InputError(f"{data_dir}/{split}: no samples")
    with dataset:
        batches = dataset.batches(
            min(views, len(dataset)), seed=0, drop_last=False, prefetch=0, shard=(0, 1)
        )
        batch = next(iter(batches))
        batches.close()
    result = measure(params, cfg, batch)
    weights = jax.device_get(model.apply(params, _inputs(batch, cfg), cfg).fusion_weights)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    io.write_png(out / "fig5.png", figure(batch, weights))
    result.update(
        checkpoint=str(checkpoint_path),
        step=meta.get("step"),
        split=split,
        views=int(np.asarray(batch[schema.MASK]).shape[0]),
        figure="fig5.png",
    )
    atomic_write(out / "fig5.json", json.dumps(result, indent=2) + "\n")
    return result
