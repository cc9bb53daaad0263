"""Conversion speed of the dataset readers against KITTI on the same synthetic world, one core each.

Each entry of ``FORMATS`` synthesises ``--scenes`` drives of ``--sweeps`` sweeps (``gridgen synth --format``,
the same seed, so the same sweeps and points), then times, with ``--workers 1``: reading every frame of
every log (the reader alone) and ``gridgen convert`` end to end (read, grids, shard). A warm-up conversion
of one log first keeps numba's load time out. Prints points per sweep, frames/s of both and each one's
conversion ratio to KITTI's (the reference, first); with one worker, frames/s is frames/s per core.

    python benchmarks/bench_nuscenes_av2.py [--scenes 10] [--sweeps 100]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import describe  # noqa: E402

from gridgen.convert import ConvertOptions, convert, convert_log  # noqa: E402
from gridgen.sources import find_logs  # noqa: E402
from gridgen.sources.base import SourceOptions  # noqa: E402
from gridgen.synth_formats import writer  # noqa: E402


@dataclass(frozen=True)
class Format:
    """One row: what ``gridgen synth --format`` writes, and the reader options it is converted with."""

    label: str
    synth: str
    options: dict[str, object] = field(default_factory=dict)


FORMATS = [
    Format("kitti-raw", "kitti"),  # the reference: first
    Format("nuscenes (default: every 2nd sweep)", "nuscenes"),
    Format("nuscenes --every-sweep", "nuscenes", {"every_sweep": True}),
    Format("av2", "av2"),
]
"""The formats compared, KITTI first (the ratios are to it); a new reader adds its row."""


def measure(fmt: Format, scenes: int, sweeps: int, seed: int, work: Path) -> dict[str, float]:
    """Synthesise, read and convert one format; frames and seconds of each step."""
    root = work / fmt.synth
    if not root.exists():
        writer(fmt.synth)(root, drives=scenes, frames=sweeps, seed=seed)
    source = SourceOptions(**fmt.options)
    logs = find_logs([root], source)
    out = work / f"out-{len(list(work.iterdir()))}"
    convert_log(logs[0], ConvertOptions(output=out / "warm", source=source))  # a scene path is no file
    start = time.perf_counter()
    points = [len(frame.points) for log in logs for frame in log.frames()]
    read_s = time.perf_counter() - start
    start = time.perf_counter()
    results = convert([root], ConvertOptions(output=out / "run", source=source, workers=1), progress=False)
    convert_s = time.perf_counter() - start
    failed = [r.error for r in results if r.status != "converted"]
    if failed:
        raise SystemExit(f"{fmt.label}: {failed[0]}")
    return {
        "logs": len(logs),
        "frames": sum(r.frames for r in results),
        "points": sum(points) / max(len(points), 1),
        "read_fps": len(points) / read_s,
        "convert_fps": sum(r.frames for r in results) / convert_s,
        "convert_s": convert_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--sweeps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(describe())
    print(f"{args.scenes} scenes x {args.sweeps} sweeps each, seed {args.seed}, --workers 1")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in FORMATS:
            rows.append((fmt, measure(fmt, args.scenes, args.sweeps, args.seed, Path(tmp))))
    reference = rows[0][1]
    print(
        f"{'format':<38} {'logs':>4} {'frames':>6} {'points/sweep':>12} {'read fr/s':>10} "
        f"{'convert fr/s':>12} {'x KITTI':>8}"
    )
    for fmt, m in rows:
        ratio = m["convert_fps"] / reference["convert_fps"]
        print(
            f"{fmt.label:<38} {m['logs']:>4} {m['frames']:>6} {m['points']:>12.0f} {m['read_fps']:>10.1f} "
            f"{m['convert_fps']:>12.1f} {ratio:>8.2f}"
        )


if __name__ == "__main__":
    main()
