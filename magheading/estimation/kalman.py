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
from .models import jit_kernel, measurement_model, predict_state, wrap_pi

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
    "MODE_FIRST_ESTIMATE",
    "is_anchored",
]

_LOG_2PI = 1.8378770664093453  # log(2π)

#: Linearization modes of :func:`ekf_step`.
MODE_EKF = 0  # Jacobian at the current estimate (the paper's EKF)
MODE_ANCHORED = 1  # Jacobian of the parameter blocks at a fixed anchor (first-estimate Jacobians)
MODE_COVARIANCE = 2  # mean held (it is the anchor), covariance updated with Jacobians at the mean
#: Anchored, and in steady flight the anchor keeps its own heading (see :func:`linearize`)
MODE_FIRST_ESTIMATE = 3


@jit_inline
def is_anchored(mode: int) -> bool:
    """Whether ``mode`` linearizes at the anchor ``x_lin`` (``MODE_ANCHORED`` and
    ``MODE_FIRST_ESTIMATE``)."""
    return mode == MODE_ANCHORED or mode == MODE_FIRST_ESTIMATE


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


@jit_kernel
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
        taken), ``ws[:, 4n:4n+m]`` = ``S``, ``ws[:, 4n+m:4n+2m]`` = its lower Cholesky factor;
        the other columns are scratch.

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
    # Explicit loops (for these sizes a BLAS call costs more than the arithmetic).  The
    # workspace is indexed directly, with column offsets, rather than through slices: a
    # column slice of a 2-D array has run-time strides, which keeps the compiler from
    # vectorizing.  Inner loops run along rows (over the n states); every element still gets
    # the same operations in the same order as in an element-by-element loop, so the results
    # are bit-identical to that simpler form.
    o_k = n  # Kᵀ (m, n)
    o_d = 2 * n  # D = (HP)ᵀ − K S, stored transposed (m, n)
    o_t = 3 * n  # scratch (m, n): L⁻¹ HP, then K R (transposed)
    o_s = 4 * n  # S (m, m)
    o_l = 4 * n + m  # chol(S), lower (m, m)
    o_y = 4 * n + 2 * m  # whitened innovation (m,)
    _innovation_covariance(P, H, R, ws)
    if m == 3:
        return _update_3(x, P, nu, R, gate, update_mean, ws)
    # Cholesky S = L Lᵀ (m is tiny: explicit loop, fails cleanly when not PD)
    for i in range(m):
        for j in range(m):
            ws[i, o_l + j] = 0.0
    for i in range(m):
        for j in range(i + 1):
            acc = ws[i, o_s + j]
            for k in range(j):
                acc -= ws[i, o_l + k] * ws[j, o_l + k]
            if i == j:
                if acc <= 0.0:
                    return np.nan, True, np.nan
                ws[i, o_l + i] = np.sqrt(acc)
            else:
                ws[i, o_l + j] = acc / ws[j, o_l + j]
    # whitened innovation y = L⁻¹ ν
    nis = 0.0
    logdet = 0.0
    for i in range(m):
        acc = nu[i]
        for k in range(i):
            acc -= ws[i, o_l + k] * ws[k, o_y]
        ws[i, o_y] = acc / ws[i, o_l + i]
    for i in range(m):
        nis += ws[i, o_y] * ws[i, o_y]
        logdet += 2.0 * np.log(ws[i, o_l + i])
    loglik = -0.5 * (nis + logdet + m * _LOG_2PI)
    if nis > gate:
        return nis, True, loglik
    # Kᵀ = L⁻ᵀ L⁻¹ HP: forward substitution for all n columns at once (into the scratch
    # block), then backward substitution into Kᵀ
    for i in range(m):
        for c in range(n):
            ws[i, o_t + c] = ws[i, c]
        for k in range(i):
            lik = ws[i, o_l + k]
            for c in range(n):
                ws[i, o_t + c] -= lik * ws[k, o_t + c]
        lii = ws[i, o_l + i]
        for c in range(n):
            ws[i, o_t + c] = ws[i, o_t + c] / lii
    for i in range(m - 1, -1, -1):
        for c in range(n):
            ws[i, o_k + c] = ws[i, o_t + c]
        for k in range(i + 1, m):
            lki = ws[k, o_l + i]
            for c in range(n):
                ws[i, o_k + c] -= lki * ws[k, o_k + c]
        lii = ws[i, o_l + i]
        for c in range(n):
            ws[i, o_k + c] = ws[i, o_k + c] / lii
    if update_mean:
        for i in range(n):
            acc = 0.0
            for k in range(m):
                acc += ws[k, o_k + i] * nu[k]
            x[i] += acc
    # Joseph form with the structure of (I − KH): A1 = (I−KH)P = P − K·HP,
    # P' = A1 − (A1 Hᵀ) Kᵀ + K R Kᵀ, where A1 Hᵀ = (HP)ᵀ − K·(S − R) (S = HPHᵀ + R), so
    # P' = P − K·HP − D Kᵀ with D = A1 Hᵀ − K R = (HP)ᵀ − K S (stored transposed, as the
    # rows of the D block; K R goes to the scratch block)
    for k in range(m):
        for i in range(n):
            ws[k, o_d + i] = ws[k, i]
            ws[k, o_t + i] = 0.0
        for l in range(m):
            s_lk = ws[l, o_s + k] - 0.5 * (R[l, k] + R[k, l])
            r_lk = R[l, k]
            for i in range(n):
                kli = ws[l, o_k + i]
                ws[k, o_d + i] -= kli * s_lk
                ws[k, o_t + i] += kli * r_lk
        for i in range(n):
            ws[k, o_d + i] = ws[k, o_d + i] - ws[k, o_t + i]
    # lower triangle, row by row, then mirrored (the Joseph product is symmetric; this also
    # symmetrizes)
    for i in range(n):
        for k in range(m):
            ki = ws[k, o_k + i]
            di = ws[k, o_d + i]
            for j in range(i + 1):
                P[i, j] -= ki * ws[k, j] + di * ws[k, o_k + j]
    for i in range(n):
        for j in range(i):
            P[j, i] = P[i, j]
    return nis, False, loglik


@jit_inline
def _innovation_covariance(P: np.ndarray, H: np.ndarray, R: np.ndarray, ws: np.ndarray) -> None:
    """``H P`` into ``ws[:, 0:n]`` and ``S = H P Hᵀ + (R + Rᵀ)/2`` into ``ws[:, 4n:4n+m]``."""
    n = P.shape[0]
    m = H.shape[0]
    o_s = 4 * n
    # H of the Poisson model is sparse (7 of 15 entries per row), so
    # only the non-zero entries contribute
    for i in range(m):
        for j in range(n):
            ws[i, j] = 0.0
        for k in range(n):
            hik = H[i, k]
            if hik != 0.0:
                for j in range(n):
                    ws[i, j] += hik * P[k, j]
    for i in range(m):
        for j in range(i + 1):
            acc = 0.5 * (R[i, j] + R[j, i])
            for k in range(n):
                hjk = H[j, k]
                if hjk != 0.0:
                    acc += ws[i, k] * hjk
            ws[i, o_s + j] = acc
            ws[j, o_s + i] = acc


@jit_inline
def _update_3(
    x: np.ndarray,
    P: np.ndarray,
    nu: np.ndarray,
    R: np.ndarray,
    gate: float,
    update_mean: bool,
    ws: np.ndarray,
) -> tuple[float, bool, float]:
    """The rest of :func:`joseph_update_ws` for ``m = 3``, with ``H P`` and ``S`` in ``ws``.

    The general loops written out for three measurements: the small factors (``L``, the
    whitened innovation, the coefficients of ``D``) are scalars and each loop over the states
    does all three rows at once.  Every element is computed with the same operations in the
    same order as in the general loops, so both give bit-identical results.
    """
    n = x.shape[0]
    o_k = n
    o_d = 2 * n
    o_s = 4 * n
    o_l = 4 * n + 3
    o_y = 4 * n + 6
    s00 = ws[0, o_s]
    s10 = ws[1, o_s]
    s11 = ws[1, o_s + 1]
    s20 = ws[2, o_s]
    s21 = ws[2, o_s + 1]
    s22 = ws[2, o_s + 2]
    for i in range(3):
        for j in range(3):
            ws[i, o_l + j] = 0.0
    # Cholesky S = L Lᵀ
    if s00 <= 0.0:
        return np.nan, True, np.nan
    l00 = np.sqrt(s00)
    ws[0, o_l] = l00
    l10 = s10 / l00
    ws[1, o_l] = l10
    acc = s11 - l10 * l10
    if acc <= 0.0:
        return np.nan, True, np.nan
    l11 = np.sqrt(acc)
    ws[1, o_l + 1] = l11
    l20 = s20 / l00
    ws[2, o_l] = l20
    l21 = (s21 - l20 * l10) / l11
    ws[2, o_l + 1] = l21
    acc = s22 - l20 * l20 - l21 * l21
    if acc <= 0.0:
        return np.nan, True, np.nan
    l22 = np.sqrt(acc)
    ws[2, o_l + 2] = l22
    # whitened innovation y = L⁻¹ ν
    y0 = nu[0] / l00
    y1 = (nu[1] - l10 * y0) / l11
    y2 = (nu[2] - l20 * y0 - l21 * y1) / l22
    ws[0, o_y] = y0
    ws[1, o_y] = y1
    ws[2, o_y] = y2
    nis = y0 * y0 + y1 * y1 + y2 * y2
    logdet = 2.0 * np.log(l00) + 2.0 * np.log(l11) + 2.0 * np.log(l22)
    loglik = -0.5 * (nis + logdet + 3 * _LOG_2PI)
    if nis > gate:
        return nis, True, loglik
    # Kᵀ = L⁻ᵀ L⁻¹ HP, column by column (forward then backward substitution)
    for c in range(n):
        t0 = ws[0, c] / l00
        t1 = (ws[1, c] - l10 * t0) / l11
        t2 = (ws[2, c] - l20 * t0 - l21 * t1) / l22
        k2 = t2 / l22
        k1 = (t1 - l21 * k2) / l11
        k0 = (t0 - l10 * k1 - l20 * k2) / l00
        ws[0, o_k + c] = k0
        ws[1, o_k + c] = k1
        ws[2, o_k + c] = k2
    nu0 = nu[0]
    nu1 = nu[1]
    nu2 = nu[2]
    if update_mean:
        for i in range(n):
            x[i] += ws[0, o_k + i] * nu0 + ws[1, o_k + i] * nu1 + ws[2, o_k + i] * nu2
    # D = (HP)ᵀ − K S rows (see the general loops): coefficients S − R and R
    r00 = R[0, 0]
    r01 = R[0, 1]
    r02 = R[0, 2]
    r10 = R[1, 0]
    r11 = R[1, 1]
    r12 = R[1, 2]
    r20 = R[2, 0]
    r21 = R[2, 1]
    r22 = R[2, 2]
    c00 = ws[0, o_s] - 0.5 * (r00 + r00)
    c01 = ws[0, o_s + 1] - 0.5 * (r01 + r10)
    c02 = ws[0, o_s + 2] - 0.5 * (r02 + r20)
    c10 = ws[1, o_s] - 0.5 * (r10 + r01)
    c11 = ws[1, o_s + 1] - 0.5 * (r11 + r11)
    c12 = ws[1, o_s + 2] - 0.5 * (r12 + r21)
    c20 = ws[2, o_s] - 0.5 * (r20 + r02)
    c21 = ws[2, o_s + 1] - 0.5 * (r21 + r12)
    c22 = ws[2, o_s + 2] - 0.5 * (r22 + r22)
    for i in range(n):
        k0 = ws[0, o_k + i]
        k1 = ws[1, o_k + i]
        k2 = ws[2, o_k + i]
        ws[0, o_d + i] = ((ws[0, i] - k0 * c00 - k1 * c10 - k2 * c20)
                          - (k0 * r00 + k1 * r10 + k2 * r20))
        ws[1, o_d + i] = ((ws[1, i] - k0 * c01 - k1 * c11 - k2 * c21)
                          - (k0 * r01 + k1 * r11 + k2 * r21))
        ws[2, o_d + i] = ((ws[2, i] - k0 * c02 - k1 * c12 - k2 * c22)
                          - (k0 * r02 + k1 * r12 + k2 * r22))
    # P' = P − K·HP − D Kᵀ on the lower triangle, then mirrored
    for i in range(n):
        a0 = ws[0, o_k + i]
        a1 = ws[1, o_k + i]
        a2 = ws[2, o_k + i]
        e0 = ws[0, o_d + i]
        e1 = ws[1, o_d + i]
        e2 = ws[2, o_d + i]
        for j in range(i + 1):
            P[i, j] = (P[i, j] - (a0 * ws[0, j] + e0 * ws[0, o_k + j])
                       - (a1 * ws[1, j] + e1 * ws[1, o_k + j])
                       - (a2 * ws[2, j] + e2 * ws[2, o_k + j]))
    for i in range(n):
        for j in range(i):
            P[j, i] = P[i, j]
    return nis, False, loglik


@jit_kernel
def _rotation_row(x: np.ndarray, i: int, g: tuple) -> tuple[float, float, float]:
    """Row ``i`` of ``−(I + A) Gb`` (``g`` = Gb row-major, ``A`` = coefficients in ``x[3:12]``)."""
    s0 = (1.0 if i == 0 else 0.0) + x[3 + 3 * i]
    s1 = (1.0 if i == 1 else 0.0) + x[4 + 3 * i]
    s2 = (1.0 if i == 2 else 0.0) + x[5 + 3 * i]
    return (-(s0 * g[0] + s1 * g[3] + s2 * g[6]),
            -(s0 * g[1] + s1 * g[4] + s2 * g[7]),
            -(s0 * g[2] + s1 * g[5] + s2 * g[8]))


@jit_kernel
def _project_out_heading_rotation(H: np.ndarray, x: np.ndarray, pitch: float, roll: float) -> None:
    """Remove from ``H`` the direction that steady flight cannot observe (observability constraint).

    With a constant attitude ``B = R_x(γ) R_y(ϑ)`` a rotation ``δ`` of the heading is absorbed
    exactly by ``(I + A) → (I + A) B R_z(−δ) Bᵀ``, i.e. the state direction
    ``N = [δψ = 1, δA = −(I + A) B G Bᵀ]`` with ``G = dR_z/dψ`` at 0.  While the attitude is
    steady, ``H ← H − (H N)(NᵀN)⁻¹Nᵀ`` so the filter takes no information along ``N``: noise on
    the attitude reference would otherwise create it (false observability).
    """
    ct, st = np.cos(pitch), np.sin(pitch)
    cg, sg = np.cos(roll), np.sin(roll)
    # first two columns of B = R_x(γ) R_y(ϑ) (the third does not enter B G Bᵀ)
    b00, b01 = ct, 0.0
    b10, b11 = sg * st, cg
    b20, b21 = cg * st, -sg
    # Gb = B G Bᵀ with G = [[0, 1, 0], [-1, 0, 0], [0, 0, 0]]:  Gb_kj = B_k0 B_j1 − B_k1 B_j0
    g = (b00 * b01 - b01 * b00, b00 * b11 - b01 * b10, b00 * b21 - b01 * b20,
         b10 * b01 - b11 * b00, b10 * b11 - b11 * b10, b10 * b21 - b11 * b20,
         b20 * b01 - b21 * b00, b20 * b11 - b21 * b10, b20 * b21 - b21 * b20)
    # N is 1 at the heading, −((I + A) Gb)_ij at the coefficient a_ij (state 3 + 3i + j) and
    # zero elsewhere; only its non-zero entries are formed (scalars: nothing is allocated)
    r0 = _rotation_row(x, 0, g)
    r1 = _rotation_row(x, 1, g)
    r2 = _rotation_row(x, 2, g)
    na = (r0[0], r0[1], r0[2], r1[0], r1[1], r1[2], r2[0], r2[1], r2[2])
    nn = 1.0
    for t in range(9):
        nn += na[t] * na[t]
    for i in range(H.shape[0]):
        hn = H[i, HEADING]
        for t in range(9):
            hn += H[i, 3 + t] * na[t]
        H[i, HEADING] -= hn / nn
        for t in range(9):
            H[i, 3 + t] -= hn * na[t] / nn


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
    att_idx: int,
    mode: int,
    h: np.ndarray,
    H: np.ndarray,
    J: np.ndarray,
    R: np.ndarray,
    h_lin: np.ndarray,
    eddy_idx: int = -1,
) -> None:
    """Predicted measurement ``h`` (at ``x``), Jacobian ``H`` and noise ``R`` of one update.

    ``H`` is taken at ``x`` (``MODE_EKF``), at the anchor ``x_lin`` with the current heading
    and the smoothed attitude ``att_jac`` (``MODE_ANCHORED``; sets ``x_lin``'s heading), or at
    ``x`` with the smoothed attitude (``MODE_COVARIANCE``); in steady flight the unobservable
    heading-rotation direction is projected out (``att_jac`` of 5 entries).

    ``MODE_FIRST_ESTIMATE`` (the anchored filter after its start window) is ``MODE_ANCHORED``
    except for the anchor's heading in steady flight: it keeps its own value there, carried by
    the prediction's heading step, instead of following the estimate (a first-estimate
    Jacobian); while manoeuvring it follows the estimate.  Steady flight holds no heading
    information beyond one sample's geometry (the permanent field absorbs a heading change
    exactly), and a Jacobian that follows the estimate turns that geometry with every update's
    noise and takes the turns for information: on two minutes of straight flight the heading σ
    fell from the 13° a window fit gives to 6° within a second (no anchor of its own: 1.2°).
    The engine uses it inside the start window too (``FilterConfig.window_first_estimate``),
    where the refits re-anchor it; with the sparser refits of ratio 2 a stale anchor heading
    made the switching filter declare a change at the 2.8-s refit of ideal flights.  ``R`` is
    ``extra_R`` + fluxgate variance + attitude noise mapped through ``∂h/∂(ϑ, γ)``.
    ``h_lin`` (3,) is scratch.
    """
    measurement_model(x, pitch, roll, rates[0], rates[1], rates[2], bias_idx, lag_idx, att_idx,
                      h, H, J, eddy_idx)
    steady = att_jac.shape[0] >= 5 and att_jac[4] > 0.5
    if is_anchored(mode):
        if mode == MODE_ANCHORED or not steady:
            x_lin[HEADING] = x[HEADING]
        measurement_model(x_lin, att_jac[0], att_jac[1], rates[0], rates[1], rates[2], bias_idx,
                          lag_idx, att_idx, h_lin, H, J, eddy_idx)
    elif mode == MODE_COVARIANCE:
        measurement_model(x, att_jac[0], att_jac[1], rates[0], rates[1], rates[2], bias_idx,
                          lag_idx, att_idx, h_lin, H, J, eddy_idx)
    if mode != MODE_EKF and steady:
        _project_out_heading_rotation(H, x if mode == MODE_COVARIANCE else x_lin,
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
    scale_idx: int = -1,
    att_idx: int = -1,
    att_tau_s: float = 1.0,
    eddy_idx: int = -1,
) -> tuple[float, bool, float]:
    """One predict + update (see :func:`ekf_step_ws`); allocates its own workspace."""
    ws, wj = make_workspace(x.shape[0])
    return ekf_step_ws(x, P, x_lin, z, pitch, roll, att_jac, rates, dt, increments, q_rate,
                       mag_var, att_var, extra_R, bias_idx, lag_idx, gate, mode, scale_idx,
                       att_idx, att_tau_s, ws, wj, eddy_idx)


#: Column offsets of the update record in the workspaces of :func:`ekf_step_ws` for an
#: n-state filter: ``ws[:, 0:n]`` = H, ``ws[:, n + WS_H_NU]`` = innovation ν (both in ``ws``);
#: ``wj[:, 0:n]`` = H P⁻, ``wj[:, n:2n]`` = Kᵀ, ``wj[:, 4n:4n+3]`` = S,
#: ``wj[:, 4n+3:4n+6]`` = chol(S) (in ``wj``).
WS_H_NU = 6


@jit
def make_workspace(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Workspaces of :func:`ekf_step_ws` for an n-state filter."""
    return np.zeros((3, n + 8)), np.zeros((3, 4 * n + 8))


@jit_kernel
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
    scale_idx: int,
    att_idx: int,
    att_tau_s: float,
    ws: np.ndarray,
    wj: np.ndarray,
    eddy_idx: int = -1,
) -> tuple[float, bool, float]:
    """One predict + update of the heading filter, in place (no policy: see ``engine``).

    Parameters
    ----------
    x, P : ndarray (n,), (n, n)
        Estimate and covariance (updated in place).
    x_lin : ndarray (n,)
        Linearization anchor (``MODE_ANCHORED``, ``MODE_FIRST_ESTIMATE``); propagated with the
        same known increments (its heading too in ``MODE_FIRST_ESTIMATE``).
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
        ``MODE_EKF``, ``MODE_ANCHORED``, ``MODE_FIRST_ESTIMATE`` or ``MODE_COVARIANCE``.
    scale_idx : int
        Position of the heading-rate scale-factor state (−1 when absent).
    att_idx, att_tau_s : int, float
        Position of the attitude-error states (−1 when absent) and their Gauss–Markov time
        constant, s.
    ws, wj : ndarray
        Workspaces from :func:`make_workspace`; afterwards they hold the update record
        (:data:`WS_H_NU`), valid when a measurement was used.
    eddy_idx : int
        Position of the eddy-current block (9 states, −1 when absent; see
        :func:`~.models.measurement_model`).  Its states are constants (no transition).

    Returns
    -------
    nis, gated, loglik : float, bool, float
        ``nan, True, nan`` when there was no measurement.
    """
    n = x.shape[0]
    if dt > 0.0:
        psi_before = x[HEADING]
        predict_state(x, P, q_rate, dt, rates[0], increments[0], increments[1], increments[2],
                      bias_idx, scale_idx, att_idx, att_tau_s)
        if is_anchored(mode):
            x_lin[1] += increments[1]
            x_lin[2] += increments[2]
        if mode == MODE_FIRST_ESTIMATE:
            # the anchor's heading moves with the prediction, never with an update
            x_lin[HEADING] = wrap_pi(x_lin[HEADING] + (x[HEADING] - psi_before))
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
              lag_idx, att_idx, mode, h, H, J, R, h_lin, eddy_idx)
    for i in range(3):
        nu[i] = z[i] - h[i]
    nis, gated, loglik = joseph_update_ws(x, P, nu, H, R, gate, mode != MODE_COVARIANCE, wj)
    x[HEADING] = wrap_pi(x[HEADING])
    return nis, gated, loglik
