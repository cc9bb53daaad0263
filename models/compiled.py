"""A model's ``step`` compiled by TorchInductor with its weights frozen in: the fast path for online use.

``CompiledStepper(model)`` offers the step API (``models.stepping``) of ``model``, with ``step`` compiled
for the two kinds of step a log has in its steady state, teacher forced and fed back (two graphs, both
made by ``warm_up``). A step from the state ``begin`` returned runs eager: that state has taken in nothing
yet and is laid out unlike every later one (PredNet holds no earlier prediction, TAA's window is not yet
filled), so a graph for it would serve one step per log. Freezing folds the weights into the graph
as constants, so the CPU convolutions run on pre-packed oneDNN weights and the elementwise work between
them is fused: on a 2-core CPU a stream's end-to-end p99 is 0.54–0.83 × the eager one, and wrapped
around a ``models.stepping.AutocastStepper`` (bfloat16 convolutions, ``--compile --bf16``) 0.46–0.78 ×,
which brings the cpu-preset models to or under the 100 ms of a 10 Hz sensor (``benchmarks/RESULTS.md``).
The price is the compile itself (15–30 s per model on a 2-core CPU) and three conditions: the steps run
under ``torch.inference_mode`` (no training), the weights stay those of the compile, and so does the
number of CPU threads. Float32 results equal the eager step's to float rounding (about 1e-5).

Compiling for the CPU needs a C++ compiler on PATH (``CXX``, or g++/c++/clang++); ``compiler_problem``
says what is missing, and ``CompileFailed`` carries a compile that failed anyway, in one line.
"""

from __future__ import annotations

import importlib.util
import os
import shutil

import torch
from torch import Tensor

from models.errors import ModelError
from models.stepping import State, Stepper, carry, motion_condition

GRAPHS_PER_CODE = 64
"""Compiled graphs Dynamo may keep per function, over every model of a process (its default, 8, would run
a fifth model of one class eager without a word: its graphs are guarded on that model's frozen weights)."""
WARM_FRAMES = 2
"""Frames ``warm_up`` carries the model over: the first (eager), then teacher-forced and fed-back steps."""


class CompileFailed(ModelError, RuntimeError):
    """The model's step could not be compiled (the message says why, in one line)."""


def compiler_problem(device: torch.device | str = "cpu") -> str | None:
    """Why a step cannot be compiled for ``device`` here (None: it can): a CPU needs a C++ compiler, a GPU
    Triton."""
    device = torch.device(device)
    if device.type == "cuda" and importlib.util.find_spec("triton") is None:
        return "compiling for a GPU needs Triton, which is not installed"
    if device.type != "cpu":
        return None
    wanted = os.environ.get("CXX")
    found = (
        shutil.which(wanted)
        if wanted
        else next((path for name in ("g++", "c++", "clang++") if (path := shutil.which(name))), None)
    )
    if found:
        return None
    where = f"CXX={wanted} is not on PATH" if wanted else "no C++ compiler (g++, c++, clang++) on PATH"
    return f"compiling for the CPU needs a C++ compiler: {where} (Debian/Ubuntu: apt-get install g++)"


class CompiledStepper:
    """``model``'s step API with ``step`` compiled (frozen weights, static shapes); ``begin`` stays eager."""

    def __init__(self, model: Stepper) -> None:
        if not isinstance(model, Stepper):
            raise TypeError(f"{type(model).__name__} has no step API (begin/step) to compile")
        self.model = model
        self.condition = motion_condition(model)
        import torch._dynamo.config as dynamo  # here, not at import: a second of startup for every command
        import torch._inductor.config as inductor

        self._step = torch.compile(model.step, dynamic=False)
        self._fresh: State = None
        self._settings = (  # made once: a step only enters them
            inductor.patch(freezing=True),
            dynamo.patch(recompile_limit=GRAPHS_PER_CODE, fail_on_recompile_limit_hit=True),
        )

    def begin(self, like: Tensor) -> State:
        """The model's own ``begin`` (it runs once per log)."""
        self._fresh = self.model.begin(like)
        return self._fresh

    def step(self, frame: Tensor | None, state: State, **motion: Tensor) -> tuple[Tensor, State]:
        """``model.step``: compiled, or eager from the state ``begin`` returned (see the module notes)."""
        motion = {k: _row_major(v) for k, v in motion.items()}  # graphs guard strides, the state's too
        if state is self._fresh:
            return self.model.step(frame, state, **motion)
        freezing, limits = self._settings
        with freezing, limits:
            return self._step(frame, state, **motion)

    def warm_up(self, like: Tensor, horizon: int) -> None:
        """Compile every graph a log needs now, on zero grids like ``like``, instead of in the first sweeps.

        Raises ``CompileFailed`` (one line) when the compiler is missing or the compile fails, and the
        model's own ``ValueError`` when it cannot take grids like ``like``.
        """
        problem = compiler_problem(like.device)
        if problem is not None:
            raise CompileFailed(problem)
        try:
            with torch.inference_mode():  # frames made here are inference tensors, as the predictors' are
                zeros = torch.zeros_like(like)
                still = None
                if self.condition == "ego_past":
                    still = [like.new_zeros(like.shape[0], 3, dtype=torch.float32)] * WARM_FRAMES
                for _ in carry(self, [zeros] * WARM_FRAMES, max(horizon, 2), still):
                    pass
        except ValueError:
            raise
        except Exception as exc:  # noqa: BLE001 - Inductor raises many kinds; each is reported in one line
            raise CompileFailed(f"compiling the step failed: {_first_line(exc)}") from None


def _row_major(tensor: Tensor) -> Tensor:
    """``tensor`` with row-major strides: ``contiguous()`` keeps a view's stride along a dimension of
    size 1 (a (1, 3) row of a (1, 2, 3) tensor has strides (6, 1)); a graph guarded on (3, 1) recompiles."""
    strides, step = [], 1
    for size in reversed(tensor.shape):
        strides.insert(0, step)
        step *= size
    if tensor.stride() == tuple(strides):
        return tensor  # the usual case: no copy per step
    return torch.empty_like(tensor, memory_format=torch.contiguous_format).copy_(tensor)


def _first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message, with its type when the message is empty."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
