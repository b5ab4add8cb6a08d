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
