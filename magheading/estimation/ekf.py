"""Heading filters: the paper's 15-state EKF and the default anchored (first-estimate) filter.

Two kinds share one compiled step (:func:`~.kalman.ekf_step`):

``FilterKind.EKF``
    The discrete EKF of the paper: Jacobians at the current estimate.  Known to be overconfident
    when it starts far from the truth (false observability, SPEC §3).
``FilterKind.ANCHORED`` (default)
    Starts like the EKF; at the end of a start window (``start_window_s``) it fits the window by
    Gauss–Newton MAP with all residuals linearized at one point (multi-start in heading), then
    re-filters from the window start with the Jacobians of the parameter blocks anchored at that
    fit (first-estimate Jacobians: the unobservable directions stay fixed, so the filter gains no
    spurious information in them) and carries on causally.  Outputs during the start window are
    the plain EKF's.

Streaming (:class:`HeadingFilter`) and batch (:func:`run_filter`) use the same step, so a log
fed sample by sample gives the same estimates as the batch run.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.stats import chi2

from ..frames import tilt_compensated_heading
from ._jit import jit
from .batch import cumulative_offsets, fit_window
from .inputs import FilterInputs
from .kalman import (
    MODE_ANCHORED,
    MODE_COVARIANCE,
    MODE_EKF,
    ekf_step,
    run_sequence,
)
from .layout import FIELD, HEADING, INCLINATION, INDUCED, PERMANENT, StateLayout

__all__ = [
    "FilterKind",
    "FilterConfig",
    "FilterState",
    "FilterResult",
    "HeadingFilter",
    "initial_state",
    "run_filter",
    "anchored_restart",
    "jacobian_attitude",
    "smoothed_attitude",
]


class FilterKind(str, enum.Enum):
    """Estimator variants of :func:`run_filter`."""

    EKF = "ekf"
    ANCHORED = "anchored"


@dataclass(frozen=True)
class FilterConfig:
    """Tuning of the heading filters (documented defaults; degrees/nT at this boundary).

    Priors (1σ): heading 20°, inclination 0.5°, field 300 nT, induced coefficients 0.1,
    permanent field 5000 nT — the values of SPEC §3.  Random walks are intensities per √s; the
    inclination and field walks (0.01°/√s, 5 nT/√s) cover an unmapped crustal anomaly crossed
    at 60 m/s.  Innovations beyond the ``gate_probability`` χ²(3) quantile are rejected, but
    never more than ``max_consecutive_gated`` in a row (then the update is taken: a persistent
    disagreement is the model's problem, not an outlier).
    """

    kind: FilterKind = FilterKind.ANCHORED
    heading_sigma0_deg: float = 20.0
    inclination_sigma0_deg: float = 0.5
    field_sigma0_nT: float = 300.0
    induced_sigma0: float = 0.1
    permanent_sigma0_nT: float = 5000.0
    induced_prior: tuple[float, ...] = (0.0,) * 9
    permanent_prior_nT: tuple[float, float, float] = (0.0, 0.0, 0.0)
    heading_rw_deg_rts: float = 0.02
    inclination_rw_deg_rts: float = 0.01
    field_rw_nT_rts: float = 5.0
    induced_rw_rts: float = 1e-6
    permanent_rw_nT_rts: float = 0.05
    mag_noise_nT: float = 10.0
    attitude_noise_deg: float = 0.05
    gate_probability: float = 0.99999
    max_consecutive_gated: int = 20
    fix_field: bool = False
    fix_inclination: bool = False
    yaw_rate_bias: bool = False
    yaw_rate_bias_sigma0_dps: float = 0.05
    yaw_rate_bias_rw_dps_rts: float = 1e-5
    lag: bool = False
    lag_prior_s: float = 0.0
    lag_sigma0_s: float = 0.3
    start_window_s: float = 120.0
    init_samples: int = 10
    jacobian_attitude_window_s: float = 40.0
    window_knot_spacing_s: float = 5.0
    steady_tilt_deg: float = 2.0
    steady_reference_s: float = 30.0

    def __post_init__(self) -> None:
        for name in ("heading_sigma0_deg", "inclination_sigma0_deg", "field_sigma0_nT",
                     "induced_sigma0", "permanent_sigma0_nT", "mag_noise_nT"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FilterConfig.{name} must be > 0, got {getattr(self, name)}")
        if len(self.induced_prior) != 9:
            raise ValueError("FilterConfig.induced_prior needs the 9 values a b c d e f g h k")
        if not 0 < self.gate_probability <= 1:
            raise ValueError("FilterConfig.gate_probability must be in (0, 1]")
        if self.start_window_s <= 0:
            raise ValueError("FilterConfig.start_window_s must be > 0")
        if self.jacobian_attitude_window_s < 0:
            raise ValueError("FilterConfig.jacobian_attitude_window_s must be >= 0")

    def jacobian_attitude_samples(self, dt_s: float) -> int:
        """Samples of the attitude smoother for a sampling interval ``dt_s``."""
        if not dt_s > 0:
            return 1
        return max(1, int(round(self.jacobian_attitude_window_s / dt_s)))

    @property
    def layout(self) -> StateLayout:
        return StateLayout(yaw_rate_bias=self.yaw_rate_bias, lag=self.lag)

    @property
    def gate(self) -> float:
        return np.inf if self.gate_probability >= 1 else float(chi2.ppf(self.gate_probability, 3))

    @property
    def q_rate(self) -> np.ndarray:
        """Random-walk intensities per state, unit²/s."""
        lay = self.layout
        q = np.zeros(lay.size)
        q[HEADING] = np.radians(self.heading_rw_deg_rts) ** 2
        q[INCLINATION] = 0.0 if self.fix_inclination else np.radians(self.inclination_rw_deg_rts) ** 2
        q[FIELD] = 0.0 if self.fix_field else self.field_rw_nT_rts**2
        q[INDUCED] = self.induced_rw_rts**2
        q[PERMANENT] = self.permanent_rw_nT_rts**2
        if self.yaw_rate_bias:
            q[lay.bias_index] = np.radians(self.yaw_rate_bias_rw_dps_rts) ** 2
        return q

    @property
    def att_var(self) -> np.ndarray:
        return np.full(2, np.radians(self.attitude_noise_deg) ** 2)


@dataclass
class FilterState:
    """Evolving state of a filter (save with :meth:`to_dict`, restore with :meth:`from_dict`)."""

    x: np.ndarray
    P: np.ndarray
    x_lin: np.ndarray
    mode: int = MODE_EKF
    n_steps: int = 0
    n_gated: int = 0

    def copy(self) -> FilterState:
        return FilterState(self.x.copy(), self.P.copy(), self.x_lin.copy(), self.mode,
                           self.n_steps, self.n_gated)

    def to_dict(self) -> dict[str, Any]:
        return {"x": self.x.tolist(), "P": self.P.tolist(), "x_lin": self.x_lin.tolist(),
                "mode": self.mode, "n_steps": self.n_steps, "n_gated": self.n_gated}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FilterState:
        return cls(np.asarray(d["x"], float), np.asarray(d["P"], float),
                   np.asarray(d["x_lin"], float), int(d["mode"]), int(d["n_steps"]),
                   int(d["n_gated"]))


@jit
def _line_end(y: np.ndarray, end: int, m: int) -> float:
    """End point of the least-squares line through ``y[end-m+1 : end+1]``."""
    if m <= 1:
        return y[end]
    s1 = m * (m - 1) / 2.0
    s2 = (m - 1) * m * (2 * m - 1) / 6.0
    sy = 0.0
    sxy = 0.0
    for j in range(m):
        v = y[end - m + 1 + j]
        sy += v
        sxy += j * v
    slope = (m * sxy - s1 * sy) / (m * s2 - s1 * s1)
    return (sy - slope * s1) / m + slope * (m - 1)


@jit
def _ici_end(y: np.ndarray, end: int, max_m: int, noise: float) -> float:
    """Adaptive end-point estimate at ``end`` (intersection of confidence intervals, Γ = 2)."""
    if noise <= 0.0 or max_m <= 2:
        return _line_end(y, end, min(max(max_m, 1), end + 1))
    lo = -np.inf
    hi = np.inf
    chosen = y[end]
    m = 2
    while m <= max_m:
        mm = min(m, end + 1)
        est = _line_end(y, end, mm)
        sig = noise * np.sqrt((4.0 * mm - 2.0) / (mm * (mm + 1.0)))
        lo = max(lo, est - 2.0 * sig)
        hi = min(hi, est + 2.0 * sig)
        if lo > hi:
            break
        chosen = est
        m *= 2
    return chosen


@jit
def _smooth_series(y: np.ndarray, max_m: int, noise: float, out: np.ndarray) -> None:
    for k in range(y.shape[0]):
        out[k] = _ici_end(y, k, max_m, noise)


def smoothed_attitude(
    pitch_rad: np.ndarray, roll_rad: np.ndarray, samples: int, noise_rad: float | None = None
) -> np.ndarray:
    """Causal smoothed attitude for the anchored Jacobian, shape (N, 2), rad.

    End points of least-squares straight lines through past samples: no lag on ramps, white-noise
    variance reduced by about ``4/M`` for ``M`` samples.  With ``noise_rad`` the window adapts per
    sample by the intersection-of-confidence-intervals rule over ``M = 2, 4, 8, … samples``:
    long windows while the attitude is steady, short ones in manoeuvres.  Why: the Jacobian
    evaluated at a noisy attitude creates spurious information in the directions that only real
    tilts make observable (level flight) — the errors-in-variables bias of a plug-in Fisher
    information — and steady flight is exactly where that matters.  Without ``noise_rad`` the
    window is fixed at ``samples``.
    """
    att = np.ascontiguousarray(np.column_stack([pitch_rad, roll_rad]), dtype=float)
    out = np.empty_like(att)
    noise = -1.0 if noise_rad is None else float(noise_rad)
    for c in range(2):
        col = np.ascontiguousarray(att[:, c])
        res = np.empty(col.size)
        _smooth_series(col, int(samples), noise, res)
        out[:, c] = res
    return out


def jacobian_attitude(
    pitch_rad: np.ndarray, roll_rad: np.ndarray, config: FilterConfig, dt_s: float
) -> np.ndarray:
    """Attitude inputs of the anchored Jacobian, shape (N, 5).

    Columns: ICI-smoothed pitch and roll (:func:`smoothed_attitude`), a slow reference of them
    (exponential average with time constant ``steady_reference_s``) and a steady-flight flag (1
    when both smoothed angles stay within ``steady_tilt_deg`` of the reference).  In steady
    flight the heading offset is unobservable and the filter is kept from learning it.
    """
    sm = smoothed_attitude(pitch_rad, roll_rad, config.jacobian_attitude_samples(dt_s),
                           np.radians(config.attitude_noise_deg))
    n = sm.shape[0]
    out = np.zeros((n, 5))
    out[:, :2] = sm
    if n == 0:
        return out
    alpha = 1.0 - np.exp(-dt_s / config.steady_reference_s) if dt_s > 0 else 1.0
    from scipy.signal import lfilter

    for c in range(2):
        y, _ = lfilter([alpha], [1.0, alpha - 1.0], sm[:, c], zi=[(1.0 - alpha) * sm[0, c]])
        out[:, 2 + c] = y
    thr = np.radians(config.steady_tilt_deg)
    if config.steady_tilt_deg > 0:
        out[:, 4] = (np.abs(sm[:, 0] - out[:, 2]) < thr) & (np.abs(sm[:, 1] - out[:, 3]) < thr)
    return out


def initial_state(inputs: FilterInputs, config: FilterConfig) -> tuple[np.ndarray, np.ndarray]:
    """Prior mean and covariance at the first sample.

    The heading comes from the first ``init_samples`` measurements, compensated with the prior
    coefficients and tilt-compensated with the attitude reference (never from the INS yaw);
    inclination and field from the field model at the first position.
    """
    lay = config.layout
    x = lay.zeros()
    A0 = np.asarray(config.induced_prior, float).reshape(3, 3)
    p0 = np.asarray(config.permanent_prior_nT, float)
    m = min(max(config.init_samples, 1), len(inputs))
    z = inputs.mag_nT[:m]
    ok = np.all(np.isfinite(z), axis=1)
    if not ok.any():
        idx = np.flatnonzero(np.all(np.isfinite(inputs.mag_nT), axis=1))
        if idx.size == 0:
            raise ValueError("no finite magnetometer sample in the log")
        raise ValueError(f"the first {m} magnetometer samples are NaN (first good row {idx[0]})")
    corrected = np.linalg.solve(np.eye(3) + A0, (z - p0).T).T
    psi = tilt_compensated_heading(corrected, inputs.pitch_rad[:m], inputs.roll_rad[:m])
    cum, _ = cumulative_offsets(inputs.rates_rad_s, inputs.dt_s, inputs.increments, 0)
    psi0 = psi - cum[:m, 0]
    x[HEADING] = np.arctan2(np.mean(np.sin(psi0[ok])), np.mean(np.cos(psi0[ok])))
    x[INCLINATION] = inputs.prior.inclination_rad[0]
    x[FIELD] = inputs.prior.total_nT[0]
    x[INDUCED] = A0.ravel()
    x[PERMANENT] = p0
    var = np.zeros(lay.size)
    var[HEADING] = np.radians(config.heading_sigma0_deg) ** 2
    var[INCLINATION] = 0.0 if config.fix_inclination else np.radians(config.inclination_sigma0_deg) ** 2
    var[FIELD] = 0.0 if config.fix_field else config.field_sigma0_nT**2
    var[INDUCED] = config.induced_sigma0**2
    var[PERMANENT] = config.permanent_sigma0_nT**2
    if config.yaw_rate_bias:
        var[lay.bias_index] = np.radians(config.yaw_rate_bias_sigma0_dps) ** 2
    if config.lag:
        x[lay.lag_index] = config.lag_prior_s
        var[lay.lag_index] = config.lag_sigma0_s**2
    return x, np.diag(var)


@dataclass(frozen=True)
class FilterResult:
    """Output of :func:`run_filter`: one row per input sample.

    Attributes
    ----------
    layout : StateLayout
    x : ndarray (N, n)
        Estimates after each sample's update (heading wrapped).
    sigma : ndarray (N, n)
        Square roots of the covariance diagonal.
    nis : ndarray (N,)
        Normalized innovation squared (NaN where no measurement was used).
    gated : ndarray (N,) bool
        Measurement rejected (gate, NaN input or non-PD innovation covariance).
    warmup : ndarray (N,) bool
        Sample belongs to the start window (outputs from the plain EKF).
    final_state : FilterState
    P_final : ndarray (n, n)
    notes : tuple of str
    """

    layout: StateLayout
    x: np.ndarray
    sigma: np.ndarray
    nis: np.ndarray
    gated: np.ndarray
    warmup: np.ndarray
    final_state: FilterState
    notes: tuple[str, ...] = field(default_factory=tuple)


class HeadingFilter:
    """Streaming heading filter: one sample in, estimate out.

    Parameters
    ----------
    config : FilterConfig
    x0, P0 : ndarray
        Prior (see :func:`initial_state`).

    Notes
    -----
    ``step`` returns the new estimate and leaves the previous :attr:`state` object untouched
    (a new :class:`FilterState` is created per step), so callers may keep old states.
    For ``FilterKind.ANCHORED`` the filter buffers the start window and switches to the
    anchored mode when it is complete.
    """

    def __init__(self, config: FilterConfig, x0: np.ndarray, P0: np.ndarray) -> None:
        self.config = config
        self.layout = config.layout
        self._q = config.q_rate
        self._att = config.att_var
        self._gate = config.gate
        self._extra = np.zeros((3, 3))
        self._x0 = np.asarray(x0, float).copy()
        self._P0 = np.asarray(P0, float).copy()
        self.state = FilterState(self._x0.copy(), self._P0.copy(), self._x0.copy(), MODE_EKF)
        self._buffer: list[tuple[Any, ...]] = []
        self._elapsed = 0.0
        self._att_hist: list[tuple[float, float]] = []
        self._m_att: int | None = None
        self._ref: np.ndarray | None = None
        self._dt_ref: float | None = None
        self._gated_run = 0

    def step(
        self,
        z_nT: np.ndarray,
        pitch_rad: float,
        roll_rad: float,
        rates_rad_s: np.ndarray,
        dt_s: float,
        increments: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, float, bool]:
        """Process one sample; returns ``(x, sigma, nis, gated)`` (new arrays)."""
        inc = np.zeros(3) if increments is None else np.asarray(increments, float)
        z = np.asarray(z_nT, float)
        rates = np.asarray(rates_rad_s, float)
        st = self.state.copy()
        if self._m_att is None and dt_s > 0:
            self._m_att = self.config.jacobian_attitude_samples(float(dt_s))
        m = self._m_att or 1
        self._att_hist.append((float(pitch_rad), float(roll_rad)))
        del self._att_hist[:-m]
        hist = np.array(self._att_hist)
        noise = float(np.radians(self.config.attitude_noise_deg))
        sm = np.array([_ici_end(np.ascontiguousarray(hist[:, c]), hist.shape[0] - 1, m, noise)
                       for c in range(2)])
        if self._ref is None:
            self._ref = sm.copy()
        else:
            dt_ref = self._dt_ref if self._dt_ref else float(dt_s)
            self._dt_ref = dt_ref
            alpha = 1.0 - np.exp(-dt_ref / self.config.steady_reference_s) if dt_ref > 0 else 1.0
            self._ref = alpha * sm + (1.0 - alpha) * self._ref
        thr = np.radians(self.config.steady_tilt_deg)
        steady = float(self.config.steady_tilt_deg > 0 and bool(np.all(np.abs(sm - self._ref) < thr)))
        att_jac = np.array([sm[0], sm[1], self._ref[0], self._ref[1], steady])
        gate = self._gate
        if self._gated_run >= self.config.max_consecutive_gated:
            gate = np.inf
            if st.mode == MODE_ANCHORED:
                for i in range(3):
                    st.P[i, i] += self._q[i] * 60.0
                st.x_lin[:3] = st.x[:3]
        nis, gated = ekf_step(st.x, st.P, st.x_lin, z, float(pitch_rad), float(roll_rad), att_jac,
                              rates, float(dt_s), inc, self._q, self.config.mag_noise_nT**2,
                              self._att, self._extra, self.layout.bias_index,
                              self.layout.lag_index, gate, st.mode)
        if gated and np.isfinite(nis):
            self._gated_run += 1
        elif not gated:
            self._gated_run = 0
        st.n_steps += 1
        st.n_gated += int(gated)
        if self.config.kind is FilterKind.ANCHORED and st.mode == MODE_EKF:
            self._buffer.append((z, float(pitch_rad), float(roll_rad), rates, float(dt_s), inc,
                                 att_jac))
            self._elapsed += float(dt_s) if self._buffer[1:] else 0.0
            if self._elapsed >= self.config.start_window_s:
                st = self._anchor_from_buffer(st)
        self.state = st
        return st.x.copy(), np.sqrt(np.maximum(np.diag(st.P), 0.0)), float(nis), bool(gated)

    def _anchor_from_buffer(self, st: FilterState) -> FilterState:
        z = np.array([b[0] for b in self._buffer])
        pitch = np.array([b[1] for b in self._buffer])
        roll = np.array([b[2] for b in self._buffer])
        rates = np.array([b[3] for b in self._buffer])
        dt = np.array([b[4] for b in self._buffer])
        dt[0] = 0.0
        inc = np.array([b[5] for b in self._buffer])
        att_jac = np.array([b[6] for b in self._buffer])
        new = anchored_restart(self.config, self._x0, self._P0, z, pitch, roll, att_jac, rates,
                                dt, inc)
        new.n_steps, new.n_gated = st.n_steps, st.n_gated
        self._buffer.clear()
        return new


def anchored_restart(
    config: FilterConfig,
    x0: np.ndarray,
    P0: np.ndarray,
    z: np.ndarray,
    pitch: np.ndarray,
    roll: np.ndarray,
    att_jac: np.ndarray,
    rates: np.ndarray,
    dt: np.ndarray,
    inc: np.ndarray,
) -> FilterState:
    """Fit the start window; covariance of the window from the Jacobians along the fit.

    The window is fitted with heading, inclination and field free to wander as random walks
    (knots every ``window_knot_spacing_s``), so anomalies crossed in the window do not bias the
    coefficients.  The mean at the window end is the fitted end state; the covariance is the
    Kalman recursion (prior, process noise, Joseph updates) with the Jacobians along the fitted
    path, so all information in it comes from one linearization point.
    """
    lay = config.layout
    cum, tk = cumulative_offsets(rates, dt, inc, 0)
    q = config.q_rate
    walk = np.array([q[HEADING], q[INCLINATION], q[FIELD]])
    fit = fit_window(x0, P0, z, pitch, roll, np.ascontiguousarray(att_jac), rates, cum, tk,
                     config.mag_noise_nT**2, config.att_var, lay.bias_index, lay.lag_index,
                     knot_spacing_s=config.window_knot_spacing_s, walk_rates=walk)
    n = x0.size
    N = z.shape[0]
    # covariance along the fitted path: known increments plus the fitted offsets
    inc_fit = np.array(inc, dtype=float, copy=True)
    inc_fit[1:] += np.diff(fit.offsets, axis=0)
    x = fit.theta.copy()
    P = P0.copy()
    x_lin = fit.theta.copy()
    out_x = np.empty((N, n))
    out_s = np.empty((N, n))
    out_nis = np.empty(N)
    out_g = np.zeros(N, dtype=np.bool_)
    run_sequence(x, P, x_lin, np.ascontiguousarray(z), pitch, roll,
                 np.ascontiguousarray(att_jac), np.ascontiguousarray(rates),
                 dt, np.ascontiguousarray(inc_fit), config.q_rate, config.mag_noise_nT**2,
                 config.att_var, np.zeros((3, 3)), lay.bias_index, lay.lag_index, config.gate,
                 MODE_COVARIANCE, out_x, out_s, out_nis, out_g)
    x_end = fit.state_at(N - 1, cum, tk, lay.bias_index)
    return FilterState(x_end, P, x_end.copy(), MODE_ANCHORED)


def run_filter(inputs: FilterInputs, config: FilterConfig | None = None) -> FilterResult:
    """Run a heading filter over a whole log (batch API; same maths as :class:`HeadingFilter`).

    Parameters
    ----------
    inputs : FilterInputs
        From :func:`~.inputs.prepare_inputs`.
    config : FilterConfig, optional
        Defaults to ``FilterConfig()`` (anchored filter).

    Returns
    -------
    FilterResult
    """
    config = config or FilterConfig()
    lay = config.layout
    x0, P0 = initial_state(inputs, config)
    N = len(inputs)
    n = lay.size
    out_x = np.empty((N, n))
    out_s = np.empty((N, n))
    out_nis = np.empty(N)
    out_g = np.zeros(N, dtype=np.bool_)
    warm = np.zeros(N, dtype=bool)
    args_common = (config.q_rate, config.mag_noise_nT**2, config.att_var, np.zeros((3, 3)),
                   lay.bias_index, lay.lag_index, config.gate)
    z, pitch, roll = inputs.mag_nT, inputs.pitch_rad, inputs.roll_rad
    rates, dt, inc = inputs.rates_rad_s, inputs.dt_s, inputs.increments
    dt_med = float(np.median(dt[1:])) if N > 1 else 0.0
    att_jac = jacobian_attitude(pitch, roll, config, dt_med)
    notes = list(inputs.notes)
    x, P, x_lin = x0.copy(), P0.copy(), x0.copy()
    if config.kind is FilterKind.EKF:
        run_sequence(x, P, x_lin, z, pitch, roll, att_jac, rates, dt, inc, *args_common, MODE_EKF,
                     out_x, out_s, out_nis, out_g, config.max_consecutive_gated)
        state = FilterState(x, P, x_lin, MODE_EKF, N, int(out_g.sum()))
        return FilterResult(lay, out_x, out_s, out_nis, out_g, warm, state, tuple(notes))

    elapsed = np.cumsum(np.r_[0.0, dt[1:]])
    w_end = int(np.searchsorted(elapsed, config.start_window_s, side="left"))
    w_end = min(w_end, N - 1)
    # start window: plain EKF (causal outputs)
    sl = slice(0, w_end + 1)
    run_sequence(x, P, x_lin, z[sl], pitch[sl], roll[sl], att_jac[sl], rates[sl], dt[sl], inc[sl],
                 *args_common, MODE_EKF, out_x[sl], out_s[sl], out_nis[sl], out_g[sl],
                 config.max_consecutive_gated)
    warm[sl] = True
    if w_end < N - 1:
        dtw = dt[sl].copy()
        dtw[0] = 0.0
        st = anchored_restart(config, x0, P0, z[sl], pitch[sl], roll[sl], att_jac[sl],
                               rates[sl], dtw, inc[sl])
        x, P, x_lin = st.x, st.P, st.x_lin
        rest = slice(w_end + 1, N)
        run_sequence(x, P, x_lin, z[rest], pitch[rest], roll[rest], att_jac[rest], rates[rest],
                     dt[rest], inc[rest], *args_common, MODE_ANCHORED, out_x[rest], out_s[rest],
                     out_nis[rest], out_g[rest], config.max_consecutive_gated)
        mode = MODE_ANCHORED
    else:
        notes.append("log shorter than the start window: plain EKF output only")
        mode = MODE_EKF
    state = FilterState(x, P, x_lin, mode, N, int(out_g.sum()))
    return FilterResult(lay, out_x, out_s, out_nis, out_g, warm, state, tuple(notes))


def with_kind(config: FilterConfig, kind: FilterKind) -> FilterConfig:
    """Copy of ``config`` with another filter kind."""
    return replace(config, kind=kind)
