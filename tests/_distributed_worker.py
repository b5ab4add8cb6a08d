"""The tiny training set-up shared by the step tests, and one process of a jax.distributed run.

As a script (launched twice by tests/test_step.py):

    python tests/_distributed_worker.py --process-id I --num-processes 2 --port P \
        --params INIT.safetensors --out RESULT.safetensors

each process asks for 2 CPU devices, joins the loopback coordinator 127.0.0.1:P, feeds its half of
the global batch of `BATCH` samples (a quarter on each of its devices, which it checks), takes
`STEPS` steps on the 4-device mesh, and process 0 writes the resulting params.

Both processes run one SPMD program, but their compilation-cache keys differ (JAX hashes each
process's view of the CPU topology), so each would compile it, two ~30-80 s compiles at once on a
2-core test machine. Process 0 compiles the step and writes the executable next to `--out`; the
other process loads it from there (`jax.experimental.serialize_executable`, which is what
`jax_share_binary_between_hosts` does through the coordinator for equal keys).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

import numpy as np

RESOLUTION = 128
BATCH = 4
STEPS = 3
SEED = 0


def tiny_config():
    """The tiny preset with 4 GroupNorm groups.

    With the preset's 32 groups every tiny block has one channel per group, so GroupNorm cancels
    each conv bias and those biases get no gradient; AdamW then turns rounding noise into full
    steps, which would make the parallel-vs-single comparison meaningless for them.
    """
    import dataclasses

    from hafmat_jax import config

    return dataclasses.replace(config.preset("tiny"), gn_groups=4)


def step_config(model_config):
    """The StepConfig of the step tests: 4 rig lights (not 37) keep CPU steps cheap."""
    from train.training import losses, step

    return step.StepConfig(
        model=model_config, loss=losses.LossConfig(num_lights=4), learning_rate=3e-3
    )


def make_batch(
    size: int = BATCH,
    resolution: int = RESOLUTION,
    seed: int = SEED,
    dtype=np.float64,
    width: int | None = None,
) -> dict:
    """A batch of smooth, structured samples (every model input and ground-truth map).

    Args:
        size: samples.
        resolution: H (and W unless `width`).
        seed: the samples' random parameters.
        dtype: the arrays' dtype (float64 for the comparisons: AdamW divides by sqrt(v) + 1e-8,
            which blows float32 rounding noise in near-zero gradients up to visible differences).
        width: W, if not H.

    Returns:
        {name: [size, H, W, C]} for image, mask, the five maps and every guidance component.
    """
    from hafmat_jax import guidance

    rng = np.random.default_rng(seed)
    height, width = resolution, width or resolution
    yy, xx = np.mgrid[0:height, 0:width] / np.array([height, width])[:, None, None]
    samples = []
    for _ in range(size):
        centre = rng.uniform(0.35, 0.65, 2)
        radius = rng.uniform(0.25, 0.4)
        mask = ((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 < radius**2)[..., None]
        tilt = rng.uniform(-0.6, 0.6, 2)
        normal = np.stack([tilt[0] * (xx - 0.5), tilt[1] * (yy - 0.5), np.ones_like(xx)], -1)
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        colour = rng.uniform(0.2, 0.9, 3)
        sample = {
            "mask": mask,
            "normal": (normal + 1) / 2,
            "diffuse": colour * (0.8 + 0.2 * yy[..., None]),
            "roughness": (rng.uniform(0.2, 0.6) + 0.3 * xx)[..., None],
            "specular": np.full((height, width, 1), rng.uniform(0.1, 0.4)),
            "sss": (rng.uniform(0.3, 0.7) - 0.2 * yy)[..., None],
        }
        sample["image"] = sample["diffuse"] * (0.5 + 0.5 * normal[..., 2:]) * mask
        for name, channels in guidance.COMPONENTS.items():
            if name != "image":
                noise = rng.uniform(0.0, 0.2, (1, 1, channels))
                sample[name] = np.clip(0.4 + noise + 0.2 * xx[..., None], 0.0, 1.0)
        samples.append(sample)
    return {k: np.stack([s[k] for s in samples]).astype(dtype) for k in samples[0]}


def float64_params(params: dict) -> dict:
    """Every leaf as a float64 numpy array."""
    import jax

    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), params)


EXECUTABLE_WAIT_S = 400


def shared_executable(lowered, path: pathlib.Path, mesh):
    """The compiled program of `lowered`: compiled by process 0 and written to `path`, loaded
    from there by every other process (which waits up to `EXECUTABLE_WAIT_S` for it, or until
    process 0 leaves a `.failed` note with its error)."""
    import jax
    from jax.experimental import serialize_executable

    failed = path.with_name(path.name + ".failed")  # process 0's error, so the others stop waiting
    if jax.process_index() == 0:
        try:
            compiled = lowered.compile()
            payload, _, _ = serialize_executable.serialize(compiled)
        except Exception as error:
            failed.write_text(f"{type(error).__name__}: {error}")
            raise
        partial = path.with_name(path.name + ".partial")
        partial.write_bytes(payload)
        os.replace(partial, path)  # the reader never sees half a file
        return compiled
    deadline = time.monotonic() + EXECUTABLE_WAIT_S
    while not path.exists():
        if failed.exists():
            raise RuntimeError(f"{path}: process 0 failed to compile: {failed.read_text()}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path}: process 0 wrote no executable in {EXECUTABLE_WAIT_S} s")
        time.sleep(0.2)
    return serialize_executable.deserialize_and_load(
        path.read_bytes(),
        lowered.in_tree,
        lowered.out_tree,
        execution_devices=list(mesh.devices.flat),
    )


def run_steps(
    params: dict, batch: dict, mesh, executable: pathlib.Path, steps: int = STEPS
) -> dict:
    """`steps` train steps from `params` on the mesh; returns the trainable params on the host.

    Args:
        params: model params (host arrays).
        batch: this process's share of the global batch.
        mesh: the ('data',) mesh.
        executable: where process 0 leaves the compiled step for the others (`shared_executable`).
        steps: how many steps.

    Returns:
        {name: np.ndarray} of the trainable params (flattened by hafmat_jax.weights).
    """
    import jax

    from hafmat_jax import weights
    from train.training import step

    cfg = step_config(tiny_config())
    state = step.replicate(step.init_state(params, cfg, jax.random.key(SEED)), mesh)
    train_step = step.make_train_step(cfg, mesh)
    sharded = step.shard_batch(batch, mesh, cfg.model)
    train_step = shared_executable(train_step.lower(state, sharded), executable, mesh)
    rows = [shard.data.shape[0] for shard in sharded["image"].addressable_shards]
    per_device = len(batch["image"]) // jax.local_device_count()
    assert rows == [per_device] * jax.local_device_count(), rows  # each device its own share
    for _ in range(steps):
        state, _ = train_step(state, sharded)
    host = jax.tree_util.tree_map(lambda x: np.asarray(x.addressable_data(0)), state.params)
    return weights.flatten_params(host)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--process-id", type=int, required=True)
    parser.add_argument("--num-processes", type=int, required=True)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--params", required=True)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)

    import jax

    jax.config.update("jax_platforms", "cpu")
    jax.config.update("jax_num_cpu_devices", 2)
    jax.config.update("jax_enable_x64", True)
    jax.distributed.initialize(
        coordinator_address=f"127.0.0.1:{args.port}",
        num_processes=args.num_processes,
        process_id=args.process_id,
        initialization_timeout=120,
    )
    from hafmat_jax import model, weights
    from train.training import step

    assert jax.device_count() == 2 * args.num_processes, jax.devices()
    cfg = tiny_config()
    shapes = jax.eval_shape(lambda key: model.init_params(key, cfg), jax.random.key(0))
    template = jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct(s.shape, np.float64), shapes)
    params = weights.load_params(args.params, like=template)
    mesh = step.make_mesh()
    share = BATCH // args.num_processes
    full = make_batch()
    local = {k: v[args.process_id * share : (args.process_id + 1) * share] for k, v in full.items()}
    result = run_steps(params, local, mesh, pathlib.Path(args.out).with_suffix(".executable"))
    if args.process_id == 0:
        weights.save_params(args.out, weights.unflatten_params(result))
    jax.distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
