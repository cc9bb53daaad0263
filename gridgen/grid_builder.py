"""The stable entry point from sweeps to fused grids: one ``Frame`` in, one ``GridStep`` out."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gridgen.config import GridConfig
from gridgen.frame import Frame
from gridgen.fusion import EvidentialGrid, grid_geometry
from gridgen.measure import MeasurementBuilder


@dataclass
class GridStep:
    """One fused grid: masses, the sweep's measurement labels and where the grid lies in the world."""

    t_ns: int
    m_o: np.ndarray  # (H, W) float32
    m_f: np.ndarray  # (H, W) float32
    labels: np.ndarray  # (H, W) uint8: 0 unknown, 1 occupied, 2 free, 3 ego
    grid_pose: np.ndarray  # (4, 4) float64, grid frame in the log's world frame


class GridBuilder:
    """Measurement grid + evidential fusion for a sequence of sweeps, buffers allocated once."""

    def __init__(self, config: GridConfig) -> None:
        self.config = config
        self.measure = MeasurementBuilder(config)
        self.grid = EvidentialGrid(config)

    def reset(self) -> None:
        """Start a new sequence (e.g. a new log or after a gap)."""
        self.grid.reset()

    def step(self, frame: Frame) -> GridStep:
        """Fuse one sweep; the returned arrays are copies the caller may keep."""
        grid_pose, grid_from_sensor = grid_geometry(frame.sensor_pose, self.config)
        labels, z_o, z_f = self.measure(frame.points, grid_from_sensor)
        m_o, m_f = self.grid.update(labels, z_o, z_f, frame.sensor_pose, frame.t_ns)
        return GridStep(
            t_ns=int(frame.t_ns), m_o=m_o.copy(), m_f=m_f.copy(), labels=labels.copy(), grid_pose=grid_pose
        )
