"""The `hafmat` entry point: dispatch and the error convention of docs/conventions.md#public-api."""

import argparse
import itertools
import pathlib
import re
import subprocess
import sys

import pytest

from train import cli


def run_cli(*args):
    """Run the real console entry point in a subprocess; returns (code, stdout, stderr)."""
    proc = subprocess.run(
        [sys.executable, "-c", "import sys; from train.cli import main; sys.exit(main())", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    return proc.returncode, proc.stdout, proc.stderr


def assert_one_error_line(stderr):
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("error: "), stderr
    assert "Traceback" not in stderr


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name, _, _ in cli.COMMANDS:
        assert name in out


def test_no_command_prints_help_and_exits_2(capsys):
    assert cli.main([]) == 2
    assert "usage:" in capsys.readouterr().out


def test_unknown_command_is_one_error_line():
    code, _, err = run_cli("no-such-command")
    assert code == 2
    assert_one_error_line(err)
    assert "no-such-command" in err


def test_missing_arguments_is_one_error_line():
    code, _, err = run_cli("convert-dinov2")
    assert code == 2
    assert_one_error_line(err)
    assert "input" in err


def test_input_error_maps_to_exit_2(monkeypatch, capsys):
    from hafmat_jax.errors import InputError

    def bad(args):
        raise InputError("weights.safetensors: not a safetensors file")

    monkeypatch.setattr(cli, "COMMANDS", [("boom", lambda p: None, bad)])
    assert cli.main(["boom"]) == 2
    assert capsys.readouterr().err.strip() == "error: weights.safetensors: not a safetensors file"


def test_missing_file_from_the_os_maps_to_exit_2(monkeypatch, capsys, tmp_path):
    missing = tmp_path / "nope.exr"

    def opens(args):
        open(missing)

    monkeypatch.setattr(cli, "COMMANDS", [("open", lambda p: None, opens)])
    assert cli.main(["open"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and str(missing) in err


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert "hafmat_jax" in capsys.readouterr().out


def _help(capsys, *argv) -> str:
    with pytest.raises(SystemExit) as exc:
        cli.main([*argv, "--help"])
    assert exc.value.code == 0
    return " ".join(capsys.readouterr().out.split())  # argparse wraps lines


@pytest.mark.parametrize(
    ("command", "expected"),
    [
        ("train", ["--lr LR AdamW learning rate (default: 0.0001)", "(default: small)",
                   "--keep KEEP checkpoints kept (newest) (default: 3)",
                   "--relit-lights RELIT_LIGHTS M of eq. 11: rig lights of L_relit (default: 37)"]),
        ("synth", ["image size (a multiple of 128) (default: 256)", "(default: 0.25)"]),
        ("eval", ["--split SPLIT dataset split (default: test)"]),
        ("ablate", ["training steps per config (default: 1000)"]),
        ("relight", ["environment light samples (default: 1024)"]),
        ("demo", ["training steps (default: 200)"]),
    ],
)  # fmt: skip
def test_help_shows_defaults(command, expected, capsys):
    text = _help(capsys, command)
    for piece in expected:
        assert piece in text, (piece, text)
    assert "(default: None)" not in text and "(default: False)" not in text


def test_train_flags_are_the_train_config_fields(tmp_path):
    import dataclasses

    from train.training.config import TrainConfig, flag

    args = cli.build_parser("train").parse_args(["train", "--data", "d", "--out", "o"])
    assert cli.train_config(args) == TrainConfig(data="d", out="o")
    flags = cli.build_parser("train")._subparsers._group_actions[0].choices["train"]
    options = {s for action in flags._actions for s in action.option_strings}
    for field in dataclasses.fields(TrainConfig):
        assert flag(field.name) in options, field.name
    every = ["--steps", "7", "--no-progress", "--lr", "0.5", "--batch-per-device", "2", "--remat"]
    parsed = cli.build_parser("train").parse_args(["train", "--data", "d", "--out", "o", *every])
    config = cli.train_config(parsed)
    assert (config.steps, config.progress, config.lr, config.batch_per_device, config.remat) == (
        7,
        False,
        0.5,
        2,
        True,
    )


def test_a_zero_count_flag_is_one_error_line_naming_it():
    code, _, err = run_cli("train", "--data", "d", "--out", "o", "--keep", "0")
    assert code == 2
    assert_one_error_line(err)
    assert "--keep: must be a positive integer, got 0" in err


def test_no_module_imports_the_cli():
    import pathlib
    import re

    root = pathlib.Path(__file__).resolve().parents[1]
    pattern = re.compile(
        r"^\s*(from train\.cli import|from train import .*\bcli\b|import train\.cli)"
    )
    importers = [
        path.relative_to(root).as_posix()
        for package in ("bsdf", "hafmat_jax", "train", "bench")
        for path in (root / package).rglob("*.py")
        if any(pattern.match(line) for line in path.read_text().splitlines())
    ]
    assert importers == ["train/__main__.py"]
    assert "importlib" not in (root / "train" / "cli.py").read_text()


def test_python_m_train_is_hafmat_train():
    proc = subprocess.run(
        [sys.executable, "-m", "train", "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "--batch-per-device" in proc.stdout


# --- the README's command list, light-fit messages, eval's record ---------------------------------

_PLACEHOLDERS = re.compile(r"^[A-Z][A-Z0-9_.:]*$|^N$")


def _readme_commands() -> dict[str, str]:
    """README.md's Commands block: {sub-command: its usage text, comments stripped}."""
    root = pathlib.Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    block = readme.split("## Commands", 1)[1].split("```", 2)[1]
    usages: dict[str, str] = {}
    current = None
    for line in block.splitlines():
        text = line.split("#", 1)[0]
        if text.startswith("hafmat "):
            current = text.split()[1]
            # "hafmat eval ... --figures DIR": more flags of a command already listed
            usages[current] = usages.get(current, "") + " " + text
        elif current and text.strip():
            usages[current] += " " + text
    return usages


def _options(command: str) -> dict[str, object]:
    """{flag: default} of a sub-command's parser (no --help)."""
    parser = cli.build_parser(command)
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return {
        option: action.default
        for action in sub.choices[command]._actions
        for option in action.option_strings
        if option not in ("-h", "--help")
    }


def test_readme_command_list_matches_every_parser():
    usages = _readme_commands()
    assert set(usages) == {name for name, _, _ in cli.COMMANDS}
    for command, usage in usages.items():
        options = _options(command)
        tokens = re.findall(r"--[a-z0-9-]+|[^\s\[\]()|]+(?:\|[^\s\[\]()]+)*", usage)
        listed = {token for token in tokens if token.startswith("--")}
        assert listed == set(options), (command, listed ^ set(options))
        # A value shown after a flag is its default, unless it is a placeholder or has none.
        for flag, value in itertools.pairwise(tokens):
            default = options.get(flag)
            if not flag.startswith("--") or value.startswith("--") or _PLACEHOLDERS.match(value):
                continue
            if default is None or default is False:
                continue
            shown = value.split("|")[0]
            if isinstance(default, (int, float)):
                assert float(shown) == float(default), (command, flag, value, default)
            else:
                assert shown == str(default), (command, flag, value, default)


@pytest.mark.parametrize("command", ["predict", "eval"])
def test_light_steps_flag_shows_the_solver_default(command, capsys):
    from hafmat_jax.lighting import DEFAULT_MAX_STEPS

    text = _help(capsys, command)
    assert "--light-steps N" in text and f"(default: {DEFAULT_MAX_STEPS})" in text


@pytest.fixture(scope="module")
def sphere_fit():
    """Maps and photo of a small lit sphere: what a light fit needs."""
    import jax.numpy as jnp
    import numpy as np

    import bsdf

    size = 16
    positions = np.asarray(bsdf.pixel_positions(size, size), np.float64)
    x, y = positions[..., 0] * 1.1, positions[..., 1] * 1.1
    inside = (x * x + y * y < 1.0)[..., None]
    normal = np.stack([x, y, np.sqrt(np.clip(1.0 - x * x - y * y, 0.0, 1.0))], -1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    ones = np.ones((size, size, 1))
    materials = bsdf.Materials(
        normal=normal,
        diffuse=0.5 * np.ones((size, size, 3)),
        roughness=0.5 * ones,
        specular=0.04 * ones,
        sss=0.2 * ones,
    )
    materials = bsdf.Materials(*(jnp.asarray(a, jnp.float32) for a in materials))
    mask = jnp.asarray(inside, jnp.float32)
    linear = 0.1 * bsdf.render(materials, bsdf.hemisphere_rig(8))
    photo = jnp.clip(bsdf.linear_to_srgb(linear), 0.0, 1.0)
    return materials, photo * mask, mask


@pytest.mark.slow
def test_a_light_fit_out_of_steps_says_so_in_the_users_terms(sphere_fit):
    from hafmat_jax import lighting

    materials, photo, mask = sphere_fit
    stopped = lighting.estimate(materials, photo, mask, num_samples=16, max_steps=1)
    assert not bool(stopped.success) and lighting.ran_out_of_steps(stopped)
    assert stopped.message == "light fit did not converge in 1 step"
    assert lighting.light_to_json(stopped)["message"] == stopped.message
    warning = cli._light_fit_warning(stopped, 1)
    assert warning == "light fit did not converge in 1 step; try --light-steps 4"
    assert "max_steps" not in warning and "nonlinear" not in warning
    done = lighting.estimate(materials, photo, mask, num_samples=16, max_steps=64)
    assert bool(done.success) and done.message == "" and not lighting.ran_out_of_steps(done)


@pytest.mark.slow
def test_predict_passes_light_steps_to_the_solver(sphere_fit, tmp_path, monkeypatch, capsys):
    import numpy as np

    from hafmat_jax import config, io, lighting, predict, schema
    from train.training import checkpoint

    materials, sphere_photo, mask = sphere_fit
    maps = {k: np.asarray(v) for k, v in schema.encoded_from_materials(materials).items()}
    photo = tmp_path / "photo.png"
    io.write_png(photo, np.concatenate([np.asarray(sphere_photo), np.asarray(mask)], -1))
    model_config = config.preset("tiny")  # predict reads the model's resolution from it
    monkeypatch.setattr(checkpoint, "load_model", lambda path: ({}, model_config, {}))
    monkeypatch.setattr(predict, "dino_is_random", lambda cfg, meta: False)
    monkeypatch.setattr(predict, "load_guidance", lambda *args: {})
    monkeypatch.setattr(predict, "predict_photo", lambda *args: maps)
    steps_asked = []
    real_estimate = lighting.estimate

    def estimate(*args, **kwargs):
        # The fit of the sphere at full size, which 1 step does not converge (the test above).
        steps_asked.append(kwargs["max_steps"])
        return real_estimate(*sphere_fit, num_samples=16, max_steps=kwargs["max_steps"])

    monkeypatch.setattr(lighting, "estimate", estimate)
    argv = ["predict", str(photo), "--checkpoint", "RUN", "--out", str(tmp_path / "out"),
            "--guidance", "none", "--no-viewer",
            "--estimate-light", "--light-steps", "1"]  # fmt: skip
    assert cli.main(argv) == 0
    assert steps_asked == [1]
    err = capsys.readouterr().err
    assert "warning: light fit did not converge in 1 step; try --light-steps 4" in err
    assert cli.main([*argv[:-1], "0"]) == 2
    assert "--light-steps: must be an integer >= 1, got 0" in capsys.readouterr().err


@pytest.mark.slow
def test_eval_names_checkpoint_step_split_and_samples(synth_dataset, tmp_path, monkeypatch, capsys):
    import json

    import jax
    import numpy as np

    from hafmat_jax import config, model
    from train import data
    from train.experiments import evaluate, table1
    from train.training import checkpoint

    cfg = config.ablation(config.preset("tiny"), "wo_pguid")
    meta = {
        "format": checkpoint.CHECKPOINT_FORMAT,
        "step": 7,
        "preset": "tiny",
        "ablation": "wo_pguid",
        "config": config.to_dict(cfg),
    }
    params = model.init_params(jax.random.key(0), cfg)
    saved = checkpoint.save_checkpoint(tmp_path / "run", params, {"n": np.zeros(())}, meta)
    row = {column: 20.0 for column in evaluate.COLUMNS}
    monkeypatch.setattr(table1, "evaluate_model", lambda *args, **kwargs: row)
    out = tmp_path / "t1.json"
    argv = ["eval", "--data", str(synth_dataset), "--checkpoint", str(tmp_path / "run"),
            "--json", str(out), "--no-progress"]  # fmt: skip
    assert cli.main(argv) == 0
    samples = len(data.Dataset(synth_dataset, "test", validate=False))
    title = capsys.readouterr().out.splitlines()[0]
    assert title == (
        f"Table 1: {synth_dataset}, split test, {samples} samples; checkpoint {saved} (step 7)"
    )
    record = json.loads(out.read_text())
    assert record["meta"] == {
        "data": str(synth_dataset),
        "split": "test",
        "samples": samples,
        "checkpoint": str(saved),
        "step": 7,
        "refine_steps": 0,
        "light_steps": None,
    }
    assert record["columns"] == list(evaluate.COLUMNS) and list(record["rows"]) == [
        "HAFMat tiny (wo_pguid)"
    ]


def test_help_shows_zero_defaults(capsys):
    with pytest.raises(SystemExit):
        cli.main(["relight", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: 0)" in text  # --turntable; 0 is a default worth showing, unlike None/False
