"""Flight plans → time series of position and attitude.

A :class:`FlightPlan` is a tuple of segments (straight legs, coordinated turns, 360° orbits,
S-turns, compensation boxes, climbs and the single pitch/roll/yaw manoeuvres).  Each segment is
compiled into *phases* whose bank, pitch, heading and altitude are known in closed form, so the
sampled heading is exact and a requested heading change is met to rounding error.

Model
-----
* Constant true airspeed ``speed_mps``, no wind: the ground track follows the heading and the
  velocity is ``V [cos ϑ cos ψ, cos ϑ sin ψ, −sin ϑ]`` in NED (pitch = flight-path angle, no
  angle of attack, no sideslip).
* Coordinated turns: ``ψ̇ = g tan γ / V`` with ``g`` = :data:`G0_MPS2`.  Bank is rolled in and out
  at the plan's constant ``roll_rate_dps``, so roll is continuous; while the bank ramps linearly
  the heading change is ``g/(V ρ) · ln(cos γ₀ / cos γ)``.  A turn too small for a full roll-in
  to the requested bank uses the smaller bank that makes roll-in + roll-out give exactly the
  requested change.
* Climbs ramp the pitch at ``pitch_rate_dps`` in and out *inside* the segment duration and
  choose the plateau pitch so that the altitude change is exactly ``duration_s ×
  vertical_speed_mps``.
* Compensation-box manoeuvres (full cycles, so attitude and heading return to the leg values):
  pitch ``ϑ = arcsin(sin A sin ωτ)`` (vertical speed ``V sin A sin ωτ``), roll
  ``γ = arctan(tan A sin ωτ)`` in a coordinated turn (heading swings by
  ``g tan A (1 − cos ωτ)/(V ω)`` and comes back), and a flat yaw ``ψ = ψ_leg + A sin ωτ`` with
  wings level (the rudder manoeuvre of compensation flights).
* Horizontal position: Simpson integration of the velocity on a sub-grid of the sample times
  (at least two panels every 0.1 s); latitude/longitude from the north/east offsets by a flat-earth
  projection about the start point with the WGS84 meridian radius ``M`` and prime-vertical radius
  ``N`` at the start latitude, increased by the start altitude:
  ``lat = lat₀ + north/(M + h₀)``, ``lon = lon₀ + east/((N + h₀) cos lat₀)``.
* ``yaw_rate_rad_s`` follows the interval-mean convention of :mod:`magheading`: it is computed
  *from* the sampled heading, ``wrap(ψ_k − ψ_{k−1})/(t_k − t_{k−1})``, so
  ``ψ_k = wrap(ψ_{k−1} + rate_k Δt_k)`` holds to rounding; row 0 is 0.

Segments can also be built from TOML-like dictionaries with :func:`segment_from_dict` and
:func:`flight_plan_from_dict`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, fields
from enum import Enum, IntEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq

from .frames import wrap_angle

__all__ = [
    "G0_MPS2",
    "WGS84_A_M",
    "WGS84_E2",
    "TrajectoryError",
    "Manoeuvre",
    "Straight",
    "Turn",
    "Orbit360",
    "STurns",
    "CompensationBox",
    "Climb",
    "PitchManoeuvre",
    "RollManoeuvre",
    "YawManoeuvre",
    "Segment",
    "SEGMENT_TYPES",
    "FlightPlan",
    "Trajectory",
    "generate_trajectory",
    "attitude_at",
    "plan_duration_s",
    "segment_from_dict",
    "flight_plan_from_dict",
]

#: Standard gravity used in the coordinated-turn relation, m/s².
G0_MPS2 = 9.80665
#: WGS84 semi-major axis, m.
WGS84_A_M = 6378137.0
#: WGS84 first eccentricity squared.
WGS84_E2 = 6.69437999014e-3

#: Largest bank accepted, deg (the turn relation diverges at 90°).
MAX_BANK_DEG = 80.0
#: Largest pitch amplitude or climb angle accepted, deg.
MAX_PITCH_DEG = 60.0
#: Longest step of the position sub-grid, s (two Simpson panels per step).
_MAX_SUBSTEP_S = 0.1


class TrajectoryError(ValueError):
    """A flight plan or segment that cannot be flown, naming the parameter and the problem."""


class Manoeuvre(IntEnum):
    """What the aircraft is doing at a sample (``Trajectory.manoeuvre``)."""

    STRAIGHT = 0
    TURN = 1
    CLIMB = 2
    PITCH = 3
    ROLL = 4
    YAW = 5


# --------------------------------------------------------------------------------------------
# validation helpers


def _finite(owner: str, name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TrajectoryError(f"{owner}.{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v):
        raise TrajectoryError(f"{owner}.{name}: must be finite, got {value!r}")
    return v


def _positive(owner: str, name: str, value: Any) -> float:
    v = _finite(owner, name, value)
    if v <= 0.0:
        raise TrajectoryError(f"{owner}.{name}: must be > 0, got {value!r}")
    return v


def _non_negative(owner: str, name: str, value: Any) -> float:
    v = _finite(owner, name, value)
    if v < 0.0:
        raise TrajectoryError(f"{owner}.{name}: must be >= 0, got {value!r}")
    return v


def _bank(owner: str, name: str, value: Any) -> float:
    v = _positive(owner, name, value)
    if v > MAX_BANK_DEG:
        raise TrajectoryError(f"{owner}.{name}: must be in (0, {MAX_BANK_DEG}] deg, got {v}")
    return v


def _count(owner: str, name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TrajectoryError(f"{owner}.{name}: expected a positive integer, got {value!r}")
    if value < 1:
        raise TrajectoryError(f"{owner}.{name}: must be >= 1, got {value}")
    return int(value)


def _direction(owner: str, name: str, value: Any) -> int:
    if isinstance(value, bool) or value not in (1, -1):
        raise TrajectoryError(
            f"{owner}.{name}: must be +1 (right/clockwise) or -1 (left), got {value!r}"
        )
    return int(value)


# --------------------------------------------------------------------------------------------
# segments


@dataclass(frozen=True)
class Straight:
    """Wings-level, constant-altitude leg.

    Parameters
    ----------
    duration_s : float
        Length of the leg, s (> 0).
    """

    duration_s: float

    def __post_init__(self) -> None:
        _positive("Straight", "duration_s", self.duration_s)


@dataclass(frozen=True)
class Turn:
    """Coordinated level turn by a signed heading change.

    Parameters
    ----------
    heading_change_deg : float
        Heading change, deg; positive = right (clockwise seen from above).  Non-zero.
    bank_deg : float
        Bank during the steady part of the turn, deg, in (0, 80].
    """

    heading_change_deg: float
    bank_deg: float = 25.0

    def __post_init__(self) -> None:
        v = _finite("Turn", "heading_change_deg", self.heading_change_deg)
        if v == 0.0:
            raise TrajectoryError("Turn.heading_change_deg: must be non-zero (use Straight)")
        _bank("Turn", "bank_deg", self.bank_deg)


@dataclass(frozen=True)
class Orbit360:
    """A full 360° coordinated turn.

    Parameters
    ----------
    direction : int
        +1 right (clockwise), −1 left.
    bank_deg : float
        Bank, deg, in (0, 80].
    """

    direction: int = 1
    bank_deg: float = 30.0

    def __post_init__(self) -> None:
        _direction("Orbit360", "direction", self.direction)
        _bank("Orbit360", "bank_deg", self.bank_deg)


@dataclass(frozen=True)
class STurns:
    """Alternating coordinated turns about the entry heading.

    The heading swings to ``+amplitude``, then ``count`` times across to the other side and back
    (turns of ``2·amplitude``), and finally returns to the entry heading: turns
    ``+A, −2A, (+2A, −2A) × (count − 1), +A``.  Consecutive turns reverse the bank directly.

    Parameters
    ----------
    count : int
        Number of full heading oscillations (≥ 1).
    bank_deg : float
        Bank, deg, in (0, 80].
    heading_amplitude_deg : float
        Heading excursion either side of the entry heading, deg, in (0, 180).
    """

    count: int
    bank_deg: float = 30.0
    heading_amplitude_deg: float = 45.0

    def __post_init__(self) -> None:
        _count("STurns", "count", self.count)
        _bank("STurns", "bank_deg", self.bank_deg)
        a = _positive("STurns", "heading_amplitude_deg", self.heading_amplitude_deg)
        if a >= 180.0:
            raise TrajectoryError(f"STurns.heading_amplitude_deg: must be < 180, got {a}")


def _check_manoeuvre(owner: str, amplitude_deg: Any, period_s: Any, cycles: Any, limit: float,
                     allow_zero: bool) -> None:
    a = _non_negative(owner, "amplitude_deg", amplitude_deg) if allow_zero else _positive(
        owner, "amplitude_deg", amplitude_deg
    )
    if a > limit:
        raise TrajectoryError(f"{owner}.amplitude_deg: must be <= {limit} deg, got {a}")
    _positive(owner, "period_s", period_s)
    _count(owner, "cycles", cycles)


@dataclass(frozen=True)
class PitchManoeuvre:
    """Pitch oscillation, ``sin ϑ = sin A · sin(2π τ / period)`` over whole cycles, wings level.

    Parameters
    ----------
    amplitude_deg : float
        Pitch amplitude ``A``, deg, in (0, 60].
    period_s : float
        Period, s.
    cycles : int
        Number of full cycles.
    """

    amplitude_deg: float
    period_s: float = 6.0
    cycles: int = 3

    def __post_init__(self) -> None:
        _check_manoeuvre("PitchManoeuvre", self.amplitude_deg, self.period_s, self.cycles,
                         MAX_PITCH_DEG, False)


@dataclass(frozen=True)
class RollManoeuvre:
    """Coordinated roll oscillation, ``tan γ = tan A · sin(2π τ / period)`` over whole cycles.

    Parameters
    ----------
    amplitude_deg : float
        Roll amplitude ``A``, deg, in (0, 80].
    period_s : float
        Period, s.
    cycles : int
        Number of full cycles.
    """

    amplitude_deg: float
    period_s: float = 6.0
    cycles: int = 3

    def __post_init__(self) -> None:
        _check_manoeuvre("RollManoeuvre", self.amplitude_deg, self.period_s, self.cycles,
                         MAX_BANK_DEG, False)


@dataclass(frozen=True)
class YawManoeuvre:
    """Flat (wings-level) yaw oscillation ``ψ = ψ₀ + A sin(2π τ / period)`` over whole cycles.

    Parameters
    ----------
    amplitude_deg : float
        Heading amplitude ``A``, deg, in (0, 60].
    period_s : float
        Period, s.
    cycles : int
        Number of full cycles.
    """

    amplitude_deg: float
    period_s: float = 6.0
    cycles: int = 3

    def __post_init__(self) -> None:
        _check_manoeuvre("YawManoeuvre", self.amplitude_deg, self.period_s, self.cycles,
                         MAX_PITCH_DEG, False)


@dataclass(frozen=True)
class CompensationBox:
    """Compensation box: four legs 90° apart with pitch, roll and yaw manoeuvres on each leg.

    The aircraft first turns (shortest way, bank ``turn_bank_deg``) onto ``first_heading_deg``
    (true), unless already on it.  Each leg lasts ``leg_s``: a straight lead-in of
    ``leg_s − 3·cycles·period_s``, then ``cycles`` pitch oscillations, ``cycles`` roll
    oscillations and ``cycles`` yaw oscillations.  Between legs the aircraft turns by
    ``90° · direction``.  An amplitude of 0 replaces that manoeuvre by straight flight.

    Parameters
    ----------
    leg_s : float
        Duration of each leg, s (turns excluded).
    pitch_amplitude_deg, roll_amplitude_deg, yaw_amplitude_deg : float
        Manoeuvre amplitudes, deg (≥ 0).
    period_s : float
        Period of each manoeuvre, s.
    cycles : int
        Full cycles of each manoeuvre on each leg.
    first_heading_deg : float
        True heading of the first leg, deg.
    direction : int
        +1: legs clockwise (N, E, S, W for ``first_heading_deg = 0``), −1 anticlockwise.
    turn_bank_deg : float
        Bank of the turns between legs, deg.
    """

    leg_s: float = 60.0
    pitch_amplitude_deg: float = 5.0
    roll_amplitude_deg: float = 10.0
    yaw_amplitude_deg: float = 5.0
    period_s: float = 6.0
    cycles: int = 3
    first_heading_deg: float = 0.0
    direction: int = 1
    turn_bank_deg: float = 25.0

    def __post_init__(self) -> None:
        o = "CompensationBox"
        leg = _positive(o, "leg_s", self.leg_s)
        for name, lim in (("pitch_amplitude_deg", MAX_PITCH_DEG),
                          ("roll_amplitude_deg", MAX_BANK_DEG),
                          ("yaw_amplitude_deg", MAX_PITCH_DEG)):
            v = _non_negative(o, name, getattr(self, name))
            if v > lim:
                raise TrajectoryError(f"{o}.{name}: must be <= {lim} deg, got {v}")
        per = _positive(o, "period_s", self.period_s)
        cyc = _count(o, "cycles", self.cycles)
        _finite(o, "first_heading_deg", self.first_heading_deg)
        _direction(o, "direction", self.direction)
        _bank(o, "turn_bank_deg", self.turn_bank_deg)
        if 3 * cyc * per > leg + 1e-9:
            raise TrajectoryError(
                f"{o}.leg_s: {leg} s is shorter than the manoeuvres on it "
                f"(3 × cycles {cyc} × period_s {per} = {3 * cyc * per} s)"
            )


@dataclass(frozen=True)
class Climb:
    """Straight climb (or descent when ``vertical_speed_mps < 0``).

    Pitch (= flight-path angle) ramps in and out at the plan's ``pitch_rate_dps`` inside the
    segment; the plateau pitch is chosen so that the altitude changes by exactly
    ``duration_s × vertical_speed_mps``.

    Parameters
    ----------
    duration_s : float
        Segment duration, s.
    vertical_speed_mps : float
        Mean vertical speed, m/s, positive up; non-zero.
    """

    duration_s: float
    vertical_speed_mps: float

    def __post_init__(self) -> None:
        _positive("Climb", "duration_s", self.duration_s)
        v = _finite("Climb", "vertical_speed_mps", self.vertical_speed_mps)
        if v == 0.0:
            raise TrajectoryError("Climb.vertical_speed_mps: must be non-zero (use Straight)")


Segment = (
    Straight | Turn | Orbit360 | STurns | CompensationBox | Climb | PitchManoeuvre | RollManoeuvre
    | YawManoeuvre
)

#: ``type`` names accepted by :func:`segment_from_dict`.
SEGMENT_TYPES: dict[str, type] = {
    "straight": Straight,
    "turn": Turn,
    "orbit360": Orbit360,
    "s_turns": STurns,
    "compensation_box": CompensationBox,
    "climb": Climb,
    "pitch": PitchManoeuvre,
    "roll": RollManoeuvre,
    "yaw": YawManoeuvre,
}


@dataclass(frozen=True)
class FlightPlan:
    """A sequence of segments flown at constant speed from a start point.

    Parameters
    ----------
    segments : tuple of Segment
        At least one segment.
    start_lat_deg, start_lon_deg : float
        Start position, deg (|lat| < 89).
    start_alt_m : float
        Start height above the WGS84 ellipsoid, m.
    start_heading_deg : float
        Start TRUE heading, deg.
    speed_mps : float
        True airspeed = ground speed, m/s.
    roll_rate_dps : float
        Roll rate when rolling into and out of turns, deg/s.
    pitch_rate_dps : float
        Pitch rate when entering and leaving climbs, deg/s.
    """

    segments: tuple[Segment, ...]
    start_lat_deg: float = 45.0
    start_lon_deg: float = 30.0
    start_alt_m: float = 1000.0
    start_heading_deg: float = 0.0
    speed_mps: float = 60.0
    roll_rate_dps: float = 10.0
    pitch_rate_dps: float = 2.0

    def __post_init__(self) -> None:
        o = "FlightPlan"
        if not isinstance(self.segments, tuple):
            object.__setattr__(self, "segments", tuple(self.segments))
        if len(self.segments) == 0:
            raise TrajectoryError(f"{o}.segments: at least one segment is needed")
        allowed = tuple(SEGMENT_TYPES.values())
        for i, s in enumerate(self.segments):
            if not isinstance(s, allowed):
                raise TrajectoryError(
                    f"{o}.segments[{i}]: {type(s).__name__} is not a segment "
                    f"(use one of {', '.join(t.__name__ for t in allowed)})"
                )
        lat = _finite(o, "start_lat_deg", self.start_lat_deg)
        if abs(lat) >= 89.0:
            raise TrajectoryError(f"{o}.start_lat_deg: must be within ±89 deg, got {lat}")
        _finite(o, "start_lon_deg", self.start_lon_deg)
        _finite(o, "start_alt_m", self.start_alt_m)
        _finite(o, "start_heading_deg", self.start_heading_deg)
        _positive(o, "speed_mps", self.speed_mps)
        _positive(o, "roll_rate_dps", self.roll_rate_dps)
        _positive(o, "pitch_rate_dps", self.pitch_rate_dps)


@dataclass(frozen=True)
class Trajectory:
    """Sampled trajectory; every array has shape ``(N,)``.

    Attributes
    ----------
    time_s : ndarray
        Sample times from 0, s.
    lat_deg, lon_deg : ndarray
        Position, deg.
    alt_m : ndarray
        Height above the ellipsoid, m.
    north_m, east_m : ndarray
        Offsets from the start point, m.
    heading_rad : ndarray
        TRUE heading, rad, wrapped to ``(−π, π]``.
    pitch_rad, roll_rad : ndarray
        Attitude, rad.
    speed_mps : ndarray
        Speed, m/s.
    yaw_rate_rad_s : ndarray
        Mean heading rate over ``(t_{k−1}, t_k]``, rad/s; element 0 is 0.
    segment_index : ndarray of int
        Index of the plan segment each sample belongs to.
    manoeuvre : ndarray of int
        :class:`Manoeuvre` code of each sample.
    """

    time_s: NDArray[np.float64]
    lat_deg: NDArray[np.float64]
    lon_deg: NDArray[np.float64]
    alt_m: NDArray[np.float64]
    north_m: NDArray[np.float64]
    east_m: NDArray[np.float64]
    heading_rad: NDArray[np.float64]
    pitch_rad: NDArray[np.float64]
    roll_rad: NDArray[np.float64]
    speed_mps: NDArray[np.float64]
    yaw_rate_rad_s: NDArray[np.float64]
    segment_index: NDArray[np.int64]
    manoeuvre: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.time_s.shape[0])


# --------------------------------------------------------------------------------------------
# phases: the closed-form building blocks


class _Kind(Enum):
    HOLD = "hold"
    ROLL_RAMP = "roll_ramp"
    PITCH_RAMP = "pitch_ramp"
    ROLL_OSC = "roll_osc"
    PITCH_OSC = "pitch_osc"
    YAW_OSC = "yaw_osc"


@dataclass(frozen=True)
class _Phase:
    kind: _Kind
    duration_s: float
    manoeuvre: Manoeuvre
    bank0_rad: float = 0.0
    bank1_rad: float = 0.0
    pitch0_rad: float = 0.0
    pitch1_rad: float = 0.0
    amplitude_rad: float = 0.0
    period_s: float = 1.0

    def evaluate(
        self, tau: NDArray, speed: float
    ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """Bank, pitch, heading increment and altitude increment at local times ``tau``."""
        v = speed
        zero = np.zeros_like(tau)
        k = self.kind
        if k is _Kind.HOLD:
            b, p = self.bank0_rad, self.pitch0_rad
            return (zero + b, zero + p, G0_MPS2 * math.tan(b) / v * tau, v * math.sin(p) * tau)
        if k is _Kind.ROLL_RAMP:
            rho = (self.bank1_rad - self.bank0_rad) / self.duration_s
            bank = self.bank0_rad + rho * tau
            dpsi = G0_MPS2 / (v * rho) * (math.log(math.cos(self.bank0_rad)) - np.log(np.cos(bank)))
            p = self.pitch0_rad
            return bank, zero + p, dpsi, v * math.sin(p) * tau
        if k is _Kind.PITCH_RAMP:
            rho = (self.pitch1_rad - self.pitch0_rad) / self.duration_s
            pitch = self.pitch0_rad + rho * tau
            dalt = v / rho * (math.cos(self.pitch0_rad) - np.cos(pitch))
            return zero, pitch, zero, dalt
        w = 2.0 * math.pi / self.period_s
        s = np.sin(w * tau)
        a = self.amplitude_rad
        if k is _Kind.ROLL_OSC:
            ta = math.tan(a)
            return (np.arctan(ta * s), zero, G0_MPS2 * ta / (v * w) * (1.0 - np.cos(w * tau)),
                    zero)
        if k is _Kind.PITCH_OSC:
            sa = math.sin(a)
            return zero, np.arcsin(sa * s), zero, v * sa / w * (1.0 - np.cos(w * tau))
        if k is _Kind.YAW_OSC:
            return zero, zero, a * s, zero
        raise AssertionError(k)  # pragma: no cover

    def end_heading_increment(self, speed: float) -> float:
        """Heading increment over the whole phase (exact closed form at ``tau = duration``)."""
        if self.kind in (_Kind.ROLL_OSC, _Kind.YAW_OSC, _Kind.PITCH_OSC, _Kind.PITCH_RAMP):
            return 0.0  # whole cycles return to the leg heading; pitch ramps do not turn
        _, _, dpsi, _ = self.evaluate(np.array([self.duration_s]), speed)
        return float(dpsi[0])

    def end_alt_increment(self, speed: float) -> float:
        """Altitude increment over the whole phase, m."""
        _, _, _, dalt = self.evaluate(np.array([self.duration_s]), speed)
        return float(dalt[0])


def _turn_phases(
    dpsi_rad: float, bank_rad: float, plan: FlightPlan
) -> list[_Phase]:
    """Roll-in, steady turn, roll-out achieving exactly ``dpsi_rad``."""
    v = plan.speed_mps
    rho = math.radians(plan.roll_rate_dps)
    sgn = 1.0 if dpsi_rad > 0 else -1.0
    mag = abs(dpsi_rad)
    per_ramp = G0_MPS2 / (v * rho) * -math.log(math.cos(bank_rad))
    if 2.0 * per_ramp >= mag:
        bank_rad = math.acos(math.exp(-mag * v * rho / (2.0 * G0_MPS2)))
        hold = 0.0
    else:
        hold = (mag - 2.0 * per_ramp) * v / (G0_MPS2 * math.tan(bank_rad))
    t_ramp = bank_rad / rho
    b = sgn * bank_rad
    out = [_Phase(_Kind.ROLL_RAMP, t_ramp, Manoeuvre.TURN, bank0_rad=0.0, bank1_rad=b)]
    if hold > 0.0:
        out.append(_Phase(_Kind.HOLD, hold, Manoeuvre.TURN, bank0_rad=b))
    out.append(_Phase(_Kind.ROLL_RAMP, t_ramp, Manoeuvre.TURN, bank0_rad=b, bank1_rad=0.0))
    return out


def _climb_phases(seg: Climb, plan: FlightPlan) -> list[_Phase]:
    v = plan.speed_mps
    rho = math.radians(plan.pitch_rate_dps)
    dur = float(seg.duration_s)
    vs = float(seg.vertical_speed_mps)
    target = abs(vs) * dur

    def gain(g: float) -> float:
        return v * (2.0 * (1.0 - math.cos(g)) / rho + math.sin(g) * (dur - 2.0 * g / rho))

    g_max = min(rho * dur / 2.0, math.radians(MAX_PITCH_DEG))
    if abs(vs) >= v or gain(g_max) < target:
        raise TrajectoryError(
            f"Climb.vertical_speed_mps: {vs} m/s over duration_s {dur} s cannot be flown at "
            f"speed_mps {v} with pitch_rate_dps {plan.pitch_rate_dps} and pitch ≤ "
            f"{math.degrees(g_max):.3g} deg (at most {gain(g_max) / dur:.4g} m/s)"
        )
    gamma = brentq(lambda g: gain(g) - target, 0.0, g_max, xtol=1e-15, rtol=4 * np.finfo(float).eps)
    gamma = math.copysign(gamma, vs)
    t_ramp = abs(gamma) / rho
    hold = dur - 2.0 * t_ramp
    out = [_Phase(_Kind.PITCH_RAMP, t_ramp, Manoeuvre.CLIMB, pitch0_rad=0.0, pitch1_rad=gamma)]
    if hold > 0.0:
        out.append(_Phase(_Kind.HOLD, hold, Manoeuvre.CLIMB, pitch0_rad=gamma))
    out.append(_Phase(_Kind.PITCH_RAMP, t_ramp, Manoeuvre.CLIMB, pitch0_rad=gamma, pitch1_rad=0.0))
    return out


def _osc_phase(kind: _Kind, amplitude_deg: float, period_s: float, cycles: int,
               manoeuvre: Manoeuvre) -> _Phase:
    dur = float(period_s) * int(cycles)
    if amplitude_deg == 0.0:
        return _Phase(_Kind.HOLD, dur, Manoeuvre.STRAIGHT)
    return _Phase(kind, dur, manoeuvre, amplitude_rad=math.radians(amplitude_deg),
                  period_s=float(period_s))


def _compile(seg: Segment, heading_rad: float, plan: FlightPlan) -> list[_Phase]:
    """Phases of one segment flown from ``heading_rad`` (unwrapped)."""
    if isinstance(seg, Straight):
        return [_Phase(_Kind.HOLD, float(seg.duration_s), Manoeuvre.STRAIGHT)]
    if isinstance(seg, Turn):
        return _turn_phases(math.radians(seg.heading_change_deg), math.radians(seg.bank_deg), plan)
    if isinstance(seg, Orbit360):
        return _turn_phases(2.0 * math.pi * seg.direction, math.radians(seg.bank_deg), plan)
    if isinstance(seg, STurns):
        a = math.radians(seg.heading_amplitude_deg)
        bank = math.radians(seg.bank_deg)
        # +A, then 2·count − 1 full swings starting to the left, then +A back to the entry heading
        changes = [a] + [(-2.0 * a if i % 2 == 0 else 2.0 * a) for i in range(2 * seg.count - 1)]
        changes.append(a)
        out: list[_Phase] = []
        for c in changes:
            out += _turn_phases(c, bank, plan)
        return out
    if isinstance(seg, Climb):
        return _climb_phases(seg, plan)
    if isinstance(seg, PitchManoeuvre):
        return [_osc_phase(_Kind.PITCH_OSC, seg.amplitude_deg, seg.period_s, seg.cycles,
                           Manoeuvre.PITCH)]
    if isinstance(seg, RollManoeuvre):
        return [_osc_phase(_Kind.ROLL_OSC, seg.amplitude_deg, seg.period_s, seg.cycles,
                           Manoeuvre.ROLL)]
    if isinstance(seg, YawManoeuvre):
        return [_osc_phase(_Kind.YAW_OSC, seg.amplitude_deg, seg.period_s, seg.cycles,
                           Manoeuvre.YAW)]
    if isinstance(seg, CompensationBox):
        out = []
        bank = math.radians(seg.turn_bank_deg)
        first = math.radians(seg.first_heading_deg)
        to_first = float(wrap_angle(first - heading_rad))
        if abs(to_first) > 1e-9:
            out += _turn_phases(to_first, bank, plan)
        lead = float(seg.leg_s) - 3.0 * seg.cycles * float(seg.period_s)
        for leg in range(4):
            if leg > 0:
                out += _turn_phases(0.5 * math.pi * seg.direction, bank, plan)
            if lead > 1e-9:
                out.append(_Phase(_Kind.HOLD, lead, Manoeuvre.STRAIGHT))
            out.append(_osc_phase(_Kind.PITCH_OSC, seg.pitch_amplitude_deg, seg.period_s,
                                  seg.cycles, Manoeuvre.PITCH))
            out.append(_osc_phase(_Kind.ROLL_OSC, seg.roll_amplitude_deg, seg.period_s,
                                  seg.cycles, Manoeuvre.ROLL))
            out.append(_osc_phase(_Kind.YAW_OSC, seg.yaw_amplitude_deg, seg.period_s,
                                  seg.cycles, Manoeuvre.YAW))
        return out
    raise TrajectoryError(f"unknown segment {type(seg).__name__}")  # pragma: no cover


@dataclass(frozen=True)
class _Timeline:
    phases: tuple[_Phase, ...]
    start_s: NDArray[np.float64]
    heading0_rad: NDArray[np.float64]  # unwrapped heading at each phase start
    alt0_m: NDArray[np.float64]
    segment: NDArray[np.int64]

    @property
    def duration_s(self) -> float:
        return float(self.start_s[-1] + self.phases[-1].duration_s)


def _timeline(plan: FlightPlan) -> _Timeline:
    phases: list[_Phase] = []
    seg_of: list[int] = []
    heading = math.radians(plan.start_heading_deg)
    heads: list[float] = []
    alts: list[float] = []
    alt = float(plan.start_alt_m)
    for i, seg in enumerate(plan.segments):
        for ph in _compile(seg, heading, plan):
            if ph.duration_s <= 0.0:
                continue
            phases.append(ph)
            seg_of.append(i)
            heads.append(heading)
            alts.append(alt)
            heading += ph.end_heading_increment(plan.speed_mps)
            alt += ph.end_alt_increment(plan.speed_mps)
    durations = np.array([p.duration_s for p in phases])
    starts = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
    return _Timeline(tuple(phases), starts, np.array(heads), np.array(alts),
                     np.array(seg_of, dtype=np.int64))


def plan_duration_s(plan: FlightPlan) -> float:
    """Total duration of a plan, s (turns, roll-in/out and manoeuvres included)."""
    return _timeline(plan).duration_s


def _evaluate(tl: _Timeline, t: NDArray, speed: float) -> tuple[NDArray, ...]:
    """Unwrapped heading, pitch, bank, altitude, phase index at sorted times ``t``."""
    idx = np.clip(np.searchsorted(tl.start_s, t, side="right") - 1, 0, len(tl.phases) - 1)
    heading = np.empty_like(t)
    pitch = np.empty_like(t)
    bank = np.empty_like(t)
    alt = np.empty_like(t)
    # t is sorted, so each phase owns one contiguous slice of it
    bounds = np.searchsorted(idx, np.arange(len(tl.phases) + 1), side="left")
    for j in np.flatnonzero(bounds[1:] > bounds[:-1]):
        m = slice(bounds[j], bounds[j + 1])
        ph = tl.phases[j]
        tau = np.clip(t[m] - tl.start_s[j], 0.0, ph.duration_s)
        b, p, dpsi, dalt = ph.evaluate(tau, speed)
        heading[m] = tl.heading0_rad[j] + dpsi
        pitch[m] = p
        bank[m] = b
        alt[m] = tl.alt0_m[j] + dalt
    return heading, pitch, bank, alt, idx


def generate_trajectory(plan: FlightPlan, rate_hz: float) -> Trajectory:
    """Sample a flight plan.

    Parameters
    ----------
    plan : FlightPlan
        The plan.
    rate_hz : float
        Sample rate, Hz (typically 10–100).  Samples are at ``k / rate_hz`` from 0 up to the
        plan duration (inclusive when it falls on the grid).

    Returns
    -------
    Trajectory
        Arrays of shape ``(N,)``.

    Raises
    ------
    TrajectoryError
        For a non-positive rate, a plan shorter than two samples or a segment that cannot be flown.
    """
    rate = _positive("generate_trajectory", "rate_hz", rate_hz)
    tl = _timeline(plan)
    total = tl.duration_s
    n = int(math.floor(total * rate + 1e-9)) + 1
    if n < 2:
        raise TrajectoryError(
            f"generate_trajectory.rate_hz: plan of {total:.4g} s gives fewer than 2 samples at "
            f"{rate} Hz"
        )
    v = float(plan.speed_mps)
    t = np.arange(n) / rate
    heading, pitch, bank, alt, idx = _evaluate(tl, t, v)

    # positions: composite Simpson with m panel pairs per sample interval
    dt = 1.0 / rate
    m = max(1, math.ceil(dt / _MAX_SUBSTEP_S))
    tf = np.arange(2 * m * (n - 1) + 1) * (dt / (2 * m))
    hf, pf, _, _, _ = _evaluate(tl, tf, v)
    vh = v * np.cos(pf)
    north_rate = vh * np.cos(hf)
    east_rate = vh * np.sin(hf)
    h = dt / (2 * m)

    def integrate(f: NDArray) -> NDArray:
        panels = h / 3.0 * (f[:-2:2] + 4.0 * f[1:-1:2] + f[2::2])
        cum = np.concatenate([[0.0], np.cumsum(panels)])
        return cum[::m]

    north = integrate(north_rate)
    east = integrate(east_rate)

    lat0 = math.radians(plan.start_lat_deg)
    s2 = math.sin(lat0) ** 2
    r_mer = WGS84_A_M * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s2) ** 1.5 + plan.start_alt_m
    r_pv = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s2) + plan.start_alt_m
    lat = plan.start_lat_deg + np.degrees(north / r_mer)
    lon = plan.start_lon_deg + np.degrees(east / (r_pv * math.cos(lat0)))

    wrapped = wrap_angle(heading)
    rate_out = np.zeros(n)
    rate_out[1:] = wrap_angle(np.diff(wrapped)) / np.diff(t)
    codes = np.array([int(ph.manoeuvre) for ph in tl.phases], dtype=np.int64)
    manoeuvre = codes[idx]
    return Trajectory(
        time_s=t,
        lat_deg=lat,
        lon_deg=lon,
        alt_m=alt,
        north_m=north,
        east_m=east,
        heading_rad=wrapped,
        pitch_rad=pitch,
        roll_rad=bank,
        speed_mps=np.full(n, v),
        yaw_rate_rad_s=rate_out,
        segment_index=tl.segment[idx],
        manoeuvre=manoeuvre,
    )


def attitude_at(plan: FlightPlan, time_s: NDArray | Sequence[float]
                ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """True heading, pitch and roll of a plan at arbitrary times (closed form, exact).

    Used for instants between the samples of :func:`generate_trajectory`, e.g. the delayed and
    jittered sampling instants of a magnetometer.  Times outside the plan hold the first or last
    attitude of the plan.

    Parameters
    ----------
    plan : FlightPlan
        The plan.
    time_s : array_like, shape (N,)
        Times from the start of the plan, s (any order).

    Returns
    -------
    heading_rad, pitch_rad, roll_rad : ndarray, shape (N,)
        Heading wrapped to ``(−π, π]``, pitch and roll, rad.
    """
    t = np.asarray(time_s, dtype=float)
    if t.ndim != 1 or not np.all(np.isfinite(t)):
        raise TrajectoryError("attitude_at.time_s: expected a 1-D array of finite times")
    tl = _timeline(plan)
    order = np.argsort(t, kind="stable")
    ts = np.clip(t[order], 0.0, tl.duration_s)
    heading, pitch, bank, _, _ = _evaluate(tl, ts, float(plan.speed_mps))
    out_h, out_p, out_r = (np.empty_like(t) for _ in range(3))
    out_h[order] = wrap_angle(heading)
    out_p[order] = pitch
    out_r[order] = bank
    return out_h, out_p, out_r


# --------------------------------------------------------------------------------------------
# dictionaries (TOML tables)


def segment_from_dict(d: Mapping[str, Any]) -> Segment:
    """Build a segment from a TOML-like table.

    Parameters
    ----------
    d : mapping
        ``{"type": name, **parameters}`` with ``name`` one of :data:`SEGMENT_TYPES`
        (``straight``, ``turn``, ``orbit360``, ``s_turns``, ``compensation_box``, ``climb``,
        ``pitch``, ``roll``, ``yaw``) and the keyword parameters of that class.

    Raises
    ------
    TrajectoryError
        Missing or unknown ``type``, unknown or missing keys (named), or invalid values.
    """
    if not isinstance(d, Mapping):
        raise TrajectoryError(f"segment: expected a table/dict, got {type(d).__name__}")
    if "type" not in d:
        raise TrajectoryError(
            f"segment {dict(d)!r}: missing key 'type' (one of {', '.join(SEGMENT_TYPES)})"
        )
    name = d["type"]
    cls = SEGMENT_TYPES.get(str(name).lower()) if isinstance(name, str) else None
    if cls is None:
        raise TrajectoryError(
            f"segment: unknown type {name!r} (use one of {', '.join(SEGMENT_TYPES)})"
        )
    params = {k: v for k, v in d.items() if k != "type"}
    flds = {f.name: f for f in fields(cls)}
    unknown = sorted(set(params) - set(flds))
    if unknown:
        raise TrajectoryError(
            f"segment type {name!r}: unknown key(s) {', '.join(repr(u) for u in unknown)} "
            f"(allowed: {', '.join(flds)})"
        )
    missing = [
        f.name for f in flds.values()
        if f.default is MISSING and f.default_factory is MISSING and f.name not in params
    ]
    if missing:
        raise TrajectoryError(
            f"segment type {name!r}: missing key(s) {', '.join(repr(m) for m in missing)}"
        )
    try:
        return cls(**params)
    except TrajectoryError as exc:
        raise TrajectoryError(f"segment type {name!r}: {exc}") from None


_PLAN_KEYS = tuple(f.name for f in fields(FlightPlan) if f.name != "segments")


def flight_plan_from_dict(d: Mapping[str, Any]) -> FlightPlan:
    """Build a :class:`FlightPlan` from ``{"segments": [table, ...], **plan parameters}``.

    Raises
    ------
    TrajectoryError
        Unknown keys (named), a missing or empty ``segments`` list, or a bad segment (its
        position in the list is named).
    """
    if not isinstance(d, Mapping):
        raise TrajectoryError(f"flight plan: expected a table/dict, got {type(d).__name__}")
    unknown = sorted(set(d) - set(_PLAN_KEYS) - {"segments"})
    if unknown:
        raise TrajectoryError(
            f"flight plan: unknown key(s) {', '.join(repr(u) for u in unknown)} "
            f"(allowed: segments, {', '.join(_PLAN_KEYS)})"
        )
    segs = d.get("segments")
    if not isinstance(segs, Sequence) or isinstance(segs, str) or len(segs) == 0:
        raise TrajectoryError("flight plan: 'segments' must be a non-empty list of tables")
    built = []
    for i, s in enumerate(segs):
        try:
            built.append(segment_from_dict(s))
        except TrajectoryError as exc:
            raise TrajectoryError(f"flight plan segments[{i}]: {exc}") from None
    return FlightPlan(tuple(built), **{k: d[k] for k in _PLAN_KEYS if k in d})
