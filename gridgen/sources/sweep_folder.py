"""The base of every reader of a folder of sweep files: one file per sweep, times and poses beside them.

A subclass sets ``format``, ``suffixes`` and ``read_sweep(path, index)`` (one file to (N, 3|4) float32
points, raising ``FrameError`` or ``ValueError`` for a bad one) and registers itself; the base finds the
folders, orders the files, and reads the times and poses with the same rules and errors for every format:

Timestamps come from a ``times.txt`` in the folder (seconds, one line per sweep), else from numeric
file names (``<seconds>.<fraction>`` or integer nanoseconds / microseconds / milliseconds), else — with
``allow_nominal_time`` — from ``nominal_rate_hz``. Poses come from ``options.pose_file`` or a
``poses.txt`` in the folder (12 numbers per line: the sensor's 3×4 pose in the world).
"""

from __future__ import annotations

import re
from abc import abstractmethod
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar

import numpy as np

from gridgen.errors import FrameError, ReaderError
from gridgen.frame import Frame
from gridgen.sources.base import ESTIMATE_HINT, FrameErrorHandler, LogSource, identity_with_file, raise_error
from gridgen.sources.kitti_text import pose_of_frame, read_pose_file, read_times


def stem_time_ns(stem: str) -> int | None:
    """A timestamp in nanoseconds read from a file name, or None when the name is no timestamp.

    ``<seconds>.<fraction>`` → seconds; integers of 18-19 digits → ns, 15-17 → µs, 12-14 → ms.
    """
    if re.fullmatch(r"\d+\.\d+", stem):
        whole, frac = stem.split(".")
        return int(whole) * 1_000_000_000 + int((frac + "000000000")[:9])
    if re.fullmatch(r"\d+", stem):
        digits = len(stem)
        if 18 <= digits <= 19:
            return int(stem)
        if 15 <= digits <= 17:
            return int(stem) * 1000
        if 12 <= digits <= 14:
            return int(stem) * 1_000_000
    return None


class SweepFolderSource(LogSource):
    """One folder of sweep files of ``suffixes``, read one by one with ``read_sweep``."""

    suffixes: ClassVar[tuple[str, ...]] = ()
    """File suffixes of the sweeps (lower case, with the dot), e.g. ``(".pcd", ".ply")``."""
    uses_options = ("nominal_rate_hz", "allow_nominal_time", "pose_file")
    pattern = "*"  # every folder below the root, each claimed when it holds sweeps

    @abstractmethod
    def read_sweep(self, path: Path, index: int) -> np.ndarray:
        """Sweep ``index`` (file ``path``) as (N, 3|4) float32 points; FrameError or ValueError if bad."""

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A folder holding at least one file of ``suffixes``."""
        path = Path(path)
        return path.is_dir() and any(p.suffix.lower() in cls.suffixes and p.is_file() for p in path.iterdir())

    @property
    def sweeps(self) -> list[Path]:
        """The sweep files in time order when every name is a timestamp (``9.5.pcd`` before ``10.0.pcd``),
        else sorted by name."""
        files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in self.suffixes and not p.is_dir())
        times = [stem_time_ns(p.stem) for p in files]
        if files and all(t is not None for t in times):
            files = [p for _, p in sorted(zip(times, files, strict=True))]
        return files

    def __len__(self) -> int:
        return len(self.sweeps)

    def identity(self) -> dict[str, object]:
        """The folder's files plus ``options.pose_file`` when that lies outside it."""
        identity = super().identity()
        pose_file = self.options.pose_file
        if pose_file is None or Path(pose_file).resolve().parent == self.path.resolve():
            return identity
        return identity_with_file(identity, Path(pose_file))

    def _times(self, sweeps: list[Path]) -> list[int | str]:
        times_path = self.path / "times.txt"
        if times_path.is_file():
            times = [v if isinstance(v, str) else round(v * 1e9) for v in read_times(times_path)]
            if len(times) > len(sweeps):  # which sweep each line belongs to is lost
                raise ReaderError(
                    times_path,
                    f"{len(times)} timestamps for {len(sweeps)} sweeps: a sweep file is missing, so the "
                    "times cannot be matched to the sweeps",
                )
            return times
        from_names = [stem_time_ns(p.stem) for p in sweeps]
        if sweeps and all(t is not None for t in from_names):
            return from_names
        if not self.options.allow_nominal_time:
            raise ReaderError(
                self.path,
                "no timestamps (no times.txt, file names are not timestamps); "
                "pass --nominal-rate HZ to number sweeps at a fixed rate",
            )
        return [round(i * 1e9 / self.options.nominal_rate_hz) for i in range(len(sweeps))]

    def _poses(self) -> list[np.ndarray | str] | None:
        if self.options.poses != "auto":
            return None
        pose_path = (
            Path(self.options.pose_file) if self.options.pose_file is not None else self.path / "poses.txt"
        )
        if not pose_path.is_file():
            raise ReaderError(
                pose_path,
                f"no pose file; pass --pose-file (KITTI format), or --poses identity or {ESTIMATE_HINT}",
            )
        return read_pose_file(pose_path)

    def read_frames(self, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
        """Sweeps in time (or name) order; bad sweeps go to ``on_error``."""
        sweeps = self.sweeps
        return self._read_frames(sweeps, self._times(sweeps), self._poses(), on_error)

    def _read_frames(self, sweeps, times, poses, on_error) -> Iterator[Frame]:
        for index, sweep in enumerate(sweeps):
            try:
                t_ns = self._time(sweep, index, times)
                pose = self._pose(sweep, index, poses)
                points = self.read_sweep(sweep, index)
            except FrameError as err:
                on_error(err)
                continue
            except ValueError as err:
                on_error(FrameError(sweep, str(err), frame=index))
                continue
            yield Frame(t_ns=t_ns, points=points, sensor_pose=pose, index=index, source=str(sweep))

    @staticmethod
    def _time(sweep: Path, index: int, times: list[int | str]) -> int:
        if index >= len(times):
            raise FrameError(sweep, f"no timestamp (times.txt has only {len(times)} lines)", frame=index)
        if isinstance(times[index], str):
            raise FrameError(sweep, times[index], frame=index)
        return times[index]  # its range and order: LogSource.checked, as for every reader

    @staticmethod
    def _pose(sweep: Path, index: int, poses: list[np.ndarray | str] | None) -> np.ndarray:
        return np.eye(4) if poses is None else pose_of_frame(poses, index, sweep)
