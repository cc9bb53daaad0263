"""Evaluate a trained model on held-out logs: the paper's metrics at its training horizon and per horizon.

Windows of n_context + horizon frames (default 5 + 25: 2.5 s at 10 Hz, past the 15-frame training
horizon: the model keeps feeding itself) are taken without overlap from the logs of the requested split
(the run's own split, see ``pipelines.config.make_split``). On the pignistic probability of the predicted
and true frames it computes, per window and per predicted frame, MSE, Image Similarity and the MOBBM
ratios of the moving vehicles' boxes (``pipelines.metrics``).

Aggregation: per horizon, the mean and 95 % CI over windows (MOBBM: over boxes); for the training
horizon (the first ``window − n_context`` predicted frames), the mean and CI over the per-window means
(MOBBM: over all boxes of those frames), so frames of one window do not count as independent samples.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

import models
from gridgen.errors import DataError, UsageError
from models.stepping import motion_condition
from pipelines import metrics, scoring
from pipelines.checkpoint import check_grid_fits, load_trained, resolve_device
from pipelines.config import TrainConfig, apply_settings, load_train_config, make_split, parse_override
from pipelines.data import GridSequences, coarsen, collate_windows, motion_inputs
from pipelines.memory import check_horizon_fits, window_bytes

RESOLUTIONS = ("model", "native")


@dataclass
class Predictor:
    """A model ready to score: the module, its registry entry, and where its weights came from."""

    name: str
    module: torch.nn.Module
    baseline: bool
    uses_poses: bool
    n_params: int
    checkpoint: str | None = None
    info: dict[str, Any] = field(
        default_factory=dict
    )  # a checkpoint's facts (load_trained), {} for a baseline
    pool: int = (
        1  # scored on grids this much finer than its own: its input is coarsened, its output upsampled
    )

    @classmethod
    def baseline_named(cls, name: str) -> Predictor:
        """A registered baseline (no weights to load); a one-line error for a learned model."""
        try:
            entry = models.info(name)
        except KeyError as exc:
            raise UsageError(exc.args[0]) from None
        if not entry.baseline:
            raise UsageError(f"model {name!r} is learned: evaluate it with --checkpoint RUN after `fit`")
        return cls(name, models.build(name).eval(), True, entry.uses_poses, 0)

    @property
    def condition(self) -> str:
        """The ego motion the model takes (``models.ego``): "none", "ego_past" or "ego_plan"."""
        return motion_condition(self.module)

    @torch.no_grad()
    def predict(self, batch: dict[str, Any], n_context: int, resolution_m: float, device: torch.device):
        """The predicted pignistic P (B, horizon, H, W) past the context of a collated batch whose grids have
        cells of ``resolution_m`` (with ``pool``: the model sees them coarsened, its grids are upsampled by
        repeating each cell, as a user would put them over the fine grid)."""
        frames = batch["frames"]
        if self.pool > 1:
            frames = torch.from_numpy(coarsen(frames.numpy(), self.pool))
        own_m = resolution_m * self.pool
        extra = {"poses": batch["poses"], "resolution_m": own_m} if self.uses_poses else {}
        extra |= motion_inputs(self.condition, batch.get("poses"), own_m, device)
        predicted = self.module(frames.to(device), n_context, **extra)[:, n_context:].float().clamp(0, 1)
        if self.pool > 1:
            predicted = predicted.repeat_interleave(self.pool, -2).repeat_interleave(self.pool, -1)
        return metrics.pignistic(predicted.cpu().numpy())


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


@dataclass
class Scores:
    """One predictor's values of every registered metric (``pipelines.scoring``): per-window metrics as
    (n_windows, horizon) arrays, batch by batch; pooled ones as, per horizon, their samples."""

    values: dict[str, list] = field(default_factory=dict)

    def add(self, targets: scoring.Targets) -> None:
        """Score one batch of predictions against the truth with every metric."""
        for metric in scoring.metrics():
            got = metric.score(targets)
            if metric.per_window:
                got = np.asarray(got, dtype=np.float64)
                if got.shape != targets.predicted.shape[:2]:
                    raise ValueError(
                        f"metric {metric.key!r} gave values of shape {got.shape} for "
                        f"{targets.predicted.shape[:2]} (windows, predicted frames)"
                    )
                self.values.setdefault(metric.key, []).append(got)
                continue
            if len(got) != targets.horizon:
                raise ValueError(f"metric {metric.key!r} gave {len(got)} horizons for {targets.horizon}")
            pooled = self.values.setdefault(metric.key, [[] for _ in range(targets.horizon)])
            for h, samples in enumerate(got):
                pooled[h].append(np.asarray(samples, dtype=np.float64).ravel())

    def arrays(self) -> dict[str, Any]:
        """{key: (n_windows, horizon) array, or per horizon one array of pooled samples}."""
        out: dict[str, Any] = {}
        for metric in scoring.metrics():
            got = self.values.get(metric.key)
            if got is not None:
                out[metric.key] = (
                    np.concatenate(got)
                    if metric.per_window
                    else [np.concatenate(c) if c else np.zeros(0) for c in got]
                )
        return out


def score_windows(
    predictors: Sequence[Predictor],
    loader: DataLoader,
    n_context: int,
    resolution_m: float,
    device: torch.device,
    similarity: str,
) -> tuple[dict[str, Scores], dict[str, np.ndarray]]:
    """Every predictor on the same windows: {name: Scores}, and the pictures of the first window."""
    scores = {p.name: Scores() for p in predictors}
    example: dict[str, Any] = {}
    for batch in loader:
        p_true = metrics.pignistic(batch["frames"][:, n_context:].numpy())
        predicted = {p.name: p.predict(batch, n_context, resolution_m, device) for p in predictors}
        for name, p_pred in predicted.items():
            scores[name].add(
                scoring.Targets(p_pred, p_true, batch["boxes"], n_context, resolution_m, similarity)
            )
        if not example:
            example = {
                "context": metrics.pignistic(batch["frames"][0, :n_context].numpy()),
                "truth": p_true[0],
                "predicted": {name: p[0] for name, p in predicted.items()},
                "log": np.array(batch["log"][0]),
                "start": np.array(int(batch["start"][0])),
            }
    return scores, example


def summarize_scores(
    values: dict[str, Any], train_horizon: int, period_s: float, overlap: metrics.Overlap | None = None
) -> tuple[dict[str, Any], dict[str, Any], dict[str, list[float]]]:
    """(per-horizon summaries of each metric in report.py's layout, its mean/ci95/n over the training
    horizon, and each per-window metric's values over the training horizon and at the last horizon, in
    window order: what ``compare`` pairs two predictors scored on the same windows with) from
    ``Scores.arrays()``. ``overlap``: the windows share frames, and the intervals allow for it."""
    first = next(iter(values.values()))
    horizon = first.shape[1] if isinstance(first, np.ndarray) else len(first)
    horizon_s = metrics.horizons_s(horizon, period_s)
    k = min(train_horizon, horizon)

    def stat(samples: Any) -> dict[str, float]:
        mean, half, n = metrics.mean_ci95(samples, overlap)
        return {"mean": mean, "ci95": half, "n": n}

    per_horizon: dict[str, Any] = {}
    training: dict[str, Any] = {"frames": k}
    windows: dict[str, np.ndarray] = {}
    for metric in scoring.metrics():
        if metric.key not in values:
            continue
        got = values[metric.key]
        per_horizon[metric.key] = metrics.summarize(
            got if metric.per_window else list(got), horizon_s, overlap=overlap
        )
        if metric.per_window:
            windows[f"{metric.key}_train"] = got[:, :k].mean(axis=1)
            windows[f"{metric.key}_last"] = got[:, -1]
            training[metric.key] = stat(windows[f"{metric.key}_train"])
        else:  # pooled box ratios are not per window: no overlap to allow for
            mean, half, n = metrics.mean_ci95(np.concatenate(list(got[:k])) if k else np.zeros(0))
            training[metric.key] = {"mean": mean, "ci95": half, "n": n}
    return per_horizon, training, {key: v.tolist() for key, v in windows.items()}


def paired_differences(
    model: dict[str, list[float]], reference: dict[str, list[float]], overlap: metrics.Overlap | None = None
) -> dict[str, tuple[float, float]]:
    """(mean, 95 % CI half-width) of ``model`` minus ``reference`` window by window for each per-window
    value both hold: the direct test of "better on these windows", which the overlap of two separate
    intervals understates. ``overlap``: windows that share frames, allowed for in the interval."""
    out = {}
    for key in model.keys() & reference.keys():
        diff = np.asarray(model[key]) - np.asarray(reference[key])
        mean, half, _ = metrics.mean_ci95(diff, overlap)
        out[key] = (mean, half)
    return out


def default_report_dir(checkpoint: str | Path) -> Path:
    """``RUN/report`` for a run folder or a checkpoint inside one; ``compare RUN`` looks there."""
    path = Path(checkpoint)
    run = path if path.is_dir() else path.parent
    return (run.parent if run.name == "checkpoints" else run) / "report"


def load_predictor(
    checkpoint: str | Path | None,
    model: str | None,
    overrides: Sequence[str] | dict[str, Any] | None = None,
    preset: str = "reference",
) -> tuple[Predictor, TrainConfig, dict[str, Any]]:
    """(predictor, the configuration its windows follow, extra report facts) for a checkpoint or a baseline.

    A checkpoint brings its run's configuration (split, context, crop); a baseline takes the preset's and
    the overrides, so ``evaluate --model persistence test_logs=[...]`` scores the windows a run would.
    """
    if (checkpoint is None) == (model is None):
        raise UsageError("give either --checkpoint RUN (a trained model) or --model NAME (a baseline)")
    if checkpoint is None:
        predictor = Predictor.baseline_named(model)
        config = load_train_config(None, overrides, preset=preset)  # only its window settings matter
        return predictor, config, {}
    module, info = load_trained(checkpoint)
    entry = models.info(info["model_name"])
    predictor = Predictor(
        info["model_name"], module, entry.baseline, entry.uses_poses, info["n_params"], info["path"], info
    )
    config = _run_config(info)
    if overrides:
        pairs = dict(parse_override(o) for o in overrides) if not isinstance(overrides, dict) else overrides
        config = apply_settings(config, pairs, "override").validate()
    return predictor, config, {"train_seconds": info.get("train_seconds")}


def evaluate(
    checkpoint: str | Path | None,
    data: str | Path,
    out: str | Path | None = None,
    *,
    model: str | None = None,
    overrides: Sequence[str] | dict[str, Any] | None = None,
    preset: str = "reference",
    baselines: Sequence[str] | None = None,
    split: str = "test",
    horizon: int = 25,
    batch_size: int = 4,
    max_windows: int = 0,
    device: str = "auto",
    similarity: str = "reference",
    num_workers: int = 0,
    stride: int | None = None,
    resolution: str = "model",
) -> Path:
    """Score a trained model (``checkpoint``) or a baseline (``model``), and ``baselines`` beside it, on
    the same windows of ``data``; write the report folder (default RUN/report). ``baselines`` None: the
    registry's default baselines (``models.default_baselines()``); ``()`` none.

    Windows start every ``stride`` frames (default: the window length, so none overlap). ``resolution``
    "model" scores on the grids the model was trained on (the run's ``pool`` and ``crop``); "native" on the
    shards' own cells (the paper's 128 × 128 of 1/3 m), the model's coarse predictions upsampled and the
    baselines run on the fine grids, as a user would use each.
    """
    if horizon < 1 or batch_size < 1 or max_windows < 0:
        raise UsageError("horizon and batch_size must be >= 1, max_windows >= 0")
    if stride is not None and stride < 1:
        raise UsageError(f"--stride must be >= 1 (frames between window starts), got {stride}")
    if resolution not in RESOLUTIONS:
        raise UsageError(f"--resolution {resolution!r}: expected one of {', '.join(RESOLUTIONS)}")
    if similarity not in metrics.IS_MODES:
        raise UsageError(f"--similarity {similarity!r}: expected one of {', '.join(metrics.IS_MODES)}")
    main, config, facts = load_predictor(checkpoint, model, overrides, preset)
    if out is None and checkpoint is None:
        raise UsageError("--out is needed when evaluating a baseline (there is no run folder)")
    chosen = models.default_baselines() if baselines is None else baselines
    extra = [Predictor.baseline_named(b) for b in chosen if b != main.name]
    predictors = [main, *extra]
    dev = resolve_device(device)
    for p in predictors:
        p.module.to(dev)
    n_context = config.n_context
    window = n_context + horizon
    everything = GridSequences(data, window=window)
    if main.info and everything.grid:
        check_grid_fits(main.info, int(everything.grid["grid_size"]), config.pool, config.crop, data)
    spec = make_split(config, everything.log_names)
    native = resolution == "native"
    if native and checkpoint is not None:
        main.pool = config.pool
    dataset = GridSequences(
        data,
        window=window,
        stride=stride or window,
        split=split,
        split_spec=spec,
        with_boxes=True,
        with_poses=any(p.uses_poses or p.condition != "none" for p in predictors),
        crop=config.crop * config.pool if native else config.crop,
        pool=1 if native else config.pool,
    )
    if len(dataset) == 0:
        raise UsageError(f"{data}: no {split} windows of {window} frames (logs: {everything.log_names})")
    indices = list(range(len(dataset) if max_windows == 0 else min(max_windows, len(dataset))))
    held = window_bytes(
        min(batch_size, len(indices)), window, int(dataset.grid["grid_size"]), 2 + len(predictors)
    )
    check_horizon_fits(horizon, held, "give a shorter --horizon or a smaller --batch-size")
    loader = DataLoader(
        dataset, batch_size=batch_size, sampler=indices, collate_fn=collate_windows, num_workers=num_workers
    )
    cell_m = float(dataset.grid["resolution_m"])
    period = frame_period_s(dataset)
    scores, example = score_windows(predictors, loader, n_context, cell_m, dev, similarity)
    window_logs = [dataset.window_at(i)[0] for i in indices]
    overlap = metrics.Overlap.of_windows(window_logs, window, stride or window)
    per_model, summaries = {}, {}
    for p in predictors:
        per_model[p.name], training, windows = summarize_scores(
            scores[p.name].arrays(), config.window - n_context, period, overlap
        )
        summaries[p.name] = {
            "n_params": p.n_params,
            "baseline": p.baseline,
            "training_horizon": training,
            "per_window": windows,
        }
    meta = {
        "model": main.name,
        "model_kwargs": config.model_kwargs if checkpoint is not None else {},
        "n_params": main.n_params,
        "checkpoint": main.checkpoint,
        "data": str(data),
        "split": split,
        "logs": sorted(set(window_logs)),
        "n_windows": len(indices),
        "stride": stride or window,
        "window_logs": window_logs,
        "overlap_lag": overlap.lag,
        "separate_windows": overlap.blocks(),
        "n_context": n_context,
        "crop": config.crop,
        "pool": config.pool,
        "resolution": resolution,
        "grid_size": int(dataset.grid["grid_size"]),
        "cell_m": cell_m,
        "horizon_frames": horizon,
        "frame_period_s": period,
        "similarity_mode": similarity,
        "training_horizon": summaries[main.name]["training_horizon"],
        "models": summaries,
        **{k: v for k, v in facts.items() if v is not None},
    }
    out = Path(out) if out is not None else default_report_dir(checkpoint)
    return write_report(out, per_model, meta, example)


PICTURE_HORIZONS = (1, 5, 10, 15, 20, 25)


def write_report(
    out: Path, per_horizon: dict[str, Any], meta: dict[str, Any], example: dict[str, Any]
) -> Path:
    """metrics.json, metrics.csv (one row per model, metric and horizon), horizon.png and pictures.png."""
    from pipelines import report

    report.write_metrics(out, per_horizon, meta)
    period = meta["frame_period_s"]
    train_s = meta["training_horizon"]["frames"] * period
    dashed = {name for name, m in meta.get("models", {}).items() if m.get("baseline")}
    report.plot_horizon(per_horizon, out / "horizon.png", train_horizon_s=train_s, dashed=dashed)
    horizons = [h for h in PICTURE_HORIZONS if h <= meta["horizon_frames"]] or [meta["horizon_frames"]]
    report.picture_grid(
        example["context"],
        example["truth"],
        example["predicted"],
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
    raise DataError(f"{path}: no metrics.json (run `train-models evaluate` first)")


def report_rows(folder: Path, metrics_: dict[str, Any], meta: dict[str, Any]) -> list[dict[str, Any]]:
    """One results row per model scored in a report: the training horizon and the last horizon."""
    summaries = meta.get("models") or {
        meta["model"]: {
            "n_params": meta.get("n_params"),
            "baseline": False,
            "training_horizon": meta["training_horizon"],
        }
    }
    grid_size = scored_grid_size(meta)
    windows = (
        tuple(meta.get("logs", ())),
        meta.get("n_windows"),
        meta.get("stride"),
        grid_size,
        meta.get("split"),
        meta.get("horizon_frames"),
    )
    rows = []
    for name, summary in summaries.items():
        per_horizon = metrics_.get(name, {})
        th = summary["training_horizon"]
        keys = [m.key for m in scoring.metrics()]
        rows.append(
            {
                "model": name,
                "folder": folder.name,
                "windows": windows,
                "grid_size": grid_size,
                "baseline": bool(summary.get("baseline")),
                "params": summary.get("n_params"),
                "train_min": meta.get("train_seconds") / 60
                if name == meta["model"] and meta.get("train_seconds")
                else None,
                "train_s": th["frames"] * meta["frame_period_s"],
                "last_s": _last_seconds(per_horizon),
                **{f"{k}_train": _mean_ci(th.get(k)) for k in keys},
                **{f"{k}_last": _last_horizon(per_horizon.get(k)) for k in keys},
                "per_window": summary.get("per_window"),
                "overlap": report_overlap(meta),
            }
        )
    return rows


def report_overlap(meta: dict[str, Any]) -> metrics.Overlap | None:
    """How a report's windows overlap (None for windows apart, or a report from before it was recorded)."""
    if not meta.get("overlap_lag") or not meta.get("window_logs"):
        return None
    return metrics.Overlap(int(meta["overlap_lag"]), tuple(meta["window_logs"]))


def scored_grid_size(meta: dict[str, Any]) -> int | None:
    """The grid size (cells a side) a report's windows were scored at; None if the report does not say."""
    return None if meta.get("grid_size") is None else int(meta["grid_size"])


def _mean_ci(stat: dict[str, Any] | None) -> tuple[float, float]:
    """(mean, ci95) of a training-horizon entry; NaNs for a metric an older report did not score."""
    return (_nan(stat["mean"]), _nan(stat["ci95"])) if stat else (float("nan"), float("nan"))


def _last_horizon(summary: dict[str, Any] | None) -> tuple[float, float]:
    if not summary or not summary.get("mean"):
        return (float("nan"), float("nan"))
    return _nan(summary["mean"][-1]), _nan(summary["ci95"][-1])


def _last_seconds(per_horizon: dict[str, Any]) -> float:
    for summary in per_horizon.values():
        if summary.get("horizon_s"):
            return float(summary["horizon_s"][-1])
    return float("nan")


def compare(paths: Sequence[str | Path], out: str | Path | None = None, against: str = "persistence") -> str:
    """The results table of several reports (models and their baselines), the standings of each learned
    model against ``against`` and their paired differences on the same windows, as Markdown.

    Every learned model's row; a baseline once per distinct set of windows (labelled with the report
    folder when two reports scored different windows). With ``out`` the table also goes to OUT.md and
    OUT.csv and the models' MOBBM and IS against the horizon to OUT_horizon.png (baselines dashed).
    """
    from pipelines import report

    rows, curves, dashed, seen = [], {}, set(), {}
    loaded = []
    for path in paths:
        found = find_report(path)
        metrics_, meta = report.read_metrics(found)
        loaded.append((found.parent, metrics_, meta))
    learned = [
        r["model"] for folder, m, meta in loaded for r in report_rows(folder, m, meta) if not r["baseline"]
    ]
    scores: dict[tuple, Any] = {}  # (baseline, windows) -> its per-window scores, first report first
    tags: list[str | None] = [None]  # the grids a set of windows was scored on: the first seen, then others
    other_data = []
    for folder, metrics_, meta in loaded:
        report_rows_ = report_rows(folder, metrics_, meta)
        tag = next((t for t in tags if not _scored_other_data(report_rows_, scores, t)), folder.name)
        if tag not in tags:  # same windows, other grids: its models pair with its own baselines
            tags.append(tag)
            other_data.append(folder.name)
        for row in report_rows_:
            row["windows"] = row["windows"] if tag is None else (*row["windows"], tag)
        for row in report_rows_:
            if row["baseline"]:
                scores.setdefault((row["model"], row["windows"]), row["per_window"])
        for row in report_rows_:
            key = (row["model"], row["windows"])
            if row["baseline"] and key in seen:
                continue
            seen[key] = True
            label = row["model"]
            if (not row["baseline"] and learned.count(label) > 1) or (
                row["baseline"] and sum(k[0] == label for k in seen) > 1
            ):
                label = f"{label} ({folder.name})"
            row["label"] = label
            rows.append(row)
            curves[label] = metrics_.get(row["model"], {})
            if row["baseline"]:
                dashed.add(label)
    rows.sort(key=lambda r: r["baseline"])
    if against != "persistence" and not any(r["model"] == against for r in rows):
        known = ", ".join(dict.fromkeys(r["model"] for r in rows))
        raise UsageError(f"--against {against!r}: in none of these reports (they hold {known})")
    sizes = sorted({r["grid_size"] for r in rows}, key=lambda v: (v is None, v))
    note = ""
    if len(sizes) > 1:  # rows of different grid sizes never compare: each says its size
        for row in rows:
            row["label"] = f"{row['label']} @ {_size_text(row['grid_size'])}"
        note = (
            f"**Scored at different grid sizes ({', '.join(_size_text(v) for v in sizes)})**: values of "
            "different sizes do not compare; standings and paired differences only pair rows of one size.\n\n"
        )
    if other_data:
        note += (
            f"**{', '.join(other_data)}: the same windows, other grids** (a baseline scores differently on "
            "them: shards converted again or with other settings); its models pair with its own "
            "baselines.\n\n"
        )
    note += overlap_note(rows)
    markdown, table_csv = report.results_table(rows)
    markdown = note + markdown
    markdown += "\n" + "\n".join(standings(rows, against)) + "\n"
    paired = paired_lines(rows, against)
    if paired:
        markdown += "\n" + "\n".join(paired) + "\n"
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".md").write_text(markdown)
        out.with_suffix(".csv").write_text(table_csv)
        train_s = rows[0]["train_s"] if rows else None
        report.plot_horizon(
            curves, out.with_name(out.name + "_horizon.png"), train_horizon_s=train_s, dashed=dashed
        )
    return markdown


def overlap_note(rows: Sequence[dict[str, Any]]) -> str:
    """A line for each set of windows that share frames: how many count as separate, and that every interval
    (of a model, and paired) allows for the overlap."""
    lines = []
    for windows, overlap in dict.fromkeys((r["windows"], r["overlap"]) for r in rows if r.get("overlap")):
        lines.append(
            f"**Overlapping windows**: {windows[1]} windows, one every "
            f"{'frame' if windows[2] == 1 else f'{windows[2]} frames'}, share frames "
            f"with up to {overlap.lag} neighbours, so only {overlap.blocks()} count as separate; the "
            "per-window intervals (IS, MSE and their paired differences) allow for it (the covariances of "
            "windows that share frames added to the variance, a Student t with that many windows less "
            "one); MOBBM pools box ratios across windows and does not.\n\n"
        )
    return "".join(lines)


def _scored_other_data(rows: list[dict[str, Any]], scores: dict[tuple, Any], tag: str | None) -> bool:
    """Whether a baseline of this report scores the windows differently from an earlier report's grids
    ``tag`` (baselines are functions of the grids alone, so different scores mean different grids)."""
    for row in rows:
        windows = row["windows"] if tag is None else (*row["windows"], tag)
        earlier = scores.get((row["model"], windows))
        if not (row["baseline"] and earlier and row["per_window"]):
            continue
        for key in earlier.keys() & row["per_window"].keys():  # the metrics both reports scored
            mine, theirs = row["per_window"][key], earlier[key]
            if len(mine) != len(theirs) or not np.allclose(
                mine, theirs, rtol=1e-6, atol=1e-9, equal_nan=True
            ):
                return True
    return False


def _size_text(size: int | None) -> str:
    return "unknown size" if size is None else f"{size}²"


def standings(rows: Sequence[dict[str, Any]], against: str = "persistence") -> list[str]:
    """One line per learned model: better / worse / not separable from ``against`` on each metric.

    "better" and "worse" need non-overlapping 95 % intervals, in each metric's direction (MOBBM: closer to 1).
    """
    reference = {r["windows"]: r for r in rows if r["model"] == against}
    if not reference:
        return [f"(no {against} in these reports: evaluate with the default baselines, or name a model)"]
    lines = []
    for row in rows:
        if row["baseline"] or row["model"] == against:
            continue
        ref = reference.get(row["windows"])
        if ref is None:
            lines.append(f"{row['label']}: no {against} scored on the same windows")
            continue
        parts = []
        for when in ("train", "last"):
            for metric in scoring.metrics():
                key = f"{metric.key}_{when}"
                verdict = compare_intervals(row[key], ref[key], metric.direction)
                parts.append(f"{metric.label} {horizon_name(row, when)} {verdict}")
        lines.append(f"{row['label']} vs {against}: " + ", ".join(parts))
    return lines


def horizon_name(row: dict[str, Any], when: str) -> str:
    """How a standing names the training horizon (``when="train"``: the mean up to it) or the last one:
    "1.5 s" and "2.5 s"; "0.1–1.5 s" and "@ 1.5 s" when a report rolls out no further than it trained."""
    seconds = row["train_s"] if when == "train" else row["last_s"]
    if f"{row['train_s']:g}" != f"{row['last_s']:g}":  # as printed: 12 × 0.1 s is 1.2 s
        return f"{seconds:g} s"
    return f"0.1–{seconds:g} s" if when == "train" else f"@ {seconds:g} s"


def paired_lines(rows: Sequence[dict[str, Any]], against: str = "persistence") -> list[str]:
    """One line per learned model (other than ``against``) with its differences to ``against`` on the same
    windows in each ``paired`` metric (IS, MSE; negative: lower than ``against``), for reports that stored
    per-window values."""
    reference = {r["windows"]: r for r in rows if r["model"] == against and r.get("per_window")}
    lines = []
    for row in rows:
        ref = reference.get(row["windows"])
        if row["baseline"] or row["model"] == against or ref is None or not row.get("per_window"):
            continue
        paired = paired_differences(row["per_window"], ref["per_window"], row.get("overlap"))
        parts = []
        for metric in scoring.metrics():
            for when in ("train", "last"):
                if metric.paired and f"{metric.key}_{when}" in paired:
                    cell = metric.cell(paired[f"{metric.key}_{when}"], signed=True)
                    parts.append(f"{metric.label} {horizon_name(row, when)} {cell}")
        lines.append(f"{row['label']} − {ref['label']}, paired over the same windows: " + ", ".join(parts))
    return lines


def compare_intervals(a: tuple[float, float], b: tuple[float, float], direction: str = "lower") -> str:
    """ "better" / "worse" when the 95 % intervals of a and b do not overlap (in ``direction``: "lower",
    "higher" or "near 1" is better), "tied" when they overlap (near 1: also when both hold 1), "n/a" when
    either is missing."""
    (ma, ca), (mb, cb) = a, b
    if not (np.isfinite(ma) and np.isfinite(mb)):
        return "n/a"
    ca, cb = (c if np.isfinite(c) else 0.0 for c in (ca, cb))
    if direction == "near 1" and ma - ca <= 1.0 <= ma + ca and mb - cb <= 1.0 <= mb + cb:
        return "tied"
    if ma - ca <= mb + cb and mb - cb <= ma + ca:
        return "tied"
    better = {"lower": ma < mb, "higher": ma > mb, "near 1": abs(ma - 1.0) < abs(mb - 1.0)}[direction]
    return "better" if better else "worse"


def _nan(value: Any) -> float:
    return float("nan") if value is None else float(value)
