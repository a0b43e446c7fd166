"""Issue 12.1/12.2: the simulator's realistic terms against their configured statistics.

Statistical checks compare with the exact statistics of the configured processes (Allan
variance and autocovariance of the discretized Gauss–Markov + white model, random-walk variance
of the angle random walk, the 1/f spectrum) inside bands of four standard errors estimated from
independent runs, so a correct model fails with probability well below 1e-3 per check.
"""

from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest
from scipy import signal as sps
from scipy import stats

from magheading.frames import dcm_nav_to_body, wrap_angle
from magheading.scenario import ScenarioError, load_scenario, simulate, simulate_with_truth
from magheading.sensors import (
    FLUXGATE_PRESETS,
    INS_PRESETS,
    SCHULER_PERIOD_S,
    AttitudeReferenceModel,
    FluxgateModel,
    SensorError,
    flicker_noise,
)
from magheading.trajectory import FlightPlan, Straight, Turn, generate_trajectory

Z = 4.0  # band half-width in standard errors


def _rate_errors(model: AttitudeReferenceModel, t: np.ndarray, seed: int) -> np.ndarray:
    zero = np.zeros_like(t)
    out = model.measure(t, zero, zero, zero, zero, np.random.default_rng(seed),
                        rng_slow=np.random.default_rng(10_000 + seed))
    return out.yaw_rate_rad_s


def _exact_avar(cov: np.ndarray, m: int) -> float:
    """Allan variance of m-sample cluster means of a stationary sequence with autocovariance cov."""
    d = np.arange(-(m - 1), m)
    w = m - np.abs(d)
    var_mean = float(np.sum(w * cov[np.abs(d)])) / m**2
    cross = float(np.sum(w * cov[np.abs(d + m)])) / m**2
    return var_mean - cross


def _sample_avar(y: np.ndarray, m: int) -> float:
    k = y.size // m
    means = y[: k * m].reshape(k, m).mean(axis=1)
    return 0.5 * float(np.mean(np.diff(means) ** 2))


# ---------------------------------------------------------------------------- heading rate (12.1)
def test_gyro_bias_instability_allan_deviation_matches_gauss_markov():
    sigma_dph, tau, arw = 5.0, 300.0, 0.2
    model = AttitudeReferenceModel(attitude_noise_deg=0.0, gyro_bias_gm_sigma_dph=sigma_dph,
                                   gyro_bias_gm_tau_s=tau, gyro_arw_deg_rth=arw,
                                   ins_yaw_integrates_rate_errors=False)
    dt = 1.0
    t = np.arange(0.0, 6 * 3600.0, dt)
    s_b = math.radians(sigma_dph) / 3600.0
    s_w = math.radians(arw) / 60.0 / math.sqrt(dt)
    lags = np.arange(4000)
    cov = s_b**2 * np.exp(-lags * dt / tau)
    cov[0] += s_w**2
    ms = (1, 10, 100, 300, 1000)
    runs = np.array([[_sample_avar(_rate_errors(model, t, seed)[1:], m) for m in ms]
                     for seed in range(24)])
    for j, m in enumerate(ms):
        exact = _exact_avar(cov, m)
        se = runs[:, j].std(ddof=1) / math.sqrt(runs.shape[0])
        assert abs(runs[:, j].mean() - exact) < Z * se, (m, runs[:, j].mean(), exact, se)
    # the presets' rule: a Gauss–Markov process's Allan-deviation peak is 0.62 σ
    cov_gm = np.exp(-np.arange(40_000) / 100.0)  # σ = 1, τ = 100 samples
    peak = max(math.sqrt(_exact_avar(cov_gm, m)) for m in range(20, 1000, 5))
    assert peak == pytest.approx(0.62, abs=0.01)


def test_gyro_bias_autocovariance_at_long_lags():
    sigma_dph, tau = 3.0, 200.0
    model = AttitudeReferenceModel(attitude_noise_deg=0.0, gyro_bias_gm_sigma_dph=sigma_dph,
                                   gyro_bias_gm_tau_s=tau)
    t = np.arange(0.0, 4 * 3600.0, 2.0)
    s_b = math.radians(sigma_dph) / 3600.0
    for lag_s in (0.0, 100.0, 400.0):
        k = int(lag_s / 2.0)
        vals = []
        for seed in range(30):
            e = _rate_errors(model, t, 50 + seed)
            vals.append(np.mean(e[: e.size - k] * e[k:]))
        vals = np.array(vals)
        exact = s_b**2 * math.exp(-lag_s / tau)
        se = vals.std(ddof=1) / math.sqrt(vals.size)
        assert abs(vals.mean() - exact) < Z * se, (lag_s, vals.mean(), exact)


@pytest.mark.parametrize("rate_hz", [5.0, 50.0])
def test_angle_random_walk_is_rate_independent(rate_hz):
    arw = 0.5  # deg/√h
    model = AttitudeReferenceModel(attitude_noise_deg=0.0, gyro_arw_deg_rth=arw)
    t = np.arange(0.0, 600.0 + 1e-9, 1.0 / rate_hz)
    finals = np.array([np.sum(_rate_errors(model, t, s)[1:] * np.diff(t)) for s in range(400)])
    sd = math.radians(arw) / 60.0 * math.sqrt(t[-1])
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], finals.size - 1) / (finals.size - 1)
    assert lo < np.var(finals, ddof=1) / sd**2 < hi


def test_ins_heading_is_true_heading_plus_integrated_rate_errors():
    plan = FlightPlan((Straight(20.0), Turn(90.0, 25.0), Straight(60.0)))
    tr = generate_trajectory(plan, 10.0)
    model = AttitudeReferenceModel.from_preset("mems", yaw_noise_deg=0.0)
    out = model.measure(tr.time_s, tr.heading_rad, tr.pitch_rad, tr.roll_rad,
                        tr.yaw_rate_rad_s, np.random.default_rng(3),
                        rng_slow=np.random.default_rng(4))
    integ = tr.heading_rad[0] + np.r_[0.0, np.cumsum(out.yaw_rate_rad_s[1:] * np.diff(tr.time_s))]
    np.testing.assert_allclose(wrap_angle(out.ins_yaw_rad - integ), 0.0, atol=1e-9)
    assert np.max(np.abs(wrap_angle(integ - tr.heading_rad))) > math.radians(0.01)


def test_schuler_oscillation_period_and_variance():
    sig = 0.02
    model = AttitudeReferenceModel(attitude_noise_deg=0.0, attitude_schuler_sigma_deg=sig)
    t = np.arange(0.0, 2 * SCHULER_PERIOD_S, 10.0)
    zero = np.zeros_like(t)
    w = 2 * math.pi / SCHULER_PERIOD_S * t
    basis = np.column_stack([np.sin(w), np.cos(w)])
    starts = []
    for seed in range(300):
        out = model.measure(t, zero, zero, zero, zero, np.random.default_rng(seed))
        coef, res, *_ = np.linalg.lstsq(basis, out.pitch_rad, rcond=None)
        assert res.size == 0 or res[0] < 1e-20  # exactly a sinusoid of the Schuler period
        starts.append(out.pitch_rad[0])
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], 299) / 299
    assert lo < np.var(starts, ddof=1) / math.radians(sig) ** 2 < hi


def test_presets_are_named_and_overridable():
    assert {"ideal", "navigation-grade", "tactical", "mems"} <= set(INS_PRESETS)
    assert {"ideal", "aircraft"} <= set(FLUXGATE_PRESETS)
    m = AttitudeReferenceModel.from_preset("tactical", gyro_arw_deg_rth=1.0)
    assert m.gyro_arw_deg_rth == 1.0 and m.gyro_bias_gm_sigma_dph == 1.6
    assert AttitudeReferenceModel.from_preset("ideal").heading_rate_is_perfect
    # grades are ordered: navigation < tactical < mems in every heading-rate term
    for key in ("gyro_arw_deg_rth", "gyro_bias_gm_sigma_dph", "gyro_turn_on_sigma_dph"):
        assert (INS_PRESETS["navigation-grade"][key] < INS_PRESETS["tactical"][key]
                < INS_PRESETS["mems"][key])
    with pytest.raises(SensorError, match="tactical"):
        AttitudeReferenceModel.from_preset("consumer")
    with pytest.raises(SensorError, match="aircraft"):
        FluxgateModel.from_preset("space")


# ------------------------------------------------------------------------------- fluxgate (12.2)
def test_flicker_noise_spectrum_is_one_over_f():
    fs = 10.0
    t = np.arange(0.0, 20_000.0, 1.0 / fs)
    lo, hi = 1e-3, 1.0
    x = flicker_noise(t, 3.0, lo, hi, np.random.default_rng(8), size=4)
    f, p = sps.welch(x, fs=fs, nperseg=2**15, axis=0)
    p = p.mean(axis=1)
    band = (f > 5e-3) & (f < 0.2)
    slope = np.polyfit(np.log(f[band]), np.log(p[band]), 1)[0]
    assert -1.2 < slope < -0.8
    assert 0.7 < x.std() / 3.0 < 1.3


def test_temperature_drift_folds_into_effective_coefficients():
    fl = FluxgateModel(white_sigma_nT=0.0, scale_error=(0.01, 0.0, -0.01),
                       temp_bias_nT_per_K=(1.0, -2.0, 0.5), temp_scale_ppm_per_K=(20, -10, 30),
                       temp_rise_K=12.0, temp_tau_s=300.0, temp_lapse_K_per_km=-3.0)
    rng = np.random.default_rng(2)
    n = 500
    t = np.linspace(0.0, 1800.0, n)
    alt = 1000.0 + np.linspace(0.0, 2000.0, n)
    d_temp = fl.temperature_change_K(t, alt)
    np.testing.assert_allclose(d_temp[-1], 12.0 * -math.expm1(-6.0) - 6.0, rtol=1e-12)
    a = rng.uniform(-0.05, 0.05, (n, 3, 3))
    p = rng.uniform(-2000, 2000, (n, 3))
    h = rng.normal(0.0, 2e4, (n, 3))
    r = h + np.einsum("nij,nj->ni", a, h) + p
    out = fl.measure(t, r, rng, temperature_change_K=d_temp)
    a_eff, p_eff = fl.effective_poisson_at(a, p, d_temp)
    np.testing.assert_allclose(out.mag_nT, h + np.einsum("nij,nj->ni", a_eff, h) + p_eff,
                               atol=1e-7)
    # at the start temperature the per-sample coefficients are the static ones
    a0, p0 = fl.effective_poisson(a[0], p[0])
    np.testing.assert_allclose(a_eff[0], a0, atol=1e-15)
    np.testing.assert_allclose(p_eff[0], p0, atol=1e-9)


def test_sample_times_delay_and_bounded_jitter():
    fl = FluxgateModel(delay_s=0.05, delay_jitter_s=0.01)
    t = np.arange(0.0, 100.0, 0.1)
    ts = fl.sample_times(t, np.random.default_rng(0))
    off = t - ts
    assert abs(off.mean() - 0.05) < 4 * 0.01 / math.sqrt(t.size)
    assert np.all(np.abs(off - 0.05) <= 0.03 + 1e-12) and np.all(np.diff(ts) > 0)
    assert 0.8 < (off - 0.05).std() / 0.01 < 1.2
    drawn = FluxgateModel(delay_s=0.05, delay_sigma_s=0.01, lag_tau_s=0.1,
                          lag_sigma_s=0.02).drawn(np.random.default_rng(1))
    assert drawn.delay_sigma_s == 0.0 and drawn.lag_sigma_s == 0.0
    assert drawn.delay_s != 0.05 and drawn.lag_tau_s != 0.1
    fixed = FluxgateModel(delay_s=0.05)
    assert fixed.drawn(np.random.default_rng(1)) is fixed


# --------------------------------------------------------------------------- scenarios (12.1/12.2)
_BASE = """
[scenario]
name = "unit-realism"
seed = 4
rate_hz = 10.0
start_utc = "2026-04-01T06:00:00Z"
field_model = "wmm2025"

[plan]
start_lat_deg = 50.0
start_lon_deg = 20.0
start_alt_m = 800.0
start_heading_true_deg = 10.0
speed_mps = 50.0

[[plan.segments]]
type = "straight"
duration_s = 10.0

[[plan.segments]]
type = "s_turns"
count = 2
bank_deg = 30.0
heading_amplitude_deg = 60.0

[[plan.segments]]
type = "turn"
heading_change_deg = 270.0
bank_deg = 30.0

[carrier]
A = [[0.03, -0.02, 0.015], [0.025, -0.03, 0.02], [-0.01, 0.02, 0.04]]
p_nT = [2500.0, -1800.0, 3200.0]
"""

_IDEAL = """
[fluxgate]
preset = "ideal"
white_sigma_nT = 0.0

[ins]
preset = "ideal"
attitude_noise_deg = 0.0
"""


def _scenario(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def _poisson_prediction(rec, h):
    a, p = rec.true_coefficients()
    return h + np.einsum("nij,nj->ni", a, h) + p


def test_delay_recovered_by_cross_correlation(tmp_path):
    delay = 0.08
    text = _BASE + _IDEAL.replace('white_sigma_nT = 0.0',
                                  f'white_sigma_nT = 0.0\ndelay_s = {delay}')
    rec, truth = simulate_with_truth(_scenario(tmp_path, text))
    tr = truth.trajectory
    b = truth.main_ned_nT + truth.anomaly_ned_nT + truth.temporal_ned_nT
    h_rows = np.einsum("nij,nj->ni", dcm_nav_to_body(tr.heading_rad, tr.pitch_rad, tr.roll_rad), b)
    pred = _poisson_prediction(rec, h_rows)  # what an undelayed sensor would read at the rows
    mag = rec.mag_nT
    # cross-correlate the rates of change; the peak (refined on a 1 ms grid) is the delay
    t = rec.time_s
    shifts = np.arange(-0.2, 0.2 + 1e-9, 0.001)
    dm = np.gradient(mag, t, axis=0)
    score = []
    for s in shifts:
        ps = np.column_stack([np.interp(t - s, t, pred[:, c]) for c in range(3)])
        dp = np.gradient(ps, t, axis=0)
        score.append(np.sum(dm[50:-50] * dp[50:-50]) / np.sqrt(np.sum(dp[50:-50] ** 2)))
    best = shifts[int(np.argmax(score))]
    assert abs(best - delay) < 0.005, best
    np.testing.assert_allclose(rec.time_s - truth.mag_time_s, delay, atol=1e-12)


def test_eddy_term_equals_analytic_rate_of_body_field(tmp_path):
    e = [[0.002, 0.0005, 0.0], [0.0003, 0.0015, 0.0002], [0.0, 0.0004, 0.0025]]
    text = _BASE + f"\n[carrier.eddy]\ncoefficients_s = {e}\n" + _IDEAL
    rec, truth = simulate_with_truth(_scenario(tmp_path, text))
    tr = truth.trajectory
    eddy = truth.sensor_field_nT - _poisson_prediction(rec, truth.earth_body_nT)
    # inside the steady part of the 270° turn: level, constant bank, constant rate
    psi_dot = np.degrees(np.gradient(np.unwrap(tr.heading_rad), tr.time_s))
    steady = (np.abs(np.degrees(tr.roll_rad) - 30.0) < 1e-9) & (np.abs(psi_dot) > 1.0)
    steady = steady & np.roll(steady, 1) & np.roll(steady, -1)  # no roll-rate corner in ±1 ms
    steady[:5] = steady[-5:] = False
    assert steady.sum() > 100
    b = truth.main_ned_nT + truth.anomaly_ned_nT + truth.temporal_ned_nT
    rate = 9.80665 * math.tan(math.radians(30.0)) / 50.0  # coordinated turn, rad/s
    c, s = np.cos(tr.heading_rad), np.sin(tr.heading_rad)
    # d/dt R_z(ψ) B = ψ̇ [[-s, c, 0], [-c, -s, 0], [0, 0, 0]] B, then R_x(γ)
    dz = rate * np.column_stack([-s * b[:, 0] + c * b[:, 1], -c * b[:, 0] - s * b[:, 1],
                                 np.zeros_like(c)])
    gam = math.radians(30.0)
    rx = np.array([[1, 0, 0], [0, math.cos(gam), math.sin(gam)],
                   [0, -math.sin(gam), math.cos(gam)]])
    dh = dz @ rx.T
    expected = dh @ np.asarray(e).T
    # the along-track change of B (anomaly, main field) adds well under 0.01 nT here
    np.testing.assert_allclose(eddy[steady], expected[steady], atol=0.02)
    assert np.abs(expected[steady]).max() > 1.0


def test_interference_steps_and_manoeuvre_currents(tmp_path):
    text = _BASE + """
[[carrier.interference]]
on_s = 20.0
off_s = 40.0
field_nT = [30.0, -20.0, 10.0]

[[carrier.currents]]
signal = "abs_roll_rate"
gain_nT = [2.0, 0.0, -1.0]
tau_s = 0.0
""" + _IDEAL
    rec, truth = simulate_with_truth(_scenario(tmp_path, text))
    extra = truth.sensor_field_nT - _poisson_prediction(rec, truth.earth_body_nT)
    tr = truth.trajectory
    roll_rate = np.abs(np.degrees(np.gradient(tr.roll_rad, tr.time_s)))
    step = np.where(((tr.time_s >= 20.0) & (tr.time_s < 40.0))[:, None], [30.0, -20.0, 10.0], 0.0)
    current = np.outer(roll_rate, [2.0, 0.0, -1.0])
    smooth = np.abs(np.gradient(roll_rate, tr.time_s)) < 1e-6  # away from roll-rate corners
    np.testing.assert_allclose((extra - step)[smooth], current[smooth], atol=1e-3)
    assert roll_rate.max() == pytest.approx(10.0, rel=1e-6)
    gen = rec.meta["generator"]
    assert gen["carrier"]["interference"][0]["field_nT"] == [30.0, -20.0, 10.0]
    assert gen["carrier"]["currents"][0]["signal"] == "abs_roll_rate"


def test_seed_paper_acceptance_realistic_record():
    """Issue 12 acceptance on `simulate seed-paper` (30 min)."""
    rec, truth = simulate_with_truth("seed-paper")
    d = rec.data
    t = rec.time_s
    assert t[-1] >= 29.5 * 60
    psi = np.radians(d["true_heading_deg"].to_numpy())
    rate = np.radians(d["yaw_rate_dps"].to_numpy())
    integ = psi[0] + np.r_[0.0, np.cumsum(rate[1:] * np.diff(t))]
    assert np.degrees(np.max(np.abs(wrap_angle(integ - psi)))) >= 0.05
    # the magnetometer is delayed against the attitude
    off = t - truth.mag_time_s
    assert off.mean() > 0.005 and off.std() > 0.0
    gen = rec.meta["generator"]
    terms = " ".join(gen["terms"])
    for word in ("delayed", "lag", "eddy", "interference", "current", "temperature", "1/f",
                 "quantization", "heading rate", "attitude errors"):
        assert word in terms, (word, gen["terms"])
    assert gen["carrier"]["eddy_coefficients_s"] is not None
    assert len(gen["carrier"]["interference"]) >= 2
    # quantization really is on the output
    q = gen["fluxgate"]["quantum_nT"]
    np.testing.assert_allclose(np.round(rec.mag_nT / q) * q, rec.mag_nT, atol=1e-6)


def test_every_bundled_scenario_but_textbook_is_realistic():
    from magheading.scenario import list_scenarios

    names = [n for n, _ in list_scenarios()]
    assert "textbook" in names
    for n in names:
        scn = load_scenario(n)
        if n == "textbook":
            assert scn.ins.heading_rate_is_perfect and scn.fluxgate.delay_s == 0.0
            assert scn.fluxgate.lag_tau_s == 0.0 and scn.spec.carrier.eddy is None
        else:
            assert not scn.ins.heading_rate_is_perfect, n
            assert scn.fluxgate.delay_s > 0 and scn.fluxgate.lag_tau_s > 0, n
            assert scn.spec.carrier.eddy is not None or scn.spec.carrier.interference, n


def test_preset_keys_in_scenarios(tmp_path):
    text = _BASE + '\n[ins]\npreset = "mems"\ngyro_arw_deg_rth = 0.7\n'
    scn = load_scenario(_scenario(tmp_path, text))
    assert scn.ins.gyro_arw_deg_rth == 0.7
    assert scn.ins.gyro_bias_gm_sigma_dph == INS_PRESETS["mems"]["gyro_bias_gm_sigma_dph"]
    # no preset named: the realistic defaults
    scn = load_scenario(_scenario(tmp_path, _BASE, "d.toml"))
    assert scn.ins.gyro_arw_deg_rth == INS_PRESETS["tactical"]["gyro_arw_deg_rth"]
    assert scn.fluxgate.delay_s == FLUXGATE_PRESETS["aircraft"]["delay_s"]
    with pytest.raises(ScenarioError, match=r"ins\.preset.*navigation-grade"):
        load_scenario(_scenario(tmp_path, _BASE + '\n[ins]\npreset = "toy"\n', "b.toml"))
    with pytest.raises(ScenarioError, match=r"carrier\.currents\.0\.signal"):
        load_scenario(_scenario(tmp_path, _BASE + '\n[[carrier.currents]]\nsignal = "x"\n',
                                "c.toml"))


def test_realistic_streams_do_not_reshuffle_the_others(tmp_path):
    """Adding 1/f noise (its own stream) leaves the INS outputs and the white noise alone."""
    a = simulate(_scenario(tmp_path, _BASE + '\n[fluxgate]\npreset = "ideal"\n', "a.toml"))
    b = simulate(_scenario(tmp_path, _BASE + '\n[fluxgate]\npreset = "ideal"\n'
                           'flicker_sigma_nT = 5.0\n', "b.toml"))
    np.testing.assert_array_equal(a.column("pitch_deg"), b.column("pitch_deg"))
    np.testing.assert_array_equal(a.column("yaw_rate_dps"), b.column("yaw_rate_dps"))
    diff = b.mag_nT - a.mag_nT
    assert 0.5 < diff.std() / 5.0 < 2.0  # the difference is the 1/f term alone


def test_vary_scenario_keeps_the_duration_and_redraws_the_truth():
    """Issue 12.4: the truth of a Monte Carlo run (plan jitter, uniform heading, carrier prior)."""
    from magheading.scenario import TruthVariation, list_scenarios, stream, vary_scenario
    from magheading.trajectory import plan_duration_s

    for name, _ in list_scenarios():
        scn = load_scenario(name)
        heads = set()
        for seed in range(4):
            v = vary_scenario(scn, stream(seed, "trajectory"))
            # at least the scenario's duration (campaigns cut every run to it: one time grid)
            assert plan_duration_s(v.plan) >= plan_duration_s(scn.plan) - 1e-6
            assert v.spec.carrier.random is not None
            heads.add(round(v.spec.plan.start_heading_true_deg, 6))
            # sensors, events and carrier extras are the scenario's
            assert v.spec.ins == scn.spec.ins and v.spec.carrier.events == scn.spec.carrier.events
        assert len(heads) == 4, name
    # the same stream gives the same truth; a different one another
    a = vary_scenario(load_scenario("seed-paper"), stream(1, "trajectory"))
    b = vary_scenario(load_scenario("seed-paper"), stream(1, "trajectory"))
    assert a.spec == b.spec
    fixed = vary_scenario(load_scenario("seed-paper"), stream(1, "trajectory"),
                          TruthVariation(heading_uniform=False, speed_sigma=0.0,
                                         bank_sigma_deg=0.0, amplitude_sigma=0.0,
                                         duration_sigma=0.0, position_sigma_deg=0.0))
    assert fixed.spec.plan == load_scenario("seed-paper").spec.plan
    with pytest.raises(ScenarioError, match="speed_sigma"):
        TruthVariation(speed_sigma=0.5)
