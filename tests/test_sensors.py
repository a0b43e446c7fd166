"""Tests of magheading.sensors: exact identities, analytic responses and statistical bands.

Statistical checks use two-sided 99.9 % bands (chi-square for variances, Fisher z for
correlations), so each has a 0.1 % false-alarm probability for any seed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from magheading.frames import body_field, wrap_angle
from magheading.sensors import (
    AttitudeReferenceModel,
    FluxgateModel,
    SensorError,
    first_order_lag,
    gauss_markov,
)
from magheading.trajectory import FlightPlan, Straight, STurns, generate_trajectory

P_BAND = 0.999


def _var_band(n: int, sigma: float) -> tuple[float, float]:
    """Band for the sample variance (ddof=1) of n independent N(μ, σ²) values."""
    lo, hi = stats.chi2.ppf([(1 - P_BAND) / 2, (1 + P_BAND) / 2], n - 1)
    return sigma**2 * lo / (n - 1), sigma**2 * hi / (n - 1)


def _assert_corr(x: np.ndarray, y: np.ndarray, rho: float) -> None:
    n = x.size
    r = np.corrcoef(x, y)[0, 1]
    z = stats.norm.ppf((1 + P_BAND) / 2) / math.sqrt(n - 3)
    assert abs(math.atanh(r) - math.atanh(rho)) < z, (r, rho)


def _noise_free(**kw) -> FluxgateModel:
    return FluxgateModel(white_sigma_nT=0.0, **kw)


# ------------------------------------------------------------------------------------- fluxgate


def test_error_matrices_elementary_cases():
    eps = 0.01
    s, b = _noise_free(misalignment_rad=(0.0, 0.0, eps)).error_matrices()
    # triad turned right by eps about z: its x axis sees a field along body y as sin(eps)
    assert (s @ [0.0, 1.0, 0.0])[0] == pytest.approx(math.sin(eps), rel=1e-12)
    assert (s @ [1.0, 0.0, 0.0])[0] == pytest.approx(math.cos(eps), rel=1e-12)
    s, _ = _noise_free(nonorthogonality_rad=(0.02, 0.0, 0.0)).error_matrices()
    assert (s @ [1.0, 0.0, 0.0])[1] == pytest.approx(math.sin(0.02), rel=1e-12)
    s, _ = _noise_free(scale_error=(0.01, -0.02, 0.03)).error_matrices()
    np.testing.assert_allclose(s, np.diag([1.01, 0.98, 1.03]), atol=1e-15)
    # sensor-axis errors are carried to body axes by the axis map (b_x = s_y, b_y = s_x, b_z = -s_z)
    s, b = _noise_free(axis_map="y,x,-z", bias_nT=(10.0, 0.0, 5.0),
                       scale_error=(0.1, 0.0, 0.0)).error_matrices()
    np.testing.assert_allclose(b, [0.0, 10.0, -5.0], atol=1e-12)
    np.testing.assert_allclose(s, np.diag([1.0, 1.1, 1.0]), atol=1e-15)


def test_effective_poisson_identity_is_exact():
    rng = np.random.default_rng(1)
    model = _noise_free(
        axis_map="y,-x,-z",
        scale_error=(0.02, -0.015, 0.01),
        nonorthogonality_rad=(0.003, -0.002, 0.004),
        misalignment_rad=(0.01, -0.02, 0.015),
        bias_nT=(120.0, -80.0, 45.0),
    )
    n = 200
    a = rng.uniform(-0.08, 0.08, (3, 3))
    p = rng.uniform(-3000, 3000, 3)
    psi = rng.uniform(-np.pi, np.pi, n)
    th, ga = rng.uniform(-0.3, 0.3, n), rng.uniform(-0.5, 0.5, n)
    h = body_field(psi, th, ga, 52000.0, math.radians(65.0))
    r = h @ (np.eye(3) + a).T + p
    out = model.measure(np.arange(n) * 0.1, r, rng)
    a_eff, p_eff = model.effective_poisson(a, p)
    np.testing.assert_allclose(out.mag_nT, h @ (np.eye(3) + a_eff).T + p_eff, rtol=0, atol=1e-8)
    assert not out.saturated.any()
    # the folding changes the coefficients (not a no-op) and works on time series
    assert np.max(np.abs(a_eff - a)) > 1e-3
    a_ts = np.broadcast_to(a, (n, 3, 3))
    p_ts = np.broadcast_to(p, (n, 3))
    a_eff_ts, p_eff_ts = model.effective_poisson(a_ts, p_ts)
    np.testing.assert_allclose(a_eff_ts, np.broadcast_to(a_eff, (n, 3, 3)), atol=1e-15)
    np.testing.assert_allclose(p_eff_ts, np.broadcast_to(p_eff, (n, 3)), atol=1e-9)


def test_white_noise_std_in_chi_square_band():
    sigma = 10.0
    n = 20000
    model = FluxgateModel(white_sigma_nT=sigma)
    field = np.tile([20000.0, -3000.0, 45000.0], (n, 1))
    out = model.measure(np.arange(n) * 0.01, field, np.random.default_rng(2))
    lo, hi = _var_band(n, sigma)
    err = out.mag_nT - field
    for axis in range(3):
        assert lo < np.var(err[:, axis], ddof=1) < hi
    # independent between axes
    _assert_corr(err[:, 0], err[:, 1], 0.0)


def test_gauss_markov_stationary_variance_and_correlation():
    sigma, tau = 3.0, 2.0
    t = np.cumsum(np.r_[0.0, np.full(20, 0.1), [1.5], np.full(20, 0.1)])
    m = 4000  # independent channels = realizations
    x = gauss_markov(t, sigma, tau, np.random.default_rng(3), size=m)
    assert x.shape == (t.size, m)
    lo, hi = _var_band(m, sigma)
    for k in (0, 10, 21, t.size - 1):  # stationary from the first sample, also after the gap
        assert lo < np.var(x[k], ddof=1) < hi
    _assert_corr(x[1], x[2], math.exp(-0.1 / tau))
    _assert_corr(x[20], x[21], math.exp(-1.5 / tau))  # irregular gap
    _assert_corr(x[0], x[20], math.exp(-2.0 / tau))


def test_fluxgate_gm_process_through_measure():
    sigma, tau, dt = 5.0, 0.5, 0.1
    n = 40000
    model = FluxgateModel(white_sigma_nT=0.0, gm_sigma_nT=sigma, gm_tau_s=tau)
    out = model.measure(np.arange(n) * dt, np.zeros((n, 3)), np.random.default_rng(4))
    rho = math.exp(-dt / tau)
    # variance of the sample variance of an AR(1): 2σ⁴/n (1+ρ²)/(1−ρ²); 4 sigma band
    sd = sigma**2 * math.sqrt(2.0 / n * (1 + rho**2) / (1 - rho**2))
    for axis in range(3):
        e = out.mag_nT[:, axis]
        assert abs(np.var(e) - sigma**2) < 4 * sd
        r1 = np.sum(e[1:] * e[:-1]) / np.sum(e * e)
        # large-sample sd of the lag-1 estimate of an AR(1): sqrt((1−ρ²)/n)
        assert abs(r1 - rho) < 4 * math.sqrt((1 - rho**2) / n)


def test_lag_step_and_ramp_responses():
    tau = 0.3
    dt = 0.02
    t = np.arange(200) * dt
    step = np.where(t > 0, 1.0, 0.0)
    y = first_order_lag(t, step, tau)
    # the input rises linearly over the first interval, then stays at 1
    exact = 1.0 - tau / dt * math.expm1(dt / tau) * np.exp(-t / tau)
    np.testing.assert_allclose(y[1:], exact[1:], atol=1e-12)
    assert y[0] == 0.0
    # close to the ideal step response 1 - exp(-(t - dt/2)/tau)
    np.testing.assert_allclose(y[1:], 1 - np.exp(-(t[1:] - dt / 2) / tau), atol=2e-3)
    # ramp on an irregular grid: y = t - tau (1 - exp(-t/tau)) exactly
    rng = np.random.default_rng(5)
    ti = np.cumsum(np.r_[0.0, rng.uniform(0.005, 0.2, 300)])
    yr = first_order_lag(ti, ti, tau)
    np.testing.assert_allclose(yr, ti - tau * (1 - np.exp(-ti / tau)), atol=1e-12)
    # through the fluxgate model, per axis
    model = _noise_free(lag_tau_s=tau)
    field = np.outer(np.where(t > 0, 1000.0, 0.0), [1.0, -2.0, 0.5]) + 30000.0
    out = model.measure(t, field, np.random.default_rng(0))
    np.testing.assert_allclose(out.mag_nT[1:] - 30000.0,
                               np.outer(1000.0 * exact[1:], [1.0, -2.0, 0.5]), atol=1e-8)


def test_quantization_step():
    q = 8.0
    n = 5000
    rng = np.random.default_rng(6)
    field = rng.uniform(-50000, 50000, (n, 3))
    out = _noise_free(quantum_nT=q).measure(np.arange(n) * 0.1, field, rng)
    np.testing.assert_allclose(out.mag_nT / q, np.round(out.mag_nT / q), atol=1e-9)
    err = out.mag_nT - field
    assert np.max(np.abs(err)) <= q / 2 + 1e-9
    # rounding error is uniform on ±q/2: variance q²/12 (band from its own variance q⁴/180)
    v = np.var(err)
    assert abs(v - q**2 / 12) < 4 * math.sqrt(q**4 / 180 / (3 * n))


def test_saturation_clips_and_flags():
    lim = 70000.0
    field = np.array([[80000.0, -100.0, -90000.0], [1000.0, 69999.0, 0.0]])
    out = _noise_free(saturation_nT=lim).measure([0.0, 0.1], field, np.random.default_rng(0))
    np.testing.assert_array_equal(out.mag_nT, [[lim, -100.0, -lim], [1000.0, 69999.0, 0.0]])
    np.testing.assert_array_equal(out.saturated, [[True, False, True], [False, False, False]])


def test_fluxgate_bad_input():
    with pytest.raises(SensorError, match="axis_map"):
        FluxgateModel(axis_map="x,y,w")
    with pytest.raises(SensorError, match="scale_error"):
        FluxgateModel(scale_error=(0.0, 0.0))
    with pytest.raises(SensorError, match="white_sigma_nT"):
        FluxgateModel(white_sigma_nT=-1.0)
    with pytest.raises(SensorError, match="gm_tau_s"):
        FluxgateModel(gm_tau_s=0.0)
    with pytest.raises(SensorError, match="nonorthogonality_rad"):
        FluxgateModel(nonorthogonality_rad=(0.6, 0.0, 0.0))
    m = FluxgateModel()
    with pytest.raises(SensorError, match="field_body_nT"):
        m.measure([0.0, 1.0], np.zeros((3, 3)), np.random.default_rng(0))
    with pytest.raises(SensorError, match="time_s"):
        m.measure([0.0, 0.0], np.zeros((2, 3)), np.random.default_rng(0))
    with pytest.raises(SensorError, match="rng"):
        m.measure([0.0, 1.0], np.zeros((2, 3)), 42)
    with pytest.raises(SensorError, match="A must"):
        m.effective_poisson(np.zeros(3), np.zeros(3))
    assert issubclass(SensorError, ValueError)


# ---------------------------------------------------------------------------- attitude reference


@pytest.fixture(scope="module")
def traj():
    plan = FlightPlan((Straight(20.0), STurns(2, bank_deg=30.0), Straight(20.0)),
                      start_heading_deg=170.0)
    return generate_trajectory(plan, 20.0)


def _att(model: AttitudeReferenceModel, tr, seed: int):
    return model.measure(tr.time_s, tr.heading_rad, tr.pitch_rad, tr.roll_rad,
                         tr.yaw_rate_rad_s, np.random.default_rng(seed))


def test_attitude_noise_std_and_biases(traj):
    sig = 0.05
    model = AttitudeReferenceModel(pitch_bias_deg=0.2, roll_bias_deg=-0.3, attitude_noise_deg=sig)
    out = _att(model, traj, 7)
    n = len(traj)
    lo, hi = _var_band(n, math.radians(sig))
    for meas, true, bias in ((out.pitch_rad, traj.pitch_rad, 0.2),
                             (out.roll_rad, traj.roll_rad, -0.3)):
        err = meas - true
        assert lo < np.var(err, ddof=1) < hi
        half = stats.norm.ppf((1 + P_BAND) / 2) * math.radians(sig) / math.sqrt(n)
        assert abs(np.mean(err) - math.radians(bias)) < half
    # everything off: outputs equal the truth
    exact = _att(AttitudeReferenceModel(attitude_noise_deg=0.0), traj, 0)
    np.testing.assert_array_equal(exact.pitch_rad, traj.pitch_rad)
    np.testing.assert_allclose(wrap_angle(exact.ins_yaw_rad - traj.heading_rad), 0.0, atol=1e-15)
    np.testing.assert_array_equal(exact.yaw_rate_rad_s, traj.yaw_rate_rad_s)


def test_attitude_gauss_markov_variance(traj):
    sig, tau = 0.1, 0.5
    n = len(traj)
    reps = [_att(AttitudeReferenceModel(attitude_noise_deg=0.0, attitude_gm_sigma_deg=sig,
                                        attitude_gm_tau_s=tau), traj, s) for s in range(300)]
    err = np.array([r.pitch_rad - traj.pitch_rad for r in reps])  # (300, n)
    lo, hi = _var_band(300, math.radians(sig))
    for k in (0, n // 2, n - 1):
        assert lo < np.var(err[:, k], ddof=1) < hi
    _assert_corr(err[:, 10], err[:, 11], math.exp(-0.05 / tau))


def test_yaw_drift_slope_and_wrap(traj):
    drift = 36.0  # deg/hour = 0.01 deg/s
    model = AttitudeReferenceModel(attitude_noise_deg=0.0, yaw_bias_deg=1.5, yaw_drift_dph=drift,
                                   yaw_noise_deg=0.02)
    out = _att(model, traj, 8)
    assert np.all(out.ins_yaw_rad > -math.pi) and np.all(out.ins_yaw_rad <= math.pi)
    err = np.degrees(wrap_angle(out.ins_yaw_rad - traj.heading_rad))
    t = traj.time_s - traj.time_s[0]
    fit = stats.linregress(t, err)
    z = stats.norm.ppf((1 + P_BAND) / 2)
    assert abs(fit.slope - drift / 3600.0) < z * fit.stderr
    assert abs(fit.intercept - 1.5) < z * fit.intercept_stderr
    # the residual scatter is the white heading noise
    resid = err - (1.5 + drift / 3600.0 * t)
    lo, hi = _var_band(t.size, 0.02)
    assert lo < np.var(resid, ddof=1) < hi


def test_gyro_bias_integrates_into_heading_drift(traj):
    bias, noise = 0.02, 0.05  # deg/s
    model = AttitudeReferenceModel(attitude_noise_deg=0.0, gyro_bias_dps=bias,
                                   gyro_noise_dps=noise)
    dt = np.diff(traj.time_s)
    true_psi = np.unwrap(traj.heading_rad)
    finals = []
    for seed in range(200):
        out = _att(model, traj, 100 + seed)
        psi = true_psi[0] + np.r_[0.0, np.cumsum(out.yaw_rate_rad_s[1:] * dt)]
        finals.append(math.degrees(psi[-1] - true_psi[-1]))
    finals = np.array(finals)
    span = traj.time_s[-1] - traj.time_s[0]
    # mean drift = bias × duration; random walk sd = noise · dt · sqrt(N−1)
    rw = noise * dt[0] * math.sqrt(dt.size)
    z = stats.norm.ppf((1 + P_BAND) / 2)
    assert abs(finals.mean() - bias * span) < z * rw / math.sqrt(finals.size)
    lo, hi = _var_band(finals.size, rw)
    assert lo < np.var(finals, ddof=1) < hi
    # without noise the drift is exactly linear in time
    clean = _att(AttitudeReferenceModel(attitude_noise_deg=0.0, gyro_bias_dps=bias), traj, 0)
    psi = true_psi[0] + np.r_[0.0, np.cumsum(clean.yaw_rate_rad_s[1:] * dt)]
    np.testing.assert_allclose(np.degrees(psi - true_psi), bias * (traj.time_s - traj.time_s[0]),
                               atol=1e-9)


def test_attitude_bad_input(traj):
    with pytest.raises(SensorError, match="attitude_noise_deg"):
        AttitudeReferenceModel(attitude_noise_deg=-0.1)
    with pytest.raises(SensorError, match="attitude_gm_tau_s"):
        AttitudeReferenceModel(attitude_gm_tau_s=0.0)
    with pytest.raises(SensorError, match="roll_rad"):
        AttitudeReferenceModel().measure(traj.time_s, traj.heading_rad, traj.pitch_rad,
                                         traj.roll_rad[:-1], traj.yaw_rate_rad_s,
                                         np.random.default_rng(0))
    with pytest.raises(SensorError, match="rng"):
        AttitudeReferenceModel().measure(traj.time_s, traj.heading_rad, traj.pitch_rad,
                                         traj.roll_rad, traj.yaw_rate_rad_s, None)
