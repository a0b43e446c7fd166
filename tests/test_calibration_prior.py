"""Calibrate once, fly many (issue 13, item 5): `estimate --calibration CAL.json` starts from
the saved coefficients and their covariance; `--fixed-calibration` holds them."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from magheading.calibrate import calibration_prior
from magheading.cli import app
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.start import initial_state
from magheading.record import write_record
from magheading.scenario import simulate


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    cal_flight = write_record(simulate("textbook", seed=5, minutes=6), d / "cal.csv")
    other = simulate("textbook", seed=6, minutes=3)
    fly = write_record(other, d / "fly.csv")
    cal = d / "cal.json"
    r = CliRunner().invoke(app, ["calibrate", str(cal_flight), "--export", "json", "-o",
                                 str(cal)])
    assert r.exit_code == 0, r.output
    return d, cal, fly, other


def _heading_err(frame: pd.DataFrame, rec) -> np.ndarray:
    return (frame["heading_mag_deg"].to_numpy() - rec.column("true_heading_mag_deg")
            + 180.0) % 360.0 - 180.0


def test_prior_carries_the_saved_coefficients_and_covariance(flights):
    _, cal, _, other = flights
    doc = json.loads(cal.read_text())
    cfg = calibration_prior(cal)
    x0, P0 = initial_state(prepare_inputs(other), cfg)
    np.testing.assert_allclose(x0[3:12], np.ravel(doc["A"]))
    np.testing.assert_allclose(x0[12:15], doc["p_nT"])
    C = np.asarray(doc["covariance"])
    np.testing.assert_allclose(P0[3:15, 3:15], 0.5 * (C + C.T))
    fixed = calibration_prior(cal, fixed=True)
    _, Pf = initial_state(prepare_inputs(other), fixed)
    assert np.all(Pf[3:15, 3:15] == 0.0) and np.all(fixed.q_rate[3:15] == 0.0)


def test_estimate_from_a_calibration_starts_better_and_fixed_holds_it(flights):
    d, cal, fly, other = flights
    run = CliRunner().invoke
    outs = {}
    for name, extra in (("cold", []), ("cal", ["--calibration", str(cal)]),
                        ("fixed", ["--calibration", str(cal), "--fixed-calibration"])):
        out = d / f"{name}.csv"
        r = run(app, ["estimate", str(fly), "-o", str(out), *extra])
        assert r.exit_code in (0, 3), r.output
        outs[name] = pd.read_csv(out)
    t = other.time_s
    early = (t > 10.0) & (t < 100.0)  # inside the start window: the plain EKF from its prior
    rms = {k: float(np.sqrt(np.mean(_heading_err(f, other)[early] ** 2))) for k, f in outs.items()}
    assert rms["cal"] < 0.5 * rms["cold"], rms
    doc = json.loads(cal.read_text())
    f = outs["fixed"]
    # held exactly (the table's CSV keeps 9 significant digits)
    np.testing.assert_allclose(f["P_nT"].to_numpy(), doc["p_nT"][0], rtol=1e-8)
    np.testing.assert_allclose(f["a"].to_numpy(), doc["A"][0][0], rtol=1e-8, atol=1e-12)
    assert np.all(f["P_nT_sigma"].to_numpy() == 0.0)


def test_bad_calibration_files_are_named(flights, tmp_path):
    _, cal, fly, _ = flights
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"A": [[0, 0, 0]] * 3}))
    r = CliRunner().invoke(app, ["estimate", str(fly), "-o", str(tmp_path / "e.csv"),
                                 "--calibration", str(bad)])
    assert r.exit_code == 2 and "bad.json" in r.output and "p_nT" in r.output
    r = CliRunner().invoke(app, ["estimate", str(fly), "-o", str(tmp_path / "e.csv"),
                                 "--fixed-calibration"])
    assert r.exit_code == 2 and "--calibration" in r.output
    r = CliRunner().invoke(app, ["estimate", str(fly), "-o", str(tmp_path / "e.csv"),
                                 "--filter", "batch", "--calibration", str(cal)])
    assert r.exit_code == 2 and "batch" in r.output
