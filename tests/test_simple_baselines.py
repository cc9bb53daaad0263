"""The non-learned baselines: persistence, ego_persistence (against the grid fusion's own warp) and flow."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import models
from gridgen.fusion import warp_and_age
from models.baselines import EgoPersistence, OpticalFlow, warp_nearest


def moving_square(steps: int = 8, size: int = 32, velocity: tuple[int, int] = (1, 2)) -> torch.Tensor:
    """(1, T, 2, size, size): a 6 × 6 occupied square moving by ``velocity`` cells a frame over free space."""
    frames = torch.zeros(1, steps, 2, size, size)
    frames[:, :, 1] = 0.9
    for t in range(steps):
        i, j = 6 + velocity[0] * t, 4 + velocity[1] * t
        frames[0, t, 0, i : i + 6, j : j + 6] = 0.95
        frames[0, t, 1, i : i + 6, j : j + 6] = 0.0
    return frames


def test_baselines_are_registered_as_such():
    assert models.names(baselines=True) == ["ego_persistence", "flow", "persistence"]
    assert models.info("ego_persistence").uses_poses and not models.info("persistence").uses_poses
    assert all(not any(True for _ in models.build(n).parameters()) for n in models.names(baselines=True))


def test_persistence_holds_the_last_context_frame():
    frames = moving_square()
    out = models.build("persistence")(frames, 3)
    assert torch.equal(out[:, 0], torch.zeros_like(frames[:, 0]))
    assert torch.equal(out[:, 1:4], frames[:, :3])
    assert all(torch.equal(out[:, t], frames[:, 2]) for t in range(3, 8))


def test_ego_persistence_is_the_fusion_warp_of_the_last_context_frame():
    rng = np.random.default_rng(0)
    size, res = 24, 0.5
    m_o = rng.uniform(0, 1, (size, size)).astype(np.float32)
    m_f = (rng.uniform(0, 1, (size, size)) * (1 - m_o)).astype(np.float32)
    frames = torch.from_numpy(np.stack([m_o, m_f]))[None, None].repeat(1, 4, 1, 1, 1)
    yaw, tx, ty = 0.3, 1.7, -0.6
    poses = torch.eye(4, dtype=torch.float64).repeat(1, 4, 1, 1)
    poses[0, 3, :2, :2] = torch.tensor([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    poses[0, 3, 0, 3], poses[0, 3, 1, 3] = tx, ty
    out = EgoPersistence()(frames, 3, poses=poses, resolution_m=res)
    expected_o, expected_f = np.empty_like(m_o), np.empty_like(m_f)
    warp_and_age(m_o, m_f, np.cos(yaw), np.sin(yaw), tx, ty, res, 1.0, expected_o, expected_f)
    assert np.array_equal(out[0, 3, 0].numpy(), expected_o) and np.array_equal(
        out[0, 3, 1].numpy(), expected_f
    )
    assert torch.equal(out[:, 1:3], frames[:, :2]), "context frames do not move between equal poses"


def test_warp_nearest_moves_whole_cells_and_leaves_unknown_behind():
    grid = torch.arange(16.0).view(1, 1, 4, 4)
    rel = torch.eye(4, dtype=torch.float64)[None]
    rel[0, 0, 3] = 1.0  # the new grid sits one cell further along x
    out = warp_nearest(grid, rel, 1.0)
    assert torch.equal(out[0, 0, :3], grid[0, 0, 1:]) and torch.equal(out[0, 0, 3], torch.zeros(4))


def test_ego_persistence_checks_its_poses():
    with pytest.raises(ValueError, match="poses must be"):
        EgoPersistence()(moving_square(), 3, poses=torch.zeros(1, 2, 4, 4), resolution_m=1.0)


def test_flow_follows_a_moving_square():
    frames = moving_square(steps=10, size=48, velocity=(1, 1))
    out = OpticalFlow()(frames, 5)
    occupied = out[0, :, 0] > 0.5

    def centre(mask: torch.Tensor) -> np.ndarray:
        return np.argwhere(mask.numpy()).mean(axis=0)

    for t in (5, 7, 9):
        truth = centre(frames[0, t, 0] > 0.5)
        assert np.abs(centre(occupied[t]) - truth).max() < 1.0, f"frame {t}"
        persistence = centre(frames[0, 4, 0] > 0.5)
        assert np.abs(persistence - truth).max() >= t - 4
    assert torch.equal(out[:, 1:5], frames[:, :4])


def test_flow_of_a_still_scene_is_persistence():
    frames = moving_square(velocity=(0, 0))
    assert torch.equal(OpticalFlow()(frames, 4)[:, 4:], frames[:, 3:4].expand(-1, 4, -1, -1, -1))
