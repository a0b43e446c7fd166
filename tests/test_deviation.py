"""Classical deviation A–E against the exact level-compass deviation."""

from __future__ import annotations

import numpy as np
import pytest

from magheading.deviation import (
    DeviationCoefficients,
    DeviationError,
    deviation_coefficients,
    deviation_curve,
    deviation_curve_exact,
    exact_deviation,
    fit_deviation_from_swing,
)
from magheading.frames import wrap_angle

INC = np.radians(68.0)
TOTAL = 52000.0
PSI = np.linspace(-np.pi, np.pi, 361)


def _random_poisson(rng, horizontal=0.03, vertical=0.003, perm=300.0):
    a = rng.uniform(-horizontal, horizontal, size=(3, 3))
    a[0, 2] = rng.uniform(-vertical, vertical)
    a[1, 2] = rng.uniform(-vertical, vertical)
    return a, rng.uniform(-perm, perm, size=3)


def test_single_coefficient_signs():
    """Each coefficient alone: derive the deviation by hand from the compass formula."""
    h = TOTAL * np.cos(INC)
    # A permanent field P along the nose: the compass sees the horizontal vector shifted forward.
    # At heading 90° (east) the body x axis points east: r_x = H cos ψ + P = P, r_y = -H.
    # compass = atan2(H, P) < 90° for P > 0, so δ = ψ - ψ_c = atan(P / H) > 0 = B sin 90°.
    p = np.array([500.0, 0.0, 0.0])
    c = deviation_coefficients(np.zeros((3, 3)), p, INC, TOTAL)
    assert c.B_rad == pytest.approx(500.0 / h)
    d90 = exact_deviation(np.zeros((3, 3)), p, INC, TOTAL, np.pi / 2)
    assert d90 == pytest.approx(np.arctan(500.0 / h), rel=1e-12)
    assert deviation_curve(c, np.pi / 2) == pytest.approx(c.B_rad)
    # A pure rotation about the vertical by +eps (d = +eps, b = -eps) turns the field vector in
    # body axes by +eps towards the right wing, so the compass reads eps LOW: δ = +eps = A.
    eps = 0.01
    a = np.zeros((3, 3))
    a[1, 0], a[0, 1] = eps, -eps
    c = deviation_coefficients(a, np.zeros(3), INC, TOTAL)
    assert c.A_rad == pytest.approx(eps)
    np.testing.assert_allclose(
        exact_deviation(a, np.zeros(3), INC, TOTAL, PSI), np.arctan(eps), rtol=1e-9
    )


def test_exact_formula_from_coefficients_is_exact():
    rng = np.random.default_rng(7)
    for _ in range(20):
        a, p = _random_poisson(rng, horizontal=0.08, vertical=0.08, perm=3000.0)
        c = deviation_coefficients(a, p, INC, TOTAL)
        np.testing.assert_allclose(
            wrap_angle(deviation_curve_exact(c, PSI) - exact_deviation(a, p, INC, TOTAL, PSI)),
            0.0,
            atol=1e-12,
        )


def test_first_order_formula_within_tolerance_for_small_coefficients():
    rng = np.random.default_rng(8)
    worst = 0.0
    for _ in range(200):
        a, p = _random_poisson(rng)
        c = deviation_coefficients(a, p, INC, TOTAL)
        err = wrap_angle(deviation_curve(c, PSI) - exact_deviation(a, p, INC, TOTAL, PSI))
        worst = max(worst, float(np.abs(err).max()))
    assert np.degrees(worst) <= 0.15


def test_first_order_error_is_second_order():
    """Halving every coefficient quarters the error of the first-order curve (ratio ≈ 4)."""
    rng = np.random.default_rng(9)
    a, p = _random_poisson(rng, horizontal=0.05, vertical=0.02, perm=1000.0)
    errs = []
    for s in (1.0, 0.5, 0.25):
        c = deviation_coefficients(s * a, s * p, INC, TOTAL)
        errs.append(
            np.abs(deviation_curve(c, PSI) - exact_deviation(s * a, s * p, INC, TOTAL, PSI)).max()
        )
    assert 3.0 < errs[0] / errs[1] < 5.0
    assert 3.0 < errs[1] / errs[2] < 5.0


def test_swing_fit_recovers_coefficients():
    rng = np.random.default_rng(10)
    truth = DeviationCoefficients(*np.radians([0.8, -2.0, 1.5, 0.4, -0.3]))
    psi = np.radians(np.arange(0.0, 360.0, 45.0))  # classical 8-point swing
    compass = psi - deviation_curve(truth, psi) + rng.normal(0.0, np.radians(0.05), psi.size)
    fit = fit_deviation_from_swing(psi, compass)
    # least-squares standard errors: 0.05°/sqrt(8) on A, 0.05°/2 on the others
    tol = np.radians(0.05) * np.array([1 / np.sqrt(8), 0.5, 0.5, 0.5, 0.5]) * 5
    assert np.all(np.abs(fit.as_array() - truth.as_array()) < tol)


def test_swing_fit_of_exact_compass():
    """Swing baseline: a compass in a Poisson field, fitted, predicts the deviation elsewhere."""
    rng = np.random.default_rng(11)
    a, p = _random_poisson(rng)
    psi = np.radians(np.arange(0.0, 360.0, 30.0))
    compass = wrap_angle(psi - exact_deviation(a, p, INC, TOTAL, psi))
    fit = fit_deviation_from_swing(psi, compass)
    other = np.radians(np.arange(15.0, 360.0, 30.0))
    pred = deviation_curve(fit, other)
    assert np.degrees(np.abs(pred - exact_deviation(a, p, INC, TOTAL, other)).max()) < 0.15


def test_swing_fit_input_errors():
    with pytest.raises(DeviationError, match="at least 5"):
        fit_deviation_from_swing([0.0, 1.0, 2.0], [0.0, 1.0, 2.0])
    with pytest.raises(DeviationError, match="rank"):
        fit_deviation_from_swing(np.zeros(8), np.zeros(8))
    with pytest.raises(DeviationError, match="compass_heading_rad"):
        fit_deviation_from_swing(np.zeros(8), np.zeros(7))
    with pytest.raises(DeviationError, match="total_nT"):
        deviation_coefficients(np.zeros((3, 3)), np.zeros(3), INC, -1.0)


# ---------------------------------------------------------------- acceptance: simulated swing
def _swing_toml(a, p, bank_deg):
    import json

    return f"""
[scenario]
name = "swing"
seed = 1
rate_hz = 2.0
start_utc = "2026-04-01T06:00:00Z"
field_model = "wmm2025"

[plan]
start_lat_deg = 50.0
start_lon_deg = 20.0
start_alt_m = 100.0
start_heading_true_deg = 0.0
speed_mps = 5.0

[[plan.segments]]
type = "turn"
heading_change_deg = 360.0
bank_deg = {bank_deg}

[carrier]
A = {json.dumps(np.asarray(a).tolist())}
p_nT = {json.dumps(np.asarray(p).tolist())}

[fluxgate]
white_sigma_nT = 0.0
scale_error = [0.004, -0.003, 0.002]
bias_nT = [40.0, -30.0, 20.0]

[ins]
attitude_noise_deg = 0.0
"""


def _simulated_swing(tmp_path, a, p, bank_deg):
    """A slow, almost level 360° turn; returns ψ_m, simulated δ = ψ_m − compass, coefficients."""
    from magheading.frames import tilt_compensated_heading
    from magheading.scenario import simulate

    path = tmp_path / "swing.toml"
    path.write_text(_swing_toml(a, p, bank_deg))
    rec = simulate(path)
    d = rec.data
    compass = tilt_compensated_heading(
        rec.mag_nT, np.radians(d["true_pitch_deg"]), np.radians(d["true_roll_deg"])
    )
    psi = np.radians(d["true_heading_mag_deg"].to_numpy())
    a_eff, p_eff = rec.true_coefficients()
    coeffs = deviation_coefficients(
        a_eff[0],
        p_eff[0],
        np.radians(d["true_inclination_deg"].iloc[0]),
        d["true_field_nT"].iloc[0],
    )
    assert np.ptp(np.unwrap(psi)) > np.radians(350.0)
    return psi, wrap_angle(psi - compass), coeffs


def test_simulated_turn_matches_deviation_formulas(tmp_path):
    rng = np.random.default_rng(21)
    # |a…k| ≤ 0.05 and hundreds of nT: the exact A–E form holds to the bank-induced residual
    a = rng.uniform(-0.05, 0.05, size=(3, 3))
    p = rng.uniform(-500.0, 500.0, size=3)
    psi, delta, coeffs = _simulated_swing(tmp_path, a, p, bank_deg=0.2)
    assert np.degrees(np.abs(delta).max()) > 1.0  # a real deviation to explain
    err = wrap_angle(delta - deviation_curve_exact(coeffs, psi))
    assert np.degrees(np.abs(err).max()) <= 0.15
    # the first-order sum needs smaller coefficients (second-order terms, see module docs)
    a, p = _random_poisson(rng)
    psi, delta, coeffs = _simulated_swing(tmp_path, a, p, bank_deg=0.2)
    err = wrap_angle(delta - deviation_curve(coeffs, psi))
    assert np.degrees(np.abs(err).max()) <= 0.15
    # ground-swing baseline: 8 headings fitted, the fit predicts the whole turn
    targets = np.radians(np.arange(0.0, 360.0, 45.0))
    idx = [int(np.argmin(np.abs(wrap_angle(psi - t)))) for t in targets]
    fit = fit_deviation_from_swing(psi[idx], wrap_angle(psi[idx] - delta[idx]))
    assert np.degrees(np.abs(wrap_angle(deviation_curve(fit, psi) - delta)).max()) <= 0.15
    assert np.degrees(np.abs(fit.as_array() - coeffs.as_array()).max()) <= 0.15
