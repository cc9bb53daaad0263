"""Relative-position attention against a naive double loop, the TAA lag choice, and the fused TAA/SAA
attention paths against straightforward per-gate, per-lag versions."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from models.attention import (
    RelativeMultiHeadAttention,
    SAAConvLSTMCell,
    TAAConvLSTMCell,
    TemporalState,
    history_lags,
)
from models.layers import ConvLSTMCell, relative_attention, relative_logits


def naive_relative_attention(q, k, v, table_h, table_w, height, width):
    """Softmax over keys j of q_i·k_j + q_i·table_h[Δrow + H − 1] + q_i·table_w[Δcol + W − 1].

    Cells are row-major (i = row_i·W + col_i) and Δ is key minus query."""
    cells = height * width
    out = torch.zeros(cells, v.shape[-1], dtype=q.dtype)
    for i in range(cells):
        row_i, col_i = divmod(i, width)
        logits = torch.zeros(cells, dtype=q.dtype)
        for j in range(cells):
            row_j, col_j = divmod(j, width)
            logits[j] = (
                q[i] @ k[j]
                + q[i] @ table_h[row_j - row_i + height - 1]
                + q[i] @ table_w[col_j - col_i + width - 1]
            )
        out[i] = F.softmax(logits, dim=0) @ v
    return out


@pytest.mark.parametrize("height, width", [(3, 4), (5, 2), (1, 3)])
def test_relative_attention_matches_naive_loop(height, width):
    g = torch.Generator().manual_seed(height * 10 + width)
    cells, d_k, d_v = height * width, 5, 3
    q = torch.randn(2, cells, d_k, generator=g, dtype=torch.float64)
    k = torch.randn(2, cells, d_k, generator=g, dtype=torch.float64)
    v = torch.randn(2, cells, d_v, generator=g, dtype=torch.float64)
    table_h = torch.randn(2 * height - 1, d_k, generator=g, dtype=torch.float64)
    table_w = torch.randn(2 * width - 1, d_k, generator=g, dtype=torch.float64)
    fast = relative_attention(q, k, v, table_h, table_w, height, width)
    for b in range(2):
        slow = naive_relative_attention(q[b], k[b], v[b], table_h, table_w, height, width)
        torch.testing.assert_close(fast[b], slow)


def _reference_module():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "reference_taa.py"
    spec = importlib.util.spec_from_file_location("reference_taa", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("height, width", [(4, 4), (3, 5)])
def test_relative_logits_match_bellos_rel_to_abs_construction(height, width):
    """Our two-matmul relative logits equal the padding-and-repeat construction the reference uses."""
    ref = _reference_module()
    g = torch.Generator().manual_seed(11)
    heads, d = 2, 3
    q = torch.randn(2, heads, height, width, d, generator=g, dtype=torch.float64)  # (B, N, H, W, d)
    table_h = torch.randn(2 * height - 1, d, generator=g, dtype=torch.float64)
    table_w = torch.randn(2 * width - 1, d, generator=g, dtype=torch.float64)
    theirs = ref._relative_logits_1d(q.transpose(2, 3), table_h, width, height, heads, "h")
    theirs = theirs + ref._relative_logits_1d(q, table_w, height, width, heads, "w")
    ours = relative_logits(q.flatten(2, 3), table_h, table_w, height, width)
    torch.testing.assert_close(ours, theirs)


def test_relative_attention_broadcasts_one_query_over_several_frames():
    g = torch.Generator().manual_seed(7)
    height, width, lags = 3, 3, 4
    q = torch.randn(2, 1, 9, 4, generator=g, dtype=torch.float64)
    k = torch.randn(2, lags, 9, 4, generator=g, dtype=torch.float64)
    v = torch.randn(2, lags, 9, 6, generator=g, dtype=torch.float64)
    tables = [torch.randn(2, 1, 5, 4, generator=g, dtype=torch.float64) for _ in range(2)]  # one per batch
    fast = relative_attention(q, k, v, *tables, height, width)
    assert fast.shape == (2, lags, 9, 6)
    for b in range(2):
        for lag in range(lags):
            slow = naive_relative_attention(
                q[b, 0], k[b, lag], v[b, lag], tables[0][b, 0], tables[1][b, 0], height, width
            )
            torch.testing.assert_close(fast[b, lag], slow)


def test_uniform_lags_cover_the_last_second():
    assert history_lags(4) == (9, 7, 4, 2)
    assert history_lags(4, "uniform") == (9, 7, 4, 2)
    assert history_lags(1) == (9,)
    assert history_lags(10) == (9, 8, 7, 6, 5, 4, 3, 2, 1, 0)  # lag 0 is the query state itself


@pytest.mark.parametrize("horizon", range(1, 11))
def test_uniform_lags_match_the_references_linspace(horizon):
    """Steady state of np.linspace(len − 10, len, H_a, endpoint=False) over a history of length len."""
    length = 30  # history holds the zero state and h_0 … h_28; the query h_28 is at index length − 1
    picks = np.linspace(length - 10, length, horizon, endpoint=False).astype(int)
    assert history_lags(horizon) == tuple(int(length - 1 - p) for p in picks)


def test_recent_and_explicit_lags():
    assert history_lags(4, "recent") == (4, 3, 2, 1)
    assert history_lags(2, (1, 5)) == (1, 5)
    for bad in [(4, "sideways"), (2, (1,)), (2, (-1, 1)), (11, "uniform"), (0, "recent")]:
        with pytest.raises(ValueError):
            history_lags(*bad)


def history_position(step: int, lag: int) -> int:
    """The history rule, stated on buffer positions: the state ``lag`` steps before the query at ``step``.

    Position 0 is the initial zero state, position s + 1 is h_s, and the query at step t is position t. A lag
    reaching before h_0 repeats the oldest state produced so far (h_0); only step 0 attends to position 0.
    """
    return max(step - lag, min(step, 1))


def test_history_positions_repeat_the_oldest_state_early_on():
    lags = history_lags(4)
    # position 0 is the zero initial state, position s + 1 is h_s, the query at step t is position t
    assert [history_position(0, lag) for lag in lags] == [0, 0, 0, 0]
    assert [history_position(1, lag) for lag in lags] == [1, 1, 1, 1]
    assert [history_position(5, lag) for lag in lags] == [1, 1, 1, 3]
    assert [history_position(9, lag) for lag in lags] == [1, 2, 5, 7]
    assert [history_position(20, lag) for lag in lags] == [11, 13, 16, 18]  # steady state: lags 9, 7, 4, 2


def _taa_cell(**kw) -> TAAConvLSTMCell:
    torch.manual_seed(0)
    return TAAConvLSTMCell(6, 8, size=(3, 4), heads=2, d_k=3, d_v=4, horizon=4, **kw).double()


def _state_at(cell: TAAConvLSTMCell, seed: int = 0) -> TemporalState:
    """A hand-made steady-state (step ≥ 2) state with random keys/values in every window slot."""
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(1, 8, 3, 4, generator=g, dtype=torch.float64)
    q, k, v = cell.attention.project(h)
    span = max(cell.lags)
    keys = tuple(torch.randn(k.shape, generator=g, dtype=k.dtype) for _ in range(span))
    values = tuple(torch.randn(v.shape, generator=g, dtype=v.dtype) for _ in range(span))
    return TemporalState(h, torch.randn(h.shape, generator=g, dtype=h.dtype), 2, keys, values)


@pytest.mark.parametrize("lags", ["uniform", "recent"])
def test_taa_reads_exactly_the_chosen_past_states(lags):
    cell = _taa_cell(lags=lags).eval()
    x = torch.randn(1, 6, 3, 4, dtype=torch.float64)
    state = _state_at(cell)
    span = len(state.keys)
    picked = {span - lag for lag in cell.lags}  # slot span - τ holds the state τ steps before the query
    base = cell(x, state).h
    for slot in range(span):
        keys = list(state.keys)
        keys[slot] = keys[slot] + torch.randn(keys[slot].shape, dtype=keys[slot].dtype)  # (not a constant)
        changed = cell(x, state._replace(keys=tuple(keys))).h
        assert torch.equal(base, changed) != (slot in picked), f"slot {slot}, picked {sorted(picked)}"


def test_taa_state_keeps_one_layout_from_the_first_step():
    """A fixed-length window of distinct tensors, a saturating step count: a compiled step sees one state."""
    cell = _taa_cell().eval()
    x = torch.randn(1, 6, 3, 4, dtype=torch.float64)
    state = cell.zero_state(1, 3, 4, like=x)
    with torch.no_grad():
        for step in range(30):
            state = cell(x, state)
            assert state.steps == min(step + 1, 2)
            assert len(state.keys) == len(state.values) == 9  # max(lags): the next step adds its own
            held = [id(t) for t in (*state.keys, *state.values)]
            assert len(set(held)) == len(held)


@pytest.mark.parametrize("lags", ["uniform", "recent"])
def test_taa_cached_history_matches_recomputing_it_every_step(lags):
    """Unroll the cell from its zero state; at every step redo the attention from the raw hidden states."""
    cell = _taa_cell(lags=lags).eval()
    with torch.no_grad():  # make the peepholes and w_τ matter
        for param in (cell.lag_weights, *cell.peepholes.parameters()):
            param.copy_(torch.randn(param.shape))
    g = torch.Generator().manual_seed(5)
    xs = torch.randn(14, 1, 6, 3, 4, generator=g, dtype=torch.float64)
    state = cell.zero_state(1, 3, 4, like=xs)
    hiddens = [state.h]  # buffer position p holds hiddens[p]
    att = cell.attention
    with torch.no_grad():
        for step, x in enumerate(xs):
            q, _, _ = att.project(hiddens[-1])
            picked = [hiddens[history_position(step, lag)] for lag in cell.lags]
            per_lag = [att.merge(att.attend(q, *att.project(h)[1:])) for h in picked]
            weights = cell.lag_weights.T.reshape(-1, 1, 4, 1, 1, 1)  # (lag, 1, gate, 1, 1, 1)
            mta = sum(w * out for w, out in zip(weights, per_lag, strict=True))
            conv = cell.hidden_conv(hiddens[-1]).view(1, 4, -1, 3, 4)
            pre = cell.input_conv(x) + torch.cat([conv, mta], dim=2).view(1, -1, 3, 4)
            c = state.c
            i, f, c_in, o = pre.chunk(4, dim=1)
            p = cell.peepholes
            forget, write = torch.sigmoid(f + c * p.w_cf + 1.0), torch.sigmoid(i + c * p.w_ci)
            c_expected = forget * c + write * torch.tanh(c_in)
            h_expected = torch.sigmoid(o + c_expected * p.w_co) * torch.tanh(c_expected)
            state = cell(x, state)
            torch.testing.assert_close(state.h, h_expected)
            torch.testing.assert_close(state.c, c_expected)
            hiddens.append(state.h)


def test_taa_attention_equals_the_per_lag_merge_then_weighted_sum():
    """Fused path == reference order: attend to each lag, merge its heads (with bias), then Σ_τ w_τ · …"""
    cell = _taa_cell()
    with torch.no_grad():
        cell.lag_weights.copy_(torch.randn(cell.lag_weights.shape))
        cell.attention.merge_bias.copy_(torch.randn(cell.attention.merge_bias.shape))
    state = _state_at(cell)
    att = cell.attention
    q, _, _ = att.project(state.h)
    keys = [state.keys[len(state.keys) - lag] for lag in cell.lags]
    values = [state.values[len(state.values) - lag] for lag in cell.lags]
    fused = att.merge(att.attend_history(q, keys, values, cell.lag_weights), cell.lag_weights.sum(-1))
    slow = 0
    for lag, (k, v) in enumerate(zip(keys, values, strict=True)):
        merged = att.merge(att.attend(q, k, v))  # (B, gates, d_v, H, W)
        slow = slow + merged * cell.lag_weights[:, lag].view(1, -1, 1, 1, 1)
    torch.testing.assert_close(fused, slow)


def _saa_cell() -> SAAConvLSTMCell:
    torch.manual_seed(0)
    return SAAConvLSTMCell(6, 8, size=(3, 4), heads=2, d_k=4, d_v=2).double()


@pytest.mark.parametrize("make", [_taa_cell, _saa_cell])
def test_recomputed_attention_gives_the_same_gradients(make):
    grads = []
    for recompute in (True, False):
        cell = make()
        cell.attention.recompute = recompute
        x = torch.randn(1, 6, 3, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        state = cell.zero_state(1, 3, 4, like=x)
        for _ in range(4):
            state = cell(x, state)
        state.h.square().sum().backward()
        grads.append({n: p.grad for n, p in cell.named_parameters()})
    for name, grad in grads[0].items():
        torch.testing.assert_close(grad, grads[1][name], msg=name)


def test_gated_attention_matches_one_gate_and_head_at_a_time():
    torch.manual_seed(3)
    height, width, heads, d_k, d_v = 3, 2, 2, 3, 4
    att = RelativeMultiHeadAttention(
        5, gates=3, heads=heads, key_channels=d_k, value_channels=d_v, out_channels=2, size=(height, width)
    ).double()
    x = torch.randn(1, 5, height, width, dtype=torch.float64)
    fused = att.merge(att.attend(*att.project(x)))  # (1, gates, 2, H, W)
    qkv = att.qkv(x).view(3, heads * (2 * d_k + d_v), height * width)
    for gate in range(3):
        q, k, v = qkv[gate].split([heads * d_k, heads * d_k, heads * d_v])
        outs = []
        for head in range(heads):
            qh = q[head * d_k : (head + 1) * d_k].T * d_k**-0.5
            kh, vh = k[head * d_k : (head + 1) * d_k].T, v[head * d_v : (head + 1) * d_v].T
            outs.append(naive_relative_attention(qh, kh, vh, att.rel_h[gate], att.rel_w[gate], height, width))
        heads_cat = torch.cat(outs, dim=1).T  # (heads·d_v, cells), head-major channels
        merged = att.merge_weight[gate] @ heads_cat + att.merge_bias[gate][:, None]
        torch.testing.assert_close(fused[0, gate], merged.view(2, height, width))


def test_saa_relative_tables_are_learned_parameters():
    cell = SAAConvLSTMCell(6, 8, size=(4, 4), heads=2, d_k=4, d_v=2)
    names = dict(cell.named_parameters())
    assert names["attention.rel_h"].shape == (4, 7, 2) and names["attention.rel_w"].shape == (4, 7, 2)
    assert "attention.rel_h" in cell.state_dict()
    x = torch.randn(1, 6, 4, 4)
    state = cell.zero_state(1, 4, 4, like=x)
    cell(x, state).h.sum().backward()
    assert names["attention.rel_h"].grad.abs().sum() > 0 and names["attention.rel_w"].grad.abs().sum() > 0


def test_attention_rejects_inconsistent_sizes():
    with pytest.raises(ValueError, match="divisible"):
        SAAConvLSTMCell(6, 8, size=(4, 4), heads=3, d_k=4, d_v=2)
    cell = _taa_cell()
    x = torch.randn(1, 6, 5, 5, dtype=torch.float64)
    with pytest.raises(ValueError, match="attention built for"):
        cell(x, cell.zero_state(1, 5, 5, like=x))


def test_convlstm_cell_with_peepholes_follows_the_equations():
    torch.manual_seed(0)
    cell = ConvLSTMCell(3, 4, 3, peephole_size=(5, 6), forget_bias=1.0).double()
    with torch.no_grad():
        for param in cell.peepholes.parameters():
            param.copy_(torch.randn(param.shape))
    x = torch.randn(2, 3, 5, 6, dtype=torch.float64)
    h, c = torch.randn(2, 4, 5, 6, dtype=torch.float64), torch.randn(2, 4, 5, 6, dtype=torch.float64)
    i, f, g, o = cell.gates(torch.cat([x, h], dim=1)).chunk(4, dim=1)
    p = cell.peepholes
    c_new = torch.sigmoid(f + p.w_cf * c + 1.0) * c + torch.sigmoid(i + p.w_ci * c) * torch.tanh(g)
    h_new = torch.sigmoid(o + p.w_co * c_new) * torch.tanh(c_new)
    out = cell(x, (h, c))
    torch.testing.assert_close(out.h, h_new)
    torch.testing.assert_close(out.c, c_new)
    with pytest.raises(ValueError, match="peepholes were built for"):
        cell(x[..., :4], (h[..., :4], c[..., :4]))
