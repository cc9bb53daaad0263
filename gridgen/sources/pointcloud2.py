"""sensor_msgs/PointCloud2 bytes to NumPy: one structured-dtype view over the buffer, no per-point loop.

The message layout is described by its ``fields`` (name, byte offset, datatype, count), ``point_step``
(bytes per point, possibly more than the fields need), ``row_step`` (bytes per row, possibly padded),
``is_bigendian`` and ``is_dense``. :func:`decode_pointcloud2` reads any such layout; it never trusts the
message: a layout that does not fit the buffer raises :class:`ValueError` naming the problem.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gridgen.sources.points import INTENSITY_NAMES, compact_finite

# sensor_msgs/PointField datatype constants -> NumPy type (without byte order).
POINTFIELD_TYPES: dict[int, str] = {
    1: "i1",  # INT8
    2: "u1",  # UINT8
    3: "i2",  # INT16
    4: "u2",  # UINT16
    5: "i4",  # INT32
    6: "u4",  # UINT32
    7: "f4",  # FLOAT32
    8: "f8",  # FLOAT64
}
# Names under which drivers publish the return strength, in order of preference.


@dataclass(frozen=True)
class PointField:
    """One field of a PointCloud2 layout (the same four attributes as ``sensor_msgs/PointField``)."""

    name: str
    offset: int
    datatype: int
    count: int = 1


def field_dtype(field: Any, big_endian: bool) -> np.dtype:
    """NumPy scalar type of a PointCloud2 field, with the message's byte order."""
    code = POINTFIELD_TYPES.get(int(field.datatype))
    if code is None:
        raise ValueError(f"field {field.name!r} has unknown datatype {field.datatype} (valid: 1..8)")
    order = "" if code in ("i1", "u1") else (">" if big_endian else "<")
    return np.dtype(order + code)


def layout_dtype(fields: Sequence[Any], names: Sequence[str], point_step: int, big_endian: bool) -> np.dtype:
    """A structured dtype of itemsize ``point_step`` holding the named fields at their offsets."""
    if point_step <= 0:
        raise ValueError(f"point_step must be > 0, got {point_step}")
    by_name: dict[str, Any] = {}
    for f in fields:
        if f.name in by_name:
            raise ValueError(f"field {f.name!r} appears twice in the layout")
        by_name[f.name] = f
    formats, offsets = [], []
    for name in names:
        f = by_name[name]
        dt = field_dtype(f, big_endian)
        if int(f.count) < 1:
            raise ValueError(f"field {name!r} has count {f.count} (must be >= 1)")
        offset = int(f.offset)
        if offset < 0 or offset + dt.itemsize > point_step:
            raise ValueError(
                f"field {name!r} ({dt.itemsize} bytes at offset {offset}) "
                f"does not fit in point_step {point_step}"
            )
        formats.append(dt)
        offsets.append(offset)
    return np.dtype({"names": list(names), "formats": formats, "offsets": offsets, "itemsize": point_step})


def _check_extent(data: Any, *, width: int, height: int, point_step: int, row_step: int) -> np.ndarray:
    """``data`` as a flat uint8 array, after checking that height rows of width points fit in it."""
    if isinstance(data, np.ndarray):
        buf = np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    else:
        buf = np.frombuffer(data, dtype=np.uint8)
    if width < 0 or height < 0:
        raise ValueError(f"width and height must be >= 0, got {width} x {height}")
    if width == 0 or height == 0:
        return buf[:0]
    if row_step < width * point_step:
        raise ValueError(f"row_step {row_step} is shorter than width * point_step = {width * point_step}")
    needed = row_step * (height - 1) + width * point_step
    if buf.size < needed:
        raise ValueError(
            f"data holds {buf.size} bytes but {height} rows x {width} points need {needed} "
            f"(point_step {point_step}, row_step {row_step})"
        )
    return buf


def decode_pointcloud2(
    data: Any,
    fields: Sequence[Any],
    *,
    width: int,
    height: int,
    point_step: int,
    row_step: int,
    is_bigendian: bool = False,
    keep_invalid: bool = False,
) -> np.ndarray:
    """x, y, z[, intensity] of a PointCloud2 buffer as an (N, 3) or (N, 4) float32 array.

    Points whose x, y or z is NaN or infinite are dropped (``is_dense`` false clouds mark missing
    returns that way); ``keep_invalid`` keeps them. The column count is 4 when the layout has an
    intensity-like field (see :data:`INTENSITY_NAMES`), else 3. Raises ``ValueError`` when the layout
    lacks x, y or z or does not fit the buffer.
    """
    present = {f.name for f in fields}
    missing = [axis for axis in "xyz" if axis not in present]
    if missing:
        raise ValueError(f"PointCloud2 has no field {', '.join(missing)} (fields: {sorted(present)})")
    intensity = next((n for n in INTENSITY_NAMES if n in present), None)
    names = ["x", "y", "z"] + ([intensity] if intensity else [])
    width, height, point_step, row_step = int(width), int(height), int(point_step), int(row_step)
    dt = layout_dtype(fields, names, point_step, bool(is_bigendian))
    buf = _check_extent(data, width=width, height=height, point_step=point_step, row_step=row_step)
    out = _gather_float32(buf, dt, names, width=width, height=height, row_step=row_step)
    if keep_invalid or out.shape[0] == 0:
        return out
    kept = compact_finite(out)
    return out if kept == out.shape[0] else out[:kept]


def _gather_float32(
    buf: np.ndarray, dt: np.dtype, names: Sequence[str], *, width: int, height: int, row_step: int
) -> np.ndarray:
    """Copy the named fields of the points in ``buf`` into one C-contiguous (N, len(names)) float32 array.

    Runs of native float32 fields at consecutive offsets (x, y, z[, intensity] side by side, the
    common case) move as one opaque ``4 * run``-byte element per point; other fields are converted one
    by one. Both are strided NumPy copies, never a per-point loop.
    """
    k = len(names)
    out = np.empty((height, width, k), dtype=np.float32)
    if out.size == 0:
        return out.reshape(-1, k)
    native_f4 = np.dtype(np.float32)
    view = np.ndarray(shape=(height, width), dtype=dt, buffer=buf, offset=0, strides=(row_step, dt.itemsize))
    j = 0
    while j < k:
        fmt, offset = dt.fields[names[j]][:2]
        run = 1
        if fmt == native_f4:
            while j + run < k and dt.fields[names[j + run]][:2] == (native_f4, offset + 4 * run):
                run += 1
        if run == 1 and fmt != native_f4:
            out[..., j] = view[names[j]]
        else:
            block = np.dtype((np.void, 4 * run))
            src = np.ndarray(
                shape=(height, width), dtype=block, buffer=buf, offset=offset, strides=(row_step, dt.itemsize)
            )
            out[..., j : j + run].view(block)[..., 0] = src
        j += run
    return out.reshape(-1, k)


def decode_message(msg: Any, keep_invalid: bool = False) -> np.ndarray:
    """:func:`decode_pointcloud2` on a deserialised PointCloud2 message (rosbags or mcap_ros2 object)."""
    return decode_pointcloud2(
        msg.data,
        msg.fields,
        width=msg.width,
        height=msg.height,
        point_step=msg.point_step,
        row_step=msg.row_step,
        is_bigendian=msg.is_bigendian,
        keep_invalid=keep_invalid,
    )


__all__ = [
    "INTENSITY_NAMES",
    "compact_finite",
    "POINTFIELD_TYPES",
    "PointField",
    "decode_message",
    "decode_pointcloud2",
    "field_dtype",
    "layout_dtype",
]
