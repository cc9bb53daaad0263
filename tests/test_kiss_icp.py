"""``--poses kiss-icp``: KISS-ICP odometry (the kiss-icp extra) for logs without poses.

The estimate is checked against the exact OXTS poses of a synthetic drive and against the ground truth of
the shared real KITTI odometry sweeps; the conversion, export and stream paths treat it as they treat
``--poses icp`` (the log's own poses unused, the mode and its settings recorded); without the library
every entry point says in one line which extra to install.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import shared_data
from gridgen.cli import app
from gridgen.config import GridConfig, IcpSettings
from gridgen.errors import ReaderError, UsageError
from gridgen.icp import mode_settings, posed_frames
from gridgen.kiss_odometry import INSTALL_HINT, estimate_poses_kiss, have_kiss_icp, kiss_config
from gridgen.shards import Shard, find_shards
from gridgen.sources import find_logs
from gridgen.sources.base import SourceOptions
from gridgen.sources.kitti_odometry import KittiOdometrySource
from gridgen.sources.kitti_raw import KittiRawDrive
from gridgen.synth import synthesize_kitti

runner = CliRunner()
SMALL = ["--set", "grid.size=64"]
FRAMES = 20


def require_kiss_icp() -> None:
    if not have_kiss_icp():
        pytest.skip("the kiss-icp extra is not installed")


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    """One synthetic drive of the varied world (seed 1: the car drives from the first sweep), read-only."""
    root = tmp_path_factory.mktemp("kiss_drive")
    (path,) = synthesize_kitti(root, drives=1, frames=FRAMES, seed=1, world="varied")
    return path


@pytest.fixture
def poseless(drive, tmp_path) -> Path:
    """A writable copy of the drive without its OXTS folder: a log that has no poses."""
    copy = tmp_path / "logs" / drive.parent.name / drive.name
    shutil.copytree(drive, copy)
    shutil.copy(drive.parent / "calib_imu_to_velo.txt", copy.parent)
    shutil.rmtree(copy / "oxts")
    return copy


def run(*args: object, code: int = 0):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == code, result.output + repr(result.exception)
    return result


def relative(poses: list[np.ndarray], k: int) -> np.ndarray:
    return np.linalg.inv(poses[k - 1]) @ poses[k]


def angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))


def hide_kiss_icp(monkeypatch) -> None:
    """Make ``kiss_icp`` (and every submodule already imported) unimportable, as if not installed."""
    for name in [n for n in sys.modules if n == "kiss_icp" or n.startswith("kiss_icp.")] + ["kiss_icp"]:
        monkeypatch.setitem(sys.modules, name, None)


def test_estimate_follows_the_exact_poses_of_a_synthetic_drive(drive) -> None:
    require_kiss_icp()
    frames = list(KittiRawDrive(drive).frames())
    origin = np.linalg.inv(frames[0].sensor_pose)
    truth = [origin @ f.sensor_pose for f in frames]
    est = [f.sensor_pose for f in estimate_poses_kiss(frames)]
    assert len(est) == FRAMES and np.array_equal(est[0], np.eye(4))  # the first sweep is the world
    path = sum(np.linalg.norm(relative(truth, k)[:3, 3]) for k in range(1, FRAMES))
    assert path > 3.0  # the car moves
    errors = [np.linalg.inv(relative(truth, k)) @ relative(est, k) for k in range(1, FRAMES)]
    step_m = np.array([np.linalg.norm(e[:3, 3]) for e in errors])
    # KISS registers each sweep on its local map: single steps are off by up to ~0.12 m on this drive (a
    # step is ~0.57 m), the trajectory by under 1 % of the path after 20 sweeps
    assert step_m.max() < 0.2 and step_m.mean() < 0.06, step_m
    assert max(angle_deg(e[:3, :3]) for e in errors) < 0.3
    assert np.linalg.norm(est[-1][:3, 3] - truth[-1][:3, 3]) < 0.02 * path


def test_kiss_config_maps_the_range_crop_and_keeps_kiss_defaults() -> None:
    require_kiss_icp()
    from kiss_icp.config import load_config

    config = kiss_config(IcpSettings(min_range_m=1.0, max_range_m=60.0, voxel_m=0.2))
    assert (config.data.min_range, config.data.max_range, config.data.deskew) == (1.0, 60.0, False)
    assert config.mapping.voxel_size == pytest.approx(0.6)  # KISS's default: max range / 100
    defaults = load_config(None)
    assert config.registration == defaults.registration and config.adaptive_threshold == (
        defaults.adaptive_threshold
    )
    assert mode_settings(IcpSettings(voxel_m=0.2, max_range_m=60.0), "kiss-icp") == IcpSettings(
        max_range_m=60.0
    )


def test_options_accept_only_the_settings_kiss_icp_uses() -> None:
    assert SourceOptions(poses="kiss-icp", icp=(("max_range_m", "40"),)).poses == "kiss-icp"
    with pytest.raises(UsageError, match="--icp voxel_m: not used by --poses kiss-icp"):
        SourceOptions(poses="kiss-icp", icp=(("voxel_m", "0.3"),))
    with pytest.raises(UsageError, match="only used with --poses icp or --poses kiss-icp"):
        SourceOptions(poses="identity", icp=(("max_range_m", "40"),))


def test_convert_kiss_icp_end_to_end(poseless, drive, tmp_path) -> None:
    """A log without poses converts with --poses kiss-icp; the shard records the mode and its settings,
    its poses follow the truth, a rerun is up to date and another range reconverts."""
    require_kiss_icp()
    assert "--poses icp" in run("convert", poseless, "-o", tmp_path / "x", *SMALL, code=1).output
    out = tmp_path / "out"
    run("convert", poseless, "-o", out, *SMALL, "--poses", "kiss-icp", "-q")
    with Shard(find_shards(out)[0]) as shard:
        assert shard.attrs["pose_source"] == "kiss-icp" and len(shard) == FRAMES
        recorded = json.loads(shard.attrs["source_options"])
        assert recorded["poses"] == "kiss-icp" and recorded["icp"] == []
        kiss = shard.poses
    run("convert", drive, "-o", tmp_path / "truth", *SMALL, "-q")  # the same drive with its OXTS poses
    with Shard(find_shards(tmp_path / "truth")[0]) as shard:
        truth = shard.poses
    moved = np.linalg.inv(truth[0]) @ truth[-1]
    assert np.linalg.norm(moved[:3, 3]) > 3.0
    assert np.linalg.norm((np.linalg.inv(kiss[0]) @ kiss[-1])[:3, 3] - moved[:3, 3]) < 0.2
    assert (
        "0 converted, 1 up to date"
        in run("convert", poseless, "-o", out, *SMALL, "--poses", "kiss-icp").output
    )
    again = run("convert", poseless, "-o", out, *SMALL, "--poses", "kiss-icp", "--icp", "max_range_m=40")
    assert "1 converted, 0 up to date" in again.output
    with Shard(find_shards(out)[0]) as shard:
        assert json.loads(shard.attrs["source_options"])["icp"] == [["max_range_m", "40.0"]]
    same = run("convert", poseless, "-o", out, *SMALL, "--poses", "kiss-icp", "--set", "icp.max_range_m=40")
    assert "0 converted, 1 up to date" in same.output  # the same range, given another way


def test_cli_refuses_icp_settings_kiss_icp_does_not_use(poseless, tmp_path) -> None:
    cases = {
        (
            "--icp",
            "voxel_m=0.3",
        ): "--icp voxel_m: not used by --poses kiss-icp (it takes min_range_m, max_range_m)",
        ("--set", "icp.stages=2:10"): "--set icp.stages: not used by --poses kiss-icp",
    }
    for args, message in cases.items():
        output = run("convert", poseless, "-o", tmp_path / "out", "--poses", "kiss-icp", *args, code=2).output
        assert message in output and len(output.strip().splitlines()) == 1, output
    assert not (tmp_path / "out").exists()
    assert "kiss-icp" in run("convert", "--help").output
    # gridgen stream takes --set too, and refuses the same setting before it starts
    stream = run("stream", poseless, "--checkpoint", "pretrained", "--out", tmp_path / "s.mcap",
                 "--poses", "kiss-icp", "--set", "icp.stages=2:10", code=2).output  # fmt: skip
    assert "--set icp.stages: not used by --poses kiss-icp" in stream and not (tmp_path / "s.mcap").exists()


def test_export_reopens_the_log_with_kiss_icp_poses(poseless, tmp_path) -> None:
    """``gridgen export --points`` finds the source log with the recorded options and the same poses."""
    require_kiss_icp()
    from gridgen.export import _find_log

    for extra in sorted((poseless / "velodyne_points" / "data").glob("*.bin"))[8:]:
        extra.unlink()  # 8 sweeps are enough here
    out = tmp_path / "out"
    run("convert", poseless, "-o", out, *SMALL, "--poses", "kiss-icp", "--icp", "max_range_m=60", "-q")
    with Shard(find_shards(out)[0]) as shard:
        log = _find_log(shard, [poseless.parent.parent])
    assert log.options.poses == "kiss-icp" and log.options.icp == (("max_range_m", "60.0"),)
    sweeps = KittiRawDrive(poseless, SourceOptions(poses="identity")).read_frames()
    direct = [f.sensor_pose for f in estimate_poses_kiss(sweeps, IcpSettings(max_range_m=60.0))]
    again = [f.sensor_pose for f in posed_frames(log)]
    np.testing.assert_allclose(again, direct, atol=1e-6)


def test_stream_options_record_the_settings_kiss_icp_uses(monkeypatch) -> None:
    require_kiss_icp()
    from pipelines.stream import StreamOptions

    grid = GridConfig().with_icp([("voxel_m", "0.3"), ("max_range_m", "40")])
    options = StreamOptions(out=Path("x.mcap"), grid=grid, source=SourceOptions(poses="kiss-icp"))
    assert options.source.icp == (("max_range_m", "40.0"),)
    hide_kiss_icp(monkeypatch)
    with pytest.raises(UsageError, match=r"pip install 'gridgen\[kiss-icp\]'"):
        StreamOptions(out=Path("x.mcap"), source=SourceOptions(poses="kiss-icp"))


def test_missing_library_is_one_line_naming_the_extra(poseless, tmp_path, monkeypatch) -> None:
    hide_kiss_icp(monkeypatch)
    assert not have_kiss_icp()
    output = run("convert", poseless, "-o", tmp_path / "out", "--poses", "kiss-icp", code=2).output
    assert output.strip() == f"error: {INSTALL_HINT}"
    assert "pip install 'gridgen[kiss-icp]'" in INSTALL_HINT
    log = KittiRawDrive(poseless, SourceOptions(poses="kiss-icp"))
    with pytest.raises(UsageError, match=r"pip install 'gridgen\[kiss-icp\]'"):
        posed_frames(log)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("fmt", ["kitti-odometry", "pointcloud-folder", "waymo-v2", "mcap"])
def test_readers_leave_their_own_poses_unread_as_for_icp(fmt, tmp_path) -> None:
    """A log whose poses are gone is refused with ``auto`` (naming both estimators) and read with
    ``kiss-icp`` exactly as with ``icp``: the same sweeps, the first one at the origin."""
    require_kiss_icp()
    import reader_examples as examples

    from gridgen.synth.mcap_writer import write_mcap

    times = [0.1 * k for k in range(4)]
    if fmt == "mcap":  # only the clouds: no tf, no odometry
        recorded = examples.simulated(times, nan=False)
        log = write_mcap(recorded, tmp_path / "drive.mcap", include={"/velodyne_points"})
    else:
        log = examples.READER_EXAMPLES[fmt](tmp_path / "log", times, missing=fmt == "waymo-v2")
        pose_files = {
            "kitti-odometry": tmp_path / "log" / "poses" / "04.txt",
            "pointcloud-folder": log / "poses.txt",
        }
        if fmt in pose_files:
            pose_files[fmt].unlink()
    errors: list[ReaderError] = []
    refused = find_logs([log], SourceOptions(), fmt=fmt, errors=errors)
    problems = [str(e) for e in errors] + [str(exc) for exc in _read_errors(refused)]
    assert problems and all("--poses icp" in p and "--poses kiss-icp" in p for p in problems), problems
    read = {
        mode: list(posed_frames(find_logs([log], SourceOptions(poses=mode), fmt=fmt)[0]))
        for mode in ("icp", "kiss-icp")
    }
    assert [f.t_ns for f in read["kiss-icp"]] == [f.t_ns for f in read["icp"]] and len(read["icp"]) == 4
    assert np.array_equal(read["kiss-icp"][0].sensor_pose, np.eye(4))


def _read_errors(logs) -> list[Exception]:
    """The errors reading each log (with its own poses) raises."""
    out = []
    for log in logs:
        try:
            list(log.frames())
        except ReaderError as exc:
            out.append(exc)
    return out


@pytest.mark.realdata
def test_kiss_icp_on_real_kitti_odometry_sweeps_follows_the_ground_truth() -> None:
    require_kiss_icp()
    seq = shared_data("kitti_odometry_00", "sequences", "00")
    truth = [f.sensor_pose for f in KittiOdometrySource(seq).frames()]
    est = [f.sensor_pose for f in posed_frames(KittiOdometrySource(seq, SourceOptions(poses="kiss-icp")))]
    assert len(est) == len(truth) == 6 and np.array_equal(est[0], np.eye(4))
    for k in range(1, len(truth)):
        gt, step = relative(truth, k), relative(est, k)
        assert angle_deg((np.linalg.inv(gt) @ step)[:3, :3]) < 0.5
        cos = gt[:3, 3] @ step[:3, 3] / np.linalg.norm(gt[:3, 3]) / np.linalg.norm(step[:3, 3])
        assert cos > np.cos(np.radians(5))
        # the length within 25 %, as for --poses icp (these sweeps align best at ~0.7 m per step by their
        # own overlap, against 0.86 m in the ground truth: tests/test_kitti_odometry.py)
        assert abs(np.linalg.norm(step[:3, 3]) / np.linalg.norm(gt[:3, 3]) - 1) < 0.25
