"""One sweep → one measurement grid: per-cell label and the masses that label carries.

Order (as in the paper's pipeline): crop and ego filter in the sensor frame, ground removal in the
sensor frame, then the points move into the grid frame (``grid_from_sensor``) where obstacles are
rasterised and free space is cast. Labels: 0 unknown, 1 occupied, 2 free, 3 ego.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from gridgen.config import GridConfig
from gridgen.ground import GroundRemover
from gridgen.ground_reference import ReferenceGroundSelector
from gridgen.raycast import (
    FRAC_BITS,
    MAX_GRID_CELLS,
    MAX_REACH_CELLS,
    ONE,
    boundary_targets,
    free_space_ray,
    free_space_reference,
    free_space_sampled,
    to_fixed,
)

UNKNOWN, OCCUPIED, FREE, EGO = 0, 1, 2, 3
# Returns per chunk of select_and_bin: its per-return scratch (13 bytes each) stays in L1/L2.
SELECT_CHUNK = 4096
# Footprint cells whose centre lies this close outside the box still count (centres exactly on an
# edge, as the reference's polygon test resolves them; see docs/reference-grid.md).
FOOTPRINT_TOLERANCE_M = 1e-9


class SelectParams(NamedTuple):
    """What the selection kernels read of the configuration, built once (:func:`select_params`) and passed
    as one typed tuple, so two of its floats can never swap places in a call.

    The crop (``max_z``, ``max_xy``) and ego filter (``box_*``, ``min_range``) in the sensor frame, the grid
    (``resolution``, ``cells``) and the ``mrf`` binning (``inv_mrf_cell``, ``rings``; rings 0: none).
    """

    max_z: float
    max_xy: float
    box_x_min: float
    box_x_max: float
    box_half_width: float
    min_range: float
    resolution: float
    cells: int
    inv_mrf_cell: float
    rings: int


def select_params(config: GridConfig, rings: int = 0) -> SelectParams:
    """The selection kernels' parameters of ``config``; ``rings`` > 0 bins kept returns into ``mrf`` cells."""
    g, e = config.ground, config.ego
    return SelectParams(
        float(g.max_z_m),
        float(g.max_xy_m),
        float(e.box_x_min_m),
        float(e.box_x_max_m),
        float(e.box_half_width_m),
        float(e.min_range_m),
        float(config.grid.resolution_m),
        int(config.grid.size),
        1.0 / float(g.mrf_cell_m),
        int(rings),
    )


class CellParams(NamedTuple):
    """What the per-cell kernels (``ego_footprint``, ``label_cells``) read of the configuration, built once
    (:func:`cell_params`): the cell size, the footprint box in the sensor frame (``footprint_x_min`` to
    ``footprint_x_max`` along x, ``footprint_half_width`` either side), whether ego cells are marked, and
    the masses of occupied, free and ego cells."""

    resolution: float
    footprint_x_min: float
    footprint_x_max: float
    footprint_half_width: float
    use_ego: bool
    mass_occupied: float
    mass_free: float
    mass_ego: float


def cell_params(config: GridConfig) -> CellParams:
    """The per-cell kernels' parameters of ``config``: ``ego.footprint_*`` (not the drop box ``ego.box_*``),
    ``ego.footprint`` and ``masses``."""
    e, m = config.ego, config.masses
    return CellParams(
        float(config.grid.resolution_m),
        float(e.footprint_x_min_m),
        float(e.footprint_x_max_m),
        float(e.footprint_half_width_m),
        bool(e.footprint),
        float(m.occupied),
        float(m.free),
        float(m.ego),
    )


@numba.njit(cache=True, nogil=True, inline="always")
def _mark_strided(
    flat: np.ndarray,
    stride: int,
    params: SelectParams,
    t: np.ndarray,
    keep: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    cell: np.ndarray,
) -> None:
    """The loop of ``mark_points`` over the flat sweep, rows ``stride`` floats apart."""
    max_z, max_xy, min_range = params.max_z, params.max_xy, params.min_range
    box_x_min, box_x_max, box_half_width = params.box_x_min, params.box_x_max, params.box_half_width
    resolution, cells, inv_cell, rings = params.resolution, params.cells, params.inv_mrf_cell, params.rings
    t00, t01, t02, t03 = t[0, 0], t[0, 1], t[0, 2], t[0, 3]
    t10, t11, t12, t13 = t[1, 0], t[1, 1], t[1, 2], t[1, 3]
    scale = ONE / resolution
    offset = cells / 2.0 * ONE + 0.5
    reach_m = MAX_REACH_CELLS * resolution
    min_range_sq = min_range * min_range
    side = 2 * rings + 1
    for p in range(flat.shape[0] // stride):
        x = flat[stride * p]
        y = flat[stride * p + 1]
        z = flat[stride * p + 2]
        gx = t00 * x + t01 * y + t02 * z + t03
        gy = t10 * x + t11 * y + t12 * z + t13
        ay = abs(y)
        # non-short-circuit tests and selects only, so that the loop vectorises
        k = (
            (z <= max_z)
            & (abs(x) <= max_xy)
            & (ay <= max_xy)
            & ((x < box_x_min) | (x > box_x_max) | (ay > box_half_width))
            & (np.float64(x) * x + np.float64(y) * y >= min_range_sq)
            & (abs(gx) <= reach_m)
            & (abs(gy) <= reach_m)
        )
        keep[p] = k
        # dropped returns may be non-finite: convert 0 for them instead
        u[p] = np.int32(math.floor(gx * scale + offset if k else 0.0))
        v[p] = np.int32(math.floor(gy * scale + offset if k else 0.0))
        a = np.int64(math.floor(x * inv_cell + 0.5 if k else 0.0)) + rings
        b = np.int64(math.floor(y * inv_cell + 0.5 if k else 0.0)) + rings
        inside = (a >= 0) & (a < side) & (b >= 0) & (b < side)
        cell[p] = np.int32(a * side + b) if inside else np.int32(-1)


@numba.njit(cache=True, nogil=True)
def mark_points(
    points: np.ndarray,
    params: SelectParams,
    grid_from_sensor: np.ndarray,
    keep: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    cell: np.ndarray,
) -> None:
    """Per return of a C-contiguous N×k sweep: kept?, fixed-point grid coordinates, ``mrf`` cell.

    A return is kept when it survives the crop and the ego filter and lands at most
    MAX_REACH_CELLS from the grid centre (a corrupt z under a tilted sensor, or a non-finite
    one, does not), which keeps the ray arithmetic within int64 and every coordinate of a kept
    return within int32. ``cell`` is the ``ground_mrf`` cell (−1 outside its grid). Branch-free,
    with the row stride a constant for N×3 and N×4 sweeps, so LLVM vectorises it.
    """
    flat = points.reshape(-1)
    t = grid_from_sensor
    if points.shape[1] == 4:
        _mark_strided(flat, 4, params, t, keep, u, v, cell)
    elif points.shape[1] == 3:
        _mark_strided(flat, 3, params, t, keep, u, v, cell)
    else:
        _mark_strided(flat, points.shape[1], params, t, keep, u, v, cell)


@numba.njit(cache=True, nogil=True)
def compact_points(
    points: np.ndarray,
    keep: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    cell: np.ndarray,
    write_xyz: bool,
    bin_mrf: bool,
    out: np.ndarray,
    pu: np.ndarray,
    pv: np.ndarray,
    cell_of: np.ndarray,
    z_max: np.ndarray,
    z_min: np.ndarray,
) -> int:
    """Gather the kept returns of ``mark_points``; returns their count n.

    ``pu[:n]``, ``pv[:n]`` get their grid coordinates, ``out[:n]`` their sensor-frame xyz when
    ``write_xyz``; with ``bin_mrf`` also ``cell_of[:n]``, and it widens the per-cell z ranges
    (reset by the caller) exactly as the binning of ``ground_mrf`` does.
    """
    n = 0
    for p in range(points.shape[0]):
        if keep[p]:
            z = points[p, 2]
            if write_xyz:
                out[n, 0] = points[p, 0]
                out[n, 1] = points[p, 1]
                out[n, 2] = z
            pu[n] = u[p]
            pv[n] = v[p]
            if bin_mrf:
                c = cell[p]
                cell_of[n] = c
                if c >= 0:
                    # unconditional stores: a branch on the comparison mispredicts on real sweeps
                    z_max[c] = max(z_max[c], z)
                    z_min[c] = min(z_min[c], z)
            n += 1
    return n


@numba.njit(cache=True, nogil=True)
def select_and_bin(
    points: np.ndarray,
    params: SelectParams,
    grid_from_sensor: np.ndarray,
    write_xyz: bool,
    bin_mrf: bool,
    keep: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    cell: np.ndarray,
    out: np.ndarray,
    pu: np.ndarray,
    pv: np.ndarray,
    cell_of: np.ndarray,
    z_max: np.ndarray,
    z_min: np.ndarray,
) -> int:
    """``mark_points`` then ``compact_points`` chunk by chunk, so the per-return scratch stays in cache.

    ``keep``, ``u``, ``v``, ``cell`` need SELECT_CHUNK entries; returns the count n of kept returns.
    """
    if bin_mrf:
        z_max[:] = -np.inf
        z_min[:] = np.inf
    n = 0
    total = points.shape[0]
    for start in range(0, total, SELECT_CHUNK):
        stop = min(start + SELECT_CHUNK, total)
        chunk = points[start:stop]
        mark_points(chunk, params, grid_from_sensor, keep, u, v, cell)
        n += compact_points(
            chunk, keep, u, v, cell, write_xyz, bin_mrf, out[n:], pu[n:], pv[n:], cell_of[n:], z_max, z_min
        )
    return n


@numba.njit(cache=True, nogil=True)
def select_points(
    points: np.ndarray,
    params: SelectParams,
    grid_from_sensor: np.ndarray,
    out: np.ndarray,
    pu: np.ndarray,
    pv: np.ndarray,
) -> int:
    """Keep the returns that survive the crop and the ego filter; returns their count n.

    ``points`` is a C-contiguous N×k float32 sweep; ``out[:n]`` receives the kept returns in the
    sensor frame, ``pu[:n]``, ``pv[:n]`` their fixed-point grid coordinates (see ``raycast``) after
    ``grid_from_sensor``: ``mark_points`` then ``compact_points``, on scratch it allocates
    (``MeasurementBuilder`` keeps its own and goes through ``select_and_bin``). ``params.rings`` is
    ignored: no ``mrf`` binning here.
    """
    count = points.shape[0]
    keep = np.empty(count, dtype=np.bool_)
    u = np.empty(count, dtype=np.int32)
    v = np.empty(count, dtype=np.int32)
    cell = np.empty(count, dtype=np.int32)
    mark_points(points, params, grid_from_sensor, keep, u, v, cell)
    no_cells = np.empty(0, dtype=np.float32)
    return compact_points(points, keep, u, v, cell, True, False, out, pu, pv, cell, no_cells, no_cells)


@numba.njit(cache=True, nogil=True)
def flag_and_rasterise(
    cell_of: np.ndarray,
    cell_ground: np.ndarray,
    pu: np.ndarray,
    pv: np.ndarray,
    n: int,
    is_ground: np.ndarray,
    occupied: np.ndarray,
) -> None:
    """Per-point ``mrf`` ground flags from the cell labels, and ``rasterise_obstacles``, in one pass."""
    occupied[:, :] = 0
    for p in range(n):
        c = cell_of[p]
        g = c >= 0 and cell_ground[c]
        is_ground[p] = g
        if not g:
            _occupy(pu[p], pv[p], occupied)


@numba.njit(cache=True, nogil=True)
def rasterise_obstacles(
    pu: np.ndarray, pv: np.ndarray, is_ground: np.ndarray, n: int, occupied: np.ndarray
) -> None:
    """Mark the cell of every non-ground return that falls inside the grid as occupied."""
    occupied[:, :] = 0
    for p in range(n):
        if not is_ground[p]:
            _occupy(pu[p], pv[p], occupied)


@numba.njit(cache=True, nogil=True, inline="always")
def _occupy(u: int, v: int, occupied: np.ndarray) -> None:
    """Mark the cell of fixed-point grid coordinates (u, v) occupied when it lies inside the grid."""
    i = u >> FRAC_BITS
    j = v >> FRAC_BITS
    if 0 <= i < occupied.shape[0] and 0 <= j < occupied.shape[1]:
        occupied[i, j] = 1


@numba.njit(cache=True, nogil=True)
def ego_footprint(grid_from_sensor: np.ndarray, params: CellParams, ego: np.ndarray) -> None:
    """Cells whose centre lies in the closed footprint box (sensor x/y, heading of the sensor in the grid
    frame). A centre within FOOTPRINT_TOLERANCE_M of an edge counts as inside.
    """
    resolution, x_min, x_max = params.resolution, params.footprint_x_min, params.footprint_x_max
    half_width = params.footprint_half_width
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
            tol = FOOTPRINT_TOLERANCE_M
            ego[i, j] = x_min - tol <= sx <= x_max + tol and abs(sy) <= half_width + tol


@numba.njit(cache=True, nogil=True)
def label_cells(
    occupied: np.ndarray,
    free: np.ndarray,
    ego: np.ndarray,
    params: CellParams,
    labels: np.ndarray,
    m_o: np.ndarray,
    m_f: np.ndarray,
) -> None:
    """Label each cell (ego > occupied > free > unknown) and give it that label's masses."""
    use_ego, mass_ego = params.use_ego, params.mass_ego
    mass_occupied, mass_free = params.mass_occupied, params.mass_free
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
        self._params = select_params(config)
        self._params_mrf = select_params(config, self.ground.rings)
        self._cells = cell_params(config)
        self.reference_ground = (
            ReferenceGroundSelector(config) if config.ground.method == "mrf_reference" else None
        )
        self.labels = np.zeros((size, size), dtype=np.uint8)
        self.m_o = np.zeros((size, size), dtype=np.float32)
        self.m_f = np.zeros((size, size), dtype=np.float32)
        self.occupied = np.zeros((size, size), dtype=np.uint8)
        self.free = np.zeros((size, size), dtype=np.uint8)
        self.ego = np.zeros((size, size), dtype=np.bool_)
        self._fan = np.zeros((size, size, 4), dtype=np.int32)
        self._targets = boundary_targets(size, config.free_space.reference_rays)
        # per input return of one chunk, before selection
        self._keep = np.empty(SELECT_CHUNK, dtype=np.bool_)
        self._u = np.empty(SELECT_CHUNK, dtype=np.int32)
        self._v = np.empty(SELECT_CHUNK, dtype=np.int32)
        self._cell = np.empty(SELECT_CHUNK, dtype=np.int32)
        self._capacity = 0
        self._reserve(150_000)

    def _reserve(self, n: int) -> None:
        if n <= self._capacity:
            return
        self._capacity = max(n, 2 * self._capacity)
        # xyz[:n] (sensor frame) is filled only for the ground methods that read it (band, ransac)
        self.xyz = np.empty((self._capacity, 3), dtype=np.float32)
        self.is_ground = np.empty(self._capacity, dtype=np.bool_)
        # int32 suffices for the fixed-point coordinates of kept returns (see mark_points)
        self.pu = np.empty(self._capacity, dtype=np.int32)
        self.pv = np.empty(self._capacity, dtype=np.int32)
        self.cell_of = np.empty(self._capacity, dtype=np.int32)

    def __call__(
        self, points: np.ndarray, grid_from_sensor: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Labels (H,W) uint8 and masses m_o, m_f (H,W) float32 of one sweep (views of reused buffers)."""
        cfg = self.config
        points = _as_points(points)
        t = np.eye(4) if grid_from_sensor is None else np.asarray(grid_from_sensor, dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError(f"grid_from_sensor must be 4x4, got {t.shape}")
        self._reserve(points.shape[0])
        res = cfg.grid.resolution_m
        size = cfg.grid.size
        if self.reference_ground is not None:
            n = self.reference_ground(points, t, self.pu, self.pv, self.is_ground, self.occupied)
        else:
            n = self._select(points, t, cfg.ground.method == "mrf")
        self.n_selected = n
        su = np.int64(to_fixed(t[0, 3], res, size))
        sv = np.int64(to_fixed(t[1, 3], res, size))
        self.free[:, :] = 0
        method = cfg.free_space.method
        if method == "ray":
            free_space_ray(su, sv, self.pu, self.pv, n, self.free, self._fan)
        elif method == "reference":
            free_space_reference(su, sv, self._targets, self.occupied, self.free)
        else:
            samples = cfg.free_space.samples_per_cell
            free_space_sampled(t[0, 3], t[1, 3], res, samples, self.occupied, self.free)
        if self._cells.use_ego:
            ego_footprint(t, self._cells, self.ego)
        label_cells(self.occupied, self.free, self.ego, self._cells, self.labels, self.m_o, self.m_f)
        return self.labels, self.m_o, self.m_f

    def _select(self, points: np.ndarray, t: np.ndarray, mrf: bool) -> int:
        """Crop, ego filter, ground flags and obstacle cells of the kernels' own ground methods."""
        gr = self.ground
        params = self._params_mrf if mrf else self._params
        n = select_and_bin(
            points,
            params,
            t,
            not mrf,
            mrf,
            self._keep,
            self._u,
            self._v,
            self._cell,
            self.xyz,
            self.pu,
            self.pv,
            self.cell_of,
            gr.z_max,
            gr.z_min,
        )
        if mrf:
            cell_ground = gr.label_binned_cells()
            flag_and_rasterise(self.cell_of, cell_ground, self.pu, self.pv, n, self.is_ground, self.occupied)
        else:
            gr.classify(self.xyz, n, self.is_ground)
            rasterise_obstacles(self.pu, self.pv, self.is_ground, n, self.occupied)
        return n


def _as_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be N×3 or N×4, got shape {points.shape}")
    if points.dtype != np.float32 or not points.flags.c_contiguous:
        points = np.ascontiguousarray(points, dtype=np.float32)
    return points


def measurement_grid(
    points: np.ndarray, config: GridConfig, grid_from_sensor: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels (H,W) uint8 {0 unknown, 1 occupied, 2 free, 3 ego} and masses m_o, m_f (H,W) float32.

    One-off convenience: it allocates a fresh :class:`MeasurementBuilder`; reuse one for sequences.
    """
    return MeasurementBuilder(config)(points, grid_from_sensor)
