"""``gridgen convert`` reader flags on every format that uses them: topics, frames, lidars, pose files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_pointcloud_folder import write_folder
from typer.testing import CliRunner
from waymo_fixtures import write_segment

from gridgen.cli import app
from gridgen.shards import Shard, find_shards
from gridgen.synth import synthesize_mcap

runner = CliRunner()
SMALL = ["--set", "grid.size=64", "-q"]


def run(*args, code: int = 0):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == code, result.output + repr(result.exception)
    return result


def _only_shard(folder) -> Shard:
    (path,) = find_shards(folder)
    return Shard(path)


@pytest.fixture(scope="module")
def mcap_log(tmp_path_factory):
    return synthesize_mcap(tmp_path_factory.mktemp("mcap"), drives=1, frames=4, seed=2)[0]


def test_topic_odom_topic_and_fixed_frame(mcap_log, tmp_path):
    run("convert", mcap_log, "-o", tmp_path / "tf", *SMALL)
    run(
        "convert",
        mcap_log,
        "-o",
        tmp_path / "odom",
        *SMALL,
        "--topic",
        "/velodyne_points",
        "--odom-topic",
        "/odom",
        "--fixed-frame",
        "odom",
    )
    by_tf, by_odom = _only_shard(tmp_path / "tf"), _only_shard(tmp_path / "odom")
    options = json.loads(by_odom.attrs["source_options"])
    assert options["pointcloud_topic"] == "/velodyne_points" and options["odometry_topic"] == "/odom"
    assert options["fixed_frame"] == "odom"
    assert len(by_tf) == len(by_odom) == 4
    np.testing.assert_allclose(by_tf.poses, by_odom.poses, atol=1e-3)  # tf and odometry agree
    moved = np.linalg.norm(by_odom.poses[-1, :3, 3] - by_odom.poses[0, :3, 3])
    assert moved > 1.0
    run("convert", mcap_log, "-o", tmp_path / "old", *SMALL, "--odometry-topic", "/odom")  # the old spelling
    assert json.loads(_only_shard(tmp_path / "old").attrs["source_options"])["odometry_topic"] == "/odom"


def test_unknown_topic_and_frame_are_named(mcap_log, tmp_path):
    bad_topic = run("convert", mcap_log, "-o", tmp_path / "a", *SMALL, "--topic", "/nope", code=1)
    assert "/nope" in bad_topic.output and "/velodyne_points" in bad_topic.output
    bad_frame = run("convert", mcap_log, "-o", tmp_path / "b", *SMALL, "--fixed-frame", "mars", code=1)
    assert "mars" in bad_frame.output


def test_waymo_lidars_and_returns(tmp_path):
    lidar_file = write_segment(tmp_path / "waymo", n_frames=2)
    run("convert", lidar_file, "-o", tmp_path / "top", *SMALL, "--store-measurements", "--lidar", "TOP")
    run(
        "convert",
        lidar_file,
        "-o",
        tmp_path / "all",
        *SMALL,
        "--store-measurements",
        "--returns",
        "both",
        "--lidar",
        "TOP",
        "--lidar",
        "FRONT",
        "--lidar",
        "SIDE_LEFT",
        "--lidar",
        "SIDE_RIGHT",
        "--lidar",
        "REAR",
    )
    top, everything = _only_shard(tmp_path / "top"), _only_shard(tmp_path / "all")
    assert json.loads(top.attrs["source_options"])["lidars"] == ["TOP"]
    assert json.loads(everything.attrs["source_options"])["returns"] == "both"
    assert top.attrs["source_format"] == "waymo-v2" and len(top) == 2
    hits_top = (top.measurements() == 1).sum()
    hits_all = (everything.measurements() == 1).sum()
    assert hits_all > hits_top  # more lidars and both returns hit more of the scene


def test_pose_file_for_point_cloud_folders(tmp_path):
    folder = write_folder(tmp_path)
    poses = tmp_path / "poses_elsewhere.txt"
    (folder / "poses.txt").rename(poses)
    run("convert", folder, "-o", tmp_path / "none", *SMALL, code=1)  # no poses: refused
    run("convert", folder, "-o", tmp_path / "out", *SMALL, "--pose-file", poses, "--nominal-rate", 10)
    shard = _only_shard(tmp_path / "out")
    np.testing.assert_allclose(shard.poses[:, 0, 3], [0.0, 1.5, 3.0, 4.5], atol=1e-6)
