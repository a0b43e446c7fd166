"""Post-flight compass calibration: Poisson coefficients from a flight, quality figures, export.

:func:`calibrate` identifies ``(A, p)`` of ``r = (I + A) H + p`` from a whole flight, either with
the relinearized RTS smoother (:mod:`magheading.estimation.smoother`, default) or with the
regularized batch least-squares fit over the whole flight (:func:`~.estimation.batch.fit_window`).
It reports

* ``residual_rms_nT`` — rms of ``|(I + A)⁻¹ (r − p)| − T_model`` over the flight (the
  compensated field magnitude against the main-field model; an unmapped crustal anomaly and the
  daily variation are part of it);
* observability — the prior-normalized information spectrum along the *estimated* path
  (:func:`magheading.analysis.bounds.observability`) with the field modulus held at the model
  (``T`` and a common scale of ``I + A`` are never separable by the data: the field model is what
  fixes that direction, so it is not counted against the flight);
* ``heading_sigma_deg`` — predicted rms heading σ in level flight over all headings when the
  calibration is applied: coefficient covariance mapped through the compensated heading, plus
  fluxgate and attitude noise.

When the flight leaves some combination of coefficients weakly determined (information below
``min_information`` times the prior's in some direction — e.g. straight-and-level flight, where
the heading offset trades against ``b − d`` and ``cZ + P`` … are inseparable) :func:`calibrate`
raises :class:`CalibrationRefused` naming those combinations, unless ``refuse=False``.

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

from .calibration_export import (
    ParamFormat,
    split_correction,
    to_ardupilot,
    to_px4,
    write_param_file,
)
from .estimation.ekf import FilterConfig
from .estimation.inputs import FilterInputs, SiteOverride, prepare_inputs
from .estimation.layout import FIELD, HEADING, INCLINATION, INDUCED, N_CORE, PERMANENT
from .frames import body_field, tilt_compensated_heading, wrap_angle
from .record import COEFF_NAMES, FlightRecord

__all__ = [
    "CalibrationMethod",
    "ExportFormat",
    "CalibrationOptions",
    "Calibration",
    "CalibrationRefused",
    "calibrate",
    "export_calibration",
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
        Raise :class:`CalibrationRefused` when the flight is not informative enough.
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

    def __post_init__(self) -> None:
        if not self.min_information > 0:
            raise ValueError("CalibrationOptions.min_information must be > 0")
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
        }


class CalibrationRefused(ValueError):
    """The flight does not make the coefficients observable; ``calibration`` has the details."""

    def __init__(self, message: str, calibration: Calibration) -> None:
        super().__init__(message)
        self.calibration = calibration


def _core_path_smoother(inputs: FilterInputs, cfg: FilterConfig
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    from .estimation.smoother import smooth

    res = smooth(inputs, cfg)
    x_end = res.x[-1]
    cov = res.P_last[3:15, 3:15]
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
            fit.covariance[3:15, 3:15], notes)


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
    # quality: compensated magnitude vs the field model
    ok = np.all(np.isfinite(inputs.mag_nT), axis=1)
    corrected = np.linalg.solve(np.eye(3) + A, (inputs.mag_nT[ok] - p).T).T
    resid = np.linalg.norm(corrected, axis=1) - inputs.prior.total_nT[ok]
    rms = float(np.sqrt(np.mean(resid**2))) if resid.size else float("nan")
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
        split = split_correction(A)
        rot_deg, off_deg = split.rotation_angle_deg, split.heading_offset_deg
    except ValueError as exc:
        rot_deg = off_deg = float("nan")
        notes.append(str(exc))
    cal = Calibration(A=A.copy(), p_nT=np.asarray(p, float).copy(), covariance=0.5 * (cov + cov.T),
                      residual_rms_nT=rms, heading_sigma_deg=hs, eigenvalues=live,
                      weak=weak, observable=observable, method=opt.method, n_samples=n,
                      rotation_angle_deg=rot_deg, heading_offset_deg=off_deg,
                      notes=tuple(notes))
    if opt.refuse and not observable:
        src = record.meta.get("source", "flight")
        lines = "; ".join(weak) if weak else "information below the threshold"
        raise CalibrationRefused(
            f"{src}: the flight does not make the coefficients observable (smallest information "
            f"{live[0]:.3g}× prior < {opt.min_information:g}): {lines}. Fly banked turns and "
            "pitch changes on several headings (a compensation box) and calibrate again.",
            cal,
        )
    return cal


def export_calibration(
    cal: Calibration,
    fmt: ExportFormat | str,
    path: str | Path,
    *,
    compass_index: int = 1,
    mag_index: int = 0,
    sensor_to_body: np.ndarray | None = None,
) -> Path:
    """Write a calibration as an ArduPilot parameter file, PX4 parameters (QGC) or JSON.

    ArduPilot: ``COMPASS_OFS/DIA/ODI/SCALE`` (:func:`~.calibration_export.to_ardupilot`, its own
    ``M·(s·(raw + OFS))`` convention).  PX4: ``CAL_MAGn_*`` in a QGroundControl ``.params`` file
    (:func:`~.calibration_export.to_px4`).  JSON: :meth:`Calibration.to_dict` plus both parameter
    sets.
    """
    fmt = ExportFormat(fmt)
    path = Path(path)
    if fmt is ExportFormat.ARDUPILOT:
        return write_param_file(to_ardupilot(cal.A, cal.p_nT, compass_index=compass_index),
                                path, ParamFormat.ARDUPILOT)
    if fmt is ExportFormat.PX4:
        return write_param_file(to_px4(cal.A, cal.p_nT, mag_index=mag_index,
                                       sensor_to_body=sensor_to_body), path, ParamFormat.QGC)
    d = cal.to_dict()
    d["ardupilot"] = to_ardupilot(cal.A, cal.p_nT, compass_index=compass_index)
    d["px4"] = to_px4(cal.A, cal.p_nT, mag_index=mag_index, sensor_to_body=sensor_to_body)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(d, indent=1, allow_nan=True), encoding="utf-8")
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
