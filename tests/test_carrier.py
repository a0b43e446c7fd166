"""Carrier field model: Poisson terms, change events, eddy currents, interference."""

from __future__ import annotations

import numpy as np
import pytest

from magheading.carrier import (
    COEFF_ORDER,
    CarrierError,
    CarrierModel,
    ChangeEvent,
    EddyCurrentModel,
    InterferenceSource,
    PoissonCoefficients,
    random_coefficients,
)


def _coeffs(seed: int = 0) -> PoissonCoefficients:
    return random_coefficients(
        np.random.default_rng(seed), induced_sigma=0.05, permanent_sigma_nT=1e3
    )


def test_vector_round_trip_and_order():
    c = _coeffs()
    v = c.to_vector()
    assert v.shape == (12,)
    assert COEFF_ORDER[1] == "b" and COEFF_ORDER[9] == "P"
    # b is A[0, 1], g is A[2, 0], Q is p[1]
    assert v[COEFF_ORDER.index("b")] == c.A[0, 1]
    assert v[COEFF_ORDER.index("g")] == c.A[2, 0]
    assert v[COEFF_ORDER.index("Q")] == c.p_nT[1]
    back = PoissonCoefficients.from_vector(v)
    np.testing.assert_array_equal(back.A, c.A)
    np.testing.assert_array_equal(back.p_nT, c.p_nT)


def test_apply_matches_poisson_equations_componentwise():
    c = _coeffs(3)
    a, b, cc, d, e, f, g, h, k, P, Q, R = c.to_vector()
    X, Y, Z = 18000.0, -4000.0, 47000.0
    r = c.apply([X, Y, Z])
    np.testing.assert_allclose(
        r,
        [
            X + a * X + b * Y + cc * Z + P,
            Y + d * X + e * Y + f * Z + Q,
            Z + g * X + h * Y + k * Z + R,
        ],
        rtol=1e-14,
    )
    # broadcasting over leading axes
    hs = np.random.default_rng(1).normal(0, 3e4, size=(4, 5, 3))
    np.testing.assert_allclose(c.apply(hs)[2, 3], c.apply(hs[2, 3]))


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"A": np.zeros((3, 2)), "p_nT": np.zeros(3)}, "A"),
        ({"A": np.eye(3), "p_nT": [1, 2]}, "p_nT"),
    ],
)
def test_bad_shapes_name_the_parameter(kwargs, word):
    with pytest.raises(CarrierError, match=word):
        PoissonCoefficients(**kwargs)


def test_nan_rejected():
    with pytest.raises(ValueError, match="p_nT"):
        PoissonCoefficients(np.zeros((3, 3)), [0.0, np.nan, 0.0])


def test_events_accumulate_piecewise_constant():
    c0 = _coeffs(1)
    d1 = ChangeEvent(10.0, delta_A=np.full((3, 3), 0.01), delta_p_nT=[100.0, -200.0, 300.0])
    d2 = ChangeEvent(5.0, delta_p_nT=[1.0, 1.0, 1.0])  # given out of order on purpose
    model = CarrierModel(c0, events=(d1, d2))
    t = np.array([0.0, 4.99, 5.0, 9.0, 10.0, 20.0])
    a, p = model.coefficients_at(t)
    assert a.shape == (6, 3, 3) and p.shape == (6, 3)
    np.testing.assert_array_equal(model.event_count(t), [0, 0, 1, 1, 2, 2])
    np.testing.assert_allclose(p[0], c0.p_nT)
    np.testing.assert_allclose(p[2], c0.p_nT + 1.0)
    np.testing.assert_allclose(p[5], c0.p_nT + 1.0 + [100.0, -200.0, 300.0])
    np.testing.assert_allclose(a[3], c0.A)
    np.testing.assert_allclose(a[4], c0.A + 0.01)


def test_field_at_sensor_without_extras_is_poisson():
    c0 = _coeffs(2)
    model = CarrierModel(c0)
    rng = np.random.default_rng(0)
    t = np.arange(50) * 0.1
    h = rng.normal(0, 3e4, size=(50, 3))
    r, a, p = model.field_at_sensor(t, h, np.random.default_rng(5))
    np.testing.assert_allclose(r, c0.apply(h), rtol=1e-13)
    np.testing.assert_allclose(a, np.broadcast_to(c0.A, (50, 3, 3)))


def test_eddy_term_matches_analytic_derivative():
    # H rotating at omega: dH/dt known analytically; a central difference is O(dt^2).
    e = np.array([[1e-3, 0, 0], [0, 2e-3, 0], [5e-4, 0, -1e-3]])
    model = CarrierModel(PoissonCoefficients.zero(), eddy=EddyCurrentModel(e))
    omega, amp = 0.3, 20000.0
    t = np.linspace(0.0, 20.0, 2001)
    h = np.stack(
        [amp * np.cos(omega * t), amp * np.sin(omega * t), np.full_like(t, 45000.0)], axis=1
    )
    dh = np.stack(
        [-amp * omega * np.sin(omega * t), amp * omega * np.cos(omega * t), 0 * t], axis=1
    )
    r, _, _ = model.field_at_sensor(t, h, np.random.default_rng(0))
    inner = slice(1, -1)
    np.testing.assert_allclose((r - h)[inner], (dh @ e.T)[inner], atol=1e-3)
    # and the term vanishes for a constant field
    r0, _, _ = model.field_at_sensor(
        t, np.tile([1e4, 2e4, 4e4], (t.size, 1)), np.random.default_rng(0)
    )
    np.testing.assert_allclose(r0, np.tile([1e4, 2e4, 4e4], (t.size, 1)), atol=1e-9)


def test_interference_switching_and_noise_level():
    src = InterferenceSource(
        on_s=100.0, off_s=300.0, field_nT=[50.0, -20.0, 10.0], noise_sigma_nT=5.0
    )
    model = CarrierModel(PoissonCoefficients.zero(), interference=(src,))
    t = np.arange(0.0, 400.0, 0.1)
    h = np.tile([2e4, 0.0, 4e4], (t.size, 1))
    r, _, _ = model.field_at_sensor(t, h, np.random.default_rng(11))
    d = r - h
    on = (t >= 100.0) & (t < 300.0)
    np.testing.assert_array_equal(d[~on], 0.0)
    n = on.sum()
    # mean within 5 standard errors, std within a chi-square band
    np.testing.assert_allclose(d[on].mean(axis=0), [50.0, -20.0, 10.0], atol=5 * 5.0 / np.sqrt(n))
    s = d[on].std(axis=0, ddof=1)
    assert np.all(np.abs(s / 5.0 - 1.0) < 5 / np.sqrt(2 * n))


def test_interference_rejects_reversed_times():
    with pytest.raises(ValueError, match="off_s"):
        InterferenceSource(on_s=10.0, off_s=5.0, field_nT=[0, 0, 0])


def test_random_coefficients_statistics():
    rng = np.random.default_rng(123)
    draws = np.array(
        [
            random_coefficients(rng, induced_sigma=0.02, permanent_sigma_nT=500.0).to_vector()
            for _ in range(400)
        ]
    )
    n = draws.shape[0] * 9
    s_ind = draws[:, :9].std()
    s_perm = draws[:, 9:].std()
    assert abs(s_ind / 0.02 - 1) < 5 / np.sqrt(2 * n)
    assert abs(s_perm / 500.0 - 1) < 5 / np.sqrt(2 * draws.shape[0] * 3)
    with pytest.raises(ValueError, match="induced_sigma"):
        random_coefficients(rng, induced_sigma=-1.0)


def test_field_shape_mismatch_is_named():
    model = CarrierModel(PoissonCoefficients.zero())
    with pytest.raises(ValueError, match="field_body_nT"):
        model.field_at_sensor(np.arange(3.0), np.zeros((4, 3)), np.random.default_rng(0))
