"""Carrier (own) magnetic field: the Poisson model and its time-varying extensions.

The field at the magnetometer, in body axes, is (conventions in :mod:`magheading`)

``r(t) = (I₃ + A(t)) · H(t) + p(t) + E · dH/dt + Σ s_j(t) + Σ g_m · u_m(t)``

* ``A`` (3×3, dimensionless) and ``p`` (3,, nT) are the induced and permanent Poisson terms.  They
  are piecewise constant: every :class:`ChangeEvent` (payload release, equipment switched on)
  adds a jump ``ΔA``, ``Δp`` from its time on.
* ``E`` (3×3, s) is the eddy-current term of the Tolles–Lawson model, proportional to the rate of
  change of the body-axis Earth field; ``dH/dt`` is given by the caller (the simulator
  differentiates the attitude analytically) or, when not given, taken by finite differences on
  the sample times (:func:`numpy.gradient`, second order inside, first order at the ends).
* ``s_j`` are switched loads (lights, radios, de-icing; :class:`InterferenceSource`): a
  constant field while on — a step at each switching time — plus white noise of their own.
* ``g_m · u_m(t)`` are currents that follow the manoeuvres (servo and actuator currents,
  :class:`ManoeuvreCurrent`): a fixed field direction and gain ``g_m`` (nT per unit) times a
  first-order-lagged manoeuvre signal ``u_m`` (absolute roll or pitch rate, bank, load factor).

The twelve coefficients are listed in :data:`COEFF_ORDER` (``a … k`` row by row, then ``P Q R``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "COEFF_ORDER",
    "CarrierError",
    "PoissonCoefficients",
    "ChangeEvent",
    "EddyCurrentModel",
    "InterferenceSource",
    "CurrentSignal",
    "ManoeuvreCurrent",
    "CarrierModel",
    "random_coefficients",
]

#: Order of the 12 carrier coefficients in vectors (induced row by row, then permanent).
COEFF_ORDER: tuple[str, ...] = ("a", "b", "c", "d", "e", "f", "g", "h", "k", "P", "Q", "R")


class CarrierError(ValueError):
    """Invalid carrier-model parameters (the message names the parameter)."""


def _frozen_array(value: ArrayLike, shape: tuple[int, ...], name: str) -> NDArray[np.float64]:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CarrierError(f"{name}: not numeric ({exc})") from exc
    if arr.shape != shape:
        raise CarrierError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CarrierError(f"{name}: contains NaN or inf")
    arr.setflags(write=False)
    return arr


def _body_vectors(value: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise CarrierError(f"{name}: expected shape (N, 3), got {arr.shape}")
    return arr


def _times(value: ArrayLike, name: str = "time_s") -> NDArray[np.float64]:
    t = np.asarray(value, dtype=float)
    if t.ndim != 1:
        raise CarrierError(f"{name}: expected shape (N,), got {t.shape}")
    return t


@dataclass(frozen=True)
class PoissonCoefficients:
    """Induced matrix and permanent field of the Poisson model.

    Attributes
    ----------
    A : ndarray, shape (3, 3)
        Induced (soft-iron) coefficients ``[[a, b, c], [d, e, f], [g, h, k]]``, dimensionless.
    p_nT : ndarray, shape (3,)
        Permanent (hard-iron) field ``[P, Q, R]``, nT.
    """

    A: NDArray[np.float64]
    p_nT: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "A", _frozen_array(self.A, (3, 3), "A"))
        object.__setattr__(self, "p_nT", _frozen_array(self.p_nT, (3,), "p_nT"))

    @classmethod
    def zero(cls) -> PoissonCoefficients:
        """No carrier field: ``A = 0``, ``p = 0``."""
        return cls(np.zeros((3, 3)), np.zeros(3))

    def to_vector(self) -> NDArray[np.float64]:
        """The 12 coefficients in :data:`COEFF_ORDER`, shape (12,).

        ``a…k`` are dimensionless, ``P Q R`` in nT.
        """
        return np.concatenate([self.A.ravel(), self.p_nT])

    @classmethod
    def from_vector(cls, vector: ArrayLike) -> PoissonCoefficients:
        """Inverse of :meth:`to_vector`; ``vector`` has shape (12,)."""
        v = np.asarray(vector, dtype=float)
        if v.shape != (12,):
            raise CarrierError(f"coefficient vector: expected shape (12,), got {v.shape}")
        return cls(v[:9].reshape(3, 3), v[9:])

    def apply(self, field_body_nT: ArrayLike) -> NDArray[np.float64]:
        """Distorted field ``(I + A) H + p``.

        Parameters
        ----------
        field_body_nT : array_like, shape (..., 3)
            Earth field in body axes ``H``, nT.

        Returns
        -------
        ndarray, shape (..., 3)
            Field at the magnetometer, nT.
        """
        h = np.asarray(field_body_nT, dtype=float)
        if h.shape[-1:] != (3,):
            raise CarrierError(f"field_body_nT: last axis must have length 3, got shape {h.shape}")
        return h + np.einsum("ij,...j->...i", self.A, h) + self.p_nT


@dataclass(frozen=True)
class ChangeEvent:
    """Abrupt change of the carrier field (payload release, equipment switched on).

    Attributes
    ----------
    time_s : float
        Time of the jump, s from the start of the record; the new values hold for ``t >= time_s``.
    delta_A : ndarray, shape (3, 3)
        Jump of the induced matrix, dimensionless.
    delta_p_nT : ndarray, shape (3,)
        Jump of the permanent field, nT.
    """

    time_s: float
    delta_A: NDArray[np.float64] = field(default_factory=lambda: np.zeros((3, 3)))
    delta_p_nT: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        if not np.isfinite(self.time_s):
            raise CarrierError(f"event time_s: must be finite, got {self.time_s}")
        object.__setattr__(self, "time_s", float(self.time_s))
        object.__setattr__(self, "delta_A", _frozen_array(self.delta_A, (3, 3), "event delta_A"))
        object.__setattr__(
            self, "delta_p_nT", _frozen_array(self.delta_p_nT, (3,), "event delta_p_nT")
        )


@dataclass(frozen=True)
class EddyCurrentModel:
    """Eddy-current term ``E · dH/dt`` (Tolles–Lawson).

    Attributes
    ----------
    coefficients_s : ndarray, shape (3, 3)
        ``E``, seconds (nT of disturbance per nT/s of field change).
    """

    coefficients_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros((3, 3)))

    def __post_init__(self) -> None:
        object.__setattr__(
            self,
            "coefficients_s",
            _frozen_array(self.coefficients_s, (3, 3), "eddy coefficients_s"),
        )

    def field_nT(self, time_s: ArrayLike, field_body_nT: ArrayLike,
                 rate_body_nT_s: ArrayLike | None = None) -> NDArray[np.float64]:
        """Eddy field ``E · dH/dt``.

        Parameters
        ----------
        time_s : array_like, shape (N,)
            Sample times, s.
        field_body_nT : array_like, shape (N, 3)
            Earth field in body axes ``H``, nT.
        rate_body_nT_s : array_like, shape (N, 3), optional
            ``dH/dt``, nT/s; finite differences of ``H`` on ``time_s`` when not given.

        Returns
        -------
        ndarray, shape (N, 3)
            nT.
        """
        t = _times(time_s)
        h = _body_vectors(field_body_nT, "field_body_nT")
        if h.shape[0] != t.size:
            raise CarrierError(f"field_body_nT has {h.shape[0]} rows but time_s has {t.size}")
        if rate_body_nT_s is not None:
            dh = _body_vectors(rate_body_nT_s, "rate_body_nT_s")
            if dh.shape != h.shape:
                raise CarrierError(f"rate_body_nT_s: expected shape {h.shape}, got {dh.shape}")
            return dh @ self.coefficients_s.T
        if t.size < 2:
            return np.zeros_like(h)
        dh = np.gradient(h, t, axis=0)
        return dh @ self.coefficients_s.T


@dataclass(frozen=True)
class InterferenceSource:
    """A non-stationary source on board, switched on at ``on_s`` and off at ``off_s``.

    While on (``on_s <= t < off_s``) it adds ``field_nT`` and independent white noise of standard
    deviation ``noise_sigma_nT`` on each axis.

    Attributes
    ----------
    on_s, off_s : float
        Switching times, s.
    field_nT : ndarray, shape (3,)
        Constant field while on, body axes, nT.
    noise_sigma_nT : float
        Extra white noise while on, nT (per axis).
    """

    on_s: float
    off_s: float
    field_nT: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    noise_sigma_nT: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.on_s) and np.isfinite(self.off_s)):
            raise CarrierError("interference on_s/off_s: must be finite")
        if self.off_s <= self.on_s:
            raise CarrierError(
                f"interference: off_s ({self.off_s}) must be later than on_s ({self.on_s})"
            )
        if not (np.isfinite(self.noise_sigma_nT) and self.noise_sigma_nT >= 0):
            raise CarrierError(
                f"interference noise_sigma_nT: must be >= 0, got {self.noise_sigma_nT}"
            )
        object.__setattr__(self, "on_s", float(self.on_s))
        object.__setattr__(self, "off_s", float(self.off_s))
        object.__setattr__(self, "noise_sigma_nT", float(self.noise_sigma_nT))
        object.__setattr__(
            self, "field_nT", _frozen_array(self.field_nT, (3,), "interference field_nT")
        )

    def active(self, time_s: ArrayLike) -> NDArray[np.bool_]:
        """Boolean mask (N,) of the samples at which the source is on."""
        t = _times(time_s)
        return (t >= self.on_s) & (t < self.off_s)


class CurrentSignal(StrEnum):
    """Manoeuvre signals a :class:`ManoeuvreCurrent` can follow (unit of its gain per unit)."""

    ABS_ROLL_RATE = "abs_roll_rate"
    """``|dγ/dt|``, deg/s (aileron servo current)."""
    ABS_PITCH_RATE = "abs_pitch_rate"
    """``|dϑ/dt|``, deg/s (elevator servo current)."""
    BANK = "bank"
    """Roll angle ``γ``, deg, signed (trim and rudder currents in turns)."""
    LOAD_FACTOR = "load_factor"
    """Excess load factor ``n − 1`` with ``n = cos ϑ / cos γ + V ϑ̇ / g``, dimensionless."""


@dataclass(frozen=True)
class ManoeuvreCurrent:
    """An on-board current that follows the manoeuvres: field ``gain_nT · lag(u(t))``.

    Attributes
    ----------
    signal : CurrentSignal
        What the current follows.
    gain_nT : ndarray, shape (3,)
        Field at the magnetometer per unit of the signal, body axes, nT (per deg/s, per deg or
        per unit of load factor).
    tau_s : float
        Time constant of the current following the signal, s (0: instantaneous).
    """

    signal: CurrentSignal
    gain_nT: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    tau_s: float = 0.5

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "signal", CurrentSignal(self.signal))
        except ValueError:
            raise CarrierError(f"current signal {self.signal!r}: choose one of "
                               f"{', '.join(c.value for c in CurrentSignal)}") from None
        object.__setattr__(self, "gain_nT", _frozen_array(self.gain_nT, (3,), "current gain_nT"))
        if not (np.isfinite(self.tau_s) and self.tau_s >= 0):
            raise CarrierError(f"current tau_s: must be >= 0, got {self.tau_s}")
        object.__setattr__(self, "tau_s", float(self.tau_s))

    def signal_values(self, time_s: ArrayLike,
                      signals: Mapping[str, ArrayLike]) -> NDArray[np.float64]:
        """The lagged signal ``lag(u)`` (N,) from the raw signals (keys: :class:`CurrentSignal`)."""
        from .sensors import first_order_lag

        t = _times(time_s)
        if self.signal.value not in signals:
            raise CarrierError(f"current follows '{self.signal.value}' but no such signal was "
                               f"given (have {sorted(signals)})")
        u = np.asarray(signals[self.signal.value], dtype=float)
        if u.shape != t.shape:
            raise CarrierError(f"signal '{self.signal.value}': expected shape {t.shape}, "
                               f"got {u.shape}")
        return first_order_lag(t, u, self.tau_s) if self.tau_s > 0 and t.size > 1 else u.copy()

    def field_nT(self, time_s: ArrayLike, signals: Mapping[str, ArrayLike]) -> NDArray[np.float64]:
        """Field of the current, (N, 3) nT."""
        return np.outer(self.signal_values(time_s, signals), self.gain_nT)


@dataclass(frozen=True)
class CarrierModel:
    """The complete carrier field: Poisson terms with change events, eddy currents, interference.

    Attributes
    ----------
    initial : PoissonCoefficients
        Coefficients before the first event.
    events : tuple of ChangeEvent
        Abrupt changes; they accumulate (each adds its jump to the previous values).
    eddy : EddyCurrentModel or None
        Eddy-current term.
    interference : tuple of InterferenceSource
        Switched sources.
    currents : tuple of ManoeuvreCurrent
        Currents that follow the manoeuvres.
    """

    initial: PoissonCoefficients = field(default_factory=PoissonCoefficients.zero)
    events: tuple[ChangeEvent, ...] = ()
    eddy: EddyCurrentModel | None = None
    interference: tuple[InterferenceSource, ...] = ()
    currents: tuple[ManoeuvreCurrent, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "events", tuple(sorted(self.events, key=lambda e: e.time_s)))
        object.__setattr__(self, "interference", tuple(self.interference))
        object.__setattr__(self, "currents", tuple(self.currents))

    def event_count(self, time_s: ArrayLike) -> NDArray[np.int64]:
        """Number of change events passed (``t >= event.time_s``) at each time; shape (N,)."""
        t = _times(time_s)
        times = np.array([e.time_s for e in self.events], dtype=float)
        return np.searchsorted(times, t, side="right").astype(np.int64)

    def coefficients_at(self, time_s: ArrayLike) -> tuple[NDArray, NDArray]:
        """Piecewise-constant Poisson coefficients.

        Parameters
        ----------
        time_s : array_like, shape (N,)
            Times, s.

        Returns
        -------
        A : ndarray, shape (N, 3, 3)
            Induced matrix at each time, dimensionless.
        p : ndarray, shape (N, 3)
            Permanent field at each time, nT.
        """
        t = _times(time_s)
        a_levels = [self.initial.A]
        p_levels = [self.initial.p_nT]
        for ev in self.events:
            a_levels.append(a_levels[-1] + ev.delta_A)
            p_levels.append(p_levels[-1] + ev.delta_p_nT)
        idx = self.event_count(t)
        return np.stack(a_levels)[idx], np.stack(p_levels)[idx]

    def field_at_sensor(
        self, time_s: ArrayLike, field_body_nT: ArrayLike, rng: np.random.Generator, *,
        rate_body_nT_s: ArrayLike | None = None,
        signals: Mapping[str, ArrayLike] | None = None,
    ) -> tuple[NDArray, NDArray, NDArray]:
        """Field at the magnetometer.

        Parameters
        ----------
        time_s : array_like, shape (N,)
            Sample times, s (increasing when an eddy model is present).
        field_body_nT : array_like, shape (N, 3)
            Earth field in body axes ``H``, nT.
        rng : numpy.random.Generator
            Source of the interference noise (used only for sources with noise).
        rate_body_nT_s : array_like, shape (N, 3), optional
            ``dH/dt`` for the eddy term, nT/s (finite differences when not given).
        signals : mapping of str to array_like (N,), optional
            Manoeuvre signals for the currents (keys: :class:`CurrentSignal` values).

        Returns
        -------
        r : ndarray, shape (N, 3)
            Field at the magnetometer in body axes, nT.
        A : ndarray, shape (N, 3, 3)
            Induced matrix in force at each sample (truth), dimensionless.
        p : ndarray, shape (N, 3)
            Permanent field in force at each sample (truth), nT.
        """
        t = _times(time_s)
        h = _body_vectors(field_body_nT, "field_body_nT")
        if h.shape[0] != t.size:
            raise CarrierError(f"field_body_nT has {h.shape[0]} rows but time_s has {t.size}")
        a, p = self.coefficients_at(t)
        r = h + np.einsum("nij,nj->ni", a, h) + p
        if self.eddy is not None:
            r = r + self.eddy.field_nT(t, h, rate_body_nT_s)
        for src in self.interference:
            on = src.active(t)
            r[on] += src.field_nT
            if src.noise_sigma_nT > 0:
                r[on] += rng.normal(0.0, src.noise_sigma_nT, size=(int(on.sum()), 3))
        if self.currents:
            if signals is None:
                raise CarrierError("the carrier has manoeuvre currents: pass signals=")
            for cur in self.currents:
                r = r + cur.field_nT(t, signals)
        return r, a, p


def random_coefficients(
    rng: np.random.Generator,
    *,
    induced_sigma: float = 0.03,
    permanent_sigma_nT: float = 2000.0,
) -> PoissonCoefficients:
    """Draw Poisson coefficients: every ``a…k`` ~ N(0, induced_sigma²), ``P, Q, R`` ~ N(0, σ_p²).

    Parameters
    ----------
    rng : numpy.random.Generator
        Random source.
    induced_sigma : float
        Standard deviation of the induced coefficients, dimensionless.
    permanent_sigma_nT : float
        Standard deviation of the permanent field components, nT.
    """
    if not (induced_sigma >= 0 and np.isfinite(induced_sigma)):
        raise CarrierError(f"induced_sigma: must be >= 0, got {induced_sigma}")
    if not (permanent_sigma_nT >= 0 and np.isfinite(permanent_sigma_nT)):
        raise CarrierError(f"permanent_sigma_nT: must be >= 0, got {permanent_sigma_nT}")
    a = rng.normal(0.0, induced_sigma, size=(3, 3))
    p = rng.normal(0.0, permanent_sigma_nT, size=3)
    return PoissonCoefficients(a, p)
