"""libpcap captures read record by record: the UDP datagrams raw LiDAR captures (Velodyne, Ouster) are made
of, and where a truncated file ends, shared by the readers of those captures."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

_MAGIC = {  # byte order and nanoseconds per fraction tick (µs and ns captures)
    b"\xd4\xc3\xb2\xa1": ("<", 1000),
    b"\xa1\xb2\xc3\xd4": (">", 1000),
    b"\x4d\x3c\xb2\xa1": ("<", 1),
    b"\xa1\xb2\x3c\x4d": (">", 1),
}
_LINK_HEADER = {0: 4, 1: 14, 101: 0, 113: 16, 228: 0, 276: 20}  # NULL, Ethernet, raw, SLL, raw IPv4, SLL2
HEADERS_BYTES = 64  # of a frame, enough for its link, IPv4 and UDP headers


@dataclass(frozen=True)
class Datagram:
    """One UDP datagram of a capture: capture time, source, destination port, declared payload size and
    the payload bytes captured (fewer than ``size`` when the packet was cut or only headers were read)."""

    host_ns: int
    source: tuple[bytes, int]
    port: int
    size: int
    payload: bytes

    @property
    def cut(self) -> bool:
        """Whether fewer bytes were captured than the datagram holds."""
        return len(self.payload) < self.size


@dataclass(frozen=True)
class Truncated:
    """The file ends inside record ``record`` (counted from 1), which starts at byte ``offset``."""

    record: int
    offset: int
    problem: str


def read_capture(
    path: Path, limit: int | None = None, payloads: bool = True
) -> Iterator[Datagram | Truncated]:
    """The UDP datagrams of a libpcap file in record order (``limit`` records at most), then a
    :class:`Truncated` when the file ends inside a record; ValueError when it is no libpcap file.
    ``payloads=False`` reads only each frame's headers (a quick walk over a large capture)."""
    path = Path(path)
    with path.open("rb") as f:
        head = f.read(24)
        if len(head) < 24:
            raise ValueError(f"not a pcap file ({len(head)} bytes, shorter than the 24-byte header)")
        if head[:4] == b"\x0a\x0d\x0d\x0a":
            raise ValueError("a pcapng file; save the capture as libpcap (.pcap), e.g. editcap -F pcap")
        if head[:4] not in _MAGIC:
            raise ValueError("not a pcap file (no libpcap magic)")
        order, ns_per_tick = _MAGIC[head[:4]]
        link = struct.unpack(order + "I", head[20:24])[0] & 0x0FFFFFFF
        record = struct.Struct(order + "IIII")
        size = path.stat().st_size
        count, offset = 0, 24
        while limit is None or count < limit:
            header = f.read(16)
            if not header:
                return
            if len(header) < 16:
                yield Truncated(count + 1, offset, f"the file ends inside the header of record {count + 1}")
                return
            sec, frac, incl, _ = record.unpack(header)
            available = min(incl, size - offset - 16)
            if available < incl:
                yield Truncated(
                    count + 1,
                    offset,
                    f"the file ends inside record {count + 1} ({max(available, 0)} of its {incl} bytes)",
                )
                return
            frame = f.read(incl if payloads else min(incl, HEADERS_BYTES))
            if not payloads:
                f.seek(offset + 16 + incl)
            count, offset = count + 1, offset + 16 + incl
            datagram = udp_datagram(frame, link, sec * 1_000_000_000 + frac * ns_per_tick)
            if datagram is not None:
                yield datagram


def udp_datagram(frame: bytes, link: int, host_ns: int) -> Datagram | None:
    """The UDP datagram (IPv4, first fragment) carried by one captured frame, or None."""
    start = _LINK_HEADER.get(link)
    if start is None or len(frame) < start + 28:
        return None
    if link == 1:
        ethertype = frame[12:14]
        while ethertype in (b"\x81\x00", b"\x88\xa8") and len(frame) >= start + 4:  # VLAN tags
            ethertype = frame[start + 2 : start + 4]
            start += 4
        if ethertype != b"\x08\x00":
            return None
    ip = start  # offsets into the frame, so the payload is its one copy
    if len(frame) < ip + 28 or frame[ip] >> 4 != 4 or frame[ip + 9] != 17:
        return None
    if struct.unpack_from(">H", frame, ip + 6)[0] & 0x1FFF:  # a later fragment: no UDP header
        return None
    udp = ip + (frame[ip] & 0x0F) * 4
    if len(frame) < udp + 8:
        return None
    sport, dport, length = struct.unpack_from(">HHH", frame, udp)
    size = max(length - 8, 0)
    return Datagram(
        host_ns, (bytes(frame[ip + 12 : ip + 16]), sport), dport, size, frame[udp + 8 : udp + 8 + size]
    )
