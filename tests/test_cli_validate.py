"""``magheading validate`` catches the mistakes that make ``estimate`` fail or go wrong
(issue 13, item 3), each named, with what ``estimate`` does, and the exact exit code."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from magheading.cli import app

runner = CliRunner()
MAG = ["mag_x_nT", "mag_y_nT", "mag_z_nT"]


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("validate")
    res = runner.invoke(app, ["simulate", "seed-paper", "--minutes", "1", "-o", str(d / "f.csv")])
    assert res.exit_code == 0, res.output
    return pd.read_csv(d / "f.csv")


def _validate(tmp_path, df: pd.DataFrame, *opts: str):
    path = tmp_path / "log.csv"
    df.to_csv(path, index=False)
    return runner.invoke(app, ["validate", str(path), *opts])


def test_clean_flight_ok(tmp_path, flight) -> None:
    res = _validate(tmp_path, flight)
    assert res.exit_code == 0, res.output
    assert res.stdout.strip().splitlines()[-1] == "OK"


@pytest.mark.parametrize(("scale", "unit"), [(1e-3, "µT"), (1e-5, "gauss"),
                                             (1e-2, "milligauss")])
def test_magnetometer_units(tmp_path, flight, scale, unit) -> None:
    df = flight.copy()
    df[MAG] *= scale
    res = _validate(tmp_path, df)
    assert res.exit_code == 1
    assert f"the magnetometer looks like {unit}, not nT" in res.stdout


def test_attitude_in_radians(tmp_path, flight) -> None:
    df = flight.copy()
    df[["pitch_deg", "roll_deg"]] = np.radians(df[["pitch_deg", "roll_deg"]])
    res = _validate(tmp_path, df)
    assert res.exit_code == 1
    assert "pitch_deg/roll_deg look like radians" in res.stdout


@pytest.mark.parametrize(("flip", "axis_map"), [("mag_z_nT", "x,y,-z"),
                                                ("mag_y_nT", "x,-y,z")])
def test_axis_sign_error(tmp_path, flight, flip, axis_map) -> None:
    df = flight.copy()
    df[flip] *= -1
    res = _validate(tmp_path, df)
    assert res.exit_code == 1, res.output
    assert "against the model's" in res.stdout
    assert f"with --axis-map {axis_map} it would be" in res.stdout


def test_position_in_radians(tmp_path, flight) -> None:
    df = flight.copy()
    df["lat_deg"] = np.radians(df["lat_deg"])
    df["lon_deg"] = np.radians(df["lon_deg"])
    res = _validate(tmp_path, df)
    assert res.exit_code == 1
    assert "are within ±π/2, ±π: radians?" in res.stdout
    assert "inclination from the magnetometer and attitude" in res.stdout


def test_no_position_no_date_and_site_options(tmp_path, flight) -> None:
    df = flight.drop(columns=["lat_deg", "lon_deg", "alt_m", "time_utc"])
    res = _validate(tmp_path, df)
    assert res.exit_code == 1
    assert "no position" in res.stdout and "no date" in res.stdout
    assert "refuses to start: pass --lat DEG --lon DEG" in res.stdout
    lat, lon = flight["lat_deg"].iloc[0], flight["lon_deg"].iloc[0]
    day = str(flight["time_utc"].iloc[0])[:10]
    res = _validate(tmp_path, df, "--lat", str(lat), "--lon", str(lon), "--date", day)
    assert res.exit_code == 0, res.output


def test_leading_and_trailing_nan_attitude(tmp_path, flight) -> None:
    df = flight.copy()
    df.loc[:19, ["pitch_deg", "roll_deg"]] = np.nan
    df.loc[len(df) - 5:, MAG] = np.nan
    res = _validate(tmp_path, df)
    assert res.exit_code == 0, res.output  # handled: warnings, not errors
    assert "the first 20 rows" in res.stdout and "have no attitude (pitch/roll)" in res.stdout
    assert "starts the filter at row 20" in res.stdout
    assert "the last 5 rows" in res.stdout and "have no magnetometer" in res.stdout


def test_duplicated_timestamps_say_what_estimate_does(tmp_path, flight) -> None:
    df = flight.copy()
    df.loc[10, "time_s"] = df.loc[9, "time_s"]
    res = _validate(tmp_path, df)
    assert res.exit_code == 1  # the canonical contract requires increasing time
    assert "1 duplicated timestamps (rows 10)" in res.stdout
    assert "drops each duplicate" in res.stdout


def test_header_only_csv_one_error(tmp_path, flight) -> None:
    path = tmp_path / "empty.csv"
    flight.iloc[:0].to_csv(path, index=False)
    res = runner.invoke(app, ["validate", str(path)])
    assert res.exit_code == 1
    errors = [ln for ln in res.stdout.splitlines() if ln.startswith("ERROR")]
    assert errors == [f"ERROR: {path}: no data rows (only a header, or an empty file)"]
