"""Issue 12.5: true heading end to end — the map flown over, exported and used by the estimator."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from magheading.analysis.evaluate import evaluate
from magheading.cli import app
from magheading.estimation.api import EstimateOptions, estimate
from magheading.field.anomaly import read_grid
from magheading.field.main import declination_sigma_deg, wmm_declination_sigma_deg
from magheading.record import read_record
from magheading.scenario import simulate_with_truth

MINUTES = 8.0


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("th")
    flight, grid = tmp / "flight.csv", tmp / "grid.nc"
    res = CliRunner().invoke(app, ["simulate", "textbook", "-o", str(flight), "--minutes",
                                   str(MINUTES), "--map-out", str(grid)])
    assert res.exit_code == 0, res.output
    assert "anomaly grid" in res.output and grid.exists()
    return flight, grid


def test_map_out_is_the_map_flown_over(exported):
    flight, grid_path = exported
    rec, truth = simulate_with_truth("textbook", minutes=MINUTES)
    g = read_grid(grid_path)
    assert g.vector_ned_nT is not None
    back = g.sample_ned(rec.column("lat_deg"), rec.column("lon_deg"), rec.column("alt_m"))
    np.testing.assert_allclose(back, truth.anomaly_ned_nT, atol=1e-6)


def test_estimate_with_the_map_uses_its_declination_and_uncertainty(exported, tmp_path):
    flight, grid_path = exported
    rec = read_record(flight)
    out_map, out_plain = tmp_path / "map.csv", tmp_path / "plain.csv"
    for args, out in ((["--anomaly-map", str(grid_path)], out_map), ([], out_plain)):
        res = CliRunner().invoke(app, ["estimate", str(flight), "-o", str(out), *args])
        assert res.exit_code in (0, 3), res.output
    import pandas as pd

    fm, fp = pd.read_csv(out_map, comment="#"), pd.read_csv(out_plain, comment="#")
    for f in (fm, fp):
        assert {"heading_sigma_deg", "declination_sigma_deg"} <= set(f.columns)
        np.testing.assert_allclose(f["heading_sigma_deg"] ** 2,
                                   f["heading_mag_sigma_deg"] ** 2 + f["declination_sigma_deg"] ** 2,
                                   rtol=1e-6)
    # without a map: the WMM error model; with it: main field + map + temporal budget (smaller)
    assert fp["declination_sigma_deg"].median() > 2 * fm["declination_sigma_deg"].median()
    true_dec = rec.column("true_declination_deg")
    err_map = np.abs(fm["declination_deg"] - true_dec)
    err_plain = np.abs(fp["declination_deg"] - true_dec)
    assert np.sqrt(np.mean(err_map**2)) < 0.5 * np.sqrt(np.mean(err_plain**2))
    # the declination σ covers the declination error the estimate really made
    assert np.mean(err_map < 2 * fm["declination_sigma_deg"]) > 0.95
    assert np.mean(err_plain < 2 * fp["declination_sigma_deg"]) > 0.95


def test_true_heading_with_the_map_is_close_to_the_magnetic_heading():
    """Issue 12 acceptance (on the ideal-sensor flight, where the magnetic σ is honest): with
    the map the true-heading RMSE is within 1.5 × the magnetic RMSE plus the map's own
    declination error, and the true-heading σ covers the error."""
    rec, truth = simulate_with_truth("textbook", minutes=MINUTES)
    got = {}
    for label, grid in (("plain", None), ("map", truth.anomaly_grid)):
        est = estimate(rec, EstimateOptions(anomaly=grid))
        got[label] = evaluate(est.frame, rec)
    m, p = got["map"], got["plain"]
    assert m.true_heading_rmse_deg <= 1.5 * m.heading_rmse_deg + m.declination_rmse_deg, m
    assert m.true_heading_rmse_deg < p.true_heading_rmse_deg
    assert m.true_heading_inside_2sigma > 0.9, m
    assert p.true_heading_inside_2sigma > 0.9, p


def test_declination_sigma_budget():
    h = np.array([15000.0, 20000.0])
    np.testing.assert_allclose(declination_sigma_deg(h), wmm_declination_sigma_deg(h))
    with_map = declination_sigma_deg(h, np.array([0.0, 1.0]))
    assert np.all(with_map < wmm_declination_sigma_deg(h))
    assert with_map[0] == pytest.approx(np.hypot(0.05, np.degrees(20.0 / 15000.0)), rel=1e-9)
