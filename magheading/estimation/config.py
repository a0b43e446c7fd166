"""Tuning of the heading filters: :class:`FilterKind` and :class:`FilterConfig`.

Parameters only (VQF style): the evolving state lives in :class:`~.engine.FilterState` and the
coefficients derived from a config (random-walk intensities, gate, noise variances) in
:class:`~.engine.Engine`.
"""

from __future__ import annotations

import bisect
import enum
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.stats import chi2

from .layout import FIELD, HEADING, INCLINATION, INDUCED, PERMANENT, StateLayout
from .loadstep import MAX_CANDIDATES

__all__ = ["FilterKind", "FilterConfig"]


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
    disagreement is the model's problem, not an outlier); the anchored filter then first adds
    ``gated_recovery_s`` seconds of random-walk variance to heading, inclination and field.
    The initial heading is taken from the first ``init_samples`` usable magnetometer samples;
    the default 1 keeps every output causal (a larger value makes the first rows depend on the
    samples after them).  The Jacobian's attitude smoother sizes its window from the first
    positive sampling interval (``jacobian_attitude_window_s`` of samples).  The start-window
    fit uses at most ``window_fit_max_samples`` samples (decimated at higher rates).  Inside
    the window the anchored filter does not wait for its end: the window so far is refitted at
    the times of :meth:`window_fit_times_s` (the first at ``start_window_s / 2^window_refits``,
    each next ``window_refit_ratio`` times later but at most ``window_refit_max_gap_s`` after
    it: 0.94, 1.17, 1.46 … 33.3, 41.6, 51.6 … 111.6, 120 s, 26 fits by default) and the filter
    continues anchored at each fit, so the window's rows come from a fit of the samples before
    them (causal) instead of the plain EKF, whose linearization at its moving estimate made
    them overconfident.  Every fit starts from the prior at the window's first sample (the
    previous fit only gives its first start point), so the end of the window is fitted on the
    same terms with or without the refits; a different start can still end the iterations at
    a slightly different point (measured: within 0.7 σ of each coefficient).  Between two
    refits the filter runs on its own, and with the coefficients still poorly known it can walk
    far along a nearly unobservable ridge while its σ shrinks: with the halvings of before
    (ratio 2, no cap) the ideal textbook flight (90-s window) held a 30° bank from 26 to 45 s
    at 8–14° heading error with σ 0.3–0.9°; a fit at 30 s puts it back inside σ
    (``tests/test_window_refits.py``: window NEES 21.6 → 1.6 over six flights).
    ``window_first_estimate`` (default on): inside the window the anchored filter linearizes
    as after it (``Mode.FIRST_ESTIMATE``): from the first sample at the prior, and in steady
    flight the anchor keeps its own heading between the refits instead of following the
    estimate.  Off: the rows before the first refit are the plain EKF's and the anchor's
    heading follows the estimate until the window's end.  Measurements of the schedule, the
    mode and the window length: ``docs/tuning.md`` (start window).

    Coefficient random walks (``induced_rw_rts`` per √s, ``permanent_rw_nT_rts`` nT per √s):
    what the 12 coefficients look like from the magnetometer drifts during a flight.  A slowly
    varying attitude-reference error (the Gauss–Markov and Schuler errors of an aided INS,
    0.03° over minutes for a tactical unit) is a slowly varying misalignment, i.e. a drifting
    ``A`` (≈ 4·10⁻⁵/√s for 0.03° with a 5-min time constant); temperature moves the scale by
    10–40 ppm/K and the bias by about 1 nT/K; switched loads too small for the step test
    (below, tens of nT every few minutes) move the permanent field in steps the filter can only
    follow as a walk (1.5 nT/√s since 2026-12-21, 0.5 before: the σ claimed in cruise was too
    small for the error those steps leave).  The values chosen: ``docs/tuning.md``
    (coefficient random walks).

    Lag/delay state (``lag``; None: on for the anchored filter, off for the paper's EKF): a
    magnetometer sample that lags the attitude by a delay ``d`` and a sensor with first-order
    time constant ``τ`` both read, to first order, ``h − (d + τ)·ḣ``: the data see one term,
    estimated as one state (prior ``lag_prior_s`` ± ``lag_sigma0_s``) and reported as the
    estimated delay.  The pitch and roll rates of that term are shrunk towards zero by their
    noise measured in the data (``lag_rate_shrink_sigmas`` σ, noise averaged over
    ``lag_rate_noise_tau_s``; 0 turns it off, see :mod:`.rates`): noisy attitude differences
    otherwise pull the state towards zero (errors in variables).  The term takes the pitch and
    roll rates of the sample's own interval (``lag_rate_delay_samples = 0``, the default since
    2026-12-21, when the dense start-window refits came): the exact first-order term; 1 takes
    those of the interval before, which keeps this sample's attitude error out of the regressor
    but puts the term one sample late, hundreds of nT at a 10 Hz roll-in.
    ``lag_response_share`` (default 0.75; 0 until 2026-12-21) splits the state into a sensor
    time constant (that share) and a delay, and passes the term's pitch and roll rates through
    the time constant's first-order response, which the first-order expansion lacks at a
    roll-in (:mod:`.rates`; SPEC §2 puts a fluxgate's time constant at 0.1–0.5 s and a bus
    delay at tens of ms).  Measurements of the four (interval, share) pairs: ``docs/tuning.md`` (lag term).

    Heading-rate input errors that grow with the angle turned (scale factor, axis misalignment
    of a MEMS gyro) enter as a random walk of ``heading_turn_rw_deg_rtdeg`` degrees per
    √degree turned, on top of
    ``heading_rw_deg_rts`` per √s.  A constant scale-factor error of that input (a gyro's heading
    integrated by ``1 + s`` times the angle turned) is better modelled as a state:
    ``yaw_rate_scale`` (off by default) adds it, ``ψ_{k+1} = ψ_k + (1 + s)·Δψ_input``, with prior
    σ ``yaw_rate_scale_sigma0`` (unit 1: 0.005 = 0.5 %) and a random walk of
    ``yaw_rate_scale_rw_rts`` per √s (the scale of a MEMS gyro drifts slowly with temperature).
    ``s`` is the correction of the input: a gyro whose rate reads ``1 + s_g`` times the true
    one gives ``s = 1/(1 + s_g) − 1 ≈ −s_g``.
    Off by default; measurements: ``docs/tuning.md`` (heading-rate scale factor).
    The lag term of the measurement model keeps the input rate without the scale: the
    neglected term ``τ·s·ψ̇`` is 2.5·10⁻⁴ rad of heading at τ = 0.05 s, s = 0.5 %, 1 rad/s.

    Eddy currents (``eddy_currents``, off by default; needs the lag state): the Tolles–Lawson
    eddy block, a field ``E·ḣ_E`` proportional to the body-frame rate of change of the Earth
    field, ``E`` 3×3 in s, as 9 constant states (prior 0 ± ``eddy_sigma0_s``, random walk
    ``eddy_rw_s_rts`` per √s).  They share the lag term's regressor (its rates, shift,
    shrinkage and response), so together with it the filter fits a full 3×3 rate-of-change
    term: per-axis time constants, and fields induced across the axes.  The 9 states take
    their information from the manoeuvres only and where the carrier's eddy field is small
    they add variance for nothing, so they stay off; :func:`~.eddy.eddy_evidence`
    (``estimate --eddy-evidence``) tests on the start window whether the data ask for them.
    Measurements: ``docs/tuning.md`` (eddy-current states).

    Attitude-reference errors (``attitude_errors``; None: on for the anchored filter, off for
    the paper's EKF): the pitch and roll of an aided INS or an AHRS are off by errors that
    wander over minutes (Gauss–Markov, Schuler), besides the white ``attitude_noise_deg``.  A
    tilt error turns the body-frame field about a horizontal axis, which the heading takes
    ``tan I`` times (3× at 72° inclination); taken for white noise it is averaged down and the
    claimed σ is too small.  Two states ``δϑ, δγ`` (the measurement model sees the reference
    plus them) follow a first-order Gauss–Markov process of σ ``attitude_error_sigma_deg`` and
    time constant ``attitude_error_tau_s`` (defaults: a tactical-grade aided INS, 0.03° over
    5 min; an AHRS wants ~0.2° over 2 min).  The start-window fit holds them at their mean
    (zero) and its covariance pass carries them (``attitude_errors_in_window=False``); with
    ``True`` the fit lets them wander as random walks over the window, which suits a world
    whose only manoeuvre-correlated error is the attitude's, but elsewhere gives the
    window's unmodelled terms (lag, eddy and manoeuvre currents) a place to go.  Measurements: ``docs/tuning.md``
    (attitude-error states).

    Magnetometer delay against the attitude (``mag_delay_s``, s; :mod:`.timing`): a number
    applies it from the first row.  ``None`` with ``estimate_delay=True`` (experimental, off
    by default: the EKF likelihood over the start window is not yet a smooth function of the
    delay, see :mod:`.timing`) estimates it on the start window (within ``±delay_max_s``,
    applied from the row after the window).

    A saved calibration (``calibrate --export json``) enters as the coefficient prior:
    ``induced_prior``, ``permanent_prior_nT`` and the full 12×12 ``coefficient_covariance``
    (flattened; replaces the diagonal of ``induced_sigma0`` / ``permanent_sigma0_nT``).
    ``fix_coefficients`` holds the 12 coefficients at their prior (no variance, no random walk).

    Adaptive magnetometer noise (``adaptive_noise``; ``None``: on for the anchored filter, off
    for the paper's EKF, which keeps its fixed R): the per-axis noise variance is estimated
    online from the innovations (variational Bayes, inverse-gamma posterior per axis) with
    ``mag_noise_nT`` as the prior mean, ``noise_prior_strength`` its weight in samples, and
    forgetting towards that prior with time constant ``noise_time_constant_s``; an innovation
    counts at most ``noise_innovation_cap`` times its variance.  The same defaults then serve a
    1-nT fluxgate and a 500-nT MEMS magnetometer.

    Time-correlated errors (``correlated_noise``, with the adaptive noise): a field the model
    lacks (a laboratory's gradients, an unmapped anomaly), coefficients off or an unmodelled
    lag leave innovations that persist, and a filter that takes them for white noise averages
    them down as if every sample were independent (σ shrinks as 1/√rate).  Per axis, the
    normalized innovation averaged over ``correlation_time_s`` is compared with what white
    innovations give (its mean square over ``correlation_average_s``); the ratio, at most
    ``correlation_max_inflation``, multiplies that axis's noise variance.  ``correlation_time_s``
    is 10 s (5 s from 2026-12-21 to 2026-12-25; back to 10 s with the later defaults, which
    made 10 s the better choice on the simulator and on the worst BROAD trial).  Measurements:
    ``docs/tuning.md`` (correlation time).

    Steps of the permanent field (``load_steps``; ``None``: on for the anchored filter, off
    for the paper's EKF): a switched electrical load is a step of the carrier field, which
    the slow random walk of ``permanent_rw_nT_rts`` would otherwise leave to the heading.  In
    steady flight (every rate input below ``load_step_steady_rate_dps``) a windowed GLR over
    the last ``load_step_window_s`` tests a step of ``(P, Q, R)`` (prior σ
    ``load_step_sigma_nT``); above ``load_step_threshold``, with ``load_step_min_s`` of
    samples after the step and steady flight from ``load_step_pre_s`` before it, the state is
    corrected (:mod:`.loadstep`).  Not tested in the start window and ``load_step_arm_s``
    after it.

    Update-rate limit (``max_update_rate_hz``, Hz; None or 0: off): a log sampled faster runs
    its measurement updates on causal block means of ``ceil(rate / limit)`` rows (magnetometer,
    pitch and roll averaged, heading and known increments summed) and every row gets the
    estimate after the last completed block propagated to it (:mod:`.ratelimit`); at or below
    the limit the run is unchanged.
    """

    kind: FilterKind = FilterKind.ANCHORED
    heading_sigma0_deg: float = 20.0
    inclination_sigma0_deg: float = 0.5
    field_sigma0_nT: float = 300.0
    induced_sigma0: float = 0.1
    permanent_sigma0_nT: float = 5000.0
    induced_prior: tuple[float, ...] = (0.0,) * 9
    permanent_prior_nT: tuple[float, float, float] = (0.0, 0.0, 0.0)
    coefficient_covariance: tuple[float, ...] | None = None
    fix_coefficients: bool = False
    heading_rw_deg_rts: float = 0.02
    heading_turn_rw_deg_rtdeg: float = 0.02
    inclination_rw_deg_rts: float = 0.01
    field_rw_nT_rts: float = 5.0
    induced_rw_rts: float = 1e-5
    permanent_rw_nT_rts: float = 1.5
    mag_noise_nT: float = 10.0
    attitude_noise_deg: float = 0.05
    gate_probability: float = 0.99999
    max_consecutive_gated: int = 20
    gated_recovery_s: float = 60.0
    fix_field: bool = False
    fix_inclination: bool = False
    yaw_rate_bias: bool = False
    yaw_rate_bias_sigma0_dps: float = 0.05
    yaw_rate_bias_rw_dps_rts: float = 1e-5
    yaw_rate_scale: bool = False
    yaw_rate_scale_sigma0: float = 0.005
    yaw_rate_scale_rw_rts: float = 1e-5
    lag: bool | None = None
    lag_prior_s: float = 0.0
    lag_sigma0_s: float = 0.05
    lag_rate_shrink_sigmas: float = 3.0
    lag_rate_noise_tau_s: float = 30.0
    lag_response_share: float = 0.75
    lag_rate_delay_samples: int = 0
    eddy_currents: bool = False
    eddy_sigma0_s: float = 0.01
    eddy_rw_s_rts: float = 0.0
    attitude_errors: bool | None = None
    attitude_error_sigma_deg: float = 0.03
    attitude_error_tau_s: float = 300.0
    attitude_errors_in_window: bool = False
    start_window_s: float = 120.0
    window_refits: int = 7
    window_refit_ratio: float = 1.25
    window_refit_max_gap_s: float = 10.0
    window_first_estimate: bool = True
    init_samples: int = 1
    jacobian_attitude_window_s: float = 40.0
    mag_delay_s: float | None = None
    estimate_delay: bool = False
    delay_max_s: float = 0.2
    adaptive_noise: bool | None = None
    noise_time_constant_s: float = 30.0
    noise_prior_strength: float = 2.0
    noise_innovation_cap: float = 25.0
    correlated_noise: bool = True
    correlation_time_s: float = 10.0
    correlation_average_s: float = 60.0
    correlation_max_inflation: float = 1000.0
    load_steps: bool | None = None
    load_step_threshold: float = 50.0
    load_step_window_s: float = 4.0
    load_step_min_s: float = 1.0
    load_step_pre_s: float = 2.0
    load_step_steady_rate_dps: float = 1.0
    load_step_arm_s: float = 120.0
    load_step_sigma_nT: float = 100.0
    window_knot_spacing_s: float = 5.0
    window_fit_max_samples: int = 2000
    steady_tilt_deg: float = 2.0
    steady_reference_s: float = 30.0
    max_update_rate_hz: float | None = 30.0

    def __post_init__(self) -> None:
        for name in ("heading_sigma0_deg", "inclination_sigma0_deg", "field_sigma0_nT",
                     "induced_sigma0", "permanent_sigma0_nT", "mag_noise_nT",
                     "yaw_rate_scale_sigma0"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FilterConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.coefficient_covariance is not None:
            c = np.asarray(self.coefficient_covariance, float)
            if c.size != 144 or not np.all(np.isfinite(c)):
                raise ValueError("FilterConfig.coefficient_covariance needs the 12×12 (144 "
                                 "finite values) covariance of a…k, P, Q, R")
            c = c.reshape(12, 12)
            if np.min(np.linalg.eigvalsh(0.5 * (c + c.T))) < -1e-9 * np.max(np.abs(np.diag(c))):
                raise ValueError("FilterConfig.coefficient_covariance is not positive "
                                 "semi-definite")
        if len(self.induced_prior) != 9:
            raise ValueError("FilterConfig.induced_prior needs the 9 values a b c d e f g h k")
        if not 0 < self.gate_probability <= 1:
            raise ValueError("FilterConfig.gate_probability must be in (0, 1]")
        if self.start_window_s <= 0:
            raise ValueError("FilterConfig.start_window_s must be > 0")
        if not (self.noise_time_constant_s > 0 and self.noise_prior_strength > 0
                and self.noise_innovation_cap > 1):
            raise ValueError("FilterConfig: noise_time_constant_s > 0, noise_prior_strength > 0"
                             " and noise_innovation_cap > 1")
        if not (self.load_step_threshold > 0 and self.load_step_window_s > 0
                and self.load_step_min_s >= 0 and self.load_step_pre_s >= 0
                and self.load_step_steady_rate_dps > 0 and self.load_step_arm_s >= 0
                and self.load_step_sigma_nT > 0
                and self.load_step_min_s < self.load_step_window_s):
            raise ValueError("FilterConfig: load_step_threshold, load_step_window_s, "
                             "load_step_steady_rate_dps and load_step_sigma_nT > 0; "
                             "load_step_min_s, load_step_pre_s, load_step_arm_s >= 0; "
                             "load_step_min_s < load_step_window_s")
        if not (self.correlation_time_s > 0 and self.correlation_average_s > 0
                and self.correlation_max_inflation >= 1):
            raise ValueError("FilterConfig: correlation_time_s > 0, correlation_average_s > 0 "
                             "and correlation_max_inflation >= 1")
        if not self.delay_max_s > 0:
            raise ValueError("FilterConfig.delay_max_s must be > 0")
        if not (self.attitude_error_sigma_deg > 0 and self.attitude_error_tau_s > 0):
            raise ValueError("FilterConfig: attitude_error_sigma_deg and attitude_error_tau_s "
                             f"must be > 0, got {self.attitude_error_sigma_deg}, "
                             f"{self.attitude_error_tau_s}")
        if not (self.eddy_sigma0_s > 0 and self.eddy_rw_s_rts >= 0):
            raise ValueError("FilterConfig: eddy_sigma0_s > 0 and eddy_rw_s_rts >= 0, got "
                             f"{self.eddy_sigma0_s}, {self.eddy_rw_s_rts}")
        if self.eddy_currents and not self.lag_on:
            raise ValueError("FilterConfig.eddy_currents (--eddy) needs the lag state (lag, "
                             "--lag; off for the paper's EKF unless set): the eddy block shares "
                             "its rate regressor")
        if self.lag_rate_delay_samples not in (0, 1):
            raise ValueError(f"FilterConfig.lag_rate_delay_samples must be 0 or 1, got "
                             f"{self.lag_rate_delay_samples!r}")
        if not 0.0 <= self.lag_response_share <= 1.0:
            raise ValueError(f"FilterConfig.lag_response_share must be in [0, 1], got "
                             f"{self.lag_response_share}")
        if not (self.lag_rate_shrink_sigmas >= 0 and self.lag_rate_noise_tau_s > 0):
            raise ValueError("FilterConfig: lag_rate_shrink_sigmas >= 0 and "
                             "lag_rate_noise_tau_s > 0")
        if self.mag_delay_s is not None and not abs(self.mag_delay_s) <= 10.0:
            raise ValueError(f"FilterConfig.mag_delay_s {self.mag_delay_s} s: expected a delay "
                             "of at most a few seconds (units?)")
        if not 0 <= self.window_refits <= 10:
            raise ValueError("FilterConfig.window_refits must be in 0…10")
        if not self.window_refit_max_gap_s > 0:
            raise ValueError("FilterConfig.window_refit_max_gap_s must be > 0 s (inf: no cap)")
        if not 1.05 <= self.window_refit_ratio <= 4.0:
            raise ValueError(f"FilterConfig.window_refit_ratio {self.window_refit_ratio}: "
                             "expected 1.05…4 (each refit's window ÷ the previous one's)")
        if self.window_fit_max_samples < 10:
            raise ValueError("FilterConfig.window_fit_max_samples must be >= 10")
        if self.init_samples < 1 or self.max_consecutive_gated < 1:
            raise ValueError("FilterConfig.init_samples and max_consecutive_gated must be >= 1")
        if not self.gated_recovery_s >= 0:
            raise ValueError("FilterConfig.gated_recovery_s must be >= 0")
        if self.max_update_rate_hz is not None and not self.max_update_rate_hz >= 0:
            raise ValueError("FilterConfig.max_update_rate_hz must be >= 0 Hz (None or 0: off)")
        if not (self.yaw_rate_scale_sigma0 < 0.5 and self.yaw_rate_scale_rw_rts >= 0):
            raise ValueError("FilterConfig: yaw_rate_scale_sigma0 < 0.5 (unit 1: 0.005 = 0.5 %) "
                             "and yaw_rate_scale_rw_rts >= 0")
        if self.jacobian_attitude_window_s < 0:
            raise ValueError("FilterConfig.jacobian_attitude_window_s must be >= 0")

    def window_fit_times_s(self) -> tuple[float, ...]:
        """Start-window times of the window fits, s (ascending; the last is the window's end).

        The first at ``start_window_s / 2^window_refits``, then each ``window_refit_ratio``
        times the one before but never more than ``window_refit_max_gap_s`` after it.
        """
        return self._window_fit_schedule

    @cached_property
    def _window_fit_schedule(self) -> tuple[float, ...]:
        # computed once per (frozen) configuration: the engine and the switching filter ask
        # for the next fit at every sample of the window
        end = float(self.start_window_s)
        t = end / 2.0**self.window_refits
        times = []
        while t < end * (1.0 - 1e-9):
            times.append(t)
            t = min(t * self.window_refit_ratio, t + self.window_refit_max_gap_s)
        times.append(end)
        return tuple(times)

    def next_window_fit_s(self, elapsed_s: float) -> float:
        """Start-window time of the next window fit after ``elapsed_s``, s (one of
        :meth:`window_fit_times_s`; the window's end once the refits are past)."""
        times = self._window_fit_schedule
        i = bisect.bisect_right(times, elapsed_s)
        return times[i] if i < len(times) else self.start_window_s

    def jacobian_attitude_samples(self, dt_s: float) -> int:
        """Samples of the attitude smoother for a sampling interval ``dt_s``."""
        if not dt_s > 0:
            return 1
        return max(1, int(round(self.jacobian_attitude_window_s / dt_s)))

    @property
    def noise_adaptive(self) -> bool:
        """Whether the magnetometer noise is estimated online (see ``adaptive_noise``)."""
        return self._anchored_default(self.adaptive_noise)

    @property
    def noise_params(self) -> np.ndarray:
        """``[on, tau_s, alpha0, beta0, cap, corr_on, T_c, max_inflation, T_w, turn_q]`` of
        the stepper's noise adaptation and turn noise (see :func:`~.stepper.run_steps`)."""
        a0 = self.noise_prior_strength
        return np.array([1.0 if self.noise_adaptive else 0.0, self.noise_time_constant_s, a0,
                         a0 * self.mag_noise_nT**2, self.noise_innovation_cap,
                         1.0 if self.correlated_noise else 0.0, self.correlation_time_s,
                         self.correlation_max_inflation, self.correlation_average_s,
                         self.heading_turn_q])

    @property
    def load_steps_on(self) -> bool:
        """Whether steps of the permanent field are tested (see ``load_steps``)."""
        return self._anchored_default(self.load_steps)

    @property
    def load_step_params(self) -> np.ndarray:
        """``[on, threshold, 1/σ², min_s, steady rate rad/s, pre_s, arm_s, window_s]`` of
        :func:`~.loadstep.load_step_update`."""
        return np.array([1.0 if self.load_steps_on else 0.0, self.load_step_threshold,
                         1.0 / self.load_step_sigma_nT**2, self.load_step_min_s,
                         np.radians(self.load_step_steady_rate_dps), self.load_step_pre_s,
                         self.load_step_arm_s, self.load_step_window_s])

    def load_step_rows(self, dt_s: float) -> int:
        """Candidates of the step test at sampling interval ``dt_s``: its window, at most
        :data:`~.loadstep.MAX_CANDIDATES`."""
        if not dt_s > 0:
            return 1
        return min(max(2, int(np.ceil(self.load_step_window_s / dt_s))), MAX_CANDIDATES)

    @property
    def heading_turn_q(self) -> float:
        """Heading variance added per radian turned by the heading-rate input, rad²/rad."""
        return float(np.radians(self.heading_turn_rw_deg_rtdeg) ** 2 / np.radians(1.0))

    @property
    def layout(self) -> StateLayout:
        return StateLayout(yaw_rate_bias=self.yaw_rate_bias, lag=self.lag_on,
                           attitude_error=self.attitude_errors_on,
                           yaw_rate_scale=self.yaw_rate_scale, eddy=self.eddy_currents)

    @property
    def lag_on(self) -> bool:
        """Whether the lag/delay state is in the layout (``lag``; None: for the anchored
        filter, not for the paper's 15-state EKF)."""
        return self._anchored_default(self.lag)

    @property
    def attitude_errors_on(self) -> bool:
        """Whether the attitude-error states are in the layout (``attitude_errors``; None: for
        the anchored filter)."""
        return self._anchored_default(self.attitude_errors)

    def _anchored_default(self, flag: bool | None) -> bool:
        """A feature switch whose ``None`` means: on for the anchored filter, off for the
        paper's EKF."""
        return self.kind is FilterKind.ANCHORED if flag is None else bool(flag)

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
        q[INDUCED] = 0.0 if self.fix_coefficients else self.induced_rw_rts**2
        q[PERMANENT] = 0.0 if self.fix_coefficients else self.permanent_rw_nT_rts**2
        if self.yaw_rate_bias:
            q[lay.bias_index] = np.radians(self.yaw_rate_bias_rw_dps_rts) ** 2
        if self.yaw_rate_scale:
            q[lay.scale_index] = self.yaw_rate_scale_rw_rts**2
        if lay.eddy:
            q[lay.block("eddy").slice] = 0.0 if self.fix_coefficients else self.eddy_rw_s_rts**2
        if lay.attitude_error:
            # Gauss–Markov intensity 2σ²/τ (the kernels discretize it exactly)
            q[lay.block("attitude_error").slice] = (
                2.0 * np.radians(self.attitude_error_sigma_deg) ** 2 / self.attitude_error_tau_s)
        return q

    @property
    def att_var(self) -> np.ndarray:
        return np.full(2, np.radians(self.attitude_noise_deg) ** 2)
