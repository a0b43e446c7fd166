"""The lag/delay state on noisy attitude: the rate regressor is shrunk by its measured noise,
and followed through the sensor's first-order response.

Without the shrinkage the state is attenuated towards zero by the noise of the attitude
differences (errors in variables); see :mod:`magheading.estimation.rates`.
"""

from __future__ import annotations

import numpy as np
import pytest
from synth import delayed_magnetometer

from magheading.estimation.api import EstimateOptions, estimate
from magheading.estimation.config import FilterConfig
from magheading.estimation.engine import Engine
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.rates import (
    lag_response_step,
    new_lag_response_state,
    new_rate_noise_state,
    shrink_rates,
)
from magheading.scenario import simulate


@pytest.fixture(scope="module")
def textbook():
    # 0.05° of white attitude noise at 10 Hz: attitude differences carry 0.7 °/s of noise
    return simulate("textbook", seed=5, minutes=8)


def _rates(n: int, dt: float, noise: float, rng: np.random.Generator) -> np.ndarray:
    """Rates of white attitude noise: differences, σ ``noise`` rad/s (as prepare_inputs)."""
    r = np.zeros((n, 3))
    att = rng.normal(0.0, noise * dt / np.sqrt(2.0), (n + 1, 2))
    r[:, 1:] = np.diff(att, axis=0) / dt
    return r


def test_noise_only_rates_are_set_to_zero_and_manoeuvres_pass():
    rng = np.random.default_rng(1)
    n, dt, noise = 3000, 0.1, 0.012  # rad/s
    r = _rates(n, dt, noise, rng)
    r[2000:2030, 2] += 0.2  # a roll-in of ~11 °/s for 3 s, 17 σ
    out = np.empty_like(r)
    st = new_rate_noise_state()
    shrink_rates(r, np.full(n, dt), st, 3.0, 30.0, out)
    assert np.array_equal(out[:, 0], r[:, 0])
    quiet = out[500:2000, 1:]
    assert np.mean(quiet == 0.0) > 0.97  # |r| < 3σ for 99.7 % of white samples
    man = out[2002:2030, 2]
    assert np.all(np.abs(man - r[2002:2030, 2]) < 0.05 * np.abs(r[2002:2030, 2]))
    # the measured noise is the rate's σ (the roll-in is clipped out of it)
    sigma = st[:, 1] / (np.sqrt(2 / np.pi) * np.sqrt(3.0))
    assert sigma == pytest.approx([noise, noise], rel=0.15)


def test_shrinkage_is_causal_and_the_same_sample_by_sample():
    rng = np.random.default_rng(2)
    n, dt = 400, 0.1
    r = _rates(n, dt, 0.01, rng)
    r[100:140, 1] += np.linspace(0, 0.3, 40)
    d = np.full(n, dt)
    whole = np.empty_like(r)
    shrink_rates(r, d, new_rate_noise_state(), 3.0, 30.0, whole)
    st = new_rate_noise_state()
    one = np.empty((1, 3))
    steps = []
    for k in range(n):
        shrink_rates(r[k:k + 1], d[k:k + 1], st, 3.0, 30.0, one)
        steps.append(one[0].copy())
    assert np.array_equal(np.array(steps), whole)
    later = r.copy()
    later[300:] += 1.0
    changed = np.empty_like(r)
    shrink_rates(later, d, new_rate_noise_state(), 3.0, 30.0, changed)
    assert np.array_equal(changed[:300], whole[:300])


#: the lag term with the rates of the interval before the sample's own (no shared attitude
#: error with the residual; the default until 2026-12-21)
BEFORE = {"lag_rate_delay_samples": 1}


@pytest.mark.parametrize("delay_s", [0.03, 0.08])
def test_lag_state_recovers_a_delay_on_noisy_attitude(textbook, delay_s):
    rec = delayed_magnetometer(textbook, delay_s)
    f = estimate(rec, EstimateOptions(config=FilterConfig(**BEFORE))).frame
    lag, sig = f["lag_s"].iloc[-1], f["lag_s_sigma"].iloc[-1]
    assert abs(lag - delay_s) < max(4.0 * sig, 0.05 * delay_s), (lag, sig)
    # without the shrinkage the same flight reads the delay attenuated (errors in variables)
    off = estimate(rec, EstimateOptions(config=FilterConfig(lag_rate_shrink_sigmas=0.0,
                                                            **BEFORE)))
    assert off.frame["lag_s"].iloc[-1] < 0.85 * delay_s


#: the physically exact lag term (the sample's own interval, through the sensor's response;
#: the defaults since 2026-12-21, spelled out so the test keeps its meaning)
EXACT = {"lag_rate_delay_samples": 0, "lag_response_share": 0.75}


@pytest.mark.parametrize("delay_s", [0.03, 0.08])
def test_exact_lag_term_recovers_a_delay(textbook, delay_s):
    """With the rates of the sample's own interval, which share its attitude error with the
    residual, a pull of a few ms towards dt/2 remains after the shrinkage (measured +2 ms at
    30 ms, +4 ms at 80 ms on this flight)."""
    rec = delayed_magnetometer(textbook, delay_s)
    f = estimate(rec, EstimateOptions(config=FilterConfig(**EXACT))).frame
    lag, sig = f["lag_s"].iloc[-1], f["lag_s_sigma"].iloc[-1]
    assert abs(lag - delay_s) < max(4.0 * sig, 0.08 * delay_s), (lag, sig)


def test_saved_state_keeps_the_rate_noise(textbook):
    inp = prepare_inputs(textbook)
    eng = Engine(FilterConfig())
    st = eng.initial_state(inp)
    eng.run_into(st, inp, 0, 600)
    assert st.rate_noise[:, 2].min() > 100  # samples seen on both axes
    back = type(st).from_dict(st.to_dict())
    assert np.array_equal(back.rate_noise, st.rate_noise)
    old = st.to_dict()
    del old["rate_noise"]  # a state saved before the shrinkage loads with a fresh estimate
    assert np.array_equal(type(st).from_dict(old).rate_noise, new_rate_noise_state())


# ----------------------------------------------------------------------------- response
def _lagged_flight(tau_s: float):
    """seed-paper with ideal sensors, no map and a near-perfect attitude, only a sensor lag."""
    from magheading.scenario import idealized, scenario_from_dict

    ideal = idealized("seed-paper")
    d = ideal.spec.model_dump(mode="python")
    d["anomaly"] = {"kind": "none"}
    d["ins"] = {**d["ins"], "attitude_noise_deg": 1e-6}
    d["fluxgate"] = {**d["fluxgate"], "lag_tau_s": tau_s}
    return simulate(scenario_from_dict(d, source=ideal.source), seed=3, minutes=8)


@pytest.fixture(scope="module")
def lagged():
    return _lagged_flight(0.1)


def _true_state_residual(rec, rates: np.ndarray, tau_s: float) -> np.ndarray:
    from magheading.estimation.models import measurement_model
    from magheading.record import COEFF_NAMES

    inp = prepare_inputs(rec)
    n = len(inp)
    x = np.zeros(16)
    h, H, J = np.zeros(3), np.zeros((3, 16)), np.zeros((3, 2))
    psi = np.radians(rec.column("true_heading_mag_deg"))
    inc = np.radians(rec.column("true_inclination_deg"))
    tot = rec.column("true_field_nT")
    coef = np.column_stack([rec.column(f"true_{c}") for c in COEFF_NAMES])
    pqr = np.column_stack([rec.column(f"true_{c}_nT") for c in "PQR"])
    res = np.empty((n, 3))
    for k in range(n):
        x[0], x[1], x[2], x[3:12], x[12:15], x[15] = psi[k], inc[k], tot[k], coef[k], pqr[k], tau_s
        measurement_model(x, inp.pitch_rad[k], inp.roll_rad[k], rates[k, 0], rates[k, 1],
                          rates[k, 2], -1, 15, -1, h, H, J)
        res[k] = inp.mag_nT[k] - h
    return res


def test_response_makes_the_lag_term_exact_at_roll_ins(lagged):
    """With the true state and lag, the first-order expansion leaves hundreds of nT at every
    roll-in (the roll rate jumps within a sample, the sensor follows over τ); through the
    response the residual is the white noise (10 nT)."""
    tau = float(lagged.meta["generator"]["fluxgate"]["lag_tau_s"])
    inp = prepare_inputs(lagged)
    t = inp.time_s
    turns = (t > 15) & (t < 120)
    raw = _true_state_residual(lagged, inp.rates_rad_s, tau)
    eff = np.array(inp.rates_rad_s, copy=True)
    st = new_lag_response_state()
    for k in range(len(eff)):
        lag_response_step(st[0], eff[k], float(inp.dt_s[k]), tau, 1.0)
    done = _true_state_residual(lagged, eff, tau)
    rms_raw = np.sqrt(np.mean(raw[turns] ** 2, axis=0))
    rms_done = np.sqrt(np.mean(done[turns] ** 2, axis=0))
    assert rms_raw.max() > 2.5 * 10.0, rms_raw
    assert rms_done.max() < 1.6 * 10.0, rms_done


def test_saved_state_keeps_the_lag_response(textbook):
    inp = prepare_inputs(textbook)
    eng = Engine(FilterConfig())
    st = eng.initial_state(inp)
    eng.run_into(st, inp, 0, 400)
    st.lag_response[:] = [[0.01, -0.02], [0.03, 0.04]]
    back = type(st).from_dict(st.to_dict())
    assert np.array_equal(back.lag_response, st.lag_response)
    old = st.to_dict()
    del old["lag_response"]  # a state saved before the response loads with a fresh one
    assert np.array_equal(type(st).from_dict(old).lag_response, new_lag_response_state())


def test_response_step_limits():
    st = new_lag_response_state()
    r = np.array([0.1, 0.2, -0.3])
    lag_response_step(st[0], r, 0.1, 0.0, 0.75)  # no lag: unchanged
    assert np.array_equal(r, [0.1, 0.2, -0.3])
    st = new_lag_response_state()
    r = np.array([0.1, 0.2, -0.3])
    lag_response_step(st[0], r, 0.1, 0.1, 1.0)  # a step of the rate: 1 − e⁻¹ of it at once
    assert r[0] == 0.1
    assert r[1:] == pytest.approx(np.array([0.2, -0.3]) * (1 - np.exp(-1.0)))
    with pytest.raises(ValueError, match="lag_response_share"):
        FilterConfig(lag_response_share=1.5)
    with pytest.raises(ValueError, match="lag_rate_delay_samples"):
        FilterConfig(lag_rate_delay_samples=2)
