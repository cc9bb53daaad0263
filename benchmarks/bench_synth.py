"""Benchmark the synthetic world: `gridgen synth` sweeps per second, simulated and written as KITTI raw.

Prints, measured in this one run:
  1. sweeps/s of ``synthesize_kitti`` (world, traffic, ray casting, .bin/.txt/XML writing) for one
     drive (target >= 20 sweeps/s), and of ``simulate_drive`` alone, with their ratio;
  2. the ray caster alone (one HDL-64E sweep, ~130k rays, noise-free) against the NumPy brute-force
     reference of tests/test_synth.py on a slice of the same rays, as rays/s and a speed-up.
The numba kernels are compiled (or loaded from cache) by a short warm-up before timing.

    python benchmarks/bench_synth.py [--frames 200] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import describe  # noqa: E402

from gridgen.synth import simulate_drive, synthesize_kitti  # noqa: E402
from gridgen.synth.drive import _EgoState  # noqa: E402
from gridgen.synth.lidar import LidarModel, build_box_grid, trace_rays  # noqa: E402
from gridgen.synth.world import build_town  # noqa: E402


def _numpy_trace(
    origin: np.ndarray, rotation: np.ndarray, dirs: np.ndarray, boxes: np.ndarray, max_range: float
) -> np.ndarray:
    """Brute force: every ray against the ground and every box, vectorised over boxes."""
    out = np.full(len(dirs), max_range)
    c, s = boxes[:, 6], boxes[:, 7]
    rel = origin[None, :] - boxes[:, :3]
    lo = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
    half = boxes[:, 3:6]
    for i, ds in enumerate(dirs):
        d = rotation @ ds
        ld = np.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1], np.full(len(c), d[2])], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - lo) / ld, (half - lo) / ld
        near = np.nanmax(np.minimum(t1, t2), axis=1)
        far = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (near <= far) & (near >= 0.9)
        best = near[hit].min() if hit.any() else max_range
        if d[2] < 0:
            best = min(best, -origin[2] / d[2])
        out[i] = min(best, max_range)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(f"machine: {describe()}")

    with tempfile.TemporaryDirectory() as tmp:
        synthesize_kitti(Path(tmp) / "warm", drives=1, frames=2, seed=args.seed)  # compile / load cache
        start = time.perf_counter()
        synthesize_kitti(Path(tmp) / "run", drives=1, frames=args.frames, seed=args.seed)
        written = args.frames / (time.perf_counter() - start)
    start = time.perf_counter()
    n_points = sum(len(f.points) for f in simulate_drive(args.seed, args.frames))
    simulated = args.frames / (time.perf_counter() - start)
    print(f"synthesize_kitti, {args.frames} sweeps ({n_points / args.frames:,.0f} points each):")
    print(f"  simulated + written   {written:8.1f} sweeps/s   (target >= 20)")
    print(f"  simulated only        {simulated:8.1f} sweeps/s   (writing costs {simulated / written:.2f}x)")

    town = build_town(args.seed, 10)
    ego = _EgoState(town, 0)
    lo, hi = town.grid.extent()
    cells = int(np.ceil((hi - lo) / 4.0))
    boxes = np.concatenate([town.static_boxes, town.agent_boxes(0)])
    grid = build_box_grid(boxes, lo, lo, 4.0, cells, cells)
    dirs = LidarModel().directions()
    origin, rotation = ego.velo_pose[:3, 3].copy(), ego.velo_pose[:3, :3].copy()
    g = grid.args()
    trace_rays(origin, rotation, dirs, boxes, *g, 120.0, 0.9)
    reps = 5
    start = time.perf_counter()
    for _ in range(reps):
        t_numba, _, _ = trace_rays(origin, rotation, dirs, boxes, *g, 120.0, 0.9)
    numba_rate = reps * len(dirs) / (time.perf_counter() - start)
    sample = np.arange(0, len(dirs), max(1, len(dirs) // 1500))
    start = time.perf_counter()
    t_ref = _numpy_trace(origin, rotation, dirs[sample], boxes, 120.0)
    numpy_rate = len(sample) / (time.perf_counter() - start)
    agree = np.mean(np.abs(t_ref - t_numba[sample]) < 1e-6)
    print(f"ray casting, {len(boxes)} boxes, {len(dirs):,} rays per sweep:")
    n = len(dirs)
    print(f"  numba (uniform grid)  {numba_rate / 1e6:8.2f} M rays/s = {numba_rate / n:7.1f} sweeps/s")
    print(f"  NumPy brute force     {numpy_rate / 1e6:8.4f} M rays/s = {numpy_rate / n:7.3f} sweeps/s")
    print(f"  speed-up              {numba_rate / numpy_rate:8.0f}x   (agreement on the slice: {agree:.1%})")


if __name__ == "__main__":
    main()
