"""Train the checkpoints shipped in ``pipelines/pretrained/`` from a fixed seed, score them, write cards.

    python benchmarks/train_pretrained.py [--work train_pretrained] [--install]

The recipe (issue 17), with the project's own commands only:

1. ``gridgen synth --world varied --seed 101``: 60 training and 4 validation drives of 100 sweeps (many
   short drives: each draws its own streets, traffic, ego behaviour (standing, creeping, stop-and-go,
   cruising) and LiDAR, and a quarter of the windows see a grid still filling up, as the first seconds of
   every log do); ``gridgen convert`` with the default grid.
2. ``train-models fit --model prednet --preset cpu``: ``pretrained`` takes the past ego motion (the cpu
   preset's ``condition="ego_past"``); ``pretrained-plan`` also the planned motion of the steps it predicts
   (``model_kwargs.condition="ego_plan"``), one after the other on every core.
3. Scores, beside persistence, ego_persistence and flow on the same windows: 6 test drives of an unseen
   world seed (202; 60 windows of 5 + 25 frames), and the real KITTI sequence of ../shared/data (5 + 15
   frames, a window every 5 frames) on the model grid and at native 128 × 128.
4. ``WORK/cards/prednet_cpu{,_plan}.md``: the model cards (data, recipe, standings, machine); with
   ``--install`` the weights and cards are copied into ``pipelines/pretrained/``.

Finished steps are reused (``--fresh`` starts over).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from _machine import describe
from _project import BIN, after_table, command, compare, evaluate_real, real_shards

REPO = Path(__file__).resolve().parents[1]
PACKAGED = REPO / "pipelines" / "pretrained"
TRAIN_SEED, TEST_SEED = 101, 202
N_TRAIN, N_VAL, TRAIN_FRAMES = 60, 4, 100
N_TEST, TEST_FRAMES = 6, 310
VARIANTS = {
    "prednet_cpu": ("pretrained", []),
    "prednet_cpu_plan": ("pretrained-plan", ['model_kwargs.condition="ego_plan"']),
}


def drive(k: int) -> str:
    return f"2000_01_01_drive_{k:04d}_sync"


def synth(out: Path, drives: int, frames: int, seed: int) -> Path:
    """``drives`` varied-world drives of ``frames`` sweeps of ``seed``, converted; the shards folder."""
    shards = out / "shards"
    if not (shards / f"{drive(drives)}.h5").exists():
        command("gridgen", "synth", str(out / "logs"), "--drives", str(drives), "--frames", str(frames),
                "--seed", str(seed), "--world", "varied", "-q")  # fmt: skip
        command("gridgen", "convert", str(out / "logs"), "-o", str(shards), "-q")
    return shards


def fit_all(train: Path, work: Path) -> dict[str, float]:
    """Each variant trained in turn on every core (the first is usable while the second trains); minutes."""
    val = [drive(k) for k in range(N_TRAIN + 1, N_TRAIN + N_VAL + 1)]
    split = f"val_logs={val}".replace("'", '"')
    minutes = {}
    for name, (_, extra) in VARIANTS.items():
        run = work / "runs" / name
        if (run / "model.safetensors").exists():
            continue
        args = ["fit", "--data", str(train), "--model", "prednet", "--preset", "cpu", "--out", str(run)]
        args += [split, "progress=false", "--overwrite", *extra]
        run.mkdir(parents=True, exist_ok=True)
        started = time.perf_counter()
        with open(run.with_suffix(".log"), "w") as log:
            fit = subprocess.run([str(BIN / "train-models"), *args], stdout=log, stderr=subprocess.STDOUT)
            if fit.returncode:
                raise SystemExit(f"fit {name} failed (see {log.name})")
        minutes[name] = (time.perf_counter() - started) / 60
    return minutes


def trained_minutes(report: Path) -> float | None:
    """The training minutes a report's metadata carries (the run's own clock: training and validation)."""
    seconds = json.loads((report / "metrics.json").read_text())["meta"].get("train_seconds")
    return seconds / 60 if seconds else None


def card(name: str, tables: dict[str, str], minutes: float | None) -> str:
    """The model card of one variant."""
    packaged, extra = VARIANTS[name]
    plan = bool(extra)
    suffix = f" {extra[0]}" if extra else ""
    given = (
        "the past ego motion and the planned motion of every step it predicts"
        if plan
        else "the past ego motion"
    )
    lines = [
        f"# `{packaged}`: PredNet, cpu preset, {given}",
        "",
        f"`--checkpoint {packaged}` (`train-models evaluate/predict`, `gridgen stream`) and `train-models "
        f"fit --init {packaged}` use this file, `{name}.safetensors` (float32 weights, build arguments and "
        "window settings in its metadata).",
        "",
        "## Model",
        "",
        "`prednet` at `--preset cpu`: stacks (2, 16, 32, 64), R_0 16 channels, the evidential head (valid "
        "masses "
        "for any input), a global grid motion blended per cell with the unmoved grid, on grids pooled 2 × to "
        f'64 × 64 cells of 2/3 m, 5 context frames. `condition="{"ego_plan" if plan else "ego_past"}"`: '
        + (
            "each step is handed the planned relative pose of the next grid (on a vehicle: the planner's "
            "trajectory), so it compares with `ego_persistence`, which uses the same information."
            if plan
            else "each observed grid comes with the ego motion since the grid before (odometry every vehicle "
            "has); past the context it assumes the last one (constant velocity). It needs no future poses."
        ),
        "",
        "## Data and recipe",
        "",
        f"Only synthetic data: `gridgen synth --world varied --seed {TRAIN_SEED}`, {N_TRAIN} training and "
        f"{N_VAL} validation drives of {TRAIN_FRAMES} sweeps (10 Hz), every drive drawing its streets, "
        "parking, "
        "vegetation and clutter, its traffic, how the ego drives (standing, creeping, stop-and-go, urban, "
        "cruising) and its LiDAR (HDL-64E, HDL-32E, VLP-32C or OS-1-128 at 1.5–2.0 m, with noise, dropouts "
        "and blocked sectors); the default grid (128 × 128 of 1/3 m, vehicle frame). Trained by "
        f"`benchmarks/train_pretrained.py`: `train-models fit --model prednet --preset cpu{suffix}`, "
        "the two-stage protocol (t+1, then t+5) with the preset's 2 × 3 epochs of 200 steps, seed 123, "
        "best-on-validation weights."
        + (
            f" Training took {minutes:.1f} min on the machine below (the run's own clock: training and "
            "validation)."
            if minutes
            else ""
        ),
        "",
        "No real data was trained on. The real KITTI sequence below is only scored.",
        "",
        "## Standings",
        "",
        f"Machine: {describe()}.",
        "",
    ]
    for title, table in tables.items():
        lines += [f"### {title}", "", table.strip(), ""]
    lines += [
        "## Limits",
        "",
        "- Trained at 64 × 64 cells of 2/3 m: predictions are that coarse (`--resolution native` scores them "
        "upsampled). Grids of another size or cell need a model trained on them (`fit --init` refuses a "
        "mismatch).",
        "- The real-sequence scores come from one 4-second drive at walking pace (21 overlapping windows, 2 "
        "separate ones; the intervals allow for the overlap): they show the model does not fall apart on "
        "real LiDAR, not how it does on real driving in general.",
        "- Moving objects fade within about 1.5 s in its predictions (MOBBM at 2.5 s), as in every model "
        "here.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=Path("train_pretrained"), help="Working folder.")
    parser.add_argument("--install", action="store_true", help="Copy the weights and cards into the package.")
    parser.add_argument("--fresh", action="store_true", help="Delete WORK first.")
    args = parser.parse_args()
    work: Path = args.work
    if args.fresh and work.exists():
        shutil.rmtree(work)
    print(f"machine: {describe()}")
    train = synth(work / "train", N_TRAIN + N_VAL, TRAIN_FRAMES, TRAIN_SEED)
    test = synth(work / "test", N_TEST, TEST_FRAMES, TEST_SEED)
    minutes = fit_all(train, work)
    real = real_shards(work)
    tables: dict[str, dict[str, str]] = {name: {} for name in VARIANTS}
    for name, (_, extra) in VARIANTS.items():
        run = work / "runs" / name
        reports = {"synthetic": work / "reports" / name}
        if not (reports["synthetic"] / "metrics.json").exists():
            command("train-models", "evaluate", "--checkpoint", str(run), "--data", str(test),
                    "--split", "all",
                    "--out", str(reports["synthetic"]))  # fmt: skip
        if real is not None:
            reports["real"] = evaluate_real(["--checkpoint", str(run)], real, work / "reports_real" / name)
            reports["real native"] = evaluate_real(
                ["--checkpoint", str(run)], real, work / "reports_real_native" / name, "native"
            )
        against = "ego_persistence" if extra else "persistence"
        titles = {
            "synthetic": f"Synthetic test drives (world seed {TEST_SEED}, never trained on; 60 windows of "
            "5 + 25)",
            "real": "Real KITTI raw sequence (2011_09_26, 40 sweeps, `--poses icp`; all 21 windows of "
            "5 + 15, 2 of them separate), model grid",
            "real native": "The same, at native 128 × 128 (predictions upsampled)",
        }
        for key, folder in reports.items():
            table = compare(
                [str(folder)], work / f"table_{name}_{key.replace(' ', '_')}", against="persistence"
            )
            if against != "persistence":
                paired = compare(
                    [str(folder)], work / f"table_{name}_{key}_ego".replace(" ", "_"), against=against
                )
                table += "\n" + after_table(paired)
            tables[name][titles[key]] = table
            print(f"\n{name}, {key}:\n{table}")
    cards = work / "cards"
    cards.mkdir(exist_ok=True)
    for name in VARIANTS:
        took = minutes.get(name) or trained_minutes(work / "reports" / name)
        (cards / f"{name}.md").write_text(card(name, tables[name], took))
        if args.install:
            PACKAGED.mkdir(exist_ok=True)
            shutil.copyfile(work / "runs" / name / "model.safetensors", PACKAGED / f"{name}.safetensors")
            shutil.copyfile(cards / f"{name}.md", PACKAGED / f"{name}.md")
    print(f"\ncards: {cards}" + (f"; installed into {PACKAGED}" if args.install else ""))


if __name__ == "__main__":
    sys.exit(main())
