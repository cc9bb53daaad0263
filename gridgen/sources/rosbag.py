"""ROS 1 bags (``.bag``) and rosbag2 folders (``metadata.yaml`` + ``.db3`` or ``.mcap`` storage) via rosbags.

rosbags' AnyReader reads all three storages and normalises ROS 1 types to their ROS 2 names, so one
:class:`~gridgen.sources.ros_log.RosLogSource` serves both formats. Message definitions come from the
log; a log without them (rosbag2 before Iron) is decoded with the ROS 1 Noetic or ROS 2 Humble types.

Logs cut short yield what is intact: a ROS 1 bag without its index is read record by record (the
complete messages of a cut last chunk included, decompressed as far as whole blocks go), a cut MCAP
storage up to the damage, and a cut ``.db3`` page by page (:mod:`gridgen.sources.sqlite_pages`).
"""

from __future__ import annotations

import heapq
import io
import itertools
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from gridgen.errors import ReaderError
from gridgen.sources import register_source
from gridgen.sources.mcap_file import register_definition
from gridgen.sources.ros_log import (
    MessageLog,
    RosLogSource,
    Skipped,
    Topic,
    check_log_file,
    describe_error,
)
from gridgen.sources.sqlite_pages import PageError, SqlitePages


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
    pattern = "*.bag"

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A file ending in ``.bag`` that starts with the ROS bag 2.0 magic."""
        path = Path(path)
        if not (path.is_file() and path.suffix == ".bag"):
            return False
        with path.open("rb") as f:
            return f.read(13) == b"#ROSBAG V2.0\n"

    @classmethod
    def claims(cls, path: Path) -> bool:
        """Every ``.bag`` at or below a root: one that is no ROS 1 bag fails when opened, never silently."""
        path = Path(path)
        return not path.is_dir() and (path.suffix == ".bag" or cls.detect(path))

    def open_log(self) -> MessageLog:
        """The bag opened with rosbags (a file without the ROS bag magic is refused, naming it)."""
        check_log_file(self.path, b"#ROSBAG V2.0\n", "a ROS 1 bag (no '#ROSBAG V2.0' magic)")
        try:
            return RosbagsLog(self.path, ros2=False)
        except ReaderError:  # no usable index (a bag cut short): read what is there, in file order
            scan = Ros1ScanLog(self.path, "the bag's index is unreadable (cut short?), read in file order")
            if not scan.connections:
                raise
            return scan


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
        """The folder opened with rosbags; a cut-short MCAP or SQLite storage is read up to the damage.

        A ``.db3`` shorter than its database is never handed to SQLite (which reads the missing pages
        as zeros): its intact messages are read page by page (:class:`Rosbag2SqliteScan`).
        """
        databases = sorted(self.path.glob("*.db3"))
        if len(databases) == 1 and db3_truncated(databases[0]):
            return Rosbag2SqliteScan(self.path, databases[0])
        try:
            return RosbagsLog(self.path, ros2=True)
        except ReaderError:
            storage = sorted(self.path.glob("*.mcap"))
            if len(storage) != 1:
                raise
            from gridgen.sources.mcap_file import McapLog

            log = McapLog(storage[0])
            if log.damage is None or not log.channels:
                log.close()
                raise
            return log


__all__ = ["Rosbag1Source", "Rosbag2SqliteScan", "Rosbag2Source", "RosbagsLog", "db3_truncated"]


class Ros1ScanLog(MessageLog):
    """A ROS 1 bag read record by record from the start, for a bag whose index is unreadable (cut short).

    The sweeps before the damage come out; the damage itself is one final :class:`Skipped` item. A
    corrupt chunk in the middle is skipped and reading goes on with the next record.
    """

    def __init__(self, path: Path, damage: str) -> None:
        self.path = path
        self.damage = damage
        self.connections: dict[int, tuple[str, str, str]] = {}  # conn id -> topic, msgtype, definition
        self.counts: dict[int, int] = {}
        self._typestore: Any = None
        self._registered: set[str] = set()
        for item in self._records():
            if isinstance(item, tuple) and item[0] == "msg":
                self.counts[item[1]] = self.counts.get(item[1], 0) + 1

    def _records(self) -> Iterator[Any]:
        """("msg", conn, time ns, bytes) items and :class:`Skipped` damage, in file order."""
        from rosbags.rosbag1.reader import Header, RecordType, decompressors, read_bytes, read_uint32

        size = self.path.stat().st_size
        indexed = False
        with self.path.open("rb") as f:
            f.seek(13)  # past the magic
            while f.tell() < size:
                pos = f.tell()
                try:
                    header = Header.read(f)
                    op = header.get_uint8("op")
                    length = read_uint32(f)
                    data = f.read(length) if op == RecordType.CHUNK else read_bytes(f, length)
                except Exception as exc:
                    yield Skipped(f"record at byte {pos}: {describe_error(exc)}", final=True)
                    return
                if op == RecordType.CHUNK and len(data) < length:  # the last chunk, cut short
                    yield from self._cut_chunk(header, data, length, pos)
                    return
                if op == RecordType.CHUNK:
                    try:
                        raw = decompressors[header.get_string("compression")](data)
                    except Exception as exc:
                        yield Skipped(f"chunk at byte {pos}: {describe_error(exc)}")
                        continue
                    yield from self._inner(io.BytesIO(raw), pos)
                elif op in (RecordType.CONNECTION, RecordType.MSGDATA):
                    yield from self._inner(io.BytesIO(_record_bytes(header, data)), pos)
                else:
                    indexed = indexed or op == RecordType.CHUNK_INFO
        if not indexed:
            yield Skipped(f"the bag ends at byte {size}, before its index (cut short?)", final=True)

    def _cut_chunk(self, header: Any, data: bytes, length: int, pos: int) -> Iterator[Any]:
        """The complete records of a chunk cut short after ``len(data)`` of its ``length`` bytes, then
        one final Skipped; a compressed chunk gives what its decompressor can make of the prefix."""
        compression = header.get_string("compression")
        try:
            raw = decompress_prefix(compression, data)
        except Exception as exc:
            raw, problem = b"", f" ({describe_error(exc)})"
        else:
            problem = ""
        read = 0
        for item in self._inner(io.BytesIO(raw), pos, cut=True):
            read += isinstance(item, tuple)
            yield item
        what = "" if compression == "none" else f"{compression}, {len(raw)} bytes decompressed, "
        yield Skipped(
            f"last chunk at byte {pos} cut short after {len(data)} of {length} bytes "
            f"({what}{read} complete messages read from it){problem}",
            final=True,
        )

    def _inner(self, chunk: io.BytesIO, pos: int, cut: bool = False) -> Iterator[Any]:
        """The connection and message records inside one chunk (damage: one Skipped, then the next chunk).

        ``cut``: the chunk's data ends early, so its last record may be incomplete: it ends the chunk
        without a Skipped of its own.
        """
        from rosbags.rosbag1.reader import Header, RecordType, normalize, read_bytes, read_uint32
        from rosbags.typesys.msg import normalize_msgtype as ros2_name

        end = len(chunk.getbuffer())
        while chunk.tell() < end:
            try:
                header = Header.read(chunk)
                op = header.get_uint8("op")
                data = read_bytes(chunk, read_uint32(chunk))
                if op == RecordType.CONNECTION:
                    fields = Header.read(io.BytesIO(len(data).to_bytes(4, "little") + data))
                    self.connections[header.get_uint32("conn")] = (
                        normalize(header.get_string("topic")),
                        ros2_name(fields.get_string("type")),
                        fields.get_string("message_definition"),
                    )
                elif op == RecordType.MSGDATA:
                    yield "msg", header.get_uint32("conn"), header.get_time("time"), data
            except Exception as exc:
                if not cut:
                    yield Skipped(f"chunk at byte {pos}: {describe_error(exc)}")
                return

    def topics(self) -> dict[str, Topic]:
        """Topics with their (ROS 2 spelling) types and the message counts found by the scan."""
        out: dict[str, Topic] = {}
        for conn, (topic, msgtype, _) in self.connections.items():
            old = out.get(topic)
            out[topic] = Topic(topic, msgtype, self.counts.get(conn, 0) + (old.count if old else 0))
        return out

    def raw_messages(self, topics: Collection[str]) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time, (msgtype, definition, bytes)) in file order; damage as Skipped items."""
        wanted = set(topics)
        for item in self._records():
            if isinstance(item, Skipped):
                yield "", 0, item
                continue
            _, conn, t_ns, data = item
            topic, msgtype, definition = self.connections.get(conn, ("", "", ""))
            if topic in wanted:
                yield topic, t_ns, (msgtype, definition, data)

    def decode(self, topic: str, raw: Any) -> Any:
        """The message deserialised with the bag's own definition of its type."""
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        msgtype, definition, data = raw
        if self._typestore is None:
            self._typestore = get_typestore(Stores.EMPTY)
        if msgtype not in self._registered:
            types = get_types_from_msg(definition, msgtype)
            self._typestore.register({k: v for k, v in types.items() if k not in self._typestore.fielddefs})
            self._registered.add(msgtype)
        return self._typestore.deserialize_ros1(data, msgtype)


def decompress_prefix(compression: str, data: bytes) -> bytes:
    """As much of a ROS 1 chunk's data as the first ``len(data)`` compressed bytes give.

    An incremental decompressor returns the output of every complete block it was fed (bz2 blocks of
    up to 900 kB, LZ4 frame blocks of up to 64 kB); the rest of a cut block is lost.
    """
    if compression == "none":
        return data
    if compression == "bz2":
        import bz2

        return bz2.BZ2Decompressor().decompress(data)
    if compression == "lz4":
        from lz4.frame import LZ4FrameDecompressor

        return LZ4FrameDecompressor().decompress(data)
    raise ValueError(f"unknown chunk compression {compression!r}")


def _record_bytes(header: Any, data: bytes) -> bytes:
    """A top-level record re-serialised (header, data), to be parsed like a record inside a chunk."""
    fields = b"".join(
        len(name.encode() + b"=" + value).to_bytes(4, "little") + name.encode() + b"=" + value
        for name, value in header.items()
    )
    return len(fields).to_bytes(4, "little") + fields + len(data).to_bytes(4, "little") + data


def db3_truncated(path: Path) -> bool:
    """Whether a rosbag2 ``.db3`` is shorter than the database its header describes (cut short)."""
    try:
        pages = SqlitePages(path)
    except ReaderError:
        return False  # not SQLite at all: SQLite (via rosbags) says so
    try:
        return pages.truncated
    finally:
        pages.close()


class Rosbag2SqliteScan(MessageLog):
    """A rosbag2 folder whose ``.db3`` is cut short: its intact messages, then one final :class:`Skipped`.

    Topics and definitions come from the database's own tables (which a recorder writes first); the
    messages are those whose pages all lie in the file (:mod:`gridgen.sources.sqlite_pages`).
    """

    def __init__(self, folder: Path, db: Path) -> None:
        self.path = folder
        self.db = db
        pages = SqlitePages(db)
        try:
            self._read(pages)
        except (PageError, IndexError, ValueError, KeyError) as exc:
            raise ReaderError(
                folder, f"{db.name} is cut short and unreadable: {describe_error(exc)}"
            ) from None
        finally:
            pages.close()
        self._typestore: Any = None
        self._registered: set[str] = set()

    def _read(self, pages: SqlitePages) -> None:
        """Topics, definitions and intact messages of the database; the damage described."""
        tables = pages.schema()
        known: set[int] = set()

        def table(name: str) -> list[dict[str, Any]]:
            root, names = tables[name]
            walk = pages.walk(root)
            known.update(walk.pages)
            if walk.lost:
                raise PageError(f"the {name} table is not wholly in the file")
            return [dict(zip(names, values, strict=False)) | {names[0]: rowid} for rowid, values in walk.rows]

        if "topics" not in tables or "messages" not in tables:
            raise KeyError("no topics or messages table (not a rosbag2 database?)")
        self.connections = {int(t["id"]): (str(t["name"]), str(t["type"])) for t in table("topics")}
        definitions = table("message_definitions") if "message_definitions" in tables else []
        self.definitions = {
            str(d["topic_type"]): (str(d["encoding"]), str(d["encoded_message_definition"]))
            for d in definitions
        }
        for name in tables.keys() - {"topics", "messages", "message_definitions"}:
            known.update(pages.walk(tables[name][0]).pages)
        root, names = tables["messages"]
        if names[:4] != ["id", "topic_id", "timestamp", "data"]:
            raise ValueError(f"unknown messages table layout {names}")
        walk = pages.walk(root)
        rows = dict(walk.rows)
        if walk.lost:
            for rowid, values in pages.orphan_rows(walk.lost, known | walk.pages):
                rows.setdefault(rowid, values)
        self.messages = sorted(
            (int(v[2]), rowid, int(v[1]), v[3])
            for rowid, v in rows.items()
            if len(v) >= 4 and isinstance(v[1], int) and isinstance(v[2], int) and isinstance(v[3], bytes)
        )
        self.counts: dict[int, int] = {}
        for _, _, cid, _ in self.messages:
            self.counts[cid] = self.counts.get(cid, 0) + 1
        self.expected = _metadata_counts(self.path)
        total = sum(self.expected.values()) if self.expected else None
        of = f" of {total}" if total is not None else ""
        self.cut = (
            f"{self.db.name} is cut short ({pages.size} of {pages.declared_pages * pages.page_size} bytes)"
        )
        self.damage = f"{len(self.messages)}{of} messages recovered from the intact pages"

    def topics(self) -> dict[str, Topic]:
        """Topics with their types and the number of messages recovered on each."""
        out: dict[str, Topic] = {}
        for cid, (name, msgtype) in self.connections.items():
            old = out.get(name)
            out[name] = Topic(name, msgtype, self.counts.get(cid, 0) + (old.count if old else 0))
        return out

    def raw_messages(self, topics: Collection[str]) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time, (msgtype, bytes)) in log-time order, then the cut as a final Skipped."""
        wanted = {cid for cid, (name, _) in self.connections.items() if name in topics}
        last = 0
        for t_ns, _, cid, data in self.messages:
            if cid in wanted:
                last = t_ns
                yield self.connections[cid][0], t_ns, (self.connections[cid][1], data)
        lost = None
        if self.expected:
            names = {self.connections[cid][0] for cid in wanted}
            got = sum(self.counts.get(cid, 0) for cid in wanted)
            lost = max(0, sum(self.expected.get(name, 0) for name in names) - got)
        yield "", last, Skipped(self.cut, final=True, lost=lost)

    def decode(self, topic: str, raw: Any) -> Any:
        """The CDR message deserialised with the database's definition of its type (else ROS 2 Humble's)."""
        from rosbags.typesys import Stores, get_typestore

        msgtype, data = raw
        if self._typestore is None:
            self._typestore = get_typestore(Stores.EMPTY)
        if msgtype not in self._registered:
            encoding, text = self.definitions.get(msgtype, ("", ""))
            register_definition(self._typestore, msgtype, encoding, text)
            self._registered.add(msgtype)
        return self._typestore.deserialize_cdr(data, msgtype)


def _metadata_counts(folder: Path) -> dict[str, int]:
    """Messages per topic that ``metadata.yaml`` says the recording holds (empty when it cannot say)."""
    from ruamel.yaml import YAML

    try:
        info = YAML(typ="safe").load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return {
            str(t["topic_metadata"]["name"]): int(t["message_count"])
            for t in info["topics_with_message_count"]
        }
    except Exception:
        return {}
