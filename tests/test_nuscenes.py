"""The nuScenes reader against the official devkit on a synthetic dataroot: the same points, sensor poses,
boxes (keyframes and interpolated sweeps) and velocities to float precision; the 10 Hz default against
``--every-sweep``; conversion, export and streaming end to end; broken files named in one line; and
``split=nuscenes`` equal to the devkit's scene splits."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from reader_examples import simulated
from typer.testing import CliRunner

from gridgen.cli import app
from gridgen.shard_info import verify
from gridgen.shards import Shard, find_shards
from gridgen.sources import find_logs
from gridgen.sources.base import SourceOptions
from gridgen.sources.nuscenes import FORWARD, LidarRecord, category_of, every_second
from gridgen.sources.waymo_geometry import track_id
from gridgen.synth.drive import simulate_drive
from gridgen.synth.nuscenes_writer import NuScenesWriter

if not os.environ.get("CI"):  # ./run installs the devkit, so under CI a missing one fails instead of skipping
    pytest.importorskip("nuscenes.nuscenes", reason="the nuScenes devkit (nuscenes-devkit) is not installed")
from nuscenes.nuscenes import NuScenes  # noqa: E402
from nuscenes.utils.data_classes import LidarPointCloud  # noqa: E402
from nuscenes.utils.geometry_utils import transform_matrix  # noqa: E402
from pyquaternion import Quaternion  # noqa: E402

SWEEPS = 23  # keyframes at 0, 10 and 20; three sweeps after the last one
runner = CliRunner()


def thinned(seed: int, drive: int, n: int) -> list:
    """The synthetic world's sweeps of one drive with every 8th point (fast to write and read)."""
    return [
        dataclasses.replace(f, points=f.points[::8])
        for f in simulate_drive(seed, n, drive=drive, world="classic")
    ]


def write_dataroot(root: Path, scenes: int = 2, sweeps: int = SWEEPS, keyframe_every: int = 10) -> Path:
    writer = NuScenesWriter(root, seed=5)
    for d in range(scenes):
        writer.add_scene(thinned(5, d, sweeps), d + 1, keyframe_every=keyframe_every)
    return writer.close()


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory) -> Path:
    return write_dataroot(tmp_path_factory.mktemp("nuscenes") / "data")


@pytest.fixture(scope="module")
def devkit(dataroot) -> NuScenes:
    return NuScenes(version="v1.0-mini", dataroot=str(dataroot), verbose=False)


def nuscenes_example(
    folder: Path, times_s: Sequence[float], *, nan: bool = False, missing: bool = False
) -> Path:
    """A dataroot of one scene whose every sweep is a keyframe, at ``times_s``; ``missing``: sweep 2's
    .pcd.bin lost."""
    writer = NuScenesWriter(folder)
    writer.add_scene(simulated(times_s, nan), 1, keyframe_every=1)
    root = writer.close()
    if missing:
        records = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
        (root / records[2]["filename"]).unlink()
    return root


READER_EXAMPLES = {"nuscenes": nuscenes_example}


def devkit_chain(nusc: NuScenes, scene_name: str) -> list[dict]:
    """The scene's LIDAR_TOP sample_data records from the start of its chain to the end, by the devkit."""
    scene = next(s for s in nusc.scene if s["name"] == scene_name)
    sd = nusc.get("sample_data", nusc.get("sample", scene["first_sample_token"])["data"]["LIDAR_TOP"])
    while sd["prev"]:
        sd = nusc.get("sample_data", sd["prev"])
    chain = [sd]
    while chain[-1]["next"]:
        chain.append(nusc.get("sample_data", chain[-1]["next"]))
    return chain


def scene_log(dataroot: Path, name: str, **options):
    (log,) = [log for log in find_logs([dataroot], SourceOptions(**options)) if log.name == name]
    return log


def devkit_pose(nusc: NuScenes, sd: dict) -> np.ndarray:
    ego = nusc.get("ego_pose", sd["ego_pose_token"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    world_ego = transform_matrix(ego["translation"], Quaternion(ego["rotation"]))
    return world_ego @ transform_matrix(cs["translation"], Quaternion(cs["rotation"])) @ FORWARD


def speed(velocity: np.ndarray) -> float:
    value = math.hypot(velocity[0], velocity[1])
    return 0.0 if math.isnan(value) else value


def wrap(angle: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * np.asarray(angle, dtype=np.float64)))


def test_every_sweep_matches_the_devkit(dataroot, devkit) -> None:
    """Points, poses, boxes in the sensor frame (keyframes and interpolated sweeps) and speeds."""
    worst = {"points": 0.0, "pose": 0.0, "centre": 0.0, "yaw": 0.0, "speed": 0.0}
    boxes_seen = 0
    for name in ("synth-0001", "synth-0002"):
        chain = devkit_chain(devkit, name)
        frames = list(scene_log(dataroot, name, every_sweep=True).frames())
        assert len(frames) == len(chain) == SWEEPS
        for frame, sd in zip(frames, chain, strict=True):
            assert frame.t_ns == sd["timestamp"] * 1000 and frame.source == str(dataroot / sd["filename"])
            cloud = LidarPointCloud.from_file(str(dataroot / sd["filename"])).points
            expected = np.stack([cloud[1], -cloud[0], cloud[2], cloud[3]], axis=1)
            np.testing.assert_array_equal(frame.points, expected)
            pose_error = float(np.abs(frame.sensor_pose - devkit_pose(devkit, sd)).max())
            assert pose_error < 1e-9
            _, boxes, _ = devkit.get_sample_data(sd["token"])
            assert len(frame.boxes) == len(boxes) > 0
            for row, box in zip(frame.boxes, boxes, strict=True):
                ann = devkit.get("sample_annotation", box.token)
                assert row["track_id"] == track_id(ann["instance_token"])
                centre = np.array([box.center[1], -box.center[0], box.center[2]])
                got = np.array([row["x"], row["y"], row["z"]], dtype=np.float64)
                worst["centre"] = max(worst["centre"], float(np.abs(got - centre).max()))
                heading = box.orientation.rotation_matrix[:, 0]  # not yaw_pitch_roll: the sensor is tilted
                yaw_error = abs(float(wrap(float(row["yaw"]) - math.atan2(-heading[0], heading[1]))))
                worst["yaw"] = max(worst["yaw"], yaw_error)
                np.testing.assert_allclose([row["width"], row["length"], row["height"]], box.wlh, rtol=1e-6)
                worst["speed"] = max(
                    worst["speed"], abs(float(row["speed_mps"]) - expected_speed(devkit, sd, ann))
                )
                boxes_seen += 1
            worst["pose"] = max(worst["pose"], pose_error)
    assert boxes_seen > 100
    assert worst["centre"] < 2e-5 and worst["yaw"] < 2e-6 and worst["speed"] < 2e-5, worst


def expected_speed(nusc: NuScenes, sd: dict, ann: dict) -> float:
    """The devkit's box_velocity: the annotation's on a keyframe, else blended with the previous
    sample's annotation of the same instance as the reader documents it."""
    here = nusc.box_velocity(ann["token"])
    sample = nusc.get("sample", sd["sample_token"])
    if sd["is_key_frame"] or not sample["prev"]:
        return speed(here)
    prev = nusc.get("sample", sample["prev"])
    before = [
        a
        for a in (nusc.get("sample_annotation", t) for t in prev["anns"])
        if a["instance_token"] == ann["instance_token"]
    ]
    if not before:
        return speed(here)
    there = nusc.box_velocity(before[0]["token"])
    if not np.isfinite(there).all():
        return speed(here)
    if not np.isfinite(here).all():
        return speed(there)
    t = min(max(sd["timestamp"], prev["timestamp"]), sample["timestamp"])  # clamped, as get_boxes does
    amount = (t - prev["timestamp"]) / (sample["timestamp"] - prev["timestamp"])
    return speed(there + amount * (here - there))


def test_sweeps_between_keyframes_interpolate_the_annotations(dataroot, devkit) -> None:
    """Non-key sweeps against a plain NumPy interpolation of the devkit's annotations (centre linear, yaw
    along the shorter arc, both in the world), moved to the sensor by the devkit's poses."""
    chain = devkit_chain(devkit, "synth-0001")
    frames = {f.index: f for f in scene_log(dataroot, "synth-0001", every_sweep=True).frames()}
    checked = 0
    for index in (3, 7, 14):
        sd = chain[index]
        assert not sd["is_key_frame"]
        sample = devkit.get("sample", sd["sample_token"])
        prev = devkit.get("sample", sample["prev"])
        amount = (sd["timestamp"] - prev["timestamp"]) / (sample["timestamp"] - prev["timestamp"])
        before = {
            a["instance_token"]: a for a in map(lambda t: devkit.get("sample_annotation", t), prev["anns"])
        }
        sensor_from_world = np.linalg.inv(devkit_pose(devkit, sd))
        by_track = {int(b["track_id"]): b for b in frames[index].boxes}
        for token in sample["anns"]:
            now = devkit.get("sample_annotation", token)
            then = before.get(now["instance_token"])
            if then is None:
                continue
            c0, c1 = np.array(then["translation"]), np.array(now["translation"])
            centre = sensor_from_world @ np.append(c0 + amount * (c1 - c0), 1.0)
            yaw0, yaw1 = (Quaternion(a["rotation"]).yaw_pitch_roll[0] for a in (then, now))
            yaw = yaw0 + amount * float(wrap(yaw1 - yaw0))
            heading = sensor_from_world[:3, :3] @ np.array([math.cos(yaw), math.sin(yaw), 0.0])
            row = by_track[track_id(now["instance_token"])]
            np.testing.assert_allclose([row["x"], row["y"], row["z"]], centre[:3], atol=2e-5)
            assert abs(float(wrap(float(row["yaw"]) - math.atan2(heading[1], heading[0])))) < 1e-5
            checked += 1
    assert checked > 20


def test_every_second_sweep_by_default_keeps_the_keyframes(dataroot, devkit) -> None:
    chain = devkit_chain(devkit, "synth-0001")
    log = scene_log(dataroot, "synth-0001")
    frames = list(log.frames())
    assert [f.index for f in frames] == [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22] and len(log) == 12
    keys = [k for k, sd in enumerate(chain) if sd["is_key_frame"]]
    assert keys == [0, 10, 20] and set(keys) <= {f.index for f in frames}
    everything = scene_log(dataroot, "synth-0001", every_sweep=True)
    assert len(everything) == SWEEPS == len(list(everything.frames()))


def records(keys: list[int], n: int) -> list[LidarRecord]:
    return [LidarRecord(str(i), "", i, "", i in keys, "", "", "", "") for i in range(n)]


def test_every_second_drops_a_sweep_one_before_the_next_keyframe() -> None:
    """Keyframe intervals of real nuScenes hold 9 to 11 sweeps: none is kept 50 ms before a keyframe."""
    assert every_second(records([0, 10, 20], 23)) == [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22]
    assert every_second(records([0, 11], 14)) == [0, 2, 4, 6, 8, 11, 13]
    assert every_second(records([0, 9], 12)) == [0, 2, 4, 6, 9, 11]
    assert every_second(records([2], 5)) == [0, 2, 4]


def test_categories_map_to_gridgen_names() -> None:
    pairs = {
        "vehicle.car": b"car",
        "vehicle.truck": b"truck",
        "vehicle.bus.bendy": b"bus",
        "vehicle.bus.rigid": b"bus",
        "vehicle.bicycle": b"cyclist",
        "vehicle.motorcycle": b"cyclist",
        "vehicle.trailer": b"vehicle",
        "vehicle.construction": b"vehicle",
        "vehicle.emergency.police": b"car",
        "human.pedestrian.adult": b"pedestrian",
        "human.pedestrian.stroller": b"pedestrian",
        "movable_object.trafficcone": b"traffic_cone",
        "movable_object.barrier": b"barrier",
        "static_object.bicycle_rack": b"static_object",
        "animal": b"animal",
        "vehicle.carriage": b"vehicle",
        "flat.driveable_surface": b"unknown",
    }
    assert {name: category_of(name) for name in pairs} == pairs


def convert(*args: object):
    return runner.invoke(app, ["convert", *map(str, args), "--set", "grid.size=64", "--workers", "1", "-q"])


def test_convert_inspect_and_the_every_sweep_flag(dataroot, tmp_path) -> None:
    out = tmp_path / "shards"
    done = convert(dataroot, "--output", out)
    assert done.exit_code == 0, done.output
    shards = find_shards(out)
    assert [p.name for p in shards] == ["synth-0001.h5", "synth-0002.h5"]
    for shard in shards:
        checked = runner.invoke(app, ["inspect", str(shard), "--verify"])
        assert checked.exit_code == 0 and verify(shard).ok, checked.output
        with Shard(shard) as s:
            assert len(s) == 12 and s.attrs["source_format"] == "nuscenes" and len(s.boxes) > 0
    again = convert(dataroot, "--output", out, "--json")
    assert json.loads(again.stdout)["up_to_date"] == 2
    every = convert(dataroot, "--output", out, "--every-sweep", "--json")  # the rate read is part of the log
    assert every.exit_code == 0 and json.loads(every.stdout)["up_to_date"] == 0, every.output
    with Shard(out / "synth-0001.h5") as s:
        assert len(s) == SWEEPS and json.loads(s.attrs["source_options"])["every_sweep"] is True
    one = convert(dataroot / "v1.0-mini" / "synth-0002", "--output", tmp_path / "one")  # a scene's own path
    assert one.exit_code == 0 and [p.name for p in find_shards(tmp_path / "one")] == ["synth-0002.h5"]
    help_text = runner.invoke(app, ["convert", "--help"]).output
    assert "--every-sweep" in help_text


def test_the_flag_is_refused_for_other_formats(tmp_path) -> None:
    from gridgen.synth import synthesize_kitti

    synthesize_kitti(tmp_path / "kitti", drives=1, frames=2, seed=0, world="classic")
    done = convert(tmp_path / "kitti", "--output", tmp_path / "out", "--every-sweep")
    assert (
        done.exit_code == 2 and "--every-sweep: not used by the formats read here (kitti-raw)" in done.output
    )


def test_export_points_and_stream(tmp_path) -> None:
    root = write_dataroot(tmp_path / "one", scenes=1, sweeps=12)
    out = tmp_path / "shards"
    assert convert(root, "--output", out).exit_code == 0
    mcap = tmp_path / "x.mcap"
    exported = runner.invoke(
        app, ["export", str(out / "synth-0001.h5"), "--points", str(root), "--out", str(mcap)]
    )
    assert exported.exit_code == 0, exported.output
    assert any(line.split() == ["/points", "6", "messages"] for line in exported.output.splitlines()), (
        exported.output
    )
    streamed = runner.invoke(
        app,
        ["stream", str(root), "--checkpoint", "pretrained", "--rate", "0", "--horizon", "1", "--no-compile",
         "--out", str(tmp_path / "live.mcap"), "--json"],
    )  # fmt: skip
    assert streamed.exit_code == 0, streamed.output
    assert json.loads(streamed.stdout)["sweeps"] == 6 and (tmp_path / "live.mcap").is_file()


def broken(tmp_path: Path) -> Path:
    return write_dataroot(tmp_path / "data", scenes=1, sweeps=12)


def one_line_failure(root: Path, tmp_path: Path) -> str:
    done = convert(root, "--output", tmp_path / "out")
    assert done.exit_code == 1 and "Traceback" not in done.output, done.output
    failed = [line for line in done.output.splitlines() if line.startswith(("failed", "error"))]
    assert len(failed) == 1, done.output  # the one scene fails in one line (then the summary names it)
    return failed[0]


@pytest.mark.parametrize("table", ["sample_annotation", "sample_data", "ego_pose", "scene"])
def test_a_cut_table_is_one_line_naming_it(table, tmp_path) -> None:
    root = broken(tmp_path)
    path = root / "v1.0-mini" / f"{table}.json"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    line = one_line_failure(root, tmp_path)
    assert f"{path}: cannot parse JSON table" in line


def test_a_missing_table_is_one_line_naming_it(tmp_path) -> None:
    root = broken(tmp_path)
    (root / "v1.0-mini" / "calibrated_sensor.json").unlink()
    line = one_line_failure(root, tmp_path)
    assert f"{root / 'v1.0-mini' / 'calibrated_sensor.json'}: missing nuScenes table" in line


def test_a_missing_or_truncated_sweep_costs_that_sweep(tmp_path) -> None:
    root = broken(tmp_path)
    chain = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    lost, cut = root / chain[4]["filename"], root / chain[6]["filename"]
    lost.unlink()
    cut.write_bytes(cut.read_bytes()[:1001])
    done = runner.invoke(
        app, ["convert", str(root), "--output", str(tmp_path / "out"), "--set", "grid.size=64"]
    )
    assert done.exit_code == 0, done.output
    assert f"{lost} frame 4: cannot read sweep: No such file or directory" in done.output
    assert f"{cut} frame 6: size 1001 bytes is not a multiple of 20" in done.output
    with Shard(tmp_path / "out" / "synth-0001.h5") as s:
        assert len(s) == 4


def test_split_lists_equal_the_devkit() -> None:
    from nuscenes.utils.splits import create_splits_scenes

    from pipelines import nuscenes_splits

    official = create_splits_scenes(verbose=False)
    for name, scenes in nuscenes_splits.SPLITS.items():
        assert list(scenes) == list(official[name]), name


def test_split_nuscenes_assigns_the_official_scenes() -> None:
    pytest.importorskip("torch")
    from pipelines.config import TrainConfig, TrainConfigError, make_split

    config = TrainConfig(split="nuscenes").validate()
    full = make_split(config, ["scene-0001", "scene-0003", "scene-0077", "scene-0061"])
    assert full.assign(["scene-0001", "scene-0003", "scene-0077", "scene-0061"]) == {
        "train": ["scene-0001", "scene-0061"],
        "val": ["scene-0003"],
        "test": ["scene-0077"],
    }
    mini = ["scene-0061", "scene-0553", "scene-0103", "scene-0916"]
    assert make_split(config, mini).assign(mini) == {
        "train": ["scene-0061", "scene-0553"],
        "val": ["scene-0103", "scene-0916"],
        "test": [],
    }
    with pytest.raises(
        TrainConfigError, match=r"split=nuscenes: 2 of 3 logs are not scenes .*synth-0001, synth-0002"
    ):
        make_split(config, ["scene-0001", "synth-0001", "synth-0002"])


def test_gridgen_synth_writes_a_dataroot_the_devkit_and_the_reader_read(tmp_path) -> None:
    """``gridgen synth --format nuscenes``: one v1.0-mini dataroot of ``--drives`` scenes that the devkit
    loads, every sweep a sample_data, the same bytes again from the same seed."""
    args = ["synth", "--format", "nuscenes", "--drives", "2", "--frames", "11", "--seed", "4", "-q"]
    for name in ("a", "b"):
        done = runner.invoke(app, [*args[:1], str(tmp_path / name), *args[1:]])
        assert done.exit_code == 0, done.output
        assert done.output.strip() == str(tmp_path / name)  # the dataroot: convert lists its scenes
    nusc = NuScenes(version="v1.0-mini", dataroot=str(tmp_path / "a"), verbose=False)
    assert [s["name"] for s in nusc.scene] == ["synth-0001", "synth-0002"]
    lidar = [r for r in nusc.sample_data if r["channel"] == "LIDAR_TOP"]
    assert len(lidar) == 22 and sum(r["is_key_frame"] for r in lidar) == 4  # a keyframe every 10th sweep
    logs = find_logs([tmp_path / "a"], SourceOptions(every_sweep=True))
    assert [log.name for log in logs] == ["synth-0001", "synth-0002"]
    assert [len(log) for log in logs] == [11, 11]
    for table in sorted((tmp_path / "a" / "v1.0-mini").glob("*.json")):
        assert table.read_bytes() == (tmp_path / "b" / "v1.0-mini" / table.name).read_bytes()
