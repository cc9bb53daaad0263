"""Benchmark Image Similarity on 128 x 128 grids: numba kernel against the reference's Python loops.

Prints, measured in this one run on one core:
  1. pairs/s of pipelines.metrics.image_similarity on structured (occupancy-like) and on uniform random
     maps (target >= 5,000 pairs/s);
  2. seconds per pair of the reference's algorithm as Python double loops (tests/test_metrics.py:
     reference_loop_similarity) on a few of the same pairs, the speed-up (target >= 200x) and whether
     the values are identical (they must be, bit for bit);
  3. MOBBM for one 25-frame sequence with 10 moving cars per frame, for scale.
The kernel is compiled (and cached) before timing.

    python benchmarks/bench_metrics.py [--pairs 4000] [--reference-pairs 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT / "tests"))
from _machine import describe  # noqa: E402
from test_metrics import reference_loop_similarity, structured_maps  # noqa: E402

from gridgen.shards import SHARD_BOX_DTYPE  # noqa: E402
from pipelines.metrics import image_similarity, mobbm  # noqa: E402


def pairs_per_second(pred: np.ndarray, true: np.ndarray, repeats: int = 3) -> float:
    """Best of `repeats` timings of one batched call, in pairs per second."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        image_similarity(pred, true)
        best = min(best, time.perf_counter() - start)
    return len(pred) / best


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--pairs", type=int, default=4000)
    parser.add_argument("--reference-pairs", type=int, default=3)
    args = parser.parse_args()
    print(describe())
    rng = np.random.default_rng(0)
    pred, true = structured_maps(rng, args.pairs, 128, 128), structured_maps(rng, args.pairs, 128, 128)
    uniform_pred, uniform_true = rng.random((args.pairs, 128, 128)), rng.random((args.pairs, 128, 128))
    image_similarity(pred[:2], true[:2])  # compile / load the cache

    structured = pairs_per_second(pred, true)
    uniform = pairs_per_second(uniform_pred, uniform_true)
    print(f"image_similarity, structured 128x128 maps: {structured:10.0f} pairs/s  (target >= 5000)")
    print(f"image_similarity, uniform random maps:     {uniform:10.0f} pairs/s")

    k = args.reference_pairs
    start = time.perf_counter()
    reference = [float(reference_loop_similarity(true[n], pred[n])) for n in range(k)]
    reference_s = (time.perf_counter() - start) / k
    ours = image_similarity(pred[:k], true[:k]).tolist()
    ours_s = 1.0 / structured
    print(f"reference Python loops:                    {reference_s:10.3f} s/pair ({k} pairs)")
    print(f"speed-up of the kernel:                    {reference_s / ours_s:10.0f}x  (target >= 200x)")
    same = ours == reference
    print(f"identical values on those pairs:           {same}  ({ours[0]!r} vs {reference[0]!r})")

    frames, h = 25, 128
    seq_true = structured_maps(rng, frames, h, h)
    seq_pred = structured_maps(rng, frames, h, h)
    boxes = np.zeros(10, dtype=SHARD_BOX_DTYPE)
    boxes["category"], boxes["moving"] = b"car", True
    boxes["x"], boxes["y"] = rng.uniform(-15, 15, 10), rng.uniform(-15, 15, 10)
    boxes["length"], boxes["width"], boxes["yaw"] = 4.5, 1.9, rng.uniform(-np.pi, np.pi, 10)
    start = time.perf_counter()
    mobbm(seq_pred, seq_true, [boxes] * frames, resolution_m=1 / 3)
    print(f"mobbm, 25 frames x 10 moving cars:         {(time.perf_counter() - start) * 1e3:10.1f} ms")


if __name__ == "__main__":
    main()
