"""Conventions of magheading/__init__.py checked through matrices."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from magheading.frames import (
    axis_map_matrix,
    body_field,
    dcm_nav_to_body,
    euler_from_dcm_nav_to_body,
    field_magnetic_frame,
    level_components,
    tilt_compensated_heading,
    wrap_angle,
    wrap_deg_360,
)


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, s], [0, -s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])


def test_c_bn_is_rx_ry_rz_and_scipy_intrinsic_zyx_transposed() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        yaw, pitch, roll = rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)
        c_bn = dcm_nav_to_body(yaw, pitch, roll)
        np.testing.assert_allclose(c_bn, _rx(roll) @ _ry(pitch) @ _rz(yaw), atol=1e-12)
        np.testing.assert_allclose(
            c_bn.T, Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix(), atol=1e-12)


def test_sign_conventions() -> None:
    # heading 90° (east): the nose points east, so north appears on the left wing (−y)
    north_in_body = dcm_nav_to_body(np.pi / 2, 0, 0) @ np.array([1.0, 0, 0])
    np.testing.assert_allclose(north_in_body, [0, -1, 0], atol=1e-12)
    # positive pitch = nose up: "down" gets a forward body component... of −sin: up is ahead
    down_in_body = dcm_nav_to_body(0, np.radians(10), 0) @ np.array([0, 0, 1.0])
    assert down_in_body[0] < 0
    # positive roll = right wing down: gravity ("down") gets a positive body-y component
    down_in_body = dcm_nav_to_body(0, 0, np.radians(10)) @ np.array([0, 0, 1.0])
    assert down_in_body[1] > 0
    # inclination positive down: T_m has a positive down component
    assert field_magnetic_frame(50000.0, np.radians(60))[2] > 0


def test_euler_round_trip_and_gimbal_lock() -> None:
    rng = np.random.default_rng(1)
    ang = np.column_stack([rng.uniform(-np.pi, np.pi, 200), rng.uniform(-1.5, 1.5, 200),
                           rng.uniform(-np.pi, np.pi, 200)])
    y, p, r = euler_from_dcm_nav_to_body(dcm_nav_to_body(ang[:, 0], ang[:, 1], ang[:, 2]))
    np.testing.assert_allclose(wrap_angle(y - ang[:, 0]), 0, atol=1e-9)
    np.testing.assert_allclose(p, ang[:, 1], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(r - ang[:, 2]), 0, atol=1e-9)
    # at pitch +90° only yaw − roll is defined: the matrix must still be reproduced
    c = dcm_nav_to_body(0.7, np.pi / 2, 0.2)
    with pytest.warns(UserWarning):
        y, p, r = euler_from_dcm_nav_to_body(c)
    np.testing.assert_allclose(dcm_nav_to_body(y, p, r), c, atol=1e-9)


def test_wrapping() -> None:
    np.testing.assert_allclose(wrap_angle([np.pi, -np.pi, 3 * np.pi, 1e-3 - np.pi]),
                               [np.pi, np.pi, np.pi, 1e-3 - np.pi])
    np.testing.assert_allclose(wrap_deg_360([-1.0, 360.0, 725.0]), [359.0, 0.0, 5.0])


def test_tilt_compensation_recovers_heading_across_north() -> None:
    rng = np.random.default_rng(2)
    psi = np.radians(np.r_[359.5, 0.2, rng.uniform(0, 360, 50)])
    pitch = rng.uniform(-0.4, 0.4, psi.size)
    roll = rng.uniform(-0.8, 0.8, psi.size)
    h = body_field(psi, pitch, roll, 52000.0, np.radians(68))
    got = tilt_compensated_heading(h, pitch, roll)
    np.testing.assert_allclose(wrap_angle(got - psi), 0, atol=1e-10)
    lev = level_components(h, pitch, roll)
    np.testing.assert_allclose(lev[:, 2], 52000 * np.sin(np.radians(68)), rtol=1e-12)


def test_axis_map() -> None:
    m = axis_map_matrix("y,x,-z")
    np.testing.assert_array_equal(m @ np.array([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    for bad in ("x,y", "x,y,w", [[1, 0, 0], [1, 0, 0], [0, 0, 1]]):
        with pytest.raises(ValueError):
            axis_map_matrix(bad)
