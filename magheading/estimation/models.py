"""Process and measurement models of the heading filters (SPEC §2–§3).

Measurement model (Poisson equations)::

    h(x) = (I₃ + A) · M · u + p,     u = T · [cos I, 0, sin I]

with ``M = C_bn(ψ_m, ϑ, γ) = R_x(γ) R_y(ϑ) R_z(ψ_m)``.  When the fluxgate lag state ``τ`` is
present the sensor sees the field delayed by a first-order lag, approximated to first order by
``M = C − τ Ċ`` with ``Ċ`` built from the heading, pitch and roll rates.  The eddy-current
block adds ``E · Ċ u`` (Tolles–Lawson: a field proportional to the body-frame rate of change of
the Earth field, ``E`` 3×3 in s; with the lag state the pair reads ``(E − τ(I + A)) Ċ u``, so
``E`` carries what differs between the axes and what the common term lacks).  With the
attitude-error states ``δϑ, δγ`` the attitude in ``M`` is the reference's plus them (the
reference reads the true attitude minus its error).

Process model: the heading is propagated with the heading-rate input
``ψ_m(k) = ψ_m(k−1) + ((1 + s_ω)·ω_k − b_ω)·Δt_k + Δψ_k`` (``Δψ_k`` = minus the known change of
the declination along the track; ``b_ω`` and ``s_ω`` the optional rate-bias and scale-factor
states), ``I`` and ``T`` follow the known model increments ``ΔI_k, ΔT_k`` plus a random walk,
the coefficients are random walks, the attitude errors first-order Gauss–Markov processes
(time constant ``τ_a``).  So ``Φ`` is the identity except for the ``−Δt`` coupling of heading to
the rate bias, the ``ω_k·Δt_k`` coupling of heading to the scale factor and the
``exp(−Δt/τ_a)`` of the attitude errors.

All functions here are scalar numpy code compiled by numba when available (see ``_jit`` and
:func:`jit_kernel`); they write into caller-provided arrays to avoid allocation in the inner
loop.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ._jit import numba
from .layout import FIELD, HEADING, INCLINATION

__all__ = ["measurement_model", "predict_state", "jit_kernel"]

# ``_nrt`` is a compiler option of numba's CPU target; should a numba version not know it, the
# kernels are compiled like ``jit`` (slower, same results)
_NO_REFCOUNT: dict[str, bool] = {}
if numba is not None:  # pragma: no branch
    try:
        from numba.core.cpu import CPUTargetOptions

        if hasattr(CPUTargetOptions, "_nrt"):
            _NO_REFCOUNT["_nrt"] = False
    except ImportError:  # pragma: no cover
        pass


def jit_kernel(func: Callable[..., Any]) -> Callable[..., Any]:
    """Compile a function of the inner loop that allocates nothing (identity without numba).

    Like :func:`~._jit.jit` (cached, no ``fastmath``: the same arithmetic), but without
    numba's reference counting of arrays (``_nrt=False``).  Such a function only reads and
    writes the arrays it is given, so the counts are not needed, while keeping them costs an
    atomic increment and decrement per array argument and per view at every call: about a
    quarter of the time of the 15-state step.  Callers with reference counting call it as
    usual; it must not create arrays (numba refuses to compile that without the runtime).
    """
    if numba is not None:
        return numba.njit(cache=True, **_NO_REFCOUNT)(func)
    return func


@jit_kernel
def _rz_u(ux: float, uz: float, c: float, s: float, order: int) -> tuple[float, float, float]:
    """``R_z(ψ)`` (or its first/second derivative) applied to ``u = [ux, 0, uz]``."""
    if order == 0:
        return c * ux, -s * ux, uz
    if order == 1:
        return -s * ux, -c * ux, 0.0
    return -c * ux, s * ux, 0.0


@jit_kernel
def _rxy(
    vx: float, vy: float, vz: float, ct: float, st: float, cg: float, sg: float,
    d_pitch: bool, d_roll: bool,
) -> tuple[float, float, float]:
    """``R_x(γ) R_y(ϑ) v`` with either factor optionally replaced by its derivative."""
    if d_pitch:
        ax = -st * vx - ct * vz
        ay = 0.0
        az = ct * vx - st * vz
    else:
        ax = ct * vx - st * vz
        ay = vy
        az = st * vx + ct * vz
    if d_roll:
        return 0.0, -sg * ay + cg * az, -cg * ay - sg * az
    return ax, cg * ay + sg * az, -sg * ay + cg * az


@jit_kernel
def _c_u(
    ux: float, uz: float, cp: float, sp: float, ct: float, st: float, cg: float, sg: float,
    d_psi: int, d_pitch: bool, d_roll: bool,
) -> tuple[float, float, float]:
    """``R_x^(l) R_y^(j) R_z^(i) u`` for derivative orders (i = d_psi, j, l)."""
    vx, vy, vz = _rz_u(ux, uz, cp, sp, d_psi)
    return _rxy(vx, vy, vz, ct, st, cg, sg, d_pitch, d_roll)


@jit_kernel
def _cdot_u(
    ux: float, uz: float, cp: float, sp: float, ct: float, st: float, cg: float, sg: float,
    d_psi: int, rate_psi: float, rate_pitch: float, rate_roll: float,
) -> tuple[float, float, float]:
    """``Ċ u`` (d_psi = 0) or ``∂(Ċ u)/∂ψ`` (d_psi = 1): the body-frame rate of change of the
    Earth field from the Euler-angle rates (the regressor of the lag and eddy terms)."""
    px, py, pz = _c_u(ux, uz, cp, sp, ct, st, cg, sg, d_psi + 1, False, False)
    tx, ty, tz = _c_u(ux, uz, cp, sp, ct, st, cg, sg, d_psi, True, False)
    gx, gy, gz = _c_u(ux, uz, cp, sp, ct, st, cg, sg, d_psi, False, True)
    return (rate_psi * px + rate_pitch * tx + rate_roll * gx,
            rate_psi * py + rate_pitch * ty + rate_roll * gy,
            rate_psi * pz + rate_pitch * tz + rate_roll * gz)


@jit_kernel
def _m_u(
    ux: float, uz: float, cp: float, sp: float, ct: float, st: float, cg: float, sg: float,
    d_psi: int, tau: float, rate_psi: float, rate_pitch: float, rate_roll: float,
) -> tuple[float, float, float]:
    """``M u`` (d_psi = 0) or ``∂M/∂ψ u`` (d_psi = 1) with ``M = C − τ Ċ``."""
    wx, wy, wz = _c_u(ux, uz, cp, sp, ct, st, cg, sg, d_psi, False, False)
    if tau != 0.0:
        dx, dy, dz = _cdot_u(ux, uz, cp, sp, ct, st, cg, sg, d_psi, rate_psi, rate_pitch,
                             rate_roll)
        wx -= tau * dx
        wy -= tau * dy
        wz -= tau * dz
    return wx, wy, wz


@jit_kernel
def _eddy_add(x: np.ndarray, eddy_idx: int, rx: float, ry: float, rz: float,
              out: np.ndarray, col: int) -> None:
    """``E r`` added to column ``col`` of ``out`` (3, n)."""
    for i in range(3):
        e0 = eddy_idx + 3 * i
        out[i, col] += x[e0] * rx + x[e0 + 1] * ry + x[e0 + 2] * rz


@jit_kernel
def _soft(x: np.ndarray, wx: float, wy: float, wz: float, out: np.ndarray, col: int) -> None:
    """``(I + A) w`` written into column ``col`` of ``out`` (3, n)."""
    out[0, col] = wx + x[3] * wx + x[4] * wy + x[5] * wz
    out[1, col] = wy + x[6] * wx + x[7] * wy + x[8] * wz
    out[2, col] = wz + x[9] * wx + x[10] * wy + x[11] * wz


@jit_kernel
def measurement_model(
    x: np.ndarray,
    pitch: float,
    roll: float,
    heading_rate: float,
    pitch_rate: float,
    roll_rate: float,
    bias_idx: int,
    lag_idx: int,
    att_idx: int,
    h_out: np.ndarray,
    H_out: np.ndarray,
    J_att_out: np.ndarray,
    eddy_idx: int = -1,
) -> None:
    """Predicted measurement, its Jacobian, and its sensitivity to the attitude reference.

    Written as scalar code (no temporaries, no BLAS calls) because it runs once per sample and
    filter: ``M u`` is built from ``R_z`` applied to ``u = [ux, 0, uz]`` and then ``R_y``, ``R_x``
    (or their derivatives).

    Parameters
    ----------
    x : ndarray (n,)
        State (layout of :class:`~magheading.estimation.layout.StateLayout`).
    pitch, roll : float
        Attitude reference, rad.
    heading_rate, pitch_rate, roll_rate : float
        Euler-angle rates, rad/s (only used with the lag state; the heading rate is the raw input,
        the bias state is subtracted here).
    bias_idx, lag_idx, att_idx : int
        Positions of the optional states (``att_idx``: the pitch error, the roll error after
        it), ``-1`` when absent.
    h_out : ndarray (3,)
        Receives ``h(x)``, nT.
    H_out : ndarray (3, n)
        Receives ``∂h/∂x``.
    J_att_out : ndarray (3, 2)
        Receives ``∂h/∂(pitch, roll)``, nT/rad (first-order lag and eddy terms neglected); with
        the attitude-error states also their columns of ``H_out``.
    eddy_idx : int
        Position of ``E_xx`` of the eddy-current block (9 states, row-major), ``-1`` when
        absent: ``h`` gains ``E·(Ċ u)``, the Tolles–Lawson eddy field of the Earth field's
        body-frame rate of change (the same regressor, rates and bias as the lag term).
    """
    n = x.shape[0]
    if att_idx >= 0:
        pitch = pitch + x[att_idx]
        roll = roll + x[att_idx + 1]
    psi = x[HEADING]
    inc = x[INCLINATION]
    tot = x[FIELD]
    cp, sp = np.cos(psi), np.sin(psi)
    ct, st = np.cos(pitch), np.sin(pitch)
    cg, sg = np.cos(roll), np.sin(roll)
    ci, si = np.cos(inc), np.sin(inc)
    ux, uz = tot * ci, tot * si
    tau = 0.0
    rate_psi = heading_rate
    if lag_idx >= 0:
        tau = x[lag_idx]
    if (lag_idx >= 0 or eddy_idx >= 0) and bias_idx >= 0:
        rate_psi = heading_rate - x[bias_idx]
    for i in range(3):
        for j in range(n):
            H_out[i, j] = 0.0
    # h = (I + A) M u + p  (use column 0 of J_att_out as scratch for (I + A) w)
    wx, wy, wz = _m_u(ux, uz, cp, sp, ct, st, cg, sg, 0, tau, rate_psi, pitch_rate, roll_rate)
    _soft(x, wx, wy, wz, H_out, HEADING)
    for i in range(3):
        h_out[i] = H_out[i, HEADING] + x[12 + i]
        H_out[i, 3 + 3 * i] = wx
        H_out[i, 4 + 3 * i] = wy
        H_out[i, 5 + 3 * i] = wz
        H_out[i, 12 + i] = 1.0
    # heading, inclination, field columns
    a, b, c = _m_u(ux, uz, cp, sp, ct, st, cg, sg, 1, tau, rate_psi, pitch_rate, roll_rate)
    _soft(x, a, b, c, H_out, HEADING)
    a, b, c = _m_u(-tot * si, tot * ci, cp, sp, ct, st, cg, sg, 0, tau, rate_psi, pitch_rate,
                   roll_rate)
    _soft(x, a, b, c, H_out, INCLINATION)
    a, b, c = _m_u(ci, si, cp, sp, ct, st, cg, sg, 0, tau, rate_psi, pitch_rate, roll_rate)
    _soft(x, a, b, c, H_out, FIELD)
    # attitude sensitivity (no lag terms)
    a, b, c = _c_u(ux, uz, cp, sp, ct, st, cg, sg, 0, True, False)
    _soft(x, a, b, c, J_att_out, 0)
    a, b, c = _c_u(ux, uz, cp, sp, ct, st, cg, sg, 0, False, True)
    _soft(x, a, b, c, J_att_out, 1)
    if att_idx >= 0:
        for i in range(3):
            H_out[i, att_idx] = J_att_out[i, 0]
            H_out[i, att_idx + 1] = J_att_out[i, 1]
    if lag_idx < 0 and eddy_idx < 0:
        return
    # the regressor r = Ċ u of the lag and eddy terms, and C_ψ u of their rate-bias columns
    rx, ry, rz = _cdot_u(ux, uz, cp, sp, ct, st, cg, sg, 0, rate_psi, pitch_rate, roll_rate)
    px, py, pz = _c_u(ux, uz, cp, sp, ct, st, cg, sg, 1, False, False)
    if lag_idx >= 0:
        # ∂h/∂τ = −(I + A) r
        _soft(x, -rx, -ry, -rz, H_out, lag_idx)
        if bias_idx >= 0:
            # ψ̇ = ω − b enters through −τ ψ̇ C_ψ u: ∂/∂b = τ (I + A) C_ψ u
            _soft(x, tau * px, tau * py, tau * pz, H_out, bias_idx)
    if eddy_idx >= 0:
        # h += E r: ∂h_i/∂E_ij = r_j; ψ, I, T (and the rate bias) through r
        for i in range(3):
            e0 = eddy_idx + 3 * i
            h_out[i] += x[e0] * rx + x[e0 + 1] * ry + x[e0 + 2] * rz
            H_out[i, e0] = rx
            H_out[i, e0 + 1] = ry
            H_out[i, e0 + 2] = rz
        a, b, c = _cdot_u(ux, uz, cp, sp, ct, st, cg, sg, 1, rate_psi, pitch_rate, roll_rate)
        _eddy_add(x, eddy_idx, a, b, c, H_out, HEADING)
        a, b, c = _cdot_u(-tot * si, tot * ci, cp, sp, ct, st, cg, sg, 0, rate_psi, pitch_rate,
                          roll_rate)
        _eddy_add(x, eddy_idx, a, b, c, H_out, INCLINATION)
        a, b, c = _cdot_u(ci, si, cp, sp, ct, st, cg, sg, 0, rate_psi, pitch_rate, roll_rate)
        _eddy_add(x, eddy_idx, a, b, c, H_out, FIELD)
        if bias_idx >= 0:
            # ∂r/∂b = −C_ψ u
            _eddy_add(x, eddy_idx, -px, -py, -pz, H_out, bias_idx)


@jit_kernel
def wrap_pi(a: float) -> float:
    """Wrap an angle to (−π, π] (scalar, cheap for angles within a few turns)."""
    two_pi = 2.0 * np.pi
    if not np.isfinite(a):
        return a
    while a > np.pi:
        a -= two_pi
    while a <= -np.pi:
        a += two_pi
    return a


@jit_kernel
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
    scale_idx: int,
    att_idx: int,
    att_tau_s: float,
) -> None:
    """Propagate state and covariance over one interval, in place.

    ``q_rate`` (n,) are random-walk intensities (state unit² per second); ``P += diag(q)·Δt`` after
    the transition ``Φ`` (identity, plus ``Φ[ψ, b] = −Δt`` with the bias state and
    ``Φ[ψ, s] = ω·Δt``, the input's heading increment, with the scale-factor state).  The two
    attitude-error states (from ``att_idx``; -1: none) are Gauss–Markov with time constant
    ``att_tau_s``: ``Φ = φ = exp(−Δt/τ)`` on them and, with ``q = 2σ²/τ`` their intensity, the
    exact discrete variance ``σ²(1 − φ²)`` in place of ``q·Δt``.
    """
    n = x.shape[0]
    turn = heading_rate * dt
    if scale_idx >= 0 and np.isfinite(turn):
        # Φ P Φᵀ with Φ = I + ω Δt e_ψ e_sᵀ (row then column ψ; before the mean moves)
        for j in range(n):
            P[HEADING, j] += turn * P[scale_idx, j]
        for i in range(n):
            P[i, HEADING] += turn * P[i, scale_idx]
        x[HEADING] += x[scale_idx] * turn
    x[HEADING] += turn + d_heading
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
    if att_idx >= 0 and dt > 0.0:
        phi = np.exp(-dt / att_tau_s)
        for a in range(att_idx, att_idx + 2):
            x[a] *= phi
            for j in range(n):
                P[a, j] *= phi
            for i in range(n):
                P[i, a] *= phi
            # replace the q·Δt added above (now scaled by φ²) by the exact σ²(1 − φ²)
            P[a, a] += q_rate[a] * (0.5 * att_tau_s * (1.0 - phi * phi) - phi * phi * dt)
    # keep the heading wrapped to (-pi, pi]
    x[HEADING] = wrap_pi(x[HEADING])
