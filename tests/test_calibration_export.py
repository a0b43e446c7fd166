"""Autopilot calibration export: ArduPilot's / PX4's own correction applied to simulated raw
fields must return the true field."""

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
