"""Issue 12.3: a bound that is a bound — the PCRB uses exactly the generator's noise model."""

from __future__ import annotations

import dataclasses
import math
import textwrap

import numpy as np
import pytest
import xarray as xr

from magheading.analysis import bounds as B
from magheading.analysis.consistency import pcrb_check
from magheading.estimation.ekf import FilterConfig, initial_state
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.layout import N_CORE
from magheading.record import FlightRecord
from magheading.scenario import simulate

_QUIET = """
[scenario]
name = "bound-unit"
seed = 3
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
count = 1
bank_deg = 30.0
heading_amplitude_deg = 40.0

[[plan.segments]]
type = "straight"
duration_s = 60.0

[carrier]
A = [[0.03, -0.02, 0.015], [0.025, -0.03, 0.02], [-0.01, 0.02, 0.04]]
p_nT = [2500.0, -1800.0, 3200.0]

[fluxgate]
preset = "ideal"
"""


def _record(tmp_path, ins: str) -> FlightRecord:
    p = tmp_path / "b.toml"
    p.write_text(textwrap.dedent(_QUIET + "\n[ins]\n" + ins))
    return simulate(p)


def _legacy_pcrb(record, inputs, cfg):
    """The bound as it was before issue 12 (the filter's own noise model, Joseph form)."""
    cfg = FilterConfig(**{**cfg.__dict__, "yaw_rate_bias": False, "lag": False,
                          "attitude_errors": False})
    xt = B.truth_states(record)
    _, P = initial_state(inputs, cfg)
    P = P.copy()
    pitch = np.radians(record.column("true_pitch_deg"))
    roll = np.radians(record.column("true_roll_deg"))
    out = np.empty((len(record), N_CORE))
    for k in range(len(record)):
        P[np.diag_indices(N_CORE)] += cfg.q_rate * inputs.dt_s[k]
        H, J = B._jacobian(xt[k], pitch[k], roll[k], inputs.rates_rad_s[k])
        R = cfg.mag_noise_nT**2 * np.eye(3) + (J * cfg.att_var) @ J.T
        K = np.linalg.solve(H @ P @ H.T + R, H @ P).T
        M = np.eye(N_CORE) - K @ H
        P = M @ P @ M.T + K @ R @ K.T
        P = 0.5 * (P + P.T)
        out[k] = np.sqrt(np.maximum(np.diag(P), 0.0))
    return out


def test_without_generator_metadata_the_filter_model_is_used(tmp_path):
    rec = simulate("textbook", minutes=1.0)
    bare = FlightRecord(rec.data, {k: v for k, v in rec.meta.items() if k != "generator"})
    inp = prepare_inputs(bare)
    cfg = FilterConfig()
    got = B.pcrb(bare, inp, cfg)
    np.testing.assert_allclose(got, _legacy_pcrb(bare, inp, cfg), rtol=1e-7, atol=1e-12)
    assert B.bound_model(bare, inp, cfg).source == "filter"


def test_heading_rate_noise_and_bias_enter_exactly_as_generated(tmp_path):
    """With no magnetometer update the heading bound is the generator's heading random walk:
    ARW² t + the integrated Gauss–Markov bias + (turn-on bias · t)², sample by sample."""
    arw, s_gm, tau, s_c = 0.3, 4.0, 120.0, 2.0
    rec = _record(tmp_path, f'preset = "ideal"\ngyro_arw_deg_rth = {arw}\n'
                            f"gyro_bias_gm_sigma_dph = {s_gm}\ngyro_bias_gm_tau_s = {tau}\n"
                            f"gyro_turn_on_sigma_dph = {s_c}\n")
    inp = prepare_inputs(rec)
    blind = dataclasses.replace(inp, mag_nT=np.full_like(inp.mag_nT, np.nan))
    model = B.bound_model(rec, blind)
    assert model.source == "generator" and not model.field_deviation  # no anomaly, no variation
    assert model.extra_labels()[:2] == ["rate_turn_on_bias", "rate_bias_gm"]
    got = B.pcrb(rec, blind, model=model)[:, 0]
    dt = 0.1
    k = np.arange(len(rec))
    t = k * dt
    q_arw = (math.radians(arw) / 60.0) ** 2
    sb = math.radians(s_gm) / 3600.0
    phi = math.exp(-dt / tau)
    # Σ_{i,j=1..K} φ^{|i−j|} in closed form
    geo = (k * (1 + phi) / (1 - phi) - 2 * phi * (1 - phi**k) / (1 - phi) ** 2)
    var_gm = sb**2 * dt**2 * geo
    var_c = (math.radians(s_c) / 3600.0 * t) ** 2
    expect = np.sqrt(math.radians(FilterConfig().heading_sigma0_deg) ** 2 + q_arw * t
                     + var_gm + var_c)
    np.testing.assert_allclose(got, expect, rtol=1e-9)


def test_attitude_and_timing_states_raise_the_bound(tmp_path):
    """More generator noise, modelled as states, can only raise the bound (never lower it)."""
    plain = _record(tmp_path, 'preset = "ideal"\n')
    inp = prepare_inputs(plain)
    base = B.bound_model(plain, inp)
    b0 = B.pcrb(plain, inp, model=base)[:, 0]
    richer = dataclasses.replace(
        base, attitude_gm=B.GaussMarkov(math.radians(0.03), 300.0),
        attitude_schuler=math.radians(0.01), attitude_turn_on=math.radians(0.02),
        delay_sigma=0.01, lag_sigma=0.02, jitter_sigma=0.004, eddy_sigma=5e-4)
    assert richer.extra_labels().count("delay") == 1 and len(richer.extra_labels()) == 2 + 2 + 4 + 1 + 1 + 9
    b1 = B.pcrb(plain, inp, model=richer)[:, 0]
    assert np.all(b1 >= b0 * (1 - 1e-9))
    assert b1[-1] > 1.2 * b0[-1]


def test_smooth_process_is_stationary_and_has_its_autocovariance():
    sm = B.Smooth(sigma=0.4, beta=1 / 80.0)
    for dt in (0.1, 1.0, 30.0):
        phi, q = sm.discrete(dt)
        sig = sm.stationary
        np.testing.assert_allclose(phi @ sig @ phi.T + q, sig, rtol=1e-9, atol=1e-15)
        x = sm.beta * dt
        assert (phi @ sig)[0, 0] == pytest.approx(0.16 * (1 + x) * math.exp(-x), rel=1e-9)


def test_fit_smooth_never_assumes_more_variation_than_the_data():
    rng = np.random.default_rng(4)
    # a smooth series: low-passed random walk
    x = np.convolve(np.cumsum(rng.standard_normal(6000)), np.ones(200) / 200, mode="same")
    x -= x.mean()
    sm = B.fit_smooth(x, 0.1, 1e-9)
    assert sm is not None
    lags = np.unique(np.geomspace(1, 2000, 40).astype(int))
    emp = np.array([np.mean((x[m:] - x[:-m]) ** 2) for m in lags])
    assert np.all(sm.structure(lags * 0.1) <= emp * (1 + 1e-6))
    assert B.fit_smooth(np.zeros(100), 0.1, 1e-9) is None


def test_pcrb_check_warns_below_085():
    rng = np.random.default_rng(0)
    e = rng.normal(0.0, 0.5, (20, 50, 1))
    ds = xr.Dataset({"error": (("run", "time", "state"), e),
                     "pcrb": (("run", "time", "state"), np.ones_like(e))},
                    coords={"time": np.arange(50.0), "state": ["heading_mag"]})
    chk = pcrb_check(ds, 0.0)["heading_mag"]
    assert chk["ratio"] == pytest.approx(0.5, rel=0.1) and "cannot beat" in chk["warning"]
    ds["pcrb"] = ds["pcrb"] * 0.5
    assert pcrb_check(ds, 0.0)["heading_mag"]["warning"] == ""


def _pooled(scenario: str, seeds, minutes: float, kinds) -> dict[str, float]:
    from magheading.analysis.bounds import pooled_ratio
    from magheading.estimation.api import EstimateOptions, EstimatorKind, estimate
    from magheading.frames import wrap_angle

    errs: dict[str, list] = {k: [] for k in kinds}
    bnds: list = []
    for seed in seeds:
        rec = simulate(scenario, seed=seed, minutes=minutes)
        late = rec.time_s >= 300.0
        for k in kinds:
            est = estimate(rec, EstimateOptions(kind=EstimatorKind(k)))
            e = wrap_angle(np.radians(est.frame["heading_mag_deg"].to_numpy()
                                      - rec.column("true_heading_mag_deg")))
            errs[k].append(e[late])
            if not bnds or len(bnds) < len(errs[k]):
                bnds.append(B.pcrb(rec, est.inputs)[late, 0])
    return {k: pooled_ratio(np.concatenate(v), np.concatenate(bnds))[2] for k, v in errs.items()}


@pytest.mark.parametrize("scenario", ["textbook", "seed-paper"])
def test_no_estimator_beats_the_pooled_bound_short(scenario):
    """Pooled over seeds, RMSE ≥ 0.85 × PCRB (the bound and the simulator agree).

    Twelve flights: a flight's heading error between 5 and 7 min is one slowly varying draw,
    so three flights say little (the anchored filter pooled 0.70 × PCRB over seeds 1–3 of
    seed-paper, 1.33 over seeds 1–12 and 1.60 over 20 full 30-min flights).
    """
    ratios = _pooled(scenario, range(1, 13), 7.0, ("anchored", "ekf"))
    assert all(r >= B.PCRB_WARNING_RATIO for r in ratios.values()), ratios


@pytest.mark.slow
def test_no_estimator_beats_the_pooled_bound_20_seeds():
    """Issue 12 acceptance: over 20 seeds of seed-paper (30 min), for every estimator, the
    heading RMSE after 5 min pooled over seeds and time is ≥ 0.85 × the pooled PCRB."""
    ratios = _pooled("seed-paper", range(20), 30.0, ("anchored", "ekf", "swing", "batch"))
    assert all(r >= B.PCRB_WARNING_RATIO for r in ratios.values()), ratios
