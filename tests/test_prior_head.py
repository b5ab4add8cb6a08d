"""The prior-residual head (a labelled deviation from the paper), its blend fit and lr schedules.

The head is checked against closed forms: at initialisation the network outputs the blend of its
priors exactly (normals renormalised), a correction moves it, the clip passes gradients at the
bounds, and its float64 gradients match finite differences. The blend fit is checked against a
brute-force search; the schedules against optax's formulas and a split run.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.test_util import check_grads

from bsdf import vec
from hafmat_jax import config, model, prior_head, schema
from hafmat_jax.errors import InputError
from train.training import blend, step
from train.training.config import TrainConfig


def _residual(ablation="full"):
    cfg = config.ablation(config.preset("tiny", with_dino=False), ablation)
    return dataclasses.replace(cfg, prior_head="residual")


def _inputs(cfg, size=128, seed=0):
    rng = np.random.default_rng(seed)
    specs = model.input_specs(cfg, 1, size, size)
    return {name: jnp.asarray(rng.random(spec.shape), jnp.float32) for name, spec in specs.items()}


def _unit_encoded(encoded):
    vectors = 2 * np.asarray(encoded, np.float64) - 1
    return (vectors / np.linalg.norm(vectors, axis=-1, keepdims=True) + 1) / 2


@pytest.fixture(scope="module")
def residual_run():
    cfg = _residual()
    params = model.init_params(jax.random.key(0), cfg)
    blend_params = params[prior_head.BLEND_KEY]
    params[prior_head.BLEND_KEY] = {
        "weights": {
            name: jnp.asarray([0.3, 0.7] if len(w) == 2 else [1.0], jnp.float32)
            for name, w in blend_params["weights"].items()
        },
        "scale": {name: jnp.asarray(0.5, jnp.float32) for name in blend_params["scale"]},
    }
    inputs = _inputs(cfg)
    return cfg, params, inputs, model.apply(params, inputs, cfg)


def test_sources_follow_the_config():
    assert prior_head.blend_sources(config.preset("tiny")) == {}  # the paper's head
    full = prior_head.blend_sources(_residual())
    assert full["normal"] == ("hm_normal", "afhr_normal") and full["sss"] == ("hm_sss",)
    assert "sss" not in prior_head.blend_sources(_residual("wo_hm"))  # AFHR has no SSS
    assert prior_head.blend_sources(_residual("wo_guid")) == {}  # no base: the paper head
    assert prior_head.blend_sources(_residual("wo_pguid")) == {}
    assert prior_head.blend_sources(_residual("wo_afhr"))["diffuse"] == ("hm_diffuse",)


def test_at_initialisation_the_output_is_the_blend_of_the_priors(residual_run):
    cfg, params, inputs, out = residual_run
    for name in schema.MAP_NAMES:
        sources = prior_head.blend_sources(cfg)[name]
        weights = np.asarray(params[prior_head.BLEND_KEY]["weights"][name], np.float64)
        base = sum(w * np.asarray(inputs[c], np.float64) for w, c in zip(weights, sources))
        expected = _unit_encoded(base) if name == "normal" else np.clip(base, 0, 1)
        np.testing.assert_allclose(out.maps[name], expected, rtol=0, atol=2e-6, err_msg=name)


def test_the_paper_head_is_unchanged_where_a_map_has_no_prior():
    cfg = _residual("wo_hm")
    params = model.init_params(jax.random.key(0), cfg)
    paper_cfg = dataclasses.replace(cfg, prior_head="paper")
    paper_params = model.init_params(jax.random.key(0), paper_cfg)
    inputs = _inputs(cfg)
    head = params["decoders"]["ssr"]["head"]["w"]
    assert not np.any(head[..., :2]) and np.array_equal(
        head[..., 2], paper_params["decoders"]["ssr"]["head"]["w"][..., 2]
    )
    ours, paper = model.apply(params, inputs, cfg), model.apply(paper_params, inputs, paper_cfg)
    np.testing.assert_allclose(ours.maps["sss"], paper.maps["sss"], rtol=1e-6)


def test_a_correction_moves_the_output_and_the_clip_keeps_the_range(residual_run):
    cfg, params, inputs, out = residual_run
    moved = jax.tree_util.tree_map(lambda x: x, params)
    head = moved["decoders"]["diffuse"]["head"]
    moved["decoders"]["diffuse"]["head"] = {**head, "b": head["b"] + 5.0}
    result = model.apply(moved, inputs, cfg)
    assert np.all(np.asarray(result.maps["diffuse"]) == 1.0)  # pushed past the bound, clipped
    np.testing.assert_array_equal(result.maps["normal"], out.maps["normal"])
    # A small bias moves the map by the bias times the map's correction scale.
    head = params["decoders"]["ssr"]["head"]
    nudged = jax.tree_util.tree_map(lambda x: x, params)
    nudged["decoders"]["ssr"]["head"] = {**head, "b": head["b"].at[0].add(0.01)}
    moved_by = model.apply(nudged, inputs, cfg).maps["roughness"] - out.maps["roughness"]
    inside = (out.maps["roughness"] > 0.01) & (out.maps["roughness"] < 0.99)
    np.testing.assert_allclose(np.asarray(moved_by)[inside], 0.01 * 0.5, rtol=1e-3)


def test_the_clip_passes_only_inward_gradients_beyond_the_bounds():
    x = jnp.asarray([-0.5, 0.0, 0.5, 1.0, 1.5])
    np.testing.assert_array_equal(vec.clip_inward(x), jnp.clip(x, 0, 1))
    # Descent on +sum raises nothing: beyond 1 the gradient (pointing down) passes, below 0 not.
    np.testing.assert_array_equal(jax.grad(lambda v: vec.clip_inward(v).sum())(x), [0, 1, 1, 1, 1])
    np.testing.assert_array_equal(
        jax.grad(lambda v: -vec.clip_inward(v).sum())(x), [-1, -1, -1, -1, 0]
    )
    # A loss that wants a clipped pixel back inside can bring it back.
    loss = lambda v: jnp.sum((vec.clip_inward(v) - 0.5) ** 2)  # noqa: E731
    assert np.all(np.asarray(jax.grad(loss)(jnp.asarray([-0.5, 1.5]))) * [-1, 1] > 0)


def test_residual_map_gradients_match_finite_differences_in_float64():
    with jax.enable_x64():
        rng = np.random.default_rng(1)
        # Inside the range (where the clip is the identity, as finite differences see).
        base = jnp.asarray(rng.uniform(0.3, 0.7, (2, 4, 4, 3)))
        correction = jnp.asarray(rng.uniform(-0.2, 0.2, (2, 4, 4, 3)))
        for name in ("normal", "diffuse"):
            check_grads(
                lambda b, c, name=name: prior_head.residual_map(name, b, c, 0.7),
                (base, correction),
                order=1,
                modes=("rev",),
                eps=1e-6,
            )
        # Bounded maps: the head's gradient is the identity inside and outside the range.
        grad = jax.grad(lambda c: prior_head.residual_map("roughness", base, c).sum())(correction)
        assert np.all(np.isfinite(grad)) and np.all(np.asarray(grad) == 1.0)


def test_the_blend_weights_are_frozen_in_training(residual_run):
    cfg, params, _, _ = residual_run
    trainable, frozen = step.split_params(params)
    assert prior_head.BLEND_KEY in frozen and prior_head.BLEND_KEY not in trainable
    with pytest.raises(InputError, match="prior_blend"):
        model.apply(trainable, _inputs(cfg), cfg)


def test_the_blend_fit_finds_the_brute_force_best_weight():
    rng = np.random.default_rng(0)
    views = []
    for _ in range(3):
        truth = rng.uniform(0.2, 0.8, (16, 16, 1))
        views.append(
            {
                "roughness": truth,
                "mask": np.ones((16, 16, 1)),
                "hm_roughness": truth + rng.normal(0, 0.05, truth.shape),
                "afhr_roughness": truth + rng.normal(0, 0.10, truth.shape),
            }
        )
    sources = {"roughness": ("hm_roughness", "afhr_roughness")}
    (w_hm, w_afhr) = blend.fit_weights(views, sources)["roughness"]
    # Brute force over a fine grid of the same score, in float64.
    grid = np.linspace(0, 1, 201)
    scores = [
        np.mean(
            [
                -10
                * np.log10(
                    np.mean(
                        (
                            np.clip(w * v["hm_roughness"] + (1 - w) * v["afhr_roughness"], 0, 1)
                            - v["roughness"]
                        )
                        ** 2
                    )
                )
                for v in views
            ]
        )
        for w in grid
    ]
    assert abs(w_hm - grid[int(np.argmax(scores))]) <= 0.5 / blend.GRID_STEPS + 1e-9
    assert w_hm + w_afhr == pytest.approx(1.0)
    # Independent errors of variance 1 : 4 -> the best weight is 4/5 on HM.
    assert w_hm == pytest.approx(0.8, abs=0.1)
    # The correction scale is the blend's RMS error: for the best weight of independent errors,
    # sqrt(w^2 0.05^2 + (1 - w)^2 0.1^2).
    scale = blend.correction_scale(views, "roughness", sources["roughness"], (w_hm, w_afhr))
    expected = np.sqrt((w_hm * 0.05) ** 2 + (w_afhr * 0.10) ** 2)
    assert scale == pytest.approx(expected, rel=0.1)


def test_train_config_checks_the_new_flags(tmp_path):
    base = {"data": tmp_path, "out": tmp_path / "run"}
    for changes, flag in (
        ({"schedule": "linear"}, "--schedule"),
        ({"prior_head": "mlp"}, "--prior-head"),
        ({"warmup": -1}, "--warmup"),
        ({"warmup": 10, "steps": 10}, "--warmup"),
    ):
        with pytest.raises(InputError, match=flag):
            TrainConfig(**base, **changes)


def _run_optimizer(config, steps, opt_state=None, params=None):
    tx = step.optimizer(config)
    params = params if params is not None else {"w": jnp.ones(3)}
    opt_state = opt_state if opt_state is not None else tx.init(params)
    for _ in range(steps):
        grads = jax.tree_util.tree_map(lambda p: p * 0.5 + 1.0, params)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
    return params, opt_state


@pytest.mark.parametrize("schedule", ["constant", "cosine"])
def test_a_schedule_continues_exactly_from_a_saved_optimiser_state(schedule, tmp_path):
    from hafmat_jax import weights

    config = step.StepConfig(
        model=None, learning_rate=1e-2, schedule=schedule, warmup=3, total_steps=10
    )
    straight, _ = _run_optimizer(config, 7)
    params, opt_state = _run_optimizer(config, 4)
    weights.save_params(tmp_path / "opt.safetensors", opt_state)
    restored = weights.load_params(tmp_path / "opt.safetensors", like=opt_state)
    resumed, _ = _run_optimizer(config, 3, restored, params)
    np.testing.assert_array_equal(resumed["w"], straight["w"])


def test_the_schedules_follow_their_formulas():
    peak = 1e-3
    config = step.StepConfig(
        model=None, learning_rate=peak, schedule="cosine", warmup=4, total_steps=20
    )
    cosine = step.learning_rate(config)
    assert float(cosine(0)) == 0.0 and float(cosine(2)) == pytest.approx(peak / 2)
    assert float(cosine(4)) == pytest.approx(peak)
    assert float(cosine(20)) == pytest.approx(peak * step.COSINE_FLOOR)
    middle = peak * step.COSINE_FLOOR + (peak - peak * step.COSINE_FLOOR) * 0.5
    assert float(cosine(12)) == pytest.approx(middle)
    assert step.learning_rate(step.StepConfig(model=None, learning_rate=peak)) == peak
    warm = step.learning_rate(step.StepConfig(model=None, learning_rate=peak, warmup=10))
    assert float(warm(5)) == pytest.approx(peak / 2) and float(warm(50)) == pytest.approx(peak)
