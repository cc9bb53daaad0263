"""The paper's evaluation metrics on pignistic occupancy grids: MSE, Image Similarity, MOBBM, 95 % CIs.

Everything here works on NumPy arrays (anything ``np.asarray`` accepts) and never imports torch, so the
evaluator can hand over ``tensor.cpu().numpy()`` or arrays read from shards. All metrics are computed on
the pignistic probability of occupancy ``P = m_O + ½(1 − m_O − m_F)`` (:func:`pignistic`).

MSE
    Mean of ``(P_pred − P_true)²`` over the predicted frames; :func:`mse_per_frame` keeps one value
    per frame (the mean over the last two axes, H and W).

Image Similarity (Birk & Carpin 2006, as in ``BenQLange/Occupancy-Grid-Metrics``)
    Each map is discretised into occupied (P ≥ 0.85), occluded/unknown (0.20 ≤ P < 0.85) and free
    (P < 0.20); the thresholds are applied to P in float64, P of stored masses being exact
    (:func:`pignistic`). For a class c,
    ``d(m1, m2, c)`` is the mean, over the class-c cells of m1, of the Manhattan (4-connected) distance
    to the nearest class-c cell of m2, and ``ψ(m1, m2) = Σ_c d(m1, m2, c) + d(m2, m1, c)``; lower is
    better and ψ(a, a) = 0 when a holds all three classes. Modes for a class missing from a map:

    ``reference`` (default; ``paper`` is an alias)
        as the reference code: ``d(m1, m2, c) = H + W`` whenever m1 or m2 has no class-c cell, even when
        neither has one, so two identical all-unknown 128 × 128 maps score 4 × 256 = 1024.
    ``absent_free``
        a class missing from *both* maps costs nothing; missing from exactly one map, each of its two
        terms still costs H + W.

    The distances come from an exact L1 distance transform (1-D forward/backward passes along the
    columns, then along the rows, on int16 distances) compiled with numba; the per-pair sum is
    ``(occupied + unknown) + free``, each the float64 sum of its two directed terms, as the reference
    adds them, so the values equal the reference's bit for bit.

MOBBM (Moving Object Bounding Box Metric; the paper defines it in words only, this is our definition)
    For every target frame t (one per prediction horizon) and every box in that frame's box table that
    is *moving* (``moving`` field true) and, by default, a vehicle (``category`` in
    :data:`gridgen.frame.VEHICLE_CATEGORIES`, case-insensitive), the box is grown by ``margin_m`` in
    length and in width (0.4 m by default: the lab's Waymo pipeline adds 0.4 m to both, i.e. 0.2 m on
    each side) and rasterised: a cell belongs to the box when its centre lies inside (or on the edge
    of) the oriented rectangle. With ``n_true`` the number of cells of the box whose ground-truth P is
    ≥ 0.85 and ``n_pred`` the number whose predicted P is ≥ 0.85, the box's ratio is
    ``n_pred / n_true``; boxes with ``n_true = 0`` are skipped (the object is not visible in the target).
    The value reported per horizon is the mean of the ratios over all boxes of that horizon (over all
    test sequences); closer to 1 is better, 0 means the object vanished from the prediction (values
    above 1 mean the prediction fills more of the box than the target does).
    Grid convention (as the shards store boxes): cell (i, j) has its centre at
    ``x = (i + ½ − H/2)·res``, ``y = (j + ½ − W/2)·res`` in the grid frame of that frame (i indexes x
    forward, j indexes y to the left); a box's ``x, y, yaw`` are in that frame, ``length`` along its
    heading.

Confidence intervals
    :func:`mean_ci95` gives the mean and the half-width of a two-sided 95 % Student-t interval,
    ``t(0.975, n − 1) · s / √n`` with the sample standard deviation s (ddof = 1), treating the values
    passed as independent samples; :func:`summarize` applies it per horizon and over all horizons.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from statistics import NormalDist
from typing import Any

import numba
import numpy as np

from gridgen.dst import FREE_THRESHOLD, OCCUPIED_THRESHOLD, pignistic_of_masses
from gridgen.frame import VEHICLE_CATEGORIES

pignistic = pignistic_of_masses
"""P of (…, 2, H, W) masses, exact on the uint8 lattice: gridgen's one implementation (``gridgen.dst``)."""
IS_MODES = ("reference", "paper", "absent_free")
FRAME_PERIOD_S = 0.1
_CHUNK = 1024

# int16 distance seeds and selectors, four lanes per cell packed into one uint64 (occupied, unknown,
# free, spare): a cell's seed is 0 in the lane of its class and _FAR elsewhere; its selector is 32767
# in the lane of its class and 0 elsewhere, so min(distance, selector) keeps only same-class distances.
_FAR = 16384


def _lanes(cls: int, on: int, off: int) -> np.uint64:
    values = np.full(4, off, dtype=np.int16)
    values[cls] = on
    return values.view(np.uint64)[0]


_SEED_OCC, _SEED_UNK, _SEED_FREE = (_lanes(c, 0, _FAR) for c in range(3))
_SEL_OCC, _SEL_UNK, _SEL_FREE = (_lanes(c, 32767, 0) for c in range(3))
_ONE = np.int16(1)


def _check_shapes(a: np.ndarray, b: np.ndarray) -> None:
    if a.shape != b.shape or a.ndim < 2:
        raise ValueError(f"predicted and true grids must share a (..., H, W) shape: {a.shape} vs {b.shape}")


def _pair(p_pred: Any, p_true: Any) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(p_pred, dtype=np.float64)
    b = np.asarray(p_true, dtype=np.float64)
    _check_shapes(a, b)
    return a, b


def mse_per_frame(p_pred: Any, p_true: Any) -> np.ndarray:
    """Squared error averaged over each (H, W) grid: shape (…) for inputs of shape (…, H, W)."""
    a, b = _pair(p_pred, p_true)
    return np.mean((a - b) ** 2, axis=(-2, -1))


def mse(p_pred: Any, p_true: Any) -> float:
    """Mean squared error over every cell of every frame given (the predicted frames only)."""
    a, b = _pair(p_pred, p_true)
    return float(np.mean((a - b) ** 2))


# ---------------------------------------------------------------- Image Similarity kernels


@numba.njit(cache=True, nogil=True)
def _classify(p, seed, sel, counts):
    """Seed lanes and selector lanes of each cell of p (H, W); class counts into counts[0:3]."""
    h, w = p.shape
    n_occ = 0
    n_free = 0
    for i in range(h):
        for j in range(w):
            v = p[i, j]
            occ = v >= OCCUPIED_THRESHOLD
            free = v < FREE_THRESHOLD
            n_occ += occ
            n_free += free
            seed[i, j] = _SEED_OCC if occ else (_SEED_FREE if free else _SEED_UNK)
            sel[i, j] = _SEL_OCC if occ else (_SEL_FREE if free else _SEL_UNK)
    counts[0] = n_occ
    counts[1] = h * w - n_occ - n_free
    counts[2] = n_free


@numba.njit(cache=True, nogil=True)
def _transpose(a, out):
    """out = a.T for 2-D arrays, in 16 × 16 blocks."""
    h, w = a.shape
    for i0 in range(0, h, 16):
        for j0 in range(0, w, 16):
            for i in range(i0, min(i0 + 16, h)):
                for j in range(j0, min(j0 + 16, w)):
                    out[j, i] = a[i, j]


@numba.njit(cache=True, nogil=True)
def _min_plus_rows(d):
    """1-D L1 distance transform along axis 0 of an int16 (n, k) array, in place (two passes)."""
    n, k = d.shape
    for r in range(1, n):
        cur = d[r]
        prev = d[r - 1]
        for c in range(k):
            x = np.int16(prev[c] + _ONE)
            cur[c] = x if x < cur[c] else cur[c]
    for r in range(n - 2, -1, -1):
        cur = d[r]
        nxt = d[r + 1]
        for c in range(k):
            x = np.int16(nxt[c] + _ONE)
            cur[c] = x if x < cur[c] else cur[c]


@numba.njit(cache=True, nogil=True)
def _distance_transform(seed, out):
    """Exact L1 distance transform of the four int16 lanes of seed (n, m) uint64, into out (m, n).

    Separable: a 1-D pass along axis 0 of seed (overwritten), a transpose into out, a 1-D pass along
    axis 0 of out; both passes run along the slow axis so that they vectorise across the fast one.
    """
    _min_plus_rows(seed.view(np.int16))
    _transpose(seed, out)
    _min_plus_rows(out.view(np.int16))


@numba.njit(cache=True, nogil=True)
def _masked_lane_sums(dist, sel, acc16, sums):
    """sums[c] = Σ dist[lane c] over cells whose selector lane c is set (dist, sel: (n, m) uint64)."""
    n, m = dist.shape
    d = dist.view(np.int16)
    s = sel.view(np.int16)
    k = 4 * m
    for c in range(k):
        acc16[c] = 0
    total = np.zeros(4, dtype=np.int64)
    # uint16 lane accumulators stay exact for `flush` rows of distances below n + m
    flush = max(1, 65535 // (n + m))
    for r in range(n):
        dr = d[r]
        sr = s[r]
        for c in range(k):
            y = dr[c] if dr[c] < sr[c] else sr[c]
            acc16[c] = np.uint16(acc16[c] + np.uint16(y))
        if (r + 1) % flush == 0 or r == n - 1:
            for c in range(k):
                total[c % 4] += acc16[c]
                acc16[c] = 0
    for c in range(3):
        sums[c] = total[c]


@numba.njit(cache=True, nogil=True)
def _similarity_terms(p1, p2, terms):
    """Per pair n and class c: terms[n, c, 0] = Σ over p1's class-c cells of the distance to p2's nearest
    class-c cell, terms[n, c, 1] the same from p2 to p1; returns the class counts, counts[n, c, 0 | 1]."""
    n_pairs, h, w = p1.shape
    counts = np.zeros((n_pairs, 3, 2), dtype=np.int64)
    seed1 = np.empty((h, w), dtype=np.uint64)
    sel1 = np.empty((h, w), dtype=np.uint64)
    p2_t = np.empty((w, h), dtype=np.float64)
    seed2_t = np.empty((w, h), dtype=np.uint64)
    sel2_t = np.empty((w, h), dtype=np.uint64)
    dist1_t = np.empty((w, h), dtype=np.uint64)
    dist2 = np.empty((h, w), dtype=np.uint64)
    acc16 = np.empty(4 * max(h, w), dtype=np.uint16)
    c1 = np.zeros(3, dtype=np.int64)
    c2 = np.zeros(3, dtype=np.int64)
    s12 = np.zeros(3, dtype=np.int64)
    s21 = np.zeros(3, dtype=np.int64)
    for n in range(n_pairs):
        # map 1 in the (H, W) layout: its transform ends transposed, (W, H), where map 2's selectors are;
        # map 2 starts transposed, so its transform ends in (H, W), where map 1's selectors are.
        _classify(p1[n], seed1, sel1, c1)
        _transpose(p2[n], p2_t)
        _classify(p2_t, seed2_t, sel2_t, c2)
        _distance_transform(seed1, dist1_t)
        _distance_transform(seed2_t, dist2)
        _masked_lane_sums(dist2, sel1, acc16[: 4 * w], s12)
        _masked_lane_sums(dist1_t, sel2_t, acc16[: 4 * h], s21)
        for c in range(3):
            terms[n, c, 0] = s12[c]
            terms[n, c, 1] = s21[c]
            counts[n, c, 0] = c1[c]
            counts[n, c, 1] = c2[c]
    return counts


def _check_mode(mode: str) -> str:
    if mode not in IS_MODES:
        raise ValueError(f"unknown Image Similarity mode {mode!r}; expected one of {', '.join(IS_MODES)}")
    return "reference" if mode == "paper" else mode


def _kernel_input(p: np.ndarray) -> np.ndarray:
    """float32/float64 pass as they are (the kernel compares in float64); other dtypes become float64."""
    if p.dtype in (np.float32, np.float64):
        return np.ascontiguousarray(p)
    return np.ascontiguousarray(p, dtype=np.float64)


def image_similarity_by_class(p_pred: Any, p_true: Any, mode: str = "reference") -> np.ndarray:
    """Image Similarity split by class: (…, 3) array of d(true, pred, c) + d(pred, true, c),
    c = occupied, unknown, free, for (…, H, W) pignistic grids (see the module docstring for modes)."""
    mode = _check_mode(mode)
    pred, true = np.asarray(p_pred), np.asarray(p_true)
    _check_shapes(pred, true)
    lead, (h, w) = pred.shape[:-2], pred.shape[-2:]
    if h + w > 16000:
        raise ValueError(f"grids of {h} x {w} cells exceed the int16 distance range")
    true, pred = true.reshape(-1, h, w), pred.reshape(-1, h, w)
    n = true.shape[0]
    sums = np.zeros((n, 3, 2), dtype=np.int64)
    counts = np.zeros((n, 3, 2), dtype=np.int64)
    for start in range(0, n, _CHUNK):  # bounded memory for conversions of large batches
        stop = min(n, start + _CHUNK)
        counts[start:stop] = _similarity_terms(
            _kernel_input(true[start:stop]), _kernel_input(pred[start:stop]), sums[start:stop]
        )
    penalty = float(h + w)
    with np.errstate(divide="ignore", invalid="ignore"):
        directed = sums / counts  # [..., 0] = d(true, pred, c), [..., 1] = d(pred, true, c)
    present = counts > 0
    both_present = present[..., 0] & present[..., 1]
    directed = np.where(both_present[..., None], directed, penalty)
    per_class = directed[..., 0] + directed[..., 1]
    if mode == "absent_free":
        per_class = np.where(~present[..., 0] & ~present[..., 1], 0.0, per_class)
    return per_class.reshape(*lead, 3)


def image_similarity(p_pred: Any, p_true: Any, mode: str = "reference") -> np.ndarray:
    """Image Similarity ψ of each pair of (…, H, W) pignistic grids: array of shape (…); lower is better."""
    per_class = image_similarity_by_class(p_pred, p_true, mode)
    # the reference's order of addition: (occupied + unknown) + free
    return (per_class[..., 0] + per_class[..., 1]) + per_class[..., 2]


# ---------------------------------------------------------------- MOBBM


def cell_centres(shape: tuple[int, int], resolution_m: float) -> tuple[np.ndarray, np.ndarray]:
    """x (H, 1) and y (1, W) of the cell centres in the grid frame (i along x forward, j along y left)."""
    h, w = shape
    x = (np.arange(h, dtype=np.float64) + 0.5 - h / 2.0) * resolution_m
    y = (np.arange(w, dtype=np.float64) + 0.5 - w / 2.0) * resolution_m
    return x[:, None], y[None, :]


def box_mask(box: Any, shape: tuple[int, int], resolution_m: float, margin_m: float = 0.4) -> np.ndarray:
    """Cells (H, W) whose centre lies inside the oriented box grown by margin_m in length and width."""
    x, y = cell_centres(shape, resolution_m)
    dx = x - float(box["x"])
    dy = y - float(box["y"])
    cos, sin = math.cos(float(box["yaw"])), math.sin(float(box["yaw"]))
    along = dx * cos + dy * sin
    across = -dx * sin + dy * cos
    half_l = 0.5 * (float(box["length"]) + margin_m)
    half_w = 0.5 * (float(box["width"]) + margin_m)
    return (np.abs(along) <= half_l) & (np.abs(across) <= half_w)


def _category(value: Any) -> bytes:
    name = value if isinstance(value, bytes) else str(value).encode()
    return name.rstrip(b"\x00").strip().lower()


def moving_vehicles(boxes: Any, vehicles_only: bool = True) -> np.ndarray:
    """The rows of a box table that MOBBM scores: moving, and vehicles unless vehicles_only is False."""
    table = np.asarray(boxes)
    if table.size == 0:
        return table.reshape(0)
    keep = np.array(table["moving"], dtype=bool)  # a copy: the caller's table stays untouched
    if vehicles_only:
        keep &= np.array([_category(c) in VEHICLE_CATEGORIES for c in table["category"]], dtype=bool)
    return table[keep]


def mobbm(
    p_pred: Any,
    p_true: Any,
    boxes_per_frame: Sequence[Any],
    resolution_m: float,
    *,
    margin_m: float = 0.4,
    threshold: float = OCCUPIED_THRESHOLD,
    vehicles_only: bool = True,
) -> list[np.ndarray]:
    """MOBBM ratios of one sequence: for each target frame (T, H, W), one ratio per scored box.

    boxes_per_frame[t] is the box table (fields x, y, length, width, yaw, category, moving; grid frame
    of target frame t). Frames without scored boxes give an empty array; aggregate with summarize().
    """
    pred, true = _pair(p_pred, p_true)
    if pred.ndim != 3:
        raise ValueError(f"mobbm takes one sequence of shape (T, H, W), got {pred.shape}")
    if len(boxes_per_frame) != pred.shape[0]:
        raise ValueError(f"{len(boxes_per_frame)} box tables for {pred.shape[0]} frames")
    shape = pred.shape[1:]
    ratios = []
    for t, boxes in enumerate(boxes_per_frame):
        occ_pred = pred[t] >= threshold
        occ_true = true[t] >= threshold
        frame_ratios = []
        for box in moving_vehicles(boxes, vehicles_only):
            inside = box_mask(box, shape, resolution_m, margin_m)
            n_true = int(np.count_nonzero(occ_true & inside))
            if n_true:
                frame_ratios.append(np.count_nonzero(occ_pred & inside) / n_true)
        ratios.append(np.asarray(frame_ratios, dtype=np.float64))
    return ratios


def boxes_by_frame(boxes: Any, frames: Sequence[int]) -> list[np.ndarray]:
    """Split a box table with a ``frame`` field into one table per requested frame index."""
    table = np.asarray(boxes)
    if table.size == 0:
        return [table.reshape(0) for _ in frames]
    return [table[table["frame"] == f] for f in frames]


# ---------------------------------------------------------------- confidence intervals


@lru_cache(maxsize=4096)
def student_t_quantile(q: float, dof: int) -> float:
    """Quantile q (0.5 < q < 1) of Student's t with integer dof ≥ 1 (exact; an expansion above dof 100)."""
    if not 0.5 < q < 1.0 or dof < 1:
        raise ValueError(f"need 0.5 < q < 1 and dof >= 1, got q={q}, dof={dof}")
    z = NormalDist().inv_cdf(q)
    if dof > 100:
        # Cornish-Fisher expansion (Abramowitz & Stegun 26.7.5); error far below 1e-8 here
        g1 = (z**3 + z) / 4
        g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96
        g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384
        g4 = (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / 92160
        return z + g1 / dof + g2 / dof**2 + g3 / dof**3 + g4 / dof**4
    target = 2.0 * q - 1.0  # P(|T| <= t)
    lo, hi = z, 1e4
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _t_central(mid, dof) < target:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def _t_central(t: float, dof: int) -> float:
    """P(|T| <= t) for Student's t with integer dof (Abramowitz & Stegun 26.7.3 and 26.7.4)."""
    theta = math.atan(t / math.sqrt(dof))
    s, c2 = math.sin(theta), math.cos(theta) ** 2
    if dof % 2 == 0:
        term, total = 1.0, 1.0
        for k in range(1, dof // 2):
            term *= c2 * (2 * k - 1) / (2 * k)
            total += term
        return s * total
    if dof == 1:
        return 2.0 * theta / math.pi
    term, total = 1.0, 1.0
    for k in range(1, (dof - 1) // 2):
        term *= c2 * (2 * k) / (2 * k + 1)
        total += term
    return 2.0 / math.pi * (theta + s * math.cos(theta) * total)


def mean_ci95(values: Any, overlap: Overlap | None = None) -> tuple[float, float, int]:
    """(mean, half-width of the two-sided 95 % Student-t interval, n) of the finite values given.

    NaNs are ignored; the half-width is NaN for fewer than two values and the mean NaN for none. With
    ``overlap`` (values of windows that share frames, in window order) the interval allows for their
    dependence: :func:`dependent_half_width`.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    finite = np.isfinite(v)
    n = int(finite.sum())
    if n == 0:
        return math.nan, math.nan, 0
    mean = float(v[finite].mean())
    if n == 1:
        return mean, math.nan, 1
    if overlap is not None and overlap.lag > 0:
        return mean, dependent_half_width(v, finite, mean, overlap), n
    half = student_t_quantile(0.975, n - 1) * float(v[finite].std(ddof=1)) / math.sqrt(n)
    return mean, half, n


@dataclass(frozen=True)
class Overlap:
    """Which of a report's windows share frames: ``groups[i]`` is window i's log, and windows of one log
    up to ``lag`` places apart overlap (a window of W frames every S frames: lag = ceil(W / S) − 1)."""

    lag: int
    groups: tuple[str, ...]

    @classmethod
    def of_windows(cls, logs: Sequence[str], window: int, stride: int) -> Overlap:
        """The overlap of windows of ``window`` frames starting every ``stride`` frames of each log."""
        return cls(max(0, math.ceil(window / stride) - 1), tuple(logs))

    def blocks(self, scored: np.ndarray | None = None) -> int:
        """How many windows are far enough apart to count as separate (one in every lag + 1 of each log),
        of those ``scored`` (a mask over the windows; all when None)."""
        groups = self._codes if scored is None else self._codes[scored]
        sizes = np.bincount(groups, minlength=1)
        return int(np.ceil(sizes / (self.lag + 1)).sum())

    @functools.cached_property
    def _codes(self) -> np.ndarray:
        """Each window's log as an integer code."""
        return np.unique(np.asarray(self.groups), return_inverse=True)[1].ravel()

    @functools.cached_property
    def same_log(self) -> list[np.ndarray]:
        """For each lag 1 … ``lag``: whether window i and window i + lag are of one log."""
        codes = self._codes
        return [codes[lag:] == codes[:-lag] for lag in range(1, min(self.lag, codes.size - 1) + 1)]


def dependent_half_width(v: np.ndarray, finite: np.ndarray, mean: float, overlap: Overlap) -> float:
    """95 % half-width of the mean of overlapping windows' values.

    The variance adds the covariances of neighbours of one log up to ``overlap.lag`` apart, with weight
    one (a truncated kernel: windows that share no frame are taken as independent, those that do are
    not down-weighted as Newey–West's Bartlett weights would), divided by n − 2·lag − 1 rather than n − 1
    (the mean taken out of 2·lag + 1 summed covariances biases them low by as many windows' worth), and is
    never less than the independent variance. The Student t has one degree of freedom fewer than the
    windows that count as separate, so n overlapping windows never pass for n.
    """
    if len(overlap.groups) != v.size:
        raise ValueError(f"{len(overlap.groups)} window logs for {v.size} values")
    d = np.where(finite, v - mean, 0.0)
    n = int(finite.sum())
    independent = float(d @ d)
    total = independent
    for lag, same in enumerate(overlap.same_log, start=1):
        total += 2.0 * float((d[lag:] * d[:-lag])[same].sum())
    variance = max(total / max(n - 2 * overlap.lag - 1, 1), independent / (n - 1)) / n
    dof = max(overlap.blocks(finite) - 1, 1)  # windows without a value count for nothing
    return student_t_quantile(0.975, dof) * math.sqrt(variance)


def horizons_s(n_frames: int, period_s: float = FRAME_PERIOD_S) -> list[float]:
    """Prediction horizons in seconds of n predicted frames: period, 2·period, …"""
    return [round((k + 1) * period_s, 6) for k in range(n_frames)]


def summarize(
    per_horizon: Any,
    horizon_s: Sequence[float] | None = None,
    period_s: float = FRAME_PERIOD_S,
    overlap: Overlap | None = None,
) -> dict[str, Any]:
    """Mean, 95 % CI and n per horizon and over all horizons, as a plain dict (for report.write_metrics).

    per_horizon is an (n_samples, n_horizons) array (NaN = missing) or a list/tuple holding, per horizon,
    a 1-D array of values (e.g. MOBBM box ratios); 'overall' pools every value of every horizon.
    ``overlap``: an array's rows are windows that share frames (:func:`mean_ci95`).
    """
    if not isinstance(per_horizon, list | tuple):
        table = np.asarray(per_horizon, dtype=np.float64)
        if table.ndim != 2:
            raise ValueError(f"per_horizon must be (n_samples, n_horizons), got {table.shape}")
        columns = [table[:, k] for k in range(table.shape[1])]
    else:
        columns = [np.asarray(c, dtype=np.float64).ravel() for c in per_horizon]
    if horizon_s is None:
        horizon_s = horizons_s(len(columns), period_s)
    if len(horizon_s) != len(columns):
        raise ValueError(f"{len(horizon_s)} horizons for {len(columns)} columns")
    by_window = overlap if not isinstance(per_horizon, list | tuple) else None
    stats = [mean_ci95(c, by_window) for c in columns]
    everything = np.concatenate(columns) if columns else np.zeros(0)
    overall = mean_ci95(everything)
    return {
        "horizon_s": [float(h) for h in horizon_s],
        "mean": [s[0] for s in stats],
        "ci95": [s[1] for s in stats],
        "n": [s[2] for s in stats],
        "overall": {"mean": overall[0], "ci95": overall[1], "n": overall[2]},
    }
