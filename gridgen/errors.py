"""Precise exceptions: every message names the file, and the frame where there is one."""

from __future__ import annotations


class GridgenError(Exception):
    """Base class of every error gridgen raises on purpose."""


class ReaderError(GridgenError):
    """A log cannot be read; ``path`` and ``frame`` say where."""

    def __init__(self, path: object, problem: str, frame: int | None = None) -> None:
        self.path = str(path)
        self.frame = frame
        self.problem = problem
        where = self.path if frame is None else f"{self.path} frame {frame}"
        super().__init__(f"{where}: {problem}")


class FrameError(ReaderError):
    """One sweep of a log is bad; the rest of the log may still be usable."""


class ShardError(GridgenError):
    """A shard is missing, incomplete or violates the format."""
