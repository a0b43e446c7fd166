"""Heading out: the routes to an autopilot and NMEA 0183 sentences.

Routes (:class:`Route`)
-----------------------
``ardupilot-extnav``
    VISION_POSITION_ESTIMATE with the true heading as yaw (rad, NED) and, in the pose
    covariance (upper triangle of x, y, z, roll, pitch, yaw), the yaw variance σ² at index 20,
    roll/pitch variances of the attitude reference at 15 and 18, and 1 km² of position
    variance at 0, 6, 11 (position 0: ExternalNav must *not* be the position source).  ArduPilot:
    ``EK3_SRC1_YAW = 6`` (ExternalNav), ``VISO_TYPE = 1`` (MAVLink).
``ardupilot-gps``
    GPS_INPUT with only the yaw set (centidegrees, 36000 = north, 0 = none), fix type 0 and every
    other field flagged ignored; for a MAVLink GPS instance used as yaw source.  The message has
    no yaw accuracy field: σ cannot be sent on this route.
``px4-odometry``
    ODOMETRY in MAV_FRAME_LOCAL_NED (child MAV_FRAME_BODY_FRD) with a true-north quaternion
    built from the attitude reference's roll and pitch and our true heading; position and
    velocity NaN (unknown); orientation variances at pose-covariance indices 15, 18, 20 (yaw:
    σ²); quality 100.  PX4: ``EKF2_EV_CTRL`` bit 3 (yaw).  Stamped in the autopilot's boot time
    of the magnetometer sample; the live loop answers TIMESYNC requests with a clock that
    follows the autopilot's (:class:`BootClock`), so PX4's offset estimate stays near zero.
``nmea``
    ``$HCHDT`` (true), ``$HCHDM`` (magnetic), ``$HCHDG`` (magnetic, no deviation given,
    variation = declination) with checksum, over UDP (``udpout:HOST:PORT``) or serial
    (``/dev/ttyUSB0:4800``, needs pyserial).

Every route sends only while the health rule says ok, at most ``rate_hz`` times per second of
sample time, and never a sample older than ``max_age_s`` (local time since it arrived).  The
variance sent is ``σ²`` of heading (plus ``declination_sigma_deg²`` when set: the true heading
also carries the field model's declination error).
"""

from __future__ import annotations

import enum
import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .loop import LiveUpdate
from .source import LinkKind, LiveSourceError, open_link, parse_url

__all__ = [
    "Route",
    "NmeaSentence",
    "SinkSettings",
    "RouteRequirement",
    "ROUTE_REQUIREMENTS",
    "route_parameter_names",
    "check_route",
    "autopilot_setup_text",
    "nmea_checksum",
    "nmea_sentences",
    "quaternion_from_euler",
    "BootClock",
    "HeadingSink",
    "open_sink",
]

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
_GPS_IGNORE_ALL_BUT_YAW = 0xFF  # alt, hdop, vdop, vel horiz/vert, speed/horiz/vert accuracy


class Route(str, enum.Enum):
    """Heading-out routes."""

    ARDUPILOT_EXTNAV = "ardupilot-extnav"
    ARDUPILOT_GPS = "ardupilot-gps"
    PX4_ODOMETRY = "px4-odometry"
    NMEA = "nmea"

    @property
    def is_mavlink(self) -> bool:
        return self is not Route.NMEA


class NmeaSentence(str, enum.Enum):
    """NMEA 0183 heading sentences."""

    HDT = "HDT"
    HDM = "HDM"
    HDG = "HDG"


@dataclass(frozen=True)
class SinkSettings:
    """Heading-out settings.

    Attributes
    ----------
    route : Route
    url : str or None
        Where to send; None = the autopilot link itself (MAVLink routes only).
    rate_hz : float
        Most messages per second of sample time.
    max_age_s : float
        Largest local age of a sample that may go out, s.
    declination_sigma_deg : float
        Added in quadrature to σ of heading for the true-heading variance, deg.
    check_route : bool
        Check the autopilot's parameters for the route before sending (default).
    nmea_talker : str
        Two-letter talker id of NMEA sentences.
    nmea_sentences : tuple of NmeaSentence
    nmea_decimals : int
        Decimals of the NMEA heading, deg.
    """

    route: Route
    url: str | None = None
    rate_hz: float = 10.0
    max_age_s: float = 0.5
    declination_sigma_deg: float = 0.0
    check_route: bool = True
    nmea_talker: str = "HC"
    nmea_sentences: tuple[NmeaSentence, ...] = (NmeaSentence.HDT, NmeaSentence.HDM,
                                                NmeaSentence.HDG)
    nmea_decimals: int = 1

    def __post_init__(self) -> None:
        route = Route(self.route)
        object.__setattr__(self, "route", route)
        object.__setattr__(self, "nmea_sentences",
                           tuple(NmeaSentence(s) for s in self.nmea_sentences))
        if route is Route.NMEA and self.url is None:
            raise ValueError("the nmea route needs --heading-out (udpout:HOST:PORT or a serial "
                             "device with baud)")
        if self.url is not None:
            parse_url(self.url)
        if not (self.rate_hz > 0 and self.max_age_s > 0 and self.declination_sigma_deg >= 0):
            raise ValueError("SinkSettings: rate_hz > 0, max_age_s > 0, declination_sigma_deg >= 0")
        if len(self.nmea_talker) != 2 or not self.nmea_talker.isalpha():
            raise ValueError(f"NMEA talker id must be two letters, got {self.nmea_talker!r}")
        if not 0 <= self.nmea_decimals <= 4:
            raise ValueError("SinkSettings.nmea_decimals must be 0–4")


# ----------------------------------------------------------------------------- route checks
@dataclass(frozen=True)
class RouteRequirement:
    """One autopilot parameter a route needs.

    ``names``: alternatives (firmware versions spell some differently); ``value``: required
    value, or with ``bitmask`` the bits that must be set.
    """

    names: tuple[str, ...]
    value: int
    bitmask: bool = False
    note: str = ""

    def satisfied(self, params: dict[str, float]) -> bool | None:
        """True/False when one of the names was read, None when none was."""
        for n in self.names:
            if n in params:
                v = int(round(params[n]))
                return (v & self.value) == self.value if self.bitmask else v == self.value
        return None


ROUTE_REQUIREMENTS: dict[Route, tuple[RouteRequirement, ...]] = {
    Route.ARDUPILOT_EXTNAV: (
        RouteRequirement(("EK3_SRC1_YAW",), 6, note="yaw source 1 = ExternalNav"),
        RouteRequirement(("VISO_TYPE",), 1, note="visual odometry over MAVLink"),
    ),
    Route.ARDUPILOT_GPS: (
        RouteRequirement(("EK3_SRC1_YAW",), 2, note="yaw source 1 = GPS"),
        RouteRequirement(("GPS2_TYPE", "GPS_TYPE2"), 14, note="second GPS = MAVLink (GPS_INPUT)"),
    ),
    Route.PX4_ODOMETRY: (
        RouteRequirement(("EKF2_EV_CTRL",), 8, bitmask=True, note="external vision yaw (bit 3)"),
    ),
    Route.NMEA: (),
}


def route_parameter_names(route: Route) -> list[str]:
    """Parameters read to check a route."""
    return [n for r in ROUTE_REQUIREMENTS[Route(route)] for n in r.names]


def check_route(route: Route, params: dict[str, float]) -> list[str]:
    """Problems of the autopilot's parameters for a route (empty: ready)."""
    out = []
    for req in ROUTE_REQUIREMENTS[Route(route)]:
        ok = req.satisfied(params)
        want = f"bit value {req.value} set" if req.bitmask else f"= {req.value}"
        if ok is None:
            out.append(f"{' / '.join(req.names)} not readable (needs {want}: {req.note})")
        elif not ok:
            have = next(params[n] for n in req.names if n in params)
            out.append(f"{req.names[0]} is {have:g}, needs {want} ({req.note})")
    return out


def autopilot_setup_text(route: Route) -> str:
    """The parameter checklist of a route (``magheading live --print-autopilot-setup``)."""
    route = Route(route)
    lines = [f"Autopilot setup for route {route.value}:"]
    for req in ROUTE_REQUIREMENTS[route]:
        want = f"has bit value {req.value} set" if req.bitmask else f"= {req.value}"
        lines.append(f"  {' or '.join(req.names)} {want}   ({req.note})")
    extra = {
        Route.ARDUPILOT_EXTNAV: [
            "  AHRS_EKF_TYPE = 3 (EKF3); keep EK3_SRC1_POSXY/VELXY on GPS (not 6): the position",
            "  sent is a placeholder.  VISO_DELAY_MS ~ the link delay; VISO_YAW_M_NSE is the floor",
            "  of the yaw noise.  Messages: VISION_POSITION_ESTIMATE (yaw variance at index 20).",
        ],
        Route.ARDUPILOT_GPS: [
            "  GPS_INPUT carries yaw only (fix type 0, other fields ignored); check that your",
            "  firmware takes yaw from a MAVLink GPS without a fix.  No yaw accuracy is sent.",
        ],
        Route.PX4_ODOMETRY: [
            "  EKF2_EV_CTRL: set only bit 3 (yaw) unless another source gives position/velocity;",
            "  EKF2_MAG_TYPE as wanted (the external yaw replaces the magnetometer heading);",
            "  EKF2_EV_DELAY ~ link delay.  Messages: ODOMETRY (MAV_FRAME_LOCAL_NED, true-north",
            "  quaternion, yaw variance at pose_covariance[20]); TIMESYNC is answered.",
        ],
        Route.NMEA: ["  No autopilot parameters: HDT (true), HDM and HDG (magnetic) sentences go",
                     "  to --heading-out (udpout:HOST:PORT or /dev/ttyX:BAUD)."],
    }[route]
    return "\n".join(lines + extra)


# ----------------------------------------------------------------------------- formatting
def nmea_checksum(body: str) -> str:
    """XOR of the characters between ``$`` and ``*``, two upper-case hex digits."""
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return f"{c:02X}"


def nmea_sentences(heading_true_deg: float, heading_mag_deg: float, declination_deg: float,
                   *, talker: str = "HC", which: tuple[NmeaSentence, ...] = tuple(NmeaSentence),
                   decimals: int = 1) -> list[str]:
    """NMEA 0183 heading sentences with checksum and CR LF.

    Parameters
    ----------
    heading_true_deg, heading_mag_deg : float
        Headings, deg (wrapped to [0, 360) and rounded to ``decimals``).
    declination_deg : float
        East-positive; written as magnetic variation with E/W in HDG.
    """
    def ang(a: float) -> str:
        v = round(a % 360.0, decimals)
        return f"{0.0 if v >= 360.0 else v:.{decimals}f}"

    out = []
    for s in which:
        if s is NmeaSentence.HDT:
            body = f"{talker}HDT,{ang(heading_true_deg)},T"
        elif s is NmeaSentence.HDM:
            body = f"{talker}HDM,{ang(heading_mag_deg)},M"
        else:
            ew = "E" if declination_deg >= 0 else "W"
            body = (f"{talker}HDG,{ang(heading_mag_deg)},,,"
                    f"{abs(declination_deg):.{decimals}f},{ew}")
        out.append(f"${body}*{nmea_checksum(body)}\r\n")
    return out


def quaternion_from_euler(yaw: float, pitch: float, roll: float) -> tuple[float, float, float,
                                                                          float]:
    """Body→NED quaternion ``(w, x, y, z)`` of ZYX Euler angles, rad."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


class BootClock:
    """An estimate of the autopilot's boot clock from the sample stamps.

    The offset is the smallest ``stamp − local receipt time`` seen (the least delayed sample),
    so ``now_s()`` runs on the autopilot's time base (minus the shortest link delay).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self.offset_s: float | None = None

    def observe(self, stamp_s: float, receipt_s: float) -> None:
        off = stamp_s - receipt_s
        if self.offset_s is None or off < self.offset_s:
            self.offset_s = off

    def now_s(self) -> float:
        return self._clock() + (self.offset_s or 0.0)


def _wrap_pi(a: float) -> float:
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if w == -math.pi else w


# ----------------------------------------------------------------------------- the sink
class HeadingSink:
    """Sends the heading of healthy, fresh updates on one route, rate-limited.

    Parameters
    ----------
    settings : SinkSettings
    link : pymavlink connection, socket-like writer or None
        MAVLink connection (MAVLink routes) or an object with ``write(bytes)`` (NMEA).
    attitude_var_rad2 : float
        Variance of the attitude reference's roll and pitch, rad² (covariance entries).
    clock : callable
        Local monotonic clock.

    Attributes
    ----------
    counts : dict
        ``sent``, ``unhealthy``, ``stale``, ``rate_limited``, ``blocked`` (route check failed).
    blocked_reason : str or None
        Why the route is closed (set by :meth:`block`).
    """

    def __init__(self, settings: SinkSettings, link: Any, attitude_var_rad2: float = 0.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.link = link
        self.attitude_var = float(attitude_var_rad2)
        self._clock = clock
        self._last_sent: float | None = None
        self.blocked_reason: str | None = None
        self.counts = {"sent": 0, "unhealthy": 0, "stale": 0, "rate_limited": 0, "blocked": 0}
        self.last_sent_heading_deg: float | None = None

    def block(self, reason: str) -> None:
        """Close the route (nothing will be sent)."""
        self.blocked_reason = reason

    def variance(self, u: LiveUpdate) -> float:
        """Heading variance sent, rad²."""
        return u.heading_sigma_rad**2 + math.radians(self.settings.declination_sigma_deg) ** 2

    def offer(self, u: LiveUpdate) -> bool:
        """Send ``u`` if allowed; returns whether it was sent."""
        if self.blocked_reason is not None:
            self.counts["blocked"] += 1
            return False
        if not u.health.ok:
            self.counts["unhealthy"] += 1
            return False
        if self._clock() - u.row.receipt_s > self.settings.max_age_s:
            self.counts["stale"] += 1
            return False
        t = u.row.time_boot_s
        if self._last_sent is not None and t - self._last_sent < 1.0 / self.settings.rate_hz - 1e-9:
            self.counts["rate_limited"] += 1
            return False
        self._send(u)
        self._last_sent = t
        self.counts["sent"] += 1
        self.last_sent_heading_deg = math.degrees(u.heading_true_rad)
        return True

    def _send(self, u: LiveUpdate) -> None:
        route = self.settings.route
        r = u.row
        usec = int(round(r.time_boot_s * 1e6))
        yaw = _wrap_pi(u.heading_true_rad)
        pitch, roll = math.radians(r.pitch_deg), math.radians(r.roll_deg)
        var = self.variance(u)
        if route is Route.ARDUPILOT_EXTNAV:
            cov = [0.0] * 21
            cov[0] = cov[6] = cov[11] = 1.0e6
            cov[15] = cov[18] = self.attitude_var
            cov[20] = var
            self.link.mav.vision_position_estimate_send(usec, 0.0, 0.0, 0.0, roll, pitch, yaw,
                                                        cov, 0)
        elif route is Route.ARDUPILOT_GPS:
            cd = int(round(math.degrees(u.heading_true_rad) * 100.0)) % 36000
            self.link.mav.gps_input_send(usec, 0, _GPS_IGNORE_ALL_BUT_YAW, 0, 0, 0, 0, 0, 0.0,
                                         0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0,
                                         36000 if cd == 0 else cd)
        elif route is Route.PX4_ODOMETRY:
            q = quaternion_from_euler(yaw, pitch, roll)
            nan = math.nan
            cov = [nan] * 21
            cov[15] = cov[18] = self.attitude_var
            cov[20] = var
            self.link.mav.odometry_send(usec, MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD, nan, nan,
                                        nan, q, nan, nan, nan, nan, nan, nan, cov, [nan] * 21,
                                        0, 0, 100)
        else:
            s = self.settings
            text = "".join(nmea_sentences(
                math.degrees(u.heading_true_rad), math.degrees(u.heading_mag_rad),
                math.degrees(u.declination_rad), talker=s.nmea_talker, which=s.nmea_sentences,
                decimals=s.nmea_decimals))
            self.link.write(text.encode("ascii"))

    def close(self) -> None:
        close = getattr(self.link, "close", None)
        if callable(close):
            close()


class _UdpWriter:
    def __init__(self, host: str, port: int) -> None:
        self.addr = (host, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def write(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def close(self) -> None:
        self.sock.close()


def open_sink(settings: SinkSettings, autopilot_link: Any = None,
              attitude_var_rad2: float = 0.0) -> HeadingSink:
    """A :class:`HeadingSink` with its link (the autopilot's when ``settings.url`` is None).

    Raises
    ------
    LiveSourceError
        Unusable URL for the route (NMEA over udpin/tcp, no pyserial for a serial device).
    """
    if settings.route is Route.NMEA:
        assert settings.url is not None
        spec = parse_url(settings.url)
        if spec.kind is LinkKind.UDPOUT:
            assert spec.host is not None and spec.port is not None
            return HeadingSink(settings, _UdpWriter(spec.host, spec.port), attitude_var_rad2)
        if spec.kind is LinkKind.SERIAL:
            try:
                import serial  # type: ignore[import-untyped]
            except ImportError as exc:
                raise LiveSourceError("NMEA over serial needs pyserial (the live extra)") from exc
            return HeadingSink(settings, serial.Serial(spec.device, spec.baud),
                               attitude_var_rad2)
        raise LiveSourceError(f"{settings.url}: NMEA goes out over udpout:HOST:PORT or a serial "
                              "device")
    link = autopilot_link if settings.url is None else open_link(settings.url)
    if link is None:
        raise LiveSourceError(f"route {settings.route.value} needs an autopilot link or "
                              "--heading-out")
    return HeadingSink(settings, link, attitude_var_rad2)


def yaw_from_quaternion(q: Any) -> float:
    """ZYX yaw (rad) of a body→NED quaternion ``(w, x, y, z)``."""
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


__all__.append("yaw_from_quaternion")

