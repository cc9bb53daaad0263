"""A simulated drive as an Argoverse 2 Sensor dataset log folder, in AV2's own layout and column types.

``<out>/<log_id>/`` holds ``sensors/lidar/<timestamp_ns>.feather`` (x, y, z float16 in the ego-vehicle
frame, intensity and laser_number uint8, offset_ns int32), ``city_SE3_egovehicle.feather`` (one ego pose
at every sweep time, as AV2 logs have), ``calibration/egovehicle_SE3_sensor.feather`` (the ``up_lidar``
and ``down_lidar`` rows: AV2's rotations and offsets, the up lidar at the drive's sensor height; the
devkit's ``Sweep`` wants both, the simulation casts the up lidar only) and ``annotations.feather`` (the
labelled objects as cuboids with track UUIDs and AV2 categories). The ego frame is AV2's: x forward, its
origin on the road 1.35 m behind the up lidar (the rear axle of AV2's cars).

The simulation has no motion within a sweep, so ``offset_ns`` is the firing time that each return's
azimuth implies for a 10 Hz rotation, and ``laser_number`` the beam nearest its elevation.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather

from gridgen.geometry import matrix_to_quaternion, quaternion_to_matrix
from gridgen.synth.drive import FRAME_PERIOD_NS, SENSOR_HEIGHT_M, SimFrame, simulated_drives
from gridgen.synth.lidar import LidarModel

UP_LIDAR_QUATERNION_WXYZ = (0.999987, 0.0, 0.0, -0.005085)  # AV2's up_lidar, yawed 0.58° right
UP_LIDAR_FORWARD_M = 1.35018  # ahead of the rear axle
DOWN_LIDAR_QUATERNION_WXYZ = (-0.000538, -0.99492, 0.100671, -0.000141)  # AV2's, mounted upside down
DOWN_LIDAR_OFFSET_M = (-0.003419, 0.004567, -0.114924)  # from the up lidar, in the ego frame
AV2_CATEGORIES = {b"car": "REGULAR_VEHICLE", b"van": "REGULAR_VEHICLE", b"cyclist": "BICYCLIST"}
"""The simulated categories in AV2's taxonomy (REGULAR_VEHICLE includes vans); the rest upper-cased."""
POSE_FIELDS = [(n, pa.float64()) for n in ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")]


def ego_from_up_lidar(height_m: float = SENSOR_HEIGHT_M) -> np.ndarray:
    """``egovehicle_SE3_up_lidar`` of the synthetic rig: AV2's rotation and offset, ``height_m`` up."""
    w, x, y, z = UP_LIDAR_QUATERNION_WXYZ
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(np.array([x, y, z, w]))
    out[:3, 3] = (UP_LIDAR_FORWARD_M, 0.0, height_m)
    return out


def ego_from_down_lidar(height_m: float = SENSOR_HEIGHT_M) -> np.ndarray:
    """``egovehicle_SE3_down_lidar``: AV2's, placed relative to the up lidar at ``height_m``."""
    w, x, y, z = DOWN_LIDAR_QUATERNION_WXYZ
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(np.array([x, y, z, w]))
    out[:3, 3] = ego_from_up_lidar(height_m)[:3, 3] + DOWN_LIDAR_OFFSET_M
    return out


def pose_columns(matrices: np.ndarray) -> dict[str, np.ndarray]:
    """The ``qw, qx, qy, qz, tx_m, ty_m, tz_m`` columns of (N, 4, 4) transforms."""
    q = np.array([matrix_to_quaternion(m[:3, :3]) for m in matrices]).reshape(-1, 4)
    t = matrices[:, :3, 3]
    return {
        "qw": q[:, 3],
        "qx": q[:, 0],
        "qy": q[:, 1],
        "qz": q[:, 2],
        "tx_m": t[:, 0],
        "ty_m": t[:, 1],
        "tz_m": t[:, 2],
    }


def log_id(seed: int, drive: int) -> str:
    """A stable UUID-shaped log id of (seed, drive), as AV2 names its logs."""
    digest = hashlib.blake2b(f"gridgen-av2:{seed}:{drive}".encode(), digest_size=16).digest()
    return str(uuid.UUID(bytes=digest, version=4))


def write_table(columns: dict[str, Any], schema: pa.Schema, path: Path) -> None:
    """Write one Feather v2 (Arrow IPC, LZ4) table, as AV2's files are, under a temporary name first."""
    table = pa.table({name: pa.array(columns[name], type=schema.field(name).type) for name in schema.names})
    partial = path.with_name(path.name + ".partial")
    feather.write_feather(table, partial, compression="lz4")
    os.replace(partial, path)


SWEEP_SCHEMA = pa.schema(
    [
        ("x", pa.float16()),
        ("y", pa.float16()),
        ("z", pa.float16()),
        ("intensity", pa.uint8()),
        ("laser_number", pa.uint8()),
        ("offset_ns", pa.int32()),
    ]
)
POSE_SCHEMA = pa.schema([("timestamp_ns", pa.int64()), *POSE_FIELDS])
CALIBRATION_SCHEMA = pa.schema([("sensor_name", pa.string()), *POSE_FIELDS])
ANNOTATION_SCHEMA = pa.schema(
    [
        ("timestamp_ns", pa.int64()),
        ("track_uuid", pa.string()),
        ("category", pa.string()),
        ("length_m", pa.float64()),
        ("width_m", pa.float64()),
        ("height_m", pa.float64()),
        *POSE_FIELDS,
        ("num_interior_pts", pa.int64()),
    ]
)


class Av2LogWriter:
    """Streams ``SimFrame`` objects into one AV2 log folder; ``close`` writes the tables and publishes it."""

    def __init__(
        self,
        out_dir: Path | str,
        name: str,
        sensor_height_m: float = SENSOR_HEIGHT_M,
        lidar: LidarModel | None = None,
    ) -> None:
        self.final = Path(out_dir) / name
        self.root = self.final.with_name(self.final.name + ".partial")
        if self.root.exists():
            shutil.rmtree(self.root)
        (self.root / "sensors" / "lidar").mkdir(parents=True)
        (self.root / "calibration").mkdir()
        self.sensor_height_m = sensor_height_m
        self.ego_from_sensor = ego_from_up_lidar(sensor_height_m)
        self.sensor_from_ego = np.linalg.inv(self.ego_from_sensor)
        self.elevations = np.sort(np.radians((lidar or LidarModel()).elevations_deg))
        self.poses: list[tuple[int, np.ndarray]] = []
        self.boxes: list[dict[str, np.ndarray]] = []
        self.name = name

    def add(self, frame: SimFrame) -> None:
        """Write one sweep (in the ego frame, float16) and remember its ego pose and cuboids."""
        sensor = np.asarray(frame.points, dtype=np.float64)
        ego = sensor[:, :3] @ self.ego_from_sensor[:3, :3].T + self.ego_from_sensor[:3, 3]
        columns = {
            "x": ego[:, 0].astype(np.float16),
            "y": ego[:, 1].astype(np.float16),
            "z": ego[:, 2].astype(np.float16),
            "intensity": np.clip(np.rint(np.nan_to_num(sensor[:, 3]) * 255.0), 0, 255).astype(np.uint8),
            "laser_number": self._laser_numbers(sensor[:, :3]),
            "offset_ns": self._offsets(sensor[:, :3]),
        }
        write_table(columns, SWEEP_SCHEMA, self.root / "sensors" / "lidar" / f"{frame.t_ns}.feather")
        self.poses.append((frame.t_ns, frame.velo_pose @ self.sensor_from_ego))
        self.boxes.append(self._cuboids(frame))

    def _laser_numbers(self, xyz: np.ndarray) -> np.ndarray:
        """The beam (0 = lowest) nearest each return's elevation."""
        with np.errstate(invalid="ignore"):
            elevation = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
        above = np.clip(
            np.searchsorted(self.elevations, np.nan_to_num(elevation)), 1, len(self.elevations) - 1
        )
        nearer_below = np.abs(elevation - self.elevations[above - 1]) < np.abs(
            self.elevations[above] - elevation
        )
        return np.where(nearer_below, above - 1, above).astype(np.uint8)

    @staticmethod
    def _offsets(xyz: np.ndarray) -> np.ndarray:
        """Firing time after the sweep's stamp that each return's azimuth implies (from -180°, 10 Hz)."""
        azimuth = np.nan_to_num(np.arctan2(xyz[:, 1], xyz[:, 0]))
        return ((azimuth + np.pi) / (2 * np.pi) * FRAME_PERIOD_NS).astype(np.int32)

    def _cuboids(self, frame: SimFrame) -> dict[str, np.ndarray]:
        """The frame's labelled objects as AV2 cuboid columns (ego frame, centre and yaw quaternion)."""
        b = frame.boxes
        centres = np.stack([b["x"], b["y"], b["z"]], axis=1).astype(np.float64)
        ego = centres @ self.ego_from_sensor[:3, :3].T + self.ego_from_sensor[:3, 3]
        sensor_yaw = np.arctan2(self.ego_from_sensor[1, 0], self.ego_from_sensor[0, 0])
        yaw = np.asarray(b["yaw"], dtype=np.float64) + sensor_yaw
        return {
            "timestamp_ns": np.full(len(b), frame.t_ns, dtype=np.int64),
            "track_uuid": np.array([self._uuid(int(t)) for t in b["track_id"]], dtype=object),
            "category": np.array(
                [AV2_CATEGORIES.get(bytes(c), bytes(c).decode().upper()) for c in b["category"]], dtype=object
            ),
            "length_m": b["length"].astype(np.float64),
            "width_m": b["width"].astype(np.float64),
            "height_m": b["height"].astype(np.float64),
            "qw": np.cos(yaw / 2),
            "qx": np.zeros(len(b)),
            "qy": np.zeros(len(b)),
            "qz": np.sin(yaw / 2),
            "tx_m": ego[:, 0],
            "ty_m": ego[:, 1],
            "tz_m": ego[:, 2],
            "num_interior_pts": np.asarray(frame.box_points, dtype=np.int64),
        }

    def _uuid(self, track: int) -> str:
        digest = hashlib.blake2b(f"{self.name}:{track}".encode(), digest_size=16).digest()
        return str(uuid.UUID(bytes=digest, version=4))

    def close(self) -> Path:
        """Write the pose, calibration and annotation tables, then move the log to its final name."""
        self.poses.sort(key=lambda p: p[0])
        times = np.array([t for t, _ in self.poses], dtype=np.int64)
        matrices = np.array([m for _, m in self.poses]).reshape(-1, 4, 4)
        write_table(
            {"timestamp_ns": times, **pose_columns(matrices)},
            POSE_SCHEMA,
            self.root / "city_SE3_egovehicle.feather",
        )
        rigs = np.stack([self.ego_from_sensor, ego_from_down_lidar(self.sensor_height_m)])
        calibration = {"sensor_name": ["up_lidar", "down_lidar"], **pose_columns(rigs)}
        write_table(
            calibration, CALIBRATION_SCHEMA, self.root / "calibration" / "egovehicle_SE3_sensor.feather"
        )
        boxes = {
            name: np.concatenate([b[name] for b in self.boxes]) if self.boxes else np.zeros(0)
            for name in ANNOTATION_SCHEMA.names
        }
        order = np.argsort(boxes["timestamp_ns"], kind="stable")
        write_table(
            {k: v[order] for k, v in boxes.items()}, ANNOTATION_SCHEMA, self.root / "annotations.feather"
        )
        if self.final.exists():
            shutil.rmtree(self.final)
        os.replace(self.root, self.final)
        return self.final


def synthesize_av2(
    out_dir: Path | str,
    drives: int = 1,
    frames: int = 200,
    seed: int = 0,
    progress: Any = None,
    world: str = "varied",
) -> list[Path]:
    """Simulate ``drives`` drives of ``frames`` sweeps; write each as an AV2 log ``out_dir/<log_id>/``.

    ``progress`` is a callable called with 1 after every sweep, or a tqdm-like object, and ``world`` the
    world drawn (both as for ``synthesize_kitti``). Returns the log folders.
    """
    from gridgen.synth.variation import profile_for

    paths = []
    for d, sweeps in simulated_drives(seed, drives, frames, world, progress):
        sensor = profile_for(world, seed, d).sensor
        writer = Av2LogWriter(out_dir, log_id(seed, d), sensor.height_m, sensor.lidar)
        for frame in sweeps:
            writer.add(frame)
        paths.append(writer.close())
    return paths


__all__ = ["Av2LogWriter", "ego_from_up_lidar", "log_id", "synthesize_av2"]
