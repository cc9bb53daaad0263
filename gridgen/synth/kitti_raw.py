"""Writes simulated drives as complete KITTI raw "sync" drives, laid out as the real dataset.

``<base>/<date>/calib_{cam_to_cam,imu_to_velo,velo_to_cam}.txt`` (the real 2011_09_26 numbers) and
``<base>/<date>/<date>_drive_<NNNN>_sync/`` with ``velodyne_points/`` (``data/NNNNNNNNNN.bin``
float32 x, y, z, reflectance; ``timestamps{,_start,_end}.txt``), ``oxts/`` (``data/NNNNNNNNNN.txt``
with the 30 OXTS values, ``dataformat.txt``, ``timestamps.txt``) and ``tracklet_labels.xml`` (the
boost-serialisation layout of the KITTI annotation tool, boxes in the velodyne frame). The date is
``KITTI_DATE``; drives are numbered 0001, 0002, ... A drive is written into ``<name>.partial`` and
renamed when complete, so a folder with the final name is always a whole drive.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gridgen.synth.drive import IMU_TO_VELO_R, IMU_TO_VELO_T, SimFrame, simulated_drives

# The synthetic world's date folder: no real KITTI drive has it, so a synthetic drive never passes for
# one of the paper's split drives (2011_09_26_drive_0005, ...). The calibration is the real 2011_09_26 one.
KITTI_DATE = "2000_01_01"
TRACKLET_RANGE_M = 60.0  # objects are labelled while within this horizontal distance of the sensor
CAMERA_HALF_FOV_RAD = np.arctan2(1242.0 / 2.0, 721.5377)  # image_02: width 1242 px, focal 721.5 px
KITTI_CLASSES = {
    "car": "Car",
    "van": "Van",
    "truck": "Truck",
    "pedestrian": "Pedestrian",
    "cyclist": "Cyclist",
    "tram": "Tram",
    "misc": "Misc",
}
SWEEP_HALF_PERIOD_NS = 50_000_000

# OXTS dataformat.txt as shipped with KITTI raw, including its second "ay:" line (meant: az).
OXTS_DATAFORMAT = """\
lat:   latitude of the oxts-unit (deg)
lon:   longitude of the oxts-unit (deg)
alt:   altitude of the oxts-unit (m)
roll:  roll angle (rad),    0 = level, positive = left side up,      range: -pi   .. +pi
pitch: pitch angle (rad),   0 = level, positive = front down,        range: -pi/2 .. +pi/2
yaw:   heading (rad),       0 = east,  positive = counter clockwise, range: -pi   .. +pi
vn:    velocity towards north (m/s)
ve:    velocity towards east (m/s)
vf:    forward velocity, i.e. parallel to earth-surface (m/s)
vl:    leftward velocity, i.e. parallel to earth-surface (m/s)
vu:    upward velocity, i.e. perpendicular to earth-surface (m/s)
ax:    acceleration in x, i.e. in direction of vehicle front (m/s^2)
ay:    acceleration in y, i.e. in direction of vehicle left (m/s^2)
ay:    acceleration in z, i.e. in direction of vehicle top (m/s^2)
af:    forward acceleration (m/s^2)
al:    leftward acceleration (m/s^2)
au:    upward acceleration (m/s^2)
wx:    angular rate around x (rad/s)
wy:    angular rate around y (rad/s)
wz:    angular rate around z (rad/s)
wf:    angular rate around forward axis (rad/s)
wl:    angular rate around leftward axis (rad/s)
wu:    angular rate around upward axis (rad/s)
pos_accuracy:  velocity accuracy (north/east in m)
vel_accuracy:  velocity accuracy (north/east in m/s)
navstat:       navigation status (see navstat_to_string)
numsats:       number of satellites tracked by primary GPS receiver
posmode:       position mode of primary GPS receiver (see gps_mode_to_string)
velmode:       velocity mode of primary GPS receiver (see gps_mode_to_string)
orimode:       orientation mode of primary GPS receiver (see gps_mode_to_string)
"""

# The real 2011_09_26 calibration values, in the files' own order and number format.
_CAM_TO_CAM: tuple[tuple[str, str], ...] = (
    ("calib_time", "09-Jan-2012 13:57:47"),
    ("corner_dist", "9.950000e-02"),
    ("S_00", "1.392000e+03 5.120000e+02"),
    (
        "K_00",
        "9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 2.331966e+02 0.000000e+00 "
        "0.000000e+00 1.000000e+00",
    ),
    ("D_00", "-3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02"),
    (
        "R_00",
        "1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 "
        "0.000000e+00 1.000000e+00",
    ),
    ("T_00", "2.573699e-16 -1.059758e-16 1.614870e-16"),
    ("S_rect_00", "1.242000e+03 3.750000e+02"),
    (
        "R_rect_00",
        "9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 "
        "7.402527e-03 4.351614e-03 9.999631e-01",
    ),
    (
        "P_rect_00",
        "7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 "
        "0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00",
    ),
    ("S_01", "1.392000e+03 5.120000e+02"),
    (
        "K_01",
        "9.895267e+02 0.000000e+00 7.020000e+02 0.000000e+00 9.878386e+02 2.455590e+02 0.000000e+00 "
        "0.000000e+00 1.000000e+00",
    ),
    ("D_01", "-3.644661e-01 1.790019e-01 1.148107e-03 -6.298563e-04 -5.314062e-02"),
    (
        "R_01",
        "9.993513e-01 1.860866e-02 -3.083487e-02 -1.887662e-02 9.997863e-01 -8.421873e-03 "
        "3.067156e-02 8.998467e-03 9.994890e-01",
    ),
    ("T_01", "-5.370000e-01 4.822061e-03 -1.252488e-02"),
    ("S_rect_01", "1.242000e+03 3.750000e+02"),
    (
        "R_rect_01",
        "9.996878e-01 -8.976826e-03 2.331651e-02 8.876121e-03 9.999508e-01 4.418952e-03 "
        "-2.335503e-02 -4.210612e-03 9.997184e-01",
    ),
    (
        "P_rect_01",
        "7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 "
        "1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00",
    ),
    ("S_02", "1.392000e+03 5.120000e+02"),
    (
        "K_02",
        "9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 2.241806e+02 0.000000e+00 "
        "0.000000e+00 1.000000e+00",
    ),
    ("D_02", "-3.691481e-01 1.968681e-01 1.353473e-03 5.677587e-04 -6.770705e-02"),
    (
        "R_02",
        "9.999758e-01 -5.267463e-03 -4.552439e-03 5.251945e-03 9.999804e-01 -3.413835e-03 "
        "4.570332e-03 3.389843e-03 9.999838e-01",
    ),
    ("T_02", "5.956621e-02 2.900141e-04 2.577209e-03"),
    ("S_rect_02", "1.242000e+03 3.750000e+02"),
    (
        "R_rect_02",
        "9.998817e-01 1.511453e-02 -2.841595e-03 -1.511724e-02 9.998853e-01 -9.338510e-04 "
        "2.827154e-03 9.766976e-04 9.999955e-01",
    ),
    (
        "P_rect_02",
        "7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 "
        "2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03",
    ),
    ("S_03", "1.392000e+03 5.120000e+02"),
    (
        "K_03",
        "9.037596e+02 0.000000e+00 6.957519e+02 0.000000e+00 9.019653e+02 2.242509e+02 0.000000e+00 "
        "0.000000e+00 1.000000e+00",
    ),
    ("D_03", "-3.639558e-01 1.788651e-01 6.029694e-04 -3.922424e-04 -5.382460e-02"),
    (
        "R_03",
        "9.995599e-01 1.699522e-02 -2.431313e-02 -1.704422e-02 9.998531e-01 -1.809756e-03 "
        "2.427880e-02 2.223358e-03 9.997028e-01",
    ),
    ("T_03", "-4.731050e-01 5.551470e-03 -5.250882e-03"),
    ("S_rect_03", "1.242000e+03 3.750000e+02"),
    (
        "R_rect_03",
        "9.998321e-01 -7.193136e-03 1.685599e-02 7.232804e-03 9.999712e-01 -2.293585e-03 "
        "-1.683901e-02 2.415116e-03 9.998553e-01",
    ),
    (
        "P_rect_03",
        "7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 "
        "1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03",
    ),
)
_VELO_TO_CAM: tuple[tuple[str, str], ...] = (
    ("calib_time", "15-Mar-2012 11:37:16"),
    (
        "R",
        "7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 "
        "9.998621e-01 7.523790e-03 1.480755e-02",
    ),
    ("T", "-4.069766e-03 -7.631618e-02 -2.717806e-01"),
    ("delta_f", "0.000000e+00 0.000000e+00"),
    ("delta_c", "0.000000e+00 0.000000e+00"),
)

_IMU_TO_VELO_TIME = "25-May-2012 16:47:16"


def _calib_text(items: Iterable[tuple[str, str]]) -> str:
    return "".join(f"{k}: {v}\n" for k, v in items)


def calib_files() -> dict[str, str]:
    """File name -> content of the three per-date calibration files."""
    imu = [
        ("calib_time", _IMU_TO_VELO_TIME),
        ("R", " ".join(f"{v:e}" for v in IMU_TO_VELO_R.ravel())),
        ("T", " ".join(f"{v:e}" for v in IMU_TO_VELO_T)),
    ]
    return {
        "calib_cam_to_cam.txt": _calib_text(_CAM_TO_CAM),
        "calib_imu_to_velo.txt": _calib_text(imu),
        "calib_velo_to_cam.txt": _calib_text(_VELO_TO_CAM),
    }


def kitti_timestamp(t_ns: int) -> str:
    """KITTI's "YYYY-MM-DD HH:MM:SS.fffffffff" for UTC nanoseconds ``t_ns``."""
    sec, frac = divmod(int(t_ns), 10**9)
    stamp = dt.datetime.fromtimestamp(sec, tz=dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
    return f"{stamp}.{frac:09d}"


def oxts_line(values: np.ndarray) -> str:
    """One OXTS packet as KITTI writes it: 25 numbers with 14 significant digits, then 5 integers."""
    floats = " ".join(f"{float(v) + 0.0:.14g}" for v in values[:25])
    ints = " ".join(str(int(v)) for v in values[25:])
    return f"{floats} {ints}\n"


def drive_folder_name(date: str, number: int) -> str:
    """``<date>_drive_<NNNN>_sync``."""
    return f"{date}_drive_{number:04d}_sync"


@dataclass
class _Track:
    category: str
    size: tuple[float, float, float]  # length, width, height
    first_frame: int
    poses: list[tuple[float, ...]] = field(default_factory=list)  # tx ty tz rz occlusion truncation
    last_frame: int = -1


def _truncation(x: float, y: float, yaw: float, length: float, width: float) -> int:
    """KITTI truncation of a box against the image_02 field of view: 0 in, 1 truncated, 2 out."""
    c, s = np.cos(yaw), np.sin(yaw)
    dx = np.array([1, 1, -1, -1]) * length / 2
    dy = np.array([1, -1, -1, 1]) * width / 2
    cx, cy = x + c * dx - s * dy, y + s * dx + c * dy
    inside = (cx > 0.0) & (np.abs(np.arctan2(cy, cx)) < CAMERA_HALF_FOV_RAD)
    return 0 if inside.all() else (2 if not inside.any() else 1)


def _occlusion(n_points: int) -> int:
    """Occlusion level from the LiDAR returns on the box: 0 visible, 1 partly, 2 (nearly) hidden."""
    return 0 if n_points >= 10 else (1 if n_points > 0 else 2)


def tracklets_xml(tracks: list[_Track]) -> str:
    """``tracklet_labels.xml`` text in the boost::serialization XML layout of the real files."""
    out = [
        '<?xml version="1.0" encoding="UTF-8" standalone="yes" ?>\n',
        "<!DOCTYPE boost_serialization>\n",
        '<boost_serialization signature="serialization::archive" version="9">\n',
        '<tracklets class_id="0" tracking_level="0" version="0">\n',
        f"\t<count>{len(tracks)}</count>\n",
        "\t<item_version>1</item_version>\n",
    ]
    first_pose = True
    for k, tr in enumerate(tracks):
        out.append('\t<item class_id="1" tracking_level="0" version="1">\n' if k == 0 else "\t<item>\n")
        length, width, height = (float(np.float32(v)) for v in tr.size)
        out.append(f"\t\t<objectType>{KITTI_CLASSES[tr.category]}</objectType>\n")
        out.append(f"\t\t<h>{height:.8g}</h>\n\t\t<w>{width:.8g}</w>\n\t\t<l>{length:.8g}</l>\n")
        out.append(f"\t\t<first_frame>{tr.first_frame}</first_frame>\n")
        out.append('\t\t<poses class_id="2" tracking_level="0" version="0">\n' if k == 0 else "\t\t<poses>\n")
        out.append(f"\t\t\t<count>{len(tr.poses)}</count>\n\t\t\t<item_version>2</item_version>\n")
        prev_occ = None
        for tx, ty, tz, rz, occ, trunc in tr.poses:
            out.append(
                '\t\t\t<item class_id="3" tracking_level="0" version="2">\n'
                if first_pose
                else "\t\t\t<item>\n"
            )
            first_pose = False
            occ_kf = 1 if occ != prev_occ else 0
            prev_occ = occ
            fields = [
                ("tx", f"{tx + 0.0:.17g}"),
                ("ty", f"{ty + 0.0:.17g}"),
                ("tz", f"{tz + 0.0:.17g}"),
                ("rx", "0"),
                ("ry", "0"),
                ("rz", f"{rz + 0.0:.17g}"),
                ("state", "2"),
                ("occlusion", str(int(occ))),
                ("occlusion_kf", str(occ_kf)),
                ("truncation", str(int(trunc))),
                ("amt_occlusion", "-1"),
                ("amt_occlusion_kf", "-1"),
                ("amt_border_l", "-1"),
                ("amt_border_r", "-1"),
                ("amt_border_kf", "-1"),
            ]
            out.extend(f"\t\t\t\t<{name}>{value}</{name}>\n" for name, value in fields)
            out.append("\t\t\t</item>\n")
        out.append("\t\t</poses>\n\t\t<finished>1</finished>\n\t</item>\n")
    out.append("</tracklets>\n</boost_serialization>\n\n")
    return "".join(out)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text, encoding="utf-8", newline="\n")
    os.replace(tmp, path)


def write_calib(date_dir: Path) -> None:
    """Write the three calibration files of a date folder."""
    date_dir.mkdir(parents=True, exist_ok=True)
    for name, text in calib_files().items():
        _write_text(date_dir / name, text)


class KittiRawWriter:
    """Streams ``SimFrame`` objects into one KITTI raw sync drive; ``close`` finishes and publishes it."""

    def __init__(self, base_dir: str | Path, number: int, date: str = KITTI_DATE) -> None:
        self.date_dir = Path(base_dir) / date
        self.final = self.date_dir / drive_folder_name(date, number)
        self.root = self.final.with_name(self.final.name + ".partial")
        if self.root.exists():
            shutil.rmtree(self.root)
        (self.root / "velodyne_points" / "data").mkdir(parents=True)
        (self.root / "oxts" / "data").mkdir(parents=True)
        write_calib(self.date_dir)
        self.stamps: list[int] = []
        self.tracks: dict[int, _Track] = {}
        self.done: list[_Track] = []

    def add(self, frame: SimFrame) -> None:
        """Write one sweep, its OXTS packet and remember its labels."""
        k = len(self.stamps)
        if frame.index != k:
            raise ValueError(f"frames must arrive in order: expected {k}, got {frame.index}")
        name = f"{k:010d}"
        bin_path = self.root / "velodyne_points" / "data" / f"{name}.bin"
        np.ascontiguousarray(frame.points, dtype="<f4").tofile(bin_path)
        (self.root / "oxts" / "data" / f"{name}.txt").write_text(oxts_line(frame.oxts), newline="\n")
        self.stamps.append(frame.t_ns)
        self._label(k, frame)

    def _label(self, k: int, frame: SimFrame) -> None:
        b = frame.boxes
        near = np.hypot(b["x"], b["y"]) < TRACKLET_RANGE_M
        for row in np.flatnonzero(near):
            box = b[row]
            tid = int(box["track_id"])
            tr = self.tracks.get(tid)
            if tr is None or tr.last_frame != k - 1:
                if tr is not None:
                    self.done.append(tr)
                tr = _Track(box["category"].decode(), (box["length"], box["width"], box["height"]), k)
                self.tracks[tid] = tr
            x, y, z, yaw = (float(box[c]) for c in ("x", "y", "z", "yaw"))
            occlusion = _occlusion(int(frame.box_points[row]))
            truncation = _truncation(x, y, yaw, float(box["length"]), float(box["width"]))
            tr.poses.append((x, y, z - float(box["height"]) / 2.0, yaw, occlusion, truncation))
            tr.last_frame = k

    def close(self) -> Path:
        """Write timestamps, dataformat and tracklets, then move the drive to its final name."""
        velo = self.root / "velodyne_points"
        _write_text(velo / "timestamps.txt", "".join(kitti_timestamp(t) + "\n" for t in self.stamps))
        _write_text(
            velo / "timestamps_start.txt",
            "".join(kitti_timestamp(t - SWEEP_HALF_PERIOD_NS) + "\n" for t in self.stamps),
        )
        _write_text(
            velo / "timestamps_end.txt",
            "".join(kitti_timestamp(t + SWEEP_HALF_PERIOD_NS) + "\n" for t in self.stamps),
        )
        _write_text(
            self.root / "oxts" / "timestamps.txt", "".join(kitti_timestamp(t) + "\n" for t in self.stamps)
        )
        _write_text(self.root / "oxts" / "dataformat.txt", OXTS_DATAFORMAT)
        tracks = sorted(self.done + list(self.tracks.values()), key=lambda t: t.first_frame)
        _write_text(self.root / "tracklet_labels.xml", tracklets_xml(tracks))
        if self.final.exists():
            shutil.rmtree(self.final)
        os.replace(self.root, self.final)
        return self.final


def synthesize_kitti(
    out_dir: str | Path,
    drives: int = 1,
    frames: int = 200,
    seed: int = 0,
    progress: Any = None,
    world: str = "varied",
) -> list[Path]:
    """Simulate ``drives`` drives of ``frames`` sweeps from ``seed`` and write them as KITTI raw.

    ``world``: "varied" or "classic" (``gridgen.synth.variation``). Returns the drive folders.
    ``progress`` is a callable called with 1 after every sweep written (e.g. ``tqdm.update``), or a
    tqdm-like object whose ``update`` is called that way.
    """
    paths = []
    for d, sweeps in simulated_drives(seed, drives, frames, world, progress):
        writer = KittiRawWriter(out_dir, d + 1)
        for frame in sweeps:
            writer.add(frame)
        paths.append(writer.close())
    return paths
