"""The reader contract: one small class per log format behind one format-guessing entry point."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from gridgen.errors import FrameError
from gridgen.frame import Frame

POSE_MODES = ("auto", "identity", "lidar-odometry")


@dataclass(frozen=True)
class SourceOptions:
    """Reader options shared by every format; a reader ignores those that do not apply to it.

    Attributes:
        poses: ``auto`` uses the log's own poses and refuses a log that has none; ``identity`` uses the
            identity pose for every sweep; ``lidar-odometry`` estimates poses by ICP (open3d extra).
        nominal_rate_hz: sweep rate assumed when a log has no timestamps (only with ``allow_nominal_time``).
        allow_nominal_time: accept a log without timestamps and number its sweeps at ``nominal_rate_hz``.
        pointcloud_topic: ROS/MCAP topic of the sweeps (auto-detected when None).
        odometry_topic: ROS/MCAP ``nav_msgs/Odometry`` topic for poses (tf is used when None).
        fixed_frame: tf frame the poses are expressed in (auto-detected when None).
        lidars: Waymo lidar names to merge (all five when empty).
        returns: Waymo range-image returns: ``first`` or ``both``.
        pose_file: KITTI-format pose file for point-cloud folders (PCD/PLY).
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

    def __post_init__(self) -> None:
        if self.poses not in POSE_MODES:
            raise ValueError(f"poses must be one of {POSE_MODES}, got {self.poses!r}")
        if self.returns not in ("first", "both"):
            raise ValueError(f"returns must be 'first' or 'both', got {self.returns!r}")
        if self.nominal_rate_hz <= 0:
            raise ValueError("nominal_rate_hz must be > 0")


OnError = Callable[[FrameError], None]


def raise_error(error: FrameError) -> None:
    """The default frame-error policy: stop at the first bad sweep."""
    raise error


class LogSource(ABC):
    """One log (a drive, a bag, a segment) of one format.

    Subclasses set ``format``, implement ``detect``/``find`` (class methods that recognise and list logs
    under a path) and ``read_frames``. ``frames(on_error)`` yields good sweeps in time order; for a bad
    sweep a reader builds a :class:`FrameError` naming the file, the frame and the problem and calls
    ``on_error`` with it, which either raises (stop) or records it (skip) so that reading goes on.
    """

    format: ClassVar[str] = ""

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

    @classmethod
    @abstractmethod
    def find(cls, root: Path) -> list[Path]:
        """Every log of this format at or below ``root``, sorted."""
        ...

    @abstractmethod
    def __len__(self) -> int:
        """Number of sweeps (an upper bound when it cannot be known without reading)."""
        ...

    @abstractmethod
    def read_frames(self, on_error: OnError = raise_error) -> Iterator[Frame]:
        """Sweeps in time order with the log's own poses; bad sweeps go to ``on_error``."""
        ...

    def frames(self, on_error: OnError = raise_error) -> Iterator[Frame]:
        """Sweeps in time order; with ``poses="lidar-odometry"`` their poses are estimated by ICP."""
        frames = self.read_frames(on_error)
        if self.options.poses == "lidar-odometry":
            from gridgen.odometry import estimate_poses

            frames = estimate_poses(frames, on_error=on_error)
        return frames

    def identity(self) -> dict[str, object]:
        """What identifies this log's content for resumption: path, sizes and modification times."""
        files = [self.path] if self.path.is_file() else sorted(p for p in self.path.rglob("*") if p.is_file())
        total = 0
        latest = 0
        for f in files:
            st = f.stat()
            total += st.st_size
            latest = max(latest, st.st_mtime_ns)
        return {"path": str(self.path.resolve()), "files": len(files), "bytes": total, "mtime_ns": latest}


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
