"""Golden fixtures for hafmat_jax.nn and hafmat_jax.dinov2, computed with torch and transformers.

Run from the repository root (needs the optional ``parity`` extra: torch, transformers)::

    .venv/bin/python -m tools.make_fixtures

It writes into tests/fixtures/:

- ``nn_conv.npz``, ``nn_group_norm.npz``, ``nn_mha.npz``, ``nn_resize.npz``: inputs and weights (in
  hafmat_jax's layout: channels-last, HWIO kernels, [in, out] dense weights), float32 forward
  outputs of the torch operator, and float64 outputs and gradients (of a fixed random cotangent,
  with respect to the inputs and every weight).
- ``dinov2_small.npz``: a small random ``Dinov2Model`` (HF names, and the same weights renamed to
  torch hub names), inputs at three sizes and its ``last_hidden_state``.
- ``dinov2_vitb14_keys.json``: every name and shape of transformers' ViT-B/14 ``Dinov2Model`` and
  the torch hub names and shapes they correspond to (no weights).

The tests load these files without torch; when torch is importable they also call the ``*_case``
functions here with another seed and compare live. Arrays are keyed ``"<case>.<name>"``.
"""

import json
import pathlib
import re

import numpy as np

FIXTURES = pathlib.Path(__file__).resolve().parents[1] / "tests" / "fixtures"

# (case, in_channels, out_channels, kernel, stride, padding, height, width)
CONV_SPECS = (
    ("k3_s1", 3, 5, 3, 1, 1, 7, 9),
    ("k3_s2_odd", 4, 6, 3, 2, 1, 7, 9),
    ("k3_s2_even", 4, 6, 3, 2, 1, 8, 6),
    ("k1", 6, 4, 1, 1, 0, 5, 5),
)
# (case, mode, out_height, out_width) for an input [2, 6, 9, 3]
RESIZE_SPECS = (
    ("bilinear_up", "bilinear", 13, 20),
    ("bilinear_down", "bilinear", 4, 5),
    ("bilinear_mixed", "bilinear", 11, 4),
    ("nearest_up", "nearest", 13, 20),
    ("nearest_double", "nearest", 12, 18),
    ("nearest_down", "nearest", 4, 7),
    ("bicubic_up", "bicubic", 13, 20),
    ("bicubic_down", "bicubic", 4, 5),
    ("bicubic_mixed", "bicubic", 5, 3),
)
RESIZE_INPUT_SHAPE = (2, 6, 9, 3)
# The small DinoV2: dim, depth, heads, base grid; inputs (batch, height, width).
DINO_SMALL = {"dim": 32, "depth": 2, "heads": 4, "base_grid": 4, "patch": 14, "mlp_ratio": 4}
DINO_INPUTS = (("s56x56", 2, 56, 56), ("s70x42", 1, 70, 42), ("s84x84", 1, 84, 84))
VITB14_HF = {
    "hidden_size": 768,
    "num_hidden_layers": 12,
    "num_attention_heads": 12,
    "intermediate_size": 3072,
    "patch_size": 14,
    "image_size": 518,
}


def _torch():
    import torch

    torch.set_num_threads(1)
    return torch


def _nchw(array):
    """Channels-last numpy -> channels-first torch."""
    torch = _torch()
    return torch.from_numpy(np.ascontiguousarray(array.transpose(0, 3, 1, 2)))


def _nhwc(tensor):
    return tensor.detach().numpy().transpose(0, 2, 3, 1)


def _forward_and_grads(build, inputs: dict, seed):
    """Runs ``build(tensors) -> (output, {name: tensor})`` in float32 and float64.

    Returns the float32 output, the float64 output, the cotangent and the float64 gradients of
    ``sum(output * cotangent)`` w.r.t. every input tensor and every returned weight.
    """
    torch = _torch()
    rng = np.random.default_rng(seed)
    result = {}
    for dtype, tag in ((torch.float32, "32"), (torch.float64, "64")):
        tensors = {
            name: torch.tensor(value, dtype=dtype, requires_grad=True)
            for name, value in inputs.items()
        }
        output, weights = build(tensors, dtype)
        result[f"y{tag}"] = output.detach().numpy()
        if tag == "64":
            cotangent = rng.standard_normal(output.shape)
            (output * torch.from_numpy(cotangent)).sum().backward()
            result["cot"] = cotangent
            for name, tensor in {**tensors, **weights}.items():
                result[f"d_{name}"] = tensor.grad.numpy()
    return result


def conv_case(seed, spec):
    """One torch.nn.Conv2d case; returns channels-last arrays, HWIO kernels and HWIO gradients."""
    torch = _torch()
    _, in_channels, out_channels, kernel, stride, padding, height, width = spec
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((2, height, width, in_channels))
    w = rng.standard_normal((kernel, kernel, in_channels, out_channels)) * 0.3
    b = rng.standard_normal(out_channels)

    def build(tensors, dtype):
        conv = torch.nn.Conv2d(in_channels, out_channels, kernel, stride=stride, padding=padding)
        conv = conv.to(dtype)
        with torch.no_grad():
            conv.weight.copy_(torch.from_numpy(w.transpose(3, 2, 0, 1)))
            conv.bias.copy_(torch.from_numpy(b))
        out = conv(tensors["x"].permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
        return out, {"w": conv.weight, "b": conv.bias}

    result = _forward_and_grads(build, {"x": x}, seed + 1)
    result["d_w"] = result["d_w"].transpose(2, 3, 1, 0)  # OIHW -> HWIO
    return {
        "x": x,
        "w": w,
        "b": b,
        "stride": np.array(stride),
        "padding": np.array(padding),
        **result,
    }


def group_norm_case(seed, groups=32, channels=64, shape=(2, 5, 6)):
    """torch.nn.GroupNorm(32, 64) on [2, 5, 6, 64] with an offset mean and random affine."""
    torch = _torch()
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((*shape, channels)) * 2.0 + 3.0
    scale = 1.0 + 0.5 * rng.standard_normal(channels)
    bias = rng.standard_normal(channels)

    def build(tensors, dtype):
        norm = torch.nn.GroupNorm(groups, channels, eps=1e-5).to(dtype)
        with torch.no_grad():
            norm.weight.copy_(torch.from_numpy(scale))
            norm.bias.copy_(torch.from_numpy(bias))
        out = norm(tensors["x"].permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
        return out, {"scale": norm.weight, "bias": norm.bias}

    result = _forward_and_grads(build, {"x": x}, seed + 1)
    return {"x": x, "scale": scale, "bias": bias, "groups": np.array(groups), **result}


def mha_case(seed, dim=32, kv_dim=24, heads=8, query_len=5, kv_len=7):
    """torch.nn.MultiheadAttention(batch_first=True) with separate query and key/value inputs.

    Weights are returned in hafmat_jax's layout: ``{q,k,v,out}_w`` [in, dim] and ``_b`` [dim].
    """
    torch = _torch()
    rng = np.random.default_rng(seed)
    query = rng.standard_normal((2, query_len, dim))
    key_value = rng.standard_normal((2, kv_len, kv_dim))
    ours = {
        "q_w": rng.standard_normal((dim, dim)) / np.sqrt(dim),
        "k_w": rng.standard_normal((kv_dim, dim)) / np.sqrt(kv_dim),
        "v_w": rng.standard_normal((kv_dim, dim)) / np.sqrt(kv_dim),
        "out_w": rng.standard_normal((dim, dim)) / np.sqrt(dim),
    }
    for name in ("q", "k", "v", "out"):
        ours[f"{name}_b"] = 0.3 * rng.standard_normal(dim)

    def build(tensors, dtype):
        attention = torch.nn.MultiheadAttention(
            dim, heads, batch_first=True, kdim=kv_dim, vdim=kv_dim
        ).to(dtype)
        with torch.no_grad():
            in_weights = [torch.from_numpy(ours[f"{n}_w"].T.copy()) for n in "qkv"]
            if attention._qkv_same_embed_dim:
                attention.in_proj_weight.copy_(torch.cat(in_weights))
            else:
                attention.q_proj_weight.copy_(in_weights[0])
                attention.k_proj_weight.copy_(in_weights[1])
                attention.v_proj_weight.copy_(in_weights[2])
            attention.in_proj_bias.copy_(
                torch.from_numpy(np.concatenate([ours[f"{n}_b"] for n in "qkv"]))
            )
            attention.out_proj.weight.copy_(torch.from_numpy(ours["out_w"].T.copy()))
            attention.out_proj.bias.copy_(torch.from_numpy(ours["out_b"]))
        kv = tensors["key_value"]
        out, _ = attention(tensors["query"], kv, kv, need_weights=False)
        if attention._qkv_same_embed_dim:
            weights = {"in_proj_weight": attention.in_proj_weight}
        else:
            weights = {
                "q_proj_weight": attention.q_proj_weight,
                "k_proj_weight": attention.k_proj_weight,
                "v_proj_weight": attention.v_proj_weight,
            }
        weights["in_proj_bias"] = attention.in_proj_bias
        weights["out_w"] = attention.out_proj.weight
        weights["out_b"] = attention.out_proj.bias
        return out, weights

    result = _forward_and_grads(build, {"query": query, "key_value": key_value}, seed + 1)
    if "d_in_proj_weight" in result:
        for i, name in enumerate("qkv"):
            result[f"d_{name}_w"] = result["d_in_proj_weight"][i * dim : (i + 1) * dim].T
        del result["d_in_proj_weight"]
    else:
        for name in "qkv":
            result[f"d_{name}_w"] = result.pop(f"d_{name}_proj_weight").T
    in_bias_grad = result.pop("d_in_proj_bias")
    for i, name in enumerate("qkv"):
        result[f"d_{name}_b"] = in_bias_grad[i * dim : (i + 1) * dim]
    result["d_out_w"] = result["d_out_w"].T
    return {"query": query, "key_value": key_value, "heads": np.array(heads), **ours, **result}


def resize_case(seed, spec):
    """F.interpolate(mode, size, align_corners=False where it applies) of a [2, 6, 9, 3] input."""
    torch = _torch()
    _, mode, height, width = spec
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(RESIZE_INPUT_SHAPE)
    options = {} if mode == "nearest" else {"align_corners": False}

    def build(tensors, dtype):
        out = torch.nn.functional.interpolate(
            tensors["x"].permute(0, 3, 1, 2), size=(height, width), mode=mode, **options
        )
        return out.permute(0, 2, 3, 1), {}

    result = _forward_and_grads(build, {"x": x}, seed + 1)
    return {"x": x, "size": np.array([height, width]), **result}


# --------------------------------------------------------------------------------------------------
# DinoV2.


def hf_to_hub_name(name: str) -> str | None:
    """The torch hub name of a transformers Dinov2Model weight (None for q/k/v, which are fused).

    Written from the two models' source, independently of hafmat_jax.dinov2's tables.
    """
    fixed = {
        "embeddings.cls_token": "cls_token",
        "embeddings.mask_token": "mask_token",
        "embeddings.position_embeddings": "pos_embed",
        "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
        "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
        "layernorm.weight": "norm.weight",
        "layernorm.bias": "norm.bias",
    }
    if name in fixed:
        return fixed[name]
    match = re.fullmatch(r"encoder\.layer\.(\d+)\.(.+)", name)
    if match is None:
        raise KeyError(name)
    block, rest = match.groups()
    if re.fullmatch(r"attention\.[qkv]_proj\.(weight|bias)", rest):
        return None
    rest = (
        rest.replace("attention.o_proj", "attn.proj")
        .replace("layer_scale1.lambda1", "ls1.gamma")
        .replace("layer_scale2.lambda1", "ls2.gamma")
    )
    return f"blocks.{block}.{rest}"


def hf_to_hub_shapes(hf_shapes: dict) -> dict:
    """Hub names and shapes for HF names and shapes (q, k, v fused into one qkv along axis 0)."""
    hub = {}
    for name, shape in hf_shapes.items():
        hub_name = hf_to_hub_name(name)
        if hub_name is not None:
            hub[hub_name] = list(shape)
            continue
        match = re.fullmatch(r"encoder\.layer\.(\d+)\.attention\.q_proj\.(weight|bias)", name)
        if match:
            block, kind = match.groups()
            hub[f"blocks.{block}.attn.qkv.{kind}"] = [3 * shape[0], *shape[1:]]
    return hub


def hf_to_hub_state(hf_state: dict) -> dict:
    """Renames HF weights to hub names, concatenating q, k, v into the fused qkv."""
    hub = {}
    for name, value in hf_state.items():
        hub_name = hf_to_hub_name(name)
        if hub_name is not None:
            hub[hub_name] = value
            continue
        match = re.fullmatch(r"encoder\.layer\.(\d+)\.attention\.q_proj\.(weight|bias)", name)
        if match:
            block, kind = match.groups()
            parts = [hf_state[f"encoder.layer.{block}.attention.{p}_proj.{kind}"] for p in "qkv"]
            hub[f"blocks.{block}.attn.qkv.{kind}"] = np.concatenate(parts, axis=0)
    return hub


def _hf_config(**overrides):
    from transformers import Dinov2Config

    return Dinov2Config(**overrides)


def dinov2_case(seed):
    """A small random Dinov2Model (all weights randomised) and its outputs at three input sizes."""
    torch = _torch()
    from transformers import Dinov2Model

    small = DINO_SMALL
    config = _hf_config(
        hidden_size=small["dim"],
        num_hidden_layers=small["depth"],
        num_attention_heads=small["heads"],
        intermediate_size=small["dim"] * small["mlp_ratio"],
        mlp_ratio=small["mlp_ratio"],
        patch_size=small["patch"],
        image_size=small["patch"] * small["base_grid"],
    )
    torch.manual_seed(seed)
    model = Dinov2Model(config).eval()
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, tensor in model.state_dict().items():
            noise = torch.randn(tensor.shape, generator=generator)
            if name.endswith(("norm1.weight", "norm2.weight", "lambda1", "layernorm.weight")):
                tensor.copy_(1.0 + 0.2 * noise)
            elif name.endswith(("cls_token", "mask_token", "position_embeddings")):
                tensor.copy_(0.5 * noise)
            elif tensor.ndim >= 2:
                tensor.copy_(noise / np.sqrt(np.prod(tensor.shape[1:])))
            else:
                tensor.copy_(0.5 * noise)
    hf_state = {name: t.detach().numpy().copy() for name, t in model.state_dict().items()}
    result = {f"hf.{name}": value for name, value in hf_state.items()}
    result.update({f"hub.{k}": v for k, v in hf_to_hub_state(hf_state).items()})
    rng = np.random.default_rng(seed + 1)
    for case, batch, height, width in DINO_INPUTS:
        images = rng.standard_normal((batch, height, width, 3)).astype(np.float32)
        with torch.no_grad():
            tokens = model(pixel_values=_nchw(images)).last_hidden_state.numpy()
        result[f"{case}.images"] = images
        result[f"{case}.tokens"] = tokens
    return result


def vitb14_key_sets():
    """Names and shapes of transformers' ViT-B/14 Dinov2Model (built on the meta device: no memory)
    and the matching hub names and shapes."""
    torch = _torch()
    from transformers import Dinov2Model

    with torch.device("meta"):
        model = Dinov2Model(_hf_config(**VITB14_HF))
    hf = {name: list(tensor.shape) for name, tensor in model.state_dict().items()}
    return {"hf_config": VITB14_HF, "hf": hf, "hub": hf_to_hub_shapes(hf)}


def _flatten_cases(cases: dict) -> dict:
    return {
        f"{case}.{name}": value for case, arrays in cases.items() for name, value in arrays.items()
    }


def main():
    import torch
    import transformers

    FIXTURES.mkdir(parents=True, exist_ok=True)
    versions = np.array(f"torch {torch.__version__}, transformers {transformers.__version__}")
    files = {
        "nn_conv.npz": _flatten_cases(
            {s[0]: conv_case(10 + i, s) for i, s in enumerate(CONV_SPECS)}
        ),
        "nn_group_norm.npz": _flatten_cases({"gn32": group_norm_case(20)}),
        "nn_mha.npz": _flatten_cases(
            {"cross": mha_case(30), "same_dim": mha_case(31, dim=32, kv_dim=32, kv_len=9)}
        ),
        "nn_resize.npz": _flatten_cases(
            {s[0]: resize_case(40 + i, s) for i, s in enumerate(RESIZE_SPECS)}
        ),
        "dinov2_small.npz": dinov2_case(50),
    }
    for name, arrays in files.items():
        np.savez_compressed(FIXTURES / name, versions=versions, **arrays)
        print(f"wrote {FIXTURES / name} ({(FIXTURES / name).stat().st_size / 1024:.0f} KiB)")
    keys = vitb14_key_sets()
    keys["versions"] = str(versions)
    path = FIXTURES / "dinov2_vitb14_keys.json"
    path.write_text(json.dumps(keys, indent=1) + "\n")
    print(f"wrote {path} ({len(keys['hf'])} HF names, {len(keys['hub'])} hub names)")


if __name__ == "__main__":
    main()
