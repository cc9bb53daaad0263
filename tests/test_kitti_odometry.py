"""KITTI odometry reader and ICP odometry (gridgen/icp.py): real sweeps, built logs, corrupt inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import SHARED_DATA as DATA
from gridgen.errors import FrameError, ReaderError
from gridgen.frame import Frame
from gridgen.icp import (
    IcpSettings,
    VoxelHash,
    estimate_normals,
    estimate_poses,
    posed_frames,
    register_numpy,
    voxel_downsample,
)
from gridgen.sources import SourceOptions, find_logs
from gridgen.sources.kitti_odometry import KittiOdometrySource, velodyne_poses
from gridgen.sources.kitti_text import parse_pose_line

KITTI_ODOM = DATA / "kitti_odometry_00"
TR = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0, 0, 0, 1],
    ]
)


def real_sequence() -> Path:
    if not (KITTI_ODOM / "sequences" / "00" / "velodyne").is_dir():
        pytest.skip(f"real KITTI odometry data not found at {KITTI_ODOM}")
    return KITTI_ODOM


def pose_text(pose: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in pose[:3, :4].ravel())


def write_sequence(root: Path, n: int = 4, points: int = 200, seed: int = 0) -> Path:
    """A small KITTI odometry dataset root with sequence 07: sweeps, times, calib and camera poses."""
    rng = np.random.default_rng(seed)
    seq = root / "sequences" / "07"
    (seq / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    for i in range(n):
        cloud = rng.uniform(-20, 20, (points, 4)).astype(np.float32)
        cloud.tofile(seq / "velodyne" / f"{i:06d}.bin")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n)))
    (seq / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + pose_text(TR) + "\n")
    cam = [np.eye(4) for _ in range(n)]
    for i, pose in enumerate(cam):
        pose[2, 3] = 0.8 * i  # camera z is forward
    (root / "poses" / "07.txt").write_text("".join(pose_text(p) + "\n" for p in cam))
    return seq


def collect(source) -> tuple[list[Frame], list[FrameError]]:
    errors: list[FrameError] = []
    return list(source.frames(on_error=errors.append)), errors


# ---------------------------------------------------------------------------------------------- reader


def test_find_dataset_root_and_single_sequence(tmp_path: Path) -> None:
    seq = write_sequence(tmp_path)
    assert [s.path for s in find_logs([tmp_path])] == [seq]
    assert [s.path for s in find_logs([seq])] == [seq]
    assert find_logs([tmp_path])[0].format == "kitti-odometry"
    assert KittiOdometrySource.find(tmp_path / "poses") == []
    before = KittiOdometrySource(seq).identity()
    assert before["files"] == 7  # 4 sweeps, times, calib and the pose file outside the sequence
    (tmp_path / "poses" / "07.txt").write_text((tmp_path / "poses" / "07.txt").read_text() + "\n")
    assert KittiOdometrySource(seq).identity()["bytes"] == before["bytes"] + 1


def test_built_sequence_frames_times_and_velodyne_poses(tmp_path: Path) -> None:
    seq = write_sequence(tmp_path, n=4)
    frames, errors = collect(KittiOdometrySource(seq))
    assert not errors and len(frames) == 4
    assert [f.t_ns for f in frames] == [0, 100_000_000, 200_000_000, 300_000_000]
    assert frames[2].points.shape == (200, 4) and frames[2].points.dtype == np.float32
    # camera forward (z) motion is velodyne forward (x) motion
    np.testing.assert_allclose(frames[3].sensor_pose[:3, 3], TR[:3, :3].T @ [0, 0, 2.4], atol=1e-6)
    assert abs(frames[3].sensor_pose[0, 3] - 2.4) < 0.01
    assert frames[1].index == 1 and frames[1].source.endswith("000001.bin")


def test_velodyne_pose_composition_moves_points_consistently() -> None:
    """inv(Tr)·P·Tr maps a velodyne point at sweep k to where the camera poses put it at sweep 0."""
    rng = np.random.default_rng(3)
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    p_cam = np.eye(4)
    p_cam[:3, :3] = q * np.sign(np.linalg.det(q))
    p_cam[:3, 3] = rng.normal(size=3)
    x_velo_k = np.append(rng.normal(size=3), 1.0)
    x_cam_k = TR @ x_velo_k  # velodyne k -> camera k
    x_cam_0 = p_cam @ x_cam_k  # camera k -> camera 0 (the ground-truth pose)
    x_velo_0 = np.linalg.solve(TR, x_cam_0)  # camera 0 -> velodyne 0
    np.testing.assert_allclose(velodyne_poses(p_cam, TR) @ x_velo_k, x_velo_0)
    np.testing.assert_allclose(velodyne_poses(np.eye(4), TR), np.eye(4), atol=1e-12)


def test_missing_poses_raise_unless_identity(tmp_path: Path) -> None:
    seq = write_sequence(tmp_path)
    (tmp_path / "poses" / "07.txt").unlink()
    with pytest.raises(ReaderError, match="07.txt"):
        KittiOdometrySource(seq).frames()
    frames, _ = collect(KittiOdometrySource(seq, SourceOptions(poses="identity")))
    assert len(frames) == 4 and all(np.array_equal(f.sensor_pose, np.eye(4)) for f in frames)


def test_missing_times_raise_unless_nominal(tmp_path: Path) -> None:
    seq = write_sequence(tmp_path)
    (seq / "times.txt").unlink()
    with pytest.raises(ReaderError, match="times.txt"):
        KittiOdometrySource(seq).frames()
    frames, _ = collect(KittiOdometrySource(seq, SourceOptions(allow_nominal_time=True, nominal_rate_hz=5.0)))
    assert [f.t_ns for f in frames] == [0, 200_000_000, 400_000_000, 600_000_000]


def test_corrupt_sweeps_are_reported_with_file_and_frame(tmp_path: Path) -> None:
    seq = write_sequence(tmp_path, n=6)
    velo = seq / "velodyne"
    (velo / "000001.bin").write_bytes((velo / "000001.bin").read_bytes()[:-5])  # truncated
    nan = np.fromfile(velo / "000002.bin", dtype=np.float32).reshape(-1, 4)
    nan[:50, 1] = np.nan
    nan[50:60, 2] = np.inf
    nan.tofile(velo / "000002.bin")
    (velo / "000003.bin").write_bytes(b"")  # empty
    np.full((10, 4), np.nan, np.float32).tofile(velo / "000004.bin")  # all invalid
    frames, errors = collect(KittiOdometrySource(seq))
    assert [f.index for f in frames] == [0, 2, 5]
    assert len(frames[1].points) == 140 and np.isfinite(frames[1].points).all()
    assert [e.frame for e in errors] == [1, 3, 4]
    assert (
        "000001.bin" in str(errors[0]) and "multiple of 16" in str(errors[0]) and "frame 1" in str(errors[0])
    )
    assert "000003.bin" in str(errors[1]) and "empty" in str(errors[1])
    assert "NaN/Inf" in str(errors[2])
    with pytest.raises(FrameError, match="frame 1"):
        list(KittiOdometrySource(seq).frames())


def test_bad_pose_line_and_non_monotonic_time(tmp_path: Path) -> None:
    seq = write_sequence(tmp_path, n=5)
    poses = (tmp_path / "poses" / "07.txt").read_text().splitlines()
    poses[1] = "1 2 3"
    (tmp_path / "poses" / "07.txt").write_text("\n".join(poses[:4]) + "\n")  # line 2 bad, line 5 missing
    (seq / "times.txt").write_text("0.0\n0.1\n0.2\n0.15\n0.4\n")
    frames, errors = collect(KittiOdometrySource(seq))
    assert [f.index for f in frames] == [0, 2]
    assert [(e.frame, e.path.endswith(f"{e.frame:06d}.bin")) for e in errors] == [
        (1, True),
        (3, True),
        (4, True),
    ]
    assert "line 2" in str(errors[0]) and "07.txt" in str(errors[0])
    assert "does not increase" in str(errors[1])
    assert "no pose line" in str(errors[2])


def test_parse_pose_line_rejects_garbage() -> None:
    with pytest.raises(ValueError):
        parse_pose_line("1 2 3 4 5 6 7 8 9 10 11 nan")
    with pytest.raises(ValueError):
        parse_pose_line("a b c d e f g h i j k l")
    np.testing.assert_array_equal(parse_pose_line(" ".join(["0"] * 12))[3], [0, 0, 0, 1])


# ------------------------------------------------------------------------------------------- real data


def _world(frame: Frame, pose: np.ndarray, voxel: float = 0.2) -> np.ndarray:
    p = frame.points[:, :3].astype(np.float64)
    p = p[np.hypot(p[:, 0], p[:, 1]) < 40.0]
    return voxel_downsample(p @ pose[:3, :3].T + pose[:3, 3], voxel)


def overlap(a: np.ndarray, b: np.ndarray, radius: float = 0.2) -> float:
    """Fraction of points of ``b`` within ``radius`` of some point of ``a``."""
    idx, _ = VoxelHash(a, radius).nearest(b, radius)
    return float((idx >= 0).mean())


@pytest.mark.realdata
def test_real_sequence_reads_and_poses_align_sweeps() -> None:
    root = real_sequence()
    logs = find_logs([root])
    assert len(logs) == 1 and logs[0].format == "kitti-odometry" and len(logs[0]) == 6
    frames, errors = collect(logs[0])
    assert not errors and len(frames) == 6
    assert len(frames[0].points) == 124668  # 1,994,688 bytes / 16
    assert np.all(np.diff([f.t_ns for f in frames]) > 90_000_000)
    # ~0.86 m forward (velodyne +x) per sweep
    assert 0.8 < frames[1].sensor_pose[0, 3] < 0.9 and abs(frames[1].sensor_pose[2, 3]) < 0.1
    for k in (0, 2, 4):
        a, b = frames[k], frames[k + 1]
        with_poses = overlap(_world(a, a.sensor_pose), _world(b, b.sensor_pose))
        identity = overlap(_world(a, np.eye(4)), _world(b, np.eye(4)))
        assert with_poses > identity + 0.1, (k, with_poses, identity)


# -------------------------------------------------------------------------------------------- odometry


def _relative(frames: list[Frame], k: int) -> np.ndarray:
    return np.linalg.inv(frames[k - 1].sensor_pose) @ frames[k].sensor_pose


def _angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def box_scene(rng: np.random.Generator) -> np.ndarray:
    """Points on a ground plane, two walls and a few boxes: a scene that constrains all six motions."""
    parts = [np.c_[rng.uniform(-30, 30, (6000, 2)), np.full(6000, -1.7)]]
    parts.append(np.c_[rng.uniform(-30, 30, 3000), np.full(3000, 12.0), rng.uniform(-1.7, 3, 3000)])
    parts.append(np.c_[np.full(3000, 25.0), rng.uniform(-15, 12, 3000), rng.uniform(-1.7, 3, 3000)])
    for cx, cy in ((8, -5), (-10, 6), (15, 4), (-4, -9)):
        face = rng.uniform(-1, 1, (1500, 3)) * [1.0, 1.0, 1.2]
        axis = rng.integers(0, 3, 1500)
        face[np.arange(1500), axis] = np.sign(face[np.arange(1500), axis])
        parts.append(face + [cx, cy, -0.5])
    return np.concatenate(parts)


def motion(yaw_deg: float, t: tuple[float, float, float]) -> np.ndarray:
    y = np.radians(yaw_deg)
    out = np.eye(4)
    out[:2, :2] = [[np.cos(y), -np.sin(y)], [np.sin(y), np.cos(y)]]
    out[:3, 3] = t
    return out


def test_icp_recovers_a_known_motion_on_a_synthetic_scene() -> None:
    rng = np.random.default_rng(0)
    world = box_scene(rng)
    truth = [np.eye(4)]
    for _ in range(3):
        truth.append(truth[-1] @ motion(2.0, (0.8, 0.1, 0.02)))
    frames = []
    for k, pose in enumerate(truth):  # each sweep sees the world from its pose, with noise
        local = (world - pose[:3, 3]) @ pose[:3, :3]
        local += rng.normal(scale=0.01, size=local.shape)
        frames.append(
            Frame(
                t_ns=k * 100_000_000, points=local.astype(np.float32), sensor_pose=np.zeros((4, 4)), index=k
            )
        )
    est = list(estimate_poses(frames, IcpSettings(backend="numpy")))
    np.testing.assert_array_equal(est[0].sensor_pose, np.eye(4))
    for k in range(1, 4):
        err = np.linalg.inv(np.linalg.inv(truth[k - 1]) @ truth[k]) @ _relative(est, k)
        assert np.linalg.norm(err[:3, 3]) < 0.03 and _angle_deg(err[:3, :3]) < 0.1


def test_odometry_reports_a_sweep_it_cannot_register() -> None:
    rng = np.random.default_rng(1)
    world = box_scene(rng).astype(np.float32)
    lonely = np.array([[50.0, 50.0, 0.0]] * 3, np.float32)  # nothing to match
    frames = [
        Frame(t_ns=k, points=p, sensor_pose=np.eye(4), index=k, source=f"s{k}")
        for k, p in enumerate([world, lonely, world])
    ]
    errors: list[FrameError] = []
    est = list(estimate_poses(frames, IcpSettings(backend="numpy"), on_error=errors.append))
    assert [f.index for f in est] == [0, 2] and [e.frame for e in errors] == [1] and "s1" in str(errors[0])
    np.testing.assert_allclose(est[1].sensor_pose, np.eye(4), atol=5e-3)


@pytest.mark.realdata
def test_icp_odometry_on_real_sweeps_matches_ground_truth() -> None:
    frames, _ = collect(KittiOdometrySource(real_sequence() / "sequences" / "00"))
    frames = frames[:4]
    est = list(estimate_poses(frames, IcpSettings(backend="numpy")))
    for k in range(1, len(frames)):
        gt, icp = _relative(frames, k), _relative(est, k)
        err = np.linalg.inv(gt) @ icp
        assert _angle_deg(err[:3, :3]) < 0.5
        # direction of travel agrees closely; the length within 25 % (these sweeps align best at
        # ~0.7 m per step by their own overlap, against 0.86 m in the ground truth)
        cos = gt[:3, 3] @ icp[:3, 3] / np.linalg.norm(gt[:3, 3]) / np.linalg.norm(icp[:3, 3])
        assert cos > np.cos(np.radians(5))
        assert abs(np.linalg.norm(icp[:3, 3]) / np.linalg.norm(gt[:3, 3]) - 1) < 0.25
        # and ICP aligns the sweeps at least as well as the ground truth does
        a, b = frames[k - 1], frames[k]
        assert (
            overlap(_world(a, np.eye(4)), _world(b, icp))
            >= overlap(_world(a, np.eye(4)), _world(b, gt)) - 0.02
        )


@pytest.mark.realdata
def test_icp_option_replaces_poses() -> None:
    seq = real_sequence() / "sequences" / "00"
    frames = list(posed_frames(KittiOdometrySource(seq, SourceOptions(poses="icp"))))
    assert len(frames) == 6 and np.array_equal(frames[0].sensor_pose, np.eye(4))
    assert 0.5 < frames[5].sensor_pose[0, 3] / 5 < 1.0  # forward motion per sweep


# ------------------------------------------------------------------------------- numba kernels vs NumPy


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.2, 2.0))
def test_voxel_hash_nearest_matches_brute_force(seed: int, radius: float) -> None:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-5, 5, (300, 3))
    queries = rng.uniform(-6, 6, (200, 3))
    idx, d2 = VoxelHash(points, radius).nearest(queries, radius)
    dist2 = ((queries[:, None, :] - points[None, :, :]) ** 2).sum(-1)
    best = dist2.argmin(1)
    within = dist2[np.arange(len(queries)), best] <= radius * radius
    np.testing.assert_array_equal(idx >= 0, within)
    np.testing.assert_allclose(d2[within], dist2[np.arange(len(queries)), best][within])
    np.testing.assert_allclose(dist2[np.flatnonzero(within), idx[within]], d2[within])


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_covariances_match_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-3, 3, (150, 3))
    radius = 1.2
    cov, count = VoxelHash(points, radius).covariances(radius)
    for i in range(0, 150, 7):
        near = points[np.linalg.norm(points - points[i], axis=1) <= radius]
        assert count[i] == len(near)
        np.testing.assert_allclose(cov[i], np.cov(near.T, bias=True), atol=1e-9)


def test_normals_of_a_plane_are_its_normal() -> None:
    rng = np.random.default_rng(2)
    plane = np.c_[rng.uniform(-5, 5, (2000, 2)), np.zeros(2000)]
    normals, good = estimate_normals(VoxelHash(plane, 1.0), 1.0)
    assert good.mean() > 0.95
    np.testing.assert_allclose(np.abs(normals[good, 2]), 1.0, atol=1e-6)


def test_voxel_downsample_gives_centroids() -> None:
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.2, 0.2]])
    out = voxel_downsample(points, 1.0)
    np.testing.assert_allclose(sorted(map(tuple, out)), [(0.2, 0.2, 0.2), (1.5, 0.2, 0.2)])


def test_register_numpy_identity_for_identical_scans() -> None:
    scan = box_scene(np.random.default_rng(4))
    transform, matched = register_numpy(scan, scan, np.eye(4), IcpSettings())
    assert matched > 1000
    np.testing.assert_allclose(transform, np.eye(4), atol=5e-3)  # voxel centroids differ slightly


def test_open3d_backend_is_optional() -> None:
    from gridgen.icp import have_open3d

    if have_open3d():
        scan = box_scene(np.random.default_rng(5))
        moved = (scan - [0.5, 0.0, 0.0]) @ motion(1.0, (0, 0, 0))[:3, :3]
        t_numpy, _ = register_numpy(moved, scan, np.eye(4), IcpSettings(backend="numpy"))
        frames = [
            Frame(t_ns=k, points=p.astype(np.float32), sensor_pose=np.eye(4))
            for k, p in enumerate([scan, moved])
        ]
        est = list(estimate_poses(frames, IcpSettings(backend="open3d")))
        np.testing.assert_allclose(est[1].sensor_pose, t_numpy, atol=0.02)  # open3d agrees with numpy
    else:
        with pytest.raises(ImportError, match="open3d"):
            list(
                estimate_poses(
                    [Frame(t_ns=0, points=np.zeros((1, 3), np.float32), sensor_pose=np.eye(4))] * 2,
                    IcpSettings(backend="open3d"),
                )
            )


def test_icp_recovers_after_a_sweep_it_cannot_register() -> None:
    rng = np.random.default_rng(3)
    scene = box_scene(rng)
    blob = rng.normal(0.0, 0.05, (500, 3)) + [3.0, 0.0, 0.0]  # a near-empty, blocked sweep
    sweeps = [blob] + [scene - [0.5 * k, 0.0, 0.0] for k in range(1, 6)]
    frames = [
        Frame(
            t_ns=k * 100_000_000, points=p.astype(np.float32), sensor_pose=np.eye(4), index=k, source=f"s{k}"
        )
        for k, p in enumerate(sweeps)
    ]
    errors: list = []
    out = list(estimate_poses(frames, on_error=errors.append))
    assert len(errors) == 1 and errors[0].frame == 1
    assert [f.index for f in out] == [0, 2, 3, 4, 5]
    steps = np.diff([f.sensor_pose[0, 3] for f in out[1:]])
    np.testing.assert_allclose(steps, 0.5, atol=0.05)
