"""``gridgen stream`` and ``train-models predict --online``: streamed grids are ``gridgen convert``'s shard,
online predictions are the offline online mode's frame for frame, every option of the command does what it
says, and the live server speaks the Foxglove protocol to a real WebSocket client on 127.0.0.1."""

from __future__ import annotations

import asyncio
import json
import socket
import sys
import threading

import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from pipelines_fixtures import save_tiny_prednet
from typer.testing import CliRunner

from gridgen.cli import app as gridgen_app
from gridgen.convert import ConvertOptions, convert
from gridgen.presets import load_config
from gridgen.shards import Shard, dequantize_masses, quantize_masses
from models.fast_path import cpu_isa, native_bf16
from models.layers import GATE_ORDER
from pipelines.cli import app as train_app
from pipelines.predict import predict_shard
from pipelines.stream import StreamOptions, stream

FRAMES = 12
HORIZON = 3


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """One synthetic KITTI drive, its shard from `gridgen convert`, and a small cpu-style checkpoint
    (PredNet on grids pooled 2×, evidential head with motion and blend, weights perturbed so it moves)."""
    from gridgen.synth import synthesize_kitti

    root = tmp_path_factory.mktemp("stream")
    synthesize_kitti(root / "logs", drives=1, frames=FRAMES, seed=3, world="classic")
    log = next(p for p in (root / "logs").rglob("*_drive_*_sync") if p.is_dir())
    (result,) = convert([log], ConvertOptions(output=root / "shards"), progress=False)
    checkpoint = save_tiny_prednet(root / "run" / "best.pt", jitter=0.05)
    return {"log": log, "shard": result.shard, "run": checkpoint.parent, "root": root}


@pytest.fixture(autouse=True)
def one_thread(one_torch_thread):
    """Every test here on one torch thread."""


def run_stream(drive, tmp_path, **kw):
    sweeps = []
    given = {"rate": 0.0, "horizon": HORIZON, "out": tmp_path / "s.mcap", "compile": False}
    options = StreamOptions(**(given | kw))
    report = stream(drive["log"], drive["run"], options, on_sweep=sweeps.append)
    return report, sweeps


def test_streamed_grids_are_converts_and_predictions_the_offline_online_mode(drive, tmp_path):
    report, sweeps = run_stream(drive, tmp_path)
    shard = Shard(drive["shard"])
    assert report.sweeps == len(shard) == FRAMES and report.dropped == 0
    assert np.array_equal(np.stack([s.masses for s in sweeps]), shard.masses())
    assert [s.t_ns for s in sweeps] == shard.timestamps_ns.tolist()
    assert np.array_equal(np.stack([s.grid_pose for s in sweeps]), shard.poses)
    offline = Shard(
        predict_shard(
            drive["run"], drive["shard"], tmp_path / "p.h5", horizon=HORIZON, online=True, compile=False
        )
    )
    assert offline.attrs["prediction_online"] and int(offline.attrs["grid_size"]) == 64
    assert offline.attrs["source_frame"].tolist() == [
        t + 1 + j for t in range(FRAMES) for j in range(HORIZON)
    ]
    stored = offline.masses().reshape(FRAMES, HORIZON, 2, 64, 64)
    for sweep, expected in zip(sweeps, stored, strict=True):
        online = np.stack([quantize_masses(m[0], m[1]) for m in sweep.predictions])
        assert np.array_equal(online, expected), f"sweep {sweep.index}"
    assert sweeps[-1].predictions.std() > 0 and not np.array_equal(
        sweeps[1].predictions, sweeps[2].predictions
    )


def test_the_online_mode_is_the_windowed_forward_with_a_growing_context(drive, tmp_path):
    """Frame for frame, carrying the state equals re-running forward over frames 0 … t (the model's own)."""
    from pipelines.checkpoint import load_trained
    from pipelines.data import model_masses
    from pipelines.predict import rollout

    offline = Shard(
        predict_shard(
            drive["run"], drive["shard"], tmp_path / "p.h5", horizon=HORIZON, online=True, compile=False
        )
    )
    model, _ = load_trained(drive["run"])
    grids = torch.from_numpy(dequantize_masses(model_masses(Shard(drive["shard"]).masses(), 2)))
    stored = offline.masses().reshape(FRAMES, HORIZON, 2, 64, 64)
    for t in (0, 5, FRAMES - 1):
        expected = rollout(model, grids[None, : t + 1], HORIZON)[0].clamp(0, 1).numpy()
        assert np.array_equal(np.stack([quantize_masses(m[0], m[1]) for m in expected]), stored[t])


def test_the_mcap_holds_the_exports_topics(drive, tmp_path):
    report, _ = run_stream(drive, tmp_path)
    with open(report.out, "rb") as fh:
        counts: dict[str, int] = {}
        schemas = {}
        for schema, channel, _ in make_reader(fh).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
    horizons = {f"/prediction/prednet/h{j:02d}" for j in range(1, HORIZON + 1)}
    assert set(counts) == {"/tf", "/grid/m_o", "/grid/m_f", "/grid/p"} | horizons
    assert all(n == FRAMES for n in counts.values())
    assert schemas["/grid/p"] == "foxglove.Grid" and schemas["/tf"] == "foxglove.FrameTransform"


@pytest.mark.parametrize("policy", ["drop", "queue"])
def test_the_rate_and_the_policy(drive, tmp_path, policy):
    """At 200× the recorded rate (0.5 ms between sweeps) sweeps arrive while others are processed."""
    report, sweeps = run_stream(drive, tmp_path, rate=200.0, policy=policy)
    assert report.sweeps + report.dropped == FRAMES
    if policy == "drop":
        assert report.dropped > 0 and [s.index for s in sweeps][0] == 0
    else:
        assert report.dropped == 0
        waits = [s.end_to_end_ms - s.grid_ms - s.predict_ms for s in sweeps]
        assert waits[-1] > waits[0]  # queued sweeps wait their turn, and the latency says so


def test_the_recorded_rate_paces_the_replay(drive, tmp_path):
    report, _ = run_stream(drive, tmp_path, rate=2.0, policy="queue")  # 11 periods of 0.1 s at 2×: 0.55 s
    assert report.seconds >= 0.55 and report.dropped == 0 and report.sweeps == FRAMES


def cli(*args: str):
    """``gridgen stream ARGS``, eager unless ARGS say how to compile (the default compiles: 15-30 s)."""
    chosen = {"--compile", "--no-compile", "--default-path"} & set(args)
    args = tuple(a for a in args if a != "--default-path")
    return CliRunner().invoke(gridgen_app, ["stream", *args, *([] if chosen else ["--no-compile"])])


def test_a_cut_sweep_is_skipped_and_reported_as_convert_reports_it(drive, tmp_path):
    import shutil

    shutil.copytree(drive["log"].parent, tmp_path / "day")  # the drive and its day's calibration
    log = tmp_path / "day" / drive["log"].name
    cut = sorted((log / "velodyne_points" / "data").glob("*.bin"))[4]
    cut.write_bytes(cut.read_bytes()[:1001])
    base = [str(log), "--checkpoint", str(drive["run"]), "--rate", "0", "--horizon", "2"]
    line = f"{cut} frame 4: size 1001 bytes is not a multiple of 16 (truncated sweep?)"
    done = cli(*base, "--out", str(tmp_path / "a.mcap"), "--json")
    assert done.exit_code == 0, done.output
    summary = json.loads(done.stdout)
    assert summary["skipped"] == 1 and summary["skipped_sweeps"] == [line]
    assert summary["sweeps"] == FRAMES - 1
    converted = CliRunner().invoke(gridgen_app, ["convert", str(log), "--output", str(tmp_path / "s")])
    text = cli(*base, "--out", str(tmp_path / "b.mcap"), "-q")
    assert (
        text.exit_code == 0 and f"skipped  {line}" in text.output and f"skipped  {line}" in converted.output
    )


def quiet_stderr(base: list[str], tmp_path) -> str:
    """What ``stream -q`` prints to stderr (nothing, unless a sweep was skipped)."""
    return cli(*base, "--out", str(tmp_path / "q.mcap"), "-q").stderr


def test_the_command_prints_json_and_a_summary(drive, tmp_path):
    base = [str(drive["log"]), "--checkpoint", str(drive["run"]), "--rate", "0", "--horizon", "2"]
    done = cli(*base, "--out", str(tmp_path / "a.mcap"), "--json")
    assert done.exit_code == 0, done.output
    summary = json.loads(done.stdout)
    timings = {"grid_ms", "predict_ms", "end_to_end_ms"}
    assert set(summary) == timings | {"sweeps", "dropped", "skipped", "skipped_sweeps", "path"}
    assert summary["path"] == {"device": "cpu", "isa": cpu_isa(), "compiled": False, "bf16": native_bf16(),
                               "notes": []}  # fmt: skip
    assert summary["sweeps"] == FRAMES and summary["dropped"] == summary["skipped"] == 0
    assert all(0 < summary[k]["p50"] <= summary[k]["p99"] for k in ("grid_ms", "predict_ms", "end_to_end_ms"))
    assert summary["end_to_end_ms"]["p50"] >= summary["predict_ms"]["p50"]
    text = cli(*base, "--out", str(tmp_path / "b.mcap"), "--policy", "queue")
    assert text.exit_code == 0 and "end_to_end_ms" in text.stdout and "wrote" in text.stdout
    assert f"path: cpu ({cpu_isa()}), eager, " in text.stderr and "path" not in quiet_stderr(base, tmp_path)
    quiet = cli(*base, "--out", str(tmp_path / "c.mcap"), "-q")
    assert quiet.exit_code == 0 and quiet.stdout == "" and (tmp_path / "c.mcap").stat().st_size > 1000


def test_a_chain_slower_than_the_sensor_says_so_and_what_to_try(drive, tmp_path):
    """The hint compares the end-to-end p99 with the log's sweep period (0.1 s here) and names what the
    path that ran left out: the compile (given away with --no-compile, or missing its compiler), native
    bf16 turned off with fp32, and always a shorter --horizon; a chain that keeps up prints none."""
    from models.fast_path import StepPath
    from pipelines.stream import StreamReport, keep_up_hint

    report, _ = run_stream(drive, tmp_path)
    assert report.period_ms == 100.0  # the log's own sweep period
    fast = StreamReport(model="prednet", period_ms=100.0)
    fast.timings["end_to_end_ms"] = [40.0] * 99 + [99.0]
    assert keep_up_hint(fast, StreamOptions(out=tmp_path / "s.mcap")) is None

    def slow(compiled: bool) -> StreamReport:
        path = StepPath("cpu", "AVX2", compiled=compiled, bf16=False)
        made = StreamReport(model="prednet", period_ms=100.0, path=path)
        made.timings["end_to_end_ms"] = [90.0] * 95 + [150.0] * 5
        return made

    eager = keep_up_hint(slow(False), StreamOptions(out=tmp_path / "s.mcap", compile=False))
    assert eager == (
        "end-to-end p99 150 ms is longer than the sensor's 100 ms period: live, sweeps would be dropped; "
        "try without --no-compile or a shorter --horizon (see the README)"
    )
    no_compiler = keep_up_hint(slow(False), StreamOptions(out=tmp_path / "s.mcap"))
    assert "try a C++ compiler on PATH (the step then compiles) or a shorter --horizon" in no_compiler
    failed = slow(False)  # a compiler is there, but the default compile failed: no advice to install one
    failed.path = StepPath("cpu", "AVX2", compiled=True, bf16=False).as_eager("compiling the step failed: x")
    hint = keep_up_hint(failed, StreamOptions(out=tmp_path / "s.mcap"))
    assert "a step that compiles (the compile failed here, see the path line)" in hint and "C++" not in hint
    compiled = keep_up_hint(slow(True), StreamOptions(out=tmp_path / "s.mcap"))
    native = "--precision auto or " if native_bf16() else ""  # fp32 where bf16 is native
    assert compiled.endswith(f"dropped; try {native}a shorter --horizon (see the README)")


def test_the_grid_configuration_options_are_converts(drive, tmp_path):
    """--config, --set and --preset give the grids `gridgen convert` makes with the same options."""
    from test_export import grid_array, read_mcap

    (tmp_path / "grid.toml").write_text("[masses]\noccupied = 0.8\n")
    config = load_config(tmp_path / "grid.toml", {"masses.free": 0.7})
    options = ConvertOptions(output=tmp_path / "shards", config=config)
    (expected,) = convert([drive["log"]], options, progress=False)
    masses = dequantize_masses(Shard(expected.shard).masses())
    assert not np.array_equal(masses, dequantize_masses(Shard(drive["shard"]).masses()))
    base = [str(drive["log"]), "--checkpoint", str(drive["run"]), "--rate", "0", "--horizon", "1", "-q"]
    grid = ["--config", str(tmp_path / "grid.toml"), "--set", "masses.free=0.7"]
    done = cli(*base, "--out", str(tmp_path / "s.mcap"), *grid)
    assert done.exit_code == 0, done.output
    _, messages = read_mcap(tmp_path / "s.mcap", ["/grid/m_o", "/grid/m_f"])
    for channel, topic in enumerate(("m_o", "m_f")):
        streamed = np.stack([grid_array(g, topic) for _, g in messages[f"/grid/{topic}"]])
        np.testing.assert_array_equal(streamed, masses[:, channel])
    reference = cli(*base, "--out", str(tmp_path / "r.mcap"), "--preset", "reference")
    assert reference.exit_code == 0, reference.output
    bad = cli(*base, "--out", str(tmp_path / "b.mcap"), "--set", "masses.occupied=2")
    assert bad.exit_code == 2 and "masses.occupied" in bad.output and "Traceback" not in bad.output


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["--rate", "-1"], 2, "--rate must be >= 0"),
        (["--rate", "nan"], 2, "--rate must be >= 0 (0: as fast as possible), got nan"),
        (["--rate", "inf"], 2, "--rate must be >= 0"),
        (["--nominal-rate", "0", "--out", "x.mcap"], 2, "--nominal-rate must be a rate in Hz > 0, got 0.0"),
        (["--horizon", "0"], 2, "--horizon must be >= 1"),
        (["--policy", "wait"], 2, "--policy must be one of drop, queue"),
        (["--port", "70000", "--serve"], 2, "--port must be in"),
        ([], 2, "nothing to publish to"),
        (["--out", "x.txt"], 2, "must be an .mcap file"),
    ],
)
def test_refused_options_are_one_line(drive, args, code, message):
    done = cli(str(drive["log"]), "--checkpoint", str(drive["run"]), *args)
    assert done.exit_code == code and message in done.output and "Traceback" not in done.output


def test_unusable_inputs_are_one_line(drive, tmp_path):
    missing = cli(str(tmp_path / "none"), "--checkpoint", str(drive["run"]), "-o", str(tmp_path / "x.mcap"))
    assert missing.exit_code == 1 and "no such file" in missing.output
    ego = tmp_path / "ego.pt"
    torch.save(
        {"model_name": "ego_persistence", "model_kwargs": {}, "model": {}, "gate_order": GATE_ORDER}, ego
    )
    refused = cli(str(drive["log"]), "--checkpoint", str(ego), "-o", str(tmp_path / "x.mcap"))
    assert refused.exit_code == 2 and "ego_persistence cannot predict online" in refused.output
    wrong = tmp_path / "wrong.pt"
    state = torch.load(drive["run"] / "best.pt", weights_only=False)
    torch.save({**state, "config": {**state["config"], "pool": 1}}, wrong)  # 128² grids for a 64² model
    sized = cli(str(drive["log"]), "--checkpoint", str(wrong), "-o", str(tmp_path / "x.mcap"))
    assert sized.exit_code == 2 and "cannot take these 128² grids" in sized.output


def test_a_missing_torch_extra_is_one_line(drive, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)
    done = cli(str(drive["log"]), "--checkpoint", str(drive["run"]), "--serve")
    assert done.exit_code == 1 and "needs the torch extra" in done.output


def test_train_models_predict_online_refuses_window_options(drive, tmp_path):
    args = [
        "predict",
        "--checkpoint",
        str(drive["run"]),
        "--input",
        drive["shard"],
        "--out",
        str(tmp_path / "p.h5"),
    ]
    done = CliRunner().invoke(train_app, [*args, "--online", "--stride", "2"])
    assert done.exit_code == 2 and "--online carries the state" in done.output
    done = CliRunner().invoke(train_app, [*args, "--online", "--horizon", "2", "--no-compile"])
    assert done.exit_code == 0 and len(Shard(tmp_path / "p.h5")) == FRAMES * 2


@pytest.mark.parametrize("mode", [["--online", "--no-compile"], ["--stride", "1", "--horizon", "3"], []])
def test_the_prediction_shards_pass_inspect_verify(drive, tmp_path, mode):
    """Online and overlapping windows repeat times by design: --verify checks time within each window."""
    out = tmp_path / "p.h5"
    args = ["predict", "--checkpoint", str(drive["run"]), "--input", drive["shard"], "--out", str(out)]
    assert CliRunner().invoke(train_app, [*args, *mode]).exit_code == 0
    checked = CliRunner().invoke(gridgen_app, ["inspect", str(out), "--verify"])
    assert checked.exit_code == 0 and f"{out}: ok" in checked.output, checked.output


def test_verify_finds_time_running_backwards_inside_a_prediction_window(drive, tmp_path):
    from gridgen.shards import ShardWriter

    source = Shard(drive["shard"])
    out = tmp_path / "p.h5"
    attrs = {"prediction": True, "prediction_horizon": 2, "window_starts": [0, 1]}
    with ShardWriter(
        out, source.config, log_name="p", source_format="prediction", source_path="x", attrs=attrs
    ) as w:
        for t in (10, 20, 30, 25):
            w.append(*dequantize_masses(source.masses(0, 1)[0]), t, np.eye(4))
    checked = CliRunner().invoke(gridgen_app, ["inspect", str(out), "--verify"])
    assert checked.exit_code == 1 and "frame 3: timestamps do not increase within window 1" in checked.output


def test_compile_gives_the_eager_predictions_on_both_commands(drive, tmp_path, monkeypatch):
    """Without flags ``gridgen stream`` compiles (a C++ compiler is on PATH here) and says so before the first
    sweep; it publishes, and ``predict --online --compile`` stores, what the eager step does (to float
    rounding: the stored uint8 masses within one step). A missing C++ compiler: an explicit --compile is
    refused in one line, the default runs eager and says why; --compile/--no-compile without --online are
    refused."""
    from test_export import grid_array, read_mcap

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    topics = [f"/prediction/prednet/h{j:02d}" for j in range(1, HORIZON + 1)]
    base = [str(drive["log"]), "--checkpoint", str(drive["run"]), "--rate", "0", "--horizon", str(HORIZON)]
    published = []
    for name, flags in (("eager", ["-q", "--no-compile"]), ("default", ["--default-path"])):
        done = cli(*base, "--out", str(tmp_path / f"{name}.mcap"), *flags)
        assert done.exit_code == 0, done.output
        _, messages = read_mcap(tmp_path / f"{name}.mcap", topics)
        published.append(np.stack([[grid_array(g, "m_o") for _, g in messages[t]] for t in topics]))
    assert published[0].std() > 0
    np.testing.assert_allclose(published[1], published[0], atol=1e-4)
    assert any(line.startswith("path: cpu (") and ", compiled, " in line for line in done.output.splitlines())
    assert any((tmp_path / "inductor").rglob("*")), "compiled graphs are kept in the cache folder"

    args = ["predict", "--checkpoint", str(drive["run"]), "--input", drive["shard"], "--online"]
    args += ["--horizon", str(HORIZON)]
    eager = Shard(
        predict_shard(
            drive["run"], drive["shard"], tmp_path / "e.h5", horizon=HORIZON, online=True, compile=False
        )
    )
    done = CliRunner().invoke(train_app, [*args, "--out", str(tmp_path / "c.h5"), "--compile"])
    assert done.exit_code == 0, done.output
    assert ", compiled, " in done.output, done.output
    difference = Shard(tmp_path / "c.h5").masses().astype(int) - eager.masses().astype(int)
    assert np.abs(difference).max() <= 1 and (difference == 0).mean() > 0.99

    for flag in ("--compile", "--no-compile"):
        windowed = CliRunner().invoke(train_app, [*args[:-3], "--out", str(tmp_path / "w.h5"), flag])
        assert windowed.exit_code == 2 and f"{flag} applies to the step that --online runs" in windowed.output
    monkeypatch.setenv("CXX", "no-such-compiler")
    missing = cli(*base, "--out", str(tmp_path / "x.mcap"), "--compile")
    assert missing.exit_code == 2 and "Traceback" not in missing.output
    assert "--compile: model prednet: compiling for the CPU needs a C++ compiler" in missing.output
    assert "CXX=no-such-compiler" in missing.output and not (tmp_path / "x.mcap").exists()
    fallback = cli(*base, "--out", str(tmp_path / "y.mcap"), "--default-path")
    assert fallback.exit_code == 0, fallback.output
    assert (
        ", eager, " in fallback.output
        and "eager: compiling for the CPU needs a C++ compiler" in fallback.output
    )


def test_bf16_streams_what_bf16_online_prediction_stores(drive, tmp_path):
    """``--precision bf16`` on both commands: the same bfloat16 predictions frame for frame, near the
    float32 ones; on a CPU without native bfloat16 it runs and says it will be slower. A --precision
    without --online, or one that is not auto/fp32/bf16, is refused."""
    from test_export import grid_array, read_mcap

    topics = [f"/prediction/prednet/h{j:02d}" for j in range(1, HORIZON + 1)]
    base = [str(drive["log"]), "--checkpoint", str(drive["run"]), "--rate", "0", "--horizon", str(HORIZON)]
    done = cli(*base, "--out", str(tmp_path / "b.mcap"), "--precision", "bf16")
    assert done.exit_code == 0, done.output
    assert "eager, bfloat16" in done.output
    assert ("bfloat16 is emulated" in done.output) == (not native_bf16()), done.output
    _, messages = read_mcap(tmp_path / "b.mcap", topics)
    streamed = np.stack([[grid_array(g, "m_o") for _, g in messages[t]] for t in topics], axis=1)
    plain = ["predict", "--checkpoint", str(drive["run"]), "--input", drive["shard"]]
    args = [*plain, "--online", "--no-compile", "--precision", "bf16"]
    done = CliRunner().invoke(train_app, [*args, "--horizon", str(HORIZON), "--out", str(tmp_path / "b.h5")])
    assert done.exit_code == 0, done.output
    stored = Shard(tmp_path / "b.h5").masses().reshape(FRAMES, HORIZON, 2, 64, 64)
    np.testing.assert_array_equal(np.rint(np.clip(streamed, 0, 1) * 255), stored[:, :, 0])
    exact = predict_shard(
        drive["run"], drive["shard"], tmp_path / "f.h5", horizon=HORIZON, online=True, compile=False
    )
    difference = np.abs(Shard(exact).masses().astype(int) - Shard(tmp_path / "b.h5").masses().astype(int))
    assert 0 < difference.mean() < 3  # of 255: bfloat16 keeps 8 bits of mantissa
    windowed = CliRunner().invoke(train_app, [*plain, "--precision", "bf16", "--out", str(tmp_path / "w.h5")])
    assert windowed.exit_code == 2 and "--precision applies to the step that --online runs" in windowed.output
    streamed_fp16 = cli(*base, "--out", str(tmp_path / "z.mcap"), "--precision", "fp16")
    stored_fp16 = CliRunner().invoke(train_app, [*args[:-1], "fp16", "--out", str(tmp_path / "z.h5")])
    for command in (streamed_fp16, stored_fp16):
        assert (
            command.exit_code == 2
            and "--precision must be one of auto, fp32, bf16, got 'fp16'" in command.output
        )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def watch(port: int, seen: dict) -> None:
    """Connect with Foxglove's subprotocol, read the advertised channels, subscribe to /grid/p and wait
    for one binary message (opcode 1: message data)."""
    import websockets

    for _ in range(200):
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
            break
        except OSError:
            await asyncio.sleep(0.05)
    async with ws:
        seen["subprotocol"] = ws.subprotocol
        channels: dict[str, dict] = {}
        while "/grid/p" not in channels:
            message = json.loads(await asyncio.wait_for(ws.recv(), 30))
            if message.get("op") == "serverInfo":
                seen["server"] = message["name"]
            if message.get("op") == "advertise":
                channels.update({c["topic"]: c for c in message["channels"]})
        seen["channels"] = channels
        grid = channels["/grid/p"]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": grid["id"]}]}))
        while True:
            data = await asyncio.wait_for(ws.recv(), 30)
            if isinstance(data, bytes) and data[0] == 1:
                seen["message"] = data
                return


def test_the_live_server_speaks_foxglove_to_a_websocket_client(drive, tmp_path):
    port = free_port()
    seen: dict = {}
    client = threading.Thread(target=lambda: asyncio.run(watch(port, seen)))
    client.start()
    done = cli(str(drive["log"]), "--checkpoint", str(drive["run"]), "--serve", "--host", "127.0.0.1",
               "--port", str(port), "--rate", "0.5", "--horizon", "2", "-q")  # fmt: skip
    client.join(60)
    assert done.exit_code == 0, done.output
    assert seen["subprotocol"] == "foxglove.sdk.v1" and seen["server"] == "gridgen stream"
    assert {"/tf", "/grid/p", "/grid/m_o", "/grid/m_f"} <= set(seen["channels"])
    assert seen["channels"]["/grid/p"]["schemaName"] == "foxglove.Grid"
    message = seen["message"]
    assert int.from_bytes(message[1:5], "little") == 7  # our subscription id, then the log time and the Grid
    assert len(message) > 64 * 64 * 4


def test_serving_beyond_loopback_warns_that_the_server_is_unauthenticated(drive):
    done = cli(str(drive["log"]), "--checkpoint", str(drive["run"]), "--serve", "--host", "0.0.0.0",
               "--port", "0", "--rate", "0", "--horizon", "1")  # fmt: skip
    assert done.exit_code == 0, done.output
    assert "warning: --host 0.0.0.0 is not a loopback address" in done.stderr
    assert "no authentication" in done.stderr
    local = cli(str(drive["log"]), "--checkpoint", str(drive["run"]), "--serve", "--port", "0",
                "--rate", "0", "--horizon", "1")  # fmt: skip
    assert local.exit_code == 0 and "warning" not in local.stderr


def test_a_log_without_poses_or_timestamps_streams_with_icp_poses_at_a_nominal_rate(drive, tmp_path):
    """--poses and --nominal-rate as for `gridgen convert`: a partial KITTI download (no oxts, no timestamps)
    is refused naming what is missing, and streams with ICP poses at 10 Hz."""
    import shutil

    log = tmp_path / "2000_01_01" / drive["log"].name
    shutil.copytree(drive["log"], log)
    shutil.rmtree(log / "oxts")
    for stamps in log.glob("velodyne_points/timestamps*.txt"):
        stamps.unlink()
    out = tmp_path / "x.mcap"
    base = [str(log), "--checkpoint", str(drive["run"]), "--rate", "0", "--out", str(out)]
    refused = cli(*base)
    assert refused.exit_code == 1 and str(log) in refused.output
    assert len(refused.output.strip().splitlines()) == 1 and not out.exists()
    done = cli(*base, "--poses", "icp", "--nominal-rate", "10", "--json")
    assert done.exit_code == 0, done.output
    assert json.loads(done.stdout)["sweeps"] == FRAMES and out.exists()
