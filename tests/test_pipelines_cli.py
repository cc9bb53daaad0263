"""The train-models CLI: every command and option, on tiny shards and the tiny test model."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from pipelines_fixtures import TINY, one_torch_thread, registered_test_models, write_dataset  # noqa: F401  (autouse fixtures)
from safetensors.torch import load_file
from typer.testing import CliRunner

from gridgen.shards import Shard, dequantize_masses, quantize_masses
from pipelines.cli import app
from pipelines.predict import rollout, window_starts
from pipelines.train import load_trained

runner = CliRunner()


def invoke(*args: str):
    result = runner.invoke(app, [str(a) for a in args])
    return result


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("shards"), n_logs=4, n_frames=40, size=16)


@pytest.fixture(scope="module")
def config_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    path.write_text("epochs = 1\niterations = 3\nnum_workers = 0\nprogress = false\nlog_every = 1\n")
    return path


@pytest.fixture(scope="module")
def run(shards, config_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "tiny"
    result = invoke(
        "fit", "--data", shards, "--model", TINY, "--out", out, "--config", config_file, "iterations=4"
    )
    assert result.exit_code == 0, result.output
    assert "trained _tiny_test_model" in result.output
    return out


def test_fit_applies_config_file_and_overrides(run):
    text = (run / "config.toml").read_text()
    assert "epochs = 1\n" in text and "iterations = 4\n" in text and f'model = "{TINY}"' in text
    assert len((run / "log.csv").read_text().splitlines()) == 1 + 2 * 4


def test_fit_preset_quick(shards, tmp_path):
    out = tmp_path / "quick"
    result = invoke(
        "fit",
        "--data",
        shards,
        "--model",
        TINY,
        "--out",
        out,
        "--preset",
        "quick",
        "epochs=1",
        "iterations=2",
        "num_workers=0",
        "progress=true",
    )
    assert result.exit_code == 0, result.output
    text = (out / "config.toml").read_text()
    assert "t1_warmup = 0.05\n" in text and "val_windows = 4\n" in text
    assert "t+5 epoch 1/1" in result.output and "samples_s=" in result.output  # the tqdm bar


def test_fit_resume_of_a_finished_run_keeps_its_weights(run):
    before = load_file(run / "model.safetensors")
    result = invoke("fit", "--out", run, "--resume")
    assert result.exit_code == 0, result.output
    after = load_file(run / "model.safetensors")
    assert all(torch.equal(before[k], after[k]) for k in before)
    result = invoke("fit", "--out", run, "--resume", "--preset", "quick")
    assert result.exit_code == 2 and "do not pass --config or --preset" in result.output


def test_fit_reports_errors(shards, tmp_path, config_file):
    result = invoke("fit", "--data", shards, "--model", TINY, "--out", tmp_path / "r", "epochz=1")
    assert result.exit_code == 2 and "unknown key 'epochz'" in result.output
    result = invoke(
        "fit",
        "--data",
        shards,
        "--model",
        TINY,
        "--out",
        tmp_path / "n",
        "--config",
        config_file,
        "model_kwargs.nan_after=1",
    )
    assert result.exit_code == 2 and "at step 2" in result.output
    result = invoke("fit", "--out", tmp_path / "nothing", "--resume")
    assert result.exit_code == 2 and "config.toml" in result.output


def test_models_lists_the_registry():
    result = invoke("models")
    assert result.exit_code == 0 and TINY in result.output.split()


def test_config_prints_the_resolved_toml(config_file):
    result = invoke("config", "--preset", "paper")
    assert result.exit_code == 0 and "epochs = 200\n" in result.output
    result = invoke("config", "--config", config_file, "seed=7")
    assert "epochs = 1\n" in result.output and "seed = 7\n" in result.output
    assert invoke("config", "--preset", "nope").exit_code == 2


@pytest.fixture(scope="module")
def report(run, shards, tmp_path_factory):
    out = tmp_path_factory.mktemp("reports") / "tiny"
    result = invoke(
        "evaluate",
        "--checkpoint",
        run,
        "--data",
        shards,
        "--out",
        out,
        "--split",
        "all",
        "--horizon",
        "12",
        "--batch-size",
        "2",
        "--max-windows",
        "5",
        "--device",
        "cpu",
        "--similarity",
        "absent_free",
    )
    assert result.exit_code == 0, result.output
    return out


def test_evaluate_writes_metrics_and_figures(report):
    document = json.loads((report / "metrics.json").read_text())
    meta, per_horizon = document["meta"], document["metrics"][TINY]
    assert meta["model"] == TINY and meta["n_windows"] == 5 and meta["similarity_mode"] == "absent_free"
    assert meta["training_horizon"]["frames"] == 12
    for name in ("mse", "is", "mobbm"):
        per = per_horizon[name]
        assert len(per["mean"]) == 12 and per["horizon_s"][0] == pytest.approx(0.1)
        assert np.isfinite(meta["training_horizon"][name]["mean"])
    assert per_horizon["mse"]["n"][0] == 5 and per_horizon["mobbm"]["n"][0] == 5
    with open(report / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 * (12 + 1) and {r["metric"] for r in rows} == {"mse", "is", "mobbm"}
    assert (report / "horizon.png").stat().st_size > 0 and (report / "pictures.png").stat().st_size > 0


def test_evaluate_uses_the_runs_split_and_checkpoint_files(run, shards, tmp_path):
    out = tmp_path / "test_split"
    result = invoke("evaluate", "--checkpoint", run / "model.safetensors", "--data", shards, "--out", out)
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "metrics.json").read_text())["meta"]
    assert meta["logs"] == ["2011_09_26_drive_0015_sync"] and meta["horizon_frames"] == 25
    result = invoke("evaluate", "--checkpoint", run / "best.pt", "--data", shards)
    assert result.exit_code == 0, result.output
    assert (run / "report" / "metrics.json").exists() and (run / "report" / "pictures.png").exists()
    bad = invoke("evaluate", "--checkpoint", run, "--data", shards, "--out", out, "--horizon", "40")
    assert bad.exit_code == 2 and "no test windows" in bad.output


def test_a_perfect_prediction_scores_perfectly(shards, tmp_path):
    from pipelines.train import save_weights

    weights = tmp_path / "oracle.safetensors"
    save_weights({"unused": torch.zeros(1)}, "_oracle_test_model", {}, weights)
    result = invoke(
        "evaluate", "--checkpoint", weights, "--data", shards, "--out", tmp_path / "rep", "--split", "all"
    )
    assert result.exit_code == 0, result.output
    document = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    per, th = document["metrics"]["_oracle_test_model"], document["meta"]["training_horizon"]
    assert per["mse"]["mean"] == [0.0] * 25 and per["is"]["mean"] == [0.0] * 25
    assert per["mobbm"]["mean"] == [1.0] * 25 and per["mobbm"]["n"] == [4] * 25
    assert (th["mse"]["mean"], th["is"]["mean"], th["mobbm"]["mean"], th["frames"]) == (0.0, 0.0, 1.0, 15)


def test_compare_writes_the_table(report, tmp_path):
    result = invoke("compare", report, report, "--out", tmp_path / "table")
    assert result.exit_code == 0, result.output
    meta = json.loads((report / "metrics.json").read_text())["meta"]
    expected_is = f"{meta['training_horizon']['is']['mean']:.2f}"
    assert f"| {TINY} (tiny) | 0.0 | {expected_is} ± " in result.output
    assert (tmp_path / "table.md").read_text() == result.output.rstrip("\n") + "\n"
    with open(tmp_path / "table.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 and rows[0]["params"] == str(meta["n_params"]) and rows[0]["is"] == expected_is
    assert invoke("compare", tmp_path / "nothing").exit_code == 2


def test_predict_writes_a_prediction_shard(run, shards, tmp_path):
    source_path = shards / "2011_09_26_drive_0001_sync.h5"
    out = tmp_path / "pred.h5"
    result = invoke(
        "predict",
        "--checkpoint",
        run,
        "--input",
        source_path,
        "--out",
        out,
        "--n-context",
        "4",
        "--horizon",
        "3",
        "--stride",
        "10",
        "--device",
        "cpu",
    )
    assert result.exit_code == 0, result.output
    pred, source = Shard(out), Shard(source_path)
    starts = window_starts(len(source), 4, 10)
    assert starts.tolist() == [0, 10, 20, 30] and len(pred) == 4 * 3
    assert pred.attrs["prediction"] and pred.attrs["prediction_model"] == TINY
    assert pred.attrs["source_frame"].tolist() == [s + 4 + j for s in starts for j in range(3)]
    model, _ = load_trained(run)
    expected = rollout(model, torch.from_numpy(source.grids(10, 14))[None], 3)[0].clamp(0, 1).numpy()
    stored = np.stack([dequantize_masses(quantize_masses(m[0], m[1])) for m in expected])
    np.testing.assert_array_equal(pred.grids(3, 6), stored)
    assert pred.timestamps_ns.tolist() == source.timestamps_ns[pred.attrs["source_frame"]].tolist()


def test_rollout_never_reads_frames_after_the_context(run):
    model, _ = load_trained(run)
    frames = torch.rand(2, 9, 2, 16, 16)
    with torch.no_grad():
        full = model(frames, 4)[:, 4:]
    assert torch.equal(rollout(model, frames[:, :4], 5), full)


def test_predict_defaults_and_errors(run, shards, tmp_path):
    out = tmp_path / "default.h5"
    result = invoke(
        "predict", "--checkpoint", run, "--input", shards / "2011_09_26_drive_0002_sync.h5", "--out", out
    )
    assert result.exit_code == 0, result.output
    pred = Shard(out)
    assert pred.attrs["prediction_horizon"] == 15 and pred.attrs["prediction_stride"] == 15
    assert len(pred) == 3 * 15 and pred.attrs["source_frame"][-1] == 30 + 5 + 14
    assert pred.timestamps_ns[-1] == 39 * 100_000_000 + 10 * 100_000_000
    bad = invoke("predict", "--checkpoint", tmp_path / "none.pt", "--input", out, "--out", tmp_path / "x.h5")
    assert bad.exit_code == 2 and "no checkpoint" in bad.output
