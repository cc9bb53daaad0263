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
    """Record a reader class under its ``format`` name; this decorator is all a new reader needs.

    A reader is a ``LogSource`` subclass with ``format`` (its name in ``gridgen formats`` and ``--format``),
    ``detect``, ``pattern`` (or its own ``find``), ``uses_options``, ``__len__`` and ``read_frames`` (a
    folder of sweep files: ``SweepFolderSource``, with ``suffixes`` and ``read_sweep``). It is found in
    either place without any list to edit: a module of this package (every module here is imported), or,
    from another installed package, an entry point of the group ``gridgen.sources`` naming its module or
    class (``[project.entry-points."gridgen.sources"] npy = "mypkg.npy_reader"``).
    """
    if not cls.format or (cls.format in _SOURCES and _SOURCES[cls.format] is not cls):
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
        if not path.exists() and not any(cls.detect(path) for cls in candidates):  # a nuScenes scene path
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
            reason = getattr(candidates[0], "unclaimed_reason", None) if fmt else None  # --format forced
            raise ReaderError(
                path,
                (reason(path) if reason else None)
                or f"no log of a known format found (formats: {', '.join(sorted(_SOURCES))})",
            )
    return logs


def _describe(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"cannot open: {type(exc).__name__}: {text}" if text else f"cannot open: {type(exc).__name__}"


ENTRY_POINT_GROUP = "gridgen.sources"
"""Entry-point group through which other installed packages add readers (a module or a LogSource class)."""


def _load_builtin() -> None:
    """Import every module of this package and every ``gridgen.sources`` entry point once, so that their
    readers register themselves; one that fails to import is an error (raised here), never a format
    silently missing from ``formats()``."""
    global _BUILTIN_LOADED
    if _BUILTIN_LOADED:
        return
    import importlib
    import pkgutil

    from gridgen.plugins import load_entry_points

    for module in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{module.name}")
    for loaded in load_entry_points(ENTRY_POINT_GROUP, "reader"):
        if isinstance(loaded, type) and issubclass(loaded, LogSource):
            register_source(loaded)
    _BUILTIN_LOADED = True


__all__ = [
    "ENTRY_POINT_GROUP",
    "LogSource",
    "SourceOptions",
    "find_logs",
    "formats",
    "raise_error",
    "register_source",
    "source_class",
]
