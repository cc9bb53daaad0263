"""KITTI odometry: ``sequences/NN/velodyne/*.bin`` with ``times.txt``, ``calib.txt`` and ``poses/NN.txt``.

The ground-truth poses of the benchmark are poses of camera 0 in the frame of camera 0 at the first
sweep. With ``Tr`` (velodyne to camera 0, from ``calib.txt``) the velodyne pose in the frame of the
first velodyne sweep is ``inv(Tr) · P · Tr``: a z-up world whose origin is the first sweep's sensor.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from gridgen.errors import FrameError, ReaderError
from gridgen.frame import Frame
from gridgen.sources import register_source
from gridgen.sources.base import (
    ESTIMATE_HINT,
    FrameErrorHandler,
    LogSource,
    check_time_ns,
    identity_with_file,
    raise_error,
    rigid_transform_problem,
)
from gridgen.sources.kitti_text import parse_pose_line, pose_of_frame, read_pose_file, read_times
from gridgen.sources.points import read_velodyne_bin


def read_calib_tr(path: Path) -> np.ndarray:
    """The 4×4 velodyne-to-camera-0 transform ``Tr`` of a KITTI odometry ``calib.txt``."""
    try:
        lines = Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ReaderError(path, f"cannot read calibration: {exc}") from None
    for line in lines:
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            try:
                tr = parse_pose_line(rest)
            except ValueError as exc:
                raise ReaderError(path, f"bad Tr line: {exc}") from None
            problem = rigid_transform_problem(tr)
            if problem is not None:
                raise ReaderError(path, f"the Tr calibration (velodyne to camera 0) {problem}")
            return tr
    raise ReaderError(path, "no 'Tr:' (velodyne to camera 0) line")


def velodyne_poses(camera_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """Camera-0 poses (K, 4, 4) to velodyne poses in the first velodyne frame: ``inv(Tr) · P · Tr``."""
    return np.linalg.inv(tr) @ camera_poses @ tr


@register_source
class KittiOdometrySource(LogSource):
    """One KITTI odometry sequence folder (``sequences/NN``)."""

    uses_options = ("nominal_rate_hz", "allow_nominal_time", "pose_file")

    format = "kitti-odometry"
    pattern = "*"  # a sequence (``sequences/NN``) is any folder that detect() recognises

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A folder with a ``velodyne/`` of ``.bin`` sweeps and a ``times.txt`` or ``calib.txt`` beside it."""
        path = Path(path)
        velodyne = path / "velodyne"
        if not velodyne.is_dir() or not ((path / "times.txt").is_file() or (path / "calib.txt").is_file()):
            return False
        return any(p.suffix == ".bin" for p in velodyne.iterdir())

    @property
    def sweeps(self) -> list[Path]:
        """The ``.bin`` files of the sequence, sorted by name."""
        return sorted(p for p in (self.path / "velodyne").iterdir() if p.suffix == ".bin")

    def __len__(self) -> int:
        return len(self.sweeps)

    def identity(self) -> dict[str, object]:
        """The sequence folder's files plus the pose file, which lives outside it."""
        return identity_with_file(super().identity(), self.pose_file())

    def pose_file(self) -> Path:
        """Where this sequence's poses are: ``options.pose_file`` or ``<root>/poses/NN.txt``."""
        if self.options.pose_file is not None:
            return Path(self.options.pose_file)
        return self.path.parent.parent / "poses" / f"{self.path.name}.txt"

    def _poses(self) -> list[np.ndarray | str] | None:
        """Per-sweep velodyne poses (or problems), or None when the identity is used for every sweep."""
        if self.options.poses != "auto":
            return None
        pose_path = self.pose_file()
        if not pose_path.is_file():
            raise ReaderError(
                pose_path,
                "no ground-truth poses for this sequence (only sequences 00-10 have them); "
                f"pass --pose-file, or --poses identity or {ESTIMATE_HINT}",
            )
        tr = read_calib_tr(self.path / "calib.txt")
        return [p if isinstance(p, str) else velodyne_poses(p, tr) for p in read_pose_file(pose_path)]

    def _times(self, count: int) -> list[float | str]:
        """Per-sweep timestamps in seconds (or problems); nominal ones only with allow_nominal_time."""
        times_path = self.path / "times.txt"
        if times_path.is_file():
            return read_times(times_path)
        if not self.options.allow_nominal_time:
            raise ReaderError(
                times_path, "no timestamps; pass --nominal-rate HZ to number sweeps at a fixed rate"
            )
        return [i / self.options.nominal_rate_hz for i in range(count)]

    def read_frames(self, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
        """Sweeps in order with their velodyne poses; bad sweeps go to ``on_error``."""
        sweeps = self.sweeps
        count = max((_number(p, k) for k, p in enumerate(sweeps)), default=-1) + 1
        return self._read_frames(sweeps, self._poses(), self._times(count), on_error)

    def _read_frames(
        self,
        sweeps: list[Path],
        poses: list[np.ndarray | str] | None,
        times: list[float | str],
        on_error: FrameErrorHandler,
    ) -> Iterator[Frame]:
        for index, sweep in enumerate(sweeps):
            line = _number(sweep, index)  # 000042.bin has line 42 of times.txt and of the poses, gaps or not
            try:
                t_ns = self._sweep_time(times, line, sweep, index)
                pose = self._sweep_pose(poses, line, sweep, index)
                points = read_velodyne_bin(sweep, index)
            except FrameError as err:
                on_error(err)
                continue
            yield Frame(t_ns=t_ns, points=points, sensor_pose=pose, index=index, source=str(sweep))

    def _sweep_time(self, times: list[float | str], line: int, sweep: Path, index: int) -> int:
        if line >= len(times):
            raise FrameError(sweep, f"no timestamp (times.txt has only {len(times)} lines)", frame=index)
        value = times[line]
        if isinstance(value, str):
            raise FrameError(sweep, value, frame=index)
        return check_time_ns(round(value * 1e9), sweep, index)

    def _sweep_pose(
        self, poses: list[np.ndarray | str] | None, line: int, sweep: Path, index: int
    ) -> np.ndarray:
        return np.eye(4) if poses is None else pose_of_frame(poses, line, sweep, frame=index)


def _number(sweep: Path, index: int) -> int:
    """The sweep's number from its name (``000042.bin``: 42), its position when the name is no number."""
    return int(sweep.stem) if sweep.stem.isdigit() else index
