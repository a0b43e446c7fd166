"""Plain files (issue 13, item 1): CSV with its header first and a ``NAME.meta.json`` sidecar,
old files with the comment line still read, and the output suffix decides the format of every
command that writes a table (anything else is an error naming the allowed suffixes)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from magheading.cli import app
from magheading.record import (
    FlightRecord,
    RecordError,
    meta_path,
    read_frame,
    read_record,
    write_record,
    write_table,
)

runner = CliRunner()


def _frame(n: int = 50) -> pd.DataFrame:
    t = np.arange(n) * 0.1
    return pd.DataFrame({
        "time_s": t, "mag_x_nT": 20000.0 + t, "mag_y_nT": 1000.0, "mag_z_nT": 45000.0,
        "pitch_deg": 1.0, "roll_deg": 2.0, "yaw_rate_dps": 0.5,
    })


def test_csv_is_plain_with_sidecar(tmp_path) -> None:
    rec = FlightRecord(_frame(), {"scenario": "x", "seed": 3, "bad": float("nan")})
    path = write_record(rec, tmp_path / "flight.csv")
    assert path.read_text().splitlines()[0].startswith("time_s,mag_x_nT,")
    df = pd.read_csv(path)  # unchanged pandas call
    assert list(df.columns) == list(rec.data.columns) and len(df) == 50
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert float(rows[0]["mag_x_nT"]) == 20000.0 and len(rows) == 50
    side = tmp_path / "flight.meta.json"
    assert meta_path(path) == side
    meta = json.loads(side.read_text())  # strict JSON: NaN written as null
    assert meta["seed"] == 3 and meta["bad"] is None
    assert read_record(path).meta["seed"] == 3


def test_old_comment_line_still_reads(tmp_path) -> None:
    path = tmp_path / "old.csv"
    with open(path, "w") as fh:
        fh.write('# magheading-meta: {"seed": 7}\n')
        _frame().to_csv(fh, index=False)
    back = read_record(path)
    assert back.meta["seed"] == 7 and len(back) == 50


def test_rewriting_without_meta_removes_stale_sidecar(tmp_path) -> None:
    path = tmp_path / "t.csv"
    write_table(_frame(), path, {"a": 1})
    write_table(_frame(), path)
    assert not meta_path(path).exists()


@pytest.mark.parametrize("suffix", [".parquet", ".nc"])
def test_binary_formats_carry_meta_without_sidecar(tmp_path, suffix) -> None:
    path = write_record(FlightRecord(_frame(), {"seed": 5}), tmp_path / f"f{suffix}")
    assert not meta_path(path).exists()
    df, meta = read_frame(path)
    assert meta["seed"] == 5 and len(df) == 50


def test_unknown_suffix_names_allowed(tmp_path) -> None:
    with pytest.raises(RecordError, match=r"\.csv, \.parquet, \.nc"):
        write_table(_frame(), tmp_path / "f.txt")


@pytest.mark.parametrize("command", ["simulate", "convert", "estimate"])
def test_cli_rejects_unknown_output_suffix(tmp_path, command) -> None:
    src = write_record(FlightRecord(_frame()), tmp_path / "in.csv")
    first = "seed-paper" if command == "simulate" else str(src)
    res = runner.invoke(app, [command, first, "-o", str(tmp_path / "out.txt")])
    assert res.exit_code == 2, res.output
    assert "unknown table format ('.txt')" in res.output and ".csv, .parquet, .nc" in res.output
    assert not (tmp_path / "out.txt").exists()


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("flight")
    res = runner.invoke(app, ["simulate", "seed-paper", "--minutes", "1", "-o", str(d / "f.csv")])
    assert res.exit_code == 0, res.output
    return d / "f.csv"


@pytest.mark.parametrize("suffix", [".nc", ".parquet"])
def test_estimate_writes_the_format_its_suffix_names(tmp_path, flight, suffix) -> None:
    out = tmp_path / f"e{suffix}"
    res = runner.invoke(app, ["estimate", str(flight), "-o", str(out)])
    assert res.exit_code in (0, 3), res.output
    head = out.read_bytes()[:4]
    assert head == (b"PAR1" if suffix == ".parquet" else b"\x89HDF")
    df, meta = read_frame(out)
    assert "heading_mag_deg" in df and "health_verdict" in meta["summary"]
    res = runner.invoke(app, ["evaluate", str(out), "--truth", str(flight), "--no-pcrb",
                              "--settle-s", "10"])
    assert res.exit_code == 0, res.output


def test_estimate_csv_is_plain_with_summary_sidecar(tmp_path, flight) -> None:
    out = tmp_path / "e.csv"
    res = runner.invoke(app, ["estimate", str(flight), "-o", str(out)])
    assert res.exit_code in (0, 3), res.output
    assert "heading_mag_deg" in pd.read_csv(out).columns
    assert "health_verdict" in json.loads((tmp_path / "e.meta.json").read_text())["summary"]
