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
3. scaled by ``I + diag(s)`` and offset by the bias ``b_s`` (sensor axes, nT).

The log reader then applies ``M_bs``, so the deterministic output in body axes is
``S r + b`` with ``S = M_bs (I + diag(s)) N M_bsᵀ R(δ)ᵀ`` and ``b = M_bs b_s``
(:meth:`FluxgateModel.error_matrices`).  Because this is affine in ``r``, the sensor errors fold
exactly into the Poisson coefficients: ``I + A_eff = S (I + A)`` and ``p_eff = S p + b``
(:meth:`FluxgateModel.effective_poisson`, SPEC §2).

After that, :meth:`FluxgateModel.measure` applies, in this order, the sensor time constant
(first-order lag, exact for an input varying linearly between samples), a stationary first-order
Gauss–Markov error per axis (exact discretization on the sample times), white noise, saturation
(clip to ±``saturation_nT`` per axis, flagged) and quantization (rounding to multiples of
``quantum_nT``).

Attitude reference
------------------
Pitch and roll get a bias, a stationary Gauss–Markov error and white noise (independent per
axis).  The INS heading ``ins_yaw`` gets a bias, a linear drift (deg/hour from the first sample)
and white noise; only its increments are used downstream.  The yaw-rate output follows the
interval-mean convention of :mod:`magheading` and gets a gyro bias and white noise per sample,
so integrating it drifts by ``gyro_bias · (t − t₀)`` plus a random walk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from .frames import axis_map_matrix, wrap_angle

__all__ = [
    "SensorError",
    "FluxgateModel",
    "FluxgateOutput",
    "AttitudeReferenceModel",
    "AttitudeOutput",
    "gauss_markov",
    "first_order_lag",
]


class SensorError(ValueError):
    """Invalid sensor-model parameter or input, naming it and the problem."""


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
    quantum_nT: float = 0.0
    saturation_nT: float = 100_000.0

    def __post_init__(self) -> None:
        o = "FluxgateModel"
        try:
            axis_map_matrix(self.axis_map)
        except ValueError as exc:
            raise SensorError(f"{o}.axis_map: {exc}") from None
        for name in ("scale_error", "nonorthogonality_rad", "misalignment_rad", "bias_nT"):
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
        _number(o, "lag_tau_s", self.lag_tau_s, minimum=0.0)
        _number(o, "quantum_nT", self.quantum_nT, minimum=0.0)
        _number(o, "saturation_nT", self.saturation_nT, minimum=0.0, strict=True)

    def error_matrices(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Deterministic error of the reading in body axes: output ``= S @ r + b``.

        Returns
        -------
        S : ndarray, shape (3, 3)
            Folds scale factors, non-orthogonality and misalignment (dimensionless).
        b : ndarray, shape (3,)
            Bias in body axes, nT.
        """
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
        scale = np.diag(1.0 + np.asarray(self.scale_error))
        r_mis = Rotation.from_rotvec(np.asarray(self.misalignment_rad)).as_matrix()
        s = m_bs @ scale @ nonorth @ m_bs.T @ r_mis.T
        b = m_bs @ np.asarray(self.bias_nT)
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

    def measure(
        self, time_s: ArrayLike, field_body_nT: ArrayLike, rng: np.random.Generator
    ) -> FluxgateOutput:
        """Simulate the reading of the field at the magnetometer.

        Parameters
        ----------
        time_s : array_like, shape (N,)
            Strictly increasing sample times, s.
        field_body_nT : array_like, shape (N, 3)
            True field at the magnetometer, body FRD axes, nT.
        rng : numpy.random.Generator
            Random stream (used only when a noise term is non-zero).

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
        s, b = self.error_matrices()
        y = r @ s.T + b
        if self.lag_tau_s > 0.0:
            y = first_order_lag(t, y, self.lag_tau_s)
        if self.gm_sigma_nT > 0.0:
            y = y + gauss_markov(t, self.gm_sigma_nT, self.gm_tau_s, rng, size=3)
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
    """Error model of the INS/AHRS attitude and heading-rate outputs.

    Parameters
    ----------
    pitch_bias_deg, roll_bias_deg : float
        Constant attitude errors, deg.
    attitude_noise_deg : float
        White noise on pitch and roll, deg (standard deviation per sample).
    attitude_gm_sigma_deg, attitude_gm_tau_s : float
        Stationary Gauss–Markov error on pitch and roll: standard deviation (deg) and
        correlation time (s).
    yaw_bias_deg : float
        Constant INS heading error, deg.
    yaw_drift_dph : float
        INS heading drift, deg/hour, from the first sample.
    yaw_noise_deg : float
        White noise on the INS heading, deg.
    gyro_bias_dps : float
        Bias of the yaw-rate output, deg/s.
    gyro_noise_dps : float
        White noise on the yaw-rate output, deg/s (per sample).
    """

    pitch_bias_deg: float = 0.0
    roll_bias_deg: float = 0.0
    attitude_noise_deg: float = 0.05
    attitude_gm_sigma_deg: float = 0.0
    attitude_gm_tau_s: float = 100.0
    yaw_bias_deg: float = 0.0
    yaw_drift_dph: float = 0.0
    yaw_noise_deg: float = 0.0
    gyro_bias_dps: float = 0.0
    gyro_noise_dps: float = 0.0

    def __post_init__(self) -> None:
        o = "AttitudeReferenceModel"
        for name in ("pitch_bias_deg", "roll_bias_deg", "yaw_bias_deg", "yaw_drift_dph",
                     "gyro_bias_dps"):
            _number(o, name, getattr(self, name))
        for name in ("attitude_noise_deg", "attitude_gm_sigma_deg", "yaw_noise_deg",
                     "gyro_noise_dps"):
            _number(o, name, getattr(self, name), minimum=0.0)
        _number(o, "attitude_gm_tau_s", self.attitude_gm_tau_s, minimum=0.0, strict=True)

    def measure(
        self,
        traj_time_s: ArrayLike,
        heading_rad: ArrayLike,
        pitch_rad: ArrayLike,
        roll_rad: ArrayLike,
        yaw_rate_rad_s: ArrayLike,
        rng: np.random.Generator,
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
            Random stream.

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
        n = t.size
        att_err = np.zeros((n, 2))
        att_err += np.radians([self.pitch_bias_deg, self.roll_bias_deg])
        if self.attitude_gm_sigma_deg > 0.0:
            att_err += gauss_markov(t, math.radians(self.attitude_gm_sigma_deg),
                                    self.attitude_gm_tau_s, rng, size=2)
        if self.attitude_noise_deg > 0.0:
            att_err += math.radians(self.attitude_noise_deg) * rng.standard_normal((n, 2))
        yaw_err = (math.radians(self.yaw_bias_deg)
                   + math.radians(self.yaw_drift_dph) / 3600.0 * (t - t[0]))
        if self.yaw_noise_deg > 0.0:
            yaw_err = yaw_err + math.radians(self.yaw_noise_deg) * rng.standard_normal(n)
        rate = arrays["yaw_rate_rad_s"] + math.radians(self.gyro_bias_dps)
        if self.gyro_noise_dps > 0.0:
            rate = rate + math.radians(self.gyro_noise_dps) * rng.standard_normal(n)
        return AttitudeOutput(
            pitch_rad=arrays["pitch_rad"] + att_err[:, 0],
            roll_rad=arrays["roll_rad"] + att_err[:, 1],
            ins_yaw_rad=wrap_angle(arrays["heading_rad"] + yaw_err),
            yaw_rate_rad_s=rate,
        )
