"""The reader contract: one small class per log format behind one format-guessing entry point."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from gridgen.errors import FrameError, FrameErrorHandler, UsageError, raise_error
from gridgen.frame import Frame

POSE_MODES = ("auto", "identity", "icp", "kiss-icp")
ESTIMATED_POSES = ("icp", "kiss-icp")  # modes that estimate the poses (gridgen.icp.posed_frames)
KISS_ICP_SETTINGS = ("min_range_m", "max_range_m")  # the [icp] settings --poses kiss-icp uses
# what a "no poses" message suggests (benchmarks/bench_odometry.py: gridgen's ICP ties KISS-ICP on the
# real KITTI sweeps, is ~6x more accurate per sweep on synthetic drives, never lost track where KISS-ICP
# stuck at standstill (classic world), and needs no extra)
ESTIMATE_HINT = "--poses icp (or --poses kiss-icp, with the kiss-icp extra)"
OLD_POSE_NAMES = {
    "lidar-odometry": "icp"
}  # deprecated spellings (shards written before the rename record them)
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
MAX_TRANSLATION_M = 1e8  # 100,000 km: far beyond any map, still exact in whole grid cells
ROTATION_TOLERANCE = 1e-2


def check_time_ns(t_ns: object, path: object, index: int | None) -> int:
    """A sweep time as an int within int64 nanoseconds (years 1677-2262); FrameError naming it otherwise."""
    try:
        value = int(t_ns)  # type: ignore[call-overload]
    except (TypeError, ValueError, OverflowError):
        raise FrameError(path, f"timestamp {t_ns!r} is not a number of nanoseconds", frame=index) from None
    if not INT64_MIN <= value <= INT64_MAX:
        raise FrameError(
            path,
            f"timestamp {value} ns is outside the int64 nanosecond range (about years 1677-2262)",
            frame=index,
        )
    return value


def pose_problem(pose: object) -> str | None:
    """What makes a sensor pose unusable (not 4×4, NaN/Inf, translation beyond 1e8 m, not a rotation)."""
    try:
        matrix = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError):
        return "pose is not a 4x4 matrix of numbers"
    if matrix.shape != (4, 4):
        return f"pose has shape {matrix.shape}, expected (4, 4)"
    if not np.isfinite(matrix).all():
        return "pose contains NaN or Inf"
    reach = float(np.abs(matrix[:3, 3]).max())
    if reach > MAX_TRANSLATION_M:
        return f"pose translation {reach:.3g} m is out of range (at most {MAX_TRANSLATION_M:.0e} m)"
    rot = matrix[:3, :3]
    error = float(np.abs(rot @ rot.T - np.eye(3)).max())
    if error > ROTATION_TOLERANCE or not np.allclose(matrix[3], (0.0, 0.0, 0.0, 1.0)):
        return f"pose is not a rigid transform (rotation off orthonormal by {error:.3g})"
    return None


def rigid_transform_problem(matrix: np.ndarray) -> str | None:
    """What makes a calibration transform unusable (NaN/Inf, singular or not a rotation); None if fine."""
    if not np.isfinite(matrix).all():
        return "contains NaN or Inf"
    rot = matrix[:3, :3]
    det = float(np.linalg.det(rot))
    if abs(det) < 1e-6:
        return "its rotation is singular (determinant 0)"
    error = float(np.abs(rot @ rot.T - np.eye(3)).max())
    if error > ROTATION_TOLERANCE:
        return f"its rotation is not orthonormal (R·Rᵀ differs from I by {error:.3g})"
    return None


@dataclass(frozen=True)
class SourceOptions:
    """Reader options shared by every format; a reader ignores those that do not apply to it.

    Attributes:
        poses: ``auto`` uses the log's own poses and refuses a log that has none; ``identity`` uses the
            identity pose for every sweep; ``icp`` estimates poses by ICP (``gridgen.icp``; faster with the
            open3d extra); ``kiss-icp`` by KISS-ICP (``gridgen.kiss_odometry``, the kiss-icp extra). The
            old name ``lidar-odometry`` is read as ``icp``.
        nominal_rate_hz: sweep rate assumed when a log has no timestamps (only with ``allow_nominal_time``).
        allow_nominal_time: accept a log without timestamps and number its sweeps at ``nominal_rate_hz``.
        pointcloud_topic: ROS/MCAP topic of the sweeps (auto-detected when None).
        odometry_topic: ROS/MCAP ``nav_msgs/Odometry`` topic for poses, ``--odom-topic`` (tf when None).
        fixed_frame: tf frame the poses are expressed in (auto-detected when None).
        lidars: Waymo lidar names to merge (all five when empty).
        returns: Waymo range-image returns: ``first`` or ``both``.
        pose_file: KITTI-format pose file for point-cloud folders (PCD/PLY).
        icp: ``IcpSettings`` fields (``[icp]`` of the grid configuration) for ``poses="icp"`` as
            ``--icp KEY=VALUE`` pairs; ``kiss-icp`` takes only ``KISS_ICP_SETTINGS``; with any other pose
            mode an ICP setting is refused (it does nothing).
        every_sweep: nuScenes: read every LIDAR_TOP sweep (20 Hz), not every second one (10 Hz, the default).
    """

    poses: str = "auto"
    nominal_rate_hz: float = 10.0
    allow_nominal_time: bool = False
    pointcloud_topic: str | None = None
    odometry_topic: str | None = None
    fixed_frame: str | None = None
    lidars: tuple[str, ...] = ()
    returns: str = "first"
    pose_file: Path | None = None
    icp: tuple[tuple[str, str], ...] = ()
    every_sweep: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "poses", OLD_POSE_NAMES.get(self.poses, self.poses))
        refuse_unused_icp(self.poses, [key for key, _ in self.icp], "--icp settings", "--icp ")
        if self.poses not in POSE_MODES:
            raise UsageError(f"poses must be one of {POSE_MODES}, got {self.poses!r}")
        if self.returns not in ("first", "both"):
            raise UsageError(f"returns must be 'first' or 'both', got {self.returns!r}")
        if not 0 < self.nominal_rate_hz < math.inf:
            raise UsageError(f"--nominal-rate must be a rate in Hz > 0, got {self.nominal_rate_hz}")


def refuse_unused_icp(poses: str, keys: list[str], what: str, flag: str) -> None:
    """A usage error for ICP settings (``keys``, given as ``flag + key``, ``what`` naming them) that pose
    mode ``poses`` does not use: any, when it estimates no poses; all but the range crop for kiss-icp."""
    if keys and poses not in ESTIMATED_POSES:
        raise UsageError(f"{what} are only used with --poses icp or --poses kiss-icp")
    unused = [key for key in keys if poses == "kiss-icp" and key not in KISS_ICP_SETTINGS]
    if unused:
        raise UsageError(
            f"{flag}{unused[0]}: not used by --poses kiss-icp (it takes {', '.join(KISS_ICP_SETTINGS)})"
        )


OPTION_FLAGS = {
    "nominal_rate_hz": "--nominal-rate",
    "allow_nominal_time": "--nominal-rate",
    "pointcloud_topic": "--topic",
    "odometry_topic": "--odom-topic",
    "fixed_frame": "--fixed-frame",
    "lidars": "--lidar",
    "returns": "--returns",
    "pose_file": "--pose-file",
    "every_sweep": "--every-sweep",
}
"""The command-line flag of each format-specific reader option."""


def refuse_unused_options(options: SourceOptions, readers: Iterable[type[LogSource]]) -> None:
    """A usage error naming each format-specific option that was set but that none of ``readers`` reads
    (e.g. ``--lidar`` for KITTI drives): an option that silently does nothing is refused."""
    readers = list(readers)
    if not readers:
        return
    default = SourceOptions()
    used = {name for cls in readers for name in cls.uses_options}
    unused = sorted(
        {flag for name, flag in OPTION_FLAGS.items() if getattr(options, name) != getattr(default, name)}
        - {OPTION_FLAGS[name] for name in used}
    )
    if unused:
        formats = ", ".join(sorted({cls.format for cls in readers}))
        raise UsageError(f"{', '.join(unused)}: not used by the formats read here ({formats})")


class LogSource(ABC):
    """One log (a drive, a bag, a segment) of one format.

    Subclasses set ``format``, implement ``detect``/``find`` (class methods that recognise and list logs
    under a path) and ``read_frames``. ``frames(on_error)`` yields good sweeps in time order; for a bad
    sweep a reader builds a :class:`FrameError` naming the file, the frame and the problem and calls
    ``on_error`` with it, which either raises (stop) or records it (skip) so that reading goes on.
    """

    format: ClassVar[str] = ""
    uses_options: ClassVar[tuple[str, ...]] = ()
    """The ``SourceOptions`` fields this reader reads (besides ``poses`` and ``icp``, which every log has)."""

    def __init__(self, path: Path, options: SourceOptions | None = None) -> None:
        self.path = Path(path)
        self.options = options or SourceOptions()

    @property
    def name(self) -> str:
        """Log name, unique within a dataset: the shard is called ``<name>.h5``."""
        return self.path.stem if self.path.is_file() else self.path.name

    @classmethod
    @abstractmethod
    def detect(cls, path: Path) -> bool:
        """Whether ``path`` itself is one log of this format."""
        ...

    pattern: ClassVar[str] = ""
    """Glob of the paths that may be logs of this format, for the default :meth:`find`."""

    @classmethod
    def claims(cls, path: Path) -> bool:
        """Whether :meth:`find` lists ``path``: by default what :meth:`detect` recognises (a reader may claim
        more, e.g. every ``.bag``, so that a damaged log fails when opened instead of being skipped)."""
        return cls.detect(path)

    @classmethod
    def find(cls, root: Path) -> list[Path]:
        """Every log of this format at or below ``root``, sorted: ``root`` itself when claimed, else every
        claimed path below it that matches ``pattern``."""
        root = Path(root)
        if cls.claims(root):
            return [root]
        if not root.is_dir() or not cls.pattern:
            return []
        return sorted(p for p in root.rglob(cls.pattern) if cls.claims(p))

    @abstractmethod
    def __len__(self) -> int:
        """Number of sweeps (an upper bound when it cannot be known without reading)."""
        ...

    @abstractmethod
    def read_frames(self, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
        """Sweeps in time order with the log's own poses; bad sweeps go to ``on_error``."""
        ...

    def frames(self, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
        """Sweeps in time order, each checked (time, pose). The poses are the log's own: with
        ``poses="icp"`` the conversion estimates them by ICP (``gridgen.icp.posed_frames``)."""
        return self.checked(self.read_frames(on_error), on_error)

    def checked(self, frames: Iterator[Frame], on_error: FrameErrorHandler) -> Iterator[Frame]:
        """Every reader's sweeps pass one value check: time in int64 ns and later than the last sweep kept,
        a usable pose (else a FrameError, so a sweep out of order is named and skipped, never fused)."""
        last: int | None = None
        for frame in frames:
            where = frame.source or self.path
            try:
                frame.t_ns = check_time_ns(frame.t_ns, where, frame.index)
                if last is not None and frame.t_ns <= last:
                    raise FrameError(where, time_order_problem(frame.t_ns - last), frame=frame.index)
                problem = pose_problem(frame.sensor_pose)
                if problem is not None:
                    raise FrameError(where, problem, frame=frame.index)
            except FrameError as err:
                on_error(err)
                continue
            last = frame.t_ns
            yield frame

    def identity(self) -> dict[str, object]:
        """What identifies this log's content for resumption: path, sizes and modification times."""
        files = [self.path] if self.path.is_file() else sorted(p for p in self.path.rglob("*") if p.is_file())
        return files_identity(self.path, files)


def files_identity(path: Path, files: Iterable[Path]) -> dict[str, object]:
    """A log's identity for resumption from the files it is read from: count, total size, latest mtime."""
    stats = [Path(f).stat() for f in files]
    return {
        "path": str(Path(path).resolve()),
        "files": len(stats),
        "bytes": sum(s.st_size for s in stats),
        "mtime_ns": max((s.st_mtime_ns for s in stats), default=0),
    }


def time_order_problem(dt_ns: int) -> str:
    """Why a sweep whose time is ``dt_ns`` after the last one kept (zero or less) is skipped."""
    if dt_ns == 0:
        return "timestamp does not increase (the previous sweep's time again)"
    return f"timestamp does not increase (time goes back {-dt_ns * 1e-9:.3f} s from the previous sweep)"


def identity_with_file(identity: dict[str, object], extra: Path) -> dict[str, object]:
    """A log identity extended by one more file (when it exists)."""
    if not extra.is_file():
        return identity
    st = extra.stat()
    return {
        **identity,
        "files": int(identity["files"]) + 1,
        "bytes": int(identity["bytes"]) + st.st_size,
        "mtime_ns": max(int(identity["mtime_ns"]), st.st_mtime_ns),
    }
