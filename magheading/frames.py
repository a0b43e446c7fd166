"""Rotations and angle helpers (conventions in :mod:`magheading`).

Built on :class:`scipy.spatial.transform.Rotation`; the explicit-trigonometry forms used by the
estimators (which need derivatives) are checked against it in the tests.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

__all__ = [
    "wrap_angle",
    "wrap_deg_360",
    "dcm_nav_to_body",
    "dcm_body_to_nav",
    "euler_from_dcm_nav_to_body",
    "field_magnetic_frame",
    "body_field",
    "level_components",
    "tilt_compensated_heading",
    "axis_map_matrix",
]


def wrap_angle(angle_rad: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles to ``(-π, π]``.

    Parameters
    ----------
    angle_rad : array_like
        Angles, rad.

    Returns
    -------
    ndarray
        Same shape, rad, in ``(-π, π]``.
    """
    a = np.asarray(angle_rad, dtype=float)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def wrap_deg_360(angle_deg: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles in degrees to ``[0, 360)``."""
    return np.mod(np.asarray(angle_deg, dtype=float), 360.0)


def dcm_body_to_nav(yaw_rad: ArrayLike, pitch_rad: ArrayLike, roll_rad: ArrayLike) -> NDArray:
    """``C_nb`` (body → NED) for ZYX Euler angles; shape ``(..., 3, 3)``."""
    yaw, pitch, roll = np.broadcast_arrays(
        np.asarray(yaw_rad, float), np.asarray(pitch_rad, float), np.asarray(roll_rad, float)
    )
    shape = yaw.shape
    angles = np.stack([yaw.ravel(), pitch.ravel(), roll.ravel()], axis=-1)
    mats = Rotation.from_euler("ZYX", angles).as_matrix()
    return mats.reshape(*shape, 3, 3)


def dcm_nav_to_body(yaw_rad: ArrayLike, pitch_rad: ArrayLike, roll_rad: ArrayLike) -> NDArray:
    """``C_bn = R_x(roll) R_y(pitch) R_z(yaw)`` (NED → body); shape ``(..., 3, 3)``."""
    return np.swapaxes(dcm_body_to_nav(yaw_rad, pitch_rad, roll_rad), -1, -2)


def euler_from_dcm_nav_to_body(c_bn: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
    """Invert :func:`dcm_nav_to_body`: return ``(yaw, pitch, roll)`` in rad.

    Near pitch = ±90° (gimbal lock) yaw and roll are not separable; scipy then sets roll to zero
    and puts the whole rotation about the vertical into yaw (and warns).
    """
    c = np.asarray(c_bn, float)
    shape = c.shape[:-2]
    rot = Rotation.from_matrix(np.swapaxes(c, -1, -2).reshape(-1, 3, 3))
    ang = rot.as_euler("ZYX")
    return (
        ang[:, 0].reshape(shape),
        ang[:, 1].reshape(shape),
        ang[:, 2].reshape(shape),
    )


def field_magnetic_frame(total_nT: ArrayLike, inclination_rad: ArrayLike) -> NDArray:
    """Earth field in the magnetic frame, ``T [cos I, 0, sin I]``; shape ``(..., 3)`` nT."""
    t = np.asarray(total_nT, float)
    inc = np.asarray(inclination_rad, float)
    t, inc = np.broadcast_arrays(t, inc)
    return np.stack([t * np.cos(inc), np.zeros_like(t), t * np.sin(inc)], axis=-1)


def body_field(
    heading_mag_rad: ArrayLike,
    pitch_rad: ArrayLike,
    roll_rad: ArrayLike,
    total_nT: ArrayLike,
    inclination_rad: ArrayLike,
) -> NDArray:
    """Earth field in body axes ``H = C_bn(ψ_m, ϑ, γ) T_m``; shape ``(..., 3)`` nT."""
    c_bn = dcm_nav_to_body(heading_mag_rad, pitch_rad, roll_rad)
    t_m = field_magnetic_frame(total_nT, inclination_rad)
    return np.einsum("...ij,...j->...i", c_bn, t_m)


def level_components(mag_body_nT: ArrayLike, pitch_rad: ArrayLike, roll_rad: ArrayLike) -> NDArray:
    """Rotate body-axis field into the locally level, heading-aligned frame.

    Returns ``R_y(ϑ)ᵀ R_x(γ)ᵀ r`` which, for an undistorted field, equals
    ``R_z(ψ_m) T_m = [T cos I cos ψ_m, −T cos I sin ψ_m, T sin I]``.  Shape ``(..., 3)``.
    """
    r = np.asarray(mag_body_nT, float)
    th = np.asarray(pitch_rad, float)
    ga = np.asarray(roll_rad, float)
    cg, sg = np.cos(ga), np.sin(ga)
    ct, st = np.cos(th), np.sin(th)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    # R_x(γ)^T r
    y1 = cg * y - sg * z
    z1 = sg * y + cg * z
    # R_y(ϑ)^T
    x2 = ct * x + st * z1
    z2 = -st * x + ct * z1
    return np.stack([x2, y1, z2], axis=-1)


def tilt_compensated_heading(
    mag_body_nT: ArrayLike, pitch_rad: ArrayLike, roll_rad: ArrayLike
) -> NDArray:
    """Magnetic heading (rad, wrapped) of an already-compensated body field."""
    h = level_components(mag_body_nT, pitch_rad, roll_rad)
    return wrap_angle(np.arctan2(-h[..., 1], h[..., 0]))


_AXIS = {"x": 0, "y": 1, "z": 2}


def axis_map_matrix(spec: str | ArrayLike) -> NDArray:
    """Sensor→body axis map ``M_bs`` from a string such as ``"x,-y,-z"`` or a 3×3 matrix.

    The string lists, for body x, y, z in turn, which signed sensor axis it equals: ``"y,x,-z"``
    means ``b_x = s_y``, ``b_y = s_x``, ``b_z = -s_z``.

    Raises
    ------
    ValueError
        If the map is not a proper orthonormal matrix or the string is malformed.
    """
    if isinstance(spec, str):
        parts = [p.strip().lower() for p in spec.split(",")]
        if len(parts) != 3:
            raise ValueError(f"axis map {spec!r}: expected three comma-separated axes like 'x,-y,-z'")
        m = np.zeros((3, 3))
        for row, p in enumerate(parts):
            sign = -1.0 if p.startswith("-") else 1.0
            name = p.lstrip("+-")
            if name not in _AXIS:
                raise ValueError(f"axis map {spec!r}: unknown axis {p!r} (use x, y, z with sign)")
            m[row, _AXIS[name]] = sign
    else:
        m = np.asarray(spec, float)
        if m.shape != (3, 3):
            raise ValueError(f"axis map must be 3x3, got shape {m.shape}")
    if not np.allclose(m @ m.T, np.eye(3), atol=1e-9):
        raise ValueError(f"axis map is not orthonormal: {m.tolist()}")
    return m
