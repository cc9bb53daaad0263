"""Measurement grids: every kernel against its NumPy twin, the geometry, and a real KITTI sweep."""

from __future__ import annotations

import math

import numpy as np
import numpy_reference as ref
import pytest

from conftest import SHARED_DATA as DATA
from gridgen import ground, raycast
from gridgen.config import GridConfig
from gridgen.measure import (
    EGO,
    FREE,
    OCCUPIED,
    UNKNOWN,
    CellParams,
    MeasurementBuilder,
    SelectParams,
    cell_params,
    ego_footprint,
    label_cells,
    measurement_grid,
    select_params,
    select_points,
)

KITTI_SWEEPS = (
    DATA
    / "kitti_raw_2011_09_26_partial"
    / "2011_09_26"
    / "2011_09_26_drive_0000_sync"
    / "velodyne_points"
    / "data"
)


def synthetic_sweep(
    rng: np.random.Generator, n_ground: int = 3000, n_objects: int = 6, slope: float = 0.0
) -> np.ndarray:
    """A sensor 1.73 m above a (possibly sloped) road with box-shaped obstacles standing on it."""
    r = rng.uniform(2.0, 30.0, n_ground)
    a = rng.uniform(-math.pi, math.pi, n_ground)
    x, y = r * np.cos(a), r * np.sin(a)
    z = -1.73 + slope * x + rng.normal(0.0, 0.02, n_ground)
    parts = [np.stack([x, y, z], axis=1)]
    for _ in range(n_objects):
        cx, cy = rng.uniform(-18, 18, 2)
        if abs(cx) < 4 and abs(cy) < 3:
            cx += 6.0
        k = 300
        pts = np.stack(
            [
                cx + rng.uniform(-1, 1, k),
                cy + rng.uniform(-0.8, 0.8, k),
                -1.73 + slope * cx + rng.uniform(0.0, 1.6, k),
            ],
            axis=1,
        )
        parts.append(pts)
    pts = np.concatenate(parts).astype(np.float32)
    intensity = rng.random((len(pts), 1), dtype=np.float32)
    return np.concatenate([pts, intensity], axis=1)


def wall_sweep(rng: np.random.Generator) -> np.ndarray:
    """Ground in front of the sensor up to a wall at x = 10 m spanning |y| ≤ 6 m."""
    x = rng.uniform(2.0, 9.8, 4000)
    y = rng.uniform(-6.0, 6.0, 4000)
    ground_pts = np.stack([x, y, -1.73 + rng.normal(0, 0.01, 4000)], axis=1)
    wy = rng.uniform(-6.0, 6.0, 3000)
    wall = np.stack([rng.uniform(10.0, 10.2, 3000), wy, rng.uniform(-1.7, 1.5, 3000)], axis=1)
    return np.concatenate([ground_pts, wall]).astype(np.float32)


def _config(**overrides) -> GridConfig:
    return GridConfig().with_overrides(overrides)


def _world_transform(yaw: float, dx: float, dy: float, roll: float = 0.0) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    cr, sr = math.cos(roll), math.sin(roll)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    t = np.eye(4)
    t[:3, :3] = rz @ rx
    t[:3, 3] = (dx, dy, 0.0)
    return t


def test_select_points_matches_reference():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-40, 40, (5000, 4)).astype(np.float32)
    pts[:, 2] = rng.uniform(-3, 6, 5000)
    pts[:50, :2] = rng.uniform(-1.0, 1.0, (50, 2))  # inside the ego box / min range
    cfg = GridConfig()
    t = _world_transform(2.1, 0.13, -0.07, roll=0.03)
    out = np.empty((5000, 3), dtype=np.float32)
    pu = np.empty(5000, dtype=np.int64)
    pv = np.empty(5000, dtype=np.int64)
    n = select_points(pts, select_params(cfg), t, out, pu, pv)
    want = ref.select_points(pts, cfg.ground, cfg.ego)
    np.testing.assert_array_equal(out[:n], want)
    want_u, want_v = ref.project_points(want, t, cfg.grid.resolution_m, cfg.grid.size)
    np.testing.assert_array_equal(pu[:n], want_u)
    np.testing.assert_array_equal(pv[:n], want_v)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ground_mrf_matches_reference(seed):
    rng = np.random.default_rng(seed)
    xyz = synthetic_sweep(rng, slope=0.02 * seed)[:, :3]
    g = GridConfig().ground
    got = ground.ground_mask(xyz, g)
    want = ref.ground_mrf(
        xyz, g.mrf_cell_m, g.mrf_threshold_m, g.empty_ground_z_m, ground.mrf_rings(g.max_xy_m, g.mrf_cell_m)
    )
    np.testing.assert_array_equal(got, want)
    assert got[:3000].mean() > 0.3 and got[3000:].mean() < 0.5


def test_ground_mrf_empty_centre_uses_default_height():
    g = GridConfig().ground
    xyz = np.array([[0.5, 0.0, -1.70], [0.9, 0.0, -1.0]], dtype=np.float32)
    got = ground.ground_mask(xyz, g)
    np.testing.assert_array_equal(got, [True, False])
    np.testing.assert_array_equal(
        got,
        ref.ground_mrf(
            xyz,
            g.mrf_cell_m,
            g.mrf_threshold_m,
            g.empty_ground_z_m,
            ground.mrf_rings(g.max_xy_m, g.mrf_cell_m),
        ),
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_ground_band_matches_reference(seed):
    rng = np.random.default_rng(seed)
    xyz = synthetic_sweep(rng)[:, :3]
    g = _config(**{"ground.method": "band"}).ground
    got = ground.ground_mask(xyz, g)
    want, level = ref.ground_band(xyz, g.band_height_m, g.empty_ground_z_m, ground.band_bins(g.max_z_m))
    np.testing.assert_array_equal(got, want)
    assert abs(level + 1.73) < 0.05
    assert got[:3000].mean() > 0.95 and got[3000:].mean() < 0.3


@pytest.mark.parametrize("seed", [0, 1])
def test_ground_ransac_matches_reference(seed):
    rng = np.random.default_rng(seed)
    xyz = synthetic_sweep(rng, slope=0.03)[:, :3]
    g = _config(**{"ground.method": "ransac", "ground.ransac_seed": 11 + seed}).ground
    remover = ground.GroundRemover(g)
    got = np.zeros(len(xyz), dtype=bool)
    remover.classify(np.ascontiguousarray(xyz), len(xyz), got)
    want, plane, _ = ref.ground_ransac(
        xyz, g.ransac_iterations, g.ransac_threshold_m, g.ransac_seed, g.empty_ground_z_m
    )
    np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(remover.plane, plane, atol=1e-12)
    assert remover.plane[2] > 0.99 and got[:3000].mean() > 0.9


def test_ground_ransac_is_deterministic_and_seeded():
    xyz = synthetic_sweep(np.random.default_rng(5), slope=0.03)[:, :3]
    base = _config(**{"ground.method": "ransac"}).ground
    a = ground.GroundRemover(base)
    b = ground.GroundRemover(base)
    out_a = np.zeros(len(xyz), bool)
    out_b = np.zeros(len(xyz), bool)
    a.classify(xyz, len(xyz), out_a)
    b.classify(xyz, len(xyz), out_b)
    np.testing.assert_array_equal(out_a, out_b)
    np.testing.assert_array_equal(a.plane, b.plane)
    other = ground.GroundRemover(_config(**{"ground.method": "ransac", "ground.ransac_seed": 99}).ground)
    other.classify(xyz, len(xyz), out_b)
    assert not np.array_equal(a.plane, other.plane)


def _random_endpoints(rng, n, size, sensor):
    """Endpoints inside and far outside the grid, many exactly on cell boundaries and corners."""
    pu = rng.integers(-60 * raycast.ONE, (size + 60) * raycast.ONE, n)
    pv = rng.integers(-60 * raycast.ONE, (size + 60) * raycast.ONE, n)
    on_grid = rng.random(n) < 0.3
    pu[on_grid] = (pu[on_grid] >> raycast.FRAC_BITS) << raycast.FRAC_BITS
    pv[on_grid[::-1]] = (pv[on_grid[::-1]] >> raycast.FRAC_BITS) << raycast.FRAC_BITS
    # exact diagonals through the sensor and rays along grid lines
    k = n // 10
    steps = rng.integers(-80, 80, k) * raycast.ONE
    pu[:k] = sensor[0] + steps
    pv[:k] = sensor[1] + steps * rng.choice([-1, 1], k)
    pu[k : 2 * k] = sensor[0]
    return pu.astype(np.int64), pv.astype(np.int64)


@pytest.mark.parametrize("sensor", [(32, 32), (31.5, 30.25), (32.3, 31.9), (0.2, 63.9)])
def test_free_space_ray_matches_reference(sensor):
    rng = np.random.default_rng(int(sensor[0] * 10))
    size = 64
    su, sv = (int(round(c * raycast.ONE)) for c in sensor)
    pu, pv = _random_endpoints(rng, 3000, size, (su, sv))
    free = np.zeros((size, size), dtype=np.uint8)
    fan = np.zeros((size, size, 4), dtype=np.int32)
    walked = raycast.free_space_ray(np.int64(su), np.int64(sv), pu, pv, len(pu), free, fan)
    want = np.zeros((size, size), dtype=np.uint8)
    plain_steps = 0
    for u, v in zip(pu, pv, strict=True):
        cells = ref.walk(su, sv, u, v, (size, size))
        plain_steps += len(cells)
        for i, j in cells:
            want[i, j] = 1
    np.testing.assert_array_equal(free, want)
    assert walked < plain_steps / 2  # the fans skip most of the plain traversal's work


def test_single_rays_match_reference_walk():
    rng = np.random.default_rng(3)
    size = 16
    fan = np.zeros((size, size, 4), dtype=np.int32)
    for _ in range(400):
        su, sv = rng.integers(0, size * raycast.ONE, 2)
        if rng.random() < 0.5:
            su, sv = (su >> 16) << 16, (sv >> 16) << 16
        pu, pv = _random_endpoints(rng, 1, size, (su, sv))
        free = np.zeros((size, size), dtype=np.uint8)
        raycast.free_space_ray(np.int64(su), np.int64(sv), pu, pv, 1, free, fan)
        want = np.zeros_like(free)
        for i, j in ref.walk(su, sv, pu[0], pv[0], (size, size)):
            want[i, j] = 1
        np.testing.assert_array_equal(free, want)


def test_many_small_fans_match_reference():
    """Tiny grids, sensors on cell corners and edges, endpoints on corners: the tie-breaking cases."""
    rng = np.random.default_rng(4)
    for _ in range(150):
        size = int(rng.choice([4, 8, 16]))
        su, sv = rng.integers(0, size * raycast.ONE, 2)
        snap = rng.random()
        if snap < 0.4:
            su, sv = (su >> 16) << 16, (sv >> 16) << 16
        elif snap < 0.6:
            su = (su >> 16) << 16
        pu, pv = _random_endpoints(rng, int(rng.integers(2, 200)), size, (su, sv))
        pu[::3] = (pu[::3] >> 16) << 16
        pv[::3] = (pv[::3] >> 16) << 16
        free = np.zeros((size, size), dtype=np.uint8)
        fan = np.zeros((size, size, 4), dtype=np.int32)
        raycast.free_space_ray(np.int64(su), np.int64(sv), pu, pv, len(pu), free, fan)
        np.testing.assert_array_equal(free, ref.free_space_ray(su, sv, pu, pv, (size, size)))


@pytest.mark.parametrize("rays", [508, 100, 700])
def test_free_space_reference_matches_reference(rays):
    rng = np.random.default_rng(rays)
    size = 128
    occupied = (rng.random((size, size)) < 0.02).astype(np.uint8)
    su, sv = 64 * raycast.ONE + 1234, 64 * raycast.ONE - 999
    targets = raycast.boundary_targets(size, rays)
    free = np.zeros((size, size), dtype=np.uint8)
    raycast.free_space_reference(np.int64(su), np.int64(sv), targets, occupied, free)
    np.testing.assert_array_equal(free, ref.free_space_reference(su, sv, occupied, rays))
    assert len({tuple(t) for t in targets}) == min(rays, 4 * size - 4)


CONFIGS = [
    {},
    {"ground.method": "band"},
    {"ground.method": "ransac"},
    {"free_space.method": "reference"},
    {"ground.method": "band", "free_space.method": "reference", "ego.footprint": False},
    {"grid.size": 64, "grid.resolution_m": 0.5, "masses.occupied": 0.7, "masses.free": 0.6},
]


@pytest.mark.parametrize("overrides", CONFIGS)
@pytest.mark.parametrize("moved", [False, True])
def test_measurement_grid_matches_reference(overrides, moved):
    cfg = _config(**overrides)
    rng = np.random.default_rng(len(overrides))
    pts = synthetic_sweep(rng)
    t = _world_transform(0.7, 0.11, -0.16, roll=0.02) if moved else None
    labels, m_o, m_f = measurement_grid(pts, cfg, t)
    want_labels, want_o, want_f = ref.measurement_grid(pts, cfg, t)
    np.testing.assert_array_equal(labels, want_labels)
    np.testing.assert_allclose(m_o, want_o, atol=1e-7)
    np.testing.assert_allclose(m_f, want_f, atol=1e-7)
    assert labels.dtype == np.uint8 and m_o.dtype == np.float32 and m_f.dtype == np.float32
    assert np.all(m_o + m_f <= 1.0 + 1e-6)


def test_wall_occupied_free_in_front_unknown_behind():
    cfg = _config(**{"ego.footprint": False})
    labels, m_o, m_f = measurement_grid(wall_sweep(np.random.default_rng(0)), cfg)
    res, half = cfg.grid.resolution_m, cfg.grid.size // 2

    def cell(x, y):
        return labels[int(math.floor(x / res)) + half, int(math.floor(y / res)) + half]

    for y in np.linspace(-4, 4, 17):
        assert cell(10.1, y) == OCCUPIED
        for x in (3.0, 6.0, 9.0):
            assert cell(x, y) == FREE
        for x in (12.0, 15.0, 20.0):
            assert cell(x, y) == UNKNOWN
    assert cell(-10.0, 0.0) == UNKNOWN  # no returns behind the sensor
    assert np.all(m_o[labels == OCCUPIED] == np.float32(0.95))
    assert np.all(m_f[labels == FREE] == np.float32(0.95))
    assert np.all((m_o == 0) & (m_f == 0) | (labels != UNKNOWN))


def test_reference_rays_stop_at_the_wall_too():
    cfg = _config(**{"free_space.method": "reference", "ego.footprint": False})
    labels, _, _ = measurement_grid(wall_sweep(np.random.default_rng(0)), cfg)
    half = cfg.grid.size // 2
    assert labels[half + 30, half] == OCCUPIED
    assert labels[half + 15, half] == FREE
    assert labels[half + 40, half] == UNKNOWN
    assert labels[half - 20, half] == FREE  # boundary rays prove free where nothing was hit


def test_ego_footprint_cells_and_mass():
    cfg = GridConfig()
    labels, m_o, m_f = measurement_grid(wall_sweep(np.random.default_rng(0)), cfg)
    res, half = cfg.grid.resolution_m, cfg.grid.size // 2
    ego = labels == EGO
    centres = (np.arange(cfg.grid.size) + 0.5 - half) * res
    x, y = np.meshgrid(centres, centres, indexing="ij")
    inside = (x >= cfg.ego.box_x_min_m) & (x <= cfg.ego.box_x_max_m) & (np.abs(y) <= cfg.ego.box_half_width_m)
    np.testing.assert_array_equal(ego, inside)
    assert np.all(m_o[ego] == 1.0) and np.all(m_f[ego] == 0.0)
    no_ego, _, _ = measurement_grid(wall_sweep(np.random.default_rng(0)), _config(**{"ego.footprint": False}))
    assert not np.any(no_ego == EGO)


def test_points_in_the_ego_box_are_dropped():
    cfg = _config(**{"ego.footprint": False})
    inside = np.array([[1.0, 0.5, 0.3], [-1.0, -1.2, -1.0], [0.3, 0.2, -1.7]], dtype=np.float32)
    labels, _, _ = measurement_grid(inside, cfg)
    assert not np.any(labels == OCCUPIED)
    outside = np.array([[3.0, 0.0, 0.3]], dtype=np.float32)
    labels, _, _ = measurement_grid(outside, cfg)
    assert labels[64 + 9, 64] == OCCUPIED


def test_corrupt_returns_are_dropped_not_cast():
    cfg = _config(**{"ego.footprint": False})
    tilted = _world_transform(0.0, 0.0, 0.0, roll=0.05)
    good = np.array([[5.0, 1.0, 0.0]], dtype=np.float32)
    bad = np.array(
        [[5.0, 1.0, -1e9], [5.0, -1.0, -np.inf], [np.nan, 1.0, 0.0], [5.0, 2.0, np.nan]], dtype=np.float32
    )
    want = measurement_grid(good, cfg, tilted)
    got = measurement_grid(np.concatenate([good, bad]), cfg, tilted)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(got, ref.measurement_grid(np.concatenate([good, bad]), cfg, tilted), strict=True):
        np.testing.assert_allclose(a, b)


def test_builder_reuses_buffers_and_rejects_bad_input():
    builder = MeasurementBuilder(GridConfig())
    pts = synthetic_sweep(np.random.default_rng(0))
    first = builder(pts)[0]
    assert builder(pts[:100])[0] is first
    with pytest.raises(ValueError, match="N×3"):
        builder(np.zeros((5, 2), dtype=np.float32))
    with pytest.raises(ValueError, match="4x4"):
        builder(pts, np.eye(3))
    with pytest.raises(ValueError, match="limit"):
        MeasurementBuilder(_config(**{"grid.size": 8192}))
    builder(np.zeros((400_000, 3), dtype=np.float32))  # grows its point buffers


def _kitti_sweep(k: int = 0) -> np.ndarray:
    path = KITTI_SWEEPS / f"{k:010d}.bin"
    if not path.exists():
        pytest.skip(f"real KITTI sweep not available at {path}")
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


@pytest.mark.realdata
def test_real_kitti_sweep_is_plausible():
    pts = _kitti_sweep()
    builder = MeasurementBuilder(GridConfig())
    labels, m_o, m_f = builder(pts)
    n = builder.n_selected
    ground_fraction = builder.is_ground[:n].mean()
    assert len(pts) > 100_000 and 0.8 * len(pts) < n
    assert 0.15 < ground_fraction < 0.8
    counts = np.bincount(labels.ravel(), minlength=4)
    assert counts[OCCUPIED] > 300 and counts[FREE] > 3 * counts[OCCUPIED] and counts[UNKNOWN] > 0
    assert counts[EGO] > 50


@pytest.mark.realdata
@pytest.mark.parametrize("overrides", [{}, {"ground.method": "band", "free_space.method": "reference"}])
def test_real_kitti_sweep_matches_reference(overrides):
    pts = _kitti_sweep(3)[::8]
    cfg = _config(**overrides)
    labels, m_o, m_f = measurement_grid(pts, cfg)
    want_labels, want_o, want_f = ref.measurement_grid(pts, cfg)
    np.testing.assert_array_equal(labels, want_labels)
    np.testing.assert_allclose(m_o, want_o, atol=1e-7)
    np.testing.assert_allclose(m_f, want_f, atol=1e-7)


def test_selection_parameters_are_named_and_built_from_the_configuration():
    """The kernels take one typed tuple: each field is the configuration value of its name."""
    settings = {"ego.box_x_min_m": -1.5, "ego.min_range_m": 2.5, "ground.mrf_cell_m": 0.5}
    cfg = GridConfig().with_overrides(settings)
    p = select_params(cfg, rings=7)
    assert isinstance(p, SelectParams) and p.rings == 7 and p.inv_mrf_cell == 2.0
    assert (p.box_x_min, p.min_range, p.max_z) == (-1.5, 2.5, cfg.ground.max_z_m)
    assert (p.resolution, p.cells) == (cfg.grid.resolution_m, cfg.grid.size)
    assert p._fields.index("box_x_min") < p._fields.index("box_x_max")  # swapping needs a name now


@pytest.mark.parametrize("seed", range(4))
def test_ego_footprint_matches_reference(seed):
    """Random footprints (unlike the drop box) under random grid poses: the kernel equals its NumPy twin."""
    rng = np.random.default_rng(seed)
    x_min = rng.uniform(-3.0, 0.0)
    settings = {
        "ego.footprint_x_min_m": x_min,
        "ego.footprint_x_max_m": x_min + rng.uniform(0.5, 5.0),
        "ego.footprint_half_width_m": rng.uniform(0.2, 2.0),
        "grid.resolution_m": rng.uniform(0.1, 0.5),
    }
    cfg = GridConfig().with_overrides(settings)
    t = _world_transform(rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi))
    ego = np.zeros((cfg.grid.size, cfg.grid.size), dtype=np.bool_)
    ego_footprint(t, cell_params(cfg), ego)
    want = ref.ego_footprint(t, cfg.grid.resolution_m, ego.shape, cfg.ego)
    np.testing.assert_array_equal(ego, want)
    assert want.any()


@pytest.mark.parametrize("use_ego", [True, False])
def test_label_cells_matches_reference(use_ego):
    rng = np.random.default_rng(int(use_ego))
    masses = {"masses.occupied": rng.uniform(), "masses.free": rng.uniform(), "masses.ego": rng.uniform()}
    cfg = GridConfig().with_overrides({**masses, "ego.footprint": use_ego})
    shape = (cfg.grid.size, cfg.grid.size)
    occupied, free = (rng.random(shape) < 0.3).astype(np.uint8), (rng.random(shape) < 0.5).astype(np.uint8)
    ego = rng.random(shape) < 0.1
    labels, m_o, m_f = np.zeros(shape, np.uint8), np.zeros(shape, np.float32), np.zeros(shape, np.float32)
    label_cells(occupied, free, ego, cell_params(cfg), labels, m_o, m_f)
    want_labels, want_o, want_f = ref.label_cells(occupied, free, ego, use_ego, cfg.masses)
    np.testing.assert_array_equal(labels, want_labels)
    np.testing.assert_allclose(m_o, want_o, atol=1e-7)
    np.testing.assert_allclose(m_f, want_f, atol=1e-7)


def test_cell_parameters_are_named_and_built_from_the_configuration():
    """The footprint takes ego.footprint_* (not the drop box), the labels the masses, each by its name."""
    settings = {"ego.footprint_x_min_m": -0.5, "ego.footprint_half_width_m": 0.9, "masses.free": 0.6}
    cfg = GridConfig().with_overrides({**settings, "ego.footprint": False})
    p = cell_params(cfg)
    assert isinstance(p, CellParams) and p.resolution == cfg.grid.resolution_m
    assert (p.footprint_x_min, p.footprint_x_max, p.footprint_half_width) == (
        -0.5,
        cfg.ego.footprint_x_max_m,
        0.9,
    )
    assert p.footprint_x_min != cfg.ego.box_x_min_m
    assert (p.use_ego, p.mass_occupied, p.mass_free, p.mass_ego) == (
        False,
        cfg.masses.occupied,
        0.6,
        cfg.masses.ego,
    )
