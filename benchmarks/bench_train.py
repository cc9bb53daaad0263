"""Training throughput: windows/s of the data loader (0 vs 2 workers), samples/s per model, loader share.

    python benchmarks/bench_train.py [--size 128] [--steps 3] [--models prednet,prednet_taa]

Synthetic 128 × 128 shards (moving squares) are written to a temporary folder. Every model is built with
the ``--preset quick`` arguments (``models.info(name).presets``) and timed on one optimiser step of
each stage's loss (batch 1, 20 frames, float32 on the CPU). The loader share is the time a training loop
with 2 workers spends waiting for its next batch, over the loop's total time (target < 5 %).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

import models
from gridgen.config import GridConfig
from gridgen.shards import ShardWriter
from pipelines.config import TrainConfig
from pipelines.data import GridSequences, collate_windows
from pipelines.train import build_model, has_error_mode, stage_loss


def write_shards(root: Path, size: int, n_logs: int = 3, n_frames: int = 120) -> Path:
    """Shards of a few moving squares over free space, ``n_logs`` logs of ``n_frames``."""
    config = GridConfig().with_overrides({"grid.size": size})
    rng = np.random.default_rng(0)
    for k in range(n_logs):
        pos = rng.uniform(8, size - 16, size=(6, 2))
        vel = rng.uniform(-1.5, 1.5, size=(6, 2))
        with ShardWriter(
            root / f"log{k}.h5", config, log_name=f"log{k}", source_format="synthetic", source_path="bench"
        ) as writer:
            for t in range(n_frames):
                m_o = np.zeros((size, size), np.float32)
                m_f = np.full((size, size), 0.8, np.float32)
                for r, c in (pos + t * vel) % (size - 8):
                    m_o[int(r) : int(r) + 6, int(c) : int(c) + 4] = 0.95
                    m_f[int(r) : int(r) + 6, int(c) : int(c) + 4] = 0.0
                writer.append(m_o, m_f, t * 100_000_000, np.eye(4))
    return root


def loader_rate(dataset: GridSequences, workers: int, n: int) -> float:
    """Windows per second delivered by a DataLoader with ``workers`` processes (batch 1)."""
    loader = DataLoader(
        dataset, batch_size=1, sampler=list(range(n)), num_workers=workers, collate_fn=collate_windows
    )
    start = time.perf_counter()
    count = sum(len(b["frames"]) for b in loader)
    return count / (time.perf_counter() - start)


def step_time(name: str, dataset: GridSequences, stage: str, steps: int) -> tuple[float, int]:
    """Mean seconds per optimiser step of ``stage`` (after one warm-up step) and the parameter count."""
    size = int(dataset.grid["grid_size"])
    model, _ = build_model(name, models.info(name).preset_kwargs("quick"), size)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    config = TrainConfig(model=name)
    frames = dataset[0]["frames"][None]
    errors = has_error_mode(name)
    times = []
    for _ in range(steps + 1):
        start = time.perf_counter()
        loss = stage_loss(model, frames, stage, config, errors)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - start)
    return float(np.mean(times[1:])), sum(p.numel() for p in model.parameters())


def loader_share(name: str, dataset: GridSequences, steps: int) -> float:
    """Fraction of a 2-worker training loop's time spent waiting for batches."""
    size = int(dataset.grid["grid_size"])
    model, _ = build_model(name, models.info(name).preset_kwargs("quick"), size)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    config = TrainConfig(model=name)
    errors = has_error_mode(name)
    loader = DataLoader(
        dataset, batch_size=1, sampler=list(range(steps + 1)), num_workers=2, collate_fn=collate_windows
    )
    it = iter(loader)
    next(it)  # workers started
    wait = total = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        batch = next(it)
        t1 = time.perf_counter()
        loss = stage_loss(model, batch["frames"], "t+1", config, errors)
        opt.zero_grad()
        loss.backward()
        opt.step()
        wait += t1 - t0
        total += time.perf_counter() - t0
    return wait / total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--windows", type=int, default=200, help="windows read per loader measurement")
    parser.add_argument("--models", default=",".join(models.names(baselines=False)))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        dataset = GridSequences(write_shards(Path(tmp), args.size), window=20, split="all", stride=1)
        n = min(args.windows, len(dataset))
        r0, r2 = loader_rate(dataset, 0, n), loader_rate(dataset, 2, n)
        print(
            f"data loader, {args.size}x{args.size}, 20-frame windows: 0 workers {r0:.1f} windows/s, "
            f"2 workers {r2:.1f} windows/s (x{r2 / r0:.2f})"
        )
        print(f"\n{'model':<14}{'params':>10}{'t+1 samples/s':>16}{'t+5 samples/s':>16}")
        names = [m for m in args.models.split(",") if m]
        for name in names:
            t1, params = step_time(name, dataset, "t+1", args.steps)
            t5, _ = step_time(name, dataset, "t+5", args.steps)
            print(f"{name:<14}{params:>10,}{1 / t1:>16.3f}{1 / t5:>16.3f}")
        probe = "prednet" if "prednet" in names else names[0]
        share = loader_share(probe, dataset, max(args.steps, 4))
        print(f"\nloader share of the step time ({probe}, 2 workers): {100 * share:.2f} % (target < 5 %)")


if __name__ == "__main__":
    main()
