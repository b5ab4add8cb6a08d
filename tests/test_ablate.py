"""`hafmat ablate` end to end on a tiny dataset (with the resume of a cut-off study), Fig. 5 on its
Full checkpoint, and the start summary / plain progress lines of `hafmat train` in a log."""

import json

import jax
import numpy as np
import pytest
from conftest import tiny_run_flags

from train import cli
from train.experiments import convergence, fig5, table1, workers
from train.experiments import study as study_lib
from train.experiments.study import row_dir
from train.training import checkpoint

COMMON = [
    *tiny_run_flags(),
    "--vgg-lights",
    "2",
    "--eval-every",
    "0",
    "--log-every",
    "1",
    "--steps",
    "2",
]


def _ablate(data, out, *extra):
    return cli.main(["ablate", "--data", str(data), "--out", str(out), *COMMON, "--workers", "1",
                     *extra])  # fmt: skip


def _mtimes(run):
    return sorted((p.name, p.stat().st_mtime_ns) for p in run.rglob("*") if p.is_file())


@pytest.fixture(scope="module")
def study(tiny_run_data, tmp_path_factory):
    """A cut-off study: Full seed 0 finished, Full seed 1 stopped at step 1; then the full command
    again with both seeds.

    Both rows are TINY_RUN's one XLA program (from the test run's cache); a row of another variant
    would compile its own model for the same plumbing. That each row gets its variant's config is
    test_ablate_builds_every_row_config_before_training's.
    """
    out = tmp_path_factory.mktemp("study")
    logs = {}
    import contextlib
    import io

    def run(name, argv):
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            code = cli.main(argv)
        logs[name] = err.getvalue()
        assert code == 0, logs[name]

    base = ["--data", str(tiny_run_data), "--out", str(out)]
    run("first", ["ablate", *base, *COMMON, "--workers", "1", "--rows", "full", "--no-progress"])
    full = row_dir(out, "full", 0)
    logs["full_files"] = _mtimes(full)
    # Seed 1 cut off after one of its two steps: its run folder has a step-1 checkpoint only.
    half = row_dir(out, "full", 1)
    train = ["train", "--data", str(tiny_run_data), "--out", str(half), *COMMON[:-1], "1"]
    run("half", [*train, "--seed", "1", "--no-progress"])
    run("again", ["ablate", *base, *COMMON, "--workers", "1", "--rows", "full,wo_dino",
                  "--seeds", "0,1"])  # fmt: skip
    return out, logs


@pytest.mark.slow
def test_a_cut_off_study_continues_with_the_same_command(study):
    out, logs = study
    full = row_dir(out, "full", 0)
    assert _mtimes(full) == logs["full_files"]  # the finished row was not retrained
    assert "finished earlier" in logs["again"]
    assert "resuming from" in logs["again"] and "(step 1)" in logs["again"]
    table = json.loads((out / "table2.json").read_text())
    assert [(row["label"], row["seed"]) for row in table["rows"]] == [
        ("HAFMat (full)", 0),
        ("HAFMat (full)", 1),
    ]
    for row in table["rows"]:
        assert row["steps"] == 2 and row["train_wall_s"] > 0
        assert set(row["difference"]) <= set(row["columns"])
    first, second = (row["columns"]["Total"] for row in table["rows"])
    assert first != second  # two seeds, two models
    mean = table["table"]["HAFMat (full)"]["Total"]
    assert mean == pytest.approx((first + second) / 2)
    assert table["spread"]["HAFMat (full)"]["Total"] == pytest.approx(abs(first - second) / 2)
    assert table["rows"][1]["difference"]["Total"] == pytest.approx(second - mean)
    assert all(v == 0 for v in table["difference"]["HAFMat (full)"].values())
    skipped = {s["name"]: s["reason"] for s in table["skipped"]}
    assert "needs DinoV2 weights" in skipped["wo_dino"]
    assert table["machine"]["platform"] == "cpu" and "--rows" in table["command"]
    # The tiny preset has a (random) DinoV2: warned once per study, not once per row.
    assert logs["again"].count("DinoV2 runs with random weights") == 1
    assert logs["again"].count("data: ") == 1
    assert (out / "table2.csv").is_file()


@pytest.mark.slow
def test_non_terminal_logs_get_plain_progress_lines_and_a_summary(study):
    _, logs = study
    log = logs["again"]
    assert "\r" not in log
    assert "train: 2/2 steps" in log and "eval test:" in log
    for part in (
        "data: ",
        "model: preset tiny",
        "trainable parameters",
        "global batch 1",
        "length: 2 steps",
        "off: VGG term",
    ):
        assert part in log, part
    # --no-progress: no progress lines, the rows still say what happened.
    assert "train: " not in logs["first"] and "\r" not in logs["first"]


@pytest.mark.slow
def test_fig5_weights_figure_and_claims_on_the_trained_full_model(study, synth_dataset, tmp_path):
    out, _ = study
    result = fig5.run(row_dir(out, "full", 0), synth_dataset, tmp_path, views=2)
    keys = {f"{d}/{s}" for d in fig5.DECODERS for s in fig5.STAGES}
    assert set(result["mean_w_g"]) == keys
    assert all(0.0 <= v <= 1.0 for v in result["mean_w_g"].values())
    assert set(result["change"]) == set(fig5.COMPONENT_GROUPS)
    assert [c["claim"] for c in result["claims"]] == [c[0] for c in fig5.PAPER_CLAIMS]
    assert all(isinstance(c["agrees"], bool) for c in result["claims"])
    written = json.loads((tmp_path / "fig5.json").read_text())
    assert written["views"] == 2 and written["step"] == 2
    from hafmat_jax import io

    sheet = io.read_image(tmp_path / "fig5.png")
    assert sheet.shape[0] > 2 * 128 and sheet.shape[1] > 8 * 128


@pytest.mark.slow
def test_zeroing_a_component_equals_feeding_zeros_to_the_guidance_branch():
    import jax

    from hafmat_jax import config, guidance, model

    cfg = config.preset("tiny", with_dino=False)
    params = model.init_params(jax.random.key(1), cfg)
    rng = np.random.default_rng(0)
    inputs = {
        "image": rng.random((1, 128, 128, 3), np.float32),
        "mask": np.ones((1, 128, 128, 1), np.float32),
    }
    for name in guidance.components_for(cfg):
        if name != "image":
            channels = guidance.COMPONENTS[name]
            inputs[name] = rng.random((1, 128, 128, channels), np.float32)
    zeroed = model.apply(fig5.zero_components(params, cfg, ("pnor",)), inputs, cfg)
    fed = model.apply(params, {**inputs, "pnor": np.zeros_like(inputs["pnor"])}, cfg)
    for key in zeroed.fusion_weights:
        np.testing.assert_allclose(zeroed.fusion_weights[key], fed.fusion_weights[key], atol=1e-6)


def test_rows_plan_seeds_and_skips(tmp_path):
    base = study_lib.TrainConfig(data=tmp_path, out=tmp_path, preset="small")
    plan = study_lib.plan_rows(None, (0, 1), base=base)
    seeds = {}
    for row in plan:
        seeds.setdefault(row.name, []).append(row.seed)
    assert seeds["full"] == [0, 1] and seeds["wo_guid"] == [0, 1] and seeds["wo_hm"] == [0]
    skips = {row.name: row.skip for row in plan}
    assert "needs DinoV2 weights" in skips["wo_dino"]
    assert skips["full"] is None and skips["wo_maffm"] is None
    # The eq. 8 + residual row runs exactly when the model config defines it.
    from hafmat_jax import config

    assert "eq8_residual" in config.VARIANTS and skips["eq8_residual"] is None
    with pytest.raises(study_lib.InputError, match="--rows"):
        study_lib.plan_rows(("full", "nope"), (0,), base=base)


def test_summarise_study_gives_mean_half_range_and_difference():
    def result(label, seed, total):
        return {"label": label, "seed": seed, "columns": {"Total": total, "N": total - 1}}

    study = study_lib.summarise_study(
        [
            result("HAFMat (full)", 0, 27.0),
            result("HAFMat (full)", 1, 28.0),
            result("w/o Guid", 0, 25.0),
        ]
    )
    assert study["table"]["HAFMat (full)"]["Total"] == 27.5
    assert study["spread"]["HAFMat (full)"]["Total"] == 0.5 and "w/o Guid" not in study["spread"]
    assert study["difference"]["w/o Guid"]["Total"] == -2.5
    assert study["rows"][2]["difference"]["N"] == -2.5


def test_convergence_rule(tmp_path):
    def write(values, key="psnr_material"):
        lines = [
            json.dumps({"step": 100 * (i + 1), "eval": {key: v}}) for i, v in enumerate(values)
        ]
        lines.insert(1, json.dumps({"step": 150, "loss": 1.0}))
        (tmp_path / "metrics.jsonl").write_text("\n".join(lines) + "\n")
        return convergence.convergence(tmp_path)

    # 8 evaluations; the last quarter is steps >= 600 plus the one before (500).
    flat = write([20, 22, 23, 23.5, 24.0, 24.05, 24.1, 24.12])
    assert flat["converged"] and flat["moved_db"] == pytest.approx(0.12)
    assert flat["window"] == [500, 800] and flat["key"] == "psnr_material"
    rising = write([20, 21, 22, 23, 24, 25, 26, 27], key="Total")
    assert not rising["converged"] and rising["moved_db"] == pytest.approx(3.0)
    assert rising["key"] == "Total"
    (tmp_path / "metrics.jsonl").write_text(json.dumps({"step": 1, "loss": 1.0}) + "\n")
    assert convergence.convergence(tmp_path)["reason"].startswith("no held-out")


def test_results_page_is_built_from_the_json(tmp_path):
    from train.experiments import evaluate, results

    columns = {c: 20.0 + i for i, c in enumerate(evaluate.COLUMNS)}

    def result(name, label, seed, shift):
        return {
            "name": name,
            "label": label,
            "seed": seed,
            "steps": 10,
            "train_wall_s": 60.0,
            "eval_wall_s": 5.0,
            "columns": {c: v + shift for c, v in columns.items()},
            "convergence": {"converged": True, "moved_db": 0.1, "key": "Total"},
        }

    study = study_lib.summarise_study(
        [
            result("full", "HAFMat (full)", 0, 0.0),
            result("full", "HAFMat (full)", 1, 0.2),
            result("wo_guid", "w/o Guid", 0, -1.0),
        ],
        [{"name": "wo_dino", "label": "w/o DinoV2", "reason": "needs DinoV2 weights (--dino)"}],
    )
    study.update(
        steps=10,
        preset="tiny",
        seeds=[0, 1],
        machine={"platform": "cpu"},
        command="hafmat ablate --data D --out S",
        settings={"lr": 1e-4},
    )
    study_lib.write_study(tmp_path / "residual" / "table2.json", study)
    below = {c: v - 0.5 for c, v in columns.items()}
    evaluate.write_results(
        tmp_path / "table1.json",
        {"HM": below, "AFHR": below, "Prior blend": columns, "HAFMat small": columns},
    )
    mean = {f"{d}/{s}": 0.5 for d in fig5.DECODERS for s in fig5.STAGES}
    change = {"P-Nor": {**{k: 0.0 for k in mean}, "normal/shallow": 0.1}}
    (tmp_path / "fig5.json").write_text(
        json.dumps(
            {
                "mean_w_g": mean,
                "change": change,
                "claims": fig5.check_claims(mean, change),
                "views": 2,
                "split": "test",
                "step": 10,
                "figure": "fig5.png",
            }
        )
    )
    page = results.build(tmp_path)
    assert "20.10 ± 0.10" in page  # Full's N: mean of 20.0 and 20.2, half-range 0.1
    assert "| w/o Guid | -1.10 / -0.80 |" in page  # N: ours 19.0 - 20.1, the paper's 21.7 - 22.5
    assert "21.70" in page and "27.70" in page  # the paper's rows
    assert "needs DinoV2 weights" in page and "hafmat ablate --data D --out S" in page
    assert "HM (paper)" in page and "HAFMat (paper)" in page
    assert "P-Nor: the normal decoder weights it more" in page
    assert "per-component reading agrees" in page
    # Full (N 20.1 ± 0.1) against the better prior (19.5) and the blend (20.0).
    assert "| Full minus better prior | +0.60 (beats) |" in page
    assert "| Full minus prior blend | +0.10 |" in page  # not beyond the ±0.10 spread
    assert "keep the paper head in this study too" in page  # the residual study's caveat
    assert "Table 2 with the paper's heads" in page and "Not run yet" in page  # no paper study
    out = tmp_path / "results.md"
    assert cli.main(["results", "--results", str(tmp_path), "--out", str(out)]) == 0
    assert out.read_text() == page + "\n"


def test_ablate_builds_every_row_config_before_training(tmp_path, monkeypatch):
    from train.training import loop

    configs = []

    def fake_run(config, console=None):
        configs.append(config)
        config.out.mkdir(parents=True, exist_ok=True)
        return loop.RunResult(config.out, config.steps, None, {}, {}, 0)

    monkeypatch.setattr(loop, "run", fake_run)
    monkeypatch.setattr(checkpoint, "load_model", lambda path: ({}, None, {}))
    monkeypatch.setattr(table1, "evaluate_model", lambda *a, **k: {"Total": 1.0})
    options = dict(
        data_dir=tmp_path / "data",
        out_dir=tmp_path / "out",
        steps=3,
        preset="tiny",
        seeds=(5, 6),
        names=("wo_hm", "full"),
        progress=False,
        relit_lights=4,
        vgg_lights=2,
        lr=3e-4,
    )
    study = study_lib.ablate(**options)
    assert [(c.out.parent.name, c.out.name, c.ablation, c.seed) for c in configs] == [
        ("full", "seed5", None, 5),
        ("full", "seed6", None, 6),
        ("wo_hm", "seed5", "wo_hm", 5),
    ]
    assert all(c.relit_lights == 4 and c.lr == 3e-4 and c.steps == 3 for c in configs)
    assert study["spread"]["HAFMat (full)"]["Total"] == 0.0
    # A second run reuses every finished row; a bad option is refused before anything trains.
    configs.clear()
    study_lib.ablate(**options)
    assert configs == []
    with pytest.raises(study_lib.InputError, match="--keep"):
        study_lib.ablate(tmp_path / "data", tmp_path / "o2", steps=3, names=("full",), keep=0)
    assert configs == []


def test_predict_knows_when_a_checkpoints_dinov2_is_random():
    from hafmat_jax import config, predict

    tiny = config.preset("tiny")
    assert predict.dino_is_random(tiny, {"dino": None, "init": None})
    assert not predict.dino_is_random(tiny, {"dino": "dinov2.safetensors"})
    assert not predict.dino_is_random(config.preset("small"), {})


def test_claim_row_is_exclusive_and_takes_over_a_dead_claim(tmp_path):
    """Two ablate processes share a study: a row held by a live process is left to it; a claim
    whose process is gone (killed) is taken over."""
    import os
    import socket
    import subprocess
    import sys

    run_dir = tmp_path / "full" / "seed0"
    with workers.claim_row(run_dir) as first:
        assert first
        lock = run_dir / workers.LOCK_FILE
        assert lock.read_text() == f"{socket.gethostname()} {os.getpid()}"
        with workers.claim_row(run_dir) as second:
            assert not second  # this process is alive, so its claim holds
    assert not lock.exists()
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    lock.write_text(f"{socket.gethostname()} {dead.stdout.strip()}")
    with workers.claim_row(run_dir) as taken:
        assert taken
    lock.write_text(f"some-other-host {os.getpid()}")
    with workers.claim_row(run_dir) as other_host:
        assert not other_host  # cannot tell whether it runs: respected
    assert lock.exists()


def test_ablate_leaves_a_held_row_to_its_process_and_waits_for_it(tmp_path, monkeypatch):
    """A row another process holds is skipped while it trains and its result is used once there."""
    calls, looks = [], []
    held = {"wo_hm"}

    def fake_run_row(row, config, data_dir, progress, console):
        looks.append(row.name)
        if row.name in held:
            held.clear()  # the other process finishes it before the next look
            return None
        calls.append(row.name)
        return {"name": row.name, "label": row.label, "seed": row.seed, "columns": {"Total": 1.0}}

    monkeypatch.setattr(study_lib, "_run_row", fake_run_row)
    monkeypatch.setattr(study_lib, "WAIT_S", 0.0)
    study = study_lib.ablate(
        tmp_path / "data",
        tmp_path / "out",
        steps=2,
        preset="tiny",
        names=("full", "wo_hm"),
        progress=False,
    )
    assert looks == ["full", "wo_hm", "wo_hm"]
    assert [r["name"] for r in study["rows"]] == ["full", "wo_hm"]


def test_results_curves_are_collected_from_each_rows_metrics(tmp_path):
    """`hafmat results --curves STUDY` reads STUDY/ROW/seedN/metrics.jsonl of every row."""
    study, folder = tmp_path / "study", tmp_path / "results"
    folder.mkdir()
    from train.experiments import evaluate

    def row(name, label, seed):
        return {
            "name": name,
            "label": label,
            "seed": seed,
            "steps": 10,
            "run": "elsewhere",
            "train_wall_s": 1.0,
            "eval_wall_s": 1.0,
            "convergence": None,
            "columns": dict.fromkeys(evaluate.COLUMNS, 20.0),
        }

    table2 = study_lib.summarise_study(
        [row("full", "HAFMat (full)", 0), row("wo_guid", "w/o Guid", 1)]
    )
    table2.update(steps=10, preset="tiny", seeds=[0, 1], machine={}, command="c", settings={})
    for row, offset in zip(table2["rows"], (0.0, -1.0), strict=True):
        run = row_dir(study, row["name"], row["seed"])
        run.mkdir(parents=True)
        lines = [
            {"step": 5, "loss": 1.0},
            {"step": 5, "eval": {"psnr_material": 20.0 + offset}},
            {"step": 10, "eval": {"psnr_material": 21.0 + offset}},
        ]
        (run / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    (folder / "paper").mkdir()
    (folder / "paper" / "table2.json").write_text(json.dumps(table2))
    out = tmp_path / "results.md"
    argv = ["results", "--results", str(folder), "--out", str(out), "--curves"]
    assert cli.main([*argv, f"paper={study}"]) == 0
    curves = json.loads((folder / "paper" / "curves.json").read_text())
    assert [(r["label"], r["steps"], r["psnr"]) for r in curves["rows"]] == [
        ("HAFMat (full)", [5, 10], [20.0, 21.0]),
        ("w/o Guid", [5, 10], [19.0, 20.0]),
    ]
    assert (folder / "paper" / "curves.png").stat().st_size > 0
    assert "results/paper/curves.png" in out.read_text()
    for bad in (f"paper={tmp_path / 'none'}", str(study), f"other={study}"):
        assert cli.main([*argv, bad]) == 2


def test_the_machine_record_names_the_devices_the_rows_trained_on():
    kind = jax.devices()[0].device_kind
    assert study_lib.machine(1)["devices"] == f"1 x {kind}"
    assert study_lib.machine()["devices"] == f"{jax.local_device_count()} x {kind}"


def test_the_residual_study_takes_its_no_base_rows_from_the_paper_head_study():
    from train.experiments import evaluate, results

    def row(name, label, total):
        return {
            "name": name,
            "label": label,
            "seed": 0,
            "steps": 10,
            "train_wall_s": 1.0,
            "eval_wall_s": 1.0,
            "convergence": None,
            "columns": dict.fromkeys(evaluate.COLUMNS, total),
        }

    residual = study_lib.summarise_study([row("full", "HAFMat (full)", 30.0)])
    paper = study_lib.summarise_study(
        [
            row("full", "HAFMat (full)", 25.0),
            row("wo_pguid", "w/o P-Guid", 20.0),
            row("wo_maffm", "w/o MAFFM", 21.0),
        ]
    )
    merged = results.with_shared_rows(residual, paper)
    assert list(merged["table"]) == ["HAFMat (full)", "w/o P-Guid" + results.SHARED_MARK]
    assert merged["difference"]["w/o P-Guid" + results.SHARED_MARK]["Total"] == -10.0
    assert results.with_shared_rows(residual, None) is residual
