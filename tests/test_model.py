"""The network: promised vs. made shapes (stax-style), ranges, determinism, gradients, errors.

Only the tiny preset runs for real (128²); small and paper are checked through `jax.eval_shape`,
which traces without compiling or computing.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bsdf.srgb import srgb_to_linear
from hafmat_jax import config, guidance, model, nn
from hafmat_jax.errors import InputError


def _inputs(cfg, batch=1, size=128, seed=0):
    """Random inputs in [0, 1] with a disk mask (so the foreground is not the whole image)."""
    rng = np.random.default_rng(seed)
    specs = model.input_specs(cfg, batch, size, size)
    inputs = {name: rng.random(spec.shape).astype(np.float32) for name, spec in specs.items()}
    rows, cols = np.mgrid[:size, :size]
    disk = ((rows - size / 2) ** 2 + (cols - size / 2) ** 2 < (0.4 * size) ** 2).astype(np.float32)
    inputs["mask"] = np.broadcast_to(disk[None, :, :, None], (batch, size, size, 1)).copy()
    return inputs


def _shapes(tree):
    return jax.tree_util.tree_map(lambda x: (tuple(x.shape), jnp.dtype(x.dtype)), tree)


@pytest.fixture(scope="module")
def tiny():
    cfg = config.preset("tiny")
    params = model.init_params(jax.random.key(0), cfg)
    inputs = _inputs(cfg, batch=2)
    return cfg, params, inputs, model.apply(params, inputs, cfg)


CASES = [(preset, ablation) for preset in config.PRESETS for ablation in config.VARIANTS]


@pytest.mark.parametrize(("preset", "ablation"), CASES)
def test_apply_makes_the_shapes_promised(preset, ablation):
    cfg = config.ablation(config.preset(preset), ablation)
    cfg = dataclasses.replace(cfg, remat=ablation == "wo_hm")  # remat must not change shapes
    params = jax.eval_shape(functools.partial(model.init_params, cfg=cfg), jax.random.key(0))
    size = cfg.resolution
    inputs = model.input_specs(cfg, 1, size, size)
    made = jax.eval_shape(functools.partial(model.apply, cfg=cfg), params, inputs)
    assert _shapes(made) == _shapes(model.output_specs(cfg, 1, size, size))
    # The param tree holds exactly the parts the variant uses.
    assert ("dino" in params) == cfg.use_dino
    assert ("guidance_encoder" in params) == cfg.use_guidance
    fused = cfg.use_guidance and cfg.use_maffm
    for decoder in params["decoders"].values():
        assert ("deep_fusion" in decoder) == fused
        assert ("medium_fusion" in decoder) == ("shallow_fusion" in decoder) == fused
    if cfg.use_guidance:
        first = params["guidance_encoder"]["block1"]["conv"]["w"]
        assert first.shape[2] == guidance.channels(cfg.components)


def test_non_square_inputs_are_accepted():
    cfg = config.preset("tiny")
    params = jax.eval_shape(functools.partial(model.init_params, cfg=cfg), jax.random.key(0))
    inputs = model.input_specs(cfg, 3, 256, 128)
    made = jax.eval_shape(functools.partial(model.apply, cfg=cfg), params, inputs)
    assert _shapes(made) == _shapes(model.output_specs(cfg, 3, 256, 128))


def test_tiny_runs_for_real_with_the_promised_shapes(tiny):
    cfg, _, _, output = tiny
    assert _shapes(output) == _shapes(model.output_specs(cfg, 2, 128, 128))
    for leaf in jax.tree_util.tree_leaves(output):
        assert bool(jnp.all(jnp.isfinite(leaf)))


def test_maps_are_in_range_and_normals_unit(tiny):
    _, _, _, output = tiny
    for name, value in output.maps.items():
        assert float(value.min()) >= 0.0 and float(value.max()) <= 1.0, name
    decoded = 2.0 * np.asarray(output.maps["normal"], np.float64) - 1.0
    np.testing.assert_allclose(np.linalg.norm(decoded, axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(output.materials.normal, axis=-1), 1.0, atol=1e-5)


def test_materials_are_the_decoded_maps(tiny):
    _, _, _, output = tiny
    np.testing.assert_allclose(
        output.materials.diffuse, srgb_to_linear(output.maps["diffuse"]), rtol=1e-6
    )
    for name in ("roughness", "specular", "sss"):
        np.testing.assert_array_equal(getattr(output.materials, name), output.maps[name])


def test_fusion_weights_keys_shapes_and_normalisation(tiny):
    _, _, _, output = tiny
    expected = {f"{d}/{s}" for d in ("normal", "diffuse", "ssr") for s in ("shallow", "medium")}
    assert set(output.fusion_weights) == expected
    for name, weights in output.fusion_weights.items():
        size = 64 if name.endswith("shallow") else 8
        assert weights.shape == (2, size, size, 2), name
        assert float(weights.min()) >= 0.0
        np.testing.assert_allclose(np.asarray(weights).sum(-1), 1.0, atol=1e-6)


def test_determinism(tiny):
    cfg, params, inputs, output = tiny
    again = model.init_params(jax.random.key(0), cfg)
    for a, b in zip(
        jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(again), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    other = model.init_params(jax.random.key(1), cfg)
    w0 = params["decoders"]["normal"]["head"]["w"]
    assert not np.array_equal(w0, other["decoders"]["normal"]["head"]["w"])
    # Each decoder draws its own weights.
    assert not np.array_equal(w0, params["decoders"]["diffuse"]["head"]["w"])
    rerun = model.apply(params, inputs, cfg)
    for a, b in zip(
        jax.tree_util.tree_leaves(output), jax.tree_util.tree_leaves(rerun), strict=True
    ):
        np.testing.assert_array_equal(a, b)


def test_apply_traces_once_per_shape(tiny, monkeypatch):
    # A Python side effect inside the traced function runs once per trace, not per call.
    cfg, params, inputs, output = tiny
    traces = []
    encoder = model.encoder

    def counting_encoder(*args):
        traces.append(1)
        return encoder(*args)

    monkeypatch.setattr(model, "encoder", counting_encoder)
    again = model.apply(params, {name: value + 0.0 for name, value in inputs.items()}, cfg)
    assert traces == []  # the fixture's shapes and config: the compiled program is reused
    np.testing.assert_array_equal(again.maps["normal"], output.maps["normal"])
    specs = model.input_specs(cfg, 3, 128, 128)
    jax.eval_shape(functools.partial(model.apply, cfg=cfg), params, specs)
    assert len(traces) == 2  # a new batch size traces once (the feature and guidance encoders)
    jax.eval_shape(functools.partial(model.apply, cfg=cfg), params, specs)
    assert len(traces) == 2


def test_outputs_depend_on_the_inputs(tiny):
    cfg, params, inputs, output = tiny
    changed = dict(inputs, pnor=1.0 - inputs["pnor"])
    other = model.apply(params, changed, cfg)
    assert not np.allclose(other.maps["normal"], output.maps["normal"])


@pytest.mark.slow
def test_dino_gets_no_gradient_through_the_model(tiny):
    # The model freezes DinoV2 itself (a user's own loss on model.apply cannot move it), not only
    # the training step. Every other leaf's gradient is checked through the training loss, at
    # 256² (tests/test_step.py).
    cfg, params, _, _ = tiny
    dino = params["dino"]
    foreground = jnp.asarray(np.random.default_rng(1).random((1, 128, 128, 3)), jnp.float32)

    def through_model(dino):
        return jnp.sum(model._dino_features({"dino": dino}, foreground, (1, 1), cfg) ** 2)

    def bare_vit(dino):  # the same ViT without the model's freeze
        side = cfg.dino_resolution
        return jnp.sum(model.dinov2.patch_grid(dino, foreground[:, :side, :side], cfg.dino) ** 2)

    frozen = jax.tree_util.tree_leaves(jax.jit(jax.grad(through_model))(dino))
    free = jax.tree_util.tree_leaves(jax.jit(jax.grad(bare_vit))(dino))
    assert len(frozen) == len(free) > 0
    assert not any(np.any(np.asarray(g)) for g in frozen)
    assert all(np.all(np.isfinite(g)) for g in free) and any(np.any(np.asarray(g)) for g in free)


def test_missing_component_is_named(tiny):
    cfg, params, inputs, _ = tiny
    inputs = dict(inputs)
    del inputs["hm_specular"]
    with pytest.raises(InputError, match="'hm_specular'"):
        model.apply(params, inputs, cfg)


def test_wrong_channels_are_named(tiny):
    cfg, params, inputs, _ = tiny
    with pytest.raises(InputError, match=r"'densepose'.*\[B, H, W, 3\]"):
        model.apply(params, dict(inputs, densepose=inputs["densepose"][..., :2]), cfg)
    with pytest.raises(InputError, match=r"'mask'.*\[B, H, W, 1\]"):
        model.apply(params, dict(inputs, mask=np.repeat(inputs["mask"], 3, -1)), cfg)


def test_wrong_sizes_are_rejected(tiny):
    cfg, params, inputs, _ = tiny
    cropped = {name: value[:, :96, :96] for name, value in inputs.items()}
    with pytest.raises(InputError, match="96x96 is not a positive multiple of 128"):
        model.apply(params, cropped, cfg)
    small_map = np.zeros((2, 64, 64, 1), np.float32)
    with pytest.raises(InputError, match="'afhr_roughness'"):
        model.apply(params, dict(inputs, afhr_roughness=small_map), cfg)


def test_params_of_another_variant_are_rejected(tiny):
    cfg, params, inputs, _ = tiny
    wo_guid = config.ablation(cfg, "wo_guid")
    with pytest.raises(InputError, match="unexpected 'guidance_encoder'"):
        jax.eval_shape(functools.partial(model.apply, cfg=wo_guid), params, inputs)
    wo_maffm = config.ablation(cfg, "wo_maffm")
    with pytest.raises(InputError, match="unexpected fusion modules in decoder 'normal'"):
        jax.eval_shape(functools.partial(model.apply, cfg=wo_maffm), params, inputs)


def test_param_count_is_reasonable():
    counts = {}
    for preset in config.PRESETS:
        cfg = config.preset(preset)
        shapes = jax.eval_shape(functools.partial(model.init_params, cfg=cfg), jax.random.key(0))
        total = sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(shapes))
        dino = jax.tree_util.tree_leaves(shapes.get("dino", {}))
        counts[preset] = (total, sum(int(np.prod(leaf.shape)) for leaf in dino))
    # ViT-B/14 is 86.6M parameters; the HAFMat part of the paper preset is a few hundred million.
    assert 86e6 < counts["paper"][1] < 87e6
    assert 50e6 < counts["paper"][0] - counts["paper"][1] < 400e6
    assert counts["small"][0] < counts["paper"][0] / 30
    assert counts["tiny"][0] < 1e6


@pytest.mark.slow
def test_remat_block_has_the_same_value_and_gradient():
    params = model.conv_block_init(jax.random.key(4), 3, 8)
    x = jnp.asarray(np.random.default_rng(3).standard_normal((1, 8, 8, 3)), jnp.float32)

    def loss(params, x, remat):
        return jnp.sum(model.conv_block(params, x, 2, 4, remat) ** 2)

    plain = jax.value_and_grad(loss, argnums=(0, 1))(params, x, False)
    checkpointed = jax.value_and_grad(loss, argnums=(0, 1))(params, x, True)
    for a, b in zip(
        jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(checkpointed), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


@pytest.mark.slow
def test_deep_residual_lets_the_bottleneck_reach_the_output(monkeypatch):
    # At 128² the bottleneck is one token, so eq. 8 as printed (one key: the softmax is 1 whatever
    # the query) ignores the decoder's own deep features (encoder block 8); the residual of the
    # "eq8_residual" row brings them back. The config's flag reaches every decoder's deep fusion
    # (one trace of each config, nothing compiled) ...
    base = config.preset("tiny", with_dino=False)
    residual = config.ablation(base, "eq8_residual")
    assert residual.deep_residual and not base.deep_residual
    calls = {base.deep_residual: [], residual.deep_residual: []}
    attention_fusion = model.fusion.attention_fusion

    def recording(params, x, guidance_features, heads, residual=False):
        calls[bool(residual)].append(x.shape[1:3])
        return attention_fusion(params, x, guidance_features, heads, residual)

    monkeypatch.setattr(model.fusion, "attention_fusion", recording)
    for cfg in (base, residual):
        params = jax.eval_shape(functools.partial(model.init_params, cfg=cfg), jax.random.key(5))
        jax.eval_shape(lambda p: model.apply.__wrapped__(p, _inputs(cfg), cfg), params)  # noqa: B023
    monkeypatch.undo()
    assert calls[False] == calls[True] == [(1, 1)] * len(calls[False]) and calls[False]
    # ... where, on one token, only the residual passes a gradient to the decoder features.
    rng = np.random.default_rng(4)
    params = model.fusion.attention_fusion_init(jax.random.key(5), 16)
    x, guidance_features = (
        jnp.asarray(rng.standard_normal((1, 1, 1, 16)), jnp.float32) for _ in range(2)
    )

    def grad_to_x(residual):
        def output(x):
            fused = attention_fusion(params, x, guidance_features, base.heads, residual)
            return jnp.sum(jnp.sin(fused))

        return np.asarray(jax.grad(output)(x))

    assert not np.any(grad_to_x(False))
    assert np.all(np.isfinite(grad_to_x(True))) and np.any(grad_to_x(True))


def test_every_dino_token_reaches_the_bottleneck(monkeypatch):
    # The paper preset's shapes: 518² -> 37 x 37 tokens, bottleneck 4 x 4 at 512². The ViT is
    # replaced by the tokens themselves, so the gradient is that of the resize to the bottleneck.
    cfg = dataclasses.replace(config.preset("tiny"), dino_resolution=518)
    tokens = jnp.asarray(np.random.default_rng(6).standard_normal((1, 37, 37, 3)), jnp.float32)

    def bottleneck(tokens_in):
        monkeypatch.setattr(model.dinov2, "patch_grid", lambda params, images, dino_cfg: tokens_in)
        foreground = jnp.zeros((1, 512, 512, 3), jnp.float32)
        return jnp.sum(model._dino_features({"dino": {}}, foreground, (4, 4), cfg) ** 2)

    grad = np.asarray(jax.grad(bottleneck)(tokens))
    assert np.all(np.abs(grad).sum(axis=-1) > 0)


@pytest.mark.slow
def test_fast_convolution_gradients_equal_the_reference_for_every_conv_of_the_model(
    x64, monkeypatch
):
    # Every convolution the tiny network runs (input shape, kernel, stride, padding; harvested from
    # one trace of the whole model): `nn.conv2d`'s weight gradient (`nn.conv2d_weight_grad`)
    # against XLA's autodiff, float64, all in one program. test_nn checks the pieces on their own.
    cfg = dataclasses.replace(config.preset("tiny", with_dino=False), gn_groups=4)
    params = jax.eval_shape(functools.partial(model.init_params, cfg=cfg), jax.random.key(7))
    convs = {}
    conv2d = nn.conv2d

    def recording(params, x, stride=1, padding=None):
        kernel = params["w"].shape[0]
        resolved = kernel // 2 if padding is None else padding
        convs[(tuple(x.shape), tuple(params["w"].shape), stride, resolved)] = None
        return conv2d(params, x, stride, padding)

    monkeypatch.setattr(model.nn, "conv2d", recording)
    jax.eval_shape(lambda p: model.apply.__wrapped__(p, _inputs(cfg, seed=7), cfg), params)
    monkeypatch.undo()
    assert len(convs) > 10 and all(w[0] <= nn.MAX_MATMUL_GRAD_KERNEL for _, w, _, _ in convs)

    rng = np.random.default_rng(7)
    arrays = []
    for x_shape, w_shape, stride, padding in convs:
        x, w = rng.standard_normal(x_shape), rng.standard_normal(w_shape)
        out = jax.eval_shape(lambda x, w: conv2d({"w": w}, x, stride, padding), x, w)  # noqa: B023
        arrays.append((x, w, rng.standard_normal(out.shape)))

    @jax.jit
    def weight_grads(arrays):
        pairs = []
        for (x, w, cotangent), (_, _, stride, padding) in zip(arrays, convs, strict=True):
            _, fast = jax.vjp(lambda w: conv2d({"w": w}, x, stride, padding), w)  # noqa: B023
            _, xla = jax.vjp(lambda w: nn.conv2d_reference(x, w, stride, padding), w)  # noqa: B023
            pairs.append((fast(cotangent)[0], xla(cotangent)[0]))
        return pairs

    for conv, (fast, xla) in zip(convs, weight_grads(arrays), strict=True):
        scale = float(np.max(np.abs(xla))) or 1.0
        np.testing.assert_allclose(fast, xla, rtol=1e-9, atol=1e-12 * scale, err_msg=str(conv))
