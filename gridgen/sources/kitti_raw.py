"""KITTI raw synced drives: velodyne sweeps, OXTS poses, timestamps and tracklets.

A drive is ``<date>/<date>_drive_<NNNN>_sync/`` with ``velodyne_points/data/*.bin`` (float32 x, y, z,
reflectance), ``velodyne_points/timestamps.txt``, ``oxts/data/*.txt`` (30 OXTS fields a line) and optionally
``tracklet_labels.xml``; ``<date>/calib_imu_to_velo.txt`` holds the IMU→velodyne calibration. Poses follow
pykitti: Mercator projection with the scale from the first latitude (R = 6378137 m), rotation
Rz(yaw)·Ry(pitch)·Rx(roll), translations relative to the first packet.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from gridgen.errors import FrameError, ReaderError
from gridgen.frame import BOX_DTYPE, Frame, empty_boxes, is_moving
from gridgen.sources import register_source
from gridgen.sources.base import (
    ESTIMATE_HINT,
    FrameErrorHandler,
    LogSource,
    check_time_ns,
    identity_with_file,
    raise_error,
    rigid_transform_problem,
)
from gridgen.sources.kitti_text import EARTH_RADIUS_M
from gridgen.sources.kitti_tracklets import Tracklet, read_tracklets
from gridgen.sources.points import read_velodyne_bin

N_OXTS_FIELDS = 30


def parse_timestamp_ns(text: str) -> int:
    """'2011-09-26 13:02:25.964389445' → nanoseconds since the epoch (UTC), keeping all nine digits."""
    text = text.strip()
    stamp, _, frac = text.partition(".")
    base = _dt.datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S").replace(tzinfo=_dt.timezone.utc)
    return int(base.timestamp()) * 1_000_000_000 + int((frac + "000000000")[:9])


def read_calibration(path: Path) -> dict[str, np.ndarray]:
    """A KITTI calibration file: 'KEY: numbers' lines → float arrays (non-numeric lines kept out)."""
    values: dict[str, np.ndarray] = {}
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ReaderError(path, "calibration file is not text") from None
    for line in text.splitlines():
        key, sep, rest = line.partition(":")
        if not sep:
            continue
        try:
            values[key.strip()] = np.array([float(x) for x in rest.split()])
        except ValueError:
            continue
    return values


def imu_to_velo(calib_path: Path) -> np.ndarray:
    """T_velo_imu (4×4) from ``calib_imu_to_velo.txt``."""
    if not calib_path.exists():
        raise ReaderError(calib_path, "calibration file is missing (it places the velodyne on the vehicle)")
    calib = read_calibration(calib_path)
    if "R" not in calib or "T" not in calib or calib["R"].size != 9 or calib["T"].size != 3:
        raise ReaderError(calib_path, "expected 'R:' (9 numbers) and 'T:' (3 numbers) lines")
    transform = np.eye(4)
    transform[:3, :3] = calib["R"].reshape(3, 3)
    transform[:3, 3] = calib["T"]
    problem = rigid_transform_problem(transform)
    if problem is not None:
        raise ReaderError(calib_path, f"the IMU-to-velodyne calibration (R, T) {problem}")
    return transform


def oxts_pose(fields: np.ndarray, scale: float) -> np.ndarray:
    """T_world_imu (4×4) of one OXTS packet, unshifted (pykitti's Mercator projection)."""
    lat, lon, alt, roll, pitch, yaw = fields[:6]
    tx = scale * lon * np.pi * EARTH_RADIUS_M / 180.0
    ty = scale * EARTH_RADIUS_M * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = rz @ ry @ rx
    pose[:3, 3] = (tx, ty, alt)
    return pose


def read_oxts_fields(path: Path, index: int) -> np.ndarray:
    """The 30 numbers of one OXTS file; a missing or unparsable file raises FrameError."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FrameError(path, "OXTS file is missing", index) from None
    except UnicodeDecodeError:
        raise FrameError(path, "OXTS file is not text", index) from None
    try:
        fields = np.array([float(x) for x in text.split()], dtype=np.float64)
    except ValueError as exc:
        raise FrameError(path, f"unparsable OXTS line: {exc}", index) from None
    if fields.size != N_OXTS_FIELDS or not np.isfinite(fields[:6]).all():
        raise FrameError(path, f"expected {N_OXTS_FIELDS} finite OXTS fields, got {fields.size}", index)
    lat, lon = fields[0], fields[1]
    if not -90.0 < lat < 90.0:
        raise FrameError(path, f"latitude {lat:g} is outside (-90, 90): no Mercator position", index)
    if not -180.0 <= lon <= 180.0:
        raise FrameError(path, f"longitude {lon:g} is outside [-180, 180]", index)
    return fields


@register_source
class KittiRawDrive(LogSource):
    """One KITTI raw synced drive."""

    uses_options = ("nominal_rate_hz", "allow_nominal_time")

    format = "kitti-raw"
    pattern = "*"  # a drive is any folder holding velodyne_points/data, whatever its name

    def __init__(self, path: Path, options=None) -> None:
        super().__init__(path, options)
        self._velo_dir = self.path / "velodyne_points" / "data"
        found = sorted(self._velo_dir.glob("*.bin"))
        self._bins = [p for p in found if p.stem.isdigit()]
        self._misnamed = [p for p in found if not p.stem.isdigit()]
        if not self._bins:
            raise ReaderError(self.path, "no velodyne_points/data/*.bin sweeps")
        self._oxts_dir = self.path / "oxts" / "data"
        if self.options.poses == "auto" and not self._oxts_dir.is_dir():
            raise ReaderError(
                self.path,
                "drive has no oxts/ folder, so it has no poses; download the drive's oxts data, or pass "
                f"--poses identity (no ego-motion) or {ESTIMATE_HINT}",
            )

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A folder holding ``velodyne_points/data``."""
        return (path / "velodyne_points" / "data").is_dir()

    def __len__(self) -> int:
        return len(self._bins)

    @property
    def calib_path(self) -> Path:
        return self.path.parent / "calib_imu_to_velo.txt"

    def _timestamps(self) -> list[int] | None:
        path = self.path / "velodyne_points" / "timestamps.txt"
        if not path.exists():
            if self.options.allow_nominal_time:
                return None
            raise ReaderError(
                path, "missing; pass --nominal-rate to number the sweeps at a fixed rate instead"
            )
        stamps: list[int] = []
        for line in path.read_bytes().decode("utf-8", errors="replace").splitlines():
            if not line.strip():
                continue
            try:
                stamps.append(parse_timestamp_ns(line))
            except ValueError:
                stamps.append(-1)
        return stamps

    def read_frames(self, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
        poses = self._poses()
        times = self._times()
        boxes = self._boxes(poses, times)
        for path in self._misnamed:
            on_error(FrameError(path, "file name is not a frame number (expected e.g. 0000000000.bin)"))
        for index, bin_path in enumerate(self._bins):
            frame_no = int(bin_path.stem)
            try:
                t_ns = times[frame_no]
                if isinstance(t_ns, FrameError):
                    raise t_ns
                t_ns = check_time_ns(t_ns, bin_path, index)
                pose = poses[frame_no]
                if isinstance(pose, FrameError):
                    raise pose
                points = read_velodyne_bin(bin_path, index)
            except FrameError as err:
                on_error(err)
                continue
            yield Frame(
                t_ns=t_ns,
                points=points,
                sensor_pose=pose,
                boxes=boxes.get(frame_no, empty_boxes()),
                index=index,
                source=str(bin_path),
            )

    def _times(self) -> dict[int, int | FrameError]:
        """Timestamp of every sweep by frame number (nominal when allowed and the file is absent)."""
        stamps = self._timestamps()
        period_ns = int(round(1e9 / self.options.nominal_rate_hz))
        times: dict[int, int | FrameError] = {}
        for index, bin_path in enumerate(self._bins):
            frame_no = int(bin_path.stem)
            if stamps is None:
                times[frame_no] = frame_no * period_ns
            elif frame_no >= len(stamps) or stamps[frame_no] < 0:
                times[frame_no] = FrameError(bin_path, "no valid timestamp for this sweep", index)
            else:
                times[frame_no] = stamps[frame_no]
        return times

    def identity(self) -> dict[str, object]:
        """The drive's files plus the calibration beside it, which shapes every pose."""
        return identity_with_file(super().identity(), self.calib_path)

    def _poses(self) -> dict[int, np.ndarray | FrameError]:
        """Sensor pose of every sweep: from OXTS with ``poses="auto"``, else the identity."""
        if self.options.poses != "auto":
            return {int(b.stem): np.eye(4) for b in self._bins}
        return self._oxts_poses()

    def _oxts_poses(self) -> dict[int, np.ndarray | FrameError]:
        """Sensor pose of every sweep from OXTS (the files are small: read them all up front)."""
        imu_from_velo = np.linalg.inv(imu_to_velo(self.calib_path))
        poses: dict[int, np.ndarray | FrameError] = {}
        scale = origin = None
        for index, bin_path in enumerate(self._bins):
            frame_no = int(bin_path.stem)
            try:
                fields = read_oxts_fields(self._oxts_dir / f"{bin_path.stem}.txt", index)
            except FrameError as err:
                poses[frame_no] = err
                continue
            if scale is None:
                scale = np.cos(fields[0] * np.pi / 180.0)
            imu_pose = oxts_pose(fields, scale)
            if origin is None:
                origin = imu_pose[:3, 3].copy()
            imu_pose[:3, 3] -= origin
            poses[frame_no] = imu_pose @ imu_from_velo
        return poses

    def _boxes(self, poses: dict, times: dict) -> dict[int, np.ndarray]:
        """Boxes by frame; speeds need world poses, so without ``poses="auto"`` they come from OXTS when
        the drive has it, and are 0 (never "moving") when it has not."""
        path = self.path / "tracklet_labels.xml"
        if not path.exists():
            return {}
        if self.options.poses != "auto":
            try:
                poses = self._oxts_poses() if self._oxts_dir.is_dir() else {}
            except ReaderError:
                poses = {}
        good_poses = {k: v for k, v in poses.items() if isinstance(v, np.ndarray)}
        good_times = {k: v for k, v in times.items() if isinstance(v, int)}
        return boxes_by_frame(read_tracklets(path), good_poses, good_times)


def boxes_by_frame(
    tracklets: list[Tracklet], poses: dict[int, np.ndarray], times_ns: dict[int, int]
) -> dict[int, np.ndarray]:
    """Tracklets → one BOX_DTYPE table per frame (velodyne frame), speeds from consecutive world positions.

    A box's speed is the distance its centre moves in the world frame between its neighbouring frames
    divided by their time difference (central differences, one-sided at the ends), so ego motion does
    not count; where a pose or time is missing the speed is 0. ``moving`` follows :func:`is_moving`.
    """
    per_frame: dict[int, list[np.ndarray]] = {}
    for track in tracklets:
        table = _track_boxes(track, poses, times_ns)
        for frame_no, row in zip(track.frames, table, strict=True):
            per_frame.setdefault(frame_no, []).append(row)
    return {frame_no: np.array(rows, dtype=BOX_DTYPE) for frame_no, rows in per_frame.items()}


def _track_boxes(track: Tracklet, poses: dict[int, np.ndarray], times_ns: dict[int, int]) -> np.ndarray:
    """One track's boxes, one row per frame of the track."""
    frames = np.asarray(track.frames)
    n = len(frames)
    known = np.array([f in poses and f in times_ns for f in frames])
    centres = np.full((n, 3), np.nan)
    stamps = np.full(n, np.nan)
    for k in np.flatnonzero(known):
        pose = poses[frames[k]]
        centres[k] = pose[:3, :3] @ track.poses[k, :3] + pose[:3, 3]
        stamps[k] = times_ns[frames[k]] * 1e-9
    a = np.maximum(np.arange(n) - 1, 0)
    b = np.minimum(np.arange(n) + 1, n - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        speed = np.linalg.norm(centres[b, :2] - centres[a, :2], axis=1) / (stamps[b] - stamps[a])
    speed = np.where(np.isfinite(speed) & (b != a), speed, 0.0)
    table = np.zeros(n, dtype=BOX_DTYPE)
    category = track.category.lower().encode()
    table["track_id"], table["category"] = track.track_id, category
    table["x"], table["y"] = track.poses[:, 0], track.poses[:, 1]
    table["z"] = track.poses[:, 2] + track.height / 2
    table["length"], table["width"], table["height"] = track.length, track.width, track.height
    table["yaw"], table["speed_mps"] = track.poses[:, 5], speed
    table["moving"] = [is_moving(category, v) for v in speed]
    return table
