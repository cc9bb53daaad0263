"""The synthetic world as a raw Velodyne capture: each sweep's returns as real-wire-format data packets in a
libpcap file, what ``velodyne_decoder`` and the ``velodyne-pcap`` reader decode.

A data packet is a 1206-byte UDP payload (to port 2368): 12 blocks of (0xFFEE flag, azimuth in 0.01°, 32 ×
(distance in 2 mm units, intensity)), the microseconds past the hour and two factory bytes (return mode
0x37 strongest, the model: 0x21 HDL-32E, 0x22 VLP-16), carried in Ethernet/IPv4/UDP frames. Optional
position packets (512 bytes to port 8308, once a second) carry the PPS status and a GPRMC sentence.

How points become returns: the drive is simulated with the chosen model's own beams
(:class:`VelodyneBeams`, a ``LidarModel`` whose rays are the rays the decoder reconstructs: the model's
laser elevations, one column per firing with evenly spaced block azimuths, and each laser's azimuth shifted
by its firing delay exactly as the decoder interpolates it). So every simulated return lies on one (laser,
column) ray and binning it to the nearest one is lossless: what the encoding loses is the 2 mm distance
step, the 0.01° azimuth step and float32 rounding. Points of any other cloud are binned to the nearest
laser and column (the nearest of two returns in a cell is kept). A revolution is a whole number of packets
(181 for the HDL-32E: 599.5 rpm), its last block at azimuth 0, where the reader cuts sweeps.
"""

from __future__ import annotations

import datetime as dt
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gridgen.synth.lidar import LidarModel

DISTANCE_UNIT_M = 0.002
DATA_PORT, POSITION_PORT = 2368, 8308
STRONGEST_RETURN = 0x37
SENSOR_IP, HOST_IP = bytes([192, 168, 1, 201]), bytes([255, 255, 255, 255])
SENSOR_MAC = bytes.fromhex("60768800c0de")  # Velodyne's OUI
POSITION_LAT_LON = (49.011, 8.4239)  # the synthetic world's origin (Karlsruhe)


@dataclass(frozen=True)
class VelodyneLayout:
    """What a model's packets look like: laser elevations by laser id, firing sequences per block, the
    firing timing of its manual (full cycle and one firing, µs) and the packets of one revolution."""

    name: str
    model_id: int
    elevations_deg: tuple[float, ...]
    sequences_per_block: int
    cycle_us: float
    firing_us: float
    packets_per_revolution: int
    min_range_m: float = 1.0
    max_range_m: float = 100.0

    @property
    def lasers(self) -> int:
        return len(self.elevations_deg)

    @property
    def columns(self) -> int:
        """Firings (azimuth columns) per revolution."""
        return self.packets_per_revolution * 12 * self.sequences_per_block

    @property
    def packet_ns(self) -> int:
        """Time between data packets (12 blocks of firing sequences)."""
        return round(12 * self.sequences_per_block * self.cycle_us * 1000)

    def timing_s(self) -> np.ndarray:
        """(12, 32) float32 firing time of each block and channel in a packet, as the decoder tabulates."""
        block, channel = np.meshgrid(np.arange(12), np.arange(32), indexing="ij")
        if self.sequences_per_block == 2:
            cycles, firing = 2 * block + channel // self.lasers, channel % self.lasers
        else:
            cycles, firing = block, channel
        return (self.cycle_us * 1e-6 * cycles + self.firing_us * 1e-6 * firing).astype(np.float32)

    def block_azimuths(self) -> np.ndarray:
        """(packets, 12) raw block azimuths (0.01°): columns evenly spaced, the last one at 0."""
        columns = np.arange(self.columns).reshape(self.packets_per_revolution, 12, self.sequences_per_block)
        return (
            np.floor((columns[:, :, 0] + self.sequences_per_block) * 36000 / self.columns + 0.5) % 36000
        ).astype(np.int64)

    def azimuths(self) -> np.ndarray:
        """(columns, lasers) raw azimuth (0.01°) of every return as the decoder computes it (float32)."""
        blocks = self.block_azimuths()
        timing = self.timing_s()
        duration = np.float32(timing[11, 0] - timing[0, 0])
        rate = ((blocks[:, 11] - blocks[:, 0]) % 36000).astype(np.float32) / duration  # 0.01° per s
        dt_s = (timing - timing[:, :1]).astype(np.float32)
        shifted = blocks[:, :, None].astype(np.float32) + rate[:, None, None] * dt_s[None]
        raw = np.floor((shifted + np.float32(36000)).astype(np.float32) + 0.5).astype(np.int64) % 36000
        return raw.reshape(self.columns, self.lasers)

    def rays(self) -> np.ndarray:
        """(columns, lasers, 3) unit rays of the returns, in the sensor frame (x forward, y left, z up)."""
        azimuth = np.radians(self.azimuths() * 0.01)
        elevation = np.radians(np.asarray(self.elevations_deg))[None, :]
        return np.stack(
            [
                np.cos(elevation) * np.cos(azimuth),
                -np.cos(elevation) * np.sin(azimuth),
                np.sin(elevation) + 0 * azimuth,
            ],
            axis=-1,
        )


HDL32E = VelodyneLayout(
    "HDL-32E",
    0x21,
    tuple(round(-32 + 4 * (k // 2 + 1 + 16 * (k % 2)) / 3, 2) for k in range(32)),
    1,
    46.08,
    1.152,
    181,
)
VLP16 = VelodyneLayout(
    "VLP-16", 0x22, tuple(float(-15 + j if j % 2 == 0 else j) for j in range(16)), 2, 55.296, 2.304, 75, 0.9
)
LAYOUTS = {layout.name: layout for layout in (HDL32E, VLP16)}
"""The models written (their default calibrations' elevations, rounded to 0.01° as in the sensors' files)."""


@dataclass(frozen=True)
class VelodyneBeams(LidarModel):
    """A ``LidarModel`` casting exactly the rays of a Velodyne layout's returns (laser-major)."""

    layout: VelodyneLayout = HDL32E

    def directions(self) -> np.ndarray:
        return np.ascontiguousarray(self.layout.rays().transpose(1, 0, 2).reshape(-1, 3))

    def blocked(self) -> np.ndarray:
        lo, hi = self.blocked_deg
        dirs = self.directions()
        az = np.degrees(np.arctan2(dirs[:, 1], dirs[:, 0]))
        return ((az - lo) % 360.0) < ((hi - lo) % 360.0)


def beams_for(layout: VelodyneLayout, drawn: LidarModel) -> VelodyneBeams:
    """The layout's beams with the noise, dropouts and blocked sector the drive drew for its sensor."""
    return VelodyneBeams(
        elevations_deg=layout.elevations_deg,
        azimuth_steps=layout.columns,
        max_range_m=layout.max_range_m,
        min_range_m=layout.min_range_m,
        range_sigma_m=drawn.range_sigma_m,
        dropout=drawn.dropout,
        reflectance_sigma=drawn.reflectance_sigma,
        dark_dropout=drawn.dark_dropout,
        blocked_deg=drawn.blocked_deg,
        name=layout.name,
        layout=layout,
    )


# ------------------------------------------------------------------------------------------- encoding


def bin_returns(points: np.ndarray, layout: VelodyneLayout) -> tuple[np.ndarray, np.ndarray]:
    """(distance, intensity) grids (columns, lasers) of uint16 2 mm units and uint8 of a sweep's finite
    points, each binned to its nearest laser and column; the nearer of two returns in one cell is kept."""
    distance = np.zeros((layout.columns, layout.lasers), dtype=np.uint16)
    intensity = np.zeros((layout.columns, layout.lasers), dtype=np.uint8)
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.isfinite(pts[:, :3]).all(axis=1)]
    r = np.linalg.norm(pts[:, :3], axis=1)
    raw = np.floor(r / DISTANCE_UNIT_M + 0.5)
    keep = (raw > 0) & (raw <= 65535)
    pts, r, raw = pts[keep], r[keep], raw[keep]
    elevations = np.radians(np.asarray(layout.elevations_deg))
    laser = np.abs(np.arcsin(pts[:, 2] / r)[:, None] - elevations[None, :]).argmin(axis=1)
    column = _nearest_column(pts, laser, layout)
    cell = column * layout.lasers + laser
    order = np.lexsort((r, cell))  # per cell, nearest first
    cell, first = np.unique(cell[order], return_index=True)
    chosen = order[first]
    distance.reshape(-1)[cell] = raw[chosen].astype(np.uint16)
    refl = pts[chosen, 3] if pts.shape[1] > 3 else np.zeros(len(chosen))
    intensity.reshape(-1)[cell] = np.clip(np.floor(refl * 255 + 0.5), 0, 255).astype(np.uint8)
    return distance, intensity


def _nearest_column(pts: np.ndarray, laser: np.ndarray, layout: VelodyneLayout) -> np.ndarray:
    """The column whose azimuth (for that point's laser) is nearest the point's."""
    azimuth = (-np.degrees(np.arctan2(pts[:, 1], pts[:, 0])) * 100) % 36000
    table = layout.azimuths()
    n = layout.columns
    guess = np.floor(azimuth * n / 36000 - layout.sequences_per_block + 0.5).astype(np.int64)
    candidates = (guess[:, None] + np.arange(-2, 3)[None, :]) % n
    diff = np.abs((table[candidates, laser[:, None]] - azimuth[:, None] + 18000) % 36000 - 18000)
    return candidates[np.arange(len(pts)), diff.argmin(axis=1)]


PACKET_DTYPE = np.dtype(
    [
        (
            "blocks",
            [
                ("flag", "<u2"),
                ("azimuth", "<u2"),
                ("returns", [("distance", "<u2"), ("intensity", "u1")], (32,)),
            ],
            (12,),
        ),
        ("usec", "<u4"),
        ("mode", "u1"),
        ("model", "u1"),
    ]
)
assert PACKET_DTYPE.itemsize == 1206


def data_packets(
    distance: np.ndarray, intensity: np.ndarray, t_ns: int, layout: VelodyneLayout
) -> list[tuple[int, bytes]]:
    """One revolution's data packets as (time ns, 1206-byte payload), the first at ``t_ns``."""
    packets = np.zeros(layout.packets_per_revolution, dtype=PACKET_DTYPE)
    packets["blocks"]["flag"] = 0xEEFF
    packets["blocks"]["azimuth"] = layout.block_azimuths()
    shape = (layout.packets_per_revolution, 12, 32)
    packets["blocks"]["returns"]["distance"] = distance.reshape(shape)
    packets["blocks"]["returns"]["intensity"] = intensity.reshape(shape)
    times = t_ns + np.arange(layout.packets_per_revolution, dtype=np.int64) * layout.packet_ns
    packets["usec"] = (times // 1000) % 3_600_000_000
    packets["mode"] = STRONGEST_RETURN
    packets["model"] = layout.model_id
    return [(int(t), packets[k].tobytes()) for k, t in enumerate(times)]


def position_packet(t_ns: int) -> bytes:
    """A 512-byte position packet at whole second ``t_ns``: µs past the hour, PPS locked, a GPRMC sentence."""
    payload = bytearray(512)
    struct.pack_into("<I", payload, 0xC6, (t_ns // 1000) % 3_600_000_000)
    payload[0xCA] = 2  # PPS locked
    utc = dt.datetime.fromtimestamp(t_ns // 1_000_000_000, tz=dt.timezone.utc)
    lat, lon = POSITION_LAT_LON
    body = (
        f"GPRMC,{utc:%H%M%S}.00,A,{int(lat):02d}{(lat % 1) * 60:07.4f},N,"
        f"{int(lon):03d}{(lon % 1) * 60:07.4f},E,000.0,000.0,{utc:%d%m%y},,,A"
    )
    checksum = 0
    for char in body.encode():
        checksum ^= char
    sentence = f"${body}*{checksum:02X}\r\n".encode()
    payload[0xCE : 0xCE + len(sentence)] = sentence
    return bytes(payload)


# ------------------------------------------------------------------------------------------- libpcap


def _ipv4_checksum(header: bytes) -> int:
    total = sum(struct.unpack(">10H", header))
    total = (total & 0xFFFF) + (total >> 16)
    total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


def udp_frame(payload: bytes, port: int) -> bytes:
    """An Ethernet/IPv4/UDP frame carrying ``payload`` from the sensor to ``port`` (broadcast)."""
    ip = bytearray(
        struct.pack(">BBHHHBBH4s4s", 0x45, 0, 28 + len(payload), 0, 0x4000, 64, 17, 0, SENSOR_IP, HOST_IP)
    )
    struct.pack_into(">H", ip, 10, _ipv4_checksum(bytes(ip)))
    udp = struct.pack(">HHHH", port, port, 8 + len(payload), 0)
    return b"\xff" * 6 + SENSOR_MAC + b"\x08\x00" + bytes(ip) + udp + payload


def pcap_header() -> bytes:
    """The libpcap global header: microsecond stamps, Ethernet, snap length 65535."""
    return struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 1)


def pcap_record(t_ns: int, frame: bytes, captured: int | None = None) -> bytes:
    """One record: its capture time (µs), and ``captured`` bytes of ``frame`` (all of it by default)."""
    data = frame if captured is None else frame[:captured]
    return (
        struct.pack("<IIII", t_ns // 1_000_000_000, (t_ns // 1000) % 1_000_000, len(data), len(frame)) + data
    )


def write_velodyne_pcap(
    path: str | Path,
    sweeps: Iterable[tuple[int, np.ndarray]],
    layout: VelodyneLayout = HDL32E,
    *,
    gps: bool = False,
    drop: Iterable[int] = (),
    cut_last_packet: bool = False,
    clock_offset_ns: int = 0,
) -> Path:
    """Write (time ns, points in the sensor frame) sweeps as one revolution of data packets each.

    ``gps``: a position packet every whole second; ``drop``: sweeps whose packets are left out (lost
    revolutions); ``cut_last_packet``: the last packet captured with only 600 of its bytes (a snap length
    or a capture stopped mid-packet); ``clock_offset_ns``: the capturing computer's clock that far off the
    sensor's (the pcap record times; the packets keep the sensor's).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dropped = set(drop)
    with path.open("wb") as f:
        f.write(pcap_header())
        pending: bytes | None = None
        for k, (t_ns, points) in enumerate(sweeps):
            if k in dropped:
                continue
            distance, intensity = bin_returns(points, layout)
            for record in _records(
                data_packets(distance, intensity, int(t_ns), layout), gps, clock_offset_ns
            ):
                if pending is not None:
                    f.write(pending)
                pending = record
        if pending is not None:
            f.write(_cut(pending) if cut_last_packet else pending)
    return path


def _records(packets: list[tuple[int, bytes]], gps: bool, clock_offset_ns: int) -> Iterator[bytes]:
    """The pcap records of one revolution's packets, with a position packet at each whole second."""
    for t_ns, payload in packets:
        second = -(-t_ns // 1_000_000_000) * 1_000_000_000
        if gps and second - t_ns < packets[1][0] - packets[0][0] and second >= t_ns:
            yield pcap_record(second + clock_offset_ns, udp_frame(position_packet(second), POSITION_PORT))
        yield pcap_record(t_ns + clock_offset_ns, udp_frame(payload, DATA_PORT))


def _cut(record: bytes) -> bytes:
    """A record whose frame was captured with only its first 600 bytes."""
    sec, usec, _, orig = struct.unpack("<IIII", record[:16])
    return struct.pack("<IIII", sec, usec, 600, orig) + record[16 : 16 + 600]


# ---------------------------------------------------------------------------------------------- drives


def synthesize_velodyne_pcap(
    out_dir: str | Path,
    drives: int = 1,
    frames: int = 200,
    seed: int = 0,
    progress: Callable[[int], object] | Any | None = None,
    world: str = "varied",
) -> list[Path]:
    """Write ``drives`` simulated drives as HDL-32E captures ``drive_NNNN_velodyne.pcap``; their paths."""
    from gridgen.synth.drive import simulated_drives
    from gridgen.synth.variation import profile_for

    def lidar(drive: int) -> VelodyneBeams:
        return beams_for(HDL32E, profile_for(world, seed, drive).sensor.lidar)

    return [
        write_velodyne_pcap(
            Path(out_dir) / f"drive_{d + 1:04d}_velodyne.pcap", ((f.t_ns, f.points) for f in sweeps)
        )
        for d, sweeps in simulated_drives(seed, drives, frames, world, progress, lidar)
    ]


__all__ = [
    "HDL32E",
    "LAYOUTS",
    "VLP16",
    "VelodyneBeams",
    "VelodyneLayout",
    "beams_for",
    "bin_returns",
    "synthesize_velodyne_pcap",
    "write_velodyne_pcap",
]
