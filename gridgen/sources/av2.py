"""Argoverse 2 Sensor / LiDAR dataset logs, read with pyarrow (the ``av2`` package is not needed).

A log is one folder ``<log_id>/`` (e.g. ``sensor/val/<log_id>``) holding

- ``sensors/lidar/<timestamp_ns>.feather``: one sweep each (both VLP-32C stacked, as AV2 stores them),
  columns ``x, y, z`` (float16, ego-vehicle frame), ``intensity`` (uint8), ``laser_number``, ``offset_ns``;
- ``city_SE3_egovehicle.feather``: ego poses in the city frame (``timestamp_ns``, ``qw, qx, qy, qz``,
  ``tx_m, ty_m, tz_m``), at a higher rate than the sweeps;
- ``calibration/egovehicle_SE3_sensor.feather``: each sensor's pose on the vehicle (``sensor_name`` + the
  same seven numbers);
- ``annotations.feather`` (optional): cuboids (``track_uuid``, ``category``, ``length_m, width_m,
  height_m``, rotation and centre in the ego frame, ``timestamp_ns`` of their sweep, ``num_interior_pts``).

**The sensor frame** of a Frame is the ``up_lidar`` frame of ``egovehicle_SE3_sensor`` (1.6 m above the
road on AV2's cars, x forward): the points are moved into it from the ego frame, whose origin lies on the
ground at the rear axle, so that the ground settings (``empty_ground_z_m``, the MRF threshold) and the
ray-cast origin (the grid's sensor position, from ``sensor_pose``) are those of a roof LiDAR, as for KITTI.
``sensor_pose`` = ``city_SE3_egovehicle(t) · egovehicle_SE3_up_lidar``. The returns of the down lidar
(11 cm lower) are cast from the up lidar's origin too. Intensity stays AV2's 0-255.

**Times and poses**: a sweep's time is its file name. Its ego pose is the pose table's row of exactly that
time when there is one (AV2 logs record a pose at every sweep time: ``Av2Log.pose_at`` says which), else it
is interpolated (slerp, linear translation) between the neighbouring poses when they lie at most
``MAX_POSE_GAP_NS`` apart; a sweep outside the table or in a longer gap is a frame error.

**Boxes**: the cuboids of the sweep's timestamp (AV2 labels every 10 Hz sweep), moved into the sensor
frame; ``speed_mps`` is the horizontal distance the centre moves in the city frame between the neighbouring
annotations of the same ``track_uuid`` divided by their time difference (central differences, one-sided at
a track's ends; 0 for a single annotation or where a pose is missing); categories follow ``CATEGORIES``
and ``moving`` :func:`gridgen.frame.is_moving`.

**Errors**: a cut or unreadable sweep, or one whose pose is missing, is a frame error naming its file (the
other sweeps go on); a labelled sweep time between the first and the last sweep file with no file is a
missing sweep, named with the file it should be (labelled times outside that span are taken for a log cut
down to fewer sweeps and left out). A cut, missing or incomplete pose table (with ``--poses auto``),
calibration or annotation table fails the log with one line naming the file.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterator
from pathlib import Path

import numba
import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pyarrow.ipc

from gridgen.errors import FrameError, ReaderError
from gridgen.frame import Frame, empty_boxes, is_moving
from gridgen.geometry import (
    interpolate_transform,
    invert,
    quaternions_to_matrices,
)
from gridgen.sources import register_source
from gridgen.sources.base import (
    FrameErrorHandler,
    LogSource,
    files_identity,
    raise_error,
    rigid_transform_problem,
)
from gridgen.sources.points import check_regular_file
from gridgen.sources.waymo_geometry import track_id

LIDAR_DIR = Path("sensors") / "lidar"
POSES = "city_SE3_egovehicle.feather"
CALIBRATION = Path("calibration") / "egovehicle_SE3_sensor.feather"
ANNOTATIONS = "annotations.feather"
SENSOR_NAME = "up_lidar"
MAX_POSE_GAP_NS = 200_000_000
"""Longest gap between two ego poses a sweep time may be interpolated in (AV2 records them at ~100 Hz)."""

POSE_COLUMNS = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
SWEEP_COLUMNS = ("x", "y", "z", "intensity")
TEXT_COLUMNS = frozenset({"sensor_name", "track_uuid", "category"})
BOX_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m", *POSE_COLUMNS)

CATEGORIES: dict[str, bytes] = {
    "REGULAR_VEHICLE": b"car",
    "LARGE_VEHICLE": b"truck",
    "BOX_TRUCK": b"truck",
    "TRUCK": b"truck",
    "TRUCK_CAB": b"truck",
    "BUS": b"bus",
    "ARTICULATED_BUS": b"bus",
    "SCHOOL_BUS": b"bus",
    "RAILED_VEHICLE": b"tram",
    "VEHICULAR_TRAILER": b"misc",
    "PEDESTRIAN": b"pedestrian",
    "OFFICIAL_SIGNALER": b"pedestrian",
    "BICYCLIST": b"cyclist",
    "MOTORCYCLIST": b"cyclist",
    "WHEELED_RIDER": b"cyclist",
    "BICYCLE": b"bicycle",
    "MOTORCYCLE": b"motorcycle",
    "WHEELED_DEVICE": b"wheeled_device",
    "STROLLER": b"stroller",
    "WHEELCHAIR": b"wheelchair",
    "DOG": b"animal",
    "ANIMAL": b"animal",
    "BOLLARD": b"bollard",
    "CONSTRUCTION_CONE": b"cone",
    "CONSTRUCTION_BARREL": b"barrel",
    "SIGN": b"sign",
    "STOP_SIGN": b"sign",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN": b"sign",
    "MESSAGE_BOARD_TRAILER": b"sign",
    "TRAFFIC_LIGHT_TRAILER": b"sign",
}
"""AV2 annotation category → gridgen box category (vehicles as ``gridgen.frame.VEHICLE_CATEGORIES`` name
them); any other category is ``unknown``."""


def read_feather_table(path: Path, columns: tuple[str, ...], frame: int | None = None) -> pa.Table:
    """The ``columns`` of a Feather (Arrow IPC) file, the others left unread; a missing, cut or incomplete
    file raises ``FrameError`` (with ``frame``) or ``ReaderError`` naming it."""
    error = ReaderError if frame is None else FrameError
    try:
        if frame is not None:
            check_regular_file(path, frame)
        table = feather.read_table(path, columns=list(columns))
    except pa.ArrowInvalid as exc:  # a column it lacks (named from its schema, read only then), or damage
        names = _column_names(path)
        missing = [c for c in columns if names is not None and c not in names]
        if missing:
            raise error(path, f"missing columns {missing} (has {names})", frame=frame) from None
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise error(path, f"cannot read Feather table (cut or damaged file?): {text}", frame=frame) from None
    except FileNotFoundError:
        raise error(path, "file is missing", frame=frame) from None
    except (OSError, pa.ArrowException) as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise error(path, f"cannot read Feather table (cut or damaged file?): {text}", frame=frame) from None
    problem = column_problem(table)
    if problem is not None:
        raise error(path, problem, frame=frame)
    return table


def _column_names(path: Path) -> list[str] | None:
    """The column names in a Feather file's schema (None when even that cannot be read)."""
    try:
        with pa.memory_map(str(path)) as source:
            return pyarrow.ipc.open_file(source).schema.names
    except (OSError, pa.ArrowException):
        return None


def column_problem(table: pa.Table) -> str | None:
    """Why a table's columns cannot be used (a number column of another type, a missing timestamp)."""
    for field in table.schema:
        kind = field.type
        if field.name in TEXT_COLUMNS:
            continue
        if field.name == "timestamp_ns" and (
            not pa.types.is_integer(kind) or table.column(field.name).null_count
        ):
            return f"column timestamp_ns must hold integer nanoseconds in every row (type {kind})"
        if not (pa.types.is_integer(kind) or pa.types.is_floating(kind)):
            return f"column {field.name} holds {kind}, not numbers"
    return None


def numbers(table: pa.Table, name: str, dtype: type = np.float64) -> np.ndarray:
    """One column as a NumPy array of ``dtype`` (nulls as NaN for floats)."""
    column = table.column(name)
    if column.null_count and np.issubdtype(dtype, np.floating):
        column = column.fill_null(float("nan"))
    return np.asarray(column.to_numpy(), dtype=dtype)


def quaternion_matrices(table: pa.Table) -> np.ndarray:
    """(N, 4, 4) transforms of the rows' ``qw, qx, qy, qz, tx_m, ty_m, tz_m`` (quaternions normalised)."""
    q = np.stack([numbers(table, c) for c in ("qx", "qy", "qz", "qw")], axis=1)
    out = np.zeros((len(q), 4, 4))
    out[:, :3, :3] = quaternions_to_matrices(q)
    out[:, :3, 3] = np.stack([numbers(table, c) for c in ("tx_m", "ty_m", "tz_m")], axis=1)
    out[:, 3, 3] = 1.0
    return out


def read_ego_from_sensor(path: Path, sensor: str = SENSOR_NAME) -> np.ndarray:
    """``egovehicle_SE3_sensor`` of one sensor (4×4) from the calibration table; ReaderError if unusable."""
    table = read_feather_table(path, ("sensor_name", *POSE_COLUMNS))
    names = table.column("sensor_name").to_pylist()
    if sensor not in names:
        raise ReaderError(path, f"no {sensor!r} row (sensors: {', '.join(map(str, names))})")
    matrix = quaternion_matrices(table)[names.index(sensor)]
    problem = rigid_transform_problem(matrix)
    if problem is not None:
        raise ReaderError(path, f"the {sensor} pose {problem}")
    return matrix


class PoseTable:
    """The ego poses of a log by time: exact rows, or interpolated between neighbours (``at``)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        table = read_feather_table(path, ("timestamp_ns", *POSE_COLUMNS))
        times = numbers(table, "timestamp_ns", np.int64)
        matrices = quaternion_matrices(table)
        good = np.isfinite(matrices).all(axis=(1, 2))
        order = np.argsort(times[good], kind="stable")
        self.times = times[good][order]
        self.matrices = matrices[good][order]
        if len(self.times) == 0:
            raise ReaderError(path, "no usable ego pose (the table is empty or every row holds NaN)")

    def at(self, t_ns: int) -> tuple[np.ndarray, str] | str:
        """(city_SE3_egovehicle at ``t_ns``, ``"exact"`` or ``"interpolated"``), or why there is none."""
        i = int(np.searchsorted(self.times, t_ns))
        if i < len(self.times) and self.times[i] == t_ns:
            return self.matrices[i], "exact"
        if i == 0 or i == len(self.times):
            first, last = int(self.times[0]), int(self.times[-1])
            return f"no ego pose around this time (the poses cover {first} to {last} ns)"
        t0, t1 = int(self.times[i - 1]), int(self.times[i])
        if t1 - t0 > MAX_POSE_GAP_NS:
            return (
                f"no ego pose near this time (the neighbouring poses are {(t1 - t0) * 1e-9:.3f} s apart, "
                f"more than {MAX_POSE_GAP_NS * 1e-9:.3f} s)"
            )
        u = (t_ns - t0) / (t1 - t0)
        return interpolate_transform(self.matrices[i - 1], self.matrices[i], u), "interpolated"


class Annotations:
    """The cuboids of a log, grouped by sweep time, with each one's speed from its track."""

    def __init__(self, path: Path, poses: PoseTable | None) -> None:
        table = read_feather_table(path, BOX_COLUMNS)
        self.times = numbers(table, "timestamp_ns", np.int64)
        self.ego_from_box = quaternion_matrices(table)
        self.sizes = np.stack([numbers(table, c) for c in ("length_m", "width_m", "height_m")], axis=1)
        self.categories = np.array(
            [CATEGORIES.get(str(c), b"unknown") for c in table.column("category").to_pylist()], dtype="S16"
        )
        uuids, tracks = np.unique(
            np.array(table.column("track_uuid").to_pylist(), dtype=str), return_inverse=True
        )
        self.track_ids = np.array([track_id(str(u)) for u in uuids], dtype=np.int64)[tracks]
        self.speeds = track_speeds(self.times, tracks, self.ego_from_box[:, :3, 3], poses)
        pairs = zip(self.categories, self.speeds, strict=True)
        self.moving = np.array([is_moving(c, float(v)) for c, v in pairs], dtype=bool)
        self.finite = np.isfinite(self.ego_from_box).all(axis=(1, 2)) & np.isfinite(self.sizes).all(axis=1)
        order = np.argsort(self.times, kind="stable")
        cuts = np.flatnonzero(np.diff(self.times[order])) + 1
        self.rows = {int(self.times[g[0]]): g for g in np.split(order, cuts) if len(g)}

    def labelled_times(self) -> list[int]:
        """Every sweep time that has cuboids, sorted."""
        return sorted(self.rows)

    def boxes(self, t_ns: int, sensor_from_ego: np.ndarray) -> np.ndarray:
        """The cuboids of sweep ``t_ns`` as a ``BOX_DTYPE`` table in the sensor frame."""
        rows = self.rows.get(int(t_ns))
        if rows is None:
            return empty_boxes()
        rows = rows[self.finite[rows]]  # a cuboid with NaN in its pose or size is left out
        poses = sensor_from_ego @ self.ego_from_box[rows]
        boxes = empty_boxes(len(rows))
        boxes["track_id"] = self.track_ids[rows]
        boxes["category"] = self.categories[rows]
        boxes["x"], boxes["y"], boxes["z"] = poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3]
        boxes["length"], boxes["width"], boxes["height"] = self.sizes[rows].T
        boxes["yaw"] = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
        boxes["speed_mps"] = self.speeds[rows]
        boxes["moving"] = self.moving[rows]
        return boxes


def track_speeds(
    times: np.ndarray, tracks: np.ndarray, centres_ego: np.ndarray, poses: PoseTable | None
) -> np.ndarray:
    """Each annotation's horizontal speed (m/s) in the city frame from its track's neighbouring
    annotations (central differences, one-sided at the ends); 0 for a lone annotation or a missing pose.
    ``tracks``: an integer code per annotation, equal for the annotations of one track."""
    n = len(times)
    city = np.full((n, 3), np.nan)
    if poses is not None:
        for t in np.unique(times):
            found = poses.at(int(t))
            if isinstance(found, str):
                continue
            rows = times == t
            city[rows] = centres_ego[rows] @ found[0][:3, :3].T + found[0][:3, 3]
    order = np.lexsort((times, tracks))
    same_before = np.r_[False, tracks[order][1:] == tracks[order][:-1]]
    same_after = np.r_[tracks[order][:-1] == tracks[order][1:], False]
    k = np.arange(n)
    a = order[np.where(same_before, k - 1, k)]
    b = order[np.where(same_after, k + 1, k)]
    dt = (times[b] - times[a]).astype(np.float64) * 1e-9
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.hypot(city[b, 0] - city[a, 0], city[b, 1] - city[a, 1]) / dt
    speeds = np.zeros(n)
    speeds[order] = np.where((dt > 0) & np.isfinite(v), v, 0.0)
    return speeds


def read_sweep(path: Path, index: int, sensor_from_ego: np.ndarray) -> np.ndarray:
    """The finite points of one sweep file as (N, 4) float32 x, y, z, intensity in the sensor frame."""
    table = read_feather_table(path, SWEEP_COLUMNS, frame=index)
    try:
        columns = [table.column(c).cast(pa.float32()).to_numpy(zero_copy_only=False) for c in SWEEP_COLUMNS]
    except (pa.ArrowException, ValueError) as exc:
        raise FrameError(path, f"sweep columns are not numbers: {exc}", frame=index) from None
    if len(columns[0]) == 0:
        raise FrameError(path, "empty sweep (no points)", frame=index)
    points = np.empty((len(columns[0]), 4), dtype=np.float32)
    kept = transform_finite(*columns, np.ascontiguousarray(sensor_from_ego, dtype=np.float64), points)
    if kept == 0:
        raise FrameError(path, f"all {len(points)} points are NaN/Inf", frame=index)
    return points[:kept]


@numba.njit(cache=True, nogil=True)
def transform_finite(x, y, z, intensity, transform, out) -> int:
    """Rows of ``out``: each point with finite x, y, z moved by ``transform`` (in float64), in order; their
    count (one pass: the float16 columns widened by Arrow, no temporaries)."""
    kept = 0
    for i in range(len(x)):
        px, py, pz = np.float64(x[i]), np.float64(y[i]), np.float64(z[i])
        if not (np.isfinite(px) and np.isfinite(py) and np.isfinite(pz)):
            continue
        for r in range(3):
            out[kept, r] = (
                transform[r, 0] * px + transform[r, 1] * py + transform[r, 2] * pz + transform[r, 3]
            )
        out[kept, 3] = intensity[i]
        kept += 1
    return kept


@register_source
class Av2Log(LogSource):
    """One Argoverse 2 Sensor / LiDAR dataset log folder (``<log_id>/`` with ``sensors/lidar/``)."""

    format = "av2"

    def __init__(self, path: Path, options=None) -> None:
        super().__init__(path, options)
        self.lidar_dir = self.path / LIDAR_DIR
        found = sorted(p for p in self.lidar_dir.glob("*.feather"))
        self._misnamed = [p for p in found if not p.stem.isdigit()]
        self._sweeps = {int(p.stem): p for p in found if p.stem.isdigit()}
        if not self._sweeps:
            raise ReaderError(self.lidar_dir, "no <timestamp_ns>.feather sweeps")
        self.pose_kinds: dict[str, int] = {"exact": 0, "interpolated": 0}
        """How many sweeps of the last read took an exact or an interpolated ego pose."""

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A folder holding ``sensors/lidar``."""
        return Path(path).is_dir() and (Path(path) / LIDAR_DIR).is_dir()

    @classmethod
    def find(cls, root: Path) -> list[Path]:
        """Every log folder at or below ``root``, without descending into the logs themselves."""
        root = Path(root)
        if cls.detect(root):
            return [root]
        found: list[Path] = []
        for folder, subfolders, _ in os.walk(root):
            if cls.detect(Path(folder)):
                found.append(Path(folder))
                subfolders.clear()
        return sorted(found)

    def __len__(self) -> int:
        return len(self._sweeps)

    def identity(self) -> dict[str, object]:
        """The sweeps and the three tables (not the camera images a full log also holds)."""
        tables = [self.path / POSES, self.path / CALIBRATION, self.path / ANNOTATIONS]
        files = [*self._sweeps.values(), *self._misnamed, *(p for p in tables if p.is_file())]
        return files_identity(self.path, files)

    def pose_at(self, t_ns: int) -> tuple[np.ndarray, str] | str:
        """The log's ``city_SE3_egovehicle`` at ``t_ns`` and whether it is ``exact`` or ``interpolated``
        (or why there is none)."""
        return self._pose_table.at(t_ns)

    @functools.cached_property
    def _pose_table(self) -> PoseTable:
        return PoseTable(self.path / POSES)

    def sweep_times(self, annotations: Annotations | None) -> list[int]:
        """The sweep files' times plus the labelled times between the first and last file (missing sweeps)."""
        times = set(self._sweeps)
        if annotations is not None:
            lo, hi = min(times), max(times)
            times.update(t for t in annotations.labelled_times() if lo <= t <= hi)
        return sorted(times)

    def read_frames(self, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
        """Sweeps in time order in the ``up_lidar`` frame, with their cuboids; bad ones go to ``on_error``."""
        ego_from_sensor = read_ego_from_sensor(self.path / CALIBRATION)
        sensor_from_ego = invert(ego_from_sensor)
        poses = self._poses()
        annotations = (
            Annotations(self.path / ANNOTATIONS, poses) if (self.path / ANNOTATIONS).is_file() else None
        )
        use_poses = self.options.poses == "auto"
        self.pose_kinds = {"exact": 0, "interpolated": 0}
        for path in self._misnamed:
            on_error(FrameError(path, "file name is not a timestamp in nanoseconds"))
        for index, t_ns in enumerate(self.sweep_times(annotations)):
            path = self._sweeps.get(t_ns, self.lidar_dir / f"{t_ns}.feather")
            try:
                if t_ns not in self._sweeps:
                    raise FrameError(path, "sweep file is missing (annotations.feather labels it)", index)
                pose = self._sensor_pose(poses, t_ns, path, index) if use_poses else np.eye(4)
                points = read_sweep(path, index, sensor_from_ego)
            except FrameError as err:
                on_error(err)
                continue
            boxes = annotations.boxes(t_ns, sensor_from_ego) if annotations is not None else empty_boxes()
            if use_poses:
                pose = pose @ ego_from_sensor
            yield Frame(
                t_ns=t_ns, points=points, sensor_pose=pose, boxes=boxes, index=index, source=str(path)
            )

    def _poses(self) -> PoseTable | None:
        """The ego poses: required with ``--poses auto``; otherwise used for box speeds when readable."""
        path = self.path / POSES
        if self.options.poses == "auto":
            if not path.is_file():
                raise ReaderError(path, "no ego pose table; pass --poses identity or --poses icp")
            return PoseTable(path)
        try:
            return PoseTable(path) if path.is_file() else None
        except ReaderError:
            return None

    def _sensor_pose(self, poses: PoseTable, t_ns: int, path: Path, index: int) -> np.ndarray:
        found = poses.at(t_ns)
        if isinstance(found, str):
            raise FrameError(path, f"{found} in {POSES}", frame=index)
        self.pose_kinds[found[1]] += 1
        return found[0]


__all__ = ["CATEGORIES", "MAX_POSE_GAP_NS", "SENSOR_NAME", "Av2Log", "PoseTable", "read_ego_from_sensor"]
