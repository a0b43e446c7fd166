"""Shared machinery of the filters that follow abrupt carrier-field changes (SPEC §4).

The switching filter (:mod:`.switching`) and its comparators (:mod:`.detectors`: EKF + CUSUM,
GLR, known change time) all run :class:`~.engine.Engine` channels: a :class:`Channel` is an
engine state plus the last update record, stepped by the engine's own step (so gating
recovery, anchoring and the attitude input of the Jacobian are the plain filter's).  This
module holds what they share: the method names, the tuning, the start (:func:`start_filter`),
per-sample output buffers (:class:`ChangeOutputs`), known event times and the events list.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .config import FilterConfig, FilterKind
from .engine import Engine, FilterState, RunOutput, Sample, UpdateInfo
from .inputs import FilterInputs
from .layout import INDUCED, PERMANENT, StateLayout
from .start import start_window_end
from .stepper import CTR_GATED_RUN

__all__ = [
    "ChangeMethod",
    "MisfitNis",
    "NisRule",
    "SwitchingConfig",
    "ChangeEvent",
    "ChangeRun",
    "Channel",
    "StartedFilter",
    "ChangeOutputs",
    "ChangeSetup",
    "begin_change_run",
    "start_filter",
    "drop_window",
    "white_nis",
    "white_fit",
    "jump_covariance",
    "body_rate",
    "motion_noise_var",
    "known_indices",
    "build_events",
    "events_summary",
    "ChangeKind",
    "mark_settling",
    "COEFF_LABELS",
]

#: Labels of the 12 coefficients in event jumps.
COEFF_LABELS = ("a", "b", "c", "d", "e", "f", "g", "h", "k", "P_nT", "Q_nT", "R_nT")


class ChangeMethod(str, enum.Enum):
    """Ways of following abrupt carrier-field changes (``--filter`` choices)."""

    SWITCHING = "switching"  # two-structure IMM-type filter (this module)
    EKF_CUSUM = "ekf-cusum"  # filter + CUSUM on NIS + covariance reset
    GLR = "glr"  # windowed Willsky–Jones GLR with state correction
    KNOWN_TIME = "known-time"  # covariance restoration at given event times (oracle)
    NONE = "none"  # the plain filter, no change handling


class MisfitNis(str, enum.Enum):
    """Which NIS of the nominal channel judges whether its model fits (arming, declaration)."""

    INFLATED = "inflated"  # the filter's own NIS (S with the correlated-noise inflation)
    WHITE = "white"  # S with the white-noise variances only (:func:`white_nis`)


class NisRule(str, enum.Enum):
    """How the declaration test combines the χ² band and the ratio to the usual NIS."""

    EITHER = "either"  # the model fails above the band or above ratio × the usual NIS
    BOTH = "both"  # the model fails only above both


class ChangeKind(str, enum.Enum):
    """What a declared event is."""

    CHANGE = "change"  # a new carrier field (its coefficients identified anew)
    RETURN = "return"  # back to a model in force before (SwitchingConfig.revert)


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
        otherwise the window's samples (which the nominal channel did not use) are flagged as
        disturbed and the filter goes on with the nominal channel.  The declaration time is
        the end of the window (the jump is measured from the onset).  With ``revert``, a confirmed change that the kept model explains better than
        the changed channel over the samples since it was suspected is a return (the probe
        with the kept model keeps updating through the window).  0: declare at the crossing.
        1 s (default since 2026-12-21): a short misfit that does not last is no change.  On
        BROAD 36 (magnet attached at ~36.6 s, removed at ~98.3 s) a fast turn with the magnet
        on raised the white NIS to 4–6 times its usual level over 91–93 s and was declared at
        93.3 s at the crossing; the magnet-on model was then kept and the detach was no return
        to it.  With 1 s: 38.0 and 99.8 s (the return) at 28.6 Hz, 38.05 and 99.8 s at the
        full rate; nothing on 01, 03, 05, 07, 10, 15, 30 (measured 2026-12-21).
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
    detect_in_window : bool
        Switching filter with the anchored start: test for changes inside the start window
        too, from the window's first refit (``FilterConfig.window_fit_times_s``) on, on the
        innovations of the filter anchored at the refits.  A change declared there restarts
        the start window at the declaration (prior: the collapsed estimate), so the later
        refits fit only samples after the change.  False: the switching filter starts at the
        end of the start window (no change inside it).  On by default since 2026-12-21 (issue
        11: a magnet attached 37 s into a BROAD trial, or equipment switched on during
        take-off, is declared like a later change); measured at 28.6 Hz on BROAD 01, 03, 05,
        07, 10, 15, 30 (room magnet): nothing declared; 36: the attach and the detach.
    rearm_nis_alpha : float
        Model-fit condition of arming: the switching filter is armed (at the start and again
        after each declaration) only once the nominal channel's mean gate-clipped NIS over the
        last ``rearm_s`` is inside the upper ``1 − rearm_nis_alpha`` point of χ²(3n)/n and at
        most ``rearm_gated_share`` of its updates were gated — the test of the ``health``
        column.  A model that keeps failing after a declaration is therefore not declared
        again and again; its rows show the failure in ``health``.  Once armed, the filter
        stays armed until the next declaration.  0: no model-fit condition.
    rearm_gated_share : float
        Largest share of gated updates in the arming window (see ``rearm_nis_alpha``).
    declare_nis_window_s : float
        Model-failure condition of a declaration, s: a change is declared only when the
        nominal channel's innovations over this trailing window fail (more than
        ``rearm_gated_share`` gated, or a mean clipped NIS above its χ² band and/or above
        ``declare_nis_ratio`` times the nominal channel's usual NIS, an exponential average
        over ``declare_baseline_s``; see ``declare_nis_rule``) — a change of the own field
        makes the old model fail; a slow misfit that the jump covariance merely explains a
        little better (field gradients, timing) does not.  0: no such condition (and none
        when ``rearm_nis_alpha`` is 0).
    declare_nis_ratio : float
        See ``declare_nis_window_s``.
    declare_baseline_s : float
        Time constant of the usual-NIS average, s (see ``declare_nis_window_s``).
    declare_nis_rule : NisRule
        ``BOTH`` (default): the declaration window fails only when its mean NIS exceeds both
        the χ² band and ``declare_nis_ratio`` times the usual NIS (the un-inflated NIS of a
        MEMS magnetometer in motion sits above its band much of the time); ``EITHER``: when it
        exceeds either (with the inflated NIS far below its band).  More than
        ``rearm_gated_share`` gated updates, or none taken, fail in both.
    misfit_nis : MisfitNis
        The NIS of the arming and declaration tests above.  ``WHITE`` (default): without the
        inflation for correlated innovations (:func:`white_nis`), which after a change grows
        until the misfit no longer shows in the filter's own NIS; ``INFLATED``: the filter's.
    declare_verified_deg : float
        Identification condition of a declaration while the carrier turns: a change is then
        declared only once the nominal model has passed the arming test (see
        ``rearm_nis_alpha``) over a window of ``rearm_s`` that starts after the carrier has
        turned by this angle (the body rate, as mean rates over 0.5 s, integrated) since the
        start (or, with ``declare_verify_after_change``, the last declaration).  A model fitted while still leaves the coefficients unidentified,
        and the first rotations make it fail without any change of the own field (its
        covariance shrinks at once with the first excitation, so σ cannot tell).  While the
        carrier is still (``declare_still_deg``) no such condition applies.  0: none.
    declare_verify_after_change : bool
        Ask for the ``declare_verified_deg`` condition again after every declaration (not
        only from the start).  Off by default: after a change the coefficients are uncertain by
        about the jump covariance, not by the wide start prior, and on an S-turn flight (never
        still) a false declaration would otherwise hide a real change that follows it.
    declare_still_deg : float
        A carrier that turned by less than this over the last ``declare_still_s`` (the
        integrated body rate, as for ``declare_verified_deg``) is still: no coefficient error
        changes the measurement then, so a jump of the measured field is a change even with
        the model unidentified.  1° (was 5°): a roll-in at 10 °/s turns 5° in half a second,
        and the unidentified model of a start window fitted in straight flight fails at
        once (the ideal textbook flight declared a change 0.5 s into its first S-turn).
    declare_still_s : float
        Window of the stillness test, s.
    revert : bool
        Return to a known model (switching filter).  The model in force before a declaration
        (its 12 coefficients with their covariance and its magnetometer noise state, as they
        were before the change was suspected, and its usual NIS) is kept; after the
        declaration every sample is also predicted with it (heading, inclination, field and
        the optional states from the current model).  A return is declared, the filter taking
        the kept model and keeping the one it leaves (a payload attached and removed, or
        released and attached again), when either

        * the log-likelihood ratio of the kept model to the current one over the trailing
          ``declare_nis_window_s`` (un-inflated with ``misfit_nis`` ``WHITE``, each NIS
          clipped at the gate), with the prior ``1 − exp(−hazard_per_s · window)`` of a
          return in the window, gives a probability above ``threshold``; the kept model does
          not fail that window (the declaration test against its own usual NIS); ``rearm_s``
          has passed since the last declaration; and the current model has fitted after a
          turn of ``declare_verified_deg`` since then (or the carrier is still: the first
          turns after a still declaration make its model fail without any change); or
        * a change is declared and, over the samples since it was suspected (change
          probability ≥ 0.5), the kept model is more likely than the changed channel and does
          not fail: the change is the return.

        Causal like the rest (the kept model is tested on samples up to the current one; rows
        already produced are not changed).  Without a declaration there is no kept model, so
        a record without one gets none from this test.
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
    confirm_s: float = 1.0  # see the docstring: 0 declared a 3-s misfit on BROAD 36
    body_spread_max: float = math.inf
    body_drift_max: float = math.inf
    body_nav_ratio: float = math.inf
    confirm_rotation_deg: float = 45.0
    rearm_sigma_fraction: float = math.inf
    detect_in_window: bool = True
    rearm_nis_alpha: float = 1e-3
    rearm_gated_share: float = 0.2
    declare_nis_window_s: float = 2.0
    declare_nis_ratio: float = 5.0
    declare_baseline_s: float = 20.0
    declare_nis_rule: NisRule = NisRule.BOTH
    misfit_nis: MisfitNis = MisfitNis.WHITE
    declare_verified_deg: float = 90.0
    declare_verify_after_change: bool = False
    declare_still_deg: float = 1.0
    declare_still_s: float = 2.0
    revert: bool = True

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
        object.__setattr__(self, "misfit_nis", MisfitNis(self.misfit_nis))
        object.__setattr__(self, "declare_nis_rule", NisRule(self.declare_nis_rule))
        for name in ("rate_noise_s", "confirm_s", "confirm_rotation_deg", "declare_nis_window_s",
                     "declare_still_deg", "declare_still_s", "declare_verified_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SwitchingConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("body_spread_max", "body_drift_max", "body_nav_ratio",
                     "rearm_sigma_fraction", "declare_nis_ratio", "declare_baseline_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SwitchingConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.rearm_nis_alpha < 1:
            raise ValueError("SwitchingConfig.rearm_nis_alpha must be in [0, 1), got "
                             f"{self.rearm_nis_alpha}")
        if not 0 < self.rearm_gated_share <= 1:
            raise ValueError("SwitchingConfig.rearm_gated_share must be in (0, 1], got "
                             f"{self.rearm_gated_share}")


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
    kind : ChangeKind
        ``CHANGE`` (a new carrier field) or ``RETURN`` (back to the model in force before an
        earlier declaration: a payload attached and removed, equipment switched on and off).
    """

    time_s: float
    index: int
    probability: float
    jump: dict[str, float]
    jump_sigma: dict[str, float]
    method: str
    kind: ChangeKind = ChangeKind.CHANGE

    def to_dict(self) -> dict[str, Any]:
        return {"time_s": self.time_s, "index": self.index, "probability": self.probability,
                "method": self.method, "kind": ChangeKind(self.kind).value,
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
    nominal_x, nominal_sigma : ndarray (N, n)
        The nominal channel alone (the plain filter's estimate while no change is declared).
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
    nominal_x: np.ndarray | None = None
    nominal_sigma: np.ndarray | None = None


# ------------------------------------------------------------------ channels
class Channel:
    """One estimation channel: an engine state and the record of its last update.

    ``x``, ``P`` and ``x_lin`` are the state's own arrays (assigning into them changes the
    channel, as the mixing step does).  :meth:`step` advances with the engine's step.
    """

    def __init__(self, engine: Engine, state: FilterState) -> None:
        self.engine = engine
        self.state = state
        self.info: UpdateInfo | None = None
        self.nis_white = math.nan
        self.logdet_white = math.nan

    @property
    def x(self) -> np.ndarray:
        return self.state.x

    @property
    def P(self) -> np.ndarray:
        return self.state.P

    @property
    def x_lin(self) -> np.ndarray:
        return self.state.x_lin

    @property
    def mode(self) -> int:
        return int(self.state.mode)

    def copy(self) -> Channel:
        c = Channel(self.engine, self.state.copy())
        c.info = self.info
        c.nis_white = self.nis_white
        c.logdet_white = self.logdet_white
        return c

    def assign(self, other: Channel, window: bool = True) -> None:
        """Take the whole state of ``other`` (a copy).

        ``window=False`` drops a start window in progress from the copy (the copy continues in
        its current mode without refits; the changed channel of the switching filter).
        """
        self.state = other.state.copy()
        if not window:
            drop_window(self.state)

    def restart_window(self, x: np.ndarray, P: np.ndarray) -> None:
        """Start a new start window from the prior ``x, P`` at the next sample.

        The attitude smoother of the Jacobian, the step counters and the magnetometer noise
        level are kept (the inflation for correlated innovations starts afresh); the window, its refits and the anchor start afresh (as at the first sample, but
        with ``x, P`` as prior).  Only for the anchored kind (which has a start window).
        """
        old = self.state
        st = self.engine.state_from_prior(x, P)
        st.counters = old.counters.copy()
        st.counters[CTR_GATED_RUN] = 0
        st.att_buf, st.att_sums, st.att_ref = (old.att_buf.copy(), old.att_sums.copy(),
                                               old.att_ref.copy())
        st.att_sized = old.att_sized
        # the noise level is kept; the statistics of correlated innovations (rows 2–4) were
        # those of the model before the change and start afresh
        st.noise_ab[:2] = old.noise_ab[:2]
        self.state = st

    def reanchor(self) -> None:
        """Move the linearization anchor to the current estimate."""
        self.state.x_lin[:] = self.state.x

    def restore(self, Qj: np.ndarray) -> None:
        """Covariance restoration after a change: ``P += Q_jump`` and re-anchor."""
        self.state.P += Qj
        self.reanchor()

    def step(self, inputs: FilterInputs, k: int, skip_update: bool = False,
             extra_var: float = 0.0) -> tuple[float, bool, float]:
        """Advance over sample ``k``; returns ``(nis, gated, loglik)``.

        ``extra_var`` (nT²) is added to every axis of the measurement noise of this sample.
        The NIS without the inflation for correlated innovations is kept in
        :attr:`nis_white` and the log-determinant of that innovation covariance (nT², natural
        log) in :attr:`logdet_white` (see :func:`white_fit`).
        """
        nab = self.state.noise_ab
        white_var = nab[1] / nab[0] * (nab[4] - 1.0)  # the inflation's share of R, nT²
        info = self.engine.advance(self.state, Sample.from_inputs(inputs, k, extra_var,
                                                                  skip_update))
        self.info = info
        self.nis_white, self.logdet_white = white_fit(info, white_var)
        return info.nis, info.gated, info.loglik

    @property
    def nu(self) -> np.ndarray:
        assert self.info is not None and self.info.innovation_nT is not None
        return self.info.innovation_nT

    @property
    def H(self) -> np.ndarray:
        assert self.info is not None and self.info.H is not None
        return self.info.H

    @property
    def S(self) -> np.ndarray:
        assert self.info is not None and self.info.S is not None
        return self.info.S

    @property
    def PHt(self) -> np.ndarray:
        assert self.info is not None and self.info.PHt is not None
        return self.info.PHt


def white_nis(info: UpdateInfo, inflation_var_nT2: np.ndarray) -> float:
    """NIS of an update with the inflation for correlated innovations taken out of S.

    The adaptive noise multiplies each axis's white-noise variance ``β/α`` by an inflation
    factor ``c ≥ 1`` when the innovations are time-correlated
    (:func:`~.stepper.correlation_inflation`); after a change of the carrier field the
    persistent misfit drives ``c`` up to hundreds and the NIS with the inflated S stays far
    below its χ² band.  Here ``S⁰ = S − diag(β/α (c − 1))`` is the innovation covariance with
    the white-noise variances only (as the update saw them), and the NIS is ``νᵀ S⁰⁻¹ ν``.

    Parameters
    ----------
    info : UpdateInfo
        The update record (NaN when no measurement was used).
    inflation_var_nT2 : ndarray (3,)
        ``β/α (c − 1)`` per axis before the update, nT² (zeros without inflation).

    Returns
    -------
    float
        The un-inflated NIS (NaN without a measurement, or if ``S⁰`` is not positive).
    """
    return white_fit(info, inflation_var_nT2)[0]


def white_fit(info: UpdateInfo, inflation_var_nT2: np.ndarray) -> tuple[float, float]:
    """The un-inflated NIS of :func:`white_nis` and ``log det S⁰`` (S⁰ in nT², natural log).

    Together they give the update's log-likelihood without the correlated-noise inflation,
    ``−½(NIS + log det S⁰ + 3 log 2π)`` (the reversion test of the switching filter compares
    two models with it).  Both are NaN without a measurement or when ``S⁰`` is not positive.
    """
    if not info.used or info.S is None or info.innovation_nT is None:
        return math.nan, math.nan
    S0 = info.S - np.diag(inflation_var_nT2)
    try:
        L = np.linalg.cholesky(S0)
    except np.linalg.LinAlgError:
        return math.nan, math.nan
    y = np.linalg.solve(L, info.innovation_nT)
    return float(y @ y), float(2.0 * np.sum(np.log(np.diag(L))))


def drop_window(state: FilterState) -> None:
    """Abandon a start window in progress (in place; mode, estimate and anchor kept)."""
    state.window = None
    state.window_rows = 0
    state.window_guess = None
    state.prior_x = state.prior_P = None


# ------------------------------------------------------------------ start of all change filters
@dataclass
class StartedFilter:
    """The filter after its start window: outputs there and the channel to continue with."""

    start: int  # first sample the change filter handles
    output: RunOutput  # plain-filter outputs for samples [0, start)
    channel: Channel
    window_end: int = -1  # first sample after the first start window (-1: ``start``)

    @property
    def after_window(self) -> int:
        """First sample after the first start window."""
        return self.start if self.window_end < 0 else self.window_end


def start_filter(inputs: FilterInputs, config: FilterConfig,
                 in_window: bool = False) -> StartedFilter:
    """Run the heading filter over its start and return the channel after it.

    By default the engine runs the start window (``start_window_s``) plus one sample; with
    ``FilterKind.ANCHORED`` the returned channel is already anchored, with ``FilterKind.EKF``
    it is the paper's EKF, and change detection is armed after the start window (the EKF's own
    convergence transient would look like changes).  ``in_window=True`` (anchored kind only)
    stops one sample after the window's first refit: the channel is anchored there but still
    collects its window (the switching filter's test inside the window).
    """
    N = len(inputs)
    w_end = start_window_end(inputs.dt_s, config.start_window_s)
    after = min(w_end + 2, N)
    start = after
    if in_window and config.kind is FilterKind.ANCHORED:
        first_fit = config.next_window_fit_s(0.0)
        start = min(start_window_end(inputs.dt_s, first_fit) + 2, after)
    engine = Engine(config)
    state, out = engine.run(engine.initial_state(inputs), inputs, 0, start)
    return StartedFilter(start, out, Channel(engine, state), after)


class ChangeOutputs:
    """Per-sample output buffers of a change-following run (N samples, n states)."""

    def __init__(self, N: int, n: int) -> None:
        self.x = np.empty((N, n))
        self.sigma = np.empty((N, n))
        self.nominal_x = np.empty((N, n))
        self.nominal_sigma = np.empty((N, n))
        self.nis = np.full(N, np.nan)
        self.gated = np.zeros(N, bool)
        self.warmup = np.zeros(N, bool)
        self.prob = np.zeros(N)
        self.structure = np.zeros(N, np.int8)
        self.disturbed = np.zeros(N, bool)

    def fill_start(self, sf: StartedFilter) -> None:
        """Rows of the start window: the plain filter's outputs."""
        r = sf.output
        s = slice(0, sf.start)
        for dst in (self.x, self.nominal_x):
            dst[s] = r.x
        for dst in (self.sigma, self.nominal_sigma):
            dst[s] = r.sigma
        self.nis[s] = r.nis
        self.gated[s] = r.gated
        self.warmup[s] = r.warmup

    def store(self, k: int, x: np.ndarray, P: np.ndarray, nominal: Channel) -> None:
        """Row ``k``: the combined estimate ``x, P`` and the nominal channel's."""
        self.x[k] = x
        self.sigma[k] = np.sqrt(np.maximum(np.diag(P), 0.0))
        self.nominal_x[k] = nominal.x
        self.nominal_sigma[k] = nominal.state.sigma

    def store_row(self, k: int, info: UpdateInfo) -> None:
        """Row ``k``: the nominal channel's own output row (``info`` of its step), for the
        combined estimate too (no changed structure in force)."""
        for dst in (self.x, self.nominal_x):
            dst[k] = info.x
        for dst in (self.sigma, self.nominal_sigma):
            dst[k] = info.sigma

    def finish(self, inputs: FilterInputs, layout: StateLayout,
               detections: list[tuple[int, float]], settle_s: float, method: ChangeMethod,
               onsets: list[int] | None = None,
               returns: frozenset[int] = frozenset()) -> ChangeRun:
        """Mark the settling samples after each declared change and package the run
        (``returns``: positions in ``detections`` that are returns to a kept model)."""
        mark_settling(self.structure, inputs.time_s, [d[0] for d in detections], settle_s)
        events = build_events(inputs, self.x, self.sigma, detections, settle_s, method, onsets,
                              returns)
        return ChangeRun(layout, self.x, self.sigma, self.nis, self.gated, self.warmup,
                         self.prob, self.structure, self.disturbed, events, self.nominal_x,
                         self.nominal_sigma)


@dataclass
class ChangeSetup:
    """What every change-following run starts with (:func:`begin_change_run`)."""

    config: SwitchingConfig
    layout: StateLayout
    out: ChangeOutputs
    started: StartedFilter
    known: set[int]
    jump_cov: np.ndarray
    channel: Channel


def begin_change_run(inputs: FilterInputs, config: SwitchingConfig | None,
                     started: StartedFilter | None,
                     event_times_s: tuple[float, ...], in_window: bool = False) -> ChangeSetup:
    """The common start of the change followers: configuration, output buffers filled over the
    start window, the known event rows (validated), the jump covariance and a channel copied
    from the start (``started`` is shared, never modified).  ``in_window``: the start stops
    after the window's first refit (:func:`start_filter`) when ``started`` is not given."""
    cfg = config or SwitchingConfig()
    lay = cfg.filter.layout
    out = ChangeOutputs(len(inputs), lay.size)
    sf = started or start_filter(inputs, cfg.filter, in_window)
    out.fill_start(sf)
    known = known_indices(inputs, sf.after_window, tuple(event_times_s))
    return ChangeSetup(cfg, lay, out, sf, known, jump_covariance(lay, cfg), sf.channel.copy())


def known_indices(inputs: FilterInputs, start: int, times: tuple[float, ...]) -> set[int]:
    """Sample indices of known change times (each must lie after the start window)."""
    t = inputs.time_s
    out = set()
    for tt in times:
        if not np.isfinite(tt) or tt < t[0] or tt > t[-1]:
            raise ValueError(f"event time {tt} s is outside the log ({t[0]:.1f}–{t[-1]:.1f} s)")
        k = int(np.searchsorted(t, tt, side="left"))
        if k < start:
            raise ValueError(f"event time {tt} s falls inside the start window (before "
                             f"{t[start]:.1f} s); events there are not supported")
        out.add(k)
    return out


def events_summary(events: list[ChangeEvent]) -> dict[str, Any]:
    """The change keys of an estimate's summary: ``changes`` (count), ``change_times_s`` and
    ``change_kinds`` (:class:`ChangeKind` values), in the events' order."""
    return {"changes": len(events), "change_times_s": [e.time_s for e in events],
            "change_kinds": [e.kind.value for e in events]}


def build_events(
    inputs: FilterInputs,
    x: np.ndarray,
    sigma: np.ndarray,
    detections: list[tuple[int, float]],
    settle_s: float,
    method: ChangeMethod,
    onsets: list[int] | None = None,
    returns: frozenset[int] = frozenset(),
) -> list[ChangeEvent]:
    """Events from detection indices: jump = estimate ``settle_s`` later − estimate before.

    ``detections`` holds ``(index, probability)``; the "after" sample is ``settle_s`` after the
    detection or the sample before the next detection, whichever comes first.  The
    detections at the positions in ``returns`` are returns to a kept model
    (:attr:`ChangeKind.RETURN`).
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
            jump={c: float(v) for c, v in zip(COEFF_LABELS, jump, strict=True)},
            jump_sigma={c: float(v) for c, v in zip(COEFF_LABELS, js, strict=True)},
            method=method.value,
            kind=ChangeKind.RETURN if j in returns else ChangeKind.CHANGE))
    return events


def mark_settling(structure: np.ndarray, t: np.ndarray, idx: list[int], settle_s: float) -> None:
    """Structure 1 from each declaration ``idx`` for ``settle_s`` (in place)."""
    for k in idx:
        end = int(np.searchsorted(t, t[k] + settle_s, side="left"))
        structure[k:end] = 1
