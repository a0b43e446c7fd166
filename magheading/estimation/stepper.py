"""The compiled per-sample driver of the engine: the only place where the step policies live.

:func:`run_steps` advances a filter over a block of samples (one sample for streaming, a whole
log for batch, a window for the start fit).  Per sample, in this order:

1. the attitude input of the Jacobian (:func:`~.attitude.attitude_step`, unless given);
2. **gating recovery**: after ``max_gated`` usable measurements in a row were rejected by the
   gate, the next usable one is taken whatever its NIS (a persistent disagreement is the
   model's problem, not an outlier); in the anchored mode ``recovery_s`` seconds of random-walk
   variance are first added to heading, inclination and field and their anchor (not the
   coefficients', which fixes the unobservable directions) is moved to the current estimate;
3. prediction and update (:func:`~.kalman.ekf_step_ws`) with the per-sample extra noise and
   the skip flag (prediction only);
4. the counters (:data:`CTR_GATED_RUN` …) and the outputs.

Everything that evolves is in the arguments (the engine's :class:`~.engine.FilterState`), so a
block split anywhere gives the same result as one block.
"""

from __future__ import annotations

import numpy as np

from ._jit import jit, jit_parallel, prange
from .attitude import attitude_step
from .kalman import MODE_EKF, ekf_step_ws, is_anchored, make_workspace
from .loadstep import load_step_update
from .models import jit_kernel
from .rates import lag_response_step

__all__ = [
    "CTR_GATED_RUN",
    "CTR_STEPS",
    "CTR_GATED",
    "CTR_MISSING",
    "CTR_ATT",
    "N_COUNTERS",
    "policy_step",
    "run_steps",
    "run_batch",
]

#: Positions in the integer counter array of :func:`run_steps`.
CTR_GATED_RUN = 0  # usable measurements rejected by the gate in a row
CTR_STEPS = 1  # samples processed
CTR_GATED = 2  # usable measurements rejected by the gate (total)
CTR_MISSING = 3  # samples without a usable measurement (NaN, skipped, non-PD S)
CTR_ATT = 4  # samples seen by the attitude smoother
N_COUNTERS = 5


@jit
def run_steps(
    x: np.ndarray,
    P: np.ndarray,
    x_lin: np.ndarray,
    ctr: np.ndarray,
    att_buf: np.ndarray,
    att_sums: np.ndarray,
    att_ref: np.ndarray,
    att_params: np.ndarray,
    noise_ab: np.ndarray,
    noise_par: np.ndarray,
    lag_resp: np.ndarray,
    response_share: float,
    z: np.ndarray,
    pitch: np.ndarray,
    roll: np.ndarray,
    rates: np.ndarray,
    dt: np.ndarray,
    increments: np.ndarray,
    extra_var: np.ndarray,
    skip: np.ndarray,
    compute_att: bool,
    att: np.ndarray,
    q_rate: np.ndarray,
    mag_var: float,
    att_var: np.ndarray,
    bias_idx: int,
    lag_idx: int,
    gate: float,
    mode: int,
    scale_idx: int,
    att_idx: int,
    att_tau_s: float,
    max_gated: int,
    recovery_s: float,
    ws: np.ndarray,
    wj: np.ndarray,
    out_x: np.ndarray,
    out_sigma: np.ndarray,
    out_nis: np.ndarray,
    out_gated: np.ndarray,
    out_loglik: np.ndarray,
    out_noise: np.ndarray,
    out_rates: np.ndarray,
    ls_buf: np.ndarray,
    ls_meta: np.ndarray,
    ls_par: np.ndarray,
    out_step: np.ndarray,
    eddy_idx: int = -1,
) -> None:
    """Advance a filter over N samples in place (see the module docstring for the policy).

    Parameters
    ----------
    x, P, x_lin : ndarray (n,), (n, n), (n,)
        Estimate, covariance and linearization anchor (updated).
    ctr : ndarray (N_COUNTERS,) int64
        Counters (updated).
    att_buf, att_sums, att_ref : ndarray (M, 2), (2, L, 2), (2,)
        Attitude-smoother state (updated when ``compute_att``).
    att_params : ndarray (3,)
        From :func:`~.attitude.attitude_params`.
    noise_ab : ndarray (5, 3)
        Rows 0, 1: inverse-gamma shape α and scale β of the adaptive magnetometer noise
        variance per axis (updated); rows 2–4: the statistics of time-correlated innovations
        and the inflation factor they give (:func:`correlation_inflation`).  The variance used
        is β/α times that factor.
    noise_par : ndarray (10,)
        ``[on, tau_s, alpha0, beta0, cap]`` of :func:`adapt_noise` (``on = 0``: the fixed
        ``mag_var`` is used and ``noise_ab`` is left alone), then
        ``[corr_on, T_c, max_inflation, T_w]`` of :func:`correlation_inflation`, then the
        heading random walk per angle turned, rad²/rad.
    lag_resp : ndarray (2,)
        Pitch and roll rates as the sensor's response has followed them, rad/s (updated;
        :func:`~.rates.lag_response_step`).
    response_share : float
        Share of the lag state that is the sensor's time constant: the lag term's pitch and roll
        rates pass through its first-order response (``lag_idx >= 0`` only; 0: as given).
    z : ndarray (N, 3)
        Magnetometer, nT (NaN: prediction only).
    pitch, roll, dt : ndarray (N,)
        Attitude reference, rad; interval to the previous sample, s (0: no prediction).
    rates, increments : ndarray (N, 3)
        Rate inputs, rad/s; known increments of heading, inclination, field.
    extra_var : ndarray (N,)
        Extra measurement variance per sample on every axis, nT².
    skip : ndarray (N,) bool
        Prediction only for these samples.
    compute_att : bool
        Compute the attitude input into ``att`` (else read it from ``att``).
    att : ndarray (N, 5)
        Attitude input of the Jacobian (:data:`~.attitude.ATT_COLUMNS`).
    q_rate, mag_var, att_var, bias_idx, lag_idx, gate, mode, scale_idx, att_idx, att_tau_s
        As for :func:`~.kalman.ekf_step_ws`.
    max_gated : int
        Gated usable measurements in a row before an update is forced.
    recovery_s : float
        Random-walk seconds added to heading, inclination and field at a forced anchored update.
    ws, wj : ndarray
        Workspaces (:func:`~.kalman.make_workspace`); they end holding the last update record.
    out_x, out_sigma : ndarray (N, n)
    out_nis, out_loglik : ndarray (N,)
    out_gated : ndarray (N,) bool
    out_noise : ndarray (N, 3)
        Per-sample outputs (after the update); ``out_noise``: the magnetometer noise σ per axis
        used in the update, nT.
    out_rates : ndarray (N, 3)
        The rates each step used (after the response), rad/s.
    ls_buf, ls_meta, ls_par : ndarray
        State (updated) and parameters of the test for steps of the permanent field
        (:func:`~.loadstep.load_step_update`; ``ls_par[0] = 0``: off).
    out_step : ndarray (N,) bool
        A step of the permanent field was declared at this sample (its row includes the
        correction).
    eddy_idx : int
        Position of the eddy-current block (−1: none), as for :func:`~.kalman.ekf_step_ws`.
    """
    N = z.shape[0]
    n = x.shape[0]
    nan_z = np.full(3, np.nan)
    extra_R = np.zeros((3, 3))
    q_eff = q_rate.copy()
    ls_scratch = np.zeros((20 + 2 * n, 3))  # load_step_scratch(n)
    for k in range(N):
        rk = out_rates[k]
        for i in range(3):
            rk[i] = rates[k, i]
        if lag_idx >= 0 and response_share > 0.0:
            lag_response_step(lag_resp, rk, dt[k], x[lag_idx], response_share)
        nis, gated, ll = policy_step(
            x, P, x_lin, ctr, att_buf, att_sums, att_ref, att_params, noise_ab, noise_par,
            z[k], pitch[k], roll[k], rk, dt[k], increments[k], extra_var[k], skip[k],
            compute_att, att[k], q_rate, mag_var, att_var, bias_idx, lag_idx, gate, mode,
            scale_idx, att_idx, att_tau_s, max_gated, recovery_s, ws, wj, nan_z, extra_R,
            out_noise[k], q_eff, eddy_idx)
        out_nis[k] = nis
        out_gated[k] = gated
        out_loglik[k] = ll
        out_step[k] = False
        if np.isfinite(nis):
            out_step[k] = load_step_update(x, P, ws, wj, gated, rk, dt[k], ls_buf,
                                           ls_meta, ls_par, ls_scratch)
        for i in range(n):
            out_x[k, i] = x[i]
            out_sigma[k, i] = np.sqrt(max(P[i, i], 0.0))


@jit_kernel
def policy_step(
    x: np.ndarray,
    P: np.ndarray,
    x_lin: np.ndarray,
    ctr: np.ndarray,
    att_buf: np.ndarray,
    att_sums: np.ndarray,
    att_ref: np.ndarray,
    att_params: np.ndarray,
    noise_ab: np.ndarray,
    noise_par: np.ndarray,
    z: np.ndarray,
    pitch: float,
    roll: float,
    rates: np.ndarray,
    dt: float,
    increments: np.ndarray,
    extra_var: float,
    skip: bool,
    compute_att: bool,
    att: np.ndarray,
    q_rate: np.ndarray,
    mag_var: float,
    att_var: np.ndarray,
    bias_idx: int,
    lag_idx: int,
    gate: float,
    mode: int,
    scale_idx: int,
    att_idx: int,
    att_tau_s: float,
    max_gated: int,
    recovery_s: float,
    ws: np.ndarray,
    wj: np.ndarray,
    nan_z: np.ndarray,
    extra_R: np.ndarray,
    noise_out: np.ndarray,
    q_eff: np.ndarray,
    eddy_idx: int = -1,
) -> tuple[float, bool, float]:
    """One sample of :func:`run_steps` (the policy of the module docstring), in place.

    ``z``, ``rates``, ``increments`` (3,) and ``att`` (5,) are this sample's rows; ``nan_z``
    (3,) NaN, ``extra_R`` (3, 3) zero off the diagonal and ``q_eff`` (n,) are scratch;
    ``noise_out`` (3,) receives the noise σ used.  Returns ``(nis, gated, loglik)`` of
    :func:`~.kalman.ekf_step_ws`.
    """
    if compute_att:
        ctr[4] = attitude_step(att_buf, att_sums, ctr[4], att_ref, pitch, roll, dt, att_params,
                               att)
    usable = not skip
    for i in range(3):
        if not np.isfinite(z[i]):
            usable = False
    g = gate
    if usable and ctr[0] >= max_gated:
        g = np.inf
        if is_anchored(mode):
            for i in range(3):
                P[i, i] += q_rate[i] * recovery_s
                x_lin[i] = x[i]
    adaptive = noise_par[0] > 0.5
    correlated = noise_par[5] > 0.5
    if adaptive:
        forget_noise(noise_ab, noise_par, dt)
        if correlated:
            correlation_inflation(noise_ab, noise_par, dt)
        for i in range(3):
            r = noise_ab[1, i] / noise_ab[0, i]
            if correlated:
                r *= noise_ab[4, i]
            extra_R[i, i] = extra_var + r
            noise_out[i] = np.sqrt(r)
        mv = 0.0
    else:
        for i in range(3):
            extra_R[i, i] = extra_var
            noise_out[i] = np.sqrt(mag_var)
        mv = mag_var
    for i in range(q_rate.shape[0]):
        q_eff[i] = q_rate[i]
    # heading-rate errors that grow with the rotation (scale factor, misalignment): a random
    # walk in the turned angle, noise_par[9] rad² per rad turned
    w = rates[0]
    if np.isfinite(w):
        q_eff[0] += noise_par[9] * abs(w)
    zk = z if usable else nan_z
    nis, gated, ll = ekf_step_ws(x, P, x_lin, zk, pitch, roll, att, rates, dt, increments,
                                 q_eff, mv, att_var, extra_R, bias_idx, lag_idx, g, mode,
                                 scale_idx, att_idx, att_tau_s, ws, wj, eddy_idx)
    if adaptive and np.isfinite(nis):
        adapt_noise(noise_ab, noise_par, ws, wj, x.shape[0])
    if adaptive and correlated and np.isfinite(nis) and not gated:
        adapt_correlation(noise_ab, noise_par, dt, ws, wj, x.shape[0])
    ctr[1] += 1
    if gated and np.isfinite(nis):
        ctr[0] += 1
        ctr[2] += 1
    elif not gated:
        ctr[0] = 0
    else:
        ctr[3] += 1
    return nis, gated, ll


@jit_kernel
def forget_noise(noise_ab: np.ndarray, noise_par: np.ndarray, dt: float) -> None:
    """Forgetting of the noise posterior over ``dt``, towards the prior:
    ``α ← ρα + (1−ρ)α₀``, ``β ← ρβ + (1−ρ)β₀`` with ``ρ = exp(−dt/τ)``."""
    if dt <= 0.0:
        return
    rho = np.exp(-dt / noise_par[1])
    for i in range(3):
        noise_ab[0, i] = rho * noise_ab[0, i] + (1.0 - rho) * noise_par[2]
        noise_ab[1, i] = rho * noise_ab[1, i] + (1.0 - rho) * noise_par[3]


@jit_kernel
def adapt_noise(noise_ab: np.ndarray, noise_par: np.ndarray, ws: np.ndarray, wj: np.ndarray,
                n: int) -> None:
    """Variational update of the per-axis magnetometer noise from this sample's innovation.

    Each axis's noise variance r has an inverse-gamma posterior (α, β) (Särkkä and Nummenmaa's
    variational-Bayes adaptive filter, diagonal R).  With the innovation ν_i and its variance
    S_ii = (H P⁻ Hᵀ)_ii + r + (the fixed attitude part), the expected square of the sensor-noise
    part of ν_i is ``r − r²/S + (r/S)² ν²`` (the EM step of a variance component: unbiased at
    the true r), and ``α += ½``, ``β += ½ · that``.  ν² is capped at ``cap · S`` so one outlier
    moves r by a bounded factor; gated innovations count too, which lets a filter whose noise
    is far too small recover instead of gating forever.
    """
    cap = noise_par[4]
    for i in range(3):
        r = noise_ab[1, i] / noise_ab[0, i]
        # S without the inflation for correlated innovations (a factor of 1 when off)
        S = wj[i, 4 * n + i] - r * (noise_ab[4, i] - 1.0)
        nu = ws[i, n + 6]
        if not (S > 0.0):
            continue
        e2 = min(nu * nu, cap * S)
        q = r / S
        ev = r - r * q + q * q * e2
        noise_ab[0, i] += 0.5
        noise_ab[1, i] += 0.5 * ev


@jit_kernel
def correlation_inflation(noise_ab: np.ndarray, noise_par: np.ndarray, dt: float) -> None:
    """Inflation of each axis's noise variance for time-correlated innovations (≥ 1), into row 4
    of ``noise_ab`` (kept when ``dt`` is not positive).

    Rows 2 and 3 of ``noise_ab`` hold, per axis, ``m`` (the normalized innovation averaged
    with ``ρ = exp(−dt/T_c)``, ``T_c = noise_par[6]``) and ``w`` (``m²`` averaged over
    ``T_w = noise_par[8]``).  White innovations of unit variance give ``E[m²] = (1−ρ)/(1+ρ)``;
    errors that persist over ``T_c`` (a field the model lacks, coefficients off, lag) give
    more.  The ratio is the variance-inflation factor of correlated errors (how many samples
    count as one independent sample), capped at ``noise_par[7]``.
    """
    if not dt > 0.0:
        return
    rho = np.exp(-dt / noise_par[6])
    white = (1.0 - rho) / (1.0 + rho)
    for i in range(3):
        noise_ab[4, i] = min(max(noise_ab[3, i] / white, 1.0), noise_par[7])


@jit_kernel
def adapt_correlation(noise_ab: np.ndarray, noise_par: np.ndarray, dt: float, ws: np.ndarray,
                      wj: np.ndarray, n: int) -> None:
    """Add this update's normalized innovations ``ν_i / √S⁰_ii`` (``S⁰``: S without the
    inflation) to the statistics of :func:`correlation_inflation`."""
    if not dt > 0.0:
        return
    rho = np.exp(-dt / noise_par[6])
    rho_w = np.exp(-dt / noise_par[8])
    for i in range(3):
        r = noise_ab[1, i] / noise_ab[0, i]
        S0 = wj[i, 4 * n + i] - r * (noise_ab[4, i] - 1.0)
        if not (S0 > 0.0):
            continue
        e = ws[i, n + 6] / np.sqrt(S0)
        e = min(max(e, -5.0), 5.0)
        m = rho * noise_ab[2, i] + (1.0 - rho) * e
        noise_ab[2, i] = m
        noise_ab[3, i] = rho_w * noise_ab[3, i] + (1.0 - rho_w) * m * m


@jit_parallel
def run_batch(
    X: np.ndarray,
    Ps: np.ndarray,
    Z: np.ndarray,
    pitch: np.ndarray,
    roll: np.ndarray,
    rates: np.ndarray,
    dt: np.ndarray,
    q_rate: np.ndarray,
    mag_var: float,
    att_var: np.ndarray,
    gate: float,
    max_gated: int,
    out_heading: np.ndarray,
    out_heading_sigma: np.ndarray,
) -> None:
    """Independent paper-EKF runs in parallel (Monte Carlo): B filters over N samples each.

    Each filter is advanced by :func:`policy_step` (the same per-sample policy as every other
    path; the paper's EKF does not use the attitude input of the Jacobian, so it is not
    computed).  ``X`` (B, n), ``Ps`` (B, n, n) initial values (overwritten by the final ones),
    ``Z`` (B, N, 3), ``pitch``/``roll``/``dt`` (B, N), ``rates`` (B, N, 3).  Writes the heading
    and its σ, (B, N).
    """
    B = X.shape[0]
    N = Z.shape[1]
    n = X.shape[1]
    for b in prange(B):
        x = X[b]
        P = Ps[b]
        x_lin = x.copy()
        ctr = np.zeros(N_COUNTERS, dtype=np.int64)
        buf = np.zeros((1, 2))
        sums = np.zeros((2, 1, 2))
        noise_ab = np.ones((5, 3))
        noise_par = np.zeros(10)
        noise_out = np.zeros(3)
        ref = np.zeros(2)
        par = np.zeros(3)
        inc = np.zeros(3)
        att = np.zeros(5)
        nan_z = np.full(3, np.nan)
        extra_R = np.zeros((3, 3))
        q_eff = q_rate.copy()
        ws, wj = make_workspace(n)
        for k in range(N):
            att[0] = pitch[b, k]
            att[1] = roll[b, k]
            policy_step(x, P, x_lin, ctr, buf, sums, ref, par, noise_ab, noise_par, Z[b, k],
                        pitch[b, k], roll[b, k], rates[b, k], dt[b, k], inc, 0.0, False, False,
                        att, q_rate, mag_var, att_var, -1, -1, gate, MODE_EKF, -1, -1, 1.0,
                        max_gated, 0.0, ws, wj, nan_z, extra_R, noise_out, q_eff)
            out_heading[b, k] = x[0]
            out_heading_sigma[b, k] = np.sqrt(max(P[0, 0], 0.0))
