"""One grid at a time: the per-step state API every model of the zoo offers, and the loops built on it.

The protocol (``Stepper``)
--------------------------
* ``state = model.begin(like)`` — ``like`` is a (B, C, H, W) grid giving the batch, size, device and dtype.
  The new state has already made prediction 0 (what ``forward`` returns first: the model's guess from
  nothing); it is ``state.prediction``.
* ``prediction, state = model.step(frame, state)`` — ``frame`` (B, C, H, W) is the grid observed at the
  step the state last predicted; the model takes it in and predicts the next grid. ``frame=None`` means no
  observation: the model feeds itself exactly what its ``forward`` feeds itself past ``n_context``
  (normally its own last prediction).
* A state is a NamedTuple of tensors (with small Python values, lists, tuples or dicts of tensors inside
  where a model needs them) and is never modified in place: a step returns a new state and leaves the old
  one usable, so a rollout can branch from any state. ``map_state`` applies a function to every tensor in
  a state (``clone_state``, ``detach_state``, moving it to another device).
* Every state is bounded: what a step keeps does not grow with the number of steps taken (TAA keeps the
  keys and values of the last ``max(lags)`` hidden states), so a model can run over a log of any length.

``AutocastStepper`` runs a stepper's steps under ``torch.autocast`` (bfloat16 matmuls and convolutions), and
``models.compiled.CompiledStepper`` compiles them; both offer the same API, so the loops take either.

``forward(frames, n_context)`` is ``unroll``: ``begin``, then one ``step`` per frame, teacher forced on
frames < n_context and fed back after. ``predict_ahead`` branches an H-frame rollout from a state without
touching it; ``carry`` is the online loop over a log (teacher forced over frames 0 … t, and at every
frame t a rollout of H frames from the state it reached). Models that cannot run online
(``ego_persistence`` reads the poses of the frames it predicts) raise ``NotSteppable`` from ``begin``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any, NamedTuple, Protocol, TypeVar, runtime_checkable

import torch
from torch import Tensor

State = Any  # a NamedTuple of tensors (see the module notes)
S = TypeVar("S")


class NotSteppable(ValueError):
    """A model that cannot predict one grid at a time (the message names it and says why)."""


def reads_future_poses(name: str) -> str:
    """Why model ``name``, which reads the poses of the frames it predicts, cannot run online."""
    return f"{name} cannot predict online: it reads the poses of the frames it predicts"


@runtime_checkable
class Stepper(Protocol):
    """What every model in the zoo offers besides ``forward``: see the module notes."""

    def begin(self, like: Tensor) -> State:
        """The state before any frame, which has made prediction 0."""
        ...

    def step(self, frame: Tensor | None, state: State) -> tuple[Tensor, State]:
        """Take in ``frame`` (None: feed back) and predict the next grid; the old state stays valid."""
        ...


def map_state(fn: Callable[[Tensor], Tensor], state: S) -> S:
    """``state`` with ``fn`` applied to every tensor in it (NamedTuples, tuples, lists and dicts kept)."""
    if isinstance(state, Tensor):
        return fn(state)
    if isinstance(state, tuple) and hasattr(state, "_fields"):
        return type(state)(*(map_state(fn, v) for v in state))
    if isinstance(state, (tuple, list)):
        return type(state)(map_state(fn, v) for v in state)
    if isinstance(state, dict):
        return {k: map_state(fn, v) for k, v in state.items()}
    return state


def clone_state(state: S) -> S:
    """A deep copy of every tensor in ``state``."""
    return map_state(torch.clone, state)


def detach_state(state: S) -> S:
    """``state`` cut from the autograd graph (e.g. truncated backpropagation through a long log)."""
    return map_state(torch.Tensor.detach, state)


def state_tensors(state: State) -> Iterator[Tensor]:
    """Every tensor held in ``state`` (to measure what it keeps)."""
    found: list[Tensor] = []
    map_state(lambda t: found.append(t) or t, state)
    return iter(found)


def unroll(model: Stepper, frames: Tensor, n_context: int) -> Tensor:
    """The zoo's ``forward`` contract from the step API: (B, T, C, H, W) → (B, T, C, H, W) predictions.

    Prediction 0 is the state's from ``begin``; prediction t reads frame t − 1 while t − 1 < n_context and
    feeds back (``frame=None``) after, so frames ≥ n_context are never read.
    """
    state = model.begin(frames[:, 0])
    predictions = [state.prediction]
    for t in range(1, frames.shape[1]):
        prediction, state = model.step(frames[:, t - 1] if t - 1 < n_context else None, state)
        predictions.append(prediction)
    return torch.stack(predictions, dim=1)


def predict_ahead(model: Stepper, state: State, horizon: int) -> Tensor:
    """(B, horizon, C, H, W): the ``horizon`` grids after the one ``state`` last took in, fed back.

    The first is the state's own prediction; ``state`` is not changed (the rollout branches from it).
    """
    predictions = [state.prediction]
    for _ in range(horizon - 1):
        prediction, state = model.step(None, state)
        predictions.append(prediction)
    return torch.stack(predictions, dim=1)


class Carried(NamedTuple):
    """One frame of ``carry``: its index, the state after taking it in, and the rollout from there."""

    t: int
    state: State
    rollout: Tensor  # (B, horizon, C, H, W): predictions of frames t + 1 … t + horizon


def carry(model: Stepper, frames: Iterable[Tensor], horizon: int) -> Iterator[Carried]:
    """The online loop: take in each (B, C, H, W) frame in turn and, after frame t, predict frames
    t + 1 … t + horizon from the state carried over frames 0 … t.

    ``carry(model, frames[:, :T].unbind(1), H)`` yields at frame t the same rollout as
    ``model(frames[:, :t + 1 + H], n_context=t + 1)[:, t + 1:]`` (tested for every model).
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    state: State = None
    for t, frame in enumerate(frames):
        if state is None:
            state = model.begin(frame)
        _, state = model.step(frame, state)
        yield Carried(t, state, predict_ahead(model, state, horizon))


class RecurrentState(NamedTuple):
    """The state of a ``OneStepPredictor``: the model's own recurrent state and its pending prediction."""

    inner: Any
    prediction: Tensor


class OneStepPredictor:
    """``begin``/``step`` for a model whose ``advance(x, inner)`` maps the last known grid and its recurrent
    state (None: all zeros) to the next grid and the new state: the ConvLSTM, PredRNN++ and CDNA.

    The class using it defines ``advance``. Prediction 0 is ``advance`` of an all-zero grid (the vacuous
    "all unknown" one) from the zero state; fed back, the model reads its own last prediction.
    """

    def begin(self, like: Tensor) -> RecurrentState:
        """Prediction 0 from an all-zero grid like ``like`` (B, C, H, W) and the zero state."""
        prediction, inner = self.advance(torch.zeros_like(like), None)  # type: ignore[attr-defined]
        return RecurrentState(inner, prediction.to(like.dtype))

    def step(self, frame: Tensor | None, state: RecurrentState) -> tuple[Tensor, RecurrentState]:
        """The next grid from ``frame`` (None: the state's own prediction)."""
        x = state.prediction if frame is None else frame
        prediction, inner = self.advance(x, state.inner)  # type: ignore[attr-defined]
        prediction = prediction.to(x.dtype)
        return prediction, RecurrentState(inner, prediction)


class AutocastStepper:
    """``inner``'s step API under ``torch.autocast(device_type, dtype)``: convolutions and matmuls in
    ``dtype`` (bfloat16: AMX/AVX512-BF16 CPUs and GPUs run them several times faster), the rest as is.

    Predictions come back as float32. They are not the float32 model's to rounding: a cell near one of
    the model's sharp decisions can come out differently (see ``benchmarks/bench_stream.py``).
    """

    def __init__(self, inner: Stepper, device_type: str = "cpu", dtype: torch.dtype = torch.bfloat16) -> None:
        self.inner, self.device_type, self.dtype = inner, device_type, dtype

    def begin(self, like: Tensor) -> State:
        """``inner.begin`` under autocast."""
        with torch.autocast(self.device_type, dtype=self.dtype):
            return self.inner.begin(like)

    def step(self, frame: Tensor | None, state: State) -> tuple[Tensor, State]:
        """``inner.step`` under autocast, the prediction as float32."""
        with torch.autocast(self.device_type, dtype=self.dtype):
            prediction, state = self.inner.step(frame, state)
        return prediction.float(), state
