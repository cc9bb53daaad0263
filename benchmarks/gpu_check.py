"""GPU check, prepared to run in a few minutes on one accelerator: training-step throughput of every model at
the paper's sizes, then a bounded slice of the paper's protocol for prednet and prednet_taa.

    python benchmarks/gpu_check.py [--out gpu_check] [--steps 5] [--batches 1,8] [--protocol-iterations 100]

Part 1, per model (2 × 128 × 128 grids, 20-frame windows, the "t+5" extrapolation loss): seconds per optimiser
step, samples/s and peak memory for each batch size in ``--batches``, in bf16 autocast, eager and with
``torch.compile`` (its compile time reported apart; ``--no-compile`` skips it). Part 2: ``train-models fit``
on ``--drives`` synthetic drives with the reference preset cut to ``--protocol-epochs`` × ``--protocol-
iterations`` per stage, for prednet and prednet_taa, then ``evaluate`` (with the baselines) and ``compare``;
it prints the steps/s measured and the full protocol's projected time (2 × 100 × 500 steps).

Without CUDA it stops with a message, unless ``--allow-cpu`` (used by the tests, at tiny sizes).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import torch
from _project import compare

import models
from pipelines.config import TrainConfig
from pipelines.train import build_model, stage_loss

FULL_PROTOCOL_STEPS = 2 * 100 * 500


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
    label = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"device: {label}, torch {torch.__version__}")
    header = ("model", "batch", "mode", "s/step", "samples/s", "peak MiB", "1st step s")
    print("".join(f"{h:<13}" if k == 0 else f"{h:>11}" for k, h in enumerate(header)))
    modes = [False] if args.no_compile else [False, True]
    for name in [m for m in args.models.split(",") if m]:
        for batch in (int(b) for b in args.batches.split(",")):
            for compiled in modes:
                r = step_seconds(name, batch, args.size, args.steps, device, compiled)
                mode = "compile" if compiled else "eager"
                print(
                    f"{name:<13}{batch:>11}{mode:>11}{r['s_per_step']:>11.3f}{r['samples_s']:>11.2f}"
                    f"{r['peak_mib']:>11.0f}{r['first_s']:>11.1f}",
                    flush=True,
                )
    if not args.skip_protocol:
        protocol(args)


if __name__ == "__main__":
    main()
