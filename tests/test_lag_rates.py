"""The lag/delay state on noisy attitude: the rate regressor is shrunk by its measured noise.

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
from magheading.estimation.rates import new_rate_noise_state, shrink_rates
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


@pytest.mark.parametrize("delay_s", [0.03, 0.08])
def test_lag_state_recovers_a_delay_on_noisy_attitude(textbook, delay_s):
    rec = delayed_magnetometer(textbook, delay_s)
    f = estimate(rec).frame
    lag, sig = f["lag_s"].iloc[-1], f["lag_s_sigma"].iloc[-1]
    assert abs(lag - delay_s) < max(4.0 * sig, 0.05 * delay_s), (lag, sig)
    # without the shrinkage the same flight reads the delay attenuated (errors in variables)
    off = estimate(rec, EstimateOptions(config=FilterConfig(lag_rate_shrink_sigmas=0.0)))
    assert off.frame["lag_s"].iloc[-1] < 0.85 * delay_s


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
