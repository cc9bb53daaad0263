"""Dempster-Shafer algebra on the frame {F, O}: combination, information aging, pignistic probability.

A cell holds two masses, m_O and m_F; the rest, m_Θ = 1 − m_O − m_F, is ignorance. The kernels work
in place on float32 grids so that fusing one sweep allocates nothing.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np

# Below this normaliser 1 − K, Dempster's rule is undefined (total conflict): the cell takes the
# new measurement, the only evidence that is not contradicted by itself.
TOTAL_CONFLICT_EPS = 1e-9


@numba.njit(cache=True, nogil=True, inline="always")
def combine_cell(mo_p: float, mf_p: float, mo_z: float, mf_z: float) -> tuple[float, float, float]:
    """Dempster's rule for one cell: (m_O, m_F, K) of prior ⊕ measurement."""
    mt_p = 1.0 - mo_p - mf_p
    mt_z = 1.0 - mo_z - mf_z
    k = mf_p * mo_z + mo_p * mf_z
    norm = 1.0 - k
    if norm < TOTAL_CONFLICT_EPS:
        return mo_z, mf_z, k
    mo = (mo_p * mt_z + mt_p * mo_z + mo_p * mo_z) / norm
    mf = (mf_p * mt_z + mt_p * mf_z + mf_p * mf_z) / norm
    return mo, mf, k


@numba.njit(cache=True, nogil=True)
def combine_into(
    m_o: np.ndarray,
    m_f: np.ndarray,
    z_o: np.ndarray,
    z_f: np.ndarray,
    conflict: np.ndarray,
    want_conflict: bool,
) -> None:
    """Fuse measurement masses (z_o, z_f) into the state (m_o, m_f) in place; K into ``conflict``."""
    h, w = m_o.shape
    for i in range(h):
        for j in range(w):
            mo, mf, k = combine_cell(
                np.float64(m_o[i, j]), np.float64(m_f[i, j]), np.float64(z_o[i, j]), np.float64(z_f[i, j])
            )
            m_o[i, j] = mo
            m_f[i, j] = mf
            if want_conflict:
                conflict[i, j] = k


@numba.njit(cache=True, nogil=True)
def age_into(m_o: np.ndarray, m_f: np.ndarray, factor: float) -> None:
    """Information aging in place: both masses × ``factor`` (the paper's min(α·m, 1) for α ≤ 1)."""
    h, w = m_o.shape
    for i in range(h):
        for j in range(w):
            m_o[i, j] = min(factor * m_o[i, j], 1.0)
            m_f[i, j] = min(factor * m_f[i, j], 1.0)


def combine(
    m_o: np.ndarray, m_f: np.ndarray, z_o: np.ndarray, z_f: np.ndarray, return_conflict: bool = False
):
    """Dempster combination of two mass grids, normalised by 1 − K; returns (m_O, m_F[, K]) as new arrays."""
    out_o = np.array(m_o, dtype=np.float32, copy=True)
    out_f = np.array(m_f, dtype=np.float32, copy=True)
    z_o = np.ascontiguousarray(z_o, dtype=np.float32)
    z_f = np.ascontiguousarray(z_f, dtype=np.float32)
    if out_o.shape != z_o.shape or out_f.shape != out_o.shape or z_f.shape != out_o.shape:
        raise ValueError("combine: all four mass grids must have the same shape")
    squeeze = out_o.ndim == 1
    if out_o.ndim == 0 or squeeze:
        out_o, out_f, z_o, z_f = (a.reshape(1, -1) for a in (out_o, out_f, z_o, z_f))
    conflict = np.zeros(out_o.shape if return_conflict else (1, 1), dtype=np.float32)
    combine_into(out_o, out_f, z_o, z_f, conflict, return_conflict)
    shape = np.shape(m_o)
    results = [out_o.reshape(shape), out_f.reshape(shape)]
    if return_conflict:
        results.append(conflict.reshape(shape))
    return tuple(results)


def aging_factor(alpha: float, dt_s: float, period_s: float = 0.1) -> float:
    """The discount α^(Δt/period) for a gap of ``dt_s`` seconds between sweeps."""
    if dt_s < 0:
        raise ValueError(f"aging: time went backwards by {-dt_s:.6f} s")
    if alpha == 0.0:
        return 0.0 if dt_s > 0 else 1.0
    return float(alpha ** (dt_s / period_s))


def age(m_o: np.ndarray, m_f: np.ndarray, alpha: float, dt_s: float, period_s: float = 0.1):
    """Aged copies of (m_O, m_F): both × α^(Δt/period)."""
    out_o = np.array(m_o, dtype=np.float32, copy=True, ndmin=2)
    out_f = np.array(m_f, dtype=np.float32, copy=True, ndmin=2)
    age_into(out_o, out_f, aging_factor(alpha, dt_s, period_s))
    return out_o.reshape(np.shape(m_o)), out_f.reshape(np.shape(m_f))


OCCUPIED_THRESHOLD = 0.85
"""Cells with pignistic P at least this are occupied (Image Similarity, MOBBM, shard summaries)."""
FREE_THRESHOLD = 0.20
"""Cells with P below this are free; in between, unknown."""

LATTICE = 510  # P of uint8 masses is (255 + u_O − u_F) / 510: a multiple of 1/510
_SNAP = 1e-4  # in units of 1/510: float32 rounding of u/255 moves P by less than 3e-5 of them


def pignistic_of_masses(masses: Any) -> np.ndarray:
    """P = m_O + ½(1 − m_O − m_F) for (…, 2, H, W) masses (channel 0 = m_O, 1 = m_F), as float64: the one
    classification-grade pignistic (metrics, shard summaries).

    uint8 masses (the shards' storage, value / 255) give P = (255 + u_O − u_F) / 510 exactly. Float
    masses within float rounding of that lattice (the shards' masses after ``dequantize_masses``, or a
    prediction that repeats them) snap to the same values, so a ground truth is classified exactly — P =
    0.2 is unknown, not free — whichever way it was read, and a perfect prediction scores exactly 0.
    Values farther than 2e-7 from a lattice point are left as they are.
    """
    raw = np.asarray(masses)
    if raw.ndim < 3 or raw.shape[-3] != 2:
        raise ValueError(f"masses must have shape (..., 2, H, W), got {raw.shape}")
    if raw.dtype == np.uint8:
        u = raw.astype(np.int32)
        return (255 + u[..., 0, :, :] - u[..., 1, :, :]) / float(LATTICE)
    m = raw.astype(np.float64, copy=False)
    m_o, m_f = m[..., 0, :, :], m[..., 1, :, :]
    p = m_o + 0.5 * (1.0 - m_o - m_f)
    scaled = p * LATTICE
    nearest = np.rint(scaled)
    return np.where(np.abs(scaled - nearest) < _SNAP, nearest / LATTICE, p)


def pignistic(m_o: np.ndarray, m_f: np.ndarray) -> np.ndarray:
    """Pignistic probability of occupancy, P(O) = m_O + ½·m_Θ (float32)."""
    m_o = np.asarray(m_o, dtype=np.float32)
    m_f = np.asarray(m_f, dtype=np.float32)
    return (m_o + np.float32(0.5) * (np.float32(1.0) - m_o - m_f)).astype(np.float32)
