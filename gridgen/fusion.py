"""Evidential fusion over time: age the posterior, carry it along with the ego motion, combine.

Two frame modes (``grid.frame_mode``):
- ``vehicle``: axes follow the vehicle (x forward, y left), centred on the sensor; the previous
  posterior is warped by the relative SE(2) pose with nearest-cell sampling.
- ``world``: east/north axes, centre = sensor position snapped to whole cells; the previous
  posterior shifts by whole cells only (the paper's KITTI grids).
Cells entering the grid start unknown (m_O = m_F = 0).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from gridgen.config import GridConfig
from gridgen.dst import aging_factor, combine_cell


def sensor_heading(sensor_pose: np.ndarray) -> float:
    """Yaw of the sensor's x axis projected on the world's ground plane."""
    return math.atan2(sensor_pose[1, 0], sensor_pose[0, 0])


def snapped_centre(sensor_pose: np.ndarray, resolution_m: float) -> tuple[int, int]:
    """World-mode grid centre: the sensor's x, y rounded to whole cells (integer cell units)."""
    return (
        int(math.floor(sensor_pose[0, 3] / resolution_m + 0.5)),
        int(math.floor(sensor_pose[1, 3] / resolution_m + 0.5)),
    )


def world_centre(sensor_pose: np.ndarray, config: GridConfig) -> tuple[int, int]:
    """World-mode grid centre in whole cells: where the anchor (``grid.anchor_*``) lies in the world.

    The lattice of centres is the one the anchor sits on under the identity pose (multiples of the
    resolution from (anchor_x, anchor_y)), as the reference's lattice starts at its first GPS fix.
    """
    g = config.grid
    if g.anchor_x_m == 0.0 and g.anchor_y_m == 0.0:
        return snapped_centre(sensor_pose, g.resolution_m)
    anchor = np.asarray(sensor_pose, dtype=np.float64) @ np.array([g.anchor_x_m, g.anchor_y_m, 0.0, 1.0])
    pose = np.eye(4)
    pose[:2, 3] = (anchor[0] - g.anchor_x_m, anchor[1] - g.anchor_y_m)
    return snapped_centre(pose, g.resolution_m)


def grid_geometry(sensor_pose: np.ndarray, config: GridConfig) -> tuple[np.ndarray, np.ndarray]:
    """(grid_pose, grid_from_sensor): the grid frame in the world, and sensor → grid (4×4 each).

    The grid frame's origin is the corner shared by the four middle cells: the anchor, or half a cell
    below and right of it with ``grid.anchor_on_cell_centre``.
    """
    pose = np.asarray(sensor_pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"sensor_pose must be 4x4, got {pose.shape}")
    g = config.grid
    half = g.resolution_m / 2 if g.anchor_on_cell_centre else 0.0
    grid_pose = np.eye(4)
    if g.frame_mode == "vehicle":
        yaw = sensor_heading(pose)
        c, s = math.cos(yaw), math.sin(yaw)
        grid_pose[:2, :2] = [[c, -s], [s, c]]
        grid_pose[:3, 3] = pose[:3, 3]
        ox, oy = g.anchor_x_m - half, g.anchor_y_m - half
        if ox != 0.0 or oy != 0.0:
            grid_pose[0, 3] += c * ox - s * oy
            grid_pose[1, 3] += s * ox + c * oy
    else:
        res = g.resolution_m
        cx, cy = world_centre(pose, config)
        grid_pose[:3, 3] = (cx * res + g.anchor_x_m - half, cy * res + g.anchor_y_m - half, pose[2, 3])
    grid_from_sensor = np.linalg.inv(grid_pose) @ pose
    return grid_pose, grid_from_sensor


@numba.njit(cache=True, nogil=True)
def warp_and_age(
    src_o: np.ndarray,
    src_f: np.ndarray,
    cos_y: float,
    sin_y: float,
    tx: float,
    ty: float,
    resolution: float,
    factor: float,
    dst_o: np.ndarray,
    dst_f: np.ndarray,
) -> None:
    """dst(q) = factor · src(nearest cell of R·q + t): the previous grid seen from the new pose."""
    h, w = dst_o.shape
    # a row's source cells first, in a loop without branches or gathers that vectorises (the two
    # divisions dominate), then the gathers
    si = np.empty(w, dtype=np.int64)
    sj = np.empty(w, dtype=np.int64)
    for i in range(h):
        x = (i + 0.5 - h / 2.0) * resolution
        for j in range(w):
            y = (j + 0.5 - w / 2.0) * resolution
            px = cos_y * x - sin_y * y + tx
            py = sin_y * x + cos_y * y + ty
            si[j] = int(math.floor(px / resolution + h / 2.0))
            sj[j] = int(math.floor(py / resolution + w / 2.0))
        for j in range(w):
            a = si[j]
            b = sj[j]
            if 0 <= a < h and 0 <= b < w:
                dst_o[i, j] = min(factor * src_o[a, b], 1.0)
                dst_f[i, j] = min(factor * src_f[a, b], 1.0)
            else:
                dst_o[i, j] = 0.0
                dst_f[i, j] = 0.0


@numba.njit(cache=True, nogil=True)
def shift_and_age(
    src_o: np.ndarray,
    src_f: np.ndarray,
    di: int,
    dj: int,
    factor: float,
    dst_o: np.ndarray,
    dst_f: np.ndarray,
) -> None:
    """dst[i, j] = factor · src[i + di, j + dj]: a whole-cell move of the grid centre by (di, dj)."""
    h, w = dst_o.shape
    for i in range(h):
        si = i + di
        for j in range(w):
            sj = j + dj
            if 0 <= si < h and 0 <= sj < w:
                dst_o[i, j] = min(factor * src_o[si, sj], 1.0)
                dst_f[i, j] = min(factor * src_f[si, sj], 1.0)
            else:
                dst_o[i, j] = 0.0
                dst_f[i, j] = 0.0


@numba.njit(cache=True, nogil=True)
def combine_observed(
    m_o: np.ndarray, m_f: np.ndarray, labels: np.ndarray, z_o: np.ndarray, z_f: np.ndarray
) -> None:
    """Dempster-combine the measurement into the state where it says anything (label ≠ unknown).

    An unknown cell carries the vacuous mass, the identity of the rule, so it is skipped.
    """
    h, w = m_o.shape
    for i in range(h):
        for j in range(w):
            if labels[i, j] == 0:
                continue
            mo, mf, _ = combine_cell(
                np.float64(m_o[i, j]), np.float64(m_f[i, j]), np.float64(z_o[i, j]), np.float64(z_f[i, j])
            )
            m_o[i, j] = mo
            m_f[i, j] = mf


class EvidentialGrid:
    """The fused posterior (m_O, m_F) of a sequence of measurement grids in one frame mode."""

    def __init__(self, config: GridConfig) -> None:
        self.config = config
        size = config.grid.size
        self.m_o = np.zeros((size, size), dtype=np.float32)
        self.m_f = np.zeros((size, size), dtype=np.float32)
        self._scratch_o = np.zeros_like(self.m_o)
        self._scratch_f = np.zeros_like(self.m_f)
        self.t_ns: int | None = None
        self.grid_pose: np.ndarray | None = None
        self._centre: tuple[int, int] | None = None

    def reset(self) -> None:
        """Forget everything: the next update starts from the vacuous grid."""
        self.m_o[:] = 0.0
        self.m_f[:] = 0.0
        self.t_ns = None
        self.grid_pose = None
        self._centre = None

    def update(
        self,
        labels: np.ndarray,
        m_o_meas: np.ndarray,
        m_f_meas: np.ndarray,
        sensor_pose: np.ndarray,
        t_ns: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Age, move and combine one measurement; returns the posterior (m_O, m_F).

        The arrays are the grid's own buffers, valid until the next update: copy them to keep.
        """
        size = self.config.grid.size
        for name, grid in (("labels", labels), ("m_o_meas", m_o_meas), ("m_f_meas", m_f_meas)):
            if grid.shape != (size, size):
                raise ValueError(f"{name} must be {size}x{size}, got {grid.shape}")
        grid_pose, _ = grid_geometry(sensor_pose, self.config)
        if self.t_ns is not None:
            aging = self.config.aging
            factor = aging_factor(aging.alpha, (t_ns - self.t_ns) * 1e-9, aging.period_s)
            self._carry(grid_pose, sensor_pose, factor)
        combine_observed(
            self.m_o,
            self.m_f,
            np.ascontiguousarray(labels, dtype=np.uint8),
            np.ascontiguousarray(m_o_meas, dtype=np.float32),
            np.ascontiguousarray(m_f_meas, dtype=np.float32),
        )
        self.t_ns = int(t_ns)
        self.grid_pose = grid_pose
        if self.config.grid.frame_mode == "world":
            self._centre = world_centre(np.asarray(sensor_pose), self.config)
        return self.m_o, self.m_f

    def _carry(self, grid_pose: np.ndarray, sensor_pose: np.ndarray, factor: float) -> None:
        res = self.config.grid.resolution_m
        if self.config.grid.frame_mode == "world":
            cx, cy = world_centre(np.asarray(sensor_pose), self.config)
            shift_and_age(
                self.m_o,
                self.m_f,
                cx - self._centre[0],
                cy - self._centre[1],
                factor,
                self._scratch_o,
                self._scratch_f,
            )
        else:
            rel = np.linalg.inv(self.grid_pose) @ grid_pose
            warp_and_age(
                self.m_o,
                self.m_f,
                rel[0, 0],
                rel[1, 0],
                rel[0, 3],
                rel[1, 3],
                res,
                factor,
                self._scratch_o,
                self._scratch_f,
            )
        self.m_o, self._scratch_o = self._scratch_o, self.m_o
        self.m_f, self._scratch_f = self._scratch_f, self.m_f
