"""The measurement model as a competent filterpy user would write it in plain numpy.

Same 15-state model as :func:`magheading.estimation.reference.measurement_reference` (state
``x = [psi_m, I, T, a, b, c, d, e, f, g, h, k, P, Q, R]``), written for speed instead of for
reading: the Jacobian is worked out by hand, every sine and cosine is taken once per step, the
small 3-vector algebra is done on Python floats (cheaper than numpy calls on arrays this small)
and the three outputs are views into one array built with a single ``np.array`` call.  This is
what the filterpy side of ``make bench`` runs, so the speedup it reports is against filterpy's
own linear algebra plus a good model, not against a slow model.

Model (NED navigation frame, FRD body frame, ZYX Euler angles)::

    u = T [cos I, 0, sin I]                      Earth field in the magnetic frame
    w = R_x(roll) R_y(pitch) R_z(psi) u          the same field in the body frame
    h = (I3 + A) w + p                           A = x[3:12] row-major, p = x[12:15]

With ``v = R_z(psi) u / T`` and ``y = R_y(pitch) v`` the chain rule gives

* ``dw/dT = R_x R_y v`` (so ``w = T dw/dT``),
* ``dw/dpsi = T R_x R_y (v1, -v0, 0)`` and ``dw/dI = T R_x R_y (-cos psi sin I, sin psi sin I,
  cos I)``,
* ``dw/dpitch = T R_x (-y2, 0, y0)`` and ``dw/droll = (0, w2, -w1)``;

each goes through ``I3 + A``; ``dh/dA`` puts ``w`` in row i, columns ``3 + 3i .. 5 + 3i``, and
``dh/dp = I3``.
"""

from __future__ import annotations

from math import cos, sin

import numpy as np

__all__ = ["measurement_fair"]


def measurement_fair(
    x: np.ndarray, pitch_rad: float, roll_rad: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(h (3,), H (3, 15), J (3, 2))``: prediction, Jacobian w.r.t. the state, and Jacobian
    w.r.t. ``(pitch, roll)`` (for the attitude-noise part of R)."""
    psi, inc, tot, a, b, c, d, e, f, g, hh, k, p0, p1, p2 = x.tolist()
    cp, sp = cos(psi), sin(psi)
    ci, si = cos(inc), sin(inc)
    ct, st = cos(pitch_rad), sin(pitch_rad)
    cr, sr = cos(roll_rad), sin(roll_rad)

    # R_y then R_x of a vector q: y = (ct q0 - st q2, q1, st q0 + ct q2),
    # then (y0, cr y1 + sr y2, -sr y1 + cr y2); written out per column below.
    v0, v1, v2 = cp * ci, -sp * ci, si                     # R_z u / T
    y0, y2 = ct * v0 - st * v2, st * v0 + ct * v2
    t0, t1, t2 = y0, cr * v1 + sr * y2, -sr * v1 + cr * y2  # dw/dT
    w0, w1, w2 = tot * t0, tot * t1, tot * t2               # w
    q0, q1 = tot * v1, -tot * v0                            # dv/dpsi (third component 0)
    z0, z2 = ct * q0, st * q0
    s0, s1, s2 = z0, cr * q1 + sr * z2, -sr * q1 + cr * z2  # dw/dpsi
    q0, q1, q2 = -tot * cp * si, tot * sp * si, tot * ci    # dv/dI
    z0, z2 = ct * q0 - st * q2, st * q0 + ct * q2
    i0, i1, i2 = z0, cr * q1 + sr * z2, -sr * q1 + cr * z2  # dw/dI
    z0, z2 = -tot * y2, tot * y0
    e0, e1, e2 = z0, sr * z2, cr * z2                       # dw/dpitch

    a, e, k = 1.0 + a, 1.0 + e, 1.0 + k                     # rows of I3 + A

    def soft(r0: float, r1: float, r2: float) -> tuple[float, float, float]:
        return (a * r0 + b * r1 + c * r2, d * r0 + e * r1 + f * r2, g * r0 + hh * r1 + k * r2)

    h0, h1, h2 = soft(w0, w1, w2)
    P0, P1, P2 = soft(s0, s1, s2)
    I0, I1, I2 = soft(i0, i1, i2)
    T0, T1, T2 = soft(t0, t1, t2)
    A0, A1, A2 = soft(e0, e1, e2)
    R0, R1, R2 = soft(0.0, w2, -w1)
    out = np.array([
        h0 + p0, h1 + p1, h2 + p2,
        P0, I0, T0, w0, w1, w2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0,
        P1, I1, T1, 0.0, 0.0, 0.0, w0, w1, w2, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        P2, I2, T2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, w0, w1, w2, 0.0, 0.0, 1.0,
        A0, R0, A1, R1, A2, R2,
    ])
    return out[:3], out[3:48].reshape(3, 15), out[48:].reshape(3, 2)
