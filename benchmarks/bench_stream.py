"""``gridgen stream`` latency per model: grid update, prediction and end to end, p50/p99 per sweep.

    python benchmarks/bench_stream.py [--work bench_stream] [--frames 100] [--horizon 15]
                                      [--models prednet,prednet_taa] [--threads 1,2] [--checkpoint RUN ...]

Streams one synthetic 128 × 128 drive (``gridgen synth``, default grid) with ``--rate 0`` (each sweep as
soon as the previous one is published, so no sweep waits or is dropped) through every model, writing
grids and predictions to an MCAP file as ``gridgen stream --out`` does, and prints grid_ms, predict_ms and
end_to_end_ms (p50/p99) per model and torch thread count, against the issue's target: end-to-end p99 under
100 ms per sweep (a 10 Hz LiDAR). Latency does not depend on the weights, so each model is built at its
``--preset cpu`` size (and the preset's pool and crop) with its initial weights unless ``--checkpoint``
gives trained runs. Predictions run under ``torch.inference_mode``; PredNet's plain layers run
channels-last (its default).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from _machine import describe

import models
from gridgen.synth import synthesize_kitti
from models.layers import GATE_ORDER
from pipelines.config import load_train_config
from pipelines.stream import StreamOptions, stream

LEARNED = ("prednet", "prednet_taa", "prednet_saa", "predrnnpp", "cdna", "convlstm")
TARGET_MS = 100.0


def cpu_checkpoint(name: str, folder: Path) -> Path:
    """A checkpoint of ``name`` at its cpu-preset size with the preset's grid settings (initial weights)."""
    config = load_train_config(None, [f"model={name}"], preset="cpu")
    grid = 128 // config.pool if not config.crop else config.crop
    kwargs = models.grid_kwargs(name, dict(config.model_kwargs), (grid, grid))
    torch.manual_seed(0)
    model = models.build(name, **kwargs)
    path = folder / f"{name}.pt"
    settings = {
        "n_context": config.n_context,
        "window": config.window,
        "pool": config.pool,
        "crop": config.crop,
    }
    torch.save(
        {
            "model_name": name,
            "model_kwargs": kwargs,
            "model": model.state_dict(),
            "gate_order": GATE_ORDER,
            "config": settings,
        },
        path,
    )
    return path


def main() -> None:
    """Parse the options, stream the drive through every model, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("bench_stream"))
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--horizon", type=int, default=15)
    parser.add_argument("--models", default=",".join(LEARNED))
    parser.add_argument("--threads", default="1,2", help="torch thread counts to try, comma-separated")
    parser.add_argument("--checkpoint", type=Path, nargs="*", default=[], help="trained runs instead")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    logs = args.work / "logs"
    if not logs.exists():
        synthesize_kitti(logs, drives=1, frames=args.frames, seed=0)
    log = next(p for p in logs.rglob("*_drive_*_sync") if p.is_dir())
    runs = list(args.checkpoint) or [cpu_checkpoint(n, args.work) for n in args.models.split(",") if n]
    print(f"# {describe()}")
    print(f"# {args.frames} sweeps of a synthetic 128 × 128 drive, --rate 0, --horizon {args.horizon}")
    header = f"{'model':<12} {'threads':>7} | {'grid p50':>8} {'p99':>7} | {'predict p50':>11} {'p99':>7} |"
    print(header + f" {'end-to-end p50':>14} {'p99':>7} | < {TARGET_MS:.0f} ms")
    for run in runs:
        for threads in (int(t) for t in args.threads.split(",")):
            torch.set_num_threads(threads)
            options = StreamOptions(rate=0.0, horizon=args.horizon, out=args.work / "stream.mcap")
            start = time.perf_counter()
            report = stream(log, run, options)
            s = report.summary()
            g, p, e = s["grid_ms"], s["predict_ms"], s["end_to_end_ms"]
            verdict = "yes" if e["p99"] < TARGET_MS else "NO"
            print(
                f"{report.model:<12} {threads:>7} | {g['p50']:>8.2f} {g['p99']:>7.2f} | {p['p50']:>11.2f} "
                f"{p['p99']:>7.2f} | {e['p50']:>14.2f} {e['p99']:>7.2f} | {verdict}"
                f"   ({report.sweeps} sweeps, {time.perf_counter() - start:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    sys.exit(main())
