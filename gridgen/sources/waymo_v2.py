"""Waymo Open Dataset v2: one segment's Parquet components, read with pyarrow (no TensorFlow).

Layout: ``<root>/<component>/<segment>.parquet`` with the components ``lidar`` (range images),
``lidar_calibration`` (extrinsics, beam inclinations), ``vehicle_pose``, ``lidar_box`` and, when
present, ``lidar_pose`` (the TOP lidar's per-pixel vehicle poses, used to undo its rolling shutter).
Columns are named as the v2 schema flattens them (``key.frame_timestamp_micros``,
``[LiDARComponent].range_image_return1.values`` …).

The sweep's sensor frame is the TOP lidar's frame (its height above the ground is what the ground
settings assume); points of the other lidars and the boxes (vehicle frame in the dataset) are moved
into it, and ``sensor_pose`` is ``world_from_vehicle · vehicle_from_top``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gridgen.errors import FrameError, ReaderError
from gridgen.frame import Frame, empty_boxes
from gridgen.geometry import invert
from gridgen.sources import register_source
from gridgen.sources.base import (
    ESTIMATE_HINT,
    FrameErrorHandler,
    LogSource,
    check_time_ns,
    files_identity,
    raise_error,
)
from gridgen.sources.waymo_geometry import (
    LASER_IDS,
    LASER_NAMES,
    TOP,
    LaserCalibration,
    boxes_to_sensor,
    range_image_to_points,
)

COMPONENTS = ("lidar", "lidar_calibration", "vehicle_pose", "lidar_box", "lidar_pose")
KEY_TIME = "key.frame_timestamp_micros"
KEY_LASER = "key.laser_name"
KEY_OBJECT = "key.laser_object_id"
LIDAR = "[LiDARComponent]"
CALIB = "[LiDARCalibrationComponent]"
POSE = "[VehiclePoseComponent]"
BOX = "[LiDARBoxComponent]"
POSE_IMAGE = "[LiDARPoseComponent]"


def read_vehicle_poses(path: Path) -> dict[int, np.ndarray]:
    """``vehicle_pose`` component: frame timestamp (µs) → 4×4 world-from-vehicle transform."""
    table = _read_table(path, None)
    _require_columns(table, [KEY_TIME, f"{POSE}.world_from_vehicle.transform"], path)
    times = table.column(KEY_TIME).to_numpy()
    matrices = _fixed_list_matrix(table, f"{POSE}.world_from_vehicle.transform", 16, path)
    return {int(t): m.reshape(4, 4) for t, m in zip(times, matrices, strict=True)}


def read_lidar_calibration(path: Path) -> dict[int, LaserCalibration]:
    """``lidar_calibration`` component: laser name number → its calibration."""
    table = _read_table(path, None)
    need = [
        KEY_LASER,
        f"{CALIB}.extrinsic.transform",
        f"{CALIB}.beam_inclination.min",
        f"{CALIB}.beam_inclination.max",
    ]
    _require_columns(table, need, path)
    extrinsics = _fixed_list_matrix(table, need[1], 16, path)
    values_column = f"{CALIB}.beam_inclination.values"
    values = (
        table.column(values_column).to_pylist()
        if values_column in table.column_names
        else [None] * len(table)
    )
    out: dict[int, LaserCalibration] = {}
    for laser, extrinsic, low, high, inc in zip(
        table.column(KEY_LASER).to_pylist(),
        extrinsics,
        table.column(need[2]).to_pylist(),
        table.column(need[3]).to_pylist(),
        values,
        strict=True,
    ):
        out[int(laser)] = LaserCalibration(
            extrinsic=extrinsic.reshape(4, 4),
            inclination_min=float(low),
            inclination_max=float(high),
            inclinations=None if not inc else np.asarray(inc, dtype=np.float64),
        )
    return out


def _read_table(path: Path, columns: list[str] | None) -> pa.Table:
    try:
        table = pq.read_table(path, columns=columns)
    except (OSError, pa.ArrowException, KeyError) as exc:
        raise ReaderError(path, f"cannot read Parquet component: {exc}") from None
    return table


def _require_columns(table: pa.Table, names: list[str], path: Path) -> None:
    missing = [n for n in names if n not in table.column_names]
    if missing:
        raise ReaderError(path, f"missing v2 columns {missing}")


def _fixed_list_matrix(table: pa.Table, name: str, size: int, path: Path) -> np.ndarray:
    """A list column of ``size`` numbers per row as an (N, size) float64 array."""
    rows = table.column(name).to_pylist()
    try:
        return np.array(rows, dtype=np.float64).reshape(len(rows), size)
    except (ValueError, TypeError):
        raise ReaderError(path, f"column {name} does not hold {size} numbers in every row") from None


@register_source
class WaymoV2Source(LogSource):
    """One Waymo v2 segment; ``path`` is its ``lidar/<segment>.parquet``."""

    uses_options = ("lidars", "returns")

    format = "waymo-v2"
    pattern = "*.parquet"

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A ``.parquet`` file in a folder named ``lidar`` with a ``lidar_calibration`` folder beside it."""
        path = Path(path)
        return (
            path.is_file()
            and path.suffix == ".parquet"
            and path.parent.name == "lidar"
            and (path.parent.parent / "lidar_calibration").is_dir()
        )

    @classmethod
    def find(cls, root: Path) -> list[Path]:
        """Every segment at or below ``root`` (a dataset root, a component folder or a component file).

        Its own, on top of the default: a file or folder of another component names the ``lidar`` files
        beside it, which no pattern below ``root`` reaches."""
        root = Path(root)
        if root.is_dir() and root.name in COMPONENTS:
            return sorted({p for f in root.glob("*.parquet") for p in cls.find(f)})
        if root.is_file() and root.parent.name in COMPONENTS:
            root = root.parent.parent / "lidar" / root.name
        return super().find(root)

    @property
    def segment(self) -> str:
        """The segment name (``<segment>.parquet`` in each component folder)."""
        return self.path.stem

    def component(self, name: str) -> Path:
        """Path of this segment's file of component ``name``."""
        return self.path.parent.parent / name / self.path.name

    def identity(self) -> dict[str, object]:
        """Sizes and modification times of every component file of this segment."""
        files = [self.component(c) for c in COMPONENTS if self.component(c).is_file()]
        return files_identity(self.path, files)

    def wanted_lasers(self) -> set[int]:
        """Laser name numbers to merge (``options.lidars``; all five when empty)."""
        if not self.options.lidars:
            return set(LASER_NAMES)
        out = set()
        for name in self.options.lidars:
            key = name.upper()
            if key not in LASER_IDS:
                raise ReaderError(self.path, f"unknown Waymo lidar {name!r}; known: {', '.join(LASER_IDS)}")
            out.add(LASER_IDS[key])
        return out

    def __len__(self) -> int:
        try:
            times = pq.read_table(self.path, columns=[KEY_TIME]).column(KEY_TIME).to_numpy()
        except (OSError, pa.ArrowException) as exc:
            raise ReaderError(self.path, f"cannot read lidar component: {exc}") from None
        return len(np.unique(times))

    def read_frames(self, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
        """Sweeps in time order: every wanted lidar merged, in the TOP lidar's frame."""
        lidar = LaserRows(self.path)
        pixel_poses = (
            LaserRows(self.component("lidar_pose")) if self.component("lidar_pose").is_file() else None
        )
        calib_path = self.component("lidar_calibration")
        if not calib_path.is_file():
            raise ReaderError(calib_path, "no lidar_calibration component for this segment")
        calibrations = read_lidar_calibration(calib_path)
        pose_path = self.component("vehicle_pose")
        if self.options.poses == "auto" and not pose_path.is_file():
            raise ReaderError(
                pose_path, f"no vehicle_pose component; pass --poses identity or {ESTIMATE_HINT}"
            )
        # the frame poses also serve to undo the TOP lidar's rolling shutter, whatever the pose mode
        vehicle_poses = read_vehicle_poses(pose_path) if pose_path.is_file() else {}
        reading = _SegmentReading(
            self, lidar, pixel_poses, calibrations, vehicle_poses, self._boxes(), self.wanted_lasers()
        )
        frames = reading.frames(on_error)
        return frames

    def _boxes(self) -> dict[int, tuple] | None:
        """Per frame timestamp: (centers, sizes, headings, speeds, types, ids) in the vehicle frame."""
        path = self.component("lidar_box")
        if not path.is_file():
            return None
        table = _read_table(path, None)
        cols = (
            [KEY_TIME, KEY_OBJECT, f"{BOX}.type"]
            + [f"{BOX}.box.{part}.{axis}" for part in ("center", "size") for axis in "xyz"]
            + [f"{BOX}.box.heading"]
        )
        _require_columns(table, cols, path)
        times = table.column(KEY_TIME).to_numpy()

        def number(name: str) -> np.ndarray:
            if name not in table.column_names:
                return np.zeros(len(times))
            return table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)

        centers = np.stack([number(f"{BOX}.box.center.{a}") for a in "xyz"], axis=1)
        sizes = np.stack([number(f"{BOX}.box.size.{a}") for a in "xyz"], axis=1)
        headings = number(f"{BOX}.box.heading")
        speeds = np.stack([number(f"{BOX}.speed.{a}") for a in "xyz"], axis=1)
        types = table.column(f"{BOX}.type").to_numpy()
        ids = table.column(KEY_OBJECT).to_pylist()
        out: dict[int, tuple] = {}
        for t in np.unique(times):
            rows = np.flatnonzero(times == t)
            out[int(t)] = (
                centers[rows],
                sizes[rows],
                headings[rows],
                speeds[rows],
                types[rows],
                [ids[i] for i in rows],
            )
        return out


class LaserRows:
    """Random access to the rows of a per-(frame, laser) component file, one row group in memory."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.file = pq.ParquetFile(path)
            keys = self.file.read(columns=[KEY_TIME, KEY_LASER])
        except (OSError, pa.ArrowException, KeyError) as exc:
            raise ReaderError(path, f"cannot read component: {exc}") from None
        sizes = [self.file.metadata.row_group(i).num_rows for i in range(self.file.num_row_groups)]
        groups = np.repeat(np.arange(len(sizes)), sizes)
        rows = np.concatenate([np.arange(n) for n in sizes]) if sizes else np.zeros(0, int)
        times = keys.column(KEY_TIME).to_numpy()
        lasers = keys.column(KEY_LASER).to_numpy()
        self.where = {
            (int(t), int(laser)): (int(g), int(r))
            for t, laser, g, r in zip(times, lasers, groups, rows, strict=True)
        }
        self._group: tuple[int, tuple[str, ...], pa.Table] | None = None

    def times(self) -> list[int]:
        """Frame timestamps present, sorted."""
        return sorted({t for t, _ in self.where})

    def lasers(self, t_us: int) -> list[int]:
        """Lasers with a row at frame ``t_us``, sorted."""
        return sorted(laser for t, laser in self.where if t == t_us)

    def row(self, t_us: int, laser: int, columns: list[str], frame: int) -> tuple[pa.Table, int] | None:
        """(row group table, row) of (``t_us``, ``laser``), or None when the file has no such row."""
        if (t_us, laser) not in self.where:
            return None
        group, row = self.where[(t_us, laser)]
        if self._group is None or self._group[:2] != (group, tuple(columns)):
            try:
                self._group = (group, tuple(columns), self.file.read_row_group(group, columns=columns))
            except (OSError, pa.ArrowException, KeyError) as exc:
                raise FrameError(self.path, f"cannot read row group {group}: {exc}", frame=frame) from None
        return self._group[2], row


class _SegmentReading:
    """One pass over a v2 segment: its components loaded, frames produced in time order."""

    def __init__(self, source, lidar, pixel_poses, calibrations, vehicle_poses, boxes, lasers) -> None:
        self.source = source
        self.path = source.path
        self.lidar = lidar
        self.pixel_poses = pixel_poses
        self.calibrations = calibrations
        self.vehicle_poses = vehicle_poses
        self.boxes = boxes
        self.lasers = lasers
        self.returns = ("1", "2") if source.options.returns == "both" else ("1",)
        self.use_poses = source.options.poses == "auto"
        top = calibrations.get(TOP)
        self.vehicle_from_sensor = top.extrinsic if top is not None else np.eye(4)
        self.sensor_from_vehicle = invert(self.vehicle_from_sensor)
        self.columns = [KEY_LASER] + [
            f"{LIDAR}.range_image_return{r}.{part}" for r in self.returns for part in ("values", "shape")
        ]

    def frames(self, on_error: FrameErrorHandler) -> Iterator[Frame]:
        """Sweeps in time order; bad frames go to ``on_error``."""
        for frame_index, t_us in enumerate(self.lidar.times()):
            try:
                frame = self._frame(t_us, frame_index)
            except FrameError as err:
                on_error(err)
                continue
            yield frame

    def _frame(self, t_us: int, frame_index: int) -> Frame:
        frame_pose = self.vehicle_poses.get(t_us)
        if self.use_poses and frame_pose is None:
            raise FrameError(self.path, f"no vehicle_pose row for timestamp {t_us} µs", frame=frame_index)
        parts = [
            self._laser_points(t_us, laser, frame_pose, frame_index)
            for laser in self.lidar.lasers(t_us)
            if laser in self.lasers
        ]
        points = np.concatenate(parts) if parts else np.zeros((0, 4), np.float32)
        if len(points) == 0:
            raise FrameError(self.path, "no lidar returns in this frame", frame=frame_index)
        keep = np.isfinite(points).all(axis=1)
        if not keep.any():
            raise FrameError(self.path, f"all {len(points)} points are NaN/Inf", frame=frame_index)
        boxes = empty_boxes()
        if self.boxes is not None and t_us in self.boxes:
            boxes = boxes_to_sensor(*self.boxes[t_us], sensor_from_vehicle=self.sensor_from_vehicle)
        pose = frame_pose @ self.vehicle_from_sensor if self.use_poses else np.eye(4)
        return Frame(
            t_ns=check_time_ns(int(t_us) * 1000, self.path, frame_index),
            points=points if keep.all() else points[keep],
            sensor_pose=pose,
            boxes=boxes,
            index=frame_index,
            source=f"{self.path}@{t_us}",
        )

    def _laser_points(self, t_us: int, laser: int, frame_pose, frame_index: int) -> np.ndarray:
        name = LASER_NAMES.get(laser, str(laser))
        if laser not in self.calibrations:
            raise FrameError(self.path, f"no calibration for lidar {name}", frame=frame_index)
        table, row = self.lidar.row(t_us, laser, self.columns, frame_index)
        pixel_pose = self._pixel_pose(t_us, laser, frame_index) if frame_pose is not None else None
        parts = []
        for ret in self.returns:
            image = _range_image(table, row, LIDAR, f"range_image_return{ret}", self.path, frame_index)
            if image is None:
                continue
            try:
                parts.append(
                    range_image_to_points(
                        image, self.calibrations[laser], self.sensor_from_vehicle, pixel_pose, frame_pose
                    )
                )
            except ValueError as exc:
                raise FrameError(self.path, f"lidar {name}: {exc}", frame=frame_index) from None
        return np.concatenate(parts) if parts else np.zeros((0, 4), np.float32)

    def _pixel_pose(self, t_us: int, laser: int, frame_index: int) -> np.ndarray | None:
        """The per-pixel vehicle poses of this laser's range image (TOP only in the dataset), if stored."""
        if self.pixel_poses is None:
            return None
        columns = [f"{POSE_IMAGE}.range_image_return1.values", f"{POSE_IMAGE}.range_image_return1.shape"]
        found = self.pixel_poses.row(t_us, laser, columns, frame_index)
        if found is None:
            return None
        table, row = found
        return _range_image(table, row, POSE_IMAGE, "range_image_return1", self.pixel_poses.path, frame_index)


def _range_image(
    table: pa.Table, row: int, component: str, field: str, path: Path, frame_index: int
) -> np.ndarray | None:
    """The (H, W, C) float32 image ``<component>.<field>`` of one row, None when absent."""
    values_cell = table.column(f"{component}.{field}.values")[row]
    shape_cell = table.column(f"{component}.{field}.shape")[row]
    if not values_cell.is_valid or not shape_cell.is_valid:
        return None
    shape = tuple(int(s) for s in shape_cell.as_py())
    values = values_cell.values.to_numpy(zero_copy_only=False).astype(np.float32, copy=False)
    if len(shape) != 3 or int(np.prod(shape)) != len(values):
        raise FrameError(
            path, f"{field} of {len(values)} values does not match its shape {shape}", frame=frame_index
        )
    return values.reshape(shape)
