"""MAFFM (eq. 5-7) and the deep attention fusion (eq. 8) against float64 numpy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from hafmat_jax import fusion

# One compiled program per call instead of many op-by-op dispatches (fast on 2 cores).
maffm_jit = jax.jit(fusion.maffm, static_argnums=3)


def _numpy_conv(x, w, b):
    """Stride-1 conv with symmetric k//2 zero padding, by explicit sums over kernel offsets."""
    k = w.shape[0]
    pad = k // 2
    padded = np.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    height, width = x.shape[1:3]
    out = np.zeros((*x.shape[:3], w.shape[-1]))
    for di in range(k):
        for dj in range(k):
            patch = padded[:, di : di + height, dj : dj + width, :]
            out += np.einsum("bhwi,io->bhwo", patch, w[di, dj])
    return out + b


def _numpy_group_norm(x, scale, bias, groups, eps=1e-5):
    batch, height, width, channels = x.shape
    grouped = x.reshape(batch, height, width, groups, channels // groups)
    mean = grouped.mean(axis=(1, 2, 4), keepdims=True)
    variance = grouped.var(axis=(1, 2, 4), keepdims=True)
    normalised = ((grouped - mean) / np.sqrt(variance + eps)).reshape(x.shape)
    return normalised * scale + bias


def _numpy_maffm(params, g, x, groups):
    p = jax.tree_util.tree_map(np.asarray, params)
    h = np.concatenate([g, x], axis=-1)
    for conv, norm in (("conv1", "norm1"), ("conv2", "norm2")):
        h = _numpy_conv(h, p[conv]["w"], p[conv]["b"])
        h = np.maximum(_numpy_group_norm(h, p[norm]["scale"], p[norm]["bias"], groups), 0.0)
    logits = _numpy_conv(h, p["logits"]["w"], p["logits"]["b"])
    e = np.exp(logits - logits.max(axis=-1, keepdims=True))
    weights = e / e.sum(axis=-1, keepdims=True)
    return weights[..., :1] * g + weights[..., 1:] * x, weights


def _features(seed, shape, scale=1.0):
    return np.random.default_rng(seed).standard_normal(shape) * scale


def test_maffm_shapes_and_weights_sum_to_one():
    params = fusion.maffm_init(jax.random.key(0), 8, 4)
    g = jnp.asarray(_features(1, (2, 6, 5, 8)), jnp.float32)
    x = jnp.asarray(_features(2, (2, 6, 5, 8)), jnp.float32)
    fused, weights = maffm_jit(params, g, x, 4)
    assert fused.shape == (2, 6, 5, 8) and weights.shape == (2, 6, 5, 2)
    assert bool(jnp.all(weights >= 0))
    np.testing.assert_allclose(np.asarray(weights.sum(-1)), 1.0, atol=1e-6)


def test_fuse_matches_hand_computation():
    # eq. 7 at one pixel with two channels, worked by hand.
    weights = jnp.array([[[[0.25, 0.75]]]])
    g = jnp.array([[[[4.0, -8.0]]]])
    x = jnp.array([[[[2.0, 1.0]]]])
    fused = fusion.fuse(weights, g, x)
    # 0.25*4 + 0.75*2 = 2.5;  0.25*(-8) + 0.75*1 = -1.25
    np.testing.assert_array_equal(np.asarray(fused), [[[[2.5, -1.25]]]])


def test_fusion_weights_is_two_channel_softmax():
    logits = jnp.array([[[[0.0, np.log(3.0)]]]])
    np.testing.assert_allclose(np.asarray(fusion.fusion_weights(logits)), [[[[0.25, 0.75]]]])


def test_maffm_matches_numpy_reference(x64):
    params = fusion.maffm_init(jax.random.key(3), 4, 2, dtype=jnp.float64)
    # Non-trivial GN affine so scale/bias are exercised.
    params["norm1"]["scale"] = jnp.linspace(0.5, 1.5, 4)
    params["norm2"]["bias"] = jnp.linspace(-0.2, 0.3, 4)
    g = _features(4, (2, 5, 7, 4))
    x = _features(5, (2, 5, 7, 4))
    fused, weights = maffm_jit(params, jnp.asarray(g), jnp.asarray(x), 2)
    ref_fused, ref_weights = _numpy_maffm(params, g, x, 2)
    np.testing.assert_allclose(np.asarray(weights), ref_weights, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(fused), ref_fused, rtol=1e-10, atol=1e-12)


def _numpy_mha(params, query, key_value, heads):
    p = jax.tree_util.tree_map(np.asarray, params)
    q = query @ p["q"]["w"] + p["q"]["b"]
    k = key_value @ p["k"]["w"] + p["k"]["b"]
    v = key_value @ p["v"]["w"] + p["v"]["b"]
    batch, _, dim = q.shape
    head_dim = dim // heads
    out = np.zeros_like(q)
    for b in range(batch):
        for h in range(heads):
            cols = slice(h * head_dim, (h + 1) * head_dim)
            scores = q[b, :, cols] @ k[b, :, cols].T / np.sqrt(head_dim)
            scores = np.exp(scores - scores.max(axis=-1, keepdims=True))
            scores /= scores.sum(axis=-1, keepdims=True)
            out[b, :, cols] = scores @ v[b, :, cols]
    return out @ p["out"]["w"] + p["out"]["b"]


def test_attention_fusion_matches_numpy_mha_on_tokens(x64):
    channels, heads = 16, 8
    params = fusion.attention_fusion_init(jax.random.key(6), channels, dtype=jnp.float64)
    # torch-style init zeroes the biases; give them values so they are checked too.
    for index, name in enumerate(("q", "k", "v", "out")):
        params[name]["b"] = jnp.asarray(_features(10 + index, (channels,), 0.1))
    x = _features(7, (2, 3, 4, channels))
    g = _features(8, (2, 3, 4, channels))
    result = fusion.attention_fusion(params, jnp.asarray(x), jnp.asarray(g), heads)
    # Tokens in row-major (H, W) order; no residual.
    reference = _numpy_mha(params, x.reshape(2, 12, channels), g.reshape(2, 12, channels), heads)
    assert result.shape == (2, 3, 4, channels)
    np.testing.assert_allclose(np.asarray(result), reference.reshape(2, 3, 4, channels), rtol=1e-10)


def test_attention_fusion_has_no_residual():
    # With zero out-projection the attention output is its bias alone: a residual would add x back.
    params = fusion.attention_fusion_init(jax.random.key(0), 8)
    params["out"] = {"w": jnp.zeros((8, 8)), "b": jnp.full((8,), 0.5)}
    x = jnp.asarray(_features(1, (1, 2, 2, 8)), jnp.float32)
    g = jnp.asarray(_features(2, (1, 2, 2, 8)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(fusion.attention_fusion(params, x, g, 8)), 0.5)


def test_attention_fusion_residual_adds_the_decoder_features():
    params = fusion.attention_fusion_init(jax.random.key(3), 8)
    x = jnp.asarray(_features(3, (2, 2, 3, 8)), jnp.float32)
    g = jnp.asarray(_features(4, (2, 2, 3, 8)), jnp.float32)
    printed = fusion.attention_fusion(params, x, g, 4)
    residual = fusion.attention_fusion(params, x, g, 4, residual=True)
    np.testing.assert_allclose(residual, x + printed, rtol=1e-6, atol=1e-6)
    assert not np.allclose(residual, printed)


@pytest.mark.parametrize("which", ["maffm", "attention", "attention_residual"])
def test_fusion_gradients(x64, which):
    g = jnp.asarray(_features(11, (1, 4, 4, 4)))
    x = jnp.asarray(_features(12, (1, 4, 4, 4)))
    if which == "maffm":
        params = fusion.maffm_init(jax.random.key(1), 4, 2, dtype=jnp.float64)

        def f(params, g, x):
            return fusion.maffm(params, g, x, 2)[0]
    else:
        params = fusion.attention_fusion_init(jax.random.key(2), 4, dtype=jnp.float64)

        def f(params, g, x):
            return fusion.attention_fusion(params, x, g, 2, residual=which != "attention")

    check_grads(jax.jit(f), (params, g, x), order=1, modes=["rev"], eps=1e-5, atol=1e-5, rtol=1e-5)
