"""Autopilot calibration export: ArduPilot's / PX4's own correction applied to simulated raw
fields must return the true field (exactly where the target can hold the correction: ArduPilot
with a custom sensor rotation), and what a target cannot hold is measured through its chain."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from magheading.calibration_export import (
    ParamFormat,
    apply_ardupilot,
    apply_px4,
    from_ardupilot,
    from_px4,
    split_correction,
    to_ardupilot,
    to_px4,
    write_param_file,
)
from magheading.frames import body_field, tilt_compensated_heading


def _fields(rng, n=400):
    yaw = rng.uniform(-np.pi, np.pi, n)
    pitch = np.radians(rng.uniform(-20, 20, n))
    roll = np.radians(rng.uniform(-35, 35, n))
    return body_field(yaw, pitch, roll, 52000.0, np.radians(66.0))


def _sym_a(rng):
    b = rng.normal(0, 0.04, (3, 3))
    return 0.5 * (b + b.T)


P = np.array([3200.0, -1800.0, 950.0])


def test_ardupilot_symmetric_roundtrip():
    rng = np.random.default_rng(1)
    a = _sym_a(rng)
    h = _fields(rng)
    raw = h @ (np.eye(3) + a).T + P
    params = to_ardupilot(a, P)
    assert set(params) >= {"COMPASS_OFS_X", "COMPASS_DIA_Z", "COMPASS_ODI_Y", "COMPASS_SCALE"}
    assert np.isclose(params["COMPASS_OFS_X"], -P[0] / 100.0)  # mG, added before the matrix
    corrected = apply_ardupilot(params, raw)
    rel = np.linalg.norm(corrected - h, axis=1) / np.linalg.norm(h, axis=1)
    assert rel.max() < 0.01
    assert rel.max() < 1e-9  # exact for a symmetric (I+A)⁻¹
    a2, p2 = from_ardupilot(params)
    assert np.allclose(a2, a, atol=1e-12) and np.allclose(p2, P)


def test_ardupilot_second_compass_names():
    params = to_ardupilot(np.zeros((3, 3)), P, compass_index=2)
    assert "COMPASS_OFS2_X" in params and "COMPASS_DIA2_Y" in params
    with pytest.raises(ValueError):
        to_ardupilot(np.zeros((3, 3)), P, compass_index=4)


def test_rotational_part_is_reported():
    rng = np.random.default_rng(2)
    a_sym = _sym_a(rng)
    rot_deg = 3.0
    # carrier with a pure rotation about body z on top of symmetric soft iron
    c_rot = Rotation.from_euler("z", rot_deg, degrees=True).as_matrix()
    a = c_rot @ (np.eye(3) + a_sym) - np.eye(3)
    split = split_correction(a)
    assert np.isclose(split.rotation_angle_deg, rot_deg, atol=1e-6)
    h = _fields(rng)
    raw = h @ (np.eye(3) + a).T + P
    corrected = apply_ardupilot(to_ardupilot(a, P), raw)
    # magnitude kept exactly; direction wrong by the reported angle
    assert np.allclose(np.linalg.norm(corrected, axis=1), np.linalg.norm(h, axis=1), rtol=1e-9)
    ang = np.degrees(
        np.arccos(np.clip(np.sum(corrected * h, axis=1) / np.linalg.norm(h, axis=1) ** 2, -1, 1))
    )
    # rotation about body z by α moves a vector at angle β from z by 2·asin(sin β · sin(α/2))
    beta = np.arccos(h[:, 2] / np.linalg.norm(h, axis=1))
    expect = np.degrees(2.0 * np.arcsin(np.sin(beta) * np.sin(np.radians(rot_deg) / 2.0)))
    assert np.allclose(ang, expect, atol=1e-5)
    assert np.allclose(split.rotation_vector_deg[:2], 0.0, atol=1e-9)
    # level flight: the heading offset the autopilot would show matches the report
    yaw = np.linspace(-np.pi, np.pi, 73, endpoint=False)
    h_lvl = body_field(yaw, 0.0, 0.0, 52000.0, np.radians(66.0))
    raw_lvl = h_lvl @ (np.eye(3) + a).T + P
    c_lvl = apply_ardupilot(to_ardupilot(a, P), raw_lvl)
    dpsi = np.degrees(tilt_compensated_heading(c_lvl, 0.0, 0.0) - yaw)
    dpsi = (dpsi + 180.0) % 360.0 - 180.0
    assert np.allclose(dpsi, split.heading_offset_deg, atol=1e-6)
    assert abs(split.heading_offset_deg) == pytest.approx(rot_deg, abs=1e-6)


def test_px4_roundtrip_with_sensor_rotation():
    rng = np.random.default_rng(3)
    a = _sym_a(rng)
    rot = Rotation.from_euler("z", 90.0, degrees=True).as_matrix()  # sensor → body
    h = _fields(rng)
    raw_body = h @ (np.eye(3) + a).T + P
    raw_sensor = raw_body @ rot  # rows: Rᵀ r
    params = to_px4(a, P, mag_index=1, sensor_to_body=rot)
    assert "CAL_MAG1_XOFF" in params and "CAL_MAG1_ZODIAG" in params
    corrected = apply_px4(params, raw_sensor, mag_index=1, sensor_to_body=rot)
    rel = np.linalg.norm(corrected - h, axis=1) / np.linalg.norm(h, axis=1)
    assert rel.max() < 0.01
    a2, p2 = from_px4(params, mag_index=1, sensor_to_body=rot)
    assert np.allclose(a2, a, atol=1e-12) and np.allclose(p2, P)
    # offsets in gauss, subtracted (opposite sign to ArduPilot)
    p0 = to_px4(a, P)
    assert np.isclose(p0["CAL_MAG0_XOFF"], P[0] / 1e5)


def test_param_files(tmp_path):
    params = to_ardupilot(np.zeros((3, 3)), P)
    f1 = write_param_file(params, tmp_path / "c.param", ParamFormat.ARDUPILOT)
    lines = [ln for ln in f1.read_text().splitlines() if not ln.startswith("#")]
    parsed = {k: float(v) for k, v in (ln.split(",") for ln in lines)}
    assert parsed == pytest.approx(params)
    f2 = write_param_file(to_px4(np.zeros((3, 3)), P), tmp_path / "c.params", "qgc")
    rows = [ln.split("\t") for ln in f2.read_text().splitlines() if not ln.startswith("#")]
    assert all(len(r) == 5 for r in rows) and rows[0][2].startswith("CAL_MAG0_")
    with pytest.raises(ValueError):
        write_param_file(params, tmp_path / "x", "yaml")


# ---------------------------------------------------------------- issue 13.7: custom rotation
def _ap_from_euler(roll_deg, pitch_deg, yaw_deg):
    """ArduPilot's Matrix3::from_euler, entry by entry."""
    r, p, y = np.radians([roll_deg, pitch_deg, yaw_deg])
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
                     [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
                     [-sp, sr * cp, cr * cp]])


def _rotated_carrier(rng, rot_deg=2.1, axis=(0.3, -0.8, 0.5)):
    """A = Rc (I + A_sym) − I: (I + A)⁻¹ = (I + A_sym)⁻¹ Rcᵀ, left polar rotation Rcᵀ."""
    ax = np.asarray(axis, float) / np.linalg.norm(axis)
    rc = Rotation.from_rotvec(np.radians(rot_deg) * ax).as_matrix()
    return rc @ (np.eye(3) + _sym_a(rng)) - np.eye(3), rc


def test_euler321_round_trip_against_scipy_and_ardupilot():
    from magheading.autopilot_chain import euler321_angles, euler321_matrix

    rng = np.random.default_rng(11)
    for rot in Rotation.random(50, random_state=rng):
        m = rot.as_matrix()
        roll, pitch, yaw = euler321_angles(m)
        assert np.allclose(_ap_from_euler(roll, pitch, yaw), m, atol=1e-12)
        assert np.allclose(euler321_matrix(roll, pitch, yaw), m, atol=1e-12)
        yaw_s, pitch_s, roll_s = rot.as_euler("ZYX", degrees=True)
        assert np.allclose([roll, pitch, yaw], [roll_s, pitch_s, yaw_s], atol=1e-9)
    # a known one: yaw 90 turns sensor x into body y (active, sensor -> body)
    assert np.allclose(euler321_matrix(0, 0, 90) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    with pytest.raises(ValueError):
        euler321_angles(np.diag([1.0, 1.0, -1.0]))


def test_rotation_tables_follow_the_enum_names():
    from magheading.autopilot_chain import ardupilot_rotation_matrix, px4_rotation_matrix

    assert np.allclose(ardupilot_rotation_matrix(6), _ap_from_euler(0, 0, 270))      # YAW_270
    assert np.allclose(ardupilot_rotation_matrix(36), _ap_from_euler(90, 180, 90))
    assert np.allclose(ardupilot_rotation_matrix(41), _ap_from_euler(0, 7, 0))       # PITCH_7
    assert np.allclose(px4_rotation_matrix(41), _ap_from_euler(270, 0, 180))         # differs
    assert np.allclose(ardupilot_rotation_matrix(101, {1: (1.0, -2.0, 3.0)}),
                       _ap_from_euler(1.0, -2.0, 3.0))
    with pytest.raises(ValueError, match="not supported"):
        ardupilot_rotation_matrix(38)
    with pytest.raises(ValueError, match="CUST_ROT2"):
        ardupilot_rotation_matrix(102)


@pytest.mark.parametrize("orientation", [None, 6, 12, "matrix"])
def test_ardupilot_custom_rotation_is_exact_and_composes_with_the_orientation(orientation):
    from magheading.calibration_export import export_ardupilot

    rng = np.random.default_rng(21)
    a, rc = _rotated_carrier(rng)
    if orientation == "matrix":
        orientation = Rotation.from_euler("ZYX", [33.0, -4.0, 7.0], degrees=True).as_matrix()
    r0 = (np.eye(3) if orientation is None else
          _ap_from_euler(*{6: (0, 0, 270), 12: (0, 180, 0)}[orientation])
          if isinstance(orientation, int) else orientation)
    ex = export_ardupilot(a, P, orientation=orientation)
    p = ex.params
    assert p["COMPASS_ORIENT"] == 101 and p["CUST_ROT_ENABLE"] == 1
    assert "COMPASS_EXTERNAL" not in p
    # the custom rotation is the correction's rotation Rcᵀ applied after the old orientation
    c = _ap_from_euler(p["CUST_ROT1_ROLL"], p["CUST_ROT1_PITCH"], p["CUST_ROT1_YAW"])
    assert np.allclose(c, rc.T @ r0, atol=1e-12)
    assert ex.rotation_angle_deg == pytest.approx(2.1, abs=1e-9)
    assert ex.carried_rotation_deg == pytest.approx(2.1, abs=1e-9)
    # offsets in the rotated frame: OFS = −C R0ᵀ p (mG)
    ofs = np.array([p[f"COMPASS_OFS_{x}"] for x in "XYZ"])
    assert np.allclose(ofs, -(c @ r0.T @ P) / 100.0)
    # ArduPilot's chain on the sensor-frame raw field returns the true field exactly
    h = _fields(rng)
    raw_sensor = (h @ (np.eye(3) + a).T + P) @ r0           # rows: R0ᵀ r_body
    corrected = apply_ardupilot(p, raw_sensor)
    assert np.abs(corrected - h).max() / 52000.0 < 1e-12
    # from_ardupilot with the nominal orientation (0: none) gives the coefficients back; without
    # it the orientation parameters are taken as the mounting (as the live undo needs)
    a2, p2 = from_ardupilot(p, nominal_orientation=0 if orientation is None else orientation)
    assert np.allclose(a2, a, atol=1e-12) and np.allclose(p2, P, atol=1e-8)


def test_ardupilot_internal_compass_second_slot_and_index():
    from magheading.calibration_export import export_ardupilot

    rng = np.random.default_rng(22)
    a, _ = _rotated_carrier(rng)
    ex = export_ardupilot(a, P, compass_index=2, internal=True, custom_slot=2, orientation=8)
    p = ex.params
    assert p["COMPASS_ORIENT2"] == 102 and p["COMPASS_EXTERN2"] == 2
    assert {"CUST_ROT2_ROLL", "CUST_ROT2_PITCH", "CUST_ROT2_YAW"} <= set(p)
    assert "COMPASS_OFS2_X" in p and "COMPASS_DIA2_Z" in p
    assert any("ForcedExternal" in n for n in ex.notes)
    h = _fields(rng)
    raw_sensor = (h @ (np.eye(3) + a).T + P) @ _ap_from_euler(180, 0, 0)  # ROLL_180 board
    assert np.allclose(apply_ardupilot(p, raw_sensor, compass_index=2), h, atol=1e-7)
    # an internal compass with COMPASS_EXTERN2 = 0 would be rotated by AHRS_ORIENTATION instead
    internal = {**p, "COMPASS_EXTERN2": 0.0, "AHRS_ORIENTATION": 8.0}
    assert not np.allclose(apply_ardupilot(internal, raw_sensor, compass_index=2), h, atol=1.0)


def test_ardupilot_limits_and_scale():
    from magheading.calibration_export import LimitKind, export_ardupilot

    big_p = np.array([150000.0, -90000.0, 60000.0])  # 1.9 G of offsets
    ex = export_ardupilot(np.zeros((3, 3)), big_p)
    kinds = {v.name: v.kind for v in ex.limits}
    assert kinds["|COMPASS_OFS|"] is LimitKind.ENFORCED
    assert kinds["COMPASS_OFS_X"] is LimitKind.DOCUMENTED
    # a common scale of 1/0.7: the diagonal would leave 0.8–1.2, so it goes to COMPASS_SCALE
    ex = export_ardupilot(np.eye(3) * -0.3, P)
    assert ex.params["COMPASS_SCALE"] == pytest.approx(1 / 0.7)
    assert ex.params["COMPASS_DIA_X"] == pytest.approx(1.0)
    assert not ex.limits
    # the firmware ignores a scale outside [1/1.5, 1.5]; so does apply_ardupilot
    p = to_ardupilot(np.zeros((3, 3)), P)
    raw = np.array([[1000.0, 2000.0, 3000.0]])
    assert np.allclose(apply_ardupilot({**p, "COMPASS_SCALE": 2.0}, raw), apply_ardupilot(p, raw))


def test_px4_enum_rotation_and_fit():
    from magheading.autopilot_chain import ExportFlight, euler321_matrix
    from magheading.calibration_export import RotationHandling, check_px4, export_px4

    rng = np.random.default_rng(23)
    a, _ = _rotated_carrier(rng, rot_deg=2.0)
    n = 1200
    yaw = np.linspace(0, 4 * np.pi, n)
    pitch = np.radians(8.0) * np.sin(np.linspace(0, 30, n))
    roll = np.radians(30.0) * np.sin(np.linspace(0, 17, n))
    h = body_field(yaw, pitch, roll, 55000.0, np.radians(71.0))
    flight = ExportFlight(h @ (np.eye(3) + a).T + P, pitch, roll, wrap_heading(yaw))
    with pytest.raises(ValueError, match="enum"):
        export_px4(a, P, rotation=RotationHandling.CUSTOM_ROTATION)
    assert export_px4(a, P).rotation is RotationHandling.POLAR          # no flight: polar
    fit = export_px4(a, P, flight=flight, orientation=2, mag_index=1)  # YAW_90 mount
    polar = export_px4(a, P, flight=flight, orientation=2, mag_index=1,
                       rotation=RotationHandling.POLAR)
    assert fit.params["CAL_MAG1_ROT"] == 2
    assert fit.check is not None and polar.check is not None
    assert fit.check.heading.rms_deg < 0.5 * polar.check.heading.rms_deg
    # noise-free: the full model is exact against the truth
    assert fit.check.full_model is not None and fit.check.full_model.max_abs_deg < 1e-9
    # the report is PX4's chain: run by hand on the sensor-frame raw field
    r = euler321_matrix(0, 0, 90)
    again = check_px4(fit.params, flight, a, P, mag_index=1, sensor_to_body=r)
    assert again.heading == fit.check.heading
    corrected = apply_px4(fit.params, flight.mag_body_nT @ r, mag_index=1)  # CAL_MAG1_ROT used
    psi = tilt_compensated_heading(corrected, pitch, roll)
    e = np.degrees(np.angle(np.exp(1j * (psi - yaw))))
    assert np.std(e) == pytest.approx(fit.check.heading.std_deg, rel=1e-9)


def wrap_heading(x):
    return np.angle(np.exp(1j * np.asarray(x)))


def test_export_flight_validation_and_json(tmp_path):
    from magheading.autopilot_chain import ExportFlight
    from magheading.calibration_export import export_ardupilot

    with pytest.raises(ValueError, match="pitch_rad"):
        ExportFlight(np.zeros((5, 3)), np.zeros(4), np.zeros(5))
    fl = ExportFlight.from_arrays(np.r_[np.ones((4, 3)), [[np.nan, 1, 1]]], np.zeros(5),
                                  np.zeros(5))
    assert len(fl) == 4
    import json

    d = export_ardupilot(_sym_a(np.random.default_rng(3)), P).to_dict()
    json.dumps(d)
    assert d["rotation"] == "custom" and d["flight_check"] is None


def test_custom_rotation_near_gimbal_lock_is_still_exact():
    import warnings

    from magheading.autopilot_chain import ardupilot_rotation_matrix
    from magheading.calibration_export import export_ardupilot

    rng = np.random.default_rng(24)
    a, _ = _rotated_carrier(rng, axis=(0.0, 0.0, 1.0))  # keeps pitch exactly at 90°
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ex = export_ardupilot(a, P, orientation=24)      # PITCH_90 mount
    assert ex.custom_euler_deg is not None and abs(ex.custom_euler_deg[1] - 90.0) < 1e-6
    h = _fields(rng)
    raw = (h @ (np.eye(3) + a).T + P) @ ardupilot_rotation_matrix(24)
    assert np.abs(apply_ardupilot(ex.params, raw) - h).max() < 1e-6
