"""Public estimation API: record in, estimate table out (the output contract of issue 3).

One vocabulary of methods (:class:`Method`, the values of ``--filter``): the engine-driven
filters ``anchored`` (default), ``ekf``, the change followers ``switching``, ``cusum``, ``glr``,
and the fixed-coefficient baselines ``swing`` and ``batch``.  Known change times
(``event_times_s``, ``--event-time``) give covariance restoration there with ``anchored`` and
``ekf`` (the known-time oracle) and are added as known events to the change followers.  An
option that does not apply to the chosen method is an error naming both.

Output columns (one row per input sample, same order): ``time_s``, ``heading_mag_deg``,
``heading_mag_sigma_deg``, ``heading_deg`` (true = magnetic + declination), ``declination_deg``,
``inclination_deg``, ``inclination_sigma_deg``, ``field_nT``, ``field_sigma_nT``, ``a`` … ``k``,
``P_nT``, ``Q_nT``, ``R_nT``, each coefficient with a ``_sigma`` column, ``nis``, ``gated``,
``warmup`` (inside the start window), and with the optional states ``yaw_rate_bias_dps``,
``yaw_rate_scale``, ``lag_s`` (+ sigmas) and ``ins_heading_corrected_deg`` (the INS heading corrected by the filter).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from ..frames import tilt_compensated_heading, wrap_angle, wrap_deg_360
from ..record import FlightRecord
from .changes import events_summary
from .ekf import FilterConfig, FilterKind, FilterResult
from .inputs import FilterInputs, SiteOverride, prepare_inputs
from .layout import FIELD, HEADING, INCLINATION, INDUCED, PERMANENT, StateLayout
from .output import COEFF_COLUMNS, OUTPUT_COLUMNS, estimate_frame
from .ratelimit import run_filter_limited, update_rate_hz

__all__ = [
    "Method",
    "EstimatorKind",
    "EstimateOptions",
    "EstimateOutput",
    "estimate",
    "estimate_inputs",
    "align_time",
    "estimate_frame",
    "estimate_summary",
    "OUTPUT_COLUMNS",
]

class Method(str, enum.Enum):
    """Estimation methods (``--filter``; case-insensitive, ``ekf-cusum`` accepted for ``cusum``)."""

    ANCHORED = "anchored"  # default: consistent, batch-started first-estimate-Jacobian filter
    EKF = "ekf"  # the paper's EKF
    SWING = "swing"  # fixed deviation A–E from a ground compass swing (traditional)
    BATCH = "batch"  # fixed full 3×3 + hard-iron batch least-squares fit (autopilot style)
    SWITCHING = "switching"  # two-structure switching filter for abrupt carrier-field changes
    CUSUM = "cusum"  # anchored filter + CUSUM on NIS + covariance reset
    GLR = "glr"  # anchored filter + windowed Willsky–Jones GLR with state correction

    @classmethod
    def parse(cls, text: str | Method) -> Method:
        """Method from a name (case-insensitive); the error lists the choices."""
        if isinstance(text, cls):
            return text
        key = str(text).strip().lower()
        key = {"ekf-cusum": "cusum"}.get(key, key)
        try:
            return cls(key)
        except ValueError:
            raise ValueError(f"--filter {text!r}: choose one of "
                             f"{', '.join(m.value for m in cls)}") from None

    @property
    def runs_engine(self) -> bool:
        """Driven by the filter engine (causal, online; the baselines fit the whole log)."""
        return self not in (Method.SWING, Method.BATCH)

    @property
    def follows_changes(self) -> bool:
        return self in (Method.SWITCHING, Method.CUSUM, Method.GLR)

    @property
    def filter_kind(self) -> FilterKind:
        """Kind of the underlying heading filter."""
        return FilterKind.EKF if self is Method.EKF else FilterKind.ANCHORED


#: Former name of :class:`Method` (the same enum).
EstimatorKind = Method


@dataclass(frozen=True)
class EstimateOptions:
    """What to run and how (see :class:`FilterConfig` for the filter tuning).

    ``event_times_s``: known carrier-field change times, s (record time).  ``eddy_evidence``:
    also test the eddy-current block on the start window (:func:`~.eddy.eddy_evidence`; the
    summary's ``eddy_evidence``; one more run of the window; anchored filter with the lag
    state).  ``switching``:
    tuning of the change followers (its ``filter`` is replaced by ``config`` with the method's
    filter kind).  Options that do not apply to ``kind`` raise ``ValueError`` naming both.
    """

    kind: Method = Method.ANCHORED
    config: FilterConfig = field(default_factory=FilterConfig)
    site: SiteOverride = field(default_factory=SiteOverride)
    field_model: str = "auto"
    anomaly: Any = None
    axis_map: str | None = None
    swing: pd.DataFrame | None = None  # columns heading_mag_deg, compass_deg (swing baseline)
    swing_noise_deg: float = 0.1
    event_times_s: tuple[float, ...] = ()
    eddy_evidence: bool = False
    switching: Any = None

    def __post_init__(self) -> None:
        kind = Method.parse(self.kind)
        object.__setattr__(self, "kind", kind)
        object.__setattr__(self, "event_times_s", tuple(float(t) for t in self.event_times_s))
        bad: list[str] = []
        if self.swing is not None and kind is not Method.SWING:
            bad.append("--swing (a compass swing table) applies only to --filter swing")
        if not kind.runs_engine:
            if self.event_times_s:
                bad.append("--event-time (known change times) needs a filter "
                           "(anchored, ekf, switching, cusum, glr)")
            if self.config.lag is True:
                bad.append("--lag (fluxgate lag state) needs a filter")
            if self.config.eddy_currents:
                bad.append("--eddy (eddy-current states) needs a filter")
            if self.config.yaw_rate_bias:
                bad.append("--yaw-rate-bias (heading-rate bias state) needs a filter")
            if self.config.yaw_rate_scale:
                bad.append("--yaw-rate-scale (heading-rate scale-factor state) needs a filter")
            if self.config.mag_delay_s is not None:
                bad.append("--delay-s (magnetometer delay) needs a filter")
        if self.eddy_evidence and not (kind is Method.ANCHORED and self.config.lag is not False
                                       and not self.event_times_s):
            bad.append("--eddy-evidence (the start window's test of the eddy block) needs "
                       "--filter anchored with the lag state and no --event-time")
        if self.switching is not None and not (kind.follows_changes or self.event_times_s):
            bad.append("a switching configuration applies only to switching, cusum, glr or "
                       "--event-time")
        if bad:
            raise ValueError("; ".join(f"{b}, not --filter {kind.value}" for b in bad))

    def change_config(self) -> Any:
        """The :class:`~.changes.SwitchingConfig` of a change-following run."""
        from .changes import SwitchingConfig

        base = self.switching or SwitchingConfig()
        return replace(base, filter=replace(self.config, kind=self.kind.filter_kind))


@dataclass(frozen=True)
class EstimateOutput:
    """Result of :func:`estimate`: the output table and a summary dictionary.

    ``result`` holds the plain filters' per-sample states (None for other methods); ``events``
    the declared or known carrier-field changes (:class:`~.changes.ChangeEvent`).
    """

    frame: pd.DataFrame
    summary: dict[str, Any]
    inputs: FilterInputs
    result: FilterResult | None = None
    events: list[Any] = field(default_factory=list)


def _heading_sigma_from_noise(inputs: FilterInputs, config: FilterConfig) -> np.ndarray:
    """σ of a compass heading from fluxgate and attitude noise alone (rad), per sample."""
    inc = inputs.prior.inclination_rad
    h = inputs.prior.total_nT * np.cos(inc)
    var = (config.mag_noise_nT / h) ** 2 + (np.tan(inc) * np.radians(config.attitude_noise_deg)) ** 2
    return np.sqrt(var)


def _fixed_coefficient_frame(
    inputs: FilterInputs, config: FilterConfig, A: np.ndarray, p: np.ndarray,
    heading: np.ndarray, heading_sigma: np.ndarray, coef_sigma: np.ndarray,
) -> pd.DataFrame:
    lay = StateLayout()
    n = len(inputs)
    x = np.zeros((n, lay.size))
    s = np.zeros((n, lay.size))
    x[:, HEADING] = heading
    s[:, HEADING] = heading_sigma
    x[:, INCLINATION] = inputs.prior.inclination_rad
    x[:, FIELD] = inputs.prior.total_nT
    s[:, INCLINATION] = np.radians(config.inclination_sigma0_deg)
    s[:, FIELD] = config.field_sigma0_nT
    x[:, INDUCED] = A.ravel()
    x[:, PERMANENT] = p
    s[:, 3:15] = coef_sigma
    nan = np.full(n, np.nan)
    gated = ~np.all(np.isfinite(inputs.mag_nT), axis=1)
    return estimate_frame(inputs, lay, x, s, nan, gated, np.zeros(n, bool))


def _compensated_heading(inputs: FilterInputs, A: np.ndarray, p: np.ndarray) -> np.ndarray:
    corrected = np.linalg.solve(np.eye(3) + A, (inputs.mag_nT - p).T).T
    return tilt_compensated_heading(corrected, inputs.pitch_rad, inputs.roll_rad)


@dataclass(frozen=True)
class FlightFit:
    """A batch fit over a whole flight (:func:`fit_whole_flight`).

    ``fit`` is the :class:`~.batch.BatchFit` over the samples ``index`` (every ``step``-th);
    ``cum`` (N, 3) and ``tk`` (N,) are the known offsets and times of all samples.
    """

    fit: Any
    index: np.ndarray
    cum: np.ndarray
    tk: np.ndarray
    step: int


def fit_whole_flight(
    inputs: FilterInputs,
    config: FilterConfig,
    max_samples: int,
    knot_spacing_s: float | None = None,
) -> FlightFit:
    """Regularized batch fit of the static problem over a whole flight (full 3×3 + hard iron).

    At most ``max_samples`` evenly decimated samples are used; each stands for ``step``
    samples, so its noise variances are divided by ``step``.  With ``knot_spacing_s`` heading,
    inclination and field may wander as random walks on knots that far apart (intensities from
    ``config``), as in the anchored filter's window fit.
    """
    from .attitude import jacobian_attitude
    from .batch import cumulative_offsets, fit_window
    from .start import initial_state

    cfg = replace(config, yaw_rate_bias=False, yaw_rate_scale=False, lag=False,
                  attitude_errors=False)
    x0, P0 = initial_state(inputs, cfg)
    n = len(inputs)
    step = max(1, n // max_samples)
    idx = np.arange(0, n, step)
    cum, tk = cumulative_offsets(inputs.rates_rad_s, inputs.dt_s, inputs.increments, 0)
    att_jac = jacobian_attitude(inputs.pitch_rad, inputs.roll_rad, inputs.dt_s, cfg)
    walk = None
    if knot_spacing_s is not None:
        q = cfg.q_rate
        walk = np.array([q[HEADING], q[INCLINATION], q[FIELD]])
    fit = fit_window(x0, P0, inputs.mag_nT[idx], inputs.pitch_rad[idx], inputs.roll_rad[idx],
                     np.ascontiguousarray(att_jac[idx]), inputs.rates_rad_s[idx], cum[idx],
                     tk[idx], cfg.mag_noise_nT**2 / step, cfg.att_var / step,
                     knot_spacing_s=knot_spacing_s, walk_rates=walk)
    return FlightFit(fit, idx, cum, tk, step)


def _run_batch(inputs: FilterInputs, config: FilterConfig) -> pd.DataFrame:
    """Batch full 3×3 + hard-iron fit over the whole log, applied as fixed coefficients."""
    fit = fit_whole_flight(inputs, config, max_samples=3000).fit
    A = fit.theta[INDUCED].reshape(3, 3)
    p = fit.theta[PERMANENT]
    heading = _compensated_heading(inputs, A, p)
    sig = _heading_sigma_from_noise(inputs, config)
    coef_sigma = np.sqrt(np.diag(fit.covariance)[3:15])
    return _fixed_coefficient_frame(inputs, config, A, p, heading, sig, coef_sigma)


def simulate_ground_swing(
    record: FlightRecord, rng: np.random.Generator, noise_deg: float = 0.1, headings: int = 8
) -> pd.DataFrame:
    """A ground compass swing with the record's true coefficients at its first sample.

    Level, at ``headings`` equally spaced magnetic headings; the compass reads the
    tilt-compensated heading of the distorted field plus white noise ``noise_deg``.
    """
    from ..frames import body_field

    A, p = record.true_coefficients()
    inc = np.radians(record.column("true_inclination_deg")[0])
    tot = record.column("true_field_nT")[0]
    psi = np.radians(np.arange(headings) * 360.0 / headings)
    H = body_field(psi, 0.0, 0.0, tot, inc)
    r = H @ (np.eye(3) + A[0]).T + p[0]
    comp = tilt_compensated_heading(r, 0.0, 0.0) + np.radians(noise_deg) * rng.standard_normal(
        headings)
    return pd.DataFrame({"heading_mag_deg": np.degrees(psi),
                         "compass_deg": wrap_deg_360(np.degrees(comp))})


def _run_swing(inputs: FilterInputs, config: FilterConfig, swing: pd.DataFrame) -> pd.DataFrame:
    """Traditional compass: raw tilt-compensated heading corrected by the swing's A–E curve."""
    from ..deviation import deviation_curve_exact, fit_deviation_from_swing

    missing = {"heading_mag_deg", "compass_deg"} - set(swing.columns)
    if missing:
        raise ValueError(f"swing table lacks column(s) {sorted(missing)}")
    coeffs = fit_deviation_from_swing(np.radians(swing["heading_mag_deg"].to_numpy(float)),
                                      np.radians(swing["compass_deg"].to_numpy(float)))
    compass = tilt_compensated_heading(inputs.mag_nT, inputs.pitch_rad, inputs.roll_rad)
    # δ = ψ_m − ψ_c is a function of ψ_m: fixed-point iteration ψ_m = ψ_c + δ(ψ_m)
    psi = compass.copy()
    for _ in range(4):
        psi = wrap_angle(compass + deviation_curve_exact(coeffs, psi))
    sig = np.hypot(_heading_sigma_from_noise(inputs, config), np.radians(0.1))
    n = len(inputs)
    nan = np.full(12, np.nan)
    frame = _fixed_coefficient_frame(inputs, config, np.zeros((3, 3)), np.zeros(3), psi, sig,
                                     nan)
    for c in COEFF_COLUMNS:
        frame[c] = np.nan
    frame.attrs["deviation_deg"] = {k: float(v) for k, v in zip(
        "ABCDE", np.degrees(coeffs.as_array()), strict=True)}
    del n
    return frame


def estimate(record: FlightRecord, options: EstimateOptions | None = None) -> EstimateOutput:
    """Estimate heading (and the carrier field, inclination, field modulus) over a clean record.

    This runs one method over a record as it is (a log with faults is refused by the input
    checks); :func:`magheading.pipeline.estimate_robust` is the robust, causal pipeline around
    it that ``magheading estimate`` runs.

    Parameters
    ----------
    record : FlightRecord
    options : EstimateOptions, optional

    Returns
    -------
    EstimateOutput
        ``frame`` follows the output contract (module docstring, plus ``change_prob``,
        ``structure`` and ``disturbed`` for the change followers and known events);
        ``summary`` has counts and final values.
    """
    opt = options or EstimateOptions()
    inputs = prepare_inputs(record, site=opt.site, field_model=opt.field_model,
                            anomaly=opt.anomaly, axis_map=opt.axis_map)
    return estimate_inputs(record, inputs, opt)


def estimate_inputs(record: FlightRecord | None, inputs: FilterInputs,
                    options: EstimateOptions) -> EstimateOutput:
    """:func:`estimate` on prepared inputs (``record`` only for a simulated swing's truth)."""
    opt = options
    result: FilterResult | None = None
    evidence: dict[str, Any] | None = None
    events: list[Any] = []
    block_rows = 1
    kind = opt.kind
    if kind.runs_engine and (kind.follows_changes or opt.event_times_s):
        from .switching import estimate_changes

        frame, events = estimate_changes(inputs, kind.value, opt.change_config(),
                                         opt.event_times_s)
        delay = None
    elif kind.runs_engine:
        cfg = replace(opt.config, kind=kind.filter_kind)
        inputs, delay = align_time(inputs, cfg)
        result, block_rows = run_filter_limited(inputs, cfg)
        frame = estimate_frame(inputs, cfg.layout, result.x, result.sigma, result.nis,
                               result.gated, result.warmup)
        if opt.eddy_evidence:
            from .eddy import eddy_evidence

            evidence = eddy_evidence(inputs, cfg).as_dict()
    elif kind is Method.BATCH:
        frame = _run_batch(inputs, opt.config)
        delay = None
    else:
        delay = None
        swing = opt.swing
        if swing is None:
            if record is None or not record.has_truth:
                raise ValueError("the swing baseline needs a compass swing table (--swing FILE "
                                 "with columns heading_mag_deg, compass_deg)")
            swing = simulate_ground_swing(record, np.random.default_rng(0), opt.swing_noise_deg)
        frame = _run_swing(inputs, opt.config, swing)
    notes = list(inputs.notes) + (list(result.notes[len(inputs.notes):]) if result else [])
    summary = estimate_summary(opt, inputs, frame, notes)
    if delay is None and "lag_s" in frame and np.isfinite(frame["lag_s"].iloc[-1]):
        # the lag state is, to first order, the magnetometer's delay against the attitude
        # plus the sensor's own first-order lag: the two are one term in the data
        delay = (float(frame["lag_s"].iloc[-1]), "estimated (lag state: delay + sensor lag)")
        summary["delay_sigma_s"] = float(frame["lag_s_sigma"].iloc[-1])
    if block_rows > 1:
        summary["update_rate_hz"] = update_rate_hz(inputs, block_rows)
        summary["update_block_samples"] = block_rows
    if delay is not None:
        summary["delay_s"] = delay[0]
        summary["delay_source"] = delay[1]
    if kind.follows_changes or opt.event_times_s:
        summary.update(events_summary(events))
    if evidence is not None:
        summary["eddy_evidence"] = evidence
    return EstimateOutput(frame, summary, inputs, result, events)


def align_time(inputs: FilterInputs, config: FilterConfig) -> tuple[FilterInputs, Any]:
    """Magnetometer–attitude delay for a filter run (:mod:`.timing`).

    ``config.mag_delay_s`` set: that delay, applied from the first row (``"given"``).  Unset,
    for the anchored filter: estimated on the start window and applied from the row after it
    (``"estimated"``; causal).  The paper's EKF: none.  Returns the inputs to run and
    ``(delay_s, source)`` (``None`` for the EKF without a given delay).
    """
    from .start import start_window_end
    from .timing import delayed_inputs, scan_delay

    if config.mag_delay_s is not None:
        return delayed_inputs(inputs, float(config.mag_delay_s), 0), (
            float(config.mag_delay_s), "given")
    if config.kind is not FilterKind.ANCHORED or not config.estimate_delay:
        return inputs, None
    w_end = start_window_end(inputs.dt_s, config.start_window_s)
    if w_end >= len(inputs) - 1:
        return inputs, (0.0, "too short to estimate")
    est = scan_delay(inputs, config, w_end, config.delay_max_s)
    return delayed_inputs(inputs, est.delay_s, w_end + 1), (
        est.delay_s, "estimated" if est.significant else "not significant (0 used)")


def estimate_summary(
    options: EstimateOptions, inputs: FilterInputs, frame: pd.DataFrame, notes: list[str]
) -> dict[str, Any]:
    """Summary of an estimate table: counts, final values, mean NIS of the accepted updates."""
    last = frame.iloc[-1]
    summary: dict[str, Any] = {
        "estimator": options.kind.value,
        "samples": int(len(frame)),
        "duration_s": float(inputs.time_s[-1] - inputs.time_s[0]),
        "gated": int(frame["gated"].sum()),
        "field_model": inputs.prior.model,
        "final_heading_mag_deg": float(last["heading_mag_deg"]),
        "final_heading_mag_sigma_deg": float(last["heading_mag_sigma_deg"]),
        "final_inclination_deg": float(last["inclination_deg"]),
        "final_field_nT": float(last["field_nT"]),
        "notes": notes,
    }
    if "nis" in frame and np.isfinite(frame["nis"]).any():
        summary["mean_nis"] = float(np.nanmean(frame["nis"][~frame["gated"]]))
    return summary
