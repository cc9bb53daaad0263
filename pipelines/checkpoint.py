"""Checkpoints and trained weights: atomic saves, the safetensors export, loading a trained model (from a run
folder, a ``.pt`` checkpoint or a ``.safetensors`` file) and the device to run it on.

``evaluate`` and ``predict`` load models through here, without importing the training loop.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

import models
from gridgen.errors import DataError, UsageError
from models.layers import GATE_ORDER


class CheckpointError(DataError):
    """A checkpoint file is unreadable, foreign or does not fit its model; the message names the file."""


def save_atomic(obj: Any, path: Path) -> None:
    """torch.save to a temporary name, fsync, then rename: a crash never leaves a torn checkpoint."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        torch.save(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def unwrap(model: nn.Module) -> nn.Module:
    """The plain module under DDP and torch.compile wrappers."""
    while True:
        if isinstance(model, nn.parallel.DistributedDataParallel):
            model = model.module
        elif hasattr(model, "_orig_mod"):
            model = model._orig_mod
        else:
            return model


def save_weights(weights: dict[str, torch.Tensor], name: str, kwargs: dict[str, Any], path: Path) -> None:
    """Weights as safetensors (name and build arguments in its metadata), plus ``model.json`` beside it."""
    from safetensors.torch import save_file

    meta = {"model_name": name, "model_kwargs": json.dumps(kwargs), "gate_order": GATE_ORDER}
    tmp = path.with_name(f".{path.name}.tmp")
    save_file({k: v.contiguous() for k, v in weights.items()}, str(tmp), metadata=meta)
    os.replace(tmp, path)
    (path.parent / "model.json").write_text(
        json.dumps({"model_name": name, "model_kwargs": kwargs, "gate_order": GATE_ORDER}, indent=2) + "\n"
    )


def load_trained(
    path: str | Path, map_location: str | torch.device = "cpu"
) -> tuple[nn.Module, dict[str, Any]]:
    """A trained model from a run folder, a ``.pt`` checkpoint or a ``.safetensors`` file; (model, info)."""
    path = Path(path)
    if path.is_dir():
        path = path / "best.pt" if (path / "best.pt").exists() else path / "model.safetensors"
    if not path.exists():
        raise CheckpointError(f"{path}: no checkpoint")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a checkpoint file")
    if path.suffix == ".safetensors":
        info, weights = _read_safetensors(path, map_location)
    else:
        info = read_checkpoint(path, map_location)
        weights = info.get("model")
    name, kwargs = info.get("model_name"), info.get("model_kwargs", {})
    if not isinstance(name, str) or not isinstance(kwargs, dict) or not isinstance(weights, dict):
        raise CheckpointError(f"{path}: not a train-models checkpoint (no model name, arguments and weights)")
    if name not in models.names():
        raise CheckpointError(
            f"{path}: model {name!r} is not registered here (known: {', '.join(models.names())})"
        )
    try:
        model = models.build(name, **kwargs)
        model.load_state_dict(current_layout(name, weights, info))
    except (TypeError, ValueError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: its weights do not fit model {name!r} ({first})") from None
    model.eval()
    info = {k: v for k, v in info.items() if k not in ("model", "optimizer", "rng")}
    info["path"] = str(path)
    info["n_params"] = sum(p.numel() for p in model.parameters())
    return model, info


def read_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """torch.load of a checkpoint, with a one-line error for a truncated, garbage or foreign file."""
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # noqa: BLE001 - unpickling garbage raises anything
        raise CheckpointError(
            f"{path}: unreadable checkpoint (truncated or not a torch file: {exc})"
        ) from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a train-models checkpoint (holds a {type(state).__name__})")
    return state


def _read_safetensors(path: Path, map_location: str | torch.device) -> tuple[dict[str, Any], dict]:
    from safetensors import safe_open
    from safetensors.torch import load_file

    try:
        with safe_open(str(path), "pt") as fh:
            meta = fh.metadata() or {}
        weights = load_file(str(path), device=str(map_location))
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error types for damaged files
        raise CheckpointError(f"{path}: unreadable safetensors file ({exc})") from None
    if "model_name" not in meta:
        raise CheckpointError(f"{path}: no model_name in the safetensors metadata")
    try:
        kwargs = json.loads(meta.get("model_kwargs", "{}"))
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: model_kwargs in its metadata is not JSON ({exc})") from None
    info = {"model_name": meta["model_name"], "model_kwargs": kwargs}
    return info | ({"gate_order": meta["gate_order"]} if "gate_order" in meta else {}), weights


def current_layout(name: str, weights: dict[str, torch.Tensor], info: dict[str, Any]) -> dict[str, Any]:
    """``weights`` of model ``name`` in today's layout: a checkpoint written before the ConvLSTM cells were
    merged (no ``gate_order`` recorded) of a model whose layout changed has its gate rows reordered."""
    legacy = models.info(name).legacy_state
    return legacy(weights) if legacy is not None and info.get("gate_order") != GATE_ORDER else weights


def current_optimizer_layout(
    model: nn.Module, optimizer: dict[str, Any], info: dict[str, Any], name: str
) -> dict[str, Any]:
    """An Adam state dict of ``model`` in today's layout: for a pre-merge checkpoint (see
    :func:`current_layout`) the per-parameter moments of the gate convolutions are reordered like the
    weights, so a resumed run goes on exactly as it would have."""
    legacy = models.info(name).legacy_state
    if legacy is None or info.get("gate_order") == GATE_ORDER:
        return optimizer
    names = [n for n, _ in model.named_parameters()]
    ids = [i for group in optimizer["param_groups"] for i in group["params"]]
    state = {}
    for index, moments in optimizer["state"].items():
        key = names[ids.index(index)]
        state[index] = {
            k: next(iter(legacy({key: v}).values())) if torch.is_tensor(v) and v.ndim else v
            for k, v in moments.items()
        }
    return {**optimizer, "state": state}


def resolve_device(device: str) -> torch.device:
    """ "auto" → CUDA when present, else the CPU; a usage error for anything else or a missing CUDA."""
    if device not in ("auto", "cpu", "cuda"):
        raise UsageError(f"device must be auto, cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise UsageError("device 'cuda' asked for but CUDA is not available")
    return torch.device("cuda" if device != "cpu" and torch.cuda.is_available() else "cpu")
