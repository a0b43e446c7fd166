"""Issue 13 item 7: autopilot exports that keep what they can and say what they lose.

Simulated flights (magheading.scenario) at 71° dip with a carrier whose induced matrix has a
2.1° rotational part.  Coefficients come from `calibrate` (batch) on a compensation-box flight;
ArduPilot's and PX4's correction chains are re-implemented here from their definitions
(independently of magheading.calibration_export) and run on held-out flights.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from magheading.autopilot_chain import ExportFlight
from magheading.calibrate import CalibrationMethod, CalibrationOptions, calibrate
from magheading.calibration_export import RotationHandling, export_ardupilot, export_px4
from magheading.cli import app
from magheading.record import write_record
from magheading.scenario import scenario_from_dict, simulate

_SYM = np.array([[0.040, 0.020, -0.015], [0.020, -0.030, 0.020], [-0.015, 0.020, 0.050]])
_AXIS = np.array([0.6, 0.7, 0.39]) / np.linalg.norm([0.6, 0.7, 0.39])
_ROT = Rotation.from_rotvec(np.radians(2.1) * _AXIS).as_matrix()
A_TRUE = _ROT @ (np.eye(3) + _SYM) - np.eye(3)  # polar rotation of (I + A)⁻¹: 2.1°
P_TRUE = [3000.0, -2000.0, 4000.0]

CAL_PLAN = [{"type": "straight", "duration_s": 20.0},
            {"type": "compensation_box", "leg_s": 40.0, "cycles": 2, "first_heading_deg": 0.0},
            {"type": "orbit360", "bank_deg": 30.0}]
HELD_OUT = {
    "s-turns": ([{"type": "straight", "duration_s": 30.0},
                 {"type": "s_turns", "count": 4, "bank_deg": 30.0, "heading_amplitude_deg": 60.0},
                 {"type": "orbit360", "direction": -1, "bank_deg": 25.0}], 30.0),
    "box-45": ([{"type": "compensation_box", "leg_s": 40.0, "cycles": 2,
                 "first_heading_deg": 45.0, "roll_amplitude_deg": 15.0}], 200.0),
    "cruise": ([{"type": "straight", "duration_s": 120.0},
                {"type": "turn", "heading_change_deg": 135.0, "bank_deg": 20.0},
                {"type": "straight", "duration_s": 120.0}], 300.0),
}


def _scenario(segments, heading0_deg: float, name: str):
    return scenario_from_dict({
        "scenario": {"name": name, "seed": 1, "rate_hz": 10.0,
                     "start_utc": "2026-07-01T10:00:00Z", "field_model": "wmm2025"},
        # 55 N 30 E: inclination 70.8°
        "plan": {"start_lat_deg": 55.0, "start_lon_deg": 30.0, "start_alt_m": 1000.0,
                 "start_heading_true_deg": heading0_deg, "speed_mps": 60.0,
                 "segments": segments},
        "anomaly": {"kind": "none"},
        "carrier": {"A": A_TRUE.tolist(), "p_nT": P_TRUE},
        "fluxgate": {"preset": "ideal"},   # 10 nT white
        "ins": {"preset": "ideal"},        # 0.05° attitude noise
    })


def _flight(rec) -> ExportFlight:
    d = rec.data
    return ExportFlight.from_arrays(rec.mag_nT, np.radians(d["pitch_deg"]),
                                    np.radians(d["roll_deg"]),
                                    np.radians(d["true_heading_mag_deg"]))


@pytest.fixture(scope="module")
def flights():
    cal_rec = simulate(_scenario(CAL_PLAN, 0.0, "cal"), seed=3)
    assert abs(np.median(cal_rec.data["true_inclination_deg"]) - 71.0) < 0.5
    cal = calibrate(cal_rec, CalibrationOptions(method=CalibrationMethod.BATCH))
    assert cal.observable
    held = {k: _flight(simulate(_scenario(seg, h0, k), seed=11 + i))
            for i, (k, (seg, h0)) in enumerate(HELD_OUT.items())}
    repeat = _flight(simulate(_scenario(CAL_PLAN, 0.0, "repeat"), seed=99))
    return cal_rec, cal, _flight(cal_rec), held, repeat


# ----------------------------------------------------------- the chains, from their definitions
def _euler321(roll_deg, pitch_deg, yaw_deg):
    """ArduPilot Matrix3::from_euler / PX4 Dcm(Euler) written out."""
    r, p, y = np.radians([roll_deg, pitch_deg, yaw_deg])
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
                     [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
                     [-sp, sr * cp, cr * cp]])


def _ardupilot_chain(params, raw_sensor):
    """rotate_field (COMPASS_ORIENT: none or custom 1) then correct_field: M·(s·(raw + OFS))."""
    c = np.eye(3)
    if params.get("COMPASS_ORIENT") == 101:
        c = _euler321(params["CUST_ROT1_ROLL"], params["CUST_ROT1_PITCH"],
                      params["CUST_ROT1_YAW"])
    ofs = np.array([params[f"COMPASS_OFS_{a}"] for a in "XYZ"]) * 100.0  # mG -> nT
    d = [params[f"COMPASS_DIA_{a}"] for a in "XYZ"]
    o = [params[f"COMPASS_ODI_{a}"] for a in "XYZ"]
    m = np.array([[d[0], o[0], o[1]], [o[0], d[1], o[2]], [o[1], o[2], d[2]]])
    s = params.get("COMPASS_SCALE", 1.0)
    s = s if 1 / 1.5 <= s <= 1.5 else 1.0
    return np.array([m @ (s * (c @ v + ofs)) for v in raw_sensor])


def _px4_chain(params, raw_sensor):
    """calibration::Magnetometer::Correct with CAL_MAG0_ROT = none: S·(raw − OFF)."""
    off = np.array([params[f"CAL_MAG0_{a}OFF"] for a in "XYZ"]) * 1e5  # gauss -> nT
    d = [params[f"CAL_MAG0_{a}SCALE"] for a in "XYZ"]
    xo, yo, zo = (params[f"CAL_MAG0_{a}ODIAG"] for a in "XYZ")
    s = np.array([[d[0], xo, yo], [xo, d[1], zo], [yo, zo, d[2]]])
    return np.array([s @ (v - off) for v in raw_sensor])


def _heading_error_deg(corrected, flight: ExportFlight):
    """Tilt-compensated heading (level the field with the attitude, scipy) minus the truth."""
    lev = Rotation.from_euler("ZYX", np.column_stack(
        [np.zeros(len(flight)), flight.pitch_rad, flight.roll_rad])).apply(corrected)
    psi = np.arctan2(-lev[:, 1], lev[:, 0])
    e = np.degrees(psi - flight.heading_rad)
    return (e + 180.0) % 360.0 - 180.0


def _full_model(cal, flight: ExportFlight):
    return np.linalg.solve(np.eye(3) + cal.A, (flight.mag_body_nT - cal.p_nT).T).T


# ------------------------------------------------------------------------------------- tests
def test_ardupilot_chain_matches_the_full_model_on_held_out_flights(flights):
    _, cal, cal_flight, held, _ = flights
    assert cal.rotation_angle_deg == pytest.approx(2.1, abs=0.05)
    custom = export_ardupilot(cal.A, cal.p_nT, flight=cal_flight)
    polar = export_ardupilot(cal.A, cal.p_nT, rotation=RotationHandling.POLAR)
    assert custom.params["COMPASS_ORIENT"] == 101 and custom.params["CUST_ROT_ENABLE"] == 1
    chk = custom.check
    assert chk is not None and chk.full_model is not None
    assert abs(chk.heading.std_deg - chk.full_model.std_deg) < 1e-6  # on the calibration flight
    assert chk.direction_max_deg < 1e-4 and chk.field_rel_max < 1e-9
    for name, fl in held.items():
        e_full = _heading_error_deg(_full_model(cal, fl), fl)
        e_ap = _heading_error_deg(_ardupilot_chain(custom.params, fl.mag_body_nT), fl)
        e_sym = _heading_error_deg(_ardupilot_chain(polar.params, fl.mag_body_nT), fl)
        assert 0.05 < np.std(e_full) < 0.3, name   # attitude noise × tan I
        assert abs(np.std(e_ap) - np.std(e_full)) < 0.05, name
        assert np.abs(e_ap - e_full).max() < 1e-4, name
        # what the old export gave: the rotation dropped costs degrees (the test can fail)
        assert np.std(e_sym) > np.std(e_full) + 1.0, (name, np.std(e_sym))


def test_px4_reported_heading_error_matches_an_independent_computation(flights):
    _, cal, cal_flight, held, repeat = flights
    ex = export_px4(cal.A, cal.p_nT, flight=cal_flight)
    assert ex.rotation is RotationHandling.HEADING_FIT and ex.check is not None
    assert ex.check.reference == "reference heading"
    reported = ex.check.heading
    polar = export_px4(cal.A, cal.p_nT, rotation=RotationHandling.POLAR, flight=cal_flight)
    assert polar.check is not None
    # the fit keeps much more of the heading than the polar factor
    assert reported.std_deg < 0.5 * polar.check.heading.std_deg
    assert reported.rms_deg < 0.5 * polar.check.heading.rms_deg
    for fl in (cal_flight, repeat):
        e = _heading_error_deg(_px4_chain(ex.params, fl.mag_body_nT), fl)
        assert reported.std_deg == pytest.approx(np.std(e), rel=0.10)
        assert reported.max_abs_deg == pytest.approx(np.abs(e).max(), rel=0.10)
        assert reported.mean_deg == pytest.approx(np.mean(e), rel=0.10)
    # it is a real loss, not a rounding: the full model is far better on the same flight
    e_full = _heading_error_deg(_full_model(cal, cal_flight), cal_flight)
    assert reported.std_deg > 2.0 * np.std(e_full)
    # and the report says what the export does off the flight's attitudes
    assert ex.level_check is not None and ex.turn_check is not None
    for name, fl in held.items():
        e = _heading_error_deg(_px4_chain(ex.params, fl.mag_body_nT), fl)
        assert np.abs(e).max() < 2.0 * max(ex.turn_check.heading.max_abs_deg,
                                            reported.max_abs_deg), name


def test_cli_reports_the_chain_heading_error_not_a_level_offset(flights, tmp_path):
    cal_rec = flights[0]
    path = write_record(cal_rec, tmp_path / "cal.csv")
    runner = CliRunner()
    out = tmp_path / "c.param"
    res = runner.invoke(app, ["calibrate", str(path), "--export", "ardupilot", "-o", str(out),
                              "--method", "batch"])
    assert res.exit_code == 0, res.output
    assert "level heading offset" not in res.output
    assert "ardupilot chain vs full model, this flight: heading error std 0.000 deg" in res.output
    params = {k: float(v) for k, v in (ln.split(",") for ln in out.read_text().splitlines()
                                      if not ln.startswith("#"))}
    assert params["COMPASS_ORIENT"] == 101 and "CUST_ROT1_YAW" in params
    out = tmp_path / "c.params"
    res = runner.invoke(app, ["calibrate", str(path), "--export", "px4", "-o", str(out),
                              "--method", "batch"])
    assert res.exit_code == 0, res.output
    line = next(ln for ln in res.output.splitlines() if "px4 chain vs full model, this flight"
                in ln)
    std = float(line.split("heading error std ")[1].split(" deg")[0])
    assert 0.2 < std < 2.0, line
    assert "cannot be carried" in res.output
