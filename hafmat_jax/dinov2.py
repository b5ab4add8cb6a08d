"""DinoV2 (ViT-B/14, distilled, no registers) as pure functions; pos-embedding interpolation.

The forward pass reproduces transformers' ``Dinov2Model(...).last_hidden_state`` (transformers 5.x):
a 14x14/14 patch-embedding convolution, a CLS token, position embeddings resized bicubically to
the patch grid (``F.interpolate(size=(h, w), mode="bicubic", align_corners=False)``, no offset),
pre-norm blocks with LayerScale and exact GELU, and a final LayerNorm (eps 1e-6 throughout).

Param tree (``init_params`` and the converters of ``hafmat_jax.convert`` make exactly this)::

    patch_embed: {w: [p, p, 3, dim], b: [dim]}      cls_token: [dim]      mask_token: [dim]
    pos_embed: [1 + base_grid^2, dim]               norm: {scale, bias}
    blocks: [{norm1, attn: {q, k, v, out}, ls1: [dim], norm2, mlp: {fc1, fc2}, ls2: [dim]}] * depth

``mask_token`` is kept only so that converted files are complete; inference never uses it.
Weights converted from torch hub names run through this same (HF) forward pass: at grids other
than the base grid it differs slightly from the hub model's own code, which resizes the position
embeddings with a scale factor and a 0.1 offset instead of an exact output size.
"""

import dataclasses

import jax
import jax.numpy as jnp

from hafmat_jax import nn
from hafmat_jax.errors import InputError

LAYER_NORM_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class DinoConfig:
    """Shape of a DinoV2 ViT (frozen and hashable: usable as a static jit argument).

    Attributes:
        dim: token width.
        depth: number of transformer blocks.
        heads: attention heads (must divide dim).
        patch: patch side in pixels.
        mlp_ratio: MLP hidden width / dim.
        base_grid: side of the square patch grid the position embeddings were trained for.
    """

    dim: int
    depth: int
    heads: int
    patch: int = 14
    mlp_ratio: float = 4
    base_grid: int = 37

    def __post_init__(self):
        if min(self.dim, self.depth, self.heads, self.patch, self.base_grid) < 1:
            raise InputError(f"DinoConfig: every size must be positive, got {self}")
        if self.dim % self.heads != 0:
            raise InputError(f"DinoConfig: dim {self.dim} is not divisible by heads {self.heads}")
        if self.mlp_ratio <= 0:
            raise InputError(f"DinoConfig: mlp_ratio must be positive, got {self.mlp_ratio}")

    @property
    def mlp_dim(self) -> int:
        """Hidden width of the MLP, ``int(dim * mlp_ratio)`` as in transformers."""
        return int(self.dim * self.mlp_ratio)


VITB14 = DinoConfig(768, 12, 12)
TINY = DinoConfig(32, 2, 2, base_grid=4)


# --------------------------------------------------------------------------------------------------
# Parameters and forward pass.


def _block_init(key, cfg):
    key_attn, key_fc1, key_fc2 = jax.random.split(key, 3)
    return {
        "norm1": nn.layer_norm_init(cfg.dim),
        "attn": {
            name: nn.linear_init(sub_key, cfg.dim, cfg.dim)
            for name, sub_key in zip(nn.MHA_PROJECTIONS, jax.random.split(key_attn, 4))
        },
        "ls1": jnp.ones((cfg.dim,), jnp.float32),
        "norm2": nn.layer_norm_init(cfg.dim),
        "mlp": {
            "fc1": nn.linear_init(key_fc1, cfg.dim, cfg.mlp_dim),
            "fc2": nn.linear_init(key_fc2, cfg.mlp_dim, cfg.dim),
        },
        "ls2": jnp.ones((cfg.dim,), jnp.float32),
    }


def init_params(key, cfg: DinoConfig):
    """Random DinoV2 params (the tree the converters produce; see the module docstring).

    Args:
        key: PRNG key.
        cfg: the ViT shape.

    Returns:
        The param tree (float32).
    """
    key_patch, key_cls, key_pos, *block_keys = jax.random.split(key, 3 + cfg.depth)
    num_positions = 1 + cfg.base_grid * cfg.base_grid
    return {
        "patch_embed": nn.conv2d_init(key_patch, 3, cfg.dim, kernel_size=cfg.patch),
        "cls_token": 0.02 * jax.random.normal(key_cls, (cfg.dim,), jnp.float32),
        "mask_token": jnp.zeros((cfg.dim,), jnp.float32),
        "pos_embed": 0.02 * jax.random.normal(key_pos, (num_positions, cfg.dim), jnp.float32),
        "blocks": [_block_init(block_key, cfg) for block_key in block_keys],
        "norm": nn.layer_norm_init(cfg.dim),
    }


def interpolate_pos_embed(pos_embed, grid_height, grid_width, cfg: DinoConfig):
    """Position embeddings for an h x w patch grid (HF ``interpolate_pos_encoding``).

    Args:
        pos_embed: [1 + base_grid^2, dim]: the CLS position first, then the base grid row-major.
        grid_height: patch rows h.
        grid_width: patch columns w.
        cfg: the ViT shape.

    Returns:
        [1 + h * w, dim].
    """
    class_pos = pos_embed[:1]
    patch_pos = pos_embed[1:].reshape(1, cfg.base_grid, cfg.base_grid, cfg.dim)
    if (grid_height, grid_width) != (cfg.base_grid, cfg.base_grid):
        patch_pos = nn.resize_bicubic(patch_pos, grid_height, grid_width)
    return jnp.concatenate([class_pos, patch_pos.reshape(grid_height * grid_width, cfg.dim)])


def _block(params, tokens, cfg):
    """One pre-norm transformer block with LayerScale: [B, L, dim] -> [B, L, dim]."""
    normed = nn.layer_norm(params["norm1"], tokens, eps=LAYER_NORM_EPS)
    tokens = tokens + params["ls1"] * nn.mha(params["attn"], normed, normed, heads=cfg.heads)
    normed = nn.layer_norm(params["norm2"], tokens, eps=LAYER_NORM_EPS)
    hidden = nn.gelu(nn.linear(params["mlp"]["fc1"], normed))
    return tokens + params["ls2"] * nn.linear(params["mlp"]["fc2"], hidden)


def _check_images(images, cfg):
    if images.ndim != 4 or images.shape[-1] != 3:
        raise InputError(f"dinov2: images must be [B, H, W, 3], got shape {tuple(images.shape)}")
    height, width = images.shape[1:3]
    if height % cfg.patch or width % cfg.patch or height == 0 or width == 0:
        raise InputError(
            f"dinov2: image size {height}x{width} must be a positive multiple of the patch "
            f"size {cfg.patch}"
        )
    return height // cfg.patch, width // cfg.patch


def apply(params, images, cfg: DinoConfig):
    """DinoV2 forward pass: final-LayerNorm tokens, like HF ``Dinov2Model(...).last_hidden_state``.

    Args:
        params: the param tree.
        images: [B, H, W, 3], already normalised (ImageNet mean/std); H and W multiples of 14.
        cfg: the ViT shape.

    Returns:
        [B, 1 + N, dim] with N = (H / 14) (W / 14): the CLS token, then the patches row-major.
    """
    grid_height, grid_width = _check_images(images, cfg)
    patches = nn.conv2d(params["patch_embed"], images, stride=cfg.patch, padding=0)
    batch = images.shape[0]
    patches = patches.reshape(batch, grid_height * grid_width, cfg.dim)
    cls = jnp.broadcast_to(params["cls_token"].astype(patches.dtype), (batch, 1, cfg.dim))
    tokens = jnp.concatenate([cls, patches], axis=1)
    pos_embed = interpolate_pos_embed(params["pos_embed"], grid_height, grid_width, cfg)
    tokens = tokens + pos_embed.astype(tokens.dtype)
    for block_params in params["blocks"]:
        tokens = _block(block_params, tokens, cfg)
    return nn.layer_norm(params["norm"], tokens, eps=LAYER_NORM_EPS)


def patch_grid(params, images, cfg: DinoConfig):
    """Patch tokens arranged as an image: [B, H, W, 3] -> [B, H / 14, W / 14, dim].

    Args:
        params: the param tree.
        images: [B, H, W, 3] as for ``apply``.
        cfg: the ViT shape.

    Returns:
        [B, H / patch, W / patch, dim] (the CLS token dropped).
    """
    grid_height, grid_width = _check_images(images, cfg)
    tokens = apply(params, images, cfg)
    return tokens[:, 1:].reshape(images.shape[0], grid_height, grid_width, cfg.dim)
