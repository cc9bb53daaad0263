"""ROS 1 bags (``.bag``) and rosbag2 folders (``metadata.yaml`` + ``.db3`` or ``.mcap`` storage) via rosbags.

rosbags' AnyReader reads all three storages and normalises ROS 1 types to their ROS 2 names, so one
:class:`~gridgen.sources.ros_log.RosLogSource` serves both formats. Message definitions come from the
log; a log without them (rosbag2 before Iron) is decoded with the ROS 1 Noetic or ROS 2 Humble types.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from gridgen.errors import ReaderError
from gridgen.sources import register_source
from gridgen.sources.ros_log import MessageLog, RosLogSource, Skipped, Topic, describe_error


class RosbagsLog(MessageLog):
    """An open rosbags AnyReader behind the :class:`MessageLog` interface."""

    def __init__(self, path: Path, ros2: bool) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.ros2 = ros2
        store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
        try:
            self.reader = AnyReader([path], default_typestore=store)
            self.reader.open()
        except Exception as exc:
            raise ReaderError(path, f"cannot open: {type(exc).__name__}: {exc}") from None

    def topics(self) -> dict[str, Topic]:
        """Topics of the bag with their (normalised) types and message counts."""
        return {
            name: Topic(name, info.msgtype or "?", int(info.msgcount))
            for name, info in self.reader.topics.items()
        }

    def raw_messages(self, topics: Collection[str]) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time, (connection, bytes)) of the given topics, in log-time order.

        In a ROS 1 bag a corrupt chunk becomes one :class:`Skipped` item and reading resumes after
        that chunk's time span; rosbag2 storage errors propagate.
        """
        connections = [c for c in self.reader.connections if c.topic in topics]
        if not connections:
            return
        skipped: set[int] = set()
        start: int | None = None
        while True:
            done = 0
            try:
                for connection, t_ns, raw in self.reader.messages(connections=connections, start=start):
                    done += 1
                    yield connection.topic, t_ns, (connection, raw)
                return
            except Exception as exc:
                found = None if self.ros2 else self._failed_chunk(connections, start, done)
                if found is None or found[0].pos in skipped:
                    raise
                bad, lost = found
                skipped.add(bad.pos)
                start = bad.end_time + 1
                problem = (
                    f"chunk at byte {bad.pos} ({bad.start_time}..{bad.end_time} ns): {describe_error(exc)}"
                )
                yield "", bad.start_time, Skipped(problem, lost=lost)

    def _failed_chunk(self, connections: list[Any], start: int | None, done: int) -> tuple[Any, int] | None:
        """The chunk rosbags was reading after ``done`` messages from ``start``, and how many it loses."""
        bag = self.reader.readers[0]
        entries = heapq.merge(*(bag.indexes[c.id] for c in connections))
        if start is not None:
            entries = (e for e in entries if e.time >= start)
        rest = list(itertools.islice(entries, done, None))
        if not rest:
            return None
        chunk = next((c for c in bag.chunk_infos if c.pos == rest[0].chunk_pos), None)
        if chunk is None:
            return None
        return chunk, sum(1 for e in rest if e.chunk_pos == chunk.pos)

    def decode(self, topic: str, raw: Any) -> Any:
        """The message deserialised with the bag's own type definitions."""
        connection, data = raw
        return self.reader.deserialize(data, connection.msgtype)

    def close(self) -> None:
        """Close the bag files."""
        self.reader.close()


@register_source
class Rosbag1Source(RosLogSource):
    """One ROS 1 ``.bag`` file."""

    format = "rosbag1"

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A file ending in ``.bag`` that starts with the ROS bag 2.0 magic."""
        path = Path(path)
        if not (path.is_file() and path.suffix == ".bag"):
            return False
        with path.open("rb") as f:
            return f.read(13) == b"#ROSBAG V2.0\n"

    @classmethod
    def find(cls, root: Path) -> list[Path]:
        """Every ROS 1 bag at or below ``root``."""
        root = Path(root)
        if root.is_file():
            return [root] if cls.detect(root) else []
        return sorted(p for p in root.rglob("*.bag") if cls.detect(p))

    def open_log(self) -> MessageLog:
        """The bag opened with rosbags."""
        return RosbagsLog(self.path, ros2=False)


@register_source
class Rosbag2Source(RosLogSource):
    """One rosbag2 folder (``metadata.yaml`` and its ``.db3`` or ``.mcap`` files)."""

    format = "rosbag2"

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A folder holding a ``metadata.yaml`` that describes a rosbag2 recording."""
        meta = Path(path) / "metadata.yaml"
        if not meta.is_file():
            return False
        with meta.open("rb") as f:
            return b"rosbag2_bagfile_information" in f.read(4096)

    @classmethod
    def find(cls, root: Path) -> list[Path]:
        """Every rosbag2 folder at or below ``root`` (a path inside a folder finds that folder)."""
        root = Path(root)
        if root.is_file():
            return [root.parent] if cls.detect(root.parent) else []
        return sorted(p.parent for p in root.rglob("metadata.yaml") if cls.detect(p.parent))

    def open_log(self) -> MessageLog:
        """The folder opened with rosbags."""
        return RosbagsLog(self.path, ros2=True)


__all__ = ["Rosbag1Source", "Rosbag2Source", "RosbagsLog"]
