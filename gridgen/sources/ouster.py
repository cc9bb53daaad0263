"""Raw Ouster captures (format ``ouster``): a pcap with its sensor metadata JSON, or an OSF file, decoded with
the official ``ouster-sdk`` (module ``ouster.sdk``, imported only when a capture is read).

A pcap needs the metadata JSON the sensor gave when it was recorded: the ``.json`` of the pcap's stem, else
the Ouster metadata JSON of its folder whose name shares the longest prefix with the pcap's (the SDK's own
rule), else the only one there. A pcap without one is not listed as an Ouster capture; one whose metadata
belongs to another sensor (lidar packets of another size, columns of another spacing, another
initialization id) is refused in one line. A Velodyne capture (1206-byte datagrams to port 2368) is never
claimed. An OSF file carries its metadata.

One sweep per LidarScan: its time is the timestamp of the valid column nearest the middle column (the
instant the SDK's own KITTI pose files stand for: ``pose_util.pose_frames_from_kitti`` puts every pose
at the middle of its scan), its points the XYZ of the valid returns of the first return (range > 0 in
a valid column) in the sensor frame, from ``core.XYZLut``, float32 with the reflectivity (else the signal)
as the fourth column. Poses: ``--pose-file`` (KITTI 3×4 lines of the body, one per scan), else the OSF's
own per-column ``body_to_world`` at that middle column (when any scan of the file has a pose other than
the identity); both are moved to the sensor with the metadata's ``sensor_to_body``. A pcap has no poses,
so ``--poses auto`` refuses it without ``--pose-file``, naming ``--poses icp`` and ``identity``.

A truncated pcap keeps the sweeps before the cut and names the one cut short; a damaged OSF chunk (a bad
CRC-32) names the scans it held; a truncated OSF (its metadata lost) fails whole. The SDK's own warnings
are taken through its error handler and its console log is kept to errors, so every problem is one line.
"""

from __future__ import annotations

import functools
import json
import re
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from gridgen.errors import FrameError, ReaderError
from gridgen.frame import Frame
from gridgen.sources import register_source
from gridgen.sources.base import (
    FrameErrorHandler,
    LogSource,
    SourceOptions,
    identity_with_file,
    raise_error,
)
from gridgen.sources.kitti_text import pose_of_frame, read_pose_file
from gridgen.sources.pcap import Truncated, read_capture
from gridgen.sources.velodyne_pcap import DATA_BYTES as VELODYNE_DATA_BYTES
from gridgen.sources.velodyne_pcap import probe as probe_velodyne

OUSTER_HINT = (
    "reading Ouster captures needs ouster-sdk: pip install --no-deps 'ouster-sdk==1.0.1' more-itertools "
    "(--no-deps: its rosbags pin conflicts with gridgen's; numpy and rosbags come with gridgen)"
)
POSE_HINT = (
    "pass --pose-file (KITTI format, one line per scan), or --poses icp or --poses identity "
    "(or --poses kiss-icp, with the kiss-icp extra)"
)
SUFFIXES = (".pcap", ".osf")
OSF_MAGIC = b"OSF$"
MAX_METADATA_BYTES = 16 << 20
UDP_FRAME_BYTES = 16 + 42  # a pcap record header and the Ethernet, IPv4 and UDP headers of a datagram
COLUMN_SPACING_TOLERANCE = 0.1  # the capture's column spacing within 10 % of what the metadata's mode says

_SDK: SimpleNamespace | None = None


def ouster_sdk(path: object) -> SimpleNamespace:
    """The ``ouster.sdk`` modules this reader uses (imported once, console log kept to errors); a
    ReaderError naming ``path`` and the install command when the SDK is missing."""
    global _SDK
    if _SDK is None:
        try:
            from ouster.sdk import core, osf, pcap
            from ouster.sdk._bindings import osf as osf_bindings
            from ouster.sdk._bindings.client import init_logger
        except ImportError:
            raise ReaderError(path, OUSTER_HINT) from None
        init_logger("error")  # warnings reach us through error handlers, never as stray console lines
        _SDK = SimpleNamespace(core=core, osf=osf, pcap=pcap, StreamingInfo=osf_bindings.StreamingInfo)
    return _SDK


# ----------------------------------------------------------------------------------------- pcap framing


@dataclass
class PcapSummary:
    """What a walk over a pcap's record headers found: UDP datagrams by (port, payload size) and a cut."""

    datagrams: Counter
    truncated_at: tuple[int, int] | None  # (record number, byte offset) of a record cut short

    def describe(self) -> str:
        """``8448-byte datagrams ×192 to port 7502, ...`` (the five most common), for error messages."""
        if not self.datagrams:
            return "no UDP datagrams"
        common = self.datagrams.most_common(5)
        return ", ".join(f"{size}-byte datagrams ×{n} to port {port}" for (port, size), n in common)

    def looks_like_velodyne(self) -> bool:
        """Whether Velodyne data packets are among the datagrams (``velodyne_pcap.probe``'s rule)."""
        return any(size == VELODYNE_DATA_BYTES for _, size in self.datagrams)


def scan_pcap(path: Path, limit: int | None = None) -> PcapSummary:
    """Walk the record headers of a libpcap file (``limit`` records at most), counting its UDP datagrams;
    ValueError when it is no libpcap file."""
    datagrams: Counter = Counter()
    cut = None
    for item in read_capture(path, limit, payloads=False):
        if isinstance(item, Truncated):
            cut = (item.record - 1, item.offset)
        else:
            datagrams[(item.port, item.size)] += 1
    return PcapSummary(datagrams, cut)


# ------------------------------------------------------------------------------------------- metadata


def is_ouster_metadata(path: Path) -> bool:
    """Whether ``path`` is an Ouster sensor metadata JSON (legacy or current layout: beam angles in it)."""
    try:
        if not path.is_file() or path.stat().st_size > MAX_METADATA_BYTES:
            return False
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    if not isinstance(data, dict):
        return False
    return "beam_altitude_angles" in data or "beam_altitude_angles" in (data.get("beam_intrinsics") or {})


def find_metadata(pcap_path: Path) -> Path | None:
    """The metadata JSON of a pcap: ``<stem>.json``, else the Ouster JSON of its folder sharing the longest
    name prefix with the pcap (the SDK's rule), else the folder's only Ouster JSON; None if none is sure."""
    pcap_path = Path(pcap_path)
    same = pcap_path.with_suffix(".json")
    if is_ouster_metadata(same):
        return same
    candidates = sorted(p for p in pcap_path.parent.glob("*.json") if is_ouster_metadata(p))
    if len(candidates) == 1:
        return candidates[0]
    scores = {p: _common_prefix(p.name, pcap_path.name) for p in candidates}
    best = max(scores.values(), default=0)
    chosen = [p for p, score in scores.items() if score == best]
    return chosen[0] if best > 0 and len(chosen) == 1 else None


def _common_prefix(a: str, b: str) -> int:
    n = 0
    for x, y in zip(a, b, strict=False):
        if x != y:
            break
        n += 1
    return n


def _is_osf(path: Path) -> bool:
    try:
        with path.open("rb") as f:
            return OSF_MAGIC in f.read(16)
    except OSError:
        return False


# --------------------------------------------------------------------------------------------- reader


@register_source
class OusterSource(LogSource):
    """One Ouster capture: a ``.pcap`` with its metadata JSON, or a ``.osf`` file."""

    format = "ouster"
    uses_options = ("pose_file",)

    @classmethod
    def detect(cls, path: Path) -> bool:
        """An OSF file (its magic), or a pcap with an Ouster metadata JSON beside it that is no Velodyne
        capture."""
        path = Path(path)
        if not path.is_file():
            return False
        suffix = path.suffix.lower()
        if suffix == ".osf":
            return _is_osf(path)
        # what velodyne-pcap claims is never Ouster (one rule for both readers); an unreadable pcap with
        # Ouster metadata beside it is claimed, and fails when opened, naming it
        return (
            suffix == ".pcap" and find_metadata(path) is not None and probe_velodyne(path).kind != "velodyne"
        )

    @classmethod
    def claims(cls, path: Path) -> bool:
        """Every ``.osf`` (a damaged one fails when opened, never silently), and the pcaps ``detect`` sees."""
        path = Path(path)
        return (path.is_file() and path.suffix.lower() == ".osf") or cls.detect(path)

    @classmethod
    def find(cls, root: Path) -> list[Path]:
        """``root`` when claimed, else every claimed ``.pcap`` and ``.osf`` below it, sorted."""
        root = Path(root)
        if cls.claims(root):
            return [root]
        if not root.is_dir():
            return []
        return sorted(p for p in root.rglob("*") if p.suffix.lower() in SUFFIXES and cls.claims(p))

    @classmethod
    def unclaimed_reason(cls, path: Path) -> str | None:
        """Why ``--format ouster`` finds no capture at ``path`` (None: nothing particular to say)."""
        path = Path(path)
        if path.is_file() and path.suffix.lower() == ".pcap":
            if find_metadata(path) is None:
                return (
                    "no Ouster metadata JSON beside this pcap (looked for "
                    f"{path.with_suffix('.json').name} and the Ouster .json files of its folder)"
                )
            if probe_velodyne(path).kind == "velodyne":
                return (
                    "this pcap holds Velodyne packets (1206-byte datagrams to port 2368): "
                    "read it as velodyne-pcap"
                )
        return None

    def __init__(self, path: Path, options: SourceOptions | None = None) -> None:
        super().__init__(path, options)
        self._pcap: tuple[Any, PcapSummary] | None = None

    @property
    def is_osf(self) -> bool:
        """Whether this capture is an OSF file (else a pcap)."""
        return self.path.suffix.lower() == ".osf"

    @functools.cached_property
    def metadata_path(self) -> Path | None:
        """The pcap's metadata JSON (None for an OSF file)."""
        return None if self.is_osf else find_metadata(self.path)

    def identity(self) -> dict[str, object]:
        """The capture, its metadata JSON and the pose file."""
        identity = super().identity()
        for extra in (self.metadata_path, self.options.pose_file):
            if extra is not None:
                identity = identity_with_file(identity, Path(extra))
        return identity

    def __len__(self) -> int:
        if self.is_osf:
            return max(self._open_osf()[0].frames_num[0], 0)
        info = self._sensor_info()  # an upper bound from the file's size: no walk over the capture here
        size = ouster_sdk(self.path).core.PacketFormat.from_info(info).lidar_packet_size
        packets = self.path.stat().st_size // (size + UDP_FRAME_BYTES)
        per_scan = max(info.format.columns_per_frame // info.format.columns_per_packet, 1)
        return -(-packets // per_scan) + 1  # an upper bound: a scan cut at either end counts too

    # ------------------------------------------------------------------------------------ opening

    def _sensor_info(self) -> Any:
        """The pcap's metadata as an SDK ``SensorInfo``; ReaderError naming the JSON when unusable."""
        meta = self.metadata_path
        if meta is None:
            raise ReaderError(self.path, self.unclaimed_reason(self.path) or "no Ouster metadata JSON")
        sdk = ouster_sdk(self.path)
        try:
            return sdk.core.SensorInfo(meta.read_text())
        except (OSError, UnicodeDecodeError, RuntimeError, ValueError) as exc:
            raise ReaderError(meta, f"not usable Ouster metadata: {_one_line(exc)}") from None

    def _checked_pcap(self) -> tuple[Any, PcapSummary]:
        """(metadata, pcap summary), after checking that the capture holds this sensor's lidar packets
        (walked once per reader: ``__len__`` and ``read_frames`` share it)."""
        if self._pcap is None:
            self._pcap = self._check_pcap()
        return self._pcap

    def _check_pcap(self) -> tuple[Any, PcapSummary]:
        info = self._sensor_info()
        try:
            summary = scan_pcap(self.path)
        except OSError as exc:
            raise ReaderError(self.path, f"cannot read: {exc.strerror or exc}") from None
        except ValueError as exc:
            raise ReaderError(self.path, str(exc)) from None
        size = ouster_sdk(self.path).core.PacketFormat.from_info(info).lidar_packet_size
        if not any(s == size for (_, s) in summary.datagrams):
            velodyne = (
                " (a Velodyne capture: read it as velodyne-pcap)"
                if probe_velodyne(self.path).kind == "velodyne"
                else ""
            )
            raise ReaderError(
                self.path,
                f"no lidar packet of the sensor in {self.metadata_path}: it describes {_sensor(info)} "
                f"whose lidar packets are {size} bytes; the capture holds {summary.describe()}{velodyne}",
            )
        return info, summary

    def _open_osf(self) -> tuple[Any, list[str]]:
        """(the SDK's OSF source, the list its error handler appends warnings to)."""
        sdk = ouster_sdk(self.path)
        warnings: list[str] = []
        try:
            source = sdk.osf.OsfFrameSetSource(str(self.path), error_handler=lambda _, m: warnings.append(m))
        except (RuntimeError, ValueError) as exc:
            raise ReaderError(self.path, f"not a readable OSF file: {_one_line(exc)}") from None
        if not source.sensor_info or (warnings and "metadata" in warnings[0]):
            detail = "; ".join(dict.fromkeys(m.rstrip(".") for m in warnings)) or "no sensor in the file"
            raise ReaderError(self.path, f"truncated or damaged OSF (its metadata is lost): {detail}")
        if len(source.sensor_info) > 1:
            raise ReaderError(
                self.path, f"holds {len(source.sensor_info)} sensors; only single-sensor captures are read"
            )
        return source, warnings

    # ------------------------------------------------------------------------------------ reading

    def read_frames(self, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
        """One sweep per scan, in the capture's order; bad scans go to ``on_error``."""
        if self.is_osf:
            source, warnings = self._open_osf()
            scans = self._osf_scans(source, warnings, on_error)
        else:
            scans = self._pcap_scans(on_error)
        poses = self._pose_lines()
        if poses is None and self.options.poses == "auto":
            if not self.is_osf:
                raise ReaderError(self.path, f"a pcap holds no poses; {POSE_HINT}")
            if not self._osf_has_poses():
                raise ReaderError(
                    self.path, f"the OSF file holds no poses (every scan's is the identity); {POSE_HINT}"
                )
        return self._frames(scans, poses, on_error)

    def _pose_lines(self) -> list[np.ndarray | str] | None:
        """The ``--pose-file`` poses (or problems) by scan, None without one or with --poses identity/icp."""
        if self.options.poses != "auto" or self.options.pose_file is None:
            return None
        pose_path = Path(self.options.pose_file)
        if not pose_path.is_file():
            raise ReaderError(pose_path, f"no such pose file; {POSE_HINT}")
        return read_pose_file(pose_path)

    def _osf_has_poses(self) -> bool:
        """Whether any scan of the OSF file has a pose other than the identity (headers only decoded)."""
        sdk = ouster_sdk(self.path)
        source = sdk.osf.OsfFrameSetSource(str(self.path), field_names=[], error_handler=lambda *_: None)
        eye = np.eye(4)
        return any(
            scan is not None
            and not np.array_equal(scan.body_to_world, np.broadcast_to(eye, scan.body_to_world.shape))
            for frames in source
            for scan in frames
        )

    def _frames(
        self,
        scans: Iterator[tuple[int, Any]],
        poses: list[np.ndarray | str] | None,
        on_error: FrameErrorHandler,
    ) -> Iterator[Frame]:
        use_own = poses is None and self.options.poses == "auto"
        checked_spacing = self.is_osf
        lut = None  # built once per capture (about 30 ms for 1024 × 128), not per scan
        for index, scan in scans:
            try:
                column = middle_valid_column(scan)
                if column is None:
                    raise FrameError(self.path, "scan has no valid column", frame=index)
                if not checked_spacing:
                    self._check_column_spacing(scan)
                    checked_spacing = True
                t_ns = int(scan.timestamp[column])
                if use_own:
                    pose = scan.body_to_world[column] @ scan.sensor_info.sensor_to_body
                elif poses is not None:
                    pose = pose_of_frame(poses, index, self.path) @ scan.sensor_info.sensor_to_body
                else:
                    pose = np.eye(4)
                if lut is None or (lut.w, lut.h) != (scan.w, scan.h):
                    lut = ouster_sdk(self.path).core.XYZLut(scan.sensor_info)
                points = scan_points(lut, scan)
                if len(points) == 0:
                    raise FrameError(self.path, "scan has no return (every range is 0)", frame=index)
            except FrameError as err:
                on_error(err)
                continue
            yield Frame(t_ns=t_ns, points=points, sensor_pose=pose, index=index, source=str(self.path))

    def _check_column_spacing(self, scan: Any) -> None:
        """Refuse metadata of another mode: the columns per scan it gives, at its scan rate, must be as far
        apart in time as the capture's columns are (e.g. 512 columns at 10 Hz: 195 µs, not 98 µs)."""
        info = scan.sensor_info
        mode = info.config.lidar_mode
        valid = np.flatnonzero(scan.status & 1)
        if mode is None or len(valid) < 3:
            return
        steps = np.diff(scan.timestamp[valid].astype(np.int64)) / np.diff(valid)
        measured = float(np.median(steps))
        expected = 1e9 / mode.fps / info.format.columns_per_frame
        if measured > 0 and abs(measured / expected - 1) > COLUMN_SPACING_TOLERANCE:
            raise ReaderError(
                self.path,
                f"the metadata {self.metadata_path} describes {_sensor(info)}: columns "
                f"{expected / 1e3:.1f} µs apart, but the capture's columns are {measured / 1e3:.1f} µs apart "
                "(metadata of another sensor or mode)",
            )

    def _pcap_scans(self, on_error: FrameErrorHandler) -> Iterator[tuple[int, Any]]:
        """(index, scan) of a pcap; a scan cut short by a truncated file is named and dropped."""
        info, summary = self._checked_pcap()
        sdk = ouster_sdk(self.path)
        try:
            source = sdk.pcap.PcapFrameSetSource(str(self.path), meta=[str(self.metadata_path)])
        except (RuntimeError, ValueError) as exc:
            raise ReaderError(self.path, f"cannot open the capture: {_one_line(exc)}") from None
        index = -1
        pending = None
        for frames in source:
            scan = frames[0]
            if scan is None:
                continue
            if pending is not None:
                yield index, pending
            index, pending = index + 1, scan
        if index < 0 and source.id_error_count:
            raise ReaderError(
                self.path,
                f"its {source.id_error_count} lidar packets carry another initialization id than "
                f"{self.metadata_path} (metadata of another sensor or another power-up of it)",
            )
        if summary.truncated_at is not None:
            record, offset = summary.truncated_at
            cut = f"the capture is truncated: it ends inside packet record {record + 1} (byte {offset})"
            if pending is not None and not pending.complete():
                on_error(FrameError(self.path, f"{cut}, in this scan: dropped", frame=index))
                return
            if pending is not None:
                yield index, pending
            on_error(FrameError(self.path, f"{cut}, after the last scan", frame=index + 1))
        elif pending is not None:
            yield index, pending

    def _osf_scans(
        self, source: Any, warnings: list[str], on_error: FrameErrorHandler
    ) -> Iterator[tuple[int, Any]]:
        """(index, scan) of an OSF file; the scans of a damaged chunk are named from the file's index."""
        lost_in = self._osf_chunk_counts()
        expected = source.frames_num[0]
        index = 0
        seen = 0
        iterator = iter(source)
        while True:
            try:
                frames = next(iterator)
            except StopIteration:
                break
            except RuntimeError as exc:
                warnings.append(_one_line(exc))
                frames = None
            index = self._report_osf_damage(warnings, seen, index, lost_in, on_error)
            seen = len(warnings)
            if frames is None:
                break
            scan = frames[0]
            if scan is not None:
                yield index, scan
            index += 1
        index = self._report_osf_damage(warnings, seen, index, lost_in, on_error)
        if index < expected:
            on_error(
                FrameError(
                    self.path, f"{expected - index} of {expected} scans could not be read", frame=index
                )
            )

    def _report_osf_damage(
        self, warnings: list[str], seen: int, index: int, lost_in: dict[int, int], on_error: FrameErrorHandler
    ) -> int:
        """Report the warnings since ``seen`` (a damaged chunk: its scans, by the file's chunk index);
        the index of the next scan."""
        for message in warnings[seen:]:
            match = re.search(r"offset (\d+)", message)
            lost = lost_in.get(int(match.group(1)), 0) if match else 0
            held = f"; {lost} scan{'s' if lost != 1 else ''} lost" if lost else ""
            problem = f"damaged OSF chunk (bad CRC-32 or layout; the SDK says: {message}){held}"
            on_error(FrameError(self.path, problem, frame=index))
            index += lost
        return index

    def _osf_chunk_counts(self) -> dict[int, int]:
        """File offset of each chunk → how many lidar scans it holds (from the file's streaming index)."""
        sdk = ouster_sdk(self.path)
        try:
            reader = sdk.osf.Reader(str(self.path), error_handler=lambda *_: None)
            info = reader.meta_store.get(sdk.StreamingInfo)
            streams = {k for k, entry in reader.meta_store.items() if entry.type.endswith("LidarScanStream")}
        except (RuntimeError, ValueError):
            return {}
        if info is None:
            return {}
        return {int(o): int(c.message_count) for o, c in info.chunks_info if c.stream_id in streams}


def middle_valid_column(scan: Any) -> int | None:
    """The valid column nearest the scan's middle column (``w // 2``), None when no column is valid."""
    valid = np.flatnonzero(scan.status & 1)
    if len(valid) == 0:
        return None
    return int(valid[np.argmin(np.abs(valid - scan.w // 2))])


def scan_points(lut: Any, scan: Any) -> np.ndarray:
    """(N, 4) float32 x, y, z (sensor frame, metres, from the SDK's ``XYZLut`` of the scan's sensor) and
    reflectivity (else signal) of the first returns with range > 0 in valid columns, in the scan's
    (staggered) beam-major order."""
    xyz = lut(scan)
    ranges = scan.field("RANGE")
    valid = (ranges > 0) & ((scan.status & 1) == 1)[None, :]
    name = next((n for n in ("REFLECTIVITY", "SIGNAL", "NEAR_IR") if scan.has_field(n)), None)
    out = np.empty((int(valid.sum()), 4), dtype=np.float32)
    out[:, :3] = xyz[valid]
    out[:, 3] = scan.field(name)[valid] if name is not None else 0.0
    return out


def _sensor(info: Any) -> str:
    """``an OS-1-128 of 1024 columns × 128 beams (RNG15_RFL8_NIR8)`` for error messages."""
    fmt = info.format
    return (
        f"an {info.prod_line} of {fmt.columns_per_frame} columns × {fmt.pixels_per_column} beams "
        f"({fmt.udp_profile_lidar})"
    )


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__
