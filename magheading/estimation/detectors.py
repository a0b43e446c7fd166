"""Comparators of the switching filter: detectors bolted onto one heading filter (SPEC §4).

``run_cusum``
    The filter plus a one-sided CUSUM on its normalized innovation squared,
    ``g_k = max(0, g_{k−1} + min(NIS_k, cap) − m − drift)`` (``m = 3`` measurements).  On an
    alarm the coefficient covariance is restored (``P += Q_jump``) and the anchor moved to the
    current estimate.
``run_glr``
    Windowed generalized likelihood ratio of Willsky and Jones for a jump ``ν`` of the 12
    coefficients at an unknown time ``θ`` inside the last ``glr_window_s``.  For each candidate
    ``θ`` the innovation signature ``G_k = H_k (E − F_{k−1})`` and the filter response
    ``F_k = F_{k−1} + K_k G_k`` (``Φ = I``) give ``d = Σ Gᵀ S⁻¹ γ`` and
    ``C = Σ Gᵀ S⁻¹ G``; the statistic is ``dᵀ (C + Q_jump⁻¹)⁻¹ d`` (the jump prior regularizes
    directions the window does not observe).  On an alarm the state is corrected,
    ``x += (E − F) ν̂``, ``P += (E − F) (C + Q_jump⁻¹)⁻¹ (E − F)ᵀ``.
``run_known_time``
    Covariance restoration at given event times (a release signal, or the oracle that knows the
    simulated change time).  With no event times it is the plain filter.

All start like the switching filter (:func:`~.changes.start_filter`), step
:class:`~.changes.Channel` engine states and return a :class:`~.changes.ChangeRun`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .changes import (
    ChangeMethod,
    ChangeRun,
    StartedFilter,
    SwitchingConfig,
    begin_change_run,
)
from .inputs import FilterInputs
from .layout import INDUCED, PERMANENT

__all__ = ["run_cusum", "run_glr", "run_known_time"]


def run_known_time(
    inputs: FilterInputs,
    config: SwitchingConfig | None = None,
    event_times_s: tuple[float, ...] = (),
    progress: Callable[[float], None] | None = None,
    started: StartedFilter | None = None,
) -> ChangeRun:
    """Heading filter with covariance restoration at known event times (the oracle)."""
    su = begin_change_run(inputs, config, started, event_times_s)
    cfg, lay, out, sf, known, Qj, ch = (su.config, su.layout, su.out, su.started, su.known,
                                        su.jump_cov, su.channel)
    N = len(inputs)
    det: list[tuple[int, float]] = []
    for k in range(sf.start, N):
        if k in known:
            ch.restore(Qj)
            det.append((k, 1.0))
        nis, g, _ = ch.step(inputs, k)
        out.nis[k], out.gated[k] = nis, g
        out.prob[k] = 1.0 if k in known else 0.0
        out.store(k, ch.x, ch.P, ch)
        if progress is not None and k % 5000 == 0:
            progress(k / N)
    return out.finish(inputs, lay, det, cfg.settle_s, ChangeMethod.KNOWN_TIME)


def run_cusum(
    inputs: FilterInputs,
    config: SwitchingConfig | None = None,
    event_times_s: tuple[float, ...] = (),
    progress: Callable[[float], None] | None = None,
    started: StartedFilter | None = None,
) -> ChangeRun:
    """Heading filter + CUSUM on NIS + covariance reset (see module docstring).

    ``change_prob`` holds ``g_k / threshold`` clipped to [0, 1].
    """
    su = begin_change_run(inputs, config, started, event_times_s)
    cfg, lay, out, sf, known, Qj, ch = (su.config, su.layout, su.out, su.started, su.known,
                                        su.jump_cov, su.channel)
    N = len(inputs)
    t = inputs.time_s
    g = 0.0
    last = -np.inf
    det: list[tuple[int, float]] = []
    for k in range(sf.start, N):
        if k in known:
            ch.restore(Qj)
            det.append((k, 1.0))
            g = 0.0
            last = t[k]
        nis, gated, _ = ch.step(inputs, k)
        out.nis[k], out.gated[k] = nis, gated
        if np.isfinite(nis):
            g = max(0.0, g + min(nis, cfg.cusum_nis_cap) - 3.0 - cfg.cusum_drift)
        if g > cfg.cusum_threshold and t[k] - last >= cfg.rearm_s:
            ch.restore(Qj)
            det.append((k, 1.0))
            g = 0.0
            last = t[k]
        out.prob[k] = min(g / cfg.cusum_threshold, 1.0)
        out.store(k, ch.x, ch.P, ch)
        if progress is not None and k % 5000 == 0:
            progress(k / N)
    return out.finish(inputs, lay, det, cfg.settle_s, ChangeMethod.EKF_CUSUM)


def run_glr(
    inputs: FilterInputs,
    config: SwitchingConfig | None = None,
    event_times_s: tuple[float, ...] = (),
    progress: Callable[[float], None] | None = None,
    started: StartedFilter | None = None,
) -> ChangeRun:
    """Heading filter + windowed Willsky–Jones GLR with state correction (module docstring).

    ``change_prob`` holds the largest window statistic / threshold, clipped to [0, 1].
    """
    su = begin_change_run(inputs, config, started, event_times_s)
    cfg, lay, out, sf, known, Qj, ch = (su.config, su.layout, su.out, su.started, su.known,
                                        su.jump_cov, su.channel)
    n = lay.size
    N = len(inputs)
    idx = np.r_[np.arange(n)[INDUCED], np.arange(n)[PERMANENT]]
    q = len(idx)
    E = np.zeros((n, q))
    E[idx, np.arange(q)] = 1.0
    Qj_inv = np.diag(1.0 / np.diag(Qj)[idx])
    t = inputs.time_s
    dt = inputs.dt_s[1:]
    dt_med = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 1.0
    L = max(2, int(round(cfg.glr_window_s / dt_med)))
    # candidate stacks (oldest first): F (c, n, q), C (c, q, q), d (c, q)
    F = np.zeros((0, n, q))
    C = np.zeros((0, q, q))
    d = np.zeros((0, q))
    last = -np.inf
    det: list[tuple[int, float]] = []
    for k in range(sf.start, N):
        if k in known:
            ch.restore(Qj)
            det.append((k, 1.0))
            F, C, d = F[:0], C[:0], d[:0]
            last = t[k]
        # a new candidate onset at this sample
        F = np.concatenate([F, np.zeros((1, n, q))])[-L:]
        C = np.concatenate([C, np.zeros((1, q, q))])[-L:]
        d = np.concatenate([d, np.zeros((1, q))])[-L:]
        nis, gated, ll = ch.step(inputs, k)
        out.nis[k], out.gated[k] = nis, gated
        stat = 0.0
        if np.isfinite(ll):
            H, S, nu = ch.H, ch.S, ch.nu
            Si = np.linalg.inv(S)
            G = np.einsum("mi,cij->cmj", H, E[None] - F)  # (c, 3, q)
            GtSi = np.einsum("cmj,mr->cjr", G, Si)  # (c, q, 3)
            C = C + np.einsum("cjr,crl->cjl", GtSi, G)
            d = d + GtSi @ nu
            if not gated:
                assert ch.info is not None and ch.info.gain is not None
                K = ch.info.gain  # gain of the update just taken
                F = F + np.einsum("im,cmj->cij", K, G)
            A = C + Qj_inv
            nu_hat = np.linalg.solve(A, d[..., None])[..., 0]
            stats = np.einsum("cj,cj->c", d, nu_hat)
            j = int(np.argmax(stats))
            stat = float(stats[j])
            if stat > cfg.glr_threshold and t[k] - last >= cfg.rearm_s:
                M = E - F[j]
                ch.x[:] += M @ nu_hat[j]
                ch.P[:] += M @ np.linalg.inv(A[j]) @ M.T
                ch.P[:] = 0.5 * (ch.P + ch.P.T)
                ch.reanchor()
                det.append((k, 1.0))
                last = t[k]
                F, C, d = F[:0], C[:0], d[:0]
        out.prob[k] = min(stat / cfg.glr_threshold, 1.0)
        out.store(k, ch.x, ch.P, ch)
        if progress is not None and k % 5000 == 0:
            progress(k / N)
    return out.finish(inputs, lay, det, cfg.settle_s, ChangeMethod.GLR)

