"""Error models of the fluxgate magnetometer and of the attitude reference (INS/AHRS).

Fluxgate
--------
The field at the magnetometer in body axes, ``r`` (nT, for instance the Poisson field
``(I + A) H + p`` of :mod:`magheading.carrier`), is seen by a triad mounted with the nominal
sensor→body axis map ``M_bs`` (:func:`magheading.frames.axis_map_matrix`) but

1. rotated by a small misalignment ``δ`` (rotation vector in body axes, rad): the real sensor
   axes are the nominal ones turned by ``R(δ)``, so the triad resolves ``R(δ)ᵀ r``;
2. non-orthogonal, with angles ``(α_xy, α_xz, α_yz)`` (rad) in sensor axes: sensor x is the
   reference, sensor y lies in the x–y plane ``α_xy`` away from perpendicular to x, sensor z is
   tilted ``α_xz`` towards x and ``α_yz`` towards y.  Each channel reads the projection on its
   axis, i.e. multiplies by ``N = [[1, 0, 0], [sin α_xy, cos α_xy, 0],
   [sin α_xz, sin α_yz, √(1 − sin²α_xz − sin²α_yz)]]``;
3. scaled by ``I + diag(s + s_T ΔΘ(t))`` and offset by the bias ``b_s + b_T ΔΘ(t)`` (sensor
   axes, nT), where ``ΔΘ(t)`` is the sensor's temperature change from the start
   (:meth:`FluxgateModel.temperature_change_K`: a warm-up ``rise·(1 − e^{−t/τ})`` plus a lapse
   with altitude) and ``s_T`` (ppm/K), ``b_T`` (nT/K) its temperature coefficients.

The log reader then applies ``M_bs``, so the deterministic output in body axes is
``S r + b`` with ``S = M_bs (I + diag(s)) N M_bsᵀ R(δ)ᵀ`` and ``b = M_bs b_s``
(:meth:`FluxgateModel.error_matrices`).  Because this is affine in ``r``, the sensor errors fold
exactly into the Poisson coefficients: ``I + A_eff = S (I + A)`` and ``p_eff = S p + b``
(:meth:`FluxgateModel.effective_poisson`, SPEC §2); with a temperature drift they do so sample
by sample (:meth:`FluxgateModel.effective_poisson_at`).

Timing: the magnetometer samples the field at ``t_k − delay − j_k`` while its row carries the
attitude time ``t_k`` (a fixed delay plus white jitter ``j_k``, :meth:`FluxgateModel.sample_times`);
the simulator evaluates the field at those instants.  After that, :meth:`FluxgateModel.measure`
applies, in this order, the sensor time constant (first-order lag, exact for an input varying
linearly between samples), a stationary first-order Gauss–Markov error per axis (exact
discretization on the sample times), coloured 1/f ("flicker") noise, white noise, saturation
(clip to ±``saturation_nT`` per axis, flagged) and quantization (rounding to multiples of
``quantum_nT``).

1/f noise is synthesised as the sum of one stationary Gauss–Markov process per octave between
``flicker_min_hz`` and ``flicker_max_hz`` (corner frequency ``f_j``, correlation time
``1/(2π f_j)``, equal variance per octave), whose spectrum follows ``1/f`` within ±0.3 dB inside
the band away from its edges; ``flicker_sigma_nT`` is the standard deviation of the sum.

Attitude reference
------------------
Pitch and roll get, independently per axis, a constant bias, a constant turn-on bias drawn per
run (``attitude_turn_on_sigma_deg``), a stationary Gauss–Markov error (minutes of correlation
time), a Schuler oscillation ``α sin(ω_s t) + β cos(ω_s t)`` with ``ω_s = 2π/84.4 min`` and
``α, β ~ N(0, σ_s²)`` and white noise.

Heading rate (``yaw_rate_rad_s``, the interval-mean convention of :mod:`magheading`): the error
on row ``k`` is ``b_c + b_k + w_k`` with a constant (turn-on) bias ``b_c``
(``gyro_bias_dps`` plus a draw of ``gyro_turn_on_sigma_dph``), a first-order Gauss–Markov bias
``b_k`` (bias instability: ``gyro_bias_gm_sigma_dph``, ``gyro_bias_gm_tau_s``, exact on the
sample times) and white noise ``w_k`` of variance ``ARW²/Δt_k + gyro_noise_dps²`` (angle random
walk ``gyro_arw_deg_rth`` in deg/√h, so the integrated heading random-walks with intensity
ARW² whatever the sample rate), plus a scale-factor error ``s·ψ̇_k`` (``gyro_scale_factor``,
unit 1, default 0: the integrated heading is off by that share of the angle turned).  The INS heading ``ins_yaw`` is the true heading plus the
integral of that same rate error (so the two outputs agree, as in a free-azimuth INS), plus a
constant bias, a deterministic drift (deg/hour from the first sample) and white output noise.

:data:`INS_PRESETS` and :data:`FLUXGATE_PRESETS` hold datasheet-class parameter sets
(``ideal``, ``navigation-grade``, ``tactical``, ``mems``; ``ideal``, ``aircraft``); the scenario
files pick one with ``preset = ...`` and override single keys.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from .frames import axis_map_matrix, wrap_angle

__all__ = [
    "SensorError",
    "SCHULER_PERIOD_S",
    "INS_PRESETS",
    "FLUXGATE_PRESETS",
    "FluxgateModel",
    "FluxgateOutput",
    "AttitudeReferenceModel",
    "AttitudeOutput",
    "gauss_markov",
    "first_order_lag",
    "flicker_noise",
    "flicker_components",
]

#: Schuler period of an inertial platform near the Earth's surface, s (84.4 min).
SCHULER_PERIOD_S = 84.4 * 60.0



class SensorError(ValueError):
    """Invalid sensor-model parameter or input, naming it and the problem."""


# --------------------------------------------------------------------------------------------
# presets (datasheet-class numbers; a scenario's ``preset = "..."`` starts from one of these)
#
# Gyro classes after Groves, "Principles of GNSS, Inertial, and Multisensor Integrated
# Navigation Systems", 2nd ed. (2013), §4.4 (bias and angle-random-walk ranges per grade), and
# representative datasheets of each class: a ring-laser navigation INS (Honeywell HG9900 class:
# bias stability ≈ 0.003 °/h, ARW ≈ 0.002 °/√h), a tactical IMU (Honeywell HG1700 class:
# bias ≈ 1 °/h, ARW ≈ 0.125 °/√h) and an industrial MEMS IMU (Analog Devices ADIS16488 class:
# in-run bias stability ≈ 5 °/h, ARW ≈ 0.3 °/√h).  The Gauss–Markov σ of the bias instability
# is the datasheet figure divided by 0.62, so that the process's Allan-deviation peak (0.62 σ
# at an averaging time of ≈ 1.9 τ) equals it.  Attitude errors are those of the aided
# solution (GNSS-aided INS / AHRS output), which datasheets quote as static and dynamic
# pitch/roll accuracy: ≈ 0.005° navigation grade, ≈ 0.02–0.05° tactical, ≈ 0.1–0.3° MEMS AHRS.
#: Parameter sets of :class:`AttitudeReferenceModel` (keys are its keyword arguments).
INS_PRESETS: dict[str, dict[str, float]] = {
    # today's textbook world: white attitude noise only, a perfect heading rate
    "ideal": {"attitude_noise_deg": 0.05},
    "navigation-grade": {
        "attitude_noise_deg": 0.002, "attitude_gm_sigma_deg": 0.003, "attitude_gm_tau_s": 600.0,
        "attitude_schuler_sigma_deg": 0.003, "attitude_turn_on_sigma_deg": 0.003,
        "gyro_arw_deg_rth": 0.002, "gyro_bias_gm_sigma_dph": 0.005, "gyro_bias_gm_tau_s": 3600.0,
        "gyro_turn_on_sigma_dph": 0.005, "yaw_noise_deg": 0.002,
    },
    "tactical": {
        "attitude_noise_deg": 0.02, "attitude_gm_sigma_deg": 0.03, "attitude_gm_tau_s": 300.0,
        "attitude_schuler_sigma_deg": 0.01, "attitude_turn_on_sigma_deg": 0.01,
        "gyro_arw_deg_rth": 0.125, "gyro_bias_gm_sigma_dph": 1.6, "gyro_bias_gm_tau_s": 600.0,
        "gyro_turn_on_sigma_dph": 1.0, "yaw_noise_deg": 0.01,
    },
    "mems": {
        "attitude_noise_deg": 0.1, "attitude_gm_sigma_deg": 0.2, "attitude_gm_tau_s": 120.0,
        "attitude_schuler_sigma_deg": 0.0, "attitude_turn_on_sigma_deg": 0.1,
        "gyro_arw_deg_rth": 0.3, "gyro_bias_gm_sigma_dph": 8.0, "gyro_bias_gm_tau_s": 300.0,
        "gyro_turn_on_sigma_dph": 10.0, "yaw_noise_deg": 0.05,
    },
}

# Fluxgate classes: a strapped-down aircraft fluxgate installation (three-axis fluxgates of the
# Bartington Mag-03 / Billingsley TFM100 class have < 20 pT/√Hz of sensor noise, so what a
# navigation installation sees is dominated by the aircraft: ≈ 10 nT white, a few nT of 1/f
# drift; offset tempco 0.1–1 nT/K and scale tempco 10–40 ppm/K on the datasheets; 24-bit
# converters resolve ≪ 1 nT but navigation buses carry ≈ 1–10 nT steps).  Timing: a 10 Hz
# magnetometer on another bus than the INS is typically tens of ms late with ms of jitter;
# SPEC §2 gives a fluxgate time constant of 0.1–0.5 s.
#: Parameter sets of :class:`FluxgateModel` (keys are its keyword arguments).
FLUXGATE_PRESETS: dict[str, dict[str, Any]] = {
    "ideal": {"white_sigma_nT": 10.0},
    "aircraft": {
        "white_sigma_nT": 10.0, "flicker_sigma_nT": 3.0, "flicker_min_hz": 1e-3,
        "flicker_max_hz": 1.0, "quantum_nT": 2.0,
        "lag_tau_s": 0.1, "lag_sigma_s": 0.02, "delay_s": 0.04, "delay_sigma_s": 0.01,
        "delay_jitter_s": 0.004,
        "temp_bias_nT_per_K": (0.8, -0.6, 1.0), "temp_scale_ppm_per_K": (15.0, 20.0, -12.0),
        "temp_rise_K": 10.0, "temp_tau_s": 900.0, "temp_lapse_K_per_km": -2.0,
    },
}


# --------------------------------------------------------------------------------------------
# helpers


def _vec3(owner: str, name: str, value: Any) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=float) if not isinstance(value, str) else None
    if arr is None or arr.shape != (3,):
        raise SensorError(f"{owner}.{name}: expected three numbers, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise SensorError(f"{owner}.{name}: must be finite, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _number(owner: str, name: str, value: Any, *, minimum: float | None = None,
            strict: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SensorError(f"{owner}.{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v):
        raise SensorError(f"{owner}.{name}: must be finite, got {value!r}")
    if minimum is not None and (v < minimum or (strict and v == minimum)):
        op = ">" if strict else ">="
        raise SensorError(f"{owner}.{name}: must be {op} {minimum}, got {value!r}")
    return v


def _check_rng(rng: Any) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise SensorError(
            f"rng: expected a numpy.random.Generator, got {type(rng).__name__} "
            "(use numpy.random.default_rng(seed))"
        )
    return rng


def _check_time(time_s: ArrayLike, name: str = "time_s") -> NDArray[np.float64]:
    t = np.asarray(time_s, dtype=float)
    if t.ndim != 1 or t.size < 1:
        raise SensorError(f"{name}: expected a 1-D array of sample times, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise SensorError(f"{name}: contains NaN/inf")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise SensorError(f"{name}: must be strictly increasing")
    return t


def _recursion(phi: NDArray, drive: NDArray, x0: NDArray) -> NDArray:
    """``x_0 = x0``, ``x_k = phi_k x_{k−1} + drive_k`` for k ≥ 1, along axis 0.

    ``phi`` has shape ``(N−1,)`` (entries for k = 1 … N−1), ``drive`` ``(N−1, …)``.
    """
    n = drive.shape[0] + 1
    out = np.empty((n,) + drive.shape[1:])
    out[0] = x0
    if n == 1:
        return out
    if np.max(np.abs(phi - phi[0])) <= 1e-10 * abs(phi[0]):
        # constant coefficient (uniform sampling up to rounding): a linear filter from x0
        a = float(np.mean(phi))
        zi = (a * np.asarray(x0, float))[None, ...]
        y, _ = lfilter([1.0], [1.0, -a], drive, axis=0, zi=zi)
        out[1:] = y
        return out
    x = np.array(x0, dtype=float)
    for k in range(1, n):
        x = phi[k - 1] * x + drive[k - 1]
        out[k] = x
    return out


def gauss_markov(
    time_s: ArrayLike, sigma: float, tau_s: float, rng: np.random.Generator, size: int = 1
) -> NDArray[np.float64]:
    """Stationary first-order Gauss–Markov process sampled exactly at ``time_s``.

    ``x_0 ~ N(0, σ²)``, ``x_k = φ_k x_{k−1} + σ √(1 − φ_k²) w_k`` with ``φ_k = exp(−Δt_k/τ)``, so
    every sample has variance ``σ²`` and the correlation at lag ``Δ`` is ``exp(−Δ/τ)``.

    Parameters
    ----------
    time_s : array_like, shape (N,)
        Strictly increasing sample times, s.
    sigma : float
        Standard deviation (any unit), ≥ 0.
    tau_s : float
        Correlation time, s, > 0.
    rng : numpy.random.Generator
        Random stream.
    size : int
        Number of independent channels.

    Returns
    -------
    ndarray, shape (N, size)
    """
    t = _check_time(time_s)
    sigma = _number("gauss_markov", "sigma", sigma, minimum=0.0)
    tau = _number("gauss_markov", "tau_s", tau_s, minimum=0.0, strict=True)
    rng = _check_rng(rng)
    w = rng.standard_normal((t.size, size))
    phi = np.exp(-np.diff(t) / tau)
    drive = sigma * np.sqrt(-np.expm1(-2.0 * np.diff(t) / tau))[:, None] * w[1:]
    return _recursion(phi, drive, sigma * w[0])


def first_order_lag(time_s: ArrayLike, u: ArrayLike, tau_s: float) -> NDArray[np.float64]:
    """First-order lag ``τ ẏ = u − y`` sampled exactly at ``time_s``.

    The input is taken linear between samples (first-order hold), for which the discretization
    is exact; the output starts in steady state, ``y_0 = u_0``.

    Parameters
    ----------
    time_s : array_like, shape (N,)
        Strictly increasing sample times, s.
    u : array_like, shape (N, ...)
        Input samples.
    tau_s : float
        Time constant, s; 0 returns the input unchanged.

    Returns
    -------
    ndarray, shape of ``u``
    """
    t = _check_time(time_s)
    x = np.asarray(u, dtype=float)
    if x.shape[:1] != t.shape:
        raise SensorError(f"first_order_lag: u has {x.shape[:1]} rows, time_s has {t.size}")
    tau = _number("first_order_lag", "tau_s", tau_s, minimum=0.0)
    if tau == 0.0 or t.size == 1:
        return x.copy()
    dt = np.diff(t)
    a = np.exp(-dt / tau)
    one_minus_a = -np.expm1(-dt / tau)
    c1 = 1.0 - tau * one_minus_a / dt  # weight of u_k
    c0 = one_minus_a - c1  # weight of u_{k-1}
    shape = (-1,) + (1,) * (x.ndim - 1)
    drive = c0.reshape(shape) * x[:-1] + c1.reshape(shape) * x[1:]
    return _recursion(a, drive, x[0])


def flicker_components(min_hz: float, max_hz: float) -> tuple[NDArray[np.float64], float]:
    """Correlation times of the Gauss–Markov terms that synthesise 1/f noise, and their weight.

    One term per octave: corner frequencies ``f_j = min_hz · 2^j`` up to ``max_hz``
    (at least two terms), correlation times ``τ_j = 1/(2π f_j)``.  Each term has variance
    ``1/J`` of the total (``J`` terms), so a sum with total variance ``σ²`` has a power spectral
    density close to ``σ² / (f · ln(max_hz/min_hz))`` inside the band (equal power per octave).

    Parameters
    ----------
    min_hz, max_hz : float
        Band of the 1/f spectrum, Hz, ``0 < min_hz < max_hz``.

    Returns
    -------
    tau_s : ndarray, shape (J,)
        Correlation times, s.
    weight : float
        Variance share of each term, ``1/J``.
    """
    lo = _number("flicker", "flicker_min_hz", min_hz, minimum=0.0, strict=True)
    hi = _number("flicker", "flicker_max_hz", max_hz, minimum=0.0, strict=True)
    if not hi > lo:
        raise SensorError(f"flicker: flicker_max_hz ({hi}) must exceed flicker_min_hz ({lo})")
    octaves = max(2, int(math.floor(math.log2(hi / lo))) + 1)
    f = lo * np.geomspace(1.0, hi / lo, octaves)
    return 1.0 / (2.0 * math.pi * f), 1.0 / octaves


def flicker_noise(
    time_s: ArrayLike, sigma: float, min_hz: float, max_hz: float, rng: np.random.Generator,
    size: int = 1,
) -> NDArray[np.float64]:
    """Approximately 1/f ("flicker") noise: a sum of octave-spaced Gauss–Markov processes.

    Parameters
    ----------
    time_s : array_like, shape (N,)
        Strictly increasing sample times, s.
    sigma : float
        Standard deviation of the sum (any unit), ≥ 0.
    min_hz, max_hz : float
        Band of the 1/f spectrum, Hz (see :func:`flicker_components`).
    rng : numpy.random.Generator
        Random stream.
    size : int
        Number of independent channels.

    Returns
    -------
    ndarray, shape (N, size)
    """
    t = _check_time(time_s)
    sigma = _number("flicker_noise", "sigma", sigma, minimum=0.0)
    taus, weight = flicker_components(min_hz, max_hz)
    out = np.zeros((t.size, size))
    for tau in taus:
        out += gauss_markov(t, sigma * math.sqrt(weight), float(tau), rng, size=size)
    return out


# --------------------------------------------------------------------------------------------
# fluxgate


@dataclass(frozen=True)
class FluxgateOutput:
    """Simulated fluxgate output.

    Attributes
    ----------
    mag_nT : ndarray, shape (N, 3)
        Field reading in body FRD axes (nominal axis map applied), nT.
    saturated : ndarray of bool, shape (N, 3)
        True where the channel was clipped at the saturation limit.
    """

    mag_nT: NDArray[np.float64]
    saturated: NDArray[np.bool_]


@dataclass(frozen=True)
class FluxgateModel:
    """Error model of a three-axis fluxgate (see the module docstring for the chain).

    Parameters
    ----------
    axis_map : str
        Nominal sensor→body axis map, e.g. ``"x,-y,-z"``
        (:func:`~magheading.frames.axis_map_matrix`).
    scale_error : tuple of 3 float
        Scale-factor errors of the sensor channels, dimensionless (> −1).
    nonorthogonality_rad : tuple of 3 float
        ``(α_xy, α_xz, α_yz)``, rad, each |α| < 0.5.
    misalignment_rad : tuple of 3 float
        Rotation vector of the sensor triad relative to its nominal mounting, body axes, rad.
    bias_nT : tuple of 3 float
        Channel biases, sensor axes, nT.
    white_sigma_nT : float
        White-noise standard deviation per channel and sample, nT.
    gm_sigma_nT, gm_tau_s : float
        Stationary Gauss–Markov error per channel: standard deviation (nT) and correlation time (s).
    lag_tau_s : float
        Sensor time constant, s (0: none).
    lag_sigma_s : float
        Spread of the time constant between runs, s: each run draws
        ``max(0, N(lag_tau_s, lag_sigma_s²))`` (:meth:`drawn`); 0 keeps it fixed.
    delay_s : float
        Magnetometer sampling delay behind the attitude time stamp, s (≥ 0): the row at ``t``
        carries the field of ``t − delay_s``.
    delay_sigma_s : float
        Spread of the delay between runs, s (drawn like ``lag_sigma_s``).
    delay_jitter_s : float
        Standard deviation of the white jitter of each sampling instant, s (clipped at ±3σ).
    flicker_sigma_nT : float
        Standard deviation of the 1/f noise per channel, nT (0: none).
    flicker_min_hz, flicker_max_hz : float
        Band of the 1/f noise, Hz.
    temp_bias_nT_per_K : tuple of 3 float
        Temperature coefficient of the channel biases, sensor axes, nT/K.
    temp_scale_ppm_per_K : tuple of 3 float
        Temperature coefficient of the channel scale factors, ppm/K.
    temp_rise_K : float
        Warm-up temperature rise of the sensor, K (reached with ``temp_tau_s``).
    temp_tau_s : float
        Warm-up time constant, s (> 0).
    temp_lapse_K_per_km : float
        Sensor temperature change per km of altitude above the start, K/km.
    quantum_nT : float
        Quantization step, nT (0: none).
    saturation_nT : float
        Measurement range per channel, ±nT.
    """

    axis_map: str = "x,y,z"
    scale_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    nonorthogonality_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    misalignment_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    bias_nT: tuple[float, float, float] = (0.0, 0.0, 0.0)
    white_sigma_nT: float = 10.0
    gm_sigma_nT: float = 0.0
    gm_tau_s: float = 60.0
    lag_tau_s: float = 0.0
    lag_sigma_s: float = 0.0
    delay_s: float = 0.0
    delay_sigma_s: float = 0.0
    delay_jitter_s: float = 0.0
    flicker_sigma_nT: float = 0.0
    flicker_min_hz: float = 1e-3
    flicker_max_hz: float = 1.0
    temp_bias_nT_per_K: tuple[float, float, float] = (0.0, 0.0, 0.0)
    temp_scale_ppm_per_K: tuple[float, float, float] = (0.0, 0.0, 0.0)
    temp_rise_K: float = 0.0
    temp_tau_s: float = 900.0
    temp_lapse_K_per_km: float = 0.0
    quantum_nT: float = 0.0
    saturation_nT: float = 100_000.0

    def __post_init__(self) -> None:
        o = "FluxgateModel"
        try:
            axis_map_matrix(self.axis_map)
        except ValueError as exc:
            raise SensorError(f"{o}.axis_map: {exc}") from None
        for name in ("scale_error", "nonorthogonality_rad", "misalignment_rad", "bias_nT",
                     "temp_bias_nT_per_K", "temp_scale_ppm_per_K"):
            object.__setattr__(self, name, _vec3(o, name, getattr(self, name)))
        if min(self.scale_error) <= -1.0:
            raise SensorError(f"{o}.scale_error: each must be > -1, got {self.scale_error}")
        if max(abs(a) for a in self.nonorthogonality_rad) >= 0.5:
            raise SensorError(
                f"{o}.nonorthogonality_rad: each |angle| must be < 0.5 rad, "
                f"got {self.nonorthogonality_rad}"
            )
        _number(o, "white_sigma_nT", self.white_sigma_nT, minimum=0.0)
        _number(o, "gm_sigma_nT", self.gm_sigma_nT, minimum=0.0)
        _number(o, "gm_tau_s", self.gm_tau_s, minimum=0.0, strict=True)
        for name in ("lag_tau_s", "lag_sigma_s", "delay_s", "delay_sigma_s", "delay_jitter_s",
                     "flicker_sigma_nT", "temp_rise_K", "quantum_nT"):
            _number(o, name, getattr(self, name), minimum=0.0)
        _number(o, "temp_lapse_K_per_km", self.temp_lapse_K_per_km)
        _number(o, "temp_tau_s", self.temp_tau_s, minimum=0.0, strict=True)
        _number(o, "saturation_nT", self.saturation_nT, minimum=0.0, strict=True)
        if self.flicker_sigma_nT > 0.0:
            flicker_components(self.flicker_min_hz, self.flicker_max_hz)

    @classmethod
    def from_preset(cls, preset: str = "ideal", **overrides: Any) -> FluxgateModel:
        """A model from :data:`FLUXGATE_PRESETS` with single parameters overridden.

        Raises
        ------
        SensorError
            Unknown preset (the choices are named) or an invalid parameter.
        """
        if preset not in FLUXGATE_PRESETS:
            raise SensorError(f"FluxgateModel preset {preset!r}: choose one of "
                              f"{', '.join(FLUXGATE_PRESETS)}")
        return cls(**{**FLUXGATE_PRESETS[preset], **overrides})

    def drawn(self, rng: np.random.Generator) -> FluxgateModel:
        """This model with its run-to-run parameters (lag, delay) drawn for one run.

        ``lag_tau_s`` and ``delay_s`` become ``max(0, N(value, sigma²))`` and their sigmas 0; a
        model without spread is returned unchanged and draws nothing from ``rng``.
        """
        if self.lag_sigma_s == 0.0 and self.delay_sigma_s == 0.0:
            return self
        rng = _check_rng(rng)
        lag = max(0.0, self.lag_tau_s + self.lag_sigma_s * float(rng.standard_normal()))
        delay = max(0.0, self.delay_s + self.delay_sigma_s * float(rng.standard_normal()))
        return replace(self, lag_tau_s=lag, lag_sigma_s=0.0, delay_s=delay, delay_sigma_s=0.0)

    def sample_times(self, time_s: ArrayLike, rng: np.random.Generator) -> NDArray[np.float64]:
        """Instants at which the magnetometer samples the field for rows stamped ``time_s``.

        ``t_k − delay_s − j_k`` with white jitter ``j_k ~ N(0, delay_jitter_s²)`` clipped at
        ±3σ and at ±0.45 of the smallest sampling interval (so the instants stay in order).
        Draws from ``rng`` only when there is jitter.

        Parameters
        ----------
        time_s : array_like, shape (N,)
            Row time stamps (attitude time), s.
        rng : numpy.random.Generator
            Random stream of the timing jitter.

        Returns
        -------
        ndarray, shape (N,)
        """
        t = _check_time(time_s)
        out = t - self.delay_s
        if self.delay_jitter_s > 0.0:
            rng = _check_rng(rng)
            lim = 3.0 * self.delay_jitter_s
            if t.size > 1:
                lim = min(lim, 0.45 * float(np.min(np.diff(t))))
            out = out - np.clip(self.delay_jitter_s * rng.standard_normal(t.size), -lim, lim)
        return out

    def temperature_change_K(self, time_s: ArrayLike,
                             alt_m: ArrayLike | None = None) -> NDArray[np.float64]:
        """Sensor temperature change from the first sample, K.

        ``temp_rise_K · (1 − exp(−(t − t₀)/temp_tau_s)) + temp_lapse_K_per_km · (h − h₀)/1000``
        (the altitude term only when ``alt_m`` is given).

        Parameters
        ----------
        time_s : array_like, shape (N,)
            Sample times, s.
        alt_m : array_like, shape (N,), optional
            Altitude, m.
        """
        t = np.asarray(time_s, dtype=float)
        d = self.temp_rise_K * -np.expm1(-(t - t[0]) / self.temp_tau_s)
        if alt_m is not None and self.temp_lapse_K_per_km != 0.0:
            h = np.asarray(alt_m, dtype=float)
            d = d + self.temp_lapse_K_per_km * (h - h[0]) / 1000.0
        return d

    @property
    def has_temperature_drift(self) -> bool:
        """True when the temperature changes and some coefficient depends on it."""
        coeff = any(self.temp_bias_nT_per_K) or any(self.temp_scale_ppm_per_K)
        return bool(coeff and (self.temp_rise_K != 0.0 or self.temp_lapse_K_per_km != 0.0))

    def error_matrices(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Deterministic error of the reading in body axes: output ``= S @ r + b``.

        At the start temperature (no drift); see :meth:`error_matrices_at`.

        Returns
        -------
        S : ndarray, shape (3, 3)
            Folds scale factors, non-orthogonality and misalignment (dimensionless).
        b : ndarray, shape (3,)
            Bias in body axes, nT.
        """
        s, b = self.error_matrices_at(np.zeros(1))
        return s[0], b[0]

    def error_matrices_at(
        self, temperature_change_K: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``S`` and ``b`` of :meth:`error_matrices` at temperature changes ``ΔΘ`` (K).

        Parameters
        ----------
        temperature_change_K : array_like, shape (N,)
            Sensor temperature change from the start, K.

        Returns
        -------
        S : ndarray, shape (N, 3, 3)
        b : ndarray, shape (N, 3)
            nT.
        """
        dT = np.atleast_1d(np.asarray(temperature_change_K, dtype=float))
        m_bs = axis_map_matrix(self.axis_map)
        axy, axz, ayz = self.nonorthogonality_rad
        sxz, syz = math.sin(axz), math.sin(ayz)
        nonorth = np.array(
            [
                [1.0, 0.0, 0.0],
                [math.sin(axy), math.cos(axy), 0.0],
                [sxz, syz, math.sqrt(1.0 - sxz**2 - syz**2)],
            ]
        )
        r_mis = Rotation.from_rotvec(np.asarray(self.misalignment_rad)).as_matrix()
        tail = nonorth @ m_bs.T @ r_mis.T
        scale = (1.0 + np.asarray(self.scale_error)[None, :]
                 + 1e-6 * np.asarray(self.temp_scale_ppm_per_K)[None, :] * dT[:, None])
        s = np.einsum("ij,nj,jk->nik", m_bs, scale, tail)
        bias = np.asarray(self.bias_nT)[None, :] + np.asarray(self.temp_bias_nT_per_K)[None, :] \
            * dT[:, None]
        b = bias @ m_bs.T
        return s, b

    def effective_poisson(
        self, A: ArrayLike, p: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Poisson coefficients of carrier + sensor: ``I + A_eff = S (I + A)``, ``p_eff = S p + b``.

        Parameters
        ----------
        A : array_like, shape (3, 3) or (N, 3, 3)
            Induced coefficients of the carrier, dimensionless.
        p : array_like, shape (3,) or (N, 3)
            Permanent field of the carrier, nT.

        Returns
        -------
        A_eff : ndarray, shape of ``A``
        p_eff : ndarray, shape of ``p``
        """
        a = np.asarray(A, dtype=float)
        pv = np.asarray(p, dtype=float)
        if a.shape[-2:] != (3, 3):
            raise SensorError(f"effective_poisson: A must have shape (..., 3, 3), got {a.shape}")
        if pv.shape[-1:] != (3,):
            raise SensorError(f"effective_poisson: p must have shape (..., 3), got {pv.shape}")
        s, b = self.error_matrices()
        a_eff = np.einsum("ij,...jk->...ik", s, np.eye(3) + a) - np.eye(3)
        p_eff = np.einsum("ij,...j->...i", s, pv) + b
        return a_eff, p_eff

    def effective_poisson_at(
        self, A: ArrayLike, p: ArrayLike, temperature_change_K: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Per-sample effective coefficients with the temperature drift folded in.

        Parameters
        ----------
        A : array_like, shape (N, 3, 3)
            Induced coefficients of the carrier at each sample.
        p : array_like, shape (N, 3)
            Permanent field of the carrier at each sample, nT.
        temperature_change_K : array_like, shape (N,)
            Sensor temperature change, K.

        Returns
        -------
        A_eff : ndarray, shape (N, 3, 3)
        p_eff : ndarray, shape (N, 3)
        """
        a = np.asarray(A, dtype=float)
        pv = np.asarray(p, dtype=float)
        s, b = self.error_matrices_at(temperature_change_K)
        if a.shape != (s.shape[0], 3, 3) or pv.shape != (s.shape[0], 3):
            raise SensorError(f"effective_poisson_at: A {a.shape}, p {pv.shape} do not match "
                              f"{s.shape[0]} temperature samples")
        a_eff = np.einsum("nij,njk->nik", s, np.eye(3) + a) - np.eye(3)
        p_eff = np.einsum("nij,nj->ni", s, pv) + b
        return a_eff, p_eff

    def measure(
        self, time_s: ArrayLike, field_body_nT: ArrayLike, rng: np.random.Generator, *,
        temperature_change_K: ArrayLike | None = None,
        rng_slow: np.random.Generator | None = None,
    ) -> FluxgateOutput:
        """Simulate the reading of the field at the magnetometer.

        Parameters
        ----------
        time_s : array_like, shape (N,)
            Strictly increasing sampling instants, s (those of :meth:`sample_times`).
        field_body_nT : array_like, shape (N, 3)
            True field at the magnetometer at those instants, body FRD axes, nT.
        rng : numpy.random.Generator
            Random stream of the white and Gauss–Markov noise (used only when non-zero).
        temperature_change_K : array_like, shape (N,), optional
            Sensor temperature change (:meth:`temperature_change_K`); ``None``: no drift.
        rng_slow : numpy.random.Generator, optional
            Random stream of the 1/f noise (default: ``rng``), kept apart so that adding it
            does not reshuffle the white noise.

        Returns
        -------
        FluxgateOutput
            Reading in body axes (what a log reader delivers) and saturation flags.
        """
        t = _check_time(time_s)
        r = np.asarray(field_body_nT, dtype=float)
        if r.shape != (t.size, 3):
            raise SensorError(
                f"field_body_nT: expected shape ({t.size}, 3) to match time_s, got {r.shape}"
            )
        if not np.all(np.isfinite(r)):
            raise SensorError("field_body_nT: contains NaN/inf")
        rng = _check_rng(rng)
        if temperature_change_K is None:
            s, b = self.error_matrices()
            y = r @ s.T + b
        else:
            dT = np.asarray(temperature_change_K, dtype=float)
            if dT.shape != t.shape:
                raise SensorError(f"temperature_change_K: expected shape {t.shape}, "
                                  f"got {dT.shape}")
            s_n, b_n = self.error_matrices_at(dT)
            y = np.einsum("nij,nj->ni", s_n, r) + b_n
        if self.lag_tau_s > 0.0:
            y = first_order_lag(t, y, self.lag_tau_s)
        if self.gm_sigma_nT > 0.0:
            y = y + gauss_markov(t, self.gm_sigma_nT, self.gm_tau_s, rng, size=3)
        if self.flicker_sigma_nT > 0.0:
            slow = rng if rng_slow is None else _check_rng(rng_slow)
            y = y + flicker_noise(t, self.flicker_sigma_nT, self.flicker_min_hz,
                                  self.flicker_max_hz, slow, size=3)
        if self.white_sigma_nT > 0.0:
            y = y + self.white_sigma_nT * rng.standard_normal(y.shape)
        lim = float(self.saturation_nT)
        saturated = np.abs(y) > lim
        y = np.clip(y, -lim, lim)
        if self.quantum_nT > 0.0:
            q = float(self.quantum_nT)
            y = np.round(y / q) * q
        return FluxgateOutput(mag_nT=y, saturated=saturated)


# --------------------------------------------------------------------------------------------
# attitude reference


@dataclass(frozen=True)
class AttitudeOutput:
    """Simulated attitude-reference output; every array has shape ``(N,)``.

    Attributes
    ----------
    pitch_rad, roll_rad : ndarray
        Measured pitch and roll, rad.
    ins_yaw_rad : ndarray
        INS heading, rad, wrapped to ``(−π, π]`` (use its increments only).
    yaw_rate_rad_s : ndarray
        Measured mean heading rate over ``(t_{k−1}, t_k]``, rad/s (element 0 carries noise and
        bias too but is unused by convention).
    """

    pitch_rad: NDArray[np.float64]
    roll_rad: NDArray[np.float64]
    ins_yaw_rad: NDArray[np.float64]
    yaw_rate_rad_s: NDArray[np.float64]


@dataclass(frozen=True)
class AttitudeReferenceModel:
    """Error model of the INS/AHRS attitude and heading-rate outputs (module docstring).

    Parameters
    ----------
    pitch_bias_deg, roll_bias_deg : float
        Constant attitude errors, deg.
    attitude_noise_deg : float
        White noise on pitch and roll, deg (standard deviation per sample).
    attitude_gm_sigma_deg, attitude_gm_tau_s : float
        Stationary Gauss–Markov error on pitch and roll: standard deviation (deg) and
        correlation time (s).
    attitude_schuler_sigma_deg : float
        Standard deviation of each quadrature amplitude of the Schuler oscillation of pitch
        and roll (84.4 min period), deg; also the oscillation's stationary standard deviation.
    attitude_turn_on_sigma_deg : float
        Standard deviation of a constant pitch/roll error drawn once per run, deg.
    yaw_bias_deg : float
        Constant INS heading error, deg.
    yaw_drift_dph : float
        Deterministic INS heading drift, deg/hour, from the first sample.
    yaw_noise_deg : float
        White noise on the INS heading output, deg.
    gyro_bias_dps : float
        Constant bias of the heading rate, deg/s.
    gyro_noise_dps : float
        White noise on the heading-rate output, deg/s per sample (sample-rate dependent; prefer
        ``gyro_arw_deg_rth``).
    gyro_arw_deg_rth : float
        Angle random walk of the heading rate, deg/√h (white rate noise of spectral density
        ARW², i.e. ``ARW/√Δt`` per interval mean).
    gyro_bias_gm_sigma_dph, gyro_bias_gm_tau_s : float
        Bias instability of the heading rate as a stationary first-order Gauss–Markov process:
        standard deviation (deg/h) and correlation time (s).
    gyro_turn_on_sigma_dph : float
        Standard deviation of a constant heading-rate bias drawn once per run, deg/h.
    gyro_scale_factor : float
        Scale-factor error of the heading rate, unit 1 (0.002 = 0.2 %: the output is
        ``(1 + s)`` times the true rate plus the other errors); default 0 (no such error).
        The filter's ``yaw_rate_scale`` state, a correction of the input, estimates
        ``1/(1 + s) − 1``.
    ins_yaw_integrates_rate_errors : bool
        The INS heading carries the integral of the heading-rate errors (default ``True``:
        both outputs come from the same gyro, as in a free-azimuth INS).
    """

    pitch_bias_deg: float = 0.0
    roll_bias_deg: float = 0.0
    attitude_noise_deg: float = 0.05
    attitude_gm_sigma_deg: float = 0.0
    attitude_gm_tau_s: float = 100.0
    attitude_schuler_sigma_deg: float = 0.0
    attitude_turn_on_sigma_deg: float = 0.0
    yaw_bias_deg: float = 0.0
    yaw_drift_dph: float = 0.0
    yaw_noise_deg: float = 0.0
    gyro_bias_dps: float = 0.0
    gyro_noise_dps: float = 0.0
    gyro_arw_deg_rth: float = 0.0
    gyro_bias_gm_sigma_dph: float = 0.0
    gyro_bias_gm_tau_s: float = 600.0
    gyro_turn_on_sigma_dph: float = 0.0
    ins_yaw_integrates_rate_errors: bool = True
    gyro_scale_factor: float = 0.0

    def __post_init__(self) -> None:
        o = "AttitudeReferenceModel"
        for name in ("pitch_bias_deg", "roll_bias_deg", "yaw_bias_deg", "yaw_drift_dph",
                     "gyro_bias_dps", "gyro_scale_factor"):
            _number(o, name, getattr(self, name))
        if not abs(self.gyro_scale_factor) < 0.5:
            raise SensorError(f"{o}.gyro_scale_factor: expected a share (0.002 = 0.2 %), got "
                              f"{self.gyro_scale_factor!r}")
        for name in ("attitude_noise_deg", "attitude_gm_sigma_deg", "yaw_noise_deg",
                     "gyro_noise_dps", "attitude_schuler_sigma_deg",
                     "attitude_turn_on_sigma_deg", "gyro_arw_deg_rth", "gyro_bias_gm_sigma_dph",
                     "gyro_turn_on_sigma_dph"):
            _number(o, name, getattr(self, name), minimum=0.0)
        _number(o, "attitude_gm_tau_s", self.attitude_gm_tau_s, minimum=0.0, strict=True)
        _number(o, "gyro_bias_gm_tau_s", self.gyro_bias_gm_tau_s, minimum=0.0, strict=True)
        if not isinstance(self.ins_yaw_integrates_rate_errors, bool | np.bool_):
            raise SensorError(f"{o}.ins_yaw_integrates_rate_errors: expected true/false, got "
                              f"{self.ins_yaw_integrates_rate_errors!r}")

    @classmethod
    def from_preset(cls, preset: str = "ideal", **overrides: Any) -> AttitudeReferenceModel:
        """A model from :data:`INS_PRESETS` with single parameters overridden.

        Raises
        ------
        SensorError
            Unknown preset (the choices are named) or an invalid parameter.
        """
        if preset not in INS_PRESETS:
            raise SensorError(f"AttitudeReferenceModel preset {preset!r}: choose one of "
                              f"{', '.join(INS_PRESETS)}")
        return cls(**{**INS_PRESETS[preset], **overrides})

    @property
    def heading_rate_is_perfect(self) -> bool:
        """True when the heading-rate output carries no error at all."""
        return not (self.gyro_bias_dps or self.gyro_noise_dps or self.gyro_arw_deg_rth
                    or self.gyro_bias_gm_sigma_dph or self.gyro_turn_on_sigma_dph
                    or self.gyro_scale_factor)

    def measure(
        self,
        traj_time_s: ArrayLike,
        heading_rad: ArrayLike,
        pitch_rad: ArrayLike,
        roll_rad: ArrayLike,
        yaw_rate_rad_s: ArrayLike,
        rng: np.random.Generator,
        *,
        rng_slow: np.random.Generator | None = None,
    ) -> AttitudeOutput:
        """Simulate the attitude reference along a trajectory.

        Parameters
        ----------
        traj_time_s : array_like, shape (N,)
            Strictly increasing sample times, s.
        heading_rad, pitch_rad, roll_rad : array_like, shape (N,)
            True heading (the INS reference, e.g. true heading), pitch and roll, rad.
        yaw_rate_rad_s : array_like, shape (N,)
            True interval-mean heading rate, rad/s.
        rng : numpy.random.Generator
            Random stream of the white terms and the attitude Gauss–Markov error.
        rng_slow : numpy.random.Generator, optional
            Random stream of the terms added for realism (heading-rate white noise and bias
            instability, Schuler oscillation, turn-on biases); default ``rng``.  Kept apart so
            that these terms do not reshuffle the others.

        Returns
        -------
        AttitudeOutput
        """
        t = _check_time(traj_time_s, "traj_time_s")
        arrays = {}
        for name, val in (("heading_rad", heading_rad), ("pitch_rad", pitch_rad),
                          ("roll_rad", roll_rad), ("yaw_rate_rad_s", yaw_rate_rad_s)):
            a = np.asarray(val, dtype=float)
            if a.shape != t.shape:
                raise SensorError(f"{name}: expected shape {t.shape} to match traj_time_s, "
                                  f"got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise SensorError(f"{name}: contains NaN/inf")
            arrays[name] = a
        rng = _check_rng(rng)
        slow = rng if rng_slow is None else _check_rng(rng_slow)
        n = t.size
        att_err = np.zeros((n, 2))
        att_err += np.radians([self.pitch_bias_deg, self.roll_bias_deg])
        if self.attitude_gm_sigma_deg > 0.0:
            att_err += gauss_markov(t, math.radians(self.attitude_gm_sigma_deg),
                                    self.attitude_gm_tau_s, rng, size=2)
        if self.attitude_noise_deg > 0.0:
            att_err += math.radians(self.attitude_noise_deg) * rng.standard_normal((n, 2))
        if self.attitude_turn_on_sigma_deg > 0.0:
            att_err += math.radians(self.attitude_turn_on_sigma_deg) * slow.standard_normal(2)
        if self.attitude_schuler_sigma_deg > 0.0:
            ab = math.radians(self.attitude_schuler_sigma_deg) * slow.standard_normal((2, 2))
            w = 2.0 * math.pi / SCHULER_PERIOD_S * (t - t[0])
            att_err += np.outer(np.sin(w), ab[0]) + np.outer(np.cos(w), ab[1])
        yaw_err = (math.radians(self.yaw_bias_deg)
                   + math.radians(self.yaw_drift_dph) / 3600.0 * (t - t[0]))
        if self.yaw_noise_deg > 0.0:  # drawn before the rate noise (stream order kept)
            yaw_err = yaw_err + math.radians(self.yaw_noise_deg) * rng.standard_normal(n)
        rate_err = self.rate_error(t, slow) + math.radians(self.gyro_bias_dps)
        if self.gyro_scale_factor:  # no draw: the random streams are unchanged
            rate_err = rate_err + self.gyro_scale_factor * arrays["yaw_rate_rad_s"]
        if self.gyro_noise_dps > 0.0:
            rate_err = rate_err + math.radians(self.gyro_noise_dps) * rng.standard_normal(n)
        if self.ins_yaw_integrates_rate_errors:
            yaw_err = yaw_err + np.r_[0.0, np.cumsum(rate_err[1:] * np.diff(t))]
        return AttitudeOutput(
            pitch_rad=arrays["pitch_rad"] + att_err[:, 0],
            roll_rad=arrays["roll_rad"] + att_err[:, 1],
            ins_yaw_rad=wrap_angle(arrays["heading_rad"] + yaw_err),
            yaw_rate_rad_s=arrays["yaw_rate_rad_s"] + rate_err,
        )

    def rate_error(self, time_s: ArrayLike, rng: np.random.Generator) -> NDArray[np.float64]:
        """Heading-rate error ``b_c + b_k + w_k`` of the realistic terms (rad/s), shape (N,).

        Turn-on bias (drawn first), Gauss–Markov bias instability and angle random walk, in that
        order from ``rng``; the constant ``gyro_bias_dps`` and the per-sample ``gyro_noise_dps``
        are added by :meth:`measure`.  Element 0 belongs to no interval; it carries the bias only.
        """
        t = _check_time(time_s)
        n = t.size
        err = np.zeros(n)
        if self.gyro_turn_on_sigma_dph > 0.0:
            err += math.radians(self.gyro_turn_on_sigma_dph) / 3600.0 * float(
                rng.standard_normal())
        if self.gyro_bias_gm_sigma_dph > 0.0:
            err += gauss_markov(t, math.radians(self.gyro_bias_gm_sigma_dph) / 3600.0,
                                self.gyro_bias_gm_tau_s, rng)[:, 0]
        if self.gyro_arw_deg_rth > 0.0 and n > 1:
            arw = math.radians(self.gyro_arw_deg_rth) / 60.0  # rad/√s
            err[1:] += arw / np.sqrt(np.diff(t)) * rng.standard_normal(n - 1)
        return err
