"""Process and measurement models of the heading filters (SPEC §2–§3).

Measurement model (Poisson equations)::

    h(x) = (I₃ + A) · M · u + p,     u = T · [cos I, 0, sin I]

with ``M = C_bn(ψ_m, ϑ, γ) = R_x(γ) R_y(ϑ) R_z(ψ_m)``.  When the fluxgate lag state ``τ`` is
present the sensor sees the field delayed by a first-order lag, approximated to first order by
``M = C − τ Ċ`` with ``Ċ`` built from the heading, pitch and roll rates.

Process model: the heading is propagated with the heading-rate input
``ψ_m(k) = ψ_m(k−1) + (ω_k − b_ω)·Δt_k + Δψ_k`` (``Δψ_k`` = minus the known change of the
declination along the track), ``I`` and ``T`` follow the known model increments ``ΔI_k, ΔT_k``
plus a random walk, the coefficients are random walks.  So ``Φ`` is the identity except for the
``−Δt`` coupling of heading to the rate bias.

All functions here are scalar numpy code compiled by numba when available (see ``_jit``); they
write into caller-provided arrays to avoid allocation in the inner loop.
"""

from __future__ import annotations

import numpy as np

from ._jit import jit
from .layout import FIELD, HEADING, INCLINATION

__all__ = ["measurement_model", "predict_state"]


@jit
def _rotations(angle: float, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Passive elementary rotation about ``axis`` (0=x, 1=y, 2=z) and its two derivatives."""
    c = np.cos(angle)
    s = np.sin(angle)
    r = np.zeros((3, 3))
    d = np.zeros((3, 3))
    dd = np.zeros((3, 3))
    i = (axis + 1) % 3
    j = (axis + 2) % 3
    r[axis, axis] = 1.0
    r[i, i] = c
    r[i, j] = s
    r[j, i] = -s
    r[j, j] = c
    d[i, i] = -s
    d[i, j] = c
    d[j, i] = -c
    d[j, j] = -s
    dd[i, i] = -c
    dd[i, j] = -s
    dd[j, i] = s
    dd[j, j] = -c
    return r, d, dd


@jit
def measurement_model(
    x: np.ndarray,
    pitch: float,
    roll: float,
    heading_rate: float,
    pitch_rate: float,
    roll_rate: float,
    bias_idx: int,
    lag_idx: int,
    h_out: np.ndarray,
    H_out: np.ndarray,
    J_att_out: np.ndarray,
) -> None:
    """Predicted measurement, its Jacobian, and its sensitivity to the attitude reference.

    Parameters
    ----------
    x : ndarray (n,)
        State (layout of :class:`~magheading.estimation.layout.StateLayout`).
    pitch, roll : float
        Attitude reference, rad.
    heading_rate, pitch_rate, roll_rate : float
        Euler-angle rates, rad/s (only used with the lag state; the heading rate is the raw input,
        the bias state is subtracted here).
    bias_idx, lag_idx : int
        Positions of the optional states, ``-1`` when absent.
    h_out : ndarray (3,)
        Receives ``h(x)``, nT.
    H_out : ndarray (3, n)
        Receives ``∂h/∂x``.
    J_att_out : ndarray (3, 2)
        Receives ``∂h/∂(pitch, roll)``, nT/rad (first-order lag terms neglected).
    """
    psi = x[HEADING]
    inc = x[INCLINATION]
    tot = x[FIELD]
    rz, drz, ddrz = _rotations(psi, 2)
    ry, dry, _ = _rotations(pitch, 1)
    rx, drx, _ = _rotations(roll, 0)
    rxy = rx @ ry
    c = rxy @ rz
    c_psi = rxy @ drz
    c_th = rx @ dry @ rz
    c_ga = drx @ ry @ rz
    ci = np.cos(inc)
    si = np.sin(inc)
    u = np.array([tot * ci, 0.0, tot * si])
    du_inc = np.array([-tot * si, 0.0, tot * ci])
    du_tot = np.array([ci, 0.0, si])

    m = c.copy()
    m_psi = c_psi.copy()
    c_dot = np.zeros((3, 3))
    if lag_idx >= 0:
        tau = x[lag_idx]
        psi_rate = heading_rate
        if bias_idx >= 0:
            psi_rate = heading_rate - x[bias_idx]
        c_dot = psi_rate * c_psi + pitch_rate * c_th + roll_rate * c_ga
        m = c - tau * c_dot
        m_psi = c_psi - tau * (
            psi_rate * (rxy @ ddrz) + pitch_rate * (rx @ dry @ drz) + roll_rate * (drx @ ry @ drz)
        )

    soft = np.eye(3)
    for i in range(3):
        for j in range(3):
            soft[i, j] += x[3 + 3 * i + j]
    w = m @ u
    hv = soft @ w
    for i in range(3):
        h_out[i] = hv[i] + x[12 + i]

    H_out[:, :] = 0.0
    col_psi = soft @ (m_psi @ u)
    col_inc = soft @ (m @ du_inc)
    col_tot = soft @ (m @ du_tot)
    for i in range(3):
        H_out[i, HEADING] = col_psi[i]
        H_out[i, INCLINATION] = col_inc[i]
        H_out[i, FIELD] = col_tot[i]
        for j in range(3):
            H_out[i, 3 + 3 * i + j] = w[j]
        H_out[i, 12 + i] = 1.0
    if lag_idx >= 0:
        col_lag = -(soft @ (c_dot @ u))
        for i in range(3):
            H_out[i, lag_idx] = col_lag[i]
        if bias_idx >= 0:
            col_b = x[lag_idx] * (soft @ (c_psi @ u))
            for i in range(3):
                H_out[i, bias_idx] = col_b[i]

    j_th = soft @ (c_th @ u)
    j_ga = soft @ (c_ga @ u)
    for i in range(3):
        J_att_out[i, 0] = j_th[i]
        J_att_out[i, 1] = j_ga[i]


@jit
def predict_state(
    x: np.ndarray,
    P: np.ndarray,
    q_rate: np.ndarray,
    dt: float,
    heading_rate: float,
    d_heading: float,
    d_inclination: float,
    d_field: float,
    bias_idx: int,
) -> None:
    """Propagate state and covariance over one interval, in place.

    ``q_rate`` (n,) are random-walk intensities (state unit² per second); ``P += diag(q)·Δt`` after
    the transition ``Φ`` (identity, plus ``Φ[ψ, b] = −Δt`` with the bias state).
    """
    n = x.shape[0]
    x[HEADING] += heading_rate * dt + d_heading
    x[INCLINATION] += d_inclination
    x[FIELD] += d_field
    if bias_idx >= 0:
        x[HEADING] -= x[bias_idx] * dt
        # Φ P Φᵀ with Φ = I − Δt e_ψ e_bᵀ, applied to row then column ψ.
        for j in range(n):
            P[HEADING, j] -= dt * P[bias_idx, j]
        for i in range(n):
            P[i, HEADING] -= dt * P[i, bias_idx]
    for i in range(n):
        P[i, i] += q_rate[i] * dt
    # keep the heading wrapped to (-pi, pi]
    x[HEADING] = np.arctan2(np.sin(x[HEADING]), np.cos(x[HEADING]))
