"""Dense information-form reference of the RTS smoother (shared by the smoother tests).

The model linearized on a path is linear-Gaussian, so its smoothed means and covariances are
one dense solve of the information matrix over all samples.  The transition is the one of
``predict_state``: identity, ``Φ[ψ, b] = −Δt`` (rate bias), ``Φ[ψ, s] = ω·Δt`` (scale factor),
``exp(−Δt/τ)`` with the exact Gauss–Markov variance ``σ²(1 − φ²)`` (attitude errors).
"""

from __future__ import annotations

import numpy as np

from magheading.estimation.layout import HEADING
from magheading.estimation.models import measurement_model


def dense_smoother(inputs, cfg, x0, P0, path):
    """Smoothed means (N, n) and covariances (N, n, n) of the model linearized on ``path``."""
    lay = cfg.layout
    n, N = lay.size, len(inputs)
    q = cfg.q_rate
    att = lay.attitude_error_index
    big = np.zeros((N * n, N * n))
    rhs = np.zeros(N * n)
    W0 = np.linalg.inv(P0)
    big[:n, :n] += W0
    rhs[:n] += W0 @ x0
    h, H, J = np.zeros(3), np.zeros((3, n)), np.zeros((3, 2))
    for k in range(N):
        if k > 0:
            dt = inputs.dt_s[k]
            turn = inputs.rates_rad_s[k, 0] * dt
            phi = np.eye(n)
            qd = q * dt
            if lay.yaw_rate_bias:
                phi[HEADING, lay.bias_index] = -dt
            if lay.yaw_rate_scale:
                phi[HEADING, lay.scale_index] = turn
            if att >= 0:
                f = np.exp(-dt / cfg.attitude_error_tau_s)
                for a in (att, att + 1):
                    phi[a, a] = f
                    qd[a] = 0.5 * q[a] * cfg.attitude_error_tau_s * (1.0 - f * f)
            u = np.zeros(n)
            u[HEADING] = turn + inputs.increments[k, 0]
            u[1:3] = inputs.increments[k, 1:3]
            Qi = np.diag(1.0 / np.where(qd > 0, qd, 1e-30))
            # residual x_k − Φ x_{k−1} − u with design [−Φ, I]
            G = np.hstack([-phi, np.eye(n)])
            sl = slice((k - 1) * n, (k + 1) * n)
            big[sl, sl] += G.T @ Qi @ G
            rhs[sl] += G.T @ Qi @ u
        xb = path[k]
        measurement_model(xb, inputs.pitch_rad[k], inputs.roll_rad[k], *inputs.rates_rad_s[k],
                          lay.bias_index, lay.lag_index, att, h, H, J)
        R = cfg.mag_noise_nT**2 * np.eye(3) + (J * cfg.att_var) @ J.T
        Ri = np.linalg.inv(R)
        sk = slice(k * n, (k + 1) * n)
        big[sk, sk] += H.T @ Ri @ H
        rhs[sk] += H.T @ Ri @ (inputs.mag_nT[k] - h + H @ xb)
    # scale by the prior σ before inverting (entries span 1e-8 … 1e8)
    d = np.tile(np.sqrt(np.diag(P0)), N)
    cov = d[:, None] * np.linalg.inv(d[:, None] * big * d[None, :]) * d[None, :]
    mean = cov @ rhs
    return mean.reshape(N, n), np.array([cov[k * n:(k + 1) * n, k * n:(k + 1) * n]
                                         for k in range(N)])
