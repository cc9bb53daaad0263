"""KITTI's text formats, shared by the readers that meet them (and the writers that produce them): pose
files (12 numbers a line, a row-major 3×4 matrix), ``times.txt`` (seconds a line) and the OXTS Mercator
constant.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gridgen.errors import FrameError, ReaderError

EARTH_RADIUS_M = 6378137.0
"""The Earth radius of KITTI's OXTS-to-Mercator conversion (its devkit's ``latlonToMercator``)."""


def _lines(path: Path, what: str) -> list[str]:
    """The lines of a text file without trailing blank ones; a ReaderError naming ``what`` if unreadable."""
    try:
        lines = Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ReaderError(path, f"cannot read {what}: {exc}") from None
    while lines and not lines[-1].strip():
        lines.pop()
    return lines


def parse_pose_line(line: str) -> np.ndarray:
    """A 4×4 pose from one KITTI pose line (12 numbers, a row-major 3×4 matrix); ValueError if malformed."""
    fields = line.split()
    if len(fields) != 12:
        raise ValueError(f"expected 12 numbers, found {len(fields)}")
    values = np.array([float(v) for v in fields], dtype=np.float64)
    if not np.isfinite(values).all():
        raise ValueError("non-finite value")
    pose = np.eye(4)
    pose[:3, :4] = values.reshape(3, 4)
    return pose


def read_pose_file(path: Path) -> list[np.ndarray | str]:
    """Each line of a KITTI-format pose file: its 4×4 pose, or the problem with that line as a string."""
    out: list[np.ndarray | str] = []
    for number, line in enumerate(_lines(path, "pose file"), start=1):
        try:
            out.append(parse_pose_line(line))
        except ValueError as exc:
            out.append(f"bad pose on line {number} of {path}: {exc}")
    return out


def pose_of_frame(
    poses: list[np.ndarray | str], line: int, where: object, frame: int | None = None
) -> np.ndarray:
    """The pose on line ``line`` (from 0) of :func:`read_pose_file`'s lines, for frame ``frame`` (``line``
    when None); a FrameError naming ``where`` when the line is missing or bad (the frame is skipped, not
    the log)."""
    frame = line if frame is None else frame
    if line >= len(poses):
        raise FrameError(where, f"no pose line (pose file has only {len(poses)} lines)", frame=frame)
    if isinstance(poses[line], str):
        raise FrameError(where, str(poses[line]), frame=frame)
    return np.asarray(poses[line])


def read_times(path: Path) -> list[float | str]:
    """Each line of a ``times.txt``: seconds as a float, or the problem with that line as a string."""
    out: list[float | str] = []
    for number, line in enumerate(_lines(path, "timestamps"), start=1):
        try:
            value = float(line.strip())
        except ValueError:
            out.append(f"bad timestamp {line.strip()!r} on line {number} of {path}")
            continue
        out.append(value if np.isfinite(value) else f"non-finite timestamp on line {number} of {path}")
    return out
