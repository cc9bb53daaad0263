"""Argoverse 2 logs (``av2``): the reader agrees with the official ``av2`` devkit on points, poses and cuboids
(synthetic logs from ``gridgen synth --format av2`` and the real excerpt of ../shared/data), the logs
convert to verified shards whose grids show the scene, export and stream, and a bad file is one line
naming it while everything else still converts."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest
from typer.testing import CliRunner

from conftest import shared_data
from gridgen.cli import app
from gridgen.errors import ReaderError
from gridgen.shard_info import verify
from gridgen.shards import Shard, find_shards
from gridgen.sources import find_logs
from gridgen.sources.av2 import CATEGORIES, Av2Log
from gridgen.synth.av2_writer import Av2LogWriter, log_id, synthesize_av2
from gridgen.synth.drive import simulate_drive

REAL_LOG = ("av2", "sensor", "val", "7fab2350-7eaf-3b7e-a39d-6937a4c1bede")
REAL_SWEEPS = {315966265259836000: 99229, 315966265360032000: 99466}
FRAMES = 4
runner = CliRunner()


def run(*args: object, code: int = 0):
    """``gridgen ARGS`` through the CLI, its exit status checked, never a traceback."""
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == code, result.output + repr(result.exception)
    assert "Traceback" not in result.output
    return result


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """Two synthetic AV2 logs of the varied world (4 sweeps each; read-only)."""
    root = tmp_path_factory.mktemp("av2_synth")
    synthesize_av2(root, drives=2, frames=FRAMES, seed=3)
    return root


@pytest.fixture
def synth_copy(synth_root, tmp_path) -> list[Path]:
    """A writable copy of the two synthetic logs, for the tests that damage them."""
    shutil.copytree(synth_root, tmp_path / "logs")
    return sorted(p for p in (tmp_path / "logs").iterdir() if p.is_dir())


def real_log() -> Path:
    return shared_data(*REAL_LOG)


# ------------------------------------------------------------------------------- the devkit's reading


def devkit_agreement(log: Path) -> dict[str, float]:
    """Max abs differences between the reader's frames and the av2 devkit's reading of the same log
    (points and boxes compared in the ego frame the devkit uses; box speeds from the devkit's poses)."""
    from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader
    from av2.structures.sweep import Sweep
    from av2.utils.io import read_ego_SE3_sensor

    ego_se3_sensor = read_ego_SE3_sensor(log)["up_lidar"]
    loader = AV2SensorDataLoader(log.parent, log.parent)
    frames = list(Av2Log(log).frames())
    assert [f.t_ns for f in frames] == loader.get_ordered_log_lidar_timestamps(log.name)
    worst = dict.fromkeys(("points", "intensity", "pose", "box_centre", "box_size", "box_yaw", "speed"), 0.0)
    speeds = devkit_speeds(log)
    for frame in frames:
        sweep = Sweep.from_feather(Path(frame.source))
        assert len(sweep) == len(frame.points)
        ego = ego_se3_sensor.transform_point_cloud(frame.points[:, :3].astype(np.float64))
        worst["points"] = max(worst["points"], float(np.abs(ego - sweep.xyz).max()))
        worst["intensity"] = max(
            worst["intensity"], float(np.abs(frame.points[:, 3] - sweep.intensity).max())
        )
        city_se3_sensor = loader.get_city_SE3_ego(log.name, frame.t_ns).compose(ego_se3_sensor)
        pose_error = float(np.abs(city_se3_sensor.transform_matrix - frame.sensor_pose).max())
        worst["pose"] = max(worst["pose"], pose_error)
        cuboids = loader.get_labels_at_lidar_timestamp(log.name, frame.t_ns)
        in_sensor = cuboids.transform(ego_se3_sensor.inverse())
        boxes = frame.boxes
        assert len(boxes) == len(cuboids) > 0
        assert [CATEGORIES.get(c.category, b"unknown") for c in cuboids] == list(boxes["category"])
        centres = np.array([c.xyz_center_m for c in in_sensor])
        sizes = np.array([c.dims_lwh_m for c in in_sensor])
        yaws = np.array(
            [np.arctan2(c.dst_SE3_object.rotation[1, 0], c.dst_SE3_object.rotation[0, 0]) for c in in_sensor]
        )
        mine = np.stack([boxes["x"], boxes["y"], boxes["z"]], axis=1)
        worst["box_centre"] = max(worst["box_centre"], float(np.abs(mine - centres).max()))
        size_error = np.abs(np.stack([boxes["length"], boxes["width"], boxes["height"]], 1) - sizes).max()
        worst["box_size"] = max(worst["box_size"], float(size_error))
        yaw_error = np.abs(np.angle(np.exp(1j * (boxes["yaw"] - yaws)))).max()
        worst["box_yaw"] = max(worst["box_yaw"], float(yaw_error))
        worst["speed"] = max(worst["speed"], float(np.abs(boxes["speed_mps"] - speeds[frame.t_ns]).max()))
    return worst


def devkit_speeds(log: Path) -> dict[int, np.ndarray]:
    """Per sweep time, each cuboid's horizontal speed from its track's neighbouring annotations, with the
    devkit's own cuboids and city poses (central differences, one-sided at a track's ends)."""
    from av2.utils.io import read_city_SE3_ego, read_feather

    table = read_feather(log / "annotations.feather")
    poses = read_city_SE3_ego(log)
    centres = np.array(
        [
            poses[t].transform_point_cloud(row[None])[0] if t in poses else (np.nan,) * 3
            for t, row in zip(table["timestamp_ns"], table[["tx_m", "ty_m", "tz_m"]].to_numpy(), strict=True)
        ]
    )
    table = table.assign(cx=centres[:, 0], cy=centres[:, 1], row=np.arange(len(table)))
    table = table.sort_values(["track_uuid", "timestamp_ns"], kind="stable")
    group = table.groupby("track_uuid", sort=False)
    ahead = {c: group[c].shift(-1).fillna(table[c]) for c in ("cx", "cy", "timestamp_ns")}
    behind = {c: group[c].shift(1).fillna(table[c]) for c in ("cx", "cy", "timestamp_ns")}
    dt = (ahead["timestamp_ns"] - behind["timestamp_ns"]).to_numpy(np.float64) * 1e-9
    with np.errstate(invalid="ignore", divide="ignore"):
        dxy = np.hypot((ahead["cx"] - behind["cx"]).to_numpy(), (ahead["cy"] - behind["cy"]).to_numpy())
        speed = np.where(dt > 0, dxy / dt, 0.0)
    table = table.assign(speed=np.nan_to_num(speed)).sort_values("row")
    return {int(t): g["speed"].to_numpy() for t, g in table.groupby("timestamp_ns", sort=False)}


def test_the_real_log_is_read_as_the_devkit_reads_it() -> None:
    log = real_log()
    reader = Av2Log(log)
    frames = list(reader.frames())
    assert {f.t_ns: len(f.points) for f in frames} == REAL_SWEEPS
    assert reader.pose_kinds == {"exact": 2, "interpolated": 0}  # AV2 records a pose at each sweep time
    assert [len(f.boxes) for f in frames] == [81, 81]
    worst = devkit_agreement(log)
    print("real AV2 excerpt, max abs difference to the av2 devkit:", worst)
    assert worst["points"] < 5e-5 and worst["intensity"] == 0.0 and worst["pose"] < 1e-9
    assert worst["box_centre"] < 1e-5 and worst["box_size"] < 1e-6 and worst["box_yaw"] < 1e-6
    assert worst["speed"] < 1e-5
    up = frames[0].points[:, 2]
    assert -1.9 < np.median(up[up < -1.0]) < -1.4  # the road lies the up lidar's 1.64 m below it


def test_synthetic_logs_are_read_as_the_devkit_reads_them(synth_root) -> None:
    for log in sorted(p for p in synth_root.iterdir() if p.is_dir()):
        worst = devkit_agreement(log)
        print(f"synthetic AV2 log {log.name}, max abs difference to the av2 devkit:", worst)
        assert worst["points"] < 5e-5 and worst["intensity"] == 0.0 and worst["pose"] < 1e-9
        assert worst["box_centre"] < 1e-5 and worst["box_size"] < 1e-6 and worst["box_yaw"] < 1e-6
        assert worst["speed"] < 1e-4


def test_the_synthetic_log_holds_the_simulated_drive(synth_root) -> None:
    """What the writer stored is the simulation: sweeps to float16 precision, sensor poses exactly,
    cuboids to float32, categories mapped back, speeds near the simulated ones."""
    log = synth_root / log_id(3, 0)
    sweep = pa.ipc.open_file(next((log / "sensors" / "lidar").iterdir())).schema
    assert [(f.name, str(f.type)) for f in sweep] == [
        ("x", "halffloat"), ("y", "halffloat"), ("z", "halffloat"),
        ("intensity", "uint8"), ("laser_number", "uint8"), ("offset_ns", "int32"),
    ]  # fmt: skip
    frames = list(Av2Log(log).frames())
    simulated = list(simulate_drive(3, FRAMES, drive=0))
    assert [f.t_ns for f in frames] == [s.t_ns for s in simulated]
    for frame, sim in zip(frames, simulated, strict=True):
        np.testing.assert_allclose(frame.sensor_pose, sim.velo_pose, atol=1e-9)
        ego_magnitude = np.abs(sim.points[:, :3]).max(axis=1, keepdims=True) + 2.0
        assert (np.abs(frame.points[:, :3] - sim.points[:, :3]) <= ego_magnitude * 2.0**-10).all()
        np.testing.assert_array_equal(frame.boxes["track_id"] != 0, True)
        for name in ("x", "y", "z", "length", "width", "height"):
            np.testing.assert_allclose(frame.boxes[name], sim.boxes[name], atol=2e-5)
        assert np.abs(np.angle(np.exp(1j * (frame.boxes["yaw"] - sim.boxes["yaw"])))).max() < 1e-5
        sim_category = [b"car" if c == b"van" else c for c in sim.boxes["category"]]
        assert list(frame.boxes["category"]) == sim_category
    read, sim = frames[1].boxes, simulated[1].boxes  # a middle sweep: central differences
    moving = sim["speed_mps"] > 1.0
    assert moving.sum() >= 10 and np.abs(read["speed_mps"] - sim["speed_mps"])[moving].max() < 0.3
    assert (read["moving"] == sim["moving"]).mean() > 0.95


def test_synth_format_av2_writes_the_same_bytes_twice(tmp_path) -> None:
    for name in ("a", "b"):
        run(
            "synth", tmp_path / name, "--format", "av2", "--drives", "1", "--frames", "2", "--seed", "9", "-q"
        )
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 5
    assert all((tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() for f in files)


def test_an_exact_pose_missing_is_interpolated_from_its_neighbours(synth_copy) -> None:
    log = synth_copy[0]
    truth = [f.sensor_pose for f in Av2Log(log).frames()]
    times = sorted(int(p.stem) for p in (log / "sensors" / "lidar").glob("*.feather"))
    keep_rows(log / "city_SE3_egovehicle.feather", lambda t: t != times[1])
    reader = Av2Log(log)
    poses = [f.sensor_pose for f in reader.frames()]
    assert reader.pose_kinds == {"exact": FRAMES - 1, "interpolated": 1}
    assert reader.pose_at(times[1])[1] == "interpolated" and reader.pose_at(times[2])[1] == "exact"
    assert np.abs(poses[1][:3, 3] - truth[1][:3, 3]).max() < 0.05  # 0.2 s of smooth driving bridged
    np.testing.assert_array_equal(poses[2], truth[2])


def test_the_real_poses_interpolated_match_the_recorded_ones(tmp_path) -> None:
    """The real log's poses at the sweep times removed, the ~100 Hz neighbours interpolated give them back
    to millimetres (the figures are printed)."""
    log = shutil.copytree(real_log(), tmp_path / "log")
    truth = [f.sensor_pose for f in Av2Log(log).frames()]
    keep_rows(log / "city_SE3_egovehicle.feather", lambda t: t not in REAL_SWEEPS)
    reader = Av2Log(log)
    poses = [f.sensor_pose for f in reader.frames()]
    assert reader.pose_kinds == {"exact": 0, "interpolated": 2}
    moved = max(float(np.abs(p[:3, 3] - t[:3, 3]).max()) for p, t in zip(poses, truth, strict=True))
    turned = max(float(np.abs(p[:3, :3] - t[:3, :3]).max()) for p, t in zip(poses, truth, strict=True))
    print(f"real AV2 poses interpolated vs recorded: translation {moved:.2e} m, rotation {turned:.2e}")
    assert moved < 5e-3 and turned < 1e-3


def keep_rows(path: Path, keep) -> None:
    """Rewrite a pose table with only the rows whose ``timestamp_ns`` passes ``keep``."""
    table = feather.read_table(path)
    mask = [bool(keep(int(t))) for t in table.column("timestamp_ns").to_pylist()]
    feather.write_feather(table.filter(pa.array(mask)), path, compression="lz4")


# ------------------------------------------------------------------------------- convert, export, stream


def test_the_real_log_converts_to_a_verified_shard_that_shows_the_street(tmp_path) -> None:
    done = run("convert", real_log().parents[2], "--output", tmp_path, "--workers", "1")
    assert "2 frames" in done.output
    (shard_path,) = find_shards(tmp_path)
    assert run("inspect", shard_path, "--verify").output.strip().endswith("ok (checksum ok)")
    frame = list(Av2Log(real_log()).frames())[-1]
    with Shard(shard_path) as shard:
        assert shard.attrs["source_format"] == "av2" and len(shard) == 2
        occupied = shard.grids(1, 2)[0, 0] > 0.5
        grid_pose, res, size = shard.poses[1], float(shard.attrs["resolution_m"]), occupied.shape[0]
        boxes = shard.boxes[shard.boxes["frame"] == 1]
    assert 0.05 < occupied.mean() < 0.3
    grid_from_sensor = np.linalg.inv(grid_pose) @ frame.sensor_pose
    tall = (
        frame.points[frame.points[:, 2] > -1.64 + 0.5, :3] @ grid_from_sensor[:3, :3].T
        + grid_from_sensor[:3, 3]
    )
    cells = np.floor(tall[:, :2] / res).astype(int) + size // 2
    cells = cells[((cells >= 0) & (cells < size)).all(axis=1)]
    holds_tall = np.zeros_like(occupied)
    holds_tall[cells[:, 0], cells[:, 1]] = True
    assert (occupied & holds_tall).sum() > 0.75 * occupied.sum()  # occupied cells are where things stand
    points = feather.read_table(real_log() / "annotations.feather").to_pandas()
    seen = points[points.timestamp_ns == frame.t_ns].num_interior_pts.to_numpy() >= 50
    hit = 0
    for box in boxes[seen]:
        i, j = (int(np.floor(box[a] / res)) + size // 2 for a in ("x", "y"))
        if 2 <= i < size - 2 and 2 <= j < size - 2:
            hit += 1
            assert occupied[i - 2 : i + 3, j - 2 : j + 3].any(), box  # every well-seen object is occupied
    assert hit >= 8


def test_synthetic_logs_convert_to_verified_shards(synth_root, tmp_path) -> None:
    done = run("convert", synth_root, "--output", tmp_path, "--workers", "1", "--set", "grid.size=64")
    shards = find_shards(tmp_path)
    assert len(shards) == 2 and "2 converted" in done.output
    for path in shards:
        assert verify(path).ok
        with Shard(path) as shard:
            assert len(shard) == FRAMES and len(shard.boxes) > 0
            m = shard.grids()
            assert (m[:, 0] > 0.5).any() and (m[:, 1] > 0.5).mean() > 0.2


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A small PredNet checkpoint on grids pooled 2× (as tests/test_stream.py makes one)."""
    pytest.importorskip("torch")
    from pipelines_fixtures import save_tiny_prednet

    run_dir = tmp_path_factory.mktemp("av2_run")
    save_tiny_prednet(run_dir / "best.pt", {"n_context": 2, "window": 4, "pool": 2, "crop": 0})
    return run_dir


def test_export_points_and_stream_of_real_and_synthetic_logs(synth_root, tiny_run, tmp_path) -> None:
    pytest.importorskip("foxglove")
    synth_log = sorted(p for p in synth_root.iterdir() if p.is_dir())[0]
    for name, log, frames in (("real", real_log(), 2), ("synth", synth_log, FRAMES)):
        out = tmp_path / name
        run("convert", log, "--output", out, "--workers", "1", "--quiet")
        exported = run("export", *find_shards(out), "--points", log, "--out", out / "x.mcap")
        assert any(
            line.split() == ["/points", str(frames), "messages"] for line in exported.output.splitlines()
        )
        args = [log, "--checkpoint", tiny_run, "--rate", "0", "--horizon", "1", "--no-compile", "-q"]
        run("stream", *args, "--out", out / "s.mcap")
        assert (out / "s.mcap").stat().st_size > 0


# ------------------------------------------------------------------------------------------ bad files


def lines_naming(text: str, path: Path) -> list[str]:
    return [line for line in text.splitlines() if str(path) in line]


def frames_by_log(out: Path) -> dict[str, int]:
    out_shards = find_shards(out) if out.exists() else []
    for path in out_shards:
        assert verify(path).ok
    return {p.stem: len(Shard(p)) for p in out_shards}


def test_a_cut_sweep_is_named_and_only_it_is_lost(synth_copy, tmp_path) -> None:
    cut = sorted((synth_copy[0] / "sensors" / "lidar").glob("*.feather"))[1]
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
    done = run("convert", synth_copy[0].parent, "--output", tmp_path / "out", "--workers", "1")
    (line,) = lines_naming(done.output, cut)
    assert "frame 1" in line and "cannot read Feather table" in line
    assert frames_by_log(tmp_path / "out") == {synth_copy[0].name: FRAMES - 1, synth_copy[1].name: FRAMES}


def test_a_missing_sweep_file_is_named_with_its_frame(synth_copy, tmp_path) -> None:
    lost = sorted((synth_copy[0] / "sensors" / "lidar").glob("*.feather"))[2]
    lost.unlink()
    done = run("convert", synth_copy[0].parent, "--output", tmp_path / "out", "--workers", "1")
    (line,) = lines_naming(done.output, lost)
    assert "frame 2" in line and "sweep file is missing" in line
    assert frames_by_log(tmp_path / "out") == {synth_copy[0].name: FRAMES - 1, synth_copy[1].name: FRAMES}


def test_a_sweep_the_poses_do_not_cover_is_named(synth_copy, tmp_path) -> None:
    sweeps = sorted((synth_copy[0] / "sensors" / "lidar").glob("*.feather"))
    keep_rows(synth_copy[0] / "city_SE3_egovehicle.feather", lambda t: t != int(sweeps[-1].stem))
    done = run("convert", synth_copy[0].parent, "--output", tmp_path / "out", "--workers", "1")
    (line,) = lines_naming(done.output, sweeps[-1])
    assert f"frame {FRAMES - 1}" in line and "no ego pose around this time" in line
    assert "city_SE3_egovehicle.feather" in line
    assert frames_by_log(tmp_path / "out") == {synth_copy[0].name: FRAMES - 1, synth_copy[1].name: FRAMES}


@pytest.mark.parametrize(
    "table",
    ["annotations.feather", "city_SE3_egovehicle.feather", "calibration/egovehicle_SE3_sensor.feather"],
)
def test_a_cut_table_fails_its_log_alone_in_one_line(synth_copy, tmp_path, table) -> None:
    cut = synth_copy[0] / table
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
    done = run("convert", synth_copy[0].parent, "--output", tmp_path / "out", "--workers", "1", code=1)
    lines = lines_naming(done.output, cut)  # the failure, and the summary's line of it
    assert lines and all("cannot read Feather table (cut or damaged file?)" in line for line in lines)
    assert frames_by_log(tmp_path / "out") == {synth_copy[1].name: FRAMES}
    assert not list(tmp_path.rglob("*.partial"))


def test_missing_tables_are_one_line_each(synth_copy) -> None:
    (synth_copy[0] / "city_SE3_egovehicle.feather").unlink()
    with pytest.raises(ReaderError, match=r"city_SE3_egovehicle.feather: no ego pose table; pass --poses"):
        list(Av2Log(synth_copy[0]).frames())
    assert len(list(find_logs([synth_copy[0]], poses_identity())[0].frames())) == FRAMES
    (synth_copy[1] / "calibration" / "egovehicle_SE3_sensor.feather").unlink()
    with pytest.raises(ReaderError, match=r"egovehicle_SE3_sensor.feather: file is missing"):
        list(Av2Log(synth_copy[1]).frames())


def poses_identity():
    from gridgen.sources.base import SourceOptions

    return SourceOptions(poses="identity")


def test_a_cut_real_sweep_loses_only_that_sweep(tmp_path) -> None:
    log = shutil.copytree(real_log(), tmp_path / "val" / real_log().name)
    cut = sorted((log / "sensors" / "lidar").glob("*.feather"))[0]
    cut.write_bytes(cut.read_bytes()[:400_000])
    done = run("convert", log, "--output", tmp_path / "out", "--workers", "1")
    (line,) = lines_naming(done.output, cut)
    assert "frame 0" in line
    assert frames_by_log(tmp_path / "out") == {log.name: 1}


# ------------------------------------------------------------------------------------ reader contract


def av2_example(folder: Path, times_s: Sequence[float], *, nan: bool = False, missing: bool = False) -> Path:
    """An AV2 log of the classic world's sweeps (thinned) at ``times_s``; ``missing``: sweep 2's file lost."""
    writer = Av2LogWriter(folder, "00000000-0000-4000-8000-000000000001")
    t0 = 1_300_000_000_000_000_000
    for k, frame in enumerate(simulate_drive(0, len(times_s), world="classic")):
        points = np.array(frame.points[::6], dtype=np.float32)
        if nan:
            points[::13, :3] = np.nan
        writer.add(dataclasses.replace(frame, t_ns=t0 + round(times_s[k] * 1e9), points=points))
    log = writer.close()
    if missing:
        (log / "sensors" / "lidar" / f"{t0 + round(times_s[2] * 1e9)}.feather").unlink()
    return log


READER_EXAMPLES = {"av2": av2_example}


def test_a_table_without_a_column_it_needs_names_the_columns(tmp_path) -> None:
    """Only the columns used are read; one the file lacks is named with what it has, a cut file is damage."""
    from gridgen.errors import FrameError, ReaderError
    from gridgen.sources.av2 import read_feather_table

    path = tmp_path / "0.feather"
    feather.write_feather(
        pa.table({"x": pa.array([1.0], pa.float16()), "y": pa.array([2.0], pa.float16())}), path
    )
    assert read_feather_table(path, ("y",)).column_names == ["y"]
    with pytest.raises(FrameError, match=r"frame 3: missing columns \['z'\] \(has \['x', 'y'\]\)"):
        read_feather_table(path, ("x", "z"), frame=3)
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(ReaderError, match="cannot read Feather table"):
        read_feather_table(path, ("x",))
