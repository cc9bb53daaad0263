"""KITTI raw reader: real sweeps and tracklets, synthetic complete drives, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import drive_dirs, shared_data
from gridgen.errors import FrameError, ReaderError
from gridgen.sources import find_logs
from gridgen.sources.base import SourceOptions
from gridgen.sources.kitti_raw import KittiRawDrive, oxts_pose, parse_timestamp_ns
from gridgen.sources.kitti_tracklets import read_tracklets


def test_real_partial_drive_without_oxts_is_refused_clearly():
    root = shared_data("kitti_raw_2011_09_26_partial")
    with pytest.raises(ReaderError, match=r"no oxts/.*--poses identity"):
        find_logs([root])


def test_real_partial_drive_reads_with_explicit_fallbacks():
    root = shared_data("kitti_raw_2011_09_26_partial")
    (log,) = find_logs([root], SourceOptions(poses="identity", allow_nominal_time=True))
    frames = list(log.frames())
    assert len(frames) == len(log) == 10
    assert all(100_000 < len(f.points) < 130_000 for f in frames)
    assert [f.t_ns for f in frames[:3]] == [0, 100_000_000, 200_000_000]
    assert all(np.array_equal(f.sensor_pose, np.eye(4)) for f in frames)


def test_real_partial_drive_without_timestamps_needs_nominal_rate():
    root = shared_data("kitti_raw_2011_09_26_partial")
    (log,) = find_logs([root], SourceOptions(poses="identity"))
    with pytest.raises(ReaderError, match="timestamps.txt: missing"):
        list(log.frames())


def test_real_tracklets_parse():
    tracks = read_tracklets(shared_data("kitti_tracklets_2011_09_26_drive_0001", "tracklet_labels.xml"))
    assert len(tracks) == 15
    assert {t.category for t in tracks} >= {"Car", "Cyclist", "Tram"}
    assert tracks[0].poses.shape == (14, 6) and tracks[0].first_frame == 0
    assert max(t.first_frame + len(t.poses) for t in tracks) <= 114


def test_synthetic_drive_reads_with_poses_and_boxes(synth_kitti_root):
    logs = find_logs([synth_kitti_root])
    assert [log.format for log in logs] == ["kitti-raw", "kitti-raw"]
    frames = list(logs[0].frames())
    assert len(frames) == 12
    stamps = np.array([f.t_ns for f in frames])
    assert np.all(np.diff(stamps) > 0) and np.allclose(np.diff(stamps), 1e8, atol=2e6)
    travelled = np.linalg.norm(frames[-1].sensor_pose[:3, 3] - frames[0].sensor_pose[:3, 3])
    assert travelled > 3.0  # the ego vehicle drives
    assert any(len(f.boxes) for f in frames) and any(f.boxes["moving"].any() for f in frames)


def test_timestamp_keeps_nanoseconds():
    assert parse_timestamp_ns("2011-09-26 13:02:25.964389445") % 1_000_000_000 == 964389445


def test_oxts_rotation_order_is_rz_ry_rx():
    fields = np.zeros(30)
    fields[3:6] = (0.1, 0.2, 0.3)  # roll, pitch, yaw
    rot = oxts_pose(fields, 1.0)[:3, :3]
    r, p, y = 0.1, 0.2, 0.3
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    np.testing.assert_allclose(rot, rz @ ry @ rx)


def test_pose_agrees_with_pykitti(synth_kitti_root):
    pykitti = pytest.importorskip("pykitti")
    drive = drive_dirs(synth_kitti_root)[0]
    date, number = drive.parent.name, drive.name.split("_drive_")[1].split("_")[0]
    data = pykitti.raw(str(drive.parent.parent), date, number)
    ours = [f.sensor_pose for f in KittiRawDrive(drive).frames()]
    velo_from_imu = data.calib.T_velo_imu
    for k, packet in enumerate(data.oxts):
        theirs = packet.T_w_imu @ np.linalg.inv(velo_from_imu)
        theirs[:3, 3] -= data.oxts[0].T_w_imu[:3, 3]
        np.testing.assert_allclose(ours[k], theirs, atol=1e-6)


def test_bad_frame_goes_to_on_error_and_reading_continues(kitti_copy):
    drive = drive_dirs(kitti_copy)[0]
    bins = sorted((drive / "velodyne_points" / "data").glob("*.bin"))
    bins[3].write_bytes(bins[3].read_bytes()[:-5])
    errors: list[FrameError] = []
    frames = list(KittiRawDrive(drive).frames(errors.append))
    assert len(frames) == 11 and len(errors) == 1
    assert errors[0].frame == 3 and str(bins[3]) in str(errors[0]) and "multiple of 16" in str(errors[0])


def test_identity_poses_keep_world_frame_box_speeds(synth_kitti_root):
    drive = drive_dirs(synth_kitti_root)[0]
    with_oxts = list(KittiRawDrive(drive).frames())
    identity = list(KittiRawDrive(drive, SourceOptions(poses="identity")).frames())
    for a, b in zip(with_oxts, identity, strict=True):
        np.testing.assert_allclose(a.boxes["speed_mps"], b.boxes["speed_mps"])
        assert np.array_equal(a.boxes["moving"], b.boxes["moving"])


def test_identity_includes_the_calibration(synth_kitti_root, tmp_path):
    import shutil

    drive = drive_dirs(synth_kitti_root)[0]
    copy = tmp_path / drive.parent.name
    shutil.copytree(drive.parent, copy)
    log = KittiRawDrive(copy / drive.name)
    before = log.identity()
    calib = copy / "calib_imu_to_velo.txt"
    calib.write_text(calib.read_text() + "\n")
    assert log.identity() != before
