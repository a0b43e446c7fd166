"""The start of the heading filters: the prior at the first sample and the start-window fit.

:func:`initial_state` gives the prior mean and covariance (heading from the first usable
magnetometer sample, inclination and field from the field model).  :func:`fit_start_window` is
the anchored filter's switch at the end of its start window: a regularized nonlinear fit of the
whole window with all residuals linearized at one point, and the covariance of that fit from
the Kalman recursion along the fitted path.  :class:`~.engine.Engine` calls both.
"""

from __future__ import annotations

import numpy as np

from ..frames import tilt_compensated_heading
from .batch import cumulative_offsets, fit_window, turned_angle
from .config import FilterConfig
from .inputs import FilterInputs
from .kalman import MODE_COVARIANCE, make_workspace
from .layout import FIELD, HEADING, INCLINATION, INDUCED, PERMANENT
from .loadstep import N_LS_PAR, new_load_step_state
from .stepper import N_COUNTERS, run_steps

__all__ = ["initial_state", "heading_from_measurements", "start_window_end",
           "fit_start_window"]


def start_window_end(dt_s: np.ndarray, start_window_s: float) -> int:
    """Last row of the start window: the first row at which the time elapsed since row 0
    (the sum of ``dt_s[1:]``) reaches ``start_window_s`` (``len(dt_s)`` when never).  The
    engine collects the same rows sample by sample."""
    elapsed = np.cumsum(np.r_[0.0, np.asarray(dt_s, float)[1:]])
    return int(np.searchsorted(elapsed, start_window_s, side="left"))


def compensated_heading(mag_nT: np.ndarray, pitch_rad: np.ndarray, roll_rad: np.ndarray,
                        A: np.ndarray, p_nT: np.ndarray) -> np.ndarray:
    """Heading of each measurement, rad (K,): ``mag_nT`` (K, 3) compensated with the
    coefficients ``A`` (3, 3) and ``p_nT`` (3,), tilt-compensated with the attitude reference
    (K,) each, rad."""
    corrected = np.linalg.solve(np.eye(3) + A, (np.asarray(mag_nT, float) - p_nT).T).T
    return tilt_compensated_heading(corrected, pitch_rad, roll_rad)


def heading_from_measurements(inputs: FilterInputs, A: np.ndarray, p_nT: np.ndarray,
                              rows: np.ndarray) -> float:
    """Heading at the first row of ``inputs`` from the measurements of ``rows``, rad.

    Each measurement is compensated with the coefficients ``A`` (3, 3) and ``p_nT`` (3,),
    tilt-compensated with the attitude reference (never the INS yaw) and carried back to the
    first row by the known heading increments; the result is their circular mean.
    """
    rows = np.asarray(rows, int)
    psi = compensated_heading(inputs.mag_nT[rows], inputs.pitch_rad[rows],
                              inputs.roll_rad[rows], A, p_nT)
    cum, _ = cumulative_offsets(inputs.rates_rad_s, inputs.dt_s, inputs.increments, 0)
    psi0 = psi - cum[rows, 0]
    return float(np.arctan2(np.mean(np.sin(psi0)), np.mean(np.cos(psi0))))


def initial_state(inputs: FilterInputs, config: FilterConfig) -> tuple[np.ndarray, np.ndarray]:
    """Prior mean and covariance at the first sample.

    The heading comes from the first ``init_samples`` measurements, compensated with the prior
    coefficients and tilt-compensated with the attitude reference (never from the INS yaw);
    inclination and field from the field model at the first position.
    """
    lay = config.layout
    x = lay.zeros()
    A0 = np.asarray(config.induced_prior, float).reshape(3, 3)
    p0 = np.asarray(config.permanent_prior_nT, float)
    m = min(max(config.init_samples, 1), len(inputs))
    mag_ok = np.all(np.isfinite(inputs.mag_nT), axis=1)
    att_ok = np.isfinite(inputs.pitch_rad) & np.isfinite(inputs.roll_rad)
    ok = mag_ok[:m] & att_ok[:m]
    if not ok.any():
        both = np.flatnonzero(mag_ok & att_ok)
        first = f" (first usable row {both[0]})" if both.size else ""
        if not mag_ok.any():
            raise ValueError("no finite magnetometer sample in the log")
        if not att_ok.any():
            raise ValueError("no finite attitude (pitch, roll) sample in the log")
        what = ("magnetometer" if not mag_ok[:m].any() else
                "attitude (pitch, roll)" if not att_ok[:m].any() else
                "magnetometer and attitude together")
        raise ValueError(f"the first {m} samples have no usable {what}{first}; start the "
                         "estimate there (the robust pipeline of `magheading estimate` does)")
    x[HEADING] = heading_from_measurements(inputs, A0, p0, np.flatnonzero(ok))
    x[INCLINATION] = inputs.prior.inclination_rad[0]
    x[FIELD] = inputs.prior.total_nT[0]
    x[INDUCED] = A0.ravel()
    x[PERMANENT] = p0
    var = np.zeros(lay.size)
    var[HEADING] = np.radians(config.heading_sigma0_deg) ** 2
    var[INCLINATION] = 0.0 if config.fix_inclination else np.radians(config.inclination_sigma0_deg) ** 2
    var[FIELD] = 0.0 if config.fix_field else config.field_sigma0_nT**2
    var[INDUCED] = config.induced_sigma0**2
    var[PERMANENT] = config.permanent_sigma0_nT**2
    if config.yaw_rate_bias:
        var[lay.bias_index] = np.radians(config.yaw_rate_bias_sigma0_dps) ** 2
    if config.yaw_rate_scale:
        var[lay.scale_index] = config.yaw_rate_scale_sigma0**2
    if config.lag_on:
        x[lay.lag_index] = config.lag_prior_s
        var[lay.lag_index] = config.lag_sigma0_s**2
    if lay.attitude_error:
        a = lay.block("attitude_error").slice
        var[a] = np.radians(config.attitude_error_sigma_deg) ** 2
    if lay.eddy:
        var[lay.block("eddy").slice] = config.eddy_sigma0_s**2
    P = np.diag(var)
    coef = np.r_[np.arange(lay.size)[INDUCED], np.arange(lay.size)[PERMANENT]]
    if config.fix_coefficients:
        P[np.ix_(coef, coef)] = 0.0
    elif config.coefficient_covariance is not None:
        C = np.asarray(config.coefficient_covariance, float).reshape(12, 12)
        P[np.ix_(coef, coef)] = 0.5 * (C + C.T)
    return x, P


def fit_start_window(
    config: FilterConfig,
    x0: np.ndarray,
    P0: np.ndarray,
    z: np.ndarray,
    pitch: np.ndarray,
    roll: np.ndarray,
    att_jac: np.ndarray,
    rates: np.ndarray,
    dt: np.ndarray,
    inc: np.ndarray,
    mag_noise_nT: np.ndarray | None = None,
    guess: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit the start window; covariance of the window from the Jacobians along the fit.

    The window is fitted with heading, inclination and field free to wander as random walks
    (knots every ``window_knot_spacing_s``), so anomalies crossed in the window do not bias the
    coefficients.  The mean at the window end is the fitted end state; the covariance is the
    Kalman recursion (prior, process noise, Joseph updates) with the Jacobians along the fitted
    path, so all information in it comes from one linearization point.

    The fit uses at most ``window_fit_max_samples`` samples (evenly decimated, the last one
    always kept, noise variances scaled by the decimation step so the information stays that of
    the whole window): its cost does not grow with the sampling rate.  The covariance pass runs
    over every sample.

    Parameters
    ----------
    config : FilterConfig
    x0, P0 : ndarray (n,), (n, n)
        Prior at the window's first sample.
    z, pitch, roll, att_jac, rates, dt, inc
        The window's samples (as :func:`~.stepper.run_steps` takes them; ``dt[0] = 0``).
    mag_noise_nT : ndarray (3,), optional
        Magnetometer noise σ per axis estimated over the window (adaptive filters); default
        ``config.mag_noise_nT``.  The fit uses their root mean square.
    guess : ndarray (n,), optional
        First start point of the fit at the window's first sample (the ``theta0`` returned by
        a fit of the window's first part).

    Returns
    -------
    x, P : ndarray (n,), (n, n)
        Mean and covariance at the window's last sample; ``x`` is also the new anchor.
    theta0 : ndarray (n,)
        The fitted state at the window's first sample (a start point for a later fit).
    """
    lay = config.layout
    cum, tk = cumulative_offsets(rates, dt, inc, 0)
    turned = turned_angle(rates, dt, 0)  # what the scale-factor state multiplies
    q = config.q_rate
    turn_q = config.heading_turn_q
    w_abs = np.abs(np.nan_to_num(rates[:, 0]))
    # the heading wanders with time and with the angle turned (mean rate over the window)
    n = x0.size
    N = z.shape[0]
    walk = np.array([q[HEADING] + turn_q * float(np.mean(w_abs)) if N else q[HEADING],
                     q[INCLINATION], q[FIELD]])
    P0_fit, att_fit = P0, lay.attitude_error_index
    if lay.attitude_error and config.attitude_errors_in_window:
        # the attitude errors wander over the window as random walks of their Gauss–Markov
        # intensity (the window is short against the time constant)
        walk = np.r_[walk, q[lay.block("attitude_error").slice]]
    elif lay.attitude_error:
        # held at their mean (zero) by the fit; the covariance pass below still carries them
        a = lay.block("attitude_error").slice
        P0_fit = P0.copy()
        P0_fit[a, :] = 0.0
        P0_fit[:, a] = 0.0
        att_fit = -1
    mag_var = (config.mag_noise_nT**2 if mag_noise_nT is None
               else float(np.mean(np.asarray(mag_noise_nT, float) ** 2)))
    step = max(1, int(np.ceil(N / max(config.window_fit_max_samples, 2))))
    idx = np.unique(np.r_[np.arange(0, N, step), N - 1])
    fit = fit_window(x0, P0_fit, np.ascontiguousarray(z[idx]), np.ascontiguousarray(pitch[idx]),
                     np.ascontiguousarray(roll[idx]), np.ascontiguousarray(att_jac[idx]),
                     np.ascontiguousarray(rates[idx]), np.ascontiguousarray(cum[idx]),
                     np.ascontiguousarray(tk[idx]), mag_var * step,
                     config.att_var * step, lay.bias_index, lay.lag_index,
                     knot_spacing_s=config.window_knot_spacing_s, walk_rates=walk,
                     guess=guess, scale_idx=lay.scale_index,
                     turned=np.ascontiguousarray(turned[idx]),
                     att_idx=att_fit, eddy_idx=lay.eddy_index)
    # the walk offsets are piecewise linear in time: interpolate them to every sample
    offsets = np.column_stack([np.interp(tk, tk[idx], fit.offsets[:, c]) for c in range(3)])
    # covariance along the fitted path: known increments plus the fitted offsets
    inc_fit = np.array(inc, dtype=float, copy=True)
    inc_fit[1:] += np.diff(offsets, axis=0)
    turn_par = np.zeros(10)
    turn_par[9] = turn_q  # the covariance pass adds the turn noise too (no noise adaptation)
    x = fit.theta.copy()
    P = P0.copy()
    x_lin = fit.theta.copy()
    ctr = np.zeros(N_COUNTERS, dtype=np.int64)
    ws, wj = make_workspace(n)
    run_steps(x, P, x_lin, ctr, np.zeros((1, 2)), np.zeros((2, 1, 2)), np.zeros(2), np.zeros(3),
              np.ones((5, 3)), turn_par, np.zeros(2), 0.0,
              np.ascontiguousarray(z), np.ascontiguousarray(pitch), np.ascontiguousarray(roll),
              np.ascontiguousarray(rates), np.ascontiguousarray(dt),
              np.ascontiguousarray(inc_fit), np.zeros(N), np.zeros(N, dtype=np.bool_), False,
              np.ascontiguousarray(att_jac), config.q_rate, mag_var,
              config.att_var, lay.bias_index, lay.lag_index, config.gate, MODE_COVARIANCE,
              lay.scale_index, lay.attitude_error_index, config.attitude_error_tau_s,
              1 << 30, 0.0, ws, wj, np.empty((N, n)), np.empty((N, n)),
              np.empty(N), np.zeros(N, dtype=np.bool_), np.empty(N), np.empty((N, 3)),
              np.empty((N, 3)), *new_load_step_state(n), np.zeros(N_LS_PAR),
              np.zeros(N, dtype=np.bool_), lay.eddy_index)
    x_end = fit.state_at(len(idx) - 1, cum[idx], tk[idx], lay.bias_index, lay.scale_index,
                         turned[idx], att_fit)
    return x_end, P, fit.theta.copy()
