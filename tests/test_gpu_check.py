"""benchmarks/gpu_check.py refuses a machine without CUDA, and runs on the CPU when told (these tests)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_without_cuda_it_says_so_and_measures_nothing():
    done = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True)
    assert done.returncode == 1 and "no CUDA device here; nothing measured" in done.stderr


def test_it_times_a_model_on_the_cpu_when_allowed():
    """Eager only: torch.compile on a CPU takes minutes (on a GPU the script times both)."""
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--allow-cpu", "--models", "convlstm", "--size", "16", "--steps", "1",
         "--batches", "1,2", "--no-compile", "--skip-protocol"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    rows = [line.split() for line in done.stdout.splitlines() if line.startswith("convlstm")]
    assert [(r[1], r[2]) for r in rows] == [("1", "eager"), ("2", "eager")]
    assert all(float(r[3]) > 0 for r in rows)
