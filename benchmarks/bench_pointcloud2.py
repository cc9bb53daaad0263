"""PointCloud2 bytes -> NumPy: points per second of decode_pointcloud2 against a per-point struct reference.

Run: python benchmarks/bench_pointcloud2.py [--points N] [--repeats R]
Target: >= 100 M points/s for the common layouts (one core).
"""

from __future__ import annotations

import argparse
import struct
import time
from pathlib import Path

import numpy as np

from gridgen.sources.pointcloud2 import PointField, decode_pointcloud2

STRUCT_CODES = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
REAL_CDR = (
    Path(__file__).resolve().parents[1].parent
    / "shared"
    / "data"
    / "ros2_pointcloud2_cdr"
    / "pointcloud2.cdr"
)


def layouts() -> dict[str, tuple[list[PointField], int, bool]]:
    """name -> (fields, point_step, big endian)."""
    f = PointField
    return {
        "xyzi f32 packed (16 B)": (
            [f("x", 0, 7), f("y", 4, 7), f("z", 8, 7), f("intensity", 12, 7)],
            16,
            False,
        ),
        "velodyne XYZIRT (32 B)": (
            [
                f("x", 0, 7),
                f("y", 4, 7),
                f("z", 8, 7),
                f("intensity", 16, 7),
                f("ring", 20, 4),
                f("time", 24, 7),
            ],
            32,
            False,
        ),
        "ouster-like (26 B, unaligned f64)": (
            [
                f("x", 0, 7),
                f("y", 4, 7),
                f("z", 8, 7),
                f("intensity", 12, 7),
                f("ring", 16, 4),
                f("t", 18, 8),
            ],
            26,
            False,
        ),
        "xyzi f32 big-endian (16 B)": (
            [f("x", 0, 7), f("y", 4, 7), f("z", 8, 7), f("intensity", 12, 7)],
            16,
            True,
        ),
        "xyz f64 + u16 intensity (26 B)": (
            [f("x", 0, 8), f("y", 8, 8), f("z", 16, 8), f("intensity", 24, 4)],
            26,
            False,
        ),
    }


def make_buffer(fields: list[PointField], point_step: int, big_endian: bool, n: int, rng) -> bytes:
    """A random cloud of ``n`` points with a few NaN returns (is_dense false)."""
    order = ">" if big_endian else "<"
    names = [fl.name for fl in fields]
    dtype = np.dtype(
        {
            "names": names,
            "formats": [order + np.dtype(STRUCT_CODES[fl.datatype]).str[1:] for fl in fields],
            "offsets": [fl.offset for fl in fields],
            "itemsize": point_step,
        }
    )
    rec = np.zeros(n, dtype=dtype)
    for fl in fields:
        kind = rec[fl.name].dtype.kind
        rec[fl.name] = rng.normal(0, 30, n) if kind == "f" else rng.integers(0, 200, n)
    rec["x"][rng.random(n) < 0.02] = np.nan
    return rec.tobytes()


def struct_reference(data: bytes, fields: list[PointField], point_step: int, big_endian: bool, n: int):
    """The per-point Python loop that the vectorised decoder replaces."""
    order = ">" if big_endian else "<"
    by_name = {fl.name: fl for fl in fields}
    unpackers = [
        (struct.Struct(order + STRUCT_CODES[by_name[k].datatype]), by_name[k].offset)
        for k in ("x", "y", "z", "intensity")
    ]
    out = []
    for i in range(n):
        base = i * point_step
        row = [u.unpack_from(data, base + off)[0] for u, off in unpackers]
        if all(np.isfinite(row[:3])):
            out.append(row)
    return np.array(out, dtype=np.float32)


def best_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def bench_layout(fields, step: int, big: bool, n: int, m: int, repeats: int, rng) -> tuple[float, float]:
    """(decoder, struct loop) points per second in millions, after checking that they agree."""
    data = make_buffer(fields, step, big, n, rng)

    def decode(buf: bytes, count: int) -> np.ndarray:
        return decode_pointcloud2(
            buf, fields, width=count, height=1, point_step=step, row_step=count * step, is_bigendian=big
        )

    fast = n / best_time(lambda: decode(data, n), repeats) / 1e6
    ref_data = data[: m * step]
    np.testing.assert_array_equal(decode(ref_data, m), struct_reference(ref_data, fields, step, big, m))
    slow = m / best_time(lambda: struct_reference(ref_data, fields, step, big, m), 2) / 1e6
    return fast, slow


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=130_000, help="points per cloud (an HDL-64E sweep)")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--reference-points", type=int, default=5_000, help="points for the struct loop")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'layout':36s} {'decoder Mpt/s':>14s} {'struct Mpt/s':>13s} {'speed-up':>9s}")
    for name, (fields, step, big) in layouts().items():
        fast, slow = bench_layout(fields, step, big, args.points, args.reference_points, args.repeats, rng)
        print(f"{name:36s} {fast:14.1f} {slow:13.2f} {fast / slow:8.0f}x")
    if REAL_CDR.is_file():
        from rosbags.typesys import Stores, get_typestore

        from gridgen.sources.pointcloud2 import decode_message

        msg = get_typestore(Stores.ROS2_HUMBLE).deserialize_cdr(
            REAL_CDR.read_bytes(), "sensor_msgs/msg/PointCloud2"
        )
        n = msg.width * msg.height
        fast = n / best_time(lambda: decode_message(msg), args.repeats) / 1e6
        print(f"{'real CDR sample (64k pts, 26 B)':36s} {fast:14.1f}")


if __name__ == "__main__":
    main()
