"""Post-flight compass calibration: Poisson coefficients from a flight, quality figures, export.

:func:`calibrate` identifies ``(A, p)`` of ``r = (I + A) H + p`` from a whole flight, either with
the relinearized RTS smoother (:mod:`magheading.estimation.smoother`, default) or with the
regularized batch least-squares fit over the whole flight (:func:`~.estimation.batch.fit_window`).
It reports

* ``residual_rms_nT`` — rms of ``|(I + A)⁻¹ (r − p)| − T_model`` over the flight (the
  compensated field magnitude against the main-field model; an unmapped crustal anomaly and the
  daily variation are part of it).  The common scale of ``I + A`` is set from the field model
  (:func:`_scale_by_field_model`): the magnetometer alone only sees the product of ``I + A``
  and ``T``, and neither estimator keeps that flat direction at its prior by itself (the
  smoother let it drift by 7–19 % on survey flights, which left µT of residual and coefficients
  that disagree with the field model of the next flight they are applied on);
* observability — the prior-normalized information spectrum along the *estimated* path
  (:func:`magheading.analysis.bounds.observability`) with the field modulus held at the model
  (``T`` and a common scale of ``I + A`` are never separable by the data: the field model is what
  fixes that direction, so it is not counted against the flight);
* ``heading_sigma_deg`` — predicted rms heading σ in level flight over all headings when the
  calibration is applied: coefficient covariance mapped through the compensated heading, plus
  fluxgate and attitude noise.

Plausibility (refused before observability, as :class:`CalibrationRefused` with
``kind="implausible"``):

* ``fit_residual_rms_nT`` — rms of ``|(I + A)⁻¹ (r − p)| − T̂`` against the *fitted* field
  modulus ``T̂`` along the flight: what the model leaves unexplained.  A good flight leaves about
  the magnetometer noise (10–90 nT on the simulated 10-nT flights); a field the Poisson model
  cannot describe (a dead or swapped axis, a disturbed log) leaves thousands.  Limit
  ``max_residual_nT``; default ``max(250 nT, 5 σ_mag)`` with ``σ_mag`` the noise measured on the
  log (robust second differences, :func:`magnetometer_noise_nT`), so a MEMS log with 300 nT of
  noise is allowed 1500 nT;
* ``residual_rms_nT`` against the field model may exceed that limit by three σ of the field
  prior (``3 × field_sigma0_nT``, 900 nT by default: an unmapped anomaly, the model's error, the
  common scale the data cannot fix);
* the coefficients: ``det(I + A) ≤ 0`` (a mirrored axis) or a common scale ``det(I + A)^⅓``
  outside ``[0.5, 2]`` (the magnetometer's units are wrong) are refused.

When the flight leaves some combination of coefficients weakly determined (information below
``min_information`` times the prior's in some direction — e.g. straight-and-level flight, where
the heading offset trades against ``b − d`` and ``cZ + P`` … are inseparable) :func:`calibrate`
raises :class:`CalibrationRefused` naming those combinations, unless ``refuse=False``.

Logs calibrated on board (``record.meta["mag_input"]``, :mod:`magheading.onboard`): the fit
describes the logged (corrected) field; :func:`export_calibration` composes it with the
on-board correction so the autopilot parameters are relative to the raw sensor, writes them for
the log's calibration slot, and refuses autopilot parameters (:class:`ExportRefused`) when the
on-board parameters are unknown — JSON, for ``estimate --calibration`` on logs read the same
way, is still written.

Which coefficients are exported: the smoother's estimate at the **last** sample (the vehicle as
it is after the flight) with the smoothed covariance there; for the batch fit the fitted
constants.
"""

from __future__ import annotations

import enum
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .autopilot_chain import ExportFlight
from .calibration_export import (
    AutopilotExport,
    ParamFormat,
    RotationHandling,
    export_ardupilot,
    export_px4,
    split_correction,
    to_ardupilot,
    to_px4,
    write_param_file,
)
from .estimation.ekf import FilterConfig
from .estimation.inputs import FilterInputs, SiteOverride, prepare_inputs
from .estimation.layout import FIELD, HEADING, INCLINATION, INDUCED, N_CORE, PERMANENT
from .frames import axis_map_matrix, body_field, tilt_compensated_heading, wrap_angle
from .onboard import MagInput, mag_input_of
from .record import COEFF_NAMES, FlightRecord, json_safe

__all__ = [
    "CalibrationMethod",
    "ExportFormat",
    "CalibrationOptions",
    "Calibration",
    "CalibrationRefused",
    "ExportRefused",
    "relative_to_raw",
    "export_slot",
    "magnetometer_noise_nT",
    "calibrate",
    "export_calibration",
    "ExportOptions",
    "autopilot_export",
    "calibration_prior",
]


class CalibrationMethod(str, enum.Enum):
    """How the coefficients are identified."""

    SMOOTHER = "smoother"
    BATCH = "batch"


class ExportFormat(str, enum.Enum):
    """Output of :func:`export_calibration`."""

    ARDUPILOT = "ardupilot"
    PX4 = "px4"
    JSON = "json"


@dataclass(frozen=True)
class CalibrationOptions:
    """Options of :func:`calibrate`.

    Attributes
    ----------
    method : CalibrationMethod
    config : FilterConfig
        Priors and noise levels (shared with the heading filters).  The field-modulus random
        walk of the default matters: holding ``T`` at the model (``fix_field``) lowers the
        magnitude residual but lets an unmapped crustal anomaly bias ``c…h, P, Q, R`` by tens
        of their σ (measured on simulated compensation boxes); with the walk the errors are
        consistent with σ and the common scale is limited by the ``T`` prior (300 nT ≈ 0.6 %).
    site, field_model, axis_map
        As for :func:`~.estimation.inputs.prepare_inputs`.
    min_information : float
        Smallest acceptable eigenvalue of the prior-normalized information matrix: 100 means
        the flight must shrink the prior σ at least tenfold in every direction.
    refuse : bool
        Raise :class:`CalibrationRefused` when the flight is not informative enough or the
        result is implausible (False: return it, flagged).
    max_residual_nT : float, optional
        Largest accepted ``fit_residual_rms_nT`` (module docstring); None: ``max(250 nT,
        5 σ_mag)``.  The limit on ``residual_rms_nT`` is this plus ``3 × field_sigma0_nT``.
    level_headings : int
        Headings over which the predicted level-flight heading σ is averaged.
    """

    method: CalibrationMethod = CalibrationMethod.SMOOTHER
    config: FilterConfig = field(default_factory=FilterConfig)
    site: SiteOverride = field(default_factory=SiteOverride)
    field_model: str = "auto"
    axis_map: str | None = None
    min_information: float = 100.0
    refuse: bool = True
    level_headings: int = 24
    max_residual_nT: float | None = None

    def __post_init__(self) -> None:
        if not self.min_information > 0:
            raise ValueError("CalibrationOptions.min_information must be > 0")
        if self.max_residual_nT is not None and not self.max_residual_nT > 0:
            raise ValueError("CalibrationOptions.max_residual_nT must be > 0 nT")
        if self.level_headings < 4:
            raise ValueError("CalibrationOptions.level_headings must be >= 4")


@dataclass(frozen=True)
class Calibration:
    """Result of :func:`calibrate`.

    Attributes
    ----------
    A : ndarray (3, 3)
        Induced coefficients (body axes).
    p_nT : ndarray (3,)
        Permanent field, nT.
    covariance : ndarray (12, 12)
        Covariance of ``a … k, P, Q, R`` (``A`` row-major, then ``p``; nT² for ``p``).
    residual_rms_nT : float
        Compensated field magnitude minus the field model, rms over the flight.
    heading_sigma_deg : float
        Predicted rms heading σ in level flight with this calibration applied.
    eigenvalues : ndarray (15,)
        Prior-normalized information spectrum (ascending); the field modulus is held at the model.
    weak : tuple of str
        Descriptions of the directions below ``min_information`` (empty when observable).
    observable : bool
    method : CalibrationMethod
    n_samples : int
    rotation_angle_deg, heading_offset_deg : float
        What an autopilot's symmetric matrix drops (:func:`~.calibration_export.split_correction`).
    notes : tuple of str
    fit_residual_rms_nT : float
        Compensated field magnitude minus the *fitted* modulus, rms (what the model leaves).
    noise_nT : float
        Magnetometer noise measured on the log (:func:`magnetometer_noise_nT`), nT.
    max_residual_nT, max_model_residual_nT : float
        The limits applied to ``fit_residual_rms_nT`` and ``residual_rms_nT``.
    implausible : tuple of str
        Why the result is implausible (empty when plausible).
    mag_input : MagInput or None
        The magnetometer the log gave and the on-board correction in it (None: raw).
    field_scale : float
        Factor by which the fit's ``I + A`` was rescaled so that the compensated field modulus
        matches the field model over the flight (:func:`_scale_by_field_model`; 1: none).
    flight : ExportFlight or None
        The flight's raw body-axis field and attitude, to fit and check autopilot exports on
        (:func:`autopilot_export`); not part of :meth:`to_dict`.
    """

    A: np.ndarray
    p_nT: np.ndarray
    covariance: np.ndarray
    residual_rms_nT: float
    heading_sigma_deg: float
    eigenvalues: np.ndarray
    weak: tuple[str, ...]
    observable: bool
    method: CalibrationMethod
    n_samples: int
    rotation_angle_deg: float
    heading_offset_deg: float
    notes: tuple[str, ...] = ()
    fit_residual_rms_nT: float = float("nan")
    noise_nT: float = float("nan")
    max_residual_nT: float = float("nan")
    max_model_residual_nT: float = float("nan")
    implausible: tuple[str, ...] = ()
    mag_input: MagInput | None = None
    field_scale: float = 1.0
    flight: ExportFlight | None = field(default=None, repr=False, compare=False)

    @property
    def plausible(self) -> bool:
        """Residuals and coefficients within their limits."""
        return not self.implausible

    @property
    def reliable(self) -> bool:
        """Plausible and observable: what an export without ``--force`` needs."""
        return self.plausible and self.observable

    @property
    def sigma(self) -> np.ndarray:
        """Standard deviations of ``a … k, P, Q, R`` (12,)."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (coefficients, σ, quality figures)."""
        s = self.sigma
        return {
            "method": self.method.value,
            "samples": self.n_samples,
            "A": self.A.tolist(),
            "p_nT": self.p_nT.tolist(),
            "sigma": {**{c: float(s[i]) for i, c in enumerate(COEFF_NAMES)},
                      "P_nT": float(s[9]), "Q_nT": float(s[10]), "R_nT": float(s[11])},
            "covariance": self.covariance.tolist(),
            "quality": {
                "residual_rms_nT": self.residual_rms_nT,
                "field_model_scale": self.field_scale,
                "fit_residual_rms_nT": self.fit_residual_rms_nT,
                "magnetometer_noise_nT": self.noise_nT,
                "max_residual_nT": self.max_residual_nT,
                "max_model_residual_nT": self.max_model_residual_nT,
                "plausible": self.plausible,
                "implausible": list(self.implausible),
                "predicted_heading_sigma_deg": self.heading_sigma_deg,
                "observable": self.observable,
                "information_eigenvalues": self.eigenvalues.tolist(),
                "weak_directions": list(self.weak),
            },
            "autopilot_symmetric_loss": {
                "rotation_angle_deg": self.rotation_angle_deg,
                "level_heading_offset_deg": self.heading_offset_deg,
            },
            "notes": list(self.notes),
            "input": None if self.mag_input is None else self.mag_input.to_dict(),
        }


class CalibrationRefused(ValueError):
    """The calibration is not fit for export; ``calibration`` has the details.

    ``kind``: ``"implausible"`` (residual or coefficients out of their limits),
    ``"unobservable"`` (the flight is not informative enough) or, for :class:`ExportRefused`,
    ``"onboard"`` (autopilot parameters cannot be computed from this log).
    """

    def __init__(self, message: str, calibration: Calibration,
                 kind: str = "unobservable") -> None:
        super().__init__(message)
        self.calibration = calibration
        self.kind = kind


class ExportRefused(CalibrationRefused):
    """Autopilot parameters cannot be written for this calibration (on-board calibration of the
    log unknown, or parameters for another autopilot or sensor than the log's)."""

    def __init__(self, message: str, calibration: Calibration) -> None:
        super().__init__(message, calibration, kind="onboard")


def magnetometer_noise_nT(mag_nT: np.ndarray) -> float:
    """White-noise level of a magnetometer log, nT per axis (rms over the axes).

    Robust second differences: ``σ ≈ 1.4826 · MAD(Δ²r) / √6`` per axis (the field's own
    variation between three samples is small next to the noise at the usual rates; where it is
    not, the estimate is high, which only loosens the residual limit).
    """
    m = np.asarray(mag_nT, float)
    m = m[np.all(np.isfinite(m), axis=1)]
    if len(m) < 5:
        return float("nan")
    d2 = np.diff(m, 2, axis=0)
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return float(np.sqrt(np.mean((1.4826 * mad / np.sqrt(6.0)) ** 2)))


def _implausible(A: np.ndarray, fit_rms: float, model_rms: float, limit: float,
                 model_limit: float, noise: float) -> list[str]:
    out: list[str] = []
    if not np.isfinite(fit_rms) or fit_rms > limit:
        out.append(f"compensated-field residual {fit_rms:.0f} nT rms against the fitted field "
                   f"modulus exceeds {limit:.0f} nT (magnetometer noise {noise:.0f} nT): the "
                   "Poisson model does not describe this magnetometer (a dead, swapped or "
                   "saturated axis, a disturbed log, wrong units)")
    if not np.isfinite(model_rms) or model_rms > model_limit:
        out.append(f"compensated-field residual {model_rms:.0f} nT rms against the field model "
                   f"exceeds {model_limit:.0f} nT: wrong site or date, wrong units, a local field "
                   "(indoors, near steel) or a field the coefficients do not explain")
    det = float(np.linalg.det(np.eye(3) + A)) if np.all(np.isfinite(A)) else float("nan")
    if not det > 0:
        out.append(f"det(I + A) = {det:.3g} ≤ 0: a mirrored axis (check the axis map)")
    else:
        scale = det ** (1.0 / 3.0)
        if not 0.5 <= scale <= 2.0:
            out.append(f"common scale of I + A is {scale:.3g} (outside 0.5–2): the "
                       "magnetometer's units are wrong")
    return out


def _core_path_smoother(inputs: FilterInputs, cfg: FilterConfig
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    from .estimation.smoother import smooth

    res = smooth(inputs, cfg)
    x_end = res.x[-1]
    cov = res.P_last[FIELD:N_CORE, FIELD:N_CORE]  # T, a … k, P, Q, R at the last sample
    return res.x[:, :N_CORE], x_end[INDUCED].reshape(3, 3), x_end[PERMANENT], cov, list(
        res.notes)


def _core_path_batch(inputs: FilterInputs, cfg: FilterConfig
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    from .estimation.api import fit_whole_flight

    n = len(inputs)
    span = float(np.cumsum(np.r_[0.0, inputs.dt_s[1:]])[-1]) if n > 1 else 0.0  # = tk[-1]
    # heading, inclination and field wander as random walks on coarse knots (as in the anchored
    # filter's window fit), so an unmapped anomaly does not bias the coefficients
    spacing = max(cfg.window_knot_spacing_s, span / 15.0)
    ff = fit_whole_flight(inputs, cfg, max_samples=2000, knot_spacing_s=spacing)
    fit, idx, cum, step = ff.fit, ff.index, ff.cum, ff.step
    off = np.zeros((n, 3))
    for c in range(3):
        off[:, c] = np.interp(np.arange(n), idx, fit.offsets[:, c])
    path = np.tile(fit.theta, (n, 1))
    path[:, HEADING] = wrap_angle(fit.theta[HEADING] + cum[:, 0] + off[:, 0])
    path[:, INCLINATION] += cum[:, 1] + off[:, 1]
    path[:, FIELD] += cum[:, 2] + off[:, 2]
    notes = [f"batch fit over {idx.size} samples (every {step}-th), knots every {spacing:.0f} s"]
    return (path, fit.theta[INDUCED].reshape(3, 3), fit.theta[PERMANENT],
            fit.covariance[FIELD:N_CORE, FIELD:N_CORE], notes)


def _scale_by_field_model(mag_nT: np.ndarray, model_total_nT: np.ndarray, A: np.ndarray,
                          p: np.ndarray, path: np.ndarray, cov13: np.ndarray, sigma_model_nT: float
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Fix the common scale of ``I + A`` by the main-field model.

    ``r = (I + A) H + p`` is unchanged by ``I + A → c (I + A)``, ``H → H / c``: the
    magnetometer alone never sees the scale, only the product of ``I + A`` and the field
    modulus ``T``.  What fixes it is the prior on ``T`` (the field model, σ
    ``sigma_model_nT`` ≈ 0.6 % of 50 µT, far tighter than the induced prior of 0.1).  The
    estimators do not honour that prior along this flat direction: the relinearized smoother
    linearizes every sample at its own point of a path whose ``T`` (and, in the start window,
    ``A``) varies, which turns the exact degeneracy into spurious information of the data
    that outweighs the prior, and the scale ends wherever the linearization left it (measured:
    19 % on a simulated 20-minute survey flight, 7 % on a real one; the batch fit 8 %).  So
    the scale is set here from the model, the MAP along that direction: ``c`` minimizes
    ``Σ (|(c (I + A))⁻¹ (r − p)| − T_model)²`` over the flight.

    Parameters
    ----------
    mag_nT : ndarray (N, 3)
        Magnetometer, nT (rows with NaN are skipped).
    model_total_nT : ndarray (N,)
        Field modulus of the main-field model along the flight, nT.
    A, p : ndarray (3, 3), (3,)
        Fitted coefficients (p in nT).
    path : ndarray (N, n_core)
        Fitted core states; its field modulus is divided by ``c`` (a copy is returned).
    cov13 : ndarray (13, 13)
        Covariance of ``T, a … k, P, Q, R`` (nT², dimensionless, nT²).
    sigma_model_nT : float
        σ of the field model's modulus at the site (the ``T`` prior), nT.

    Returns
    -------
    A_scaled : ndarray (3, 3)
        ``c (I + A) − I``.
    path_scaled : ndarray (N, n_core)
    cov12 : ndarray (12, 12)
        Covariance of ``a … k, P, Q, R``: the fitted one mapped through the normalization
        (along the flat direction it cancels: the product of ``I + A`` and ``T`` is what the
        data determine) plus ``(σ_model / T)²`` along ``vec(I + A)``, the scale the model
        leaves open.
    c : float
        The factor applied (1 when nothing is left to scale).
    """
    ok = np.all(np.isfinite(mag_nT), axis=1) & np.isfinite(model_total_nT)
    M = np.eye(3) + A
    if not np.any(ok) or not np.all(np.isfinite(M)):
        return A, path, cov13[1:, 1:], 1.0
    corrected = np.linalg.solve(M, (mag_nT[ok] - p).T).T
    mod = np.linalg.norm(corrected, axis=1)
    tm = model_total_nT[ok]
    den = float(np.sum(mod * tm))
    if not den > 0:
        return A, path, cov13[1:, 1:], 1.0
    c = float(np.sum(mod**2) / den)
    t_hat = float(np.median(path[ok, FIELD]))
    t_model = float(np.median(tm))
    M_new = c * M
    # Jacobian of (vec(c (I + A)) − I, p) w.r.t. (T̂, vec A, p), c ∝ T̂ (the fitted modulus):
    # zero along the flat direction (δT̂, δA) = (−T̂, I + A)·ε, whatever variance it had
    G = np.zeros((12, 13))
    G[:9, 0] = M.ravel() * (c / t_hat) if t_hat > 0 else 0.0
    G[:9, 1:10] = c * np.eye(9)
    G[9:, 10:] = np.eye(3)
    v = M_new.ravel()
    cov12 = G @ cov13 @ G.T
    cov12[:9, :9] += (sigma_model_nT / t_model) ** 2 * np.outer(v, v)
    out = path.copy()
    out[:, FIELD] = path[:, FIELD] / c
    return M_new - np.eye(3), out, 0.5 * (cov12 + cov12.T), c


def _predicted_heading_sigma(A: np.ndarray, p: np.ndarray, cov: np.ndarray, total_nT: float,
                             inclination_rad: float, cfg: FilterConfig, headings: int) -> float:
    """rms over level headings of σ(heading) with the calibration applied (rad → deg)."""
    psi = np.linspace(0.0, 2 * np.pi, headings, endpoint=False)
    H = body_field(psi, 0.0, 0.0, total_nT, inclination_rad)
    r = H @ (np.eye(3) + A).T + p

    def heading(theta: np.ndarray) -> np.ndarray:
        a = theta[:9].reshape(3, 3)
        corrected = np.linalg.solve(np.eye(3) + a, (r - theta[9:]).T).T
        return tilt_compensated_heading(corrected, 0.0, 0.0)

    theta = np.r_[A.ravel(), p]
    steps = np.r_[[1e-6] * 9, [1e-2] * 3]
    base = heading(theta)
    G = np.empty((headings, 12))
    for j in range(12):
        t2 = theta.copy()
        t2[j] += steps[j]
        G[:, j] = wrap_angle(heading(t2) - base) / steps[j]
    var_coef = np.einsum("ij,jk,ik->i", G, cov, G)
    h_horiz = total_nT * np.cos(inclination_rad)
    var_noise = (cfg.mag_noise_nT / h_horiz) ** 2 + (
        np.tan(inclination_rad) * np.radians(cfg.attitude_noise_deg)) ** 2
    return float(np.degrees(np.sqrt(np.mean(var_coef + var_noise))))


def calibrate(record: FlightRecord, options: CalibrationOptions | None = None) -> Calibration:
    """Identify the compass calibration ``(A, p)`` from a flight.

    Parameters
    ----------
    record : FlightRecord
        Any log read by :func:`magheading.io.read_log` (raw, uncalibrated magnetometer).
    options : CalibrationOptions, optional

    Returns
    -------
    Calibration

    Raises
    ------
    CalibrationRefused
        The flight does not make all combinations observable (``options.refuse``).
    RecordError
        The record lacks position/date (see :func:`~.estimation.inputs.prepare_inputs`).
    """
    from .analysis.bounds import observability

    opt = options or CalibrationOptions()
    cfg = opt.config
    inputs = prepare_inputs(record, site=opt.site, field_model=opt.field_model,
                            axis_map=opt.axis_map)
    if opt.method is CalibrationMethod.SMOOTHER:
        path, A, p, cov, notes = _core_path_smoother(inputs, cfg)
    else:
        path, A, p, cov, notes = _core_path_batch(inputs, cfg)
    # the common scale of I + A: from the field model (the data cannot fix it)
    A, path, cov, scale = _scale_by_field_model(inputs.mag_nT, inputs.prior.total_nT, A, p,
                                                path, cov, cfg.field_sigma0_nT)
    if abs(scale - 1.0) > 1e-3:
        notes.append(f"common scale of I + A set by the field model: the fit's × {1 / scale:.4f} "
                     "undone (the magnetometer alone cannot separate it from the field modulus)")
    # quality: compensated magnitude vs the field model
    ok = np.all(np.isfinite(inputs.mag_nT), axis=1)
    corrected = np.linalg.solve(np.eye(3) + A, (inputs.mag_nT[ok] - p).T).T
    resid = np.linalg.norm(corrected, axis=1) - inputs.prior.total_nT[ok]
    rms = float(np.sqrt(np.mean(resid**2))) if resid.size else float("nan")
    # ... and against the fitted modulus: what the model leaves unexplained
    fit_resid = np.linalg.norm(corrected, axis=1) - path[ok, FIELD]
    fit_rms = float(np.sqrt(np.mean(fit_resid**2))) if fit_resid.size else float("nan")
    noise = magnetometer_noise_nT(inputs.mag_nT)
    limit = opt.max_residual_nT if opt.max_residual_nT is not None else max(
        250.0, 5.0 * noise if np.isfinite(noise) else 0.0)
    model_limit = limit + 3.0 * cfg.field_sigma0_nT
    implausible = _implausible(A, fit_rms, rms, limit, model_limit, noise)
    mag_in = mag_input_of(record.meta)
    if mag_in is not None and opt.axis_map is not None:
        mag_in = mag_in.with_axis_map(axis_map_matrix(opt.axis_map))
    # observability along the estimated path; T held at the model (never data-separable)
    prior_sigma = np.zeros(N_CORE)
    prior_sigma[HEADING] = np.radians(cfg.heading_sigma0_deg)
    prior_sigma[INCLINATION] = 0.0 if cfg.fix_inclination else np.radians(
        cfg.inclination_sigma0_deg)
    prior_sigma[INDUCED] = cfg.induced_sigma0
    prior_sigma[PERMANENT] = cfg.permanent_sigma0_nT
    n = len(inputs)
    step = max(1, n // 5000)
    sel = np.arange(0, n, step)
    obs_cfg = replace(cfg, mag_noise_nT=cfg.mag_noise_nT * np.sqrt(step),
                      attitude_noise_deg=cfg.attitude_noise_deg * np.sqrt(step))
    states = path[sel].copy()
    states[~ok[sel]] = np.nan  # samples without a measurement carry no information
    obs = observability(states, inputs.pitch_rad[sel], inputs.roll_rad[sel],
                        inputs.rates_rad_s[sel], prior_sigma, obs_cfg,
                        threshold=opt.min_information)
    free = int(np.sum(prior_sigma > 0))
    # the held field modulus contributes an exact zero eigenvalue: not part of the verdict
    live = np.sort(obs.eigenvalues)[N_CORE - free:]
    weak = tuple(
        f"{desc} (information {val:.3g}x prior; "
        + " ".join(f"{w:+.2f}·{lbl}" for lbl, w in comps) + ")"
        for val, desc, comps in obs.weak
        if comps and {lbl for lbl, _ in comps} != {"field"}
    )
    observable = bool(np.all(live >= opt.min_information))
    inc0 = float(np.median(inputs.prior.inclination_rad))
    tot0 = float(np.median(inputs.prior.total_nT))
    hs = _predicted_heading_sigma(A, p, cov, tot0, inc0, cfg, opt.level_headings)
    try:
        # what an autopilot's symmetric matrix drops, of the correction relative to raw
        split = split_correction(mag_in.to_raw(A, p)[0] if mag_in is not None
                                 and mag_in.exportable else A)
        rot_deg, off_deg = split.rotation_angle_deg, split.heading_offset_deg
    except ValueError as exc:
        rot_deg = off_deg = float("nan")
        notes.append(str(exc))
    cal = Calibration(A=A.copy(), p_nT=np.asarray(p, float).copy(), covariance=0.5 * (cov + cov.T),
                      residual_rms_nT=rms, heading_sigma_deg=hs, eigenvalues=live,
                      weak=weak, observable=observable, method=opt.method, n_samples=n,
                      rotation_angle_deg=rot_deg, heading_offset_deg=off_deg,
                      notes=tuple(notes), fit_residual_rms_nT=fit_rms, noise_nT=noise,
                      max_residual_nT=limit, max_model_residual_nT=model_limit,
                      implausible=tuple(implausible), mag_input=mag_in, field_scale=scale,
                      flight=ExportFlight.from_arrays(inputs.mag_nT, inputs.pitch_rad,
                                                      inputs.roll_rad))
    src = record.meta.get("source", "flight")
    if opt.refuse and implausible:
        raise CalibrationRefused(
            f"{src}: the calibration is implausible: " + "; ".join(implausible)
            + (". Raise --max-residual-nT only if the magnetometer is known to be that noisy "
               "(or the local field that far from the model)"
               if any("residual" in w for w in implausible) else "") + ".",
            cal, kind="implausible")
    if opt.refuse and not observable:
        lines = "; ".join(weak) if weak else "information below the threshold"
        raise CalibrationRefused(
            f"{src}: the flight does not make the coefficients observable (smallest information "
            f"{live[0]:.3g}× prior < {opt.min_information:g}): {lines}. Fly banked turns and "
            "pitch changes on several headings (a compensation box) and calibrate again.",
            cal,
        )
    return cal


@dataclass(frozen=True)
class ExportOptions:
    """How :func:`autopilot_export` / :func:`export_calibration` build autopilot parameters.

    Attributes
    ----------
    compass_index : int
        ArduPilot compass 1–3.
    mag_index : int
        PX4 ``CAL_MAGn`` index 0–3.
    rotation : RotationHandling or None
        None: ``CUSTOM_ROTATION`` for ArduPilot, ``HEADING_FIT`` for PX4 (``POLAR`` when the
        calibration has no flight).
    orientation : int or ndarray (3, 3) or None
        The orientation in effect when the log was recorded: ArduPilot ``COMPASS_ORIENTn`` (or
        ``AHRS_ORIENTATION`` of an internal compass), PX4 ``CAL_MAGn_ROT`` (an int is read in
        the target's own enum; the two agree for 0–37, 39 and 40), or a sensor→body matrix
        (PX4: also the ``sensor_to_body`` of the legacy JSON block).
    internal : bool
        ArduPilot: the compass is internal (see :func:`~.calibration_export.export_ardupilot`).
    custom_slot : int
        ArduPilot custom rotation 1 or 2.
    """

    compass_index: int = 1
    mag_index: int = 0
    rotation: RotationHandling | None = None
    orientation: int | np.ndarray | None = None
    internal: bool = False
    custom_slot: int = 1


def _export_refusal(cal: Calibration, fmt: ExportFormat) -> str:
    """Why autopilot parameters of ``fmt`` cannot be written for ``cal`` ("" when they can)."""
    mi = cal.mag_input
    if mi is None:
        return ""
    if mi.autopilot != fmt.value:
        return (f"the log's magnetometer is {mi.describe()}; {fmt.value} parameters would be "
                f"applied by another chain to another raw field: export {mi.autopilot} or json")
    if not mi.exportable:
        return (f"{mi.describe()}: autopilot parameters relative to the raw sensor cannot be "
                "computed (the fit describes the field after an unknown on-board correction). "
                "Export json (for estimate --calibration on logs read the same way), or log the "
                "raw sensor / the calibration parameters and calibrate again")
    return ""


def relative_to_raw(cal: Calibration) -> Calibration:
    """The calibration relative to the raw sensor field (:mod:`magheading.onboard`).

    For a log calibrated on board (``mag_input`` state ``applied``) the fit on the corrected
    field ``c = (I + A) B + p`` is composed with the on-board correction
    ``raw = (I + A₀) c + p₀``: ``I + A_tot = (I + A₀)(I + A)``, ``p_tot = (I + A₀) p + p₀``;
    the covariance and the export flight follow.  Unchanged for raw inputs.

    Raises
    ------
    ExportRefused
        The on-board correction is unknown.
    """
    mi = cal.mag_input
    if mi is None or mi.state == "raw":
        return cal
    if not mi.exportable:
        raise ExportRefused(_export_refusal(cal, ExportFormat(mi.autopilot)), cal)
    A, p = mi.to_raw(cal.A, cal.p_nT)
    m0 = np.eye(3) + mi.onboard_A  # type: ignore[operator]
    jac = np.zeros((12, 12))
    jac[:9, :9] = np.kron(m0, np.eye(3))  # row-major vec(A): vec(M0 A) = (M0 ⊗ I) vec(A)
    jac[9:, 9:] = m0
    flight = cal.flight
    if flight is not None:
        flight = replace(flight, mag_body_nT=mi.raw_field(flight.mag_body_nT))
    return replace(cal, A=A, p_nT=p, covariance=jac @ cal.covariance @ jac.T, flight=flight,
                   mag_input=replace(mi, state="raw", onboard_A=None, onboard_p_nT=None))


def _for_export(cal: Calibration, fmt: ExportFormat, o: ExportOptions
                ) -> tuple[Calibration, ExportOptions]:
    """Refuse, or compose with the on-board correction and fill the log's slot and rotation."""
    why = _export_refusal(cal, fmt)
    if why:
        raise ExportRefused(why, cal)
    mi = cal.mag_input
    if mi is None:
        return cal, o
    if mi.index is not None:
        o = replace(o, mag_index=mi.index) if fmt is ExportFormat.PX4 else replace(
            o, compass_index=mi.index)
    if fmt is ExportFormat.PX4 and o.orientation is None and mi.sensor_to_body is not None:
        o = replace(o, orientation=mi.sensor_to_body)
    return relative_to_raw(cal), o


def export_slot(cal: Calibration, fmt: ExportFormat | str, requested: int | None) -> int:
    """The calibration slot to write: the log's (``mag_input.index``) unless none is known.

    ``requested`` (``--mag-index`` / ``--compass-index``; None when not given) must agree with
    the log's slot: another slot would hold the calibration of another sensor.

    Raises
    ------
    ExportRefused
        ``requested`` differs from the log's slot.
    """
    fmt = ExportFormat(fmt)
    default = 0 if fmt is ExportFormat.PX4 else 1
    mi = cal.mag_input
    if mi is None or mi.index is None or mi.autopilot != fmt.value:
        return default if requested is None else requested
    if requested is not None and requested != mi.index:
        opt = "--mag-index" if fmt is ExportFormat.PX4 else "--compass-index"
        raise ExportRefused(f"the log's magnetometer is {mi.describe()}; {opt} {requested} "
                            "would write the calibration of another sensor", cal)
    return mi.index


def autopilot_export(cal: Calibration, fmt: ExportFormat | str,
                     options: ExportOptions | None = None) -> AutopilotExport:
    """ArduPilot or PX4 parameters of a calibration, checked on the calibration's flight.

    The autopilot's own correction chain with the exported parameters is run on the flight
    (:attr:`Calibration.flight`): :attr:`~.calibration_export.AutopilotExport.check` is the
    heading error (mean, standard deviation, maximum) they give against the full model
    ``(I + A)⁻¹ (r − p)``, with synthetic level and banked checks beside it.
    """
    fmt = ExportFormat(fmt)
    cal, o = _for_export(cal, fmt, options or ExportOptions())
    if fmt is ExportFormat.ARDUPILOT:
        return export_ardupilot(cal.A, cal.p_nT, compass_index=o.compass_index,
                                rotation=o.rotation or RotationHandling.CUSTOM_ROTATION,
                                orientation=o.orientation, internal=o.internal,
                                custom_slot=o.custom_slot, flight=cal.flight)
    if fmt is ExportFormat.PX4:
        if o.rotation is RotationHandling.CUSTOM_ROTATION:
            raise ValueError("PX4 cannot carry a custom rotation (CAL_MAGn_ROT is an enum): "
                             "use the heading fit or the polar factor")
        return export_px4(cal.A, cal.p_nT, mag_index=o.mag_index, rotation=o.rotation,
                          orientation=o.orientation, flight=cal.flight)
    raise ValueError("autopilot_export: choose ardupilot or px4")


def export_calibration(
    cal: Calibration,
    fmt: ExportFormat | str,
    path: str | Path,
    *,
    compass_index: int = 1,
    mag_index: int = 0,
    sensor_to_body: np.ndarray | None = None,
    options: ExportOptions | None = None,
) -> Path:
    """Write a calibration as an ArduPilot parameter file, PX4 parameters (QGC) or JSON.

    ArduPilot and PX4: the parameters of :func:`autopilot_export` (ArduPilot with the
    rotational part in a custom sensor rotation, PX4 with the symmetric matrix fitted for the
    heading over the flight).  JSON: :meth:`Calibration.to_dict`, the symmetric-polar parameter
    sets ``ardupilot``/``px4`` of :func:`~.calibration_export.to_ardupilot` /
    :func:`~.calibration_export.to_px4` (rotation dropped, as before), and ``exports``: both
    autopilot exports with what they keep and lose (:meth:`AutopilotExport.to_dict`).
    ``options`` overrides ``compass_index``/``mag_index`` (and ``sensor_to_body`` as the PX4
    orientation) when given.

    A log calibrated on board (:attr:`Calibration.mag_input`): the parameters are composed with
    the on-board correction (:func:`relative_to_raw`) and written for the log's slot; when that
    correction is unknown, or the log is another autopilot's, ArduPilot/PX4 parameters raise
    :class:`ExportRefused` and the JSON holds null for them (``export_refused`` says why) beside
    the coefficients of the logged field.  NaN and infinities are written as null.
    """
    fmt = ExportFormat(fmt)
    path = Path(path)
    o = options or ExportOptions(compass_index=compass_index, mag_index=mag_index,
                                 orientation=sensor_to_body)
    if fmt is ExportFormat.ARDUPILOT:
        return write_param_file(autopilot_export(cal, fmt, o).params, path, ParamFormat.ARDUPILOT)
    if fmt is ExportFormat.PX4:
        return write_param_file(autopilot_export(cal, fmt, o).params, path, ParamFormat.QGC)
    d = cal.to_dict()
    refused = {f.value: _export_refusal(cal, f) for f in (ExportFormat.ARDUPILOT,
                                                          ExportFormat.PX4)}
    if cal.mag_input is not None and cal.mag_input.exportable:
        raw = relative_to_raw(cal)
        d["relative_to_raw"] = {"A": raw.A.tolist(), "p_nT": raw.p_nT.tolist()}
    d["export_refused"] = {k: (v or None) for k, v in refused.items()}
    o_px4 = replace(o, rotation=None) if o.rotation is RotationHandling.CUSTOM_ROTATION else o
    d["exports"] = {}
    for f, of in ((ExportFormat.ARDUPILOT, o), (ExportFormat.PX4, o_px4)):
        if refused[f.value]:
            d[f.value] = d["exports"][f.value] = None
            continue
        c, of = _for_export(cal, f, of)
        px4_rot = of.orientation if isinstance(of.orientation, np.ndarray) else None
        d[f.value] = (to_ardupilot(c.A, c.p_nT, compass_index=of.compass_index)
                      if f is ExportFormat.ARDUPILOT else
                      to_px4(c.A, c.p_nT, mag_index=of.mag_index, sensor_to_body=px4_rot))
        d["exports"][f.value] = autopilot_export(cal, f, of).to_dict()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_safe(d), indent=1, allow_nan=False), encoding="utf-8")
    return path



def calibration_prior(path: str | Any, base: FilterConfig | None = None,
                      fixed: bool = False) -> FilterConfig:
    """A filter configuration that starts from a saved calibration (``calibrate --export json``).

    The coefficients ``A`` and ``p_nT`` become the prior mean and their 12×12 covariance the
    prior covariance (``fixed``: the coefficients are held at the saved values instead).
    Raises ``ValueError`` naming the file and what is wrong with it.
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: not a readable calibration JSON ({exc})") from exc
    missing = [k for k in ("A", "p_nT", "covariance") if k not in doc]
    if missing:
        raise ValueError(f"{p}: not a calibration of `magheading calibrate --export json` "
                         f"(missing {', '.join(missing)})")
    A = np.asarray(doc["A"], float)
    pv = np.asarray(doc["p_nT"], float)
    C = np.asarray(doc["covariance"], float)
    if A.shape != (3, 3) or pv.shape != (3,) or C.shape != (12, 12):
        raise ValueError(f"{p}: A must be 3×3, p_nT 3 values and covariance 12×12 "
                         f"(got {A.shape}, {pv.shape}, {C.shape})")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(pv)) and np.all(np.isfinite(C))):
        raise ValueError(f"{p}: non-finite coefficients or covariance")
    cfg = base or FilterConfig()
    return replace(cfg, induced_prior=tuple(float(v) for v in A.ravel()),
                    permanent_prior_nT=(float(pv[0]), float(pv[1]), float(pv[2])),
                    coefficient_covariance=None if fixed else tuple(float(v)
                                                                    for v in C.ravel()),
                    fix_coefficients=bool(fixed))
