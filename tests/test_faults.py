"""Faults a long run meets (issue 15): kills, preemption, damaged checkpoints, full disks, bad data.

Training tests share one uninterrupted 4-step run (tiny preset, 128², batch 1, 4 rig lights, a
checkpoint after every step) and compare against it; they resume from copies of its checkpoints
so each trains only a step or two. The kill -9 and SIGTERM tests run the `hafmat train` they
interrupt as a subprocess and resume it in this process; the subprocess sees this process's 4
simulated devices and compile cache (tests/conftest.py), so it runs the very executable `straight`
ran and the kill -9 test can ask for bit-identical checkpoints. The bad-input sweep goes through
`train.cli.main` in-process.

The sweep (`BAD_INPUTS`), one row per case: every one exits 2 with exactly one `error:` line that
names the file or flag, no traceback, and nothing written outside `--out`:

    case                       command    what is wrong                        error names
    synth-resolution-100       synth      --resolution 100 (no preset uses it) --resolution
    synth-subjects-0           synth      --subjects 0                         --subjects
    synth-views-negative       synth      --views -1                           --views
    synth-preview-count-0      synth      --preview-count 0                    --preview-count
    demo-steps-0               demo       --steps 0                            --steps
    train-steps-0              train      --steps 0                            --steps
    train-epochs-negative      train      --epochs -1                          --epochs
    train-keep-0               train      --keep 0                             --keep
    train-checkpoint-every-0   train      --checkpoint-every 0                 --checkpoint-every
    train-batch-0              train      --batch-per-device 0                 --batch-per-device
    train-relit-lights-0       train      --relit-lights 0                     --relit-lights
    eval-batch-0               eval       --batch 0                            --batch
    eval-refine-negative       eval       --refine -1                          --refine
    ablate-steps-0             ablate     --steps 0                            --steps
    predict-resolution-0       predict    --resolution 0                       --resolution
    predict-refine-negative    predict    --refine -1                          --refine
    relight-samples-0          relight    --samples 0                          --samples
    relight-turntable-negative relight    --turntable -1                       --turntable
    view-samples-0             view       --samples 0                          --samples
    check-data-every-0         check-data --every 0                            --every
    meta-not-json              train      meta.json is not JSON                meta.json
    meta-missing-key           train      meta.json lacks "resolution"         meta.json
    garbage-png                train      normal.png is random bytes           normal.png
    wrong-channels             train      mask.png has 3 channels              mask.png
    huge-header                train      image.png claims 50000x50000         image.png
    missing-view               train      a listed subject folder is gone      the subject
    mixed-resolution           train      one image.png is 256² in a 128² set  image.png
    nan-envmap                 check-data an envmap EXR holds NaN              the EXR
    nan-guidance               check-data guidance/pnor.exr holds inf          pnor.exr
    damaged-eval-checkpoint    eval       params.safetensors truncated         params.safetensors
    damaged-init               train      --init params file truncated         params.safetensors
    garbage-photo              predict    the photo is random bytes            the photo
    huge-photo                 predict    the photo claims 50000x50000         the photo
    nan-relight-envmap         relight    --envmap EXR holds NaN               the EXR
"""

import errno
import os
import pathlib
import random
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib

import jax
import numpy as np
import OpenEXR
import pytest
from conftest import tiny_run_flags

from hafmat_jax import config, io, model, weights
from train import cli
from train import data as data_lib
from train.training import checkpoint, loop
from train.training.config import TrainConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]
STEPS = 4


def _flags(data, out, *extra):
    return [
        "train", "--data", str(data), "--out", str(out), *tiny_run_flags(), "--no-progress",
        "--log-every", "1", "--eval-every", "0", "--checkpoint-every", "1", "--keep", "10",
        *extra,
    ]  # fmt: skip


def _arrays(path):
    return weights.flatten_params(weights.load_params(path))


def _assert_same_checkpoint(a, b):
    for name in (checkpoint.PARAMS_FILE, checkpoint.OPT_STATE_FILE):
        left, right = _arrays(a / name), _arrays(b / name)
        assert left.keys() == right.keys()
        for key in left:
            np.testing.assert_array_equal(left[key], right[key], err_msg=f"{name}:{key}")


def _step_folder(run, step):
    return run / checkpoint.CHECKPOINTS / checkpoint.checkpoint_name(step)


def _copy_run(straight, to, up_to):
    """A copy of the straight run holding its checkpoints 1..up_to, `latest` naming the last."""
    shutil.copytree(straight, to)
    for folder in checkpoint.checkpoints_newest_first(to):
        if int(folder.name.split("_")[1]) > up_to:
            shutil.rmtree(folder)
    checkpoint.set_latest(to, _step_folder(to, up_to))
    return to


def _error_lines(err):
    assert "Traceback" not in err
    return [line for line in err.splitlines() if line.startswith("error:")]


@pytest.fixture(scope="module")
def straight(tiny_run_data, tmp_path_factory):
    """The uninterrupted run: checkpoints after each of its STEPS steps."""
    out = tmp_path_factory.mktemp("straight") / "run"
    assert cli.main(_flags(tiny_run_data, out, "--steps", str(STEPS))) == 0
    return out


@pytest.fixture(scope="module")
def subprocess_env():
    """The environment of `hafmat train` subprocesses: this checkout, and the test run's compile
    cache and simulated devices (tests/conftest.py), so they run the executable this process
    compiled for `straight`."""
    return dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")


def _wait_for_step(run, step, process, timeout=300):
    """Poll until `latest` names a checkpoint at or past `step` (or the process ends)."""
    pointer = run / checkpoint.CHECKPOINTS / checkpoint.LATEST
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pointer.is_file():
            text = pointer.read_text().strip()
            if text and int(text.split("_")[1]) >= step:
                return
        assert process.poll() is None, process.communicate()
        time.sleep(0.05)
    process.kill()
    pytest.fail(f"no checkpoint of step {step} within {timeout} s")


def _train_process(flags, env, cwd):
    command = [sys.executable, "-m", "train.cli", *flags]
    return subprocess.Popen(
        command, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


@pytest.mark.slow
def test_kill_9_at_a_random_point_then_resume_matches_the_uninterrupted_run(
    synth_dataset, straight, subprocess_env, tmp_path
):
    out = tmp_path / "killed"
    rng = random.Random(15)
    kill_after, delay = rng.choice([1, 2]), rng.uniform(0.0, 0.5)
    process = _train_process(
        _flags(synth_dataset, out, "--steps", str(STEPS)), subprocess_env, tmp_path
    )
    _wait_for_step(out, kill_after, process)
    time.sleep(delay)  # anywhere in the next step or save
    process.kill()
    process.wait()
    assert process.returncode == -signal.SIGKILL
    # Whatever the kill interrupted, the latest checkpoint is whole and the run resumes from it
    # (here, in this process: the executable `straight` ran, without a second process start-up).
    assert checkpoint.verify_checkpoint(checkpoint.latest_checkpoint(out))
    assert cli.main(_flags(synth_dataset, out, "--steps", str(STEPS), "--resume")) == 0
    _assert_same_checkpoint(checkpoint.latest_checkpoint(out), _step_folder(straight, STEPS))


@pytest.mark.slow
def test_sigterm_saves_the_step_in_flight_and_exits_143(
    synth_dataset, straight, subprocess_env, tmp_path
):
    out = _copy_run(straight, tmp_path / "preempted", 1)
    flags = _flags(synth_dataset, out, "--steps", "1000", "--checkpoint-every", "1000", "--resume")
    process = _train_process(flags, subprocess_env, tmp_path)
    metrics = out / loop.METRICS_FILE
    lines_before = len(metrics.read_text().splitlines())
    deadline = time.monotonic() + 300
    while len(metrics.read_text().splitlines()) == lines_before:  # the first resumed step is done
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()
        time.sleep(0.05)
    sent = time.monotonic()
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == loop.EXIT_TERMINATED == 143, err
    assert time.monotonic() - sent < 30
    assert "stopped by SIGTERM: saved step" in err and "Traceback" not in err
    saved = checkpoint.latest_checkpoint(out)
    step = checkpoint.read_meta(saved)["step"]
    assert step >= 2 and checkpoint.verify_checkpoint(saved)
    # Resumable (bit-exact resumption is the kill -9 test's).
    assert cli.main(_flags(synth_dataset, out, "--steps", str(step + 1), "--resume")) == 0
    assert checkpoint.read_meta(checkpoint.latest_checkpoint(out))["step"] == step + 1


@pytest.mark.slow
def test_a_truncated_checkpoint_falls_back_to_the_previous_one(
    synth_dataset, straight, tmp_path, capsys
):
    out = _copy_run(straight, tmp_path / "truncated", STEPS)
    damaged = _step_folder(out, STEPS) / checkpoint.PARAMS_FILE
    damaged.write_bytes(damaged.read_bytes()[: damaged.stat().st_size // 2])
    assert cli.main(_flags(synth_dataset, out, "--steps", str(STEPS), "--resume")) == 0
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if line.startswith("warning: skipping")]
    assert len(warnings) == 1 and str(damaged) in warnings[0], err
    assert "resuming from" in err and checkpoint.checkpoint_name(STEPS - 1) in err
    # The step redone from the intact checkpoint gives the uninterrupted run's params again.
    _assert_same_checkpoint(checkpoint.latest_checkpoint(out), _step_folder(straight, STEPS))

    # Nothing intact: one error line, exit 2.
    for folder in checkpoint.checkpoints_newest_first(out):
        (folder / checkpoint.OPT_STATE_FILE).write_bytes(b"x")
    assert cli.main(_flags(synth_dataset, out, "--steps", str(STEPS + 1), "--resume")) == 2
    errors = _error_lines(capsys.readouterr().err)
    assert len(errors) == 1 and "no intact checkpoint" in errors[0]


def test_checkpoints_without_digests_still_load(tmp_path):
    params = {"w": np.arange(4, dtype=np.float32)}
    saved = checkpoint.save_checkpoint(
        tmp_path, params, {"m": params["w"]}, {"format": checkpoint.CHECKPOINT_FORMAT, "step": 1}
    )
    meta = checkpoint.read_meta(saved)
    assert set(meta["files"]) == {checkpoint.PARAMS_FILE, checkpoint.OPT_STATE_FILE}
    assert checkpoint.verify_checkpoint(saved) is True
    del meta["files"]  # as written before digests were recorded
    weights.atomic_write(saved / checkpoint.META_FILE, __import__("json").dumps(meta))
    assert checkpoint.verify_checkpoint(saved) is False
    assert checkpoint.resume_checkpoint(tmp_path) == saved
    loaded, _, _ = checkpoint.load_checkpoint(saved, params)
    np.testing.assert_array_equal(loaded["w"], params["w"])


@pytest.mark.slow
def test_a_full_disk_mid_save_stops_the_run_and_keeps_the_previous_checkpoint(
    synth_dataset, straight, tmp_path, monkeypatch, capsys
):
    out = _copy_run(straight, tmp_path / "full", 1)
    real_write = weights.atomic_write

    def disk_full(path, data):
        if ".tmp-step_" in str(path):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real_write(path, data)

    monkeypatch.setattr(weights, "atomic_write", disk_full)
    assert cli.main(_flags(synth_dataset, out, "--steps", "3", "--resume")) == 3
    errors = _error_lines(capsys.readouterr().err)
    assert len(errors) == 1 and "disk full while writing" in errors[0], errors
    assert checkpoint.checkpoint_name(2) in errors[0]
    monkeypatch.undo()
    # No half checkpoint is visible; the previous one is latest, intact and resumable.
    names = sorted(p.name for p in (out / checkpoint.CHECKPOINTS).iterdir())
    assert names == ["latest", checkpoint.checkpoint_name(1)]
    assert checkpoint.verify_checkpoint(checkpoint.latest_checkpoint(out))
    assert checkpoint.latest_checkpoint(out) == _step_folder(out, 1)


def _corrupt_png(path):
    """Keep the PNG's header and IEND tail (so the cheap checks pass), garble the pixel data."""
    raw = bytearray(path.read_bytes())
    raw[60:-12] = bytes(np.random.default_rng(0).integers(0, 256, len(raw) - 72, np.uint8))
    path.write_bytes(bytes(raw))


@pytest.mark.slow
def test_a_corrupt_png_mid_epoch_names_file_and_sample_after_saving(
    synth_dataset, straight, tmp_path, capsys
):
    data = tmp_path / "data"
    shutil.copytree(synth_dataset, data)
    dataset = data_lib.Dataset(data, "train")
    # Resuming at step 1 runs step 2 (position 1 of epoch 0); position 2's sample is bad.
    bad_sample = dataset.samples[dataset.epoch_order(0, 0)[2]].path
    bad_file = pathlib.Path(bad_sample) / "normal.png"
    _corrupt_png(bad_file)
    out = _copy_run(straight, tmp_path / "run", 1)
    flags = _flags(data, out, "--steps", str(STEPS), "--resume", "--checkpoint-every", "100")
    assert cli.main(flags) == loop.EXIT_BAD_DATA == 2
    errors = _error_lines(capsys.readouterr().err)
    sample_name = os.path.relpath(bad_sample, data)
    assert len(errors) == 1 and str(bad_file) in errors[0] and sample_name in errors[0], errors
    assert "at step 3" in errors[0] and "saved step 2" in errors[0]
    # No lost work: the last finished step is saved, and it is the uninterrupted run's.
    assert checkpoint.latest_checkpoint(out) == _step_folder(out, 2)
    _assert_same_checkpoint(_step_folder(out, 2), _step_folder(straight, 2))

    # check-data lists it and every other problem at once, before a run.
    other = pathlib.Path(dataset.samples[dataset.epoch_order(0, 0)[3]].path) / "roughness.png"
    _corrupt_png(other)
    assert cli.main(["check-data", str(data), "--every", "5"]) == 2
    captured = capsys.readouterr()
    errors = _error_lines(captured.err)
    assert any(str(bad_file) in e for e in errors) and any(str(other) in e for e in errors)
    assert "checked" in captured.err  # plain progress lines: stderr is not a terminal here


def test_check_data_passes_a_clean_dataset(synth_dataset, capsys):
    assert cli.main(["check-data", str(synth_dataset), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "all" in captured.out and captured.err == ""


# A second signal, and a signal before the first step: tests/test_interrupts.py (subprocesses).


# --- the bad-input sweep --------------------------------------------------------------------------


def _png_claiming(width, height):
    """A PNG whose IHDR claims width x height (no pixel data behind it)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = lambda kind, body: (  # noqa: E731
        struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    )
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


def _write_exr_with(path, value):
    pixels = np.full((8, 16, 3), 0.5, np.float32)
    pixels[1, 2, 0] = value
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": pixels}) as file:
        file.write(str(path))


def _first_view(data):
    return sorted((data / "train").glob("*/*"))[0]


def _meta_not_json(data, tmp):
    (data / "meta.json").write_text("{not json")
    return data / "meta.json"


def _meta_missing_key(data, tmp):
    import json

    meta = json.loads((data / "meta.json").read_text())
    del meta["resolution"]
    (data / "meta.json").write_text(json.dumps(meta))
    return data / "meta.json"


def _garbage_png(data, tmp):
    path = _first_view(data) / "normal.png"
    path.write_bytes(os.urandom(2000))
    return path


def _wrong_channels(data, tmp):
    path = _first_view(data) / "mask.png"
    io.write_png(path, np.zeros((128, 128, 3), np.float32))
    return path


def _huge_header(data, tmp):
    path = _first_view(data) / "image.png"
    path.write_bytes(_png_claiming(50000, 50000))
    return path


def _missing_view(data, tmp):
    subject = sorted((data / "train").iterdir())[0]
    shutil.rmtree(subject)
    return subject


def _mixed_resolution(data, tmp):
    path = _first_view(data) / "image.png"
    io.write_png(path, np.zeros((256, 256, 3), np.float32))
    return path


def _nan_envmap(data, tmp):
    import json

    path = data / json.loads((data / "meta.json").read_text())["envmaps"]["real_1"]["file"]
    _write_exr_with(path, np.nan)
    return path


def _nan_guidance(data, tmp):
    folder = _first_view(data) / "guidance"
    (folder / "pnor.png").unlink()
    _write_exr_with(folder / "pnor.exr", np.inf)
    return folder / "pnor.exr"


def _fake_run(tmp):
    """A real tiny checkpoint (fresh init params), for the eval / predict / --init cases."""
    cfg = config.preset("tiny")
    params = model.init_params(jax.random.key(0), cfg)
    meta = {"format": checkpoint.CHECKPOINT_FORMAT, "step": 1, "config": config.to_dict(cfg)}
    return checkpoint.save_checkpoint(tmp / "run", params, {"count": np.zeros((), np.int32)}, meta)


def _truncated_checkpoint(data, tmp):
    path = _fake_run(tmp) / checkpoint.PARAMS_FILE
    path.write_bytes(path.read_bytes()[:-100])
    return path


def _garbage_photo(data, tmp):
    _fake_run(tmp)
    (tmp / "photo.png").write_bytes(os.urandom(500))
    return tmp / "photo.png"


def _huge_photo(data, tmp):
    _fake_run(tmp)
    (tmp / "photo.png").write_bytes(_png_claiming(50000, 50000))
    return tmp / "photo.png"


def _nan_relight_envmap(data, tmp):
    view = _first_view(data)
    _write_exr_with(tmp / "env.exr", np.nan)
    shutil.copytree(view, tmp / "maps")
    return tmp / "env.exr"


def _nothing(data, tmp):
    return None


D, OUT, RUN, MAPS = "{data}", "{out}", "{tmp}/run", "{tmp}/maps"
_TRAIN = ["train", "--data", D, "--out", OUT, "--preset", "tiny", "--no-progress"]
_PREDICT = ["predict", "{tmp}/photo.png", "--checkpoint", RUN, "--out", OUT]

#: (case, set-up(data, tmp) -> the bad file or None, argv, what the error line must name)
BAD_INPUTS = [
    ("synth-resolution-100", _nothing, ["synth", OUT, "--resolution", "100"], "--resolution"),
    ("synth-subjects-0", _nothing, ["synth", OUT, "--subjects", "0"], "--subjects"),
    ("synth-views-negative", _nothing, ["synth", OUT, "--views", "-1"], "--views"),
    ("synth-preview-count-0", _nothing, ["synth", OUT, "--preview-count", "0"], "--preview-count"),
    ("demo-steps-0", _nothing, ["demo", "--out", OUT, "--steps", "0"], "--steps"),
    ("train-steps-0", _nothing, [*_TRAIN, "--steps", "0"], "--steps"),
    ("train-epochs-negative", _nothing, [*_TRAIN, "--epochs", "-1"], "--epochs"),
    ("train-keep-0", _nothing, [*_TRAIN, "--keep", "0"], "--keep"),
    ("train-checkpoint-every-0", _nothing, [*_TRAIN, "--checkpoint-every", "0"], "--checkpoint-every"),  # noqa: E501
    ("train-batch-0", _nothing, [*_TRAIN, "--batch-per-device", "0"], "--batch-per-device"),
    ("train-relit-lights-0", _nothing, [*_TRAIN, "--relit-lights", "0"], "--relit-lights"),
    ("eval-batch-0", _nothing, ["eval", "--data", D, "--priors", "--batch", "0"], "--batch"),
    ("eval-refine-negative", _nothing, ["eval", "--data", D, "--refine", "-1"], "--refine"),
    ("ablate-steps-0", _nothing, ["ablate", "--data", D, "--out", OUT, "--steps", "0"], "--steps"),
    ("predict-resolution-0", _nothing, [*_PREDICT, "--resolution", "0"], "--resolution"),
    ("predict-refine-negative", _nothing, [*_PREDICT, "--refine", "-1"], "--refine"),
    ("relight-samples-0", _nothing, ["relight", MAPS, "--out", OUT, "--point", "--samples", "0"], "--samples"),  # noqa: E501
    ("relight-turntable-negative", _nothing, ["relight", MAPS, "--out", OUT, "--point", "--turntable", "-1"], "--turntable"),  # noqa: E501
    ("view-samples-0", _nothing, ["view", MAPS, "--samples", "0"], "--samples"),
    ("check-data-every-0", _nothing, ["check-data", D, "--every", "0"], "--every"),
    ("meta-not-json", _meta_not_json, [*_TRAIN, "--steps", "1"], None),
    ("meta-missing-key", _meta_missing_key, [*_TRAIN, "--steps", "1"], None),
    ("garbage-png", _garbage_png, [*_TRAIN, "--steps", "1"], None),
    ("wrong-channels", _wrong_channels, [*_TRAIN, "--steps", "1"], None),
    ("huge-header", _huge_header, [*_TRAIN, "--steps", "1"], None),
    ("missing-view", _missing_view, [*_TRAIN, "--steps", "1"], None),
    ("mixed-resolution", _mixed_resolution, [*_TRAIN, "--steps", "1"], None),
    ("nan-envmap", _nan_envmap, ["check-data", D, "--no-progress"], None),
    ("nan-guidance", _nan_guidance, ["check-data", D, "--no-progress"], None),
    ("damaged-eval-checkpoint", _truncated_checkpoint, ["eval", "--data", D, "--checkpoint", RUN], None),  # noqa: E501
    ("damaged-init", _truncated_checkpoint, [*_TRAIN, "--steps", "1", "--init", "{bad}"], None),
    ("garbage-photo", _garbage_photo, _PREDICT, None),
    ("huge-photo", _huge_photo, _PREDICT, None),
    ("nan-relight-envmap", _nan_relight_envmap, ["relight", MAPS, "--out", "{out}/r.png", "--envmap", "{bad}"], None),  # noqa: E501
]  # fmt: skip


def _files(folder):
    return {p for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize("case, set_up, argv, named", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_is_one_error_line_exit_2(
    case, set_up, argv, named, synth_dataset, tmp_path, capsys, monkeypatch
):
    data = tmp_path / "data"
    shutil.copytree(synth_dataset, data)
    bad = set_up(data, tmp_path)
    out = tmp_path / "out"
    monkeypatch.chdir(tmp_path)
    before = _files(tmp_path)
    fill = dict(data=data, out=out, tmp=tmp_path, bad=bad)
    assert cli.main([part.format(**fill) for part in argv]) == 2
    errors = _error_lines(capsys.readouterr().err)
    assert len(errors) == 1, errors
    assert (named or str(bad)) in errors[0], errors
    written = {p for p in _files(tmp_path) - before if out not in p.parents}
    assert not written, written


def test_library_users_get_input_errors(tmp_path):
    from hafmat_jax.errors import InputError

    assert issubclass(checkpoint.DamagedCheckpointError, InputError)
    assert issubclass(data_lib.BadSampleError, InputError)
    (tmp_path / "meta.json").write_text("[]")
    with pytest.raises(InputError, match=r"meta\.json"):
        data_lib.Dataset(tmp_path)
    with pytest.raises(InputError, match="steps"):
        TrainConfig(data=tmp_path, out=tmp_path / "o", steps=-3)
