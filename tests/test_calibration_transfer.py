"""Calibrate on one flight, fly the other (issue 11): the default ``calibrate`` transfers.

Two simulated calibration flights of one survey aircraft (``aircraft-box``: compensation box
with ±25° roll on every heading, 360° turns, navigation-grade INS, aircraft fluxgate, own field
≈ 5 µT): the second flight has its own seed and a jittered plan, the same carrier.  The
coefficients of flight 1 (``calibrate``, exported as JSON) are applied fixed on flight 2
(``estimate --calibration --fixed-calibration``).

The common scale of ``I + A`` is invisible to the magnetometer (only its product with the field
modulus is); before it was set from the field model, the smoother left it 19 % off on these
flights and the compensated field 7 µT below the model.
"""

from __future__ import annotations

import numpy as np
import pytest

from magheading.calibrate import (
    CalibrationMethod,
    CalibrationOptions,
    _scale_by_field_model,
    calibrate,
    calibration_prior,
    export_calibration,
)
from magheading.estimation.api import EstimateOptions
from magheading.estimation.ekf import FilterConfig
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.layout import FIELD, N_CORE
from magheading.frames import body_field
from magheading.pipeline import estimate_robust
from magheading.scenario import (
    TruthVariation,
    load_scenario,
    scenario_from_dict,
    simulate,
    vary_scenario,
)

#: first box and both 360° turns (the full plan is 21 min: see the slow test)
_MINUTES = 11.5
_SETTLE_S = 300.0


def _pair(seed1: int, seed2: int, minutes: float | None):
    """Two flights of one aircraft: flight 2 with a jittered plan, same carrier coefficients."""
    scn = load_scenario("aircraft-box")
    rec1 = simulate(scn, seed=seed1, minutes=minutes)
    var = TruthVariation(heading_uniform=False, position_sigma_deg=0.02)
    d = vary_scenario(scn, np.random.default_rng(seed2), var).spec.model_dump(mode="python")
    d["carrier"] = scn.spec.model_dump(mode="python")["carrier"]  # the same aircraft
    rec2 = simulate(scenario_from_dict(d, source=scn.source), seed=seed2, minutes=minutes)
    return rec1, rec2


def _compensated_residual_nT(rec, A: np.ndarray, p: np.ndarray) -> float:
    """rms of |(I + A)⁻¹ (r − p)| − T_model over a flight, nT."""
    inp = prepare_inputs(rec)
    corrected = np.linalg.solve(np.eye(3) + A, (inp.mag_nT - p).T).T
    return float(np.sqrt(np.nanmean((np.linalg.norm(corrected, axis=1)
                                      - inp.prior.total_nT) ** 2)))


def _fixed_heading_error_deg(rec, cal_json) -> np.ndarray:
    """Heading error after the settling time of ``estimate`` with the coefficients held."""
    cfg = calibration_prior(cal_json, FilterConfig(), fixed=True)
    frame = estimate_robust(rec, EstimateOptions(config=cfg)).frame
    rows = frame["input_row"].to_numpy(int)
    truth = rec.data["true_heading_mag_deg"].to_numpy(float)[rows]
    err = (frame["heading_mag_deg"].to_numpy(float) - truth + 180.0) % 360.0 - 180.0
    keep = (frame["time_s"].to_numpy(float) >= _SETTLE_S) & np.isfinite(err)
    return err[keep]


def _scale_error(A: np.ndarray, A_true: np.ndarray) -> float:
    """Common scale of ``I + A`` against the truth's, minus 1."""
    return float(np.linalg.det((np.eye(3) + A) @ np.linalg.inv(np.eye(3) + A_true))
                 ** (1.0 / 3.0) - 1.0)


@pytest.fixture(scope="module")
def pair():
    return _pair(1101, 2202, _MINUTES)


def _check_transfer(rec1, rec2, method, tmp_path, max_std_deg: float | None = 0.30):
    cal = calibrate(rec1, CalibrationOptions(method=method))  # refuses when unreliable
    A_true, p_true = (v[-1] for v in rec1.true_coefficients())
    # the scale is the field model's: the compensated field is within a few hundred nT of it
    # on both flights, and the coefficients' common scale is the truth's within 1 %
    assert cal.residual_rms_nT < 300.0, cal.residual_rms_nT
    assert _compensated_residual_nT(rec2, cal.A, cal.p_nT) < 300.0
    assert abs(_scale_error(cal.A, A_true)) < 0.01, _scale_error(cal.A, A_true)
    if max_std_deg is not None:
        path = export_calibration(cal, "json", tmp_path / f"cal-{method.value}.json")
        err = _fixed_heading_error_deg(rec2, path)
        assert err.size > 1000
        assert np.std(err) <= max_std_deg, (np.std(err), np.sqrt(np.mean(err**2)))
    return cal


def test_default_calibrate_transfers_to_the_other_flight(pair, tmp_path):
    rec1, rec2 = pair
    cal = _check_transfer(rec1, rec2, CalibrationOptions().method, tmp_path)
    assert cal.method is CalibrationMethod.SMOOTHER
    assert cal.reliable
    # the factor the fit needed is reported (the data left the scale where it was)
    assert cal.to_dict()["quality"]["field_model_scale"] == pytest.approx(cal.field_scale)


@pytest.mark.slow
@pytest.mark.parametrize("method", list(CalibrationMethod))
def test_full_flights_transfer_both_ways(method, tmp_path):
    """The whole 21-minute flights, calibrated on either flight: both methods get the scale
    from the field model; the heading threshold is the default's (the batch fit has no lag
    state, and ±25° roll manoeuvres with 0.14 s of delay and lag bias it: 0.4–0.8° measured)."""
    rec1, rec2 = _pair(1101, 2202, None)
    std = 0.30 if method is CalibrationMethod.SMOOTHER else None
    _check_transfer(rec1, rec2, method, tmp_path, std)
    _check_transfer(rec2, rec1, method, tmp_path, std)


def test_scale_by_field_model_restores_the_scale_with_an_honest_sigma():
    """A fit that put a common 10 % into I + A (and 1/1.1 into T) — the data cannot tell —
    is brought back to the field model: coefficients, field path and covariance."""
    rng = np.random.default_rng(5)
    n = 2000
    A = np.array([[0.03, -0.02, 0.01], [0.02, -0.03, 0.02], [-0.01, 0.02, 0.04]])
    p = np.array([2500.0, -1800.0, 3200.0])
    T = 50000.0 + 100.0 * np.sin(np.linspace(0.0, 6.0, n))  # model plus a slow anomaly
    H = body_field(rng.uniform(0, 2 * np.pi, n), rng.normal(0, 0.1, n), rng.normal(0, 0.3, n),
                   T, np.radians(65.0))
    mag = H @ (np.eye(3) + A).T + p + rng.normal(0.0, 10.0, (n, 3))
    model = np.full(n, 50000.0)
    k = 1.1
    A_fit = k * (np.eye(3) + A) - np.eye(3)
    path = np.zeros((n, N_CORE))
    path[:, FIELD] = T / k
    # T at its prior, the coefficients tight: the scale's σ comes from the field model only
    cov13 = np.diag(np.r_[300.0**2, np.full(9, 1e-8), np.full(3, 25.0)])
    A_new, path_new, cov12, c = _scale_by_field_model(mag, model, A_fit, p, path, cov13, 300.0)
    assert c == pytest.approx(1.0 / k, rel=1e-3)
    np.testing.assert_allclose(A_new, A, atol=2e-3)
    np.testing.assert_allclose(path_new[:, FIELD], T, rtol=2e-3)
    # σ along vec(I + A): the field model's 300 nT of 50 µT (0.6 %), not more, not nothing
    u = (np.eye(3) + A_new).ravel()  # δvec(A) = ε u for a relative scale ε
    rel_sigma = np.sqrt(u @ cov12[:9, :9] @ u) / (u @ u)
    assert 0.3 * 0.006 < rel_sigma < 3.0 * 0.006, rel_sigma
    np.testing.assert_allclose(cov12[9:, 9:], cov13[10:, 10:])
    # nothing to rescale: unchanged
    A_same, _, _, c1 = _scale_by_field_model(mag, T, A, p, path * k, cov13, 300.0)
    assert c1 == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(A_same, A, atol=2e-3)
