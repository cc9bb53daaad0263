"""GPU check, prepared to run in a few minutes on one accelerator: training-step throughput of every model at
the paper's sizes, the largest batch that fits, the projected time of a full ``--preset paper`` fit, stream
latency, then a bounded slice of the paper's protocol for prednet and prednet_taa.

    python benchmarks/gpu_check.py [--out gpu_check] [--steps 5] [--batches 1,8] [--max-batch 256]
                                   [--stream-frames 40] [--protocol-iterations 100]

Part 1, per model (2 × 128 × 128 grids, 20-frame windows, the "t+5" extrapolation loss): seconds per optimiser
step, samples/s and peak memory for each batch size in ``--batches``, in bf16 autocast, eager and with
``torch.compile`` (its compile time reported apart; ``--no-compile`` skips it). After each model: the
projected wall time of a full ``--preset paper`` fit (its optimiser steps at its batch size, from the step
time measured at that batch, validation not included), and the largest batch that fits (doubling from 1
up to ``--max-batch`` until the accelerator runs out of memory; on the CPU only up to the cap). Part 2:
``gridgen stream`` latency at 128 × 128 of every model at the paper's sizes (initial weights; latency does
not depend on them), on the path the stream takes by default there (``models.fast_path``), over one
synthetic drive of ``--stream-frames`` sweeps at ``--rate 0`` (``--stream-frames 0`` skips it). Part 3:
``train-models fit`` on ``--drives`` synthetic drives with the reference preset cut to ``--protocol-epochs`` ×
``--protocol-iterations`` per stage, for prednet and prednet_taa, then ``evaluate`` (with the baselines) and
``compare``; it prints the steps/s measured and the full protocol's projected time (2 × 100 × 500 steps).

Without CUDA it stops with a message, unless ``--allow-cpu`` (used by the tests, at tiny sizes).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import torch
from _project import compare, initial_checkpoint

import models
from pipelines.config import TrainConfig, load_train_config
from pipelines.train import build_model, stage_loss

FULL_PROTOCOL_STEPS = 2 * 100 * 500
PAPER = load_train_config(None, [], preset="paper")
PAPER_STEPS = len(PAPER.stages) * PAPER.epochs * PAPER.iterations
"""Optimiser steps of a full ``--preset paper`` fit (every stage, 200 epochs of 500 steps), at batch
``PAPER.batch_size``."""


def step_seconds(name: str, batch: int, size: int, steps: int, device: torch.device, compile_: bool) -> dict:
    """Mean step time after warm-up, peak memory and (compiled) the first-step compile time of one model."""
    torch.manual_seed(0)
    model, _ = build_model(name, {}, size)
    model.to(device)
    net = torch.compile(model) if compile_ else model
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    frames = torch.rand(batch, 20, 2, size, size, device=device)
    config = TrainConfig(model=name)
    cast = torch.autocast(device.type, dtype=torch.bfloat16)

    def one() -> None:
        with cast:
            loss = stage_loss(net, frames, "t+5", config, False)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    start = time.perf_counter()
    one()
    sync(device)
    first = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(steps):
        one()
    sync(device)
    mean = (time.perf_counter() - start) / steps
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else float("nan")
    return {"s_per_step": mean, "samples_s": batch / mean, "peak_mib": peak, "first_s": first}


def out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` is the accelerator running out of memory (CUDA's OutOfMemoryError, or its message)."""
    return isinstance(exc, torch.cuda.OutOfMemoryError) or "out of memory" in str(exc).lower()


def largest_batch(name: str, size: int, device: torch.device, cap: int) -> tuple[int, bool]:
    """(largest batch of 1, 2, 4, … ≤ ``cap`` whose training step fits, whether it was the memory that
    stopped the doubling rather than the cap); 0 when not even batch 1 fits."""
    fits, batch = 0, 1
    while batch <= cap:
        try:
            step_seconds(name, batch, size, 1, device, False)
        except RuntimeError as exc:  # CUDA's OutOfMemoryError is one
            if not out_of_memory(exc):
                raise
            if device.type == "cuda":
                torch.cuda.empty_cache()
            return fits, True
        fits, batch = batch, batch * 2
    return fits, False


def stream_latency(name: str, work: Path, frames: int, device: torch.device) -> tuple[str, dict]:
    """(the path's line, the stream's summary) of ``name`` at the paper's size on one synthetic 128 × 128
    drive of ``frames`` sweeps, streamed at ``--rate 0`` on ``device`` with the default path."""
    from gridgen.synth import synthesize_kitti
    from pipelines.stream import StreamOptions, stream

    logs = work / f"stream_logs_{frames}"
    if not logs.exists():
        synthesize_kitti(logs, drives=1, frames=frames, seed=3)
    (log,) = sorted(p for p in logs.rglob("*_drive_*_sync") if p.is_dir())
    checkpoint = initial_checkpoint(name, work / "stream_runs", preset="reference")  # 128², pool 1
    options = StreamOptions(rate=0.0, horizon=15, out=work / "stream.mcap", device=device.type)
    report = stream(log, checkpoint, options)
    return report.path.line(), report.summary()


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def protocol(args: argparse.Namespace) -> None:
    """A bounded slice of the paper's protocol for prednet and prednet_taa, timed, then evaluated."""
    bin_ = Path(sys.executable).parent
    work: Path = args.out
    shards = work / "shards"
    if not shards.exists():
        subprocess.run(
            [
                str(bin_ / "gridgen"),
                "synth",
                str(work / "logs"),
                "--drives",
                str(args.drives),
                "--frames",
                "200",
                "--seed",
                "2",
                "--quiet",
            ],
            check=True,
        )
        subprocess.run(
            [str(bin_ / "gridgen"), "convert", str(work / "logs"), "-o", str(shards), "-q"], check=True
        )
    val, test = f"2000_01_01_drive_{args.drives - 1:04d}_sync", f"2000_01_01_drive_{args.drives:04d}_sync"
    reports = []
    for name in ("prednet", "prednet_taa"):
        run = work / "runs" / name
        steps = 2 * args.protocol_epochs * args.protocol_iterations
        start = time.perf_counter()
        subprocess.run(
            [
                str(bin_ / "train-models"),
                "fit",
                "--data",
                str(shards),
                "--model",
                name,
                "--out",
                str(run),
                "--preset",
                "reference",
                f"epochs={args.protocol_epochs}",
                f"iterations={args.protocol_iterations}",
                f'val_logs=["{val}"]',
                f'test_logs=["{test}"]',
                "progress=false",
                f"device={args.device}",
                *args.settings,
            ],
            check=True,
        )
        seconds = time.perf_counter() - start
        full_h = seconds / steps * FULL_PROTOCOL_STEPS / 3600
        print(
            f"protocol {name}: {steps} steps in {seconds:.0f} s ({steps / seconds:.2f} steps/s, validation "
            f"included); the full reference protocol would take ≈ {full_h:.1f} h",
            flush=True,
        )
        report = work / "reports" / name
        subprocess.run(
            [
                str(bin_ / "train-models"),
                "evaluate",
                "--checkpoint",
                str(run),
                "--data",
                str(shards),
                "--out",
                str(report),
                "--device",
                args.device,
            ],
            check=True,
            capture_output=True,
        )
        reports.append(str(report))
    table = compare(reports, work / "report")
    print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("gpu_check"))
    parser.add_argument("--models", default=",".join(models.names(baselines=False)))
    parser.add_argument("--size", type=int, default=128, help="Grid size (the paper: 128).")
    parser.add_argument("--steps", type=int, default=5, help="Timed steps per measurement.")
    parser.add_argument("--batches", default="1,8", help="Batch sizes to time.")
    parser.add_argument("--no-compile", action="store_true", help="Skip the torch.compile measurements.")
    parser.add_argument(
        "--max-batch", type=int, default=256, help="Largest batch to try when finding what fits (0: skip)."
    )
    parser.add_argument(
        "--stream-frames", type=int, default=40, help="Sweeps of the stream latency drive (0: skip)."
    )
    parser.add_argument("--drives", type=int, default=6, help="Synthetic drives for the protocol slice.")
    parser.add_argument("--protocol-epochs", type=int, default=2)
    parser.add_argument("--protocol-iterations", type=int, default=100)
    parser.add_argument("--skip-protocol", action="store_true")
    parser.add_argument(
        "--allow-cpu", action="store_true", help="Run on the CPU when there is no GPU (tests)."
    )
    parser.add_argument("settings", nargs="*", help="Extra key=value settings for the protocol's fit.")
    args = parser.parse_args()
    if not torch.cuda.is_available() and not args.allow_cpu:
        raise SystemExit("gpu_check: no CUDA device here; nothing measured (--allow-cpu runs it on the CPU)")
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    args.device = device.type
    args.out.mkdir(parents=True, exist_ok=True)
    label = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"device: {label}, torch {torch.__version__}")
    header = ("model", "batch", "mode", "s/step", "samples/s", "peak MiB", "1st step s")
    print("".join(f"{h:<13}" if k == 0 else f"{h:>11}" for k, h in enumerate(header)))
    modes = [False] if args.no_compile else [False, True]
    names = [m for m in args.models.split(",") if m]
    for name in names:
        at_paper_batch: dict[str, float] = {}
        for batch in (int(b) for b in args.batches.split(",")):
            for compiled in modes:
                r = step_seconds(name, batch, args.size, args.steps, device, compiled)
                mode = "compile" if compiled else "eager"
                if batch == PAPER.batch_size:
                    at_paper_batch[mode] = r["s_per_step"]
                print(
                    f"{name:<13}{batch:>11}{mode:>11}{r['s_per_step']:>11.3f}{r['samples_s']:>11.2f}"
                    f"{r['peak_mib']:>11.0f}{r['first_s']:>11.1f}",
                    flush=True,
                )
        projected = ", ".join(
            f"{seconds * PAPER_STEPS / 3600:.1f} h {mode}" for mode, seconds in at_paper_batch.items()
        )
        if projected:
            print(f"  {name}: a full --preset paper fit ({PAPER_STEPS:,} steps at batch {PAPER.batch_size}) "
                  f"would take ≈ {projected} (optimiser steps only)", flush=True)  # fmt: skip
        if args.max_batch:
            fits, by_memory = largest_batch(name, args.size, device, args.max_batch)
            why = (
                "the next doubling ran out of memory"
                if by_memory
                else f"the cap, --max-batch {args.max_batch}"
            )
            print(f"  {name}: largest batch that fits: {fits} ({why})", flush=True)
    if args.stream_frames:
        print(f"stream latency, 128 × 128, horizon 15, {args.stream_frames} sweeps at --rate 0 (ms):")
        for name in names:
            line, summary = stream_latency(name, args.out, args.stream_frames, device)
            e2e, pred = summary["end_to_end_ms"], summary["predict_ms"]
            print(f"  {name:<13} predict p50 {pred['p50']:>8.2f} p99 {pred['p99']:>8.2f}   end-to-end "
                  f"p50 {e2e['p50']:>8.2f} p99 {e2e['p99']:>8.2f}   {line}", flush=True)  # fmt: skip
    if not args.skip_protocol:
        protocol(args)


if __name__ == "__main__":
    main()
