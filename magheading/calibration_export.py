"""Export Poisson coefficients as autopilot compass calibration parameters.

Our model (body axes): ``r = (I + A) H + p`` — ``r`` measured, ``H`` true field, both nT.  The
exact correction is therefore ``H = W (r − p)`` with ``W = (I + A)⁻¹``.

The autopilots' chains (checked in their sources)
-------------------------------------------------
ArduPilot (``AP_Compass_Backend``: ``rotate_field`` then ``correct_field``)
    ``corrected = M · (s · (C · raw + OFS))`` (+ a motor-interference offset), ``OFS`` in
    milligauss, ``s = COMPASS_SCALE`` (applied only inside ``[1/1.5, 1.5]``), the symmetric
    ``M = [[DIA_X, ODI_X, ODI_Y], [ODI_X, DIA_Y, ODI_Z], [ODI_Y, ODI_Z, DIA_Z]]`` and the
    sensor→body rotation ``C`` of ``COMPASS_ORIENTn`` (external compass) or ``AHRS_ORIENTATION``
    (internal compass).  ``COMPASS_ORIENTn = 101`` (102) selects the custom rotation
    ``CUST_ROT1_ROLL/PITCH/YAW`` (``CUST_ROT2_*``, with ``CUST_ROT_ENABLE = 1``): Euler 321 in
    degrees, ``C = R_z(yaw) R_y(pitch) R_x(roll)`` (:mod:`magheading.autopilot_chain`).
PX4 (``calibration::Magnetometer::Correct``)
    ``corrected = R · S · (raw − OFF)``, ``OFF`` in gauss (``CAL_MAGn_XOFF…``), ``S`` symmetric
    with diagonal ``CAL_MAGn_XSCALE/YSCALE/ZSCALE`` and off-diagonals ``XODIAG`` (S₀₁), ``YODIAG``
    (S₀₂), ``ZODIAG`` (S₁₂), ``R`` the sensor→body rotation of the ``CAL_MAGn_ROT`` *enum*
    (external magnetometer) or of the board (internal): no free rotation.

What each export keeps (:class:`RotationHandling`)
--------------------------------------------------
``CUSTOM_ROTATION`` (ArduPilot, default of :func:`export_ardupilot`)
    Left polar decomposition ``W = P U`` (``P`` symmetric positive definite, ``U`` a rotation,
    :func:`scipy.linalg.polar` ``side="left"``): the rotation is applied *first*, which is
    ArduPilot's order.  With the orientation ``R₀`` in effect when the flight was logged
    (``raw_body = R₀ raw_sensor``) the export is exact:
    ``C = U R₀`` (``COMPASS_ORIENTn = 101``, ``CUST_ROT1_*`` = Euler 321 of ``C``),
    ``s M = P`` and ``OFS = −C R₀ᵀ p`` (the offsets in the rotated sensor frame, mG).
``HEADING_FIT`` (PX4 default when a flight is given; ArduPilot on request)
    The symmetric matrix and offsets that minimize the heading error over the flight's attitudes
    (:func:`magheading.autopilot_chain.fit_symmetric_for_heading`); the rotation is lost and the
    heading error that remains is *measured* by running the autopilot's chain on the flight.
``POLAR`` (what :func:`to_ardupilot` / :func:`to_px4` give)
    Right polar decomposition ``W = U P``, ``P`` exported, ``U`` dropped: the corrected field has
    the right magnitude but is the true field rotated by ``Uᵀ``.  A field-direction error is
    amplified by about ``tan I`` in heading — at 71° dip a 2° rotation costs several degrees,
    also in level flight.  :func:`split_correction` reports ``U``.

The limits each autopilot enforces or documents are checked (:class:`LimitViolation`).
Coefficients that include a common scale (``T`` and the scale of ``I+A`` are not separable from
magnetometer + attitude alone) export that scale; for ArduPilot it goes into ``COMPASS_SCALE``
when the diagonal would leave its documented 0.8–1.2.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .autopilot_chain import (
    ROTATION_CUSTOM_1,
    ChainCheck,
    ExportFlight,
    ardupilot_rotation_matrix,
    compare_corrected,
    euler321_angles,
    fit_symmetric_for_heading,
    px4_rotation_matrix,
)

__all__ = [
    "CorrectionSplit",
    "ParamFormat",
    "RotationHandling",
    "AutopilotTarget",
    "LimitKind",
    "LimitViolation",
    "AutopilotExport",
    "split_correction",
    "to_ardupilot",
    "from_ardupilot",
    "to_px4",
    "from_px4",
    "apply_ardupilot",
    "apply_px4",
    "export_ardupilot",
    "export_px4",
    "check_ardupilot",
    "check_px4",
    "write_param_file",
    "TURN_CHECK_BANK_DEG",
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


class RotationHandling(enum.Enum):
    """What an export does with the rotational part of ``(I + A)⁻¹`` (see the module doc)."""

    #: ArduPilot: carry it in a custom sensor rotation (``COMPASS_ORIENTn = 101/102``); exact.
    CUSTOM_ROTATION = "custom"
    #: Symmetric matrix and offsets fitted for the heading over a flight; the residual measured.
    HEADING_FIT = "fit"
    #: Symmetric polar factor only; the rotation is dropped (reported by :func:`split_correction`).
    POLAR = "polar"


class AutopilotTarget(enum.Enum):
    """The autopilot an export is for."""

    ARDUPILOT = "ardupilot"
    PX4 = "px4"


class LimitKind(enum.Enum):
    """How an autopilot treats a value outside a limit."""

    #: The autopilot refuses it (arming check) or ignores it.
    ENFORCED = "enforced"
    #: Outside the parameter's documented range (ground stations warn); the firmware uses it.
    DOCUMENTED = "documented"


@dataclass(frozen=True)
class LimitViolation:
    """An exported value outside a limit of the target autopilot.

    Attributes
    ----------
    name : str
        Parameter (or quantity) name.
    value : float
    low, high : float
        The limit.
    kind : LimitKind
    consequence : str
        What the autopilot does about it.
    """

    name: str
    value: float
    low: float
    high: float
    kind: LimitKind
    consequence: str

    def sentence(self) -> str:
        """One line for a report."""
        return (f"{self.name} = {self.value:.6g} outside [{self.low:g}, {self.high:g}] "
                f"({self.kind.value}): {self.consequence}")

    def to_dict(self) -> dict[str, object]:
        return {"name": self.name, "value": self.value, "low": self.low, "high": self.high,
                "kind": self.kind.value, "consequence": self.consequence}


@dataclass(frozen=True)
class AutopilotExport:
    """Parameters for one autopilot and what they keep and lose.

    Attributes
    ----------
    target : AutopilotTarget
    params : dict
        Parameter name → value, ready for :func:`write_param_file`.
    rotation : RotationHandling
        How the rotational part of ``(I + A)⁻¹`` was handled.
    rotation_angle_deg : float
        Angle of the rotational part (polar factor ``U``), deg.
    carried_rotation_deg : float
        How much of it the parameters carry: all of it with ``CUSTOM_ROTATION``, 0 otherwise.
    custom_euler_deg : tuple of float or None
        ``(roll, pitch, yaw)`` of the custom rotation (``CUSTOM_ROTATION`` only), deg.
    check : ChainCheck or None
        The autopilot's own chain with these parameters applied to the flight the export was
        given (None without a flight): heading error (mean, std, max) and field distortion.
    level_check, turn_check : ChainCheck or None
        The same on synthetic flights over all headings at the flight's median field and
        inclination with the full model as the truth: level, and banked ±30°
        (:data:`TURN_CHECK_BANK_DEG`) — what the export does off the flight's own attitudes
        (None without a flight).
    limits : tuple of LimitViolation
    notes : tuple of str
        What the user must know (reboot, shared custom rotation, forced external compass…).
    """

    target: AutopilotTarget
    params: dict[str, float]
    rotation: RotationHandling
    rotation_angle_deg: float
    carried_rotation_deg: float
    custom_euler_deg: tuple[float, float, float] | None
    check: ChainCheck | None
    level_check: ChainCheck | None
    turn_check: ChainCheck | None
    limits: tuple[LimitViolation, ...]
    notes: tuple[str, ...]

    def to_dict(self) -> dict[str, object]:
        """JSON-ready summary (parameters, loss, checks, limits, notes)."""
        return {
            "target": self.target.value,
            "rotation": self.rotation.value,
            "rotation_angle_deg": self.rotation_angle_deg,
            "carried_rotation_deg": self.carried_rotation_deg,
            "custom_euler_deg": None if self.custom_euler_deg is None
            else list(self.custom_euler_deg),
            "params": dict(self.params),
            "flight_check": None if self.check is None else self.check.to_dict(),
            "level_flight_check": None if self.level_check is None
            else self.level_check.to_dict(),
            "turn_check": None if self.turn_check is None else self.turn_check.to_dict(),
            "turn_check_bank_deg": TURN_CHECK_BANK_DEG,
            "limits": [v.to_dict() for v in self.limits],
            "notes": list(self.notes),
        }


def _ap_suffix(compass_index: int) -> str:
    if compass_index not in (1, 2, 3):
        raise ValueError(f"compass_index must be 1, 2 or 3, got {compass_index}")
    return "" if compass_index == 1 else str(compass_index)


def _ap_orient_names(compass_index: int) -> tuple[str, str]:
    """``(COMPASS_ORIENTn, COMPASS_EXTERNn)`` of compass 1–3."""
    if compass_index == 1:
        return "COMPASS_ORIENT", "COMPASS_EXTERNAL"
    return f"COMPASS_ORIENT{compass_index}", f"COMPASS_EXTERN{compass_index}"


def _ap_symmetric_params(m: NDArray, ofs_mG: NDArray, scale: float, s: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for i, ax in enumerate("XYZ"):
        out[f"COMPASS_OFS{s}_{ax}"] = float(ofs_mG[i])
    for i, ax in enumerate("XYZ"):
        out[f"COMPASS_DIA{s}_{ax}"] = float(m[i, i])
    out[f"COMPASS_ODI{s}_X"] = float(m[0, 1])
    out[f"COMPASS_ODI{s}_Y"] = float(m[0, 2])
    out[f"COMPASS_ODI{s}_Z"] = float(m[1, 2])
    out[f"COMPASS_SCALE{s}"] = float(scale)
    return out


def to_ardupilot(a: ArrayLike, p_nT: ArrayLike, *, compass_index: int = 1) -> dict[str, float]:
    """ArduPilot ``COMPASS_*`` parameters of the symmetric polar factor (rotation dropped).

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
        cannot be represented without a custom rotation is dropped (``RotationHandling.POLAR``;
        :func:`split_correction`); :func:`export_ardupilot` keeps it.
    """
    am, pv = _check(a, p_nT)
    m = split_correction(am).symmetric
    return _ap_symmetric_params(m, -pv / _NT_PER_MG, 1.0, _ap_suffix(compass_index))


# ArduPilot's limits (AP_Compass parameters, CompassCalibrator, AP_Arming)
_AP_OFFSETS_MAX_MG = 1800.0      # COMPASS_OFFS_MAX default: arming fails above (vector length)
_AP_SCALE_MIN, _AP_SCALE_MAX = 1.0 / 1.5, 1.5   # COMPASS_SCALE ignored outside
_AP_FIELD_MIN_MG, _AP_FIELD_MAX_MG = 185.0, 875.0  # arming "check mag field"


def _ap_split_scale(p_sym: NDArray) -> tuple[NDArray, float]:
    """``(M, s)`` with ``s M = P``: ``s = 1`` unless the diagonal leaves 0.8–1.2."""
    d = np.diag(p_sym)
    if np.all((d >= 0.8) & (d <= 1.2)):
        return p_sym, 1.0
    s = float(np.linalg.det(p_sym) ** (1.0 / 3.0))
    if not _AP_SCALE_MIN <= s <= _AP_SCALE_MAX:
        return p_sym, 1.0
    return p_sym / s, s


def _ap_limits(params: dict[str, float], s: str) -> list[LimitViolation]:
    out: list[LimitViolation] = []
    ofs = np.array([params[f"COMPASS_OFS{s}_{a}"] for a in "XYZ"])
    length = float(np.linalg.norm(ofs))
    if length > _AP_OFFSETS_MAX_MG:
        out.append(LimitViolation(f"|COMPASS_OFS{s}|", length, 0.0, _AP_OFFSETS_MAX_MG,
                                  LimitKind.ENFORCED, "arming check 'Compass offsets too high' "
                                  "fails unless COMPASS_OFFS_MAX is raised"))
    for a, v in zip("XYZ", ofs, strict=True):
        if abs(v) > 400.0:
            out.append(LimitViolation(f"COMPASS_OFS{s}_{a}", float(v), -400.0, 400.0,
                                      LimitKind.DOCUMENTED, "ground stations flag it"))
    for a in "XYZ":
        v = params[f"COMPASS_DIA{s}_{a}"]
        if not 0.8 <= v <= 1.2:
            kind = LimitKind.DOCUMENTED if 0.2 < v < 5.0 else LimitKind.ENFORCED
            out.append(LimitViolation(
                f"COMPASS_DIA{s}_{a}", v, 0.8, 1.2, kind,
                "ground stations flag it" if kind is LimitKind.DOCUMENTED
                else "outside what the onboard calibrator ever accepts (0.2–5)"))
        v = params[f"COMPASS_ODI{s}_{a}"]
        if abs(v) > 0.2:
            kind = LimitKind.DOCUMENTED if abs(v) < 1.0 else LimitKind.ENFORCED
            out.append(LimitViolation(
                f"COMPASS_ODI{s}_{a}", v, -0.2, 0.2, kind,
                "ground stations flag it" if kind is LimitKind.DOCUMENTED
                else "outside what the onboard calibrator ever accepts (|ODI| < 1)"))
    sc = params.get(f"COMPASS_SCALE{s}", 1.0)
    if sc and not _AP_SCALE_MIN <= sc <= _AP_SCALE_MAX:
        out.append(LimitViolation(f"COMPASS_SCALE{s}", sc, _AP_SCALE_MIN, _AP_SCALE_MAX,
                                  LimitKind.ENFORCED, "the firmware ignores the scale factor"))
    return out


def _field_limits(corrected_nT: NDArray, name: str) -> list[LimitViolation]:
    f = float(np.median(np.linalg.norm(corrected_nT, axis=1))) / _NT_PER_MG
    if _AP_FIELD_MIN_MG <= f <= _AP_FIELD_MAX_MG:
        return []
    return [LimitViolation(name, f, _AP_FIELD_MIN_MG, _AP_FIELD_MAX_MG, LimitKind.ENFORCED,
                           "arming check 'Check mag field' fails")]


def _orientation_label(orientation: int | ArrayLike | None) -> str:
    if orientation is None:
        return "none"
    if isinstance(orientation, (int, np.integer)):
        return str(int(orientation))
    return "matrix " + str(np.round(np.asarray(orientation, float), 6).tolist())


def _synthetic_flight(a: NDArray, p: NDArray, flight: ExportFlight, bank_deg: float = 0.0,
                      headings: int = 360) -> ExportFlight:
    """All headings at the flight's median field and inclination, level (``bank_deg = 0``) or
    banked ``±bank_deg``, with the full model as the truth: ``r = (I + A) H + p``."""
    from .frames import body_field, level_components

    w = np.linalg.inv(np.eye(3) + a)
    full = (np.asarray(flight.mag_body_nT, float) - p) @ w.T
    lvl = level_components(full, flight.pitch_rad, flight.roll_rad)
    t = float(np.median(np.linalg.norm(full, axis=1)))
    inc = float(np.median(np.arctan2(lvl[:, 2], np.hypot(lvl[:, 0], lvl[:, 1]))))
    psi = np.linspace(-np.pi, np.pi, headings, endpoint=False)
    rolls = [0.0] if bank_deg == 0 else [np.radians(bank_deg), -np.radians(bank_deg)]
    psi_all = np.tile(psi, len(rolls))
    roll_all = np.repeat(rolls, headings)
    zero = np.zeros_like(psi_all)
    h = body_field(psi_all, zero, roll_all, t, inc)
    return ExportFlight(h @ (np.eye(3) + a).T + p, zero, roll_all, psi_all)


#: Bank angle of the synthetic turn check of an export, deg.
TURN_CHECK_BANK_DEG = 30.0


def _symmetric_correction(rot: RotationHandling, am: NDArray, pv: NDArray, flight: ExportFlight | None,
                          field_weight: float, notes: list[str]) -> tuple[NDArray, NDArray]:
    """The symmetric matrix and offsets (nT) an autopilot without a free rotation gets: fitted
    for heading over the flight (``HEADING_FIT``, a note added) or the symmetric factor of the
    polar decomposition of (I + A)⁻¹ with the full model's offsets (``POLAR``)."""
    if rot is RotationHandling.HEADING_FIT:
        if flight is None:
            raise ValueError("RotationHandling.HEADING_FIT needs the flight")
        fit = fit_symmetric_for_heading(am, pv, flight, field_weight=field_weight)
        notes.append(f"symmetric matrix fitted for heading over {fit.samples} samples "
                     f"(rms {fit.start_heading_rms_deg:.3f} -> {fit.heading_rms_deg:.3f} deg "
                     "against the full model)")
        return fit.symmetric, fit.offset_nT
    from scipy.linalg import polar

    _, sym = polar(np.linalg.inv(np.eye(3) + am), side="right")
    return sym, pv


def export_ardupilot(
    a: ArrayLike,
    p_nT: ArrayLike,
    *,
    compass_index: int = 1,
    rotation: RotationHandling | str = RotationHandling.CUSTOM_ROTATION,
    orientation: int | ArrayLike | None = None,
    internal: bool = False,
    custom_slot: int = 1,
    flight: ExportFlight | None = None,
    field_weight: float = 0.1,
) -> AutopilotExport:
    """ArduPilot compass parameters that keep what they can, and say what they lose.

    Parameters
    ----------
    a : array_like (3, 3)
        Induced coefficients, body axes (the axes of the logged field).
    p_nT : array_like (3,)
        Permanent field, nT.
    compass_index : {1, 2, 3}
    rotation : RotationHandling
        ``CUSTOM_ROTATION`` (default): exact, through ``COMPASS_ORIENTn = 101/102`` and
        ``CUST_ROTk_ROLL/PITCH/YAW``.  ``HEADING_FIT`` (needs ``flight``) or ``POLAR``: symmetric
        only, the orientation is not touched.
    orientation : int or array_like (3, 3), optional
        The orientation in effect when the flight was logged (``COMPASS_ORIENTn``, or
        ``AHRS_ORIENTATION`` for an internal compass): an ArduPilot ``Rotation`` value or the
        sensor→body matrix.  The custom rotation is composed with it (``C = U R₀``).
    internal : bool
        The compass is internal (ArduPilot then rotates it by ``AHRS_ORIENTATION`` and ignores
        ``COMPASS_ORIENTn``).  With ``CUSTOM_ROTATION`` the export sets ``COMPASS_EXTERNn = 2``
        (ForcedExternal) so that ``COMPASS_ORIENTn`` applies; give the board orientation as
        ``orientation``.
    custom_slot : {1, 2}
        Which custom rotation to use (another sensor may already use slot 1).
    flight : ExportFlight, optional
        Raw field and attitude: the fit for ``HEADING_FIT`` and the check of the export.
    field_weight : float
        See :func:`~magheading.autopilot_chain.fit_symmetric_for_heading`.

    Returns
    -------
    AutopilotExport
    """
    from scipy.linalg import polar

    am, pv = _check(a, p_nT)
    rot = RotationHandling(rotation)
    s = _ap_suffix(compass_index)
    if custom_slot not in (1, 2):
        raise ValueError(f"custom_slot must be 1 or 2, got {custom_slot}")
    r0 = ardupilot_rotation_matrix(orientation)
    w = np.linalg.inv(np.eye(3) + am)
    split = split_correction(am)
    notes: list[str] = []
    euler: tuple[float, float, float] | None = None
    carried = 0.0
    orient_name, extern_name = _ap_orient_names(compass_index)
    if rot is RotationHandling.CUSTOM_ROTATION:
        u_left, p_left = polar(w, side="left")          # W = P U: rotation first, as ArduPilot
        c = u_left @ r0
        m, sc = _ap_split_scale(p_left)
        ofs = -(c @ r0.T @ pv) / _NT_PER_MG
        params = _ap_symmetric_params(m, ofs, sc, s)
        euler = euler321_angles(c)
        params[orient_name] = float(ROTATION_CUSTOM_1 + custom_slot - 1)
        params["CUST_ROT_ENABLE"] = 1.0
        for name, v in zip(("ROLL", "PITCH", "YAW"), euler, strict=True):
            params[f"CUST_ROT{custom_slot}_{name}"] = v
        if internal:
            params[extern_name] = 2.0
            notes.append(f"{extern_name}=2 (ForcedExternal): the internal compass is rotated by "
                         f"{orient_name} instead of AHRS_ORIENTATION; the custom rotation "
                         f"includes the board orientation given ({_orientation_label(orientation)})")
        carried = split.rotation_angle_deg
        notes.append(f"{orient_name}={int(params[orient_name])} selects CUST_ROT{custom_slot}_*, "
                     "which every sensor set to that value shares (AHRS_ORIENTATION too); the "
                     "custom rotation takes effect after a reboot")
        notes.append(f"custom rotation = correction rotation {split.rotation_angle_deg:.3f} deg "
                     f"composed with the orientation in effect ({_orientation_label(orientation)})")
    else:
        sym_b, off_b = _symmetric_correction(rot, am, pv, flight, field_weight, notes)
        # the chain keeps the orientation in effect: M s (R0 raw + OFS) = sym_b (r_b - off_b)
        m, sc = _ap_split_scale(sym_b)
        params = _ap_symmetric_params(m, -off_b / _NT_PER_MG, sc, s)
        notes.append(f"the {split.rotation_angle_deg:.3f} deg rotational part of the correction "
                     "is not carried (no custom rotation)")
    limits = _ap_limits(params, s)
    check = level = turn = None
    if flight is not None:
        check = check_ardupilot(params, flight, am, pv, compass_index=compass_index,
                                orientation=r0)
        level = check_ardupilot(params, _synthetic_flight(am, pv, flight), am, pv,
                                compass_index=compass_index, orientation=r0)
        turn = check_ardupilot(params, _synthetic_flight(am, pv, flight, TURN_CHECK_BANK_DEG),
                               am, pv, compass_index=compass_index, orientation=r0)
        corrected = apply_ardupilot(params, np.asarray(flight.mag_body_nT, float) @ r0,
                                    compass_index=compass_index, orientation=r0)
        limits += _field_limits(corrected, f"|field| of compass {compass_index} (mG)")
    return AutopilotExport(AutopilotTarget.ARDUPILOT, params, rot, split.rotation_angle_deg,
                           carried, euler, check, level, turn, tuple(limits), tuple(notes))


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
    scale = float(params.get(f"COMPASS_SCALE{s}", 1.0))
    if not _AP_SCALE_MIN <= scale <= _AP_SCALE_MAX:  # as the firmware: ignored outside
        scale = 1.0
    return ofs, mat, scale


def _ap_orientation(params: dict[str, float], compass_index: int,
                    orientation: int | ArrayLike | None) -> NDArray:
    """The sensor→body rotation ArduPilot applies to this compass with these parameters."""
    orient_name, extern_name = _ap_orient_names(compass_index)
    custom = {k: (params.get(f"CUST_ROT{k}_ROLL", 0.0), params.get(f"CUST_ROT{k}_PITCH", 0.0),
                  params.get(f"CUST_ROT{k}_YAW", 0.0)) for k in (1, 2)}
    if extern_name in params and params[extern_name] == 0:
        value = params.get("AHRS_ORIENTATION")
    else:
        value = params.get(orient_name)
    if value is None:
        return ardupilot_rotation_matrix(orientation)
    return ardupilot_rotation_matrix(int(value), custom)


def apply_ardupilot(
    params: dict[str, float], raw_nT: ArrayLike, *, compass_index: int = 1,
    orientation: int | ArrayLike | None = None,
) -> NDArray:
    """ArduPilot's chain ``M · (s · (C · raw + OFS))`` on raw fields (N, 3), nT in and out.

    ``raw_nT`` is in the frame the orientation acts on (the driver's sensor frame).  ``C`` is
    the orientation of ``COMPASS_ORIENTn`` in ``params`` (custom rotations from
    ``CUST_ROTk_*``; ``AHRS_ORIENTATION`` when ``COMPASS_EXTERNn = 0``), else ``orientation``
    (the vehicle's value, enum or matrix), else none.  ``COMPASS_SCALE`` outside
    ``[1/1.5, 1.5]`` is ignored as on board.  The motor-interference term is not modelled.
    """
    s = _ap_suffix(compass_index)
    ofs, mat, scale = _ap_matrix(params, s)
    c = _ap_orientation(params, compass_index, orientation)
    r = np.asarray(raw_nT, float)
    return (scale * (r @ c.T + ofs * _NT_PER_MG)) @ mat.T


def from_ardupilot(params: dict[str, float], *, compass_index: int = 1,
                   nominal_orientation: int | ArrayLike | None = None
                   ) -> tuple[NDArray, NDArray]:
    """Poisson ``(A, p_nT)`` equivalent to ArduPilot parameters.

    Without ``nominal_orientation`` the orientation parameters are ignored (the orientation is
    taken as the mounting, the frame of ``A`` is the rotated one; ``A`` is symmetric-inverse).
    With it (the orientation that maps the sensor to the body axes of ``A``) a custom or other
    orientation in ``params`` that differs from it becomes part of ``A``:
    ``(I + A)⁻¹ = s M C R₀ᵀ``, ``p = −R₀ Cᵀ OFS``.
    """
    s = _ap_suffix(compass_index)
    ofs, mat, scale = _ap_matrix(params, s)
    if nominal_orientation is None:
        c = r0 = np.eye(3)
    else:
        c = _ap_orientation(params, compass_index, nominal_orientation)
        r0 = ardupilot_rotation_matrix(nominal_orientation)
    w = scale * mat @ c @ r0.T
    a = np.linalg.inv(w) - np.eye(3)
    return a, -(r0 @ c.T @ ofs) * _NT_PER_MG


def check_ardupilot(params: dict[str, float], flight: ExportFlight, a: ArrayLike,
                    p_nT: ArrayLike, *, compass_index: int = 1,
                    orientation: int | ArrayLike | None = None) -> ChainCheck:
    """Run ArduPilot's chain with ``params`` on a flight and compare with the full model.

    The flight's field is in body axes (the orientation ``orientation`` already applied, as in
    a log); the autopilot's raw input is therefore ``R₀ᵀ r``.
    """
    r0 = ardupilot_rotation_matrix(orientation)
    raw_sensor = np.asarray(flight.mag_body_nT, float) @ r0
    corrected = apply_ardupilot(params, raw_sensor, compass_index=compass_index, orientation=r0)
    return compare_corrected(corrected, flight, a, p_nT)


def _px4_params(n: int, s_sensor: NDArray, off_sensor_nT: NDArray) -> dict[str, float]:
    off = off_sensor_nT / _NT_PER_GAUSS
    out = {f"CAL_MAG{n}_{ax}OFF": float(off[i]) for i, ax in enumerate("XYZ")}
    out.update({f"CAL_MAG{n}_{ax}SCALE": float(s_sensor[i, i]) for i, ax in enumerate("XYZ")})
    out[f"CAL_MAG{n}_XODIAG"] = float(s_sensor[0, 1])
    out[f"CAL_MAG{n}_YODIAG"] = float(s_sensor[0, 2])
    out[f"CAL_MAG{n}_ZODIAG"] = float(s_sensor[1, 2])
    return out


def to_px4(
    a: ArrayLike,
    p_nT: ArrayLike,
    *,
    mag_index: int = 0,
    sensor_to_body: ArrayLike | None = None,
) -> dict[str, float]:
    """PX4 ``CAL_MAGn_*`` parameters of the symmetric polar factor (rotation dropped).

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
        The rotational part is dropped (``RotationHandling.POLAR``); :func:`export_px4` with a
        flight fits the symmetric matrix for the heading instead and measures the loss.
    """
    am, pv = _check(a, p_nT)
    if not 0 <= mag_index <= 3:
        raise ValueError(f"mag_index must be 0..3, got {mag_index}")
    rot = np.eye(3) if sensor_to_body is None else np.asarray(sensor_to_body, float)
    sym_b = split_correction(am).symmetric
    return _px4_params(mag_index, rot.T @ sym_b @ rot, rot.T @ pv)


def export_px4(
    a: ArrayLike,
    p_nT: ArrayLike,
    *,
    mag_index: int = 0,
    rotation: RotationHandling | str | None = None,
    orientation: int | ArrayLike | None = None,
    flight: ExportFlight | None = None,
    field_weight: float = 0.1,
) -> AutopilotExport:
    """PX4 ``CAL_MAGn_*`` parameters that keep what they can, with the heading error they give.

    PX4's ``CAL_MAGn_ROT`` is an enum, so the rotational part of ``(I + A)⁻¹`` cannot be
    carried.  With a flight the symmetric matrix and offsets are fitted for the heading over the
    flight's attitudes (``HEADING_FIT``, the default then) and PX4's own chain
    ``R S (raw − OFF)`` is run on the flight to report the heading error they give
    (:attr:`AutopilotExport.check`); without one, the symmetric polar factor (``POLAR``).

    Parameters
    ----------
    a, p_nT : array_like
        Coefficients, body axes (``p`` in nT).
    mag_index : int
        ``n`` in ``CAL_MAGn_*`` (0–3).
    rotation : RotationHandling, optional
        ``HEADING_FIT`` or ``POLAR``; ``CUSTOM_ROTATION`` is refused.
    orientation : int or array_like (3, 3), optional
        The magnetometer's sensor→body rotation: a PX4 ``Rotation`` value (written as
        ``CAL_MAGn_ROT``, external magnetometers) or a matrix (not written).
    flight : ExportFlight, optional
    field_weight : float
        See :func:`~magheading.autopilot_chain.fit_symmetric_for_heading`.
    """

    am, pv = _check(a, p_nT)
    if not 0 <= mag_index <= 3:
        raise ValueError(f"mag_index must be 0..3, got {mag_index}")
    rot = (RotationHandling.HEADING_FIT if flight is not None else RotationHandling.POLAR) \
        if rotation is None else RotationHandling(rotation)
    if rot is RotationHandling.CUSTOM_ROTATION:
        raise ValueError("PX4 cannot carry a free rotation (CAL_MAGn_ROT is an enum): "
                         "use RotationHandling.HEADING_FIT or POLAR")
    r = px4_rotation_matrix(orientation)
    split = split_correction(am)
    notes: list[str] = []
    sym_b, off_b = _symmetric_correction(rot, am, pv, flight, field_weight, notes)
    params = _px4_params(mag_index, r.T @ sym_b @ r, r.T @ off_b)
    if isinstance(orientation, (int, np.integer)):
        params[f"CAL_MAG{mag_index}_ROT"] = float(int(orientation))
    notes.append(f"the {split.rotation_angle_deg:.3f} deg rotational part of the correction "
                 "cannot be carried (CAL_MAGn_ROT is an enum)")
    check = level = turn = None
    if flight is not None:
        check = check_px4(params, flight, am, pv, mag_index=mag_index, sensor_to_body=r)
        level = check_px4(params, _synthetic_flight(am, pv, flight), am, pv,
                          mag_index=mag_index, sensor_to_body=r)
        turn = check_px4(params, _synthetic_flight(am, pv, flight, TURN_CHECK_BANK_DEG), am, pv,
                         mag_index=mag_index, sensor_to_body=r)
    return AutopilotExport(AutopilotTarget.PX4, params, rot, split.rotation_angle_deg, 0.0,
                           None, check, level, turn, (), tuple(notes))


def _px4_parts(params: dict[str, float], n: int) -> tuple[NDArray, NDArray]:
    try:
        off = np.array([params[f"CAL_MAG{n}_{a}OFF"] for a in "XYZ"], float)
    except KeyError as exc:
        raise KeyError(f"missing PX4 parameter {exc.args[0]}") from exc
    d = [params.get(f"CAL_MAG{n}_{a}SCALE", 1.0) for a in "XYZ"]
    xo, yo, zo = (params.get(f"CAL_MAG{n}_{a}ODIAG", 0.0) for a in "XYZ")
    s = np.array([[d[0], xo, yo], [xo, d[1], zo], [yo, zo, d[2]]], float)
    return off, s


def _px4_rotation(params: dict[str, float], n: int, sensor_to_body: ArrayLike | None) -> NDArray:
    if sensor_to_body is not None:
        return np.asarray(sensor_to_body, float)
    value = params.get(f"CAL_MAG{n}_ROT", -1.0)
    return px4_rotation_matrix(int(value)) if value >= 0 else np.eye(3)


def apply_px4(
    params: dict[str, float],
    raw_sensor_nT: ArrayLike,
    *,
    mag_index: int = 0,
    sensor_to_body: ArrayLike | None = None,
) -> NDArray:
    """PX4's chain ``R · S · (raw − OFF)`` on raw sensor-axis fields (N, 3), nT in and out.

    ``R``: ``sensor_to_body`` if given, else the ``CAL_MAGn_ROT`` enum in ``params`` (≥ 0),
    else identity.
    """
    off, s = _px4_parts(params, mag_index)
    rot = _px4_rotation(params, mag_index, sensor_to_body)
    r = np.asarray(raw_sensor_nT, float)
    return (r - off * _NT_PER_GAUSS) @ s.T @ rot.T


def from_px4(
    params: dict[str, float], *, mag_index: int = 0, sensor_to_body: ArrayLike | None = None
) -> tuple[NDArray, NDArray]:
    """Poisson ``(A, p_nT)`` in body axes equivalent to PX4 parameters."""
    off, s = _px4_parts(params, mag_index)
    rot = _px4_rotation(params, mag_index, sensor_to_body)
    w_b = rot @ s @ rot.T
    return np.linalg.inv(w_b) - np.eye(3), rot @ off * _NT_PER_GAUSS


def check_px4(params: dict[str, float], flight: ExportFlight, a: ArrayLike, p_nT: ArrayLike,
              *, mag_index: int = 0, sensor_to_body: ArrayLike | None = None) -> ChainCheck:
    """Run PX4's chain with ``params`` on a flight (body-axis field) and compare with the full
    model; the autopilot's raw input is ``Rᵀ r``."""
    r = _px4_rotation(params, mag_index, sensor_to_body)
    raw_sensor = np.asarray(flight.mag_body_nT, float) @ r
    corrected = apply_px4(params, raw_sensor, mag_index=mag_index, sensor_to_body=r)
    return compare_corrected(corrected, flight, a, p_nT)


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
