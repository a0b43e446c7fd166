"""Steps of the permanent field in steady flight: switched electrical loads (SPEC §2, §4).

Lights, radios, de-icing heaters switched on or off add a step of tens to hundreds of nT to the
carrier's own field.  The plain filter has only a slow random walk on the permanent field
(``permanent_rw_nT_rts``), so it explains a step the quickest way it can, by turning the
heading: measured on ``seed-paper`` (2026-12-21), each load switched moved the heading by
0.1–0.4° for the rest of the flight, the error of a 37-nT step in a 17-µT horizontal field.

The gyro says the heading did not jump, and in steady flight (all rate inputs, averaged over
:data:`STEADY_TAU_S`, below ``load_step_steady_rate_dps``) the body-frame Earth field is
constant, so a step in the innovations is a step of the carrier field.  Per sample, a windowed generalized likelihood
ratio (Willsky and Jones) tests a jump ``ν`` (3, nT) of the permanent field ``(P, Q, R)`` at
every candidate time ``θ`` inside the last ``load_step_window_s``: with the measurement Jacobian
``H_k``, gain ``K_k``, innovation ``γ_k`` and its covariance ``S_k``, the signature of the jump in the innovations is ``G_k = H_k (E − F_{k−1})`` and the filter's own
response ``F_k = F_{k−1} + K_k G_k`` (``E`` selects the permanent block; a gated sample enters
with zero gain); ``d = Σ Gᵀ S⁻¹ γ``, ``C = Σ Gᵀ S⁻¹ G`` and the statistic is
``dᵀ (C + Q_j⁻¹)⁻¹ d`` with the jump prior ``Q_j = load_step_sigma_nT² I``, evaluated with each
innovation shrunk to at most :data:`CAP_SIGMA` in its own metric (one 10-µT spike otherwise
declared a step of a tenth of it; the step's estimate ``ν̂ = (C + Q_j⁻¹)⁻¹ d`` takes the
innovations as they are).  A step is declared when the best candidate's statistic
exceeds ``load_step_threshold``, that candidate has ``load_step_min_s`` of samples after it, and
the flight was steady from ``load_step_pre_s`` before it until now.  The state is then
corrected, ``x += (E − F) ν̂``, which also gives back the heading the filter had turned, and
``P += (E − F) (C + Q_j⁻¹)⁻¹ (E − F)ᵀ``; the candidates restart.  The Jacobian's anchor
(``x_lin``) stays where it is: moved to the corrected estimate, it turned the geometry of the
unobservable heading rotation once, and in level flight the heading σ fell from 8.5° to 5.2°
within 0.2 s of a declaration (the level-cruise campaign's heading NEES 9.9 → 4.8 without it;
``tests/test_load_steps.py``).  Nothing is tested during the
start window and for ``load_step_arm_s`` after it (the coefficients still settle: measured
false alarms up to a statistic of 230 in the first 2 minutes after the window).

Causal: the correction applies to the state after the sample that declared it, never to rows
already produced.  Manoeuvres are excluded because the model's errors there (lag, eddy
currents, currents that follow the controls) leave structured innovations that a step test
mistakes for a step: measured, one false alarm in a turn 2 minutes after the window moved a
flight's heading by 0.4° for good.

Written by hand (compiled with the engine's step): it needs the update's Jacobian, gain and
innovation covariance at every sample, which no library filter exposes inside its loop.
"""

from __future__ import annotations

import numpy as np

from .layout import PERMANENT
from .models import jit_kernel

__all__ = [
    "LS_COUNT", "LS_HEAD", "LS_STEADY_S", "LS_ARMED_S", "LS_STEPS", "LS_LAST_STAT",
    "N_LS_META", "N_LS_PAR", "MAX_CANDIDATES", "load_step_columns", "load_step_scratch",
    "new_load_step_state", "load_step_update",
]

#: Positions in the meta array of the detector state.
LS_COUNT = 0  # candidates held
LS_HEAD = 1  # ring position of the oldest candidate
LS_STEADY_S = 2  # seconds of steady flight up to this sample
LS_ARMED_S = 3  # seconds since the detector was switched on (after the start window)
LS_STEPS = 4  # steps declared
LS_LAST_STAT = 5  # statistic of the last declared step
LS_RATES = 6  # 6:9, the rate inputs averaged over STEADY_TAU_S, rad/s
LS_PHASE = 9  # samples since the last candidate, modulo the stride
N_LS_META = 10
#: Most candidates held: above ``MAX_CANDIDATES`` samples per window a candidate starts every
#: few samples (the cost per sample is linear in the candidates).
MAX_CANDIDATES = 100
#: Time constant of the rate average that decides steady flight, s (one noisy attitude
#: difference must not end a steady stretch; a roll-in at 10 °/s still does within 0.2 s).
STEADY_TAU_S = 1.0
#: Largest innovation, in σ of its own covariance, that a sample adds to the test.
CAP_SIGMA = 8.0
#: Parameters: [on, threshold, 1/σ_jump², min_s, steady rate rad/s, pre_s, arm_s, window_s]
N_LS_PAR = 8

_P0 = PERMANENT.start


def load_step_columns(n: int) -> int:
    """Columns of one candidate row of the ring: ``F`` (n×3), ``d`` (3), ``C`` (3×3) and ``d``
    of the capped innovations (3), and the time since the candidate's first sample, s."""
    return 3 * n + 16


def load_step_scratch(n: int) -> np.ndarray:
    """Work space of :func:`load_step_update` for an n-state filter."""
    return np.zeros((20 + 2 * n, 3))


def new_load_step_state(n: int, rows: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """An empty detector state: the candidate ring (rows, :func:`load_step_columns`) and its
    meta array (:data:`N_LS_META`)."""
    return np.zeros((max(int(rows), 1), load_step_columns(n))), np.zeros(N_LS_META)


@jit_kernel
def _inv3(S: np.ndarray, out: np.ndarray) -> bool:
    """Inverse of a 3×3 matrix into ``out``; False when singular."""
    a, b, c = S[0, 0], S[0, 1], S[0, 2]
    d, e, f = S[1, 0], S[1, 1], S[1, 2]
    g, h, i = S[2, 0], S[2, 1], S[2, 2]
    A = e * i - f * h
    B = -(d * i - f * g)
    C = d * h - e * g
    det = a * A + b * B + c * C
    if not (abs(det) > 0.0) or not np.isfinite(det):
        return False
    r = 1.0 / det
    out[0, 0] = A * r
    out[1, 0] = B * r
    out[2, 0] = C * r
    out[0, 1] = -(b * i - c * h) * r
    out[1, 1] = (a * i - c * g) * r
    out[2, 1] = -(a * h - b * g) * r
    out[0, 2] = (b * f - c * e) * r
    out[1, 2] = -(a * f - c * d) * r
    out[2, 2] = (a * e - b * d) * r
    return True


@jit_kernel
def _jump_information(row: np.ndarray, n: int, prior_inv: float, A: np.ndarray,
                      Ai: np.ndarray) -> bool:
    """``A = C + Q_j⁻¹`` of a candidate row and its inverse ``Ai``; False when singular."""
    for c in range(3):
        for c2 in range(3):
            A[c, c2] = row[3 * n + 3 + 3 * c + c2]
        A[c, c] += prior_inv
    return _inv3(A, Ai)


@jit_kernel
def load_step_update(x: np.ndarray, P: np.ndarray, ws: np.ndarray,
                     wj: np.ndarray, gated: bool, rates: np.ndarray, dt: float,
                     buf: np.ndarray, meta: np.ndarray, par: np.ndarray,
                     scratch: np.ndarray) -> bool:
    """Advance the step test by this sample's update; declare and correct a step.

    Call after the update of a usable measurement (``ws``/``wj`` hold its record: ``H`` in
    ``ws[:, :n]``, the innovation in ``ws[:, n + 6]``, the gain in ``wj[:, n:2n]`` and ``S`` in
    ``wj[:, 4n:4n + 3]``).  ``rates`` (3,) are the sample's rate inputs, rad/s.  Returns True
    when a step was declared (``x`` and ``P`` are then corrected in place; the Jacobian's
    anchor is left alone, see the module docstring).  ``scratch`` ((20 + 2n), 3): work space
    (:func:`load_step_scratch`).
    """
    if par[0] < 0.5:
        return False
    n = x.shape[0]
    steady = True
    rho = np.exp(-dt / STEADY_TAU_S) if dt > 0.0 else 1.0
    for i in range(3):
        w = rates[i]
        if np.isfinite(w):
            meta[LS_RATES + i] = rho * meta[LS_RATES + i] + (1.0 - rho) * w
        if abs(meta[LS_RATES + i]) > par[4]:
            steady = False
    if dt > 0.0:
        meta[LS_ARMED_S] += dt
        meta[LS_STEADY_S] = meta[LS_STEADY_S] + dt if steady else 0.0
    if meta[LS_ARMED_S] < par[6] or not steady:
        meta[LS_COUNT] = 0.0
        return False
    Si = scratch[0:3]
    S = scratch[3:6]
    for i in range(3):
        for j in range(3):
            S[i, j] = wj[i, 4 * n + j]
    if not _inv3(S, Si):
        return False
    # for the statistic, the innovation shrunk to at most CAP_SIGMA in its own metric: one
    # spike weighs like one sample of a large step, not like a hundred (the step's estimate
    # takes the innovations as they are)
    gam = scratch[18]
    nis = 0.0
    for i in range(3):
        gam[i] = ws[i, n + 6]
    for i in range(3):
        for j in range(3):
            nis += gam[i] * Si[i, j] * gam[j]
    if nis > CAP_SIGMA * CAP_SIGMA:
        f = CAP_SIGMA / np.sqrt(nis)
        for i in range(3):
            gam[i] *= f
    L = buf.shape[0]
    step_dt = dt if dt > 0.0 else 0.0
    count = int(meta[LS_COUNT])
    head = int(meta[LS_HEAD])
    # a new candidate every `stride` samples, so that the window fits the ring at any rate
    stride = 1
    if step_dt > 0.0:
        stride = max(1, int(np.ceil(par[7] / (step_dt * L) - 1e-9)))
    if int(meta[LS_PHASE]) % stride == 0:
        if count < L:
            slot = (head + count) % L
            count += 1
        else:
            slot = head
            head = (head + 1) % L
        for c in range(buf.shape[1]):
            buf[slot, c] = 0.0
    meta[LS_PHASE] = (int(meta[LS_PHASE]) + 1) % stride
    G = scratch[6:9]
    W = scratch[9:12]
    A = scratch[12:15]
    Ai = scratch[15:18]
    best = -1.0
    best_i = -1
    for q in range(count):
        row = buf[(head + q) % L]
        row[3 * n + 15] += step_dt
        # G = H (E − F)
        for i in range(3):
            for c in range(3):
                s = ws[i, _P0 + c]
                for m in range(n):
                    s -= ws[i, m] * row[3 * m + c]
                G[i, c] = s
        # W = Gᵀ S⁻¹
        for c in range(3):
            for i in range(3):
                s = 0.0
                for j in range(3):
                    s += G[j, c] * Si[j, i]
                W[c, i] = s
        for c in range(3):
            s = 0.0
            sc = 0.0
            for i in range(3):
                s += W[c, i] * ws[i, n + 6]
                sc += W[c, i] * gam[i]
            row[3 * n + c] += s
            row[3 * n + 12 + c] += sc
            for c2 in range(3):
                s = 0.0
                for i in range(3):
                    s += W[c, i] * G[i, c2]
                row[3 * n + 3 + 3 * c + c2] += s
        if not gated:  # a gated sample moved nothing: the response F stays
            for m in range(n):
                for c in range(3):
                    s = 0.0
                    for i in range(3):
                        s += wj[i, n + m] * G[i, c]
                    row[3 * m + c] += s
        if not _jump_information(row, n, par[2], A, Ai):
            continue
        stat = 0.0
        for c in range(3):
            for c2 in range(3):
                stat += row[3 * n + 12 + c] * Ai[c, c2] * row[3 * n + 12 + c2]
        if stat > best:
            best = stat
            best_i = q
    meta[LS_COUNT] = count
    meta[LS_HEAD] = head
    if best_i < 0 or best <= par[1]:
        return False
    row = buf[(head + best_i) % L]
    after_s = row[3 * n + 15]  # the candidate's samples span this long
    if after_s < par[3] or meta[LS_STEADY_S] < after_s + par[5]:
        return False
    _jump_information(row, n, par[2], A, Ai)
    nu = scratch[19 + 2 * n]
    for c in range(3):
        nu[c] = 0.0
        for c2 in range(3):
            nu[c] += Ai[c, c2] * row[3 * n + c2]
    M = scratch[19: 19 + n]
    for m in range(n):
        for c in range(3):
            M[m, c] = (1.0 if m == _P0 + c else 0.0) - row[3 * m + c]
    for m in range(n):
        s = 0.0
        for c in range(3):
            s += M[m, c] * nu[c]
        x[m] += s
    MA = scratch[19 + n: 19 + 2 * n]
    for m in range(n):
        for c in range(3):
            s = 0.0
            for c2 in range(3):
                s += M[m, c2] * Ai[c2, c]
            MA[m, c] = s
    for m in range(n):
        for m2 in range(m, n):
            s = 0.0
            for c in range(3):
                s += MA[m, c] * M[m2, c]
            P[m, m2] += s
            if m2 != m:
                P[m2, m] = P[m, m2]
    meta[LS_COUNT] = 0.0
    meta[LS_HEAD] = 0.0
    meta[LS_STEPS] += 1.0
    meta[LS_LAST_STAT] = best
    return True
