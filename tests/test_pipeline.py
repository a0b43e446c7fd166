"""The robust, causal pipeline behind ``magheading estimate`` (issue "One filter engine", item 3).

A corrupted flight (a 10 s NaN block, 10 µT spikes, one duplicated timestamp) through the CLI with
default options: one row per input row, faults flagged, and after each fault the heading is back
inside 2σ within 10 s — as good as the same flight without faults.  A divergence restart never
rewrites a row already produced.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from magheading.cli import EXIT_UNRELIABLE, app
from magheading.estimation.api import EstimateOptions
from magheading.pipeline import estimate_robust
from magheading.scenario import simulate

MAG = ["mag_x_nT", "mag_y_nT", "mag_z_nT"]


@pytest.fixture(scope="module")
def flight():
    # the fault machinery is tested on the ideal-sensor flight (issue 12: seed-paper is realistic)
    return simulate("textbook", seed=21, minutes=6)


def _corrupt(df: pd.DataFrame, rng: np.random.Generator) -> tuple[pd.DataFrame, dict[str, float]]:
    df = df.copy()
    t = df["time_s"].to_numpy()
    df.loc[(t >= 200) & (t < 210), MAG] = np.nan
    for k in (2500, 2600, 2700):
        df.loc[k, MAG] = df.loc[k, MAG].to_numpy() + 10000.0 * rng.choice([-1.0, 1.0], 3)
    dup = 3000
    df = pd.concat([df.iloc[:dup + 1], df.iloc[dup:dup + 1], df.iloc[dup + 1:]])
    return df.reset_index(drop=True), {"nan_block": 210.0, "spikes": float(t[2700]),
                                       "duplicate": float(t[dup])}


def _err_sigma(frame: pd.DataFrame, truth_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    err = (frame["heading_mag_deg"].to_numpy(float) - truth_deg + 180.0) % 360.0 - 180.0
    return err, frame["heading_mag_sigma_deg"].to_numpy(float)


def test_corrupted_flight_through_the_cli(flight, tmp_path):
    bad, ends = _corrupt(flight.data, np.random.default_rng(4))
    src = tmp_path / "bad.csv"
    bad.to_csv(src, index=False)
    out = tmp_path / "est.csv"
    res = CliRunner().invoke(app, ["estimate", str(src), "-o", str(out)])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    assert summary["faults"]["missing_mag"] == 100
    assert summary["faults"]["duplicate_time"] == 1
    assert summary["faults"]["spike"] == 3
    fr = pd.read_csv(out, keep_default_na=False, na_values=[""])
    assert len(fr) == len(bad)
    np.testing.assert_array_equal(fr["input_row"], np.arange(len(bad)))
    assert fr["fault"].astype(str).str.contains("missing_mag").sum() == 100
    assert (fr["fault"].astype(str).str.contains("duplicate_time")).sum() == 1

    # reference: the same flight without faults, same pipeline
    clean = estimate_robust(flight, EstimateOptions()).frame
    keep = ~bad["time_s"].duplicated().to_numpy()  # the duplicate repeats its twin's row
    t = bad["time_s"].to_numpy(float)[keep]
    err, sig = _err_sigma(fr[keep], bad["true_heading_mag_deg"].to_numpy(float)[keep])
    err0, sig0 = _err_sigma(clean, flight.column("true_heading_mag_deg"))
    t0 = flight.time_s
    for name, t_end in ends.items():
        m = (t >= t_end + 10.0) & (t < t_end + 40.0)
        m0 = (t0 >= t_end + 10.0) & (t0 < t_end + 40.0)
        inside = float(np.mean(np.abs(err[m]) <= 2.0 * sig[m]))
        inside0 = float(np.mean(np.abs(err0[m0]) <= 2.0 * sig0[m0]))
        assert inside >= 0.85, (name, inside)
        assert inside >= inside0 - 0.05, (name, inside, inside0)
        # no lasting mark of the fault: the error is the clean run's within a fraction of σ
        assert np.sqrt(np.mean((err[m] - err0[m0]) ** 2)) < 0.5 * np.mean(sig0[m0]), name


def test_divergence_restart_never_rewrites_rows(flight):
    """A step of the own field (a magnet attached) makes the filter diverge; the pipeline
    restarts at the declaration, and every row before the step is what it was."""
    df = flight.data.copy()
    t = df["time_s"].to_numpy()
    step_at = 240.0
    after = t >= step_at
    df.loc[after, MAG] = df.loc[after, MAG].to_numpy() + np.array([6000.0, -5000.0, 4000.0])
    a = estimate_robust(flight, EstimateOptions()).frame
    b_res = estimate_robust(df, EstimateOptions())
    b = b_res.frame
    n = int(np.argmax(after))
    for c in ("heading_mag_deg", "heading_mag_sigma_deg", "P_nT", "nis"):
        np.testing.assert_array_equal(a[c].to_numpy()[:n], b[c].to_numpy()[:n])
    restarts = [r for r in b_res.report.restarts if r.reason.value == "divergence"]
    assert restarts, b_res.report.lines()
    assert restarts[0].time_s > step_at
    # the restart carries the heading over the divergence with its σ (HealthConfig.
    # restart_heading_propagated): the recovered filter keeps the heading in straight flight,
    # where heading and the new permanent field stay confounded.  Measured 2026-12-21 on seeds
    # 21-25 of this flight from 60 s after the restart: RMS 0.02-0.11 deg at σ 0.21 deg, all
    # inside 2σ; with the restart σ of 5 deg the window refits walked 1.8 deg RMS away at a
    # claimed 1.2 deg (seed 21: 2.6 deg, none inside 2σ)
    assert restarts[0].heading_sigma0_deg < 1.0
    err, sig = _err_sigma(b, flight.column("true_heading_mag_deg"))
    m = t > restarts[0].time_s + 60.0
    assert np.mean(np.abs(err[m]) <= 2.0 * sig[m]) >= 0.8
    assert np.sqrt(np.mean(err[m] ** 2)) < 0.5  # the diverged rows were 11.7 deg off


def test_options_that_do_not_apply_are_errors(flight, tmp_path):
    src = tmp_path / "f.csv"
    flight.data.iloc[:600].to_csv(src, index=False)
    out = str(tmp_path / "e.csv")
    run = CliRunner().invoke
    r = run(app, ["estimate", str(src), "-o", out, "--filter", "batch", "--lag"])
    assert r.exit_code == 2 and "--lag" in r.output and "--filter batch" in r.output
    r = run(app, ["estimate", str(src), "-o", out, "--filter", "glr", "--checkpoint",
                  str(tmp_path / "ck")])
    assert r.exit_code == 2 and "--checkpoint" in r.output and "glr" in r.output
    r = run(app, ["estimate", str(src), "-o", out, "--filter", "nonsense"])
    assert r.exit_code == 2 and "anchored" in r.output
    r = run(app, ["estimate", str(src), "-o", out, "--filter", "EKF"])  # case-insensitive
    assert r.exit_code in (0, EXIT_UNRELIABLE), r.output
    assert json.loads(r.stdout[r.stdout.index("{"):r.stdout.rindex("}") + 1])["estimator"] == "ekf"


def test_unreliable_result_exits_3_with_a_warning(flight, tmp_path):
    """A finished estimate whose health verdict is not ok exits with the documented code and
    says why on stderr; the table is still written."""
    df = flight.data.copy()
    t = df["time_s"].to_numpy()
    # the magnetometer drops out for 20 s of every 30 after the start: most rows dead-reckon
    dead = (t > 150.0) & ((t % 30.0) < 20.0)
    df.loc[dead, MAG] = np.nan
    src = tmp_path / "bad.csv"
    df.to_csv(src, index=False)
    out = tmp_path / "e.csv"
    r = CliRunner().invoke(app, ["estimate", str(src), "-o", str(out)])
    summary = json.loads(r.stdout[r.stdout.index("{"):r.stdout.rindex("}") + 1])
    if summary["health_verdict"] == "ok":  # the test must be able to fail: say what happened
        raise AssertionError(f"a hopeless log was judged ok: {summary['health']}")
    assert r.exit_code == EXIT_UNRELIABLE
    assert "warning" in r.stderr and summary["health_verdict"] in r.stderr
    assert out.exists() and len(pd.read_csv(out)) == len(df)


def test_verdict_starts_after_the_first_start_window_not_at_leading_rows():
    """Leading rows without an estimate (no attitude yet) do not pull the start window into the
    verdict: a flight that is fine after its window is ``ok``."""
    import pandas as pd

    from magheading.pipeline import health_verdict

    health = ["lost"] * 20 + ["degraded"] * 300 + ["ok"] * 300
    warm = [False] * 20 + [True] * 300 + [False] * 300
    assert health_verdict(pd.DataFrame({"health": health, "warmup": warm})) == "ok"
    # and a flight that is bad after its window stays degraded
    health_bad = ["lost"] * 20 + ["ok"] * 300 + ["degraded"] * 300
    assert health_verdict(pd.DataFrame({"health": health_bad, "warmup": warm})) == "degraded"


def test_a_local_field_the_model_lacks_widens_the_heading_sigma():
    """The pipeline's health step combines ``local_field_sigma_deg`` into the heading σ (and so
    into the true heading's): a 900-nT stronger field at 120–160 s, which the rows' field
    state does not follow (a MEMS-like 300-nT noise: no update is gated), gives about
    900 nT / H there and nothing elsewhere."""
    from magheading.analysis.health import local_field_sigma_deg
    from magheading.estimation.output import COEFF_COLUMNS
    from magheading.pipeline import _add_health

    rng = np.random.default_rng(8)
    t = np.arange(0.0, 200.0, 0.1)
    n = t.size
    u = np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93])
    modulus = 50000.0 + 300.0 * rng.standard_normal(n)
    spot = (t >= 120.0) & (t < 160.0)
    modulus[spot] += 900.0
    mag = modulus[:, None] * u
    full = pd.DataFrame({
        "time_s": t, "heading_mag_deg": np.full(n, 10.0), "heading_mag_sigma_deg": 0.3,
        "declination_deg": 5.0, "declination_sigma_deg": 0.4, "heading_sigma_deg": 0.5,
        "field_nT": 50000.0, "inclination_deg": 68.0, "nis": 3.0, "gated": False,
        "warmup": t < 20.0,
        **{c: 0.0 for c in COEFF_COLUMNS}})
    _add_health(full, 25.0, mag)
    loc = full["local_field_sigma_deg"].to_numpy()
    np.testing.assert_allclose(loc, local_field_sigma_deg(full, mag), rtol=0, atol=0)
    s0 = 0.3 * full["sigma_inflation"].to_numpy()
    np.testing.assert_allclose(full["heading_mag_sigma_deg"], np.hypot(s0, loc), rtol=1e-12)
    np.testing.assert_allclose(full["heading_sigma_deg"],
                               np.hypot(np.hypot(s0, loc), 0.4), rtol=1e-12)
    H = 50000.0 * np.cos(np.radians(68.0))
    inside = (t > 128.0) & (t < 159.0)
    assert 0.5 < np.median(loc[inside]) / np.degrees(900.0 / H) < 1.05
    assert np.mean(loc[(t > 30.0) & (t < 119.0)] > 0.0) < 0.05
