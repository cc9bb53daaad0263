"""Attention-augmented ConvLSTM cells of Lange, Itkina & Kochenderfer (2020).

``TAAConvLSTMCell``: each hidden-to-state transform is [Conv3×3(h_{t-1}) ‖ multi-head temporal attention
from h_{t-1} to H_a past hidden states], the per-lag results summed with learned weights w_τ (Eqs. 5–7).
``SAAConvLSTMCell``: each input-to-state transform is [Conv3×3(x_t) ‖ multi-head self-attention on x_t]
(Eq. 8, Bello et al. 2019). Both use learned relative-position logits (one row table and one column table
per gate, shared across heads), full-size peepholes initialised to 0 and a forget-gate bias of +1, like
the public reference.

How these differ from the reference code while keeping its parameter count:

* the four gates share one convolution per input, one 1×1 q/k/v projection and one batched attention;
* TAA projects every hidden state to keys/values once, when it is produced, and reuses them for the H_a
  later steps that attend to it (the reference re-projects all H_a past states, per gate, every step);
* the H_a lags run as one matmul against all their keys, with w_τ folded into the values, and the
  per-lag merge conv is applied once to the w_τ-weighted sum (it is linear, so
  Σ_τ w_τ·(M·a_τ + b) = M·(Σ_τ w_τ·a_τ) + (Σ_τ w_τ)·b exactly);
* by default (``recompute_attention``) the cells × cells logits are recomputed in backward instead of
  being kept for every step;
* early steps, with fewer than 10 past states, repeat the oldest state h_0 for lags reaching before it
  (the reference instead spreads its H_a picks over the states there are); the steady state is the same;
* attention outputs are laid out (head, channel, row, column) with a transpose; the reference reshapes
  (cells, channels) straight into (channels, rows, columns), which scrambles cells and channels;
* SAA's relative tables are learned parameters (the reference draws them at random in every forward),
  and its relative logits ride inside the one logits matmul (see ``models.layers.relative_attention``);
* initialisation: w_τ = 1/H_a and relative tables ~ N(0, 1/d_k) (Bello et al.), where the reference
  uses a default-initialised 1×1 conv for w_τ and N(0, 1) tables.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import torch
import torch.nn as nn
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from models.layers import (
    GATES,
    LSTMState,
    Peepholes,
    lstm_update,
    relative_attention,
    relative_attention_over_frames,
)

UNIFORM_WINDOW = 10  # "uniform" lags cover the last 10 steps: 1 s at 10 Hz, as in the paper


def history_lags(horizon: int, lags: str | Sequence[int] = "uniform") -> tuple[int, ...]:
    """Lags (steps before the query state h_{t-1}) of the H_a past states TAA attends to.

    ``"uniform"`` spreads them evenly over the last ``UNIFORM_WINDOW`` steps, oldest first — lags
    9, 7, 4, 2 for H_a = 4, the reference's choice; ``"recent"`` takes the H_a most recent states
    (H_a, …, 1); a sequence of ints ≥ 0 is used as given (lag 0 is the query state itself).
    """
    if horizon < 1:
        raise ValueError(f"attention horizon must be ≥ 1, got {horizon}")
    if lags == "uniform":
        if horizon > UNIFORM_WINDOW:
            raise ValueError(f"'uniform' lags need horizon ≤ {UNIFORM_WINDOW}, got {horizon}")
        return tuple(UNIFORM_WINDOW - 1 - (k * UNIFORM_WINDOW) // horizon for k in range(horizon))
    if lags == "recent":
        return tuple(range(horizon, 0, -1))
    if isinstance(lags, str):
        raise ValueError(f"lags must be 'uniform', 'recent' or a sequence of ints, got {lags!r}")
    chosen = tuple(int(lag) for lag in lags)
    if len(chosen) != horizon or min(chosen) < 0:
        raise ValueError(f"need {horizon} lags, each ≥ 0, got {chosen}")
    return chosen


class RelativeMultiHeadAttention(nn.Module):
    """Multi-head attention with relative-position logits for ``gates`` independent transforms at once.

    One 1×1 convolution projects the input to queries, keys and values of every gate and head
    (``key_channels``/``value_channels`` are per head); each gate has its own row/column relative tables,
    shared by its heads, and its own head-merging 1×1 map ``heads·value_channels → out_channels``.
    With ``recompute`` the (cells × cells) logits are not kept for backward but recomputed from q, k, v,
    which cuts the memory of a training step by that much for a small extra forward pass.
    """

    def __init__(
        self,
        in_channels: int,
        *,
        gates: int,
        heads: int,
        key_channels: int,
        value_channels: int,
        out_channels: int,
        size: tuple[int, int],
        recompute: bool = True,
    ) -> None:
        super().__init__()
        if min(gates, heads, key_channels, value_channels, out_channels) < 1:
            raise ValueError("gates, heads and channel counts must all be ≥ 1")
        self.gates, self.heads = gates, heads
        self.key_channels, self.value_channels = key_channels, value_channels
        self.height, self.width = size
        self.recompute = recompute
        self.qkv = nn.Conv2d(in_channels, gates * heads * (2 * key_channels + value_channels), 1)
        merge_in = heads * value_channels
        self.merge_weight = nn.Parameter(torch.empty(gates, out_channels, merge_in))
        self.merge_bias = nn.Parameter(torch.empty(gates, out_channels))
        self.rel_h = nn.Parameter(torch.empty(gates, 2 * self.height - 1, key_channels))
        self.rel_w = nn.Parameter(torch.empty(gates, 2 * self.width - 1, key_channels))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Merge map initialised like a 1×1 conv; relative tables ~ N(0, 1/d_k) as in Bello et al."""
        bound = 1.0 / math.sqrt(self.merge_weight.shape[-1])
        nn.init.uniform_(self.merge_weight, -bound, bound)
        nn.init.uniform_(self.merge_bias, -bound, bound)
        nn.init.normal_(self.rel_h, std=self.key_channels**-0.5)
        nn.init.normal_(self.rel_w, std=self.key_channels**-0.5)

    def project(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(B, C, H, W) → scaled queries, keys, values, each (B, gates, heads, H·W, d)."""
        if tuple(x.shape[-2:]) != (self.height, self.width):
            built = (self.height, self.width)
            raise ValueError(f"attention built for {built} maps, got {tuple(x.shape[-2:])}")
        b = x.shape[0]
        dk, dv, n = self.key_channels, self.value_channels, self.heads
        qkv = self.qkv(x).view(b, self.gates, n * (2 * dk + dv), self.height * self.width)
        q, k, v = qkv.split([n * dk, n * dk, n * dv], dim=2)

        def heads_last(t: Tensor) -> Tensor:
            return t.unflatten(2, (n, -1)).transpose(-1, -2)

        return heads_last(q) * dk**-0.5, heads_last(k), heads_last(v)

    def _tables(self, extra_dims: int) -> tuple[Tensor, Tensor]:
        lead = (self.gates,) + (1,) * (extra_dims + 1)  # broadcast over heads and any extra dims
        return self.rel_h.view(*lead, *self.rel_h.shape[1:]), self.rel_w.view(*lead, *self.rel_w.shape[1:])

    def _run(self, fn: Callable[..., Tensor], *args: Any) -> Tensor:
        if self.recompute and torch.is_grad_enabled():
            return checkpoint(fn, *args, use_reentrant=False)
        return fn(*args)

    def attend(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """Per-head attention outputs (B, gates, heads, *extra, H·W, d_v); extra dims broadcast."""
        table_h, table_w = self._tables(q.dim() - 5)
        return self._run(relative_attention, q, k, v, table_h, table_w, self.height, self.width)

    def attend_history(
        self, q: Tensor, keys: Sequence[Tensor], values: Sequence[Tensor], lag_weights: Tensor
    ) -> Tensor:
        """Σ_τ w_τ · attention(q, keys[τ], values[τ]) per gate and head: (B, gates, heads, H·W, d_v).

        The lags run as one batch; stacking them happens inside the recomputed region, so a training step
        keeps only the per-state keys/values it already holds, not an H_a-fold copy.
        """
        table_h, table_w = self._tables(0)
        return self._run(
            _weighted_lag_attention, q, lag_weights, table_h, table_w, self.height, self.width, *keys, *values
        )

    def merge(self, heads_out: Tensor, bias_scale: Tensor | None = None) -> Tensor:
        """(B, gates, heads, H·W, d_v) → (B, gates, out_channels, H, W), bias times ``bias_scale``."""
        b = heads_out.shape[0]
        flat = heads_out.transpose(-1, -2).reshape(b, self.gates, -1, self.height * self.width)
        bias = self.merge_bias if bias_scale is None else self.merge_bias * bias_scale[:, None]
        out = torch.einsum("gom,bgmp->bgop", self.merge_weight, flat) + bias[None, :, :, None]
        return out.unflatten(-1, (self.height, self.width))


def _weighted_lag_attention(
    q: Tensor, weights: Tensor, table_h: Tensor, table_w: Tensor, height: int, width: int, *kv: Tensor
) -> Tensor:
    """q (B, G, N, P, d) against H_a past keys/values (``kv``: keys, then values), w_τ-weighted sum."""
    lags = len(kv) // 2
    k, v = torch.stack(kv[:lags], dim=3), torch.stack(kv[lags:], dim=3)  # (B, G, N, H_a, P, d)
    return relative_attention_over_frames(q, k, v, weights[:, None, :], table_h, table_w, height, width)


class TemporalState(NamedTuple):
    """TAAConvLSTM state: (h, c), the steps taken (counted up to 2, all the history rule tells apart) and the
    keys/values of the last ``max(lags)`` hidden states, oldest first.

    The window has the same length, and holds distinct tensors, from the first step on (early on, lags
    reaching before h_0 read copies of h_0's), so a compiled step sees one state layout for the whole log.
    """

    h: Tensor
    c: Tensor
    steps: int
    keys: tuple[Tensor, ...]
    values: tuple[Tensor, ...]


class TAAConvLSTMCell(nn.Module):
    """ConvLSTM whose hidden-to-state transforms are TAAConv: [Conv(h_{t-1}) ‖ temporal attention].

    ``d_k``/``d_v`` are per head (the reference gives every head the full d_k = d_v = 0.25·C channels);
    the attention adds ``d_v`` channels to each gate next to the ``C − d_v`` of the bias-free conv.
    """

    def __init__(
        self,
        in_channels: int,
        hidden_channels: int,
        kernel_size: int = 3,
        *,
        size: tuple[int, int],
        heads: int = 4,
        d_k: int,
        d_v: int,
        horizon: int = 4,
        lags: str | Sequence[int] = "uniform",
        forget_bias: float = 1.0,
        recompute_attention: bool = True,
    ) -> None:
        super().__init__()
        if not 0 < d_v <= hidden_channels:
            raise ValueError(f"d_v must be in 1 … {hidden_channels}, got {d_v}")
        self.hidden_channels, self.d_v, self.forget_bias = hidden_channels, d_v, forget_bias
        self.lags = history_lags(horizon, lags)
        pad = kernel_size // 2
        self.input_conv = nn.Conv2d(in_channels, GATES * hidden_channels, kernel_size, padding=pad)
        conv_channels = hidden_channels - d_v
        self.hidden_conv = (
            nn.Conv2d(hidden_channels, GATES * conv_channels, kernel_size, padding=pad, bias=False)
            if conv_channels
            else None
        )
        self.attention = RelativeMultiHeadAttention(
            hidden_channels,
            gates=GATES,
            heads=heads,
            key_channels=d_k,
            value_channels=d_v,
            out_channels=d_v,
            size=size,
            recompute=recompute_attention,
        )
        self.lag_weights = nn.Parameter(torch.full((GATES, horizon), 1.0 / horizon))
        self.peepholes = Peepholes(hidden_channels, size)

    def zero_state(self, batch: int, height: int, width: int, *, like: Tensor) -> TemporalState:
        """Zero (h, c) and no history yet (the first step fills the window)."""
        zeros = like.new_zeros(batch, self.hidden_channels, height, width)
        return TemporalState(zeros, zeros, 0, (), ())

    def forward(self, x: Tensor, state: TemporalState) -> TemporalState:
        """One step: attend from h_{t-1} to the chosen past states, then the LSTM update."""
        h = state.h
        b, _, height, width = h.shape
        q, k, v = self.attention.project(h)
        keys, values = self._window(state.keys, k, state.steps), self._window(state.values, v, state.steps)
        picked = [-1 - lag for lag in self.lags]
        summed = self.attention.attend_history(
            q, [keys[i] for i in picked], [values[i] for i in picked], self.lag_weights
        )
        attn = self.attention.merge(summed, bias_scale=self.lag_weights.sum(-1))
        if self.hidden_conv is not None:
            conv = self.hidden_conv(h).view(b, GATES, -1, height, width)
            attn = torch.cat([conv, attn.to(conv.dtype)], dim=2)
        pre = self.input_conv(x) + attn.reshape(b, GATES * self.hidden_channels, height, width)
        new = lstm_update(pre, state.c, self.peepholes, self.forget_bias)
        return TemporalState(new.h, new.c, min(state.steps + 1, 2), keys[1:], values[1:])

    def _window(self, history: tuple[Tensor, ...], latest: Tensor, steps: int) -> tuple[Tensor, ...]:
        """The ``max(lags) + 1`` projections a step reads from, oldest first, ``latest`` (of h_{t-1}) last.

        Step 0 has only the zero state and step 1 only h_0, so every lag reads ``latest`` there (as copies);
        from step 2 on the window slides: lag τ reads the state τ steps back, or h_0 where that is earlier.
        """
        latest = latest.contiguous()  # a view into the q/k/v projection otherwise: one layout for every slot
        if steps >= 2:
            return (*history, latest)
        return (*(latest.clone() for _ in range(max(self.lags))), latest)


class SAAConvLSTMCell(nn.Module):
    """ConvLSTM whose input-to-state transforms are SAAConv: [Conv(x_t) ‖ self-attention(x_t)].

    ``d_k``/``d_v`` are totals split across the heads (the reference: 0.25·C each, 4 heads).
    """

    def __init__(
        self,
        in_channels: int,
        hidden_channels: int,
        kernel_size: int = 3,
        *,
        size: tuple[int, int],
        heads: int = 4,
        d_k: int,
        d_v: int,
        forget_bias: float = 1.0,
        recompute_attention: bool = True,
    ) -> None:
        super().__init__()
        if not 0 < d_v < hidden_channels:
            raise ValueError(f"d_v must be in 1 … {hidden_channels - 1}, got {d_v}")
        if d_k % heads or d_v % heads:
            raise ValueError(f"d_k = {d_k} and d_v = {d_v} must both be divisible by heads = {heads}")
        self.hidden_channels, self.d_v, self.forget_bias = hidden_channels, d_v, forget_bias
        pad = kernel_size // 2
        self.input_conv = nn.Conv2d(in_channels, GATES * (hidden_channels - d_v), kernel_size, padding=pad)
        self.attention = RelativeMultiHeadAttention(
            in_channels,
            gates=GATES,
            heads=heads,
            key_channels=d_k // heads,
            value_channels=d_v // heads,
            out_channels=d_v,
            size=size,
            recompute=recompute_attention,
        )
        self.hidden_conv = nn.Conv2d(hidden_channels, GATES * hidden_channels, kernel_size, padding=pad)
        self.peepholes = Peepholes(hidden_channels, size)

    def zero_state(self, batch: int, height: int, width: int, *, like: Tensor) -> LSTMState:
        """All-zero (h, c)."""
        zeros = like.new_zeros(batch, self.hidden_channels, height, width)
        return LSTMState(zeros, zeros)

    def forward(self, x: Tensor, state: tuple[Tensor, Tensor]) -> LSTMState:
        """One step: SAAConv on x_t plus Conv on h_{t-1}, then the LSTM update."""
        b, _, height, width = x.shape
        conv = self.input_conv(x).view(b, GATES, -1, height, width)
        attn = self.attention.merge(self.attention.attend(*self.attention.project(x)))
        x_part = torch.cat([conv, attn.to(conv.dtype)], dim=2).view(b, -1, height, width)
        h, c = state
        return lstm_update(x_part + self.hidden_conv(h), c, self.peepholes, self.forget_bias)
