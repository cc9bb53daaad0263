"""The two grid presets on the real KITTI sweeps: cells per label, agreement, time per sweep.

Run as ``python benchmarks/bench_presets.py`` (one core: NUMBA_NUM_THREADS=1 is set here). Needs
../shared/data (the ten KITTI sweeps) and, for the agreement columns, ../shared/reference. Times one
GridBuilder.step (measurement grid + fusion, identity poses) per sweep, median of 20 rounds over the
ten sweeps after a warm-up, for ``--preset default`` and ``--preset reference``.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from _machine import describe  # noqa: E402

from gridgen.frame import Frame  # noqa: E402
from gridgen.grid_builder import GridBuilder  # noqa: E402
from gridgen.presets import preset_config  # noqa: E402

SHARED = REPO.parent / "shared"
SWEEPS = SHARED / "data" / "kitti_raw_2011_09_26_partial" / "2011_09_26" / "2011_09_26_drive_0000_sync"
SWEEPS = SWEEPS / "velodyne_points" / "data"
LABELS = SHARED / "reference" / "reference_labels"
NAMES = ("unknown", "occupied", "free", "ego")


def main() -> None:
    """Print one markdown table row per preset (and per sweep agreement for the reference preset)."""
    if not SWEEPS.exists():
        sys.exit(f"real sweeps not available: {SWEEPS}")
    sweeps = [np.fromfile(p, dtype=np.float32).reshape(-1, 4) for p in sorted(SWEEPS.glob("*.bin"))]
    refs = [np.load(LABELS / f"{k:010d}.npy") for k in range(len(sweeps))] if LABELS.exists() else []
    print(describe())
    print()
    print("| preset | " + " | ".join(f"{n} cells (sweep 0 / mean of 10)" for n in NAMES), end="")
    print(" | identical cells vs reference (min of 10) | occupied IoU (min) | ms per sweep |")
    print("|---" * 8 + "|")
    per_sweep = []
    for name in ("default", "reference"):
        builder = GridBuilder(preset_config(name))
        labels = []
        for k, pts in enumerate(sweeps):
            labels.append(builder.step(Frame(t_ns=k * 100_000_000, points=pts, sensor_pose=np.eye(4))).labels)
        times = []
        for _ in range(20):
            builder.reset()
            t0 = time.perf_counter()
            for k, pts in enumerate(sweeps):
                builder.step(Frame(t_ns=k * 100_000_000, points=pts, sensor_pose=np.eye(4)))
            times.append((time.perf_counter() - t0) / len(sweeps))
        counts = np.array([np.bincount(lab.ravel(), minlength=4) for lab in labels])
        cells = " | ".join(f"{counts[0, v]} / {counts[:, v].mean():.0f}" for v in range(4))
        same = iou = "–"
        if refs:
            agree = [(lab == r).mean() for lab, r in zip(labels, refs, strict=True)]
            ious = [
                ((lab == 1) & (r == 1)).sum() / ((lab == 1) | (r == 1)).sum()
                for lab, r in zip(labels, refs, strict=True)
            ]
            same, iou = f"{100 * min(agree):.2f} %", f"{min(ious):.3f}"
            if name == "reference":
                per_sweep = list(zip(agree, ious, strict=True))
        print(f"| `{name}` | {cells} | {same} | {iou} | {1000 * statistics.median(times):.2f} |")
    if per_sweep:
        print()
        print("| sweep | " + " | ".join(str(k) for k in range(len(per_sweep))) + " |")
        print("|---" * (len(per_sweep) + 1) + "|")
        print("| identical % | " + " | ".join(f"{100 * a:.3f}" for a, _ in per_sweep) + " |")
        print("| occupied IoU | " + " | ".join(f"{i:.3f}" for _, i in per_sweep) + " |")


if __name__ == "__main__":
    main()
