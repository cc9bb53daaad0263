"""Point arrays shared by the readers: dropping NaN/Inf returns and reading KITTI ``.bin`` sweeps."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numba
import numpy as np

from gridgen.errors import FrameError

KITTI_POINT_BYTES = 16  # float32 x, y, z, reflectance
# Field names read as the 4th column, in order of preference (PointCloud2, PCD and PLY alike).
INTENSITY_NAMES = ("intensity", "i", "reflectance", "reflectivity", "remission")


@numba.njit(cache=True, nogil=True)
def compact_finite(points: np.ndarray) -> int:
    """Move the rows with finite x, y, z to the front of ``points`` (in place, order kept); their count."""
    n, k = points.shape
    kept = 0
    for i in range(n):
        if np.isfinite(points[i, 0]) and np.isfinite(points[i, 1]) and np.isfinite(points[i, 2]):
            if kept != i:
                for c in range(k):
                    points[kept, c] = points[i, c]
            kept += 1
    return kept


def finite_points(points: np.ndarray, path: Path | str, index: int) -> np.ndarray:
    """The rows of a float32 (N, k) sweep with finite x, y, z; an empty or all-invalid sweep is a FrameError.

    Works in place when ``points`` is a writable contiguous float32 array (one pass, no temporaries).
    """
    if len(points) == 0:
        raise FrameError(path, "empty sweep (no points)", frame=index)
    if points.dtype != np.float32 or not points.flags.c_contiguous or not points.flags.writeable:
        points = np.array(points, dtype=np.float32, order="C")
    kept = compact_finite(points)
    if kept == 0:
        raise FrameError(path, f"all {len(points)} points are NaN/Inf", frame=index)
    return points[:kept]


def check_regular_file(path: Path | str, index: int | None = None) -> None:
    """Refuse a FIFO, socket or device named like a sweep (reading one could block forever)."""
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise FrameError(path, f"cannot read sweep: {exc.strerror or exc}", frame=index) from None
    if not stat.S_ISREG(mode):
        kind = "a FIFO" if stat.S_ISFIFO(mode) else "a directory" if stat.S_ISDIR(mode) else "a special file"
        raise FrameError(path, f"is {kind}, not a regular file", frame=index)


def read_velodyne_bin(path: Path | str, index: int = 0) -> np.ndarray:
    """The finite points of one KITTI ``.bin`` sweep as (N, 4) float32; a bad sweep raises FrameError."""
    return finite_points(read_float32_records(path, index, KITTI_POINT_BYTES // 4), path, index)


def read_float32_records(path: Path | str, index: int, floats: int) -> np.ndarray:
    """A sweep file of little-endian float32 records of ``floats`` values a point (KITTI ``.bin``, nuScenes
    ``.pcd.bin``) as an (N, floats) array; a missing, special or cut file raises FrameError."""
    try:
        check_regular_file(path, index)
        size = Path(path).stat().st_size
        if size % (4 * floats):
            raise FrameError(
                path, f"size {size} bytes is not a multiple of {4 * floats} (truncated sweep?)", frame=index
            )
        return np.fromfile(path, dtype="<f4").reshape(-1, floats)
    except OSError as exc:
        raise FrameError(path, f"cannot read sweep: {exc.strerror or exc}", frame=index) from None
