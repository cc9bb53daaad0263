"""Logs → shards: one task per log, resumable, and tolerant of bad frames.

Each log becomes ``<output>/<log name>.h5``. A shard is written under a temporary name and renamed only when
complete (see :mod:`gridgen.shards`), so a killed conversion never leaves a shard that looks finished. A
shard records the identity of its source and the digest of its configuration; a rerun skips logs whose shard
matches both (and whose checksum in ``manifest.json`` still holds) and converts the rest.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from multiprocessing import get_all_start_methods, get_context
from pathlib import Path

import numpy as np

from gridgen.config import GridConfig
from gridgen.errors import FrameError, GridgenError, ReaderError, ShardError, UsageError
from gridgen.frame import Frame
from gridgen.icp import estimated_pose_settings, posed_frames
from gridgen.shards import (
    SHARD_BOX_DTYPE,
    Shard,
    ShardWriter,
    check_integrity,
    file_sha256,
    read_manifest,
    write_manifest,
)
from gridgen.sources import find_logs, source_class
from gridgen.sources.base import ESTIMATED_POSES, LogSource, SourceOptions, refuse_unused_options

ON_ERROR = ("skip", "stop")
EXECUTORS = ("process", "ray")


@dataclass(frozen=True)
class ConvertOptions:
    """How logs are turned into shards (every ``gridgen convert`` flag lands here)."""

    output: Path
    config: GridConfig = field(default_factory=GridConfig)
    source: SourceOptions = field(default_factory=SourceOptions)
    fmt: str | None = None
    store_measurements: bool = False
    on_error: str = "skip"
    force: bool = False
    workers: int = 1
    executor: str = "process"
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if self.on_error not in ON_ERROR:
            raise UsageError(f"on_error must be one of {ON_ERROR}, got {self.on_error!r}")
        if self.executor not in EXECUTORS:
            raise UsageError(f"executor must be one of {EXECUTORS}, got {self.executor!r}")
        if self.workers < 1:
            raise UsageError("workers must be >= 1")
        if self.uses_icp:
            config, source = estimated_pose_settings(self.config, self.source)
            object.__setattr__(self, "config", config)
            object.__setattr__(self, "source", source)

    @property
    def uses_icp(self) -> bool:
        """Whether the poses are estimated (``--poses icp`` or ``--poses kiss-icp``)."""
        return self.source.poses in ESTIMATED_POSES

    @property
    def pose_source(self) -> str:
        """Where the shards' poses come from (their ``pose_source`` attribute): log, identity, icp or
        kiss-icp."""
        return "log" if self.source.poses == "auto" else self.source.poses

    def config_digest(self) -> str:
        """The configuration digest a shard records: with ICP poses, the ICP settings are part of it."""
        return self.config.digest(icp=self.uses_icp)


@dataclass
class LogResult:
    """What happened to one log."""

    log: str
    source: str
    status: str  # converted | up-to-date | failed | not-started
    shard: str | None = None
    frames: int = 0
    seconds: float = 0.0
    frame_errors: list[str] = field(default_factory=list)
    error: str | None = None
    sha256: str | None = None
    # [file, frame, problem] of each skipped frame (what the human summary groups by problem)
    frame_problems: list[list] = field(default_factory=list)


@dataclass(frozen=True)
class LogTask:
    """A picklable description of one log to convert (what a worker process or Ray task receives)."""

    fmt: str
    path: str
    name: str


def convert(
    inputs: Iterable[str | Path],
    options: ConvertOptions,
    on_result: Callable[[LogResult], None] | None = None,
    progress: bool = True,
) -> list[LogResult]:
    """Convert every log found under ``inputs``; returns one result per log, in input order.

    ``on_result`` is called as each log finishes (the CLI prints a line per log from it).
    """
    unreadable: list[ReaderError] = []
    logs = find_logs(list(inputs), options.source, options.fmt, errors=unreadable)
    refuse_unused_options(options.source, {type(log) for log in logs})
    _refuse_name_clashes(logs)
    _make_output(options.output)
    manifest = read_manifest(options.output)
    done: list[LogResult] = []
    for error in unreadable:
        done.append(LogResult(Path(error.path).name, error.path, "failed", error=str(error)))
    pending: list[LogTask] = []
    frame_total = 0
    for log in logs:
        try:
            if not options.force and is_up_to_date(log, options, manifest):
                shard = str(shard_path(options.output, log.name))
                entry = manifest.get(log.name, {})
                done.append(
                    LogResult(
                        log.name,
                        str(log.path),
                        "up-to-date",
                        shard,
                        frames=int(entry.get("frames", 0)),
                        sha256=entry.get("sha256"),
                    )
                )
                continue
            frame_total += len(log)  # some readers open the log here: a bad one fails alone
        except Exception as exc:  # noqa: BLE001 - one bad log never stops the others
            done.append(LogResult(log.name, str(log.path), "failed", error=log_error(log.path, exc)))
            continue
        pending.append(LogTask(log.format, str(log.path), log.name))
    for result in done:
        _report(result, manifest, options.output, on_result)
    results = {r.log: r for r in done}
    for result in _run(pending, options, frame_total, progress):
        results[result.log] = result
        _report(result, manifest, options.output, on_result)
    not_started = "not started: an earlier log failed and --on-error is stop"
    finished = [r for r in done if r.log not in {log.name for log in logs}]
    return finished + [
        results.get(log.name) or LogResult(log.name, str(log.path), "not-started", error=not_started)
        for log in logs
    ]


def _make_output(output: Path) -> None:
    """Create the output folder, or say in one line why it cannot be (a file, no permission)."""
    if output.exists() and not output.is_dir():
        raise UsageError(f"--output {output}: is a file, not a folder")
    try:
        output.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--output {output}: cannot create the folder: {exc.strerror or exc}") from None
    if not os.access(output, os.W_OK | os.X_OK):
        raise UsageError(f"--output {output}: the folder is not writable")


def log_error(path: object, exc: BaseException) -> str:
    """One line for an exception that ended a log: gridgen's own messages as they are, others typed,
    always naming the log."""
    text = " ".join(str(exc).split()) if str(exc).strip() else ""
    if not isinstance(exc, GridgenError):
        text = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
        if isinstance(exc, OSError) and exc.strerror:
            text = f"{exc.filename or path}: {exc.strerror}"
    if str(path) not in text and not isinstance(exc, ShardError):  # a ShardError names its shard
        text = f"{path}: {text}"
    return text


def _report(result: LogResult, manifest: dict, output: Path, on_result: Callable | None) -> None:
    if result.status == "converted":
        manifest[result.log] = {"source": result.source, "sha256": result.sha256, "frames": result.frames}
        write_manifest(output, manifest)
    if on_result is not None:
        on_result(result)


def _run(
    tasks: list[LogTask], options: ConvertOptions, frame_total: int, progress: bool
) -> Iterator[LogResult]:
    if not tasks:
        return
    if options.executor == "ray":
        yield from _run_ray(tasks, options)
        return
    bar = _progress_bar(frame_total, progress)
    workers = min(options.workers, len(tasks))  # never more processes than logs
    try:
        if workers == 1:
            for task in tasks:
                result = convert_task(task, options, bar.update if bar else None)
                yield result
                if result.status == "failed" and options.on_error == "stop":
                    return
            return
        yield from _run_pool(tasks, options, bar, workers)
    finally:
        if bar is not None:
            bar.close()


def _run_pool(tasks: list[LogTask], options: ConvertOptions, bar, workers: int) -> Iterator[LogResult]:
    """``workers`` processes, one task per log; a failed log under ``stop`` cancels the queued ones.

    Where ``fork`` exists the workers are forked from this process after its kernels are compiled, so they
    start at once; elsewhere they are spawned and load the kernels from numba's cache.
    """
    if "fork" in get_all_start_methods():
        warm_up(options.config)
        ctx = get_context("fork")
    else:  # pragma: no cover - macOS/Windows
        ctx = get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker) as pool:
        futures: dict[Future, LogTask] = {pool.submit(convert_task, t, options): t for t in tasks}
        try:
            yield from _as_completed(futures, bar, options)
        except BaseException:  # Ctrl-C reaches the workers too, SIGTERM (or the caller closing us) not
            _stop_workers(pool)
            raise


def _as_completed(futures: dict[Future, LogTask], bar, options: ConvertOptions) -> Iterator[LogResult]:
    """Each log's result as its worker finishes it; with ``on_error="stop"`` a failure cancels the rest."""
    while futures:
        done, _ = wait(futures, return_when=FIRST_COMPLETED)
        for future in done:
            task = futures.pop(future)
            if future.cancelled():
                continue
            try:
                result = future.result()
            except Exception as exc:  # a worker died: report the log, keep the others
                error = log_error(task.path, exc)
                result = LogResult(task.name, task.path, "failed", error=f"worker failed: {error}")
            if bar is not None:
                bar.update(result.frames)
            yield result
            if result.status == "failed" and options.on_error == "stop":
                for other in futures:
                    other.cancel()


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Cancel the logs not started and SIGTERM the workers: each raises ``Terminated`` (the handler is
    inherited through fork), so a shard being written is dropped, never left as a ``.partial`` file."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # shutdown forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout=10)


def warm_up(config: GridConfig) -> None:
    """Compile (or load from cache) every kernel a conversion with ``config`` uses, on a tiny sweep."""
    from gridgen.grid_builder import GridBuilder

    rng = np.random.default_rng(0)
    points = (rng.random((256, 4), dtype=np.float32) - 0.5) * np.float32(40.0)
    builder = GridBuilder(config)
    for k in range(2):
        builder.step(Frame(t_ns=k * 100_000_000, points=points, sensor_pose=np.eye(4)))


def _init_worker() -> None:
    """Keep each worker on one numba thread: parallelism comes from the pool."""
    try:
        import numba

        numba.set_num_threads(1)
    except (ImportError, ValueError):
        pass


def _run_ray(tasks: list[LogTask], options: ConvertOptions) -> Iterator[LogResult]:
    """The same per-log tasks on a Ray cluster (``--executor ray``); shards go to a shared output path."""
    try:
        import ray
    except ImportError:
        raise UsageError("--executor ray needs Ray: pip install -e '.[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(address=options.ray_address, include_dashboard=False, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = options.ray_address or "a new local instance"
            raise UsageError(f"cannot start or reach the Ray cluster at {where}: {exc}") from None
    try:
        remote = ray.remote(num_cpus=1)(convert_task)
        refs = {remote.remote(task, options): task for task in tasks}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            task = refs.pop(done[0])
            try:
                result = ray.get(done[0])
            except Exception as exc:  # a task or node died
                result = LogResult(task.name, task.path, "failed", error=f"ray task failed: {exc!r}")
            yield result
            if result.status == "failed" and options.on_error == "stop":
                for ref in refs:
                    ray.cancel(ref)
                return
    finally:
        if started_here:
            ray.shutdown()


def convert_task(
    task: LogTask, options: ConvertOptions, advance: Callable[[int], object] | None = None
) -> LogResult:
    """Convert one log; never raises for bad input (the result says what went wrong)."""
    start = time.perf_counter()
    result = LogResult(task.name, task.path, "converted")

    def record(error: FrameError) -> None:
        result.frame_errors.append(str(error))
        result.frame_problems.append([error.path, error.frame, error.problem])

    try:
        log = source_class(task.fmt)(Path(task.path), options.source)
        with np.errstate(all="ignore"):  # bad values become frame errors, never terminal warnings
            shard, frames = convert_log(log, options, record, advance)
        result.shard, result.frames = str(shard), frames
        result.sha256 = file_sha256(shard)
    except FrameError as exc:  # --on-error stop
        result.status, result.error = "failed", str(exc)
        result.frame_problems.append([exc.path, exc.frame, exc.problem])
    except Exception as exc:  # noqa: BLE001 - contained: the log fails alone, named
        result.status, result.error = "failed", log_error(task.path, exc)
    result.seconds = time.perf_counter() - start
    return result


def convert_log(
    log: LogSource,
    options: ConvertOptions,
    record: Callable[[FrameError], None] = lambda error: None,
    advance: Callable[[int], object] | None = None,
) -> tuple[Path, int]:
    """Stream one log sweep by sweep into its shard; returns the shard path and the frame count.

    Bad frames are recorded (``skip``) or raised (``stop``); a log with no good frame raises.
    """
    from gridgen.grid_builder import GridBuilder

    def on_error(err: FrameError) -> None:
        if options.on_error == "stop":
            raise err
        record(err)

    builder = GridBuilder(options.config)
    path = shard_path(options.output, log.name)
    frames: Iterator[Frame] = posed_frames(log, on_error)
    attrs = {
        "pose_source": options.pose_source,
        "source_identity": json.dumps(log.identity(), sort_keys=True),
        "config_digest": options.config_digest(),
        "store_measurements": options.store_measurements,
        "source_options": json.dumps(asdict(options.source), sort_keys=True, default=str),
    }
    writer = ShardWriter(
        path,
        options.config,
        log_name=log.name,
        source_format=log.format,
        source_path=str(log.path),
        store_measurements=options.store_measurements,
        attrs=attrs,
    )
    with writer:
        for frame in frames:
            step = builder.step(frame)
            boxes = boxes_to_grid(frame.boxes, frame.sensor_pose, step.grid_pose)
            writer.append(step.m_o, step.m_f, step.t_ns, step.grid_pose, step.labels, boxes)
            if advance is not None:
                advance(1)
        if len(writer) == 0:
            raise GridgenError(f"{log.path}: no usable frame in this log")
        count = len(writer)
    return path, count


def boxes_to_grid(boxes: np.ndarray, sensor_pose: np.ndarray, grid_pose: np.ndarray) -> np.ndarray:
    """Sensor-frame boxes → the shard's grid-frame box table fields (x, y, yaw moved; sizes kept)."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=SHARD_BOX_DTYPE)
    grid_from_sensor = np.linalg.inv(grid_pose) @ sensor_pose
    rot, trans = grid_from_sensor[:3, :3], grid_from_sensor[:3, 3]
    centres = np.stack([boxes["x"], boxes["y"], boxes["z"]], axis=1).astype(np.float64)
    moved = centres @ rot.T + trans
    heading = np.stack([np.cos(boxes["yaw"]), np.sin(boxes["yaw"]), np.zeros(len(boxes))], axis=1) @ rot.T
    table = np.zeros(len(boxes), dtype=SHARD_BOX_DTYPE)
    for name in ("track_id", "category", "length", "width", "speed_mps", "moving"):
        table[name] = boxes[name]
    table["x"], table["y"] = moved[:, 0], moved[:, 1]
    table["yaw"] = np.arctan2(heading[:, 1], heading[:, 0])
    return table


def shard_path(output: Path, log_name: str) -> Path:
    """Where the shard of ``log_name`` lives."""
    return Path(output) / f"{log_name}.h5"


def is_up_to_date(log: LogSource, options: ConvertOptions, manifest: dict) -> bool:
    """Whether ``log`` already has a complete shard from the same source content, configuration (with ICP
    poses, the same ICP settings) and pose source."""
    path = shard_path(options.output, log.name)
    if not path.is_file():
        return False
    try:
        attrs = Shard(path).attrs
    except (GridgenError, OSError):
        return False
    if attrs.get("config_digest") != options.config_digest():
        return False
    if attrs.get("pose_source", "log") != options.pose_source:  # shards of --poses lidar-odometry reconvert
        return False
    if attrs.get("source_identity") != json.dumps(log.identity(), sort_keys=True):
        return False
    if attrs.get("store_measurements", options.store_measurements) != options.store_measurements:
        return False
    integrity = check_integrity(path)
    if integrity is not None:  # format v2: the shard checks itself, no manifest needed
        return not integrity
    recorded = manifest.get(log.name, {}).get("sha256")  # a v1 shard needs its manifest entry
    return isinstance(recorded, str) and recorded == file_sha256(path)


def _refuse_name_clashes(logs: list[LogSource]) -> None:
    seen: dict[str, Path] = {}
    for log in logs:
        if log.name in seen:
            raise GridgenError(
                f"two logs would both be written as {log.name}.h5: {seen[log.name]} and {log.path}; "
                "convert them into different --output folders"
            )
        seen[log.name] = log.path


def _progress_bar(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="sweep", desc="convert", dynamic_ncols=True, leave=False)


def summary(results: list[LogResult]) -> dict:
    """Counts and the list of skipped frames, for the CLI's closing lines and ``--json``."""
    return {
        "converted": sum(r.status == "converted" for r in results),
        "up_to_date": sum(r.status == "up-to-date" for r in results),
        "failed": sum(r.status == "failed" for r in results),
        "not_started": sum(r.status == "not-started" for r in results),
        "frames": sum(r.frames for r in results),
        "frame_errors": [e for r in results for e in r.frame_errors],
        "logs": [asdict(r) for r in results],
    }


def grouped_reasons(results: list[LogResult], shown: int = 3) -> list[str]:
    """Why frames were skipped and logs failed, one line per distinct problem, most frequent first.

    E.g. ``4 frames: bad PCD: COUNT must be >= 0 (000950.pcd frame 0, 000951.pcd frame 1, …)``.
    """
    frames: dict[str, list[str]] = {}
    for result in results:
        for path, frame, problem in result.frame_problems:
            where = Path(str(path)).name + ("" if frame is None else f" frame {frame}")
            frames.setdefault(str(problem), []).append(where)
    logs: dict[str, list[str]] = {}
    for result in results:
        if result.status != "failed" or result.error is None:
            continue
        if result.frame_problems and result.error.endswith(result.frame_problems[-1][2]):
            continue  # --on-error stop: the frame is listed above
        problem = result.error
        for prefix in (f"{result.source}: ", f"{result.source} "):
            if problem.startswith(prefix):
                problem = problem[len(prefix) :]
        logs.setdefault(problem, []).append(result.log)
    lines = []
    for kind, groups in (("frame", frames), ("log", logs)):
        for problem, where in sorted(groups.items(), key=lambda item: -len(item[1])):
            more = ", …" if len(where) > shown else ""
            noun = kind if len(where) == 1 else f"{kind}s"
            lines.append(f"{len(where)} {noun}: {problem} ({', '.join(where[:shown])}{more})")
    return lines
