"""``gridgen stream``: argument parsing only (the work is in ``pipelines.stream``).

The ``gridgen`` command finds this through the ``gridgen.commands`` entry-point group (pyproject.toml), so
gridgen itself never imports torch or pipelines; importing this module imports neither torch nor models.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from gridgen.cli import (
    ConfigOpt,
    NominalRateOpt,
    Poses,
    PosesOpt,
    PresetOpt,
    SetOpt,
    grid_config,
    parse_sets,
    pose_options,
    refuse_unused_icp_sets,
)
from gridgen.errors import GridgenError, one_line_errors

if TYPE_CHECKING:
    from models.fast_path import StepPath

TORCH_HINT = "gridgen stream needs the torch extra: pip install -e '.[torch]'"

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command()
def stream(
    log: Annotated[Path, typer.Argument(help="A ROS bag, MCAP file or KITTI drive (any `gridgen formats`).")],
    checkpoint: Annotated[
        Path,
        typer.Option(
            "--checkpoint",
            help="Run folder, .pt checkpoint, model.safetensors, or 'pretrained' (the packaged model).",
        ),
    ],
    rate: Annotated[
        float,
        typer.Option(
            "--rate", help="Replay speed: 1.0 the recorded rate, 2.0 twice it, 0 as fast as possible."
        ),
    ] = 1.0,
    horizon: Annotated[int, typer.Option("--horizon", help="Grids predicted after each sweep.")] = 15,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="MCAP file to write (.mcap).")] = None,
    serve: Annotated[
        bool, typer.Option("--serve", help="Serve live on a Foxglove WebSocket server.")
    ] = False,
    host: Annotated[
        str, typer.Option("--host", help="Address the server listens on (loopback).")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="Port of the server (0: any free one).")] = 8765,
    policy: Annotated[
        str, typer.Option("--policy", help="A sweep arriving while one is processed: drop (counted) | queue.")
    ] = "drop",
    compile: Annotated[
        bool | None,
        typer.Option(
            "--compile/--no-compile",
            help="Compile the model's step (TorchInductor, frozen weights) before the first sweep. Default: "
            "compile when a C++ compiler is on PATH, else eager with a note. 20-40 s on a 2-core CPU, about "
            "a third less on later runs (cached kernels); --no-compile: eager.",
            show_default=False,
        ),
    ] = None,
    precision: Annotated[
        str,
        typer.Option(
            "--precision",
            help="auto | fp32 | bf16. auto: bfloat16 convolutions where the CPU (AMX, AVX512-BF16) or GPU "
            "has them natively, else float32. bf16 on an AVX2 CPU runs, but slower than fp32.",
        ),
    ] = "auto",
    as_json: Annotated[bool, typer.Option("--json", help="Print the latency summary as JSON.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar or summary.")] = False,
    config_file: ConfigOpt = None,
    sets: SetOpt = None,
    preset: PresetOpt = None,
    poses: PosesOpt = Poses.auto,
    nominal_rate: NominalRateOpt = None,
) -> None:
    """Replay a log sweep by sweep: update the grid, predict the next grids, publish both for Foxglove."""
    with one_line_errors():
        try:
            import torch  # noqa: F401
        except ImportError:
            raise GridgenError(TORCH_HINT) from None
        from tqdm.auto import tqdm

        from gridgen.sources.base import SourceOptions
        from pipelines.stream import StreamOptions, keep_up_hint
        from pipelines.stream import stream as run_stream

        posing = pose_options(poses, nominal_rate)
        refuse_unused_icp_sets(str(posing["poses"]), parse_sets(sets))
        options = StreamOptions(
            rate=rate,
            horizon=horizon,
            out=out,
            serve=serve,
            host=host,
            port=port,
            policy=policy,
            compile=compile,
            precision=precision,
            grid=grid_config(config_file, sets, preset),
            source=SourceOptions(**posing),
        )
        bars: list = []

        def start(total: int, url: str | None, path: StepPath) -> None:
            if not quiet:
                typer.echo(path.line(), err=True)
            if url is not None and not quiet:
                typer.echo(f"serving {url}", err=True)
            if url is not None and not is_loopback(host):
                typer.echo(
                    f"warning: --host {host} is not a loopback address: the Foxglove WebSocket server has no "
                    "authentication, so anyone who can reach this port sees the stream",
                    err=True,
                )
            hidden = True if quiet or as_json else None
            bars.append(tqdm(total=total, unit="sweep", desc="stream", disable=hidden, leave=False))

        try:
            report = run_stream(log, checkpoint, options, on_start=start, on_frame=lambda: bars[0].update(1))
        finally:
            for bar in bars:
                bar.close()
    summary = report.summary()
    if as_json:
        typer.echo(json.dumps(summary))
        return
    for message in report.skipped:  # as `gridgen convert` reports them, even with --quiet
        typer.secho(f"  skipped  {message}", fg=typer.colors.YELLOW, err=True)
    if quiet:
        return
    typer.echo(
        f"streamed {report.sweeps} sweeps of {log} with {report.model} in {report.seconds:.1f} s "
        f"({report.dropped} dropped, {len(report.skipped)} skipped)"
    )
    for name in ("grid_ms", "predict_ms", "end_to_end_ms"):
        typer.echo(f"  {name:<14} p50 {summary[name]['p50']:>9.2f}   p99 {summary[name]['p99']:>9.2f}")
    hint = keep_up_hint(report, options)
    if hint is not None:
        typer.echo(f"note: {hint}", err=True)
    if report.out is not None:
        typer.echo(f"wrote {report.out}")


def is_loopback(host: str) -> bool:
    """Whether ``host`` only listens on this machine (localhost, 127.0.0.0/8, ::1)."""
    import ipaddress

    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


command = typer.main.get_command(app)
"""The click command the ``gridgen.commands`` entry point names."""
