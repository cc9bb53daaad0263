"""Writes simulated drives as a nuScenes dataroot (``v1.0-mini``), a scene per drive, as the devkit reads it.

``<dataroot>/v1.0-mini/`` holds the 13 tables the devkit loads (attribute, calibrated_sensor, category,
ego_pose, instance, log, map, sample, sample_annotation, sample_data, scene, sensor, visibility; 32-hex
tokens, prev/next chains), ``maps/<token>.png`` a blank semantic-prior mask, and the sweeps are
``samples/LIDAR_TOP/*.pcd.bin`` (keyframes) and ``sweeps/LIDAR_TOP/*.pcd.bin`` (float32 × 5 a point: x, y,
z, intensity 0-255, ring) in the LIDAR_TOP frame (x right, y forward, z up).

Every sweep of a drive is a LIDAR_TOP ``sample_data``; every ``KEYFRAME_EVERY``-th one (from the first) is a
keyframe with its ``sample`` and the synthetic world's boxes within ``ANNOTATION_RANGE_M`` as
``sample_annotation`` records of their instances; a sweep between keyframes belongs to the next keyframe's
sample, those after the last keyframe to the last one. The synthetic world simulates 10 Hz, so its sweeps are
written with their true times, 100 ms apart (real nuScenes: 50 ms, 20 Hz): ten sweeps to a keyframe makes
1 Hz keyframes where real ones are 2 Hz, and the reader's default of every second sweep gives 5 Hz shards
here (``--every-sweep``: 10 Hz). Scenes are named ``synth-NNNN``, never an official scene name, so a split
of the official scenes never takes a synthetic one for real data. The same seed writes the same bytes.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import shutil
import struct
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from gridgen.geometry import matrix_to_quaternion
from gridgen.synth.drive import SimFrame, simulated_drives

VERSION = "v1.0-mini"
KEYFRAME_EVERY = 10
ANNOTATION_RANGE_M = 50.0
# LIDAR_TOP (x right, y forward) in the velodyne frame of the simulation (x forward, y left): Rz(-90°)
VELO_FROM_LIDAR_TOP = np.array(
    [[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]]
)
CATEGORIES = (
    "animal",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.debris",
    "movable_object.pushable_pullable",
    "movable_object.trafficcone",
    "static_object.bicycle_rack",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
)
SIM_CATEGORIES = {
    "car": "vehicle.car",
    "van": "vehicle.car",  # nuScenes has no van class
    "truck": "vehicle.truck",
    "tram": "vehicle.bus.rigid",  # nor a tram class
    "pedestrian": "human.pedestrian.adult",
    "cyclist": "vehicle.bicycle",
    "misc": "movable_object.pushable_pullable",
}
ATTRIBUTES = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
)
VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))


def token(*parts: object) -> str:
    """A deterministic 32-hex nuScenes token of ``parts``."""
    return hashlib.blake2b(repr(parts).encode(), digest_size=16).hexdigest()


def quaternion(rotation: np.ndarray) -> list[float]:
    """The unit quaternion (w, x, y, z) of a 3×3 rotation, w ≥ 0: nuScenes' order of
    ``gridgen.geometry.matrix_to_quaternion``."""
    x, y, z, w = matrix_to_quaternion(rotation)
    return [float(w), float(x), float(y), float(z)]


def lidar_top_points(points: np.ndarray) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity (0-255), ring in LIDAR_TOP of (N, 4) velodyne-frame points."""
    out = np.empty((len(points), 5), dtype="<f4")
    out[:, 0], out[:, 1], out[:, 2] = -points[:, 1], points[:, 0], points[:, 2]
    out[:, 3] = np.clip(points[:, 3] * 255.0, 0.0, 255.0)
    elevation = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
    low, high = (float(elevation.min()), float(elevation.max())) if len(points) else (0.0, 1.0)
    out[:, 4] = np.clip(np.floor((elevation - low) / max(high - low, 1e-9) * 32), 0, 31)
    return out


def blank_png(size: int = 8) -> bytes:
    """A ``size``² 8-bit grayscale PNG of zeros (the devkit only checks that the map file exists)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", size, size, 8, 0, 0, 0, 0)
    rows = b"".join(b"\x00" + bytes(size) for _ in range(size))
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )


def _attribute(category: str, moving: bool) -> str:
    if category.startswith("vehicle.bicycle"):
        return "cycle.with_rider"
    if category.startswith("vehicle."):
        return "vehicle.moving" if moving else "vehicle.parked"
    if category.startswith("human."):
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return ""


def _visibility(n_points: int) -> str:
    return "4" if n_points >= 50 else "3" if n_points >= 20 else "2" if n_points >= 5 else "1"


class NuScenesWriter:
    """Collects scenes (``add_scene``) into one dataroot; ``close`` writes the tables."""

    def __init__(self, dataroot: str | Path, version: str = VERSION, seed: int = 0) -> None:
        self.root = Path(dataroot)
        self.version = version
        self.seed = seed
        self.tables: dict[str, list[dict]] = {
            name: []
            for name in (
                "attribute",
                "calibrated_sensor",
                "category",
                "ego_pose",
                "instance",
                "log",
                "map",
                "sample",
                "sample_annotation",
                "sample_data",
                "scene",
                "sensor",
                "visibility",
            )
        }
        self.sensor = token(seed, "sensor", "LIDAR_TOP")
        self.tables["sensor"].append({"token": self.sensor, "channel": "LIDAR_TOP", "modality": "lidar"})
        self.categories = {name: token(seed, "category", name) for name in CATEGORIES}
        self.tables["category"] = [
            {"token": t, "name": n, "description": f"{n} (synthetic world)"}
            for n, t in self.categories.items()
        ]
        self.attributes = {name: token(seed, "attribute", name) for name in ATTRIBUTES}
        self.tables["attribute"] = [
            {"token": t, "name": n, "description": n} for n, t in self.attributes.items()
        ]
        self.tables["visibility"] = [
            {"token": t, "level": level, "description": f"visibility of whole object is {level}"}
            for t, level in VISIBILITY
        ]
        for folder in ("samples", "sweeps"):
            (self.root / folder / "LIDAR_TOP").mkdir(parents=True, exist_ok=True)

    def add_scene(self, frames: Iterable[SimFrame], number: int, keyframe_every: int = KEYFRAME_EVERY) -> str:
        """Write one drive's sweeps as scene ``synth-<number>``; its tables are kept for ``close``."""
        name = f"synth-{number:04d}"
        scene, log = token(self.seed, "scene", name), token(self.seed, "log", name)
        records: list[dict] = []
        samples: list[dict] = []
        last_annotation: dict[int, dict] = {}
        instances: dict[int, dict] = {}
        calibrated = None
        logfile = ""
        for k, frame in enumerate(frames):
            if k == 0:
                start = dt.datetime.fromtimestamp(frame.t_ns // 10**9, tz=dt.timezone.utc)
                logfile = f"n000-{start.strftime('%Y-%m-%d-%H-%M-%S')}+0000"
                calibrated = self._calibration(name, frame)
            stamp_us = frame.t_ns // 1000
            key = k % keyframe_every == 0
            folder = "samples" if key else "sweeps"
            filename = f"{folder}/LIDAR_TOP/{logfile}__LIDAR_TOP__{stamp_us}.pcd.bin"
            lidar_top_points(frame.points).tofile(self.root / filename)
            ego = token(self.seed, name, "ego_pose", k)
            self.tables["ego_pose"].append(
                {
                    "token": ego,
                    "timestamp": stamp_us,
                    "rotation": quaternion(frame.imu_pose[:3, :3]),
                    "translation": [float(v) for v in frame.imu_pose[:3, 3]],
                }
            )
            if key:
                sample = {
                    "token": token(self.seed, name, "sample", k),
                    "timestamp": stamp_us,
                    "scene_token": scene,
                }
                samples.append(sample)
                self._annotate(name, sample["token"], frame, last_annotation, instances)
            records.append(
                {
                    "token": token(self.seed, name, "sample_data", k),
                    "sample_token": "",  # the next keyframe's sample, set below
                    "ego_pose_token": ego,
                    "calibrated_sensor_token": calibrated,
                    "timestamp": stamp_us,
                    "fileformat": "pcd",
                    "is_key_frame": key,
                    "height": 0,
                    "width": 0,
                    "filename": filename,
                }
            )
        if not records:
            raise ValueError(f"scene {name}: no frames")
        self._link(records, samples)
        self.tables["sample_data"].extend(records)
        self.tables["sample"].extend(samples)
        self.tables["instance"].extend(instances.values())
        self.tables["log"].append(
            {
                "token": log,
                "logfile": logfile,
                "vehicle": "n000",
                "date_captured": logfile[5:15],
                "location": "synthetic-town",
            }
        )
        self.tables["scene"].append(
            {
                "token": scene,
                "log_token": log,
                "nbr_samples": len(samples),
                "first_sample_token": samples[0]["token"],
                "last_sample_token": samples[-1]["token"],
                "name": name,
                "description": "gridgen synthetic world",
            }
        )
        return name

    def _calibration(self, name: str, frame: SimFrame) -> str:
        """The scene's LIDAR_TOP calibrated_sensor record (ego = the simulation's IMU frame)."""
        ego_from_lidar = np.linalg.inv(frame.imu_pose) @ frame.velo_pose @ VELO_FROM_LIDAR_TOP
        record = {
            "token": token(self.seed, name, "calibrated_sensor"),
            "sensor_token": self.sensor,
            "translation": [float(v) for v in ego_from_lidar[:3, 3]],
            "rotation": quaternion(ego_from_lidar[:3, :3]),
            "camera_intrinsic": [],
        }
        self.tables["calibrated_sensor"].append(record)
        return record["token"]

    def _annotate(
        self, name: str, sample: str, frame: SimFrame, last: dict[int, dict], instances: dict
    ) -> None:
        """The keyframe's boxes within range as sample_annotation records, chained per instance."""
        local, world = frame.boxes, frame.boxes_world
        for row in np.flatnonzero(np.hypot(local["x"], local["y"]) < ANNOTATION_RANGE_M):
            box = world[row]
            tid = int(box["track_id"])
            category = SIM_CATEGORIES.get(box["category"].decode(), "movable_object.pushable_pullable")
            record = {
                "token": token(self.seed, name, "sample_annotation", sample, tid),
                "sample_token": sample,
                "instance_token": token(self.seed, name, "instance", tid),
                "visibility_token": _visibility(int(frame.box_points[row])),
                "attribute_tokens": [
                    self.attributes[a] for a in [_attribute(category, bool(box["moving"]))] if a
                ],
                "translation": [float(box["x"]), float(box["y"]), float(box["z"])],
                "size": [float(box["width"]), float(box["length"]), float(box["height"])],
                "rotation": [float(np.cos(box["yaw"] / 2.0)), 0.0, 0.0, float(np.sin(box["yaw"] / 2.0))],
                "prev": "",
                "next": "",
                "num_lidar_pts": int(frame.box_points[row]),
                "num_radar_pts": 0,
            }
            before = last.get(tid)
            if before is not None:
                before["next"], record["prev"] = record["token"], before["token"]
                instances[tid]["nbr_annotations"] += 1
                instances[tid]["last_annotation_token"] = record["token"]
            else:
                instances[tid] = {
                    "token": record["instance_token"],
                    "category_token": self.categories[category],
                    "nbr_annotations": 1,
                    "first_annotation_token": record["token"],
                    "last_annotation_token": record["token"],
                }
            last[tid] = record
            self.tables["sample_annotation"].append(record)

    @staticmethod
    def _link(records: list[dict], samples: list[dict]) -> None:
        """prev/next of the sweeps and of the samples, and each sweep's sample (``_assign_samples``)."""
        for chain in (records, samples):
            for a, b in zip(chain, chain[1:], strict=False):
                a["next"], b["prev"] = b["token"], a["token"]
            chain[0]["prev"], chain[-1]["next"] = "", ""
        _assign_samples(records, samples)

    def close(self) -> Path:
        """Write the map mask and the 13 tables (into ``<version>.partial``, then renamed); the dataroot."""
        map_token = token(self.seed, "map")
        (self.root / "maps").mkdir(exist_ok=True)
        (self.root / "maps" / f"{map_token}.png").write_bytes(blank_png())
        self.tables["map"] = [
            {
                "token": map_token,
                "log_tokens": [r["token"] for r in self.tables["log"]],
                "category": "semantic_prior",
                "filename": f"maps/{map_token}.png",
            }
        ]
        final = self.root / self.version
        partial = final.with_name(final.name + ".partial")
        if partial.exists():
            shutil.rmtree(partial)
        partial.mkdir()
        for name, table in self.tables.items():
            (partial / f"{name}.json").write_text(json.dumps(table, indent=0), encoding="utf-8")
        if final.exists():
            shutil.rmtree(final)
        os.replace(partial, final)
        return self.root


def _assign_samples(records: list[dict], samples: list[dict]) -> None:
    """Each sweep's ``sample_token``: its own sample for a keyframe, else the next keyframe's (the last
    sample for the sweeps after the last keyframe), as in nuScenes."""
    keyframes = iter(reversed(samples))
    owner = samples[-1]["token"]
    for record in reversed(records):
        if record["is_key_frame"]:
            owner = next(keyframes)["token"]
        record["sample_token"] = owner


def synthesize_nuscenes(
    out_dir: str | Path,
    drives: int = 1,
    frames: int = 200,
    seed: int = 0,
    progress: Any = None,
    world: str = "varied",
) -> list[Path]:
    """Simulate ``drives`` drives of ``frames`` sweeps from ``seed``; write them as one nuScenes dataroot
    ``out_dir`` (scenes ``synth-0001``, …). Returns ``[out_dir]``: ``gridgen convert`` lists its scenes.

    ``progress`` and ``world`` as for ``synthesize_kitti``.
    """
    writer = NuScenesWriter(out_dir, seed=seed)
    for d, sweeps in simulated_drives(seed, drives, frames, world, progress):
        writer.add_scene(sweeps, d + 1)
    return [writer.close()]
