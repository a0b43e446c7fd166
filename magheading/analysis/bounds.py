"""Posterior Cramér–Rao bound and observability of the heading problem along a trajectory.

PCRB
----
For a linear-Gaussian model linearized at the *true* state path the Tichavský recursion of the
Bayesian information reduces to the Kalman covariance recursion with the Jacobians at the
truth::

    P⁻ = Φ P Φᵀ + G Q Gᵀ,    P = P⁻ − P⁻Hᵀ (H P⁻Hᵀ + R)⁻¹ H P⁻

A bound is a bound only when it assumes what the data contain (issue 12): :func:`bound_model`
reads the noise model of the generator from a simulated record's metadata (``generator``, see
:func:`magheading.scenario.generator_metadata`) and :func:`pcrb` uses exactly it — **as states
where the generator has states, as noise where it has white noise**:

* heading rate: the angle random walk and per-sample white noise as process noise of the
  heading; the Gauss–Markov bias instability and the turn-on bias as states (``Φ[ψ, b] =
  −φ Δt``, ``Φ[ψ, c] = −Δt``);
* attitude reference: white pitch/roll noise in ``R`` through ``∂h/∂(ϑ, γ)``; the
  Gauss–Markov error, the turn-on bias and the two quadratures of the Schuler oscillation as
  states seen through the same sensitivity;
* magnetometer: white noise plus quantization (``q²/12``) in ``R``; the Gauss–Markov error as
  states; the delay and the lag, when the generator draws them per run, as states with
  sensitivity ``−dr/dt`` (their first-order effect); the timing jitter in ``R`` as
  ``σ_j² ṙ ṙᵀ``;
* carrier: the eddy matrix, the amplitudes of the switched loads and the gains of the
  manoeuvre currents, when drawn per run, as states (sensitivities ``dH/dt``, the on/off mask,
  the lagged manoeuvre signal); the extra white noise of a load in ``R`` while it is on;
* coefficients: priors of the generator when it draws them, else the filter's prior; no random
  walk (the generator has none);
* the Earth field's deviation from the estimator's prior (crustal anomaly not in the prior,
  temporal variation): inclination and field as first-order Gauss–Markov deviations from the
  prior path, the declination deviation as a state that moves the magnetic heading; σ and
  correlation time are measured on the record's truth against the prior the estimator used
  (with ``--anomaly-map`` that prior contains the map, and the deviation shrinks).

Terms the generator draws nowhere (a value fixed in the scenario) and the deterministic
temperature drift of the coefficients are known to the bound, and the 1/f noise of the
fluxgate is left out: giving the bound more information keeps it a lower bound.  A record
without generator metadata (a real log, an older file) gets the filter's own noise model
(``config``), as before.  Known change events add their jump covariance at the change time (the
"known change time" bound of SPEC §4).

Observability: the information matrix ``Λ = Σ Hᵀ R⁻¹ H`` over a flight, normalized by the prior
standard deviations; its small eigenvalues are the directions the flight does not make
observable.  They are named by matching against the known degeneracies of SPEC §3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..estimation.ekf import FilterConfig, initial_state
from ..estimation.inputs import FilterInputs
from ..estimation.layout import CORE_LABELS, N_CORE
from ..estimation.models import measurement_model
from ..frames import body_field, wrap_angle
from ..record import COEFF_NAMES, FlightRecord

__all__ = ["truth_states", "BoundModel", "bound_model", "pcrb", "pooled_ratio",
           "PCRB_WARNING_RATIO", "information_matrix", "Observability", "observability"]

#: Pooled RMSE / pooled PCRB below this means the simulator and the bound disagree (issue 12).
PCRB_WARNING_RATIO = 0.85

_SCHULER_RAD_S = 2.0 * math.pi / (84.4 * 60.0)


def truth_states(record: FlightRecord) -> np.ndarray:
    """True 15-state path ``[ψ_m, I, T, a…k, P, Q, R]`` (N, 15) from a simulated record."""
    if not record.has_truth:
        raise ValueError("the record has no truth columns (a simulated record is needed)")
    d = record.data
    x = np.zeros((len(d), N_CORE))
    x[:, 0] = np.radians(d["true_heading_mag_deg"].to_numpy(float))
    x[:, 1] = np.radians(d["true_inclination_deg"].to_numpy(float))
    x[:, 2] = d["true_field_nT"].to_numpy(float)
    x[:, 3:12] = d[[f"true_{c}" for c in COEFF_NAMES]].to_numpy(float)
    x[:, 12:15] = d[["true_P_nT", "true_Q_nT", "true_R_nT"]].to_numpy(float)
    return x


def _true_attitude(record: FlightRecord, inputs: FilterInputs) -> tuple[np.ndarray, np.ndarray]:
    d = record.data
    if "true_pitch_deg" in d and "true_roll_deg" in d:
        return (np.radians(d["true_pitch_deg"].to_numpy(float)),
                np.radians(d["true_roll_deg"].to_numpy(float)))
    return inputs.pitch_rad, inputs.roll_rad


def _jacobian(x: np.ndarray, pitch: float, roll: float, rates: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    H, J, _ = _model_at(x, pitch, roll, rates)
    return H, J


def _model_at(x: np.ndarray, pitch: float, roll: float, rates: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = x.size
    h = np.zeros(3)
    H = np.zeros((3, n))
    J = np.zeros((3, 2))
    measurement_model(x, pitch, roll, rates[0], rates[1], rates[2], -1, -1, -1, h, H, J)
    return H, J, h


# ----------------------------------------------------------------------------- the bound model
@dataclass(frozen=True)
class GaussMarkov:
    """A stationary first-order Gauss–Markov term: standard deviation (state unit), τ (s)."""

    sigma: float
    tau_s: float

    def phi(self, dt: float) -> float:
        return math.exp(-dt / self.tau_s) if dt > 0 else 1.0


@dataclass(frozen=True)
class Smooth:
    """A stationary second-order (Matérn-3/2) process: autocovariance ``σ²(1 + β|Δ|)e^{−β|Δ|}``.

    State ``(d, ḋ)``; continuous model ``d̈ = −2β ḋ − β² d + w`` with ``E[w w] = 4β³σ² δ``.
    Used for the Earth field's deviation from the estimator's prior along the track, which is
    smooth (a potential field sampled along a flight path), so that the bound never assumes
    more short-term variation than the data have (a first-order Gauss–Markov model would).
    """

    sigma: float
    beta: float

    def structure(self, lag_s: np.ndarray) -> np.ndarray:
        """``E[(d(t+Δ) − d(t))²]`` at lags Δ, state unit²."""
        x = self.beta * np.asarray(lag_s, float)
        return 2.0 * self.sigma**2 * (1.0 - (1.0 + x) * np.exp(-x))

    def discrete(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact transition ``Φ`` (2, 2) and noise covariance ``Q`` (2, 2) over ``dt``."""
        from scipy.linalg import expm

        b = self.beta
        a = np.array([[0.0, 1.0], [-b * b, -2.0 * b]])
        qc = np.array([[0.0, 0.0], [0.0, 4.0 * b**3 * self.sigma**2]])
        van = np.zeros((4, 4))
        van[:2, :2] = -a
        van[:2, 2:] = qc
        van[2:, 2:] = a.T
        e = expm(van * dt)
        phi = e[2:, 2:].T
        q = phi @ e[:2, 2:]
        return phi, 0.5 * (q + q.T)

    @property
    def stationary(self) -> np.ndarray:
        """Stationary covariance of ``(d, ḋ)``."""
        return np.diag([self.sigma**2, (self.beta * self.sigma) ** 2])


@dataclass(frozen=True)
class BoundModel:
    """The data model the PCRB assumes (module docstring); SI units, angles in rad.

    Attributes
    ----------
    source : str
        ``"generator"`` (a simulated record's metadata) or ``"filter"`` (the filter's model).
    prior_sigma : ndarray (15,)
        Prior σ of the core states.
    core_rw : ndarray (15,)
        Random-walk intensities of the core states, unit²/s (the ``filter`` source only).
    rate_arw : float
        Angle random walk of the heading rate, rad/√s.
    rate_white : float
        Per-sample white noise of the heading rate, rad/s.
    gyro_bias : GaussMarkov or None
        Bias instability of the heading rate, rad/s.
    gyro_turn_on : float
        σ of the constant heading-rate bias, rad/s.
    attitude_white : float
        White pitch/roll noise, rad.
    attitude_gm : GaussMarkov or None
    attitude_turn_on, attitude_schuler : float
        rad.
    mag_white : float
        White magnetometer noise including quantization, nT.
    mag_gm : GaussMarkov or None
    delay_sigma, lag_sigma, jitter_sigma : float
        s.
    eddy_sigma : float
        σ of each eddy coefficient, s.
    interference : tuple of (on_s, off_s, amplitude σ nT, white noise nT)
    currents : tuple of (signal, tau_s, gain σ nT)
    field_deviation : dict of name → Smooth
        ``declination`` (rad), ``inclination`` (rad), ``field`` (nT): deviation of the truth
        from the estimator's field prior (see :func:`fit_smooth`).
    notes : tuple of str
    """

    source: str
    prior_sigma: np.ndarray
    core_rw: np.ndarray = field(default_factory=lambda: np.zeros(N_CORE))
    rate_arw: float = 0.0
    rate_white: float = 0.0
    gyro_bias: GaussMarkov | None = None
    gyro_turn_on: float = 0.0
    attitude_white: float = 0.0
    attitude_gm: GaussMarkov | None = None
    attitude_turn_on: float = 0.0
    attitude_schuler: float = 0.0
    mag_white: float = 10.0
    mag_gm: GaussMarkov | None = None
    delay_sigma: float = 0.0
    lag_sigma: float = 0.0
    jitter_sigma: float = 0.0
    eddy_sigma: float = 0.0
    interference: tuple[tuple[float, float, float, float], ...] = ()
    currents: tuple[tuple[str, float, float], ...] = ()
    field_deviation: dict[str, Smooth] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    def extra_labels(self) -> list[str]:
        """Labels of the states the bound adds after the 15 core states, in order."""
        lab: list[str] = []
        if self.gyro_turn_on > 0:
            lab.append("rate_turn_on_bias")
        if self.gyro_bias is not None:
            lab.append("rate_bias_gm")
        if "declination" in self.field_deviation:
            lab += ["declination_deviation", "declination_deviation_rate"]
        if "inclination" in self.field_deviation:
            lab.append("inclination_deviation_rate")
        if "field" in self.field_deviation:
            lab.append("field_deviation_rate")
        if self.attitude_gm is not None:
            lab += ["pitch_gm", "roll_gm"]
        if self.attitude_turn_on > 0:
            lab += ["pitch_turn_on", "roll_turn_on"]
        if self.attitude_schuler > 0:
            lab += ["pitch_schuler_sin", "pitch_schuler_cos", "roll_schuler_sin",
                    "roll_schuler_cos"]
        if self.mag_gm is not None:
            lab += ["mag_gm_x", "mag_gm_y", "mag_gm_z"]
        if self.delay_sigma > 0:
            lab.append("delay")
        if self.lag_sigma > 0:
            lab.append("lag")
        if self.eddy_sigma > 0:
            lab += [f"eddy_{i}{j}" for i in "xyz" for j in "xyz"]
        for k, src in enumerate(self.interference):
            if src[2] > 0:
                lab += [f"load{k}_{c}" for c in "xyz"]
        for k, cur in enumerate(self.currents):
            if cur[2] > 0:
                lab += [f"current{k}_{c}" for c in "xyz"]
        return lab

    def lines(self) -> list[str]:
        """A human-readable description of what the bound assumes."""
        out = [f"PCRB noise model: {self.source}"]
        if self.source == "generator":
            out.append(f"  heading rate: ARW {math.degrees(self.rate_arw) * 60:.3g} °/√h, "
                       f"bias instability "
                       f"{0 if self.gyro_bias is None else math.degrees(self.gyro_bias.sigma) * 3600:.3g}"
                       f" °/h, turn-on {math.degrees(self.gyro_turn_on) * 3600:.3g} °/h")
            out.append(f"  attitude: white {math.degrees(self.attitude_white):.3g}°, "
                       f"Gauss–Markov "
                       f"{0 if self.attitude_gm is None else math.degrees(self.attitude_gm.sigma):.3g}°, "
                       f"turn-on {math.degrees(self.attitude_turn_on):.3g}°, Schuler "
                       f"{math.degrees(self.attitude_schuler):.3g}°")
            out.append(f"  magnetometer: white {self.mag_white:.3g} nT, delay σ "
                       f"{self.delay_sigma * 1e3:.3g} ms, lag σ {self.lag_sigma * 1e3:.3g} ms, "
                       f"jitter {self.jitter_sigma * 1e3:.3g} ms, eddy σ "
                       f"{self.eddy_sigma * 1e3:.3g} ms")
            for name, sm in self.field_deviation.items():
                unit, k = ("nT", 1.0) if name == "field" else ("°", math.degrees(1.0))
                out.append(f"  {name} deviation from the prior: {sm.sigma * k:.3g} {unit}, "
                           f"1/β {1.0 / sm.beta:.3g} s (Matérn-3/2)")
            out.append(f"  extra states: {len(self.extra_labels())}")
        out += [f"  note: {n}" for n in self.notes]
        return out


def fit_smooth(x: np.ndarray, dt: float, floor: float) -> Smooth | None:
    """A :class:`Smooth` model of a series that never exceeds its structure function.

    ``σ`` is the series' rms about zero (it is a deviation from a prior mean); ``β`` is the
    largest rate for which the model's structure function stays at or below the series' own at
    every lag from one sample to a third of the record, so the bound assumes no more variation
    of the field than the truth shows at any time scale.

    Parameters
    ----------
    x : ndarray (N,)
        The deviation series (NaN ignored).
    dt : float
        Sampling interval, s.
    floor : float
        Below this rms the deviation is treated as known (``None``).
    """
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size < 8 or not dt > 0:
        return None
    sigma = float(np.sqrt(np.mean(x**2)))
    if not sigma > floor:
        return None
    lags = np.unique(np.geomspace(1, max(2, x.size // 3), 60).astype(int))
    emp = np.array([np.mean((x[m:] - x[:-m]) ** 2) for m in lags])
    grid = np.geomspace(1e-6, 10.0 / dt, 400)
    best = grid[0]
    for b in grid:
        if np.all(Smooth(sigma, float(b)).structure(lags * dt) <= emp * (1.0 + 1e-9)):
            best = b
        else:
            break
    return Smooth(sigma, float(best))


def bound_model(record: FlightRecord, inputs: FilterInputs,
                config: FilterConfig | None = None) -> BoundModel:
    """The noise model of :func:`pcrb` for a record (module docstring).

    Parameters
    ----------
    record : FlightRecord
        With truth columns; its ``meta["generator"]`` (when present) is the generator's model.
    inputs : FilterInputs
        The record prepared for the filter (its field prior is the estimator's prior).
    config : FilterConfig, optional
        Filter priors (used where the generator fixes nothing) and, without generator metadata,
        the whole noise model.
    """
    cfg = config or FilterConfig()
    prior = np.zeros(N_CORE)
    prior[0] = math.radians(cfg.heading_sigma0_deg)
    prior[1] = math.radians(cfg.inclination_sigma0_deg)
    prior[2] = cfg.field_sigma0_nT
    prior[3:12] = cfg.induced_sigma0
    prior[12:15] = cfg.permanent_sigma0_nT
    gen = record.meta.get("generator") if isinstance(record.meta, dict) else None
    if not isinstance(gen, dict):
        plain = replace(cfg, yaw_rate_bias=False, yaw_rate_scale=False, lag=False)
        return BoundModel(
            source="filter", prior_sigma=prior, core_rw=plain.q_rate[:N_CORE],
            attitude_white=math.radians(cfg.attitude_noise_deg), mag_white=cfg.mag_noise_nT,
            notes=("no generator metadata: the filter's own noise model",))
    ins, fl, car = gen["ins"], gen["fluxgate"], gen["carrier"]
    notes: list[str] = []
    rnd = car.get("random_coefficients")
    if rnd:
        prior[3:12] = float(rnd["induced_sigma"])
        prior[12:15] = float(rnd["permanent_sigma_nT"])
    else:
        notes.append("coefficients fixed by the scenario: the filter's prior is used")
    deg = math.pi / 180.0

    def gm(sigma: float, tau: float) -> GaussMarkov | None:
        return GaussMarkov(sigma, tau) if sigma > 0 else None

    # field deviations of the truth from the estimator's prior
    d = record.data
    dt = float(np.median(inputs.dt_s[1:])) if len(inputs) > 1 else 1.0
    dev: dict[str, Smooth] = {}
    dd = wrap_angle(np.radians(d["true_declination_deg"].to_numpy(float))
                    - inputs.prior.declination_rad)
    di = np.radians(d["true_inclination_deg"].to_numpy(float)) - inputs.prior.inclination_rad
    dT = d["true_field_nT"].to_numpy(float) - inputs.prior.total_nT
    # below these rms values (1e-5 rad ≈ 0.0006°, 0.5 nT: e.g. the secular variation during
    # the flight, which the prior's one date leaves out) the deviation is treated as known
    for name, series, floor in (("declination", dd, 1e-5), ("inclination", di, 1e-5),
                                ("field", dT, 0.5)):
        g = fit_smooth(series, dt, floor)
        if g is not None:
            dev[name] = g
    prior[1] = dev["inclination"].sigma if "inclination" in dev else 1e-9
    prior[2] = dev["field"].sigma if "field" in dev else 1e-6
    q = float(fl.get("quantum_nT", 0.0))
    if fl.get("flicker_sigma_nT", 0.0) > 0:
        notes.append("1/f noise of the fluxgate left out (a bound with less noise stays a bound)")
    if any(fl.get("temp_bias_nT_per_K", (0, 0, 0))) or any(fl.get("temp_scale_ppm_per_K", (0,) * 3)):
        notes.append("temperature drift of the coefficients known to the bound")
    interference = tuple((float(x["on_s"]), float(x["off_s"]), float(x.get("field_sigma_nT", 0.0)),
                          float(x.get("noise_sigma_nT", 0.0))) for x in car.get("interference", []))
    currents = tuple((str(x["signal"]), float(x["tau_s"]), float(x.get("gain_sigma_nT", 0.0)))
                     for x in car.get("currents", []))
    # delay and lag: drawn per run when the scenario gives a spread (kept in the preset data)
    spreads = gen.get("spreads", {})
    return BoundModel(
        source="generator",
        prior_sigma=prior,
        rate_arw=float(ins.get("gyro_arw_deg_rth", 0.0)) * deg / 60.0,
        rate_white=float(ins.get("gyro_noise_dps", 0.0)) * deg,
        gyro_bias=gm(float(ins.get("gyro_bias_gm_sigma_dph", 0.0)) * deg / 3600.0,
                     float(ins.get("gyro_bias_gm_tau_s", 600.0))),
        gyro_turn_on=float(ins.get("gyro_turn_on_sigma_dph", 0.0)) * deg / 3600.0,
        attitude_white=float(ins.get("attitude_noise_deg", 0.0)) * deg,
        attitude_gm=gm(float(ins.get("attitude_gm_sigma_deg", 0.0)) * deg,
                       float(ins.get("attitude_gm_tau_s", 100.0))),
        attitude_turn_on=float(ins.get("attitude_turn_on_sigma_deg", 0.0)) * deg,
        attitude_schuler=float(ins.get("attitude_schuler_sigma_deg", 0.0)) * deg,
        mag_white=math.sqrt(float(fl.get("white_sigma_nT", 0.0)) ** 2 + q**2 / 12.0),
        mag_gm=gm(float(fl.get("gm_sigma_nT", 0.0)), float(fl.get("gm_tau_s", 60.0))),
        delay_sigma=float(spreads.get("delay_sigma_s", 0.0)),
        lag_sigma=float(spreads.get("lag_sigma_s", 0.0)),
        jitter_sigma=float(fl.get("delay_jitter_s", 0.0)),
        eddy_sigma=float(car.get("eddy_sigma_s", 0.0)) if car.get("eddy_coefficients_s") else 0.0,
        interference=interference,
        currents=currents,
        field_deviation=dev,
        notes=tuple(notes),
    )


def _current_signals(record: FlightRecord, speed_mps: float) -> dict[str, np.ndarray]:
    from ..trajectory import G0_MPS2

    t = record.time_s
    pitch = np.radians(record.column("true_pitch_deg"))
    roll = np.radians(record.column("true_roll_deg"))
    roll_rate = np.gradient(roll, t)
    pitch_rate = np.gradient(pitch, t)
    return {
        "abs_roll_rate": np.abs(np.degrees(roll_rate)),
        "abs_pitch_rate": np.abs(np.degrees(pitch_rate)),
        "bank": np.degrees(roll),
        "load_factor": np.cos(pitch) / np.cos(roll) + speed_mps * pitch_rate / G0_MPS2 - 1.0,
    }


def pcrb(
    record: FlightRecord,
    inputs: FilterInputs,
    config: FilterConfig | None = None,
    jump_covariance: np.ndarray | None = None,
    *,
    model: BoundModel | None = None,
) -> np.ndarray:
    """PCRB standard deviations of the 15 core states along the record's truth.

    Parameters
    ----------
    record : FlightRecord
        Simulated record with truth columns (``true_event`` marks known change times; its
        ``meta["generator"]`` is the generator's noise model, see the module docstring).
    inputs : FilterInputs
        The same record prepared for the filter (time steps, rates, the estimator's field
        prior).
    config : FilterConfig, optional
        Priors where the generator fixes nothing; the whole noise model for records without
        generator metadata.
    jump_covariance : ndarray (15, 15) or larger, optional
        Covariance added at each known change (when ``true_event`` increments).
    model : BoundModel, optional
        The noise model (default :func:`bound_model` of the record).

    Returns
    -------
    ndarray (N, 15)
        Bound on the standard deviation of each state after each sample (rad, nT, 1).
    """
    cfg = config or FilterConfig()
    bm = model if model is not None else bound_model(record, inputs, cfg)
    xt = truth_states(record)
    nrec = len(record)
    pitch, roll = _true_attitude(record, inputs)
    labels = bm.extra_labels()
    n = N_CORE + len(labels)
    idx = {lbl: N_CORE + i for i, lbl in enumerate(labels)}
    # prior
    P = np.zeros((n, n))
    if bm.source == "filter":
        _, P0 = initial_state(inputs, replace(cfg, yaw_rate_bias=False, yaw_rate_scale=False,
                                              lag=False))
        P[:N_CORE, :N_CORE] = P0[:N_CORE, :N_CORE]
    else:
        P[np.diag_indices(N_CORE)] = bm.prior_sigma**2
    def set_var(prefix: str, sigma: float) -> None:
        for lbl, i in idx.items():
            if lbl.startswith(prefix):
                P[i, i] = sigma**2
    if bm.gyro_turn_on > 0:
        set_var("rate_turn_on", bm.gyro_turn_on)
    if bm.gyro_bias is not None:
        set_var("rate_bias_gm", bm.gyro_bias.sigma)
    # field deviations: stationary prior of (d, ḋ); inclination and field use their core state
    # as d (the state is the prior path plus the deviation), the declination its own pair
    smooth_blocks: list[tuple[Smooth, int, int, bool]] = []  # model, i_d, i_rate, moves ψ
    for name, core in (("declination", -1), ("inclination", 1), ("field", 2)):
        sm = bm.field_deviation.get(name)
        if sm is None:
            continue
        i_dev = idx["declination_deviation"] if core < 0 else core
        i_rate = idx[f"{name}_deviation_rate"]
        P[np.ix_([i_dev, i_rate], [i_dev, i_rate])] = sm.stationary
        smooth_blocks.append((sm, i_dev, i_rate, core < 0))
    if bm.attitude_gm is not None:
        set_var("pitch_gm", bm.attitude_gm.sigma)
        set_var("roll_gm", bm.attitude_gm.sigma)
    if bm.attitude_turn_on > 0:
        set_var("pitch_turn_on", bm.attitude_turn_on)
        set_var("roll_turn_on", bm.attitude_turn_on)
    if bm.attitude_schuler > 0:
        for lbl in ("pitch_schuler", "roll_schuler"):
            set_var(lbl, bm.attitude_schuler)
    if bm.mag_gm is not None:
        set_var("mag_gm", bm.mag_gm.sigma)
    if bm.delay_sigma > 0:
        set_var("delay", bm.delay_sigma)
    if bm.lag_sigma > 0:
        set_var("lag", bm.lag_sigma)
    if bm.eddy_sigma > 0:
        set_var("eddy", bm.eddy_sigma)
    for k, src in enumerate(bm.interference):
        if src[2] > 0:
            set_var(f"load{k}_", src[2])
    for k, cur in enumerate(bm.currents):
        if cur[2] > 0:
            set_var(f"current{k}_", cur[2])

    # truth-side quantities: Jacobians, sensor field and its rate, body field rate
    Hc = np.zeros((nrec, 3, N_CORE))
    Ja = np.zeros((nrec, 3, 2))
    hs = np.zeros((nrec, 3))
    for k in range(nrec):
        Hc[k], Ja[k], hs[k] = _model_at(xt[k], pitch[k], roll[k], inputs.rates_rad_s[k])
    t = record.time_s
    needs_rates = bm.delay_sigma > 0 or bm.lag_sigma > 0 or bm.jitter_sigma > 0
    r_dot = np.gradient(hs, t, axis=0) if needs_rates and nrec > 1 else np.zeros((nrec, 3))
    h_dot = np.zeros((nrec, 3))
    if bm.eddy_sigma > 0 and nrec > 1:
        hb = body_field(xt[:, 0], pitch, roll, xt[:, 2], xt[:, 1])
        h_dot = np.gradient(hb, t, axis=0)
    signals: dict[str, np.ndarray] = {}
    if any(c[2] > 0 for c in bm.currents):
        from ..sensors import first_order_lag

        gen = record.meta.get("generator", {}) if isinstance(record.meta, dict) else {}
        speed = float(gen.get("speed_mps", 60.0))
        raw = _current_signals(record, speed)
        for k, (sig, tau, sd) in enumerate(bm.currents):
            if sd > 0:
                signals[f"current{k}_"] = (first_order_lag(t, raw[sig], tau) if tau > 0
                                           else raw[sig])

    events = (record.column("true_event") if "true_event" in record.data
              else np.zeros(nrec))
    mag_ok = np.all(np.isfinite(inputs.mag_nT), axis=1)
    i_c = idx.get("rate_turn_on_bias", -1)
    i_b = idx.get("rate_bias_gm", -1)
    disc: dict[tuple[int, float], tuple[np.ndarray, np.ndarray]] = {}
    att_gm = [idx.get("pitch_gm", -1), idx.get("roll_gm", -1)]
    att_c = [idx.get("pitch_turn_on", -1), idx.get("roll_turn_on", -1)]
    sch = [idx.get(x, -1) for x in ("pitch_schuler_sin", "pitch_schuler_cos",
                                    "roll_schuler_sin", "roll_schuler_cos")]
    i_m = idx.get("mag_gm_x", -1)
    i_delay, i_lag = idx.get("delay", -1), idx.get("lag", -1)
    i_eddy = idx.get("eddy_xx", -1)
    load_idx = [(k, idx.get(f"load{k}_x", -1)) for k in range(len(bm.interference))]
    cur_idx = [(f"current{k}_", idx.get(f"current{k}_x", -1)) for k in range(len(bm.currents))]
    att_white_var = bm.attitude_white**2
    out = np.empty((nrec, N_CORE))
    eye3 = np.eye(3)
    for k in range(nrec):
        dt = float(inputs.dt_s[k])
        if k > 0 and dt > 0:
            if bm.source == "filter":
                P[np.diag_indices(N_CORE)] += bm.core_rw * dt
            else:
                Phi = np.eye(n)
                G = []  # (vector, variance) pairs of independent noises
                qpsi = bm.rate_arw**2 * dt + (bm.rate_white * dt) ** 2
                if qpsi > 0:
                    g = np.zeros(n)
                    g[0] = 1.0
                    G.append((g, qpsi))
                if i_c >= 0:
                    Phi[0, i_c] = -dt
                if i_b >= 0:
                    assert bm.gyro_bias is not None
                    ph = bm.gyro_bias.phi(dt)
                    Phi[i_b, i_b] = ph
                    Phi[0, i_b] = -ph * dt
                    g = np.zeros(n)
                    g[i_b], g[0] = 1.0, -dt
                    G.append((g, bm.gyro_bias.sigma**2 * (1 - ph**2)))
                blocks_q: list[tuple[list[int], np.ndarray]] = []
                for sm, i_dev, i_rate, moves_heading in smooth_blocks:
                    key = (id(sm), round(dt, 9))
                    got = disc.get(key)
                    if got is None:
                        got = disc[key] = sm.discrete(dt)
                    f2, q2 = got
                    ii = [i_dev, i_rate]
                    Phi[np.ix_(ii, ii)] = f2
                    if moves_heading:
                        # ψ_m = ψ − D_prior − d: ψ_m moves by −(d_k − d_{k−1})
                        Phi[0, i_dev] = 1.0 - f2[0, 0]
                        Phi[0, i_rate] = -f2[0, 1]
                        gq = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
                        blocks_q.append(([0, i_dev, i_rate], gq @ q2 @ gq.T))
                    else:
                        blocks_q.append((ii, q2))
                if bm.attitude_gm is not None:
                    ph = bm.attitude_gm.phi(dt)
                    for j in att_gm:
                        Phi[j, j] = ph
                        g = np.zeros(n)
                        g[j] = 1.0
                        G.append((g, bm.attitude_gm.sigma**2 * (1 - ph**2)))
                if bm.mag_gm is not None:
                    ph = bm.mag_gm.phi(dt)
                    for j in range(i_m, i_m + 3):
                        Phi[j, j] = ph
                        g = np.zeros(n)
                        g[j] = 1.0
                        G.append((g, bm.mag_gm.sigma**2 * (1 - ph**2)))
                P = Phi @ P @ Phi.T
                for g, var in G:
                    P += var * np.outer(g, g)
                for ii, qb in blocks_q:
                    P[np.ix_(ii, ii)] += qb
        if k > 0 and jump_covariance is not None and events[k] != events[k - 1]:
            # a filter layout's jump covariance may carry optional blocks: the core part
            P[:N_CORE, :N_CORE] += jump_covariance[:N_CORE, :N_CORE]
        if mag_ok[k]:
            H = np.zeros((3, n))
            H[:, :N_CORE] = Hc[k]
            J = Ja[k]
            for j, col in zip(att_gm, (0, 1), strict=True):
                if j >= 0:
                    H[:, j] = J[:, col]
            for j, col in zip(att_c, (0, 1), strict=True):
                if j >= 0:
                    H[:, j] = J[:, col]
            if sch[0] >= 0:
                w = _SCHULER_RAD_S * (t[k] - t[0])
                sw, cw = math.sin(w), math.cos(w)
                H[:, sch[0]], H[:, sch[1]] = J[:, 0] * sw, J[:, 0] * cw
                H[:, sch[2]], H[:, sch[3]] = J[:, 1] * sw, J[:, 1] * cw
            if i_m >= 0:
                H[:, i_m:i_m + 3] = eye3
            if i_delay >= 0:
                H[:, i_delay] = -r_dot[k]
            if i_lag >= 0:
                H[:, i_lag] = -r_dot[k]
            if i_eddy >= 0:
                for r_ in range(3):
                    H[r_, i_eddy + 3 * r_:i_eddy + 3 * r_ + 3] = h_dot[k]
            R = bm.mag_white**2 * eye3 + att_white_var * (J @ J.T)
            if bm.jitter_sigma > 0:
                R += bm.jitter_sigma**2 * np.outer(r_dot[k], r_dot[k])
            for kk, j in load_idx:
                on_s, off_s, _, noise = bm.interference[kk]
                if on_s <= t[k] < off_s:
                    if j >= 0:
                        H[:, j:j + 3] = eye3
                    if noise > 0:
                        R += noise**2 * eye3
            for ckey, j in cur_idx:
                if j >= 0:
                    H[:, j:j + 3] = signals[ckey][k] * eye3
            PHt = P @ H.T
            S = H @ PHt + R
            P = P - PHt @ np.linalg.solve(S, PHt.T)
            P = 0.5 * (P + P.T)
        out[k] = np.sqrt(np.maximum(np.diag(P)[:N_CORE], 0.0))
    return out


def pooled_ratio(errors: np.ndarray, bounds: np.ndarray) -> tuple[float, float, float]:
    """Pooled RMSE, pooled PCRB and their ratio (root mean squares over runs and time).

    Parameters
    ----------
    errors, bounds : ndarray
        Estimation errors and PCRB σ of the same samples (any matching shapes; NaN ignored).

    Returns
    -------
    rmse, pcrb, ratio : float
        A ratio below :data:`PCRB_WARNING_RATIO` means the simulator and the bound disagree.
    """
    e = np.asarray(errors, float)
    b = np.broadcast_to(np.asarray(bounds, float), e.shape)
    ok = np.isfinite(e) & np.isfinite(b)
    rmse = float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else float("nan")
    pc = float(np.sqrt(np.mean(b[ok] ** 2))) if ok.any() else float("nan")
    return rmse, pc, rmse / pc if pc > 0 else float("nan")


def information_matrix(
    states: np.ndarray,
    pitch_rad: np.ndarray,
    roll_rad: np.ndarray,
    rates_rad_s: np.ndarray,
    config: FilterConfig | None = None,
) -> np.ndarray:
    """Data information ``Σ Hᵀ R⁻¹ H`` (15, 15) along a state path (N, 15)."""
    cfg = config or FilterConfig()
    lam = np.zeros((N_CORE, N_CORE))
    att_var = cfg.att_var
    for k in range(states.shape[0]):
        if not np.all(np.isfinite(states[k])):
            continue
        H, J = _jacobian(states[k], pitch_rad[k], roll_rad[k], rates_rad_s[k])
        R = cfg.mag_noise_nT**2 * np.eye(3) + (J * att_var) @ J.T
        lam += H.T @ np.linalg.solve(R, H)
    return lam


_GROUPS: tuple[tuple[str, frozenset[str], frozenset[str]], ...] = (
    ("heading offset ≡ rotation of (I+A) about the vertical (deviation coefficient A)",
     frozenset({"heading_mag"}), frozenset({"b", "d"})),
    ("field modulus T ≡ common scale of (I+A)", frozenset({"field"}),
     frozenset({"a", "e", "k"})),
    ("c·Z + P inseparable (vertical induced vs permanent, x axis)", frozenset({"c"}),
     frozenset({"P"})),
    ("f·Z + Q inseparable (vertical induced vs permanent, y axis)", frozenset({"f"}),
     frozenset({"Q"})),
    ("(1+k)·Z + R inseparable (vertical induced vs permanent, z axis)", frozenset({"k"}),
     frozenset({"R"})),
    ("inclination vs induced coefficients (vertical/horizontal mix)", frozenset({"inclination"}),
     frozenset({"c", "f", "g", "h"})),
)


@dataclass(frozen=True)
class Observability:
    """Spectrum of the prior-normalized information matrix and its weak directions.

    Attributes
    ----------
    eigenvalues : ndarray (15,)
        Ascending; 1 means the flight adds as much information as the prior in that direction.
    eigenvectors : ndarray (15, 15)
        Columns, in prior-σ units.
    weak : list of (eigenvalue, description, components)
        Directions with eigenvalue below ``threshold``; components are (label, weight) pairs.
    posterior_sigma : ndarray (15,)
        σ of each state from prior + flight information (no process noise).
    """

    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    weak: list[tuple[float, str, list[tuple[str, float]]]]
    posterior_sigma: np.ndarray
    threshold: float

    def lines(self) -> list[str]:
        out = ["information-matrix spectrum (prior-normalized; <1: the flight adds less than "
               "the prior):"]
        out.append("  " + " ".join(f"{v:.3g}" for v in self.eigenvalues))
        if not self.weak:
            out.append(f"no direction below {self.threshold:g}: all combinations observable")
        for val, desc, comps in self.weak:
            terms = " ".join(f"{w:+.2f}·{lbl}" for lbl, w in comps)
            out.append(f"weak ({val:.3g}): {desc}: {terms}")
        sig = self.posterior_sigma
        out.append(f"posterior σ: heading {np.degrees(sig[0]):.3g}°, inclination "
                   f"{np.degrees(sig[1]):.3g}°, field {sig[2]:.3g} nT")
        return out


def _describe(vec: np.ndarray) -> tuple[str, list[tuple[str, float]]]:
    w = vec / np.max(np.abs(vec))
    order = np.argsort(-np.abs(w))
    comps = [(CORE_LABELS[i], float(w[i])) for i in order if abs(w[i]) >= 0.02][:6]
    present = {lbl for lbl, _ in comps}
    for desc, must, any_of in _GROUPS:
        if must <= present and present & any_of:
            return desc, comps
    return "combination of " + ", ".join(lbl for lbl, _ in comps), comps


def observability(
    states: np.ndarray,
    pitch_rad: np.ndarray,
    roll_rad: np.ndarray,
    rates_rad_s: np.ndarray,
    prior_sigma: np.ndarray,
    config: FilterConfig | None = None,
    threshold: float = 1.0,
) -> Observability:
    """Observability of the 15 core states for a flight.

    Parameters
    ----------
    states : ndarray (N, 15)
        Linearization path (the estimate, or the truth of a simulation).
    pitch_rad, roll_rad : ndarray (N,)
    rates_rad_s : ndarray (N, 3)
    prior_sigma : ndarray (15,)
        Prior σ used to normalize (states with σ = 0 are excluded).
    threshold : float
        Eigenvalues below it are reported as weak directions.
    """
    lam = information_matrix(states, pitch_rad, roll_rad, rates_rad_s, config)
    s = np.where(prior_sigma > 0, prior_sigma, 0.0)
    lam_n = lam * np.outer(s, s)
    vals, vecs = np.linalg.eigh(0.5 * (lam_n + lam_n.T))
    weak = []
    for i in range(vals.size):
        if vals[i] < threshold and np.any(s > 0):
            desc, comps = _describe(vecs[:, i])
            weak.append((float(vals[i]), desc, comps))
    free = s > 0
    post = np.zeros(N_CORE)
    info = lam[np.ix_(free, free)] + np.diag(1.0 / s[free] ** 2)
    post[free] = np.sqrt(np.diag(np.linalg.inv(info)))
    return Observability(vals, vecs, weak, post, threshold)
