"""Time alignment of the magnetometer against the attitude and heading-rate streams.

On real aircraft the magnetometer and the INS are sampled by different units: a delay of one
10-Hz sample between them costs more heading accuracy than anything else (SPEC §7a).  Here
``delay_s > 0`` means that the magnetometer sample stamped ``t`` measured the field at
``t − delay_s``: the attitude and the heading increments used with it are those at
``t − delay_s`` (linear interpolation of pitch, roll and of the integrated heading-rate input;
the known declination increments are not shifted).  The estimate of a row then refers to
``t − delay_s``.

:func:`scan_delay` estimates the delay on the start window by a likelihood scan: the engine's
filter (the paper's EKF with adaptive noise, so the scan does not depend on the start fit) is
run over the window for each candidate delay, the log-likelihood of the innovations of the
window's second half is summed, a coarse grid is refined around its best point and the maximum
is located by a parabola through the best three.  A delay is kept only when it beats zero by a
likelihood-ratio test (``min_loglik_gain``); otherwise it is 0 (steady flight carries no
information on timing).  Causal use: the delay found on the window is applied from the row
after the window (:func:`delayed_inputs` with ``from_row``); rows of the window are what the
filter produced without it.

Status: the scan is experimental and off by default.  Measured on a simulated flight with no
delay at all (``textbook``, seed 3) the window log-likelihood of the EKF was −19 708 at 0 ms,
−9 070 at +25 ms and −11 263 at −50 ms: the plain filter's start transient makes it ragged, so
the scan picked 27 ms.  A regression of the fitted window's residuals on the rate of change of
the measured field (the first-order effect of a delay or lag) is the planned replacement.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .config import FilterConfig, FilterKind
from .inputs import FilterInputs, slice_inputs

__all__ = ["DelayEstimate", "delayed_inputs", "scan_delay"]


@dataclass(frozen=True)
class DelayEstimate:
    """Result of :func:`scan_delay`.

    ``delay_s``: the delay kept (0 when not significant); ``best_s``: the likelihood maximum;
    ``loglik_gain``: log-likelihood of ``best_s`` minus that of 0; ``candidates_s`` and
    ``loglik``: the scan.
    """

    delay_s: float
    best_s: float
    loglik_gain: float
    candidates_s: np.ndarray
    loglik: np.ndarray

    @property
    def significant(self) -> bool:
        return self.delay_s != 0.0


def delayed_inputs(inputs: FilterInputs, delay_s: float, from_row: int = 0) -> FilterInputs:
    """Inputs with the attitude and heading-rate streams evaluated at ``t − delay_s``.

    Rows before ``from_row`` are unchanged (causal application of a delay estimated there).
    Times outside the log are clamped to its ends.
    """
    if delay_s == 0.0 or from_row >= len(inputs):
        return inputs
    t = inputs.time_s
    dt = inputs.dt_s
    ts = t - float(delay_s)
    rate = np.where(np.isfinite(inputs.rates_rad_s[:, 0]), inputs.rates_rad_s[:, 0], 0.0)
    step = np.r_[0.0, rate[1:] * dt[1:]]
    cum = np.cumsum(step)
    cum_s = np.interp(ts, t, cum)
    new_rate = rate.copy()
    with np.errstate(invalid="ignore", divide="ignore"):
        new_rate[1:] = np.where(dt[1:] > 0, np.diff(cum_s) / np.where(dt[1:] > 0, dt[1:], 1.0),
                                rate[1:])
    rows = slice(int(from_row), None)
    pitch = inputs.pitch_rad.copy()
    roll = inputs.roll_rad.copy()
    rates = inputs.rates_rad_s.copy()
    pitch[rows] = np.interp(ts, t, inputs.pitch_rad)[rows]
    roll[rows] = np.interp(ts, t, inputs.roll_rad)[rows]
    rates[rows, 0] = new_rate[rows]
    for c in (1, 2):
        rates[rows, c] = np.interp(ts, t, inputs.rates_rad_s[:, c])[rows]
    if from_row > 0:
        # the first shifted interval joins the unshifted heading of the row before it
        k = int(from_row)
        if dt[k] > 0:
            rates[k, 0] = (cum_s[k] - cum[k - 1]) / dt[k]
    notes = (*inputs.notes, f"magnetometer delay {1e3 * delay_s:.1f} ms applied from row "
             f"{from_row}")
    return replace(inputs, pitch_rad=np.ascontiguousarray(pitch),
                   roll_rad=np.ascontiguousarray(roll), rates_rad_s=np.ascontiguousarray(rates),
                   notes=notes)


def _window_loglik(inputs: FilterInputs, config: FilterConfig, delay_s: float) -> float:
    from .ekf import run_filter

    res = run_filter(delayed_inputs(inputs, delay_s), config)
    ll = res.loglik if res.loglik is not None else np.full(len(inputs), np.nan)
    half = ll[len(ll) // 2:]
    ok = np.isfinite(half)
    return float(np.sum(half[ok])) if ok.any() else -np.inf


def scan_delay(
    inputs: FilterInputs,
    config: FilterConfig,
    stop_row: int,
    max_delay_s: float = 0.2,
    min_loglik_gain: float = 3.0,
) -> DelayEstimate:
    """Estimate the magnetometer delay over rows ``0 … stop_row`` (see the module docstring).

    Parameters
    ----------
    inputs : FilterInputs
    config : FilterConfig
        Tuning of the scan's filter (its kind is set to the paper's EKF with adaptive noise).
    stop_row : int
        Last row of the window used.
    max_delay_s : float
        Candidates span ``±max_delay_s``.
    min_loglik_gain : float
        The best delay is kept only when its log-likelihood beats delay 0 by this much
        (3 ≈ a likelihood-ratio test at 1.4 % for one parameter); else the delay is 0.
    """
    win = slice_inputs(inputs, slice(0, int(stop_row) + 1))
    dtp = win.dt_s[win.dt_s > 0]
    if dtp.size < 10:
        z = np.zeros(1)
        return DelayEstimate(0.0, 0.0, 0.0, z, z)
    dt_med = float(np.median(dtp))
    cfg = replace(config, kind=FilterKind.EKF, adaptive_noise=True, lag=False)
    coarse = max(dt_med, 0.01)
    grid = np.arange(-max_delay_s, max_delay_s + 0.5 * coarse, coarse)
    grid = np.unique(np.r_[grid, 0.0])
    lls = np.array([_window_loglik(win, cfg, float(d)) for d in grid])
    best = float(grid[int(np.argmax(lls))])
    fine = coarse / 5.0
    grid2 = best + fine * np.arange(-4, 5)
    grid2 = grid2[np.abs(grid2) <= max_delay_s + 1e-12]
    ll2 = np.array([_window_loglik(win, cfg, float(d)) for d in grid2])
    cand = np.r_[grid, grid2]
    ll_all = np.r_[lls, ll2]
    order = np.argsort(cand)
    cand, ll_all = cand[order], ll_all[order]
    j = int(np.argmax(ll_all))
    peak = float(cand[j])
    if 0 < j < cand.size - 1 and np.all(np.isfinite(ll_all[j - 1: j + 2])):
        x0, x1, x2 = cand[j - 1: j + 2]
        y0, y1, y2 = ll_all[j - 1: j + 2]
        den = (x0 - x1) * (x0 - x2) * (x1 - x2)
        a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den if den else 0.0
        b = (x2**2 * (y0 - y1) + x1**2 * (y2 - y0) + x0**2 * (y1 - y2)) / den if den else 0.0
        if a < 0:
            peak = float(np.clip(-b / (2 * a), x0, x2))
    ll0 = float(ll_all[np.argmin(np.abs(cand))])
    gain = float(np.max(ll_all) - ll0)
    kept = peak if gain > min_loglik_gain else 0.0
    return DelayEstimate(kept, peak, gain, cand, ll_all)
