"""``magheading compare CAL1.json CAL2.json`` (issue 13, item 5, second half): coefficient
changes with σ, significance, and the level-flight heading effect against the analytic value."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from magheading.cli import app

runner = CliRunner()


def _cal(path, p_nT=(0.0, 0.0, 0.0), sigma_p=10.0):
    cov = np.diag([1e-4] * 9 + [sigma_p**2] * 3)
    path.write_text(json.dumps({"A": np.zeros((3, 3)).tolist(), "p_nT": list(p_nT),
                                "covariance": cov.tolist()}))
    return str(path)


def test_same_calibration_no_change(tmp_path) -> None:
    a = _cal(tmp_path / "a.json")
    res = runner.invoke(app, ["compare", a, a, "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert not d["significant"] and d["heading_effect_max_deg"] == pytest.approx(0, abs=1e-9)


def test_permanent_field_change_significant_with_analytic_heading_effect(tmp_path) -> None:
    a = _cal(tmp_path / "a.json")
    b = _cal(tmp_path / "b.json", p_nT=(100.0, 0.0, 0.0))
    res = runner.invoke(app, ["compare", a, b, "--field-nT", "50000", "--inclination-deg", "65",
                              "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["significant"] and d["coefficients"]["P_nT"]["significant"]
    assert d["coefficients"]["P_nT"]["sigma"] == pytest.approx(10 * math.sqrt(2))
    assert not d["coefficients"]["Q_nT"]["significant"]
    # a bias ΔP along x in level flight turns the heading by at most asin(ΔP / H)
    h = 50000 * math.cos(math.radians(65))
    assert d["heading_effect_max_deg"] == pytest.approx(math.degrees(math.asin(100 / h)),
                                                        rel=1e-3)
    text = runner.invoke(app, ["compare", a, b])
    assert "SIGNIFICANT change" in text.stdout


def test_not_a_calibration_named(tmp_path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    res = runner.invoke(app, ["compare", str(bad), str(bad)])
    assert res.exit_code == 2
    assert "bad.json: not a `calibrate --export json` file" in res.stderr
