"""What ROS 1 bags, rosbag2 folders and MCAP files share: topic selection, poses and sweep decoding.

A backend (:class:`MessageLog`) lists topics and yields raw messages; :class:`RosLogSource` turns its
PointCloud2 messages into :class:`~gridgen.frame.Frame` objects. The sweep topic is the only
PointCloud2 topic, or the busiest one. Poses come from the ``nav_msgs/Odometry`` topic named in the
options (chained through tf), else from the tf tree when the log has a moving ``/tf``, else from its
only Odometry topic; a log with none of these needs ``poses="identity"`` or ``"icp"``. The
fixed frame is the option's, or the root of the cloud frame's tf tree (``odom``, ``map``, ...). A
sweep's pose is T_fixed<-cloud frame at its header stamp, interpolated between tf samples.
"""

from __future__ import annotations

import stat
from abc import abstractmethod
from collections.abc import Collection, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gridgen.errors import FrameError, ReaderError
from gridgen.frame import Frame
from gridgen.sources.base import ESTIMATE_HINT, FrameErrorHandler, LogSource, raise_error
from gridgen.sources.pointcloud2 import decode_message
from gridgen.sources.tf import TfBuffer, TfError, TfExtrapolationError, frame_name

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_FLAGS = f"--poses identity, --odom-topic TOPIC or {ESTIMATE_HINT}"


@dataclass(frozen=True)
class Topic:
    """A topic of a log: name, message type (ROS 2 spelling, e.g. ``sensor_msgs/msg/PointCloud2``), count."""

    name: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class Skipped:
    """Stands for a damaged part of a log in a message stream.

    ``final``: nothing after it is readable; ``lost``: how many messages it held, when known.
    """

    problem: str
    final: bool = False
    lost: int | None = None


class MessageLog(AbstractContextManager):
    """An open log: its topics, its raw messages in log-time order, and a decoder for them."""

    damage: str | None = None  # set by a backend that found the file damaged on opening

    @abstractmethod
    def topics(self) -> dict[str, Topic]:
        """Every topic of the log by name."""

    @abstractmethod
    def raw_messages(self, topics: Collection[str]) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time ns, raw message) of the given topics in log-time order.

        A damaged stretch that the backend can step over comes as one item whose raw message is a
        :class:`Skipped`; damage it cannot step over raises.
        """

    @abstractmethod
    def decode(self, topic: str, raw: Any) -> Any:
        """The deserialised message (raises on undecodable bytes)."""

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the files (no-op by default)."""


def describe_topics(topics: dict[str, Topic]) -> str:
    """``name (type, N msgs)`` for every topic, for error messages."""
    if not topics:
        return "the log has no topics"
    return "topics: " + ", ".join(
        f"{t.name} ({t.msgtype}, {t.count} msgs)" for t in sorted(topics.values(), key=lambda t: t.name)
    )


def select_pointcloud_topic(topics: dict[str, Topic], wanted: str | None, path: object) -> str:
    """The sweep topic: ``wanted`` if given, else the only (or the busiest) PointCloud2 topic."""
    if wanted is not None:
        topic = topics.get(wanted)
        if topic is None:
            raise ReaderError(path, f"no topic {wanted!r}; {describe_topics(topics)}")
        if topic.msgtype != POINTCLOUD2:
            raise ReaderError(path, f"topic {wanted!r} is {topic.msgtype}, not {POINTCLOUD2}")
        return wanted
    clouds = [t for t in topics.values() if t.msgtype == POINTCLOUD2]
    if not clouds:
        raise ReaderError(path, f"no {POINTCLOUD2} topic; {describe_topics(topics)}")
    most = max(t.count for t in clouds)
    busiest = sorted(t.name for t in clouds if t.count == most)
    if len(busiest) > 1:
        raise ReaderError(
            path,
            f"{len(busiest)} PointCloud2 topics with {most} messages each ({', '.join(busiest)}): "
            f"choose one with --topic; {describe_topics(topics)}",
        )
    return busiest[0]


def _stamp_ns(stamp: Any) -> int:
    """Nanoseconds of a ROS time (``sec``/``nanosec`` as rosbags normalises both ROS 1 and ROS 2)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _vec(v: Any) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def _quat(q: Any) -> tuple[float, float, float, float]:
    return (float(q.x), float(q.y), float(q.z), float(q.w))


class PoseSource:
    """Sensor poses of one log: identity, or the fixed frame <- cloud frame transform of a tf buffer."""

    def __init__(
        self,
        path: object,
        tf: TfBuffer | None,
        fixed_frame: str | None,
        origin: str,
        damage: str | None = None,
    ) -> None:
        self.path = path
        self.tf = tf
        self.fixed_frame = fixed_frame
        self.origin = origin  # for messages: where the poses came from
        self.damage = damage  # why the pose scan stopped early, if it did
        self._checked: dict[str, str] = {}

    def fixed_for(self, frame_id: str) -> str:
        """The fixed frame the poses of ``frame_id`` are expressed in (checked once per frame id)."""
        assert self.tf is not None
        if frame_id in self._checked:
            return self._checked[frame_id]
        if not frame_id:
            raise ReaderError(self.path, "the PointCloud2 messages have an empty header.frame_id")
        known = self.tf.frames
        if frame_name(frame_id) not in known:
            raise ReaderError(
                self.path,
                f"cloud frame {frame_id!r} is not in the tf tree from {self.origin} "
                f"(frames: {', '.join(sorted(known)) or 'none'}); use {POSE_FLAGS}",
            )
        fixed = frame_name(self.fixed_frame) if self.fixed_frame else self.tf.root(frame_id)
        if fixed not in known:
            raise ReaderError(
                self.path, f"fixed frame {fixed!r} is not in the tf tree (frames: {', '.join(sorted(known))})"
            )
        try:
            self.tf.lookup(fixed, frame_id, _any_time(self.tf, frame_id, fixed))
        except TfExtrapolationError:
            pass  # the chain exists; times are checked per sweep
        except TfError as exc:
            raise ReaderError(self.path, str(exc)) from None
        self._checked[frame_id] = fixed
        return fixed

    def pose(self, frame_id: str, t_ns: int) -> np.ndarray:
        """T_fixed<-frame_id at ``t_ns`` (raises TfExtrapolationError when the time is not covered)."""
        if self.tf is None:
            return np.eye(4)
        fixed = self.fixed_for(frame_id)
        return self.tf.lookup(fixed, frame_id, t_ns)


def _any_time(tf: TfBuffer, *frames: str) -> int:
    """A time at which some dynamic transform on the frames' chains has a sample (0 when all static)."""
    for frame in frames:
        for f in tf.ancestors(frame):
            span = tf.time_range(f)
            if span is not None:
                return span[0]
    return 0


class RosLogSource(LogSource):
    """A log of ROS messages (bag, rosbag2 folder, MCAP file): subclasses only open a :class:`MessageLog`."""

    uses_options = ("pointcloud_topic", "odometry_topic", "fixed_frame")

    _count: int | None = None

    @abstractmethod
    def open_log(self) -> MessageLog:
        """The log's messages (raises ReaderError when it cannot be opened)."""

    def __len__(self) -> int:
        if self._count is None:
            with self.open_log() as log:
                topics = log.topics()
                self._count = topics[
                    select_pointcloud_topic(topics, self.options.pointcloud_topic, self.path)
                ].count
        return self._count

    def read_frames(self, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
        """Sweeps of the PointCloud2 topic in log order, each with its pose in the fixed frame.

        With ``poses="icp"`` the conversion replaces the poses by an ICP estimate (gridgen.icp).
        """
        sweeps = self._sweeps(on_error)
        return sweeps

    def _sweeps(self, on_error: FrameErrorHandler) -> Iterator[Frame]:
        """The decoded sweeps with the log's poses (identity when the options say so)."""
        with self.open_log() as log:
            topics = log.topics()
            cloud_topic = select_pointcloud_topic(topics, self.options.pointcloud_topic, self.path)
            poses = self.pose_source(log, topics)
            stream = log.raw_messages([cloud_topic])
            index = 0
            while True:
                try:
                    _, log_time, raw = next(stream)
                except StopIteration:
                    return
                except Exception as exc:  # the library cannot go on past a corrupt record
                    note = f" ({log.damage})" if log.damage else ""
                    problem = f"unreadable data on {cloud_topic}: {describe_error(exc)}{note}"
                    on_error(FrameError(self.path, problem, frame=index))
                    return
                if isinstance(raw, Skipped):
                    reading = "reading stops there" if raw.final else "reading goes on after it"
                    if raw.final and log.damage:
                        reading += f" ({log.damage})"
                    lost = f"{raw.lost} sweeps lost, " if raw.lost is not None else ""
                    problem = f"unreadable data on {cloud_topic}: {raw.problem}; {lost}{reading}"
                    on_error(FrameError(self.path, problem, frame=index))
                    index += raw.lost if raw.lost is not None else 1  # unknown: count the gap as one sweep
                    continue
                try:
                    frame = self._frame(log, cloud_topic, log_time, raw, poses, index)
                except FrameError as err:
                    on_error(err)
                else:
                    yield frame
                index += 1

    def _frame(
        self, log: MessageLog, topic: str, log_time: int, raw: Any, poses: PoseSource, index: int
    ) -> Frame:
        """One decoded sweep (raises FrameError for a bad message, cloud or pose)."""
        try:
            msg = log.decode(topic, raw)
        except Exception as exc:
            raise FrameError(
                self.path, f"cannot decode {POINTCLOUD2} on {topic}: {describe_error(exc)}", frame=index
            ) from None
        try:
            points = decode_message(msg)
        except ValueError as exc:
            raise FrameError(self.path, f"bad PointCloud2 on {topic}: {exc}", frame=index) from None
        if points.shape[0] == 0:
            raise FrameError(self.path, f"PointCloud2 on {topic} has no finite points", frame=index)
        t_ns = _stamp_ns(msg.header.stamp) or int(log_time)  # a zero stamp: fall back to the log time
        try:
            pose = poses.pose(msg.header.frame_id, t_ns)
        except TfError as exc:
            note = (
                f" (the pose scan stopped early at unreadable data: {poses.damage})" if poses.damage else ""
            )
            raise FrameError(self.path, f"no pose at {t_ns} ns: {exc}{note}", frame=index) from None
        return Frame(t_ns=t_ns, points=points, sensor_pose=pose, index=index, source=str(self.path))

    def pose_source(self, log: MessageLog, topics: dict[str, Topic]) -> PoseSource:
        """Where the sweeps' poses come from, following ``options.poses`` and the topics at hand."""
        opts = self.options
        if opts.poses != "auto":  # identity or estimated: the log's own poses are not used
            return PoseSource(self.path, None, None, opts.poses)
        tf_topics = sorted(t.name for t in topics.values() if t.msgtype == TFMESSAGE)
        odom_topics = sorted(t.name for t in topics.values() if t.msgtype == ODOMETRY)
        odom = opts.odometry_topic
        if odom is not None:
            if odom not in topics:
                raise ReaderError(self.path, f"no odometry topic {odom!r}; {describe_topics(topics)}")
            if topics[odom].msgtype != ODOMETRY:
                raise ReaderError(self.path, f"topic {odom!r} is {topics[odom].msgtype}, not {ODOMETRY}")
        elif not any(not name.endswith("tf_static") for name in tf_topics):
            # No moving tf: the only Odometry topic (chained through the static transforms) is the motion.
            what = "only static tf" if tf_topics else "no tf"
            if len(odom_topics) > 1:
                raise ReaderError(
                    self.path,
                    f"{what} and {len(odom_topics)} {ODOMETRY} topics ({', '.join(odom_topics)}): "
                    "choose one with --odom-topic",
                )
            if not odom_topics:
                raise ReaderError(
                    self.path,
                    f"the log has no poses ({what} and no {ODOMETRY} topic; {describe_topics(topics)}); "
                    f"use {POSE_FLAGS}",
                )
            odom = odom_topics[0]
        tf, damage = self._read_tf(log, tf_topics, odom)
        origin = f"{odom} + {', '.join(tf_topics)}" if odom and tf_topics else (odom or ", ".join(tf_topics))
        if len(tf) == 0:
            why = f" before unreadable data ({damage})" if damage else ""
            raise ReaderError(self.path, f"{origin} hold no transforms{why}; use {POSE_FLAGS}")
        return PoseSource(self.path, tf, opts.fixed_frame, origin, damage)

    def _read_tf(
        self, log: MessageLog, tf_topics: list[str], odom: str | None
    ) -> tuple[TfBuffer, str | None]:
        """A tf buffer of every transform in ``tf_topics`` and, when given, the odometry topic.

        Odometry owns its child frame: /tf transforms into that frame are left out. Undecodable
        messages and transforms with non-finite values are left out too (they cost only the sweeps
        that needed them). Damage is skipped where the backend can, else it ends the scan; its
        description is returned with the buffer for the error messages of sweeps left without a pose.
        """
        tf = TfBuffer()
        damage = None
        odometry: list[tuple[str, str, int, tuple, tuple]] = []
        transforms: list[tuple[str, str, int, tuple, tuple, bool]] = []
        wanted = [*tf_topics, *([odom] if odom else [])]
        try:
            for topic, _, raw in log.raw_messages(wanted):
                if isinstance(raw, Skipped):
                    damage = raw.problem
                    continue
                try:
                    msg = log.decode(topic, raw)
                except Exception:
                    continue
                if topic == odom:
                    p = msg.pose.pose
                    odometry.append(
                        (
                            msg.header.frame_id,
                            msg.child_frame_id,
                            _stamp_ns(msg.header.stamp),
                            _vec(p.position),
                            _quat(p.orientation),
                        )
                    )
                    continue
                static = topic.endswith("tf_static")
                for tr in msg.transforms:
                    transforms.append(
                        (
                            tr.header.frame_id,
                            tr.child_frame_id,
                            _stamp_ns(tr.header.stamp),
                            _vec(tr.transform.translation),
                            _quat(tr.transform.rotation),
                            static,
                        )
                    )
        except Exception as exc:  # see the docstring
            damage = describe_error(exc)
        odom_children = {child.lstrip("/") for _, child, *_ in odometry}
        if "" in odom_children:
            raise ReaderError(self.path, f"odometry on {odom} has an empty child_frame_id")
        samples = [(*o, False) for o in odometry] + [
            t for t in transforms if t[1].lstrip("/") not in odom_children
        ]
        for parent, child, t_ns, trans, rot, static in samples:
            try:
                tf.add(parent, child, t_ns, trans, rot, static=static)
            except ValueError:
                continue  # a non-finite or zero-length sample
            except TfError as exc:
                raise ReaderError(self.path, f"inconsistent tf: {exc}") from None
        return tf, damage


def check_log_file(path: Path, magic: bytes, what: str) -> None:
    """Refuse a log file that is not a regular file, is empty, or does not start with ``magic``."""
    try:
        mode = path.stat().st_mode
        if not stat.S_ISREG(mode):
            raise ReaderError(path, "not a regular file (a FIFO or device?)")
        if path.stat().st_size == 0:
            raise ReaderError(path, "empty file (0 bytes)")
        with path.open("rb") as f:
            head = f.read(len(magic))
    except OSError as exc:
        raise ReaderError(path, f"cannot read: {exc.strerror or exc}") from None
    if head != magic:
        raise ReaderError(path, f"cannot open: not {what}")


def describe_error(exc: BaseException) -> str:
    """An exception as ``Type: message`` for error texts."""
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


__all__ = [
    "MessageLog",
    "PoseSource",
    "RosLogSource",
    "Skipped",
    "Topic",
    "describe_error",
    "describe_topics",
    "select_pointcloud_topic",
]
