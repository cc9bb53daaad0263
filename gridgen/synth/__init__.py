"""The synthetic world: a procedural town with traffic, a simulated HDL-64E and log writers.

``simulate_drive`` yields format-agnostic ``SimFrame`` sweeps; ``synthesize_kitti`` writes them as
complete KITTI raw drives that the project's readers (and pykitti) read like real data. The ROS
writers (``synthesize_mcap``, ``synthesize_rosbag1``, ``synthesize_rosbag2``) are imported on first
use, so that their serialisation dependencies load only when those formats are asked for.
"""

from __future__ import annotations

import importlib
from typing import Any

from gridgen.synth.drive import OXTS_FIELDS, SimFrame, simulate_drive
from gridgen.synth.kitti_raw import KITTI_DATE, KittiRawWriter, synthesize_kitti
from gridgen.synth.lidar import LidarModel

_LAZY = {
    "synthesize_mcap": "gridgen.synth.mcap_writer",
    "synthesize_rosbag1": "gridgen.synth.rosbag_writer",
    "synthesize_rosbag2": "gridgen.synth.rosbag_writer",
}


def __getattr__(name: str) -> Any:
    """Import a ROS log writer on first access."""
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "KITTI_DATE",
    "OXTS_FIELDS",
    "KittiRawWriter",
    "LidarModel",
    "SimFrame",
    "simulate_drive",
    "synthesize_kitti",
    "synthesize_mcap",
    "synthesize_rosbag1",
    "synthesize_rosbag2",
]
