"""One vocabulary on the command line (issue 13, item 2): ``--version``, choices in any case,
heights in metres, ISO dates (decimal years too), ``--lat --lon --alt --date`` everywhere, and
every missing site input named in one message."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from magheading import __version__
from magheading.cli import app

runner = CliRunner()


def test_version_subprocess() -> None:
    res = subprocess.run([sys.executable, "-c", "from magheading.cli import app; app()",
                          "--version"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.strip() == f"magheading {__version__}"


def _field(args: list[str]) -> dict:
    res = runner.invoke(app, ["field", *args, "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_field_metres_and_iso_date_match_deprecated_km_form() -> None:
    new = _field(["--lat", "45", "--lon", "7", "--alt", "1500", "--date", "2026.37"])
    same = _field(["--lat", "45", "--lon", "7", "--alt-m", "1500", "--date", "2026.37"])
    res = runner.invoke(app, ["field", "45", "7", "1.5", "2026.37", "--json"])
    assert res.exit_code == 0
    old = json.loads(res.stdout.splitlines()[-1])
    assert "deprecated" in res.stderr and "--alt 1500" in res.stderr
    assert new == same == old
    iso = _field(["--lat", "45", "--lon", "7", "--alt", "1500", "--date", "2026-05-15"])
    assert abs(iso["D_deg"] - new["D_deg"]) < 1e-3  # 2026-05-15 is 2026.367
    # height really is in metres: 900 000 m is 900 km up, where F is about (a/(a+h))^3 smaller
    far = _field(["--lat", "45", "--lon", "7", "--alt", "900000", "--date", "2026.37"])
    assert 0.6 < far["F_nT"] / new["F_nT"] < 0.75


def test_field_reports_all_missing_inputs_at_once() -> None:
    res = runner.invoke(app, ["field", "--lat", "45"])
    assert res.exit_code == 2
    assert "missing --lon DEG, --date YYYY-MM-DD" in res.stderr


def test_field_bad_date_named() -> None:
    res = runner.invoke(app, ["field", "--lat", "45", "--lon", "7", "--date", "15/05/2026"])
    assert res.exit_code == 2 and "--date '15/05/2026' is not a date" in res.stderr


@pytest.fixture(scope="module")
def nopos(tmp_path_factory):
    d = tmp_path_factory.mktemp("vocab")
    t = np.arange(300) * 0.1
    df = pd.DataFrame({"time_s": t, "mag_x_nT": 20000.0 + 50 * np.sin(t), "mag_y_nT": 1000.0,
                       "mag_z_nT": 45000.0, "pitch_deg": 1.0, "roll_deg": 2.0,
                       "yaw_rate_dps": 0.5})
    df.to_csv(d / "nopos.csv", index=False)
    return d / "nopos.csv"


@pytest.mark.parametrize("command", [["estimate", "-o", "e.csv"],
                                     ["calibrate", "--export", "json", "-o", "c.json"],
                                     ["observability"],
                                     ["estimate-switching", "-o", "e.csv"]])
def test_missing_position_and_date_in_one_message(tmp_path, nopos, command) -> None:
    args = [command[0], str(nopos), *[str(tmp_path / a) if "." in a else a for a in command[1:]]]
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert "the log has no position and no date: pass --lat DEG --lon DEG --date YYYY-MM-DD" \
        in res.stderr
    res = runner.invoke(app, [*args, "--date", "2026.37", "--lat", "45"])
    assert res.exit_code == 2
    assert "the log has no position: pass --lon DEG" in res.stderr


def test_choices_any_case(tmp_path, nopos) -> None:
    res = runner.invoke(app, ["calibrate", str(nopos), "--export", "ArduPilot", "--method",
                              "BATCH", "-o", str(tmp_path / "c.parm")])
    assert "--export" not in res.stderr and "--method" not in res.stderr
    assert "the log has no position" in res.stderr  # got past the choices
    res = runner.invoke(app, ["calibrate", str(nopos), "--export", "mission-planner",
                              "-o", str(tmp_path / "c.parm")])
    assert res.exit_code == 2
    assert "--export 'mission-planner': choose one of ardupilot, px4, json (any case)" \
        in res.stderr


def test_advise_takes_the_common_site_names() -> None:
    res = runner.invoke(app, ["advise", "turn360", "--lat", "45", "--lon", "7", "--alt", "500",
                              "--date", "2026-05-15", "--json"])
    assert res.exit_code == 0, res.output
    res_old = runner.invoke(app, ["advise", "turn360", "--lat-deg", "45", "--lon-deg", "7",
                                  "--alt-m", "500", "--date", "2026-05-15T00:00", "--json"])
    assert res_old.exit_code == 0 and json.loads(res_old.stdout) == json.loads(res.stdout)
