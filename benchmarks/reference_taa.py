"""A re-implementation of the public reference's PredNet + TAAConvLSTM, kept only as a baseline to time.

It reproduces the *structure* of ``sisl/AttentionAugmentedConvLSTM`` (our own code, written from reading
it): a separate convolution per gate, a separate attention module per gate that re-projects all H_a past
hidden states every step, lags folded into the batch with ``repeat_interleave``, Bello's relative logits
via ``rel_to_abs`` padding and materialised ``repeat``s, a per-lag head merge before the w_τ conv, the
history gathered with ``np.linspace`` into a fresh zero tensor each step, and its plain reshape of
(cells, channels) attention outputs into (channels, rows, columns). Devices follow the input instead of
``cuda:0``. Same parameter count as the reference and ``prednet_taa``: 7,222,094.

Not registered in ``models``: it exists to measure ``models.prednet_taa`` against
(``benchmarks/bench_models.py``).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

PAPER_PARAMETERS = 7_222_094


class ReferenceConvLSTMCell(nn.Module):
    """Four gate convolutions over one concatenated input, no peepholes, no forget bias."""

    def __init__(self, in_channels: int, hidden: int, kernel: int) -> None:
        super().__init__()
        pad = kernel // 2
        self.w_i = nn.Conv2d(in_channels, hidden, kernel, padding=pad)
        self.w_f = nn.Conv2d(in_channels, hidden, kernel, padding=pad)
        self.w_o = nn.Conv2d(in_channels, hidden, kernel, padding=pad)
        self.w_c = nn.Conv2d(in_channels, hidden, kernel, padding=pad)

    def forward(self, inputs: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        """(cat(R, E, up), c) → (h, c)."""
        i = torch.sigmoid(self.w_i(inputs))
        f = torch.sigmoid(self.w_f(inputs))
        o = torch.sigmoid(self.w_o(inputs))
        c = f * c + i * torch.tanh(self.w_c(inputs))
        return o * torch.tanh(c), c


def _rel_to_abs(x: Tensor) -> Tensor:
    """Bello et al.'s padding trick: (B, N, L, 2L − 1) relative → (B, N, L, L) absolute logits."""
    b, n, length, _ = x.shape
    x = torch.cat([x, x.new_zeros(b, n, length, 1)], dim=3)
    flat = torch.cat([x.reshape(b, n, 2 * length * length), x.new_zeros(b, n, length - 1)], dim=2)
    return flat.reshape(b, n, length + 1, 2 * length - 1)[:, :, :length, length - 1 :]


def _relative_logits_1d(q: Tensor, table: Tensor, rows: int, cols: int, heads: int, transpose: str) -> Tensor:
    """Relative logits along the last spatial axis, expanded to a full (B, N, HW, HW) tensor."""
    logits = torch.einsum("bhxyd,md->bhxym", q, table)
    logits = _rel_to_abs(logits.reshape(-1, heads * rows, cols, 2 * cols - 1))
    logits = logits.reshape(-1, heads, rows, cols, cols).unsqueeze(3).repeat(1, 1, 1, rows, 1, 1)
    if transpose == "w":
        logits = logits.transpose(3, 4)
    else:
        logits = logits.transpose(2, 4).transpose(4, 5).transpose(3, 5)
    return logits.reshape(-1, heads, rows * cols, rows * cols)


class ReferenceSpatialAttention(nn.Module):
    """One gate's attention: separate q/k/v 1×1 convs (every head d_k wide), relative tables, head merge."""

    def __init__(self, channels: int, d_k: int, d_v: int, heads: int, size: tuple[int, int]) -> None:
        super().__init__()
        self.d_k, self.d_v, self.heads = d_k, d_v, heads
        height, width = size
        self.q_conv = nn.Conv2d(channels, heads * d_k, 1)
        self.k_conv = nn.Conv2d(channels, heads * d_k, 1)
        self.v_conv = nn.Conv2d(channels, heads * d_v, 1)
        self.attn_out = nn.Conv2d(heads * d_v, d_v, 1)
        self.key_rel_w = nn.Parameter(torch.randn(2 * width - 1, d_k))
        self.key_rel_h = nn.Parameter(torch.randn(2 * height - 1, d_k))

    def forward(self, q_x: Tensor, k_x: Tensor, v_x: Tensor) -> Tensor:
        """Queries from ``q_x``, keys/values from ``k_x``/``v_x`` (all (B', C, H, W)) → (B', d_v, H, W)."""
        b, _, height, width = q_x.shape
        n, dk, dv = self.heads, self.d_k, self.d_v
        q = self.q_conv(q_x).reshape(b, n, dk, height, width)
        k = self.k_conv(k_x).reshape(b, n, dk, height, width)
        v = self.v_conv(v_x).reshape(b, n, dv, height, width)
        q *= dk**-0.5
        flat_q, flat_k = q.reshape(b, n, dk, -1), k.reshape(b, n, dk, -1)
        flat_v = v.reshape(b, n, dv, -1)
        logits = torch.matmul(flat_q.transpose(2, 3), flat_k)
        q_grid = q.transpose(2, 4).transpose(2, 3)  # (B, N, H, W, d)
        logits += _relative_logits_1d(q_grid.transpose(2, 3), self.key_rel_h, width, height, n, "h")
        logits += _relative_logits_1d(q_grid, self.key_rel_w, height, width, n, "w")
        weights = F.softmax(logits, dim=-1)
        out = torch.matmul(weights, flat_v.transpose(2, 3))  # (B, N, HW, d_v)
        # the reference's plain reshape of (cells, d_v) into (d_v, rows, columns)
        out = out.reshape(b, n, dv, height, width).reshape(b, n * dv, height, width)
        return self.attn_out(out)


class ReferenceTemporalAttention(nn.Module):
    """Attention from one query map to each of H_a past maps, lags folded into the batch, w_τ as a conv."""

    def __init__(self, channels: int, horizon: int, d_k: int, d_v: int, heads: int, size: tuple[int, int]):
        super().__init__()
        self.d_v = d_v
        self.spatial = ReferenceSpatialAttention(channels, d_k, d_v, heads, size)
        self.temporal_weights = nn.Conv2d(horizon, 1, 1, bias=False)

    def forward(self, rep: Tensor, history: Tensor) -> Tensor:
        """``rep`` (B, C, H, W), ``history`` (B, H_a, C, H, W) → (B, d_v, H, W)."""
        b, lags, c, height, width = history.shape
        history = history.reshape(b * lags, c, height, width)
        queries = torch.repeat_interleave(rep, repeats=lags, dim=0)
        out = self.spatial(queries, history, history).reshape(b, lags, self.d_v, height, width)
        out = out.transpose(1, 2).reshape(b * self.d_v, lags, height, width)
        return self.temporal_weights(out).reshape(b, self.d_v, height, width)


class ReferenceTAAConv2d(nn.Module):
    """One hidden-to-state transform: [bias-free Conv(h) ‖ temporal attention]."""

    def __init__(self, channels: int, kernel: int, horizon: int, d_k: int, d_v: int, heads: int, size):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels - d_v, kernel, padding=kernel // 2, bias=False)
        self.attention = ReferenceTemporalAttention(channels, horizon, d_k, d_v, heads, size)

    def forward(self, rep: Tensor, history: Tensor) -> Tensor:
        """(h_{t-1}, past states) → (B, C, H, W)."""
        return torch.cat([self.conv(rep), self.attention(rep, history)], dim=1)


class ReferenceTAAConvLSTMCell(nn.Module):
    """Per-gate input convs and TAAConv hidden transforms, full-size peepholes, forget bias +1."""

    def __init__(
        self,
        in_channels: int,
        hidden: int,
        kernel: int,
        *,
        horizon: int,
        d_k: int,
        d_v: int,
        heads: int,
        size: tuple[int, int],
        forget_bias: float = 1.0,
    ) -> None:
        super().__init__()
        self.forget_bias = forget_bias
        pad = kernel // 2

        def taa() -> ReferenceTAAConv2d:
            return ReferenceTAAConv2d(hidden, kernel, horizon, d_k, d_v, heads, size)

        self.w_xi, self.w_hi = nn.Conv2d(in_channels, hidden, kernel, padding=pad), taa()
        self.w_xf, self.w_hf = nn.Conv2d(in_channels, hidden, kernel, padding=pad), taa()
        self.w_xc, self.w_hc = nn.Conv2d(in_channels, hidden, kernel, padding=pad), taa()
        self.w_xo, self.w_ho = nn.Conv2d(in_channels, hidden, kernel, padding=pad), taa()
        self.w_ci = nn.Parameter(torch.zeros(1, hidden, *size))
        self.w_cf = nn.Parameter(torch.zeros(1, hidden, *size))
        self.w_co = nn.Parameter(torch.zeros(1, hidden, *size))

    def forward(self, inputs: Tensor, rep: Tensor, c: Tensor, history: Tensor) -> tuple[Tensor, Tensor]:
        """(E, h_{t-1}, c_{t-1}, past states) → (h, c)."""
        i = torch.sigmoid(self.w_xi(inputs) + self.w_hi(rep, history) + c * self.w_ci)
        f = torch.sigmoid(self.w_xf(inputs) + self.w_hf(rep, history) + c * self.w_cf + self.forget_bias)
        c = f * c + i * torch.tanh(self.w_xc(inputs) + self.w_hc(rep, history))
        o = torch.sigmoid(self.w_xo(inputs) + self.w_ho(rep, history) + c * self.w_co)
        return o * torch.tanh(c), c


class ReferencePredNetTAA(nn.Module):
    """The reference's PredNet loop with TAAConvLSTM in the top layer, ``model(frames, n_context)``."""

    def __init__(
        self,
        *,
        stack_sizes=(2, 48, 96, 192),
        input_size=(128, 128),
        heads: int = 4,
        horizon: int = 4,
        pixel_max: float = 1.0,
    ) -> None:
        super().__init__()
        self.stack_sizes, self.horizon, self.pixel_max = tuple(stack_sizes), horizon, pixel_max
        n = len(stack_sizes)
        height, width = input_size
        self.cells = nn.ModuleList()
        self.ahat = nn.ModuleList()
        self.a = nn.ModuleList()
        for layer, channels in enumerate(stack_sizes):
            size = (height >> layer, width >> layer)
            if layer < n - 1:
                self.cells.append(ReferenceConvLSTMCell(3 * channels + stack_sizes[layer + 1], channels, 3))
                self.a.append(nn.Conv2d(2 * channels, stack_sizes[layer + 1], 3, padding=1))
            else:
                d = channels * 250 // 1000
                self.cells.append(
                    ReferenceTAAConvLSTMCell(
                        2 * channels, channels, 3, horizon=horizon, d_k=d, d_v=d, heads=heads, size=size
                    )
                )
            self.ahat.append(nn.Conv2d(channels, channels, 3, padding=1))

    def history(self, states: list[Tensor]) -> Tensor:
        """The reference's pick: H_a indices spread over the last 10 entries, copied into a zero tensor."""
        length = len(states)
        idx = np.linspace(max(length - 10, 1), length, self.horizon, endpoint=False).astype(int)
        if length == 1:
            idx = idx - 1
        out = states[0].new_zeros(states[0].shape[0], self.horizon, *states[0].shape[1:])
        for t in range(self.horizon):
            out[:, t] = states[idx[t]]
        return out

    def forward(self, frames: Tensor, n_context: int) -> Tensor:
        """(B, T, 2, H, W) → (B, T, 2, H, W) predictions, extrapolating from ``n_context`` on."""
        b, steps, _, height, width = frames.shape
        n = len(self.stack_sizes)
        sizes = [(height >> layer, width >> layer) for layer in range(n)]
        reps = [frames.new_zeros(b, c, *s) for c, s in zip(self.stack_sizes, sizes, strict=True)]
        cells = list(reps)
        errors = [frames.new_zeros(b, 2 * c, *s) for c, s in zip(self.stack_sizes, sizes, strict=True)]
        history = [frames.new_zeros(b, self.stack_sizes[-1], *sizes[-1])]
        predictions = []
        for t in range(steps):
            target = frames[:, t] if t < n_context else predictions[-1]
            for layer in reversed(range(n)):
                if layer == n - 1:
                    reps[layer], cells[layer] = self.cells[layer](
                        errors[layer], reps[layer], cells[layer], self.history(history)
                    )
                    history.append(reps[layer])
                else:
                    up = F.interpolate(reps[layer + 1], scale_factor=2.0, mode="nearest")
                    inputs = torch.cat([reps[layer], errors[layer], up], dim=1)
                    reps[layer], cells[layer] = self.cells[layer](inputs, cells[layer])
            for layer in range(n):
                ahat = F.relu(self.ahat[layer](reps[layer]))
                if layer == 0:
                    ahat = torch.min(ahat, torch.ones_like(ahat) * self.pixel_max)
                    predictions.append(ahat)
                errors[layer] = torch.cat([F.relu(ahat - target), F.relu(target - ahat)], dim=1)
                if layer < n - 1:
                    target = F.max_pool2d(F.relu(self.a[layer](errors[layer])), 2)
        return torch.stack(predictions, dim=1)


def reference_taa(**options) -> ReferencePredNetTAA:
    """Build the baseline at the paper's configuration and check its size against the reference's."""
    model = ReferencePredNetTAA(**options)
    if not options:
        count = sum(p.numel() for p in model.parameters())
        if count != PAPER_PARAMETERS:
            raise AssertionError(f"reference TAA has {count:,} parameters, expected {PAPER_PARAMETERS:,}")
    return model
