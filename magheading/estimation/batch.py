"""Batch maximum-a-posteriori fit of the static Poisson problem over a window (Gauss–Newton).

Over a short window the coefficients are constant and the heading is ``ψ₀`` plus the integrated
rate input (times ``1 + s`` with the scale-factor state), so the 15 (or more with the optional
rate-bias and scale-factor states) parameters at the window start can be fitted by
regularized Gauss–Newton with all residuals linearized at the *same* point.  That makes the
posterior information honest in the weakly observable directions (the EKF linearized at moving
estimates is not), and it is the start of the default :class:`~.ekf.FilterKind.ANCHORED`
estimator.  The same fit over a whole flight is the ``batch`` baseline (full 3×3 + hard iron).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..frames import wrap_angle
from ._jit import jit
from .layout import FIELD, HEADING, INCLINATION
from .models import measurement_model

__all__ = ["BatchFit", "fit_window", "cumulative_offsets", "turned_angle"]


@jit
def whitened_residuals(
    theta: np.ndarray,
    z: np.ndarray,
    pitch: np.ndarray,
    roll: np.ndarray,
    att_jac: np.ndarray,
    rates: np.ndarray,
    cum: np.ndarray,
    tk: np.ndarray,
    mag_var: float,
    att_var: np.ndarray,
    bias_idx: int,
    lag_idx: int,
    res: np.ndarray,
    jac: np.ndarray,
    turned: np.ndarray,
    scale_idx: int,
    att_idx: int,
    eddy_idx: int = -1,
) -> None:
    """Whitened residuals ``L⁻¹(z − h)`` (3N,) and their Jacobian ``−L⁻¹H`` (3N, n), in place.

    ``cum`` (N, 3): known heading/inclination/field offsets from the window start; ``tk`` (N,):
    time since the window start (for the rate-bias column); ``turned`` (N,): the heading-rate
    input's integral since the window start (for the scale-factor column, ``scale_idx``; unused
    when −1); with the attitude-error states (``att_idx``, −1: none) ``cum`` has two more
    columns, their offsets from the window start (the fit's random-walk knots); the residual
    uses the attitude
    ``pitch``, ``roll``, the Jacobian and ``R = L Lᵀ`` the smoothed ``att_jac`` (N, 2).  Rows of
    samples with a NaN measurement are zero.  ``eddy_idx``: the eddy-current block (−1: none;
    constants over the window).
    """
    n = theta.shape[0]
    h = np.zeros(3)
    H = np.zeros((3, n))
    J = np.zeros((3, 2))
    H2 = np.zeros((3, n))
    J2 = np.zeros((3, 2))
    xk = theta.copy()
    for k in range(z.shape[0]):
        r0 = 3 * k
        if not (np.isfinite(z[k, 0]) and np.isfinite(z[k, 1]) and np.isfinite(z[k, 2])):
            for i in range(3):
                res[r0 + i] = 0.0
                for j in range(n):
                    jac[r0 + i, j] = 0.0
            continue
        for i in range(n):
            xk[i] = theta[i]
        xk[HEADING] += cum[k, 0]
        if bias_idx >= 0:
            xk[HEADING] -= theta[bias_idx] * tk[k]
        if scale_idx >= 0:
            xk[HEADING] += theta[scale_idx] * turned[k]
        if att_idx >= 0 and cum.shape[1] >= 5:
            xk[att_idx] += cum[k, 3]
            xk[att_idx + 1] += cum[k, 4]
        xk[INCLINATION] += cum[k, 1]
        xk[FIELD] += cum[k, 2]
        measurement_model(xk, att_jac[k, 0], att_jac[k, 1], rates[k, 0], rates[k, 1],
                          rates[k, 2], bias_idx, lag_idx, att_idx, h, H, J, eddy_idx)
        measurement_model(xk, pitch[k], roll[k], rates[k, 0], rates[k, 1], rates[k, 2],
                          bias_idx, lag_idx, att_idx, h, H2, J2, eddy_idx)
        if bias_idx >= 0:
            for i in range(3):
                H[i, bias_idx] -= tk[k] * H[i, HEADING]
        if scale_idx >= 0:
            for i in range(3):
                H[i, scale_idx] += turned[k] * H[i, HEADING]
        R = np.zeros((3, 3))
        for i in range(3):
            R[i, i] += mag_var
            for j in range(3):
                R[i, j] += J[i, 0] * J[j, 0] * att_var[0] + J[i, 1] * J[j, 1] * att_var[1]
        L = np.linalg.cholesky(R)
        e = z[k] - h
        # forward substitution L y = e and L Y = H
        for i in range(3):
            acc = e[i]
            for m in range(i):
                acc -= L[i, m] * res[r0 + m]
            res[r0 + i] = acc / L[i, i]
            for j in range(n):
                acc = H[i, j]
                for m in range(i):
                    acc -= L[i, m] * (-jac[r0 + m, j])
                jac[r0 + i, j] = -acc / L[i, i]


def cumulative_offsets(
    rates: np.ndarray, dt: np.ndarray, increments: np.ndarray, start: int
) -> tuple[np.ndarray, np.ndarray]:
    """Known offsets of heading, inclination and field from sample ``start`` onwards.

    Returns ``(cum (N−start, 3), tk (N−start,))``; ``cum[0] = 0``.  (The heading-rate input's
    part of ``cum[:, 0]`` alone is :func:`turned_angle`.)
    """
    step = increments[start:].copy()
    step[:, 0] += rates[start:, 0] * dt[start:]
    step[0] = 0.0
    cum = np.cumsum(step, axis=0)
    tk = np.cumsum(np.r_[0.0, dt[start + 1 :]])
    return cum, tk


def turned_angle(rates: np.ndarray, dt: np.ndarray, start: int) -> np.ndarray:
    """The heading-rate input integrated from sample ``start`` on, rad (N−start,), 0 at
    ``start``: what the scale-factor state multiplies (NaN rates count as no turn)."""
    step = np.nan_to_num(np.asarray(rates, float)[start:, 0] * np.asarray(dt, float)[start:])
    if step.size:
        step[0] = 0.0
    return np.cumsum(step)


@dataclass(frozen=True)
class BatchFit:
    """Result of :func:`fit_window`.

    Attributes
    ----------
    theta : ndarray (n,)
        MAP estimate at the window start.
    covariance : ndarray (n, n)
        Posterior covariance of ``theta`` (prior + data information at the fit, knots
        marginalized out when present).
    cost : float
        Final data cost (sum of whitened squared residuals).
    prior_cost : float
        Final prior penalty (including the random-walk penalty of the knots).
    n_used : int
        Measurements used.
    iterations : int
        Function evaluations of the best start.
    offsets : ndarray (N, 3)
        Fitted random-walk offsets of heading, inclination and field at each window sample
        (zeros without knots); the state at sample k is ``theta`` moved by ``cum[k] + offsets[k]``.
    """

    theta: np.ndarray
    covariance: np.ndarray
    cost: float
    prior_cost: float
    n_used: int
    iterations: int
    offsets: np.ndarray

    def state_at(self, k: int, cum: np.ndarray, tk: np.ndarray, bias_idx: int = -1,
                 scale_idx: int = -1, turned: np.ndarray | None = None,
                 att_idx: int = -1) -> np.ndarray:
        """The fitted state at window sample ``k`` (``turned``: :func:`turned_angle` at the
        fitted samples, needed with ``scale_idx``; the attitude errors with their offsets)."""
        x = self.theta.copy()
        if att_idx >= 0 and self.offsets.shape[1] >= 5:
            x[att_idx:att_idx + 2] += self.offsets[k, 3:5]
        x[HEADING] = wrap_angle(x[HEADING] + cum[k, 0] + self.offsets[k, 0]
                                - (x[bias_idx] * tk[k] if bias_idx >= 0 else 0.0)
                                + (x[scale_idx] * turned[k]
                                   if scale_idx >= 0 and turned is not None else 0.0))
        x[INCLINATION] += cum[k, 1] + self.offsets[k, 1]
        x[FIELD] += cum[k, 2] + self.offsets[k, 2]
        return x


def _knot_weights(tk: np.ndarray, spacing_s: float) -> np.ndarray:
    """Linear-interpolation weights (N, K) of knots 1…K (knot 0 at the window start is fixed)."""
    span = float(tk[-1]) if tk.size else 0.0
    k = max(1, int(np.ceil(span / spacing_s))) if span > 0 else 0
    if k == 0:
        return np.zeros((tk.size, 0))
    knots = np.linspace(0.0, span, k + 1)
    eye = np.eye(k + 1)
    w = np.column_stack([np.interp(tk, knots, eye[j]) for j in range(1, k + 1)])
    return w


def fit_window(
    theta0: np.ndarray,
    P0: np.ndarray,
    z: np.ndarray,
    pitch: np.ndarray,
    roll: np.ndarray,
    att_jac: np.ndarray,
    rates: np.ndarray,
    cum: np.ndarray,
    tk: np.ndarray,
    mag_var: float,
    att_var: np.ndarray,
    bias_idx: int = -1,
    lag_idx: int = -1,
    heading_offsets_rad: np.ndarray | None = None,
    max_iterations: int = 40,
    knot_spacing_s: float | None = None,
    walk_rates: np.ndarray | None = None,
    accept_cost_factor: float = 1.5,
    guess: np.ndarray | None = None,
    scale_idx: int = -1,
    turned: np.ndarray | None = None,
    att_idx: int = -1,
    eddy_idx: int = -1,
) -> BatchFit:
    """Regularized nonlinear least-squares MAP fit (scipy's Levenberg–Marquardt), multi-start.

    Parameters
    ----------
    theta0 : ndarray (n,)
        Prior mean at the window start.
    P0 : ndarray (n, n)
        Prior covariance; states with zero prior variance are held fixed.
    z, pitch, roll, att_jac, rates, cum, tk
        Window data (see :func:`whitened_residuals`).
    heading_offsets_rad : ndarray | None
        Start points of the heading relative to ``theta0`` (default: 0, ±15°, ±30°, ±45°, ±60°),
        a guard against the local minima of the heading.
    knot_spacing_s : float | None
        When given, heading, inclination and field may wander over the window: piecewise-linear
        offsets with knots this far apart, penalized as random walks with intensities
        ``walk_rates`` (3,) (rad²/s, rad²/s, nT²/s).  This keeps an unmapped crustal anomaly
        crossed during the window from biasing the coefficients.
    accept_cost_factor : float
        Stop trying further heading starts once the data cost is below this many times its
        expectation (3 per measurement).
    guess : ndarray (n,) | None
        A first start point at the window start (a previous fit of the same window's first
        part); the heading starts of ``heading_offsets_rad`` follow only if its data cost is not
        acceptable.
    scale_idx : int
        Position of the heading-rate scale-factor state (−1: none).
    turned : ndarray (N,) | None
        The heading-rate input integrated from the window start (:func:`turned_angle`),
        needed with ``scale_idx``.
    att_idx : int
        Position of the attitude-error states (−1: none).  With them and ``knot_spacing_s``,
        ``walk_rates`` has five entries: the last two are the random-walk intensities of the
        two states over the window (rad²/s; their Gauss–Markov intensity, the window being
        short against its time constant).
    eddy_idx : int
        Position of the eddy-current block (−1: none); fitted as constants like the
        coefficients.
    """
    from scipy.optimize import least_squares

    n = theta0.size
    free = np.flatnonzero(np.diag(P0) > 0)
    P0f = P0[np.ix_(free, free)]
    Lp_inv = np.linalg.inv(np.linalg.cholesky(P0f))
    if heading_offsets_rad is None:
        heading_offsets_rad = np.radians([0.0, 15, -15, 30, -30, 45, -45, 60, -60])
    N = z.shape[0]
    res = np.zeros(3 * N)
    jac = np.zeros((3 * N, n))
    hcol = int(np.flatnonzero(free == HEADING)[0]) if HEADING in free else -1
    nf = free.size
    # the states that may wander over the window, in the column order of ``cum_eff``
    chans = (HEADING, INCLINATION, FIELD) + ((att_idx, att_idx + 1) if att_idx >= 0 else ())
    if knot_spacing_s and walk_rates is not None:
        if len(walk_rates) != len(chans):
            raise ValueError(f"fit_window: walk_rates needs {len(chans)} entries (heading, "
                             "inclination, field and, with att_idx, two attitude errors), got "
                             f"{len(walk_rates)}")
        W = _knot_weights(tk, knot_spacing_s)
        walk_cols = [c for c, q in zip(chans, walk_rates, strict=True) if q > 0 and c in free]
        walk_q = [float(walk_rates[chans.index(c)]) for c in walk_cols]
    else:
        W = np.zeros((N, 0))
        walk_cols, walk_q = [], []
    K = W.shape[1]
    nk = K * len(walk_cols)
    if K:
        knot_t = np.linspace(0.0, float(tk[-1]), K + 1)
        dk = np.diff(knot_t)
        D = np.eye(K) - np.eye(K, k=-1)  # successive differences, knot 0 = 0
    cum_eff = np.zeros((N, len(chans)))
    cum_eff[:, :3] = cum
    if scale_idx >= 0 and turned is None:
        raise ValueError("fit_window: the scale-factor state needs the turned angle")
    turned_a = (np.zeros(N) if turned is None
                else np.ascontiguousarray(np.asarray(turned, float)))

    def offsets_of(v: np.ndarray) -> np.ndarray:
        off = np.zeros((N, len(chans)))
        for i, c in enumerate(walk_cols):
            off[:, chans.index(c)] = W @ v[nf + i * K : nf + (i + 1) * K]
        return off

    def full(v: np.ndarray) -> np.ndarray:
        th = theta0.copy()
        th[free] = v[:nf]
        return th

    def prior_dev(v: np.ndarray) -> np.ndarray:
        d = v[:nf] - theta0[free]
        if hcol >= 0:
            d[hcol] = wrap_angle(d[hcol])
        return d

    def walk_res(v: np.ndarray) -> np.ndarray:
        out = []
        for i, q in enumerate(walk_q):
            out.append((D @ v[nf + i * K : nf + (i + 1) * K]) / np.sqrt(q * dk))
        return np.concatenate(out) if out else np.zeros(0)

    def evaluate(v: np.ndarray) -> None:
        cum_eff[:] = offsets_of(v)
        cum_eff[:, :3] += cum
        whitened_residuals(full(v), z, pitch, roll, att_jac, rates, cum_eff, tk, mag_var,
                           att_var, bias_idx, lag_idx, res, jac, turned_a, scale_idx, att_idx,
                           eddy_idx)

    def fun(v: np.ndarray) -> np.ndarray:
        evaluate(v)
        return np.concatenate([res, Lp_inv @ prior_dev(v), walk_res(v)])

    def jacf(v: np.ndarray) -> np.ndarray:
        evaluate(v)
        blocks = [jac[:, free]]
        for c in walk_cols:
            blocks.append((jac[:, c].reshape(N, 3)[:, :, None] * W[:, None, :]).reshape(3 * N, K))
        top = np.hstack(blocks)
        pri = np.hstack([Lp_inv, np.zeros((nf, nk))])
        rows = [top, pri]
        for i, q in enumerate(walk_q):
            blk = np.zeros((K, nf + nk))
            blk[:, nf + i * K : nf + (i + 1) * K] = D / np.sqrt(q * dk)[:, None]
            rows.append(blk)
        return np.vstack(rows)

    scale = np.concatenate([np.sqrt(np.diag(P0f))]
                           + [np.full(K, np.sqrt(q * max(float(tk[-1]), 1.0))) for q in walk_q])
    best: BatchFit | None = None
    starts: list[np.ndarray] = []
    if guess is not None and np.all(np.isfinite(guess)):
        starts.append(np.concatenate([np.asarray(guess, float)[free], np.zeros(nk)]))
    for off in heading_offsets_rad:
        v0 = np.concatenate([theta0[free], np.zeros(nk)])
        if hcol >= 0:
            v0[hcol] = wrap_angle(v0[hcol] + off)
        starts.append(v0)
    for v0 in starts:
        sol = least_squares(fun, v0, jac=jacf, method="lm", x_scale=scale,
                            max_nfev=max_iterations * 5, xtol=1e-10, ftol=1e-12, gtol=1e-10)
        th = full(sol.x)
        th[HEADING] = wrap_angle(th[HEADING])
        r_all = fun(sol.x)
        cost = float(res @ res)
        pen = float(r_all[3 * N :] @ r_all[3 * N :])
        Jf = jacf(sol.x)
        info = Jf.T @ Jf
        cov_v = np.linalg.pinv(info)
        cov = np.zeros((n, n))
        cov[np.ix_(free, free)] = cov_v[:nf, :nf]
        cov = 0.5 * (cov + cov.T)
        used = int(np.all(np.isfinite(z), axis=1).sum())
        fit = BatchFit(th, cov, cost, pen, used, int(sol.nfev), offsets_of(sol.x))
        if best is None or fit.cost + fit.prior_cost < best.cost + best.prior_cost:
            best = fit
        # a start that explains the data to within noise needs no other starts
        if best.cost < accept_cost_factor * 3.0 * max(best.n_used, 1):
            break
    assert best is not None
    return best
