"""Filter health statistics: the windowed NIS run test and covariance checks.

Used by the robust pipeline (:mod:`magheading.pipeline`) after each segment.  Divergence: a run
test on the NIS — means of the gate-clipped NIS over windows of ``nis_window_s`` outside the
start window; ``consecutive_windows`` consecutive windows above the upper bound
``max(χ²_{1−α}(m·n)/n, nis_limit_factor·m)`` (m = 3 measurement dimensions, n samples), or in
which more than ``max_gated_share`` of the measurements were rejected by the gate, declare
divergence.  (The gate share matters: a filter that forces updates after a run of gated ones can
pull its NIS back down by bending the heading while the model no longer fits.)  The test is causal: the declaration is made at the last sample of the confirming
window, when the data that prove it have arrived.

Per row (:func:`row_health`): a trailing window of the innovations gives the ``health`` column
(ok / degraded / lost) and a σ inflation factor when the NIS says the model does not fit.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import chi2

from ..estimation.output import COEFF_COLUMNS

__all__ = ["HealthConfig", "Divergence", "nis_run_test", "covariance_healthy", "Health",
           "RowHealthConfig", "RowHealth", "row_health", "local_field_sigma_deg"]


@dataclass(frozen=True)
class HealthConfig:
    """Divergence detection and recovery of :func:`magheading.pipeline.estimate_robust`.

    ``restart_heading_sigma_deg`` is the heading σ of a restart whose heading is derived from
    the first measurement (after a gap, a clock reset, a frozen INS, or a divergence whose
    new permanent field could not be solved).  ``restart_heading_propagated`` (default on):
    after a divergence whose permanent field is solved from the heading carried by the rate
    input across it, the restart's heading σ is that carried heading's σ (the last healthy
    σ grown by the filter's heading process noise, at most ``restart_heading_sigma_deg``);
    a second divergence straight after a restart falls back to ``restart_heading_sigma_deg``.
    Measured 2026-12-21 on the textbook flight, seeds 21-25, a 6000/-5000/4000 nT step at
    240 s, restart at 260 s in straight flight: with 5 deg the window refits walked the
    heading 1.8 deg RMS away at a claimed 1.2 deg (the flight turns no more, so heading and
    permanent field stay confounded); with the carried σ (0.19 deg) 0.02-0.11 deg RMS at σ
    0.21 deg (``tests/test_pipeline.py``).
    """

    nis_window_s: float = 10.0
    nis_alpha: float = 1e-3
    nis_limit_factor: float = 6.0
    consecutive_windows: int = 2
    max_restarts: int = 5
    restart_heading_sigma_deg: float = 5.0
    restart_heading_propagated: bool = True
    restart_start_window_s: float = 30.0
    coefficient_inflation: float = 3.0
    induced_sigma_floor: float = 0.003
    permanent_sigma_floor_nT: float = 50.0
    min_segment_s: float = 5.0
    continue_across_interruptions: bool = True
    max_gated_share: float = 0.3

    def __post_init__(self) -> None:
        if not (self.nis_window_s > 0 and 0 < self.nis_alpha < 1 and self.nis_limit_factor > 0):
            raise ValueError("HealthConfig: nis_window_s > 0, 0 < nis_alpha < 1, factor > 0")
        if self.consecutive_windows < 1 or self.max_restarts < 0:
            raise ValueError("HealthConfig: consecutive_windows >= 1, max_restarts >= 0")
        if not 0 < self.max_gated_share <= 1:
            raise ValueError("HealthConfig.max_gated_share must be in (0, 1]")


@dataclass(frozen=True)
class Divergence:
    """A divergence found by :func:`nis_run_test`: the first row of the failing windows and
    the row at which the test declared it (the last row of the confirming window)."""

    first_row: int
    declared_row: int


def nis_run_test(
    nis: np.ndarray, time_s: np.ndarray, usable: np.ndarray, gate: float,
    config: HealthConfig | None = None, dof: int = 3, gated: np.ndarray | None = None,
) -> Divergence | None:
    """Divergence found by the windowed NIS run test, or ``None``.

    Parameters
    ----------
    nis : ndarray (N,)
        Normalized innovation squared per sample (NaN: no measurement).
    time_s : ndarray (N,)
    usable : ndarray (N,) bool
        Rows that take part (e.g. outside the start window).
    gate : float
        Each NIS is clipped at this value, so isolated outliers weigh at most one gate.
    config : HealthConfig, optional
    dof : int
        Measurement dimension.
    gated : ndarray (N,) bool, optional
        Measurements rejected by the gate (their NIS is finite).
    """
    cfg = config or HealthConfig()
    ok = usable & np.isfinite(nis)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return None
    clipped = np.minimum(nis, gate if np.isfinite(gate) else np.inf)
    win = np.floor((time_s - time_s[idx[0]]) / cfg.nis_window_s).astype(int)
    bad_run = 0
    first_bad: int | None = None
    for w in np.unique(win[idx]):
        rows = idx[win[idx] == w]
        n = rows.size
        if n < 5:
            continue
        bound = max(float(chi2.ppf(1 - cfg.nis_alpha, dof * n)) / n, cfg.nis_limit_factor * dof)
        share = float(np.mean(gated[rows])) if gated is not None else 0.0
        if float(np.mean(clipped[rows])) > bound or share > cfg.max_gated_share:
            if bad_run == 0:
                first_bad = int(rows[0])
            bad_run += 1
            if bad_run >= cfg.consecutive_windows:
                assert first_bad is not None
                # declared when the window's last sample has arrived (the window spans to the
                # last row of that time window, used or not)
                last = int(np.flatnonzero(win == w)[-1])
                return Divergence(first_bad, last)
        else:
            bad_run = 0
    return None


def covariance_healthy(P: np.ndarray, rtol: float = 1e-8) -> tuple[bool, str]:
    """Whether ``P`` is finite, symmetric (to ``rtol``) and positive definite (Cholesky)."""
    P = np.asarray(P, float)
    if not np.all(np.isfinite(P)):
        return False, "covariance has non-finite entries"
    scale = float(np.max(np.abs(np.diag(P)))) or 1.0
    asym = float(np.max(np.abs(P - P.T))) / scale
    if asym > rtol:
        return False, f"covariance asymmetric (relative {asym:.2g})"
    d = np.sqrt(np.maximum(np.diag(P), 1e-300))
    try:
        np.linalg.cholesky(P / np.outer(d, d))
    except np.linalg.LinAlgError:
        return False, "covariance not positive definite"
    return True, "ok"


class Health(enum.StrEnum):
    """Per-row health of an estimate (the ``health`` column)."""

    OK = "ok"  # innovations inside their χ² band, few updates gated
    DEGRADED = "degraded"  # start window, NIS above its band (σ inflated) or many updates gated
    LOST = "lost"  # no measurement taken for a whole window, or most of them gated


@dataclass(frozen=True)
class RowHealthConfig:
    """Trailing-window rule of :func:`row_health` (documented defaults).

    Over the last ``window_s`` (causal): the mean gate-clipped NIS of the taken updates against
    the upper ``1 − alpha`` point of χ²(m·n)/n, and the share of usable measurements rejected by
    the gate.  ``degraded`` above the NIS bound or with a gated share above ``degraded_share``;
    ``lost`` with a gated share above ``lost_share`` or no update taken in the window.  Inside
    the start window rows are ``degraded`` (plain-EKF outputs, converging), ``lost`` only when
    no measurement arrives.  When the NIS is above
    its bound, σ is inflated by ``sqrt(mean NIS / m)``: what the innovations say.

    A field the model lacks at the place (``local_field``, :func:`local_field_sigma_deg`): the
    compensated field's modulus, averaged over ``local_field_tau_s``, departing from its mean
    so far by more than ``local_field_band_sigma`` σ (its running spread over
    ``local_field_spread_s``); the heading σ is combined in quadrature with ``δ / H``, the turn
    of the horizontal field a disturbance of that size can make.
    """

    window_s: float = 10.0
    alpha: float = 1e-3
    degraded_share: float = 0.2
    lost_share: float = 0.5
    min_samples: int = 5
    local_field: bool = True
    local_field_tau_s: float = 2.0
    local_field_spread_s: float = 60.0
    local_field_band_sigma: float = 3.0

    def __post_init__(self) -> None:
        if not (self.window_s > 0 and 0 < self.alpha < 1
                and 0 < self.degraded_share <= self.lost_share <= 1 and self.min_samples >= 1
                and self.local_field_tau_s > 0 and self.local_field_spread_s > 0
                and self.local_field_band_sigma >= 0):
            raise ValueError("RowHealthConfig: window_s > 0, 0 < alpha < 1, "
                             "0 < degraded_share <= lost_share <= 1, min_samples >= 1, "
                             "local_field_tau_s > 0, local_field_spread_s > 0, "
                             "local_field_band_sigma >= 0")


@dataclass(frozen=True)
class RowHealth:
    """Output of :func:`row_health`: per-row verdict, σ inflation factor, window statistics."""

    health: np.ndarray  # (N,) object array of Health values
    sigma_inflation: np.ndarray  # (N,) ≥ 1
    window_nis: np.ndarray  # (N,) mean clipped NIS of taken updates over the window (NaN: none)
    window_gated_share: np.ndarray  # (N,)

    def counts(self) -> dict[str, int]:
        return {h.value: int(np.sum(self.health == h.value)) for h in Health}


def row_health(
    time_s: np.ndarray, nis: np.ndarray, gated: np.ndarray, warmup: np.ndarray,
    gate: float, config: RowHealthConfig | None = None, dof: int = 3,
) -> RowHealth:
    """Causal per-row health from the trailing window of innovations (see
    :class:`RowHealthConfig`).

    Parameters
    ----------
    time_s : ndarray (N,)
        Increasing times, s.
    nis : ndarray (N,)
        NIS per row (NaN where no measurement reached the update).
    gated : ndarray (N,) bool
        Update rejected (by the gate, or no measurement).
    warmup : ndarray (N,) bool
        Rows of the start window.
    gate : float
        NIS gate (clip level).
    """
    cfg = config or RowHealthConfig()
    t = np.asarray(time_s, float)
    nis = np.asarray(nis, float)
    gated = np.asarray(gated, bool)
    measured = np.isfinite(nis)
    taken = measured & ~gated
    rejected = measured & gated
    clipped = np.where(taken, np.minimum(nis, gate if np.isfinite(gate) else np.inf), 0.0)
    c_nis = np.r_[0.0, np.cumsum(clipped)]
    c_taken = np.r_[0, np.cumsum(taken)]
    c_meas = np.r_[0, np.cumsum(measured)]
    c_rej = np.r_[0, np.cumsum(rejected)]
    start = np.searchsorted(t, t - cfg.window_s, side="right")
    end = np.arange(1, t.size + 1)
    n_taken = c_taken[end] - c_taken[start]
    n_meas = c_meas[end] - c_meas[start]
    n_rej = c_rej[end] - c_rej[start]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_nis = np.where(n_taken > 0, (c_nis[end] - c_nis[start]) / np.maximum(n_taken, 1),
                            np.nan)
        share = np.where(n_meas > 0, n_rej / np.maximum(n_meas, 1), 1.0)
    k = np.maximum(n_taken, 1)
    bound = chi2.ppf(1.0 - cfg.alpha, dof * k) / k
    high = (n_taken >= cfg.min_samples) & (mean_nis > bound)
    inflation = np.where(high, np.sqrt(np.maximum(mean_nis / dof, 1.0)), 1.0)
    health = np.full(t.size, Health.OK.value, dtype=object)
    degraded = high | (share > cfg.degraded_share) | np.asarray(warmup, bool)
    warm = np.asarray(warmup, bool)
    # inside the start window the plain EKF converges (gating many updates is expected there):
    # at worst degraded, unless no measurement arrives at all
    lost = (((share > cfg.lost_share) | (n_taken == 0)) & ~warm) | (n_meas == 0)
    health[degraded] = Health.DEGRADED.value
    health[lost] = Health.LOST.value
    return RowHealth(health, inflation, mean_nis, share)


def _ema(t: np.ndarray, x: np.ndarray, tau_s: float) -> np.ndarray:
    """Causal exponential average of ``x`` over time ``t`` (per-sample factor
    ``1 − exp(−Δt/τ)``; NaN samples hold the last value, NaN before the first finite one)."""
    out = np.full(x.shape, np.nan)
    v = math.nan
    last = 0.0
    for i in range(x.size):
        if np.isfinite(x[i]):
            v = x[i] if not np.isfinite(v) else v + (1.0 - math.exp(-(t[i] - last) / tau_s)) * (
                x[i] - v)
            last = t[i]
        out[i] = v
    return out


def local_field_sigma_deg(frame: Any, mag_nT: np.ndarray,
                          config: RowHealthConfig | None = None) -> np.ndarray:
    """σ of a local turn of magnetic north, deg (N,), from the modulus of the compensated field.

    Per row, the measurement ``mag_nT`` (N, 3) is compensated with the row's own coefficients
    (the frame's ``a … k``, ``P_nT … R_nT``) and its modulus compared with the row's
    ``field_nT``; that departure, averaged over ``local_field_tau_s``, is compared with its mean
    over all rows so far (the absolute level is the inseparable common scale of T and the
    coefficients).  What exceeds ``local_field_band_sigma`` σ of that average (the raw
    departure's running spread over ``local_field_spread_s``, scaled to the average and to the
    mean) is a field the model lacks at this place: a disturbance of ``δ`` nT can turn the
    horizontal field by ``δ / H`` rad, which is returned (deg).  Causal: rows up to each row.

    Why (measured 2026-12-25 on BROAD): where the sensor rests between motions the compensated
    modulus is 250–940 nT lower than in motion at the same attitude (trials 01, 03, 05, 07),
    the heading there sits 0.6–1.8° from its value in motion, and the filter, which holds the
    field modulus on a slow walk, claims 0.5–0.9°.  In simulated flight the field state follows
    the anomaly and the departure stays inside the band.
    """
    cfg = config or RowHealthConfig()
    t = frame["time_s"].to_numpy(float)
    coef = frame[list(COEFF_COLUMNS)].to_numpy(float)  # a … k, P_nT, Q_nT, R_nT
    A = coef[:, :9].reshape(-1, 3, 3)
    p = coef[:, 9:]
    T = frame["field_nT"].to_numpy(float)
    H = T * np.cos(np.radians(frame["inclination_deg"].to_numpy(float)))
    m = np.asarray(mag_nT, float)
    ok = (np.all(np.isfinite(m), axis=1) & np.all(np.isfinite(p), axis=1) & np.isfinite(T)
          & np.all(np.isfinite(A), axis=(1, 2)))
    dB = np.full(t.size, np.nan)
    if ok.any():
        c = np.linalg.solve(np.eye(3)[None] + A[ok], (m[ok] - p[ok])[..., None])[..., 0]
        dB[ok] = np.linalg.norm(c, axis=1) - T[ok]
    avg = _ema(t, dB, cfg.local_field_tau_s)
    spread2 = _ema(t, (dB - avg) ** 2, cfg.local_field_spread_s)
    n = np.cumsum(np.isfinite(dB))
    mean = np.cumsum(np.where(np.isfinite(dB), dB, 0.0)) / np.maximum(n, 1)
    # the sampling interval from the first positive one (causal, as the attitude smoother's)
    steps = np.diff(t)
    pos = steps[np.isfinite(steps) & (steps > 0)]
    dt = float(pos[0]) if pos.size else 1.0
    band = cfg.local_field_band_sigma * np.sqrt(
        spread2 * (dt / (2.0 * cfg.local_field_tau_s) + 1.0 / np.maximum(n, 1)))
    excess = np.maximum(np.abs(avg - mean) - band, 0.0)
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(np.degrees(excess / H), nan=0.0)
