"""Dempster-Shafer kernels: the paper's worked values, algebraic laws, and the NumPy twins."""

from __future__ import annotations

import numpy as np
import numpy_reference as ref
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gridgen import dst


def _masses(draw_o: float, draw_f: float) -> tuple[float, float]:
    """Map two unit draws onto a valid (m_O, m_F) pair with m_O + m_F ≤ 1."""
    return draw_o * (1.0 - draw_f), draw_f * (1.0 - draw_o)


unit = st.floats(0.0, 1.0, allow_nan=False)
mass_pair = st.tuples(unit, unit).map(lambda d: _masses(*d))
# Bounded away from total conflict so that the normaliser 1 − K stays well conditioned.
soft_pair = st.tuples(st.floats(0.0, 0.9), st.floats(0.0, 0.9)).map(lambda d: _masses(*d))


def _one(mo, mf, zo, zf):
    out_o, out_f, k = dst.combine(
        np.array([mo]), np.array([mf]), np.array([zo]), np.array([zf]), return_conflict=True
    )
    return float(out_o[0]), float(out_f[0]), float(k[0])


def test_first_occupied_hit():
    mo, mf, k = _one(0.0, 0.0, 0.95, 0.0)
    assert mo == pytest.approx(0.95, abs=1e-6) and mf == 0.0 and k == 0.0
    p = dst.pignistic(np.float32(mo), np.float32(mf))
    assert float(p) == pytest.approx(0.975, abs=1e-6)


def test_repeated_hits_converge_to_095_over_0955():
    mo, mf = 0.0, 0.0
    for _ in range(200):
        mo, mf = (float(a[0]) for a in dst.age(np.array([mo]), np.array([mf]), 0.9, 0.1))
        mo, mf, _ = _one(mo, mf, 0.95, 0.0)
    assert mo == pytest.approx(0.95 / 0.955, abs=1e-6)
    assert mf == 0.0


def test_aged_occupied_cell_seen_free():
    mo, mf = (float(a[0]) for a in dst.age(np.array([0.95]), np.array([0.0]), 0.9, 0.1))
    assert mo == pytest.approx(0.855, abs=1e-6)
    mo, mf, k = _one(mo, mf, 0.0, 0.95)
    assert k == pytest.approx(0.81225, abs=1e-6)
    assert round(k, 3) == 0.812
    assert mo == pytest.approx(0.855 * 0.05 / (1 - 0.81225), abs=1e-6)
    assert mf == pytest.approx(0.145 * 0.95 / (1 - 0.81225), abs=1e-6)
    assert round(mo, 3) == 0.228 and round(mf, 3) == 0.734


def test_aging_factor_follows_time_gap():
    assert dst.aging_factor(0.9, 0.1) == pytest.approx(0.9)
    assert dst.aging_factor(0.9, 0.2) == pytest.approx(0.81)
    assert dst.aging_factor(0.9, 0.05) == pytest.approx(0.9**0.5)
    assert dst.aging_factor(0.9, 0.0) == 1.0
    with pytest.raises(ValueError, match="backwards"):
        dst.aging_factor(0.9, -0.1)


def test_total_conflict_takes_the_measurement():
    mo, mf, k = _one(1.0, 0.0, 0.0, 1.0)
    assert k == 1.0 and (mo, mf) == (0.0, 1.0)


def _random_masses(rng, shape):
    a, b = rng.random(shape), rng.random(shape)
    return (a * (1 - b)).astype(np.float32), (b * (1 - a)).astype(np.float32)


def test_kernels_match_numpy_reference():
    rng = np.random.default_rng(7)
    m_o, m_f = _random_masses(rng, (64, 48))
    z_o, z_f = _random_masses(rng, (64, 48))
    got_o, got_f, got_k = dst.combine(m_o, m_f, z_o, z_f, return_conflict=True)
    want_o, want_f, want_k = ref.combine(m_o, m_f, z_o, z_f)
    np.testing.assert_allclose(got_o, want_o, atol=1e-6)
    np.testing.assert_allclose(got_f, want_f, atol=1e-6)
    np.testing.assert_allclose(got_k, want_k, atol=1e-6)
    aged = dst.age(m_o, m_f, 0.9, 0.137)
    for got, want in zip(aged, ref.age(m_o, m_f, 0.9, 0.137), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-7)
    np.testing.assert_allclose(dst.pignistic(m_o, m_f), ref.pignistic(m_o, m_f), atol=1e-7)


@settings(max_examples=50, deadline=None)
@given(prior=mass_pair, meas=mass_pair)
def test_combination_stays_a_mass(prior, meas):
    mo, mf, k = _one(*prior, *meas)
    assert 0.0 <= mo <= 1.0 and 0.0 <= mf <= 1.0
    assert mo + mf <= 1.0 + 1e-6
    assert 0.0 <= k <= 1.0 + 1e-6


@settings(max_examples=50, deadline=None)
@given(a=soft_pair, b=soft_pair)
def test_combination_is_commutative(a, b):
    ab = _one(*a, *b)
    ba = _one(*b, *a)
    np.testing.assert_allclose(ab, ba, atol=1e-6)


@settings(max_examples=50, deadline=None)
@given(a=soft_pair, b=soft_pair, c=soft_pair)
def test_combination_is_associative(a, b, c):
    ab = _one(*a, *b)
    left = _one(ab[0], ab[1], *c)
    bc = _one(*b, *c)
    right = _one(*a, bc[0], bc[1])
    np.testing.assert_allclose(left[:2], right[:2], atol=1e-5)


@settings(max_examples=50, deadline=None)
@given(a=mass_pair)
def test_vacuous_mass_is_the_identity(a):
    left = _one(0.0, 0.0, *a)
    right = _one(*a, 0.0, 0.0)
    np.testing.assert_allclose(left[:2], np.float32(a), atol=1e-7)
    np.testing.assert_allclose(right[:2], np.float32(a), atol=1e-7)
    assert left[2] == 0.0 and right[2] == 0.0


@settings(max_examples=50, deadline=None)
@given(a=mass_pair, dt=st.floats(0.0, 5.0))
def test_aging_with_alpha_one_is_identity(a, dt):
    mo, mf = dst.age(np.array([a[0]]), np.array([a[1]]), 1.0, dt)
    np.testing.assert_array_equal(mo, np.float32([a[0]]))
    np.testing.assert_array_equal(mf, np.float32([a[1]]))


@settings(max_examples=50, deadline=None)
@given(a=mass_pair, dt=st.floats(0.0, 5.0), alpha=st.floats(0.0, 1.0))
def test_aging_keeps_masses_valid(a, dt, alpha):
    mo, mf = dst.age(np.array([a[0]]), np.array([a[1]]), alpha, dt)
    assert 0.0 <= mo[0] <= a[0] + 1e-7 and 0.0 <= mf[0] <= a[1] + 1e-7
    assert mo[0] + mf[0] <= 1.0 + 1e-6
