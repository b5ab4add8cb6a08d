"""Training-step benchmark (issue 5): step time, images/s and peak memory, with and without remat.

For each case (preset, resolution, batch, remat) the jitted `train.step` train step (AdamW, eq. 9
loss with the 37-light L_relit, VGG term off unless --vgg is given) is compiled from shapes alone
and XLA's memory analysis gives the peak: arguments + temporaries + outputs not aliased to donated
arguments. A case is then timed (median of --repeats steps after one warm-up step) only if that
peak fits in --max-gb; otherwise only compile time and memory are reported. The same script runs
on a GPU (it uses jax.devices()[0]).

Run from the repository root:

    .venv/bin/python -m bench.step                                   # small 256², paper 512²
    .venv/bin/python -m bench.step --cases small:256:1 --repeats 3 --json /tmp/step.json
"""

import argparse
import dataclasses
import os
import pathlib
import sys
import time

_BENCH_DIR = pathlib.Path(__file__).resolve().parent
if sys.path and pathlib.Path(sys.path[0] or ".").resolve() == _BENCH_DIR:
    sys.path[0] = str(_BENCH_DIR.parent)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench import _common  # noqa: E402
from hafmat_jax import config, model  # noqa: E402
from train import losses, step  # noqa: E402

DEFAULT_CASES = ("small:256:1", "paper:512:1")


def batch_shapes(cfg, batch: int, resolution: int) -> dict:
    """ShapeDtypeStructs of a training batch: model inputs and the five ground-truth maps."""
    shapes = dict(model.input_specs(cfg, batch, resolution, resolution))
    for name, channels in model.MAP_CHANNELS.items():
        shapes[name] = jax.ShapeDtypeStruct((batch, resolution, resolution, channels), jnp.float32)
    return shapes


def random_batch(shapes: dict, seed: int = 0) -> dict:
    """A batch of the given shapes with values in [0, 1] (mask binary)."""
    rng = np.random.default_rng(seed)
    batch = {k: rng.uniform(size=s.shape).astype(np.float32) for k, s in shapes.items()}
    batch["mask"] = (batch["mask"] > 0.2).astype(np.float32)
    return batch


def memory(compiled) -> dict:
    """Peak bytes of a compiled executable from XLA's memory analysis (None fields if absent)."""
    analysis = compiled.memory_analysis()
    if analysis is None:
        return {"peak_gb": None}
    arguments = analysis.argument_size_in_bytes
    temporaries = analysis.temp_size_in_bytes
    outputs = analysis.output_size_in_bytes - analysis.alias_size_in_bytes
    return {
        "arguments_gb": arguments / 2**30,
        "temporaries_gb": temporaries / 2**30,
        "peak_gb": (arguments + temporaries + outputs) / 2**30,
    }


def flops(compiled) -> float | None:
    """XLA's FLOP estimate of one step, or None."""
    try:
        cost = compiled.cost_analysis()
    except Exception:  # not every backend offers it
        return None
    if isinstance(cost, list | tuple):
        cost = cost[0] if cost else {}
    return (cost or {}).get("flops")


def bench_case(preset: str, resolution: int, batch: int, remat: bool, args) -> dict:
    """Compile (and, if it fits, time) one training-step case on one device."""
    cfg = dataclasses.replace(config.preset(preset), remat=remat)
    step_cfg = step.StepConfig(model=cfg, loss=losses.LossConfig(num_lights=args.lights))
    mesh = step.make_mesh(jax.devices()[:1])
    train_step = step.make_train_step(step_cfg, mesh)
    key = jax.random.key(0)

    def fresh_state():
        return step.init_state(model.init_params(key, cfg), step_cfg, key)

    state_shapes = jax.eval_shape(fresh_state)
    shapes = batch_shapes(cfg, batch, resolution)
    row = {"preset": preset, "size": resolution, "batch": batch, "remat": remat}
    trainable = sum(x.size for x in jax.tree_util.tree_leaves(state_shapes.params))
    row["trainable_M"] = trainable / 1e6
    start = time.perf_counter()
    compiled = train_step.lower(state_shapes, shapes).compile()
    row["compile_s"] = time.perf_counter() - start
    row.update(memory(compiled))
    gflop = flops(compiled)
    row["gflop"] = None if gflop is None else gflop / 1e9
    if row["peak_gb"] is None or row["peak_gb"] > args.max_gb or args.repeats == 0:
        row["step_ms"] = row["images_per_s"] = None
        return row
    state = step.replicate(fresh_state(), mesh)
    sharded = step.shard_batch(random_batch(shapes), mesh, cfg)
    holder = {"state": state}

    def one_step():
        holder["state"], metrics = compiled(holder["state"], sharded)
        jax.block_until_ready(metrics)

    timing = _common.time_call(one_step, repeats=args.repeats, warmup=1)
    row["step_ms"] = timing["median_ms"]
    row["cpu_ms"] = timing["cpu_median_ms"]
    row["images_per_s"] = batch / (timing["median_ms"] / 1e3)
    return row


def parse_case(text: str) -> tuple[str, int, int]:
    try:
        preset, size, batch = text.split(":")
        return preset, int(size), int(batch)
    except ValueError:
        raise SystemExit(f"error: --cases entries are PRESET:SIZE:BATCH, got {text!r}") from None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=list(DEFAULT_CASES))
    parser.add_argument("--remat", choices=("both", "on", "off"), default="both")
    parser.add_argument("--repeats", type=int, default=3, help="timed steps (0: compile only)")
    parser.add_argument("--lights", type=int, default=37, help="M of L_relit")
    parser.add_argument(
        "--max-gb",
        type=float,
        default=float(os.environ.get("BENCH_STEP_MAX_GB", 24)),
        help="time a case only if its peak memory is below this",
    )
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    remats = {"both": (False, True), "on": (True,), "off": (False,)}[args.remat]
    rows = []
    for text in args.cases:
        preset, size, batch = parse_case(text)
        for remat in remats:
            row = bench_case(preset, size, batch, remat, args)
            rows.append(row)
            print(_common.format_table([row], list(row)), flush=True)
    columns = [
        "preset", "size", "batch", "remat", "trainable_M", "compile_s", "peak_gb",
        "temporaries_gb", "gflop", "step_ms", "images_per_s",
    ]  # fmt: skip
    print()
    print(_common.format_table(rows, columns))
    if args.json:
        _common.write_json(args.json, {"machine": _common.machine(), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
