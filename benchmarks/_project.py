"""The project's own commands, as the benchmarks run them: from the virtual environment they are run with."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
REAL_SEQUENCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_raw_2011_09_26_sequence"
"""The real KITTI raw drive the benchmarks score on (40 sweeps, no oxts): never trained on."""
REAL_WINDOWS = ("--split", "all", "--horizon", "15", "--stride", "1")
"""How it is scored: 5 + 15 frames (the training horizon), every window of its 40 sweeps (21); they share
frames, so only 2 count as separate, and the reports' intervals allow for that
(``pipelines.metrics.Overlap``)."""


def command(*args: str) -> str:
    """Run one project command; its standard output (its output passed through when it fails)."""
    done = subprocess.run([str(BIN / args[0]), *args[1:]], capture_output=True, text=True)
    if done.returncode != 0:
        sys.stderr.write(done.stdout + done.stderr)
        raise SystemExit(f"failed: {' '.join(args)}")
    return done.stdout


def real_shards(work: Path) -> Path | None:
    """WORK/real: the real KITTI sequence converted with ``--nominal-rate 10 --poses icp`` (once), or None
    when ../shared/data is absent."""
    out = work / "real"
    if not REAL_SEQUENCE.exists():
        return None
    if not any(out.glob("*.h5")):
        command(
            "gridgen",
            "convert",
            str(REAL_SEQUENCE),
            "-o",
            str(out),
            "--nominal-rate",
            "10",
            "--poses",
            "icp",
            "-q",
        )
    return out


def evaluate_real(source: list[str], shards: Path, out: Path, resolution: str = "model") -> Path:
    """``train-models evaluate SOURCE`` (``--checkpoint RUN`` or ``--model NAME``) on the real sequence's
    windows (``REAL_WINDOWS``) at ``resolution``; the report folder."""
    if not (out / "metrics.json").exists():
        command("train-models", "evaluate", *source, "--data", str(shards), "--out", str(out), *REAL_WINDOWS,
                "--resolution", resolution)  # fmt: skip
    return out


def after_table(text: str) -> str:
    """What ``compare`` prints after its table (standings and paired lines), without the notes before it."""
    paragraphs = text.strip().split("\n\n")
    return "\n\n".join(p for p in paragraphs if not p.startswith(("|", "**"))) + "\n"


def compare(reports: list[str], out: Path, against: str = "persistence") -> str:
    """``train-models compare REPORTS --out OUT --against AGAINST``; its table, standings and paired lines."""
    command = [str(BIN / "train-models"), "compare", *reports, "--out", str(out), "--against", against]
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout


def initial_checkpoint(name: str, folder: Path, preset: str = "cpu") -> Path:
    """``folder/name.pt``: model ``name`` with initial weights (seed 0) at ``preset``'s size, on 128 × 128
    grids after the preset's pool or crop, with its window settings: what the latency benchmarks stream."""
    import torch

    import models
    from models.layers import GATE_ORDER
    from pipelines.config import load_train_config

    config = load_train_config(None, [f"model={name}"], preset=preset)
    grid = 128 // config.pool if not config.crop else config.crop
    kwargs = models.grid_kwargs(name, dict(config.model_kwargs), (grid, grid))
    torch.manual_seed(0)
    model = models.build(name, **kwargs)
    settings = {key: getattr(config, key) for key in ("n_context", "window", "pool", "crop")}
    path = Path(folder) / f"{name}.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {"model_name": name, "model_kwargs": kwargs, "model": model.state_dict()}
    torch.save(state | {"gate_order": GATE_ORDER, "config": settings}, path)
    return path
