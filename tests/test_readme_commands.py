"""The README's commands, run as a user runs them (issue 13 acceptance): each in its own process
through the ``magheading`` console script, on one short simulated flight, with the exact exit
code and the named problem for each mistake the issue lists.  In-process variants of several
cases live in test_cli_files.py, test_cli_validate.py, test_cli_vocabulary.py and
test_calibrate.py; this module checks what a shell sees (exit status, stdout, stderr)."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from magheading import __version__

MAG = ["mag_x_nT", "mag_y_nT", "mag_z_nT"]
_SCRIPT = Path(sys.executable).with_name("magheading")
MAGHEADING = ([str(_SCRIPT)] if _SCRIPT.exists()
              else [sys.executable, "-c", "from magheading.cli import app; app()"])


def _strict_json(text: str):
    """json.loads that refuses NaN and Infinity (the README promises strict JSON)."""
    def bad(name: str):
        raise ValueError(f"non-standard JSON constant {name}")
    return json.loads(text, parse_constant=bad)


def run(*args: object, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*MAGHEADING, *map(str, args)], capture_output=True, text=True,
                          timeout=180, cwd=cwd)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """`magheading simulate seed-paper -o f.csv --seed 1 --minutes 3`, once for the module."""
    d = tmp_path_factory.mktemp("readme")
    res = run("simulate", "seed-paper", "-o", d / "f.csv", "--seed", "1", "--minutes", "3")
    assert res.returncode == 0, res.stderr
    return d / "f.csv", res


@pytest.fixture(scope="module")
def frame(flight) -> pd.DataFrame:
    return pd.read_csv(flight[0])


@pytest.fixture(scope="module")
def estimate(flight):
    """`magheading estimate f.csv -o e.csv`, once for the module."""
    path, _ = flight
    out = path.with_name("e.csv")
    res = run("estimate", path, "-o", out)
    return out, res


# ------------------------------------------------------------------ the quick-start commands
def test_version() -> None:
    res = run("--version")
    assert res.returncode == 0 and res.stdout.strip() == f"magheading {__version__}"


def test_simulate_writes_a_plain_csv_with_its_sidecar(flight) -> None:
    path, res = flight
    assert f"scenario seed-paper  seed 1  -> {path}" in res.stdout
    assert "duration 180.0 s, 1801 rows at 10 Hz" in res.stdout
    first = path.read_text().splitlines()[0]
    assert first.startswith("time_s,mag_x_nT,mag_y_nT,mag_z_nT,pitch_deg,roll_deg,")
    df = pd.read_csv(path)  # the unchanged pandas call
    assert len(df) == 1801 and "true_heading_mag_deg" in df.columns
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1801 and float(rows[1]["time_s"]) == pytest.approx(0.1)
    meta = _strict_json(path.with_name("f.meta.json").read_text())
    assert meta["scenario"] == "seed-paper" and meta["seed"] == 1 and meta["minutes"] == 3.0


def test_validate_clean_flight(flight) -> None:
    res = run("validate", flight[0])
    assert res.returncode == 0, res.stdout
    lines = res.stdout.strip().splitlines()
    assert lines[0] == "rows: 1801" and lines[-1] == "OK"


def test_estimate_writes_the_table_and_a_strict_json_summary(estimate) -> None:
    out, res = estimate
    assert res.returncode == 0, res.stderr
    summary = _strict_json(res.stdout)
    assert summary["estimator"] == "anchored" and summary["samples"] == 1801
    assert summary["health_verdict"] == "ok" and "warning" not in res.stderr
    assert f"estimate: writing 1801 rows to {out}" in res.stderr
    table = pd.read_csv(out)
    assert len(table) == 1801
    assert {"heading_mag_deg", "heading_mag_sigma_deg", "health", "fault"} <= set(table.columns)
    side = _strict_json(out.with_name("e.meta.json").read_text())
    assert side["summary"]["health_verdict"] == "ok"


def test_evaluate_json_is_strict(flight, estimate) -> None:
    out, _ = estimate
    res = run("evaluate", out, "--truth", flight[0], "--json")
    assert res.returncode == 0, res.stderr
    ev = _strict_json(res.stdout)
    # 3 min < 10 min: the settle time is the filter's start window, and a note says so
    assert ev["settle_s"] == pytest.approx(120.1) and ev["samples"] == 600
    assert "the flight is 180 s long (< 600 s)" in res.stderr
    assert 0.0 < ev["heading_rmse_deg"] < 2.0 and 0.0 <= ev["inside_2sigma"] <= 1.0


def test_calibrate_export_json(flight, tmp_path) -> None:
    out = tmp_path / "cal.json"
    res = run("calibrate", flight[0], "--export", "json", "-o", out)
    assert res.returncode == 0, res.stderr
    assert f"-> {out} (json, method smoother, 1801 samples)" in res.stdout
    m = re.search(r"residual rms of \|compensated field\| vs fitted modulus: ([\d.]+) nT "
                  r"\(limit 250 nT", res.stdout)
    assert m and float(m.group(1)) < 100.0, res.stdout
    cal = _strict_json(out.read_text())
    assert np.shape(cal["A"]) == (3, 3) and len(cal["p_nT"]) == 3


# ------------------------------------------------------------------ files and formats
@pytest.mark.parametrize(("suffix", "magic"), [(".parquet", b"PAR1"), (".nc", b"\x89HDF")])
def test_output_suffix_decides_the_format(flight, tmp_path, suffix, magic) -> None:
    out = tmp_path / f"f{suffix}"
    res = run("convert", flight[0], "-o", out)
    assert res.returncode == 0, res.stderr
    assert f"-> {out}: 1801 rows, 180.00 s" in res.stdout
    assert out.read_bytes()[:4] == magic
    assert not (tmp_path / "f.meta.json").exists()  # the metadata is inside the file


@pytest.mark.parametrize("command", ["estimate", "convert"])
def test_unknown_output_suffix_is_an_error(flight, tmp_path, command) -> None:
    out = tmp_path / "e.txt"
    res = run(command, flight[0], "-o", out)
    assert res.returncode == 2
    assert "unknown table format ('.txt')" in res.stderr and "use .csv, .parquet, .nc" \
        in res.stderr
    assert not out.exists()


# ------------------------------------------------------------------ the mistakes
def test_attitude_in_radians_is_named(frame, tmp_path) -> None:
    df = frame.copy()
    df[["pitch_deg", "roll_deg"]] = np.radians(df[["pitch_deg", "roll_deg"]])
    df.to_csv(tmp_path / "rad.csv", index=False)
    res = run("validate", tmp_path / "rad.csv")
    assert res.returncode == 1
    assert "pitch_deg/roll_deg look like radians" in res.stdout


def test_site_in_radians_given_as_degrees_is_named(frame, tmp_path) -> None:
    path = tmp_path / "nopos.csv"
    frame.drop(columns=["lat_deg", "lon_deg", "alt_m", "time_utc"]).to_csv(path, index=False)
    res = run("validate", path, "--lat", "0.973", "--lon", "0.6566", "--date", "2026-05-15")
    assert res.returncode == 1
    assert ("lat_deg 0.973, lon_deg 0.6566 are within ±π/2, ±π: radians? "
            "(as radians: 55.75°, 37.62°)") in res.stdout
    # and the field there does not match: the errors that make exit 1
    assert "median |B| 58502 nT is 1.83 × the model's" in res.stdout


def test_estimate_with_a_site_in_radians_exits_3_naming_the_field_mismatch(frame, tmp_path):
    """`estimate` runs the same checks as `validate`: the filter still finishes (it would
    give a small σ), but stderr names the disagreement and the exit code is 3."""
    path = tmp_path / "nopos.csv"
    frame.drop(columns=["lat_deg", "lon_deg", "alt_m", "time_utc"]).to_csv(path, index=False)
    res = run("estimate", path, "-o", tmp_path / "e.csv", "--lat", "0.973", "--lon", "0.6566",
              "--date", "2026-05-15")
    assert res.returncode == 3, res.stderr
    assert "median |B| 58502 nT is 1.83 × the model's" in res.stderr
    assert "disagrees with the field model or the conventions" in res.stderr
    assert _strict_json(res.stdout)["preflight_errors"]
    assert (tmp_path / "e.csv").exists()
    # the same log at its real site: no preflight error, exit 0
    ok = run("estimate", path, "-o", tmp_path / "e2.csv", "--lat", "55.75", "--lon", "37.62",
             "--date", "2026-05-15")
    assert ok.returncode == 0, ok.stderr
    assert "preflight_errors" not in _strict_json(ok.stdout)


def test_header_only_csv_is_one_clear_error(frame, tmp_path) -> None:
    path = tmp_path / "empty.csv"
    frame.iloc[:0].to_csv(path, index=False)
    res = run("validate", path)
    assert res.returncode == 1
    errors = [ln for ln in res.stdout.splitlines() if ln.startswith("ERROR")]
    assert errors == [f"ERROR: {path}: no data rows (only a header, or an empty file)"]
    assert "not numeric" not in res.stdout
    res = run("estimate", path, "-o", tmp_path / "e.csv", "--lat", "55.75", "--lon", "37.62",
              "--date", "2026-05-15")
    assert res.returncode == 2
    assert f"error: {path}: no data rows (only a header, or an empty file)" in res.stderr
    assert "not numeric" not in res.stderr and not (tmp_path / "e.csv").exists()


def test_leading_nan_attitude_is_named_as_attitude(frame, tmp_path) -> None:
    df = frame.copy()
    df.loc[:19, ["pitch_deg", "roll_deg"]] = np.nan
    df.to_csv(tmp_path / "nan.csv", index=False)
    res = run("validate", tmp_path / "nan.csv")
    assert res.returncode == 0, res.stdout  # handled: a warning, not an error
    assert "the first 20 rows (0.00–1.90 s) have no attitude (pitch/roll)" in res.stdout
    assert "starts the filter at row 20" in res.stdout
    assert "have no magnetometer" not in res.stdout


def test_estimate_on_data_that_does_not_fit_exits_3_with_a_warning(frame, tmp_path) -> None:
    """A 3000-nT step on the x axis after the start window: the carrier model no longer fits;
    the estimate is written, its summary says degraded, stderr says why, exit code 3."""
    df = frame.copy()
    df.loc[df["time_s"] > 125.0, "mag_x_nT"] += 3000.0
    df.to_csv(tmp_path / "step.csv", index=False)
    out = tmp_path / "e.csv"
    res = run("estimate", tmp_path / "step.csv", "-o", out)
    summary = _strict_json(res.stdout)
    if summary["health_verdict"] == "ok":  # the test must be able to fail: say what happened
        raise AssertionError(f"a log that does not fit was judged ok: {summary['health']}")
    assert res.returncode == 3
    verdict = summary["health_verdict"]
    assert f"warning: the estimate finished but is {verdict}" in res.stderr
    assert "exit code 3" in res.stderr
    assert len(pd.read_csv(out)) == 1801


def test_missing_inputs_all_at_once_and_a_choice_in_any_case(frame, tmp_path) -> None:
    path = tmp_path / "nopos.csv"
    frame.drop(columns=["lat_deg", "lon_deg", "alt_m", "time_utc"]).to_csv(path, index=False)
    need = "the log has no position and no date: pass --lat DEG --lon DEG --date YYYY-MM-DD"
    res = run("estimate", path, "-o", tmp_path / "e.csv")
    assert res.returncode == 2 and need in res.stderr
    # `--export ArduPilot`: the choice is accepted, the command gets as far as the site check
    res = run("calibrate", path, "--export", "ArduPilot", "-o", tmp_path / "c.parm")
    assert res.returncode == 2 and need in res.stderr and "--export" not in res.stderr
    assert not (tmp_path / "c.parm").exists() and not (tmp_path / "e.csv").exists()


def test_calibrate_refuses_an_implausible_fit_naming_the_residual(frame, tmp_path) -> None:
    df = frame.copy()
    df["mag_z_nT"] = 40000.0 + np.random.default_rng(0).normal(0.0, 10.0, len(df))
    df.to_csv(tmp_path / "deadz.csv", index=False)
    out = tmp_path / "cal.json"
    res = run("calibrate", tmp_path / "deadz.csv", "--export", "json", "-o", out)
    assert res.returncode == 4, res.stderr
    assert "calibration refused (implausible, nothing written)" in res.stderr
    m = re.search(r"compensated-field residual (\d+) nT rms against the fitted field modulus "
                  r"exceeds (\d+) nT", res.stderr)
    assert m and int(m.group(1)) > 1000 and int(m.group(2)) == 250, res.stderr
    assert not out.exists()
