"""Log readers: one module per format, all producing :class:`gridgen.frame.Frame`.

``find_logs(paths)`` guesses each path's format (like rosbags' AnyReader) and lists the logs below it.
"""

from __future__ import annotations

from pathlib import Path

from gridgen.errors import ReaderError, UsageError
from gridgen.sources.base import LogSource, SourceOptions, raise_error

_SOURCES: dict[str, type[LogSource]] = {}
_BUILTIN_LOADED = False  # a reader imported directly registers itself first; the rest still load


def register_source(cls: type[LogSource]) -> type[LogSource]:
    """Record a reader class under its ``format`` name."""
    if not cls.format or cls.format in _SOURCES:
        raise ValueError(f"bad or duplicate source format {cls.format!r}")
    _SOURCES[cls.format] = cls
    return cls


def formats() -> list[str]:
    """Names of every readable format."""
    _load_builtin()
    return sorted(_SOURCES)


def source_class(fmt: str) -> type[LogSource]:
    """The reader class of format ``fmt``."""
    _load_builtin()
    try:
        return _SOURCES[fmt]
    except KeyError:
        raise UsageError(f"unknown format {fmt!r}; known: {', '.join(sorted(_SOURCES))}") from None


def find_logs(
    paths: list[Path] | list[str],
    options: SourceOptions | None = None,
    fmt: str | None = None,
    errors: list[ReaderError] | None = None,
) -> list[LogSource]:
    """Every log at or below each path, each opened with the reader of its (guessed) format.

    A log that is found but cannot be opened raises :class:`ReaderError`, or, when ``errors`` is a list,
    is appended to it so that the other logs can still be used.
    """
    _load_builtin()
    candidates = [source_class(fmt)] if fmt else [_SOURCES[name] for name in sorted(_SOURCES)]
    logs: list[LogSource] = []
    seen: set[Path] = set()
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise ReaderError(path, "no such file or directory")
        found = False
        for cls in candidates:
            for log_path in cls.find(path):
                found = True  # a log already found through an overlapping input still counts
                key = log_path.resolve()
                if key in seen:
                    continue
                seen.add(key)
                try:
                    logs.append(cls(log_path, options))
                except Exception as exc:  # noqa: BLE001 - a log that cannot be opened fails alone
                    error = exc if isinstance(exc, ReaderError) else ReaderError(log_path, _describe(exc))
                    if errors is None:
                        raise error from None
                    errors.append(error)
        if not found:
            raise ReaderError(
                path, f"no log of a known format found (formats: {', '.join(sorted(_SOURCES))})"
            )
    return logs


def _describe(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"cannot open: {type(exc).__name__}: {text}" if text else f"cannot open: {type(exc).__name__}"


def _load_builtin() -> None:
    """Import the built-in reader modules once, so that they register themselves; a module that fails to
    import is an error (raised here), never a format silently missing from ``formats()``."""
    global _BUILTIN_LOADED
    if _BUILTIN_LOADED:
        return
    import importlib

    for module in _BUILTIN:
        importlib.import_module(f"gridgen.sources.{module}")
    _BUILTIN_LOADED = True


# Each module registers one or more readers with @register_source.
_BUILTIN = ("kitti_raw", "kitti_odometry", "waymo_v2", "waymo_v1", "rosbag", "mcap_file", "pointcloud_folder")

__all__ = [
    "LogSource",
    "SourceOptions",
    "find_logs",
    "formats",
    "raise_error",
    "register_source",
    "source_class",
]
