"""Magnetometer–attitude time alignment (issue "Real flights", item 1): the delayed inputs are
the attitude and heading streams evaluated at t − delay, causally from a given row."""

from __future__ import annotations

import numpy as np
import pytest

from magheading.estimation.api import EstimateOptions, Method, estimate
from magheading.estimation.config import FilterConfig
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.timing import delayed_inputs
from magheading.scenario import simulate


@pytest.fixture(scope="module")
def inputs():
    return prepare_inputs(simulate("textbook", seed=4, minutes=2))


def test_delayed_inputs_interpolate_the_attitude_and_the_integrated_heading(inputs):
    d = 0.037  # not a multiple of the 0.1-s step
    out = delayed_inputs(inputs, d)
    t = inputs.time_s
    np.testing.assert_allclose(out.pitch_rad[5:], np.interp(t - d, t, inputs.pitch_rad)[5:])
    np.testing.assert_allclose(out.roll_rad[5:], np.interp(t - d, t, inputs.roll_rad)[5:])
    # the integrated heading of the delayed input is the original one at t − d
    step = lambda r: np.cumsum(np.r_[0.0, r[1:, 0] * inputs.dt_s[1:]])  # noqa: E731
    cum, cum_d = step(inputs.rates_rad_s), step(out.rates_rad_s)
    np.testing.assert_allclose(cum_d[5:] - cum_d[5], (np.interp(t - d, t, cum) - np.interp(
        t[5] - d, t, cum))[5:], atol=1e-12)
    # the magnetometer and the known declination increments are not touched
    np.testing.assert_array_equal(out.mag_nT, inputs.mag_nT)
    np.testing.assert_array_equal(out.increments, inputs.increments)


def test_delay_applied_from_a_row_leaves_earlier_rows_alone(inputs):
    k = 700
    out = delayed_inputs(inputs, 0.05, from_row=k)
    np.testing.assert_array_equal(out.pitch_rad[:k], inputs.pitch_rad[:k])
    np.testing.assert_array_equal(out.rates_rad_s[:k], inputs.rates_rad_s[:k])
    assert not np.array_equal(out.pitch_rad[k:], inputs.pitch_rad[k:])
    # the heading stays continuous across the joint: one interval carries the shift
    cum = np.cumsum(np.r_[0.0, inputs.rates_rad_s[1:, 0] * inputs.dt_s[1:]])
    cum_d = np.cumsum(np.r_[0.0, out.rates_rad_s[1:, 0] * out.dt_s[1:]])
    t = inputs.time_s
    assert cum_d[k] == pytest.approx(np.interp(t[k] - 0.05, t, cum), abs=1e-12)


def test_a_given_delay_is_reported_and_refused_where_it_does_not_apply(inputs):
    rec = simulate("textbook", seed=4, minutes=2.5)
    out = estimate(rec, EstimateOptions(config=FilterConfig(mag_delay_s=0.02)))
    assert out.summary["delay_s"] == pytest.approx(0.02) and out.summary["delay_source"] == "given"
    with pytest.raises(ValueError, match="--delay-s"):
        EstimateOptions(kind=Method.BATCH, config=FilterConfig(mag_delay_s=0.02))
    with pytest.raises(ValueError, match="units"):
        FilterConfig(mag_delay_s=100.0)
