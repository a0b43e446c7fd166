"""``magheading estimate --filter-option KEY=VALUE``: any FilterConfig field from the command line
(as for montecarlo, budget and the real-data suite), checked against the field's kind."""

from __future__ import annotations

import pandas as pd
import pytest
from typer.testing import CliRunner

from magheading.cli import app
from magheading.cli_support import filter_option_values
from magheading.estimation.output import EDDY_COLUMNS


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("fo")
    res = CliRunner().invoke(app, ["simulate", "textbook", "--minutes", "2.5", "-o",
                                   str(d / "f.csv"), "-q"])
    assert res.exit_code == 0, res.output
    return d


def test_estimate_takes_filter_options(flight):
    out = flight / "est.csv"
    res = CliRunner().invoke(app, ["estimate", str(flight / "f.csv"), "-o", str(out), "-q",
                                   "--filter-option", "eddy_currents=true",
                                   "--filter-option", "attitude_errors=false"])
    assert res.exit_code == 0, res.output
    cols = pd.read_csv(out, nrows=1).columns
    assert all(c in cols for c in EDDY_COLUMNS)
    assert "pitch_error_deg" not in cols


@pytest.mark.parametrize(("pair", "message"), [
    ("nonsense=1", "not a FilterConfig field"),
    ("mag_noise_nT=abc", "expected a number"),
    ("eddy_currents=1", "expected true or false"),
    ("lag=maybe", "expected true or false or null"),
    ("start_window_s", "expected KEY=VALUE"),
    ("start_window_s=-5", "start_window_s must be > 0"),
])
def test_estimate_refuses_bad_filter_options_naming_them(flight, pair, message):
    res = CliRunner().invoke(app, ["estimate", str(flight / "f.csv"), "-o",
                                   str(flight / "bad.csv"), "-q", "--filter-option", pair])
    assert res.exit_code != 0
    assert message in res.output
    assert not (flight / "bad.csv").exists()


def test_filter_option_values_parse_json():
    kw = filter_option_values(["lag=null", "induced_prior=[0,0,0,0,0,0,0,0,0]",
                               "start_window_s=90"])
    assert kw == {"lag": None, "induced_prior": (0,) * 9, "start_window_s": 90}
