"""Where a training step's time goes (issue 12): model forward, backward, L_relit, optimiser.

Times, each as its own jitted program on the same batch and initial params (median of --repeats
calls after a warm-up):

- `forward`: `model.apply` (the five maps from the inputs);
- `forward+backward`: the gradient of the material term of eq. 9 (masked L1 of the five maps)
  with respect to the trainable params, i.e. the model's forward and backward passes (backward =
  this minus `forward`);
- `L_relit`: the value and gradient of the eq. 11 L1 term (M lights) with respect to fixed
  predicted materials: the shading of prediction and ground truth and its backward;
- `optimiser`: the AdamW update applied to a gradient-shaped tree;
- `step`: the whole jitted training step (`train.training.step.make_train_step`), which fuses
  across these.

It only uses APIs that existed before issue 12, so the same module profiles an older checkout:
run it from that checkout's root with this tree on PYTHONPATH. The working directory comes first
on sys.path, so the checkout's packages are imported, not this tree's; this tree's `bench` (a
package) wins over a checkout's `bench/` that has no `__init__.py` (one before issue 27):

    .venv/bin/python -m bench.profile_step --size 256 --lights 37 --json after.json
    cd /tmp/c48f042 && PYTHONPATH=$REPO $REPO/.venv/bin/python -m bench.profile_step \\
        --json before.json
"""

import argparse
import json
import pathlib
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import bsdf
from hafmat_jax import config as config_lib
from hafmat_jax import model
from train.training import losses, step


def _maps_to_materials():
    """The stored maps -> bsdf.Materials decoding of this checkout."""
    if hasattr(bsdf, "materials_from_maps"):
        return bsdf.materials_from_maps
    return losses.materials  # before issue 11


def _time(fn, *args, repeats: int) -> dict:
    compile_start = time.perf_counter()
    jax.block_until_ready(fn(*args))  # compile + warm-up
    compile_s = time.perf_counter() - compile_start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - start) * 1e3)
    return {"ms": float(np.median(times)), "first_call_s": compile_s}


def profile(preset: str, size: int, batch: int, lights: int, repeats: int, seed: int) -> dict:
    cfg = config_lib.preset(preset)
    key = jax.random.key(seed)
    params = model.init_params(key, cfg)
    rng = np.random.default_rng(seed)
    inputs = {
        name: rng.uniform(size=spec.shape).astype(np.float32)
        for name, spec in model.input_specs(cfg, batch, size, size).items()
    }
    inputs["mask"] = (inputs["mask"] > 0.2).astype(np.float32)
    out = model.apply(params, inputs, cfg)
    target = {k: rng.uniform(size=np.shape(v)).astype(np.float32) for k, v in out.maps.items()}
    decode = _maps_to_materials()
    mask = jnp.asarray(inputs["mask"])
    step_cfg = step.StepConfig(model=cfg, loss=losses.LossConfig(num_lights=lights, vgg_lights=0))
    trainable, frozen = step.split_params(params)
    rig = bsdf.hemisphere_rig(lights, step_cfg.loss.light_radius)
    predicted_m = decode({k: jnp.asarray(v) for k, v in out.maps.items()})
    target_m = decode({k: jnp.asarray(v) for k, v in target.items()})

    forward = jax.jit(lambda p, x: model.apply(p, x, cfg).maps)

    def material_loss(t, x, y):
        maps = model.apply(step.model_params(t, frozen), x, cfg).maps
        return sum(losses.masked_l1(maps[k], y[k], x["mask"]) for k in maps)

    forward_backward = jax.jit(jax.grad(material_loss))
    relit = jax.jit(jax.value_and_grad(lambda m: losses.relit_l1(m, target_m, mask, rig)))
    optimizer = step.optimizer(step_cfg)
    opt_state = optimizer.init(trainable)

    @jax.jit
    def update(grads, state, p):
        updates, state = optimizer.update(grads, state, p)
        return optax.apply_updates(p, updates), state

    mesh = step.make_mesh(jax.devices()[:1])
    train_step = step.make_train_step(step_cfg, mesh)
    state = step.replicate(step.init_state(params, step_cfg, key), mesh)
    sharded = step.shard_batch({**inputs, **target}, mesh, cfg)
    holder = {"state": state}

    def whole_step():
        holder["state"], metrics = train_step(holder["state"], sharded)
        return metrics

    rows = {
        "forward": _time(forward, params, inputs, repeats=repeats),
        "forward+backward": _time(forward_backward, trainable, inputs, target, repeats=repeats),
        "L_relit": _time(relit, predicted_m, repeats=repeats),
        "optimiser": _time(update, trainable, opt_state, trainable, repeats=repeats),
        "step": _time(whole_step, repeats=repeats),
    }
    rows["backward"] = {"ms": rows["forward+backward"]["ms"] - rows["forward"]["ms"]}
    return {
        "preset": preset,
        "size": size,
        "batch": batch,
        "lights": lights,
        "repeats": repeats,
        "checkout": str(pathlib.Path.cwd()),
        "machine": platform.processor() or platform.machine(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "jax": jax.__version__,
        "parts_ms": {name: round(row["ms"], 1) for name, row in rows.items()},
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--lights", type=int, default=37)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="also write the result here")
    args = parser.parse_args(argv)
    for flag in ("size", "batch", "lights", "repeats"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag} must be >= 1, got {getattr(args, flag)}")
    if args.preset not in config_lib.PRESETS:
        parser.error(f"--preset: one of {', '.join(config_lib.PRESETS)}, got {args.preset!r}")
    result = profile(args.preset, args.size, args.batch, args.lights, args.repeats, args.seed)
    for name, ms in result["parts_ms"].items():
        print(f"{name:>18}  {ms:9.1f} ms")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
