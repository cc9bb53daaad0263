"""Learned models against the baselines on a synthetic benchmark, every model trained with ``--preset cpu``.

    python benchmarks/bench_predict.py [--work bench_predict] [--seed 1] [--models prednet,prednet_taa]

Builds the benchmark with the project's own commands: ``gridgen synth`` (``--train 8 --val 2 --test 6``
drives of ``--frames 310`` sweeps, so the test drives hold 60 non-overlapping windows of 5 + 25 frames:
with 30, the 95 % interval of IS at 2.5 s is about ±3, as wide as the differences it has to separate),
``gridgen convert``, then for each model ``train-models fit --preset cpu`` and ``train-models evaluate``
(which scores persistence, ego_persistence and flow on the same windows), and ``train-models compare``.
It prints the results table (IS, MSE, MOBBM ± 95 % CI over 0.1–1.5 s and at 2.5 s, training minutes),
the standings of each model against persistence and its paired differences on the same windows, the same
against plain ``prednet`` (the paper's claim), and the wall time of every step; the table, its CSV and
the horizon plot are written to WORK/report.* (WORK/report_vs_prednet.* ranked against prednet).

Then every model and baseline is scored on the **real** KITTI sequence in ../shared/data (when present:
converted with ``--nominal-rate 10 --poses icp``; 5 + 15 frames, a window every 5 frames), on the model's
grid and at the shard's native 128 × 128 (the model's predictions upsampled): WORK/report_real.* and
WORK/report_real_native.*, with the paired differences to persistence, and to ``ego_persistence`` for a
model given the planned motion (``model_kwargs.condition="ego_plan"``), which uses the same information.
Steps whose outputs exist are reused (``--fresh`` redoes everything), so an interrupted benchmark continues
where it stopped.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from _machine import describe
from _project import after_table, compare, evaluate_real, real_shards

LEARNED = ("prednet", "prednet_taa", "prednet_saa", "predrnnpp", "cdna", "convlstm")
BIN = Path(sys.executable).parent


def run(*args: str) -> float:
    """Run one project command (its output passed through on failure); return its wall time in s."""
    start = time.perf_counter()
    done = subprocess.run([str(BIN / args[0]), *args[1:]], capture_output=True, text=True)
    if done.returncode != 0:
        sys.stderr.write(done.stdout + done.stderr)
        raise SystemExit(f"failed: {' '.join(args)}")
    return time.perf_counter() - start


def run_parallel(commands: list[list[str]], jobs: int) -> dict[str, float]:
    """Run ``fit`` commands ``jobs`` at a time, each on 1 / jobs of the cores; {"fit MODEL": seconds}."""
    env = dict(os.environ)
    if jobs > 1:
        env["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // jobs))
    pending, running, times = list(commands), [], {}
    while pending or running:
        while pending and len(running) < jobs:
            args = pending.pop(0)
            log_path = Path(args[args.index("--out") + 1]).with_suffix(".log")
            log_path.parent.mkdir(parents=True, exist_ok=True)
            log = open(log_path, "w")  # noqa: SIM115
            proc = subprocess.Popen(
                [str(BIN / args[0]), *args[1:]], stdout=log, stderr=subprocess.STDOUT, env=env
            )
            running.append((proc, args, log, time.perf_counter()))
        time.sleep(1.0)
        for item in list(running):
            proc, args, log, started = item
            if proc.poll() is None:
                continue
            running.remove(item)
            log.close()
            model = args[args.index("--model") + 1]
            if proc.returncode != 0:
                raise SystemExit(f"failed: {' '.join(args)} (see {log.name})")
            times[f"fit {model}"] = time.perf_counter() - started
            print(f"trained {model} in {times[f'fit {model}'] / 60:.1f} min", flush=True)
    return times


def score_real(work: Path, real: Path, names: list[str], settings: list[str]) -> float:
    """Every trained model and the baselines on the real sequence, on the model grid and at native
    resolution; prints both tables and returns the wall time."""
    start = time.perf_counter()
    plan = any("ego_plan" in s for s in settings)
    for resolution, suffix in (("model", ""), ("native", "_native")):
        reports = [
            str(
                evaluate_real(
                    ["--checkpoint", str(work / "runs" / m)],
                    real,
                    work / f"reports_real{suffix}" / m,
                    resolution,
                )
            )
            for m in names
        ]
        if not reports:
            source = ["--model", "persistence", "--preset", "cpu"]
            reports = [
                str(evaluate_real(source, real, work / f"reports_real{suffix}" / "persistence", resolution))
            ]
        table = compare(reports, work / f"report_real{suffix}")
        where = "the model grid" if resolution == "model" else "native 128 × 128, predictions upsampled"
        print(f"\nthe real KITTI sequence ({where}):\n")
        print(table)
        if plan and names:
            against = compare(reports, work / f"report_real{suffix}_vs_ego", against="ego_persistence")
            print("against ego_persistence (the same planned motion):")
            print(after_table(against))
    return time.perf_counter() - start


def drive(k: int) -> str:
    return f"2000_01_01_drive_{k:04d}_sync"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=Path("bench_predict"), help="Working folder.")
    parser.add_argument("--seed", type=int, default=1, help="World seed of the synthetic drives.")
    parser.add_argument("--train", type=int, default=8, help="Training drives.")
    parser.add_argument("--val", type=int, default=2, help="Validation drives.")
    parser.add_argument("--test", type=int, default=6, help="Test drives (10 windows each).")
    parser.add_argument("--frames", type=int, default=310, help="Sweeps per drive.")
    parser.add_argument("--models", default=",".join(LEARNED), help="Comma-separated models to train.")
    parser.add_argument("--preset", default="cpu", help="Training preset of every model.")
    parser.add_argument("--fresh", action="store_true", help="Delete WORK first.")
    parser.add_argument("--jobs", type=int, default=1, help="Models trained at once (cores shared out).")
    parser.add_argument("settings", nargs="*", help="Extra key=value training settings for every model.")
    args = parser.parse_args()
    work: Path = args.work
    if args.fresh and work.exists():
        shutil.rmtree(work)
    n = args.train + args.val + args.test
    val = [drive(k) for k in range(args.train + 1, args.train + args.val + 1)]
    test = [drive(k) for k in range(args.train + args.val + 1, n + 1)]
    split = [f"val_logs={val}".replace("'", '"'), f"test_logs={test}".replace("'", '"')]
    times: dict[str, float] = {}
    print(f"machine: {describe()}")
    print(f"benchmark: seed {args.seed}, {args.train}/{args.val}/{args.test} drives of {args.frames} sweeps")
    if not (work / "shards" / f"{drive(n)}.h5").exists():
        times["synth"] = run(
            "gridgen",
            "synth",
            str(work / "logs"),
            "--drives",
            str(n),
            "--frames",
            str(args.frames),
            "--seed",
            str(args.seed),
            "--quiet",
        )
        times["convert"] = run("gridgen", "convert", str(work / "logs"), "-o", str(work / "shards"), "-q")
    reports, jobs = [], []
    names = [m for m in args.models.split(",") if m]
    for model in names:
        run_dir = work / "runs" / model
        if not (run_dir / "best.pt").exists():
            fit = ["train-models", "fit", "--data", str(work / "shards"), "--model", model]
            fit += ["--out", str(run_dir), "--preset", args.preset, *split, "progress=false", "--overwrite"]
            jobs.append(fit + args.settings)
    times.update(run_parallel(jobs, args.jobs))
    for model in names:
        run_dir, report = work / "runs" / model, work / "reports" / model
        if not (report / "metrics.json").exists() or f"fit {model}" in times:
            times[f"evaluate {model}"] = run(
                "train-models", "evaluate", "--checkpoint", str(run_dir), "--data", str(work / "shards"),
                "--out", str(report), *split,
            )  # fmt: skip
        reports.append(str(report))
    if not reports:  # the baselines alone, on the windows the preset would score
        report = work / "reports" / "persistence"
        times["evaluate baselines"] = run(
            "train-models",
            "evaluate",
            "--model",
            "persistence",
            "--preset",
            args.preset,
            "--data",
            str(work / "shards"),
            "--out",
            str(report),
            *split,
        )
        reports.append(str(report))
    table = compare(reports, work / "report")
    print()
    print(table)
    if "prednet" in names and len(names) > 1:  # the paper's claim: attention against plain PredNet
        against = compare(reports, work / "report_vs_prednet", against="prednet")
        print("against plain PredNet on the same windows:")
        print(after_table(against))
    real = real_shards(work)
    if real is not None:
        times["evaluate on the real sequence"] = score_real(work, real, names, settings=args.settings)
    print("wall time per step:")
    for step, seconds in times.items():
        print(f"  {step:<24} {seconds / 60:6.1f} min")
    print(f"table: {work / 'report.md'}, plot: {work / 'report_horizon.png'}")


if __name__ == "__main__":
    main()
