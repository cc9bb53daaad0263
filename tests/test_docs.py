"""The documentation's commands work as written: every ``gridgen``/``train-models`` command in the README and
data/README.md is accepted by the command line (command, options and choices), and the short ones are run,
in order, exactly as written, from an empty folder: synthesise and convert one drive, inspect, verify,
render, print and reuse the configuration, export for Foxglove.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import click
import pytest
import typer

from gridgen.cli import app as gridgen_app
from pipelines.cli import app as train_app

REPO = Path(__file__).resolve().parents[1]
DOCS = (REPO / "README.md", REPO / "data" / "README.md")
CLIS = {"gridgen": gridgen_app, "train-models": train_app}
# Run as written, in this order (each a whole line of a README code block); the others are long (4 drives,
# training) or need a trained model, and are only checked against the command line.
SHORT = (
    "gridgen synth logs/ --drives 1 --frames 200 --seed 0 && gridgen convert logs/ -o shards/",
    "gridgen inspect shards/2000_01_01_drive_0001_sync.h5",
    "gridgen inspect shards/2000_01_01_drive_0001_sync.h5 --render grid.png --animate drive.gif",
    "gridgen inspect shards/2000_01_01_drive_0001_sync.h5 --verify",
    "gridgen config > grid.toml",
    "gridgen export shards/2000_01_01_drive_0001_sync.h5 --out drive.mcap --points logs/",
)


def doc_commands(path: Path) -> list[str]:
    """The command lines of a Markdown file's ```bash blocks, without their trailing comments."""
    lines, inside = [], False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            inside = line.strip() == "```bash"
            continue
        if inside and line.strip():
            lines.append(re.sub(r"\s+#.*$", "", line).strip())
    return lines


def invocations(line: str) -> list[list[str]]:
    """The gridgen/train-models invocations of one line (``a && b``, ``cmd > file``) as argument lists."""
    out = []
    for part in line.split("&&"):
        words = shlex.split(part.split(" > ")[0])
        if words and words[0] in CLIS:
            out.append(words)
    return out


ALL = [(path.name, line) for path in DOCS for line in doc_commands(path)]
CALLS = [words for _, line in ALL for words in invocations(line)]


def test_the_docs_have_commands_and_the_short_ones_are_among_them():
    assert len(CALLS) >= 20
    lines = {line for _, line in ALL}
    assert set(SHORT) <= lines, set(SHORT) - lines


@pytest.mark.parametrize("words", CALLS, ids=[" ".join(w)[:60] for w in CALLS])
def test_every_documented_command_is_accepted(words):
    """Parse (not run) each documented invocation: an unknown command, option or choice fails here."""
    group = typer.main.get_command(CLIS[words[0]])
    ctx = click.Context(group, info_name=words[0])
    command = group.get_command(ctx, words[1])  # type: ignore[attr-defined]
    assert command is not None, f"{' '.join(words)}: no command {words[1]!r}"
    try:
        command.make_context(words[1], list(words[2:]), parent=ctx)
    except click.UsageError as exc:  # pragma: no cover - the failure message
        pytest.fail(f"{' '.join(words)}: {exc}")


def test_the_short_commands_run_as_written(tmp_path):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    for line in SHORT:
        done = subprocess.run(line, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True)
        assert done.returncode == 0, f"{line}\n{done.stdout}\n{done.stderr}"
    assert (tmp_path / "grid.png").stat().st_size > 1000
    assert (tmp_path / "drive.gif").read_bytes()[:6] == b"GIF89a"
    assert "[grid]" in (tmp_path / "grid.toml").read_text()
    assert (tmp_path / "drive.mcap").stat().st_size > 10_000
    # the README's next step reuses grid.toml: parse-checked above, and the file it names now exists
    assert any("--config grid.toml" in line for _, line in ALL)


def test_the_module_map_lists_every_module():
    """docs/architecture.md has one row per module of the three packages, and no row for a module gone."""
    text = (REPO / "docs" / "architecture.md").read_text()
    listed = set(re.findall(r"^\| `((?:gridgen|models|pipelines)/[\w/]+\.py)` \|", text, re.M))
    present = {
        str(p.relative_to(REPO))
        for pkg in ("gridgen", "models", "pipelines")
        for p in (REPO / pkg).rglob("*.py")
    }
    assert listed == present, (sorted(present - listed), sorted(listed - present))


def test_the_packages_import_one_way():
    """gridgen never imports torch, models or pipelines; models never imports h5py or gridgen."""
    gridgen_side = (
        "import sys, gridgen.cli, gridgen.convert, gridgen.export, gridgen.render, gridgen.shard_info; "
        "bad = [m for m in ('torch', 'models', 'pipelines') if m in sys.modules]; assert not bad, bad"
    )
    models_side = (
        "import sys, models; "
        "bad = [m for m in sys.modules if m == 'h5py' or m.split('.')[0] == 'gridgen']; assert not bad, bad"
    )
    for probe in (gridgen_side, models_side):
        subprocess.run([sys.executable, "-c", probe], check=True, cwd=REPO)
