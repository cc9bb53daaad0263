"""Waymo range image → points for the TOP lidar (64 × 2650): numba kernel against a plain NumPy version.

Target: < 5 ms per frame on one core. Run as ``python benchmarks/bench_waymo.py``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import waymo_fixtures as wf  # noqa: E402

from gridgen.sources.waymo_geometry import LaserCalibration, range_image_to_points  # noqa: E402


def numpy_points(image: np.ndarray, calib: LaserCalibration, out_from_vehicle: np.ndarray) -> np.ndarray:
    """The same conversion with whole-array NumPy operations (the obvious vectorised version)."""
    h, w = image.shape[:2]
    inc = calib.row_inclinations(h)
    yaw = np.arctan2(calib.extrinsic[1, 0], calib.extrinsic[0, 0])
    az = ((w - np.arange(w) - 0.5) / w * 2 - 1) * np.pi - yaw
    r = image[..., 0]
    keep = r > 0
    rows, cols = np.nonzero(keep)
    rr = r[keep].astype(np.float64)
    ci = np.cos(inc)[rows]
    local = np.stack([rr * ci * np.cos(az)[cols], rr * ci * np.sin(az)[cols], rr * np.sin(inc)[rows]], axis=1)
    t = out_from_vehicle @ calib.extrinsic
    xyz = local @ t[:3, :3].T + t[:3, 3]
    return np.c_[xyz, image[..., 1][keep]].astype(np.float32)


def best_ms(fn, repeats: int) -> float:
    """Best wall time of ``repeats`` calls, in milliseconds."""
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best * 1e3


def main() -> None:
    image = wf.cast_scene(1, np.random.default_rng(0))
    calib = LaserCalibration(wf.extrinsic(1), 0.0, 0.0, wf.inclinations_ascending(1))
    out = np.linalg.inv(wf.extrinsic(1))
    kernel = range_image_to_points(image, calib, out)  # compile (cached on disk after the first run)
    reference = numpy_points(image, calib, out)
    assert np.allclose(kernel, reference, atol=2e-3)
    valid = int((image[..., 0] > 0).sum())
    numba_ms = best_ms(lambda: range_image_to_points(image, calib, out), 50)
    numpy_ms = best_ms(lambda: numpy_points(image, calib, out), 20)
    speed = 15.0
    shutter_image = wf.cast_scene(1, np.random.default_rng(0), shutter_speed_mps=speed)
    pixel_pose = wf.pixel_poses(0, speed)
    frame_pose = wf.world_from_vehicle(0, speed)
    range_image_to_points(shutter_image, calib, out, pixel_pose, frame_pose)
    shutter_ms = best_ms(lambda: range_image_to_points(shutter_image, calib, out, pixel_pose, frame_pose), 50)
    print(f"TOP range image {image.shape[0]}x{image.shape[1]} ({valid} returns), one core, best of runs")
    print(
        f"  numba kernel : {numba_ms:7.2f} ms/frame   (target < 5 ms: {'met' if numba_ms < 5 else 'NOT met'})"
    )
    print(f"  numba + pixel poses (rolling-shutter correction): {shutter_ms:7.2f} ms/frame")
    print(f"  numpy        : {numpy_ms:7.2f} ms/frame")
    print(f"  speed-up     : {numpy_ms / numba_ms:7.1f}x")


if __name__ == "__main__":
    main()
