"""Switching-structure heading filter for abrupt changes of the carrier field (SPEC §4).

A payload release or a piece of equipment switched on makes the Poisson coefficients jump at an
unknown time.  The filter here is an IMM-type filter with two structures:

* structure 0, *nominal*: the coefficients follow their slow random walks;
* structure 1, *changed*: a change has happened since the last re-arm.  It is absorbing
  (``1 → 0`` has probability zero) and entered from the nominal structure with a hazard
  ``λ`` per second.

Each structure has its own estimation channel (a copy of ``x``, ``P`` and the linearization
anchor ``x_lin``) advanced with the compiled Kalman step of :mod:`.kalman`.  In the mixing step
the jump ("restoration") covariance ``Q_jump`` is added only on the nominal→changed branch,
heading differences are wrapped, and the channel likelihoods are combined in log space.  When
the change probability exceeds a threshold the filter *collapses*: the nominal channel takes the
changed channel's estimate (re-anchored there), the probability is reset and the filter is armed
again, so repeated changes are followed.

Entry point: :func:`estimate_switching` (record in; the estimate table of
:data:`~.api.OUTPUT_COLUMNS` plus ``change_prob``, ``structure`` and ``disturbed``; and a list
of :class:`ChangeEvent`).  The comparators (EKF + CUSUM, GLR, known change time) live in
:mod:`.detectors` and share the channel machinery defined here.

Assumption: no change occurs inside the start window of the anchored filter (its first
``start_window_s``); the structure probabilities start after it.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from ..frames import wrap_angle
from ._jit import jit
from .ekf import FilterConfig, FilterResult, run_filter, smoothed_attitude
from .inputs import FilterInputs, SiteOverride, prepare_inputs
from .kalman import MODE_COVARIANCE, ekf_step, joseph_update, linearize
from .layout import HEADING, INDUCED, PERMANENT, StateLayout
from .models import wrap_pi

__all__ = [
    "ChangeMethod",
    "SwitchingConfig",
    "ChangeEvent",
    "ChangeRun",
    "Channel",
    "StartedFilter",
    "start_filter",
    "jump_covariance",
    "body_rate",
    "motion_noise_var",
    "run_switching",
    "estimate_switching",
    "events_path",
    "events_to_json",
]

_LOG_2PI = math.log(2.0 * math.pi)
_COEFF_LABELS = ("a", "b", "c", "d", "e", "f", "g", "h", "k", "P_nT", "Q_nT", "R_nT")


class ChangeMethod(str, enum.Enum):
    """Ways of following abrupt carrier-field changes (``--filter`` choices)."""

    SWITCHING = "switching"  # two-structure IMM-type filter (this module)
    EKF_CUSUM = "ekf-cusum"  # filter + CUSUM on NIS + covariance reset
    GLR = "glr"  # windowed Willsky–Jones GLR with state correction
    KNOWN_TIME = "known-time"  # covariance restoration at given event times (oracle)
    NONE = "none"  # the plain filter, no change handling


@dataclass(frozen=True)
class SwitchingConfig:
    """Tuning of the change-following filters.

    Parameters
    ----------
    filter : FilterConfig
        Tuning of the underlying heading filter (its ``kind`` selects the start: ANCHORED
        starts with the batch-fitted anchored filter, EKF runs the paper's EKF throughout).
    hazard_per_s : float
        Prior rate of changes λ, 1/s (probability ``1 − exp(−λ Δt)`` per step).
    threshold : float
        Change probability at which the switching filter collapses and re-arms.
    jump_induced_sigma : float
        1σ of the jump of each induced coefficient a…k (dimensionless).
    jump_permanent_sigma_nT : float
        1σ of the jump of P, Q, R, nT.
    settle_s : float
        The jump reported for an event is the estimate this long after the detection (or just
        before the next event) minus the estimate just before the detection.
    cusum_drift : float
        CUSUM: drift subtracted from ``NIS − 3`` per sample.
    cusum_threshold : float
        CUSUM: alarm level.
    cusum_nis_cap : float
        CUSUM: per-sample NIS clipped to this (one outlier cannot raise an alarm alone).
    glr_window_s : float
        GLR: window of candidate onset times, s.
    glr_threshold : float
        GLR: alarm level of the log-likelihood ratio statistic.
    rearm_s : float
        Minimum time between two declared changes, s.
    disturbance : bool
        Run the external-disturbance monitor (:mod:`.disturbance`): flagged samples are not
        used, and a declaration is vetoed (the filter re-armed without a change, the sample
        flagged) when the residuals of the window are world-fixed rather than body-fixed.
    disturbance_config : DisturbanceConfig | None
        Tuning of the monitor (None: its defaults, set for aircraft fluxgates).
    rate_noise_s : float
        Timing jitter between magnetometer and attitude, s: the motion-dependent variance
        ``(rate_noise_s · |ω| · |z|)²`` is added to every axis of R in both channels
        (:func:`motion_noise_var`).  0 (default): R as the filter configuration gives it.
    confirm_s : float
        Persistence test, s.  When > 0, a crossing of ``threshold`` only opens a confirmation
        window: for ``confirm_s`` the nominal channel predicts without updates (its innovation
        is then the residual of the pre-change coefficients) while the changed channel keeps
        filtering.  At the end the change is declared if the probability is still above the
        threshold and the window's residuals are a body-fixed offset (see ``body_*``);
        otherwise the samples are flagged as disturbed and the filter goes on with the nominal
        channel.  The declaration time is the end of the window (the jump is measured from the
        onset).  0 (default): declare at the crossing.
    body_spread_max : float
        Confirmation: the spread (norm of the per-axis std) of the body-axes residuals must not
        exceed this multiple of the norm of their mean.
    body_drift_max : float
        Confirmation: the difference of the mean residual of the window's second and first
        halves must not exceed this multiple of the norm of the mean (a step, not a ramp).
    body_nav_ratio : float
        Confirmation, when the attitude swept at least ``confirm_rotation_deg`` in the window:
        the body-axes spread must not exceed this multiple of the navigation-frame spread (an
        own-field offset is fixed in body axes and swings in the navigation frame).
    confirm_rotation_deg : float
        Sweep needed for the ``body_nav_ratio`` test.
    rearm_sigma_fraction : float
        Excitation-based re-arm: after a declaration the filter is armed again only when every
        permanent coefficient's σ has fallen below this fraction of its jump σ (the new
        coefficients are identified); until then no change probability accumulates.
        ``inf`` (default): re-arm after ``rearm_s`` only.
    """

    filter: FilterConfig = field(default_factory=FilterConfig)
    hazard_per_s: float = 1e-3
    threshold: float = 0.99
    jump_induced_sigma: float = 0.02
    jump_permanent_sigma_nT: float = 1000.0
    settle_s: float = 30.0
    cusum_drift: float = 3.0
    cusum_threshold: float = 80.0
    cusum_nis_cap: float = 60.0
    glr_window_s: float = 2.0
    glr_threshold: float = 80.0
    rearm_s: float = 5.0
    disturbance: bool = True
    disturbance_config: Any = None
    rate_noise_s: float = 0.0
    confirm_s: float = 0.0
    body_spread_max: float = math.inf
    body_drift_max: float = math.inf
    body_nav_ratio: float = math.inf
    confirm_rotation_deg: float = 45.0
    rearm_sigma_fraction: float = math.inf

    def __post_init__(self) -> None:
        if not self.hazard_per_s > 0:
            raise ValueError(f"SwitchingConfig.hazard_per_s must be > 0, got {self.hazard_per_s}")
        if not 0.5 < self.threshold < 1:
            raise ValueError(f"SwitchingConfig.threshold must be in (0.5, 1), got {self.threshold}")
        for name in ("jump_induced_sigma", "jump_permanent_sigma_nT", "cusum_threshold",
                     "glr_window_s", "glr_threshold"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SwitchingConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.settle_s < 0 or self.rearm_s < 0:
            raise ValueError("SwitchingConfig.settle_s and rearm_s must be >= 0")
        for name in ("rate_noise_s", "confirm_s", "confirm_rotation_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SwitchingConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("body_spread_max", "body_drift_max", "body_nav_ratio",
                     "rearm_sigma_fraction"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SwitchingConfig.{name} must be > 0, got {getattr(self, name)}")


def body_rate(inputs: FilterInputs) -> np.ndarray:
    """Magnitude of the body angular rate over each interval, rad/s (N,).

    The attitude ``(ψ, ϑ, γ)`` is rebuilt from pitch, roll and the integrated heading
    increments (the unknown heading offset does not change relative rotations) and the rate is
    the angle of ``C_k C_{k−1}ᵀ`` over ``Δt`` — well defined through gimbal lock, where the
    Euler rates are not.  Sample 0 and intervals with ``Δt ≤ 0`` or missing attitude give 0.
    """
    from scipy.spatial.transform import Rotation

    dt = inputs.dt_s
    psi = np.cumsum(np.where(np.isfinite(inputs.rates_rad_s[:, 0]), inputs.rates_rad_s[:, 0],
                             0.0) * dt)
    ang = np.column_stack([psi, inputs.pitch_rad, inputs.roll_rad])
    ok = np.all(np.isfinite(ang), axis=1)
    out = np.zeros(len(dt))
    if ok.sum() < 2:
        return out
    rot = Rotation.from_euler("ZYX", np.where(ok[:, None], ang, 0.0))
    rel = rot[1:] * rot[:-1].inv()
    w = np.zeros(len(dt))
    valid = ok[1:] & ok[:-1] & (dt[1:] > 0)
    w[1:] = np.where(valid, rel.magnitude() / np.where(dt[1:] > 0, dt[1:], 1.0), 0.0)
    out[:] = w
    return out


def motion_noise_var(inputs: FilterInputs, rate_noise_s: float) -> np.ndarray:
    """Per-sample extra measurement variance ``(k |ω| |z|)²``, nT² (N,).

    A timing error ``δt`` between magnetometer and attitude leaves a residual
    ``δt (ω × B)`` of size up to ``δt |ω| |B|``; with ``k = rate_noise_s`` the jitter's σ this
    is added to every axis of R.  ``|ω|`` is the larger of the two intervals around the sample
    (:func:`body_rate`), so a sample at the edge of a fast turn is covered too.
    """
    N = len(inputs)
    if rate_noise_s <= 0 or N == 0:
        return np.zeros(N)
    w = body_rate(inputs)
    w = np.maximum(w, np.r_[w[1:], 0.0])
    b = np.linalg.norm(np.nan_to_num(inputs.mag_nT), axis=1)
    return (rate_noise_s * w * b) ** 2


def jump_covariance(layout: StateLayout, config: SwitchingConfig) -> np.ndarray:
    """Restoration (jump) covariance ``Q_jump`` (n, n): diagonal on the 12 coefficients."""
    q = np.zeros(layout.size)
    q[INDUCED] = config.jump_induced_sigma**2
    q[PERMANENT] = config.jump_permanent_sigma_nT**2
    return np.diag(q)


@dataclass(frozen=True)
class ChangeEvent:
    """A declared change of the carrier field.

    Attributes
    ----------
    time_s : float
        Detection time (for a known event: the given time).
    index : int
        Sample index of ``time_s``.
    probability : float
        Change probability at the declaration (1 for CUSUM/GLR/known events).
    jump : dict
        Estimated jump of each coefficient (``a`` … ``k``, ``P_nT``, ``Q_nT``, ``R_nT``).
    jump_sigma : dict
        1σ of each jump.
    method : str
    """

    time_s: float
    index: int
    probability: float
    jump: dict[str, float]
    jump_sigma: dict[str, float]
    method: str

    def to_dict(self) -> dict[str, Any]:
        return {"time_s": self.time_s, "index": self.index, "probability": self.probability,
                "method": self.method,
                "jump": self.jump, "jump_sigma": self.jump_sigma}


@dataclass(frozen=True)
class ChangeRun:
    """Per-sample output of a change-following filter.

    Attributes
    ----------
    layout : StateLayout
    x, sigma : ndarray (N, n)
        Combined estimate and σ.
    nis : ndarray (N,)
        NIS of the nominal channel.
    gated, warmup : ndarray (N,) bool
    change_prob : ndarray (N,)
        Posterior probability of a change since the last re-arm (0/1 alarm level for the
        detectors that have no probability).
    structure : ndarray (N,) int
        Most probable structure (0 nominal, 1 changed); 1 from a declaration for ``settle_s``.
    disturbed : ndarray (N,) bool
        Samples flagged as an external disturbance (measurement rejected).
    events : list of ChangeEvent
    """

    layout: StateLayout
    x: np.ndarray
    sigma: np.ndarray
    nis: np.ndarray
    gated: np.ndarray
    warmup: np.ndarray
    change_prob: np.ndarray
    structure: np.ndarray
    disturbed: np.ndarray
    events: list[ChangeEvent]


# ------------------------------------------------------------------ compiled channel step
@jit
def channel_step(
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
    skip_update: bool,
    nu_out: np.ndarray,
    H_out: np.ndarray,
    S_out: np.ndarray,
    PHt_out: np.ndarray,
) -> tuple[float, bool, float]:
    """Predict + update of one channel, returning also the log-likelihood of the measurement.

    The prediction is :func:`~.kalman.ekf_step` with no measurement; the update builds
    ``h, H, R`` with :func:`~.kalman.linearize` (the same routine as ``ekf_step``) and calls
    :func:`~.kalman.joseph_update`.  ``nu_out`` (3,), ``H_out`` (3, n), ``S_out`` (3, 3) and
    ``PHt_out`` (n, 3) receive the innovation, Jacobian, innovation covariance and ``P⁻Hᵀ``
    (prior to the update; the gain of the update is ``P⁻Hᵀ S⁻¹``).

    Returns
    -------
    nis, gated, loglik : float, bool, float
        ``loglik = −½(νᵀS⁻¹ν + log det S + 3 log 2π)``; NaN when there was no measurement.
    """
    n = x.shape[0]
    nan_z = np.full(3, np.nan)
    ekf_step(x, P, x_lin, nan_z, pitch, roll, att_jac, rates, dt, increments, q_rate, mag_var,
             att_var, extra_R, bias_idx, lag_idx, gate, mode)
    for i in range(3):
        if not np.isfinite(z[i]):
            return np.nan, True, np.nan
    if skip_update:
        return np.nan, True, np.nan
    h = np.zeros(3)
    H = np.zeros((3, n))
    J = np.zeros((3, 2))
    R = np.zeros((3, 3))
    linearize(x, x_lin, pitch, roll, att_jac, rates, mag_var, att_var, extra_R, bias_idx,
              lag_idx, mode, h, H, J, R, np.zeros(3))
    nu = z - h
    PHt = P @ H.T
    S = H @ PHt + R
    PHt_out[:, :] = PHt
    for i in range(3):
        nu_out[i] = nu[i]
        for j in range(3):
            S_out[i, j] = 0.5 * (S[i, j] + S[j, i])
    H_out[:, :] = H
    loglik = np.nan
    sign, logdet = np.linalg.slogdet(S_out)
    if sign > 0:
        nis_ll = nu @ np.linalg.solve(S_out, nu)
        loglik = -0.5 * (nis_ll + logdet + 3.0 * 1.8378770664093453)
    nis, gated = joseph_update(x, P, nu, H, R, gate, mode != MODE_COVARIANCE)
    x[HEADING] = wrap_pi(x[HEADING])
    return nis, gated, loglik


class Channel:
    """One estimation channel: its own ``x``, ``P``, anchor ``x_lin`` and mode.

    Parameters
    ----------
    x, P, x_lin : ndarray
        Initial values (copied).
    mode : int
        ``MODE_EKF`` or ``MODE_ANCHORED``.
    config : FilterConfig
    """

    def __init__(self, x: np.ndarray, P: np.ndarray, x_lin: np.ndarray, mode: int,
                 config: FilterConfig) -> None:
        self.x = np.array(x, float)
        self.P = np.array(P, float)
        self.x_lin = np.array(x_lin, float)
        self.mode = int(mode)
        self.config = config
        lay = config.layout
        self._args = (config.q_rate, config.mag_noise_nT**2, config.att_var, np.zeros((3, 3)),
                      lay.bias_index, lay.lag_index)
        self._gate = config.gate
        self._run = 0
        n = lay.size
        self.nu = np.zeros(3)
        self.H = np.zeros((3, n))
        self.S = np.zeros((3, 3))
        self.PHt = np.zeros((n, 3))

    def copy(self) -> Channel:
        c = Channel(self.x, self.P, self.x_lin, self.mode, self.config)
        c._run = self._run
        return c

    def assign(self, other: Channel) -> None:
        """Take the estimate and covariance of ``other`` (in place)."""
        self.x[:] = other.x
        self.P[:] = other.P
        self.x_lin[:] = other.x_lin
        self._run = other._run

    def reanchor(self) -> None:
        """Move the linearization anchor to the current estimate."""
        self.x_lin[:] = self.x

    def step(self, inputs: FilterInputs, att_jac: np.ndarray, k: int,
             skip_update: bool = False, gate: float | None = None,
             extra_var: float = 0.0) -> tuple[float, bool, float]:
        """Advance over sample ``k``; returns ``(nis, gated, loglik)``.

        ``extra_var`` (nT²) is added to every axis of the measurement noise of this sample.
        """
        g = self._gate if gate is None else gate
        if self._run >= self.config.max_consecutive_gated:
            g = np.inf
        nis, gated, ll = channel_step(
            self.x, self.P, self.x_lin, inputs.mag_nT[k], inputs.pitch_rad[k],
            inputs.roll_rad[k], att_jac[k], inputs.rates_rad_s[k], inputs.dt_s[k],
            inputs.increments[k], self._args[0], self._args[1], self._args[2],
            self._args[3] + extra_var * np.eye(3) if extra_var > 0 else self._args[3],
            self._args[4], self._args[5], g, self.mode, skip_update, self.nu, self.H,
            self.S, self.PHt)
        if gated and np.isfinite(nis):
            self._run += 1
        elif not gated:
            self._run = 0
        return float(nis), bool(gated), float(ll)


def _wrapped_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a - b
    d[HEADING] = math.atan2(math.sin(d[HEADING]), math.cos(d[HEADING]))
    return d


def mix_pair(x0: np.ndarray, P0: np.ndarray, w0: float, x1: np.ndarray, P1: np.ndarray,
             w1: float) -> tuple[np.ndarray, np.ndarray]:
    """Moment-matched mixture of two Gaussians with wrapped heading differences.

    Returns the mixture mean (heading wrapped) and covariance (spread of the means included).
    """
    s = w0 + w1
    w0, w1 = w0 / s, w1 / s
    d = _wrapped_diff(x1, x0)
    xm = x0 + w1 * d
    xm[HEADING] = math.atan2(math.sin(xm[HEADING]), math.cos(xm[HEADING]))
    d0 = _wrapped_diff(x0, xm)
    d1 = _wrapped_diff(x1, xm)
    Pm = w0 * (P0 + np.outer(d0, d0)) + w1 * (P1 + np.outer(d1, d1))
    return xm, Pm


# ------------------------------------------------------------------ start of all change filters
@dataclass
class StartedFilter:
    """The filter after its start window: outputs there and the channel to continue with."""

    start: int  # first sample the change filter handles
    result: FilterResult  # plain-filter outputs for samples [0, start)
    channel: Channel
    att_jac: np.ndarray


def slice_inputs(inputs: FilterInputs, sl: slice) -> FilterInputs:
    """Rows ``sl`` of ``inputs`` (the field prior sliced along)."""
    pr = inputs.prior
    prior = replace(pr, declination_rad=pr.declination_rad[sl],
                    inclination_rad=pr.inclination_rad[sl], total_nT=pr.total_nT[sl])
    return replace(
        inputs, time_s=inputs.time_s[sl], dt_s=inputs.dt_s[sl], mag_nT=inputs.mag_nT[sl],
        pitch_rad=inputs.pitch_rad[sl], roll_rad=inputs.roll_rad[sl],
        rates_rad_s=inputs.rates_rad_s[sl], increments=inputs.increments[sl], prior=prior,
        ins_yaw_rad=None if inputs.ins_yaw_rad is None else inputs.ins_yaw_rad[sl])


def start_filter(inputs: FilterInputs, config: FilterConfig) -> StartedFilter:
    """Run the heading filter over its start window and return the channel after it.

    The filter is run (by :func:`~.ekf.run_filter`) over the start window (``start_window_s``)
    plus one sample; with ``FilterKind.ANCHORED`` the returned channel is already anchored, with
    ``FilterKind.EKF`` it is the paper's EKF.  Change detection is armed after the start window
    in both cases (the EKF's own convergence transient would look like changes).
    """
    N = len(inputs)
    dt = inputs.dt_s
    dt_med = float(np.median(dt[1:])) if N > 1 else 0.0
    att_jac = np.ascontiguousarray(smoothed_attitude(
        inputs.pitch_rad, inputs.roll_rad, config.jacobian_attitude_samples(dt_med),
        np.radians(config.attitude_noise_deg)))
    elapsed = np.cumsum(np.r_[0.0, dt[1:]])
    w_end = int(np.searchsorted(elapsed, config.start_window_s, side="left"))
    start = min(w_end + 2, N)
    res = run_filter(slice_inputs(inputs, slice(0, start)), config)
    st = res.final_state
    ch = Channel(st.x, st.P, st.x_lin, st.mode, config)
    return StartedFilter(start, res, ch, att_jac)


def _alloc(N: int, n: int) -> dict[str, np.ndarray]:
    return {
        "x": np.empty((N, n)), "sigma": np.empty((N, n)), "nis": np.full(N, np.nan),
        "gated": np.zeros(N, bool), "warmup": np.zeros(N, bool), "prob": np.zeros(N),
        "structure": np.zeros(N, np.int8), "disturbed": np.zeros(N, bool),
    }


def _fill_start(out: dict[str, np.ndarray], sf: StartedFilter) -> None:
    r = sf.result
    s = slice(0, sf.start)
    out["x"][s] = r.x
    out["sigma"][s] = r.sigma
    out["nis"][s] = r.nis
    out["gated"][s] = r.gated
    out["warmup"][s] = r.warmup


def _store(out: dict[str, np.ndarray], k: int, x: np.ndarray, P: np.ndarray) -> None:
    out["x"][k] = x
    out["sigma"][k] = np.sqrt(np.maximum(np.diag(P), 0.0))


def build_events(
    inputs: FilterInputs,
    x: np.ndarray,
    sigma: np.ndarray,
    detections: list[tuple[int, float]],
    settle_s: float,
    method: ChangeMethod,
    onsets: list[int] | None = None,
) -> list[ChangeEvent]:
    """Events from detection indices: jump = estimate ``settle_s`` later − estimate before.

    ``detections`` holds ``(index, probability)``; the "after" sample is ``settle_s`` after the
    detection or the sample before the next detection, whichever comes first.
    """
    t = inputs.time_s
    N = len(t)
    events = []
    for j, (k, prob) in enumerate(detections):
        before = max((k if onsets is None else min(onsets[j], k)) - 1, 0)
        nxt = detections[j + 1][0] - 1 if j + 1 < len(detections) else N - 1
        after = int(min(np.searchsorted(t, t[k] + settle_s, side="left"), nxt, N - 1))
        after = max(after, k)
        xb = np.r_[x[before, INDUCED], x[before, PERMANENT]]
        xa = np.r_[x[after, INDUCED], x[after, PERMANENT]]
        sb = np.r_[sigma[before, INDUCED], sigma[before, PERMANENT]]
        sa = np.r_[sigma[after, INDUCED], sigma[after, PERMANENT]]
        jump = xa - xb
        js = np.hypot(sa, sb)
        events.append(ChangeEvent(
            time_s=float(t[k]), index=int(k), probability=float(prob),
            jump={c: float(v) for c, v in zip(_COEFF_LABELS, jump, strict=True)},
            jump_sigma={c: float(v) for c, v in zip(_COEFF_LABELS, js, strict=True)},
            method=method.value))
    return events


# ------------------------------------------------------------------ the switching filter
def run_switching(
    inputs: FilterInputs,
    config: SwitchingConfig | None = None,
    progress: Callable[[float], None] | None = None,
    started: StartedFilter | None = None,
    event_times_s: tuple[float, ...] = (),
) -> ChangeRun:
    """Two-structure switching filter over a whole log.

    Parameters
    ----------
    inputs : FilterInputs
    config : SwitchingConfig, optional
    progress : callable, optional
        Called with the fraction done (0–1) every few thousand samples.
    started : StartedFilter, optional
        A start already computed by :func:`start_filter` for these inputs (shared between
        methods in Monte Carlo loops; it is not modified).
    event_times_s : tuple of float
        Known change times, s: at each the covariance is restored on both channels and the
        filter re-armed (a declared event with probability 1), as for the known-time oracle.

    Returns
    -------
    ChangeRun
    """
    from .detectors import _known_indices
    from .disturbance import DisturbanceMonitor

    cfg = config or SwitchingConfig()
    fcfg = cfg.filter
    lay = fcfg.layout
    N, n = len(inputs), lay.size
    out = _alloc(N, n)
    sf = started or start_filter(inputs, fcfg)
    _fill_start(out, sf)
    Qj = jump_covariance(lay, cfg)
    ch0 = sf.channel.copy()
    ch1 = ch0.copy()
    log_mu0, log_mu1 = 0.0, -np.inf
    detections: list[tuple[int, float]] = []
    monitor = (DisturbanceMonitor(inputs, lay, cfg.disturbance_config) if cfg.disturbance
               else None)
    t = inputs.time_s
    last_det = -np.inf
    known = _known_indices(inputs, sf.start, tuple(event_times_s))
    xvar = motion_noise_var(inputs, cfg.rate_noise_s)
    qj_diag = np.diag(Qj)
    converged = True
    pending: int | None = None  # onset index of a change awaiting confirmation
    buf: list[tuple[np.ndarray, np.ndarray]] = []
    onsets: list[int] = []
    for k in range(sf.start, N):
        if k in known:
            ch0.P += Qj
            ch0.reanchor()
            ch1.assign(ch0)
            log_mu0, log_mu1 = 0.0, -np.inf
            detections.append((k, 1.0))
            onsets.append(k)
            last_det = t[k]
            pending = None
            if monitor is not None:
                monitor.rearm(k)
        if not converged:
            converged = _coefficients_converged(ch0.P, qj_diag, cfg.rearm_sigma_fraction)
            if not converged:
                ch1.assign(ch0)
                log_mu0, log_mu1 = 0.0, -np.inf
        armed = converged and t[k] - last_det >= cfg.rearm_s
        dt = inputs.dt_s[k]
        pi = -math.expm1(-cfg.hazard_per_s * dt) if dt > 0 else 0.0
        # prediction of the structure probabilities (absorbing change structure)
        lp0 = log_mu0 + math.log1p(-pi) if pi < 1 else -np.inf
        lp_01 = log_mu0 + math.log(pi) if pi > 0 else -np.inf
        lp1 = np.logaddexp(log_mu1, lp_01)
        # mixing: the changed channel gets the nominal branch with the jump covariance added
        if np.isfinite(lp_01):
            w01 = math.exp(lp_01 - lp1)
            w11 = 1.0 - w01
            if w11 <= 0.0:
                x1, P1 = ch0.x.copy(), ch0.P + Qj
            else:
                x1, P1 = mix_pair(ch1.x, ch1.P, w11, ch0.x, ch0.P + Qj, w01)
            ch1.x[:] = x1
            ch1.P[:] = P1
            ch1.x_lin[:] = ch0.x_lin
        skip = monitor.check(k, ch0.x) if monitor is not None else False
        if pending is None:
            nis0, g0, l0 = ch0.step(inputs, sf.att_jac, k, skip, extra_var=xvar[k])
        else:
            # confirmation window: the nominal channel only predicts (its innovation is the
            # residual of the pre-change coefficients); its likelihood comes from a copy
            probe = ch0.copy()
            nis0, g0, l0 = probe.step(inputs, sf.att_jac, k, skip, extra_var=xvar[k])
            if np.isfinite(l0):
                buf.append((probe.nu.copy(), np.array([ch0.x[HEADING], inputs.pitch_rad[k],
                                                       inputs.roll_rad[k]])))
            ch0.step(inputs, sf.att_jac, k, True)
        _, _, l1 = ch1.step(inputs, sf.att_jac, k, skip, extra_var=xvar[k])
        out["nis"][k] = nis0
        out["gated"][k] = g0
        out["disturbed"][k] = skip
        if np.isfinite(l0) and np.isfinite(l1):
            a0, a1 = lp0 + l0, lp1 + l1
        else:
            a0, a1 = lp0, lp1
        norm = np.logaddexp(a0, a1)
        log_mu0, log_mu1 = a0 - norm, a1 - norm
        mu1 = math.exp(log_mu1)
        out["prob"][k] = mu1
        declare = False
        if pending is not None:
            if t[k] - t[pending] >= cfg.confirm_s:
                body_fixed = _body_fixed(buf, cfg.body_spread_max, cfg.body_drift_max,
                                         cfg.body_nav_ratio, cfg.confirm_rotation_deg)
                if mu1 > cfg.threshold and body_fixed:
                    declare = True
                else:
                    # the disagreement did not persist as a body-fixed jump: no own-field change
                    if not body_fixed:
                        out["disturbed"][pending:k + 1] = True
                    ch1.assign(ch0)
                    log_mu0, log_mu1 = 0.0, -np.inf
                    pending = None
                    buf = []
                    if monitor is not None:
                        monitor.rearm(k)
        elif mu1 > cfg.threshold and armed and cfg.confirm_s > 0:
            pending = k
            buf = []
        elif mu1 > cfg.threshold and monitor is not None and monitor.world_fixed():
            # an external source explains the disagreement: no change of the own field
            ch1.assign(ch0)
            log_mu0, log_mu1 = 0.0, -np.inf
            out["disturbed"][k] = True
        elif mu1 > cfg.threshold and armed:
            declare = True
        if declare:
            # collapse on the changed structure and re-arm
            detections.append((k, mu1))
            onsets.append(k if pending is None else pending)
            pending = None
            buf = []
            last_det = t[k]
            ch0.assign(ch1)
            ch0.reanchor()
            ch1.assign(ch0)
            log_mu0, log_mu1 = 0.0, -np.inf
            converged = not math.isfinite(cfg.rearm_sigma_fraction)
            if monitor is not None:
                monitor.rearm(k)
            _store(out, k, ch0.x, ch0.P)
            out["structure"][k] = 1
        elif log_mu1 == -np.inf:
            _store(out, k, ch0.x, ch0.P)
        else:
            xm, Pm = mix_pair(ch0.x, ch0.P, 1.0 - mu1, ch1.x, ch1.P, mu1)
            _store(out, k, xm, Pm)
            out["structure"][k] = int(mu1 > 0.5)
        if progress is not None and k % 5000 == 0:
            progress(k / N)
    _mark_settling(out["structure"], t, [d[0] for d in detections], cfg.settle_s)
    events = build_events(inputs, out["x"], out["sigma"], detections, cfg.settle_s,
                          ChangeMethod.SWITCHING, onsets)
    if progress is not None:
        progress(1.0)
    return ChangeRun(lay, out["x"], out["sigma"], out["nis"], out["gated"], out["warmup"],
                     out["prob"], out["structure"], out["disturbed"], events)


def _coefficients_converged(P: np.ndarray, qj_diag: np.ndarray, fraction: float) -> bool:
    """True when every permanent coefficient has ``σ_i / σ_jump,i < fraction``."""
    if not math.isfinite(fraction):
        return True
    r = np.diag(P)[PERMANENT] / qj_diag[PERMANENT]
    return bool(math.sqrt(float(np.max(r))) < fraction)


def _body_fixed(buf: list[tuple[np.ndarray, np.ndarray]], spread_max: float,
                drift_max: float, nav_ratio: float, min_rotation_deg: float) -> bool:
    """Is the window of pre-change residuals a constant offset in body axes?"""
    from .disturbance import _c_nb

    if not math.isfinite(spread_max):
        return True
    if len(buf) < 3:
        return False
    rb = np.array([b[0] for b in buf])
    at = np.array([b[1] for b in buf])
    rn = np.array([_c_nb(a[0], a[1], a[2]) @ r for r, a in zip(rb, at, strict=True)])
    mb = np.linalg.norm(rb.mean(axis=0))
    h = len(rb) // 2
    drift = float(np.linalg.norm(rb[h:].mean(axis=0) - rb[:h].mean(axis=0)))
    sb = float(np.linalg.norm(rb.std(axis=0)))
    sn = float(np.linalg.norm(rn.std(axis=0)))
    sweep = float(np.degrees(np.max(np.abs(wrap_angle(at - at[-1])), axis=0)).max())
    ok = bool(sb <= spread_max * mb and drift <= drift_max * mb)
    if sweep >= min_rotation_deg:
        ok = ok and bool(sb <= nav_ratio * sn)
    return ok


def _mark_settling(structure: np.ndarray, t: np.ndarray, idx: list[int], settle_s: float) -> None:
    for k in idx:
        end = int(np.searchsorted(t, t[k] + settle_s, side="left"))
        structure[k:end] = 1


# ------------------------------------------------------------------ record-level entry point
def estimate_switching(
    record: Any,
    method: ChangeMethod = ChangeMethod.SWITCHING,
    config: SwitchingConfig | None = None,
    *,
    event_times_s: tuple[float, ...] = (),
    site: SiteOverride | None = None,
    field_model: str = "auto",
    anomaly: object | None = None,
    axis_map: str | None = None,
    inputs: FilterInputs | None = None,
    progress: Callable[[float], None] | None = None,
    started: StartedFilter | None = None,
) -> tuple[pd.DataFrame, list[ChangeEvent]]:
    """Estimate heading over a record while following abrupt changes of the carrier field.

    Parameters
    ----------
    record : FlightRecord
    method : ChangeMethod
    config : SwitchingConfig, optional
    event_times_s : tuple of float
        Known change times, s (record time).  Required for ``KNOWN_TIME``; with any other
        method they are added as known events (covariance restoration at those times).
    site, field_model, anomaly, axis_map
        As for :func:`~.inputs.prepare_inputs`.
    inputs : FilterInputs, optional
        Prepared inputs (skips :func:`prepare_inputs`; for Monte Carlo loops).
    progress : callable, optional
    started : StartedFilter, optional
        See :func:`run_switching`.

    Returns
    -------
    frame : DataFrame
        Columns of :data:`~.api.OUTPUT_COLUMNS` (+ ``warmup``) plus ``change_prob``,
        ``structure`` and ``disturbed``.
    events : list of ChangeEvent
    """
    from .api import estimate_frame
    from .detectors import run_cusum, run_glr, run_known_time

    cfg = config or SwitchingConfig()
    method = ChangeMethod(method)
    if inputs is None:
        inputs = prepare_inputs(record, site=site, field_model=field_model, anomaly=anomaly,
                                axis_map=axis_map)
    if method is ChangeMethod.KNOWN_TIME and not event_times_s:
        raise ValueError("method known-time needs at least one event time (--event-time)")
    if method is ChangeMethod.SWITCHING:
        run = run_switching(inputs, cfg, progress, started, event_times_s)
    elif method is ChangeMethod.EKF_CUSUM:
        run = run_cusum(inputs, cfg, event_times_s, progress, started)
    elif method is ChangeMethod.GLR:
        run = run_glr(inputs, cfg, event_times_s, progress, started)
    elif method in (ChangeMethod.KNOWN_TIME, ChangeMethod.NONE):
        run = run_known_time(inputs, cfg, event_times_s, progress, started)
    else:  # pragma: no cover
        raise ValueError(f"unknown change method {method}")
    frame = estimate_frame(inputs, run.layout, run.x, run.sigma, run.nis, run.gated, run.warmup)
    frame["change_prob"] = run.change_prob
    frame["structure"] = run.structure.astype(int)
    frame["disturbed"] = run.disturbed.astype(bool)
    return frame, run.events


def events_path(estimate_path: Any) -> Any:
    """``EST.events.json`` beside an estimate file ``EST.csv`` / ``EST.parquet`` (a Path)."""
    from pathlib import Path

    p = Path(estimate_path)
    return p.with_name(p.with_suffix("").name + ".events.json")


def events_to_json(events: list[ChangeEvent], method: ChangeMethod) -> dict[str, Any]:
    """JSON-ready dictionary of an events list (the ``EST.events.json`` content)."""
    return {"method": ChangeMethod(method).value, "events": [e.to_dict() for e in events]}
