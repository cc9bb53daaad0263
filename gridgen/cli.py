"""The ``gridgen`` command: synthesise logs, convert logs to shards, inspect shards.

The commands only parse arguments and call library functions (``gridgen.convert``, ``gridgen.shard_info``,
``gridgen.render``, ``gridgen.synth``) that the tests also call directly.
"""

from __future__ import annotations

import json
import sys
import warnings
from enum import Enum
from pathlib import Path
from typing import Annotated

import click
import typer
import typer.core

from gridgen import __version__
from gridgen.config import GridConfig
from gridgen.errors import GridgenError, UsageError, one_line_errors, type_and_line
from gridgen.presets import load_config
from gridgen.synth_formats import WRITERS as SYNTH_WRITERS

EXIT_CODES_HELP = (
    "Exit status: 0 done; 2 a refused option, flag or configuration value; 1 data that cannot be used "
    "(a log, shard or output folder), a log that failed to convert, or an unforeseen failure. Errors are one "
    "line on stderr."
)

PLUGIN_GROUP = "gridgen.commands"
"""Entry-point group of commands other installed packages add (``gridgen stream``, from pipelines)."""


class _PluginGroup(typer.core.TyperGroup):
    """gridgen's commands plus those of the ``gridgen.commands`` entry points, each loaded only when asked
    for (so importing gridgen never imports a plugin's package)."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return [*super().list_commands(ctx), *sorted(set(_plugins()) - set(self.commands))]

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        command = super().get_command(ctx, name)
        if command is None and name in _plugins():
            command = _load_plugin(name, _plugins()[name])
        return command


def _plugins() -> dict[str, object]:
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=PLUGIN_GROUP)}


def _load_plugin(name: str, entry: object) -> click.Command:
    """The plugin's click command, or one that says in one line why it cannot be loaded."""
    try:
        command = entry.load()  # type: ignore[attr-defined]
    except Exception as exc:  # noqa: BLE001 - a broken or missing plugin package is one line, not a traceback
        message = f"gridgen {name} cannot be loaded ({type_and_line(exc)}); pip install -e '.[torch]'"

        @click.command(
            name,
            help=f"(unavailable: {type_and_line(exc)})",
            context_settings={"ignore_unknown_options": True},
        )
        @click.argument("args", nargs=-1, type=click.UNPROCESSED)
        def unavailable(args: tuple[str, ...]) -> None:
            typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1)

        return unavailable
    return command


app = typer.Typer(
    cls=_PluginGroup,
    name="gridgen",
    help="Turn LiDAR logs into evidential (Dempster-Shafer) occupancy-grid shards.",
    epilog=EXIT_CODES_HELP,
    no_args_is_help=True,
    rich_markup_mode="rich",
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _choices(name: str, *values: str) -> type[Enum]:
    """A string Enum of an option's choices (members named like the values, ``-`` read as ``_``)."""
    return Enum(name, {value.replace("-", "_"): value for value in values}, type=str)  # type: ignore[return-value]


SynthFormat = _choices("SynthFormat", *SYNTH_WRITERS)
World = _choices("World", "varied", "classic")  # gridgen.synth.variation.WORLDS
OnError = _choices("OnError", "skip", "stop")  # the choices of ConvertOptions.on_error
Executor = _choices("Executor", "process", "ray")
# lidar-odometry: the old name of icp
Poses = _choices("Poses", "auto", "identity", "icp", "kiss-icp", "lidar-odometry")
Returns = _choices("Returns", "first", "both")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"gridgen {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """Turn LiDAR logs into evidential (Dempster-Shafer) occupancy-grid shards."""
    # Bad values are reported as frame or log errors; a numeric RuntimeWarning would only add noise.
    warnings.simplefilter("ignore", RuntimeWarning)


def _key_values(values: list[str] | None, option: str, form: str) -> list[tuple[str, str]]:
    """Repeated ``KEY=VALUE`` options as (key, value) pairs; a usage error names one without ``=``."""
    pairs = []
    for item in values or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise UsageError(f"{option} {item!r}: expected {form}")
        pairs.append((key.strip(), value.strip()))
    return pairs


def parse_sets(values: list[str] | None) -> dict[str, str]:
    """``--set section.field=value`` options as a dict."""
    return dict(_key_values(values, "--set", "section.field=value"))


def _pose_mode(poses: Enum) -> str:
    """The ``--poses`` value; its deprecated spelling ``lidar-odometry`` is read as ``icp``, with a notice."""
    if poses.value == "lidar-odometry":
        typer.secho(
            "note: --poses lidar-odometry is now called --poses icp", fg=typer.colors.YELLOW, err=True
        )
        return "icp"
    return poses.value


def refuse_unused_icp_sets(poses: str, sets: dict[str, str]) -> None:
    """A usage error for a ``--set icp.*`` the pose mode does not use (kiss-icp uses only the range crop)."""
    from gridgen.sources.base import refuse_unused_icp

    keys = [key.removeprefix("icp.") for key in sets if key.startswith("icp.")]
    refuse_unused_icp(poses, keys, "--set icp.*: ICP settings", "--set icp.")


def grid_config(config_file: Path | None, sets: list[str] | None, preset: str | None = None) -> GridConfig:
    """The grid configuration of the options; a ConfigError (a usage error) names the bad value."""
    return load_config(config_file, parse_sets(sets), preset=preset)


PosesOpt = Annotated[
    Poses,
    typer.Option(
        help="auto: the log's poses; identity: none; icp: estimate them by ICP ([icp] of --config, "
        "--icp); kiss-icp: by KISS-ICP odometry (the kiss-icp extra; --icp min_range_m, max_range_m); "
        "lidar-odometry: the old name of icp.",
        rich_help_panel="Input",
    ),
]
NominalRateOpt = Annotated[
    float | None,
    typer.Option(
        help="Accept logs without timestamps, numbering sweeps at this rate (Hz).", rich_help_panel="Input"
    ),
]


def pose_options(poses: Enum, nominal_rate: float | None) -> dict[str, object]:
    """The ``SourceOptions`` fields that ``--poses`` and ``--nominal-rate`` set."""
    return {
        "poses": _pose_mode(poses),
        "nominal_rate_hz": 10.0 if nominal_rate is None else nominal_rate,
        "allow_nominal_time": nominal_rate is not None,
    }


ConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--config", "-c", help="TOML grid configuration (see `gridgen config`).", rich_help_panel="Grid"
    ),
]
PresetOpt = Annotated[
    str | None,
    typer.Option(
        help="Start from a named grid preset: default, or reference (the reference code's grids).",
        rich_help_panel="Grid",
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set", "-s", help="Override one value, e.g. --set grid.frame_mode=world.", rich_help_panel="Grid"
    ),
]


@app.command(rich_help_panel="Data")
def synth(
    out: Annotated[Path, typer.Argument(help="Folder to write the synthetic logs into.")],
    drives: Annotated[int, typer.Option("--drives", "-n", min=1, help="Number of drives.")] = 1,
    frames: Annotated[int, typer.Option("--frames", "-f", min=1, help="Sweeps per drive (10 Hz).")] = 200,
    seed: Annotated[int, typer.Option("--seed", help="World seed: the same seed writes the same bytes.")] = 0,
    fmt: Annotated[
        SynthFormat, typer.Option("--format", help="On-disk log format to write.")
    ] = SynthFormat.kitti,
    world: Annotated[
        World,
        typer.Option(
            "--world",
            help="varied: each drive draws its streets, traffic, ego behaviour and LiDAR "
            "(gridgen.synth.variation); classic: the fixed HDL-64E world of earlier releases.",
        ),
    ] = World.varied,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Simulate drives through a procedural town and write them as real-format logs."""
    from tqdm.auto import tqdm

    from gridgen.synth_formats import writer as synth_writer

    bar = tqdm(total=drives * frames, unit="sweep", desc="synth", disable=quiet, leave=False)
    with one_line_errors(), bar:
        paths = synth_writer(fmt.value)(
            out, drives=drives, frames=frames, seed=seed, progress=bar.update, world=world.value
        )
    for path in paths:
        typer.echo(str(path))


@app.command(rich_help_panel="Data")
def convert(
    inputs: Annotated[list[Path], typer.Argument(help="Logs, or folders to search for logs.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Folder for the shards.")],
    config_file: ConfigOpt = None,
    sets: SetOpt = None,
    preset: PresetOpt = None,
    store_measurements: Annotated[
        bool, typer.Option(help="Also store each sweep's measurement labels.", rich_help_panel="Grid")
    ] = False,
    fmt: Annotated[
        str | None,
        typer.Option(
            "--format",
            help="Read every input as this format (guessed when omitted; see `formats`).",
            rich_help_panel="Input",
        ),
    ] = None,
    poses: PosesOpt = Poses.auto,
    nominal_rate: NominalRateOpt = None,
    topic: Annotated[
        str | None,
        typer.Option(help="ROS/MCAP PointCloud2 topic (auto-detected).", rich_help_panel="Input"),
    ] = None,
    odom_topic: Annotated[
        str | None,
        typer.Option(
            "--odom-topic",
            "--odometry-topic",
            help="ROS/MCAP nav_msgs/Odometry topic for poses (--odometry-topic: its old name).",
            rich_help_panel="Input",
        ),
    ] = None,
    fixed_frame: Annotated[
        str | None,
        typer.Option(help="tf frame that poses are expressed in (auto).", rich_help_panel="Input"),
    ] = None,
    lidars: Annotated[
        list[str] | None,
        typer.Option(
            "--lidar", help="Waymo lidar to use (repeatable; all by default).", rich_help_panel="Input"
        ),
    ] = None,
    returns: Annotated[
        Returns, typer.Option(help="Waymo range-image returns.", rich_help_panel="Input")
    ] = Returns.first,
    pose_file: Annotated[
        Path | None,
        typer.Option(help="KITTI-format pose file for PCD/PLY folders.", rich_help_panel="Input"),
    ] = None,
    every_sweep: Annotated[
        bool,
        typer.Option(
            "--every-sweep",
            help="nuScenes: read every LIDAR_TOP sweep (20 Hz) instead of every second one from each "
            "keyframe (10 Hz, the default).",
            rich_help_panel="Input",
        ),
    ] = False,
    icp: Annotated[
        list[str] | None,
        typer.Option(
            "--icp",
            help="An ICP setting for --poses icp over the [icp] of --config, e.g. --icp voxel_m=0.3 or "
            "--icp stages=2:10,1:20 (repeatable; `gridgen config` lists them).",
            rich_help_panel="Input",
        ),
    ] = None,
    on_error: Annotated[
        OnError,
        typer.Option(
            help="skip: drop bad frames and go on; stop: stop at the first bad frame.",
            rich_help_panel="Execution",
        ),
    ] = OnError.skip,
    force: Annotated[
        bool, typer.Option(help="Reconvert logs whose shard is up to date.", rich_help_panel="Execution")
    ] = False,
    workers: Annotated[
        int, typer.Option(min=1, help="Worker processes (one log each).", rich_help_panel="Execution")
    ] = 1,
    executor: Annotated[
        Executor, typer.Option(help="process pool here, or a Ray cluster.", rich_help_panel="Execution")
    ] = Executor.process,
    address: Annotated[
        str | None,
        typer.Option(help="Ray cluster address (with --executor ray).", rich_help_panel="Execution"),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="No progress bar or per-log lines (failures still print).")
    ] = False,
) -> None:
    """Convert logs (KITTI, Waymo, ROS bags, MCAP, point-cloud folders) into grid shards."""
    from gridgen.convert import ConvertOptions, summary
    from gridgen.convert import convert as run_convert
    from gridgen.sources import formats as known_formats
    from gridgen.sources.base import SourceOptions

    def show(result) -> None:
        if result.status == "failed":  # failures are printed even with --quiet or --json (on stderr)
            typer.secho(f"failed     {result.log}: {result.error}", fg=typer.colors.RED, err=True)
            return
        if quiet or as_json:
            return
        line = f"{result.status:<10} {result.log}: {result.frames} frames"
        if result.status == "converted":
            line += f" in {result.seconds:.1f} s ({result.frames / max(result.seconds, 1e-9):.0f} frames/s)"
        typer.echo(line + (f" -> {result.shard}" if result.shard else ""))
        for message in result.frame_errors:
            typer.secho(f"  skipped  {message}", fg=typer.colors.YELLOW, err=True)

    with one_line_errors():
        config = grid_config(config_file, sets, preset)
        if fmt is not None and fmt not in known_formats():
            raise UsageError(f"--format {fmt!r} is not a known format; known: {', '.join(known_formats())}")
        if address and executor is not Executor.ray:
            raise UsageError("--address is only used with --executor ray")
        posing = pose_options(poses, nominal_rate)
        refuse_unused_icp_sets(str(posing["poses"]), parse_sets(sets))
        source = SourceOptions(
            **posing,
            pointcloud_topic=topic,
            odometry_topic=odom_topic,
            fixed_frame=fixed_frame,
            lidars=tuple(lidars or ()),
            returns=returns.value,
            pose_file=pose_file,
            icp=tuple(_key_values(icp, "--icp", "KEY=VALUE")),
            every_sweep=every_sweep,
        )
        options = ConvertOptions(
            output=output,
            config=config,
            source=source,
            fmt=fmt,
            store_measurements=store_measurements,
            on_error=on_error.value,
            force=force,
            workers=workers,
            executor=executor.value,
            ray_address=address,
        )
        results = run_convert(inputs, options, on_result=show, progress=not (quiet or as_json))
    report = summary(results)
    if as_json:
        typer.echo(json.dumps(report, indent=2))
    elif not quiet:
        typer.echo(
            f"{report['converted']} converted, {report['up_to_date']} up to date, {report['failed']} failed; "
            f"{len(report['frame_errors'])} frames skipped"
        )
    if not as_json:
        from gridgen.convert import grouped_reasons

        for line in grouped_reasons(results):  # why, even with --quiet (failures always print)
            typer.secho(f"  {line}", fg=typer.colors.YELLOW, err=True)
    if report["failed"]:
        raise typer.Exit(1)


@app.command(rich_help_panel="Shards")
def inspect(
    shard: Annotated[Path, typer.Argument(help="A shard (.h5) written by `gridgen convert`.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    verify: Annotated[
        bool, typer.Option(help="Check schema, checksum and DST invariants; exit 1 on a bad shard.")
    ] = False,
    render: Annotated[
        Path | None, typer.Option(help="Draw one frame (pignistic grid, boxes) as PNG.")
    ] = None,
    frame: Annotated[int, typer.Option(help="Frame to draw with --render (negative: from the end).")] = -1,
    animate: Annotated[Path | None, typer.Option(help="Draw every frame as .gif or .mp4.")] = None,
    fps: Annotated[float, typer.Option(min=0.1, help="Frames per second of --animate.")] = 10.0,
) -> None:
    """Summarise, verify or draw a shard."""
    from gridgen import render as render_mod
    from gridgen import shard_info

    with one_line_errors(lambda exc: f"{shard}: cannot read: {type_and_line(exc)}"):  # a damaged file
        if not shard.exists():
            raise GridgenError(f"{shard}: no such file")
        if shard.is_dir():
            raise GridgenError(f"{shard}: is a directory; give a shard file (.h5)")
        if verify:
            result = shard_info.verify(shard)
            if as_json:
                typer.echo(
                    json.dumps(
                        {
                            "path": result.path,
                            "ok": result.ok,
                            "checksum": result.checksum,
                            "problems": result.problems,
                        },
                        indent=2,
                    )
                )
            else:
                for problem in result.problems:
                    typer.secho(f"{shard}: {problem}", fg=typer.colors.RED, err=True)
                if result.ok:
                    typer.echo(f"{shard}: ok (checksum {result.checksum})")
            if not result.ok:
                raise typer.Exit(1)
        else:
            info = shard_info.summarize(shard)
            typer.echo(json.dumps(info, indent=2) if as_json else shard_info.format_summary(info))
        if render is not None:
            typer.echo(f"wrote {render_mod.render_frame(shard, render, frame)}", err=as_json)
        if animate is not None:
            typer.echo(f"wrote {render_mod.render_animation(shard, animate, fps)}", err=as_json)


@app.command(rich_help_panel="Shards")
def export(
    shards: Annotated[list[Path], typer.Argument(help="Shards (.h5) to export.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="MCAP file to write (.mcap).")],
    predictions: Annotated[
        list[Path] | None,
        typer.Option(
            "--predictions", help="Prediction shard from `train-models predict` (repeatable, one per model)."
        ),
    ] = None,
    points: Annotated[
        list[Path] | None,
        typer.Option("--points", help="Source log (or a folder of logs) whose sweeps go along (repeatable)."),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar or summary.")] = False,
) -> None:
    """Write shards (grids, poses, boxes, predictions, sweeps) as one MCAP file for Foxglove."""
    from tqdm.auto import tqdm

    from gridgen.export import export_mcap

    bars: list = []  # the progress bar (on a terminal) starts once every input has been checked

    def start(total: int) -> None:
        bars.append(
            tqdm(total=total, unit="frame", desc="export", disable=True if quiet else None, leave=False)
        )

    def stop() -> None:
        for bar in bars:
            bar.close()

    named = ", ".join(map(str, shards))
    try:
        with one_line_errors(lambda exc: f"{named}: cannot export: {type_and_line(exc)}"):
            summary = export_mcap(
                shards,
                out,
                predictions=predictions or (),
                points=points or (),
                progress=lambda n: bars[0].update(n),
                on_total=start,
            )
    finally:
        stop()
    if not quiet:
        typer.echo(f"wrote {summary.path}: {summary.frames} frames")
        for topic, count in summary.topics.items():
            typer.echo(f"  {topic:<36} {count} messages")


@app.command(rich_help_panel="Shards")
def config(
    config_file: ConfigOpt = None,
    sets: SetOpt = None,
    preset: PresetOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of TOML.")] = False,
) -> None:
    """Print the effective grid configuration (preset, file and --set applied) as TOML."""
    with one_line_errors():
        cfg = grid_config(config_file, sets, preset)
    typer.echo(json.dumps(cfg.to_dict(), indent=2) if as_json else cfg.to_toml())


@app.command(rich_help_panel="Shards")
def formats() -> None:
    """List the log formats `gridgen convert` reads."""
    from gridgen.sources import formats as list_formats
    from gridgen.sources import source_class

    with one_line_errors():  # a reader module that fails to import is an error, not a missing format
        names = list_formats()
    for name in names:
        doc = (source_class(name).__doc__ or "").strip().splitlines()[0]
        typer.echo(f"{name:<18} {doc}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
