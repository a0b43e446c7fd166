"""Figures of one flight: ``estimate --plot DIR`` and ``calibrate --plot DIR``.

Matplotlib without pyplot (a bare :class:`~matplotlib.figure.Figure` on the Agg canvas: no
global state, no display, no backend warning).  Every function returns figures keyed by a short
name; :func:`write_figures` saves them as PNG files.

Estimate (:func:`estimate_figures`, from the estimate table)
    ``heading``: magnetic heading with its ±2σ band, the σ of the magnetic and of the true
    heading, and, when the log has a reference (``true_heading_mag_deg`` of a simulation), the
    error inside ±2σ.
    ``nis``: normalized innovation squared of every update with its per-update 95 % χ²(3)
    band, the gate, the gated updates, a 60-s running mean with its band, and the health verdict.
    ``coefficients``: the 12 coefficients ``a … k, P, Q, R`` over time with ±2σ (and the
    simulated truth when the log has it).
    ``deviation``: the level-flight deviation of the uncompensated compass on every heading
    from the final coefficients, ±2σ (:func:`magheading.analysis.card.deviation_curve_with_sigma`,
    at the estimator's own inclination and field).

Calibration (:func:`calibration_figures`, from a :class:`~magheading.calibrate.Calibration` and
:func:`calibration_trace` of the log)
    ``heading``: the heading the calibration gives on every row (tilt-compensated heading of the
    corrected field, what an autopilot with these parameters computes) with ±2σ from the
    coefficients' covariance, and the error against a reference when the log has one.
    ``residual``: |corrected field| − field model per row (the calibration's fit, whose rms the
    command prints), with ±2σ of the magnetometer noise.
    ``coefficients``: the 12 coefficients with ±2σ (and the truth of a simulation).
    ``deviation``: as for an estimate, at the field model's inclination and intensity.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..frames import wrap_angle
from ..record import COEFF_NAMES

__all__ = [
    "CalibrationTrace",
    "calibration_figures",
    "calibration_trace",
    "estimate_figures",
    "reference_heading",
    "write_figures",
]

COEFFS = (*COEFF_NAMES, "P_nT", "Q_nT", "R_nT")
_HEALTH = {"ok": 0, "degraded": 1, "lost": 2}


def _figure(rows: int, cols: int = 1, height: float = 2.4, width: float = 9.0,
            sharex: bool = True, constrained: bool = True) -> tuple[Any, Any]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height * rows), layout="constrained" if constrained else None)
    axes = fig.subplots(rows, cols, squeeze=False, sharex=sharex)
    return fig, axes


def _minutes(frame: pd.DataFrame) -> np.ndarray:
    t = frame["time_s"].to_numpy(float)
    return (t - t[0]) / 60.0 if t.size else t


def _break_wraps(angle_deg: np.ndarray) -> np.ndarray:
    """Heading in [0, 360) with NaN where it wraps (no vertical lines across the axis)."""
    a = np.asarray(angle_deg, float).copy()
    jump = np.abs(np.diff(a)) > 180.0
    a[1:][jump] = np.nan
    return a


def _wrap_deg(d: np.ndarray) -> np.ndarray:
    return np.degrees(wrap_angle(np.radians(d)))


def reference_heading(data: pd.DataFrame | None, n: int) -> tuple[np.ndarray, str] | None:
    """A reference magnetic heading of the log (degrees, one per row) and its name, or None.

    Only a simulation's truth (``true_heading_mag_deg``) is a reference here; a row count that
    differs from the estimate's (``n``) gives None.
    """
    if data is None or len(data) != n or "true_heading_mag_deg" not in data.columns:
        return None
    ref = data["true_heading_mag_deg"].to_numpy(float)
    if not np.isfinite(ref).any():
        return None
    return ref, "true_heading_mag_deg"


def _truth_coefficients(data: pd.DataFrame | None, n: int | None = None
                        ) -> dict[str, np.ndarray]:
    if data is None or (n is not None and len(data) != n):
        return {}
    return {c: data[f"true_{c}"].to_numpy(float) for c in COEFFS if f"true_{c}" in data.columns}


def _scaled(c: str) -> tuple[float, str]:
    return (1.0, "nT") if c.endswith("_nT") else (1.0e3, "×1e-3")


# --------------------------------------------------------------------------- estimate
def _heading_figure(t: np.ndarray, psi: np.ndarray, sig: np.ndarray, sig_true: np.ndarray | None,
                    ref: tuple[np.ndarray, str] | None, title: str) -> Any:
    rows = 3 if ref is not None else 2
    fig, axes = _figure(rows)
    ax = axes[0, 0]
    ok = np.isfinite(psi) & np.isfinite(sig)
    ax.plot(t, _break_wraps(psi), lw=0.8, color="tab:blue", label="magnetic heading")
    lo, hi = psi - 2 * sig, psi + 2 * sig
    ax.fill_between(t, _break_wraps(lo), _break_wraps(hi), where=ok, color="tab:blue",
                    alpha=0.25, lw=0, label="±2σ")
    if ref is not None:
        ax.plot(t, _break_wraps(ref[0]), lw=0.6, color="k", ls=":", label=ref[1])
    ax.set_ylim(0, 360)
    ax.set_yticks([0, 90, 180, 270, 360])
    ax.set_ylabel("heading [deg]")
    ax.legend(fontsize=7, loc="upper right", ncol=3)
    ax = axes[1, 0]
    ax.semilogy(t, 2 * sig, lw=0.9, label="2σ magnetic heading")
    if sig_true is not None:
        ax.semilogy(t, 2 * sig_true, lw=0.9, label="2σ true heading (with declination)")
    ax.set_ylabel("2σ [deg]")
    ax.legend(fontsize=7, loc="upper right")
    if ref is not None:
        ax = axes[2, 0]
        err = _wrap_deg(psi - ref[0])
        ax.plot(t, err, lw=0.7, color="tab:red", label=f"heading − {ref[1]}")
        ax.fill_between(t, -2 * sig, 2 * sig, where=ok, color="tab:blue", alpha=0.2, lw=0,
                        label="±2σ")
        fin = np.isfinite(err)
        if fin.any():
            inside = float(np.mean(np.abs(err[fin & ok]) <= 2 * sig[fin & ok])) if (
                fin & ok).any() else float("nan")
            rms = float(np.sqrt(np.mean(err[fin] ** 2)))
            ax.set_title(f"rms error {rms:.3g}°, inside ±2σ {inside:.1%}", fontsize=8)
            lim = float(np.nanpercentile(np.abs(err), 99)) * 1.3
            if np.isfinite(lim) and lim > 0:
                ax.set_ylim(-lim, lim)
        ax.set_ylabel("error [deg]")
        ax.legend(fontsize=7, loc="upper right")
    for a in axes[:, 0]:
        a.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [min]")
    fig.suptitle(title)
    return fig


def _nis_figure(frame: pd.DataFrame, gate: float | None, dof: int = 3) -> Any:
    from scipy.stats import chi2

    t = _minutes(frame)
    nis = frame["nis"].to_numpy(float) if "nis" in frame else np.full(len(frame), np.nan)
    gated = frame["gated"].to_numpy(bool) if "gated" in frame else np.zeros(len(frame), bool)
    has_health = "health" in frame
    fig, axes = _figure(2 if has_health else 1, height=3.0 if not has_health else 2.6)
    ax = axes[0, 0]
    acc = np.isfinite(nis) & ~gated
    lo, hi = chi2.ppf([0.025, 0.975], dof)
    ax.axhspan(lo, hi, color="tab:green", alpha=0.12, label=f"95 % χ²({dof}) band")
    ax.plot(t[acc], nis[acc], ".", ms=1.5, color="tab:blue", alpha=0.5, label="NIS (accepted)")
    g = gated & np.isfinite(nis)
    if g.any():
        ax.plot(t[g], nis[g], "x", ms=3, color="tab:red",
                label=f"gated ({int(gated.sum())} updates)")
    if gate is not None and np.isfinite(gate):
        ax.axhline(gate, color="tab:red", lw=0.8, ls="--", label=f"gate {gate:.3g}")
    # running mean over 60 s of the accepted updates, with its 95 % band
    ts = frame["time_s"].to_numpy(float)
    if acc.sum() > 10:
        dt = float(np.median(np.diff(ts))) if ts.size > 1 else 1.0
        w = max(1, int(round(60.0 / dt))) if dt > 0 else 1
        s = pd.Series(np.where(acc, nis, np.nan)).rolling(w, min_periods=max(1, w // 4))
        mean = s.mean().to_numpy()
        cnt = s.count().to_numpy()
        ax.plot(t, mean, color="k", lw=1.0, label="60-s mean")
        with np.errstate(invalid="ignore", divide="ignore"):
            mlo = chi2.ppf(0.025, dof * cnt) / cnt
            mhi = chi2.ppf(0.975, dof * cnt) / cnt
        ax.plot(t, mlo, color="k", lw=0.5, ls=":")
        ax.plot(t, mhi, color="k", lw=0.5, ls=":", label="95 % band of the mean")
    fin = nis[np.isfinite(nis) & (nis > 0)]
    if fin.size:
        ax.set_yscale("log")
        top = gate if gate is not None and np.isfinite(gate) else hi
        ax.set_ylim(max(float(np.percentile(fin, 0.5)), 1e-3) / 2,
                    2 * max(float(np.percentile(fin, 99.9)), float(top)))
    ax.set_ylabel("NIS")
    share = float(np.mean(nis[acc] > hi)) if acc.any() else float("nan")
    ax.set_title(f"mean NIS (accepted) {np.nanmean(nis[acc]) if acc.any() else float('nan'):.3g}"
                 f" (expected {dof}), outside the band {share:.1%}, gated {int(gated.sum())}",
                 fontsize=8)
    ax.legend(fontsize=7, loc="upper right", ncol=3)
    ax.grid(alpha=0.3)
    if has_health:
        ax = axes[1, 0]
        code = frame["health"].map(_HEALTH).to_numpy(float)
        ax.step(t, code, where="post", lw=1.0, color="tab:purple")
        ax.set_yticks([0, 1, 2], ["ok", "degraded", "lost"])
        ax.set_ylim(-0.3, 2.3)
        ax.set_ylabel("health")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [min]")
    fig.suptitle("Innovations: NIS, χ² band, gating")
    return fig


def _coefficient_figure(t: np.ndarray, values: dict[str, np.ndarray],
                        sigmas: dict[str, np.ndarray], truth: dict[str, np.ndarray],
                        title: str, t_label: str = "time [min]") -> Any:
    # a fixed grid: the constrained layout of 12 axes costs more than drawing them
    fig, axes = _figure(4, 3, height=2.0, width=11.0, constrained=False)
    fig.subplots_adjust(left=0.06, right=0.985, bottom=0.06, top=0.92, hspace=0.42, wspace=0.22)
    for i, c in enumerate(COEFFS):
        ax = axes[i // 3, i % 3]
        k, unit = _scaled(c)
        v, s = values[c] * k, sigmas[c] * k
        ax.plot(t, v, lw=0.9, color="tab:blue")
        ok = np.isfinite(v) & np.isfinite(s)
        ax.fill_between(t, v - 2 * s, v + 2 * s, where=ok, color="tab:blue", alpha=0.25, lw=0)
        if c in truth:
            ax.plot(t, truth[c] * k, color="k", lw=0.8, ls="--")
        # the band of the converged part decides the scale, not the prior's
        tail = ok & (np.arange(t.size) >= t.size // 3)
        if tail.any():
            lo = np.nanmin((v - 4 * s)[tail])
            hi = np.nanmax((v + 4 * s)[tail])
            if c in truth:
                tr = truth[c][tail] * k
                lo, hi = min(lo, np.nanmin(tr)), max(hi, np.nanmax(tr))
            if np.isfinite(lo) and np.isfinite(hi) and hi > lo:
                pad = 0.1 * (hi - lo)
                ax.set_ylim(lo - pad, hi + pad)
        name = c.removesuffix("_nT")
        ax.set_title(f"{name} [{unit}]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes[-1, :]:
        ax.set_xlabel(t_label, fontsize=8)
    fig.suptitle(title + ("  (dashed: simulated truth)" if truth else ""))
    return fig


def _deviation_figure(carrier: Any, site: Any, title: str) -> Any:
    from .card import deviation_curve_with_sigma

    psi = np.arange(0.0, 360.5, 1.0)
    dev, sig = deviation_curve_with_sigma(carrier, site, psi)
    fig, axes = _figure(1, height=3.6, width=8.0)
    ax = axes[0, 0]
    ax.plot(psi, dev, color="tab:blue", lw=1.2, label="deviation")
    ax.fill_between(psi, dev - 2 * sig, dev + 2 * sig, color="tab:blue", alpha=0.25, lw=0,
                    label="±2σ")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlim(0, 360)
    ax.set_xticks(np.arange(0, 361, 45))
    ax.set_xlabel("magnetic heading [deg]")
    ax.set_ylabel("deviation [deg]")
    ax.set_title(f"largest |deviation| {np.max(np.abs(dev)):.2f}° (±2σ up to "
                 f"{2 * np.max(sig):.2f}°); I {np.degrees(site.inclination_rad):.2f}°, "
                 f"T {site.total_nT:.0f} nT", fontsize=8)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.suptitle(title + "\ndeviation = magnetic heading − uncompensated compass heading "
                 "(level flight)", fontsize=10)
    return fig


def estimate_figures(frame: pd.DataFrame, data: pd.DataFrame | None = None, *,
                     gate: float | None = None) -> tuple[dict[str, Any], list[str]]:
    """Figures of an estimate table (``heading``, ``nis``, ``coefficients``, ``deviation``).

    Parameters
    ----------
    frame : DataFrame
        The estimate table (output contract of :mod:`magheading.estimation.output`).
    data : DataFrame, optional
        The log, one row per estimate row: its ``true_*`` columns (a simulation) add the
        reference heading and the true coefficients.
    gate : float, optional
        The NIS gate of the filter (drawn when given).

    Returns
    -------
    figures : dict of str to Figure
    notes : list of str
        Figures left out and why (a method without innovations, no finite coefficients).
    """
    figs: dict[str, Any] = {}
    notes: list[str] = []
    t = _minutes(frame)
    n = len(frame)
    sig_true = frame["heading_sigma_deg"].to_numpy(float) if "heading_sigma_deg" in frame else None
    figs["heading"] = _heading_figure(
        t, frame["heading_mag_deg"].to_numpy(float),
        frame["heading_mag_sigma_deg"].to_numpy(float), sig_true, reference_heading(data, n),
        "Magnetic heading ±2σ")
    if "nis" in frame and np.isfinite(frame["nis"].to_numpy(float)).any():
        figs["nis"] = _nis_figure(frame, gate)
    else:
        notes.append("nis: the method has no innovations (swing, batch)")
    if all(c in frame and f"{c}_sigma" in frame for c in COEFFS):
        figs["coefficients"] = _coefficient_figure(
            t, {c: frame[c].to_numpy(float) for c in COEFFS},
            {c: frame[f"{c}_sigma"].to_numpy(float) for c in COEFFS},
            _truth_coefficients(data, n), "Carrier coefficients ±2σ")
    else:
        notes.append("coefficients: the table has no coefficient columns")
    from .card import CardError, carrier_from_table, site_from_carrier

    try:
        carrier = carrier_from_table(frame, source="estimate")
        site = site_from_carrier(carrier)
        figs["deviation"] = _deviation_figure(
            carrier, site, f"Deviation curve from the coefficients at t = "
            f"{carrier.time_s or 0.0:.0f} s (σ of the table: diagonal)")
    except CardError as exc:
        notes.append(f"deviation: {exc}")
    return figs, notes


# --------------------------------------------------------------------------- calibration
@dataclass(frozen=True)
class CalibrationTrace:
    """Per-row quantities of a calibrated log (:func:`calibration_trace`).

    Attributes
    ----------
    time_s : ndarray (N,)
    heading_mag_deg, heading_sigma_deg : ndarray (N,)
        Tilt-compensated heading of the corrected field and its σ from the coefficients'
        covariance (linearized), degrees.
    residual_nT : ndarray (N,)
        |corrected field| − field model, nT.
    noise_nT : float
        Magnetometer noise σ assumed by the calibration, nT.
    inclination_rad, total_nT : float
        Median field-model inclination and intensity over the log.
    model : str
    reference : tuple (ndarray, str) or None
        Reference magnetic heading of the log (a simulation's truth).
    truth : dict of str to ndarray
        The simulated coefficients, when the log has them.
    """

    time_s: np.ndarray
    heading_mag_deg: np.ndarray
    heading_sigma_deg: np.ndarray
    residual_nT: np.ndarray
    noise_nT: float
    inclination_rad: float
    total_nT: float
    model: str
    reference: tuple[np.ndarray, str] | None
    truth: dict[str, np.ndarray]


def calibration_trace(record: Any, calibration: Any, options: Any = None) -> CalibrationTrace:
    """Apply a calibration to its log, row by row (heading, its σ, the field residual).

    Parameters
    ----------
    record : FlightRecord
        The log the calibration came from.
    calibration : Calibration
    options : CalibrationOptions, optional
        Site, field model, axis map and noise (as given to ``calibrate``).
    """
    from ..calibrate import CalibrationOptions
    from ..estimation.inputs import prepare_inputs
    from ..frames import tilt_compensated_heading

    opt = options or CalibrationOptions()
    inputs = prepare_inputs(record, site=opt.site, field_model=opt.field_model,
                            axis_map=opt.axis_map)
    m = np.asarray(inputs.mag_nT, float)
    pitch, roll = inputs.pitch_rad, inputs.roll_rad

    def heading(theta: np.ndarray) -> np.ndarray:
        a = np.eye(3) + theta[:9].reshape(3, 3)
        corrected = np.linalg.solve(a, (m - theta[9:]).T).T
        return np.asarray(tilt_compensated_heading(corrected, pitch, roll))

    theta = np.r_[np.asarray(calibration.A, float).ravel(), np.asarray(calibration.p_nT, float)]
    base = heading(theta)
    steps = np.r_[[1e-6] * 9, [1e-2] * 3]
    G = np.empty((len(base), 12))
    for j in range(12):
        t2 = theta.copy()
        t2[j] += steps[j]
        G[:, j] = wrap_angle(heading(t2) - base) / steps[j]
    cov = np.asarray(calibration.covariance, float)
    var = np.einsum("ij,jk,ik->i", G, cov, G)
    corrected = np.linalg.solve(np.eye(3) + theta[:9].reshape(3, 3), (m - theta[9:]).T).T
    resid = np.linalg.norm(corrected, axis=1) - np.asarray(inputs.prior.total_nT, float)
    data = getattr(record, "data", None)
    n = len(base)
    return CalibrationTrace(
        time_s=np.asarray(inputs.time_s, float),
        heading_mag_deg=np.degrees(np.mod(base, 2 * np.pi)),
        heading_sigma_deg=np.degrees(np.sqrt(np.maximum(var, 0.0))),
        residual_nT=resid,
        noise_nT=float(opt.config.mag_noise_nT),
        inclination_rad=float(np.nanmedian(inputs.prior.inclination_rad)),
        total_nT=float(np.nanmedian(inputs.prior.total_nT)),
        model=str(inputs.prior.model),
        reference=reference_heading(data, n),
        truth={c: v for c, v in _truth_coefficients(data, n).items()},
    )


def _residual_figure(trace: CalibrationTrace) -> Any:
    t = (trace.time_s - trace.time_s[0]) / 60.0
    fig, axes = _figure(1, height=3.2)
    ax = axes[0, 0]
    r = trace.residual_nT
    ax.plot(t, r, lw=0.7, color="tab:blue", label="|corrected field| − field model")
    ax.axhspan(-2 * trace.noise_nT, 2 * trace.noise_nT, color="tab:green", alpha=0.15,
               label=f"±2σ magnetometer noise ({trace.noise_nT:g} nT)")
    fin = r[np.isfinite(r)]
    rms = float(np.sqrt(np.mean(fin**2))) if fin.size else float("nan")
    share = float(np.mean(np.abs(fin) > 2 * trace.noise_nT)) if fin.size else float("nan")
    ax.set_title(f"rms {rms:.3g} nT, outside ±2σ {share:.1%} (field model {trace.model}: the "
                 "crustal anomaly and the model's own error are in the residual)", fontsize=8)
    ax.set_ylabel("residual [nT]")
    ax.set_xlabel("time [min]")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)
    fig.suptitle("Field-magnitude residual of the calibration")
    return fig


def _calibration_coefficients_figure(calibration: Any, truth: dict[str, np.ndarray]) -> Any:
    theta = np.r_[np.asarray(calibration.A, float).ravel(), np.asarray(calibration.p_nT, float)]
    sig = np.sqrt(np.maximum(np.diag(np.asarray(calibration.covariance, float)), 0.0))
    fig, axes = _figure(1, 2, height=3.4, width=11.0, sharex=False)
    for ax, idx, unit, k in ((axes[0, 0], np.arange(9), "×1e-3", 1e3),
                             (axes[0, 1], np.arange(9, 12), "nT", 1.0)):
        x = np.arange(idx.size)
        ax.errorbar(x, theta[idx] * k, yerr=2 * sig[idx] * k, fmt="o", ms=4, capsize=3,
                    color="tab:blue", label="calibration ±2σ")
        names = [COEFFS[i].removesuffix("_nT") for i in idx]
        tr = [truth.get(COEFFS[i]) for i in idx]
        if all(v is not None for v in tr):
            ax.plot(x, [float(np.nanmedian(v)) * k for v in tr if v is not None], "k_", ms=14,
                    mew=1.5, label="simulated truth (median)")
        ax.set_xticks(x, names)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(f"[{unit}]")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    axes[0, 0].set_title("induced a … k", fontsize=9)
    axes[0, 1].set_title("permanent P, Q, R", fontsize=9)
    fig.suptitle(f"Calibration coefficients ±2σ ({calibration.method.value}, "
                 f"{calibration.n_samples} samples)")
    return fig


def calibration_figures(calibration: Any, trace: CalibrationTrace) -> dict[str, Any]:
    """Figures of a calibration (``heading``, ``residual``, ``coefficients``, ``deviation``)."""
    from .card import Site, carrier_from_calibration

    t = (trace.time_s - trace.time_s[0]) / 60.0
    figs = {
        "heading": _heading_figure(t, trace.heading_mag_deg, trace.heading_sigma_deg, None,
                                   trace.reference,
                                   "Heading with the calibration applied ±2σ (coefficients' "
                                   "covariance)"),
        "residual": _residual_figure(trace),
        "coefficients": _calibration_coefficients_figure(calibration, trace.truth),
    }
    carrier = carrier_from_calibration(calibration.to_dict(), source="calibration")
    site = Site(inclination_rad=trace.inclination_rad, total_nT=trace.total_nT,
                model=trace.model)
    figs["deviation"] = _deviation_figure(carrier, site, "Deviation curve from the calibration")
    return figs


# --------------------------------------------------------------------------- files
def write_figures(figures: dict[str, Any], directory: str | Path, prefix: str = "",
                  dpi: int = 110) -> list[Path]:
    """Save figures as ``DIR/<prefix><name>.png`` (directory created); returns the paths."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in figures.items():
        path = d / f"{prefix}{name}.png"
        fig.savefig(path, dpi=dpi)
        paths.append(path)
    return paths
