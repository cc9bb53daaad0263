"""Tiny shards and a tiny registered model for the pipelines tests (imported by test modules, not conftest).

Run as a script (``python tests/pipelines_fixtures.py fit ...``) it is the ``train-models`` CLI with the
test model registered, so subprocess tests can train, be killed and resume.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn

import models
from gridgen.config import GridConfig
from gridgen.shards import SHARD_BOX_DTYPE, ShardWriter

TINY = "_tiny_test_model"


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Tiny convolutions run far faster on one thread than on two contended ones."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def square_sequence(
    n_frames: int, size: int, seed: int, resolution_m: float = 1.0
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """m_O, m_F (n, size, size) of a 4 × 4-cell square moving one cell per frame, and its box per frame.

    Boxes follow the shard convention: cell (i, j) has its centre at x = (i + ½ − H/2)·res, y likewise.
    """
    rng = np.random.default_rng(seed)
    m_o = np.zeros((n_frames, size, size), np.float32)
    m_f = np.zeros((n_frames, size, size), np.float32)
    r0, c0 = rng.integers(4, size - 8, size=2)
    dr, dc = rng.choice([-1, 1], size=2)
    boxes = []
    for t in range(n_frames):
        r = int(4 + (r0 - 4 + dr * t) % (size - 12))
        c = int(4 + (c0 - 4 + dc * t) % (size - 12))
        m_f[t, 2 : size - 2, 2 : size - 2] = 0.9
        m_f[t, r : r + 4, c : c + 4] = 0.0
        m_o[t, r : r + 4, c : c + 4] = 0.95
        box = np.zeros(1, SHARD_BOX_DTYPE)
        box["track_id"] = seed
        box["category"] = b"Car"
        box["x"], box["y"] = (r + 2.0 - size / 2) * resolution_m, (c + 2.0 - size / 2) * resolution_m
        box["length"] = box["width"] = 4.0 * resolution_m
        box["speed_mps"] = 10.0
        box["moving"] = True
        boxes.append(box)
    return m_o, m_f, boxes


def write_shard(
    path: Path,
    log_name: str,
    n_frames: int = 30,
    *,
    size: int = 16,
    resolution_m: float = 1.0,
    frame_mode: str = "vehicle",
    seed: int = 0,
    settings: dict[str, object] | None = None,
) -> Path:
    """Write one synthetic shard with a moving square and its box (``settings``: more grid overrides)."""
    config = GridConfig().with_overrides(
        {
            "grid.size": size,
            "grid.resolution_m": resolution_m,
            "grid.frame_mode": frame_mode,
            **(settings or {}),
        }
    )
    m_o, m_f, boxes = square_sequence(n_frames, size, seed, resolution_m)
    with ShardWriter(path, config, log_name=log_name, source_format="synthetic", source_path="test") as w:
        for t in range(n_frames):
            w.append(m_o[t], m_f[t], t * 100_000_000, np.eye(4), boxes=boxes[t])
    return path


def write_dataset(root: Path, n_logs: int = 4, n_frames: int = 30, size: int = 16) -> Path:
    """``n_logs`` shards named like KITTI drives (0005 = val, 0015 = test in the paper's split)."""
    drives = ["0001", "0005", "0015", "0002", "0009", "0011", "0013", "0014", "0091"][:n_logs]
    for k, drive in enumerate(drives):
        name = f"2011_09_26_drive_{drive}_sync"
        write_shard(root / f"{name}.h5", name, n_frames, size=size, seed=k)
    return root


class TinyPredictor(nn.Module):
    """A one-layer recurrent conv predictor following the model contract (errors like PredNet's E_l)."""

    def __init__(
        self, channels: int = 4, delay_s: float = 0.0, nan_after: int = -1, nan_in_eval: bool = False
    ) -> None:
        super().__init__()
        self.nan_in_eval = nan_in_eval
        self.channels = channels
        self.inp = nn.Conv2d(2 + channels, channels, 3, padding=1)
        self.out = nn.Conv2d(channels, 2, 3, padding=1)
        self.delay_s = delay_s
        self.nan_after = nan_after
        self.calls = 0

    def forward(self, frames: torch.Tensor, n_context: int, return_errors: bool = False):
        b, t_len, _, h, w = frames.shape
        state = frames.new_zeros(b, self.channels, h, w)
        preds, errors = [], []
        for t in range(t_len):
            pred = torch.sigmoid(self.out(state))
            x = frames[:, t] if t < n_context else pred
            e = torch.cat([torch.relu(x - pred), torch.relu(pred - x)], 1).mean(dim=(1, 2, 3))
            errors.append(torch.stack([e, 0.1 * e], -1))
            preds.append(pred)
            state = torch.tanh(self.inp(torch.cat([x, state], 1)))
        if self.delay_s:
            time.sleep(self.delay_s)
        out, err = torch.stack(preds, 1), torch.stack(errors, 1)
        if self.training:
            self.calls += 1
            if 0 <= self.nan_after < self.calls:
                out, err = out * float("nan"), err * float("nan")
        elif self.nan_in_eval:
            out, err = out * float("nan"), err * float("nan")
        return (out, err) if return_errors else out


class TinyBaseline(TinyPredictor):
    """The same network without ``return_errors`` (stands for the non-PredNet baselines)."""

    def forward(self, frames: torch.Tensor, n_context: int):  # type: ignore[override]
        return super().forward(frames, n_context)


class Oracle(nn.Module):
    """Breaks the contract on purpose: returns the true frames, so every metric must be perfect."""

    def __init__(self) -> None:
        super().__init__()
        self.unused = nn.Parameter(torch.zeros(1))

    def forward(self, frames: torch.Tensor, n_context: int) -> torch.Tensor:
        return frames.clone()


def _tiny_test_model(**kw) -> nn.Module:
    return TinyPredictor(**kw)


def _tiny_test_baseline(**kw) -> nn.Module:
    return TinyBaseline(**kw)


def _oracle_test_model() -> nn.Module:
    return Oracle()


TEST_BUILDERS = (_tiny_test_model, _tiny_test_baseline, _oracle_test_model)
TEST_FACTS = {"_tiny_test_model": {"error_mode": True}}  # what the registry knows about each


def register_test_models() -> None:
    """Add the test models to the registry (idempotent)."""
    for builder in TEST_BUILDERS:
        if builder.__name__ not in models.names():
            models.register_model(**TEST_FACTS.get(builder.__name__, {}))(builder)


def unregister_test_models() -> None:
    """Take them out again, so tests parametrised over ``models.names()`` never see them."""
    for builder in TEST_BUILDERS:
        models.unregister_model(builder.__name__)


@pytest.fixture(autouse=True, scope="module")
def registered_test_models():
    """The test models exist while a pipelines test module runs (registered at run time, not import)."""
    register_test_models()
    yield
    unregister_test_models()


if __name__ == "__main__":
    from pipelines.cli import app

    register_test_models()
    sys.argv[0] = "train-models"
    app()


CPU_STYLE_RUN = {"n_context": 5, "window": 8, "pool": 2, "crop": 0}
"""The window settings of the tiny checkpoints the stream and reader tests run (grids pooled 2×)."""


def save_tiny_prednet(
    path: Path,
    config: dict | None = None,
    model_kwargs: dict | None = None,
    jitter: float = 0.0,
    seed: int = 0,
) -> Path:
    """A checkpoint of the tiny test PredNet (``test_models.TINY_PREDNET`` unless ``model_kwargs``) at
    ``path``, with ``config``'s window settings: what the stream, export and reader tests run a model
    from. ``jitter`` perturbs its weights so that its predictions move."""
    from test_models import TINY_PREDNET

    from models.layers import GATE_ORDER

    kwargs = model_kwargs or TINY_PREDNET
    torch.manual_seed(seed)
    model = models.build("prednet", **kwargs)
    if jitter:
        with torch.no_grad():
            for p in model.parameters():
                p.add_(jitter * torch.randn_like(p))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "model_name": "prednet",
            "model_kwargs": kwargs,
            "model": model.state_dict(),
            "gate_order": GATE_ORDER,
            "config": config or CPU_STYLE_RUN,
        },
        path,
    )
    return path
