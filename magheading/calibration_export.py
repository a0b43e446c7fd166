"""Export Poisson coefficients as autopilot compass calibration parameters.

Our model (body axes): ``r = (I + A) H + p`` — ``r`` measured, ``H`` true field, both nT.  The
exact correction is therefore ``H = W (r − p)`` with ``W = (I + A)⁻¹``.

ArduPilot (``AP_Compass_Backend::correct_field``, body axes after the orientation rotation)
    ``corrected = M · (s · (raw + OFS))`` (+ motor-interference offset), ``OFS`` in milligauss,
    ``s = COMPASS_SCALE`` and the **symmetric** matrix
    ``M = [[DIA_X, ODI_X, ODI_Y], [ODI_X, DIA_Y, ODI_Z], [ODI_Y, ODI_Z, DIA_Z]]``.
    Hence ``OFS = −p`` (in mG) and ``s·M`` should equal ``W``.
PX4 (``calibration::Magnetometer::Correct``, sensor axes, then rotated to body)
    ``corrected = R · S · (raw − OFF)``, ``OFF`` in gauss (``CAL_MAGn_XOFF…``), ``S`` symmetric
    with diagonal ``CAL_MAGn_XSCALE/YSCALE/ZSCALE`` and off-diagonals ``XODIAG`` (S₀₁), ``YODIAG``
    (S₀₂), ``ZODIAG`` (S₁₂).  With the sensor→body rotation ``R``:
    ``OFF = Rᵀ p`` (gauss) and ``S = Rᵀ W_sym R``.

What a symmetric matrix cannot hold
-----------------------------------
A general ``W`` is split by the right polar decomposition ``W = U P`` (``U`` a rotation, ``P``
symmetric positive definite, :func:`scipy.linalg.polar`).  The autopilot gets ``P``: its
corrected field has exactly the right magnitude but is the true field rotated by ``Uᵀ``.  The
rotation (angle, axis, and the constant heading offset it causes in level flight, the classical
coefficient *A* of deviation) is reported by :func:`split_correction`; it must be handled as a
heading/board-orientation trim, or accepted as a residual.

Coefficients that include a common scale (``T`` and the scale of ``I+A`` are not separable from
magnetometer + attitude alone) export that scale into the diagonal; ArduPilot's ``DIA`` accepts
values of roughly 0.8–1.2 only.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "CorrectionSplit",
    "ParamFormat",
    "split_correction",
    "to_ardupilot",
    "from_ardupilot",
    "to_px4",
    "from_px4",
    "apply_ardupilot",
    "apply_px4",
    "write_param_file",
]

_NT_PER_MG = 100.0
_NT_PER_GAUSS = 1.0e5


@dataclass(frozen=True)
class CorrectionSplit:
    """Polar split of the exact correction ``W = (I+A)⁻¹ = U P``.

    Attributes
    ----------
    symmetric : ndarray (3, 3)
        ``P``, what a symmetric autopilot matrix can represent.
    rotation : ndarray (3, 3)
        ``U`` (proper rotation).
    rotation_angle_deg : float
        Angle of ``U``, deg: the worst-case direction error of the autopilot's corrected field.
    rotation_vector_deg : ndarray (3,)
        Rotation vector of ``U`` (body axes), deg.
    heading_offset_deg : float
        Constant heading error in level flight when only ``P`` is applied (rotation of ``U``
        about body z, first order), deg; positive = autopilot heading too large (clockwise).
    """

    symmetric: NDArray
    rotation: NDArray
    rotation_angle_deg: float
    rotation_vector_deg: NDArray
    heading_offset_deg: float


class ParamFormat(enum.Enum):
    """Parameter-file dialects."""

    #: ArduPilot / Mission Planner ``NAME,VALUE`` lines.
    ARDUPILOT = "ardupilot"
    #: QGroundControl ``.params``: ``sys comp NAME VALUE TYPE`` tab-separated.
    QGC = "qgc"


def _check(a: ArrayLike, p: ArrayLike) -> tuple[NDArray, NDArray]:
    am = np.asarray(a, float)
    pv = np.asarray(p, float)
    if am.shape != (3, 3) or pv.shape != (3,):
        raise ValueError(f"A must be 3x3 and p length 3, got {am.shape} and {pv.shape}")
    if not (np.all(np.isfinite(am)) and np.all(np.isfinite(pv))):
        raise ValueError("A and p must be finite")
    return am, pv


def split_correction(a: ArrayLike) -> CorrectionSplit:
    """Split ``(I + A)⁻¹`` into rotation × symmetric part (see the module docstring)."""
    from scipy.linalg import polar
    from scipy.spatial.transform import Rotation

    am = np.asarray(a, float)
    w = np.linalg.inv(np.eye(3) + am)
    u, p = polar(w, side="right")
    if np.linalg.det(u) < 0:
        raise ValueError("I + A has a negative determinant (axis map wrong?)")
    rv = Rotation.from_matrix(u).as_rotvec()
    # Autopilot output = Uᵀ H.  A level field rotated by Uᵀ = active rotation by −rv_z about z
    # appears at heading ψ + rv_z (heading measured clockwise from north, z down).
    return CorrectionSplit(
        symmetric=p,
        rotation=u,
        rotation_angle_deg=float(np.degrees(np.linalg.norm(rv))),
        rotation_vector_deg=np.degrees(rv),
        heading_offset_deg=float(np.degrees(rv[2])),
    )


def _ap_suffix(compass_index: int) -> str:
    if compass_index not in (1, 2, 3):
        raise ValueError(f"compass_index must be 1, 2 or 3, got {compass_index}")
    return "" if compass_index == 1 else str(compass_index)


def to_ardupilot(a: ArrayLike, p_nT: ArrayLike, *, compass_index: int = 1) -> dict[str, float]:
    """ArduPilot ``COMPASS_*`` parameters that undo ``r = (I+A)H + p``.

    Parameters
    ----------
    a : array_like (3, 3)
        Induced coefficients, body axes.
    p_nT : array_like (3,)
        Permanent field, nT.
    compass_index : {1, 2, 3}
        1 → ``COMPASS_OFS_X`` …; 2 → ``COMPASS_OFS2_X`` …

    Returns
    -------
    dict
        ``COMPASS_OFS*_X/Y/Z`` (mG), ``COMPASS_DIA*_X/Y/Z``, ``COMPASS_ODI*_X/Y/Z``,
        ``COMPASS_SCALE*`` (= 1; the scale is in the diagonal).  The rotational part that
        cannot be represented is dropped: inspect :func:`split_correction`.
    """
    am, pv = _check(a, p_nT)
    m = split_correction(am).symmetric
    s = _ap_suffix(compass_index)
    ofs = -pv / _NT_PER_MG
    out: dict[str, float] = {}
    for i, ax in enumerate("XYZ"):
        out[f"COMPASS_OFS{s}_{ax}"] = float(ofs[i])
    for i, ax in enumerate("XYZ"):
        out[f"COMPASS_DIA{s}_{ax}"] = float(m[i, i])
    out[f"COMPASS_ODI{s}_X"] = float(m[0, 1])
    out[f"COMPASS_ODI{s}_Y"] = float(m[0, 2])
    out[f"COMPASS_ODI{s}_Z"] = float(m[1, 2])
    out[f"COMPASS_SCALE{s}"] = 1.0
    return out


def _ap_matrix(params: dict[str, float], s: str) -> tuple[NDArray, NDArray, float]:
    try:
        ofs = np.array([params[f"COMPASS_OFS{s}_{a}"] for a in "XYZ"], float)
    except KeyError as exc:
        raise KeyError(f"missing ArduPilot parameter {exc.args[0]}") from exc
    dia = np.array([params.get(f"COMPASS_DIA{s}_{a}", 0.0) for a in "XYZ"], float)
    if not np.any(dia):
        dia = np.ones(3)
    odi = np.array([params.get(f"COMPASS_ODI{s}_{a}", 0.0) for a in "XYZ"], float)
    mat = np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]], [odi[1], odi[2], dia[2]]])
    scale = float(params.get(f"COMPASS_SCALE{s}", 1.0)) or 1.0
    return ofs, mat, scale


def apply_ardupilot(
    params: dict[str, float], raw_nT: ArrayLike, *, compass_index: int = 1
) -> NDArray:
    """ArduPilot's correction ``M · (s · (raw + OFS))`` applied to raw fields (N, 3), nT."""
    ofs, mat, scale = _ap_matrix(params, _ap_suffix(compass_index))
    r = np.asarray(raw_nT, float)
    return (scale * (r + ofs * _NT_PER_MG)) @ mat.T


def from_ardupilot(params: dict[str, float], *, compass_index: int = 1) -> tuple[NDArray, NDArray]:
    """Poisson ``(A, p_nT)`` equivalent to ArduPilot parameters (``A`` symmetric-inverse)."""
    ofs, mat, scale = _ap_matrix(params, _ap_suffix(compass_index))
    a = np.linalg.inv(scale * mat) - np.eye(3)
    return a, -ofs * _NT_PER_MG


def to_px4(
    a: ArrayLike,
    p_nT: ArrayLike,
    *,
    mag_index: int = 0,
    sensor_to_body: ArrayLike | None = None,
) -> dict[str, float]:
    """PX4 ``CAL_MAGn_*`` parameters that undo ``r = (I+A)H + p``.

    Parameters
    ----------
    a, p_nT : array_like
        Coefficients in body axes (``p`` in nT).
    mag_index : int
        ``n`` in ``CAL_MAGn_*`` (0–3).
    sensor_to_body : array_like (3, 3), optional
        Rotation ``R`` of the magnetometer (PX4 applies the calibration in sensor axes before
        rotating); identity by default.

    Returns
    -------
    dict
        ``CAL_MAGn_XOFF/YOFF/ZOFF`` (gauss), ``XSCALE/YSCALE/ZSCALE``, ``XODIAG/YODIAG/ZODIAG``.
        The rotational part is dropped as for ArduPilot (:func:`split_correction`).
    """
    am, pv = _check(a, p_nT)
    if not 0 <= mag_index <= 3:
        raise ValueError(f"mag_index must be 0..3, got {mag_index}")
    rot = np.eye(3) if sensor_to_body is None else np.asarray(sensor_to_body, float)
    sym_b = split_correction(am).symmetric
    s = rot.T @ sym_b @ rot
    off = rot.T @ pv / _NT_PER_GAUSS
    n = mag_index
    out = {f"CAL_MAG{n}_{ax}OFF": float(off[i]) for i, ax in enumerate("XYZ")}
    out.update({f"CAL_MAG{n}_{ax}SCALE": float(s[i, i]) for i, ax in enumerate("XYZ")})
    out[f"CAL_MAG{n}_XODIAG"] = float(s[0, 1])
    out[f"CAL_MAG{n}_YODIAG"] = float(s[0, 2])
    out[f"CAL_MAG{n}_ZODIAG"] = float(s[1, 2])
    return out


def _px4_parts(params: dict[str, float], n: int) -> tuple[NDArray, NDArray]:
    try:
        off = np.array([params[f"CAL_MAG{n}_{a}OFF"] for a in "XYZ"], float)
    except KeyError as exc:
        raise KeyError(f"missing PX4 parameter {exc.args[0]}") from exc
    d = [params.get(f"CAL_MAG{n}_{a}SCALE", 1.0) for a in "XYZ"]
    xo, yo, zo = (params.get(f"CAL_MAG{n}_{a}ODIAG", 0.0) for a in "XYZ")
    s = np.array([[d[0], xo, yo], [xo, d[1], zo], [yo, zo, d[2]]], float)
    return off, s


def apply_px4(
    params: dict[str, float],
    raw_sensor_nT: ArrayLike,
    *,
    mag_index: int = 0,
    sensor_to_body: ArrayLike | None = None,
) -> NDArray:
    """PX4's correction ``R · S · (raw − OFF)`` on raw sensor-axis fields (N, 3), nT in and out."""
    off, s = _px4_parts(params, mag_index)
    rot = np.eye(3) if sensor_to_body is None else np.asarray(sensor_to_body, float)
    r = np.asarray(raw_sensor_nT, float)
    return (r - off * _NT_PER_GAUSS) @ s.T @ rot.T


def from_px4(
    params: dict[str, float], *, mag_index: int = 0, sensor_to_body: ArrayLike | None = None
) -> tuple[NDArray, NDArray]:
    """Poisson ``(A, p_nT)`` in body axes equivalent to PX4 parameters."""
    off, s = _px4_parts(params, mag_index)
    rot = np.eye(3) if sensor_to_body is None else np.asarray(sensor_to_body, float)
    w_b = rot @ s @ rot.T
    return np.linalg.inv(w_b) - np.eye(3), rot @ off * _NT_PER_GAUSS


def write_param_file(
    params: dict[str, float], path: str | Path, fmt: ParamFormat | str = ParamFormat.ARDUPILOT
) -> Path:
    """Write parameters as a file the ground station can load.

    ``ARDUPILOT``: ``NAME,VALUE`` per line (Mission Planner / MAVProxy ``.param``).
    ``QGC``: QGroundControl ``.params`` (vehicle 1, component 1, type 9 = float).
    """
    fmt = ParamFormat(fmt)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines: list[str] = []
    if fmt is ParamFormat.ARDUPILOT:
        lines.append("# compass calibration exported by magheading")
        lines += [f"{k},{v:.9g}" for k, v in params.items()]
    else:
        lines.append("# Onboard parameters exported by magheading")
        lines.append("# Vehicle-Id\tComponent-Id\tName\tValue\tType")
        lines += [f"1\t1\t{k}\t{v:.9g}\t9" for k, v in params.items()]
    path.write_text("\n".join(lines) + "\n")
    return path
