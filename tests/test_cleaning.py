"""Input cleaning (magheading.cleaning): the cases the robust path must handle beyond the fault
suite — NaN attitude at the ends of a log, NaN heading rate / INS yaw, infinite values, constant
runs that open the log, dead axes, and naming the problem when no row is usable."""

from __future__ import annotations

import numpy as np
import pytest

from magheading import cleaning, robust
from magheading.cleaning import DataFault, FaultReport, clean_record
from magheading.estimation.api import EstimateOptions, EstimatorKind
from magheading.record import RecordError
from magheading.robust import estimate_robust
from magheading.scenario import load_scenario, simulate


@pytest.fixture(scope="module")
def flight():
    return simulate(load_scenario("seed-paper"), seed=11, minutes=4)


def _err_deg(df, frame) -> np.ndarray:
    truth = df["true_heading_mag_deg"].to_numpy(float)
    return (frame["heading_mag_deg"].to_numpy(float) - truth + 180.0) % 360.0 - 180.0


def test_robust_module_re_exports_the_cleaning_names():
    for name in ("DataFault", "CleanConfig", "FaultEvent", "FaultReport", "clean_record"):
        assert getattr(robust, name) is getattr(cleaning, name)


@pytest.mark.parametrize("kind", [EstimatorKind.ANCHORED, EstimatorKind.EKF])
def test_leading_nan_attitude_starts_at_the_first_usable_row(flight, kind):
    df = flight.data.copy()
    k = 80  # 8 s without pitch/roll, as a BROAD trial before the optical markers are found
    df.loc[: k - 1, ["pitch_deg", "roll_deg"]] = np.nan
    frame, rep = estimate_robust(df, EstimateOptions(kind=kind))
    assert len(frame) == len(df)
    np.testing.assert_array_equal(frame["input_time_s"], df["time_s"])
    np.testing.assert_array_equal(rep.rows_of(DataFault.MISSING_ATTITUDE), np.arange(k))
    assert all("missing_attitude" in f for f in frame["fault"][:k])
    assert not any("missing_attitude" in f for f in frame["fault"][k:])
    assert not frame["used"][:k].any() and frame["used"][k:].all()
    assert rep.first_usable == k
    # the estimate starts at row k (no estimate before it, no restart)
    assert (frame["segment"][:k] == -1).all() and (frame["segment"][k:] == 0).all()
    assert not np.isfinite(frame["heading_mag_deg"][:k]).any()
    assert np.isfinite(frame["heading_mag_deg"][k:]).all()
    assert not rep.restarts
    assert np.nanmax(np.abs(_err_deg(df, frame)[df["time_s"] > 150.0])) < 3.0


def test_trailing_nan_attitude_is_prediction_only(flight):
    df = flight.data.copy()
    n = len(df)
    df.loc[n - 60:, "roll_deg"] = np.nan
    frame, rep = estimate_robust(df)
    assert len(frame) == n
    np.testing.assert_array_equal(rep.rows_of(DataFault.MISSING_ATTITUDE), np.arange(n - 60, n))
    assert not frame["used"][n - 60:].any()
    assert np.isfinite(frame["heading_mag_deg"]).all()
    assert np.nanmax(np.abs(_err_deg(df, frame)[n - 60:])) < 3.0


def test_rows_without_magnetometer_and_attitude_are_flagged_with_both(flight):
    df = flight.data.copy()
    df.loc[1000:1019, ["pitch_deg", "roll_deg"]] = np.nan
    df.loc[1010:1029, "mag_x_nT"] = np.nan
    cleaned, rep = clean_record(df)
    np.testing.assert_array_equal(rep.rows_of(DataFault.MISSING_ATTITUDE), np.arange(1000, 1020))
    np.testing.assert_array_equal(rep.rows_of(DataFault.MISSING_MAG), np.arange(1010, 1030))
    assert not np.isfinite(cleaned.mag_nT[1000:1030]).any()
    assert not rep.usable[1000:1030].any() and rep.usable[1030:].all()


def test_infinite_values_are_missing_samples_not_unit_errors(flight):
    df = flight.data.copy()
    df.loc[500, "pitch_deg"] = np.inf  # would read as "pitch_deg outside [-90, 90]"
    df.loc[600, "mag_y_nT"] = -np.inf
    df.loc[700, "yaw_rate_dps"] = np.inf
    cleaned, rep = clean_record(df)
    assert rep.rows_of(DataFault.MISSING_ATTITUDE).tolist() == [500]
    assert rep.rows_of(DataFault.MISSING_MAG).tolist() == [600]
    assert rep.rows_of(DataFault.MISSING_RATE).tolist() == [700]
    assert np.isfinite(cleaned.column("yaw_rate_dps")).all()
    assert not np.isfinite(cleaned.mag_nT[[500, 600]]).any()


@pytest.mark.parametrize("with_ins_yaw", [True, False])
def test_nan_heading_rate_is_filled_and_flagged(flight, with_ins_yaw):
    df = flight.data.copy() if with_ins_yaw else flight.data.drop(columns=["ins_yaw_deg"])
    rows = np.arange(1000, 1030)  # 3 s of a turn
    df.loc[rows, "yaw_rate_dps"] = np.nan
    cleaned, rep = clean_record(df)
    np.testing.assert_array_equal(rep.rows_of(DataFault.MISSING_RATE), rows)
    rate = cleaned.column("yaw_rate_dps")
    assert np.isfinite(rate).all()
    # the heading change over the hole is kept (0-rate hold would lose it)
    t = cleaned.time_s
    true_turn = np.sum(flight.data["yaw_rate_dps"].to_numpy()[rows] * np.diff(t)[rows - 1])
    filled_turn = np.sum(rate[rows] * np.diff(t)[rows - 1])
    assert abs(true_turn) > 1.0
    assert abs(filled_turn - true_turn) < (0.2 if with_ins_yaw else 0.1 * abs(true_turn) + 0.5)
    action = "ins_yaw_deg increments" if with_ins_yaw else "interpolated"
    assert all(action in e.action for e in rep.events if e.kind is DataFault.MISSING_RATE)
    frame, _ = estimate_robust(df)
    assert all("missing_rate" in frame["fault"][r] for r in rows)
    assert np.nanmax(np.abs(_err_deg(df, frame)[df["time_s"] > 150.0])) < 3.0


def test_nan_heading_rate_at_the_ends_is_held_at_zero(flight):
    df = flight.data.drop(columns=["ins_yaw_deg"])
    df.loc[:9, "yaw_rate_dps"] = np.nan
    df.loc[len(df) - 5:, "yaw_rate_dps"] = np.nan
    cleaned, rep = clean_record(df)
    # row 0's rate is never read (interval before the log): filled, not flagged
    assert rep.rows_of(DataFault.MISSING_RATE).tolist() == [*range(1, 10),
                                                            *range(len(df) - 5, len(df))]
    rate = cleaned.column("yaw_rate_dps")
    assert (rate[:10] == 0.0).all() and (rate[-5:] == 0.0).all()


def test_nan_ins_yaw_as_the_rate_source_is_interpolated(flight):
    df = flight.data.drop(columns=["yaw_rate_dps"])
    rows = np.arange(1000, 1030)
    yaw0 = df["ins_yaw_deg"].to_numpy(float).copy()
    df.loc[rows, "ins_yaw_deg"] = np.nan
    df.loc[:4, "ins_yaw_deg"] = np.nan
    cleaned, rep = clean_record(df)
    np.testing.assert_array_equal(rep.rows_of(DataFault.MISSING_RATE), [*range(5), *rows])
    yaw = cleaned.column("ins_yaw_deg")
    assert np.isfinite(yaw).all()
    np.testing.assert_allclose(yaw[:5], yaw0[5])  # held: rate 0 before the first value
    err = (yaw[rows] - yaw0[rows] + 180.0) % 360.0 - 180.0
    assert np.max(np.abs(err)) < 1.0
    frame, _ = estimate_robust(df)
    assert len(frame) == len(df) and np.isfinite(frame["heading_mag_deg"]).all()


def test_nan_ins_yaw_beside_a_rate_column_is_left_alone(flight):
    df = flight.data.copy()
    df.loc[1000:1009, "ins_yaw_deg"] = np.nan
    cleaned, rep = clean_record(df)
    assert DataFault.MISSING_RATE.value not in rep.counts
    assert not np.isfinite(cleaned.column("ins_yaw_deg")[1000:1010]).any()


@pytest.mark.parametrize("what", ["frozen", "stuck"])
def test_constant_run_opening_the_log_includes_row_0(flight, what):
    df = flight.data.copy()
    k = 60
    if what == "frozen":
        df.loc[: k - 1, ["pitch_deg", "roll_deg"]] = df.loc[0, ["pitch_deg", "roll_deg"]].to_numpy()
        kind = DataFault.FROZEN_ATTITUDE
    else:
        df.loc[: k - 1, "mag_y_nT"] = df.loc[0, "mag_y_nT"]
        kind = DataFault.STUCK_AXIS
    frame, rep = estimate_robust(df)
    np.testing.assert_array_equal(rep.rows_of(kind), np.arange(k))
    assert rep.first_usable == k and not rep.restarts
    assert np.isfinite(frame["heading_mag_deg"][k:]).all()


def test_dead_axis_is_stuck_not_saturated(flight):
    df = flight.data.copy()
    df.loc[1000:1099, "mag_y_nT"] = 0.0
    _, rep = clean_record(df)
    assert DataFault.SATURATION.value not in rep.counts
    stuck = [e for e in rep.events if e.kind is DataFault.STUCK_AXIS]
    # the first sample of a held value may be genuine (it is not flagged)
    assert len(stuck) == 1 and stuck[0].first_row in (1000, 1001) and stuck[0].last_row == 1099
    assert "mag_y_nT" in stuck[0].action


@pytest.mark.parametrize("case, words", [
    ("attitude", ["attitude", "pitch_deg", "roll_deg"]),
    ("pitch", ["attitude", "pitch_deg"]),
    ("magnetometer", ["magnetometer sample missing", "mag_y_nT"]),
    ("dead axis", ["stuck or dead", "mag_z_nT"]),
    ("frozen", ["attitude frozen", "pitch_deg, roll_deg"]),
])
def test_no_usable_row_names_the_problem(flight, case, words):
    df = flight.data.copy()
    if case == "attitude":
        df[["pitch_deg", "roll_deg"]] = np.nan
    elif case == "pitch":
        df["pitch_deg"] = np.nan
    elif case == "magnetometer":
        df["mag_y_nT"] = np.nan
    elif case == "dead axis":
        df["mag_z_nT"] = 0.0
    else:
        df[["pitch_deg", "roll_deg"]] = 1.0
    with pytest.raises(RecordError) as info:
        estimate_robust(df)
    msg = str(info.value)
    assert "no row has both a usable magnetometer sample and attitude" in msg
    for w in words:
        assert w in msg, msg
    if case in ("attitude", "pitch", "frozen"):
        assert "magnetometer sample missing" not in msg


def test_unusable_summary_counts_partial_problems():
    rep = FaultReport(n_input=4, kept_rows=np.arange(4),
                      usable=np.array([False, True, True, True]))
    assert rep.unusable_summary().startswith("1 of 4 rows")
    assert rep.first_usable == 1
