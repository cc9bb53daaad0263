"""Raw Velodyne captures: a libpcap file (``*.pcap``) of a sensor's UDP packets, decoded with the official
``velodyne_decoder`` package (the ``velodyne`` extra) into one sweep per revolution.

A capture is recognised by its packets, reading only the first records: a Velodyne data packet is a
1206-byte UDP payload (12 blocks of 32 returns, usually to port 2368); position/GPS packets are 512 bytes
(port 8308). Every model the decoder knows is read (HDL-32E, VLP-16, Puck Hi-Res, VLP-32C, HDL-64E with the
calibration its packets carry, Alpha Prime); the model comes from the packets. Points stay in the sensor
frame (x forward, y left, z up), float32 x, y, z, intensity (0-255, as the sensor reports it).

Sweeps: the decoder cuts the packet stream where the azimuth wraps through ``CUT_AZIMUTH_DEG`` (0: straight
ahead), so every sweep is one revolution from the same seam; its time is the device time of its first
packet (microseconds past the hour in the packet; the hour from the capture clock, or from the GPS time of
the position packets when their PPS is locked). Frame ``k`` is the capture's ``k``-th revolution. The
partial revolutions at the two ends of an intact capture (recording started and stopped mid-turn) are not
sweeps and are left out; every other incomplete revolution is a bad sweep, named with its frame: a gap in
the packets (lost packets or revolutions, the clock going back), or the end of a truncated file or a cut
last packet. A capture records no poses: ``--poses auto`` takes them from ``--pose-file`` or a
``<name>.poses.txt`` beside the capture (KITTI format, line ``k`` for frame ``k``) and refuses without one.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from gridgen.errors import FrameError, ReaderError
from gridgen.frame import Frame
from gridgen.sources import register_source
from gridgen.sources.base import (
    ESTIMATE_HINT,
    FrameErrorHandler,
    LogSource,
    identity_with_file,
    raise_error,
)
from gridgen.sources.kitti_text import pose_of_frame, read_pose_file
from gridgen.sources.pcap import Datagram, Truncated, read_capture
from gridgen.sources.points import finite_points

DATA_BYTES = 1206  # 12 blocks × (2 flag + 2 azimuth + 32 × 3) + 4 timestamp + 2 factory bytes
POSITION_BYTES = 512
DATA_PORT, POSITION_PORT = 2368, 8308
CUT_AZIMUTH_DEG = 0.0
PROBE_RECORDS = 256  # records read to recognise a capture (and to estimate its length)
MIN_GAP_US = 5_000  # a pause longer than this (or 8 packet intervals) between packets: packets were lost
HOUR_US = 3_600_000_000
INSTALL_HINT = "pip install 'gridgen[velodyne]'"
POSE_HINT = (
    f"a Velodyne capture records no poses: pass {ESTIMATE_HINT} or --poses identity, "
    "or --pose-file (KITTI format, one line per revolution)"
)


def velodyne_decoder(path: object) -> ModuleType:
    """The ``velodyne_decoder`` module, or a ReaderError naming the extra to install."""
    try:
        import velodyne_decoder
    except ImportError:
        raise ReaderError(path, f"reading Velodyne captures needs velodyne-decoder: {INSTALL_HINT}") from None
    return velodyne_decoder


@dataclass(frozen=True)
class Probe:
    """What the first records of a file say: ``kind`` velodyne | empty | other, the data packets seen among
    them and the records read, with ``problem`` describing a file that is no Velodyne capture."""

    kind: str
    data_packets: int = 0
    azimuth_step: float = 0.0  # mean azimuth advance between data packets (0.01°)
    problem: str = ""


def probe(path: Path) -> Probe:
    """Recognise a Velodyne capture from its first ``PROBE_RECORDS`` records (cheap: the file's start),
    once per file version: finding, claiming and opening a log all ask."""
    try:
        st = Path(path).stat()
    except OSError:
        return _probe(Path(path))
    return _probe_version(str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=256)
def _probe_version(path: str, size: int, mtime_ns: int) -> Probe:
    return _probe(Path(path))


def _probe(path: Path) -> Probe:
    try:
        items = list(read_capture(path, limit=PROBE_RECORDS))
    except (OSError, ValueError) as exc:
        if Path(path).is_file() and Path(path).stat().st_size == 0:
            return Probe("empty", problem="empty capture (0 bytes)")
        return Probe("other", problem=str(exc))
    datagrams = [d for d in items if isinstance(d, Datagram)]
    if not items:
        return Probe("empty", problem="empty capture (a pcap header and no packets)")
    data = [d for d in datagrams if d.size == DATA_BYTES and not d.cut]
    if data or any(d.size == DATA_BYTES for d in datagrams):
        steps = [
            (_azimuth(b.payload, 0) - _azimuth(a.payload, 0)) % 36000
            for a, b in zip(data, data[1:], strict=False)
        ]
        return Probe("velodyne", len(data), float(np.median(steps)) if steps else 0.0)
    sizes = sorted({(d.port, d.size) for d in datagrams})[:4]
    seen = ", ".join(f"{size}-byte to port {port}" for port, size in sizes) or "no UDP datagrams"
    return Probe(
        "other",
        problem=f"not a Velodyne capture: no {DATA_BYTES}-byte data packets in its first records ({seen})",
    )


def _azimuth(payload: bytes, block: int) -> int:
    """The raw azimuth (0.01°) of one block of a data packet."""
    return payload[100 * block + 2] | payload[100 * block + 3] << 8


def _usec_past_hour(payload: bytes) -> int:
    return struct.unpack_from("<I", payload, DATA_BYTES - 6)[0]


def device_time_us(usec_past_hour: int, reference_us: int) -> int:
    """A packet's time: its microseconds past the hour in the hour of ``reference_us`` (the capture or GPS
    clock), the nearer hour when they are more than half an hour apart (as velodyne_decoder resolves it)."""
    t = reference_us // HOUR_US * HOUR_US + usec_past_hour
    if t > reference_us + HOUR_US // 2:
        return t - HOUR_US
    if t < reference_us - HOUR_US // 2:
        return t + HOUR_US
    return t


def gps_clock_offset_us(vd: ModuleType, datagram: Datagram) -> int | None:
    """GPS time minus capture time at a position packet whose PPS is locked (what resolves the data
    packets' hour), else None. Only the GPS time of day is used (an NMEA date of year 2000 reads as none):
    the capture clock must be right to within 12 hours."""
    try:
        telemetry = vd.TelemetryPacket(datagram.payload)
        utc = telemetry.pps_time if telemetry.pps_status == vd.TelemetryPacket.PpsStatus.LOCKED else None
    except (ValueError, TypeError, RuntimeError):
        return None
    if utc is None:
        return None
    day_us = 86_400_000_000
    gps_us = ((utc.hour * 60 + utc.minute) * 60 + utc.second) * 1_000_000 + utc.microsecond
    host_us = datagram.host_ns // 1000 % day_us
    return (gps_us - host_us + day_us // 2) % day_us - day_us // 2


# ---------------------------------------------------------------------------------------------- sweeps


@dataclass
class _Scan:
    """The packets of the revolution being collected."""

    first_us: int
    first_azimuth: int
    leading: bool  # the capture's first packets: a partial revolution here is no damage
    after: str  # why the stream was discontinuous just before it ("" if it was not)
    split: bool = False  # the revolution's first part, before that discontinuity, was reported lost
    packets: int = 0
    cut: str = ""  # a data packet of it was cut short in the capture (its points are lost)


class _Revolutions:
    """Numbers revolutions by the time their seam was crossed, so that lost revolutions keep their frames."""

    def __init__(self) -> None:
        self.step_sum = 0.0  # azimuth advance (0.01°) and time (µs) over consecutive packets
        self.time_sum = 0.0
        self.pairs = 0
        self.last_index = -1
        self.latest: tuple[float, int] | None = None  # (seam time µs, index) of the latest seam seen

    def add_pair(self, step: int, dt_us: int) -> None:
        self.step_sum += step
        self.time_sum += dt_us
        self.pairs += 1

    @property
    def rate(self) -> float:
        """Rotation rate in 0.01° per µs (10 Hz until packets say otherwise)."""
        return self.step_sum / self.time_sum if self.time_sum > 0 else 36000 / 100_000

    @property
    def step(self) -> float:
        """Mean azimuth advance between packets (0.01°)."""
        return self.step_sum / self.pairs if self.pairs else 36000 / 180

    @property
    def gap_us(self) -> float:
        """A pause between packets longer than this means packets were lost."""
        interval = self.time_sum / self.pairs if self.pairs else 0.0
        return max(MIN_GAP_US, 8 * interval)

    def lead(self, scan: _Scan) -> int:
        """How far past the seam (0.01°) the revolution's first packet starts."""
        return (scan.first_azimuth - round(CUT_AZIMUTH_DEG * 100)) % 36000

    def number(self, scan: _Scan) -> tuple[int, range]:
        """(frame of ``scan``, frames wholly lost just before it)."""
        seam = scan.first_us - self.lead(scan) / self.rate
        if self.latest is None:
            index = 0
        else:
            ahead = seam - self.latest[0]
            turns = round(ahead * self.rate / 36000) if ahead > 0 else 0
            index = self.latest[1] + turns
            if not (scan.split and index == self.last_index and not self.complete(scan)):
                index = max(index, self.last_index + 1)  # else: the rest of a revolution cut by a gap
        lost = range(self.last_index + 1, index)
        self.last_index = index
        if self.latest is None or seam > self.latest[0]:
            self.latest = (seam, index)
        return index, lost

    def complete(self, scan: _Scan) -> bool:
        """Whether a revolution the decoder closed starts at the seam (at most one packet missing there)."""
        return self.lead(scan) <= 2.5 * self.step

    def covered_deg(self, scan: _Scan) -> float:
        return min(scan.packets * self.step / 100.0, 360.0)


# ---------------------------------------------------------------------------------------------- reader


@register_source
class VelodynePcapSource(LogSource):
    """One libpcap capture of a Velodyne sensor's packets."""

    format = "velodyne-pcap"
    pattern = "*.pcap"
    uses_options = ("pose_file",)

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A ``.pcap`` file whose first records hold Velodyne data packets (1206-byte UDP payloads)."""
        path = Path(path)
        return path.suffix.lower() == ".pcap" and path.is_file() and probe(path).kind == "velodyne"

    @classmethod
    def claims(cls, path: Path) -> bool:
        """Velodyne captures, and an empty ``.pcap`` without an Ouster metadata JSON beside it (it fails when
        opened, in one line, instead of being passed over)."""
        path = Path(path)
        if path.suffix.lower() != ".pcap" or not path.is_file():
            return False
        kind = probe(path).kind
        return kind == "velodyne" or (kind == "empty" and not path.with_suffix(".json").exists())

    @classmethod
    def unclaimed_reason(cls, path: Path) -> str | None:
        """Why ``--format velodyne-pcap`` finds no capture at ``path`` (None: nothing particular to say)."""
        path = Path(path)
        if path.is_file() and path.suffix.lower() == ".pcap":
            return probe(path).problem or None
        return None

    def __init__(self, path: Path, options=None) -> None:
        super().__init__(path, options)
        found = probe(self.path)
        if found.kind != "velodyne":
            raise ReaderError(self.path, found.problem)
        self._probe = found

    def __len__(self) -> int:
        """Revolutions estimated from the file size and the first packets' azimuth step (an upper bound)."""
        step = self._probe.azimuth_step or 36000 / 180
        packets = self.path.stat().st_size / (DATA_BYTES + 42 + 16)
        return max(1, math.ceil(packets * step / 36000) + 1)

    def pose_path(self) -> Path:
        """Where this capture's poses are: ``options.pose_file`` or ``<name>.poses.txt`` beside it."""
        if self.options.pose_file is not None:
            return Path(self.options.pose_file)
        return self.path.with_name(self.path.stem + ".poses.txt")

    def identity(self) -> dict[str, object]:
        """The capture plus its pose file."""
        return identity_with_file(super().identity(), self.pose_path())

    def read_frames(self, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
        """Revolutions in capture order; incomplete ones (not at the capture's ends) go to ``on_error``."""
        vd = velodyne_decoder(self.path)
        poses = self._poses()
        return self._frames(vd, poses, on_error)

    def _poses(self) -> list[np.ndarray | str] | None:
        if self.options.poses != "auto":
            return None
        path = self.pose_path()
        if not path.is_file():
            raise ReaderError(self.path, POSE_HINT)
        return read_pose_file(path)

    def _config(self, vd: ModuleType) -> Any:
        """The decoder's settings: the seam, first-packet stamps, an HDL-64E's model and calibration."""
        try:
            model, calibration = vd.hdl64e.detect_hdl64e(str(self.path))
        except ValueError as exc:
            raise ReaderError(
                self.path, f"an HDL-64E capture whose calibration cannot be read: {exc}"
            ) from None
        except Exception:  # noqa: BLE001 - a capture damaged early: the packet walk below names the damage
            model, calibration = None, None
        return vd.Config(
            model=model, calibration=calibration, cut_angle=CUT_AZIMUTH_DEG, timestamp_first_packet=True
        )

    def _frames(
        self, vd: ModuleType, poses: list[np.ndarray | str] | None, on_error: FrameErrorHandler
    ) -> Iterator[Frame]:
        config = self._config(vd)
        decoder = vd.StreamDecoder(config)
        revolutions = _Revolutions()
        offset = self._initial_gps_offset(vd)
        scan: _Scan | None = None
        source: tuple[tuple[bytes, int], int] | None = None
        previous: tuple[int, int] | None = None  # (time µs, first-block azimuth) of the last data packet
        after, damage = "", ""
        for item in read_capture(self.path):
            if isinstance(item, Truncated):
                damage = f"the capture is truncated ({item.problem})"
                break
            if item.size == POSITION_BYTES and not item.cut:
                gps = gps_clock_offset_us(vd, item)
                offset = offset if gps is None else gps
                continue
            if item.size != DATA_BYTES or (source is not None and (item.source, item.port) != source):
                continue  # other traffic, or a second sensor's packets
            source = (item.source, item.port)
            if item.cut:
                damage = f"a data packet is cut ({len(item.payload)} of its {DATA_BYTES} bytes captured)"
                continue
            if damage and scan is not None:  # a cut packet inside the capture: this sweep lost its points
                scan.cut = damage
            damage = ""
            reference_us = item.host_ns // 1000 + offset
            t_us = device_time_us(_usec_past_hour(item.payload), reference_us)
            azimuth = _azimuth(item.payload, 0)
            split = False
            if previous is None:
                self._check_model(vd, config, item, reference_us)
            else:
                dt = t_us - previous[0]
                if dt < 0 or dt > revolutions.gap_us:
                    after, split = _gap(dt), scan is not None
                    if scan is not None:
                        decoder.finish()
                        self._lost(scan, revolutions, f"packets missing: {after} in this sweep", on_error)
                        scan = None
                else:
                    revolutions.add_pair((azimuth - previous[1]) % 36000, dt)
            previous = (t_us, azimuth)
            if scan is None:
                leading = revolutions.latest is None and not after
                scan = _Scan(t_us, azimuth, leading=leading, after=after, split=split)
                after = ""
            scan.packets += 1
            try:
                result = decoder.decode(reference_us / 1e6, item.payload)
            except (RuntimeError, ValueError) as exc:
                raise ReaderError(self.path, f"cannot decode the Velodyne packets: {exc}") from None
            if result is not None:
                yield from self._closed(scan, result[1], revolutions, poses, on_error)
                scan = None
        if damage:
            if scan is None:  # the cut packet opened a revolution of which nothing else is left
                index = revolutions.last_index + 1
                on_error(FrameError(self.path, f"{damage}: nothing of this sweep is left", frame=index))
            else:
                self._lost(scan, revolutions, damage, on_error)
        if source is None and not damage:
            raise ReaderError(self.path, f"no Velodyne data packets ({DATA_BYTES}-byte UDP payloads)")

    def _check_model(self, vd: ModuleType, config: Any, item: Datagram, reference_us: int) -> None:
        """Refuse a model the decoder does not know at the first packet (it would only say so once a whole
        revolution is collected)."""
        if config.model is not None:
            return
        try:
            packet = vd.VelodynePacket(reference_us / 1e6, item.payload)
            vd.ScanDecoder(config).decode(vd.PacketVector([packet]))
        except (RuntimeError, ValueError) as exc:
            raise ReaderError(self.path, f"cannot decode the Velodyne packets: {exc}") from None

    def _initial_gps_offset(self, vd: ModuleType) -> int:
        """The GPS-minus-capture clock offset from the first locked position packet near the start, else 0."""
        try:
            for item in read_capture(self.path, limit=8 * PROBE_RECORDS):
                if isinstance(item, Datagram) and item.size == POSITION_BYTES and not item.cut:
                    gps = gps_clock_offset_us(vd, item)
                    if gps is not None:
                        return gps
        except (OSError, ValueError):
            pass
        return 0

    def _lost(self, scan: _Scan, revolutions: _Revolutions, why: str, on_error: FrameErrorHandler) -> None:
        """Report a revolution cut short by damage (and the revolutions lost wholly before it)."""
        index, lost = revolutions.number(scan)
        self._report_lost(lost, scan, on_error)
        covered = revolutions.covered_deg(scan)
        on_error(FrameError(self.path, f"{why}: the sweep covers only {covered:.0f}° of 360°", frame=index))

    def _report_lost(self, lost: range, scan: _Scan, on_error: FrameErrorHandler) -> None:
        for index in lost:
            on_error(
                FrameError(
                    self.path,
                    f"no packets of this revolution in the capture (lost: {scan.after or 'a gap'})",
                    frame=index,
                )
            )

    def _closed(
        self,
        scan: _Scan,
        cloud: np.ndarray,
        revolutions: _Revolutions,
        poses: list[np.ndarray | str] | None,
        on_error: FrameErrorHandler,
    ) -> Iterator[Frame]:
        """The frame of a revolution the decoder closed at the seam, unless it is incomplete."""
        index, lost = revolutions.number(scan)
        self._report_lost(lost, scan, on_error)
        try:
            if scan.cut:
                raise FrameError(self.path, f"{scan.cut}: the sweep lost its points", frame=index)
            if not revolutions.complete(scan):
                if scan.leading:
                    return  # the capture started mid-revolution: not a sweep
                covered = revolutions.covered_deg(scan)
                why = f" after {scan.after}" if scan.after else ""
                raise FrameError(
                    self.path,
                    f"packets missing: the sweep starts mid-revolution{why}, "
                    f"covering only {covered:.0f}° of 360°",
                    frame=index,
                )
            pose = self._pose(poses, index)
            points = finite_points(np.array(cloud[:, :4], dtype=np.float32, order="C"), self.path, index)
        except FrameError as err:
            on_error(err)
            return
        yield Frame(
            t_ns=scan.first_us * 1000, points=points, sensor_pose=pose, index=index, source=str(self.path)
        )

    def _pose(self, poses: list[np.ndarray | str] | None, index: int) -> np.ndarray:
        return np.eye(4) if poses is None else pose_of_frame(poses, index, self.path)


def _gap(dt_us: int) -> str:
    """A pause (or a step back) of the packets' clock, in words."""
    if dt_us < 0:
        return f"the packets' clock goes back {-dt_us / 1e6:.3f} s"
    return f"a {dt_us / 1e6:.3f} s gap in the packets"
