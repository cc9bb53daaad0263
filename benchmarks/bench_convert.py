"""Benchmark `gridgen convert` end to end (read, poses, grids, compression, write) on synthetic drives.

Prints, measured in this one run:
  1. frames/s of one 200-frame drive with one worker (target >= 200 frames/s);
  2. peak memory (max RSS of a fresh process) for a 50- and a 200-frame drive (must not grow with length);
  3. frames/s of 8 drives with --workers 1 and --workers 2, and their ratio (target >= 1.8x).
Each conversion runs in a fresh subprocess with a warm numba cache, so import and compile time are not
counted in the frames/s (the first call is reported separately by bench_grid.py).

    python benchmarks/bench_convert.py [--frames 200] [--drives 8] [--drive-frames 50]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import describe  # noqa: E402

WORKER = textwrap.dedent(
    """
    import json, resource, sys, time
    from pathlib import Path
    from gridgen.convert import ConvertOptions, convert
    from gridgen.sources import find_logs
    inputs, out, workers = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
    # warm up numba (cached) on a throwaway output so compile/load time is excluded
    first = find_logs([inputs])[0]
    convert([first.path], ConvertOptions(output=out / "_warm", workers=1), progress=False)
    start = time.perf_counter()
    results = convert([inputs], ConvertOptions(output=out / "run", workers=workers), progress=False)
    seconds = time.perf_counter() - start
    frames = sum(r.frames for r in results)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(json.dumps({"frames": frames, "seconds": seconds, "rss_mb": rss, "child_rss_mb": kids}))
    """
)


def measure(inputs: Path, out: Path, workers: int) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", WORKER, str(inputs), str(out), str(workers)],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=200, help="frames of the long drive")
    parser.add_argument("--drives", type=int, default=8, help="drives of the workers comparison")
    parser.add_argument("--drive-frames", type=int, default=100, help="frames per drive in the comparison")
    args = parser.parse_args()
    from gridgen.synth import synthesize_kitti

    print(f"machine: {describe()}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        long_drive = synthesize_kitti(tmp / "long", drives=1, frames=args.frames, seed=1)[0]
        short_drive = synthesize_kitti(tmp / "short", drives=1, frames=50, seed=1)[0]
        many = tmp / "many"
        synthesize_kitti(many, drives=args.drives, frames=args.drive_frames, seed=2)

        one = measure(long_drive, tmp / "o1", 1)
        short = measure(short_drive, tmp / "o2", 1)
        w1 = measure(many, tmp / "o3", 1)
        w2 = measure(many, tmp / "o4", 2)

    fps = one["frames"] / one["seconds"]
    print("\n| measurement | value |\n|---|---|")
    label = f"convert, 1 drive x {args.frames} frames, 1 worker"
    print(f"| {label} | {fps:.0f} frames/s ({1000 / fps:.2f} ms/frame) |")
    print(f"| peak RSS, 50-frame drive | {short['rss_mb']:.0f} MB |")
    print(f"| peak RSS, {args.frames}-frame drive | {one['rss_mb']:.0f} MB |")
    f1, f2 = w1["frames"] / w1["seconds"], w2["frames"] / w2["seconds"]
    print(f"| {args.drives} drives x {args.drive_frames} frames, --workers 1 | {f1:.0f} frames/s |")
    print(
        f"| {args.drives} drives x {args.drive_frames} frames, --workers 2 | {f2:.0f} frames/s "
        f"(worker peak RSS {w2['child_rss_mb']:.0f} MB) |"
    )
    print(f"| workers 2 / workers 1 | {f2 / f1:.2f}x |")


if __name__ == "__main__":
    main()
