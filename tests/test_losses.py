"""Losses (eq. 9-11) and the VGG16 features: closed forms, brute force, torch and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import bsdf
from hafmat_jax.errors import InputError
from train.training import losses, vgg

CHANNELS = bsdf.MAP_CHANNELS


def _maps(rng, shape=(2, 8, 8), dtype=np.float32):
    maps = {
        name: rng.uniform(0.05, 0.95, (*shape, c)).astype(dtype) for name, c in CHANNELS.items()
    }
    # Normals facing the camera (z > 0), stored as (n + 1) / 2.
    normal = rng.normal(size=(*shape, 3)) * 0.4 + np.array([0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    maps["normal"] = ((normal + 1) / 2).astype(dtype)
    return maps


def _mask(rng, shape=(2, 8, 8), dtype=np.float32):
    mask = (rng.uniform(size=(*shape, 1)) > 0.3).astype(dtype)
    mask[..., 0, 0, :] = 1.0  # never empty
    return mask


def test_material_loss_matches_masked_mean_of_each_map():
    rng = np.random.default_rng(0)
    pred, gt, mask = _maps(rng), _maps(rng), _mask(rng)
    total, terms = losses.material_loss(pred, gt, mask)
    expected = {}
    inside = mask[..., 0] > 0
    for name in CHANNELS:
        expected[name] = np.abs(pred[name] - gt[name])[inside].mean()
        np.testing.assert_allclose(terms[name], expected[name], rtol=1e-5)
    np.testing.assert_allclose(total, sum(expected.values()), rtol=1e-5)


def test_material_loss_ignores_background_and_is_zero_at_the_target():
    rng = np.random.default_rng(1)
    pred, gt, mask = _maps(rng), _maps(rng), _mask(rng)
    changed = {k: np.where(mask > 0, v, 1.0 - v) for k, v in pred.items()}
    a, _ = losses.material_loss(pred, gt, mask)
    b, _ = losses.material_loss(changed, gt, mask)
    np.testing.assert_allclose(a, b, rtol=1e-6)
    zero, _ = losses.material_loss(gt, gt, mask)
    assert float(zero) == 0.0
    empty, _ = losses.material_loss(pred, gt, np.zeros_like(mask))
    assert float(empty) == 0.0


def _srgb(linear):
    """IEC 61966-2-1 encoding in numpy (independent of bsdf), clamped to [0, 1] first."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def _fractional_mask(rng, shape=(2, 8, 8)):
    mask = rng.uniform(0.2, 1.0, (*shape, 1))
    mask[rng.uniform(size=shape) < 0.3] = 0.0
    return mask


@pytest.mark.slow
def test_relit_l1_matches_a_per_light_brute_force(x64):
    # Fractional mask weights: R = srgb(render) * mask (eq. 11), then a masked L1 weighted by
    # the mask again, light by light with numpy's sRGB.
    rng = np.random.default_rng(2)
    pred, gt = _maps(rng, dtype=np.float64), _maps(rng, dtype=np.float64)
    mask = _fractional_mask(rng)
    rig = bsdf.hemisphere_rig(5, 3.0)
    config = losses.LossConfig(num_lights=5, vgg_lights=0)
    relit_loss = jax.jit(losses.relit_loss, static_argnums=4)
    got, terms = relit_loss(bsdf.materials_from_maps(pred), gt, mask, jax.random.key(0), config)
    per_light = []
    for k in range(5):
        light = bsdf.PointLights(rig.position[k : k + 1], rig.intensity[k : k + 1])
        images = [
            _srgb(np.asarray(bsdf.render(bsdf.materials_from_maps(maps), light))) * mask
            for maps in (pred, gt)
        ]
        per_light.append(np.sum(np.abs(images[0] - images[1]) * mask) / (3 * np.sum(mask)))
    np.testing.assert_allclose(terms["relit_l1"], np.mean(per_light), rtol=1e-12)
    np.testing.assert_allclose(got, np.mean(per_light), rtol=1e-12)
    assert float(terms["relit_vgg"]) == 0.0


def _straightforward_relit_l1(predicted, target, mask, rig):
    """Eq. 11's L1 light by light, each render its own eq. 12 `shade` on vectors (no scan)."""
    points = bsdf.pixel_positions(*mask.shape[-3:-1])
    view = jnp.asarray([0.0, 0.0, 1.0])
    terms = []
    for position, intensity in zip(rig.position, rig.intensity):
        offset = position - points
        distance_squared = jnp.sum(offset * offset, axis=-1, keepdims=True)
        wi, irradiance = offset / jnp.sqrt(distance_squared), intensity / distance_squared
        images = [
            bsdf.linear_to_srgb(bsdf.shade(m, wi, view, irradiance, bsdf.hafmat_bsdf)) * mask
            for m in (predicted, target)
        ]
        terms.append(losses.masked_l1(images[0], images[1], mask))
    return sum(terms) / len(terms)


@pytest.mark.slow
def test_fused_relit_l1_values_and_gradients_match_the_straightforward_form(x64):
    rng = np.random.default_rng(12)
    pred, gt = _maps(rng, (2, 4, 3), np.float64), _maps(rng, (2, 4, 3), np.float64)
    mask = _fractional_mask(rng, (2, 4, 3))
    rig = bsdf.hemisphere_rig(3, 3.0)
    target = bsdf.materials_from_maps(gt)

    def fused(m):
        return losses.relit_l1(m, target, mask, rig)

    def reference(m):
        return _straightforward_relit_l1(m, target, mask, rig)

    predicted = bsdf.materials_from_maps(pred)
    got, got_grad = jax.jit(jax.value_and_grad(fused))(predicted)
    expected, expected_grad = jax.jit(jax.value_and_grad(reference))(predicted)
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    for name, g, e in zip(bsdf.MAP_NAMES, got_grad, expected_grad):
        assert np.abs(np.asarray(e)).max() > 0, name
        np.testing.assert_allclose(g, e, rtol=1e-9, atol=1e-12 * np.abs(e).max(), err_msg=name)
    # No gradient reaches the ground truth.
    target_grad = jax.grad(lambda t: losses.relit_l1(predicted, t, mask, rig))(target)
    assert all(float(np.abs(g).max()) == 0.0 for g in target_grad)


def _total_loss(maps, batch, key, config, vgg_params=None):
    """total_loss of predicted maps, their Materials decoded as the model does."""
    materials = bsdf.materials_from_maps(maps)
    return losses.total_loss(maps, materials, batch, key, config, vgg_params)


@pytest.mark.slow
def test_total_loss_is_material_plus_relit():
    rng = np.random.default_rng(3)
    pred, gt, mask = _maps(rng), _maps(rng), _mask(rng)
    config = losses.LossConfig(num_lights=4)
    batch = {**gt, "mask": mask}
    total, metrics = jax.jit(_total_loss, static_argnums=3)(pred, batch, jax.random.key(0), config)
    material, _ = losses.material_loss(pred, gt, mask)
    relit, _ = jax.jit(losses.relit_loss, static_argnums=4)(
        bsdf.materials_from_maps(pred), gt, mask, jax.random.key(0), config
    )
    np.testing.assert_allclose(total, material + relit, rtol=1e-6)
    np.testing.assert_allclose(metrics["loss"], total)
    assert set(metrics) >= {"material", "relit", "relit_l1", "relit_vgg", "material_sss"}


@pytest.mark.slow
def test_loss_gradients_match_finite_differences(x64):
    rng = np.random.default_rng(4)
    pred, gt = _maps(rng, (1, 4, 4), np.float64), _maps(rng, (1, 4, 4), np.float64)
    # Fractional mask weights: the gradient also flows through the weighted mean.
    mask = rng.uniform(0.2, 1.0, (1, 4, 4, 1))
    config = losses.LossConfig(num_lights=3, vgg_lights=0)

    @jax.jit
    def loss(maps):
        return _total_loss(maps, {**gt, "mask": mask}, jax.random.key(0), config)[0]

    check_grads(loss, (pred,), order=1, modes=("rev",), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_loss_config_rejects_bad_values():
    with pytest.raises(
        ValueError, match=r"vgg_lights must be an integer from 0 to num_lights \(4\)"
    ):
        losses.LossConfig(num_lights=4, vgg_lights=5)
    with pytest.raises(ValueError, match="vgg_lights"):
        losses.LossConfig(vgg_lights=-1)
    with pytest.raises(ValueError, match="vgg_lights"):
        losses.LossConfig(vgg_lights=2.0)
    with pytest.raises(ValueError, match="num_lights"):
        losses.LossConfig(num_lights=0)
    with pytest.raises(ValueError, match="num_lights"):
        losses.LossConfig(num_lights=True)


def test_loss_config_default_vgg_lights_follow_the_rig():
    assert losses.LossConfig().vgg_lights == losses.DEFAULT_VGG_LIGHTS == 4
    assert losses.LossConfig(num_lights=1).vgg_lights == 1  # e.g. bench.step --lights 1
    assert losses.LossConfig(num_lights=2) == losses.LossConfig(num_lights=2, vgg_lights=2)
    assert losses.LossConfig(num_lights=1, vgg_lights=0).vgg_lights == 0


# --- VGG16 ---------------------------------------------------------------------------------------


def _torch_vgg_trunk(torch):
    """torchvision's vgg16().features[:23] layer by layer (torchvision itself is not needed)."""
    layers, c_in = [], 3
    for item in (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512):
        if item == "M":
            layers.append(torch.nn.MaxPool2d(2, 2))
        else:
            layers += [torch.nn.Conv2d(c_in, item, 3, padding=1), torch.nn.ReLU()]
            c_in = item
    return torch.nn.Sequential(*layers)


def test_vgg_features_match_torch_after_conversion(tmp_path):
    torch = pytest.importorskip("torch")
    from safetensors.numpy import save_file

    torch.manual_seed(0)
    trunk = _torch_vgg_trunk(torch).eval()
    state = {f"features.{k}": v.detach().numpy() for k, v in trunk.state_dict().items()}
    state["classifier.0.weight"] = np.zeros((4, 4), np.float32)  # ignored by the converter
    save_file(state, str(tmp_path / "vgg16_torch.safetensors"))
    vgg.convert_file(tmp_path / "vgg16_torch.safetensors", tmp_path / "vgg16.safetensors")
    params = vgg.load_file(tmp_path / "vgg16.safetensors")

    images = np.random.default_rng(5).uniform(size=(2, 16, 24, 3)).astype(np.float32)
    ours = vgg.features(params, images)
    mean = torch.tensor(vgg.IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(vgg.IMAGENET_STD).view(1, 3, 1, 1)
    x = (torch.from_numpy(images).permute(0, 3, 1, 2) - mean) / std
    taps = {3: "relu1_2", 8: "relu2_2", 15: "relu3_3", 22: "relu4_3"}
    with torch.no_grad():
        for index, layer in enumerate(trunk):
            x = layer(x)
            if index in taps:
                reference = x.permute(0, 2, 3, 1).numpy()
                got = np.asarray(ours[taps[index]])
                assert got.shape == reference.shape
                np.testing.assert_allclose(got, reference, atol=1e-4 * np.abs(reference).max())


def test_vgg_converter_names_the_missing_or_misshaped_key(tmp_path):
    rng = np.random.default_rng(0)
    state = {}
    for _, index, c_in, c_out in vgg.CONV_LAYERS:
        state[f"features.{index}.weight"] = rng.normal(size=(c_out, c_in, 3, 3)).astype(np.float32)
        state[f"features.{index}.bias"] = rng.normal(size=c_out).astype(np.float32)
    converted = vgg.convert_state_dict(state)
    # OIHW -> HWIO: kernel[i, j, c, o] = weight[o, c, i, j].
    np.testing.assert_array_equal(
        converted["conv2_1"]["kernel"][1, 2, 7, 5], state["features.5.weight"][5, 7, 1, 2]
    )
    np.testing.assert_array_equal(converted["conv2_1"]["bias"], state["features.5.bias"])
    broken = dict(state)
    del broken["features.14.bias"]
    with pytest.raises(InputError, match=r"features\.14\.bias"):
        vgg.convert_state_dict(broken)
    broken = {**state, "features.0.weight": np.zeros((64, 1, 3, 3), np.float32)}
    with pytest.raises(InputError, match=r"features\.0\.weight.*shape"):
        vgg.convert_state_dict(broken)
    with pytest.raises(InputError, match="no such file"):
        vgg.convert_file(tmp_path / "missing.safetensors", tmp_path / "out.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(InputError, match=r"junk\.safetensors"):
        vgg.load_file(tmp_path / "junk.safetensors")


def _random_vgg_params(rng):
    """He-normal VGG16 weights drawn with numpy (init_params' threefry draws are slow on CPU)."""
    return {
        name: {
            "kernel": (rng.normal(size=(3, 3, c_in, c_out)) * np.sqrt(2 / (9 * c_in))).astype(
                np.float32
            ),
            "bias": np.zeros(c_out, np.float32),
        }
        for name, _, c_in, c_out in vgg.CONV_LAYERS
    }


def test_vgg_init_params_shapes_match_the_layer_table():
    shapes = jax.eval_shape(vgg.init_params, jax.random.key(0))
    for name, _, c_in, c_out in vgg.CONV_LAYERS:
        assert shapes[name]["kernel"].shape == (3, 3, c_in, c_out)
        assert shapes[name]["bias"].shape == (c_out,)
    features = jax.eval_shape(vgg.features, shapes, jax.ShapeDtypeStruct((2, 32, 48, 3), "float32"))
    assert {k: v.shape for k, v in features.items()} == {
        "relu1_2": (2, 32, 48, 64),
        "relu2_2": (2, 16, 24, 128),
        "relu3_3": (2, 8, 12, 256),
        "relu4_3": (2, 4, 6, 512),
    }


@pytest.mark.slow
def test_vgg_term_uses_the_configured_number_of_distinct_lights():
    rng = np.random.default_rng(6)
    pred, gt, mask = _maps(rng, (1, 16, 16)), _maps(rng, (1, 16, 16)), _mask(rng, (1, 16, 16))
    params = _random_vgg_params(rng)
    rig = bsdf.hemisphere_rig(6, 3.0)
    pred_m, gt_m = bsdf.materials_from_maps(pred), bsdf.materials_from_maps(gt)

    relit_vgg = jax.jit(losses.relit_vgg, static_argnums=6)

    def term(key, num):
        return float(relit_vgg(params, pred_m, gt_m, mask, rig, key, num))

    # All lights: the mean over them cannot depend on which order the key draws them in.
    np.testing.assert_allclose(term(jax.random.key(0), 6), term(jax.random.key(1), 6), rtol=1e-5)
    singles = {round(term(jax.random.key(k), 1), 7) for k in range(6)}
    assert len(singles) > 1  # one random light per step: different keys pick different lights
    same = relit_vgg(params, gt_m, gt_m, mask, rig, jax.random.key(0), 2)
    assert float(same) == 0.0
    config = losses.LossConfig(num_lights=6, vgg_lights=2, vgg_weight=0.5)
    relit_loss = jax.jit(losses.relit_loss, static_argnums=4)
    total, terms = relit_loss(pred_m, gt, mask, jax.random.key(3), config, params)
    np.testing.assert_allclose(total, terms["relit_l1"] + 0.5 * terms["relit_vgg"], rtol=1e-6)
    assert float(terms["relit_vgg"]) > 0.0
