"""Plain NumPy/Python twins of every numba kernel in gridgen's grid model (clarity first, speed last).

Each function here restates one kernel from its definition: loops where the algorithm is a loop,
Python integers for the fixed-point ray traversal, float64 everywhere the kernels use float64.
Tests compare kernels against these on random inputs; benchmarks/bench_grid.py times them.
"""

from __future__ import annotations

import math

import numpy as np

FRAC_BITS = 16
ONE = 1 << FRAC_BITS
MASK64 = (1 << 64) - 1
LCG_MUL = 6364136223846793005
LCG_INC = 1442695040888963407


# --- Dempster-Shafer ------------------------------------------------------------------------


def combine(m_o, m_f, z_o, z_f):
    """Dempster's rule cell by cell: returns (m_O, m_F, K) as float64 arrays."""
    m_o, m_f, z_o, z_f = (np.asarray(a, dtype=np.float64) for a in (m_o, m_f, z_o, z_f))
    m_t = 1.0 - m_o - m_f
    z_t = 1.0 - z_o - z_f
    k = m_f * z_o + m_o * z_f
    norm = 1.0 - k
    total = norm < 1e-9
    safe = np.where(total, 1.0, norm)
    out_o = np.where(total, z_o, (m_o * z_t + m_t * z_o + m_o * z_o) / safe)
    out_f = np.where(total, z_f, (m_f * z_t + m_t * z_f + m_f * z_f) / safe)
    return out_o, out_f, k


def age(m_o, m_f, alpha, dt_s, period_s=0.1):
    """Both masses × α^(Δt/period), capped at 1 (the paper's min(α·m, 1))."""
    factor = alpha ** (dt_s / period_s)
    return (
        np.minimum(factor * np.asarray(m_o, dtype=np.float64), 1.0),
        np.minimum(factor * np.asarray(m_f, dtype=np.float64), 1.0),
    )


def pignistic(m_o, m_f):
    """betP(O) = m_O + m_Θ / 2."""
    m_o = np.asarray(m_o, dtype=np.float64)
    m_f = np.asarray(m_f, dtype=np.float64)
    return m_o + 0.5 * (1.0 - m_o - m_f)


# --- point selection ------------------------------------------------------------------------


def select_points(points, ground, ego):
    """Crop (z ≤ max_z, |x|, |y| ≤ max_xy), drop the ego box and returns closer than min range."""
    p = np.asarray(points, dtype=np.float64)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    keep = (z <= ground.max_z_m) & (np.abs(x) <= ground.max_xy_m) & (np.abs(y) <= ground.max_xy_m)
    in_box = (x >= ego.box_x_min_m) & (x <= ego.box_x_max_m) & (np.abs(y) <= ego.box_half_width_m)
    keep &= ~in_box
    keep &= x * x + y * y >= ego.min_range_m * ego.min_range_m
    return np.asarray(points, dtype=np.float32)[keep, :3]


# --- ground removal -------------------------------------------------------------------------


def ground_mrf(xyz, cell_m, threshold_m, empty_ground_z, rings):
    """Postica-style ring labelling on a (2·rings+1)² grid, visited ring by ring outwards."""
    xyz = np.asarray(xyz, dtype=np.float64)
    side = 2 * rings + 1
    a = np.floor(xyz[:, 0] * (1.0 / cell_m) + 0.5).astype(np.int64) + rings
    b = np.floor(xyz[:, 1] * (1.0 / cell_m) + 0.5).astype(np.int64) + rings
    inside = (a >= 0) & (a < side) & (b >= 0) & (b < side)
    z_max = np.full((side, side), -np.inf)
    z_min = np.full((side, side), np.inf)
    np.maximum.at(z_max, (a[inside], b[inside]), xyz[inside, 2])
    np.minimum.at(z_min, (a[inside], b[inside]), xyz[inside, 2])
    height = np.full((side, side), np.nan)
    is_ground_cell = np.zeros((side, side), dtype=bool)
    c = rings
    height[c, c] = z_max[c, c] if np.isfinite(z_max[c, c]) else empty_ground_z
    for r in range(1, rings + 1):
        ring = [(u, v) for u in range(-r, r + 1) for v in range(-r, r + 1) if max(abs(u), abs(v)) == r]
        for u, v in ring:
            inner = [
                height[c + u + du, c + v + dv]
                for du in (-1, 0, 1)
                for dv in (-1, 0, 1)
                if max(abs(u + du), abs(v + dv)) == r - 1
            ]
            h_hat = max(inner)
            hi, lo = z_max[c + u, c + v], z_min[c + u, c + v]
            if np.isfinite(hi) and hi - lo < threshold_m and hi - h_hat < threshold_m:
                is_ground_cell[c + u, c + v] = True
                height[c + u, c + v] = hi
            else:
                height[c + u, c + v] = h_hat
    out = np.zeros(len(xyz), dtype=bool)
    out[inside] = is_ground_cell[a[inside], b[inside]]
    return out


def ground_band(xyz, band_m, empty_ground_z, bins, bin_m=0.05, z_lo=-10.0):
    """Ground = at most band_m above the centre of the most populated z bin."""
    z = np.asarray(xyz, dtype=np.float64)[:, 2]
    k = np.floor((z - z_lo) / bin_m).astype(np.int64)
    k = k[(k >= 0) & (k < bins)]
    if len(k) == 0:
        level = empty_ground_z
    else:
        level = z_lo + (np.argmax(np.bincount(k, minlength=bins)) + 0.5) * bin_m
    return z <= level + band_m, level


def ground_ransac(xyz, iterations, threshold_m, seed, empty_ground_z, min_normal_z=0.9, score_points=4096):
    """Best near-horizontal plane over LCG-drawn triples; ground = at most threshold above it."""
    p = np.asarray(xyz, dtype=np.float64)
    n = len(p)
    plane = (0.0, 0.0, 1.0, -empty_ground_z)
    best = 0
    if n >= 3:
        stride = max(1, n // score_points)
        scored = p[::stride]
        state = (seed * LCG_MUL + LCG_INC) & MASK64
        for _ in range(iterations):
            picks = []
            for _ in range(3):
                state = (state * LCG_MUL + LCG_INC) & MASK64
                picks.append((state >> 33) % n)
            p0, p1, p2 = p[picks[0]], p[picks[1]], p[picks[2]]
            u = p1 - p0
            v = p2 - p0
            a = u[1] * v[2] - u[2] * v[1]
            b = u[2] * v[0] - u[0] * v[2]
            c = u[0] * v[1] - u[1] * v[0]
            norm = math.sqrt(a * a + b * b + c * c)
            if norm < 1e-9:
                continue
            if c < 0:
                norm = -norm
            a, b, c = a / norm, b / norm, c / norm
            if c < min_normal_z:
                continue
            d = -(a * p0[0] + b * p0[1] + c * p0[2])
            count = int(
                np.sum(np.abs(a * scored[:, 0] + b * scored[:, 1] + c * scored[:, 2] + d) <= threshold_m)
            )
            if count > best:
                best = count
                plane = (a, b, c, d)
    a, b, c, d = plane
    return a * p[:, 0] + b * p[:, 1] + c * p[:, 2] + d <= threshold_m, np.array(plane), best


# --- rasterisation and rays -----------------------------------------------------------------


def within_reach(xyz, grid_from_sensor, resolution, reach_cells=1 << 14):
    """Returns landing at most ``reach_cells`` from the grid centre (finite ones only)."""
    p = np.asarray(xyz, dtype=np.float64)
    t = np.asarray(grid_from_sensor, dtype=np.float64)
    reach = reach_cells * resolution
    with np.errstate(invalid="ignore"):
        gx = t[0, 0] * p[:, 0] + t[0, 1] * p[:, 1] + t[0, 2] * p[:, 2] + t[0, 3]
        gy = t[1, 0] * p[:, 0] + t[1, 1] * p[:, 1] + t[1, 2] * p[:, 2] + t[1, 3]
        return (np.abs(gx) <= reach) & (np.abs(gy) <= reach)


def project_points(xyz, grid_from_sensor, resolution, cells):
    """Fixed-point grid coordinates (u, v) of sensor-frame points moved into the grid frame."""
    p = np.asarray(xyz, dtype=np.float64)
    t = np.asarray(grid_from_sensor, dtype=np.float64)
    gx = t[0, 0] * p[:, 0] + t[0, 1] * p[:, 1] + t[0, 2] * p[:, 2] + t[0, 3]
    gy = t[1, 0] * p[:, 0] + t[1, 1] * p[:, 1] + t[1, 2] * p[:, 2] + t[1, 3]
    scale, offset = ONE / resolution, cells / 2.0 * ONE + 0.5
    pu = np.floor(gx * scale + offset).astype(np.int64)
    pv = np.floor(gy * scale + offset).astype(np.int64)
    return pu, pv


def rasterise_obstacles(pu, pv, is_ground, shape):
    """1 where some non-ground return falls in the cell."""
    occupied = np.zeros(shape, dtype=np.uint8)
    for u, v, g in zip(pu, pv, is_ground, strict=True):
        i, j = int(u) >> FRAC_BITS, int(v) >> FRAC_BITS
        if not g and 0 <= i < shape[0] and 0 <= j < shape[1]:
            occupied[i, j] = 1
    return occupied


def walk(su, sv, pu, pv, shape, occupied=None):
    """Amanatides–Woo cells from (su, sv) to (pu, pv), forward, ties x first, stopping at the edge
    (and before the first occupied cell when ``occupied`` is given)."""
    su, sv, pu, pv = int(su), int(sv), int(pu), int(pv)
    i, j = su >> FRAC_BITS, sv >> FRAC_BITS
    dx, dy = pu - su, pv - sv
    step_i = 1 if dx > 0 else -1
    step_j = 1 if dy > 0 else -1
    # distance (fixed point) from the start to the next x / y cell boundary in the direction of travel
    ax = (((i + 1) << FRAC_BITS) - su if dx > 0 else su - (i << FRAC_BITS)) if dx else 0
    ay = (((j + 1) << FRAC_BITS) - sv if dy > 0 else sv - (j << FRAC_BITS)) if dy else 0
    crossings_x = abs((pu >> FRAC_BITS) - i)
    crossings_y = abs((pv >> FRAC_BITS) - j)
    k = m = 0
    cells = []
    while 0 <= i < shape[0] and 0 <= j < shape[1]:
        if occupied is not None and occupied[i, j]:
            break
        cells.append((i, j))
        if k == crossings_x and m == crossings_y:
            break
        # next x crossing at t = ax/|dx|, next y crossing at t = ay/|dy|: compare cross-multiplied
        if m == crossings_y or (k < crossings_x and ax * abs(dy) <= ay * abs(dx)):
            i += step_i
            ax += ONE
            k += 1
        else:
            j += step_j
            ay += ONE
            m += 1
    return cells


def free_space_ray(su, sv, pu, pv, shape):
    """Union of the cells crossed by the rays to every return."""
    free = np.zeros(shape, dtype=np.uint8)
    for u, v in zip(pu, pv, strict=True):
        for i, j in walk(su, sv, u, v, shape):
            free[i, j] = 1
    return free


def boundary_cells(size, rays):
    """``rays`` boundary cells evenly spaced round the edge, starting at (0, 0), clockwise in (i, j)."""
    ring = []
    for j in range(size):
        ring.append((0, j))
    for i in range(1, size):
        ring.append((i, size - 1))
    for j in range(size - 2, -1, -1):
        ring.append((size - 1, j))
    for i in range(size - 2, 0, -1):
        ring.append((i, 0))
    return [ring[(k * len(ring)) // rays] for k in range(rays)]


def free_space_reference(su, sv, occupied, rays):
    """The paper's boundary rays: free until the first occupied cell."""
    free = np.zeros(occupied.shape, dtype=np.uint8)
    for i, j in boundary_cells(occupied.shape[0], rays):
        for a, b in walk(su, sv, i * ONE + ONE // 2, j * ONE + ONE // 2, occupied.shape, occupied):
            free[a, b] = 1
    return free


def ego_footprint(grid_from_sensor, resolution, shape, ego):
    """Cells whose centre, seen from the sensor (heading only), lies in the ego box."""
    t = np.asarray(grid_from_sensor, dtype=np.float64)
    yaw = math.atan2(t[1, 0], t[0, 0])
    c, s = math.cos(yaw), math.sin(yaw)
    x = (np.arange(shape[0]) + 0.5 - shape[0] / 2.0) * resolution - t[0, 3]
    y = (np.arange(shape[1]) + 0.5 - shape[1] / 2.0) * resolution - t[1, 3]
    x, y = np.meshgrid(x, y, indexing="ij")
    sx = c * x + s * y
    sy = -s * x + c * y
    tol = 1e-9  # centres on an edge count as inside
    return (
        (sx >= ego.footprint_x_min_m - tol)
        & (sx <= ego.footprint_x_max_m + tol)
        & (np.abs(sy) <= ego.footprint_half_width_m + tol)
    )


def label_cells(occupied, free, ego, use_ego, masses):
    """Labels 3 ego > 1 occupied > 2 free > 0 unknown, and each label's masses."""
    ego = ego & use_ego
    labels = np.select([ego, occupied.astype(bool), free.astype(bool)], [3, 1, 2], 0).astype(np.uint8)
    m_o = np.select([labels == 3, labels == 1], [masses.ego, masses.occupied], 0.0)
    m_f = np.where(labels == 2, masses.free, 0.0)
    return labels, m_o, m_f


def measurement_grid(points, config, grid_from_sensor=None):
    """The whole measurement pipeline of gridgen.measure, restated with the functions above."""
    t = np.eye(4) if grid_from_sensor is None else np.asarray(grid_from_sensor, dtype=np.float64)
    size, res = config.grid.size, config.grid.resolution_m
    shape = (size, size)
    g = config.ground
    if g.method == "mrf_reference":
        pu, pv, is_ground, occupied = select_mrf_reference(points, config, t)
    else:
        xyz = select_points(points, config.ground, config.ego)
        xyz = xyz[within_reach(xyz, t, res)]
    if g.method == "mrf_reference":
        pass
    elif g.method == "mrf":
        rings = int(math.ceil(g.max_xy_m / g.mrf_cell_m)) + 1
        is_ground = ground_mrf(xyz, g.mrf_cell_m, g.mrf_threshold_m, g.empty_ground_z_m, rings)
    elif g.method == "band":
        bins = max(1, int(math.ceil((g.max_z_m + 10.0) / 0.05)))
        is_ground, _ = ground_band(xyz, g.band_height_m, g.empty_ground_z_m, bins)
    else:
        is_ground, _, _ = ground_ransac(
            xyz, g.ransac_iterations, g.ransac_threshold_m, g.ransac_seed, g.empty_ground_z_m
        )
    if g.method != "mrf_reference":
        pu, pv = project_points(xyz, t, res, size)
        occupied = rasterise_obstacles(pu, pv, is_ground, shape)
    su = math.floor(t[0, 3] * (ONE / res) + (size / 2.0 * ONE + 0.5))
    sv = math.floor(t[1, 3] * (ONE / res) + (size / 2.0 * ONE + 0.5))
    if config.free_space.method == "ray":
        free = free_space_ray(su, sv, pu, pv, shape)
    elif config.free_space.method == "reference":
        free = free_space_reference(su, sv, occupied, config.free_space.reference_rays)
    else:
        free = free_space_sampled(t[0, 3], t[1, 3], res, config.free_space.samples_per_cell, occupied)
    ego = ego_footprint(t, res, shape, config.ego)
    return label_cells(occupied, free, ego, config.ego.footprint, config.masses)


# --- the reference code's grid (preset "reference") ----------------------------------------


def round_half_away(q):
    """Python 2's round(): nearest integer, halves away from zero."""
    a = abs(q)
    f = math.floor(a)
    r = f + 1 if a - f >= 0.5 else f
    return r if q >= 0 else -r


def ground_rows_quirk(cells, threshold_m, empty_ground_z, rings):
    """The reference's ring labelling: ĥ = nan-max over whole rows of h_G named by the neighbours.

    ``cells`` maps (a, b) labelling-grid indices to the z values binned there; returns the set of
    ground cells. Literal: h_G starts NaN, every visit scans the named rows in full.
    """
    side = 2 * rings + 1
    c = rings
    h_g = np.full((side, side), np.nan)
    zs = cells.get((c, c), [])
    h_g[c, c] = max(zs) if zs else empty_ground_z
    ground = set()
    for r in range(1, rings + 1):
        ring = [
            (c + dx, c + dy)
            for dx in range(-r, r + 1)
            for dy in range(-r, r + 1)
            if max(abs(dx), abs(dy)) == r
        ]
        for x, y in ring:
            neighbours = [
                (a, b)
                for a in range(x - 1, x + 2)
                for b in range(y - 1, y + 2)
                if max(abs(a - c), abs(b - c)) == r - 1
            ]
            rows = h_g[np.asarray(neighbours).reshape(-1)]
            h_hat = np.nanmax(rows) if np.any(~np.isnan(rows)) else np.nan
            zs = cells.get((x, y), [])
            if zs and max(zs) - min(zs) < threshold_m and max(zs) - h_hat < threshold_m:
                ground.add((x, y))
                h_g[x, y] = max(zs)
            else:
                h_g[x, y] = h_hat
    return ground


def select_mrf_reference(points, config, grid_from_sensor):
    """gridgen.ground_reference.select_mrf_reference restated: (pu, pv, is_ground, occupied)."""
    g, e = config.ground, config.ego
    size, res = config.grid.size, config.grid.resolution_m
    t = np.asarray(grid_from_sensor, dtype=np.float64)
    p = np.asarray(points, dtype=np.float32).astype(np.float64)
    rings = int(math.ceil(g.max_xy_m / g.mrf_cell_m))
    cropped = []
    cells = {}
    for x, y, z in p[:, :3]:
        if z <= g.max_z_m and abs(x) <= g.max_xy_m and abs(y) <= g.max_xy_m:
            key = (round_half_away(x / g.mrf_cell_m) + rings, round_half_away(y / g.mrf_cell_m) + rings)
            cells.setdefault(key, []).append(np.float64(np.float32(z)))
            cropped.append((x, y, z, key))
    ground = ground_rows_quirk(cells, g.mrf_threshold_m, g.empty_ground_z_m, rings)
    pu, pv, flags = [], [], []
    occupied = np.zeros((size, size), dtype=np.uint8)
    reach = (1 << 14) * res
    for x, y, z, key in cropped:
        if key == (rings, rings):
            continue
        if e.box_x_min_m <= x <= e.box_x_max_m and abs(y) <= e.box_half_width_m:
            continue
        if x * x + y * y < e.min_range_m**2:
            continue
        gx = t[0, 0] * x + t[0, 1] * y + t[0, 2] * z + t[0, 3]
        gy = t[1, 0] * x + t[1, 1] * y + t[1, 2] * z + t[1, 3]
        if abs(gx) > reach or abs(gy) > reach:
            continue
        pu.append(math.floor(gx * (ONE / res) + (size / 2.0 * ONE + 0.5)))
        pv.append(math.floor(gy * (ONE / res) + (size / 2.0 * ONE + 0.5)))
        flags.append(key in ground)
        if key not in ground:
            i = math.floor(gx / res + size / 2.0)
            j = math.floor(gy / res + size / 2.0)
            if 0 <= i < size and 0 <= j < size:
                occupied[i, j] = 1
    return np.asarray(pu, dtype=np.int64), np.asarray(pv, dtype=np.int64), np.asarray(flags, bool), occupied


def free_space_sampled(sx, sy, resolution, samples_per_cell, occupied):
    """The reference code's boundary rays: samples every res/samples along x, free until occupied."""
    h, w = occupied.shape
    free = np.zeros((h, w), dtype=np.uint8)
    for ki in range(h):
        for kj in range(w):
            if ki not in (0, h - 1) and kj not in (0, w - 1):
                continue
            x = (ki + 0.5 - h / 2.0) * resolution
            y = (kj + 0.5 - w / 2.0) * resolution
            if abs(x - sx) < resolution:
                path = [(ki, j) for j in (range(w // 2 - 1, -1, -1) if y < sy else range(w // 2, w))]
            else:
                step = resolution / samples_per_cell * (1 if x > sx else -1)
                path = []
                for s in range(math.ceil((x - sx) / step)):
                    px = sx + s * step
                    py = sy + (y - sy) / (x - sx) * (px - sx)
                    path.append(
                        (math.floor(px / resolution + h / 2.0), math.floor(py / resolution + w / 2.0))
                    )
            for i, j in path:
                if not (0 <= i < h and 0 <= j < w) or occupied[i, j]:
                    break
                free[i, j] = 1
    return free


def reference_fusion(labels_seq, centres, alpha=0.9, mass=0.95):
    """The reference's KITTI update (EvidentialGrids script), restated: one (m_O, m_F) per sweep.

    Labels become masses (occupied/free ``mass``, ego m_O = 1); the previous posterior moves by the
    change of the whole-cell grid centre (``centres``: (i, j) per sweep) and cells that enter start
    vacuous; aging is min(α·m_O, 1 − m_F), min(α·m_F, 1 − m_O); Dempster's rule runs on every cell.
    """
    out = []
    prev_o = prev_f = None
    for k, labels in enumerate(labels_seq):
        h, w = labels.shape
        z_o = np.where(labels == 1, mass, 0.0) + np.where(labels == 3, 1.0, 0.0)
        z_f = np.where(labels == 2, mass, 0.0)
        p_o = np.zeros((h, w))
        p_f = np.zeros((h, w))
        if k > 0:
            di = centres[k][0] - centres[k - 1][0]
            dj = centres[k][1] - centres[k - 1][1]
            p_o = shift(prev_o, di, dj)
            p_f = shift(prev_f, di, dj)
        a_o = np.minimum(alpha * p_o, 1.0 - p_f)
        a_f = np.minimum(alpha * p_f, 1.0 - p_o)
        a_t = 1.0 - a_o - a_f
        z_t = 1.0 - z_o - z_f
        conflict = a_f * z_o + a_o * z_f
        prev_o = (a_o * z_t + a_t * z_o + a_o * z_o) / (1.0 - conflict)
        prev_f = (a_f * z_t + a_t * z_f + a_f * z_f) / (1.0 - conflict)
        out.append((prev_o, prev_f))
    return out


# --- ego motion -----------------------------------------------------------------------------


def warp(m, rel_pose, resolution):
    """Nearest-cell resampling: new cell q takes the old value at rel_pose · q (zero outside)."""
    h, w = m.shape
    out = np.zeros((h, w), dtype=np.float64)
    c, s, tx, ty = rel_pose[0, 0], rel_pose[1, 0], rel_pose[0, 3], rel_pose[1, 3]
    for i in range(h):
        for j in range(w):
            x = (i + 0.5 - h / 2.0) * resolution
            y = (j + 0.5 - w / 2.0) * resolution
            si = math.floor((c * x - s * y + tx) / resolution + h / 2.0)
            sj = math.floor((s * x + c * y + ty) / resolution + w / 2.0)
            if 0 <= si < h and 0 <= sj < w:
                out[i, j] = m[si, sj]
    return out


def shift(m, di, dj):
    """out[i, j] = m[i + di, j + dj], zero where that falls outside."""
    h, w = m.shape
    out = np.zeros((h, w), dtype=np.float64)
    for i in range(h):
        for j in range(w):
            if 0 <= i + di < h and 0 <= j + dj < w:
                out[i, j] = m[i + di, j + dj]
    return out
