"""The real-data suite (issue "Real flights", item 7): scoring rules, and the default estimator
on an undisturbed BROAD trial with one set of defaults (skipped without ../shared/data)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from magheading.analysis.realdata import score_frame, suite_markdown


def test_scoring_removes_one_constant_offset_and_skips_steep_rows():
    n = 200
    ref = np.linspace(-170.0, 170.0, n)
    rng = np.random.default_rng(2)
    err = 0.5 * rng.standard_normal(n)
    frame = pd.DataFrame({"heading_mag_deg": (ref + 37.0 + err) % 360.0,
                          "heading_mag_sigma_deg": np.full(n, 0.5)})
    pitch = np.zeros(n)
    pitch[:20] = 60.0  # near gimbal lock: not scored
    sc = score_frame(frame, ref, pitch, np.zeros(n))
    assert sc["rows"] == n - 20
    assert sc["offset_deg"] == pytest.approx(37.0, abs=0.2)
    e = err[20:] - np.mean(err[20:])
    assert sc["rms_deg"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=0.02)
    # σ = the error spread: about 95 % inside 2σ
    assert 0.9 <= sc["inside_2sigma"] <= 0.99
    with pytest.raises(ValueError, match="45"):
        score_frame(frame, ref, np.full(n, 80.0), np.zeros(n))


def test_settled_offset_is_fitted_after_the_start_window():
    """Converging rows with large errors (and σ) shift the plain offset; the settled offset is
    fitted on the rows after the start window only, and scores the same rows."""
    n = 400
    ref = np.linspace(-170.0, 170.0, n)
    rng = np.random.default_rng(3)
    err = 0.3 * rng.standard_normal(n)
    sig = np.full(n, 0.3)
    warm = np.zeros(n, bool)
    warm[:130] = True
    err[:130] += 4.0  # the start window: 4° off, with a σ that covers it
    sig[:130] = 3.0
    frame = pd.DataFrame({"heading_mag_deg": (ref + 10.0 + err) % 360.0,
                          "heading_mag_sigma_deg": sig, "warmup": warm})
    sc = score_frame(frame, ref, np.zeros(n), np.zeros(n))
    assert sc["offset_deg"] > 11.0  # pulled by a third of the rows
    assert sc["inside_2sigma"] < 0.5  # the settled rows now sit 1.3° (4σ) off
    assert sc["inside_2sigma_settled_offset"] > 0.9
    assert sc["rows"] == n
    # without a warmup column both are the same
    plain = score_frame(frame.drop(columns="warmup"), ref, np.zeros(n), np.zeros(n))
    assert plain["inside_2sigma_settled_offset"] == plain["inside_2sigma"]


@pytest.mark.shared_data
def test_default_estimator_on_an_undisturbed_trial(shared_data):
    from magheading.analysis.realdata import run_trial

    path = sorted((shared_data / "broad").glob("07_undisturbed_*"))
    if not path:
        pytest.skip("BROAD trial 07 not in ../shared/data")
    sc = run_trial(path[0], downsample_hz=28.6)
    assert sc.samples > 5000 and sc.scored_rows > 0.5 * sc.samples
    # the adaptive noise keeps the MEMS magnetometer's updates (the fixed 10-nT noise gated
    # 95 % of them, with a mean NIS near 6000)
    assert sc.gated_share <= 0.20
    assert sc.mean_nis is not None and 0.3 < sc.mean_nis < 10.0
    assert np.isfinite(sc.heading_rms_deg) and sc.health_verdict in ("ok", "degraded", "lost")
    md = suite_markdown({"test": [sc]}, "pytest")
    assert "| 07 |" in md and "inside 2σ" in md


def test_rest_minus_motion_is_the_difference_of_the_settled_means():
    """An estimate 1° high in motion and 1° low at rest (after the start window) gives −2°
    whatever the offset; the window's rows do not count; no flag, no number."""
    n = 600
    ref = np.linspace(-170.0, 170.0, n)
    moving = (np.arange(n) // 50) % 2 == 1
    warm = np.arange(n) < 100
    err = np.where(moving, 1.0, -1.0)
    err[warm] = 9.0  # the window's rows would move either mean
    frame = pd.DataFrame({"heading_mag_deg": (ref + 25.0 + err) % 360.0,
                          "heading_mag_sigma_deg": np.full(n, 1.0), "warmup": warm})
    sc = score_frame(frame, ref, np.zeros(n), np.zeros(n), moving)
    assert sc["rest_minus_motion_deg"] == pytest.approx(-2.0, abs=1e-9)
    assert score_frame(frame, ref, np.zeros(n), np.zeros(n))["rest_minus_motion_deg"] is None
    # all rows in motion: nothing to compare
    still = score_frame(frame, ref, np.zeros(n), np.zeros(n), np.ones(n, bool))
    assert still["rest_minus_motion_deg"] is None


def _still_frame(n: int, t: np.ndarray) -> pd.DataFrame:
    from magheading.estimation.output import COEFF_COLUMNS

    cols = {c: np.zeros(n) for c in COEFF_COLUMNS}
    return pd.DataFrame({"time_s": t, "field_nT": np.full(n, 50000.0),
                         "inclination_deg": np.full(n, 68.0), **cols})


def test_local_field_sigma_follows_a_modulus_departure_and_stays_zero_in_noise():
    """A 900-nT stronger field from 120 to 160 s (the sensor set down on a magnetic support)
    gives about 900 nT / H of σ there, and nothing on the noise before it."""
    from magheading.analysis.health import local_field_sigma_deg

    rng = np.random.default_rng(5)
    t = np.arange(0.0, 200.0, 0.1)
    n = t.size
    u = np.array([0.3, 0.2, 0.93])
    u /= np.linalg.norm(u)
    modulus = 50000.0 + 50.0 * rng.standard_normal(n)
    step = (t >= 120.0) & (t < 160.0)
    modulus[step] += 900.0
    mag = modulus[:, None] * u
    loc = local_field_sigma_deg(_still_frame(n, t), mag)
    H = 50000.0 * np.cos(np.radians(68.0))
    assert np.all(loc >= 0.0)
    quiet = (t > 10.0) & (t < 119.0)
    assert np.mean(loc[quiet] > 0.0) < 0.05  # a 3-σ band: rare and small in noise
    assert np.max(loc[quiet]) < 0.1
    inside = (t > 130.0) & (t < 159.0)
    expected = np.degrees(900.0 / H)
    assert 0.6 * expected < np.median(loc[inside]) < 1.05 * expected
