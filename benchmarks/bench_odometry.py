"""LiDAR odometry for pose-less logs: trajectory error and time per sweep of each ``--poses`` estimator.

    python benchmarks/bench_odometry.py [--drives 2] [--frames 100] [--classic 60] [--seed 1] [--work DIR]

Methods: gridgen's own point-to-plane ICP with the NumPy + numba solver (``--poses icp --icp
backend=numpy``), the same ICP through open3d (what ``--poses icp`` uses when the open3d extra is
installed; skipped without it) and KISS-ICP (``--poses kiss-icp``, the kiss-icp extra; skipped without it),
all with the default ``[icp]`` settings. Sequences:

* the shared real KITTI odometry sweeps (``../shared/data/kitti_odometry_00``: 6 sweeps of sequence 00,
  ground truth ``poses/00.txt`` brought into the velodyne frame by gridgen's KITTI odometry reader);
* ``--drives`` synthetic drives of ``--frames`` sweeps of the varied world (``gridgen.synth``; seed 1 drives
  32 m and 71 m in 10 s) and one drive of ``--classic`` sweeps of the classic world, whose OXTS poses are
  exact.

Errors, with the first sweep of each sequence as the common origin: the relative pose error of every
sweep-to-sweep step (translation in m, rotation in degrees; mean and max) and the final-position drift in %
of the ground-truth path length. Time per sweep is the estimator alone (sweeps are read beforehand; numba
and open3d warmed up on two sweeps first). Prints the machine and a markdown table.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import describe  # noqa: E402

from gridgen.config import IcpSettings  # noqa: E402
from gridgen.errors import FrameError  # noqa: E402
from gridgen.frame import Frame  # noqa: E402
from gridgen.icp import estimate_poses, have_open3d  # noqa: E402
from gridgen.kiss_odometry import estimate_poses_kiss, have_kiss_icp  # noqa: E402
from gridgen.sources.kitti_odometry import KittiOdometrySource  # noqa: E402
from gridgen.sources.kitti_raw import KittiRawDrive  # noqa: E402
from gridgen.synth import synthesize_kitti  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_odometry_00" / "sequences" / "00"
Estimator = Callable[[list[Frame]], Iterator[Frame]]
NUMPY, OPEN3D = IcpSettings(backend="numpy"), IcpSettings(backend="open3d")


@dataclass
class Row:
    """One method on one sequence."""

    sequence: str
    method: str
    sweeps: int
    estimated: int
    path_m: float
    rpe_t: np.ndarray
    rpe_r: np.ndarray
    drift_pct: float
    s_per_sweep: float


def methods() -> dict[str, Estimator]:
    """The estimators that can run here, by name."""
    out: dict[str, Estimator] = {"gridgen ICP, numpy": partial(estimate_poses, settings=NUMPY, on_error=drop)}
    if have_open3d():
        out["gridgen ICP, open3d"] = partial(estimate_poses, settings=OPEN3D, on_error=drop)
    if have_kiss_icp():
        out["KISS-ICP"] = partial(estimate_poses_kiss, settings=IcpSettings(), on_error=drop)
    return out


def drop(error: FrameError) -> None:
    """A sweep the estimator could not place is left out (the table counts the estimated sweeps)."""


def angle_deg(r: np.ndarray) -> float:
    """The rotation angle of a 3x3 rotation matrix, in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))


def score(sequence: str, method: str, frames: list[Frame], estimate: Estimator) -> Row:
    """Run ``estimate`` on ``frames`` and compare its poses with the frames' own (ground truth)."""
    start = time.perf_counter()
    est = {f.index: f.sensor_pose for f in estimate(frames)}
    seconds = time.perf_counter() - start
    origin = np.linalg.inv(frames[0].sensor_pose)
    truth = {f.index: origin @ f.sensor_pose for f in frames}
    order = [f.index for f in frames if f.index in est]
    rpe_t, rpe_r = [], []
    for a, b in zip(order[:-1], order[1:], strict=True):
        error = np.linalg.inv(np.linalg.inv(truth[a]) @ truth[b]) @ (np.linalg.inv(est[a]) @ est[b])
        rpe_t.append(float(np.linalg.norm(error[:3, 3])))
        rpe_r.append(angle_deg(error[:3, :3]))
    steps = [truth[f.index] for f in frames]
    path = float(sum(np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(steps[:-1], steps[1:], strict=True)))
    last = order[-1]
    drift = float(np.linalg.norm(est[last][:3, 3] - truth[last][:3, 3])) / max(path, 1e-9) * 100
    return Row(
        sequence, method, len(frames), len(est), path, np.array(rpe_t), np.array(rpe_r), drift,
        seconds / len(frames),
    )  # fmt: skip


def table(rows: list[Row]) -> str:
    """The markdown table of ``rows``."""
    lines = [
        "| sequence | method | sweeps (estimated) | path m | RPE t mean / max (m) | RPE rot mean / max (°) "
        "| drift % of path | ms / sweep |",
        "|:--|:--|--:|--:|--:|--:|--:|--:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.sequence} | {r.method} | {r.sweeps} ({r.estimated}) | {r.path_m:.1f} "
            f"| {r.rpe_t.mean():.3f} / {r.rpe_t.max():.3f} | {r.rpe_r.mean():.3f} / {r.rpe_r.max():.3f} "
            f"| {r.drift_pct:.2f} | {1000 * r.s_per_sweep:.0f} |"
        )
    return "\n".join(lines)


def sequences(work: Path, drives: int, frames: int, classic: int, seed: int) -> dict[str, list[Frame]]:
    """The real KITTI odometry sweeps (when present) and the synthetic drives, read with their poses."""
    out: dict[str, list[Frame]] = {}
    if REAL.is_dir():
        out["KITTI odometry 00 (real)"] = list(KittiOdometrySource(REAL).frames())
    else:
        print(f"(no real KITTI odometry sweeps at {REAL}: real row left out)")
    varied = synthesize_kitti(work, drives=drives, frames=frames, seed=seed, world="varied")
    for d, drive in enumerate(varied):
        out[f"synthetic varied, drive {d + 1}"] = list(KittiRawDrive(drive).frames())
    if classic:
        (drive,) = synthesize_kitti(work / "classic", drives=1, frames=classic, seed=seed, world="classic")
        out["synthetic classic, drive 1"] = list(KittiRawDrive(drive).frames())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drives", type=int, default=2)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--classic", type=int, default=60, help="sweeps of the classic-world drive (0: none)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--work", type=Path, default=None, help="where the synthetic drives go (temporary)")
    args = parser.parse_args()
    print(f"machine: {describe()}")
    with tempfile.TemporaryDirectory() as tmp:
        data = sequences(args.work or Path(tmp), args.drives, args.frames, args.classic, args.seed)
    estimators = methods()
    warm = next(iter(data.values()))[:2]
    for estimate in estimators.values():  # numba compile / cache load, open3d import
        list(estimate(warm))
    rows = [score(name, method, f, run) for name, f in data.items() for method, run in estimators.items()]
    missing = [m for m, ok in (("open3d", have_open3d()), ("KISS-ICP", have_kiss_icp())) if not ok]
    if missing:
        print(f"(not installed, left out: {', '.join(missing)})")
    for name, f in data.items():
        print(f"{name}: {len(f)} sweeps, {np.mean([len(x.points) for x in f]):,.0f} points per sweep")
    print()
    print(table(rows))


if __name__ == "__main__":
    main()
