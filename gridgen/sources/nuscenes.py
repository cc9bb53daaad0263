"""nuScenes: a dataroot's JSON tables and LIDAR_TOP sweeps, one log per scene, read with plain NumPy.

Layout (as the dataset ships it; the devkit is not needed)::

    <dataroot>/v1.0-mini/{scene,sample,sample_data,ego_pose,calibrated_sensor,sensor,
                          sample_annotation,instance,category,...}.json   (or v1.0-trainval, v1.0-test)
    <dataroot>/samples/LIDAR_TOP/*.pcd.bin    keyframes
    <dataroot>/sweeps/LIDAR_TOP/*.pcd.bin     the sweeps between them; float32 × 5 a point: x, y, z,
                                              intensity, ring

A log is one scene, named by the scene's name (``scene-0061``: its shard is ``scene-0061.h5``) and addressed
as the path ``<dataroot>/<version>/<scene name>``, which is no file on disk: ``gridgen convert`` takes that
path (one scene), or the dataroot, a version folder or a folder above them (every scene of every version
folder found).

Sweeps are the scene's LIDAR_TOP ``sample_data`` records in the order of their prev/next chain (keyframes
and the sweeps in between). The LiDAR spins at 20 Hz; **by default every second sweep is read** (10 Hz, like
the paper's KITTI drives), counted from each keyframe, so that every keyframe is kept, and a sweep one sweep
before the next keyframe is dropped; ``--every-sweep`` (``SourceOptions.every_sweep``) reads all of them.

The sensor frame is LIDAR_TOP's turned by +90° about z, so that x points forward and y left as gridgen's
vehicle grids expect (LIDAR_TOP itself has x right, y forward): a point (x, y, z) of the file is
(y, −x, z) here, and ``sensor_pose = ego_pose · calibrated_sensor · Rz(90°)`` (quaternions w, x, y, z).

Boxes follow the devkit's ``NuScenes.get_boxes``: a keyframe has its sample's annotations; a sweep between
keyframes has those of the next keyframe's sample, each instance also annotated at the previous keyframe
interpolated to the sweep's time (centre linearly, rotation by slerp). Velocities are the devkit's
``box_velocity`` (centred difference of the neighbouring annotations' centres over their time, NaN when
none or more than 1.5 s apart, 3 s centred), interpolated the same way between keyframes (the finite one
when the other is NaN); ``speed_mps`` is its horizontal norm, 0 where it is NaN.
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gridgen.errors import FrameError, ReaderError
from gridgen.frame import Frame, empty_boxes, is_moving
from gridgen.geometry import quaternions_to_matrices, slerp, transform_matrix
from gridgen.sources import register_source
from gridgen.sources.base import FrameErrorHandler, LogSource, raise_error
from gridgen.sources.points import finite_points, read_float32_records
from gridgen.sources.waymo_geometry import track_id

LIDAR_CHANNEL = "LIDAR_TOP"
POINT_FLOATS = 5  # x, y, z, intensity, ring
TABLES = (
    "scene",
    "sample",
    "sample_data",
    "ego_pose",
    "calibrated_sensor",
    "sensor",
    "sample_annotation",
    "instance",
    "category",
)
"""The tables the reader needs (the devkit also loads attribute, visibility, log and map)."""
SKIPPED_FOLDERS = frozenset({"samples", "sweeps", "maps", "lidarseg", "panoptic", "can_bus"})
MAX_TIME_DIFF_S = 1.5  # the devkit's box_velocity default
# Rz(+90°): the LIDAR_TOP frame (x right, y forward) → gridgen's sensor frame (x forward, y left)
FORWARD = np.array([[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
CATEGORY_PREFIXES = (
    ("vehicle.car", b"car"),
    ("vehicle.truck", b"truck"),
    ("vehicle.bus.", b"bus"),
    ("vehicle.bicycle", b"cyclist"),
    ("vehicle.motorcycle", b"cyclist"),
    ("vehicle.emergency.ambulance", b"van"),
    ("vehicle.emergency.police", b"car"),
    ("vehicle.trailer", b"vehicle"),
    ("vehicle.construction", b"vehicle"),
    ("vehicle.", b"vehicle"),
    ("human.pedestrian.", b"pedestrian"),
    ("animal", b"animal"),
    ("movable_object.barrier", b"barrier"),
    ("movable_object.trafficcone", b"traffic_cone"),
    ("movable_object.", b"movable_object"),
    ("static_object.", b"static_object"),
)
"""nuScenes category name prefix → gridgen category, first match wins (``unknown`` when none does)."""


def category_of(name: str) -> bytes:
    """The gridgen category of a nuScenes category name (``vehicle.bus.rigid`` → ``bus``)."""
    for prefix, category in CATEGORY_PREFIXES:
        whole = name == prefix or name.startswith(prefix + ".")
        if name.startswith(prefix) if prefix.endswith(".") else whole:
            return category
    return b"unknown"


def xyzw(q: object) -> np.ndarray:
    """A nuScenes quaternion (w, x, y, z) in ``gridgen.geometry``'s order (x, y, z, w)."""
    return np.asarray(q, dtype=np.float64).reshape(4)[[1, 2, 3, 0]]


def transform(translation: object, rotation: object) -> np.ndarray:
    """4×4 transform of a nuScenes record's ``translation`` (x, y, z) and ``rotation`` (w, x, y, z)."""
    return transform_matrix(np.asarray(translation, dtype=np.float64), xyzw(rotation))


def read_lidar_bin(path: Path, index: int) -> np.ndarray:
    """The finite points of one ``.pcd.bin`` sweep, (N, 4) float32 x, y, z, intensity in the forward frame."""
    raw = read_float32_records(path, index, POINT_FLOATS)
    points = np.empty((len(raw), 4), dtype=np.float32)
    points[:, 0], points[:, 1], points[:, 2], points[:, 3] = raw[:, 1], -raw[:, 0], raw[:, 2], raw[:, 3]
    return finite_points(points, path, index)


@dataclass
class Annotation:
    """One ``sample_annotation`` record, its geometry as arrays and its devkit velocity."""

    token: str
    instance: str
    category: bytes
    translation: np.ndarray
    size: np.ndarray  # width, length, height
    rotation: np.ndarray  # x, y, z, w (gridgen.geometry's order)
    velocity: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    track: int = 0  # the instance's track id in a shard's boxes (``waymo_geometry.track_id``)


@dataclass
class LidarRecord:
    """One LIDAR_TOP ``sample_data`` record."""

    token: str
    sample: str
    timestamp_us: int
    filename: str
    is_key_frame: bool
    ego_pose: str
    calibrated_sensor: str
    prev: str
    next: str


class TableIndex:
    """The LIDAR_TOP sweeps, poses and annotations of one version folder, loaded from its JSON tables."""

    def __init__(self, version_dir: Path) -> None:
        self.version_dir = version_dir
        tables = {name: read_table(version_dir, name) for name in TABLES}
        self.scenes = {
            _field(r, "name", version_dir, "scene"): _field(r, "first_sample_token", version_dir, "scene")
            for r in tables["scene"]
        }
        self.samples = {
            _field(r, "token", version_dir, "sample"): (
                int(_field(r, "timestamp", version_dir, "sample")),
                _field(r, "prev", version_dir, "sample"),
            )
            for r in tables["sample"]
        }
        lidar_sensors = {
            _field(r, "token", version_dir, "sensor")
            for r in tables["sensor"]
            if r.get("channel") == LIDAR_CHANNEL
        }
        self.calibrations = {
            _field(r, "token", version_dir, "calibrated_sensor"): r
            for r in tables["calibrated_sensor"]
            if r.get("sensor_token") in lidar_sensors
        }
        self.lidar: dict[str, LidarRecord] = {}
        self.keyframe_of: dict[str, str] = {}  # sample token → its LIDAR_TOP keyframe sample_data token
        for r in tables["sample_data"]:
            if r.get("calibrated_sensor_token") not in self.calibrations:
                continue
            record = _lidar_record(r, version_dir)
            self.lidar[record.token] = record
            if record.is_key_frame:
                self.keyframe_of[record.sample] = record.token
        wanted = {r.ego_pose for r in self.lidar.values()}
        self.ego_poses = {
            r["token"]: r for r in tables["ego_pose"] if isinstance(r, dict) and r.get("token") in wanted
        }
        self._annotations(tables, version_dir)

    def _annotations(self, tables: dict[str, list], version_dir: Path) -> None:
        categories = {
            _field(r, "token", version_dir, "category"): _field(r, "name", version_dir, "category")
            for r in tables["category"]
        }
        instance_category = {}
        for r in tables["instance"]:
            token = _field(r, "token", version_dir, "instance")
            instance_category[token] = categories.get(r.get("category_token"), "")
        self.anns: dict[str, Annotation] = {}
        self.by_sample: dict[str, list[Annotation]] = {}
        links: dict[str, tuple[str, str, str]] = {}
        where = version_dir / "sample_annotation.json"
        track_of = functools.cache(track_id)  # one hash per instance, not per annotation
        for r in tables["sample_annotation"]:
            try:
                ann = Annotation(
                    token=r["token"],
                    instance=r["instance_token"],
                    category=category_of(instance_category.get(r["instance_token"], "")),
                    translation=np.asarray(r["translation"], dtype=np.float64).reshape(3),
                    size=np.asarray(r["size"], dtype=np.float64).reshape(3),
                    rotation=xyzw(r["rotation"]),
                    track=track_of(r["instance_token"]),
                )
                links[ann.token] = (r["sample_token"], r["prev"], r["next"])
            except (KeyError, TypeError, ValueError) as exc:
                raise ReaderError(where, f"bad sample_annotation record: {_describe(exc)}") from None
            self.anns[ann.token] = ann
            self.by_sample.setdefault(r["sample_token"], []).append(ann)
        for token, (sample, prev, nxt) in links.items():
            self.anns[token].velocity = self._velocity(token, sample, prev, nxt, links)

    def _velocity(self, token: str, sample: str, prev: str, nxt: str, links: dict) -> np.ndarray:
        """The devkit's ``box_velocity``: centred difference over the neighbouring annotations' times."""
        has_prev, has_next = prev in self.anns, nxt in self.anns
        if not has_prev and not has_next:
            return np.full(3, np.nan)
        first = prev if has_prev else token
        last = nxt if has_next else token
        t_first = 1e-6 * self.samples[links[first][0]][0] if links[first][0] in self.samples else math.nan
        t_last = 1e-6 * self.samples[links[last][0]][0] if links[last][0] in self.samples else math.nan
        diff = t_last - t_first
        limit = MAX_TIME_DIFF_S * (2 if has_prev and has_next else 1)
        if not 0 < diff <= limit:  # NaN too; a zero or negative time difference (broken tables) as well
            return np.full(3, np.nan)
        return (self.anns[last].translation - self.anns[first].translation) / diff

    def chain(self, scene: str) -> list[LidarRecord]:
        """The scene's LIDAR_TOP sweeps in prev/next chain order (the start of the scene to its end)."""
        scene_path = self.version_dir / "scene.json"
        first_sample = self.scenes.get(scene)
        if first_sample is None:
            raise ReaderError(scene_path, f"no scene named {scene!r}")
        token = self.keyframe_of.get(first_sample)
        where = self.version_dir / "sample_data.json"
        if token is None:
            raise ReaderError(where, f"scene {scene}: no {LIDAR_CHANNEL} keyframe for its first sample")
        seen = {token}
        while self.lidar[token].prev:
            token = self._linked(token, self.lidar[token].prev, seen, where)
        records = [self.lidar[token]]
        seen = {token}
        while records[-1].next:
            records.append(self.lidar[self._linked(records[-1].token, records[-1].next, seen, where)])
        return records

    def _linked(self, token: str, other: str, seen: set[str], where: Path) -> str:
        if other not in self.lidar:
            raise ReaderError(
                where, f"sample_data {token} links to {other}, which is no {LIDAR_CHANNEL} record"
            )
        if other in seen:
            raise ReaderError(where, f"the prev/next chain of {LIDAR_CHANNEL} loops at {other}")
        seen.add(other)
        return other

    def sensor_pose(self, record: LidarRecord) -> np.ndarray | str:
        """``ego_pose · calibrated_sensor · Rz(90°)`` of a sweep, or why it cannot be had."""
        ego = self.ego_poses.get(record.ego_pose)
        if ego is None:
            return f"no ego_pose record {record.ego_pose!r}"
        calib = self.calibrations[record.calibrated_sensor]
        try:
            return (
                transform(ego["translation"], ego["rotation"])
                @ transform(calib["translation"], calib["rotation"])
                @ FORWARD
            )
        except (KeyError, TypeError, ValueError) as exc:
            return f"bad ego_pose or calibrated_sensor record: {_describe(exc)}"

    def world_boxes(self, record: LidarRecord) -> list[tuple[Annotation, np.ndarray, np.ndarray, np.ndarray]]:
        """(annotation, centre, rotation quaternion, velocity) in the world at the sweep, as ``get_boxes``."""
        sample = self.samples.get(record.sample)
        if sample is None:
            return []
        current = self.by_sample.get(record.sample, [])
        t1, prev_sample = sample
        if record.is_key_frame or not prev_sample or prev_sample not in self.samples:
            return [(a, a.translation, a.rotation, a.velocity) for a in current]
        t0 = self.samples[prev_sample][0]
        before = {a.instance: a for a in self.by_sample.get(prev_sample, [])}
        t = max(t0, min(t1, record.timestamp_us))
        amount = (t - t0) / (t1 - t0) if t1 != t0 else 0.0
        out = []
        for a in current:
            b = before.get(a.instance)
            if b is None:
                out.append((a, a.translation, a.rotation, a.velocity))
                continue
            centre = b.translation + amount * (a.translation - b.translation)  # np.interp, t clamped
            velocity = _blend(b.velocity, a.velocity, amount)
            out.append((a, centre, slerp(b.rotation, a.rotation, amount), velocity))
        return out


def _blend(v0: np.ndarray, v1: np.ndarray, amount: float) -> np.ndarray:
    """Linear interpolation of two velocities; the finite one when the other is NaN."""
    if not np.isfinite(v0).all():
        return v1
    if not np.isfinite(v1).all():
        return v0
    return v0 + amount * (v1 - v0)


def boxes_in_sensor(world: list, sensor_pose: np.ndarray) -> np.ndarray:
    """``BOX_DTYPE`` table of world boxes (``TableIndex.world_boxes``) in the frame of ``sensor_pose``."""
    boxes = empty_boxes(len(world))
    if not world:
        return boxes
    inverse = np.linalg.inv(sensor_pose)
    rot, shift = inverse[:3, :3], inverse[:3, 3]
    centres = np.array([c for _, c, _, _ in world]) @ rot.T + shift
    headings = quaternions_to_matrices(np.array([q for _, _, q, _ in world]))[:, :, 0] @ rot.T
    velocity = np.array([v for _, _, _, v in world])
    speed = np.nan_to_num(np.hypot(velocity[:, 0], velocity[:, 1]), nan=0.0)
    sizes = np.array([a.size for a, _, _, _ in world])
    boxes["track_id"] = [a.track for a, _, _, _ in world]
    boxes["category"] = [a.category for a, _, _, _ in world]
    boxes["x"], boxes["y"], boxes["z"] = centres[:, 0], centres[:, 1], centres[:, 2]
    boxes["length"], boxes["width"], boxes["height"] = sizes[:, 1], sizes[:, 0], sizes[:, 2]
    boxes["yaw"] = np.arctan2(headings[:, 1], headings[:, 0])
    boxes["speed_mps"] = speed
    boxes["moving"] = [is_moving(c, float(s)) for c, s in zip(boxes["category"], speed, strict=True)]
    return boxes


def read_table(version_dir: Path, name: str) -> list[dict]:
    """One JSON table (a list of records) of a version folder; ReaderError naming the file otherwise."""
    path = version_dir / f"{name}.json"
    if not path.is_file():
        raise ReaderError(
            path, f"missing nuScenes table {name}.json (the {version_dir.name} tables are incomplete)"
        )
    try:
        with path.open("rb") as f:
            table = json.load(f)
    except json.JSONDecodeError as exc:
        raise ReaderError(
            path, f"cannot parse JSON table (cut or corrupt?): {exc.msg} at char {exc.pos}"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ReaderError(path, f"cannot read JSON table: {_describe(exc)}") from None
    if not isinstance(table, list):
        raise ReaderError(
            path, f"not a nuScenes table (a JSON list of records), but a {type(table).__name__}"
        )
    return table


def _field(record: object, key: str, version_dir: Path, table: str) -> object:
    if not isinstance(record, dict) or key not in record:
        raise ReaderError(version_dir / f"{table}.json", f"a {table} record has no {key!r}")
    return record[key]


def _lidar_record(r: dict, version_dir: Path) -> LidarRecord:
    try:
        return LidarRecord(
            token=r["token"],
            sample=r["sample_token"],
            timestamp_us=int(r["timestamp"]),
            filename=str(r["filename"]),
            is_key_frame=bool(r["is_key_frame"]),
            ego_pose=r["ego_pose_token"],
            calibrated_sensor=r["calibrated_sensor_token"],
            prev=r["prev"],
            next=r["next"],
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ReaderError(
            version_dir / "sample_data.json", f"bad sample_data record: {_describe(exc)}"
        ) from None


def _describe(exc: BaseException) -> str:
    return f"missing field {exc}" if isinstance(exc, KeyError) else f"{type(exc).__name__}: {exc}"


def every_second(records: list[LidarRecord]) -> list[int]:
    """Chain positions kept at 10 Hz: every keyframe, every second sweep after it, none one sweep before the
    next keyframe."""
    keys = [i for i, r in enumerate(records) if r.is_key_frame]
    kept = []
    last_key, upcoming = 0, iter(keys)
    next_key = next(upcoming, None)
    for i, record in enumerate(records):
        if next_key is not None and i > next_key:
            next_key = next(upcoming, None)
        if record.is_key_frame:
            last_key = i
            kept.append(i)
            continue
        if (i - last_key) % 2 == 0 and (next_key is None or next_key - i >= 2):
            kept.append(i)
    return kept


_CACHE: dict[str, tuple[tuple, TableIndex]] = {}


def table_index(version_dir: Path) -> TableIndex:
    """The version folder's ``TableIndex``, loaded once per process while its tables are unchanged."""
    key = str(version_dir.resolve())
    stamp = tuple(_stat(version_dir / f"{name}.json") for name in TABLES)
    cached = _CACHE.get(key)
    if cached is not None and cached[0] == stamp:
        return cached[1]
    index = TableIndex(version_dir)
    _CACHE.clear()  # one version folder at a time: trainval's tables are large
    _CACHE[key] = (stamp, index)
    return index


def _stat(path: Path) -> tuple[int, int]:
    try:
        st = path.stat()
    except OSError:
        return (-1, -1)
    return (st.st_size, st.st_mtime_ns)


def is_version_dir(path: Path) -> bool:
    """A nuScenes table folder: ``scene.json`` plus ``sample_data.json`` or a ``v1.0-…`` name."""
    return (path / "scene.json").is_file() and (
        path.name.startswith("v1.0") or (path / "sample_data.json").is_file()
    )


def scene_names(version_dir: Path) -> list[str]:
    """The names of the scenes in a version folder's ``scene.json``."""
    names = []
    for record in read_table(version_dir, "scene"):
        names.append(str(_field(record, "name", version_dir, "scene")))
    return names


@register_source
class NuScenesSource(LogSource):
    """One nuScenes scene of a dataroot (LIDAR_TOP); ``path`` is ``<dataroot>/<version>/<scene name>``."""

    format = "nuscenes"
    uses_options = ("every_sweep",)

    @property
    def version_dir(self) -> Path:
        """The folder of the JSON tables (``<dataroot>/v1.0-mini``)."""
        return self.path.parent

    @property
    def dataroot(self) -> Path:
        """The folder the tables' file names are relative to."""
        return self.path.parent.parent

    @property
    def name(self) -> str:
        """The scene's name (``scene-0061``)."""
        return self.path.name

    @classmethod
    def detect(cls, path: Path) -> bool:
        """A scene path: ``<version folder>/<scene name>`` (no file of that name)."""
        path = Path(path)
        return (
            not path.exists() and is_version_dir(path.parent) and path.name in _safe_scene_names(path.parent)
        )

    @classmethod
    def find(cls, root: Path) -> list[Path]:
        """Every scene of every version folder at or below ``root`` (a dataroot, a version folder, above)."""
        root = Path(root)
        if cls.detect(root):
            return [root]
        if root.is_file():  # a table of a version folder stands for the folder; any other file is no scene
            if root.suffix != ".json" or not is_version_dir(root.parent):
                return []
            root = root.parent
        if not root.is_dir():
            return []
        found = []
        for version_dir in _version_dirs(root):
            found.extend(version_dir / name for name in scene_names(version_dir))
        return sorted(found)

    def records(self) -> list[LidarRecord]:
        """The sweeps read: the whole chain with ``every_sweep``, else every second one (10 Hz)."""
        chain = table_index(self.version_dir).chain(self.name)
        if self.options.every_sweep:
            return chain
        return [chain[i] for i in every_second(chain)]

    def __len__(self) -> int:
        return len(self.records())

    def identity(self) -> dict[str, object]:
        """The version folder's tables and the scene's sweep files (sizes, times), and the rate read."""
        index = table_index(self.version_dir)
        files = [self.version_dir / f"{name}.json" for name in TABLES]
        files += [self.dataroot / r.filename for r in index.chain(self.name)]
        stats = [s for s in map(_stat, files) if s[0] >= 0]
        return {
            "path": str(self.path.resolve()),
            "files": len(stats),
            "bytes": sum(s[0] for s in stats),
            "mtime_ns": max((s[1] for s in stats), default=0),
            "every_sweep": self.options.every_sweep,
        }

    def read_frames(self, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
        """The scene's sweeps in chain order, with poses and boxes; bad sweeps go to ``on_error``."""
        index = table_index(self.version_dir)
        chain = index.chain(self.name)
        kept = range(len(chain)) if self.options.every_sweep else every_second(chain)
        return self._frames(index, chain, kept, on_error)

    def _frames(self, index: TableIndex, chain: list[LidarRecord], kept, on_error) -> Iterator[Frame]:
        for i in kept:
            record = chain[i]
            path = self.dataroot / record.filename
            pose = index.sensor_pose(record)
            try:
                if isinstance(pose, str) and self.options.poses == "auto":
                    raise FrameError(path, pose, frame=i)
                points = read_lidar_bin(path, i)
            except FrameError as err:
                on_error(err)
                continue
            boxes = (
                empty_boxes() if isinstance(pose, str) else boxes_in_sensor(index.world_boxes(record), pose)
            )
            yield Frame(
                t_ns=record.timestamp_us * 1000,
                points=points,
                sensor_pose=pose if self.options.poses == "auto" else np.eye(4),
                boxes=boxes,
                index=i,
                source=str(path),
            )


def _safe_scene_names(version_dir: Path) -> list[str]:
    try:
        return scene_names(version_dir)
    except ReaderError:
        return []


def _version_dirs(root: Path) -> list[Path]:
    """Version folders at or below ``root``, not descending into the sweep, map and label folders."""
    if is_version_dir(root):
        return [root]
    out = []
    for folder, children, files in os.walk(root):
        if "scene.json" in files and is_version_dir(Path(folder)):
            out.append(Path(folder))
            children.clear()
            continue
        children[:] = [c for c in children if c not in SKIPPED_FOLDERS and not c.startswith(".")]
    return sorted(out)


__all__ = ["NuScenesSource", "TableIndex", "category_of", "every_second", "xyzw"]
