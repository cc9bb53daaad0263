"""The whole chain online: a log replayed sweep by sweep, the DST grid updated, the next grids predicted.

``stream(log, checkpoint, options)`` reads one log (any format ``gridgen convert`` reads, with the same
reader, poses and defaults) sweep by sweep in time order and, for each sweep,

1. updates the grid with ``gridgen.grid_builder.GridBuilder`` — the code ``gridgen convert`` runs — and
   stores it as a shard does (uint8 masses), so the streamed grids are the shard's;
2. predicts the next ``horizon`` grids with the trained model, carrying its recurrent state from sweep to
   sweep (``pipelines.predict.OnlinePredictor``, the same as ``train-models predict --online``);
3. publishes the grid and the predictions as Foxglove messages (``gridgen.export.FoxgloveWriter``: the
   topics of ``gridgen export``) to an MCAP file and/or a live WebSocket server.

The sensor is simulated on one clock: sweep k arrives at its recorded time, divided by ``rate``, after the
first sweep's arrival (``rate = 0``: as soon as the previous sweep is done, so nothing waits). A sweep
that arrives while an earlier one is still being processed is dropped and counted (``policy="drop"``;
the grid then fuses fewer sweeps than the shard does) or waits its turn (``"queue"``). Per processed
sweep: ``grid_ms`` (the grid update), ``predict_ms`` (the rollout) and ``end_to_end_ms`` (from the sweep's
arrival to its predictions published, waiting included). Reading the log is the sensor's part and not
timed. Predicted grids are stamped at the sweep's time plus j + 1 frame periods (the median of the
last ``RECENT_PERIODS`` periods, 0.1 s before the second sweep), on topics ``/prediction/<model>/h<NN>``.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gridgen.config import GridConfig
from gridgen.errors import DataError, FrameError, UsageError
from gridgen.export import ExportSummary, FoxgloveWriter, require_foxglove
from gridgen.grid_builder import GridBuilder
from gridgen.shards import dequantize_masses, quantize_masses
from gridgen.sources import find_logs
from gridgen.sources.base import ESTIMATED_POSES, LogSource, SourceOptions
from models.fast_path import PRECISIONS, StepPath, choose_path, native_bf16
from pipelines.checkpoint import load_trained, resolve_device
from pipelines.predict import OnlinePredictor, model_grid_config, run_settings

POLICIES = ("drop", "queue")
DEFAULT_PERIOD_NS = 100_000_000
RECENT_PERIODS = 50
"""How many of the latest sweep-to-sweep periods the predictions' frame period is the median of."""
TIMINGS = ("grid_ms", "predict_ms", "end_to_end_ms")


@dataclass(frozen=True)
class StreamOptions:
    """How a log is streamed (every ``gridgen stream`` option lands here)."""

    rate: float = 1.0
    horizon: int = 15
    out: Path | None = None
    serve: bool = False
    host: str = "127.0.0.1"
    port: int = 8765
    policy: str = "drop"
    device: str = "auto"
    compile: bool | None = None  # the step compiled (models.compiled); None: when a compiler is there
    precision: str = "auto"  # fp32 | bf16 (autocast) | auto: bf16 where native (models.fast_path)
    grid: GridConfig = field(default_factory=GridConfig)  # as `gridgen convert --config/--preset` takes it
    source: SourceOptions = field(default_factory=SourceOptions)  # --poses, --nominal-rate, as for convert

    def __post_init__(self) -> None:
        if not 0 <= self.rate < math.inf:
            raise UsageError(f"--rate must be >= 0 (0: as fast as possible), got {self.rate}")
        if self.horizon < 1:
            raise UsageError(f"--horizon must be >= 1, got {self.horizon}")
        if self.precision not in PRECISIONS:
            raise UsageError(f"--precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.policy not in POLICIES:
            raise UsageError(f"--policy must be one of {', '.join(POLICIES)}, got {self.policy!r}")
        if not 0 <= self.port <= 65535:
            raise UsageError(f"--port must be in 0 … 65535, got {self.port}")
        if self.out is not None and Path(self.out).suffix.lower() != ".mcap":
            raise UsageError(f"--out {self.out}: the output must be an .mcap file")
        if self.out is None and not self.serve:
            raise UsageError("nothing to publish to: give --out FILE.mcap and/or --serve")
        if self.source.poses in ESTIMATED_POSES:  # the grid configuration's [icp], as convert uses it
            from gridgen.icp import estimated_pose_settings

            grid, source = estimated_pose_settings(self.grid, self.source)
            object.__setattr__(self, "grid", grid)
            object.__setattr__(self, "source", source)


@dataclass
class Sweep:
    """One processed sweep: its index in the log, time, grid (uint8, as a shard stores it) and pose, the
    predicted grids (horizon, 2, h, w) and its timings."""

    index: int
    t_ns: int
    masses: np.ndarray
    grid_pose: np.ndarray
    predictions: np.ndarray
    grid_ms: float
    predict_ms: float
    end_to_end_ms: float


@dataclass
class StreamReport:
    """What a stream did: sweeps processed and dropped, bad sweeps skipped, timings, where it published."""

    model: str
    sweeps: int = 0
    dropped: int = 0
    skipped: list[str] = field(default_factory=list)
    timings: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in TIMINGS})
    seconds: float = 0.0
    period_ms: float = DEFAULT_PERIOD_NS / 1e6  # the sensor's: the median of the last sweep-to-sweep periods
    out: Path | None = None
    url: str | None = None
    path: StepPath | None = None  # how the model's step ran (compiled or eager, precision, the CPU's ISA)

    def summary(self) -> dict[str, Any]:
        """``{"grid_ms": {"p50": …, "p99": …}, "predict_ms": …, "end_to_end_ms": …, "sweeps": N,
        "dropped": N, "skipped": N, "skipped_sweeps": ["FILE frame K: reason", …]}`` (what ``--json``
        prints; the bad sweeps named as ``gridgen convert`` names them)."""
        out: dict[str, Any] = {k: percentiles(v) for k, v in self.timings.items()}
        counts = {"sweeps": self.sweeps, "dropped": self.dropped, "skipped": len(self.skipped)}
        path = {"path": self.path.as_dict()} if self.path is not None else {}
        return out | counts | {"skipped_sweeps": list(self.skipped)} | path


def keep_up_hint(report: StreamReport, options: StreamOptions) -> str | None:
    """What to try when the chain's end-to-end p99 is longer than the sensor's period (None: it keeps up)."""
    p99 = percentiles(report.timings["end_to_end_ms"])["p99"]
    if p99 is None or p99 <= report.period_ms:
        return None
    tips = []
    path = report.path
    if path is not None and not path.compiled:
        if options.compile is False:
            tips.append("without --no-compile")
        elif path.compile_failed:  # a compiler is there: what failed is on the path line
            tips.append("a step that compiles (the compile failed here, see the path line)")
        else:
            tips.append("a C++ compiler on PATH (the step then compiles)")
    if path is not None and not path.bf16 and native_bf16(path.device):
        tips.append("--precision auto")
    tips.append("a shorter --horizon")
    return (
        f"end-to-end p99 {p99:.0f} ms is longer than the sensor's {report.period_ms:.0f} ms period: "
        f"live, sweeps would be dropped; try {' or '.join(tips)} (see the README)"
    )


def percentiles(values: list[float]) -> dict[str, float | None]:
    """p50 and p99 of ``values`` in ms, rounded to µs (None when there are none)."""
    if not values:
        return {"p50": None, "p99": None}
    p50, p99 = np.percentile(np.asarray(values, dtype=np.float64), [50, 99])
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}


def open_log(path: str | Path, source: SourceOptions | None = None) -> LogSource:
    """The one log at ``path`` (any format ``gridgen convert`` reads, opened as it opens it with
    ``source``'s options)."""
    path = Path(path)  # a path that is no file may still name a log (a nuScenes scene): find_logs says
    errors: list = []
    logs = find_logs([path], source or SourceOptions(), errors=errors)
    if errors:
        raise errors[0]
    if not logs:
        raise DataError(f"{path}: no log found (see `gridgen formats`)")
    if len(logs) > 1:
        names = ", ".join(log.name for log in logs[:3])
        raise UsageError(f"{path}: holds {len(logs)} logs ({names}, …); stream one of them")
    return logs[0]


class Publisher:
    """The Foxglove sinks of a stream: an MCAP file (written under a temporary name, renamed when the
    stream ends well) and/or a WebSocket server, fed by one writer."""

    def __init__(self, options: StreamOptions, report: ExportSummary) -> None:
        foxglove = require_foxglove()
        self.context = foxglove.Context()
        self.writer = FoxgloveWriter(foxglove, self.context, report)
        self.out = None if options.out is None else Path(options.out)
        self.mcap = self.server = None
        self.host = options.host
        self.tmp: Path | None = None
        if self.out is not None:
            if self.out.is_dir():
                raise UsageError(f"--out {self.out}: is a directory; give a file name ending in .mcap")
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self.tmp = self.out.with_name(f".{self.out.name}.partial")
            self.mcap = foxglove.open_mcap(self.tmp, allow_overwrite=True, context=self.context)
        if options.serve:
            try:
                self.server = foxglove.start_server(
                    name="gridgen stream", host=options.host, port=options.port, context=self.context
                )
            except Exception as exc:  # noqa: BLE001 - the SDK raises its own error type for a busy port
                self.close(ok=False)
                raise UsageError(f"--serve: cannot listen on {options.host}:{options.port}: {exc}") from None

    @property
    def url(self) -> str | None:
        """ws://host:port of the live server (None when not serving)."""
        return None if self.server is None else f"ws://{self.host}:{self.server.port}"

    def close(self, ok: bool = True) -> None:
        """Close the channels, the file (kept only when ``ok``) and the server."""
        self.writer.close()
        if self.mcap is not None:
            self.mcap.close()
            if ok and self.tmp is not None:
                os.replace(self.tmp, self.out)
            elif self.tmp is not None:
                self.tmp.unlink(missing_ok=True)
        if self.server is not None:
            self.server.stop()


def load_predictor(
    checkpoint: str | Path,
    horizon: int,
    device: str,
    config: GridConfig,
    *,
    compile: bool | None = None,
    precision: str = "auto",
) -> OnlinePredictor:
    """The checkpoint's model as an ``OnlinePredictor`` for grids of ``config``, on the path
    ``models.fast_path.choose_path`` takes for ``compile`` and ``precision``, warmed up (compiled, when it
    is) once; a model that cannot run online, or not on these grids, is refused in one line."""
    model, info = load_trained(checkpoint)
    dev = resolve_device(device)
    _, _, pool, crop = run_settings(info)
    if config.grid.size % pool or (crop and crop > config.grid.size // pool):
        raise UsageError(
            f"{checkpoint}: the run's pool = {pool}, crop = {crop} do not fit {config.grid.size}² grids"
        )
    path = choose_path(dev, compile, precision)
    predictor = OnlinePredictor.for_grid(model, info, horizon, config, device=dev, path=path)
    try:
        predictor.warm_up(config.grid.size)
    except UsageError as exc:
        raise UsageError(f"{checkpoint}: {exc}") from None
    return predictor


def stream(
    log_path: str | Path,
    checkpoint: str | Path,
    options: StreamOptions,
    *,
    on_sweep: Callable[[Sweep], None] | None = None,
    on_start: Callable[[int, str | None, StepPath], None] | None = None,
    on_frame: Callable[[], None] | None = None,
) -> StreamReport:
    """Stream one log through the grid and the model (see the module notes).

    ``on_start(n_sweeps, url, path)`` is called once everything is open (``url``: the live server's;
    ``path``: how the model's step runs, ``models.fast_path.StepPath``), ``on_frame``
    once per sweep of the log (processed, dropped or bad), ``on_sweep`` with every processed ``Sweep``.
    """
    log = open_log(log_path, options.source)
    config = options.grid
    chosen = {"compile": options.compile, "precision": options.precision}
    predictor = load_predictor(checkpoint, options.horizon, options.device, config, **chosen)
    from gridgen.convert import warm_up

    warm_up(config)  # the kernels compile (or load) before the first sweep, not inside its timing
    report = StreamReport(model=predictor.name, path=predictor.path)
    published = ExportSummary(path=Path(options.out or ""), frames=0)
    publisher = Publisher(options, published)
    report.out, report.url = publisher.out, publisher.url
    ok = False
    try:
        if on_start is not None:
            on_start(len(log), report.url, predictor.path)
        _run(log, config, predictor, options, publisher, report, on_sweep, on_frame)
        ok = True
    finally:
        publisher.close(ok)
    return report


def _run(
    log: LogSource,
    config: GridConfig,
    predictor: OnlinePredictor,
    options: StreamOptions,
    publisher: Publisher,
    report: StreamReport,
    on_sweep: Callable[[Sweep], None] | None,
    on_frame: Callable[[], None] | None,
) -> None:
    from gridgen.icp import posed_frames

    builder = GridBuilder(config)
    writer = publisher.writer
    res = float(config.grid.resolution_m)
    predicted_res = float(model_grid_config(config, predictor.pool, predictor.crop).grid.resolution_m)
    topics = [f"/prediction/{predictor.name}/h{j + 1:02d}" for j in range(options.horizon)]

    def skip(error: FrameError) -> None:
        report.skipped.append(str(error))
        if on_frame is not None:
            on_frame()

    first_t: int | None = None
    start = busy_until = time.perf_counter()
    periods: deque[int] = deque(maxlen=RECENT_PERIODS)
    last_t: int | None = None
    with np.errstate(all="ignore"):
        for index, frame in enumerate(posed_frames(log, skip)):
            if on_frame is not None:
                on_frame()
            if first_t is None:
                first_t, start = int(frame.t_ns), time.perf_counter()
            if options.rate > 0:
                arrival = start + (int(frame.t_ns) - first_t) / 1e9 / options.rate
                if arrival < busy_until and options.policy == "drop":
                    report.dropped += 1
                    continue
                now = time.perf_counter()
                if arrival > now:
                    time.sleep(arrival - now)
            else:
                arrival = time.perf_counter()
            begin = max(arrival, time.perf_counter())
            step = builder.step(frame)
            masses = quantize_masses(step.m_o, step.m_f)
            gridded = time.perf_counter()
            ahead = predictor(masses, step.grid_pose)
            predicted = time.perf_counter()
            t = int(frame.t_ns)
            if last_t is not None:
                periods.append(t - last_t)
            last_t = t
            period = int(np.median(periods)) if periods else DEFAULT_PERIOD_NS
            report.period_ms = period / 1e6
            writer.grid_frame("", ("world", "grid"), t, step.grid_pose, dequantize_masses(masses), res)
            for j, grid in enumerate(ahead):
                writer.prediction(topics[j], t + (j + 1) * period, "grid", predicted_res, grid)
            busy_until = time.perf_counter()
            sweep = Sweep(
                index,
                t,
                masses,
                step.grid_pose,
                ahead,
                1e3 * (gridded - begin),
                1e3 * (predicted - gridded),
                1e3 * (busy_until - arrival),
            )
            report.sweeps += 1
            for name in TIMINGS:
                report.timings[name].append(getattr(sweep, name))
            if on_sweep is not None:
                on_sweep(sweep)
    if report.sweeps == 0:
        raise DataError(f"{log.path}: no usable sweep in this log")
    report.seconds = time.perf_counter() - start


def set_threads(threads: int) -> None:
    """Run the model on ``threads`` CPU threads (0: leave torch's default)."""
    if threads < 0:
        raise UsageError(f"threads must be >= 0, got {threads}")
    if threads:
        torch.set_num_threads(threads)
