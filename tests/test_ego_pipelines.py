"""The pipelines with models that take the ego motion, and the scoring options issue 17 added: a conditioned
model trains, scores, predicts and streams from a shard's own poses; ``evaluate --stride`` and
``--resolution native``; ``compare`` never mixes grid sizes silently; ``fit --init`` and the packaged
``pretrained`` checkpoints."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from pipelines_fixtures import one_torch_thread, registered_test_models, write_dataset  # noqa: F401
from test_models import TINY_PREDNET
from typer.testing import CliRunner

from gridgen.config import GridConfig, toml_value
from gridgen.shards import Shard, ShardWriter, dequantize_masses
from models.ego import ego_motion
from pipelines.checkpoint import PRETRAINED, PRETRAINED_DIR, load_trained, resolve_checkpoint
from pipelines.cli import app
from pipelines.data import coarsen
from pipelines.evaluate import compare
from pipelines.metrics import mean_ci95
from pipelines.predict import OnlinePredictor, rollout

runner = CliRunner()
SIZE = 16
TINY_PAST = {k: v for k, v in TINY_PREDNET.items() if k != "input_size"} | {"condition": "ego_past"}
"""The tests' tiny three-layer PredNet, sized by the grid, taking the past ego motion."""


def invoke(*args: object, code: int = 0):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == code, result.output
    return result


def write_driving_shard(path, name: str, n_frames: int = 30, seed: int = 0, speed_cells: float = 1.0) -> None:
    """A static world of blocks seen from an ego driving along x at ``speed_cells`` cells per frame."""
    rng = np.random.default_rng(seed)
    world_o = (rng.random((SIZE * 4, SIZE)) > 0.85).astype(np.float32) * 0.95
    config = GridConfig().with_overrides({"grid.size": SIZE, "grid.resolution_m": 1.0})
    with ShardWriter(path, config, log_name=name, source_format="synthetic", source_path="test") as writer:
        for t in range(n_frames):
            row = int(round(t * speed_cells))
            m_o = world_o[row : row + SIZE]
            m_f = np.where(m_o > 0, 0.0, 0.9).astype(np.float32)
            pose = np.eye(4)
            pose[0, 3] = row * 1.0
            writer.append(m_o, m_f, t * 100_000_000, pose)


@pytest.fixture(scope="module")
def driving(tmp_path_factory):
    root = tmp_path_factory.mktemp("driving")
    for k, name in enumerate(
        ["2011_09_26_drive_0001_sync", "2011_09_26_drive_0005_sync", "2011_09_26_drive_0015_sync"]
    ):
        write_driving_shard(root / f"{name}.h5", name, seed=k)
    return root


@pytest.fixture(scope="module")
def past_run(driving, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "past"
    invoke(
        "fit", "--data", driving, "--model", "prednet", "--out", out, "epochs=1", "iterations=3",
        "num_workers=0", "progress=false", "val_windows=1", f"model_kwargs={toml_value(TINY_PAST)}",
    )  # fmt: skip
    return out


def test_a_past_motion_model_trains_and_scores_from_the_shards_poses(past_run, driving, tmp_path):
    model, info = load_trained(past_run)
    assert model.condition == "ego_past" and info["model_kwargs"]["condition"] == "ego_past"
    invoke("evaluate", "--checkpoint", past_run, "--data", driving, "--out", tmp_path / "r", "--horizon", 5)
    meta = json.loads((tmp_path / "r" / "metrics.json").read_text())["meta"]
    assert meta["models"]["prednet"]["training_horizon"]["mse"]["n"] >= 1
    # predict feeds it the same motion: its windows are the model's forward on the shard's poses
    invoke("predict", "--checkpoint", past_run, "--input", driving / "2011_09_26_drive_0015_sync.h5",
           "--out", tmp_path / "p.h5", "--n-context", 4, "--horizon", 3)  # fmt: skip
    with Shard(driving / "2011_09_26_drive_0015_sync.h5") as source, Shard(tmp_path / "p.h5") as predicted:
        context = torch.from_numpy(source.grids(0, 4))[None]
        motion = ego_motion(torch.from_numpy(source.poses[:7])[None], 1.0)
        expected = rollout(model, context, 3, ego_motion=motion)[0].clamp(0, 1).numpy()
        got = dequantize_masses(predicted.masses(0, 3))
    np.testing.assert_allclose(got, expected, atol=1 / 255 + 1e-6)


def test_online_prediction_takes_each_grids_pose(past_run, driving, tmp_path):
    model, info = load_trained(past_run)
    with Shard(driving / "2011_09_26_drive_0015_sync.h5") as source:
        masses, poses = source.masses(0, 6), source.poses[:6]
        grids = torch.from_numpy(source.grids(0, 6))[None]
    online = OnlinePredictor(model, "prednet", 2, resolution_m=1.0)
    out = [online(masses[t], poses[t]) for t in range(6)]
    motion = ego_motion(torch.from_numpy(poses)[None], 1.0)
    with torch.no_grad():
        expected = model(
            torch.cat([grids, grids[:, -1:].expand(1, 2, -1, -1, -1)], 1),
            6,
            ego_motion=torch.cat([motion, motion[:, -1:].expand(1, 2, 3)], 1),
        )[0, 6:]
    np.testing.assert_allclose(out[-1], expected.clamp(0, 1).numpy(), atol=1e-6)
    with pytest.raises(Exception, match="give every grid's pose"):
        OnlinePredictor(model, "prednet", 2)(masses[0])
    plan = {**info["model_kwargs"], "condition": "ego_plan"}
    import models

    with pytest.raises(Exception, match="needs the planned ego motion"):
        OnlinePredictor(models.build("prednet", **plan), "prednet", 2)
    invoke("predict", "--checkpoint", past_run, "--input", driving / "2011_09_26_drive_0015_sync.h5",
           "--out", tmp_path / "online.h5", "--online", "--horizon", 2, "--no-compile")  # fmt: skip
    with Shard(tmp_path / "online.h5") as predicted:
        np.testing.assert_allclose(dequantize_masses(predicted.masses(10, 12)), out[5], atol=1 / 255 + 1e-6)


def test_evaluate_strides_and_native_resolution(driving, tmp_path):
    pooled = tmp_path / "pooled"
    invoke(
        "fit", "--data", driving, "--model", "prednet", "--out", pooled, "epochs=1", "iterations=2", "pool=2",
        "num_workers=0", "progress=false", "val_windows=1", f"model_kwargs={toml_value(TINY_PAST)}",
    )  # fmt: skip
    for stride, expected in ((None, 2), (5, 4)):  # the test drive's 30 frames, windows of 5 + 10 frames
        extra = [] if stride is None else ["--stride", stride]
        out = tmp_path / f"s{stride}"
        invoke("evaluate", "--checkpoint", pooled, "--data", driving, "--out", out, "--horizon", 10, *extra)
        meta = json.loads((out / "metrics.json").read_text())["meta"]
        assert meta["n_windows"] == expected and meta["grid_size"] == SIZE // 2
    # windows of 15 frames every 5 share frames with 2 neighbours: 2 of the 4 count as separate, and the
    # intervals say so (wider than the plain t interval of the same values)
    assert (meta["overlap_lag"], meta["separate_windows"], len(meta["window_logs"])) == (2, 2, 4)
    table = invoke("compare", out).stdout
    assert "**Overlapping windows**: 4 windows, one every 5 frames" in table and "only 2 count" in table
    mse = meta["models"]["persistence"]["per_window"]["mse_train"]
    assert meta["models"]["persistence"]["training_horizon"]["mse"]["ci95"] > mean_ci95(mse)[1]
    assert "Overlapping" not in invoke("compare", tmp_path / "sNone").stdout
    native = tmp_path / "native"
    invoke("evaluate", "--checkpoint", pooled, "--data", driving, "--out", native, "--horizon", 10,
           "--resolution", "native")  # fmt: skip
    meta = json.loads((native / "metrics.json").read_text())["meta"]
    assert meta["grid_size"] == SIZE and meta["resolution"] == "native" and meta["cell_m"] == 1.0
    # the model's own MSE at native resolution is that of its pooled prediction upsampled cell by cell
    model, _ = load_trained(pooled)
    with Shard(driving / "2011_09_26_drive_0015_sync.h5") as source:
        fine = source.grids(0, 15)
        poses = torch.from_numpy(source.poses[:15])[None]
    with torch.no_grad():
        coarse = model(torch.from_numpy(coarsen(fine, 2))[None], 5, ego_motion=ego_motion(poses, 2.0))[0, 5:]
    up = coarse.clamp(0, 1).repeat_interleave(2, -2).repeat_interleave(2, -1).numpy()
    p_pred = up[:, 0] + 0.5 * (1 - up[:, 0] - up[:, 1])
    p_true = fine[5:, 0] + 0.5 * (1 - fine[5:, 0] - fine[5:, 1])
    stored = meta["models"]["prednet"]["per_window"]["mse_last"]
    assert stored[0] == pytest.approx(float(((p_pred[-1] - p_true[-1]) ** 2).mean()), rel=1e-5)
    invoke("evaluate", "--checkpoint", pooled, "--data", driving, "--stride", 0, code=2)
    invoke("evaluate", "--checkpoint", pooled, "--data", driving, "--resolution", "fine", code=2)
    # a table of the 8² and the 16² reports says so and never pairs across them
    table = compare([tmp_path / "sNone", native])
    assert "Scored at different grid sizes (8², 16²)" in table
    assert "prednet (sNone) @ 8²" in table and "*persistence (native) @ 16²*" in table
    assert table.count("paired over the same windows") == 2


def test_fit_init_starts_from_a_checkpoint_and_refuses_another_model(past_run, driving, tmp_path):
    start, _ = load_trained(past_run)
    out = tmp_path / "tuned"
    invoke("fit", "--data", driving, "--init", past_run, "--out", out, "epochs=1", "iterations=1",
           "num_workers=0", "progress=false", "val_windows=1", "t1_lr=1e-12", "t5_lr=1e-12")  # fmt: skip
    tuned, info = load_trained(out)
    assert info["model_kwargs"]["condition"] == "ego_past"  # taken from the checkpoint, not the preset
    for (name, a), b in zip(start.state_dict().items(), tuned.state_dict().values(), strict=True):
        assert torch.allclose(a, b, atol=1e-6), name
    result = invoke("fit", "--data", driving, "--init", past_run, "--out", tmp_path / "x",
                    "model_kwargs.stack_sizes=[2, 4, 16]", "progress=false", code=2)  # fmt: skip
    assert "leave out --model, --preset and model_kwargs" in result.output
    result = invoke("fit", "--data", driving, "--init", past_run, "--model", "convlstm",
                    "--out", tmp_path / "y", code=2)  # fmt: skip
    assert "holds prednet, not --model convlstm" in result.output
    invoke("fit", "--out", past_run, "--resume", "--init", past_run, code=2)


def test_the_packaged_names_resolve_unless_a_path_of_that_name_exists(tmp_path, monkeypatch):
    assert resolve_checkpoint("pretrained") == PRETRAINED_DIR / PRETRAINED["pretrained"]
    monkeypatch.chdir(tmp_path)
    (tmp_path / "pretrained").mkdir()
    assert str(resolve_checkpoint("pretrained")) == "pretrained"


@pytest.mark.parametrize("name", sorted(PRETRAINED))
def test_the_packaged_checkpoints_load_and_predict(name):
    path = resolve_checkpoint(name)
    assert path.exists() and path.stat().st_size < 8 * 2**20, f"{path}: shipped with the package, a few MB"
    assert path.with_suffix(".md").exists(), "every packaged checkpoint has its model card"
    model, info = load_trained(name)
    assert info["model_name"] == "prednet" and info["config"]["pool"] == 2
    assert model.condition == ("ego_plan" if name.endswith("plan") else "ego_past")
    frames = torch.zeros(1, 8, 2, 64, 64)
    frames[:, :, 1] = 0.9
    with torch.no_grad():
        out = model(frames, 5, ego_motion=torch.zeros(1, 8, 3))
    assert out.min() >= 0 and (out.sum(2) <= 1 + 1e-6).all() and math.isfinite(float(out.sum()))


def test_stream_and_predict_run_the_pretrained_model_on_a_users_log(tmp_path):
    """Nothing trained first: a KITTI drive (with its own poses) streams and predicts with `pretrained`."""
    from gridgen.cli import app as gridgen_app
    from gridgen.convert import ConvertOptions, convert
    from gridgen.synth import synthesize_kitti

    (log,) = synthesize_kitti(tmp_path / "logs", drives=1, frames=8, seed=4)
    args = ["stream", str(log), "--checkpoint", "pretrained", "--rate", "0", "--horizon", "3", "--no-compile"]
    done = runner.invoke(gridgen_app, [*args, "--out", str(tmp_path / "live.mcap"), "--json"])
    assert done.exit_code == 0, done.output
    summary = json.loads(done.stdout)
    assert summary["sweeps"] == 8 and (tmp_path / "live.mcap").stat().st_size > 10_000
    assert summary["path"]["compiled"] is False and summary["path"]["device"] == "cpu"
    (result,) = convert([log], ConvertOptions(output=tmp_path / "shards"), progress=False)
    invoke("predict", "--checkpoint", "pretrained", "--input", result.shard, "--out", tmp_path / "p.h5",
           "--horizon", 3)  # fmt: skip
    with Shard(tmp_path / "p.h5") as predicted:
        assert predicted.config.grid.size == 64 and len(predicted) == 6  # windows from frames 0 and 3
    plan = invoke("predict", "--checkpoint", "pretrained-plan", "--input", result.shard, "--out",
                  tmp_path / "o.h5", "--online", code=2)  # fmt: skip
    assert "needs the planned ego motion" in plan.output
