"""A PyTorch eager peer of the HAFMat training step, for bench/step.py (issue 12).

The same network as `hafmat_jax.model` (paper §3, docs/model.md#the-network), written from the math
in plain torch ops, channels-first ([B, C, H, W], torch's own layout): two 8-block encoders of
(conv3x3, GroupNorm, ReLU), the frozen DinoV2 ViT fused at the bottleneck, three U-Net decoders with
the 8-head attention at H/128 (eq. 8) and MAFFM at H/16 and H/2 (eq. 5-7), the same heads; the eq. 9
loss (masked L1 material terms, eq. 10, plus the L1 part of L_relit under the M-light rig, eq. 11,
rendered with a torch version of the docs/conventions.md#lights shader; no VGG term); AdamW with the
settings of `train.training.step`.

Params are the JAX param tree converted leaf by leaf (`from_jax`: conv kernels HWIO -> OIHW, every
other leaf as is), so a peer starts from exactly the JAX initialisation and its updated params map
back (`to_jax_layout`) for the parity check. torch is an optional bench dependency: only the bench
imports this module.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
import torch.nn.functional as F
import torch.utils.checkpoint

from hafmat_jax import config as config_lib
from hafmat_jax import guidance
from hafmat_jax.schema import MAP_NAMES

NUM_BLOCKS = config_lib.NUM_BLOCKS
MEDIUM_LEVEL, SHALLOW_LEVEL = 5, 2
DECODERS = ("normal", "diffuse", "ssr")
GROUP_NORM_EPS = 1e-5
LAYER_NORM_EPS = 1e-6  # DinoV2
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
TINY_SQUARED_LENGTH = 1e-20  # below this a vector has no direction (bsdf.vec's threshold)
SRGB_LINEAR_KNEE, SRGB_ENCODED_KNEE = 0.0031308, 0.04045


# ------------------------------------------------------------------------------- params <-> JAX


def _to_torch(leaf, dtype=torch.float32) -> torch.Tensor:
    array = np.asarray(leaf)
    if array.ndim == 4:  # conv kernel [k, k, in, out] -> torch's [out, in, k, k]
        array = array.transpose(3, 2, 0, 1)
    return torch.tensor(np.ascontiguousarray(array), dtype=dtype)  # a copy


def _to_numpy(tensor: torch.Tensor) -> np.ndarray:
    array = tensor.detach().cpu().numpy()
    return array.transpose(2, 3, 1, 0) if array.ndim == 4 else array


def _map_tree(function, tree):
    if isinstance(tree, dict):
        return {key: _map_tree(function, value) for key, value in tree.items()}
    if isinstance(tree, list | tuple):
        return [_map_tree(function, value) for value in tree]
    return function(tree)


def from_jax(params: dict, dtype=torch.float32) -> dict:
    """The JAX param tree (numpy or jax leaves) as the same nested dict of torch tensors."""
    return _map_tree(lambda leaf: _to_torch(leaf, dtype), params)


def _channels_last(tensor: torch.Tensor) -> torch.Tensor:
    return tensor.contiguous(memory_format=torch.channels_last) if tensor.ndim == 4 else tensor


def to_jax_layout(params: dict) -> dict:
    """The inverse of `from_jax`: numpy leaves in the JAX layout (conv kernels back to HWIO)."""
    return _map_tree(_to_numpy, params)


def tensors(tree) -> list[torch.Tensor]:
    """The leaves of a param tree, in a fixed order."""
    if isinstance(tree, dict):
        return [leaf for key in sorted(tree) for leaf in tensors(tree[key])]
    if isinstance(tree, list | tuple):
        return [leaf for value in tree for leaf in tensors(value)]
    return [tree]


# ---------------------------------------------------------------------------------------- layers


def conv2d(params: dict, x, stride: int = 1, padding: int | None = None):
    """torch Conv2d with zero padding k // 2 on each side: [B, C_in, H, W] -> [B, C_out, H', W']."""
    weight = params["w"]
    padding = weight.shape[-1] // 2 if padding is None else padding
    return F.conv2d(x, weight, params.get("b"), stride=stride, padding=padding)


def group_norm(params: dict, x, groups: int):
    """nn.GroupNorm(groups, C, eps 1e-5) on [B, C, ...]."""
    if x.shape[1] // groups * x[0, 0].numel() > 1:
        return F.group_norm(x, groups, params["scale"], params["bias"], eps=GROUP_NORM_EPS)
    # One value per group (the tiny preset's 1 x 1 bottleneck): F.group_norm refuses it in training
    # mode; the normalised value is 0, so the output is the bias (as in the JAX model).
    centred = x - x
    return centred * params["scale"].reshape(1, -1, 1, 1) + params["bias"].reshape(1, -1, 1, 1)


def conv_block(params: dict, x, stride: int, groups: int):
    """conv3x3 (stride) + GroupNorm + ReLU."""
    return F.relu(group_norm(params["norm"], conv2d(params["conv"], x, stride), groups))


def linear(params: dict, x):
    """x @ w + b with the JAX layout's w [in, out]."""
    y = x @ params["w"]
    return y + params["b"] if "b" in params else y


def mha(params: dict, query, key_value, heads: int):
    """nn.MultiheadAttention(batch_first) math: [B, Lq, C], [B, Lk, C_kv] -> [B, Lq, C]."""
    dim = params["q"]["w"].shape[1]
    head_dim = dim // heads

    def split(tokens):  # [B, L, C] -> [B, heads, L, head_dim]
        return tokens.reshape(*tokens.shape[:-1], heads, head_dim).transpose(-3, -2)

    queries = split(linear(params["q"], query))
    keys = split(linear(params["k"], key_value))
    values = split(linear(params["v"], key_value))
    attended = F.scaled_dot_product_attention(queries, keys, values)
    attended = attended.transpose(-3, -2).reshape(*query.shape[:-1], dim)
    return linear(params["out"], attended)


def resize_bilinear(x, height: int, width: int):
    if tuple(x.shape[-2:]) == (height, width):
        return x
    return F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)


def safe_normalize(x, dim: int = 1):
    """x / |x| along `dim`; a zero vector stays zero (bsdf.vec.safe_normalize)."""
    squared = (x * x).sum(dim=dim, keepdim=True)
    positive = squared > TINY_SQUARED_LENGTH
    inverse = torch.where(positive, torch.rsqrt(torch.where(positive, squared, 1.0)), 0.0)
    return x * inverse


# -------------------------------------------------------------------------------------- DinoV2


def dino_patch_grid(params: dict, images, dino_cfg):
    """DinoV2 final-LayerNorm patch tokens as a grid: [B, 3, H, W] -> [B, dim, H/14, W/14]."""
    patches = conv2d(params["patch_embed"], images, stride=dino_cfg.patch, padding=0)
    batch, dim, grid_h, grid_w = patches.shape
    tokens = patches.flatten(2).transpose(1, 2)
    cls = params["cls_token"].reshape(1, 1, dim).expand(batch, 1, dim)
    tokens = torch.cat([cls, tokens], dim=1)
    base = dino_cfg.base_grid
    patch_pos = params["pos_embed"][1:].reshape(1, base, base, dim).permute(0, 3, 1, 2)
    if (grid_h, grid_w) != (base, base):
        patch_pos = F.interpolate(
            patch_pos, size=(grid_h, grid_w), mode="bicubic", align_corners=False
        )
    patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(grid_h * grid_w, dim)
    tokens = tokens + torch.cat([params["pos_embed"][:1], patch_pos])
    for block in params["blocks"]:
        normed = F.layer_norm(
            tokens, (dim,), block["norm1"]["scale"], block["norm1"]["bias"], LAYER_NORM_EPS
        )
        tokens = tokens + block["ls1"] * mha(block["attn"], normed, normed, dino_cfg.heads)
        normed = F.layer_norm(
            tokens, (dim,), block["norm2"]["scale"], block["norm2"]["bias"], LAYER_NORM_EPS
        )
        hidden = F.gelu(linear(block["mlp"]["fc1"], normed))
        tokens = tokens + block["ls2"] * linear(block["mlp"]["fc2"], hidden)
    tokens = F.layer_norm(
        tokens, (dim,), params["norm"]["scale"], params["norm"]["bias"], LAYER_NORM_EPS
    )
    return tokens[:, 1:].transpose(1, 2).reshape(batch, dim, grid_h, grid_w)


# ------------------------------------------------------------------------------------- network


def encoder(params: dict, x, cfg) -> list:
    """The 8 block outputs; block k is [B, widths[k-1], H/2^(k-1), W/2^(k-1)]."""
    features = []
    for level, width in enumerate(cfg.widths, start=1):
        stride = 1 if level == 1 else 2
        x = conv_block(params[f"block{level}"], x, stride, config_lib.group_count(cfg, width))
        features.append(x)
    return features


def maffm(params: dict, guidance_features, decoder_features, groups: int):
    """eq. 5-7: f = w_g g + w_d x with [w_g, w_d] = softmax(phi([g; x])) per pixel."""
    concatenated = torch.cat([guidance_features, decoder_features], dim=1)
    hidden = F.relu(group_norm(params["norm1"], conv2d(params["conv1"], concatenated), groups))
    hidden = F.relu(group_norm(params["norm2"], conv2d(params["conv2"], hidden), groups))
    weights = torch.softmax(conv2d(params["logits"], hidden), dim=1)
    return weights[:, 0:1] * guidance_features + weights[:, 1:2] * decoder_features


def attention_fusion(params: dict, decoder_features, guidance_features, heads: int):
    """eq. 8 as printed: x <- MHA(q = Flatten(x), k = v = Flatten(g)), no residual."""
    batch, channels, height, width = decoder_features.shape
    queries = decoder_features.flatten(2).transpose(1, 2)
    keys_values = guidance_features.flatten(2).transpose(1, 2)
    attended = mha(params, queries, keys_values, heads)
    return attended.transpose(1, 2).reshape(batch, channels, height, width)


def decoder(params: dict, bottleneck, skips: list, guidance_features, cfg):
    """One decoder from the bottleneck to its raw [B, 3, H, W] head output."""
    x = bottleneck
    if guidance_features is not None:
        x = attention_fusion(params["deep_fusion"], x, guidance_features[-1], cfg.heads)
    for level in range(NUM_BLOCKS - 1, 0, -1):
        skip = skips[level - 1]
        x = resize_bilinear(x, skip.shape[2], skip.shape[3])
        x = torch.cat([x, skip], dim=1)
        groups = config_lib.group_count(cfg, cfg.widths[level - 1])
        x = conv_block(params[f"up{level}"], x, 1, groups)
        if guidance_features is not None and level in (MEDIUM_LEVEL, SHALLOW_LEVEL):
            stage = "medium" if level == MEDIUM_LEVEL else "shallow"
            x = maffm(params[f"{stage}_fusion"], guidance_features[level - 1], x, groups)
    return conv2d(params["head"], x)


def forward(params: dict, frozen: dict, batch: dict, cfg) -> dict:
    """The network: batch [B, C, H, W] tensors -> the five maps in stored encodings.

    Args:
        params: the trainable tree (`from_jax` of the JAX params without "dino").
        frozen: {"dino": tree} when cfg.use_dino, else {}.
        batch: "image", "mask" and the guidance components, channels-first.
        cfg: the hafmat_jax ModelConfig.

    Returns:
        {"normal" (n+1)/2, "diffuse" sRGB, "roughness", "specular", "sss"}, [B, C, H, W].
    """
    image, mask = batch["image"], batch["mask"]
    foreground = image * mask
    skips = encoder(params["feature_encoder"], torch.cat([foreground, mask], dim=1), cfg)
    deep = skips[-1]
    components = guidance.components_for(cfg)
    guidance_features = None
    if components:
        maps = torch.cat([batch[name] for name in components], dim=1)
        guidance_features = encoder(params["guidance_encoder"], maps, cfg)
    to_merge = [deep]
    if cfg.use_dino:
        with torch.no_grad():  # frozen backbone: no gradient reaches it or its input
            side = cfg.dino_resolution
            images = resize_bilinear(foreground, side, side)
            mean = torch.tensor(IMAGENET_MEAN, dtype=image.dtype).reshape(1, 3, 1, 1)
            std = torch.tensor(IMAGENET_STD, dtype=image.dtype).reshape(1, 3, 1, 1)
            grid = dino_patch_grid(frozen["dino"], (images - mean) / std, cfg.dino)
            grid = resize_bilinear(grid, deep.shape[2], deep.shape[3])
        to_merge.append(conv2d(params["bottleneck"]["dino_proj"], grid))
    if guidance_features is not None and not cfg.use_maffm:
        to_merge.append(guidance_features[-1])
    if len(to_merge) > 1:
        deep = conv2d(params["bottleneck"]["merge"], torch.cat(to_merge, dim=1))
    decoder_guidance = guidance_features if cfg.use_maffm else None
    raw = {
        name: decoder(params["decoders"][name], deep, skips, decoder_guidance, cfg)
        for name in DECODERS
    }
    ssr = torch.sigmoid(raw["ssr"])
    return {
        "normal": (safe_normalize(raw["normal"]) + 1.0) / 2.0,
        "diffuse": torch.sigmoid(raw["diffuse"]),
        "roughness": ssr[:, 0:1],
        "specular": ssr[:, 1:2],
        "sss": ssr[:, 2:3],
    }


# ------------------------------------------------------------------------------ loss (eq. 9-11)


def masked_l1(prediction, target, mask):
    """Mean |prediction - target| over the masked pixels and the channels of the whole batch."""
    return (torch.abs(prediction - target) * mask).sum() / (mask.sum() * prediction.shape[1])


def srgb_to_linear(x):
    """The sRGB decoding curve (IEC 61966-2-1) of values in [0, 1]."""
    power = torch.pow((x + 0.055) / 1.055, 2.4)
    return torch.where(x <= SRGB_ENCODED_KNEE, x / 12.92, power)


def linear_to_srgb(x):
    """The sRGB encoding of linear values clamped to [0, 1]."""
    x = torch.clamp(x, 0.0, 1.0)
    # The power branch only sees x above the knee: no infinite slope at 0 to multiply by 0.
    power = 1.055 * torch.pow(torch.clamp(x, min=SRGB_LINEAR_KNEE), 1.0 / 2.4) - 0.055
    return torch.where(x <= SRGB_LINEAR_KNEE, 12.92 * x, power)


def materials(maps: dict) -> dict:
    """Stored encodings -> shader inputs, [B, H, W] planes: unit normal, linear albedo, scalars."""
    normal = safe_normalize(2.0 * maps["normal"] - 1.0)
    albedo = srgb_to_linear(maps["diffuse"])
    return {
        "normal": normal.unbind(1),
        "albedo": albedo.unbind(1),
        "roughness": maps["roughness"][:, 0],
        "specular": maps["specular"][:, 0],
        "sss": maps["sss"][:, 0],
    }


def hemisphere_rig(num: int, radius: float, dtype=torch.float32) -> tuple:
    """The eq. 11 rig (docs/conventions.md#lights): Fibonacci hemisphere positions R u_k,
    intensities R^2, [M, 3]."""
    k = np.arange(num, dtype=np.float64)
    z = 1.0 - (k + 0.5) / num
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    ring = np.sqrt(1.0 - z * z)
    positions = radius * np.stack([ring * np.cos(phi), ring * np.sin(phi), z], axis=-1)
    intensities = np.full((num, 3), radius * radius)
    return torch.tensor(positions, dtype=dtype), torch.tensor(intensities, dtype=dtype)


def pixel_planes(height: int, width: int, dtype=torch.float32) -> tuple:
    """Pixel centres x [1, W] and y [H, 1] of docs/conventions.md (the image spans [-1, 1]^2 at z =
    0)."""
    x = 2.0 * (torch.arange(width, dtype=dtype) + 0.5) / width - 1.0
    y = 1.0 - 2.0 * (torch.arange(height, dtype=dtype) + 0.5) / height
    return x.reshape(1, width), y.reshape(height, 1)


def _schlick(x):
    one_minus = 1.0 - x
    squared = one_minus * one_minus
    return squared * squared * one_minus


def shade_lights(m: dict, positions, intensities, pixel_x, pixel_y):
    """Linear radiance of each light of a chunk, docs/conventions.md#lights + eq. 12: [c, B, 3, H,
    W].

    Args:
        m: `materials` planes, [B, H, W] each.
        positions: [c, 3] point-light positions.
        intensities: [c, 3].
        pixel_x: [1, W] pixel x; pixel_y: [H, 1] pixel y (z = 0).
    """
    nx, ny, nz = m["normal"]
    roughness, specular, sss = m["roughness"], m["specular"], m["sss"]
    lights = positions.shape[0]
    px, py, pz = (positions[:, i].reshape(lights, 1, 1, 1) for i in range(3))
    # wi = normalize(P - p), E = I / |P - p|^2; [c, 1, H, W].
    ox, oy, oz = px - pixel_x, py - pixel_y, pz
    squared = ox * ox + oy * oy + oz * oz
    positive = squared > TINY_SQUARED_LENGTH
    inverse = torch.where(positive, torch.rsqrt(torch.where(positive, squared, 1.0)), 0.0)
    wx, wy, wz = ox * inverse, oy * inverse, oz * inverse
    falloff = inverse * inverse
    n_wi = nx * wx + ny * wy + nz * wz  # [c, B, H, W]
    n_wo = nz  # wo = (0, 0, 1)
    visible = (n_wi > 0.0) & (n_wo > 0.0)
    ni, no = torch.clamp(n_wi, 0.0, 1.0), torch.clamp(n_wo, 0.0, 1.0)
    # h = (wi + wo) / |wi + wo|, |wi + wo|^2 = 2 + 2 wi.wo, from the dot products.
    wi_wo = wz
    h_inverse = torch.rsqrt(torch.clamp(2.0 + 2.0 * wi_wo, min=TINY_SQUARED_LENGTH))
    ho = torch.clamp((1.0 + wi_wo) * h_inverse, 0.0, 1.0)
    nh = torch.clamp((n_wi + n_wo) * h_inverse, 0.0, 1.0)
    ho2 = ho * ho
    weight_in, weight_out = _schlick(ni), _schlick(no)
    f_d90 = 0.5 + 2.0 * roughness * ho2  # eq. 16
    base = (1.0 + (f_d90 - 1.0) * weight_in) * (1.0 + (f_d90 - 1.0) * weight_out) / math.pi
    f_ss90 = roughness * ho2  # eq. 19
    f_ss = (1.0 + (f_ss90 - 1.0) * weight_in) * (1.0 + (f_ss90 - 1.0) * weight_out)
    fsss = 1.25 / math.pi * (f_ss * (1.0 / torch.clamp(ni + no, min=1e-4) - 0.5) + 0.5)  # eq. 18
    diffuse = ((1.0 - sss) * base + sss * fsss) * no  # eq. 13-14 per unit albedo
    fresnel = specular + (1.0 - specular) * _schlick(ho)  # eq. 20, F0 = s
    alpha2 = torch.clamp(roughness * roughness, min=1e-4) ** 2
    # GGX (eq. 21): nh^2 (alpha^2 - 1) + 1 written as (1 - nh)(1 + nh) + nh^2 alpha^2 (no float32
    # cancellation at nh ~ 1).
    denominator = (1.0 - nh) * (1.0 + nh) + nh * nh * alpha2
    distribution = alpha2 / (math.pi * denominator * denominator)
    r_g = (roughness + 1.0) / 2.0
    alpha_g2 = torch.clamp(r_g * r_g, min=1e-4) ** 2  # eq. 22

    def smith_lambda(x):  # eq. 24
        x2 = x * x
        return (torch.sqrt(1.0 + alpha_g2 * (1.0 - x2) / torch.clamp(x2, min=1e-8)) - 1.0) / 2.0

    geometry = 1.0 / ((1.0 + smith_lambda(ni)) * (1.0 + smith_lambda(no)))  # eq. 23
    glossy = fresnel * distribution * geometry / (4.0 * torch.clamp(ni, min=1e-4))
    diffuse = torch.where(visible, diffuse, 0.0)
    glossy = torch.where(visible, glossy, 0.0)
    cosine = torch.clamp(n_wi, min=0.0) * falloff
    channels = [
        (albedo * diffuse + glossy) * (cosine * intensities[:, c].reshape(lights, 1, 1, 1))
        for c, albedo in enumerate(m["albedo"])
    ]
    return torch.stack(channels, dim=2)


def relit_images(m: dict, mask, positions, intensities, pixel_x, pixel_y):
    """R(m, light) of eq. 11 for a chunk of lights: masked sRGB [c, B, 3, H, W]."""
    return linear_to_srgb(shade_lights(m, positions, intensities, pixel_x, pixel_y)) * mask


def _chunk_l1(normal_x, normal_y, normal_z, *rest):
    """Sum over a chunk of lights of the masked L1 of eq. 11 (flat arguments for checkpoint)."""
    albedo = rest[:3]
    roughness, specular, sss, mask, targets, positions, intensities, px, py = rest[3:]
    m = {
        "normal": (normal_x, normal_y, normal_z),
        "albedo": albedo,
        "roughness": roughness,
        "specular": specular,
        "sss": sss,
    }
    images = relit_images(m, mask, positions, intensities, px, py)
    return (torch.abs(images - targets) * mask).sum() / (mask.sum() * 3.0)


def relit_l1(predicted: dict, target: dict, mask, rig, chunk: int = 8, checkpoint: bool = True):
    """(1/M) sum_i masked L1(R(pred, light_i), R(gt, light_i)), eq. 11 without VGG.

    Lights are shaded `chunk` at a time; with `checkpoint` each chunk is recomputed in the
    backward pass (torch.utils.checkpoint, like `jax.checkpoint` in bsdf.render), so memory does
    not grow with M. The ground-truth renders are made once, without autograd.

    Args:
        predicted: `materials` planes of the prediction.
        target: `materials` planes of the ground truth.
        mask: [B, 1, H, W].
        rig: (positions [M, 3], intensities [M, 3]).
        chunk: lights per chunk.
        checkpoint: recompute each chunk in the backward pass.
    """
    positions, intensities = rig
    height, width = mask.shape[-2:]
    pixel_x, pixel_y = pixel_planes(height, width, mask.dtype)
    total = mask.new_zeros(())
    flat = [
        *predicted["normal"],
        *predicted["albedo"],
        predicted["roughness"],
        predicted["specular"],
        predicted["sss"],
    ]
    for start in range(0, positions.shape[0], chunk):
        lights = (positions[start : start + chunk], intensities[start : start + chunk])
        with torch.no_grad():
            targets = relit_images(target, mask, *lights, pixel_x, pixel_y)
        arguments = (*flat, mask, targets, *lights, pixel_x, pixel_y)
        if checkpoint:
            part = torch.utils.checkpoint.checkpoint(_chunk_l1, *arguments, use_reentrant=False)
        else:
            part = _chunk_l1(*arguments)
        total = total + part
    return total / positions.shape[0]


@dataclasses.dataclass(frozen=True)
class PeerConfig:
    """What the torch step computes.

    Attributes:
        model: the hafmat_jax ModelConfig.
        num_lights: M of eq. 11.
        light_radius: the rig radius R.
        learning_rate, weight_decay: AdamW (betas (0.9, 0.999), eps 1e-8 as in train.training.step).
        relit_chunk: lights shaded per chunk.
        relit_checkpoint: recompute each light chunk in the backward pass.
        channels_last: keep images and conv kernels in torch's channels_last memory format (the
            tensors stay [B, C, H, W]; only their strides change).
    """

    model: object
    num_lights: int = 37
    light_radius: float = 3.0
    learning_rate: float = 1e-4
    weight_decay: float = 1e-2
    relit_chunk: int = 8
    relit_checkpoint: bool = True
    channels_last: bool = False


def loss_and_metrics(params: dict, frozen: dict, batch: dict, rig: tuple, cfg: PeerConfig):
    """eq. 9 without VGG: L_material (eq. 10) + the L1 of L_relit (eq. 11).

    Args:
        params, frozen: as for `forward`.
        batch: the model inputs and the five ground-truth maps, [B, C, H, W].
        rig: `hemisphere_rig(cfg.num_lights, cfg.light_radius)` in the batch's dtype.
        cfg: PeerConfig.

    Returns:
        (loss [], {"loss", "material", "relit_l1"}).
    """
    predicted = forward(params, frozen, batch, cfg.model)
    mask = batch["mask"]
    terms = {name: masked_l1(predicted[name], batch[name], mask) for name in MAP_NAMES}
    material = sum(terms.values())
    with torch.no_grad():
        target = materials({name: batch[name] for name in MAP_NAMES})
    relit = relit_l1(materials(predicted), target, mask, rig, cfg.relit_chunk, cfg.relit_checkpoint)
    loss = material + relit
    return loss, {"loss": loss, "material": material, "relit_l1": relit}


def batch_from_numpy(batch: dict, keys, dtype=torch.float32) -> dict:
    """Channels-last numpy [B, H, W, C] arrays -> channels-first torch tensors of `dtype`."""
    return {
        name: torch.tensor(np.asarray(batch[name]), dtype=dtype).permute(0, 3, 1, 2).contiguous()
        for name in keys
    }


class TorchStep:
    """One training step of the peer: forward, eq. 9, backward, AdamW.

    Args:
        jax_params: the JAX model params (`hafmat_jax.model.init_params`), numpy or jax leaves.
        cfg: PeerConfig.
        compile: wrap the loss in `torch.compile` (inductor) before the first step.
        dtype: torch.float32 (timed) or torch.float64 (the parity check).
    """

    def __init__(self, jax_params: dict, cfg: PeerConfig, compile=False, dtype=torch.float32):
        self.cfg, self.dtype = cfg, dtype
        trainable = {k: v for k, v in jax_params.items() if k != "dino"}
        self.params = from_jax(trainable, dtype)
        if cfg.channels_last:
            self.params = _map_tree(_channels_last, self.params)
        self.frozen = from_jax({k: v for k, v in jax_params.items() if k == "dino"}, dtype)
        for leaf in tensors(self.params):
            leaf.requires_grad_(True)
        self.optimizer = torch.optim.AdamW(
            tensors(self.params),
            lr=cfg.learning_rate,
            betas=(0.9, 0.999),
            eps=1e-8,
            weight_decay=cfg.weight_decay,
        )
        self.rig = hemisphere_rig(cfg.num_lights, cfg.light_radius, dtype)
        self.loss_fn = torch.compile(loss_and_metrics) if compile else loss_and_metrics

    def batch(self, arrays: dict, keys) -> dict:
        """Channels-last numpy arrays -> the peer's batch tensors (dtype and memory format)."""
        batch = batch_from_numpy(arrays, keys, self.dtype)
        return _map_tree(_channels_last, batch) if self.cfg.channels_last else batch

    def __call__(self, batch: dict) -> dict:
        """One step on a channels-first batch.

        Returns:
            {"loss", "material", "relit_l1", "grad_norm" (global L2 norm of the gradients)}:
            floats, of the params before the update.
        """
        self.optimizer.zero_grad(set_to_none=True)
        loss, metrics = self.loss_fn(self.params, self.frozen, batch, self.rig, self.cfg)
        loss.backward()
        with torch.no_grad():
            squares = [torch.sum(leaf.grad * leaf.grad) for leaf in tensors(self.params)]
            metrics = {**metrics, "grad_norm": torch.sqrt(sum(squares))}
        self.optimizer.step()
        return {name: float(value.detach()) for name, value in metrics.items()}

    def gradients(self) -> dict:
        """The last step's gradients in the JAX layout (numpy)."""
        return _map_tree(lambda leaf: _to_numpy(leaf.grad), self.params)

    def trainable_jax_layout(self) -> dict:
        """The current trainable params in the JAX layout (numpy)."""
        return to_jax_layout(self.params)
