"""``gridgen stream`` latency per model: grid update, prediction and end to end, p50/p99 per sweep.

    python benchmarks/bench_stream.py [--work bench_stream] [--frames 100] [--horizon 15]
                                      [--models prednet,prednet_taa] [--threads 1,2]
                                      [--steps eager,compiled,compiled-bf16,default] [--repeat 2]
                                      [--checkpoint RUN ...]

Streams one synthetic 128 × 128 drive (``gridgen synth``, default grid) with ``--rate 0`` (each sweep as
soon as the previous one is published, so no sweep waits or is dropped) through every model, writing
grids and predictions to an MCAP file as ``gridgen stream --out`` does, and prints grid_ms, predict_ms and
end_to_end_ms (p50/p99) per model, torch thread count and step (``eager``: ``--no-compile --precision fp32``;
``compiled``: ``--compile --precision fp32``, ``models.compiled``; ``compiled-bf16``: ``--compile
--precision bf16``; ``default``: no flags, the path ``models.fast_path.choose_path`` takes here), against
the issue's target: end-to-end p99 under 100 ms per sweep (a 10 Hz LiDAR). ``start s`` is the time before
the first sweep (loading, warm-up and the compile). Each row pools the sweeps of ``--repeat`` streams, run
interleaved with the other steps' (eager, compiled, bf16, eager, …) so that a slow spell of a shared
machine hits every step alike; each row after the first ends with its end-to-end p99 as a fraction of the
first row's. ``bf16 Δ`` is how far
the bfloat16 predictions of the log are from the float32 ones: the share of stored (uint8) cells that
differ, and the mean absolute difference of the masses. Latency does not depend on the weights, so each
model is built at its ``--preset cpu`` size (and the preset's pool and crop) with its initial weights
unless ``--checkpoint`` gives trained runs (``bf16 Δ`` is only telling for trained runs). Predictions run
under ``torch.inference_mode``; PredNet's plain layers run channels-last (its default).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _machine import describe
from _project import initial_checkpoint

from gridgen.shards import quantize_masses
from gridgen.synth import synthesize_kitti
from pipelines.stream import TIMINGS, StreamOptions, percentiles, stream

LEARNED = ("prednet", "prednet_taa", "prednet_saa", "predrnnpp", "cdna", "convlstm")
TARGET_MS = 100.0
STEPS = {
    "eager": {"compile": False, "precision": "fp32"},
    "compiled": {"compile": True, "precision": "fp32"},
    "compiled-bf16": {"compile": True, "precision": "bf16"},
    "default": {},
}
"""Each --steps name and the StreamOptions it streams with (``default``: what ``gridgen stream`` chooses
here without flags, ``models.fast_path.choose_path``)."""


def main() -> None:
    """Parse the options, stream the drive through every model, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("bench_stream"))
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--horizon", type=int, default=15)
    parser.add_argument("--models", default=",".join(LEARNED))
    parser.add_argument("--threads", default="1,2", help="torch thread counts to try, comma-separated")
    parser.add_argument("--steps", default=",".join(STEPS), help=f"of {', '.join(STEPS)}, comma-separated")
    parser.add_argument("--repeat", type=int, default=2, help="streams per row, interleaved across steps")
    parser.add_argument("--checkpoint", type=Path, nargs="*", default=[], help="trained runs instead")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    logs = args.work / f"logs_{args.frames}"
    if not logs.exists():
        synthesize_kitti(logs, drives=1, frames=args.frames, seed=0)
    log = next(p for p in logs.rglob("*_drive_*_sync") if p.is_dir())
    runs = list(args.checkpoint) or [initial_checkpoint(n, args.work) for n in args.models.split(",") if n]
    print(f"# {describe()}")
    print(
        f"# {args.frames} sweeps of a synthetic 128 × 128 drive, --rate 0, --horizon {args.horizon}, "
        f"{args.repeat} streams per row (interleaved), percentiles over all their sweeps"
    )
    steps = [m for m in args.steps.split(",") if m]
    if not set(steps) <= set(STEPS):
        parser.error(f"--steps takes {', '.join(STEPS)}, got {args.steps!r}")
    header = f"{'model':<12} {'threads':>7} {'step':>13} | {'grid p50':>8} {'p99':>7} | {'predict p50':>11}"
    print(header + f" {'p99':>7} | {'end-to-end p50':>14} {'p99':>7} | start s | < {TARGET_MS:.0f} ms")
    for run in runs:
        for threads in (int(t) for t in args.threads.split(",")):
            torch.set_num_threads(threads)
            timings = {step: {k: [] for k in TIMINGS} for step in steps}
            started = {step: [] for step in steps}
            predicted: dict[str, np.ndarray] = {}
            for _ in range(args.repeat):  # interleaved, so a slow spell of the machine hits every step alike
                for step in steps:
                    options = StreamOptions(
                        rate=0.0, horizon=args.horizon, out=args.work / "stream.mcap", **STEPS[step]
                    )
                    sweeps: list = []
                    start = time.perf_counter()
                    report = stream(log, run, options, on_sweep=sweeps.append)
                    started[step].append(time.perf_counter() - start - report.seconds)
                    predicted[step] = np.stack([sweep.predictions for sweep in sweeps])
                    for k in TIMINGS:
                        timings[step][k] += report.timings[k]
            first_p99 = None
            for step in steps:
                g, p, e = (percentiles(timings[step][k]) for k in TIMINGS)
                verdict = "yes" if e["p99"] < TARGET_MS else "NO "
                notes = f"   {e['p99'] / first_p99:.2f} × {steps[0]}" if first_p99 else ""
                first_p99 = first_p99 or e["p99"]
                if step.endswith("bf16") and "eager" in predicted:
                    notes += "   bf16 Δ " + bf16_difference(predicted[step], predicted["eager"])
                print(
                    f"{report.model:<12} {threads:>7} {step:>13} | {g['p50']:>8.2f} {g['p99']:>7.2f} | "
                    f"{p['p50']:>11.2f} {p['p99']:>7.2f} | {e['p50']:>14.2f} {e['p99']:>7.2f} | "
                    f"{np.median(started[step]):>7.1f} | {verdict}{notes}",
                    flush=True,
                )


def bf16_difference(bf16: np.ndarray, float32: np.ndarray) -> str:
    """Share of stored uint8 cells that differ, and the mean |Δ| of the masses, of two streams' rollouts."""
    stored = [quantize_masses(m[..., 0, :, :], m[..., 1, :, :]) for m in (bf16, float32)]
    differ = float(np.mean(stored[0] != stored[1]))
    return f"{100 * differ:.1f} % cells, mean |Δm| {np.abs(bf16 - float32).mean():.1e}"


if __name__ == "__main__":
    sys.exit(main())
