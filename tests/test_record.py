"""The canonical flight-record contract: validation messages and file round trips."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from magheading.record import FlightRecord, RecordError, read_record, validate_frame, write_record


def _frame(n: int = 50) -> pd.DataFrame:
    t = np.arange(n) * 0.1
    return pd.DataFrame({
        "time_s": t, "mag_x_nT": 20000.0 + t, "mag_y_nT": 1000.0, "mag_z_nT": 45000.0,
        "pitch_deg": 1.0, "roll_deg": 2.0, "yaw_rate_dps": 0.5,
        "lat_deg": 45.0, "lon_deg": 30.0, "alt_m": 1000.0,
    })


def test_valid_frame_has_no_errors() -> None:
    rep = validate_frame(_frame())
    assert rep.ok, rep.errors
    assert rep.warnings == ()


def test_misspelled_required_column_is_named() -> None:
    df = _frame().rename(columns={"mag_y_nT": "mag_Y_nt"})
    rep = validate_frame(df, "f.csv")
    assert not rep.ok
    assert any("'mag_y_nT'" in e and "mag_Y_nt" in e for e in rep.errors)


def test_missing_rate_column_and_time_backwards() -> None:
    df = _frame().drop(columns=["yaw_rate_dps"])
    assert any("yaw_rate_dps" in e for e in validate_frame(df).errors)
    df = _frame()
    df.loc[10, "time_s"] = df.loc[9, "time_s"]
    df.loc[20, "time_s"] = 0.0
    rep = validate_frame(df)
    assert rep.counts["non_increasing_time"] == 2
    assert any("rows 10, 20" in e for e in rep.errors)


def test_nan_and_gaps_reported_with_positions() -> None:
    df = _frame()
    df.loc[[3, 7], "mag_x_nT"] = np.nan
    df.loc[30:, "time_s"] += 5.0
    rep = validate_frame(df)
    assert rep.ok
    assert rep.counts["nan_mag_x_nT"] == 2 and rep.counts["gaps"] == 1
    assert any("rows 3, 7" in w for w in rep.warnings)
    assert any("rows 30" in w for w in rep.warnings)


def test_units_mistakes() -> None:
    df = _frame()
    df[["mag_x_nT", "mag_y_nT", "mag_z_nT"]] /= 1000.0  # µT
    assert any("µT" in e for e in validate_frame(df).errors)
    df = _frame()
    df["pitch_deg"] = 120.0
    assert any("pitch_deg" in e for e in validate_frame(df).errors)


@pytest.mark.parametrize("suffix", [".csv", ".parquet", ".nc"])
def test_round_trip(tmp_path, suffix) -> None:
    rec = FlightRecord(_frame(), {"scenario": "x", "seed": 3})
    path = write_record(rec, tmp_path / f"f{suffix}")
    back = read_record(path)
    pd.testing.assert_frame_equal(back.data[rec.data.columns].reset_index(drop=True),
                                  rec.data, check_dtype=False, rtol=1e-9)
    assert back.meta["seed"] == 3


def test_bad_files(tmp_path) -> None:
    with pytest.raises(RecordError, match="no such file"):
        read_record(tmp_path / "none.csv")
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"not parquet")
    with pytest.raises(RecordError, match="bad.parquet"):
        read_record(bad)
    with pytest.raises(RecordError, match="unknown"):
        write_record(FlightRecord(_frame()), tmp_path / "f.xyz")
