"""The project's own commands, as the benchmarks run them: from the virtual environment they are run with."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def compare(reports: list[str], out: Path, against: str = "persistence") -> str:
    """``train-models compare REPORTS --out OUT --against AGAINST``; its table, standings and paired lines."""
    command = [str(BIN / "train-models"), "compare", *reports, "--out", str(out), "--against", against]
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout
