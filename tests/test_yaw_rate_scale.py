"""The heading-rate scale-factor state (``FilterConfig.yaw_rate_scale``).

A flight of orbits in one direction with a gyro whose heading rate is off by a known share
(``[ins] gyro_scale_factor``): the state recovers the factor to within a few σ, its σ is
informative but not overconfident, and the heading error is smaller than without the state.
The prediction's transition and the start-window fit's Jacobian are checked against finite
differences; the engine's state saves and restores exactly with the state in the layout.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from dense_reference import dense_smoother

from magheading.estimation.api import EstimateOptions, estimate
from magheading.estimation.batch import turned_angle, whitened_residuals
from magheading.estimation.config import FilterConfig
from magheading.estimation.ekf import run_filter
from magheading.estimation.engine import Engine, FilterState, Sample
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.layout import StateLayout
from magheading.estimation.models import predict_state
from magheading.scenario import load_scenario, simulate
from magheading.sensors import AttitudeReferenceModel, SensorError

_ORBITS = """
[scenario]
name = "orbits-scale"
description = "Orbits in one direction; ideal sensors except the heading rate's scale factor"
seed = {seed}
rate_hz = 10.0
start_utc = "2026-05-15T07:30:00Z"
field_model = "wmm2025"

[plan]
start_lat_deg = 55.75
start_lon_deg = 37.62
start_alt_m = 1500.0
start_heading_true_deg = 40.0
speed_mps = 60.0
roll_rate_dps = 10.0
pitch_rate_dps = 2.0

[[plan.segments]]
type = "straight"
duration_s = 20.0

[[plan.segments]]
type = "s_turns"
count = 2
bank_deg = 30.0
heading_amplitude_deg = 45.0
{orbits}
[carrier]
A = [[0.030, -0.020, 0.015],
     [0.025, -0.030, 0.020],
     [-0.010, 0.020, 0.040]]
p_nT = [2500.0, -1800.0, 3200.0]

[fluxgate]
preset = "ideal"
white_sigma_nT = 10.0

[ins]
preset = "ideal"
attitude_noise_deg = 0.05
gyro_scale_factor = {scale}
"""

_ORBIT = """
[[plan.segments]]
type = "orbit360"
direction = {direction}
bank_deg = 30.0

[[plan.segments]]
type = "straight"
duration_s = 60.0
"""


def _scenario(tmp_path, scale: float, seed: int, orbits: int = 4, direction: int = 1):
    path = tmp_path / f"orbits_{seed}_{scale:+g}.toml"
    path.write_text(_ORBITS.format(seed=seed, scale=scale,
                                   orbits="".join(_ORBIT.format(direction=direction)
                                                  for _ in range(orbits))), encoding="utf-8")
    return path


def _heading_error(rec, x: np.ndarray) -> np.ndarray:
    true = np.radians(rec.column("true_heading_mag_deg"))
    return np.angle(np.exp(1j * (x[:, 0] - true)))


# the injected gyro factors s_g (output = (1 + s_g) · true rate): both signs, two sizes, two
# flights; the state is the correction of the input, s = 1/(1 + s_g) − 1
CASES = [(0.01, 1, 1), (-0.005, 2, -1)]


@pytest.fixture(scope="module", params=CASES, ids=lambda c: f"sg{c[0]:+g}")
def scaled_flight(request, tmp_path_factory):
    scale, seed, direction = request.param
    rec = simulate(_scenario(tmp_path_factory.mktemp("sf"), scale, seed, direction=direction),
                   seed=seed)
    inp = prepare_inputs(rec)
    off = run_filter(inp, FilterConfig())
    cfg = FilterConfig(yaw_rate_scale=True)
    on = run_filter(inp, cfg)
    return scale, rec, inp, cfg, off, on


def test_state_recovers_the_injected_scale_within_its_sigma(scaled_flight):
    scale_g, _, _, cfg, _, on = scaled_flight
    j = cfg.layout.scale_index
    expected = 1.0 / (1.0 + scale_g) - 1.0
    s_hat, sigma = on.x[-1, j], on.sigma[-1, j]
    assert abs(s_hat - expected) < 4.0 * sigma, (s_hat, expected, sigma)
    # σ: informative (well below the prior and below the factor itself) ...
    assert sigma < 0.25 * abs(expected)
    assert sigma < 0.5 * cfg.yaw_rate_scale_sigma0
    # ... and not overconfident: these orbits turn ~1700° against a 10-nT magnetometer, which
    # leaves the factor known to hundredths of a percent, not to parts per million
    assert sigma > 1e-5


def test_heading_error_shrinks_with_the_state(scaled_flight):
    _, rec, _, _, off, on = scaled_flight
    late = ~on.warmup
    e_off = _heading_error(rec, off.x)[late]
    e_on = _heading_error(rec, on.x)[late]
    rms_off = float(np.sqrt(np.mean(e_off**2)))
    rms_on = float(np.sqrt(np.mean(e_on**2)))
    assert rms_on < 0.6 * rms_off, (np.degrees(rms_on), np.degrees(rms_off))
    # and the σ with the state covers its errors
    inside = np.mean(np.abs(e_on) <= 2.0 * on.sigma[late, 0])
    assert inside > 0.85


def test_without_an_injected_error_the_state_stays_near_zero(tmp_path):
    rec = simulate(_scenario(tmp_path, 0.0, 4, orbits=3), seed=4)
    cfg = FilterConfig(yaw_rate_scale=True)
    r = run_filter(prepare_inputs(rec), cfg)
    j = cfg.layout.scale_index
    assert abs(r.x[-1, j]) < 4.0 * r.sigma[-1, j]
    assert r.sigma[-1, j] < 0.5 * cfg.yaw_rate_scale_sigma0


def test_estimate_table_has_the_scale_columns(scaled_flight):
    _, rec, _, cfg, _, on = scaled_flight
    fr = estimate(rec, EstimateOptions(config=cfg)).frame
    assert {"yaw_rate_scale", "yaw_rate_scale_sigma"} <= set(fr.columns)
    np.testing.assert_allclose(fr["yaw_rate_scale"].to_numpy(), on.x[:, cfg.layout.scale_index],
                               rtol=1e-9, atol=1e-12)
    plain = estimate(rec, EstimateOptions(config=FilterConfig())).frame
    assert "yaw_rate_scale" not in plain.columns


# ----------------------------------------------------------------------------- Jacobians
@pytest.mark.parametrize("layout", [StateLayout(yaw_rate_scale=True),
                                    StateLayout(yaw_rate_bias=True, yaw_rate_scale=True,
                                                lag=True)])
def test_prediction_transition_matches_finite_differences(layout):
    """``predict_state`` moves P as Φ P Φᵀ with Φ the derivative of its own mean step."""
    rng = np.random.default_rng(7)
    n = layout.size
    s = layout.scale_index
    assert s >= 0
    for _ in range(4):
        x = rng.normal(0.0, 0.1, n)
        x[0] = rng.uniform(-3.0, 3.0)
        x[s] = rng.normal(0.0, 0.01)
        rate, dt = rng.uniform(-0.5, 0.5), rng.uniform(0.01, 0.5)
        incs = rng.normal(0.0, 1e-3, 3)
        q = np.zeros(n)

        def step(v: np.ndarray, dt: float = dt, rate: float = rate,
                 incs: np.ndarray = incs) -> np.ndarray:
            v = v.copy()
            predict_state(v, np.zeros((n, n)), np.zeros(n), dt, rate, *incs,
                          layout.bias_index, layout.scale_index, -1, 1.0)
            return v

        phi = np.empty((n, n))
        for i in range(n):
            e = np.zeros(n)
            e[i] = 1e-6
            d = step(x + e) - step(x - e)
            d[0] = np.angle(np.exp(1j * d[0]))
            phi[:, i] = d / 2e-6
        # the scale column: the input's heading increment
        assert phi[0, s] == pytest.approx(rate * dt, rel=1e-6)
        A = rng.normal(size=(n, n))
        P = A @ A.T + n * np.eye(n)
        Pp = P.copy()
        predict_state(x.copy(), Pp, q, dt, rate, *incs, layout.bias_index, layout.scale_index,
                      -1, 1.0)
        np.testing.assert_allclose(Pp, phi @ P @ phi.T, rtol=1e-6, atol=1e-8)


def test_window_fit_jacobian_of_the_scale_matches_finite_differences(scaled_flight):
    """The start-window fit's residual Jacobian in the scale factor (heading moved by s times
    the turned angle) against central differences (attitude noise off: the fit's Jacobian
    leaves out the derivative of the whitening, which then is constant)."""
    _, _, inp, cfg, _, on = scaled_flight
    lay = cfg.layout
    rows = slice(0, 900)
    z = np.ascontiguousarray(inp.mag_nT[rows])
    pitch = np.ascontiguousarray(inp.pitch_rad[rows])
    roll = np.ascontiguousarray(inp.roll_rad[rows])
    att = np.ascontiguousarray(np.column_stack([pitch, roll]))
    rates = np.ascontiguousarray(inp.rates_rad_s[rows])
    dt = inp.dt_s[rows].copy()
    dt[0] = 0.0
    cum = np.zeros((len(dt), 3))
    cum[:, 0] = turned_angle(rates, dt, 0)
    tk = np.cumsum(dt)
    turned = np.ascontiguousarray(cum[:, 0])
    theta = on.x[0].copy()
    theta[lay.scale_index] = 0.003
    N, n = z.shape[0], theta.size

    def residuals(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        res, jac = np.zeros(3 * N), np.zeros((3 * N, n))
        whitened_residuals(th, z, pitch, roll, att, rates, cum, tk, 100.0, np.zeros(2),
                           lay.bias_index, lay.lag_index, res, jac, turned, lay.scale_index,
                           lay.attitude_error_index)
        return res, jac

    _, jac = residuals(theta)
    j = lay.scale_index
    e = np.zeros(n)
    e[j] = 1e-6
    fd = (residuals(theta + e)[0] - residuals(theta - e)[0]) / 2e-6
    assert np.max(np.abs(fd)) > 1.0  # the column is not trivially zero
    np.testing.assert_allclose(jac[:, j], fd, rtol=1e-4, atol=1e-4 * np.max(np.abs(fd)))


# ----------------------------------------------------------------------------- save/restore
def test_state_saves_and_restores_exactly_with_the_scale_state(scaled_flight):
    _, _, inp, cfg, _, on = scaled_flight
    cfg = replace(cfg, start_window_s=60.0)
    ref = run_filter(inp, cfg)
    eng = Engine(cfg)
    assert eng.layout.size == 19  # 15 core + scale + lag + two attitude errors
    st = eng.initial_state(inp)
    st, _ = eng.run(st, inp, 0, 400)  # inside the start window
    st = FilterState.from_dict(json.loads(json.dumps(st.to_dict())))
    st, _ = eng.run(st, inp, 400, 2500)  # after it
    st = FilterState.from_dict(json.loads(json.dumps(st.to_dict())))
    xs, ss = [], []
    for k in range(2500, 2600):
        st, info = eng.step(st, Sample.from_inputs(inp, k))
        xs.append(info.x)
        ss.append(info.sigma)
    np.testing.assert_allclose(np.array(xs), ref.x[2500:2600], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.array(ss), ref.sigma[2500:2600], rtol=1e-12, atol=1e-15)
    st, _ = eng.run(st, inp, 2600)
    np.testing.assert_allclose(st.P, ref.final_state.P, rtol=1e-10, atol=1e-18)


# ----------------------------------------------------------------------------- simulator key
def test_simulator_scale_factor_defaults_to_zero_and_scales_the_rate():
    assert AttitudeReferenceModel().gyro_scale_factor == 0.0
    assert load_scenario("seed-paper").ins.gyro_scale_factor == 0.0
    t = np.arange(50) * 0.1
    psi = 0.3 * t
    rate = np.full(50, 0.3)
    zeros = np.zeros(50)
    out = AttitudeReferenceModel(attitude_noise_deg=0.0, gyro_scale_factor=0.02).measure(
        t, psi, zeros, zeros, rate, np.random.default_rng(0))
    np.testing.assert_allclose(out.yaw_rate_rad_s, 1.02 * rate)
    # the INS heading integrates the same error
    np.testing.assert_allclose(np.angle(np.exp(1j * (out.ins_yaw_rad - psi))),
                               0.02 * (psi - psi[0]), atol=1e-12)
    with pytest.raises(SensorError):
        AttitudeReferenceModel(gyro_scale_factor=2.0)


# ----------------------------------------------------------------------------- live loop
def test_live_loop_logs_the_scale_and_resumes_exactly(scaled_flight, tmp_path):
    from magheading.live.loop import LiveEstimator, LoopSettings
    from magheading.live.source import InputRow
    from magheading.record import read_frame

    _, rec, _, cfg, _, _ = scaled_flight
    d = rec.data.iloc[:1200].reset_index(drop=True)
    cols = ["mag_x_nT", "mag_y_nT", "mag_z_nT", "pitch_deg", "roll_deg", "yaw_rate_dps",
            "ins_yaw_deg", "lat_deg", "lon_deg", "alt_m"]
    arr = d[cols].to_numpy(float, copy=True)
    arr[:, 7:] = arr[0, 7:]  # one position: one field-model call
    t = d["time_s"].to_numpy(float) + 5.0
    rows = [InputRow(float(t[i]), *map(float, arr[i]), str(d["time_utc"].iloc[i]))
            for i in range(len(d))]
    j = cfg.layout.scale_index
    straight = tmp_path / "straight.csv"
    with LiveEstimator(straight, cfg, LoopSettings(checkpoint_s=7.0)) as le:
        ref = np.array([le.process(r).x.copy() for r in rows])
    log = tmp_path / "split.csv"
    with LiveEstimator(log, cfg, LoopSettings(checkpoint_s=7.0)) as le:
        for r in rows[:1000]:
            le.process(r)
    with LiveEstimator(log, cfg, LoopSettings(checkpoint_s=7.0)) as le:
        assert le.rows == 1000
        out = np.array([le.process(r).x.copy() for r in rows[1000:]])
    assert np.array_equal(ref[1000:], out)
    fr, _ = read_frame(straight)
    assert {"yaw_rate_scale", "yaw_rate_scale_sigma"} <= set(fr.columns)
    np.testing.assert_allclose(fr["yaw_rate_scale"].to_numpy(), ref[:, j], rtol=1e-6,
                               atol=1e-9)
    assert abs(ref[-1, j]) > 0  # the state moved from its zero prior


# ----------------------------------------------------------------------------- real data
def test_realdata_suite_takes_filter_options(tmp_path, capsys):
    from magheading.analysis.realdata import main

    with pytest.raises(SystemExit):
        main(["--data", str(tmp_path / "none"), "--filter-option", "no_such_field=1"])
    assert main(["--data", str(tmp_path / "none"), "--filter-option",
                 "yaw_rate_scale=true"]) == 0
    assert "nothing to do" in capsys.readouterr().out


@pytest.mark.shared_data
def test_broad_trial_03_scale_agrees_with_the_optical_reference(shared_data):
    """BROAD trial 03 (IMU C): the optical yaw minus the integrated gyro heading grows with
    the signed angle turned (a scale factor of the gyro's heading).  The state's estimate at
    the end agrees with that slope, fitted here on the reference, to within 3σ."""
    from magheading.analysis.broad_changes import BROAD_SITE
    from magheading.io import read_log
    from magheading.pipeline import estimate_robust

    path = sorted((shared_data / "broad").glob("03_undisturbed_*"))
    if not path:
        pytest.skip("BROAD trial 03 not in ../shared/data")
    rec = read_log(path[0], downsample_hz=28.6)
    dt = np.r_[0.0, np.diff(rec.time_s)]
    turn = np.nan_to_num(np.radians(rec.column("yaw_rate_dps")) * dt)
    turned = np.cumsum(turn)
    ref = np.radians(rec.column("ref_heading_deg"))
    ok = (np.isfinite(ref) & (np.abs(rec.column("pitch_deg")) < 45.0)
          & (np.abs(rec.column("roll_deg")) < 45.0))
    gap = np.unwrap(np.angle(np.exp(1j * (ref[ok] - turned[ok]))))
    # gap = c + s · (signed angle turned) + a · (absolute angle turned)
    A = np.column_stack([np.ones(ok.sum()), turned[ok], np.cumsum(np.abs(turn))[ok]])
    s_ref = float(np.linalg.lstsq(A, gap, rcond=None)[0][1])
    res = estimate_robust(rec, EstimateOptions(site=BROAD_SITE,
                                               config=FilterConfig(yaw_rate_scale=True)))
    s_hat = float(res.frame["yaw_rate_scale"].iloc[-1])
    sigma = float(res.frame["yaw_rate_scale_sigma"].iloc[-1])
    assert sigma < 0.6 * FilterConfig().yaw_rate_scale_sigma0  # the trial informs the state
    assert abs(s_hat - s_ref) < 3.0 * sigma, (s_hat, s_ref, sigma)


# ----------------------------------------------------------------------------- smoother
def test_smoother_with_the_scale_state_equals_the_dense_solution(scaled_flight):
    """Linear-Gaussian case (fixed linearization): the RTS smoother with the scale state gives
    the dense MAP means and covariances, through a turn (so Φ[ψ, s] ≠ 0)."""
    from magheading.estimation.smoother import Linearization, SmootherOptions, prior_path, smooth
    from magheading.estimation.start import initial_state

    _, _, inp, _, _, _ = scaled_flight
    turning = int(np.argmax(np.abs(inp.rates_rad_s[:, 0]) > np.radians(3.0)))
    rows = slice(turning, turning + 40)
    sub = replace(inp, **{f: getattr(inp, f)[rows] for f in
                          ("time_s", "dt_s", "mag_nT", "pitch_rad", "roll_rad", "rates_rad_s",
                           "increments")})
    sub = replace(sub, dt_s=np.r_[0.0, sub.dt_s[1:]])
    assert np.all(np.abs(sub.rates_rad_s[1:, 0]) > 0.01)
    cfg = FilterConfig(gate_probability=1.0, jacobian_attitude_window_s=0.0, yaw_rate_scale=True,
                       steady_tilt_deg=0.0, adaptive_noise=False, heading_rw_deg_rts=0.5,
                       induced_rw_rts=1e-3, permanent_rw_nT_rts=5.0, lag=False,
                       heading_turn_rw_deg_rtdeg=0.0, yaw_rate_scale_rw_rts=1e-3)
    x0, P0 = initial_state(sub, cfg)
    res = smooth(sub, cfg, SmootherOptions(linearization=Linearization.FIXED,
                                           keep_covariance=True), x0=x0, P0=P0)
    path = prior_path(sub, x0, cfg.layout.bias_index, cfg.layout.scale_index)
    mean, covs = dense_smoother(sub, cfg, x0, P0, path)
    assert res.P is not None
    for k in (0, 20, 39):
        sc = np.sqrt(np.outer(np.diag(covs[k]), np.diag(covs[k])))
        np.testing.assert_allclose(res.P[k] / sc, covs[k] / sc, atol=1e-6)
    err = res.x - mean
    err[:, 0] = np.angle(np.exp(1j * err[:, 0]))
    assert np.max(np.abs(err / res.sigma)) < 1e-5
    j = cfg.layout.scale_index
    assert np.any(np.abs(res.P[0][0, j]) > 1e-3 * np.sqrt(res.P[0][0, 0] * res.P[0][j, j]))
