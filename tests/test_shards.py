"""Shard format v2: layout, quantisation, atomic completion, lazy and picklable reading."""

from __future__ import annotations

import pickle

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gridgen.config import GridConfig
from gridgen.errors import ShardError
from gridgen.frame import empty_boxes
from gridgen.shards import (
    SHARD_BOX_DTYPE,
    Shard,
    ShardWriter,
    dequantize_masses,
    find_shards,
    partial_path,
    quantize_masses,
)

CONFIG = GridConfig().with_overrides({"grid.size": 16})


def _write(path, n=5, boxes=True, store_measurements=False):
    rng = np.random.default_rng(0)
    with ShardWriter(
        path,
        CONFIG,
        log_name="log",
        source_format="test",
        source_path="/x",
        store_measurements=store_measurements,
        block=2,
    ) as w:
        for k in range(n):
            m_o = rng.random((16, 16)).astype(np.float32) * 0.6
            m_f = (1 - m_o) * rng.random((16, 16)).astype(np.float32)
            table = empty_boxes(1 if boxes else 0)
            if boxes:
                table["category"], table["x"], table["moving"] = b"car", k, True
            w.append(m_o, m_f, 1000 + k, np.eye(4), labels=np.full((16, 16), k % 4, np.uint8), boxes=table)
    return path


def test_layout_and_attributes(tmp_path):
    path = _write(tmp_path / "log.h5", store_measurements=True)
    with h5py.File(path) as f:
        assert f.attrs["format"] == "gridgen-shard" and f.attrs["format_version"] == 2
        for key in (
            "log_name",
            "source_format",
            "source_path",
            "grid_size",
            "resolution_m",
            "frame_mode",
            "config",
            "gridgen_version",
            "created_utc",
        ):
            assert key in f.attrs
        assert f["masses"].shape == (5, 2, 16, 16) and f["masses"].dtype == np.uint8
        assert f["masses"].chunks == (1, 2, 16, 16) and f["masses"].compression == "gzip"
        assert f["timestamps_ns"][:].tolist() == [1000, 1001, 1002, 1003, 1004]
        assert f["poses"].shape == (5, 4, 4) and f["measurements"].shape == (5, 16, 16)
        assert f["boxes"].dtype == SHARD_BOX_DTYPE and f["boxes"]["frame"].tolist() == [0, 1, 2, 3, 4]
        for name in ("masses", "timestamps_ns", "poses", "measurements", "boxes"):
            assert f[name].fletcher32 and len(f[name].attrs["sha256"]) == 64
    shard = Shard(path)
    assert shard.config == CONFIG and len(shard) == 5
    assert shard.measurements(2, 3)[0].max() == 2


def test_no_partial_file_survives_an_exception(tmp_path):
    path = tmp_path / "log.h5"
    with (
        pytest.raises(RuntimeError),
        ShardWriter(path, CONFIG, log_name="log", source_format="t", source_path="/x") as w,
    ):
        w.append(np.zeros((16, 16)), np.zeros((16, 16)), 0, np.eye(4))
        assert partial_path(path).exists() and not path.exists()
        raise RuntimeError("boom")
    assert not path.exists() and not partial_path(path).exists()
    assert find_shards(tmp_path) == []


def test_reader_is_lazy_and_picklable(tmp_path):
    shard = Shard(_write(tmp_path / "log.h5"))
    clone = pickle.loads(pickle.dumps(shard))
    assert clone._file is None
    np.testing.assert_array_equal(clone.masses(1, 3), shard.masses(1, 3))


def test_refuses_other_files(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("masses", data=np.zeros((1, 2, 4, 4), np.uint8))
    with pytest.raises(ShardError, match="not a gridgen shard"):
        Shard(path)
    empty = tmp_path / "empty.h5"
    with h5py.File(empty, "w"):
        pass
    with pytest.raises(ShardError, match="not a gridgen shard"):
        Shard(empty)


def test_measurements_required_when_asked(tmp_path):
    with (
        pytest.raises(ShardError, match="no labels"),
        ShardWriter(
            tmp_path / "a.h5",
            CONFIG,
            log_name="a",
            source_format="t",
            source_path="/x",
            store_measurements=True,
        ) as w,
    ):
        w.append(np.zeros((16, 16)), np.zeros((16, 16)), 0, np.eye(4))


@settings(max_examples=50, deadline=None)
@given(st.floats(0, 1), st.floats(0, 1))
def test_quantisation_keeps_mass_budget(a, b):
    m_o = np.full((2, 2), a, np.float32)
    m_f = np.full((2, 2), (1 - a) * b, np.float32)
    q = quantize_masses(m_o, m_f)
    assert int(q[0, 0, 0]) + int(q[1, 0, 0]) <= 255
    back = dequantize_masses(q)
    assert abs(back[0, 0, 0] - a) <= 0.5 / 255 + 1e-6


def test_half_way_rounding_cannot_exceed_one():
    m_o = np.full((1, 1), 0.5 / 255 * 3, np.float32)  # 1.5 → rounds to 2
    m_f = 1 - m_o  # 253.5 → would round to 254, total 256
    q = quantize_masses(m_o, m_f)
    assert int(q[0, 0, 0]) + int(q[1, 0, 0]) == 255
