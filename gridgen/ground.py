"""Ground removal in the sensor frame: which returns are ground (free evidence) and which obstacles.

Three methods, chosen by ``ground.method``:
- ``mrf``: the ring labelling of Postica et al. (IROS 2016) used by the paper's grids;
- ``band``: everything below a height band above the sweep's dominant ground level;
- ``ransac``: a near-horizontal plane fitted with a fixed seed, ground within a threshold of it.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from gridgen.config import GroundSection

# band: the ground level is the centre of the most populated z bin of this width.
BAND_BIN_M = 0.05
BAND_Z_MIN_M = -10.0
# ransac: planes steeper than this (|n_z| below the cosine) are walls, never ground.
RANSAC_MIN_NORMAL_Z = 0.9
# ransac: planes are scored on at most this many evenly strided points.
RANSAC_SCORE_POINTS = 4096

_LCG_MUL = np.uint64(6364136223846793005)
_LCG_INC = np.uint64(1442695040888963407)
_SHIFT = np.uint64(33)


def mrf_rings(max_xy_m: float, cell_m: float) -> int:
    """Number of rings of the ``mrf`` grid: enough to hold every point with |x|, |y| ≤ max_xy_m."""
    return int(math.ceil(max_xy_m / cell_m)) + 1


@numba.njit(cache=True, nogil=True)
def ground_mrf(
    xyz: np.ndarray,
    n: int,
    cell_m: float,
    threshold_m: float,
    empty_ground_z: float,
    rings: int,
    is_ground: np.ndarray,
    cell_of: np.ndarray,
    z_max: np.ndarray,
    z_min: np.ndarray,
    h_ground: np.ndarray,
    cell_ground: np.ndarray,
) -> None:
    """Ring labelling: a cell is ground iff its z spread and its rise over the inner ring are < s.

    ``xyz[:n]`` are points in the sensor frame; the scratch grids have (2·rings + 1)² cells.
    """
    side = 2 * rings + 1
    inv_cell = 1.0 / cell_m
    z_max[:] = -np.inf
    z_min[:] = np.inf
    for p in range(n):
        cell_of[p] = mrf_bin_point(xyz[p, 0], xyz[p, 1], xyz[p, 2], inv_cell, rings, side, z_max, z_min)
    mrf_label_cells(z_max, z_min, threshold_m, empty_ground_z, rings, h_ground, cell_ground)
    for p in range(n):
        c = cell_of[p]
        is_ground[p] = c >= 0 and cell_ground[c]


@numba.njit(cache=True, nogil=True, inline="always")
def mrf_bin_point(
    x: float, y: float, z: float, inv_cell: float, rings: int, side: int, z_max: np.ndarray, z_min: np.ndarray
) -> int:
    """The ``mrf`` cell of one point (−1 outside the grid), widening that cell's z range."""
    a = int(math.floor(x * inv_cell + 0.5)) + rings
    b = int(math.floor(y * inv_cell + 0.5)) + rings
    if (a >= 0) & (a < side) & (b >= 0) & (b < side):
        c = a * side + b
        # unconditional stores: a branch on the comparison mispredicts on real sweeps
        z_max[c] = max(z_max[c], z)
        z_min[c] = min(z_min[c], z)
        return c
    return -1


@numba.njit(cache=True, nogil=True)
def mrf_label_cells(
    z_max: np.ndarray,
    z_min: np.ndarray,
    threshold_m: float,
    empty_ground_z: float,
    rings: int,
    h_ground: np.ndarray,
    cell_ground: np.ndarray,
) -> None:
    """The ring sweep of ``ground_mrf`` on binned z ranges: ground flag and ground height per cell."""
    side = 2 * rings + 1
    centre = rings * side + rings
    cell_ground[:] = False
    if z_max[centre] > -np.inf:
        h_ground[centre] = z_max[centre]
    else:
        h_ground[centre] = empty_ground_z
    # Ring r reads only ring r − 1: a cell's inner-ring neighbours are its 3×3 window clamped to
    # the square of ring r − 1. Clamping repeats a row or column, which leaves the maximum as it
    # is, so each window is a plain max of three clamped cells, and the rows and columns of a ring
    # are separate loops without inner loops (about 2.5× faster than a loop over the window).
    # A cell is ground iff it has returns and its z spread and rise over h_hat are below s.
    for r in range(1, rings + 1):
        lo = rings + 1 - r
        hi = rings + r - 1
        for edge in range(2):
            # the ring's top row (a = −r) sees row lo of the inner square only, its bottom row hi
            row = (rings - r) * side if edge == 0 else (rings + r) * side
            inner = lo * side if edge == 0 else hi * side
            for b in range(rings - r, rings + r + 1):
                h_hat = max(
                    h_ground[inner + max(b - 1, lo)],
                    h_ground[inner + min(max(b, lo), hi)],
                    h_ground[inner + min(b + 1, hi)],
                )
                c = row + b
                hz = np.float64(z_max[c])
                if hz > -np.inf and hz - np.float64(z_min[c]) < threshold_m and hz - h_hat < threshold_m:
                    cell_ground[c] = True
                    h_ground[c] = hz
                else:
                    h_ground[c] = h_hat
        for edge in range(2):
            # the ring's left (b = −r) and right (b = r) columns, corners done above
            col = rings - r if edge == 0 else rings + r
            nb = lo if edge == 0 else hi
            for a in range(rings - r + 1, rings + r):
                h_hat = max(
                    h_ground[max(a - 1, lo) * side + nb],
                    h_ground[min(max(a, lo), hi) * side + nb],
                    h_ground[min(a + 1, hi) * side + nb],
                )
                c = a * side + col
                hz = np.float64(z_max[c])
                if hz > -np.inf and hz - np.float64(z_min[c]) < threshold_m and hz - h_hat < threshold_m:
                    cell_ground[c] = True
                    h_ground[c] = hz
                else:
                    h_ground[c] = h_hat


@numba.njit(cache=True, nogil=True)
def ground_band(
    xyz: np.ndarray, n: int, band_m: float, empty_ground_z: float, counts: np.ndarray, is_ground: np.ndarray
) -> float:
    """Ground = returns at most ``band_m`` above the modal z level; returns that level."""
    bins = counts.shape[0]
    counts[:] = 0
    for p in range(n):
        k = int(math.floor((xyz[p, 2] - BAND_Z_MIN_M) / BAND_BIN_M))
        if 0 <= k < bins:
            counts[k] += 1
    best = -1
    best_count = 0
    for k in range(bins):
        if counts[k] > best_count:
            best_count = counts[k]
            best = k
    level = empty_ground_z if best < 0 else BAND_Z_MIN_M + (best + 0.5) * BAND_BIN_M
    limit = level + band_m
    for p in range(n):
        is_ground[p] = xyz[p, 2] <= limit
    return level


def band_bins(max_z_m: float) -> int:
    """Histogram size of the ``band`` method: bins from BAND_Z_MIN_M up to the crop height."""
    return max(1, int(math.ceil((max_z_m - BAND_Z_MIN_M) / BAND_BIN_M)))


@numba.njit(cache=True, nogil=True, inline="always")
def _lcg(state: np.uint64) -> np.uint64:
    return state * _LCG_MUL + _LCG_INC


@numba.njit(cache=True, nogil=True)
def ground_ransac(
    xyz: np.ndarray,
    n: int,
    iterations: int,
    threshold_m: float,
    seed: int,
    empty_ground_z: float,
    is_ground: np.ndarray,
    plane: np.ndarray,
) -> int:
    """Fit a near-horizontal plane (fixed-seed LCG sampling); ground = at most threshold above it.

    ``plane`` receives (a, b, c, d) with a·x + b·y + c·z + d = 0, c > 0, unit normal. Returns the
    inlier count of the winning plane on the scoring subset (0 when the fallback plane is used).
    """
    plane[0] = 0.0
    plane[1] = 0.0
    plane[2] = 1.0
    plane[3] = -empty_ground_z
    best = 0
    if n >= 3:
        stride = max(1, n // RANSAC_SCORE_POINTS)
        state = np.uint64(seed) * _LCG_MUL + _LCG_INC
        for _ in range(iterations):
            state = _lcg(state)
            i0 = np.int64(state >> _SHIFT) % n
            state = _lcg(state)
            i1 = np.int64(state >> _SHIFT) % n
            state = _lcg(state)
            i2 = np.int64(state >> _SHIFT) % n
            ux = np.float64(xyz[i1, 0]) - xyz[i0, 0]
            uy = np.float64(xyz[i1, 1]) - xyz[i0, 1]
            uz = np.float64(xyz[i1, 2]) - xyz[i0, 2]
            vx = np.float64(xyz[i2, 0]) - xyz[i0, 0]
            vy = np.float64(xyz[i2, 1]) - xyz[i0, 1]
            vz = np.float64(xyz[i2, 2]) - xyz[i0, 2]
            a = uy * vz - uz * vy
            b = uz * vx - ux * vz
            c = ux * vy - uy * vx
            norm = math.sqrt(a * a + b * b + c * c)
            if norm < 1e-9:
                continue
            if c < 0:
                norm = -norm
            a /= norm
            b /= norm
            c /= norm
            if c < RANSAC_MIN_NORMAL_Z:
                continue
            d = -(a * xyz[i0, 0] + b * xyz[i0, 1] + c * xyz[i0, 2])
            count = 0
            for p in range(0, n, stride):
                if abs(a * xyz[p, 0] + b * xyz[p, 1] + c * xyz[p, 2] + d) <= threshold_m:
                    count += 1
            if count > best:
                best = count
                plane[0] = a
                plane[1] = b
                plane[2] = c
                plane[3] = d
    for p in range(n):
        height = plane[0] * xyz[p, 0] + plane[1] * xyz[p, 1] + plane[2] * xyz[p, 2] + plane[3]
        is_ground[p] = height <= threshold_m
    return best


class GroundRemover:
    """Preallocated ground classifier for one ``[ground]`` configuration.

    ``z_max``/``z_min`` (the z range of each ``mrf`` cell) and ``cell_ground`` are its public scratch: the
    measurement kernels bin returns into them while selecting, then call :meth:`label_binned_cells`.
    """

    def __init__(self, ground: GroundSection) -> None:
        self.ground = ground
        self.rings = mrf_rings(ground.max_xy_m, ground.mrf_cell_m)
        side = 2 * self.rings + 1
        self.z_max = np.empty(side * side, dtype=np.float32)
        self.z_min = np.empty(side * side, dtype=np.float32)
        self._h_ground = np.empty(side * side, dtype=np.float64)
        self.cell_ground = np.empty(side * side, dtype=np.bool_)
        self._counts = np.zeros(band_bins(ground.max_z_m), dtype=np.int64)
        self.plane = np.zeros(4, dtype=np.float64)
        self._cell_of = np.empty(0, dtype=np.int32)

    def label_binned_cells(self) -> np.ndarray:
        """Label the ``mrf`` cells from the z ranges binned into ``z_max``/``z_min`` (by ``mrf_bin_point``
        or the measurement kernels' fused binning); returns ``cell_ground``, the ground flag per cell."""
        g = self.ground
        mrf_label_cells(
            self.z_max,
            self.z_min,
            g.mrf_threshold_m,
            g.empty_ground_z_m,
            self.rings,
            self._h_ground,
            self.cell_ground,
        )
        return self.cell_ground

    def classify(self, xyz: np.ndarray, n: int, is_ground: np.ndarray) -> None:
        """Write ground flags of ``xyz[:n]`` (sensor frame) into ``is_ground[:n]``."""
        g = self.ground
        if g.method == "mrf":
            if self._cell_of.shape[0] < n:
                self._cell_of = np.empty(max(n, 2 * self._cell_of.shape[0]), dtype=np.int32)
            ground_mrf(
                xyz,
                n,
                g.mrf_cell_m,
                g.mrf_threshold_m,
                g.empty_ground_z_m,
                self.rings,
                is_ground,
                self._cell_of,
                self.z_max,
                self.z_min,
                self._h_ground,
                self.cell_ground,
            )
        elif g.method == "band":
            ground_band(xyz, n, g.band_height_m, g.empty_ground_z_m, self._counts, is_ground)
        elif g.method == "ransac":
            ground_ransac(
                xyz,
                n,
                g.ransac_iterations,
                g.ransac_threshold_m,
                g.ransac_seed,
                g.empty_ground_z_m,
                is_ground,
                self.plane,
            )
        else:  # pragma: no cover - GroundSection.validate rejects it
            raise ValueError(f"unknown ground method {g.method!r}")


def ground_mask(xyz: np.ndarray, ground: GroundSection) -> np.ndarray:
    """Boolean ground flag per point of ``xyz`` (N×3+, sensor frame) under ``ground``'s method."""
    xyz = np.ascontiguousarray(np.asarray(xyz)[:, :3], dtype=np.float32)
    out = np.zeros(xyz.shape[0], dtype=np.bool_)
    GroundRemover(ground).classify(xyz, xyz.shape[0], out)
    return out
