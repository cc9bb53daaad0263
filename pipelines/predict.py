"""Predicted grids written as a shard, for logs with no ground-truth future to compare against.

Frame layout of the output shard: windows start at input frames s = 0, stride, 2·stride, … while the
window's ``n_context`` frames lie in the log. For each window the model sees frames s … s + n_context − 1
and extrapolates ``horizon`` frames; output frame k·horizon + j is window k's prediction j + 1 steps past
its last context frame, i.e. of input frame s + n_context + j (which may lie beyond the log's end). With
the default stride = horizon the windows tile the log and consecutive output blocks cover consecutive input
frames; stride = 1 gives a rolling prediction from every start.

With ``online`` (``train-models predict --online``) the model instead carries its state over the whole log,
one grid at a time, as ``gridgen stream`` runs it on a live sensor: teacher forced over frames 0 … t, and at
every frame t a rollout of ``horizon`` frames from the state it reached (``models.stepping.carry``). Output
frame t·horizon + j is then the prediction of input frame t + 1 + j made after frame t; ``window_starts`` is
0 for every rollout (each context starts at the log's first frame) and ``context_ends`` is t. ``n_context``
and ``stride`` do not apply.
The online step runs on the path ``models.fast_path.choose_path`` picks (by default compiled when a C++
compiler is there, bfloat16 only where the hardware has it), reported to ``on_path`` once it is warmed up.

Either way the model sees a shard's grids as it saw them in training (``pipelines.data.model_masses``: the
run's ``pool``, then its ``crop``), and the output shard's grid is that one (its size and cell size).
Predicted masses are clipped to [0, 1] and stored like any shard: quantised to uint8 with m_F lowered
where m_O + m_F would exceed 1. Each output frame keeps the timestamp and pose of the input frame it
predicts; past the end of the log the timestamp is extrapolated at the log's median frame period and the
pose is the log's last. The shard's attributes say it is a prediction (``prediction = True``) and name
the model, its checkpoint, n_context, horizon, stride, and the arrays ``window_starts`` and
``source_frame`` (the input frame of every output frame).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

import models
from gridgen.config import GridConfig
from gridgen.errors import UsageError
from gridgen.shards import DIGEST_ATTR, Shard, ShardWriter, dequantize_masses, open_verified
from models.compiled import CompiledStepper, CompileFailed
from models.ego import ego_motion
from models.fast_path import PRECISIONS, StepPath, choose_path, use_cache_dir
from models.stepping import (
    AutocastStepper,
    Stepper,
    carry,
    motion_condition,
    predict_ahead,
    reads_future_poses,
)
from pipelines.checkpoint import check_grid_fits, load_trained, resolve_device
from pipelines.data import model_masses, motion_inputs
from pipelines.memory import check_horizon_fits, window_bytes


def window_starts(n_frames: int, n_context: int, stride: int) -> np.ndarray:
    """Start frames of the windows whose context lies inside a log of ``n_frames``."""
    return np.arange(0, n_frames - n_context + 1, stride, dtype=np.int64)


@torch.no_grad()
def rollout(
    model: torch.nn.Module, context: torch.Tensor, horizon: int, **motion: torch.Tensor
) -> torch.Tensor:
    """(B, n_context, 2, H, W) → (B, horizon, 2, H, W): the model's extrapolation past the context.

    The frames after the context are zeros: by the model contract they are never read. ``motion``: the
    window's ``ego_motion`` (B, n_context + horizon, 3) for a model built with a ``condition``.
    """
    b, n_context = context.shape[:2]
    padded = torch.cat([context, context.new_zeros(b, horizon, *context.shape[2:])], 1)
    return model(padded, n_context, **motion)[:, n_context:]


class OnlinePredictor:
    """A model run one grid at a time over a log: ``predictor(masses)`` takes in the next grid (a shard's
    uint8 (2, H, W) masses, pooled and cropped as in training) and returns the next ``horizon`` grids,
    (horizon, 2, h, w) float32 clipped to [0, 1], predicted from the state carried over every grid so far.

    ``path`` (``models.fast_path.choose_path``; None: eager float32) says how the steps run: in bfloat16 the
    model's steps run under autocast (``models.stepping.AutocastStepper``); compiled they run through
    ``models.compiled``, after ``warm_up`` has compiled them (a compile the default chose that fails there
    falls back to eager, noted in ``path``). A model built
    with ``condition="ego_past"`` also takes each grid's pose (4 × 4, in the world), from which it gets the
    ego motion since the grid before, at the model grid's ``resolution_m``; one built with ``"ego_plan"``
    is refused (a live log has no plan of the next steps).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        name: str,
        horizon: int,
        *,
        pool: int = 1,
        crop: int = 0,
        device: torch.device | str = "cpu",
        path: StepPath | None = None,
        resolution_m: float = 1.0,
    ) -> None:
        if horizon < 1:
            raise UsageError(f"horizon must be >= 1, got {horizon}")
        if name in models.names() and models.info(name).uses_poses:
            raise UsageError(reads_future_poses(name))
        self.condition = motion_condition(model)
        if self.condition == "ego_plan":
            raise UsageError(
                f"model {name} was built with condition='ego_plan': it needs the planned ego motion of every "
                "step it predicts, which an online log does not have (score it with `train-models evaluate`)"
            )
        self.resolution_m = resolution_m
        self.pose: np.ndarray | None = None
        if not isinstance(model, Stepper):
            raise UsageError(f"model {name} has no step API (begin/step), so it cannot predict online")
        self.model, self.name, self.horizon = model.eval(), name, horizon
        self.pool, self.crop = pool, crop
        self.device = torch.device(device)
        self.path = path or choose_path(self.device, compile=False, precision="fp32")
        self.stepper: Stepper = AutocastStepper(model, self.device.type) if self.path.bf16 else model
        if self.path.compiled:
            use_cache_dir()  # before the first compile: Inductor reads it then
            self.stepper = CompiledStepper(self.stepper)
        self.state: Any = None

    @classmethod
    def for_grid(
        cls,
        model: torch.nn.Module,
        info: dict[str, Any],
        horizon: int,
        config: GridConfig,
        *,
        device: torch.device | str = "cpu",
        path: StepPath | None = None,
    ) -> OnlinePredictor:
        """The predictor of a loaded checkpoint (``load_trained``'s model and info) for grids of ``config``:
        the run's pool and crop, and the cell size of the grid they make (for the ego motion)."""
        _, _, pool, crop = run_settings(info)
        resolution_m = float(model_grid_config(config, pool, crop).grid.resolution_m)
        return cls(
            model.to(device),
            info["model_name"],
            horizon,
            pool=pool,
            crop=crop,
            device=device,
            path=path,
            resolution_m=resolution_m,
        )

    def warm_up(self, size: int) -> None:
        """Run the model on zero grids of a ``size``² shard before the first real one (with ``compile``:
        compile it), so that no frame's timing holds that work; a model that cannot take these grids, or
        a compile that fails, is refused in one line."""
        like = self.grid(np.zeros((2, size, size), np.uint8))
        try:
            if isinstance(self.stepper, CompiledStepper):
                self.stepper.warm_up(like, self.horizon)
            else:
                still = [torch.zeros(1, 3, device=self.device)] * 2 if self.condition != "none" else None
                with torch.inference_mode():
                    for _ in carry(self.stepper, [like] * 2, 2, still):
                        pass
        except CompileFailed as exc:
            if not self.path.auto_compile:
                raise UsageError(f"--compile: model {self.name}: {exc}") from None
            self.path = self.path.as_eager(str(exc))  # the default tried; eager is the fallback
            self.stepper = self.stepper.model
            self.warm_up(size)
        except ValueError as exc:
            first = str(exc).strip().splitlines()[0]
            raise UsageError(f"model {self.name} cannot take these {size}² grids ({first})") from None

    def grid(self, masses: np.ndarray) -> torch.Tensor:
        """(2, H, W) uint8 shard masses → the (1, 2, h, w) model input."""
        grid = dequantize_masses(model_masses(masses, self.pool, self.crop))
        return torch.from_numpy(grid)[None].to(self.device)

    @torch.inference_mode()
    def __call__(self, masses: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray:
        """Take in one grid (and its 4 × 4 grid pose, for an ``ego_past`` model); the ``horizon`` grids
        after it."""
        frame = self.grid(masses)
        if self.state is None:
            self.state = self.stepper.begin(frame)
        _, self.state = self.stepper.step(frame, self.state, **self._motion(pose))
        ahead = predict_ahead(self.stepper, self.state, self.horizon)
        return ahead[0].float().clamp(0, 1).cpu().numpy()

    def _motion(self, pose: np.ndarray | None) -> dict[str, torch.Tensor]:
        """The step's ego motion keyword: the motion from the last grid's pose to ``pose`` ({} for a model
        without a condition; none before the first grid)."""
        if self.condition == "none":
            return {}
        if pose is None:
            raise UsageError(f"model {self.name} takes the ego motion: give every grid's pose")
        pose = np.asarray(pose, dtype=np.float64)
        previous = pose if self.pose is None else self.pose
        self.pose = pose
        poses = torch.from_numpy(np.stack([previous, pose]))[None]
        # [0, 1:2], not [:, 1]: a row-major (1, 3) row, which a compiled step takes without a copy
        return {"motion": ego_motion(poses, self.resolution_m)[0, 1:2].to(self.device)}


def run_settings(info: dict[str, Any]) -> tuple[int, int, int, int]:
    """(n_context, window, pool, crop) of the run a checkpoint came from (its recorded configuration)."""
    trained = info.get("config", {})
    return (
        int(trained.get("n_context", 5)),
        int(trained.get("window", 20)),
        int(trained.get("pool", 1)),
        int(trained.get("crop", 0)),
    )


def model_grid_config(config: GridConfig, pool: int, crop: int) -> GridConfig:
    """The grid a model with ``pool`` and ``crop`` predicts, as a configuration of its prediction shard."""
    if pool == 1 and not crop:
        return config
    size = config.grid.size // pool
    return config.with_overrides(
        {"grid.size": crop or size, "grid.resolution_m": config.grid.resolution_m * pool}
    )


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
    online: bool = False,
    compile: bool | None = None,
    precision: str = "auto",
    on_path: Callable[[StepPath], None] | None = None,
) -> Path:
    """Write ``out``: the predictions of the model in ``checkpoint`` for shard ``input`` (layout above)."""
    blocked = next((p for p in Path(out).parents if p.is_file()), None)
    if blocked is not None:
        raise UsageError(f"--out {out}: {blocked} is a file, not a folder")
    if online and (n_context is not None or stride is not None):
        raise UsageError(
            "--online carries the state over the whole log: --n-context and --stride do not apply"
        )
    chosen = {
        "--compile": compile is True,
        "--no-compile": compile is False,
        "--precision": precision != "auto",
    }
    for flag in (flag for flag, given in chosen.items() if given and not online):
        raise UsageError(f"{flag} applies to the step that --online runs: give --online too")
    if precision not in PRECISIONS:
        raise UsageError(f"--precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    model, info = load_trained(checkpoint)
    dev = resolve_device(device)
    model.to(dev)
    trained_context, window, pool, crop = run_settings(info)
    given = {"--n-context": n_context, "--horizon": horizon, "--stride": stride, "batch_size": batch_size}
    for flag, value in given.items():  # 0 is a value, not "the default"
        if value is not None and value < 1:
            raise UsageError(f"{flag} must be >= 1, got {value}")
    n_context = 1 if online else trained_context if n_context is None else n_context
    horizon = window - trained_context if horizon is None else horizon
    stride = 1 if online else horizon if stride is None else stride
    source = open_verified(input)
    check_grid_fits(info, source.config.grid.size, pool, crop, input)
    n = len(source)
    if n < n_context:
        raise UsageError(f"{input}: {n} frames, fewer than n_context = {n_context}")
    grid_config = model_grid_config(source.config, pool, crop)
    resolution_m = float(grid_config.grid.resolution_m)
    if online:
        path = choose_path(dev, compile, precision)
        predictor = OnlinePredictor.for_grid(model, info, horizon, source.config, device=dev, path=path)
        predictor.warm_up(source.config.grid.size)
        if on_path is not None:
            on_path(predictor.path)
        starts = np.zeros(n, dtype=np.int64)
        ends = np.arange(n, dtype=np.int64)
    else:
        starts = window_starts(n, n_context, stride)
        ends = starts + n_context - 1
        held = window_bytes(min(batch_size, len(starts)), n_context + horizon, source.config.grid.size, 3)
        check_horizon_fits(horizon, held, "give a shorter --horizon")
    targets = (ends[:, None] + 1 + np.arange(horizon)[None, :]).reshape(-1)
    times, poses = _times_and_poses(source, targets)
    attrs = {
        "prediction": True,
        "prediction_model": info["model_name"],
        "prediction_checkpoint": str(Path(info["path"]).resolve()),
        "prediction_online": online,
        "prediction_horizon": horizon,
        "window_starts": starts,
        "context_ends": ends,
        "source_frame": targets,
        "source_masses_sha256": str(source.file["masses"].attrs.get(DIGEST_ATTR, "")),
    }
    if not online:
        attrs |= {"prediction_n_context": n_context, "prediction_stride": stride}
    frame = 0
    with ShardWriter(
        out,
        grid_config,
        log_name=source.log_name,
        source_format="prediction",
        source_path=str(Path(input).resolve()),
        attrs=attrs,
    ) as writer:
        if online:
            log_poses = source.poses
            blocks = (predictor(source.masses(t, t + 1)[0], log_poses[t])[None] for t in range(n))
        else:
            shape = (n_context, horizon, pool, crop, resolution_m)
            blocks = _windowed(model, source, starts, shape, batch_size, dev)
        for predicted in blocks:
            for grids in predicted:
                for m in grids:
                    writer.append(m[0], m[1], int(times[frame]), poses[frame])
                    frame += 1
    source.close()
    return Path(out)


def _windowed(
    model: torch.nn.Module,
    source: Shard,
    starts: np.ndarray,
    shape: tuple[int, int, int, int, float],
    batch_size: int,
    dev: torch.device,
) -> Any:
    """(B, horizon, 2, h, w) predictions of each batch of windows; ``shape`` is (n_context, horizon, pool,
    crop, the model grid's resolution). A model built with a ``condition`` gets the windows' ego motion
    from the log's poses (the last pose past the log's end)."""
    n_context, horizon, pool, crop, resolution_m = shape
    condition = motion_condition(model)
    log_poses = source.poses if condition != "none" else None
    for first in range(0, len(starts), batch_size):
        chunk = starts[first : first + batch_size]
        masses = np.stack([model_masses(source.masses(s, s + n_context), pool, crop) for s in chunk])
        context = torch.from_numpy(dequantize_masses(masses)).to(dev)
        poses = None
        if log_poses is not None:
            frames = np.minimum(chunk[:, None] + np.arange(n_context + horizon)[None, :], len(log_poses) - 1)
            poses = torch.from_numpy(np.asarray(log_poses[frames], dtype=np.float64))
        motion = motion_inputs(condition, poses, resolution_m, dev)
        yield rollout(model, context, horizon, **motion).float().clamp(0, 1).cpu().numpy()


def _times_and_poses(source: Shard, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps and poses of input frames, extrapolated past the end of the log."""
    t, poses = source.timestamps_ns, source.poses
    n = len(t)
    period = int(np.median(np.diff(t))) if n > 1 else 100_000_000
    inside = np.minimum(frames, n - 1)
    times = t[inside] + (frames - inside) * period
    return times.astype(np.int64), poses[inside]
