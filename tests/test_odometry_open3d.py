"""ICP through open3d (the ``open3d`` extra) against the NumPy fallback, on the shared KITTI odometry sweeps.

``./run test`` installs the open3d extra and CI the system library it needs (libusb), so under CI
(``CI`` set) a missing open3d is a failure, never a silent skip; elsewhere these tests skip without it.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import shared_data
from gridgen import icp
from gridgen.cli import app
from gridgen.icp import IcpSettings, estimate_poses, have_open3d
from gridgen.shards import Shard
from gridgen.sources.kitti_odometry import KittiOdometrySource

pytestmark = pytest.mark.realdata


def require_open3d() -> None:
    """Skip without open3d, except under CI, where the extra is part of the install."""
    if have_open3d():
        return
    if os.environ.get("CI"):
        pytest.fail(
            "open3d is not importable under CI: ./run must install gridgen[open3d] (and libusb-1.0-0)"
        )
    pytest.skip("the open3d extra is not installed")


def sequence() -> Path:
    return shared_data("kitti_odometry_00", "sequences", "00")


def relative(poses: list[np.ndarray], k: int) -> np.ndarray:
    return np.linalg.inv(poses[k - 1]) @ poses[k]


def angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def test_open3d_and_numpy_icp_agree_on_real_sweeps() -> None:
    require_open3d()
    frames = list(KittiOdometrySource(sequence()).frames())
    truth = [f.sensor_pose for f in frames]
    est = {
        backend: [f.sensor_pose for f in estimate_poses(frames, IcpSettings(backend=backend))]
        for backend in ("open3d", "numpy")
    }
    for k in range(1, len(frames)):
        o3d_step, np_step, gt = (relative(p, k) for p in (est["open3d"], est["numpy"], truth))
        between = np.linalg.inv(np_step) @ o3d_step
        # the two solvers minimise the same point-to-plane cost: within 2 cm and 0.1° per sweep
        assert np.linalg.norm(between[:3, 3]) < 0.02 and angle_deg(between[:3, :3]) < 0.1, k
        for step in (o3d_step, np_step):  # and both follow the ground truth's rotation and heading
            assert angle_deg((np.linalg.inv(gt) @ step)[:3, :3]) < 0.5
            cos = gt[:3, 3] @ step[:3, 3] / np.linalg.norm(gt[:3, 3]) / np.linalg.norm(step[:3, 3])
            assert cos > np.cos(np.radians(5))
    drift = np.linalg.norm(est["open3d"][-1][:3, 3] - est["numpy"][-1][:3, 3])
    assert drift < 0.05  # over 5 sweeps (~3.6 m)


def test_convert_icp_uses_open3d_and_matches_the_numpy_fallback(tmp_path, monkeypatch) -> None:
    require_open3d()
    seq = sequence()
    calls = {"open3d": 0}
    register = icp._register_open3d

    def counted(*args, **kwargs):
        calls["open3d"] += 1
        return register(*args, **kwargs)

    runner = CliRunner()

    def convert(out: Path) -> np.ndarray:
        args = ["convert", str(seq), "--output", str(out), "--poses", "icp", "--quiet"]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        (shard,) = sorted(out.glob("*.h5"))
        with Shard(shard) as s:
            assert s.attrs["pose_source"] == "icp" and len(s) == 6
            return s.poses

    with monkeypatch.context() as patch:
        patch.setattr(icp, "_register_open3d", counted)
        with_open3d = convert(tmp_path / "open3d")
    assert calls["open3d"] == 5  # one registration per sweep after the first, all through open3d
    with monkeypatch.context() as patch:
        patch.setitem(sys.modules, "open3d", None)  # as if the extra were not installed
        assert not have_open3d()
        fallback = convert(tmp_path / "numpy")
    assert calls["open3d"] == 5
    np.testing.assert_allclose(with_open3d[0], fallback[0])
    gaps = np.linalg.norm(with_open3d[:, :3, 3] - fallback[:, :3, 3], axis=1)
    assert gaps.max() < 0.05, gaps
    forward = with_open3d[-1, :3, 3] - with_open3d[0, :3, 3]
    assert 0.5 < np.linalg.norm(forward) / 5 < 1.0  # ~0.7 m per sweep, as the NumPy solver finds
