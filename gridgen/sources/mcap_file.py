"""Plain MCAP files (``.mcap`` outside a rosbag2 folder) via the ``mcap`` library, CDR-decoded by rosbags.

The summary section gives topics, counts and an index to read messages in log-time order. A file
without a usable summary (a recording cut short) is read linearly in file order up to the damage,
so the sweeps before it still come out and the damage is reported as a frame error.
"""

from __future__ import annotations

import heapq
import io
from collections import Counter
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from gridgen.errors import ReaderError
from gridgen.sources import register_source
from gridgen.sources.ros_log import MessageLog, RosLogSource, Skipped, Topic, check_log_file, describe_error

MCAP_MAGIC = b"\x89MCAP0\r\n"


def normalize_msgtype(name: str) -> str:
    """ROS 2 spelling of a message type: ``pkg/Name`` becomes ``pkg/msg/Name``."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _in_rosbag2_folder(path: Path) -> bool:
    """Whether ``path`` is a storage file of a rosbag2 recording (read by the rosbag2 reader instead)."""
    meta = path.parent / "metadata.yaml"
    if not meta.is_file():
        return False
    with meta.open("rb") as f:
        return b"rosbag2_bagfile_information" in f.read(4096)


def register_definition(store: Any, name: str, encoding: str, text: str) -> None:
    """Register ``name``'s types in a rosbags typestore from its ``ros2msg`` definition.

    Without one (or with an IDL definition) the standard ROS 2 Humble types are used, if ``name`` is
    standard (ValueError if not). Types another definition already registered differently are kept.
    """
    from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

    if encoding == "ros2msg" and text.strip():
        types = get_types_from_msg(text, name)
    else:
        humble = get_typestore(Stores.ROS2_HUMBLE)
        if name not in humble.fielddefs:
            raise ValueError(f"no usable definition of {name} (definition encoding {encoding!r})")
        types = dict(humble.fielddefs)
    try:
        store.register(types)
    except TypesysError:
        store.register({typ: d for typ, d in types.items() if typ not in store.fielddefs})


class McapLog(MessageLog):
    """An open MCAP file behind the :class:`MessageLog` interface."""

    def __init__(self, path: Path) -> None:
        from mcap.reader import SeekingReader

        self.path = path
        try:
            self.stream = path.open("rb")
        except OSError as exc:
            raise ReaderError(path, f"cannot open: {exc}") from None
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Any] = {}
        self.counts: Counter[int] = Counter()
        self.chunk_indexes: list[Any] = []
        self.damage: str | None = None  # why the summary is unusable, if it is
        self._typestore: Any = None
        self._registered: dict[int, str] = {}
        try:
            if self.stream.read(8) != MCAP_MAGIC:
                raise ReaderError(path, "not an MCAP file (bad magic)")
            self.stream.seek(-8, io.SEEK_END)
            if self.stream.read(8) != MCAP_MAGIC:
                self.damage = "the file does not end with the MCAP magic (truncated?)"
            else:
                self.stream.seek(0)
                self.reader = SeekingReader(self.stream, validate_crcs=True)
                summary = self.reader.get_summary()
                if summary is None or not summary.chunk_indexes or summary.statistics is None:
                    self.damage = "the file has no summary with chunk index and statistics"
                else:
                    self.chunk_indexes = list(summary.chunk_indexes)
                    self.schemas = dict(summary.schemas)
                    self.channels = dict(summary.channels)
                    self.counts = Counter(summary.statistics.channel_message_counts)
        except ReaderError:
            self.stream.close()
            raise
        except Exception as exc:
            self.damage = f"unreadable summary ({type(exc).__name__}: {exc})"
        if self.damage is not None:
            self._scan()

    def _scan(self) -> None:
        """Channels, schemas and counts from a linear read of the records up to any damage."""
        from mcap.records import Channel, Message, Schema

        for record in self._linear_records():
            if isinstance(record, Schema):
                self.schemas[record.id] = record
            elif isinstance(record, Channel):
                self.channels[record.id] = record
            elif isinstance(record, Message):
                self.counts[record.channel_id] += 1

    def _linear_records(self) -> Iterator[Any]:
        """Records in file order, chunks broken up; a bad chunk is a :class:`Skipped`, bad framing ends it."""
        from mcap.records import Chunk
        from mcap.stream_reader import StreamReader, breakup_chunk

        self.stream.seek(0)
        records = StreamReader(self.stream, emit_chunks=True).records
        while True:
            start = self.stream.tell()
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception as exc:
                yield from self._partial_chunk(start)
                yield Skipped(describe_error(exc), final=True)
                return
            if not isinstance(record, Chunk):
                yield record
                continue
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except Exception as exc:
                yield Skipped(f"chunk at {record.message_start_time} ns: {describe_error(exc)}")
                continue
            yield from inner

    def _partial_chunk(self, start: int) -> Iterator[Any]:
        """The complete records of an uncompressed chunk cut short at ``start`` (a recording cut in half:
        rosbag2 writes large uncompressed chunks, so the readable sweeps are inside the cut one)."""
        from mcap.stream_reader import StreamReader

        self.stream.seek(start)
        head = self.stream.read(9 + 32)
        if len(head) < 41 or head[0] != 0x06:  # not a chunk record
            return
        name_len = int.from_bytes(head[37:41], "little")
        if name_len != 0:
            return  # compressed: nothing usable before its end
        self.stream.seek(start + 41 + 8)  # past the (empty) compression name and records length
        body = io.BytesIO(self.stream.read())
        inner = StreamReader(body, skip_magic=True).records
        while True:
            try:
                yield next(inner)
            except Exception:  # the cut: the rest of the chunk is gone
                return

    def topics(self) -> dict[str, Topic]:
        """Topics with their schema names (ROS 2 spelling) and message counts."""
        out: dict[str, Topic] = {}
        for cid, channel in self.channels.items():
            schema = self.schemas.get(channel.schema_id)
            msgtype = normalize_msgtype(schema.name) if schema is not None else "?"
            old = out.get(channel.topic)
            count = self.counts.get(cid, 0) + (old.count if old else 0)
            out[channel.topic] = Topic(channel.topic, msgtype, count)
        return out

    def raw_messages(self, topics: Collection[str]) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time, (schema, channel, message)); log-time order, or file order when damaged.

        Chunks are read one at a time: a corrupt chunk becomes one :class:`Skipped` item and reading
        goes on with the next chunk.
        """
        wanted = {cid for cid, channel in self.channels.items() if channel.topic in set(topics)}
        if self.damage is not None:
            yield from self._linear_messages(wanted)
            return
        yield from self._indexed_messages(wanted)

    def _item(self, message: Any) -> tuple[str, int, Any]:
        channel = self.channels[message.channel_id]
        return channel.topic, message.log_time, (self.schemas.get(channel.schema_id), channel, message)

    def _linear_messages(self, wanted: set[int]) -> Iterator[tuple[str, int, Any]]:
        from mcap.records import Message

        for record in self._linear_records():
            if isinstance(record, Skipped):
                yield "", 0, record
            elif isinstance(record, Message) and record.channel_id in wanted:
                yield self._item(record)

    def _indexed_messages(self, wanted: set[int]) -> Iterator[tuple[str, int, Any]]:
        """Messages of the chunks that hold ``wanted`` channels, merged into log-time order."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk, Message
        from mcap.stream_reader import breakup_chunk

        chunks = sorted(
            (
                c
                for c in self.chunk_indexes
                if not c.message_index_offsets or wanted & c.message_index_offsets.keys()
            ),
            key=lambda c: (c.message_start_time, c.chunk_start_offset),
        )
        pending: list[tuple[int, int, tuple[str, int, Any]]] = []  # heap of (log time, order, item)
        order = 0
        for index in chunks:
            while pending and pending[0][0] < index.message_start_time:
                yield heapq.heappop(pending)[2]
            try:
                self.stream.seek(index.chunk_start_offset + 1 + 8)  # past the opcode and record length
                records = breakup_chunk(Chunk.read(ReadDataStream(self.stream)), validate_crc=True)
            except Exception as exc:
                yield (
                    "",
                    index.message_start_time,
                    Skipped(
                        f"chunk at byte {index.chunk_start_offset} ({index.message_start_time}.."
                        f"{index.message_end_time} ns): {describe_error(exc)}",
                        lost=self._count_in_chunk(index, wanted),
                    ),
                )
                continue
            for record in records:
                if isinstance(record, Message) and record.channel_id in wanted:
                    heapq.heappush(pending, (record.log_time, order, self._item(record)))
                    order += 1
        while pending:
            yield heapq.heappop(pending)[2]

    def _count_in_chunk(self, index: Any, wanted: set[int]) -> int | None:
        """Messages of ``wanted`` channels in a chunk, from its message index records (None if unreadable)."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import MessageIndex

        total = 0
        try:
            for channel_id, offset in index.message_index_offsets.items():
                if channel_id in wanted:
                    self.stream.seek(offset + 1 + 8)
                    total += len(MessageIndex.read(ReadDataStream(self.stream)).records)
        except Exception:
            return None
        return total if index.message_index_offsets else None

    def decode(self, topic: str, raw: Any) -> Any:
        """The CDR message deserialised with the types of its schema."""
        schema, channel, message = raw
        if channel.message_encoding != "cdr":
            raise ValueError(f"message encoding {channel.message_encoding!r} is not supported (only cdr)")
        return self.typestore().deserialize_cdr(message.data, self._typename(schema))

    def typestore(self) -> Any:
        """The rosbags typestore that collects the file's schemas (ROS 2 Humble types as a fallback)."""
        if self._typestore is None:
            from rosbags.typesys import Stores, get_typestore

            self._typestore = get_typestore(Stores.EMPTY)
        return self._typestore

    def _typename(self, schema: Any) -> str:
        """Register a schema's types once; return its message type name."""
        if schema is None:
            raise ValueError("the channel has no schema: the message type is unknown")
        if schema.id in self._registered:
            return self._registered[schema.id]
        name = normalize_msgtype(schema.name)
        register_definition(self.typestore(), name, schema.encoding, schema.data.decode())
        self._registered[schema.id] = name
        return name

    def close(self) -> None:
        """Close the file."""
        self.stream.close()


@register_source
class McapSource(RosLogSource):
    """One MCAP file of ROS 2 (CDR) messages."""

    format = "mcap"
    pattern = "*.mcap"

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A ``.mcap`` file starting with the MCAP magic and not part of a rosbag2 folder."""
        path = Path(path)
        if not (path.is_file() and path.suffix == ".mcap") or _in_rosbag2_folder(path):
            return False
        with path.open("rb") as f:
            return f.read(8) == MCAP_MAGIC

    @classmethod
    def claims(cls, path: Path) -> bool:
        """Every plain MCAP file at or below a root (a damaged one fails when opened)."""
        return _claims(Path(path))

    def open_log(self) -> MessageLog:
        """The file opened with the mcap reader (a file without the MCAP magic is refused, naming it)."""
        check_log_file(self.path, MCAP_MAGIC, "an MCAP file (bad magic)")
        return McapLog(self.path)


def _claims(path: Path) -> bool:
    """A ``.mcap`` that is no directory and not a rosbag2 storage file: garbage fails when opened."""
    return path.suffix == ".mcap" and not path.is_dir() and not _in_rosbag2_folder(path)


__all__ = ["McapLog", "McapSource", "normalize_msgtype", "register_definition"]
