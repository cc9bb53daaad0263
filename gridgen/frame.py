"""The one thing every log reader produces: a timestamped sweep with its pose and boxes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Object boxes travel as a NumPy structured array with this dtype. In a ``Frame`` the boxes are
# in that frame's sensor coordinates; in a shard they are in the grid frame of that frame.
BOX_DTYPE = np.dtype(
    [
        ("track_id", "<i8"),
        ("category", "S16"),
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("length", "<f4"),
        ("width", "<f4"),
        ("height", "<f4"),
        ("yaw", "<f4"),
        ("speed_mps", "<f4"),
        ("moving", "?"),
    ]
)

VEHICLE_CATEGORIES = frozenset({b"car", b"van", b"truck", b"tram", b"bus", b"vehicle", b"misc"})
# Moving thresholds (the lab's Waymo pipeline): vehicles above 5 km/h, everything else above 3 km/h.
MOVING_KMH_VEHICLE = 5.0
MOVING_KMH_OTHER = 3.0


def empty_boxes(n: int = 0) -> np.ndarray:
    """A zeroed box table of length ``n``."""
    return np.zeros(n, dtype=BOX_DTYPE)


def is_moving(category: bytes | str, speed_mps: float) -> bool:
    """The MOBBM notion of moving: above 5 km/h for vehicles, above 3 km/h otherwise."""
    name = category.encode() if isinstance(category, str) else category
    limit = MOVING_KMH_VEHICLE if name.lower() in VEHICLE_CATEGORIES else MOVING_KMH_OTHER
    return speed_mps * 3.6 > limit


@dataclass
class Frame:
    """One LiDAR sweep.

    Attributes:
        t_ns: timestamp of the sweep in nanoseconds (log clock).
        points: (N, 3) or (N, 4) float32, x, y, z[, intensity] in the sensor frame.
        sensor_pose: (4, 4) float64, pose of the sensor in the log's world frame.
        boxes: ``BOX_DTYPE`` array in the sensor frame (empty when the log has no labels).
        index: position of the sweep in its log (for error messages and resumption).
        source: file the sweep came from (for error messages).
    """

    t_ns: int
    points: np.ndarray
    sensor_pose: np.ndarray
    boxes: np.ndarray = field(default_factory=empty_boxes)
    index: int = 0
    source: str = ""
