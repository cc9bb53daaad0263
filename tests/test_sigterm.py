"""SIGTERM (``kill``, a scheduler's time limit, ``docker stop``) stops a command as Ctrl-C does.

Each test starts the real command line in a subprocess, sends SIGTERM once it is writing, and checks the
exit status (143), the one line it prints, that no ``.partial`` file stays behind, and that whatever was
written is complete: shards pass ``gridgen inspect --verify`` and a rerun finishes the rest.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gridgen.errors import EXIT_TERMINATED
from gridgen.shard_info import verify
from gridgen.shards import find_shards

GRIDGEN = [sys.executable, "-m", "gridgen.cli"]


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [*GRIDGEN, *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _wait_for(condition, process: subprocess.Popen, timeout: float = 120.0) -> None:
    """Poll until ``condition()`` holds (the command is writing); fail if the command ends first."""
    end = time.monotonic() + timeout
    while not condition():
        if process.poll() is not None:
            pytest.fail(f"ended before it was stopped: {process.communicate()}")
        if time.monotonic() > end:
            process.kill()
            pytest.fail("never started writing")
        time.sleep(0.05)


def _terminate(process: subprocess.Popen) -> tuple[int, str]:
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    return process.returncode, err


def test_convert_with_workers_stops_on_sigterm_and_a_rerun_resumes(tmp_path) -> None:
    from gridgen.synth import synthesize_kitti

    synthesize_kitti(tmp_path / "logs", drives=4, frames=60, seed=5, world="classic")
    out = tmp_path / "shards"
    args = ["convert", str(tmp_path / "logs"), "--output", str(out), "--workers", "2", "-q"]
    process = _start(args, tmp_path)
    _wait_for(lambda: out.is_dir() and any(p.name.endswith(".partial") for p in out.iterdir()), process)
    code, err = _terminate(process)
    assert code == EXIT_TERMINATED and err.strip().splitlines()[-1] == "terminated", err
    assert "Traceback" not in err
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".partial")]
    done = find_shards(out)
    assert len(done) < 4 and all(verify(p).ok for p in done)
    rerun = subprocess.run([*GRIDGEN, *args[:-1]], cwd=tmp_path, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{len(done)} up to date" in rerun.stdout + rerun.stderr
    assert len(find_shards(out)) == 4 and all(verify(p).ok for p in find_shards(out))


def test_stream_stops_on_sigterm_leaving_no_partial_file(tmp_path) -> None:
    from pipelines_fixtures import save_tiny_prednet
    from test_models import TINY_PREDNET

    from gridgen.synth import synthesize_kitti

    synthesize_kitti(tmp_path / "logs", drives=1, frames=40, seed=3, world="classic")
    log = next(p for p in (tmp_path / "logs").rglob("*_drive_*_sync") if p.is_dir())
    kwargs = {**TINY_PREDNET, "input_size": [64, 64]}  # the default 128² grid, pooled 2×
    checkpoint = save_tiny_prednet(tmp_path / "tiny.pt", model_kwargs=kwargs)
    out = tmp_path / "live.mcap"
    args = [
        str(log),
        "--checkpoint",
        str(checkpoint),
        "--rate",
        "1",
        "--horizon",
        "2",
        "--out",
        str(out),
        "-q",
        "--no-compile",
    ]
    process = _start(["stream", *args], tmp_path)
    _wait_for(lambda: out.with_name(f".{out.name}.partial").exists(), process)
    time.sleep(0.5)  # a few sweeps in
    code, err = _terminate(process)
    assert code == EXIT_TERMINATED and err.strip().splitlines()[-1] == "terminated", err
    assert not out.exists() and not list(tmp_path.glob(".*.partial"))


@pytest.mark.skipif(shutil.which("kill") is None, reason="no kill command")
def test_sigterm_outside_a_command_keeps_the_default_action(tmp_path) -> None:
    """The handler lives only while a command runs: after it the process dies of SIGTERM as usual."""
    code = (
        "import os, signal, time\n"
        "from gridgen.errors import sigterm_as_interrupt\n"
        "with sigterm_as_interrupt():\n"
        "    pass\n"
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "time.sleep(5)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, cwd=tmp_path, env=os.environ)
    assert done.returncode == -signal.SIGTERM
