"""The full payload-release study against the issue 4 acceptance (slow: ~1 min per run)."""

from __future__ import annotations

import pytest
from scipy.stats import poisson

from magheading.analysis.release_study import ReleaseStudyConfig, run_release_study

RUNS = 6


@pytest.fixture(scope="module")
def table():
    return run_release_study(ReleaseStudyConfig(runs=RUNS, master_seed=4242))["table"]


@pytest.mark.slow
def test_switching_meets_acceptance(table):
    sw, oracle, plain = table["switching"], table["known-time"], table["none"]
    assert sw["detected"] == RUNS
    assert sw["delay_median_s"] <= 2.0
    assert sw["rmse_after_0_60_deg"] <= 1.2 * oracle["rmse_after_0_60_deg"]
    assert sw["rmse_steady_deg"] <= 1.1 * plain["rmse_steady_deg"]
    # ≤ 1 false alarm per 10 flight-hours: reject if the count would be improbable (p < 1 %)
    # at exactly that rate over the flown hours
    rate_limit = 0.1 * sw["flight_hours"]
    assert poisson.sf(sw["false_alarms"] - 1, rate_limit) > 0.01, sw["false_alarms"]


@pytest.mark.slow
def test_plain_filter_misses_what_the_study_measures(table):
    # the study can fail: without change handling the error after the change is larger than
    # the 1.2 x oracle the switching filter must meet, so that acceptance says something
    # (measured 2026-12-21: 1.81 deg against the oracle's 1.28, 1.41 times; it was above 5
    # times before the plain filter's adaptive noise and load-step test absorbed part of a
    # release)
    assert table["none"]["rmse_after_0_60_deg"] > 1.3 * table["known-time"]["rmse_after_0_60_deg"]
