"""Real-flight honesty (issue 11): the lag/delay state, the inflation for time-correlated
innovations, the start-window refits and the turn noise of the heading-rate input.

Each test compares against a truth the test builds itself (a delay it applies, an error it
adds), so each can fail in either direction.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from synth import delayed_magnetometer

from magheading.estimation.api import EstimateOptions, estimate
from magheading.estimation.config import FilterConfig, FilterKind
from magheading.estimation.engine import Engine, FilterState
from magheading.estimation.inputs import prepare_inputs
from magheading.record import FlightRecord
from magheading.scenario import idealized, simulate


def _heading_error_deg(frame, rec) -> np.ndarray:
    d = frame["heading_mag_deg"].to_numpy() - rec.column("true_heading_mag_deg")
    return (d + 180.0) % 360.0 - 180.0


@pytest.fixture(scope="module")
def textbook():
    return simulate("textbook", seed=5, minutes=8)


def test_lag_state_is_unbiased_on_an_ideal_flight(textbook):
    out = estimate(textbook)
    lag, sig = out.frame["lag_s"].iloc[-1], out.frame["lag_s_sigma"].iloc[-1]
    assert 0 < sig < 0.003
    assert abs(lag) < 3.5 * sig, (lag, sig)
    assert out.summary["delay_source"].startswith("estimated")
    assert out.summary["delay_s"] == pytest.approx(lag)


def test_without_the_lag_state_a_delay_biases_the_heading(textbook):
    rec = delayed_magnetometer(textbook, 0.08)
    late = estimate(rec).frame["time_s"] > 300
    e_on = _heading_error_deg(estimate(rec).frame, rec)[late]
    e_off = _heading_error_deg(
        estimate(rec, EstimateOptions(config=FilterConfig(lag=False))).frame, rec)[late]
    assert np.sqrt(np.mean(e_off**2)) > 1.5 * np.sqrt(np.mean(e_on**2))


def _noise_used(rec: FlightRecord, config: FilterConfig) -> np.ndarray:
    inp = prepare_inputs(rec)
    eng = Engine(config)
    _, out = eng.run(eng.initial_state(inp), inp)
    return out.noise


def test_white_innovations_are_not_inflated():
    """On a flight whose errors are white (ideal sensors, no anomaly map, no field variation
    the model lacks) the inflation stays near 1: σ is not made too large."""
    rec = simulate(idealized("textbook"), seed=5, minutes=8)
    # the matching model of this world: no attitude-error states (its attitude noise is white)
    on = _noise_used(rec, FilterConfig(attitude_errors=False))
    off = _noise_used(rec, FilterConfig(attitude_errors=False, correlated_noise=False))
    late = slice(len(on) // 2, None)
    ratio = np.nanmedian(on[late] / off[late], axis=0)
    # the horizontal axes (which carry the heading) stay at 1; the vertical axis is inflated
    # about 5x on this flight (its innovations are not white even with ideal sensors: an open
    # question reported in issue 11), which costs little heading σ in near-level flight
    assert np.all(ratio[:2] < 1.3), ratio
    # never deflated (the factor is >= 1; the two runs' adaptive noise differ by their paths,
    # measured 5e-5)
    assert np.all(ratio >= 0.995), ratio


def test_refits_make_the_start_window_honest():
    """Inside the start window the refits keep the heading error within its σ far more often
    than the plain EKF did (realistic sensors)."""
    rec = simulate("seed-paper", seed=4, minutes=3)
    warm = None
    shares = []
    for refits in (0, 7):
        f = estimate(rec, EstimateOptions(config=FilterConfig(window_refits=refits))).frame
        warm = f["warmup"].to_numpy() & (f["time_s"].to_numpy() > 5)
        e = _heading_error_deg(f, rec)[warm]
        s = f["heading_mag_sigma_deg"].to_numpy()[warm]
        shares.append(float(np.mean(np.abs(e) <= 2 * s)))
    assert warm is not None and warm.sum() > 500
    assert shares[1] > shares[0], shares


def test_turn_noise_grows_sigma_with_the_angle_turned():
    """The heading-rate input's turn noise: prediction only, σ² grows by q per degree turned."""
    cfg = FilterConfig(kind=FilterKind.EKF, heading_turn_rw_deg_rtdeg=0.1, heading_rw_deg_rts=0.0)
    rec = simulate("textbook", seed=1, minutes=1)
    inp = prepare_inputs(rec)
    mag = inp.mag_nT.copy()
    mag[1:] = np.nan  # the first sample starts the filter, then prediction only
    inp = replace(inp, mag_nT=mag)
    eng = Engine(cfg)
    _, out = eng.run(eng.initial_state(inp), inp)
    turned_deg = np.degrees(np.sum(np.abs(inp.rates_rad_s[1:, 0] * inp.dt_s[1:])))
    assert turned_deg > 30.0
    var_gain = out.sigma[-1, 0] ** 2 - out.sigma[0, 0] ** 2
    assert var_gain == pytest.approx(np.radians(0.1) ** 2 * turned_deg, rel=1e-6)
    # and without the turn noise nothing grows
    _, out0 = Engine(replace(cfg, heading_turn_rw_deg_rtdeg=0.0)).run(eng.initial_state(inp), inp)
    assert out0.sigma[-1, 0] == pytest.approx(out0.sigma[0, 0], rel=1e-12)


def test_saved_state_from_before_the_inflation_still_loads(textbook):
    inp = prepare_inputs(textbook)
    eng = Engine(FilterConfig())
    st, _ = eng.run(eng.initial_state(inp), inp)
    d = st.to_dict()
    assert np.array(d["noise_ab"]).shape == (5, 3)
    back = FilterState.from_dict(d)
    assert np.array_equal(back.noise_ab, st.noise_ab)
    d["noise_ab"] = d["noise_ab"][:2]  # a state saved by the earlier release
    old = FilterState.from_dict(d)
    assert np.array_equal(old.noise_ab[:2], st.noise_ab[:2])
    assert np.all(old.noise_ab[4] == 1.0) and np.all(old.noise_ab[2:4] == 0.0)
