"""A simulated drive as the ROS messages a real car would record: PointCloud2, tf and Odometry.

Both log writers (MCAP / rosbag2 with ROS 2 CDR, ROS 1 bags) take their messages from
:func:`drive_messages`, built with a rosbags typestore of the target ROS version. The layout mimics a
Velodyne driver: ``/velodyne_points`` in frame ``velodyne`` with the ``velodyne_pointcloud`` point type
XYZIRT (x, y, z, 4 bytes padding, intensity, ring, time; 32 bytes per point), ``/tf`` carrying
``odom -> base_link`` at twice the sweep rate, ``/tf_static`` carrying ``base_link -> velodyne`` once,
and ``nav_msgs/Odometry`` on ``/odom`` once per sweep.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from gridgen.geometry import interpolate_transform, invert, matrix_to_quaternion

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"

# velodyne_pointcloud's PointXYZIRT: PCL's 16-byte aligned xyz, then intensity, ring and time.
XYZIRT_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "ring", "time"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
        "offsets": [0, 4, 8, 16, 20, 24],
        "itemsize": 32,
    }
)
XYZIRT_FIELDS = (
    ("x", 0, 7),
    ("y", 4, 7),
    ("z", 8, 7),
    ("intensity", 16, 7),
    ("ring", 20, 4),
    ("time", 24, 7),
)
HDL64_ELEVATION_DEG = (-24.9, 2.0)  # lowest and highest beam; ring 0 is the lowest
N_RINGS = 64


class DriveFrame(Protocol):
    """What the writers need of a simulated sweep (``gridgen.synth.drive.SimFrame`` has it)."""

    t_ns: int
    points: np.ndarray  # (N, 4) float32 x, y, z, intensity in the velodyne frame
    imu_pose: np.ndarray  # 4x4 vehicle (base_link) in the fixed (odom) frame
    velo_pose: np.ndarray  # 4x4 velodyne in the fixed (odom) frame


@dataclass(frozen=True)
class RosNames:
    """Topics and frame ids of the written logs."""

    cloud_topic: str = "/velodyne_points"
    tf_topic: str = "/tf"
    tf_static_topic: str = "/tf_static"
    odom_topic: str = "/odom"
    fixed_frame: str = "odom"
    base_frame: str = "base_link"
    lidar_frame: str = "velodyne"


def xyzirt_bytes(points: np.ndarray, sweep_s: float = 0.1) -> np.ndarray:
    """Points (N, 4) as the bytes of XYZIRT records; ring from the elevation, time from the azimuth."""
    pts = np.asarray(points, dtype=np.float32)
    rec = np.zeros(pts.shape[0], dtype=XYZIRT_DTYPE)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["intensity"] = pts[:, 3] if pts.shape[1] > 3 else 0.0
    horizontal = np.hypot(pts[:, 0], pts[:, 1])
    elevation = np.degrees(np.arctan2(pts[:, 2], horizontal))
    lo, hi = HDL64_ELEVATION_DEG
    ring = np.rint((np.nan_to_num(elevation) - lo) / (hi - lo) * (N_RINGS - 1))
    rec["ring"] = np.clip(ring, 0, N_RINGS - 1)
    # The head turns clockwise seen from above, starting behind the car (azimuth pi).
    turned = np.mod(np.pi - np.arctan2(pts[:, 1], pts[:, 0]), 2 * np.pi)
    rec["time"] = (np.nan_to_num(turned) / (2 * np.pi) * sweep_s).astype(np.float32)
    return rec.view(np.uint8)


class MessageFactory:
    """Builds messages of one rosbags typestore (ROS 1 headers carry a ``seq``, ROS 2 ones do not)."""

    def __init__(self, store: Any) -> None:
        self.store = store
        self.t = store.types
        header_fields = [name for name, _ in store.fielddefs["std_msgs/msg/Header"][1]]
        self._has_seq = "seq" in header_fields

    def header(self, t_ns: int, frame_id: str, seq: int = 0) -> Any:
        """A std_msgs/Header stamped ``t_ns``."""
        stamp = self.t["builtin_interfaces/msg/Time"](
            sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000)
        )
        if self._has_seq:
            return self.t["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
        return self.t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def pointcloud2(self, t_ns: int, frame_id: str, points: np.ndarray, seq: int = 0) -> Any:
        """An unorganised XYZIRT sensor_msgs/PointCloud2."""
        data = xyzirt_bytes(points)
        field = self.t["sensor_msgs/msg/PointField"]
        n = int(points.shape[0])
        return self.t[POINTCLOUD2](
            header=self.header(t_ns, frame_id, seq),
            height=1,
            width=n,
            fields=[
                field(name=name, offset=offset, datatype=dt, count=1) for name, offset, dt in XYZIRT_FIELDS
            ],
            is_bigendian=False,
            point_step=XYZIRT_DTYPE.itemsize,
            row_step=XYZIRT_DTYPE.itemsize * n,
            data=data,
            is_dense=True,
        )

    def _vector(self, v: np.ndarray, kind: str = "Vector3") -> Any:
        return self.t[f"geometry_msgs/msg/{kind}"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def _quaternion(self, q: np.ndarray) -> Any:
        return self.t["geometry_msgs/msg/Quaternion"](
            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
        )

    def tf(self, t_ns: int, transforms: Iterable[tuple[str, str, np.ndarray]], seq: int = 0) -> Any:
        """A tf2_msgs/TFMessage of (parent, child, 4x4 parent <- child) transforms."""
        stamped = []
        for parent, child, m in transforms:
            transform = self.t["geometry_msgs/msg/Transform"](
                translation=self._vector(m[:3, 3]), rotation=self._quaternion(matrix_to_quaternion(m[:3, :3]))
            )
            stamped.append(
                self.t["geometry_msgs/msg/TransformStamped"](
                    header=self.header(t_ns, parent, seq), child_frame_id=child, transform=transform
                )
            )
        return self.t[TFMESSAGE](transforms=stamped)

    def odometry(
        self,
        t_ns: int,
        parent: str,
        child: str,
        pose: np.ndarray,
        linear: np.ndarray,
        angular: np.ndarray,
        seq: int = 0,
    ) -> Any:
        """A nav_msgs/Odometry: ``child`` in ``parent`` with its velocity in ``child`` axes."""
        t = self.t
        covariance = np.diag([0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-4]).reshape(-1).astype(np.float64)
        p = t["geometry_msgs/msg/Pose"](
            position=self._vector(pose[:3, 3], "Point"),
            orientation=self._quaternion(matrix_to_quaternion(pose[:3, :3])),
        )
        twist = t["geometry_msgs/msg/Twist"](linear=self._vector(linear), angular=self._vector(angular))
        return t[ODOMETRY](
            header=self.header(t_ns, parent, seq),
            child_frame_id=child,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=covariance.copy()),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=covariance.copy()),
        )


def body_velocity(prev: np.ndarray, cur: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear and angular velocity in ``cur``'s axes from the motion prev -> cur over ``dt_s``."""
    delta = invert(prev) @ cur
    linear = cur[:3, :3].T @ (cur[:3, 3] - prev[:3, 3]) / dt_s
    r = delta[:3, :3]
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    norm = np.linalg.norm(axis)
    angular = axis / norm * angle / dt_s if norm > 1e-12 else np.zeros(3)
    return linear, angular


def drive_messages(
    frames: Iterable[DriveFrame], factory: MessageFactory, names: RosNames = RosNames()
) -> Iterator[tuple[str, int, str, Any]]:
    """(topic, time ns, message type, message) of a drive in time order.

    The static base_link -> velodyne transform is taken from the first sweep
    (imu_pose^-1 @ velo_pose) and latched on ``/tf_static``; ``/tf`` gets odom -> base_link at
    every sweep time and half-way between sweeps. A frame with a ``stamp_ns`` puts that in its cloud's
    header instead of its time (a driver whose clock jumps while the recorder's does not).
    """
    prev: DriveFrame | None = None
    for k, frame in enumerate(frames):
        t_ns = int(frame.t_ns)
        vehicle = np.asarray(frame.imu_pose, dtype=np.float64)
        if prev is None:
            extrinsic = invert(vehicle) @ np.asarray(frame.velo_pose, dtype=np.float64)
            yield (
                names.tf_static_topic,
                t_ns,
                TFMESSAGE,
                factory.tf(t_ns, [(names.base_frame, names.lidar_frame, extrinsic)]),
            )
            linear, angular = np.zeros(3), np.zeros(3)
        else:
            if t_ns <= int(prev.t_ns):
                raise ValueError(f"sweep {k} at {t_ns} ns is not after the previous one ({prev.t_ns} ns)")
            prev_vehicle = np.asarray(prev.imu_pose, dtype=np.float64)
            t_mid = (int(prev.t_ns) + t_ns) // 2
            u = (t_mid - int(prev.t_ns)) / (t_ns - int(prev.t_ns))
            mid = interpolate_transform(prev_vehicle, vehicle, u)
            yield (
                names.tf_topic,
                t_mid,
                TFMESSAGE,
                factory.tf(t_mid, [(names.fixed_frame, names.base_frame, mid)], seq=2 * k - 1),
            )
            linear, angular = body_velocity(prev_vehicle, vehicle, (t_ns - int(prev.t_ns)) * 1e-9)
        yield (
            names.tf_topic,
            t_ns,
            TFMESSAGE,
            factory.tf(t_ns, [(names.fixed_frame, names.base_frame, vehicle)], seq=2 * k),
        )
        yield (
            names.odom_topic,
            t_ns,
            ODOMETRY,
            factory.odometry(t_ns, names.fixed_frame, names.base_frame, vehicle, linear, angular, seq=k),
        )
        yield (
            names.cloud_topic,
            t_ns,
            POINTCLOUD2,
            factory.pointcloud2(
                int(getattr(frame, "stamp_ns", t_ns)), names.lidar_frame, frame.points, seq=k
            ),
        )
        prev = frame


__all__ = [
    "XYZIRT_DTYPE",
    "DriveFrame",
    "MessageFactory",
    "RosNames",
    "body_velocity",
    "drive_messages",
    "xyzirt_bytes",
]
