"""The training loss of the paper: L_total = L_material + L_relit (eq. 9-11).

Maps are compared in their stored encodings (docs/conventions.md): normal (n+1)/2, diffuse sRGB,
roughness, specular and sss linear. Every L1 is masked: it is the mean absolute difference over the
foreground pixels (mask > 0, weighted by the mask) and channels of the whole batch, so a global
batch gives the same loss however it is split across devices.

L_relit renders ground truth and prediction under the M = 37 point lights of the hemisphere rig with
`bsdf` and compares the sRGB images with an L1 and a VGG16 perceptual term. The prediction arrives
as the model's shader-ready `Output.materials` (eq. 10 still compares the stored encodings
`Output.maps`); only the ground truth is decoded here. The L1 accumulates per pixel inside one pass
over the lights (`bsdf.render_reduce`). The VGG term on 37 full-resolution renders would dominate
the step, so it uses `LossConfig.vgg_lights` lights drawn at random each step (default 4; the L1
always uses all 37), rendered with `bsdf.render_each`. Without VGG weights the VGG term is off.
"""

from __future__ import annotations

import dataclasses
import functools
import operator

import jax
import jax.numpy as jnp
from jax import lax

import bsdf
from bsdf import vec
from hafmat_jax.schema import MAP_NAMES
from train.training import vgg

DEFAULT_VGG_LIGHTS = 4
"""Rig lights the VGG term renders per step unless LossConfig says otherwise (at most M)."""


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Settings of eq. 9-11 (hashable: it is static under jit).

    Attributes:
        num_lights: M of eq. 11, the point lights of the hemisphere rig (>= 1).
        light_radius: the rig radius R (docs/conventions.md#lights).
        vgg_lights: how many of the M lights, drawn at random per step, the VGG term renders
            (0 <= vgg_lights <= num_lights); None (the default) means
            min(DEFAULT_VGG_LIGHTS, num_lights).
        vgg_weight: weight of the VGG term inside the per-light loss of eq. 11 (L1 + w * VGG).
    """

    num_lights: int = 37
    light_radius: float = 3.0
    vgg_lights: int | None = None
    vgg_weight: float = 1.0

    def __post_init__(self):
        if _not_int(self.num_lights) or self.num_lights < 1:
            raise ValueError(f"num_lights must be an integer >= 1, got {self.num_lights!r}")
        if self.vgg_lights is None:
            # Frozen: the resolved value is stored, so equal configs hash alike.
            object.__setattr__(self, "vgg_lights", min(DEFAULT_VGG_LIGHTS, self.num_lights))
        if _not_int(self.vgg_lights) or not 0 <= self.vgg_lights <= self.num_lights:
            raise ValueError(
                f"vgg_lights must be an integer from 0 to num_lights ({self.num_lights}), "
                f"got {self.vgg_lights!r}"
            )


def _not_int(value) -> bool:
    return isinstance(value, bool) or not isinstance(value, int)


def masked_l1(prediction: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean absolute difference over the masked pixels and the channels.

    Args:
        prediction: [B, H, W, C].
        target: [B, H, W, C].
        mask: [B, H, W, 1] foreground weights in [0, 1].

    Returns:
        [] scalar; 0 for an empty mask.
    """
    channels = prediction.shape[-1]
    total = jnp.sum(jnp.abs(prediction - target) * mask)
    return vec.safe_div(total, jnp.sum(mask) * channels)


def material_loss(
    predicted: dict[str, jax.Array], target: dict[str, jax.Array], mask: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L_material = L_n + L_d + L_r + L_s + L_sss, each a masked L1 in stored encodings (eq. 10).

    Args:
        predicted: {"normal": [B, H, W, 3], "diffuse": [B, H, W, 3], "roughness": [B, H, W, 1],
            "specular": [B, H, W, 1], "sss": [B, H, W, 1]} in stored encodings.
        target: the ground-truth maps, same names, shapes and encodings.
        mask: [B, H, W, 1].

    Returns:
        (L_material [], {map name: its masked L1 []}).
    """
    terms = {
        name: masked_l1(predicted[name].astype(mask.dtype), target[name].astype(mask.dtype), mask)
        for name in MAP_NAMES
    }
    # reduce, not sum: no int 0 start, so the total is typed (and is) an Array.
    return functools.reduce(operator.add, terms.values()), terms


def relit_l1(
    predicted: bsdf.Materials, target: bsdf.Materials, mask: jax.Array, rig: bsdf.PointLights
) -> jax.Array:
    """The L1 part of eq. 11: (1/M) sum_i masked L1(R(gt, light_i), R(pred, light_i)).

    With `R = srgb(render) * mask` and `masked_l1` weighting by the mask again, each light's term
    is `sum_p mask_p^2 sum_c |srgb(pred) - srgb(gt)|_pc / (3 sum_p mask_p)` (mask >= 0). Its
    numerator is a sum over lights and pixels, so one `bsdf.render_reduce` pass accumulates the
    per-pixel `sum_c |srgb(pred) - srgb(gt)|` over the lights, shading prediction and ground
    truth under the same light in the same (rematerialised) step: memory for one light, no
    per-light image kept. The ground truth gets no gradient.

    Args:
        predicted: bsdf.Materials of the prediction, leaves [B, H, W, C].
        target: bsdf.Materials of the ground truth.
        mask: [B, H, W, 1] foreground weights in [0, 1].
        rig: the M point lights, [M, 3] leaves.

    Returns:
        [] scalar.
    """
    target = lax.stop_gradient(target)

    def pixel_l1(index, images):
        del index  # every light weighs the same
        # Channel planes first: slicing the render's stacked planes gives the planes back, so
        # the rest stays elementwise on [B, H, W] arrays.
        predicted_planes, target_planes = (vec.planes(x) for x in images)
        return sum(
            jnp.abs(bsdf.linear_to_srgb(p) - bsdf.linear_to_srgb(t))
            for p, t in zip(predicted_planes, target_planes)
        )  # [B, H, W]

    per_pixel = bsdf.render_reduce((predicted, target), rig, pixel_l1)
    weight = mask[..., 0]
    total = jnp.sum(per_pixel * (weight * weight))
    channels = 3
    return vec.safe_div(total, jnp.sum(weight) * channels) / rig.position.shape[0]


def perceptual_loss(vgg_params: dict, predicted: jax.Array, target: jax.Array) -> jax.Array:
    """The VGG term of eq. 11: mean over relu1_2/2_2/3_3/4_3 of the mean |phi(pred) - phi(gt)|.

    Args:
        vgg_params: VGG16 trunk weights (train.training.vgg).
        predicted: [N, H, W, 3] sRGB renders of the prediction.
        target: [N, H, W, 3] sRGB renders of the ground truth.

    Returns:
        [] scalar.
    """
    both = vgg.features(vgg_params, jnp.concatenate([predicted, target], axis=0))
    count = predicted.shape[0]
    per_layer = [jnp.mean(jnp.abs(f[:count] - f[count:])) for f in both.values()]
    return functools.reduce(operator.add, per_layer) / len(per_layer)


def relit_vgg(
    vgg_params: dict,
    predicted: bsdf.Materials,
    target: bsdf.Materials,
    mask: jax.Array,
    rig: bsdf.PointLights,
    key: jax.Array,
    num: int,
) -> jax.Array:
    """The VGG part of eq. 11, estimated on `num` rig lights drawn without replacement.

    Args:
        vgg_params: VGG16 trunk weights.
        predicted: bsdf.Materials of the prediction, leaves [B, H, W, C].
        target: bsdf.Materials of the ground truth.
        mask: [B, H, W, 1].
        rig: the M point lights.
        key: PRNG key choosing the lights.
        num: how many lights (1 <= num <= M).

    Returns:
        [] scalar: the mean of the perceptual loss over the chosen lights (an unbiased estimate of
        the mean over all M).
    """
    chosen = jax.random.choice(key, rig.position.shape[0], (num,), replace=False)
    lights = bsdf.PointLights(rig.position[chosen], rig.intensity[chosen])
    # [num, B, H, W, 3] each: both sets shaded in one pass over the chosen lights.
    images = bsdf.render_each((predicted, target), lights)
    pred_images, target_images = (bsdf.linear_to_srgb(x) * mask for x in images)
    size = pred_images.shape[-3:]
    # [num, B, H, W, 3] -> [num * B, H, W, 3]: one VGG pass over every (light, image) pair.
    return perceptual_loss(
        vgg_params, pred_images.reshape(-1, *size), target_images.reshape(-1, *size)
    )


def relit_loss(
    predicted: bsdf.Materials,
    target: dict[str, jax.Array],
    mask: jax.Array,
    key: jax.Array,
    config: LossConfig,
    vgg_params: dict | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L_relit = (1/M) sum_i l(R(gt, light_i), R(pred, light_i)), l = L1 + w VGG (eq. 11).

    Args:
        predicted: the prediction's shader-ready bsdf.Materials (the model's `Output.materials`),
            leaves [B, H, W, C].
        target: the five ground-truth maps in stored encodings ([B, H, W, C] each), decoded here.
        mask: [B, H, W, 1].
        key: PRNG key for the VGG lights.
        config: LossConfig.
        vgg_params: VGG16 weights, or None to switch the VGG term off.

    Returns:
        (L_relit [], {"relit_l1": [], "relit_vgg": []}); relit_vgg is 0 when the term is off.
    """
    rig = bsdf.hemisphere_rig(config.num_lights, config.light_radius)
    rig = jax.tree_util.tree_map(lambda x: jnp.asarray(x, mask.dtype), rig)
    pred_m = jax.tree_util.tree_map(lambda x: x.astype(mask.dtype), predicted)
    # Ground truth is data: no gradient flows into it (and none is needed).
    target_m = lax.stop_gradient(
        bsdf.materials_from_maps({k: target[k].astype(mask.dtype) for k in MAP_NAMES})
    )
    l1 = relit_l1(pred_m, target_m, mask, rig)
    if vgg_params is None or config.vgg_lights == 0 or config.vgg_weight == 0:
        perceptual = jnp.zeros((), mask.dtype)
    else:
        assert config.vgg_lights is not None  # LossConfig.__post_init__ resolves None
        perceptual = relit_vgg(vgg_params, pred_m, target_m, mask, rig, key, config.vgg_lights)
    return l1 + config.vgg_weight * perceptual, {"relit_l1": l1, "relit_vgg": perceptual}


def total_loss(
    maps: dict[str, jax.Array],
    materials: bsdf.Materials,
    batch: dict[str, jax.Array],
    key: jax.Array,
    config: LossConfig,
    vgg_params: dict | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L_total = L_material + L_relit (eq. 9).

    Args:
        maps: the five predicted maps in stored encodings (the model's `Output.maps`), compared
            with the ground truth by eq. 10.
        materials: the same prediction as shader-ready bsdf.Materials (`Output.materials`),
            rendered by eq. 11.
        batch: holds "mask" [B, H, W, 1] and the five ground-truth maps under the same names.
        key: PRNG key (the VGG lights).
        config: LossConfig.
        vgg_params: VGG16 weights or None (VGG term off).

    Returns:
        (L_total [], metrics): metrics has "loss", "material", "relit", "relit_l1", "relit_vgg"
        and one "material_NAME" per map.
    """
    mask = batch["mask"]
    material, per_map = material_loss(maps, batch, mask)
    relit, relit_terms = relit_loss(materials, batch, mask, key, config, vgg_params)
    loss = material + relit
    metrics = {"loss": loss, "material": material, "relit": relit, **relit_terms}
    metrics.update({f"material_{name}": value for name, value in per_map.items()})
    return loss, metrics
