"""Which path a model's online step takes on this machine (compiled or eager, float32 or bfloat16), and why.

The defaults pick what is fast where the step runs. It is compiled (``models.compiled``) whenever it can
be: a C++ compiler on PATH for the CPU, Triton for a GPU. It runs in bfloat16 only where the hardware
computes bfloat16 natively: CPUs with AMX or AVX512-BF16, and GPUs that support it. On an AVX2 CPU
bfloat16 is emulated, and there ``--compile --bf16`` measured 8 × slower than compiling alone (issue 20's
2-core AMD EPYC: p99 791 ms against 94 ms). Asking for bfloat16 there still runs it, with a note that it
will be slower. ``choose_path`` makes the choice and says it in one line (``StepPath.line``), which the
commands print before the first sweep.

Inductor's on-disk caches live under ``cache_dir()``, so a second run of a checkpoint reuses the compiled
C++ kernels (prednet on a 2-core AMD EPYC: 32 s of load and warm-up, then 21 s). Its FX graph cache skips
graphs that hold oneDNN's pre-packed weights, so the graphs are traced and lowered again; without
pre-packing the graph cache would hit (11 s) but every step is about 10 % slower, so pre-packing stays.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from models.compiled import compiler_problem

PRECISIONS = ("auto", "fp32", "bf16")
"""``auto``: bfloat16 where it is native (``native_bf16``), else float32."""
_BF16_ISA_CAPS = ("AVX512_CORE_BF16", "AVX512_CORE_FP16", "AVX512_CORE_AMX", "AVX10")
"""Values of ``ONEDNN_MAX_CPU_ISA`` that still let oneDNN use native bfloat16 instructions."""
_UNCAPPED = ("", "ALL", "DEFAULT")
"""How oneDNN spells no cap (``DEFAULT`` in oneDNN 3, ``ALL`` before)."""


def onednn_cap() -> str:
    """The ISA cap set for oneDNN (``ONEDNN_MAX_CPU_ISA``, or its old name ``DNNL_MAX_CPU_ISA``), upper case;
    "" when there is none."""
    cap = (os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or "").upper()
    return "" if cap in _UNCAPPED else cap


def cpu_isa() -> str:
    """The vector ISA of ATen's CPU kernels (``AVX2``, ``AVX512``, …), with oneDNN's cap when one is set."""
    isa = torch.backends.cpu.get_cpu_capability()
    cap = onednn_cap()
    return f"{isa}, oneDNN capped at {cap}" if cap else isa


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` computes bfloat16 in hardware (GPU support; on the CPU AMX or AVX512-BF16, and
    neither ATen nor oneDNN capped below them, as ``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2`` do)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    has = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    cap = onednn_cap()
    aten = torch.backends.cpu.get_cpu_capability().upper()
    return has and aten.startswith("AVX512") and (not cap or cap.startswith(_BF16_ISA_CAPS))


def cache_dir() -> Path:
    """Where compiled graphs are kept between runs: ``TORCHINDUCTOR_CACHE_DIR`` when set, else the user's
    cache folder (``$XDG_CACHE_HOME/gridgen/inductor``, ``~/.cache/gridgen/inductor``)."""
    given = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if given:
        return Path(given)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "gridgen" / "inductor"


def use_cache_dir() -> Path:
    """Point Inductor's on-disk caches at ``cache_dir()`` (before the first compile of the process)."""
    path = cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(path)
    return path


@dataclass(frozen=True)
class StepPath:
    """How the step runs: on ``device`` (the CPU's ``isa``), compiled or eager, in bfloat16 or float32;
    ``notes``: why a default was not taken, or that an asked-for path will be slow."""

    device: str
    isa: str
    compiled: bool
    bf16: bool
    auto_compile: bool = False
    notes: tuple[str, ...] = ()
    compile_failed: bool = False  # the default compile was tried and failed: eager is its fallback

    def line(self) -> str:
        """One line for the user, e.g. ``path: cpu (AVX2), compiled, float32``."""
        where = f"{self.device} ({self.isa})" if self.device == "cpu" else self.device
        how = "compiled" if self.compiled else "eager"
        text = f"path: {where}, {how}, {'bfloat16' if self.bf16 else 'float32'}"
        return "; ".join((text, *self.notes))

    def as_eager(self, why: str) -> StepPath:
        """The same path run eager, with ``why`` noted (a compile that failed under the default)."""
        return StepPath(self.device, self.isa, False, self.bf16, False, (*self.notes, f"eager: {why}"), True)

    def as_dict(self) -> dict[str, object]:
        """The path as plain values (``--json``)."""
        return {"device": self.device, "isa": self.isa, "compiled": self.compiled, "bf16": self.bf16,
                "notes": list(self.notes)}  # fmt: skip


def choose_path(device: torch.device | str, compile: bool | None = None, precision: str = "auto") -> StepPath:
    """The step's path on ``device``: ``compile`` None compiles when ``compiler_problem`` finds nothing in
    the way (else eager, noted), True always (a missing compiler is then the caller's error), False never;
    ``precision`` one of ``PRECISIONS``."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    device = torch.device(device)
    native = native_bf16(device)
    notes: list[str] = []
    bf16 = precision == "bf16" or (precision == "auto" and native)
    if precision == "bf16" and not native:
        lacks = "no AMX or AVX512-BF16" if device.type == "cpu" else "no native bfloat16"
        notes.append(f"bfloat16 is emulated on this {device.type} ({lacks}): slower than fp32")
    problem = compiler_problem(device) if compile is None else None
    if problem is not None:
        notes.append(f"eager: {problem}")
    compiled = compile if compile is not None else problem is None
    isa = cpu_isa() if device.type == "cpu" else device.type
    return StepPath(device.type, isa, compiled, bf16, compile is None and compiled, tuple(notes))
