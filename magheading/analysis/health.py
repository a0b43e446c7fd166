"""Filter health statistics: the windowed NIS run test and covariance checks.

Used by the robust pipeline (:mod:`magheading.pipeline`) after each segment.  Divergence: a run
test on the NIS — means of the gate-clipped NIS over windows of ``nis_window_s`` outside the
start window; ``consecutive_windows`` consecutive windows above the upper bound
``max(χ²_{1−α}(m·n)/n, nis_limit_factor·m)`` (m = 3 measurement dimensions, n samples), or in
which more than ``max_gated_share`` of the measurements were rejected by the gate, declare
divergence.  (The gate share matters: a filter that forces updates after a run of gated ones can
pull its NIS back down by bending the heading while the model no longer fits.)  The test is causal: the declaration is made at the last sample of the confirming
window, when the data that prove it have arrived.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

__all__ = ["HealthConfig", "Divergence", "nis_run_test", "covariance_healthy"]


@dataclass(frozen=True)
class HealthConfig:
    """Divergence detection and recovery of :func:`magheading.pipeline.estimate_robust`."""

    nis_window_s: float = 10.0
    nis_alpha: float = 1e-3
    nis_limit_factor: float = 6.0
    consecutive_windows: int = 2
    max_restarts: int = 5
    restart_heading_sigma_deg: float = 5.0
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
