"""Fault injection, input cleaning and filter health (issue 7).

Quick checks run in ``make test``; the full suite (every fault through the robust estimator,
bounds and reporting) carries the ``faults`` marker (``make faults``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.stats import chi2

from magheading import faults as F
from magheading.estimation.api import EstimateOptions, EstimatorKind
from magheading.record import RecordError
from magheading.robust import (
    CleanConfig,
    DataFault,
    clean_record,
    covariance_healthy,
    estimate_robust,
    nis_run_test,
)
from magheading.scenario import load_scenario, simulate

EKF = EstimateOptions(kind=EstimatorKind.EKF)
DEFAULT = EstimateOptions()  # the anchored filter


@pytest.fixture(scope="module")
def flight():
    # the fault machinery is tested on the ideal-sensor flight (issue 12: seed-paper is realistic)
    return simulate(load_scenario("textbook"), seed=11, minutes=4)


def test_clean_record_flags_nothing_on_a_clean_flight(flight):
    cleaned, rep = clean_record(flight)
    assert len(cleaned) == len(flight)
    bad = {k for k in rep.counts if k not in ("irregular_rate",)}
    assert not bad, rep.lines()
    np.testing.assert_array_equal(rep.row_map, np.arange(len(flight)))


def test_duplicates_and_out_of_order_rows_are_dropped_and_mapped(flight):
    log = F.inject_duplicate_time(flight, np.random.default_rng(0), count=4)
    df = log.table()
    df.loc[500, "time_s"] = df.loc[400, "time_s"]  # one row out of order
    cleaned, rep = clean_record(df)
    assert np.all(np.diff(cleaned.time_s) > 0)
    np.testing.assert_array_equal(rep.rows_of(DataFault.DUPLICATE_TIME),
                                  sorted(log.faults[0].rows))
    np.testing.assert_array_equal(rep.rows_of(DataFault.OUT_OF_ORDER), [500])
    # every dropped row receives the estimate of the kept row just before it
    for r in log.faults[0].rows:
        assert cleaned.time_s[rep.row_map[r]] == df["time_s"][r]


def test_clock_reset_is_rebased_not_dropped(flight):
    log = F.inject_time_jump(flight, at_s=100.0, offset_s=-70.0)
    cleaned, rep = clean_record(log.table())
    # causal: the reset is declared at the reset_min_samples-th row below the last kept time;
    # the rows before the declaration were dropped as out of order when they came
    m = CleanConfig().reset_min_samples
    row = log.faults[0].rows[0]
    assert len(cleaned) == len(flight) - (m - 1)
    assert rep.rows_of(DataFault.OUT_OF_ORDER).tolist() == list(range(row, row + m - 1))
    dt = np.diff(cleaned.time_s)
    assert np.all(dt > 0) and np.allclose(dt, np.median(dt), rtol=1e-6, atol=1e-6)
    assert rep.rows_of(DataFault.TIME_RESET).tolist() == [row + m - 1]
    assert any(k is DataFault.TIME_RESET for _, k in rep.boundaries)


@pytest.mark.parametrize("kind", ["stuck", "saturation", "frozen", "missing"])
def test_sensor_faults_are_found_where_injected(flight, kind):
    rng = np.random.default_rng(1)
    if kind == "stuck":
        log, want = F.inject_stuck_axis(flight, 120.0, 20.0, axis=0), DataFault.STUCK_AXIS
    elif kind == "saturation":
        lim = float(np.percentile(np.abs(flight.data["mag_z_nT"]), 92))
        log, want = F.inject_saturation(flight, lim), DataFault.SATURATION
    elif kind == "frozen":
        log, want = F.inject_frozen_attitude(flight, 120.0, 10.0), DataFault.FROZEN_ATTITUDE
    else:
        log, want = F.inject_missing(flight, 120.0, 10.0), DataFault.MISSING_MAG
    del rng
    cleaned, rep = clean_record(log.table())
    injected = set(log.faults[0].rows)
    found = set(rep.rows_of(want).tolist())
    # causal: a held value is flagged from the row where it has been held long enough to be
    # recognised (3 s stuck, 2 s frozen, 3 rows at a rail, at 10 Hz); only those first rows of
    # each injected run may be missed, nothing else
    delay = {"stuck": 30, "saturation": 2, "frozen": 20, "missing": 0}[kind]
    starts = _runs_starts(injected)
    missed = injected - found
    assert all(r - max(s for s in starts if s <= r) < delay for r in missed), sorted(missed)
    assert len(found - injected) <= 2
    assert not np.isfinite(cleaned.mag_nT[sorted(found)]).any()


def _runs_starts(rows: set[int]) -> list[int]:
    s = sorted(rows)
    return [r for i, r in enumerate(s) if i == 0 or s[i - 1] != r - 1]


def test_spikes_are_counted_but_kept(flight):
    log = F.inject_spikes(flight, np.random.default_rng(2), count=8)
    cleaned, rep = clean_record(log.table())
    assert set(rep.rows_of(DataFault.SPIKE).tolist()) == set(log.faults[0].rows)
    assert np.isfinite(cleaned.mag_nT[list(log.faults[0].rows)]).all()


def test_structural_problems_raise_record_error(flight):
    for name, df in F.bad_inputs(flight):
        with pytest.raises(RecordError) as info:
            estimate_robust(df, EKF)
        assert len(str(info.value)) > 10, name


def test_nis_run_test_band():
    rng = np.random.default_rng(3)
    n = 3000
    t = np.arange(n) * 0.1
    nis = chi2.rvs(3, size=n, random_state=rng)
    use = np.ones(n, bool)
    assert nis_run_test(nis, t, use, gate=28.0) is None
    bad = nis.copy()
    bad[1800:] *= 20.0
    hit = nis_run_test(bad, t, use, gate=28.0)
    assert hit is not None and 1800 <= hit.first_row <= 1900
    # declared causally: at the end of the second failing 10 s window, never before its data
    assert hit.declared_row == hit.first_row + 199
    # a window where most measurements are gated fails even when its NIS mean is low
    gated = np.zeros(n, bool)
    gated[2000:2300] = True
    hit2 = nis_run_test(nis, t, use, gate=28.0, gated=gated)
    assert hit2 is not None and hit2.first_row == 2000 and hit2.declared_row == 2199
    # isolated huge values (spikes) are clipped at the gate and do not trigger it
    spiky = nis.copy()
    spiky[::97] = 1e6
    assert nis_run_test(spiky, t, use, gate=28.0) is None


def test_covariance_health():
    rng = np.random.default_rng(4)
    a = rng.standard_normal((6, 6))
    P = a @ a.T + 1e-3 * np.eye(6)
    assert covariance_healthy(P)[0]
    Q = P.copy()
    Q[0, 1] += 1e-3 * P[0, 0]
    assert not covariance_healthy(Q)[0]
    w, v = np.linalg.eigh(P)
    w[0] = -1e-2
    assert not covariance_healthy((v * w) @ v.T)[0]
    Q = P.copy()
    Q[2, 2] = np.nan
    assert not covariance_healthy(Q)[0]


def test_one_row_per_input_sample_and_fault_column(flight):
    log = F.inject(flight, [("dropout", {"start_s": 100.0, "duration_s": 10.0}),
                            ("duplicate_time", {"count": 3})], np.random.default_rng(5))
    frame, rep = estimate_robust(log.table(), DEFAULT)
    assert len(frame) == len(log.data)
    np.testing.assert_array_equal(frame["input_time_s"], log.data["time_s"])
    dups = list(log.faults[-1].rows)
    assert all("duplicate_time" in frame["fault"][r] for r in dups)
    assert rep.restarts and rep.restarts[0].reason is DataFault.GAP
    assert np.isfinite(frame["heading_mag_deg"]).all()


@pytest.mark.faults
def test_fault_suite(flight):
    rows = F.run_suite(flight, np.random.default_rng(6), DEFAULT)
    assert len(rows) == len(F.SUITE)
    for r in rows:
        assert r.survived, (r.name, r.message)
        assert r.one_row_per_sample, r.name
        assert r.reported, r.name
        assert r.max_error_after_deg <= r.bound_deg, (r.name, r.max_error_after_deg)
        assert r.recovery_s <= r.recovery_limit_s, (r.name, r.recovery_s)
        assert r.passed, r.name


@pytest.mark.faults
def test_carrier_step_triggers_divergence_restart(flight):
    log = F.inject_carrier_step(flight, 150.0, [3000.0, -2000.0, 1000.0])
    frame, rep = estimate_robust(log.table(), DEFAULT)
    div = [r for r in rep.restarts if r.reason is DataFault.DIVERGENCE]
    # the anchored filter takes 20 gated samples, then re-anchors and partly absorbs the step,
    # so the NIS run test (two 10-s windows) fails later than with the plain EKF, and it is
    # declared (causally) at the end of its confirming window: within 55 s of the step
    hit = [r.time_s for r in div if 150.0 <= r.time_s <= 205.0]
    assert hit, rep.lines()
    err = np.abs(F.heading_error_deg(log, frame))
    t = log.original_time_s
    assert np.nanmax(err[t > hit[0] + 20.0]) < 3.0


@pytest.mark.faults
def test_bad_inputs_all_rejected(flight):
    out = F.try_bad_inputs(flight, EKF)
    assert all(ok for _, ok, _ in out), [o for o in out if not o[1]]


def test_faulty_log_record_roundtrip(flight):
    log = F.inject_spikes(flight, np.random.default_rng(7), count=3)
    rec = log.record()
    assert isinstance(rec.data, pd.DataFrame) and "_orig_time_s" not in rec.data
    with pytest.raises(RecordError):
        F.inject_time_jump(flight, 100.0, -50.0).record()
