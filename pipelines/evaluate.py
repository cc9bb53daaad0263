"""Evaluate a trained model on held-out logs: the paper's metrics at its training horizon and per horizon.

Windows of n_context + horizon frames (default 5 + 25: 2.5 s at 10 Hz, past the 15-frame training
horizon: the model keeps feeding itself) are taken without overlap from the logs of the requested split
(the run's own split, see ``pipelines.train.make_split``). On the pignistic probability of the predicted
and true frames it computes, per window and per predicted frame, MSE, Image Similarity and the MOBBM
ratios of the moving vehicles' boxes (``pipelines.metrics``).

Aggregation: per horizon, the mean and 95 % CI over windows (MOBBM: over boxes); for the training
horizon (the first ``window − n_context`` predicted frames), the mean and CI over the per-window means
(MOBBM: over all boxes of those frames), so frames of one window do not count as independent samples.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from pipelines import metrics
from pipelines.data import GridSequences, collate_windows
from pipelines.predict import resolve_device
from pipelines.train import TrainConfig, apply_settings, load_trained, make_split

METRICS = ("mse", "image_similarity", "mobbm")


def _run_config(info: dict[str, Any]) -> TrainConfig:
    """The training configuration stored with a checkpoint (defaults for a bare safetensors file)."""
    saved = info.get("config")
    if not saved:
        return TrainConfig(model=info["model_name"])
    return apply_settings(TrainConfig(), saved, "checkpoint")


def frame_period_s(dataset: GridSequences) -> float:
    """Median time between frames of the dataset's first log (the metrics' 10 Hz when unknown)."""
    if not dataset.shards:
        return metrics.FRAME_PERIOD_S
    t = dataset.shards[0].timestamps_ns
    return float(np.median(np.diff(t))) * 1e-9 if len(t) > 1 else metrics.FRAME_PERIOD_S


@torch.no_grad()
def score_windows(
    model: torch.nn.Module,
    loader: DataLoader,
    n_context: int,
    resolution_m: float,
    device: torch.device,
    similarity: str,
) -> tuple[np.ndarray, np.ndarray, list[list[np.ndarray]], dict[str, np.ndarray]]:
    """Per-window, per-predicted-frame MSE and IS (n_windows, horizon), MOBBM ratios per horizon, examples."""
    mse_rows, is_rows = [], []
    mobbm_cols: list[list[np.ndarray]] = []
    example: dict[str, np.ndarray] = {}
    for batch in loader:
        frames = batch["frames"].to(device)
        predicted = model(frames, n_context)[:, n_context:].float().clamp(0, 1).cpu().numpy()
        truth = batch["frames"][:, n_context:].numpy()
        p_pred, p_true = metrics.pignistic(predicted), metrics.pignistic(truth)
        mse_rows.append(metrics.mse_per_frame(p_pred, p_true))
        is_rows.append(metrics.image_similarity(p_pred, p_true, similarity))
        horizon = p_pred.shape[1]
        if not mobbm_cols:
            mobbm_cols = [[] for _ in range(horizon)]
        for b, boxes in enumerate(batch["boxes"]):
            per_frame = metrics.boxes_by_frame(boxes, range(n_context, n_context + horizon))
            for h, ratios in enumerate(metrics.mobbm(p_pred[b], p_true[b], per_frame, resolution_m)):
                mobbm_cols[h].append(ratios)
        if not example:
            example = {
                "context": metrics.pignistic(batch["frames"][0, :n_context].numpy()),
                "truth": p_true[0],
                "predicted": p_pred[0],
                "log": np.array(batch["log"][0]),
                "start": np.array(int(batch["start"][0])),
            }
    mobbm = [np.concatenate(c) if c else np.zeros(0) for c in mobbm_cols]
    return np.concatenate(mse_rows), np.concatenate(is_rows), mobbm, example


def summarize_scores(
    mse: np.ndarray,
    image_similarity: np.ndarray,
    mobbm: Sequence[np.ndarray],
    train_horizon: int,
    period_s: float,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(per-horizon summaries in report.py's layout, training-horizon mean/ci95/n) of mse, is, mobbm."""
    horizon_s = metrics.horizons_s(mse.shape[1], period_s)
    k = min(train_horizon, mse.shape[1])

    def stat(values: Any) -> dict[str, float]:
        mean, half, n = metrics.mean_ci95(values)
        return {"mean": mean, "ci95": half, "n": n}

    per_horizon = {
        "mse": metrics.summarize(mse, horizon_s),
        "is": metrics.summarize(image_similarity, horizon_s),
        "mobbm": metrics.summarize(list(mobbm), horizon_s),
    }
    training = {
        "frames": k,
        "mse": stat(mse[:, :k].mean(axis=1)),
        "is": stat(image_similarity[:, :k].mean(axis=1)),
        "mobbm": stat(np.concatenate(list(mobbm[:k])) if k else np.zeros(0)),
    }
    return per_horizon, training


def default_report_dir(checkpoint: str | Path) -> Path:
    """``RUN/report`` for a run folder or a checkpoint inside one; ``compare RUN`` looks there."""
    path = Path(checkpoint)
    run = path if path.is_dir() else path.parent
    return (run.parent if run.name == "checkpoints" else run) / "report"


def evaluate(
    checkpoint: str | Path,
    data: str | Path,
    out: str | Path | None = None,
    *,
    split: str = "test",
    horizon: int = 25,
    batch_size: int = 4,
    max_windows: int = 0,
    device: str = "auto",
    similarity: str = "reference",
    num_workers: int = 0,
) -> Path:
    """Score the model of ``checkpoint`` on ``data`` and write the report folder (default RUN/report)."""
    if horizon < 1 or batch_size < 1 or max_windows < 0:
        raise ValueError("horizon and batch_size must be >= 1, max_windows >= 0")
    model, info = load_trained(checkpoint)
    config = _run_config(info)
    dev = resolve_device(device)
    model.to(dev)
    n_context = config.n_context
    window = n_context + horizon
    everything = GridSequences(data, window=window)
    spec = make_split(config, everything.log_names)
    dataset = GridSequences(data, window=window, stride=window, split=split, split_spec=spec, with_boxes=True)
    if len(dataset) == 0:
        raise ValueError(f"{data}: no {split} windows of {window} frames (logs: {everything.log_names})")
    indices = list(range(len(dataset) if max_windows == 0 else min(max_windows, len(dataset))))
    loader = DataLoader(
        dataset, batch_size=batch_size, sampler=indices, collate_fn=collate_windows, num_workers=num_workers
    )
    resolution = float(dataset.grid["resolution_m"])
    period = frame_period_s(dataset)
    mse, sim, mob, example = score_windows(model, loader, n_context, resolution, dev, similarity)
    per_horizon, training = summarize_scores(mse, sim, mob, config.window - n_context, period)
    meta = {
        "model": info["model_name"],
        "model_kwargs": info.get("model_kwargs", {}),
        "n_params": info["n_params"],
        "checkpoint": info["path"],
        "data": str(data),
        "split": split,
        "logs": sorted({dataset.window_at(i)[0] for i in indices}),
        "n_windows": len(indices),
        "n_context": n_context,
        "horizon_frames": horizon,
        "frame_period_s": period,
        "similarity_mode": similarity,
        "training_horizon": training,
    }
    out = Path(out) if out is not None else default_report_dir(checkpoint)
    return write_report(out, {info["model_name"]: per_horizon}, meta, example)


PICTURE_HORIZONS = (1, 5, 10, 15, 20, 25)


def write_report(
    out: Path, per_horizon: dict[str, Any], meta: dict[str, Any], example: dict[str, Any]
) -> Path:
    """metrics.json, metrics.csv (one row per metric and horizon), horizon.png and pictures.png in ``out``."""
    from pipelines import report

    report.write_metrics(out, per_horizon, meta)
    period = meta["frame_period_s"]
    train_s = meta["training_horizon"]["frames"] * period
    report.plot_horizon(per_horizon, out / "horizon.png", train_horizon_s=train_s)
    horizons = [h for h in PICTURE_HORIZONS if h <= meta["horizon_frames"]] or [meta["horizon_frames"]]
    report.picture_grid(
        example["context"],
        example["truth"],
        {meta["model"]: example["predicted"]},
        horizons,
        out / "pictures.png",
        period_s=period,
    )
    return out


def find_report(path: str | Path) -> Path:
    """metrics.json of a report folder, of ``RUN/report`` for a run folder, or the file itself."""
    path = Path(path)
    candidates = (
        [path] if path.suffix == ".json" else [path / "metrics.json", path / "report" / "metrics.json"]
    )
    for candidate in candidates:
        if candidate.exists():
            return candidate
    raise FileNotFoundError(f"{path}: no metrics.json (run `train-models evaluate` first)")


def compare(paths: Sequence[str | Path], out: str | Path | None = None) -> str:
    """The paper's table (model, #params, IS, MSE ± 95 % CI at the training horizon) as Markdown.

    With ``out`` it is also written to OUT.md and OUT.csv, and the models' MOBBM and IS against the horizon
    are drawn together in OUT_horizon.png. Rows are labelled with the model name, and the
    report folder's name when two reports share a model.
    """
    from pipelines import report

    loaded = []
    for path in paths:
        found = find_report(path)
        metrics, meta = report.read_metrics(found)
        loaded.append((found.parent, metrics, meta))
    models_seen = [meta["model"] for _, _, meta in loaded]
    rows = []
    curves = {}
    for folder, metrics, meta in loaded:
        label = meta["model"] if models_seen.count(meta["model"]) == 1 else f"{meta['model']} ({folder.name})"
        curves[label] = next(iter(metrics.values())) if len(metrics) == 1 else metrics.get(meta["model"], {})
        th = meta["training_horizon"]
        rows.append(
            {
                "model": label,
                "params": meta.get("n_params"),
                "is": (_nan(th["is"]["mean"]), _nan(th["is"]["ci95"])),
                "mse": (_nan(th["mse"]["mean"]), _nan(th["mse"]["ci95"])),
            }
        )
    markdown, table_csv = report.compare_table(rows)
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".md").write_text(markdown)
        out.with_suffix(".csv").write_text(table_csv)
        report.plot_horizon(curves, out.with_name(out.name + "_horizon.png"))
    return markdown


def _nan(value: Any) -> float:
    return float("nan") if value is None else float(value)
