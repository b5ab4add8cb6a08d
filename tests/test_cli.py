"""The `hafmat` entry point: dispatch and the error convention of DESIGN §9."""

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

    from train.config import TrainConfig, flag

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
