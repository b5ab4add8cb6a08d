"""DinoV2 (ViT-B/14, distilled, no registers) as pure functions, with weight converters.

The forward pass reproduces transformers' ``Dinov2Model(...).last_hidden_state`` (transformers 5.x):
a 14x14/14 patch-embedding convolution, a CLS token, position embeddings resized bicubically to
the patch grid (``F.interpolate(size=(h, w), mode="bicubic", align_corners=False)``, no offset),
pre-norm blocks with LayerScale and exact GELU, and a final LayerNorm (eps 1e-6 throughout).

Param tree (``init_params`` and both converters make exactly this)::

    patch_embed: {w: [p, p, 3, dim], b: [dim]}      cls_token: [dim]      mask_token: [dim]
    pos_embed: [1 + base_grid^2, dim]               norm: {scale, bias}
    blocks: [{norm1, attn: {q, k, v, out}, ls1: [dim], norm2, mlp: {fc1, fc2}, ls2: [dim]}] * depth

``mask_token`` is kept only so that converted files are complete; inference never uses it.
Weights converted from torch hub names run through this same (HF) forward pass: at grids other
than the base grid it differs slightly from the hub model's own code, which resizes the position
embeddings with a scale factor and a 0.1 offset instead of an exact output size.
"""

import dataclasses
import math
import pathlib
import re
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from hafmat_jax import nn
from hafmat_jax.errors import InputError

LAYER_NORM_EPS = 1e-6
HF_PREFIX = "dinov2."
# DinoV2's published ViTs (S, B, L, g) all use 64-wide heads; a weight file does not record heads.
HEAD_DIM = 64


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


# --------------------------------------------------------------------------------------------------
# Converters. Each table maps one source name to (source shape, [(param path, convert), ...]).

Convert = Callable[[np.ndarray], np.ndarray]
Table = dict[str, tuple[tuple[int, ...], list[tuple[tuple, Convert]]]]


def _transpose(array):
    """torch Linear weight [out, in] -> ours [in, out]."""
    return array.T


def _conv_weight(array):
    """torch Conv2d weight OIHW -> ours HWIO."""
    return array.transpose(2, 3, 1, 0)


def _reshaped(*shape):
    """Drops torch's leading unit axes, e.g. cls_token [1, 1, dim] -> [dim]."""

    def reshape(array):
        return array.reshape(shape)

    return reshape


def _identity(array):
    return array


def _fused_part(index, dim):
    """The q, k or v rows of a fused qkv weight [3 dim, dim] (or bias [3 dim])."""

    def part(array):
        piece = array[index * dim : (index + 1) * dim]
        return piece.T if piece.ndim == 2 else piece

    return part


def _common_entries(cfg, names):
    """Entries shared by both layouts, with layout-specific names from ``names``."""
    dim, grid, patch = cfg.dim, cfg.base_grid, cfg.patch
    table: Table = {
        names["cls"]: ((1, 1, dim), [(("cls_token",), _reshaped(dim))]),
        names["mask"]: ((1, dim), [(("mask_token",), _reshaped(dim))]),
        names["pos"]: (
            (1, 1 + grid * grid, dim),
            [(("pos_embed",), _reshaped(1 + grid * grid, dim))],
        ),
        names["patch_w"]: ((dim, 3, patch, patch), [(("patch_embed", "w"), _conv_weight)]),
        names["patch_b"]: ((dim,), [(("patch_embed", "b"), _identity)]),
        names["norm"] + ".weight": ((dim,), [(("norm", "scale"), _identity)]),
        names["norm"] + ".bias": ((dim,), [(("norm", "bias"), _identity)]),
    }
    return table


def _layer_norm_entries(table, source, block, target, dim):
    table[f"{source}.weight"] = ((dim,), [(("blocks", block, target, "scale"), _identity)])
    table[f"{source}.bias"] = ((dim,), [(("blocks", block, target, "bias"), _identity)])


def _linear_entries(table, source, path, in_dim, out_dim):
    table[f"{source}.weight"] = ((out_dim, in_dim), [((*path, "w"), _transpose)])
    table[f"{source}.bias"] = ((out_dim,), [((*path, "b"), _identity)])


def hf_table(cfg: DinoConfig) -> Table:
    """Source table of transformers 5.x ``Dinov2Model`` names (without the "dinov2." prefix)."""
    dim, mlp = cfg.dim, cfg.mlp_dim
    table = _common_entries(
        cfg,
        {
            "cls": "embeddings.cls_token",
            "mask": "embeddings.mask_token",
            "pos": "embeddings.position_embeddings",
            "patch_w": "embeddings.patch_embeddings.projection.weight",
            "patch_b": "embeddings.patch_embeddings.projection.bias",
            "norm": "layernorm",
        },
    )
    for block in range(cfg.depth):
        layer = f"encoder.layer.{block}"
        _layer_norm_entries(table, f"{layer}.norm1", block, "norm1", dim)
        for source, target in zip(("q_proj", "k_proj", "v_proj", "o_proj"), nn.MHA_PROJECTIONS):
            _linear_entries(
                table, f"{layer}.attention.{source}", ("blocks", block, "attn", target), dim, dim
            )
        table[f"{layer}.layer_scale1.lambda1"] = ((dim,), [(("blocks", block, "ls1"), _identity)])
        _layer_norm_entries(table, f"{layer}.norm2", block, "norm2", dim)
        _linear_entries(table, f"{layer}.mlp.fc1", ("blocks", block, "mlp", "fc1"), dim, mlp)
        _linear_entries(table, f"{layer}.mlp.fc2", ("blocks", block, "mlp", "fc2"), mlp, dim)
        table[f"{layer}.layer_scale2.lambda1"] = ((dim,), [(("blocks", block, "ls2"), _identity)])
    return table


def hub_table(cfg: DinoConfig) -> Table:
    """Source table of torch hub ``dinov2_vit*14`` names (fused qkv)."""
    dim, mlp = cfg.dim, cfg.mlp_dim
    table = _common_entries(
        cfg,
        {
            "cls": "cls_token",
            "mask": "mask_token",
            "pos": "pos_embed",
            "patch_w": "patch_embed.proj.weight",
            "patch_b": "patch_embed.proj.bias",
            "norm": "norm",
        },
    )
    for block in range(cfg.depth):
        prefix = f"blocks.{block}"
        attn = ("blocks", block, "attn")
        _layer_norm_entries(table, f"{prefix}.norm1", block, "norm1", dim)
        for suffix, shape in (("weight", (3 * dim, dim)), ("bias", (3 * dim,))):
            leaf = "w" if suffix == "weight" else "b"
            table[f"{prefix}.attn.qkv.{suffix}"] = (
                shape,
                [((*attn, name, leaf), _fused_part(i, dim)) for i, name in enumerate("qkv")],
            )
        _linear_entries(table, f"{prefix}.attn.proj", (*attn, "out"), dim, dim)
        table[f"{prefix}.ls1.gamma"] = ((dim,), [(("blocks", block, "ls1"), _identity)])
        _layer_norm_entries(table, f"{prefix}.norm2", block, "norm2", dim)
        _linear_entries(table, f"{prefix}.mlp.fc1", ("blocks", block, "mlp", "fc1"), dim, mlp)
        _linear_entries(table, f"{prefix}.mlp.fc2", ("blocks", block, "mlp", "fc2"), mlp, dim)
        table[f"{prefix}.ls2.gamma"] = ((dim,), [(("blocks", block, "ls2"), _identity)])
    return table


def _set_leaf(tree, path, value):
    node = tree
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = value


def _skeleton(cfg):
    """The param tree's containers with None leaves (no arrays allocated)."""
    shapes = jax.eval_shape(lambda: init_params(jax.random.key(0), cfg))
    return jax.tree_util.tree_map(lambda _: None, shapes), shapes


def _convert(state: Mapping[str, np.ndarray], table: Table, cfg: DinoConfig, source: str):
    missing = [name for name in table if name not in state]
    if missing:
        raise InputError(f"{source}: missing DinoV2 weight {missing[0]!r} ({len(missing)} missing)")
    unexpected = [name for name in state if name not in table]
    if unexpected:
        raise InputError(
            f"{source}: unexpected weight {unexpected[0]!r} ({len(unexpected)} unexpected) for "
            f"a DinoV2 with dim={cfg.dim}, depth={cfg.depth}"
        )
    params, shapes = _skeleton(cfg)
    for name, (expected_shape, targets) in table.items():
        array = np.asarray(state[name])
        if tuple(array.shape) != expected_shape:
            raise InputError(
                f"{source}: weight {name!r} has shape {tuple(array.shape)}, "
                f"expected {expected_shape}"
            )
        if not np.issubdtype(array.dtype, np.floating):
            raise InputError(f"{source}: weight {name!r} has non-float dtype {array.dtype}")
        for path, convert in targets:
            _set_leaf(params, path, np.asarray(convert(array), dtype=np.float32))
    # Every leaf must have been written exactly in its init_params shape.
    for path_keys, leaf in jax.tree_util.tree_flatten_with_path(params, is_leaf=_is_none)[0]:
        if leaf is None:
            raise InputError(f"{source}: no weight converts to {jax.tree_util.keystr(path_keys)}")
    jax.tree_util.tree_map(_assert_same_shape, params, shapes)
    return params


def _is_none(value):
    return value is None


def _assert_same_shape(leaf, shape):
    if tuple(leaf.shape) != tuple(shape.shape):
        raise AssertionError(f"converted leaf {leaf.shape} != init_params leaf {shape.shape}")


def from_hf_state_dict(state: Mapping[str, np.ndarray], cfg: DinoConfig = VITB14, source="state"):
    """Converts transformers 5.x ``Dinov2Model`` weights (numpy arrays) to params.

    Args:
        state: {name: array} with HF names (``embeddings.*``, ``encoder.layer.N.*``,
            ``layernorm.*``), each optionally prefixed with "dinov2.".
        cfg: the ViT shape the weights must have.
        source: what to call the weights in error messages (e.g. the file name).

    Returns:
        The param tree (numpy float32 leaves).

    Raises:
        InputError: naming the first missing, unexpected or mis-shaped weight.
    """
    state = {
        (name[len(HF_PREFIX) :] if name.startswith(HF_PREFIX) else name): value
        for name, value in state.items()
    }
    return _convert(state, hf_table(cfg), cfg, source)


def from_torch_hub_state_dict(
    state: Mapping[str, np.ndarray], cfg: DinoConfig = VITB14, source="state"
):
    """Converts torch hub ``dinov2_vitb14`` weights (numpy arrays; fused qkv) to params.

    Args:
        state: {name: array} with hub names (``cls_token``, ``pos_embed``, ``blocks.N.attn.qkv.*``,
            ...).
        cfg: the ViT shape the weights must have.
        source: what to call the weights in error messages (e.g. the file name).

    Returns:
        The param tree (numpy float32 leaves).

    Raises:
        InputError: naming the first missing, unexpected or mis-shaped weight.
    """
    return _convert(state, hub_table(cfg), cfg, source)


# --------------------------------------------------------------------------------------------------
# Files.


def _is_hub_layout(state) -> bool:
    return "pos_embed" in state or "cls_token" in state


def infer_config(
    state: Mapping[str, np.ndarray], heads: int | None = None, source="state"
) -> DinoConfig:
    """Reads a ViT's shape off its weights (hub or HF names).

    Heads are not recorded in a weight file: unless given they are assumed to be ``dim // 64``
    (true of every published DinoV2, ViT-S/B/L/g).

    Args:
        state: {name: array} with hub or HF (optionally "dinov2."-prefixed) names.
        heads: attention heads; None assumes 64-wide heads.
        source: what to call the weights in error messages.

    Returns:
        The inferred DinoConfig.
    """
    hub = _is_hub_layout(state)
    prefix = "" if hub else (HF_PREFIX if any(k.startswith(HF_PREFIX) for k in state) else "")
    names = (
        ("cls_token", "pos_embed", "patch_embed.proj.weight", r"blocks\.(\d+)\.", "blocks.0.mlp")
        if hub
        else (
            prefix + "embeddings.cls_token",
            prefix + "embeddings.position_embeddings",
            prefix + "embeddings.patch_embeddings.projection.weight",
            re.escape(prefix) + r"encoder\.layer\.(\d+)\.",
            prefix + "encoder.layer.0.mlp",
        )
    )
    cls_name, pos_name, patch_name, block_pattern, mlp_prefix = names
    for name in (cls_name, pos_name, patch_name, mlp_prefix + ".fc1.weight"):
        if name not in state:
            raise InputError(f"{source}: not a DinoV2 ViT weight file (no {name!r})")
    dim = int(np.shape(state[cls_name])[-1])
    patch = int(np.shape(state[patch_name])[-1])
    num_positions = int(np.shape(state[pos_name])[-2]) - 1
    base_grid = math.isqrt(num_positions)
    if base_grid * base_grid != num_positions:
        raise InputError(
            f"{source}: {pos_name!r} holds {num_positions} patch positions, not a square grid"
        )
    blocks = {int(m.group(1)) for k in state if (m := re.match(block_pattern, k))}
    depth = max(blocks) + 1 if blocks else 0
    mlp_dim = int(np.shape(state[mlp_prefix + ".fc1.weight"])[0])
    mlp_ratio = mlp_dim / dim
    mlp_ratio = int(mlp_ratio) if mlp_ratio == int(mlp_ratio) else mlp_ratio
    if heads is None:
        if dim % HEAD_DIM:
            raise InputError(
                f"{source}: width {dim} is not a multiple of the 64-wide DinoV2 heads; give heads"
            )
        heads = dim // HEAD_DIM
    return DinoConfig(dim, depth, heads, patch, mlp_ratio, base_grid)


def convert_state(
    state: Mapping[str, np.ndarray], cfg: DinoConfig | None = None, heads=None, source="state"
):
    """Detects hub vs HF names, infers the config when not given, converts.

    Args:
        state: {name: array}.
        cfg: the ViT shape; None infers it (see ``infer_config``).
        heads: attention heads when inferring; None assumes 64-wide heads.
        source: what to call the weights in error messages.

    Returns:
        (params, cfg).
    """
    cfg = infer_config(state, heads=heads, source=source) if cfg is None else cfg
    convert = from_torch_hub_state_dict if _is_hub_layout(state) else from_hf_state_dict
    return convert(state, cfg, source=source), cfg


def convert_file(in_path, out_path, heads: int | None = None) -> DinoConfig:
    """Converts a DinoV2 safetensors file (hub or HF names) into a hafmat_jax params file.

    The config is inferred from the weights (heads, unless given, assumed ``dim // 64`` as in every
    published DinoV2: 12 for ViT-B/14) and stored in the output's metadata under
    ``{"dinov2": {...}}``; read it back with ``load_converted``.

    Args:
        in_path: a ``.safetensors`` file (``model.safetensors`` of facebook/dinov2-base, or a hub
            ``dinov2_vitb14`` state dict saved with safetensors).
        out_path: where to write the converted params.
        heads: attention heads; None assumes 64-wide heads.

    Returns:
        The inferred DinoConfig.
    """
    import safetensors.numpy

    from hafmat_jax import weights

    in_path = pathlib.Path(in_path)
    if not in_path.is_file():
        raise InputError(f"{in_path}: no such file")
    try:
        state = safetensors.numpy.load_file(str(in_path))
    except Exception as error:
        raise InputError(f"{in_path}: not a readable safetensors file ({error})") from None
    params, cfg = convert_state(state, heads=heads, source=str(in_path))
    weights.save_params(out_path, params, config={"dinov2": dataclasses.asdict(cfg)})
    return cfg


def load_converted(path):
    """Reads a file written by ``convert_file``.

    Args:
        path: the converted ``.safetensors`` file.

    Returns:
        (params, cfg): the param tree (numpy float32) and its DinoConfig.
    """
    from hafmat_jax import weights

    config = weights.load_config(path)
    if not config or "dinov2" not in config:
        raise InputError(f"{path}: not a converted DinoV2 file (no 'dinov2' config in metadata)")
    try:
        cfg = DinoConfig(**config["dinov2"])
    except TypeError as error:
        raise InputError(f"{path}: bad DinoV2 config in metadata ({error})") from None
    _, shapes = _skeleton(cfg)
    return weights.load_params(path, like=shapes), cfg
