"""Input cleaning (magheading.cleaning): the cases the robust path must handle beyond the fault
suite — NaN attitude at the ends of a log, NaN heading rate / INS yaw, infinite values, constant
runs that open the log, dead axes, naming the problem when no row is usable — and causality:
cleaning a log cut after row n gives rows 0 … n-1 exactly what cleaning the whole log gives."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from magheading import cleaning, robust
from magheading import faults as F
from magheading.cleaning import CleanConfig, DataFault, FaultReport, clean_record
from magheading.estimation.api import EstimateOptions, EstimatorKind
from magheading.record import RecordError
from magheading.robust import estimate_robust
from magheading.scenario import load_scenario, simulate


@pytest.fixture(scope="module")
def flight():
    # input cleaning is tested on the ideal-sensor flight (issue 12: seed-paper is realistic)
    return simulate(load_scenario("textbook"), seed=11, minutes=4)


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
    # most of the heading change over the hole is kept (a 0-rate fill would lose it): from the
    # INS yaw increments, else by holding the last rate (causal: nothing after a row is read)
    t = cleaned.time_s
    true_turn = np.sum(flight.data["yaw_rate_dps"].to_numpy()[rows] * np.diff(t)[rows - 1])
    filled_turn = np.sum(rate[rows] * np.diff(t)[rows - 1])
    assert abs(true_turn) > 1.0
    assert abs(filled_turn - true_turn) < (0.2 if with_ins_yaw else 0.1 * abs(true_turn) + 0.5)
    action = "ins_yaw_deg increments" if with_ins_yaw else "held at its last value"
    assert all(action in e.action for e in rep.events if e.kind is DataFault.MISSING_RATE)
    frame, _ = estimate_robust(df)
    assert all("missing_rate" in frame["fault"][r] for r in rows)
    assert np.nanmax(np.abs(_err_deg(df, frame)[df["time_s"] > 150.0])) < 3.0


def test_nan_heading_rate_at_the_ends(flight):
    df = flight.data.drop(columns=["ins_yaw_deg"])
    df.loc[:9, "yaw_rate_dps"] = np.nan
    df.loc[len(df) - 5:, "yaw_rate_dps"] = np.nan
    cleaned, rep = clean_record(df)
    # row 0's rate is never read (interval before the log): filled, not flagged
    assert rep.rows_of(DataFault.MISSING_RATE).tolist() == [*range(1, 10),
                                                            *range(len(df) - 5, len(df))]
    rate = cleaned.column("yaw_rate_dps")
    # 0 before any rate; at the end the last rate is held (the log's end is not known there)
    assert (rate[:10] == 0.0).all()
    assert rate[-6] != 0.0 and (rate[-5:] == rate[-6]).all()


def test_nan_ins_yaw_as_the_rate_source_is_held_and_caught_up(flight):
    df = flight.data.drop(columns=["yaw_rate_dps"])
    rows = np.arange(1000, 1030)
    yaw0 = df["ins_yaw_deg"].to_numpy(float).copy()
    df.loc[rows, "ins_yaw_deg"] = np.nan
    df.loc[:4, "ins_yaw_deg"] = np.nan
    cleaned, rep = clean_record(df)
    np.testing.assert_array_equal(rep.rows_of(DataFault.MISSING_RATE), [*range(5), *rows])
    yaw = cleaned.column("ins_yaw_deg")
    assert np.isfinite(yaw).all()
    np.testing.assert_allclose(yaw[:5], yaw0[5])  # held: increments of 0 up to the first value
    # the hole holds the last value (rate 0); the first value after it carries the whole turn
    np.testing.assert_array_equal(yaw[rows], yaw0[rows[0] - 1])
    np.testing.assert_array_equal(yaw[rows[-1] + 1:], yaw0[rows[-1] + 1:])
    turn = (yaw0[rows[-1] + 1] - yaw0[rows[0] - 1] + 180.0) % 360.0 - 180.0
    assert abs(turn) > 1.0
    inc = (np.diff(yaw[rows[0] - 1: rows[-1] + 2]) + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(inc[:-1], 0.0)
    np.testing.assert_allclose(inc[-1], turn)
    frame, _ = estimate_robust(df)
    assert len(frame) == len(df) and np.isfinite(frame["heading_mag_deg"]).all()


def test_nan_ins_yaw_beside_a_rate_column_is_left_alone(flight):
    df = flight.data.copy()
    df.loc[1000:1009, "ins_yaw_deg"] = np.nan
    cleaned, rep = clean_record(df)
    assert DataFault.MISSING_RATE.value not in rep.counts
    assert not np.isfinite(cleaned.column("ins_yaw_deg")[1000:1010]).any()


@pytest.mark.parametrize("what", ["frozen", "stuck"])
def test_constant_run_opening_the_log_is_flagged_once_recognised(flight, what):
    df = flight.data.copy()
    k = 60
    if what == "frozen":
        df.loc[: k - 1, ["pitch_deg", "roll_deg"]] = df.loc[0, ["pitch_deg", "roll_deg"]].to_numpy()
        kind, first = DataFault.FROZEN_ATTITUDE, 20  # held 2 s (21 rows at 10 Hz)
    else:
        df.loc[: k - 1, "mag_y_nT"] = df.loc[0, "mag_y_nT"]
        kind, first = DataFault.STUCK_AXIS, 30  # held 3 s
    frame, rep = estimate_robust(df)
    # causal: at row 0 nothing shows that the value will stay; the rows before the recognition
    # are used as they came
    np.testing.assert_array_equal(rep.rows_of(kind), np.arange(first, k))
    assert rep.first_usable == 0 and rep.usable[:first].all() and rep.usable[k:].all()
    assert np.isfinite(frame["heading_mag_deg"]).all()


def test_dead_axis_is_stuck_not_saturated(flight):
    df = flight.data.copy()
    df.loc[1000:1099, "mag_y_nT"] = 0.0
    _, rep = clean_record(df)
    assert DataFault.SATURATION.value not in rep.counts
    stuck = [e for e in rep.events if e.kind is DataFault.STUCK_AXIS]
    # flagged from the row where the value has been held 3 s (31 rows) to the end of the hold
    assert len(stuck) == 1 and stuck[0].first_row == 1030 and stuck[0].last_row == 1099
    assert "mag_y_nT" in stuck[0].action


@pytest.mark.parametrize("case, words", [
    ("attitude", ["attitude", "pitch_deg", "roll_deg"]),
    ("pitch", ["attitude", "pitch_deg"]),
    ("magnetometer", ["magnetometer sample missing", "mag_y_nT"]),
])
def test_no_usable_row_names_the_problem(flight, case, words):
    df = flight.data.copy()
    if case == "attitude":
        df[["pitch_deg", "roll_deg"]] = np.nan
    elif case == "pitch":
        df["pitch_deg"] = np.nan
    else:
        df["mag_y_nT"] = np.nan
    with pytest.raises(RecordError) as info:
        estimate_robust(df)
    msg = str(info.value)
    assert "no row has both a usable magnetometer sample and attitude" in msg
    for w in words:
        assert w in msg, msg
    if case in ("attitude", "pitch"):
        assert "magnetometer sample missing" not in msg


@pytest.mark.parametrize("case, words", [
    ("dead axis", ["stuck or dead", "one value in every row of mag_z_nT"]),
    ("frozen", ["attitude frozen", "one value in every row of pitch_deg, roll_deg"]),
])
def test_a_log_held_from_its_first_row_is_flagged_once_recognised(flight, case, words):
    # a dead axis or a frozen INS from the first row on: the first rows cannot be told from a
    # good start (causal), the rest is flagged, and the report names the constant columns
    df = flight.data.copy()
    if case == "dead axis":
        df["mag_z_nT"] = 0.0
        kind, first = DataFault.STUCK_AXIS, 30
    else:
        df[["pitch_deg", "roll_deg"]] = 1.0
        kind, first = DataFault.FROZEN_ATTITUDE, 20
    _, rep = clean_record(df)
    np.testing.assert_array_equal(rep.rows_of(kind), np.arange(first, len(df)))
    assert rep.usable[:first].all() and not rep.usable[first:].any()
    msg = rep.unusable_summary()
    for w in words:
        assert w in msg, msg


def test_unusable_summary_counts_partial_problems():
    rep = FaultReport(n_input=4, kept_rows=np.arange(4),
                      usable=np.array([False, True, True, True]))
    assert rep.unusable_summary().startswith("1 of 4 rows")
    assert rep.first_usable == 1


# --- causality: rows before n are cleaned the same whether or not the log goes on after n -------

def _before(df, n: int, config: CleanConfig | None = None) -> dict:
    """What cleaning decides for input rows < n (flags, row map, kept rows and their cleaned
    values, usable, restart boundaries)."""
    cleaned, rep = clean_record(df, config)
    labels = [set() for _ in range(n)]
    for e in rep.events:
        for r in range(e.first_row, min(e.last_row, n - 1) + 1):
            labels[r].add(e.kind)
    sel = rep.kept_rows < n
    m = int(sel.sum())
    return {"labels": labels, "row_map": rep.row_map[:n], "kept": rep.kept_rows[sel],
            "data": cleaned.data.iloc[:m].reset_index(drop=True), "usable": rep.usable[:m],
            "boundaries": [b for b in rep.boundaries if b[0] < m]}


def assert_causal(df, cuts, config: CleanConfig | None = None) -> None:
    """Cleaning the log cut after each row n of ``cuts`` gives rows < n what the whole log
    gives them, exactly."""
    df = df.reset_index(drop=True)
    full = {n: _before(df, n, config) for n in cuts}
    for n in cuts:
        part = _before(df.iloc[:n].copy(), n, config)
        for key in ("row_map", "kept", "usable"):
            np.testing.assert_array_equal(part[key], full[n][key], err_msg=f"{key}, n={n}")
        assert part["labels"] == full[n]["labels"], n
        assert part["boundaries"] == full[n]["boundaries"], n
        pd.testing.assert_frame_equal(part["data"], full[n]["data"], check_exact=True)


def _around(rows, first_flag: int | None = None) -> list[int]:
    """Cuts before, inside and after a fault (and around the row where it is recognised)."""
    a, b = int(min(rows)), int(max(rows))
    cuts = {a, a + 1, a + 2, (a + b) // 2, b, b + 1, b + 2, b + 5}
    if first_flag is not None:
        cuts |= {first_flag - 1, first_flag, first_flag + 1, first_flag + 2}
    return sorted(cuts)


def test_frozen_attitude_is_flagged_causally(flight):
    log = F.inject_frozen_attitude(flight, 120.0, 10.0)
    rows = np.asarray(log.faults[0].rows)
    df = log.table()
    _, rep = clean_record(df)
    # recognised once pitch and roll have been held 2 s (21 rows), flagged to the freeze's end,
    # and the estimator restarts right after it
    np.testing.assert_array_equal(rep.rows_of(DataFault.FROZEN_ATTITUDE),
                                  np.arange(rows[0] + 20, rows[-1] + 1))
    assert (int(rows[-1]) + 1, DataFault.FROZEN_ATTITUDE) in rep.boundaries
    assert_causal(df, _around(rows, int(rows[0]) + 20))


@pytest.mark.parametrize("glitch", [False, True])
def test_stuck_axis_is_flagged_causally(flight, glitch):
    log = F.inject_stuck_axis(flight, 120.0, 20.0, axis=1)
    rows = np.asarray(log.faults[0].rows)
    df = log.table()
    if glitch:  # two samples off the held value, then back to it
        df.loc[rows[100]: rows[101], "mag_y_nT"] += 40.0
    _, rep = clean_record(df)
    want = np.arange(rows[0] + 30, rows[-1] + 1)
    if glitch:
        want = want[(want < rows[100]) | (want > rows[101])]
    np.testing.assert_array_equal(rep.rows_of(DataFault.STUCK_AXIS), want)
    assert any(k is DataFault.MISSING_MAG and b == rows[-1] + 1 for b, k in rep.boundaries)
    cuts = _around(rows, int(rows[0]) + 30)
    assert_causal(df, cuts + [int(r) for r in rows[99:104]] if glitch else cuts)


def test_a_glitch_longer_than_three_samples_restarts_the_count(flight):
    log = F.inject_stuck_axis(flight, 120.0, 20.0, axis=0)
    rows = np.asarray(log.faults[0].rows)
    df = log.table()
    df.loc[rows[100]: rows[103], "mag_x_nT"] += 40.0  # 4 samples
    _, rep = clean_record(df)
    want = np.r_[rows[0] + 30: rows[100], rows[104] + 30: rows[-1] + 1]
    np.testing.assert_array_equal(rep.rows_of(DataFault.STUCK_AXIS), want)


def test_rail_is_flagged_causally(flight):
    lim = float(np.percentile(np.abs(flight.data["mag_z_nT"]), 92))
    log = F.inject_saturation(flight, lim)
    rows = np.asarray(log.faults[0].rows)
    df = log.table()
    _, rep = clean_record(df)
    found = rep.rows_of(DataFault.SATURATION)
    # every run at the limit (clipped, or a quantized sample that happens to equal it) is
    # recognised at its third held sample (rail_min_samples) and flagged to its end; its first
    # two samples were used as they came
    at_limit = np.abs(df["mag_z_nT"].to_numpy(float)) == lim
    assert np.all(at_limit[rows])
    runs = cleaning.true_runs(at_limit)
    want = np.concatenate([np.arange(a + 2, b + 1) for a, b in runs if b - a >= 2])
    np.testing.assert_array_equal(found, want)
    cuts = sorted({c for a, b in runs[:6] for c in (a + 1, a + 2, a + 3, b + 1)})
    assert_causal(df, cuts)


def test_rail_uses_the_largest_magnitude_so_far(flight):
    # a value held near the largest magnitude seen so far is a rail even though a larger value
    # comes later (the old whole-log maximum would have missed it), and a held value opening the
    # log is none (nothing before it shows an extreme)
    df = flight.data.copy()
    v = df["mag_x_nT"].to_numpy(float)
    k = 1000
    i = int(np.argmax(np.abs(v[:k])))
    held = v[i]
    df.loc[k: k + 4, "mag_x_nT"] = held
    df.loc[k - 3: k - 1, "mag_x_nT"] = held - np.sign(held) * np.array([90.0, 60.0, 30.0])
    df.loc[1500, "mag_x_nT"] = 2.0 * held
    df.loc[:3, "mag_y_nT"] = df.loc[0, "mag_y_nT"]
    _, rep = clean_record(df)
    np.testing.assert_array_equal(rep.rows_of(DataFault.SATURATION), np.arange(k + 2, k + 5))
    assert_causal(df, [k + 1, k + 2, k + 3, k + 5, 1501])


def test_spikes_use_a_trailing_median(flight):
    log = F.inject_spikes(flight, np.random.default_rng(2), count=8)
    rows = sorted(log.faults[0].rows)
    df = log.table()
    # a spike of one sample and one of two samples: each sample flagged, the neighbours not
    df.loc[1500, "mag_x_nT"] += 8000.0
    df.loc[1700: 1701, "mag_z_nT"] -= 8000.0
    _, rep = clean_record(df)
    np.testing.assert_array_equal(rep.rows_of(DataFault.SPIKE), sorted([*rows, 1500, 1700, 1701]))
    assert_causal(df, sorted({c for r in [*rows, 1500, 1700] for c in (r, r + 1, r + 2, r + 3)}))


def test_time_handling_is_causal(flight):
    log = F.inject_duplicate_time(flight, np.random.default_rng(0), count=4)
    log = F.inject_time_jump(log, at_s=150.0, offset_s=-40.0)
    log = F.inject_time_jump(log, at_s=200.0, offset_s=30.0)
    df = log.table()
    df.loc[500, "time_s"] = df.loc[400, "time_s"]  # one row out of order
    df.loc[700: 701, "time_s"] = df.loc[650, "time_s"]  # two: still out of order (< 3)
    df.loc[900, "time_s"] = np.nan
    cleaned, rep = clean_record(df)
    jump = log.faults[1].rows[0]
    m = CleanConfig().reset_min_samples
    assert rep.rows_of(DataFault.OUT_OF_ORDER).tolist() == [500, 700, 701,
                                                            *range(jump, jump + m - 1)]
    assert rep.rows_of(DataFault.TIME_RESET).tolist() == [jump + m - 1]
    assert rep.rows_of(DataFault.GAP).tolist() == [log.faults[2].rows[0]]
    np.testing.assert_array_equal(rep.rows_of(DataFault.DUPLICATE_TIME), log.faults[0].rows)
    # a dropped row takes the estimate of the kept row before it
    for r in [500, 700, 701, *range(jump, jump + m - 1)]:
        assert rep.row_map[r] == rep.row_map[r - 1] and rep.kept_rows[rep.row_map[r]] < r
    # the reset row follows the last kept row by the usual step
    i = rep.row_map[jump + m - 1]
    assert cleaned.time_s[i] - cleaned.time_s[i - 1] == pytest.approx(0.1)
    cuts = sorted({500, 501, 700, 701, 702, 703, 900, 901, *range(jump - 1, jump + m + 2),
                   log.faults[2].rows[0] + 1, *log.faults[0].rows})
    assert_causal(df, cuts)


def test_heading_rate_fill_is_causal(flight):
    df = flight.data.copy()
    df.loc[1000:1029, "yaw_rate_dps"] = np.nan
    assert_causal(df, [1001, 1010, 1030, 1031])
    no_ins = df.drop(columns=["ins_yaw_deg"])
    assert_causal(no_ins, [1001, 1010, 1030, 1031])
    yaw = flight.data.drop(columns=["yaw_rate_dps"])
    yaw.loc[1000:1029, "ins_yaw_deg"] = np.nan
    assert_causal(yaw, [1001, 1010, 1030, 1031])


def test_every_fault_together_is_cleaned_causally(flight):
    log = F.inject(flight, [("dropout", {"start_s": 125.0, "duration_s": 5.0}),
                            ("stuck_axis", {"start_s": 135.0, "duration_s": 8.0, "axis": 2}),
                            ("frozen_attitude", {"start_s": 150.0, "duration_s": 6.0}),
                            ("missing", {"start_s": 160.0, "duration_s": 6.0}),
                            ("spikes", {"count": 6, "start_s": 120.0, "duration_s": 60.0}),
                            ("saturation", {"limit_nT": 56500.0, "start_s": 170.0}),
                            ("time_jump", {"at_s": 190.0, "offset_s": -15.0}),
                            ("duplicate_time", {"count": 4})], np.random.default_rng(3))
    df = log.table()
    _, rep = clean_record(df)
    for s in F.score_faults(log, _frame_of_flags(rep)):
        assert s.reported, s.fault.kind
    assert_causal(df, list(range(1150, len(df), 7)))


def _frame_of_flags(rep: FaultReport) -> pd.DataFrame:
    """Just enough of an estimate frame for :func:`magheading.faults.score_faults` to read the
    flags (the heading columns are placeholders)."""
    labels = [set() for _ in range(rep.n_input)]
    for e in rep.events:
        for r in range(e.first_row, e.last_row + 1):
            labels[r].add(e.kind.value)
    return pd.DataFrame({"fault": [",".join(sorted(x)) for x in labels],
                         "heading_mag_deg": np.zeros(rep.n_input),
                         "heading_mag_sigma_deg": np.ones(rep.n_input)})
