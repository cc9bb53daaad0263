"""One sweep → one measurement grid: per-cell label and the masses that label carries.

Order (as in the paper's pipeline): crop and ego filter in the sensor frame, ground removal in the
sensor frame, then the points move into the grid frame (``grid_from_sensor``) where obstacles are
rasterised and free space is cast. Labels: 0 unknown, 1 occupied, 2 free, 3 ego.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from gridgen.config import GridConfig
from gridgen.ground import GroundRemover, mrf_bin_point, mrf_label_cells
from gridgen.raycast import (
    FRAC_BITS,
    MAX_GRID_CELLS,
    MAX_REACH_CELLS,
    ONE,
    boundary_targets,
    free_space_ray,
    free_space_reference,
    to_fixed,
)

UNKNOWN, OCCUPIED, FREE, EGO = 0, 1, 2, 3


@numba.njit(cache=True, nogil=True, inline="always")
def _keep(x: float, y: float, z: float, gx: float, gy: float, max_z: float, max_xy: float,
          box_x_min: float, box_x_max: float, box_half_width: float, min_range_sq: float,
          reach_m: float) -> bool:
    """Whether one return survives the crop, the ego box, the minimum range and the reach limit."""
    ay = abs(y)
    # one non-short-circuit test: separate branches mispredict on real sweeps
    return ((z <= max_z) & (abs(x) <= max_xy) & (ay <= max_xy)
            & ((x < box_x_min) | (x > box_x_max) | (ay > box_half_width))
            & (np.float64(x) * x + np.float64(y) * y >= min_range_sq)
            & (abs(gx) <= reach_m) & (abs(gy) <= reach_m))


@numba.njit(cache=True, nogil=True)
def select_points(points: np.ndarray, max_z: float, max_xy: float, box_x_min: float, box_x_max: float,
                  box_half_width: float, min_range: float, grid_from_sensor: np.ndarray,
                  resolution: float, cells: int, out: np.ndarray, pu: np.ndarray, pv: np.ndarray) -> int:
    """Keep the returns that survive the crop and the ego filter; returns their count n.

    ``out[:n]`` receives them in the sensor frame, ``pu[:n]``, ``pv[:n]`` their fixed-point grid
    coordinates (see ``raycast``) after ``grid_from_sensor``; one pass over the sweep does both.
    Returns landing more than MAX_REACH_CELLS from the grid centre (a corrupt z under a tilted
    sensor, or a non-finite one) are dropped too, which keeps the ray arithmetic within int64.
    """
    t = grid_from_sensor
    t00, t01, t02, t03 = t[0, 0], t[0, 1], t[0, 2], t[0, 3]
    t10, t11, t12, t13 = t[1, 0], t[1, 1], t[1, 2], t[1, 3]
    scale = ONE / resolution
    offset = cells / 2.0 * ONE + 0.5
    reach_m = MAX_REACH_CELLS * resolution
    min_range_sq = min_range * min_range
    n = 0
    for p in range(points.shape[0]):
        x = points[p, 0]
        y = points[p, 1]
        z = points[p, 2]
        gx = t00 * x + t01 * y + t02 * z + t03
        gy = t10 * x + t11 * y + t12 * z + t13
        if _keep(x, y, z, gx, gy, max_z, max_xy, box_x_min, box_x_max, box_half_width, min_range_sq,
                 reach_m):
            out[n, 0] = x
            out[n, 1] = y
            out[n, 2] = z
            pu[n] = np.int64(math.floor(gx * scale + offset))
            pv[n] = np.int64(math.floor(gy * scale + offset))
            n += 1
    return n


@numba.njit(cache=True, nogil=True)
def select_and_bin(points: np.ndarray, max_z: float, max_xy: float, box_x_min: float, box_x_max: float,
                   box_half_width: float, min_range: float, grid_from_sensor: np.ndarray,
                   resolution: float, cells: int, mrf_cell_m: float, rings: int, out: np.ndarray,
                   pu: np.ndarray, pv: np.ndarray, cell_of: np.ndarray, z_max: np.ndarray,
                   z_min: np.ndarray) -> int:
    """``select_points`` and the ``mrf`` binning of ``ground_mrf`` in one pass over the sweep.

    Besides ``out``, ``pu``, ``pv`` it fills ``cell_of[:n]`` and the per-cell z ranges exactly as
    ``ground_mrf`` does, so ``mrf_label_cells`` can follow directly.
    """
    t = grid_from_sensor
    t00, t01, t02, t03 = t[0, 0], t[0, 1], t[0, 2], t[0, 3]
    t10, t11, t12, t13 = t[1, 0], t[1, 1], t[1, 2], t[1, 3]
    scale = ONE / resolution
    offset = cells / 2.0 * ONE + 0.5
    reach_m = MAX_REACH_CELLS * resolution
    min_range_sq = min_range * min_range
    inv_cell = 1.0 / mrf_cell_m
    side = 2 * rings + 1
    z_max[:] = -np.inf
    z_min[:] = np.inf
    n = 0
    for p in range(points.shape[0]):
        x = points[p, 0]
        y = points[p, 1]
        z = points[p, 2]
        gx = t00 * x + t01 * y + t02 * z + t03
        gy = t10 * x + t11 * y + t12 * z + t13
        if _keep(x, y, z, gx, gy, max_z, max_xy, box_x_min, box_x_max, box_half_width, min_range_sq,
                 reach_m):
            out[n, 0] = x
            out[n, 1] = y
            out[n, 2] = z
            pu[n] = np.int64(math.floor(gx * scale + offset))
            pv[n] = np.int64(math.floor(gy * scale + offset))
            cell_of[n] = mrf_bin_point(x, y, z, inv_cell, rings, side, z_max, z_min)
            n += 1
    return n


@numba.njit(cache=True, nogil=True)
def flag_and_rasterise(cell_of: np.ndarray, cell_ground: np.ndarray, pu: np.ndarray, pv: np.ndarray,
                       n: int, is_ground: np.ndarray, occupied: np.ndarray) -> None:
    """Per-point ``mrf`` ground flags from the cell labels, and ``rasterise_obstacles``, in one pass."""
    h, w = occupied.shape
    occupied[:, :] = 0
    for p in range(n):
        c = cell_of[p]
        g = c >= 0 and cell_ground[c]
        is_ground[p] = g
        if g:
            continue
        i = pu[p] >> FRAC_BITS
        j = pv[p] >> FRAC_BITS
        if 0 <= i < h and 0 <= j < w:
            occupied[i, j] = 1


@numba.njit(cache=True, nogil=True)
def rasterise_obstacles(pu: np.ndarray, pv: np.ndarray, is_ground: np.ndarray, n: int,
                        occupied: np.ndarray) -> None:
    """Mark the cell of every non-ground return that falls inside the grid as occupied."""
    h, w = occupied.shape
    occupied[:, :] = 0
    for p in range(n):
        if is_ground[p]:
            continue
        i = pu[p] >> FRAC_BITS
        j = pv[p] >> FRAC_BITS
        if 0 <= i < h and 0 <= j < w:
            occupied[i, j] = 1


@numba.njit(cache=True, nogil=True)
def ego_footprint(grid_from_sensor: np.ndarray, resolution: float, box_x_min: float, box_x_max: float,
                  box_half_width: float, ego: np.ndarray) -> None:
    """Cells whose centre lies in the ego box (sensor x/y, heading of the sensor in the grid frame)."""
    h, w = ego.shape
    yaw = math.atan2(grid_from_sensor[1, 0], grid_from_sensor[0, 0])
    c = math.cos(yaw)
    s = math.sin(yaw)
    tx = grid_from_sensor[0, 3]
    ty = grid_from_sensor[1, 3]
    for i in range(h):
        x = (i + 0.5 - h / 2.0) * resolution - tx
        for j in range(w):
            y = (j + 0.5 - w / 2.0) * resolution - ty
            sx = c * x + s * y
            sy = -s * x + c * y
            ego[i, j] = box_x_min <= sx <= box_x_max and abs(sy) <= box_half_width


@numba.njit(cache=True, nogil=True)
def label_cells(occupied: np.ndarray, free: np.ndarray, ego: np.ndarray, use_ego: bool,
                mass_occupied: float, mass_free: float, mass_ego: float, labels: np.ndarray,
                m_o: np.ndarray, m_f: np.ndarray) -> None:
    """Label each cell (ego > occupied > free > unknown) and give it that label's masses."""
    h, w = labels.shape
    for i in range(h):
        for j in range(w):
            if use_ego and ego[i, j]:
                labels[i, j] = EGO
                m_o[i, j] = mass_ego
                m_f[i, j] = 0.0
            elif occupied[i, j]:
                labels[i, j] = OCCUPIED
                m_o[i, j] = mass_occupied
                m_f[i, j] = 0.0
            elif free[i, j]:
                labels[i, j] = FREE
                m_o[i, j] = 0.0
                m_f[i, j] = mass_free
            else:
                labels[i, j] = UNKNOWN
                m_o[i, j] = 0.0
                m_f[i, j] = 0.0


class MeasurementBuilder:
    """Preallocated measurement-grid maker for one configuration; outputs are reused per call."""

    def __init__(self, config: GridConfig) -> None:
        self.config = config
        size = config.grid.size
        if size > MAX_GRID_CELLS:
            raise ValueError(f"grid.size {size} exceeds the ray kernels' limit of {MAX_GRID_CELLS}")
        self.ground = GroundRemover(config.ground)
        self.labels = np.zeros((size, size), dtype=np.uint8)
        self.m_o = np.zeros((size, size), dtype=np.float32)
        self.m_f = np.zeros((size, size), dtype=np.float32)
        self.occupied = np.zeros((size, size), dtype=np.uint8)
        self.free = np.zeros((size, size), dtype=np.uint8)
        self.ego = np.zeros((size, size), dtype=np.bool_)
        self._fan = np.zeros((size, size, 4), dtype=np.int32)
        self._targets = boundary_targets(size, config.free_space.reference_rays)
        self._capacity = 0
        self._reserve(150_000)

    def _reserve(self, n: int) -> None:
        if n <= self._capacity:
            return
        self._capacity = max(n, 2 * self._capacity)
        self.xyz = np.empty((self._capacity, 3), dtype=np.float32)
        self.is_ground = np.empty(self._capacity, dtype=np.bool_)
        self.pu = np.empty(self._capacity, dtype=np.int64)
        self.pv = np.empty(self._capacity, dtype=np.int64)
        self.cell_of = np.empty(self._capacity, dtype=np.int32)

    def __call__(self, points: np.ndarray,
                 grid_from_sensor: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Labels (H,W) uint8 and masses m_o, m_f (H,W) float32 of one sweep (views of reused buffers)."""
        cfg = self.config
        points = _as_points(points)
        t = np.eye(4) if grid_from_sensor is None else np.asarray(grid_from_sensor, dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError(f"grid_from_sensor must be 4x4, got {t.shape}")
        self._reserve(points.shape[0])
        res = cfg.grid.resolution_m
        size = cfg.grid.size
        g, e = cfg.ground, cfg.ego
        if g.method == "mrf":
            gr = self.ground
            n = select_and_bin(points, g.max_z_m, g.max_xy_m, e.box_x_min_m, e.box_x_max_m,
                               e.box_half_width_m, e.min_range_m, t, res, size, g.mrf_cell_m, gr.rings,
                               self.xyz, self.pu, self.pv, self.cell_of, gr._z_max, gr._z_min)
            mrf_label_cells(gr._z_max, gr._z_min, g.mrf_threshold_m, g.empty_ground_z_m, gr.rings,
                            gr._h_ground, gr._cell_ground)
            flag_and_rasterise(self.cell_of, gr._cell_ground, self.pu, self.pv, n, self.is_ground,
                               self.occupied)
        else:
            n = select_points(points, g.max_z_m, g.max_xy_m, e.box_x_min_m, e.box_x_max_m,
                              e.box_half_width_m, e.min_range_m, t, res, size, self.xyz, self.pu, self.pv)
            self.ground.classify(self.xyz, n, self.is_ground)
            rasterise_obstacles(self.pu, self.pv, self.is_ground, n, self.occupied)
        self.n_selected = n
        su = np.int64(to_fixed(t[0, 3], res, size))
        sv = np.int64(to_fixed(t[1, 3], res, size))
        self.free[:, :] = 0
        if cfg.free_space.method == "ray":
            free_space_ray(su, sv, self.pu, self.pv, n, self.free, self._fan)
        else:
            free_space_reference(su, sv, self._targets, self.occupied, self.free)
        if cfg.ego.footprint:
            ego_footprint(t, res, cfg.ego.box_x_min_m, cfg.ego.box_x_max_m, cfg.ego.box_half_width_m,
                          self.ego)
        label_cells(self.occupied, self.free, self.ego, cfg.ego.footprint, cfg.masses.occupied,
                    cfg.masses.free, cfg.masses.ego, self.labels, self.m_o, self.m_f)
        return self.labels, self.m_o, self.m_f


def _as_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be N×3 or N×4, got shape {points.shape}")
    if points.dtype != np.float32 or not points.flags.c_contiguous:
        points = np.ascontiguousarray(points, dtype=np.float32)
    return points


def measurement_grid(points: np.ndarray, config: GridConfig,
                     grid_from_sensor: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels (H,W) uint8 {0 unknown, 1 occupied, 2 free, 3 ego} and masses m_o, m_f (H,W) float32.

    One-off convenience: it allocates a fresh :class:`MeasurementBuilder`; reuse one for sequences.
    """
    return MeasurementBuilder(config)(points, grid_from_sensor)
