"""Compact Kalman core: Joseph-form update with Cholesky of the innovation covariance, gating.

Pure maths, no policy: one predict + update (:func:`ekf_step_ws`) that reports what it computed
(NIS, log-likelihood, gate decision; innovation, ``H``, ``H P⁻``, gain, ``S`` and its Cholesky
factor stay in the caller's workspaces).  The policies that drive it (gating recovery, forced
updates, anchoring) live in :mod:`.stepper` and :mod:`.engine`.

Written by hand (rather than using filterpy) because the filter runs in a compiled loop over
tens of thousands of samples and thousands of Monte Carlo runs, and it exploits the structure
``Φ ≈ I`` and ``m = 3``; the maths is small and tested against a dense reference.
"""

from __future__ import annotations

import numpy as np

from ._jit import jit, jit_inline
from .layout import HEADING
from .models import measurement_model, predict_state, wrap_pi

__all__ = [
    "joseph_update",
    "joseph_update_ws",
    "linearize",
    "ekf_step",
    "ekf_step_ws",
    "make_workspace",
    "MODE_EKF",
    "MODE_ANCHORED",
    "MODE_COVARIANCE",
]

_LOG_2PI = 1.8378770664093453  # log(2π)

#: Linearization modes of :func:`ekf_step`.
MODE_EKF = 0  # Jacobian at the current estimate (the paper's EKF)
MODE_ANCHORED = 1  # Jacobian of the parameter blocks at a fixed anchor (first-estimate Jacobians)
MODE_COVARIANCE = 2  # mean held (it is the anchor), covariance updated with Jacobians at the mean


@jit
def joseph_update(
    x: np.ndarray,
    P: np.ndarray,
    nu: np.ndarray,
    H: np.ndarray,
    R: np.ndarray,
    gate: float,
    update_mean: bool = True,
) -> tuple[float, bool, float]:
    """Kalman update in place (see :func:`joseph_update_ws`); allocates its own workspace."""
    ws = np.zeros((nu.shape[0], 4 * x.shape[0] + 2 * nu.shape[0] + 2))
    return joseph_update_ws(x, P, nu, H, R, gate, update_mean, ws)


@jit
def joseph_update_ws(
    x: np.ndarray,
    P: np.ndarray,
    nu: np.ndarray,
    H: np.ndarray,
    R: np.ndarray,
    gate: float,
    update_mean: bool,
    ws: np.ndarray,
) -> tuple[float, bool, float]:
    """Kalman update in place, Joseph form ``P ← (I−KH) P (I−KH)ᵀ + K R Kᵀ``.

    Parameters
    ----------
    x : ndarray (n,)
    P : ndarray (n, n)
    nu : ndarray (m,)
        Innovation ``z − h(x)``.
    H : ndarray (m, n)
    R : ndarray (m, m)
    gate : float
        Reject the update when the NIS exceeds this (``inf`` disables gating).
    update_mean : bool
        False updates the covariance only (the mean is a fixed linearization point).
    ws : ndarray (m, 4n + 2m + 2)
        Workspace (no allocation in the loop).  After the call it holds the update record:
        ``ws[:, 0:n]`` = ``H P⁻`` (prior), ``ws[:, n:2n]`` = ``Kᵀ`` (only when the update was
        taken), ``ws[:, 4n:4n+m]`` = ``S``, ``ws[:, 4n+m:4n+2m]`` = its lower Cholesky factor
        (see :data:`WS_HP` and neighbours).

    Returns
    -------
    nis : float
        Normalized innovation squared ``νᵀ S⁻¹ ν`` (``nan`` if ``S`` is not positive definite).
    gated : bool
        True when the update was rejected (by the gate or a non-PD ``S``).
    loglik : float
        Gaussian log-likelihood of the innovation, ``−½(νᵀS⁻¹ν + log det S + m log 2π)``,
        whether or not the gate rejected it (``nan`` if ``S`` is not positive definite).
    """
    n = x.shape[0]
    m = nu.shape[0]
    # explicit loops: for these sizes numba's BLAS calls cost more than the arithmetic
    HP = ws[:, 0:n]
    Kt = ws[:, n : 2 * n]
    A1Ht_t = ws[:, 2 * n : 3 * n]
    KR_t = ws[:, 3 * n : 4 * n]
    S = ws[:, 4 * n : 4 * n + m]
    L = ws[:, 4 * n + m : 4 * n + 2 * m]
    y = ws[:, 4 * n + 2 * m]
    tmp = ws[:, 4 * n + 2 * m + 1]
    # H of the Poisson model is sparse (7 of 15 entries per row): visit the non-zeros only
    for i in range(m):
        for j in range(n):
            HP[i, j] = 0.0
        for k in range(n):
            hik = H[i, k]
            if hik != 0.0:
                for j in range(n):
                    HP[i, j] += hik * P[k, j]
    for i in range(m):
        for j in range(i + 1):
            acc = 0.5 * (R[i, j] + R[j, i])
            for k in range(n):
                hjk = H[j, k]
                if hjk != 0.0:
                    acc += HP[i, k] * hjk
            S[i, j] = acc
            S[j, i] = acc
    # Cholesky S = L Lᵀ (m is tiny: explicit loop, fails cleanly when not PD)
    for i in range(m):
        for j in range(m):
            L[i, j] = 0.0
    for i in range(m):
        for j in range(i + 1):
            acc = S[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if acc <= 0.0:
                    return np.nan, True, np.nan
                L[i, i] = np.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    # whitened innovation y = L⁻¹ ν
    for i in range(m):
        acc = nu[i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
    nis = 0.0
    logdet = 0.0
    for i in range(m):
        nis += y[i] * y[i]
        logdet += 2.0 * np.log(L[i, i])
    loglik = -0.5 * (nis + logdet + m * _LOG_2PI)
    if nis > gate:
        return nis, True, loglik
    # K = P Hᵀ S⁻¹ = (HP)ᵀ L⁻ᵀ L⁻¹, built as K (n, m) row by row
    for c in range(n):
        for i in range(m):
            acc = HP[i, c]
            for k in range(i):
                acc -= L[i, k] * tmp[k]
            tmp[i] = acc / L[i, i]
        for i in range(m - 1, -1, -1):
            acc = tmp[i]
            for k in range(i + 1, m):
                acc -= L[k, i] * Kt[k, c]
            Kt[i, c] = acc / L[i, i]
    if update_mean:
        for i in range(n):
            acc = 0.0
            for k in range(m):
                acc += Kt[k, i] * nu[k]
            x[i] += acc
    # Joseph form with the structure of (I − KH): A1 = (I−KH)P = P − K·HP,
    # P' = A1 − (A1 Hᵀ) Kᵀ + K R Kᵀ, where A1 Hᵀ = (HP)ᵀ − K·S (S = HPHᵀ + R, symmetric)
    # and K R Kᵀ uses KR = K·R.
    for i in range(n):
        for k in range(m):
            acc = HP[k, i]
            acc2 = 0.0
            for l in range(m):
                acc -= Kt[l, i] * (S[l, k] - 0.5 * (R[l, k] + R[k, l]))
                acc2 += Kt[l, i] * R[l, k]
            # store A1Hᵀ − K R: the two terms of P' that multiply Kᵀ
            A1Ht_t[k, i] = acc - acc2
            KR_t[k, i] = acc2
    # lower triangle, mirrored (the Joseph product is symmetric; this also symmetrizes)
    for i in range(n):
        for j in range(i + 1):
            acc = P[i, j]
            for k in range(m):
                acc -= Kt[k, i] * HP[k, j] + A1Ht_t[k, i] * Kt[k, j]
            P[i, j] = acc
            P[j, i] = acc
    return nis, False, loglik


@jit
def _project_out_heading_rotation(H: np.ndarray, x: np.ndarray, pitch: float, roll: float) -> None:
    """Remove from ``H`` the direction that steady flight cannot observe (observability constraint).

    With a constant attitude ``B = R_x(γ) R_y(ϑ)`` a rotation ``δ`` of the heading is absorbed
    exactly by ``(I + A) → (I + A) B R_z(−δ) Bᵀ``, i.e. the state direction
    ``N = [δψ = 1, δA = −(I + A) B G Bᵀ]`` with ``G = dR_z/dψ`` at 0.  While the attitude is
    steady, ``H ← H − (H N)(NᵀN)⁻¹Nᵀ`` so the filter takes no information along ``N``: noise on
    the attitude reference would otherwise create it (false observability).
    """
    n = H.shape[1]
    ct, st = np.cos(pitch), np.sin(pitch)
    cg, sg = np.cos(roll), np.sin(roll)
    # B = R_x(γ) R_y(ϑ)
    B = np.empty((3, 3))
    B[0, 0], B[0, 1], B[0, 2] = ct, 0.0, -st
    B[1, 0], B[1, 1], B[1, 2] = sg * st, cg, sg * ct
    B[2, 0], B[2, 1], B[2, 2] = cg * st, -sg, cg * ct
    # Gb = B G Bᵀ with G = [[0, 1, 0], [-1, 0, 0], [0, 0, 0]]:  Gb_ij = B_i0 B_j1 − B_i1 B_j0
    N = np.zeros(n)
    N[HEADING] = 1.0
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                soft_ik = (1.0 if i == k else 0.0) + x[3 + 3 * i + k]
                gkj = B[k, 0] * B[j, 1] - B[k, 1] * B[j, 0]
                acc += soft_ik * gkj
            N[3 + 3 * i + j] = -acc
    nn = 0.0
    for j in range(n):
        nn += N[j] * N[j]
    for i in range(H.shape[0]):
        hn = 0.0
        for j in range(n):
            hn += H[i, j] * N[j]
        for j in range(n):
            H[i, j] -= hn * N[j] / nn


@jit_inline
def linearize(
    x: np.ndarray,
    x_lin: np.ndarray,
    pitch: float,
    roll: float,
    att_jac: np.ndarray,
    rates: np.ndarray,
    mag_var: float,
    att_var: np.ndarray,
    extra_R: np.ndarray,
    bias_idx: int,
    lag_idx: int,
    mode: int,
    h: np.ndarray,
    H: np.ndarray,
    J: np.ndarray,
    R: np.ndarray,
    h_lin: np.ndarray,
) -> None:
    """Predicted measurement ``h`` (at ``x``), Jacobian ``H`` and noise ``R`` of one update.

    ``H`` is taken at ``x`` (``MODE_EKF``), at the anchor ``x_lin`` with the current heading
    and the smoothed attitude ``att_jac`` (``MODE_ANCHORED``; sets ``x_lin``'s heading), or at
    ``x`` with the smoothed attitude (``MODE_COVARIANCE``); in steady flight the unobservable
    heading-rotation direction is projected out (``att_jac`` of 5 entries).  ``R`` is
    ``extra_R`` + fluxgate variance + attitude noise mapped through ``∂h/∂(ϑ, γ)``.
    ``h_lin`` (3,) is scratch.
    """
    measurement_model(x, pitch, roll, rates[0], rates[1], rates[2], bias_idx, lag_idx, h, H, J)
    if mode == MODE_ANCHORED:
        x_lin[HEADING] = x[HEADING]
        measurement_model(x_lin, att_jac[0], att_jac[1], rates[0], rates[1], rates[2], bias_idx,
                          lag_idx, h_lin, H, J)
    elif mode == MODE_COVARIANCE:
        measurement_model(x, att_jac[0], att_jac[1], rates[0], rates[1], rates[2], bias_idx,
                          lag_idx, h_lin, H, J)
    if mode != MODE_EKF and att_jac.shape[0] >= 5 and att_jac[4] > 0.5:
        _project_out_heading_rotation(H, x_lin if mode == MODE_ANCHORED else x,
                                      att_jac[2], att_jac[3])
    for i in range(3):
        for j in range(3):
            R[i, j] = extra_R[i, j]
    for i in range(3):
        R[i, i] += mag_var
        for j in range(3):
            R[i, j] += J[i, 0] * J[j, 0] * att_var[0] + J[i, 1] * J[j, 1] * att_var[1]


@jit
def ekf_step(
    x: np.ndarray,
    P: np.ndarray,
    x_lin: np.ndarray,
    z: np.ndarray,
    pitch: float,
    roll: float,
    att_jac: np.ndarray,
    rates: np.ndarray,
    dt: float,
    increments: np.ndarray,
    q_rate: np.ndarray,
    mag_var: float,
    att_var: np.ndarray,
    extra_R: np.ndarray,
    bias_idx: int,
    lag_idx: int,
    gate: float,
    mode: int,
) -> tuple[float, bool, float]:
    """One predict + update (see :func:`ekf_step_ws`); allocates its own workspace."""
    ws, wj = make_workspace(x.shape[0])
    return ekf_step_ws(x, P, x_lin, z, pitch, roll, att_jac, rates, dt, increments, q_rate,
                       mag_var, att_var, extra_R, bias_idx, lag_idx, gate, mode, ws, wj)


#: Column offsets of the update record in the workspaces of :func:`ekf_step_ws` for an
#: n-state filter: ``ws[:, 0:n]`` = H, ``ws[:, n + WS_H_NU]`` = innovation ν (both in ``ws``);
#: ``wj[:, 0:n]`` = H P⁻, ``wj[:, n:2n]`` = Kᵀ, ``wj[:, 4n:4n+3]`` = S,
#: ``wj[:, 4n+3:4n+6]`` = chol(S) (in ``wj``).
WS_H_NU = 6


@jit
def make_workspace(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Workspaces of :func:`ekf_step_ws` for an n-state filter."""
    return np.zeros((3, n + 8)), np.zeros((3, 4 * n + 8))


@jit
def ekf_step_ws(
    x: np.ndarray,
    P: np.ndarray,
    x_lin: np.ndarray,
    z: np.ndarray,
    pitch: float,
    roll: float,
    att_jac: np.ndarray,
    rates: np.ndarray,
    dt: float,
    increments: np.ndarray,
    q_rate: np.ndarray,
    mag_var: float,
    att_var: np.ndarray,
    extra_R: np.ndarray,
    bias_idx: int,
    lag_idx: int,
    gate: float,
    mode: int,
    ws: np.ndarray,
    wj: np.ndarray,
) -> tuple[float, bool, float]:
    """One predict + update of the heading filter, in place (no policy: see ``engine``).

    Parameters
    ----------
    x, P : ndarray (n,), (n, n)
        Estimate and covariance (updated in place).
    x_lin : ndarray (n,)
        Linearization anchor (``MODE_ANCHORED``); propagated with the same known increments.
    z : ndarray (3,)
        Magnetometer, body axes, nT.  Any NaN skips the update (prediction only).
    pitch, roll : float
        Attitude reference, rad (used in the predicted measurement).
    att_jac : ndarray (2,) or (5,)
        Pitch and roll at which the anchored Jacobian is evaluated (a smoothed attitude, so the
        reference's white noise does not create information in unobservable directions);
        optionally followed by a slow reference pitch, roll and a steady-flight flag (> 0.5:
        project out the heading-rotation direction, see :func:`_project_out_heading_rotation`).
    rates : ndarray (3,)
        Heading-rate input and pitch, roll rates, rad/s (interval means).
    dt : float
        Interval, s.  ``dt = 0`` skips the prediction (first sample).
    increments : ndarray (3,)
        Known increments of heading (−ΔD), inclination (rad) and field (nT) over the interval.
    q_rate : ndarray (n,)
        Random-walk intensities, unit²/s.
    mag_var : float
        Fluxgate white-noise variance, nT².
    att_var : ndarray (2,)
        Pitch and roll reference noise variances, rad²; mapped into R through ∂h/∂(ϑ, γ).
    extra_R : ndarray (3, 3)
        Further measurement covariance (interference), nT².
    bias_idx, lag_idx : int
        Optional state positions (−1 when absent).
    gate : float
        NIS gate.
    mode : int
        ``MODE_EKF``, ``MODE_ANCHORED`` or ``MODE_COVARIANCE``.
    ws, wj : ndarray
        Workspaces from :func:`make_workspace`; afterwards they hold the update record
        (:data:`WS_H_NU`), valid when a measurement was used.

    Returns
    -------
    nis, gated, loglik : float, bool, float
        ``nan, True, nan`` when there was no measurement.
    """
    n = x.shape[0]
    if dt > 0.0:
        predict_state(x, P, q_rate, dt, rates[0], increments[0], increments[1], increments[2],
                      bias_idx)
        if mode == MODE_ANCHORED:
            x_lin[1] += increments[1]
            x_lin[2] += increments[2]
    for i in range(3):
        if not np.isfinite(z[i]):
            return np.nan, True, np.nan
    H = ws[:, 0:n]
    J = ws[:, n : n + 2]
    R = ws[:, n + 2 : n + 5]
    h = ws[:, n + 5]
    nu = ws[:, n + WS_H_NU]
    h_lin = ws[:, n + 7]
    linearize(x, x_lin, pitch, roll, att_jac, rates, mag_var, att_var, extra_R, bias_idx,
              lag_idx, mode, h, H, J, R, h_lin)
    for i in range(3):
        nu[i] = z[i] - h[i]
    nis, gated, loglik = joseph_update_ws(x, P, nu, H, R, gate, mode != MODE_COVARIANCE, wj)
    x[HEADING] = wrap_pi(x[HEADING])
    return nis, gated, loglik
