"""Scenario schema, bundled scenarios, simulate() truth consistency, CLI commands."""

from __future__ import annotations

import textwrap

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from magheading.cli import app
from magheading.field.main import decimal_year, main_field
from magheading.frames import body_field, dcm_nav_to_body, wrap_angle
from magheading.record import TRUTH_COLUMNS, validate_frame, write_record
from magheading.scenario import (
    STREAMS,
    ScenarioError,
    list_scenarios,
    load_scenario,
    simulate,
    simulate_with_truth,
)

BUNDLED = ("seed-paper", "payload-release", "level-cruise", "compensation-box", "textbook")

BASE = """
[scenario]
name = "unit"
description = "unit-test scenario"
seed = 5
rate_hz = 5.0
start_utc = "2026-04-01T06:00:00Z"
field_model = "wmm2025"

[plan]
start_lat_deg = 50.0
start_lon_deg = 20.0
start_alt_m = 800.0
start_heading_true_deg = 10.0
speed_mps = 50.0

[[plan.segments]]
type = "straight"
duration_s = 5.0

[[plan.segments]]
type = "s_turns"
count = 1
bank_deg = 30.0
heading_amplitude_deg = 40.0

[[plan.segments]]
type = "climb"
duration_s = 20.0
vertical_speed_mps = 4.0
"""

NOISE_FREE = """
[carrier]
A = [[0.03, -0.02, 0.015], [0.025, -0.03, 0.02], [-0.01, 0.02, 0.04]]
p_nT = [2500.0, -1800.0, 3200.0]

[[carrier.events]]
time_s = 30.0
delta_A = [[0.01, 0.0, 0.0], [0.0, -0.01, 0.0], [0.0, 0.005, 0.0]]
delta_p_nT = [-400.0, 300.0, -200.0]

[fluxgate]
preset = "ideal"  # the textbook sensor set: these are exact identities of the ideal world
white_sigma_nT = 0.0
scale_error = [0.01, -0.005, 0.008]
nonorthogonality_deg = [0.2, -0.1, 0.3]
misalignment_deg = [0.5, -0.3, 1.0]
bias_nT = [150.0, -80.0, 60.0]
axis_map = "y,x,-z"

[ins]
preset = "ideal"
attitude_noise_deg = 0.0
"""


def _write(tmp_path, text, name="unit.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


# ---------------------------------------------------------------- bundled scenarios
def test_bundled_list_has_descriptions():
    names = dict(list_scenarios())
    for n in BUNDLED:
        assert n in names and len(names[n]) > 10


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_scenario_simulates_to_valid_record(name):
    rec = simulate(name, minutes=0.3)
    rep = validate_frame(rec.data, name)
    # the validator's "radians?" heuristic fires on short level stretches; nothing else may warn
    assert rep.ok and all("radians?" in w for w in rep.warnings), rep.lines()
    assert rec.has_truth
    assert all(c in rec.data for c in (*TRUTH_COLUMNS, "true_pitch_deg", "true_event", "time_utc"))
    assert rec.meta["scenario"] == name and "versions" in rec.meta
    assert rec.time_s[-1] == pytest.approx(18.0)
    # 10 Hz
    np.testing.assert_allclose(np.diff(rec.time_s), 0.1, atol=1e-9)


def test_bundled_durations_within_limits():
    from magheading.trajectory import plan_duration_s

    for name in BUNDLED:
        scn = load_scenario(name)
        assert plan_duration_s(scn.plan) <= 31 * 60
        assert scn.rate_hz == 10.0
    paper = load_scenario("seed-paper")
    assert 29 * 60 <= plan_duration_s(paper.plan) <= 31 * 60


def test_same_seed_identical_different_seed_differs():
    a = simulate("level-cruise", minutes=0.2)
    b = simulate("level-cruise", minutes=0.2)
    c = simulate("level-cruise", minutes=0.2, seed=12345)
    pd.testing.assert_frame_equal(a.data, b.data)
    assert not np.allclose(a.mag_nT, c.mag_nT)
    # level-cruise draws its carrier at random: a new seed gives new coefficients
    assert not np.allclose(a.true_coefficients()[1], c.true_coefficients()[1])
    assert c.meta["seed"] == 12345


def test_streams_are_independent(tmp_path):
    """Changing the INS noise must not change the fluxgate noise (separate seed streams)."""
    assert len(set(STREAMS)) == len(STREAMS)
    p1 = _write(tmp_path, BASE + "\n[ins]\nattitude_noise_deg = 0.05\n", "a.toml")
    p2 = _write(tmp_path, BASE + "\n[ins]\nattitude_noise_deg = 0.5\n", "b.toml")
    r1, r2 = simulate(p1), simulate(p2)
    np.testing.assert_array_equal(r1.mag_nT, r2.mag_nT)
    assert not np.allclose(r1.column("pitch_deg"), r2.column("pitch_deg"))


# ---------------------------------------------------------------- schema errors
@pytest.mark.parametrize(
    ("extra", "key"),
    [
        ("[scenario]\nsed = 3\n", None),  # handled below (duplicate table): use a new section
        ("[fluxgate]\nwhte_sigma_nT = 1.0\n", "fluxgate.whte_sigma_nT"),
        ("[ins]\nattitude_nosie_deg = 1.0\n", "ins.attitude_nosie_deg"),
        ("[carrier]\nP_nT = [1, 2, 3]\n", "carrier.P_nT"),
        ("[wind]\nspeed_mps = 3\n", "wind"),
        ('[anomaly]\nkind = "synthetic"\nrms = 10\n', "anomaly.synthetic.rms"),
    ],
)
def test_unknown_key_is_named(tmp_path, extra, key):
    if key is None:
        text = BASE.replace("seed = 5\n", "seed = 5\nsed = 3\n")
        key = "scenario.sed"
    else:
        text = BASE + "\n" + extra
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert key in msg and str(path) in msg


def test_unknown_segment_key_is_named(tmp_path):
    path = _write(tmp_path, BASE.replace("duration_s = 5.0", "duration_s = 5.0\nbank = 3"))
    with pytest.raises(ScenarioError, match=r"plan\.segments\[0\].*'bank'"):
        load_scenario(path)


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("rate_hz = 5.0", 'rate_hz = "fast"', "scenario.rate_hz"),
        ("rate_hz = 5.0", "rate_hz = -1.0", "scenario.rate_hz"),
        ('field_model = "wmm2025"', 'field_model = "wmm1990"', "scenario.field_model"),
        ("start_lat_deg = 50.0", "start_lat_deg = 95.0", "plan.start_lat_deg"),
        ('start_utc = "2026-04-01T06:00:00Z"', 'start_utc = "yesterday"', "scenario.start_utc"),
    ],
)
def test_bad_values_are_named(tmp_path, old, new, key):
    path = _write(tmp_path, BASE.replace(old, new))
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        load_scenario(path)


def test_bad_matrix_shape_and_missing_file(tmp_path):
    path = _write(tmp_path, BASE + "\n[carrier]\nA = [[1, 2], [3, 4]]\n")
    with pytest.raises(ScenarioError, match=r"carrier\.A.*3x3"):
        load_scenario(path)
    path = _write(tmp_path, BASE + '\n[anomaly]\nkind = "file"\npath = "nowhere.nc"\n')
    with pytest.raises(ScenarioError, match=r"anomaly\.path"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match="unknown scenario"):
        load_scenario("no-such-scenario")


def test_missing_required_key(tmp_path):
    path = _write(tmp_path, BASE.replace("start_lon_deg = 20.0\n", ""))
    with pytest.raises(ScenarioError, match=r"missing key 'plan\.start_lon_deg'"):
        load_scenario(path)


# ---------------------------------------------------------------- truth consistency
def test_noise_free_magnetometer_equals_effective_poisson(tmp_path):
    path = _write(tmp_path, BASE + NOISE_FREE)
    rec, truth = simulate_with_truth(path)
    d = rec.data
    psi_m = np.radians(d["true_heading_mag_deg"].to_numpy())
    pitch = np.radians(d["true_pitch_deg"].to_numpy())
    roll = np.radians(d["true_roll_deg"].to_numpy())
    inc = np.radians(d["true_inclination_deg"].to_numpy())
    total = d["true_field_nT"].to_numpy()
    h = body_field(psi_m, pitch, roll, total, inc)  # C_bn(ψ_m) T_m
    # ... equals C_bn(ψ_true) B_ned
    np.testing.assert_allclose(h, truth.earth_body_nT, atol=1e-6)
    a_eff, p_eff = rec.true_coefficients()
    expected = h + np.einsum("nij,nj->ni", a_eff, h) + p_eff
    np.testing.assert_allclose(rec.mag_nT, expected, atol=1e-6)
    # the sensor errors really are in the effective coefficients (not zero, not the raw ones)
    assert not np.allclose(a_eff, truth.A, atol=1e-4)
    # events: count and jump in the truth columns
    ev = d["true_event"].to_numpy()
    t = rec.time_s
    np.testing.assert_array_equal(ev, (t >= 30.0).astype(int))
    jump = p_eff[ev == 1][0] - p_eff[ev == 0][-1]
    assert np.linalg.norm(jump) == pytest.approx(np.linalg.norm([-400.0, 300.0, -200.0]), rel=0.05)
    # noise-free INS: measured attitude equals truth
    np.testing.assert_allclose(d["pitch_deg"], d["true_pitch_deg"], atol=1e-12)


def test_yaw_rate_column_follows_interval_convention(tmp_path):
    rec = simulate(_write(tmp_path, BASE + NOISE_FREE))
    d = rec.data
    psi = np.radians(d["true_heading_deg"].to_numpy())
    rate = np.radians(d["yaw_rate_dps"].to_numpy())
    dt = np.diff(rec.time_s)
    np.testing.assert_allclose(wrap_angle(psi[1:] - (psi[:-1] + rate[1:] * dt)), 0.0, atol=1e-9)
    ins = np.radians(d["ins_yaw_deg"].to_numpy())
    np.testing.assert_allclose(wrap_angle(np.diff(ins) - np.diff(psi)), 0.0, atol=1e-9)


def test_declination_inclination_truth_is_main_field_plus_anomaly(tmp_path):
    text = BASE + '\n[anomaly]\nkind = "synthetic"\nrms_nT = 200.0\ncorrelation_length_m = 2000.0\n'
    rec, truth = simulate_with_truth(_write(tmp_path, text))
    d = rec.data
    utc = pd.to_datetime(d["time_utc"], utc=True)
    years = decimal_year(utc.dt.tz_convert(None).to_numpy())
    mf = main_field(d["lat_deg"], d["lon_deg"], d["alt_m"], years, "wmm2025")
    b = mf.vector_ned_nT + truth.anomaly_ned_nT
    np.testing.assert_allclose(
        d["true_declination_deg"], np.degrees(np.arctan2(b[:, 1], b[:, 0])), atol=1e-9
    )
    np.testing.assert_allclose(
        d["true_inclination_deg"],
        np.degrees(np.arctan2(b[:, 2], np.hypot(b[:, 0], b[:, 1]))),
        atol=1e-9,
    )
    np.testing.assert_allclose(d["true_field_nT"], np.linalg.norm(b, axis=1), rtol=1e-12)
    # the anomaly is there and of the configured size (upward continued: smaller than 200 nT rms)
    proj = truth.anomaly_ned_nT @ (mf.vector_ned_nT[0] / mf.total_nT[0])
    assert 1.0 < np.sqrt(np.mean(proj**2)) < 400.0
    dd = d["true_declination_deg"] - np.degrees(mf.declination_rad)
    assert np.abs(dd).max() > 1e-3
    # true heading = magnetic heading + declination
    np.testing.assert_allclose(
        wrap_angle(
            np.radians(
                d["true_heading_deg"] - d["true_heading_mag_deg"] - d["true_declination_deg"]
            )
        ),
        0.0,
        atol=1e-9,
    )


def test_minutes_truncates_and_nav_to_body_consistent():
    rec, truth = simulate_with_truth("compensation-box", minutes=0.1)
    assert len(rec) == 61
    tr = truth.trajectory
    c = dcm_nav_to_body(tr.heading_rad, tr.pitch_rad, tr.roll_rad)
    b = truth.main_ned_nT + truth.anomaly_ned_nT + truth.temporal_ned_nT
    np.testing.assert_allclose(truth.earth_body_nT, np.einsum("nij,nj->ni", c, b), atol=1e-9)
    with pytest.raises(ScenarioError, match="minutes"):
        simulate("compensation-box", minutes=-1.0)


# ---------------------------------------------------------------- CLI
def test_cli_scenarios_and_simulate(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["scenarios"])
    assert res.exit_code == 0
    for n in BUNDLED:
        assert n in res.output
    out = tmp_path / "f.parquet"
    res = runner.invoke(
        app, ["simulate", str(_write(tmp_path, BASE)), "-o", str(out), "--seed", "9"]
    )
    assert res.exit_code == 0, res.output
    assert out.exists() and "rows" in res.output and "own field" in res.output
    res = runner.invoke(app, ["validate", str(out)])
    assert res.exit_code == 0 and "OK" in res.output
    res = runner.invoke(app, ["simulate", "no-such-scenario", "-o", str(out)])
    assert res.exit_code != 0 and "unknown scenario" in res.output


def test_cli_validate_names_renamed_column(tmp_path):
    rec = simulate(_write(tmp_path, BASE))
    df = rec.data.rename(columns={"mag_y_nT": "mag_Y_nt"})
    bad = tmp_path / "bad.csv"
    df.to_csv(bad, index=False)
    good = tmp_path / "good.csv"
    write_record(rec, good)
    runner = CliRunner()
    res = runner.invoke(app, ["validate", str(bad)])
    assert res.exit_code == 1
    assert "mag_y_nT" in res.output and "mag_Y_nt" in res.output
    res = runner.invoke(app, ["validate", str(good)])
    assert res.exit_code == 0


def test_file_anomaly_relative_path_constant_grid(tmp_path):
    """A uniform ΔT map has, at wavenumber zero, the vector ΔT·f along the main field."""
    from magheading.field.anomaly import AnomalyGrid, write_grid

    east = np.arange(-20_000.0, 20_001.0, 500.0)
    north = np.arange(-20_000.0, 20_001.0, 500.0)
    grid = AnomalyGrid(
        east_m=east,
        north_m=north,
        total_nT=np.full((north.size, east.size), 80.0),
        alt_m=0.0,
        origin_lat_deg=50.0,
        origin_lon_deg=20.0,
        name="uniform",
    )
    (tmp_path / "maps").mkdir()
    write_grid(grid, tmp_path / "maps" / "uniform.nc")
    text = BASE + '\n[anomaly]\nkind = "file"\npath = "maps/uniform.nc"\n'
    rec, truth = simulate_with_truth(_write(tmp_path, text))
    f = truth.main_ned_nT[0] / np.linalg.norm(truth.main_ned_nT[0])
    np.testing.assert_allclose(truth.anomaly_ned_nT, np.tile(80.0 * f, (len(rec), 1)), atol=0.5)
    t_main = np.linalg.norm(truth.main_ned_nT, axis=1)
    np.testing.assert_allclose(rec.column("true_field_nT") - t_main, 80.0, atol=0.5)
