"""A simulated drive as an MCAP file the way ``ros2 bag record`` writes one: ROS 2 CDR messages.

Profile ``ros2``, one ``ros2msg`` schema per message type (the full definition with its
dependencies), ``cdr`` channels carrying their offered QoS, zstd-compressed chunks with CRCs, and the
summary section (chunk index, statistics). Messages: PointCloud2 on ``/velodyne_points``, TFMessage
on ``/tf`` and ``/tf_static``, Odometry on ``/odom`` (see :mod:`gridgen.synth.ros_messages`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Collection, Iterable
from pathlib import Path
from typing import Any

from gridgen.synth.ros_messages import DriveFrame, MessageFactory, RosNames, drive_messages

_QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: {durability}\n"
    "  deadline:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  avoid_ros_namespace_conventions: false"
)


def offered_qos(latched: bool) -> str:
    """The offered QoS profile YAML of a topic (transient-local durability for latched ones)."""
    return _QOS.format(durability=1 if latched else 2)


def write_mcap(
    frames: Iterable[DriveFrame],
    path: Path | str,
    names: RosNames = RosNames(),
    include: Collection[str] | None = None,
) -> Path:
    """Write a drive as an MCAP file of ROS 2 CDR messages (replaces ``path``); returns the path.

    ``include`` keeps only those topics (all when None), e.g. to make a log without tf. The file is
    written as ``<path>.partial`` and renamed when complete, so an interrupted run leaves no
    truncated log under the final name.
    """
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    store = get_typestore(Stores.ROS2_HUMBLE)
    factory = MessageFactory(store)
    schemas: dict[str, int] = {}
    channels: dict[str, int] = {}
    sequence: dict[str, int] = {}
    with partial.open("wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="gridgen synth")
        for topic, t_ns, msgtype, msg in drive_messages(frames, factory, names):
            if include is not None and topic not in include:
                continue
            if msgtype not in schemas:
                msgdef, _ = store.generate_msgdef(msgtype, ros_version=2)
                schemas[msgtype] = writer.register_schema(
                    name=msgtype, encoding="ros2msg", data=msgdef.encode()
                )
            if topic not in channels:
                channels[topic] = writer.register_channel(
                    topic=topic,
                    message_encoding="cdr",
                    schema_id=schemas[msgtype],
                    metadata={"offered_qos_profiles": offered_qos(topic == names.tf_static_topic)},
                )
                sequence[topic] = 0
            data = store.serialize_cdr(msg, msgtype)
            writer.add_message(
                channel_id=channels[topic],
                log_time=t_ns,
                publish_time=t_ns,
                data=bytes(data),
                sequence=sequence[topic],
            )
            sequence[topic] += 1
        writer.finish()
    os.replace(partial, path)
    return path


def synthesize_mcap(
    out_dir: Path | str,
    drives: int = 1,
    frames: int = 200,
    seed: int = 0,
    progress: Any = None,
    world: str = "varied",
) -> list[Path]:
    """Simulate ``drives`` drives of ``frames`` sweeps; write each as ``out_dir/drive_NNNN.mcap``.

    ``progress`` is a callable called with 1 after every sweep, or a tqdm-like object, and ``world`` the
    world drawn (both as for ``synthesize_kitti``).
    """
    return synthesize(write_mcap, ".mcap", out_dir, drives, frames, seed, progress, world)


def synthesize(
    write: Callable[[Iterable[DriveFrame], Path], Path],
    suffix: str,
    out_dir: Path | str,
    drives: int,
    frames: int,
    seed: int,
    progress: Any,
    world: str = "varied",
) -> list[Path]:
    """Simulate the drives of world ``seed``; write each with ``write`` as ``drive_NNNN<suffix>``."""
    from gridgen.synth.drive import simulated_drives

    return [
        write(sweeps, Path(out_dir) / f"drive_{d + 1:04d}{suffix}")
        for d, sweeps in simulated_drives(seed, drives, frames, world, progress)
    ]


__all__ = ["offered_qos", "synthesize", "synthesize_mcap", "write_mcap"]
