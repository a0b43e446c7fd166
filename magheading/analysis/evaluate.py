"""Accuracy and consistency of an estimate against a simulated truth (``magheading evaluate``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ..frames import wrap_angle
from ..record import FlightRecord

__all__ = ["Evaluation", "evaluate", "settle_time", "DEFAULT_SETTLE_S", "MIN_SAMPLES"]

#: Default start of the metrics, s after the first sample (the filters' convergence).
DEFAULT_SETTLE_S = 300.0
#: Share of a short flight left to the filters before the metrics start.
SHORT_FLIGHT_SHARE = 0.5
#: Fewest samples the metrics are computed on.
MIN_SAMPLES = 10


@dataclass(frozen=True)
class Evaluation:
    """Heading metrics after convergence (``time_s >= settle_s``); angles in degrees.

    ``nees_heading`` is the mean of ``(error/σ)²`` (1 for a consistent filter),
    ``inside_2sigma`` the share of samples with ``|error| < 2σ`` (≈ 0.954 when Gaussian and
    consistent), ``mean_nis`` the mean NIS of the accepted updates (3 for a consistent filter),
    ``rmse_over_pcrb`` the RMSE divided by the rms PCRB over the same samples (when given).
    True heading: ``true_heading_rmse_deg``; with a ``heading_sigma_deg`` column (σ of the true
    heading, declination uncertainty included) also its mean σ ``true_heading_mean_sigma_deg``
    and the share inside 2σ ``true_heading_inside_2sigma`` (NaN without it), and
    ``declination_rmse_deg``, the rms error of the declination the estimate used (the field
    model's or the map's own error).  ``notes`` say how the settle time was chosen (a short
    flight) and what limits the numbers; :meth:`as_dict` with ``json_safe`` has NaN/inf as
    ``None`` (strict JSON).
    """

    settle_s: float
    samples: int
    heading_rmse_deg: float
    heading_bias_deg: float
    heading_max_error_deg: float
    heading_mean_sigma_deg: float
    true_heading_rmse_deg: float
    time_to_converge_s: float
    nees_heading: float
    inside_2sigma: float
    mean_nis: float
    pcrb_heading_rms_deg: float
    rmse_over_pcrb: float
    true_heading_mean_sigma_deg: float = float("nan")
    true_heading_inside_2sigma: float = float("nan")
    declination_rmse_deg: float = float("nan")
    notes: tuple[str, ...] = field(default=())

    def as_dict(self, json_safe: bool = False) -> dict[str, Any]:
        d = asdict(self)
        d["notes"] = list(self.notes)
        if json_safe:
            d = {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                 for k, v in d.items()}
        return d


def settle_time(time_s: np.ndarray, settle_s: float | None = None,
                warmup: np.ndarray | None = None) -> tuple[float, list[str]]:
    """Start of the metrics (s after the first sample) and notes on how it was chosen.

    ``settle_s`` given: used as it is.  ``None``: :data:`DEFAULT_SETTLE_S`, or on a flight
    shorter than twice that, :data:`SHORT_FLIGHT_SHARE` of its length (noted), and never
    before the end of the estimate's start window (``warmup`` rows) when the flight leaves
    samples after it.  Raises :class:`ValueError` saying why when fewer than
    :data:`MIN_SAMPLES` samples are left to evaluate.
    """
    t = np.asarray(time_s, float) - float(time_s[0])
    span = float(t[-1]) if t.size else 0.0
    notes: list[str] = []
    if settle_s is not None:
        settle = float(settle_s)
        if not np.isfinite(settle) or settle < 0:
            raise ValueError(f"settle_s must be a number of seconds >= 0, got {settle_s!r}")
        left = int(np.sum(t >= settle))
        if left < MIN_SAMPLES:
            raise ValueError(
                f"only {left} sample(s) after settle_s = {settle:g} s of a {span:.0f}-s flight: "
                f"at least {MIN_SAMPLES} are needed; give a smaller settle time (or none: "
                f"{SHORT_FLIGHT_SHARE:.0%} of a short flight is used)")
        return settle, notes
    settle = DEFAULT_SETTLE_S
    if span < 2.0 * DEFAULT_SETTLE_S:
        settle = SHORT_FLIGHT_SHARE * span
        notes.append(f"the flight is {span:.0f} s long (< {2 * DEFAULT_SETTLE_S:g} s): metrics "
                     f"after {settle:.0f} s ({SHORT_FLIGHT_SHARE:.0%} of it) instead of "
                     f"{DEFAULT_SETTLE_S:g} s; they include more of the convergence")
        if warmup is not None and len(warmup) == len(t):
            w = np.asarray(warmup, bool)
            after = np.flatnonzero(~w)
            if after.size == 0:
                notes.append("the whole estimate is inside the filter's start window (plain "
                             "EKF output): the numbers describe the start-up, not the "
                             "converged filter")
            elif t[after[0]] > settle and int(np.sum(t >= t[after[0]])) >= MIN_SAMPLES:
                settle = float(t[after[0]])
                notes[-1] = (f"the flight is {span:.0f} s long (< {2 * DEFAULT_SETTLE_S:g} s): "
                             f"metrics after the filter's start window, from {settle:.0f} s, "
                             f"instead of {DEFAULT_SETTLE_S:g} s")
    left = int(np.sum(t >= settle))
    if left < MIN_SAMPLES:
        raise ValueError(f"the flight has {t.size} sample(s) over {span:.1f} s: too short to "
                         f"evaluate (at least {MIN_SAMPLES} samples after the settle time)")
    return settle, notes


def evaluate(
    estimate: pd.DataFrame,
    truth: FlightRecord,
    settle_s: float | None = DEFAULT_SETTLE_S,
    pcrb_heading_rad: np.ndarray | None = None,
    converge_tolerance_deg: float = 1.0,
) -> Evaluation:
    """Compare an estimate table (output contract) with the truth of a simulated record.

    Parameters
    ----------
    estimate : DataFrame
        One row per truth sample, same order (checked through ``time_s``).
    truth : FlightRecord
        Simulated record with truth columns.
    settle_s : float or None
        Metrics use samples with ``time_s >= settle_s`` (default: after the first 5 minutes);
        ``None`` adapts it to a short flight (:func:`settle_time`).
    pcrb_heading_rad : ndarray (N,), optional
        PCRB σ of the magnetic heading (from :func:`magheading.analysis.bounds.pcrb`).
    converge_tolerance_deg : float
        Time to converge = first time after which ``|error|`` stays below this.
    """
    if not truth.has_truth:
        raise ValueError("the truth record has no truth columns (true_heading_mag_deg, ...)")
    if len(estimate) != len(truth):
        raise ValueError(f"estimate has {len(estimate)} rows, truth {len(truth)}: one row per "
                         "sample is required")
    t = truth.time_s
    if not np.allclose(estimate["time_s"].to_numpy(float), t, atol=1e-6):
        raise ValueError("estimate time_s does not match the truth record's time_s")
    err = np.degrees(wrap_angle(np.radians(estimate["heading_mag_deg"].to_numpy(float)
                                           - truth.column("true_heading_mag_deg"))))
    err_true = np.degrees(wrap_angle(np.radians(estimate["heading_deg"].to_numpy(float)
                                                - truth.column("true_heading_deg"))))
    sig = estimate["heading_mag_sigma_deg"].to_numpy(float)
    warm = estimate["warmup"].to_numpy(bool) if "warmup" in estimate else None
    settle_s, notes = settle_time(t, settle_s, warm)
    m = (t - t[0] >= settle_s) & np.isfinite(err)
    if not m.any():
        raise ValueError(f"no samples with a finite heading after settle_s = {settle_s:g} s")
    e = err[m]
    s = sig[m]
    big = np.flatnonzero(np.abs(err) >= converge_tolerance_deg)
    t_conv = float(t[big[-1] + 1] - t[0]) if big.size and big[-1] + 1 < len(t) else (
        float("nan") if big.size else 0.0)
    nis = estimate["nis"].to_numpy(float) if "nis" in estimate else np.full(len(t), np.nan)
    gated = estimate["gated"].to_numpy(bool) if "gated" in estimate else np.zeros(len(t), bool)
    nis_ok = nis[m & ~gated & np.isfinite(nis)]
    rmse = float(np.sqrt(np.mean(e**2)))
    if pcrb_heading_rad is not None:
        pc = float(np.sqrt(np.mean(np.degrees(pcrb_heading_rad[m]) ** 2)))
        ratio = rmse / pc if pc > 0 else float("inf")
    else:
        pc = float("nan")
        ratio = float("nan")
    with np.errstate(divide="ignore", invalid="ignore"):
        nees = float(np.mean((e / s) ** 2)) if np.all(s > 0) else float("inf")
    t_sig_mean = t_inside = dec_rmse = float("nan")
    if "heading_sigma_deg" in estimate:
        ts = estimate["heading_sigma_deg"].to_numpy(float)[m]
        te = err_true[m]
        okt = np.isfinite(te) & np.isfinite(ts)
        if okt.any():
            t_sig_mean = float(np.mean(ts[okt]))
            t_inside = float(np.mean(np.abs(te[okt]) < 2.0 * ts[okt]))
    if "declination_deg" in estimate and "true_declination_deg" in truth.data:
        de = np.degrees(wrap_angle(np.radians(estimate["declination_deg"].to_numpy(float)
                                              - truth.column("true_declination_deg"))))[m]
        dec_rmse = float(np.sqrt(np.nanmean(de**2)))
    return Evaluation(
        settle_s=settle_s,
        samples=int(m.sum()),
        heading_rmse_deg=rmse,
        heading_bias_deg=float(np.mean(e)),
        heading_max_error_deg=float(np.max(np.abs(e))),
        heading_mean_sigma_deg=float(np.mean(s)),
        true_heading_rmse_deg=float(np.sqrt(np.mean(err_true[m] ** 2))),
        time_to_converge_s=t_conv,
        nees_heading=nees,
        inside_2sigma=float(np.mean(np.abs(e) < 2 * s)),
        mean_nis=float(np.mean(nis_ok)) if nis_ok.size else float("nan"),
        pcrb_heading_rms_deg=pc,
        rmse_over_pcrb=ratio,
        true_heading_mean_sigma_deg=t_sig_mean,
        true_heading_inside_2sigma=t_inside,
        declination_rmse_deg=dec_rmse,
        notes=tuple(notes),
    )
