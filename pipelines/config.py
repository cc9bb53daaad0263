"""The training configuration: its schema (``TrainConfig``), named presets, TOML files and ``key=value``
overrides, and the split it selects; every switch of a run is a field here (the loop is ``pipelines.train``).

Precedence: preset, then the TOML file, then the CLI options, then ``key=value`` overrides; the "quick" and
"cpu" presets also size the model (``models.info(name).presets``), explicit ``model_kwargs`` win. Values are
coerced by ``gridgen.config.coerce_value``, the grid configuration's own coercion, and files are read by its
``read_toml``.
"""

from __future__ import annotations

import math
import sys
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch

import models
from gridgen.config import coerce_value, read_toml, toml_value
from gridgen.errors import UsageError
from pipelines.data import KITTI_TEST, KITTI_VAL, SplitSpec, _matches

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

STAGES = ("t+1", "t+5")
SPLIT_MODES = ("auto", "kitti", "lists", "ratios", "nuscenes")
DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("auto", "fp32", "bf16")


class TrainConfigError(UsageError):
    """A training configuration value is invalid or unknown; the message names the key."""


@dataclass
class TrainConfig:
    """Every switch of a training run, with the reference scripts' values as defaults."""

    # data
    data: str = ""  # folder (or file) of shards
    out: str = ""  # run folder
    window: int = 20  # frames per training window: n_context + targets
    n_context: int = 5  # frames given before the model extrapolates (0.5 s at 10 Hz)
    split: str = "auto"  # auto (lists if given, else kitti if its drives are present, else ratios) | ...
    val_logs: list[str] = field(default_factory=list)  # split = "lists"
    test_logs: list[str] = field(default_factory=list)
    split_ratios: list[float] = field(default_factory=lambda: [0.9, 0.02, 0.08])  # train, val, test
    split_seed: int = 123
    num_workers: int = 2  # DataLoader workers (0 = load in the training process)
    val_windows: int = 0  # validate on the first N validation windows (0 = all)
    pool: int = 1  # coarsen grids by this factor first (m_O max, m_F min per block; pipelines.data.coarsen)
    crop: int = 0  # train and evaluate on the central crop × crop cells of each grid (0 = the whole grid)
    # model
    model: str = "prednet"
    model_kwargs: dict[str, Any] = field(default_factory=dict)  # passed to models.build
    init: str = ""  # start from these weights (a checkpoint, or "pretrained"), e.g. to fine-tune on your logs
    # protocol
    stages: list[str] = field(default_factory=lambda: list(STAGES))
    epochs: int = 100  # per stage; reference scripts 100, paper text 200 (--preset paper)
    iterations: int = 500  # optimiser steps per epoch
    batch_size: int = 1
    seed: int = 123
    layer_weights: list[float] = field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0])  # λ_l, t+1 error loss
    t1_lr: float = 5e-4
    t1_warmup: float = 2e-4  # lr factor grows by this per step ...
    t1_decay: float = 5e-5  # ... until exp(-t1_decay · step) is smaller
    t5_lr: float = 1e-4
    t5_lr_late: float = 1e-5
    t5_drop_at: float = 0.75  # fraction of the stage's epochs after which t5_lr_late applies
    adam_betas: list[float] = field(default_factory=lambda: [0.9, 0.98])
    adam_eps: float = 1e-9
    occupied_weight: float = 1.0  # L1 weight of cells whose target m_O > 0.5 (rare: ~4 % of cells)
    # system
    device: str = "auto"  # auto | cpu | cuda
    precision: str = "auto"  # auto (bf16 on CUDA, fp32 on CPU) | fp32 | bf16
    compile: bool = False  # torch.compile the model
    log_every: int = 10  # steps between log.csv rows
    tensorboard: bool = False  # also write TensorBoard events (needs the tensorboard package)
    progress: bool = True  # tqdm progress bar

    def validate(self) -> TrainConfig:
        """Check every value; raise TrainConfigError naming the first bad key."""
        for f in fields(self):
            value = getattr(self, f.name)
            numbers = value if isinstance(value, list) else [value]
            bad = [v for v in numbers if isinstance(v, float) and not math.isfinite(v)]
            _need(not bad, f.name, f"must be finite, got {bad[0] if bad else ''}")
        _need(self.window >= 2, "window", "must be >= 2")
        _need(1 <= self.n_context < self.window, "n_context", "must be in [1, window)")
        _need(self.split in SPLIT_MODES, "split", f"must be one of {SPLIT_MODES}")
        _need(
            len(self.split_ratios) == 3 and min(self.split_ratios) >= 0,
            "split_ratios",
            "must be 3 numbers >= 0",
        )
        _need(math.isclose(sum(self.split_ratios), 1.0), "split_ratios", "must sum to 1")
        _need(self.num_workers >= 0, "num_workers", "must be >= 0")
        _need(self.val_windows >= 0, "val_windows", "must be >= 0")
        _need(self.crop >= 0, "crop", "must be >= 0")
        _need(0 <= self.seed < 2**32, "seed", "must be in [0, 2**32)")
        _need(0 <= self.split_seed < 2**32, "split_seed", "must be in [0, 2**32)")
        _need(self.pool >= 1, "pool", "must be >= 1")
        _need(self.occupied_weight > 0, "occupied_weight", "must be > 0")
        _need(self.model in models.names(), "model", f"must be one of {', '.join(models.names())}")
        _need(
            not models.info(self.model).baseline,
            "model",
            f"{self.model!r} is a baseline with nothing to train: score it with "
            f"`train-models evaluate --model {self.model} --data DIR --out REPORT`",
        )
        _need(
            len(self.stages) >= 1
            and all(s in STAGES for s in self.stages)
            and len(set(self.stages)) == len(self.stages),
            "stages",
            f"must be distinct entries of {STAGES}",
        )
        _need(self.stages == sorted(self.stages, key=STAGES.index), "stages", "must be in the order t+1, t+5")
        for key in ("epochs", "iterations", "batch_size", "log_every"):
            _need(getattr(self, key) >= 1, key, "must be >= 1")
        _need(len(self.layer_weights) >= 1 and min(self.layer_weights) >= 0, "layer_weights", "must be >= 0")
        for key in ("t1_lr", "t1_warmup", "t5_lr", "t5_lr_late", "adam_eps"):
            _need(getattr(self, key) > 0, key, "must be > 0")
        _need(self.t1_decay >= 0, "t1_decay", "must be >= 0")
        _need(0.0 <= self.t5_drop_at <= 1.0, "t5_drop_at", "must be in [0, 1]")
        _need(
            len(self.adam_betas) == 2 and all(0 <= b < 1 for b in self.adam_betas),
            "adam_betas",
            "must be 2 in [0, 1)",
        )
        _need(self.device in DEVICES, "device", f"must be one of {DEVICES}")
        _need(self.precision in PRECISIONS, "precision", f"must be one of {PRECISIONS}")
        _check_model_kwargs(self)
        return self

    def to_toml(self) -> str:
        """The configuration as TOML that :func:`load_train_config` reads back."""
        lines, tables = [], []
        for key, value in asdict(self).items():
            if isinstance(value, dict):
                tables.append(f"[{key}]")
                tables.extend(f"{k} = {toml_value(v)}" for k, v in value.items())
            else:
                lines.append(f"{key} = {toml_value(value)}")
        return "\n".join(lines + [""] + tables) + "\n"


PRESETS: dict[str, dict[str, Any]] = {
    "reference": {},
    "paper": {"epochs": 200},
    "quick": {
        "epochs": 2,
        "iterations": 25,
        "t1_lr": 2e-3,
        "t1_warmup": 0.05,
        "t1_decay": 2e-3,
        "t5_lr": 5e-4,
        "t5_lr_late": 1e-4,
        "val_windows": 4,
        "log_every": 5,
        "num_workers": 0,
    },
    "cpu": {
        "pool": 2,
        "epochs": 3,
        "iterations": 200,
        "t1_lr": 2e-3,
        "t1_warmup": 0.01,
        "t1_decay": 5e-4,
        "t5_lr": 5e-4,
        "t5_lr_late": 1e-4,
        "t5_drop_at": 0.67,
        "occupied_weight": 7.0,
        "val_windows": 8,
        "log_every": 10,
        "num_workers": 0,
    },
}
"""Named starting points applied before the file and the overrides; "quick" and "cpu" also size the model
(``models.info(name).presets``)."""


def _check_model_kwargs(config: TrainConfig) -> None:
    """Build the model on the meta device (no memory, a few ms) so that a width of 0 or an unknown build
    argument is refused before any data is read; the grid size is the crop's, else one every depth divides."""
    sized = models.grid_kwargs(config.model, config.model_kwargs, (config.crop or 256,) * 2)
    try:
        with torch.device("meta"):
            models.build(config.model, **sized)
    except (TypeError, ValueError) as exc:
        raise TrainConfigError(f"model_kwargs for {config.model}: {exc}") from None


def _need(condition: bool, key: str, message: str) -> None:
    if not condition:
        raise TrainConfigError(f"{key} {message}")


def parse_override(text: str) -> tuple[str, Any]:
    """``key=value`` → (key, value); the value is read as a TOML literal, else kept as a string."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise TrainConfigError(f"override {text!r}: expected key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.strip(), value


def apply_settings(config: TrainConfig, settings: dict[str, Any], origin: str) -> TrainConfig:
    """A copy with ``settings`` applied; ``model_kwargs.NAME`` keys set one build argument."""
    defaults = {f.name: getattr(TrainConfig(), f.name) for f in fields(TrainConfig)}
    updates: dict[str, Any] = {}
    kwargs = dict(config.model_kwargs)
    if "model_kwargs" in settings:
        kwargs = coerce_value(f"{origin}: model_kwargs", settings["model_kwargs"], {}, TrainConfigError)
    for key, value in settings.items():
        if key == "model_kwargs":
            continue
        if key.startswith("model_kwargs."):
            kwargs[key.removeprefix("model_kwargs.")] = value
            continue
        if key not in defaults:
            raise TrainConfigError(f"{origin}: unknown key {key!r} (known: {', '.join(defaults)})")
        default = [""] if key in ("val_logs", "test_logs") else defaults[key]  # names; empty by default
        updates[key] = coerce_value(f"{origin}: {key}", value, default, TrainConfigError)
    return replace(config, **updates, model_kwargs=kwargs)


def load_train_config(
    path: str | Path | None = None,
    overrides: list[str] | dict[str, Any] | None = None,
    *,
    preset: str = "reference",
    base: dict[str, Any] | None = None,
) -> TrainConfig:
    """Preset, then the TOML file, then ``base`` (CLI options), then ``key=value`` overrides; validated."""
    if preset not in PRESETS:
        raise TrainConfigError(f"unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    config = apply_settings(TrainConfig(), PRESETS[preset], f"preset {preset}")
    if path is not None:
        config = apply_settings(config, read_toml(path, TrainConfigError), str(path))
    if base:
        config = apply_settings(config, base, "option")
    if overrides:
        pairs = dict(parse_override(o) for o in overrides) if isinstance(overrides, list) else dict(overrides)
        config = apply_settings(config, pairs, "override")
    sized = models.info(config.model).preset_kwargs(preset) if config.model in models.names() else {}
    if sized:  # the preset's model sizes (registered with each model); explicit model_kwargs win
        config = replace(config, model_kwargs={**sized, **config.model_kwargs})
    return config.validate()


def make_split(config: TrainConfig, log_names: list[str]) -> SplitSpec:
    """The split the configuration asks for.

    "auto": the explicit ``val_logs``/``test_logs`` when given, else the paper's KITTI split when its
    drives are present, else seeded ratios. "nuscenes": the official scene splits (``nuscenes_split``).
    """
    if config.split == "nuscenes":
        return nuscenes_split(log_names)
    if config.split == "lists" or (config.split == "auto" and (config.val_logs or config.test_logs)):
        return SplitSpec(val_logs=tuple(config.val_logs), test_logs=tuple(config.test_logs))
    kitti_present = any(_matches(n, KITTI_VAL + KITTI_TEST) for n in log_names)
    if config.split == "kitti" or (config.split == "auto" and kitti_present):
        return SplitSpec.kitti()
    return SplitSpec(ratios=tuple(config.split_ratios), seed=config.split_seed)


def nuscenes_split(log_names: list[str]) -> SplitSpec:
    """The devkit's official nuScenes splits by scene name (a shard is named by its scene, ``scene-0061.h5``):
    ``mini_train``/``mini_val`` when every log is a v1.0-mini scene, else ``train``/``val``/``test`` (the
    test scenes are those of v1.0-test). A log that is no official scene (a synthetic ``synth-NNNN`` scene,
    another dataset's log) is refused, naming it."""
    from pipelines import nuscenes_splits as ns

    official = set(ns.TRAIN) | set(ns.VAL) | set(ns.TEST)
    unknown = sorted(n for n in set(log_names) if n not in official)
    if unknown:
        shown = ", ".join(unknown[:3]) + (", …" if len(unknown) > 3 else "")
        raise TrainConfigError(
            f"split=nuscenes: {len(unknown)} of {len(set(log_names))} logs are not scenes of the official "
            f"nuScenes splits ({shown}); it takes shards named by their scene (scene-0061.h5), so use "
            "split=ratios or split=lists for synthetic scenes and other logs"
        )
    if set(log_names) <= set(ns.MINI_TRAIN) | set(ns.MINI_VAL):
        return SplitSpec(val_logs=ns.MINI_VAL)
    return SplitSpec(val_logs=ns.VAL, test_logs=ns.TEST)


def config_for_resume(run: str | Path, overrides: list[str] | None = None, **options: Any) -> TrainConfig:
    """The saved configuration of ``run`` (which may have moved); options and overrides must agree with it."""
    saved_path = Path(run) / "config.toml"
    if not saved_path.exists():
        raise TrainConfigError(f"{saved_path}: not a run folder (no config.toml)")
    saved = replace(load_train_config(saved_path), out=str(run))
    given = {k: v for k, v in options.items() if v is not None and k != "out"}
    asked = apply_settings(saved, given, "option")
    if overrides:
        asked = apply_settings(asked, dict(parse_override(o) for o in overrides), "override")
    differ = [f.name for f in fields(TrainConfig) if getattr(asked, f.name) != getattr(saved, f.name)]
    if differ:
        raise TrainConfigError(
            f"--resume: {', '.join(differ)} differ from {saved_path}; resume with the saved values"
        )
    return saved
