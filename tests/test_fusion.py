"""Fusion over time: aging, ego motion in both frame modes, the kernels' twins, GridBuilder."""

from __future__ import annotations

import math

import numpy as np
import numpy_reference as ref
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_measure import synthetic_sweep

from conftest import SHARED_DATA as DATA
from gridgen.config import GridConfig
from gridgen.frame import Frame
from gridgen.fusion import EvidentialGrid, combine_observed, grid_geometry, shift_and_age, warp_and_age
from gridgen.grid_builder import GridBuilder, GridStep
from gridgen.measure import measurement_grid

KITTI_SWEEPS = (
    DATA
    / "kitti_raw_2011_09_26_partial"
    / "2011_09_26"
    / "2011_09_26_drive_0000_sync"
    / "velodyne_points"
    / "data"
)
SIZE = 128
RES = 1.0 / 3.0


def pose(x: float = 0.0, y: float = 0.0, yaw: float = 0.0, z: float = 1.73, pitch: float = 0.0) -> np.ndarray:
    """Sensor-in-world pose Rz(yaw)·Ry(pitch) at (x, y, z)."""
    c, s = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    out = np.eye(4)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    out[:3, :3] = rz @ ry
    out[:3, 3] = (x, y, z)
    return out


def random_measurement(rng: np.random.Generator, size: int = SIZE):
    """Random labels with the default masses they carry."""
    labels = rng.integers(0, 4, (size, size)).astype(np.uint8)
    m_o = np.select([labels == 1, labels == 3], [0.95, 1.0], 0.0).astype(np.float32)
    m_f = np.where(labels == 2, 0.95, 0.0).astype(np.float32)
    return labels, m_o, m_f


def vacuous(size: int = SIZE):
    z = np.zeros((size, size), dtype=np.float32)
    return np.zeros((size, size), dtype=np.uint8), z, z.copy()


def _config(**overrides) -> GridConfig:
    return GridConfig().with_overrides(overrides)


def test_warp_kernel_matches_reference():
    rng = np.random.default_rng(0)
    src_o, src_f = rng.random((2, SIZE, SIZE)).astype(np.float32) * 0.5
    rel = pose(1.37, -0.52, 0.31)
    dst_o = np.empty_like(src_o)
    dst_f = np.empty_like(src_f)
    warp_and_age(src_o, src_f, rel[0, 0], rel[1, 0], rel[0, 3], rel[1, 3], RES, 0.9, dst_o, dst_f)
    np.testing.assert_allclose(dst_o, 0.9 * ref.warp(src_o, rel, RES), atol=1e-7)
    np.testing.assert_allclose(dst_f, 0.9 * ref.warp(src_f, rel, RES), atol=1e-7)


@pytest.mark.parametrize("di,dj", [(0, 0), (3, -2), (-7, 11), (200, 0)])
def test_shift_kernel_matches_reference(di, dj):
    rng = np.random.default_rng(1)
    src_o, src_f = rng.random((2, SIZE, SIZE)).astype(np.float32) * 0.5
    dst_o = np.empty_like(src_o)
    dst_f = np.empty_like(src_f)
    shift_and_age(src_o, src_f, di, dj, 0.8, dst_o, dst_f)
    np.testing.assert_allclose(dst_o, 0.8 * ref.shift(src_o, di, dj), atol=1e-7)
    np.testing.assert_allclose(dst_f, 0.8 * ref.shift(src_f, di, dj), atol=1e-7)


def test_combine_observed_matches_reference_and_skips_unknown():
    rng = np.random.default_rng(2)
    a, b = rng.random((2, SIZE, SIZE))
    m_o, m_f = (a * (1 - b)).astype(np.float32), (b * (1 - a)).astype(np.float32)
    labels, z_o, z_f = random_measurement(rng)
    want_o, want_f, _ = ref.combine(m_o, m_f, z_o, z_f)
    got_o, got_f = m_o.copy(), m_f.copy()
    combine_observed(got_o, got_f, labels, z_o, z_f)
    np.testing.assert_allclose(got_o, want_o, atol=1e-6)
    np.testing.assert_allclose(got_f, want_f, atol=1e-6)
    np.testing.assert_array_equal(got_o[labels == 0], m_o[labels == 0])


@pytest.mark.parametrize("mode", ["vehicle", "world"])
def test_update_matches_reference_sequence(mode):
    cfg = _config(**{"grid.frame_mode": mode})
    rng = np.random.default_rng(3)
    grid = EvidentialGrid(cfg)
    want_o = np.zeros((SIZE, SIZE))
    want_f = np.zeros((SIZE, SIZE))
    poses = [pose(0, 0, 0), pose(1.1, 0.2, 0.05), pose(2.3, 0.5, 0.12), pose(2.35, 0.52, 0.2)]
    times = [0, 100_000_000, 230_000_000, 300_000_000]
    prev_pose, prev_t = None, None
    for p, t in zip(poses, times, strict=True):
        labels, z_o, z_f = random_measurement(rng)
        got_o, got_f = grid.update(labels, z_o, z_f, p, t)
        if prev_pose is not None:
            want_o, want_f = ref.age(want_o, want_f, 0.9, (t - prev_t) * 1e-9)
            g_prev, _ = grid_geometry(prev_pose, cfg)
            g_new, _ = grid_geometry(p, cfg)
            if mode == "world":
                di, dj = np.rint((g_new[:2, 3] - g_prev[:2, 3]) / RES).astype(int)
                want_o, want_f = ref.shift(want_o, di, dj), ref.shift(want_f, di, dj)
            else:
                rel = np.linalg.inv(g_prev) @ g_new
                want_o, want_f = ref.warp(want_o, rel, RES), ref.warp(want_f, rel, RES)
        o, f, _ = ref.combine(want_o, want_f, z_o, z_f)
        want_o, want_f = o.astype(np.float32), f.astype(np.float32)
        np.testing.assert_allclose(got_o, want_o, atol=1e-5)
        np.testing.assert_allclose(got_f, want_f, atol=1e-5)
        prev_pose, prev_t = p, t


def test_world_mode_whole_cell_translation_shifts_exactly():
    cfg = _config(**{"grid.frame_mode": "world", "aging.alpha": 1.0})
    grid = EvidentialGrid(cfg)
    labels, z_o, z_f = random_measurement(np.random.default_rng(4))
    first_o, first_f = (a.copy() for a in grid.update(labels, z_o, z_f, pose(0.05, -0.1, 0.7), 0))
    moved = pose(0.05 + 5 * RES, -0.1 - 3 * RES, 1.9)
    m_o, m_f = grid.update(*vacuous(), moved, 100_000_000)
    np.testing.assert_array_equal(m_o[:-5, 3:], first_o[5:, :-3])
    np.testing.assert_array_equal(m_f[:-5, 3:], first_f[5:, :-3])
    assert not m_o[-5:].any() and not m_o[:, :3].any()  # entering cells start unknown
    assert not m_f[-5:].any() and not m_f[:, :3].any()


def test_world_mode_geometry_snaps_centre_and_rotates_points():
    cfg = _config(**{"grid.frame_mode": "world"})
    p = pose(10.2, -3.45, 0.8, pitch=0.05)
    grid_pose, grid_from_sensor = grid_geometry(p, cfg)
    np.testing.assert_array_equal(grid_pose[:3, :3], np.eye(3))
    np.testing.assert_allclose(grid_pose[:2, 3] / RES, np.rint(grid_pose[:2, 3] / RES), atol=1e-9)
    np.testing.assert_allclose(grid_from_sensor[:3, :3], p[:3, :3], atol=1e-12)
    assert np.all(np.abs(grid_from_sensor[:2, 3]) <= RES / 2 + 1e-12)
    np.testing.assert_allclose(grid_pose @ grid_from_sensor, p, atol=1e-12)


def test_vehicle_mode_geometry_levels_points_without_yaw():
    cfg = GridConfig()
    p = pose(10.2, -3.45, 0.8, pitch=0.05)
    grid_pose, grid_from_sensor = grid_geometry(p, cfg)
    assert math.atan2(grid_from_sensor[1, 0], grid_from_sensor[0, 0]) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(grid_from_sensor[:3, 3], 0.0, atol=1e-12)
    np.testing.assert_allclose(grid_pose[:3, 3], p[:3, 3])
    # a point straight ahead of a pitched sensor lands lower/higher in the levelled grid frame
    ahead = grid_from_sensor @ np.array([10.0, 0, 0, 1])
    assert ahead[2] == pytest.approx(-10 * math.sin(0.05))


def test_vehicle_mode_quarter_turn_rotates_the_grid():
    cfg = _config(**{"aging.alpha": 1.0})
    grid = EvidentialGrid(cfg)
    labels, z_o, z_f = random_measurement(np.random.default_rng(5))
    first_o, first_f = (a.copy() for a in grid.update(labels, z_o, z_f, pose(3.0, 4.0, 0.3), 0))
    m_o, m_f = grid.update(*vacuous(), pose(3.0, 4.0, 0.3 + math.pi / 2), 100_000_000)
    np.testing.assert_array_equal(m_o, np.rot90(first_o, -1))
    np.testing.assert_array_equal(m_f, np.rot90(first_f, -1))


def test_vehicle_mode_forward_motion_moves_content_backwards():
    cfg = _config(**{"aging.alpha": 1.0})
    grid = EvidentialGrid(cfg)
    labels, z_o, z_f = random_measurement(np.random.default_rng(6))
    first_o = grid.update(labels, z_o, z_f, pose(0, 0, 0.4), 0)[0].copy()
    step = 4 * RES
    m_o = grid.update(*vacuous(), pose(step * math.cos(0.4), step * math.sin(0.4), 0.4), 100_000_000)[0]
    np.testing.assert_array_equal(m_o[:-4], first_o[4:])
    assert not m_o[-4:].any()


def test_aging_uses_the_time_gap():
    grid = EvidentialGrid(GridConfig())
    labels, z_o, z_f = random_measurement(np.random.default_rng(7))
    first_o, first_f = (a.copy() for a in grid.update(labels, z_o, z_f, pose(), 0))
    m_o, m_f = grid.update(*vacuous(), pose(), 200_000_000)
    np.testing.assert_allclose(m_o, 0.81 * first_o, atol=1e-6)
    np.testing.assert_allclose(m_f, 0.81 * first_f, atol=1e-6)
    m_o, _ = grid.update(*vacuous(), pose(), 250_000_000)
    np.testing.assert_allclose(m_o, 0.81 * 0.9**0.5 * first_o, atol=1e-6)
    with pytest.raises(ValueError, match="backwards"):
        grid.update(*vacuous(), pose(), 100_000_000)


def test_repeated_hits_reach_the_paper_fixed_point():
    grid = EvidentialGrid(GridConfig())
    labels = np.ones((SIZE, SIZE), np.uint8)
    z_o = np.full((SIZE, SIZE), 0.95, np.float32)
    z_f = np.zeros((SIZE, SIZE), np.float32)
    for k in range(100):
        m_o, m_f = grid.update(labels, z_o, z_f, pose(), k * 100_000_000)
    np.testing.assert_allclose(m_o, 0.95 / 0.955, atol=1e-5)


def test_update_rejects_wrong_shapes():
    grid = EvidentialGrid(GridConfig())
    with pytest.raises(ValueError, match="128x128"):
        grid.update(*vacuous(64), pose(), 0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), mode=st.sampled_from(["vehicle", "world"]), alpha=st.floats(0.0, 1.0))
def test_fused_masses_stay_valid(seed, mode, alpha):
    rng = np.random.default_rng(seed)
    cfg = _config(
        **{
            "grid.frame_mode": mode,
            "grid.size": 32,
            "aging.alpha": alpha,
            "masses.occupied": float(rng.uniform(0, 1)),
            "masses.free": float(rng.uniform(0, 1)),
        }
    )
    grid = EvidentialGrid(cfg)
    t = 0
    for _ in range(4):
        labels = rng.integers(0, 4, (32, 32)).astype(np.uint8)
        z_o = np.select([labels == 1, labels == 3], [cfg.masses.occupied, 1.0], 0.0).astype(np.float32)
        z_f = np.where(labels == 2, cfg.masses.free, 0.0).astype(np.float32)
        t += int(rng.integers(0, 300_000_000))
        m_o, m_f = grid.update(labels, z_o, z_f, pose(*rng.uniform(-3, 3, 2), rng.uniform(-3, 3)), t)
        assert np.all((m_o >= 0) & (m_o <= 1) & (m_f >= 0) & (m_f <= 1))
        assert np.all(m_o + m_f <= 1.0 + 1e-6)


def _sweeps(n: int):
    paths = sorted(KITTI_SWEEPS.glob("*.bin"))[:n]
    if len(paths) < n:
        pytest.skip(f"real KITTI sweeps not available in {KITTI_SWEEPS}")
    return [np.fromfile(p, dtype=np.float32).reshape(-1, 4) for p in paths]


@pytest.mark.parametrize("mode", ["vehicle", "world"])
def test_grid_builder_equals_measure_then_update(mode):
    cfg = _config(**{"grid.frame_mode": mode})
    rng = np.random.default_rng(8)
    builder = GridBuilder(cfg)
    grid = EvidentialGrid(cfg)
    for k in range(3):
        p = pose(0.9 * k, 0.1 * k, 0.05 * k, pitch=0.01)
        frame = Frame(t_ns=k * 100_000_000, points=synthetic_sweep(rng), sensor_pose=p)
        step = builder.step(frame)
        grid_pose, grid_from_sensor = grid_geometry(p, cfg)
        labels, z_o, z_f = measurement_grid(frame.points, cfg, grid_from_sensor)
        m_o, m_f = grid.update(labels, z_o, z_f, p, frame.t_ns)
        assert isinstance(step, GridStep) and step.t_ns == frame.t_ns
        np.testing.assert_array_equal(step.labels, labels)
        np.testing.assert_array_equal(step.m_o, m_o)
        np.testing.assert_array_equal(step.m_f, m_f)
        np.testing.assert_array_equal(step.grid_pose, grid_pose)
        assert step.m_o is not builder.grid.m_o  # caller keeps its own copy


@pytest.mark.realdata
def test_grid_builder_on_real_kitti_sweeps():
    builder = GridBuilder(GridConfig())
    steps = [
        builder.step(Frame(t_ns=k * 100_000_000, points=pts, sensor_pose=np.eye(4)))
        for k, pts in enumerate(_sweeps(5))
    ]
    last = steps[-1]
    assert last.m_o.dtype == np.float32 and last.labels.dtype == np.uint8
    assert last.grid_pose.shape == (4, 4) and last.grid_pose.dtype == np.float64
    confident = (last.m_o > 0.99).sum()
    assert confident > 100  # static structure seen 5 times over
    assert (last.m_o > 0.5).sum() >= (steps[0].m_o > 0.5).sum() * 0.8
    assert np.all(last.m_o + last.m_f <= 1.0 + 1e-6)
