"""Random bytes in any KITTI raw file give a FrameError/ReaderError naming the file, never a crash."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import drive_dirs
from gridgen.errors import ReaderError
from gridgen.sources.kitti_raw import KittiRawDrive

TARGETS = ["bin", "oxts", "timestamps", "calib", "tracklets"]


def _target(drive: Path, which: str) -> Path:
    return {
        "bin": sorted((drive / "velodyne_points/data").glob("*.bin"))[1],
        "oxts": sorted((drive / "oxts/data").glob("*.txt"))[1],
        "timestamps": drive / "velodyne_points/timestamps.txt",
        "calib": drive.parent / "calib_imu_to_velo.txt",
        "tracklets": drive / "tracklet_labels.xml",
    }[which]


@pytest.fixture(scope="module")
def pristine(synth_kitti_root, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fuzz")
    drive = drive_dirs(synth_kitti_root)[0]
    shutil.copytree(
        drive.parent, root / drive.parent.name, ignore=shutil.ignore_patterns("*_drive_0002_sync")
    )
    return root / drive.parent.name / drive.name


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from(TARGETS), payload=st.binary(max_size=300), keep=st.integers(0, 400))
def test_random_bytes_never_crash_the_reader(pristine, tmp_path_factory, which, payload, keep):
    work = tmp_path_factory.mktemp("case")
    drive = work / pristine.parent.name / pristine.name
    shutil.copytree(pristine.parent, drive.parent)
    target = _target(drive, which)
    original = target.read_bytes()
    target.write_bytes(original[:keep] + payload)
    errors: list[ReaderError] = []
    try:
        frames = list(KittiRawDrive(drive).frames(errors.append))
    except ReaderError as exc:
        assert exc.path  # a log-level error names its file
        return
    for err in errors:
        assert err.path and str(err).startswith(err.path)
    assert len(frames) + len(errors) >= len(list((drive / "velodyne_points/data").glob("*.bin"))) - 1
