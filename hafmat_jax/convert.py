"""DinoV2 weight converters: torch hub and transformers (HF) names -> ``hafmat_jax.dinov2`` params.

Why a module of its own rather than ``weights.py`` (where the first module plan put them):
``weights.py`` is the model-agnostic parameter-file format (any pytree as safetensors, atomic
writes) that the checkpoints also use; these ~360 lines are one backbone's name tables, layout
detection and shape inference. Together they would be two topics in one file, and the file format
would depend on the ViT. Here the direction is one way: ``convert -> dinov2, weights``. (The VGG16
converter lives beside its only user, the perceptual loss, in ``train/vgg.py``.)

Both converters produce exactly the param tree of ``dinov2.init_params`` (drawn in the
``hafmat_jax.dinov2`` docstring); ``convert_file`` writes it with its ``DinoConfig`` as metadata and
``load_converted`` reads it back (``hafmat convert-dinov2 IN OUT``; ``hafmat train --dino OUT``).
"""

import dataclasses
import math
import pathlib
import re
from collections.abc import Callable, Mapping

import jax
import numpy as np
import safetensors.numpy

from hafmat_jax import nn, weights
from hafmat_jax.dinov2 import VITB14, DinoConfig, init_params
from hafmat_jax.errors import InputError

HF_PREFIX = "dinov2."
# DinoV2's published ViTs (S, B, L, g) all use 64-wide heads; a weight file does not record heads.
HEAD_DIM = 64

# --------------------------------------------------------------------------------------------------
# Name tables. Each table maps one source name to (source shape, [(param path, convert), ...]).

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


def _common_entries(cfg: DinoConfig, names: Mapping[str, str]) -> Table:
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
    config = weights.load_config(path)
    if not config or "dinov2" not in config:
        raise InputError(f"{path}: not a converted DinoV2 file (no 'dinov2' config in metadata)")
    try:
        cfg = DinoConfig(**config["dinov2"])
    except TypeError as error:
        raise InputError(f"{path}: bad DinoV2 config in metadata ({error})") from None
    _, shapes = _skeleton(cfg)
    return weights.load_params(path, like=shapes), cfg
