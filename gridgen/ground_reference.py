"""The reference code's ground segmentation and obstacle selection (``ground.method = "mrf_reference"``).

The public reference code (mitkina/EnvironmentPrediction, its ``GroundSeg``) runs the ring labelling
of Postica et al. with three details that the paper's text does not describe and that change which
cells end up occupied (docs/reference-grid.md has the whole comparison):

- every cropped return takes part in the labelling, including those inside the ego box and within
  the minimum range, which are removed only afterwards;
- a return's cell is its coordinate / cell size rounded half away from zero, and the returns of the
  centre cell are dropped (they are neither ground nor obstacle);
- a cell's reference height ĥ is not the maximum ground height of its inner 8-neighbours but, because
  the neighbours' (row, column) pairs are used as row indices, the maximum over *whole rows* of the
  ground-height grid: every row named by a neighbour's row or column index, including the cells of
  those rows that were already visited on the current ring. A row with no height yet counts as
  absent (the reference's NaN), and a cell whose ĥ is absent is never ground.

``select_mrf_reference`` does all of it in two passes over the sweep and also rasterises the
obstacles: the occupied cell of a return is ⌊g / resolution + H/2⌋ of its grid-frame position g in
float64, as the reference's nearest-cell lookup, not the fixed-point coordinate the rays use.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from gridgen.config import GridConfig
from gridgen.raycast import MAX_REACH_CELLS, ONE


def reference_rings(max_xy_m: float, cell_m: float) -> int:
    """Rings of the reference's labelling grid: ⌈max_xy / cell⌉ (its grid is 2·rings + 1 cells wide)."""
    return int(math.ceil(max_xy_m / cell_m))


@numba.njit(cache=True, nogil=True, inline="always")
def round_half_away(q: float) -> int:
    """Nearest integer to q, halves away from zero (Python 2's ``round``)."""
    a = abs(q)
    f = math.floor(a)
    r = f + 1.0 if a - f >= 0.5 else f
    return int(r) if q >= 0 else -int(r)


@numba.njit(cache=True, nogil=True)
def label_rows_quirk(
    z_max: np.ndarray,
    z_min: np.ndarray,
    threshold_m: float,
    empty_ground_z: float,
    rings: int,
    h_ground: np.ndarray,
    row_max: np.ndarray,
    cell_ground: np.ndarray,
) -> None:
    """The reference's ring sweep on binned z ranges (``side``² flat arrays, row-major by x cell).

    Rings are visited outwards, each in the order of x offset then y offset (−r … r). ĥ of a cell is
    the maximum of ``row_max`` over the rows named by its inner-ring neighbours' x and y indices;
    ``row_max[r]`` is the running maximum of the heights assigned so far in row r (−inf: none).
    """
    side = 2 * rings + 1
    c0 = rings
    cell_ground[:] = False
    h_ground[:] = -np.inf
    row_max[:] = -np.inf
    centre = c0 * side + c0
    h0 = np.float64(z_max[centre]) if z_max[centre] > -np.inf else empty_ground_z
    h_ground[centre] = h0
    row_max[c0] = h0
    for r in range(1, rings + 1):
        for dx in range(-r, r + 1):
            edge = dx == -r or dx == r
            for dy in range(-r, r + 1):
                if not edge and dy != -r and dy != r:
                    continue
                h_hat = -np.inf
                for ex in range(dx - 1, dx + 2):
                    for ey in range(dy - 1, dy + 2):
                        if max(abs(ex), abs(ey)) != r - 1:
                            continue
                        h_hat = max(h_hat, row_max[c0 + ex], row_max[c0 + ey])
                x = c0 + dx
                c = x * side + c0 + dy
                hz = np.float64(z_max[c])
                ground = (
                    hz > -np.inf
                    and h_hat > -np.inf
                    and hz - np.float64(z_min[c]) < threshold_m
                    and hz - h_hat < threshold_m
                )
                h = hz if ground else h_hat
                cell_ground[c] = ground
                h_ground[c] = h
                row_max[x] = max(row_max[x], h)


@numba.njit(cache=True, nogil=True)
def select_mrf_reference(
    points: np.ndarray,
    max_z: float,
    max_xy: float,
    box_x_min: float,
    box_x_max: float,
    box_half_width: float,
    min_range: float,
    grid_from_sensor: np.ndarray,
    resolution: float,
    cells: int,
    cell_m: float,
    threshold_m: float,
    empty_ground_z: float,
    rings: int,
    z_max: np.ndarray,
    z_min: np.ndarray,
    h_ground: np.ndarray,
    row_max: np.ndarray,
    cell_ground: np.ndarray,
    pu: np.ndarray,
    pv: np.ndarray,
    is_ground: np.ndarray,
    occupied: np.ndarray,
) -> int:
    """Label ground the reference's way, then keep the returns outside the ego box; returns their count n.

    ``points`` is N×k (k ≥ 3). Pass 1 bins every return with z ≤ max_z and |x|, |y| ≤ max_xy into
    the labelling grid; pass 2 keeps those not in the centre cell, outside the closed ego box and at
    least ``min_range`` from the sensor (and within MAX_REACH_CELLS of the grid centre), writing
    their fixed-point grid coordinates to ``pu``/``pv``, their ground flag to ``is_ground`` and each
    obstacle's cell to ``occupied`` (uint8 H×W, cleared here).
    """
    side = 2 * rings + 1
    z_max[:] = -np.inf
    z_min[:] = np.inf
    for p in range(points.shape[0]):
        x = np.float64(points[p, 0])
        y = np.float64(points[p, 1])
        z = points[p, 2]
        if not (z <= max_z and abs(x) <= max_xy and abs(y) <= max_xy):
            continue
        c = (round_half_away(x / cell_m) + rings) * side + round_half_away(y / cell_m) + rings
        z_max[c] = max(z_max[c], z)
        z_min[c] = min(z_min[c], z)
    label_rows_quirk(z_max, z_min, threshold_m, empty_ground_z, rings, h_ground, row_max, cell_ground)
    t = grid_from_sensor
    scale = ONE / resolution
    offset = cells / 2.0 * ONE + 0.5
    half = cells / 2.0
    reach_m = MAX_REACH_CELLS * resolution
    centre = rings * side + rings
    occupied[:, :] = 0
    n = 0
    for p in range(points.shape[0]):
        x = np.float64(points[p, 0])
        y = np.float64(points[p, 1])
        z = np.float64(points[p, 2])
        if not (z <= max_z and abs(x) <= max_xy and abs(y) <= max_xy):
            continue
        c = (round_half_away(x / cell_m) + rings) * side + round_half_away(y / cell_m) + rings
        if c == centre:
            continue
        if box_x_min <= x <= box_x_max and abs(y) <= box_half_width:
            continue
        if x * x + y * y < min_range * min_range:
            continue
        gx = t[0, 0] * x + t[0, 1] * y + t[0, 2] * z + t[0, 3]
        gy = t[1, 0] * x + t[1, 1] * y + t[1, 2] * z + t[1, 3]
        if abs(gx) > reach_m or abs(gy) > reach_m:
            continue
        pu[n] = np.int32(math.floor(gx * scale + offset))
        pv[n] = np.int32(math.floor(gy * scale + offset))
        g = cell_ground[c]
        is_ground[n] = g
        if not g:
            i = int(math.floor(gx / resolution + half))
            j = int(math.floor(gy / resolution + half))
            if 0 <= i < cells and 0 <= j < cells:
                occupied[i, j] = 1
        n += 1
    return n


class ReferenceGroundSelector:
    """Preallocated scratch for ``select_mrf_reference`` under one configuration."""

    def __init__(self, config: GridConfig) -> None:
        g = config.ground
        self.config = config
        self.rings = reference_rings(g.max_xy_m, g.mrf_cell_m)
        side = 2 * self.rings + 1
        self.z_max = np.empty(side * side, dtype=np.float32)
        self.z_min = np.empty(side * side, dtype=np.float32)
        self.h_ground = np.empty(side * side, dtype=np.float64)
        self.row_max = np.empty(side, dtype=np.float64)
        self.cell_ground = np.empty(side * side, dtype=np.bool_)

    def __call__(
        self,
        points: np.ndarray,
        grid_from_sensor: np.ndarray,
        pu: np.ndarray,
        pv: np.ndarray,
        is_ground: np.ndarray,
        occupied: np.ndarray,
    ) -> int:
        """Run ``select_mrf_reference`` on one sweep; returns the count of kept returns."""
        cfg = self.config
        g, e = cfg.ground, cfg.ego
        return select_mrf_reference(
            points,
            g.max_z_m,
            g.max_xy_m,
            e.box_x_min_m,
            e.box_x_max_m,
            e.box_half_width_m,
            e.min_range_m,
            grid_from_sensor,
            cfg.grid.resolution_m,
            cfg.grid.size,
            g.mrf_cell_m,
            g.mrf_threshold_m,
            g.empty_ground_z_m,
            self.rings,
            self.z_max,
            self.z_min,
            self.h_ground,
            self.row_max,
            self.cell_ground,
            pu,
            pv,
            is_ground,
            occupied,
        )
