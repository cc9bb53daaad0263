"""Free space from rays: which cells a beam from the sensor crossed before it ended.

Coordinates are fixed point: u = ⌊(x / resolution + H/2) · 2^FRAC_BITS⌉, so cell i spans
[i·2^FRAC_BITS, (i+1)·2^FRAC_BITS). Endpoints are rounded to 1/65536 of a cell once; after that the
Amanatides–Woo traversal is exact integer arithmetic (no accumulated error, ties broken x first),
which is what lets the fast kernel below skip work and still reproduce the plain traversal
(``tests/numpy_reference.py``) cell for cell.

Methods (``free_space.method``):
- ``ray``: a traversal from the sensor to every return, clipped to the grid. Every crossed cell is
  free evidence (ground returns up to and including their cell, obstacle returns up to theirs,
  whose cell is occupied: occupied wins when labelling).
- ``reference``: the paper's rays from the sensor to the boundary cells, free up to the first
  occupied cell; cells behind obstacles or never crossed stay unknown.
"""

from __future__ import annotations

import math

import numba
import numpy as np

FRAC_BITS = 16
ONE = 1 << FRAC_BITS
# Returns farther than this from the grid centre are dropped before casting, so fixed-point ray
# components stay below 2^31 (int32 fans) and their cross products below 2^63.
MAX_REACH_CELLS = 1 << 14
# The largest grid side the kernels accept (keeps every fixed-point coordinate below 2^31).
MAX_GRID_CELLS = 1 << 12
# Larger than any ray component: marks an empty fan (see free_space_ray).
FAN_EMPTY = (1 << 31) - 1


def to_fixed(coord_m: float, resolution_m: float, cells: int) -> int:
    """Fixed-point grid coordinate of a metric coordinate in the grid frame."""
    return int(math.floor(coord_m * (ONE / resolution_m) + (cells / 2.0 * ONE + 0.5)))


@numba.njit(cache=True, nogil=True, inline="always")
def _first_boundary(s: np.int64, d: np.int64) -> np.int64:
    """Fixed-point distance from s to the first cell boundary crossed moving with sign(d)."""
    c = s >> FRAC_BITS
    if d > 0:
        return ((c + 1) << FRAC_BITS) - s
    return s - (c << FRAC_BITS)


@numba.njit(cache=True, nogil=True, inline="always")
def _count_before_strict(a0: np.int64, n: np.int64, a: np.int64, bound: np.int64) -> np.int64:
    """How many k in [0, n) have (a0 + k·ONE)·a < bound."""
    r = bound - a0 * a
    if r <= 0:
        return 0
    step = np.int64(ONE) * a
    return min(n, (r + step - 1) // step)


@numba.njit(cache=True, nogil=True, inline="always")
def _count_before_or_at(a0: np.int64, n: np.int64, a: np.int64, bound: np.int64) -> np.int64:
    """How many k in [0, n) have (a0 + k·ONE)·a ≤ bound."""
    r = bound - a0 * a
    if r < 0:
        return 0
    return min(n, r // (np.int64(ONE) * a) + 1)


@numba.njit(cache=True, nogil=True, inline="always")
def _in_fan(fan: np.ndarray, i: int, j: int, adx: np.int64, ady: np.int64) -> bool:
    """Whether slope ady/adx lies between the shallowest and steepest rays walked through (i, j)."""
    return ady * fan[i, j, 0] >= fan[i, j, 1] * adx and ady * fan[i, j, 2] <= fan[i, j, 3] * adx


@numba.njit(cache=True, nogil=True)
def free_space_ray(
    su: np.int64, sv: np.int64, pu: np.ndarray, pv: np.ndarray, n: int, free: np.ndarray, fan: np.ndarray
) -> int:
    """Mark every cell crossed by the rays sensor → (pu, pv)[:n] in ``free`` (uint8, H×W).

    Each ray is clipped to the grid up front, then walked backwards from its last cell inside the
    grid, and stops at the first off-axis cell whose ``fan`` already brackets its slope: ``fan``
    (H×W×4 int32 scratch) keeps, per cell, the (|dx|, |dy|) of the shallowest and the steepest
    ray walked through it. Two rays through a cell cover every row between them in every column
    before it, so any ray in between has its remaining cells free already; the result is the
    plain forward traversal's, cell for cell. Rays ending in the sensor's row or column only extend
    that axis's run of free cells. Returns the number of cells walked (or added to a run).
    """
    h, w = free.shape
    ci = su >> FRAC_BITS
    cj = sv >> FRAC_BITS
    if ci < 0 or ci >= h or cj < 0 or cj >= w:
        return 0
    fan[:, :, 0] = 1
    fan[:, :, 1] = FAN_EMPTY  # shallowest so far: an impossible "steeper than anything"
    fan[:, :, 2] = 1
    fan[:, :, 3] = -1  # steepest so far: an impossible negative slope
    walked = 0
    # An axis ray, ending inside the grid in the sensor's row (or column), stays in that row: its
    # cells are the row's run from the sensor cell to its end cell, and axis cells have no fans.
    # So only how far such runs reach matters; a ray reaching no farther has nothing left to do.
    reach_j_up = cj - 1
    reach_j_down = cj + 1
    reach_i_up = ci - 1
    reach_i_down = ci + 1
    for p in range(n):
        dx = pu[p] - su
        dy = pv[p] - sv
        adx = abs(dx)
        ady = abs(dy)
        ei = pu[p] >> FRAC_BITS
        ej = pv[p] >> FRAC_BITS
        if 0 <= ei < h and 0 <= ej < w:
            if ei == ci:
                if ej > reach_j_up:
                    free[ci, reach_j_up + 1 : ej + 1] = 1
                    walked += ej - reach_j_up
                    reach_j_up = ej
                elif ej < min(reach_j_down, cj):
                    free[ci, ej:reach_j_down] = 1
                    walked += reach_j_down - ej
                    reach_j_down = ej
                continue
            if ej == cj:
                if ei > reach_i_up:
                    free[reach_i_up + 1 : ei + 1, cj] = 1
                    walked += ei - reach_i_up
                    reach_i_up = ei
                elif ei < min(reach_i_down, ci):
                    free[ei:reach_i_down, cj] = 1
                    walked += reach_i_down - ei
                    reach_i_down = ei
                continue
            # fast exit: the end cell's fan already brackets this ray, so all of it is free already
            if _in_fan(fan, ei, ej, adx, ady):
                continue
        stx = 1 if dx > 0 else -1
        sty = 1 if dy > 0 else -1
        nx = abs((pu[p] >> FRAC_BITS) - ci)
        ny = abs((pv[p] >> FRAC_BITS) - cj)
        ax0 = _first_boundary(su, dx) if dx != 0 else np.int64(0)
        ay0 = _first_boundary(sv, dy) if dy != 0 else np.int64(0)
        # crossings before the ray leaves the grid: x ones (kx) and y ones (ky), ties x first
        ex = (h - 1 - ci) if dx > 0 else ci
        ey = (w - 1 - cj) if dy > 0 else cj
        kx = nx
        ky = ny
        x_exits = nx > ex
        y_exits = ny > ey
        if x_exits or y_exits:
            x_cut = x_exits
            if x_exits and y_exits:
                x_cut = (ax0 + ex * ONE) * ady <= (ay0 + ey * ONE) * adx
            if x_cut:
                kx = ex
                ky = _count_before_strict(ay0, ny, adx, (ax0 + ex * ONE) * ady) if ady > 0 else 0
            else:
                ky = ey
                kx = _count_before_or_at(ax0, nx, ady, (ay0 + ey * ONE) * adx) if adx > 0 else 0
        i = ci + stx * kx
        j = cj + sty * ky
        k = kx - 1
        m = ky - 1
        # d ≤ 0 iff x crossing k came no later than y crossing m
        d = (ax0 + k * ONE) * ady - (ay0 + m * ONE) * adx
        step_x = np.int64(ONE) * ady
        step_y = np.int64(ONE) * adx
        while True:
            walked += 1
            free[i, j] = 1
            if i != ci and j != cj:
                above_lo = ady * fan[i, j, 0] >= fan[i, j, 1] * adx
                below_hi = ady * fan[i, j, 2] <= fan[i, j, 3] * adx
                if above_lo and below_hi:
                    break
                if not above_lo:
                    fan[i, j, 0] = adx
                    fan[i, j, 1] = ady
                if not below_hi:
                    fan[i, j, 2] = adx
                    fan[i, j, 3] = ady
            if k < 0 and m < 0:
                break
            if k < 0 or (m >= 0 and d <= 0):
                j -= sty
                m -= 1
                d += step_y
            else:
                i -= stx
                k -= 1
                d -= step_x
    return walked


@numba.njit(cache=True, nogil=True)
def traverse_until_occupied(
    su: np.int64, sv: np.int64, pu: np.int64, pv: np.int64, occupied: np.ndarray, free: np.ndarray
) -> None:
    """Forward Amanatides–Woo walk sensor → (pu, pv), marking free until an occupied cell or the edge."""
    h, w = free.shape
    i = su >> FRAC_BITS
    j = sv >> FRAC_BITS
    dx = pu - su
    dy = pv - sv
    adx = abs(dx)
    ady = abs(dy)
    stx = 1 if dx > 0 else -1
    sty = 1 if dy > 0 else -1
    nx = abs((pu >> FRAC_BITS) - i)
    ny = abs((pv >> FRAC_BITS) - j)
    ax = _first_boundary(su, dx) if dx != 0 else np.int64(0)
    ay = _first_boundary(sv, dy) if dy != 0 else np.int64(0)
    k = 0
    m = 0
    while 0 <= i < h and 0 <= j < w:
        if occupied[i, j]:
            return
        free[i, j] = 1
        if k >= nx and m >= ny:
            return
        if m >= ny or (k < nx and ax * ady <= ay * adx):
            i += stx
            ax += ONE
            k += 1
        else:
            j += sty
            ay += ONE
            m += 1


def boundary_targets(size: int, rays: int) -> np.ndarray:
    """Fixed-point centres of ``rays`` boundary cells spread evenly round the grid's edge (rays×2)."""
    ring = []
    last = size - 1
    ring += [(0, j) for j in range(size)]
    ring += [(i, last) for i in range(1, size)]
    ring += [(last, j) for j in range(last - 1, -1, -1)]
    ring += [(i, 0) for i in range(last - 1, 0, -1)]
    picks = [ring[(k * len(ring)) // rays] for k in range(rays)]
    cells = np.asarray(picks, dtype=np.int64)
    return cells * ONE + ONE // 2


@numba.njit(cache=True, nogil=True)
def free_space_reference(
    su: np.int64, sv: np.int64, targets: np.ndarray, occupied: np.ndarray, free: np.ndarray
) -> None:
    """The paper's boundary rays: free up to the first occupied cell along each."""
    for r in range(targets.shape[0]):
        traverse_until_occupied(su, sv, targets[r, 0], targets[r, 1], occupied, free)


@numba.njit(cache=True, nogil=True)
def free_space_sampled(
    sx: float, sy: float, resolution: float, samples_per_cell: int, occupied: np.ndarray, free: np.ndarray
) -> None:
    """The reference code's own boundary rays (``free_space.method = "reference_samples"``).

    (sx, sy) is the sensor in grid-frame metres (cell i spans [(i − H/2)·res, (i + 1 − H/2)·res)).
    One ray per boundary cell (4·(H − 1) of them), aimed at the cell's centre and sampled from the
    sensor every res / samples_per_cell along x, the last sample falling short of the centre; each
    sample's cell is free until the first sample in an occupied cell. A boundary cell whose centre
    lies within one cell of the sensor's x gets a ray straight along its own row of cells instead,
    outwards from the middle row (H/2 − 1 down to 0, or H/2 up to H − 1). Samples can skip the
    corner of a cell a steep ray clips, which the exact traversal of ``free_space_reference`` never does.
    """
    h, w = free.shape
    half_h = h / 2.0
    half_w = w / 2.0
    mid = w // 2
    for ki in range(h):
        for kj in range(w):
            if ki != 0 and kj != 0 and ki != h - 1 and kj != w - 1:
                continue
            x = (ki + 0.5 - half_h) * resolution
            y = (kj + 0.5 - half_w) * resolution
            if abs(x - sx) < resolution:
                if y < sy:
                    for j in range(mid - 1, -1, -1):
                        if occupied[ki, j]:
                            break
                        free[ki, j] = 1
                else:
                    for j in range(mid, w):
                        if occupied[ki, j]:
                            break
                        free[ki, j] = 1
                continue
            step = resolution / samples_per_cell
            if x < sx:
                step = -step
            count = int(math.ceil((x - sx) / step))
            slope = (y - sy) / (x - sx)
            for s in range(count):
                px = sx + s * step
                py = sy + slope * (px - sx)
                i = int(math.floor(px / resolution + half_h))
                j = int(math.floor(py / resolution + half_w))
                if not (0 <= i < h and 0 <= j < w) or occupied[i, j]:
                    break
                free[i, j] = 1
