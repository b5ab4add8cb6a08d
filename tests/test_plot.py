"""`train.experiments.plot`: training curves from metrics.jsonl."""

import json

import numpy as np
import pytest

from hafmat_jax import io
from hafmat_jax.errors import InputError
from train.experiments import plot


def _write_run(folder, lines):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / plot.METRICS_FILE).write_text("\n".join(lines) + "\n")
    return folder


def test_plot_draws_losses_and_psnr(tmp_path):
    records = [
        json.dumps({"step": s, "loss": 2.0 / s, "material": 1.5 / s, "relit": 0.5 / s})
        for s in range(1, 21)
    ]
    records.append(json.dumps({"step": 20, "psnr_normal": 18.0, "psnr_material": 17.0}))
    records.append('{"step": 21, "loss"')  # a line cut off by a kill
    run = _write_run(tmp_path / "run", records)
    out = plot.plot_run(run)
    assert out == run / "curves.png"
    image = io.read_image(out)
    assert image.shape[0] > 200 and image.shape[1] > 400
    assert np.std(image) > 0.05  # something was drawn, not a blank canvas
    read, skipped = plot.read_metrics(run / plot.METRICS_FILE)
    assert len(read) == 21 and skipped == 1


@pytest.mark.parametrize(
    ("lines", "message"),
    [(None, "no such metrics file"), (["not json", "[1, 2]"], "no logged steps")],
)
def test_plot_refuses_runs_without_records(tmp_path, lines, message):
    run = tmp_path / "run"
    if lines is None:
        run.mkdir()
    else:
        _write_run(run, lines)
    with pytest.raises(InputError, match=message):
        plot.plot_run(run)


def test_plot_refuses_a_non_png_output(tmp_path):
    run = _write_run(tmp_path / "run", [json.dumps({"step": 1, "loss": 1.0})])
    with pytest.raises(InputError, match="--out"):
        plot.plot_run(run, tmp_path / "curves.jpg")


def test_plot_command_writes_the_png(tmp_path, capsys):
    from train import cli

    records = [json.dumps({"step": s, "loss": 1.0 / s, "material": 0.8 / s}) for s in range(1, 6)]
    run = _write_run(tmp_path / "run", records)
    out = tmp_path / "curves.png"
    assert cli.main(["plot", str(run), "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    assert np.std(io.read_image(out)) > 0.05
    assert cli.main(["plot", str(tmp_path / "missing")]) == 2
    assert "no such metrics file" in capsys.readouterr().err
