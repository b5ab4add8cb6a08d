"""Writes docs/model.md: parameter counts per preset and part, FLOPs and memory of the paper preset.

Everything is measured, nothing is estimated: parameter counts from the param trees (through
`jax.eval_shape`, so nothing is allocated), FLOPs from XLA's `cost_analysis()` of the compiled
forward pass and memory from its `memory_analysis()`. Compiling the paper preset at 512² takes
minutes on a small CPU machine; run this once, in the background:

    .venv/bin/python -m tools.model_report [--out docs/model.md] [--skip-compile] [--grad]

`--grad` also compiles a training-style value-and-grad of the paper preset with and without remat
(slower still).
"""

import argparse
import dataclasses
import datetime
import functools
import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench._common import cpu_model
from hafmat_jax import config, model

ROOT = pathlib.Path(__file__).resolve().parents[1]


NOTES = [
    "## Notes on the architecture as built",
    "",
    "- Deep fusion is eq. 8 as printed: `x <- MHA(q=x, k=v=g8)` with no residual, so the decoder's "
    "own bottleneck features (encoder block 8 and the DinoV2 features merged into it) reach the "
    "output only through the attention weights. At 128² (the tiny preset) the bottleneck is a "
    "single token, the softmax over one key is identically 1, and those features have no effect "
    "at all (zero gradient); at 512² there are 4x4 = 16 tokens. The key bias of the MHA never "
    "gets a gradient (softmax is shift-invariant per query). `ModelConfig.deep_residual=True` "
    '(the variant `config.ablation(cfg, "eq8_residual")`, study row "eq. 8 + residual") reads eq. '
    "8 with a residual instead, `x <- x + MHA(q=x, k=v=g8)`, so that this reading is measured "
    "rather than argued; the default stays the printed form.",
    "- DinoV2 patch tokens are resized to the bottleneck grid by area averaging (`nn.resize_area`, "
    'torch\'s `F.interpolate(mode="area")` = adaptive average pooling), not bilinearly: the paper '
    "only says the features are resized, and at 512² a 2-tap bilinear filter would shrink the "
    "37x37 tokens to 4x4 from 8x8 = 64 of the 1369 tokens, ignoring the rest (tested: every token "
    "gets a gradient).",
    "- `nn.conv2d` computes its weight gradient (kernels up to 3x3) with matmuls "
    "(`nn.conv2d_weight_grad`, a `custom_vjp`, over bands of about 1 MB of image rows in a loop; "
    "the forward and the input gradient stay XLA's convolution), except on small wide images (at "
    "most 16² outputs and k·k·in >= 4096: the paper's deep blocks), which are one im2col matmul "
    "forward and backward (`nn.conv2d_im2col`); the decoders' bilinear 2x upsampling uses slices "
    "instead of a gather: XLA:CPU runs the transposed convolution, the convolutions of small wide "
    "images and the scatter-add that autodiff would emit several times slower (bench/README.md, "
    "`## step`). Values are unchanged but for the im2col convolutions' float rounding; gradients "
    "agree with autodiff to float rounding (tests/test_nn.py, tests/test_model.py).",
    "- GroupNorm uses min(32, C) groups. Where a group holds one channel (every block of the tiny "
    "preset, the 8- and 16-wide blocks of small) the conv bias before it is cancelled by the "
    "normalisation and receives no gradient; the biases are kept for torch parity.",
    "- `remat` wraps each (conv, GN, ReLU) block and each MAFFM in `jax.checkpoint`. On the CPU "
    "backend it barely lowers XLA's temp allocation (table above). A variant that checkpointed "
    "each whole decoder step (upsample + concat + block) measured worse (5.55 GiB temp, 2,694 "
    "GFLOPs) and was not kept. Whether remat pays on GPU needs measuring there.",
    "",
]


def _count(tree) -> int:
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(tree))


def _param_shapes(cfg):
    return jax.eval_shape(functools.partial(model.init_params, cfg=cfg), jax.random.key(0))


def part_counts(cfg) -> dict[str, int]:
    """Parameter counts by part of the network, from the param tree of `cfg`."""
    params = _param_shapes(cfg)
    parts = {
        "feature encoder": _count(params["feature_encoder"]),
        "guidance encoder": _count(params.get("guidance_encoder", {})),
    }
    fusion_total = 0
    for name, decoder in params["decoders"].items():
        fusion_modules = {k: v for k, v in decoder.items() if k.endswith("_fusion")}
        fusion_count = _count(fusion_modules)
        fusion_total += fusion_count
        parts[f"{name} decoder (without fusion)"] = _count(decoder) - fusion_count
    parts["fusion modules (3 x (MHA + 2 MAFFM))"] = fusion_total
    parts["DinoV2 projection + bottleneck merge"] = _count(params.get("bottleneck", {}))
    parts["DinoV2 (frozen)"] = _count(params.get("dino", {}))
    parts["total"] = _count(params)
    parts["trainable (total - DinoV2)"] = parts["total"] - parts["DinoV2 (frozen)"]
    return parts


def _compiled_forward(cfg, size):
    params = _param_shapes(cfg)
    inputs = model.input_specs(cfg, 1, size, size)
    start = time.perf_counter()
    lowered = model.apply.lower(params, inputs, cfg)
    compiled = lowered.compile()
    return compiled, time.perf_counter() - start


def _compiled_grad(cfg, size):
    params = _param_shapes(cfg)
    inputs = model.input_specs(cfg, 1, size, size)

    def loss(params, inputs):
        maps = model.apply(params, inputs, cfg).maps
        return sum(jnp.mean(value) for value in maps.values())

    start = time.perf_counter()
    compiled = jax.jit(jax.value_and_grad(loss)).lower(params, inputs).compile()
    return compiled, time.perf_counter() - start


def _costs(compiled) -> dict:
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):  # older jax returned one dict per program
        cost = cost[0]
    memory = compiled.memory_analysis()
    return {
        "flops": float(cost.get("flops", float("nan"))),
        "bytes accessed": float(cost.get("bytes accessed", float("nan"))),
        "argument": memory.argument_size_in_bytes,
        "output": memory.output_size_in_bytes,
        "temp": memory.temp_size_in_bytes,
        "alias": memory.alias_size_in_bytes,
    }


def _gib(size: float) -> str:
    return f"{size / 2**30:.2f} GiB"


MARKERS = ("<!-- model_report:begin -->", "<!-- model_report:end -->")


def write_generated(path: pathlib.Path, lines: list[str]) -> None:
    """Write the generated lines (title first) into `path`, between `MARKERS`: the hand-written
    sections after the end marker (the network, the heads) are kept as they are."""
    title, body = lines[0], "\n".join(lines[1:]).strip("\n")
    kept = ""
    if path.is_file() and MARKERS[1] in path.read_text():
        kept = path.read_text().split(MARKERS[1], 1)[1]
    path.write_text(f"{title}\n\n{MARKERS[0]}\n{body}\n{MARKERS[1]}{kept or chr(10)}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "model.md"))
    parser.add_argument("--skip-compile", action="store_true")
    parser.add_argument("--grad", action="store_true")
    args = parser.parse_args()

    lines = [
        "# Model sizes, FLOPs and memory",
        "",
        "Generated by `tools/model_report.py` (do not edit by hand); measured on "
        f"{datetime.date.today().isoformat()} on this project's CPU build machine "
        f"({cpu_model()}, {os.cpu_count()} logical CPUs), jax {jax.__version__}, "
        f"backend {jax.default_backend()}.",
        "",
        "## Parameters",
        "",
        "Counted from the param trees of `hafmat_jax.model.init_params` "
        "(through `jax.eval_shape`).",
        "",
    ]
    presets = {name: config.preset(name) for name in config.PRESETS}
    presets["small (with DinoV2)"] = config.preset("small", with_dino=True)
    counts = {name: part_counts(cfg) for name, cfg in presets.items()}
    header = "| part | " + " | ".join(counts) + " |"
    lines += [header, "|" + "---|" * (len(counts) + 1)]
    for part in next(iter(counts.values())):
        row = " | ".join(f"{counts[name][part]:,}" for name in counts)
        lines.append(f"| {part} | {row} |")
    lines += [
        "",
        "Preset shapes: "
        + "; ".join(
            f"{name}: widths {cfg.widths}, {cfg.resolution}², DinoV2 "
            + (
                f"{cfg.dino.depth}x{cfg.dino.dim} at {cfg.dino_resolution}²"
                if cfg.use_dino
                else "off"
            )
            for name, cfg in presets.items()
        )
        + ".",
        "",
        "Ablations change the counts through the parts they drop (w/o Guid: no guidance encoder "
        "and no fusion modules; w/o MAFFM: no fusion modules, a wider bottleneck merge; w/o "
        "DinoV2: no DinoV2 and no projection).",
        "",
    ]
    ablation_rows = []
    for ablation in config.ABLATIONS:
        cfg = config.ablation(presets["paper"], ablation)
        part = part_counts(cfg)
        ablation_rows.append(
            f"| {ablation} | {part['total']:,} | {part['trainable (total - DinoV2)']:,} |"
        )
    lines += ["| paper ablation | total | trainable |", "|---|---|---|", *ablation_rows, ""]

    if not args.skip_compile:
        cfg = presets["paper"]
        lines += [
            "## Paper preset, one forward pass at 512² (batch 1, float32)",
            "",
            "From `model.apply.lower(...).compile()` on the CPU backend: FLOPs from "
            "`cost_analysis()`, memory from `memory_analysis()` (peak = argument + output + temp, "
            "XLA's buffer assignment, not a runtime trace). Other backends fuse differently.",
            "",
            "| variant | compile time | GFLOPs | bytes accessed | argument | output | temp "
            "| peak |",
            "|---|---|---|---|---|---|---|---|",
        ]
        variants = [("forward", cfg, _compiled_forward)]
        if args.grad:
            variants += [
                ("value_and_grad, no remat", cfg, _compiled_grad),
                ("value_and_grad, remat", dataclasses.replace(cfg, remat=True), _compiled_grad),
            ]
        for label, variant_cfg, compile_fn in variants:
            print(f"compiling {label} ...", flush=True)
            compiled, seconds = compile_fn(variant_cfg, 512)
            c = _costs(compiled)
            peak = c["argument"] + c["output"] + c["temp"]
            lines.append(
                f"| {label} | {seconds:.0f} s | {c['flops'] / 1e9:,.1f} | "
                f"{_gib(c['bytes accessed'])} | {_gib(c['argument'])} | {_gib(c['output'])} | "
                f"{_gib(c['temp'])} | {_gib(peak)} |"
            )
            print(lines[-1], flush=True)
        lines += [
            "",
            "The forward pass has nothing to recompute, so remat only changes the value_and_grad "
            "rows (when measured with `--grad`). Those differentiate `sum of map means` with "
            "respect to every param, the frozen DinoV2 included (its gradient is zero but is still "
            "an output), so their output column holds a full param-sized gradient; training "
            "differentiates only the trainable params.",
            "",
        ]
    lines += NOTES
    write_generated(pathlib.Path(args.out), lines)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
