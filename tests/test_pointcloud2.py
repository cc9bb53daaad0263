"""PointCloud2 decoding against a naive per-point struct.unpack reference, on hand-made and real buffers."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import SHARED_DATA as DATA
from gridgen.sources.pointcloud2 import PointField, compact_finite, decode_message, decode_pointcloud2

CDR = DATA / "ros2_pointcloud2_cdr" / "pointcloud2.cdr"

# datatype -> (struct code, size, lowest, highest)
TYPES = {
    1: ("b", 1, -(2**7), 2**7 - 1),
    2: ("B", 1, 0, 2**8 - 1),
    3: ("h", 2, -(2**15), 2**15 - 1),
    4: ("H", 2, 0, 2**16 - 1),
    5: ("i", 4, -(2**31), 2**31 - 1),
    6: ("I", 4, 0, 2**32 - 1),
    7: ("f", 4, None, None),
    8: ("d", 8, None, None),
}


def reference_decode(data, fields, width, height, point_step, row_step, big_endian, keep_invalid=False):
    """The obvious decoder: one struct.unpack_from per point and field."""
    order = ">" if big_endian else "<"
    by_name = {f.name: f for f in fields}
    names = ["x", "y", "z"]
    for candidate in ("intensity", "i", "reflectance", "reflectivity"):
        if candidate in by_name:
            names.append(candidate)
            break
    rows = []
    for r in range(height):
        for c in range(width):
            base = r * row_step + c * point_step
            row = []
            for name in names:
                f = by_name[name]
                (value,) = struct.unpack_from(order + TYPES[f.datatype][0], data, base + f.offset)
                row.append(np.float32(value))
            if keep_invalid or all(math.isfinite(v) for v in row[:3]):
                rows.append(row)
    return np.array(rows, dtype=np.float32).reshape(-1, len(names))


def build_cloud(fields, values, width, height, point_step, row_step, big_endian):
    """Bytes of a cloud whose point (r, c) has ``values[name][r * width + c]`` in each field."""
    order = ">" if big_endian else "<"
    buf = bytearray(row_step * height)
    for r in range(height):
        for c in range(width):
            base = r * row_step + c * point_step
            for f in fields:
                v = values[f.name][r * width + c]
                struct.pack_into(order + TYPES[f.datatype][0], buf, base + f.offset, v)
    return bytes(buf)


def random_values(rng, datatype, n, nan_fraction=0.0):
    code, _, lo, hi = TYPES[datatype]
    if lo is None:
        v = rng.normal(0, 50, n)
        if datatype == 7:
            v = v.astype(np.float32).astype(np.float64)
        if nan_fraction:
            bad = rng.random(n) < nan_fraction
            v[bad] = rng.choice([np.nan, np.inf, -np.inf], bad.sum())
        return [float(x) for x in v]
    return [int(x) for x in rng.integers(lo, hi, n, endpoint=True)]


def check_against_reference(
    fields, width, height, point_step, row_step, big_endian, seed=0, nan_fraction=0.0
):
    rng = np.random.default_rng(seed)
    n = width * height
    values = {
        f.name: random_values(rng, f.datatype, n, nan_fraction if f.name in "xyz" else 0.0) for f in fields
    }
    data = build_cloud(fields, values, width, height, point_step, row_step, big_endian)
    got = decode_pointcloud2(
        data,
        fields,
        width=width,
        height=height,
        point_step=point_step,
        row_step=row_step,
        is_bigendian=big_endian,
    )
    want = reference_decode(data, fields, width, height, point_step, row_step, big_endian)
    assert got.dtype == np.float32 and got.flags.c_contiguous
    np.testing.assert_array_equal(got, want)
    return got


XYZI = [PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7), PointField("intensity", 12, 7)]


def test_packed_float32_xyzi():
    out = check_against_reference(XYZI, 50, 1, 16, 16 * 50, False)
    assert out.shape == (50, 4)


def test_point_step_padding_and_extra_fields():
    # velodyne_pointcloud XYZIRT: 4 bytes of padding after z, ring and time after intensity.
    fields = [*XYZI[:3], PointField("intensity", 16, 7), PointField("ring", 20, 4), PointField("time", 24, 7)]
    out = check_against_reference(fields, 40, 1, 32, 32 * 40, False)
    assert out.shape == (40, 4)


def test_row_step_padding_organised_cloud():
    check_against_reference(XYZI, 7, 5, 16, 16 * 7 + 12, False)


def test_big_endian():
    check_against_reference(XYZI, 30, 2, 20, 20 * 30 + 4, True)


def test_fields_out_of_order_and_unaligned():
    fields = [
        PointField("intensity", 0, 4),
        PointField("z", 2, 8),
        PointField("x", 10, 7),
        PointField("y", 14, 3),
    ]
    out = check_against_reference(fields, 25, 1, 17, 17 * 25, False)
    assert out.shape == (25, 4)


@pytest.mark.parametrize("datatype", sorted(TYPES))
@pytest.mark.parametrize("big_endian", [False, True])
def test_every_datatype(datatype, big_endian):
    size = TYPES[datatype][1]
    fields = [
        PointField("x", 0, datatype),
        PointField("y", size, datatype),
        PointField("z", 2 * size, datatype),
        PointField("intensity", 3 * size, datatype),
    ]
    check_against_reference(fields, 20, 2, 4 * size + 3, (4 * size + 3) * 20 + 1, big_endian, seed=datatype)


def test_not_dense_drops_nan_and_inf():
    rng = np.random.default_rng(1)
    n = 200
    values = {f.name: random_values(rng, 7, n, 0.3 if f.name in "xyz" else 0.0) for f in XYZI}
    data = build_cloud(XYZI, values, n, 1, 16, 16 * n, False)
    got = decode_pointcloud2(data, XYZI, width=n, height=1, point_step=16, row_step=16 * n)
    want = reference_decode(data, XYZI, n, 1, 16, 16 * n, False)
    assert 0 < got.shape[0] < n
    assert np.isfinite(got[:, :3]).all()
    np.testing.assert_array_equal(got, want)
    kept = decode_pointcloud2(
        data, XYZI, width=n, height=1, point_step=16, row_step=16 * n, keep_invalid=True
    )
    assert kept.shape == (n, 4)


def test_no_intensity_gives_three_columns_and_other_names_are_found():
    out = check_against_reference(XYZI[:3], 10, 1, 12, 120, False)
    assert out.shape == (10, 3)
    fields = [*XYZI[:3], PointField("reflectivity", 12, 4)]
    assert check_against_reference(fields, 10, 1, 14, 140, False).shape == (10, 4)


def test_empty_cloud():
    out = decode_pointcloud2(b"", XYZI, width=0, height=1, point_step=16, row_step=0)
    assert out.shape == (0, 4) and out.dtype == np.float32


@pytest.mark.parametrize(
    "fields, kwargs, match",
    [
        (XYZI[:2], dict(width=1, height=1, point_step=16, row_step=16), "no field z"),
        (XYZI, dict(width=4, height=1, point_step=16, row_step=64, size=63), "data holds 63 bytes"),
        (XYZI, dict(width=4, height=2, point_step=16, row_step=60), "row_step 60 is shorter"),
        (XYZI, dict(width=4, height=1, point_step=14, row_step=56), "does not fit in point_step 14"),
        (
            [*XYZI[:3], PointField("intensity", 12, 9)],
            dict(width=1, height=1, point_step=16, row_step=16),
            "unknown datatype 9",
        ),
        (
            [*XYZI, PointField("x", 0, 7)],
            dict(width=1, height=1, point_step=16, row_step=16),
            "appears twice",
        ),
        (XYZI, dict(width=1, height=1, point_step=0, row_step=0), "point_step must be > 0"),
        (
            [PointField("x", -4, 7), *XYZI[1:]],
            dict(width=1, height=1, point_step=16, row_step=16),
            "offset -4",
        ),
    ],
)
def test_bad_layouts_raise_clear_value_errors(fields, kwargs, match):
    size = kwargs.pop("size", kwargs["row_step"] * kwargs["height"])
    with pytest.raises(ValueError, match=match):
        decode_pointcloud2(bytes(size), fields, **kwargs)


def test_output_does_not_alias_the_message_buffer():
    data = bytearray(build_cloud(XYZI, {f.name: [1.0, 2.0] for f in XYZI}, 2, 1, 16, 32, False))
    out = decode_pointcloud2(data, XYZI, width=2, height=1, point_step=16, row_step=32)
    before = out.copy()
    data[:] = bytes(len(data))
    np.testing.assert_array_equal(out, before)
    out[0, 0] = 5.0  # a writable array of its own


@st.composite
def layouts(draw):
    """A random valid layout: x, y, z (+ maybe intensity) of random types at non-overlapping offsets."""
    names = ["x", "y", "z"] + (["intensity"] if draw(st.booleans()) else [])
    extra = draw(st.integers(0, 2))
    names += [f"pad{k}" for k in range(extra)]
    order = draw(st.permutations(names))
    fields, offset = [], 0
    for name in order:
        datatype = draw(st.sampled_from(sorted(TYPES)))
        offset += draw(st.integers(0, 3))  # arbitrary gaps, no alignment
        fields.append(PointField(name, offset, datatype))
        offset += TYPES[datatype][1]
    point_step = offset + draw(st.integers(0, 5))
    width = draw(st.integers(0, 12))
    height = draw(st.integers(1, 4))
    row_step = width * point_step + draw(st.integers(0, 7))
    big_endian = draw(st.booleans())
    return fields, width, height, point_step, row_step, big_endian


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layouts(), st.integers(0, 2**31), st.floats(0.0, 0.5))
def test_fuzz_random_layouts_match_reference(layout, seed, nan_fraction):
    fields, width, height, point_step, row_step, big_endian = layout
    check_against_reference(fields, width, height, point_step, row_step, big_endian, seed, nan_fraction)


@settings(max_examples=50, deadline=None)
@given(layouts(), st.data())
def test_fuzz_truncated_buffers_raise(layout, data):
    fields, width, height, point_step, row_step, big_endian = layout
    if width == 0:
        return
    needed = row_step * (height - 1) + width * point_step
    size = data.draw(st.integers(0, needed - 1))
    with pytest.raises(ValueError, match="data holds"):
        decode_pointcloud2(
            bytes(size),
            fields,
            width=width,
            height=height,
            point_step=point_step,
            row_step=row_step,
            is_bigendian=big_endian,
        )


@settings(max_examples=50, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["x", "y", "z", "intensity", "ring"]), st.integers(-4, 40), st.integers(0, 10)
        ),
        max_size=6,
    ),
    st.integers(-2, 40),
    st.integers(0, 5),
    st.integers(0, 300),
    st.integers(0, 2**31),
)
def test_fuzz_garbage_layouts_never_return_garbage(raw_fields, point_step, width, size, seed):
    """Any layout either decodes exactly like the reference or raises ValueError."""
    fields = [PointField(n, o, d) for n, o, d in raw_fields]
    rng = np.random.default_rng(seed)
    data = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
    row_step = max(point_step, 0) * width
    try:
        got = decode_pointcloud2(
            data, fields, width=width, height=1, point_step=point_step, row_step=row_step
        )
    except ValueError:
        return
    want = reference_decode(data, fields, width, 1, point_step, row_step, False)
    np.testing.assert_array_equal(got, want)


def real_cloud():
    if not CDR.is_file():
        pytest.skip(f"real data folder absent: {CDR}")
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE).deserialize_cdr(CDR.read_bytes(), "sensor_msgs/msg/PointCloud2")


@pytest.mark.realdata
def test_real_cdr_cloud():
    msg = real_cloud()
    assert msg.point_step == 26 and [f.name for f in msg.fields] == [
        "x",
        "y",
        "z",
        "intensity",
        "ring",
        "timestamp",
    ]
    out = decode_message(msg)
    assert out.shape == (64000, 4) and out.dtype == np.float32
    assert np.isfinite(out).all()
    assert msg.header.frame_id == "lidar_link"
    data = msg.data.tobytes()
    want = reference_decode(
        data, msg.fields, msg.width, msg.height, msg.point_step, msg.row_step, msg.is_bigendian
    )
    np.testing.assert_array_equal(out, want)
    # The same buffer as plain bytes (what mcap_ros2 hands out) decodes identically.
    np.testing.assert_array_equal(
        decode_pointcloud2(
            data, msg.fields, width=msg.width, height=msg.height, point_step=26, row_step=msg.row_step
        ),
        out,
    )


@pytest.mark.parametrize("columns", [3, 4])
def test_compact_finite_kernel_matches_numpy_mask(columns):
    rng = np.random.default_rng(columns)
    for n in (0, 1, 17, 5000):
        points = rng.normal(size=(n, columns)).astype(np.float32)
        bad = rng.random((n, columns)) < 0.05
        points[bad] = rng.choice(np.array([np.nan, np.inf, -np.inf], dtype=np.float32), bad.sum())
        want = points[np.isfinite(points[:, :3]).all(axis=1)]
        work = points.copy()
        kept = compact_finite(work)
        np.testing.assert_array_equal(work[:kept], want)
