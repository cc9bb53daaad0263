"""The log formats ``gridgen synth`` writes, each named by its writer (kept apart from ``gridgen.synth`` so
that listing them for ``--help`` imports no simulation code)."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path

WRITERS: dict[str, str] = {
    "kitti": "gridgen.synth.kitti_raw:synthesize_kitti",
    "mcap": "gridgen.synth.mcap_writer:synthesize_mcap",
    "rosbag1": "gridgen.synth.rosbag_writer:synthesize_rosbag1",
    "nuscenes": "gridgen.synth.nuscenes_writer:synthesize_nuscenes",
    "av2": "gridgen.synth.av2_writer:synthesize_av2",
    "velodyne-pcap": "gridgen.synth.velodyne_pcap_writer:synthesize_velodyne_pcap",
}
"""``--format`` name → ``module:function`` of ``writer(out_dir, drives=, frames=, seed=, progress=, world=)
-> list[Path]`` (the logs written). A new format adds its line here."""


def writer(fmt: str) -> Callable[..., list[Path]]:
    """The log writer of ``gridgen synth --format fmt``, imported on first use."""
    module, _, function = WRITERS[fmt].partition(":")
    return getattr(importlib.import_module(module), function)
