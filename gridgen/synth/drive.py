"""A simulated drive as a stream of sweeps with poses, GPS/IMU values and labelled boxes.

Nothing here knows a file format: the KITTI, MCAP and ROS bag writers all consume the same
``SimFrame`` stream. The sensor rig is KITTI's (HDL-64E and OXTS unit, real 2011_09_26
imu-to-velodyne calibration), so that the velodyne sits 1.73 m above the road.

World frame: local east-north-up metres with the road at ``z = 0``. Geodetic values come from the
inverse of the Mercator projection that pykitti and the KITTI devkit use (scale from the first
latitude, earth radius 6378137 m), anchored so that the first IMU position has ``ORIGIN_LAT_LON_ALT``.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from gridgen.frame import BOX_DTYPE, is_moving
from gridgen.sources.kitti_text import EARTH_RADIUS_M
from gridgen.synth.lidar import Lidar, LidarModel, build_box_grid
from gridgen.synth.variation import profile_for
from gridgen.synth.world import SIM_DT, Town, build_town

OXTS_FIELDS = (
    "lat",
    "lon",
    "alt",
    "roll",
    "pitch",
    "yaw",
    "vn",
    "ve",
    "vf",
    "vl",
    "vu",
    "ax",
    "ay",
    "az",
    "af",
    "al",
    "au",
    "wx",
    "wy",
    "wz",
    "wf",
    "wl",
    "wu",
    "pos_accuracy",
    "vel_accuracy",
    "navstat",
    "numsats",
    "posmode",
    "velmode",
    "orimode",
)
GRAVITY = 9.80665
SENSOR_HEIGHT_M = 1.73
FRAME_PERIOD_NS = 100_000_000
ORIGIN_LAT_LON_ALT = (49.011, 8.4239, 112.0)  # Karlsruhe, where KITTI was recorded
# The synthetic clock starts on the synthetic date (``kitti_raw.KITTI_DATE``); drive k starts k * 10 min
# later (UTC is assumed).
CLOCK_START = dt.datetime(2000, 1, 1, 12, 0, 0, tzinfo=dt.timezone.utc)

# KITTI 2011_09_26 calib_imu_to_velo.txt: x_velo = R x_imu + T
IMU_TO_VELO_R = np.array(
    [
        [9.999976e-01, 7.553071e-04, -2.035826e-03],
        [-7.854027e-04, 9.998898e-01, -1.482298e-02],
        [2.024406e-03, 1.482454e-02, 9.998881e-01],
    ]
)
IMU_TO_VELO_T = np.array([-8.086759e-01, 3.195559e-01, -7.997231e-01])

ROLL_PER_LATERAL_ACCEL = 0.004  # rad per m/s^2: the body leans out of a turn
PITCH_PER_ACCEL = 0.004  # rad per m/s^2: the nose dips when braking
RANGE_OF_INTEREST_M = 125.0  # agents farther than this from the sensor are left out of the sweep


def imu_to_velo() -> np.ndarray:
    """4x4 transform taking IMU coordinates to velodyne coordinates (KITTI ``T_velo_imu``)."""
    t = np.eye(4)
    t[:3, :3] = IMU_TO_VELO_R
    t[:3, 3] = IMU_TO_VELO_T
    return t


_VELO_TO_IMU = np.linalg.inv(imu_to_velo())


def imu_height_m(sensor_height_m: float = SENSOR_HEIGHT_M) -> float:
    """IMU height above a level road that puts the velodyne at ``sensor_height_m`` (KITTI's 1.73 m: the
    same rig on a taller or lower vehicle keeps its calibration)."""
    velo_in_imu = -IMU_TO_VELO_R.T @ IMU_TO_VELO_T
    return sensor_height_m - float(velo_in_imu[2])


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """KITTI/OXTS body-to-world rotation Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class GeoAnchor:
    """Maps local ENU metres to latitude/longitude/altitude by the inverse pykitti Mercator projection."""

    xyz: np.ndarray  # local point that maps to (lat, lon, alt)
    lat: float
    lon: float
    alt: float

    @property
    def scale(self) -> float:
        """Mercator scale of the first latitude."""
        return float(np.cos(np.radians(self.lat)))

    def to_geodetic(self, xyz: np.ndarray) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m) of local point ``xyz``."""
        k = self.scale * EARTH_RADIUS_M
        mx = k * np.radians(self.lon) + (xyz[0] - self.xyz[0])
        my = k * np.log(np.tan(np.pi / 4.0 + np.radians(self.lat) / 2.0)) + (xyz[1] - self.xyz[1])
        lon = np.degrees(mx / k)
        lat = np.degrees(2.0 * np.arctan(np.exp(my / k)) - np.pi / 2.0)
        return float(lat), float(lon), float(self.alt + (xyz[2] - self.xyz[2]))


@dataclass
class SimFrame:
    """One simulated sweep with everything a log writer needs.

    Attributes:
        index: sweep number in the drive.
        t_ns: time of the sweep (UTC nanoseconds since the epoch).
        points: (N, 4) float32 x, y, z, reflectance in the velodyne frame (x forward, y left, z up).
        imu_pose: (4, 4) IMU (vehicle) pose in the local ENU world frame.
        velo_pose: (4, 4) velodyne pose in the same frame, ``imu_pose @ inv(imu_to_velo())``.
        oxts: (30,) the OXTS values in ``OXTS_FIELDS`` order (the last five are integers).
        boxes: ``BOX_DTYPE`` labelled objects in the velodyne frame (z is the box centre).
        boxes_world: the same objects in the world frame.
        box_points: number of returns that hit each box.
    """

    index: int
    t_ns: int
    points: np.ndarray
    imu_pose: np.ndarray
    velo_pose: np.ndarray
    oxts: np.ndarray
    boxes: np.ndarray
    boxes_world: np.ndarray
    box_points: np.ndarray

    @property
    def lat_lon_alt(self) -> tuple[float, float, float]:
        """GPS position of the IMU."""
        return float(self.oxts[0]), float(self.oxts[1]), float(self.oxts[2])


def drive_start_ns(seed: int, drive: int) -> int:
    """Clock time of a drive's first sweep: ``CLOCK_START`` + 10 min per drive + a seeded fraction."""
    frac = int(np.random.default_rng(np.random.SeedSequence([seed, drive, 0xC10C])).integers(0, 10**9))
    return int(CLOCK_START.timestamp()) * 10**9 + drive * 600 * 10**9 + frac


class _EgoState:
    """Pose, OXTS values and velodyne pose of the ego at one simulation step."""

    def __init__(self, town: Town, step: int, imu_height: float) -> None:
        e = town.ego
        self.yaw = float(e.yaw[step])
        self.v = float(e.speed[step])
        self.a = float(e.accel[step])
        self.omega = self.v * float(e.kappa[step])
        self.a_lat = self.v * self.omega
        self.roll = ROLL_PER_LATERAL_ACCEL * self.a_lat
        self.pitch = -PITCH_PER_ACCEL * self.a
        self.imu_pose = np.eye(4)
        self.imu_pose[:3, :3] = rotation_rpy(self.roll, self.pitch, self.yaw)
        self.imu_pose[:3, 3] = [e.xy[step, 0], e.xy[step, 1], imu_height]
        self.velo_pose = self.imu_pose @ _VELO_TO_IMU

    def oxts(self, anchor: GeoAnchor, accuracy: tuple[float, float, int]) -> np.ndarray:
        """The 30 OXTS values of this state."""
        r = self.imu_pose[:3, :3]
        h = np.array([np.cos(self.yaw), np.sin(self.yaw), 0.0])
        n = np.array([-np.sin(self.yaw), np.cos(self.yaw), 0.0])
        specific_force = r.T @ (self.a * h + self.a_lat * n + np.array([0.0, 0.0, GRAVITY]))
        rate = r.T @ np.array([0.0, 0.0, self.omega])
        lat, lon, alt = anchor.to_geodetic(self.imu_pose[:3, 3])
        pos_acc, vel_acc, numsats = accuracy
        return np.array(
            [
                lat,
                lon,
                alt,
                self.roll,
                self.pitch,
                self.yaw,
                self.v * h[1],
                self.v * h[0],
                self.v,
                0.0,
                0.0,
                *specific_force,
                self.a,
                self.a_lat,
                GRAVITY,
                *rate,
                0.0,
                0.0,
                self.omega,
                pos_acc,
                vel_acc,
                4,
                numsats,
                6,
                6,
                6,
            ],
            dtype=np.float64,
        )


def _boxes(town: Town, step: int, velo_pose: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """BOX_DTYPE tables (world and velodyne frame) of the agents selected by ``keep``."""
    idx = np.flatnonzero(keep)
    world = np.zeros(len(idx), dtype=BOX_DTYPE)
    world["track_id"] = town.track_ids[idx]
    world["category"] = town.categories[idx]
    world["x"], world["y"] = town.xy[step, idx, 0], town.xy[step, idx, 1]
    world["z"] = town.sizes[idx, 2] / 2.0
    world["length"], world["width"], world["height"] = town.sizes[idx].T
    world["yaw"] = town.yaw[step, idx]
    world["speed_mps"] = town.speed[step, idx]
    pairs = zip(world["category"], world["speed_mps"], strict=True)
    world["moving"] = [is_moving(c, float(v)) for c, v in pairs]
    local = world.copy()
    r, t = velo_pose[:3, :3], velo_pose[:3, 3]
    centres = np.stack([world["x"], world["y"], world["z"]], axis=1).astype(np.float64)
    c_local = (centres - t) @ r
    local["x"], local["y"], local["z"] = c_local[:, 0], c_local[:, 1], c_local[:, 2]
    sensor_yaw = np.arctan2(r[1, 0], r[0, 0])
    local["yaw"] = np.angle(np.exp(1j * (town.yaw[step, idx] - sensor_yaw)))
    return world, local


def simulate_drive(
    seed: int,
    n_frames: int,
    *,
    drive: int = 0,
    lidar: LidarModel | None = None,
    t0_ns: int | None = None,
    world: str = "varied",
) -> Iterator[SimFrame]:
    """Simulate ``n_frames`` 10 Hz sweeps of drive ``drive`` of the world of ``seed``.

    ``world`` "varied" draws the drive's town, ego behaviour and sensor (``gridgen.synth.variation``),
    "classic" keeps the classic world (an HDL-64E at KITTI's height); ``lidar`` replaces the drawn sensor.
    The same (seed, drive, n_frames, lidar, world) always gives the same frames, bit for bit.
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    profile = profile_for(world, seed, drive)
    town_seed = int(np.random.SeedSequence([seed, drive]).generate_state(1)[0])
    town = build_town(town_seed, n_frames, profile=profile.world)
    model = lidar or profile.sensor.lidar
    imu_height = imu_height_m(profile.sensor.height_m)
    rng = np.random.default_rng(np.random.SeedSequence([seed, drive, 0x11DA4]))
    sensor = Lidar(model, rng)
    accuracy = (float(rng.uniform(0.02, 0.3)), float(rng.uniform(0.01, 0.06)), int(rng.integers(7, 13)))
    lo, hi = town.grid.extent()
    cell = 4.0
    n_cells = int(np.ceil((hi - lo) / cell))
    pattern = town.grid.pattern()
    start_ns = drive_start_ns(seed, drive) if t0_ns is None else int(t0_ns)
    steps_per_frame = int(round(FRAME_PERIOD_NS * 1e-9 / SIM_DT))
    first = _EgoState(town, 0, imu_height)
    lat0, lon0, alt0 = ORIGIN_LAT_LON_ALT
    anchor = GeoAnchor(first.imu_pose[:3, 3].copy(), lat0, lon0, alt0)
    n_static = len(town.static_boxes)
    for f in range(n_frames):
        step = f * steps_per_frame
        ego = first if f == 0 else _EgoState(town, step, imu_height)
        offset = town.xy[step] - ego.velo_pose[:2, 3]
        near = np.hypot(offset[:, 0], offset[:, 1]) < RANGE_OF_INTEREST_M
        rows, owner = town.agent_rows(step)
        seen = near[owner]
        boxes = np.concatenate([town.static_boxes, rows[seen]])
        grid = build_box_grid(boxes, lo, lo, cell, n_cells, n_cells)
        sweep = sensor.sweep(ego.velo_pose, boxes, grid, pattern)
        near_index = np.cumsum(near) - 1  # agent → its row in the frame's box tables
        hits = near_index[owner[seen][sweep.hit[sweep.hit >= n_static] - n_static]]
        world, local = _boxes(town, step, ego.velo_pose, near)
        yield SimFrame(
            index=f,
            t_ns=start_ns + f * FRAME_PERIOD_NS,
            points=sweep.points,
            imu_pose=ego.imu_pose,
            velo_pose=ego.velo_pose,
            oxts=ego.oxts(anchor, accuracy),
            boxes=local,
            boxes_world=world,
            box_points=np.bincount(hits, minlength=int(near.sum())).astype(np.int32),
        )


def progress_hook(progress: Any) -> Callable[[int], object]:
    """One hook called with 1 after every sweep written: ``progress`` itself, or its ``update`` (tqdm)."""
    if progress is None:
        return lambda n: None
    if hasattr(progress, "update"):
        return progress.update
    return progress


def simulated_drives(
    seed: int,
    drives: int,
    frames: int,
    world: str = "varied",
    progress: Any = None,
    lidar: Callable[[int], LidarModel | None] | None = None,
) -> Iterator[tuple[int, Iterator[SimFrame]]]:
    """(drive number from 0, its sweeps) of each of ``drives`` drives of the world of ``seed``: the loop every
    log writer runs, with the sizes checked first and every sweep counted into ``progress`` (as
    :func:`progress_hook`) once the writer has taken it. ``lidar(drive)`` replaces a drive's drawn sensor."""
    if drives < 1 or frames < 1:
        raise ValueError(f"drives and frames must be >= 1, got drives={drives}, frames={frames}")
    hook = progress_hook(progress)
    for d in range(drives):
        sensor = lidar(d) if lidar is not None else None
        yield d, _counted(simulate_drive(seed, frames, drive=d, lidar=sensor, world=world), hook)


def _counted(sweeps: Iterator[SimFrame], hook: Callable[[int], object]) -> Iterator[SimFrame]:
    for frame in sweeps:
        yield frame
        hook(1)
