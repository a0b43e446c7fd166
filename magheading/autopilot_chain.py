"""Autopilot compass correction chains on a flight: rotation tables, heading error, heading fit.

What the exported parameters of :mod:`magheading.calibration_export` do to a flight is measured
here by running the autopilot's own correction on the flight's raw magnetometer samples and
computing the tilt-compensated heading with the flight's attitude (:func:`compare_corrected`).
Nothing here knows parameter names; :mod:`~magheading.calibration_export` does.

Rotation conventions (checked against the autopilots' sources)
--------------------------------------------------------------
Both autopilots turn a sensor-axis vector into body axes with ``v_b = C · v_s`` where ``C`` is
built from roll ``φ``, pitch ``θ``, yaw ``ψ`` (degrees in the parameters) as
``C = R_z(ψ) R_y(θ) R_x(φ)`` with *active* elementary rotations — ArduPilot's
``Matrix3::from_euler`` ("Euler 321": yaw, then pitch, then roll) used by its custom rotations
``CUST_ROTn_ROLL/PITCH/YAW`` and by every entry of its ``Rotation`` enum, and PX4's
``get_rot_matrix`` of the ``CAL_MAGn_ROT`` / ``SENS_BOARD_ROT`` enum.  In scipy terms
``C = Rotation.from_euler("ZYX", [ψ, θ, φ], degrees=True).as_matrix()``
(:func:`euler321_matrix`, inverse :func:`euler321_angles`).  The enum tables
(:data:`ARDUPILOT_ROTATIONS`, :data:`PX4_ROTATIONS`) agree for values 0–37, 39 and 40 and
differ from 41 on; ArduPilot's 38 is an approximate (non-orthogonal) matrix and is not offered.

Heading-optimal symmetric matrix
--------------------------------
Where a target cannot carry a free rotation (PX4) the exact correction ``W = (I + A)⁻¹`` cannot
be represented; :func:`fit_symmetric_for_heading` chooses the symmetric matrix ``S`` and offset
``o`` of the correction ``S (r − o)`` (body axes) that minimize, over the flight's samples, the
squared heading difference from the full model ``W (r − p)``, with a weak penalty on the vector
difference (``field_weight``, relative to the field) so that what heading alone does not see
(scale, the vertical in level flight) stays at the full model.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from .frames import tilt_compensated_heading, wrap_angle

__all__ = [
    "ARDUPILOT_ROTATIONS",
    "PX4_ROTATIONS",
    "ROTATION_CUSTOM_1",
    "ROTATION_CUSTOM_2",
    "euler321_matrix",
    "euler321_angles",
    "ardupilot_rotation_matrix",
    "px4_rotation_matrix",
    "ExportFlight",
    "ErrorStats",
    "ChainCheck",
    "compare_corrected",
    "HeadingFit",
    "fit_symmetric_for_heading",
]

#: ArduPilot ``Rotation`` values of the two general custom rotations (``CUST_ROT1_*``, ``CUST_ROT2_*``).
ROTATION_CUSTOM_1 = 101
ROTATION_CUSTOM_2 = 102

# (roll, pitch, yaw) in degrees of the MAV_SENSOR_ORIENTATION values shared by both autopilots
_COMMON: dict[int, tuple[float, float, float]] = {
    0: (0, 0, 0), 1: (0, 0, 45), 2: (0, 0, 90), 3: (0, 0, 135), 4: (0, 0, 180),
    5: (0, 0, 225), 6: (0, 0, 270), 7: (0, 0, 315),
    8: (180, 0, 0), 9: (180, 0, 45), 10: (180, 0, 90), 11: (180, 0, 135), 12: (0, 180, 0),
    13: (180, 0, 225), 14: (180, 0, 270), 15: (180, 0, 315),
    16: (90, 0, 0), 17: (90, 0, 45), 18: (90, 0, 90), 19: (90, 0, 135),
    20: (270, 0, 0), 21: (270, 0, 45), 22: (270, 0, 90), 23: (270, 0, 135),
    24: (0, 90, 0), 25: (0, 270, 0), 26: (0, 180, 90), 27: (0, 180, 270),
    28: (90, 90, 0), 29: (180, 90, 0), 30: (270, 90, 0), 31: (90, 180, 0), 32: (270, 180, 0),
    33: (90, 270, 0), 34: (180, 270, 0), 35: (270, 270, 0), 36: (90, 180, 90), 37: (90, 0, 270),
    39: (0, 315, 0), 40: (90, 315, 0),
}
#: ArduPilot ``Rotation`` enum → (roll, pitch, yaw) deg (``COMPASS_ORIENTn``, ``AHRS_ORIENTATION``).
ARDUPILOT_ROTATIONS: dict[int, tuple[float, float, float]] = {
    **_COMMON, 41: (0, 7, 0), 42: (45, 0, 0), 43: (315, 0, 0)}
#: PX4 ``Rotation`` enum → (roll, pitch, yaw) deg (``CAL_MAGn_ROT``, ``SENS_BOARD_ROT``).
PX4_ROTATIONS: dict[int, tuple[float, float, float]] = {
    **_COMMON, 38: (90, 68, 293), 41: (270, 0, 180)}


def euler321_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> NDArray:
    """Sensor→body matrix ``R_z(ψ) R_y(θ) R_x(φ)`` of the autopilots' Euler 321 angles (deg)."""
    return Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_matrix()


def euler321_angles(matrix: ArrayLike) -> tuple[float, float, float]:
    """``(roll, pitch, yaw)`` in degrees with ``euler321_matrix(roll, pitch, yaw) == matrix``.

    Roll and yaw in ``(−180, 180]``, pitch in ``[−90, 90]`` (at ±90° roll is set to 0 and yaw
    takes the whole rotation about the vertical).

    Raises
    ------
    ValueError
        If ``matrix`` is not a proper rotation.
    """
    m = _rotation(matrix)
    with warnings.catch_warnings():
        # at pitch ±90° scipy sets roll to 0 and warns; the angles still give the matrix
        warnings.filterwarnings("ignore", message="Gimbal lock", category=UserWarning)
        yaw, pitch, roll = Rotation.from_matrix(m).as_euler("ZYX", degrees=True)
    return float(roll), float(pitch), float(yaw)


def _rotation(matrix: ArrayLike) -> NDArray:
    m = np.asarray(matrix, float)
    if m.shape != (3, 3) or not np.allclose(m @ m.T, np.eye(3), atol=1e-9) or np.linalg.det(m) < 0:
        raise ValueError(f"not a proper rotation matrix: {m.tolist()}")
    return m


def _from_table(table: dict[int, tuple[float, float, float]], value: int, who: str) -> NDArray:
    try:
        return euler321_matrix(*table[int(value)])
    except KeyError:
        raise ValueError(f"{who} rotation {value} is not supported (use one of "
                         f"{sorted(table)} or give the sensor-to-body matrix)") from None


def ardupilot_rotation_matrix(orientation: int | ArrayLike | None,
                              custom_deg: dict[int, tuple[float, float, float]] | None = None
                              ) -> NDArray:
    """Sensor→body matrix of an ArduPilot orientation.

    Parameters
    ----------
    orientation : int, array_like (3, 3) or None
        A ``Rotation`` enum value (``COMPASS_ORIENTn`` / ``AHRS_ORIENTATION``), a proper rotation
        matrix, or None (identity).
    custom_deg : dict, optional
        ``{1: (roll, pitch, yaw), 2: (...)}`` in degrees — the ``CUST_ROTn_*`` angles, needed
        when ``orientation`` is 101 or 102.
    """
    if orientation is None:
        return np.eye(3)
    if isinstance(orientation, (int, np.integer)):
        if int(orientation) in (ROTATION_CUSTOM_1, ROTATION_CUSTOM_2):
            slot = int(orientation) - ROTATION_CUSTOM_1 + 1
            if not custom_deg or slot not in custom_deg:
                raise ValueError(f"orientation {int(orientation)} (custom {slot}) needs the "
                                 f"CUST_ROT{slot}_ROLL/PITCH/YAW angles")
            return euler321_matrix(*custom_deg[slot])
        return _from_table(ARDUPILOT_ROTATIONS, int(orientation), "ArduPilot")
    return _rotation(orientation)


def px4_rotation_matrix(orientation: int | ArrayLike | None) -> NDArray:
    """Sensor→body matrix of a PX4 ``Rotation`` enum value (``CAL_MAGn_ROT``), matrix or None."""
    if orientation is None:
        return np.eye(3)
    if isinstance(orientation, (int, np.integer)):
        return _from_table(PX4_ROTATIONS, int(orientation), "PX4")
    return _rotation(orientation)


@dataclass(frozen=True)
class ExportFlight:
    """A flight to fit and check an export on: raw field in body axes with the attitude.

    Attributes
    ----------
    mag_body_nT : ndarray (N, 3)
        Raw (uncompensated) magnetometer, body axes, nT — what ``r = (I + A) H + p`` describes.
    pitch_rad, roll_rad : ndarray (N,)
        Attitude used for the tilt-compensated heading, rad.
    heading_rad : ndarray (N,), optional
        Reference magnetic heading (e.g. the truth of a simulation), rad; when absent the
        reference is the heading of the full model ``(I + A)⁻¹ (r − p)``.
    """

    mag_body_nT: NDArray
    pitch_rad: NDArray
    roll_rad: NDArray
    heading_rad: NDArray | None = None

    def __post_init__(self) -> None:
        m = np.asarray(self.mag_body_nT, float)
        n = m.shape[0] if m.ndim == 2 else -1
        if m.ndim != 2 or m.shape[1] != 3:
            raise ValueError(f"mag_body_nT must be (N, 3), got {m.shape}")
        for name in ("pitch_rad", "roll_rad", "heading_rad"):
            v = getattr(self, name)
            if v is not None and np.shape(v) != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {np.shape(v)}")

    @classmethod
    def from_arrays(cls, mag_body_nT: ArrayLike, pitch_rad: ArrayLike, roll_rad: ArrayLike,
                    heading_rad: ArrayLike | None = None) -> ExportFlight:
        """Keep only the rows where the field and attitude (and reference) are finite."""
        m = np.asarray(mag_body_nT, float)
        th = np.asarray(pitch_rad, float)
        ga = np.asarray(roll_rad, float)
        ok = np.all(np.isfinite(m), axis=1) & np.isfinite(th) & np.isfinite(ga)
        hd = None if heading_rad is None else np.asarray(heading_rad, float)
        if hd is not None:
            ok &= np.isfinite(hd)
        return cls(m[ok], th[ok], ga[ok], None if hd is None else hd[ok])

    def __len__(self) -> int:
        return int(np.asarray(self.mag_body_nT).shape[0])

    def thinned(self, max_samples: int) -> ExportFlight:
        """Every k-th row so that at most ``max_samples`` remain."""
        n = len(self)
        if n <= max_samples:
            return self
        idx = np.linspace(0, n - 1, max_samples).round().astype(int)
        hd = None if self.heading_rad is None else np.asarray(self.heading_rad)[idx]
        return ExportFlight(np.asarray(self.mag_body_nT)[idx], np.asarray(self.pitch_rad)[idx],
                            np.asarray(self.roll_rad)[idx], hd)


@dataclass(frozen=True)
class ErrorStats:
    """Statistics of a heading error series, degrees.

    Attributes
    ----------
    mean_deg, std_deg, rms_deg : float
        Mean, standard deviation (about the mean) and root mean square.
    max_abs_deg : float
        Largest absolute error.
    n : int
        Samples.
    """

    mean_deg: float
    std_deg: float
    rms_deg: float
    max_abs_deg: float
    n: int

    @classmethod
    def of(cls, error_rad: ArrayLike) -> ErrorStats:
        """Statistics of wrapped errors given in radians."""
        e = np.degrees(wrap_angle(np.asarray(error_rad, float)))
        if e.size == 0:
            nan = float("nan")
            return cls(nan, nan, nan, nan, 0)
        return cls(float(np.mean(e)), float(np.std(e)), float(np.sqrt(np.mean(e**2))),
                   float(np.max(np.abs(e))), int(e.size))

    def to_dict(self) -> dict[str, float | int]:
        return {"mean_deg": self.mean_deg, "std_deg": self.std_deg, "rms_deg": self.rms_deg,
                "max_abs_deg": self.max_abs_deg, "samples": self.n}


@dataclass(frozen=True)
class ChainCheck:
    """What an autopilot's correction chain with exported parameters gives on a flight.

    Attributes
    ----------
    heading : ErrorStats
        Heading from the chain minus the reference heading.
    reference : str
        ``"full model"`` (``(I + A)⁻¹ (r − p)``) or ``"reference heading"`` (given with the
        flight, e.g. simulation truth).
    full_model : ErrorStats or None
        Heading error of the full model against the reference heading (None when the full
        model *is* the reference).
    field_rel_max : float
        Largest ``| |c| − |c_full| | / |c_full|`` of the corrected field ``c`` against the full
        model's (the field strength the autopilot's checks and filters see).
    direction_max_deg : float
        Largest angle between ``c`` and the full model's corrected field, deg (3-D field fusion
        sees it; heading sees only part of it).
    """

    heading: ErrorStats
    reference: str
    full_model: ErrorStats | None
    field_rel_max: float
    direction_max_deg: float

    def to_dict(self) -> dict[str, object]:
        return {"heading_error": self.heading.to_dict(), "reference": self.reference,
                "full_model_heading_error": None if self.full_model is None
                else self.full_model.to_dict(),
                "field_rel_max": self.field_rel_max,
                "direction_max_deg": self.direction_max_deg}


def _full_model(a: ArrayLike, p_nT: ArrayLike, mag: NDArray) -> NDArray:
    w = np.linalg.inv(np.eye(3) + np.asarray(a, float))
    return (mag - np.asarray(p_nT, float)) @ w.T


def compare_corrected(corrected_nT: ArrayLike, flight: ExportFlight, a: ArrayLike,
                      p_nT: ArrayLike) -> ChainCheck:
    """Heading and field of an autopilot-corrected flight against the full model (and reference).

    Parameters
    ----------
    corrected_nT : array_like (N, 3)
        The flight's raw field after the autopilot's correction chain, body axes, nT.
    flight : ExportFlight
    a, p_nT : array_like
        The Poisson coefficients the export came from (the full model).
    """
    c = np.asarray(corrected_nT, float)
    full = _full_model(a, p_nT, np.asarray(flight.mag_body_nT, float))
    psi = tilt_compensated_heading(c, flight.pitch_rad, flight.roll_rad)
    psi_full = tilt_compensated_heading(full, flight.pitch_rad, flight.roll_rad)
    if flight.heading_rad is None:
        heading, ref, full_stats = ErrorStats.of(psi - psi_full), "full model", None
    else:
        ref_h = np.asarray(flight.heading_rad, float)
        heading, ref = ErrorStats.of(psi - ref_h), "reference heading"
        full_stats = ErrorStats.of(psi_full - ref_h)
    nc = np.linalg.norm(c, axis=1)
    nf = np.linalg.norm(full, axis=1)
    cosang = np.clip(np.sum(c * full, axis=1) / np.maximum(nc * nf, 1e-300), -1.0, 1.0)
    return ChainCheck(heading=heading, reference=ref, full_model=full_stats,
                      field_rel_max=float(np.max(np.abs(nc - nf) / nf)) if nf.size else 0.0,
                      direction_max_deg=float(np.degrees(np.max(np.arccos(cosang))))
                      if nf.size else 0.0)


@dataclass(frozen=True)
class HeadingFit:
    """Result of :func:`fit_symmetric_for_heading` (body axes).

    Attributes
    ----------
    symmetric : ndarray (3, 3)
        ``S`` of the correction ``S (r − o)``.
    offset_nT : ndarray (3,)
        ``o``, nT.
    heading_rms_deg : float
        rms heading difference from the full model over the fitted samples after the fit.
    start_heading_rms_deg : float
        The same for the symmetric polar factor with ``o = p`` (the fit's start).
    samples : int
    """

    symmetric: NDArray
    offset_nT: NDArray
    heading_rms_deg: float
    start_heading_rms_deg: float
    samples: int


_IU = np.triu_indices(3)


def _sym(v: NDArray) -> NDArray:
    s = np.zeros((3, 3))
    s[_IU] = v
    return s + np.triu(s, 1).T


def fit_symmetric_for_heading(a: ArrayLike, p_nT: ArrayLike, flight: ExportFlight, *,
                              field_weight: float = 0.1, max_samples: int = 4000) -> HeadingFit:
    """Symmetric ``S`` and offset ``o`` whose correction ``S (r − o)`` best keeps the heading.

    Minimizes ``Σ wrap(ψ(S (r − o)) − ψ(W (r − p)))² + field_weight² Σ |S (r − o) − W (r − p)|²/T²``
    over the flight's samples (``W = (I + A)⁻¹``, ``T`` the median full-model field, ψ the
    tilt-compensated heading with the flight's attitude) with
    :func:`scipy.optimize.least_squares`, starting from the symmetric polar factor of ``W``
    (``W = U P``) and ``o = p``.

    Parameters
    ----------
    a, p_nT : array_like
        Poisson coefficients (body axes; ``p`` in nT).
    flight : ExportFlight
    field_weight : float
        Weight of the relative field-vector difference against heading in radians; it pins what
        heading cannot see (common scale, the vertical in level flight).
    max_samples : int
        Rows used (evenly thinned).
    """
    from scipy.linalg import polar
    from scipy.optimize import least_squares

    if not field_weight >= 0:
        raise ValueError("field_weight must be >= 0")
    fl = flight.thinned(max_samples)
    r = np.asarray(fl.mag_body_nT, float)
    if r.shape[0] < 9:
        raise ValueError(f"the heading fit needs at least 9 samples, got {r.shape[0]}")
    pv = np.asarray(p_nT, float)
    w = np.linalg.inv(np.eye(3) + np.asarray(a, float))
    full = (r - pv) @ w.T
    psi_full = tilt_compensated_heading(full, fl.pitch_rad, fl.roll_rad)
    t_ref = float(np.median(np.linalg.norm(full, axis=1)))
    _, p_sym = polar(w, side="right")

    def unpack(x: NDArray) -> tuple[NDArray, NDArray]:
        return _sym(x[:6]), x[6:] * t_ref

    def residuals(x: NDArray) -> NDArray:
        s, o = unpack(x)
        c = (r - o) @ s.T
        dpsi = wrap_angle(tilt_compensated_heading(c, fl.pitch_rad, fl.roll_rad) - psi_full)
        return np.concatenate([dpsi, field_weight * ((c - full) / t_ref).ravel()])

    x0 = np.concatenate([p_sym[_IU], pv / t_ref])
    n = r.shape[0]
    start = float(np.degrees(np.sqrt(np.mean(residuals(x0)[:n] ** 2))))
    sol = least_squares(residuals, x0, method="lm", x_scale="jac")
    s, o = unpack(sol.x)
    end = float(np.degrees(np.sqrt(np.mean(residuals(sol.x)[:n] ** 2))))
    if end > start:  # never worse than the start
        s, o, end = p_sym, pv.copy(), start
    return HeadingFit(symmetric=s, offset_nT=o, heading_rms_deg=end,
                      start_heading_rms_deg=start, samples=n)
