"""Predicted grids written as a shard, for logs with no ground-truth future to compare against.

Frame layout of the output shard: windows start at input frames s = 0, stride, 2·stride, … while the
window's ``n_context`` frames lie in the log. For each window the model sees frames s … s + n_context − 1
and extrapolates ``horizon`` frames; output frame k·horizon + j is window k's prediction j + 1 steps past
its last context frame, i.e. of input frame s + n_context + j (which may lie beyond the log's end). With
the default stride = horizon the windows tile the log and consecutive output blocks cover consecutive input
frames; stride = 1 gives a rolling prediction from every start.

Predicted masses are clipped to [0, 1] and stored like any shard: quantised to uint8 with m_F lowered
where m_O + m_F would exceed 1. Each output frame keeps the timestamp and pose of the input frame it
predicts; past the end of the log the timestamp is extrapolated at the log's median frame period and the
pose is the log's last. The shard's attributes say it is a prediction (``prediction = True``) and name
the model, its checkpoint, n_context, horizon, stride, and the arrays ``window_starts`` and
``source_frame`` (the input frame of every output frame).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from gridgen.errors import UsageError
from gridgen.shards import Shard, ShardWriter
from pipelines.checkpoint import load_trained, resolve_device


def window_starts(n_frames: int, n_context: int, stride: int) -> np.ndarray:
    """Start frames of the windows whose context lies inside a log of ``n_frames``."""
    return np.arange(0, n_frames - n_context + 1, stride, dtype=np.int64)


@torch.no_grad()
def rollout(model: torch.nn.Module, context: torch.Tensor, horizon: int) -> torch.Tensor:
    """(B, n_context, 2, H, W) → (B, horizon, 2, H, W): the model's extrapolation past the context.

    The frames after the context are zeros: by the model contract they are never read.
    """
    b, n_context = context.shape[:2]
    padded = torch.cat([context, context.new_zeros(b, horizon, *context.shape[2:])], 1)
    return model(padded, n_context)[:, n_context:]


def predict_shard(
    checkpoint: str | Path,
    input: str | Path,
    out: str | Path,
    *,
    n_context: int | None = None,
    horizon: int | None = None,
    stride: int | None = None,
    device: str = "auto",
    batch_size: int = 4,
) -> Path:
    """Write ``out``: the predictions of the model in ``checkpoint`` for shard ``input`` (layout above)."""
    blocked = next((p for p in Path(out).parents if p.is_file()), None)
    if blocked is not None:
        raise UsageError(f"--out {out}: {blocked} is a file, not a folder")
    model, info = load_trained(checkpoint)
    dev = resolve_device(device)
    model.to(dev)
    trained = info.get("config", {})
    n_context = n_context or int(trained.get("n_context", 5))
    horizon = horizon or int(trained.get("window", 20)) - n_context
    stride = stride or horizon
    if min(n_context, horizon, stride, batch_size) < 1:
        raise UsageError("n_context, horizon, stride and batch_size must be >= 1")
    source = Shard(input)
    n = len(source)
    if n < n_context:
        raise UsageError(f"{input}: {n} frames, fewer than n_context = {n_context}")
    starts = window_starts(n, n_context, stride)
    targets = (starts[:, None] + n_context + np.arange(horizon)[None, :]).reshape(-1)
    times, poses = _times_and_poses(source, targets)
    attrs = {
        "prediction": True,
        "prediction_model": info["model_name"],
        "prediction_checkpoint": str(Path(info["path"]).resolve()),
        "prediction_n_context": n_context,
        "prediction_horizon": horizon,
        "prediction_stride": stride,
        "window_starts": starts,
        "source_frame": targets,
    }
    frame = 0
    with ShardWriter(
        out,
        source.config,
        log_name=source.log_name,
        source_format="prediction",
        source_path=str(Path(input).resolve()),
        attrs=attrs,
    ) as writer:
        for first in range(0, len(starts), batch_size):
            chunk = starts[first : first + batch_size]
            context = torch.from_numpy(np.stack([source.grids(s, s + n_context) for s in chunk])).to(dev)
            predicted = rollout(model, context, horizon).float().clamp(0, 1).cpu().numpy()
            for grids in predicted:
                for m in grids:
                    writer.append(m[0], m[1], int(times[frame]), poses[frame])
                    frame += 1
    source.close()
    return Path(out)


def _times_and_poses(source: Shard, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps and poses of input frames, extrapolated past the end of the log."""
    t, poses = source.timestamps_ns, source.poses
    n = len(t)
    period = int(np.median(np.diff(t))) if n > 1 else 100_000_000
    inside = np.minimum(frames, n - 1)
    times = t[inside] + (frames - inside) * period
    return times.astype(np.int64), poses[inside]
