"""MAVLink in: links, autopilot detection, stream requests, parameters, raw-field rows.

Links
-----
:func:`parse_url` accepts pymavlink connection strings — ``udpin:HOST:PORT`` (listen),
``udpout:HOST:PORT`` (send first), ``tcp:HOST:PORT`` (connect), ``tcpin:HOST:PORT`` (listen)
and a serial device with its baud rate, ``/dev/ttyACM0:115200`` (or ``,115200``) — and refuses
anything else with a message naming the problem.  Links speak MAVLink 2 (ODOMETRY needs it).

Autopilot conventions (SPEC §7a)
--------------------------------
ArduPilot
    ``SCALED_IMU``/``SCALED_IMU2``/``SCALED_IMU3`` (compass 1/2/3) carry the field in body axes,
    **already calibrated** and in whole milligauss (1 mG = 100 nT: the message quantizes to
    100 nT).  The calibration applied on board is ``m = M·((raw + OFS)·SCALE)`` — the offset
    ``COMPASS_OFS*`` is *added* — with the symmetric matrix ``M`` of ``COMPASS_DIA*``/``ODI*``.
    The motor-interference term (``COMPASS_MOT*``) depends on throttle and is not undone.
PX4
    ``HIGHRES_IMU`` carries the field in gauss, body FRD, with ``scale·(raw − offset)``
    applied (``CAL_MAGn_*OFF`` *subtracted*, then the symmetric ``CAL_MAGn_*SCALE/ODIAG``); a
    sample is new when bits 6–8 of ``fields_updated`` are set.

Both are undone through the Poisson equivalent of the on-board parameters
(:func:`magheading.calibration_export.from_ardupilot` / ``from_px4``): the calibration is
``m = (I + A_c)⁻¹ (raw − p_c)``, so ``raw = (I + A_c)·m + p_c`` — the field our model describes.

Rows
----
:class:`Assembler` turns the message stream into canonical input rows (the columns of
:mod:`magheading.record`), one per magnetometer sample, causally: attitude is the latest
``ATTITUDE`` (or ``ATTITUDE_QUATERNION``) not older than ``max_attitude_age_s`` (else NaN:
predict only); the heading rate (SPEC §1: mean over the interval ending at the row) is the
trapezoidal integral of the Euler heading rate ``(q sin γ + r cos γ)/cos ϑ`` of the attitude
messages' body rates (``RateSource.GYRO``) or the difference of the attitude yaw
(``RateSource.ATTITUDE``; also used across gaps longer than ``max_rate_gap_s``); position is the
latest ``GLOBAL_POSITION_INT`` (altitude MSL, not converted to the ellipsoid: a few tens of
metres are irrelevant for the field), moved on only when it changed by more than
``position_step_m`` so that the field model runs a few times per second at most; UTC comes from
``SYSTEM_TIME``.  No row is made before attitude, position and date are known.
"""

from __future__ import annotations

import enum
import math
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, date, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ..estimation.inputs import SiteOverride

__all__ = [
    "Autopilot",
    "LinkKind",
    "LinkSpec",
    "MagMessage",
    "RateSource",
    "SourceSettings",
    "AssemblySettings",
    "CalibrationUndo",
    "InputRow",
    "Assembler",
    "LiveSourceError",
    "parse_url",
    "mavutil_module",
    "open_link",
    "wait_autopilot",
    "request_message_intervals",
    "read_parameters",
    "calibration_parameter_names",
    "calibration_undo_from_parameters",
    "MG_TO_NT",
    "GAUSS_TO_NT",
    "MAG_MESSAGE_IDS",
]

#: nT per milligauss.
MG_TO_NT = 100.0
#: nT per gauss.
GAUSS_TO_NT = 1.0e5
_HIGHRES_MAG_BITS = 0x1C0  # fields_updated bits 6, 7, 8: xmag, ymag, zmag
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_CMD_SET_MESSAGE_INTERVAL = 511


class LiveSourceError(ValueError):
    """A link, autopilot or parameter problem (names the URL, message or parameter)."""


class Autopilot(str, enum.Enum):
    """Autopilot families (``AUTO``: from the HEARTBEAT)."""

    AUTO = "auto"
    ARDUPILOT = "ardupilot"
    PX4 = "px4"


class MagMessage(str, enum.Enum):
    """Magnetometer messages (``AUTO``: SCALED_IMU* for ArduPilot, HIGHRES_IMU for PX4)."""

    AUTO = "auto"
    SCALED_IMU = "SCALED_IMU"
    SCALED_IMU2 = "SCALED_IMU2"
    SCALED_IMU3 = "SCALED_IMU3"
    HIGHRES_IMU = "HIGHRES_IMU"

    @property
    def quantum_nT(self) -> float:
        """Resolution of the message's field, nT (whole mG for SCALED_IMU*, float gauss else)."""
        return MG_TO_NT if self.value.startswith("SCALED_IMU") else 0.0

    @property
    def compass_index(self) -> int:
        """ArduPilot compass (1–3) whose calibration a SCALED_IMU* message carries."""
        return {"SCALED_IMU2": 2, "SCALED_IMU3": 3}.get(self.value, 1)


#: MAVLink message ids (for MAV_CMD_SET_MESSAGE_INTERVAL).
MAG_MESSAGE_IDS: dict[str, int] = {
    "SCALED_IMU": 26, "SCALED_IMU2": 116, "SCALED_IMU3": 129, "HIGHRES_IMU": 105,
    "ATTITUDE": 30, "ATTITUDE_QUATERNION": 31, "GLOBAL_POSITION_INT": 33, "SYSTEM_TIME": 2,
}


class RateSource(str, enum.Enum):
    """Where the heading-rate input comes from."""

    #: Body rates of the attitude messages → Euler heading rate, trapezoidal interval mean.
    GYRO = "gyro"
    #: Differences of the attitude yaw (the autopilot's heading increments).
    ATTITUDE = "attitude"


class LinkKind(str, enum.Enum):
    """Kinds of pymavlink link."""

    UDPIN = "udpin"
    UDPOUT = "udpout"
    TCP = "tcp"
    TCPIN = "tcpin"
    SERIAL = "serial"


@dataclass(frozen=True)
class LinkSpec:
    """A parsed connection string.

    Attributes
    ----------
    kind : LinkKind
    device : str
        The pymavlink device string (``udpin:127.0.0.1:14550``, ``/dev/ttyACM0``).
    host : str or None
    port : int or None
    baud : int
        Serial baud rate (115200 for network links, unused there).
    """

    kind: LinkKind
    device: str
    host: str | None = None
    port: int | None = None
    baud: int = 115200


_NET = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):([^:\s]*):(\d+)$")
_SERIAL = re.compile(r"^((?:/dev/|COM)[^,:\s]+)(?:[,:](\d+))?$")


def parse_url(url: str) -> LinkSpec:
    """Parse a connection string (see the module docstring).

    Raises
    ------
    LiveSourceError
        Unknown scheme, missing or out-of-range port, serial device without a sensible baud.
    """
    text = str(url).strip()
    m = _NET.match(text)
    if m:
        scheme, host, port_s = m.groups()
        port = int(port_s)
        if not 0 < port < 65536:
            raise LiveSourceError(f"{url!r}: port {port} outside 1–65535")
        kind = LinkKind("udpin" if scheme == "udp" else scheme)
        if not host:
            if kind in (LinkKind.UDPOUT, LinkKind.TCP):
                raise LiveSourceError(f"{url!r}: {kind.value} needs a host to send to")
            host = "0.0.0.0"
        return LinkSpec(kind, f"{kind.value}:{host}:{port}", host, port)
    m = _SERIAL.match(text)
    if m:
        dev, baud_s = m.groups()
        baud = int(baud_s) if baud_s else 115200
        if baud < 1200 or baud > 10_000_000:
            raise LiveSourceError(f"{url!r}: baud rate {baud} is not plausible")
        return LinkSpec(LinkKind.SERIAL, dev, baud=baud)
    raise LiveSourceError(
        f"{url!r}: not a connection string; use udpin:HOST:PORT, udpout:HOST:PORT, "
        "tcp:HOST:PORT, tcpin:HOST:PORT or a serial device with baud, e.g. /dev/ttyACM0:115200")


def mavutil_module() -> Any:
    """pymavlink's ``mavutil`` with the ardupilotmega dialect over MAVLink 2.

    Sets ``MAVLINK20`` in the environment (process-wide, as pymavlink selects the wire
    protocol from it).
    """
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "") != "2.0":
        mavutil.set_dialect("ardupilotmega")
    return mavutil


def open_link(url: str | LinkSpec, *, source_system: int = 1,
              source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER) -> Any:
    """Open a pymavlink connection (MAVLink 2, ardupilotmega dialect).

    Raises
    ------
    LiveSourceError
        The URL is malformed, the serial device is missing or the socket cannot be opened.
    """
    spec = url if isinstance(url, LinkSpec) else parse_url(url)
    if spec.kind is LinkKind.SERIAL and not Path(spec.device).exists():
        raise LiveSourceError(f"{spec.device}: no such serial device")
    mavutil = mavutil_module()
    try:
        conn = mavutil.mavlink_connection(spec.device, baud=spec.baud,
                                          source_system=source_system,
                                          source_component=source_component,
                                          dialect="ardupilotmega", autoreconnect=True)
    except OSError as exc:
        raise LiveSourceError(f"{spec.device}: cannot open the link ({exc})") from exc
    except Exception as exc:  # pymavlink raises bare exceptions for bad devices
        raise LiveSourceError(f"{spec.device}: cannot open the link "
                              f"({type(exc).__name__}: {exc})") from exc
    conn.mav.WIRE_PROTOCOL_VERSION = "2.0"
    return conn


# ----------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class SourceSettings:
    """What the live source asks the autopilot for.

    Attributes
    ----------
    url : str
        Connection string of the autopilot link.
    autopilot : Autopilot
        ``AUTO`` detects it from the first autopilot HEARTBEAT.
    mag_message : MagMessage
        Magnetometer message (``AUTO``: SCALED_IMU for ArduPilot, HIGHRES_IMU for PX4).
    mag_index : int
        PX4 ``CAL_MAGn`` index of the magnetometer in HIGHRES_IMU (ArduPilot's compass follows
        the SCALED_IMU message).
    undo_calibration : bool
        Read the compass parameters and undo the on-board calibration (default).  Without it
        the filter estimates the carrier field left over by the on-board calibration.
    request_rates : bool
        Send MAV_CMD_SET_MESSAGE_INTERVAL for the messages used (telemetry rates only; not
        persisted by the autopilot).
    mag_rate_hz, attitude_rate_hz, position_rate_hz, time_rate_hz : float
        Requested rates, Hz.
    heartbeat_timeout_s : float
        Time to wait for the autopilot's HEARTBEAT, s.
    param_timeout_s : float
        Time to wait for one PARAM_VALUE, s (``param_retries`` attempts).
    param_retries : int
    """

    url: str
    autopilot: Autopilot = Autopilot.AUTO
    mag_message: MagMessage = MagMessage.AUTO
    mag_index: int = 0
    undo_calibration: bool = True
    request_rates: bool = True
    mag_rate_hz: float = 10.0
    attitude_rate_hz: float = 50.0
    position_rate_hz: float = 5.0
    time_rate_hz: float = 1.0
    heartbeat_timeout_s: float = 10.0
    param_timeout_s: float = 1.0
    param_retries: int = 3

    def __post_init__(self) -> None:
        parse_url(self.url)
        object.__setattr__(self, "autopilot", Autopilot(self.autopilot))
        object.__setattr__(self, "mag_message", MagMessage(self.mag_message))
        for name in ("mag_rate_hz", "attitude_rate_hz", "position_rate_hz", "time_rate_hz",
                     "heartbeat_timeout_s", "param_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SourceSettings.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.mag_index <= 3:
            raise ValueError(f"SourceSettings.mag_index must be 0–3, got {self.mag_index}")
        if self.param_retries < 1:
            raise ValueError("SourceSettings.param_retries must be >= 1")


@dataclass(frozen=True)
class AssemblySettings:
    """How messages become canonical rows (see the module docstring).

    Attributes
    ----------
    mag_message : MagMessage
        The message that makes a row (not ``AUTO``).
    rate_source : RateSource
    max_attitude_age_s : float
        Attitude older than this at a magnetometer sample → NaN attitude (predict only), s.
    max_rate_gap_s : float
        Longer intervals without attitude messages use the attitude-yaw difference, s.
    position_step_m : float
        Position moves on when it changed by more than this (horizontally or vertically), m.
    axis_map : str or None
        Magnetometer axes → body FRD (:func:`magheading.frames.axis_map_matrix`), applied
        after the on-board calibration is undone.
    site : SiteOverride
        Position and date used when the link gives none (GLOBAL_POSITION_INT / SYSTEM_TIME);
        a given value overrides the link.
    """

    mag_message: MagMessage = MagMessage.SCALED_IMU
    rate_source: RateSource = RateSource.GYRO
    max_attitude_age_s: float = 0.2
    max_rate_gap_s: float = 0.5
    position_step_m: float = 30.0
    axis_map: str | None = None
    site: SiteOverride = field(default_factory=SiteOverride)

    def __post_init__(self) -> None:
        mm = MagMessage(self.mag_message)
        if mm is MagMessage.AUTO:
            raise ValueError("AssemblySettings.mag_message must name a message (not auto)")
        object.__setattr__(self, "mag_message", mm)
        object.__setattr__(self, "rate_source", RateSource(self.rate_source))
        for name in ("max_attitude_age_s", "max_rate_gap_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"AssemblySettings.{name} must be > 0")
        if not self.position_step_m >= 0:
            raise ValueError("AssemblySettings.position_step_m must be >= 0")


@dataclass(frozen=True)
class CalibrationUndo:
    """The on-board calibration in Poisson form: ``raw = (I + A)·m + p``.

    Attributes
    ----------
    A : ndarray (3, 3)
    p_nT : ndarray (3,)
        nT.
    parameters : dict
        The parameters it came from (name → value as read).
    autopilot : Autopilot
    """

    A: np.ndarray
    p_nT: np.ndarray
    parameters: dict[str, float] = field(default_factory=dict)
    autopilot: Autopilot = Autopilot.ARDUPILOT

    @classmethod
    def identity(cls) -> CalibrationUndo:
        return cls(np.zeros((3, 3)), np.zeros(3))

    def raw(self, m_nT: np.ndarray) -> np.ndarray:
        """Raw field from the calibrated one (3,) or (N, 3), nT."""
        m = np.asarray(m_nT, float)
        return m @ (np.eye(3) + self.A).T + self.p_nT

    def to_dict(self) -> dict[str, Any]:
        return {"A": self.A.tolist(), "p_nT": self.p_nT.tolist(),
                "parameters": dict(self.parameters), "autopilot": self.autopilot.value}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CalibrationUndo:
        return cls(np.asarray(d["A"], float), np.asarray(d["p_nT"], float),
                   {str(k): float(v) for k, v in d.get("parameters", {}).items()},
                   Autopilot(d.get("autopilot", "ardupilot")))


def calibration_parameter_names(autopilot: Autopilot, index: int) -> list[str]:
    """Names of the compass calibration parameters.

    ``index``: ArduPilot compass 1–3, PX4 ``CAL_MAGn`` 0–3.
    """
    if autopilot is Autopilot.ARDUPILOT:
        if index not in (1, 2, 3):
            raise ValueError(f"ArduPilot compass index must be 1, 2 or 3, got {index}")
        s = "" if index == 1 else str(index)
        return ([f"COMPASS_OFS{s}_{a}" for a in "XYZ"] + [f"COMPASS_DIA{s}_{a}" for a in "XYZ"]
                + [f"COMPASS_ODI{s}_{a}" for a in "XYZ"] + [f"COMPASS_SCALE{s}"])
    if autopilot is Autopilot.PX4:
        if not 0 <= index <= 3:
            raise ValueError(f"PX4 magnetometer index must be 0–3, got {index}")
        return ([f"CAL_MAG{index}_{a}OFF" for a in "XYZ"]
                + [f"CAL_MAG{index}_{a}SCALE" for a in "XYZ"]
                + [f"CAL_MAG{index}_{a}ODIAG" for a in "XYZ"])
    raise ValueError("the autopilot must be known (ardupilot or px4)")


def calibration_undo_from_parameters(autopilot: Autopilot, params: dict[str, float],
                                     index: int) -> CalibrationUndo:
    """:class:`CalibrationUndo` from the parameters read (missing matrix entries: identity).

    Raises
    ------
    LiveSourceError
        The offsets are missing or the matrix is singular.
    """
    from ..calibration_export import from_ardupilot, from_px4

    try:
        if autopilot is Autopilot.ARDUPILOT:
            A, p = from_ardupilot(params, compass_index=index)
        else:
            A, p = from_px4(params, mag_index=index)
    except KeyError as exc:
        raise LiveSourceError(f"cannot undo the on-board calibration: {exc.args[0]}") from exc
    except np.linalg.LinAlgError as exc:
        raise LiveSourceError(f"on-board compass matrix is singular: {params}") from exc
    return CalibrationUndo(np.asarray(A, float), np.asarray(p, float), dict(params), autopilot)


# ----------------------------------------------------------------------------- link helpers
def wait_autopilot(conn: Any, timeout_s: float,
                   clock: Callable[[], float] = time.monotonic) -> tuple[Autopilot, int, int]:
    """Wait for an autopilot HEARTBEAT; returns ``(autopilot, system id, component id)``.

    Ground stations and companions (autopilot field INVALID, type GCS) are skipped.

    Raises
    ------
    LiveSourceError
        None within ``timeout_s`` or an autopilot that is neither ArduPilot nor PX4.
    """
    end = clock() + timeout_s
    while clock() < end:
        msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=min(0.5, timeout_s))
        if msg is None:
            continue
        if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type == MAV_TYPE_GCS:
            continue
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
            return Autopilot.ARDUPILOT, sysid, compid
        if msg.autopilot == MAV_AUTOPILOT_PX4:
            return Autopilot.PX4, sysid, compid
        raise LiveSourceError(f"HEARTBEAT from system {sysid} names autopilot {msg.autopilot}: "
                              "neither ArduPilot (3) nor PX4 (12); pass --autopilot")
    raise LiveSourceError(f"no autopilot HEARTBEAT within {timeout_s:g} s")


def request_message_intervals(conn: Any, target: tuple[int, int], rates_hz: dict[str, float],
                              ack_timeout_s: float = 0.5) -> dict[str, int | None]:
    """Send MAV_CMD_SET_MESSAGE_INTERVAL for each message; returns the COMMAND_ACK results
    (None when no acknowledgement came within ``ack_timeout_s``)."""
    out: dict[str, int | None] = {}
    for name, hz in rates_hz.items():
        mid = MAG_MESSAGE_IDS[name]
        conn.mav.command_long_send(target[0], target[1], MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                   float(mid), float(round(1e6 / hz)), 0, 0, 0, 0, 0)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=ack_timeout_s)
        out[name] = None if ack is None or ack.command != MAV_CMD_SET_MESSAGE_INTERVAL \
            else int(ack.result)
    return out


def _param_id(msg: Any) -> str:
    pid = msg.param_id
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "replace")
    return str(pid).rstrip("\x00")


def read_parameters(conn: Any, target: tuple[int, int], names: list[str], *,
                    timeout_s: float = 1.0, retries: int = 3,
                    clock: Callable[[], float] = time.monotonic) -> dict[str, float]:
    """Read parameters with PARAM_REQUEST_READ; returns the ones that answered.

    All missing names are requested at once, then answers are collected for ``timeout_s``;
    ``retries`` rounds.  Other messages arriving meanwhile are dropped (this runs before
    streaming starts).
    """
    found: dict[str, float] = {}
    wanted = set(names)
    for _ in range(retries):
        for name in names:
            if name not in found:
                conn.mav.param_request_read_send(target[0], target[1], name.encode("ascii"), -1)
        end = clock() + timeout_s
        while clock() < end and len(found) < len(wanted):
            msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
            if msg is not None and _param_id(msg) in wanted:
                found[_param_id(msg)] = float(msg.param_value)
        if len(found) == len(wanted):
            break
    return found


# ----------------------------------------------------------------------------- rows
@dataclass(frozen=True, slots=True)
class InputRow:
    """One canonical input row (record columns; angles in degrees as the record has them).

    ``time_boot_s`` is the autopilot's boot time of the magnetometer sample, s.  ``receipt_s``
    is the local monotonic time the sample arrived (for staleness checks; not logged).
    """

    time_boot_s: float
    mag_x_nT: float
    mag_y_nT: float
    mag_z_nT: float
    pitch_deg: float
    roll_deg: float
    yaw_rate_dps: float
    ins_yaw_deg: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    time_utc: str
    receipt_s: float = 0.0


#: Input columns of the estimate log, in order (``time_utc`` last: text).
INPUT_COLUMNS: tuple[str, ...] = (
    "time_boot_s", "mag_x_nT", "mag_y_nT", "mag_z_nT", "pitch_deg", "roll_deg", "yaw_rate_dps",
    "ins_yaw_deg", "lat_deg", "lon_deg", "alt_m", "time_utc")
__all__.append("INPUT_COLUMNS")


def _euler_yaw_rate(p: float, q: float, r: float, pitch: float, roll: float) -> float:
    return (q * math.sin(roll) + r * math.cos(roll)) / math.cos(pitch)


def _wrap_pi(a: float) -> float:
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if w == -math.pi else w


def _quat_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX Euler (yaw, pitch, roll) of a body→NED quaternion (w, x, y, z), rad."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return yaw, pitch, roll


_EARTH_M_PER_DEG = 111_195.0


class Assembler:
    """Message stream → canonical rows, one per magnetometer sample (causal).

    Parameters
    ----------
    settings : AssemblySettings
    undo : CalibrationUndo, optional
        On-board calibration to undo (None: fields used as received).
    previous : dict, optional
        ``{"time_boot_s", "ins_yaw_deg"}`` of the last row logged before a restart: the first
        new row's heading rate is then the attitude-yaw difference across the gap.
    clock : callable
        Local monotonic clock for receipt times.

    Attributes
    ----------
    counts : dict
        ``rows``, ``dropped_waiting`` (magnetometer samples before attitude, position and date
        were known), ``dropped_time`` (non-increasing stamps), ``stale_attitude``,
        ``yaw_from_attitude`` (rows whose rate came from the yaw difference), ``mag_blanked``.
    """

    def __init__(self, settings: AssemblySettings, undo: CalibrationUndo | None = None,
                 previous: dict[str, float] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        from ..frames import axis_map_matrix

        self.settings = settings
        self.undo = undo
        self._clock = clock
        self._axis = None if settings.axis_map is None else axis_map_matrix(settings.axis_map)
        self._att: tuple[float, float, float, float, float] | None = None  # t, yaw, pitch, roll, e
        self._int = 0.0  # integral of the Euler heading rate up to the last attitude, rad
        self._int_valid = False
        self._last_att_gap = 0.0
        self._prev_t: float | None = None
        self._prev_yaw_deg: float | None = None
        self._prev_int: float | None = None
        if previous is not None:
            self._prev_t = float(previous["time_boot_s"])
            self._prev_yaw_deg = float(previous["ins_yaw_deg"])
        site = settings.site
        self._pos: tuple[float, float, float] | None = None
        if site.lat_deg is not None and site.lon_deg is not None:
            self._pos = (float(site.lat_deg), float(site.lon_deg),
                         float(site.alt_m) if site.alt_m is not None else 0.0)
        self._unix_minus_boot: float | None = None
        self._blank_until = -math.inf
        self.counts = {"rows": 0, "dropped_waiting": 0, "dropped_time": 0, "stale_attitude": 0,
                       "yaw_from_attitude": 0, "mag_blanked": 0}
        self._mag_type = settings.mag_message.value

    # ------------------------------------------------------------------ control
    def set_undo(self, undo: CalibrationUndo | None) -> None:
        """Use another on-board calibration from now on (after a calibration push)."""
        self.undo = undo

    def blank_magnetometer(self, until_boot_s: float) -> None:
        """Rows up to this boot time get NaN fields (predict only), e.g. while parameters
        change on board."""
        self._blank_until = float(until_boot_s)

    @property
    def ready(self) -> bool:
        return self._att is not None and self._pos is not None and self._date_known

    @property
    def _date_known(self) -> bool:
        return self._unix_minus_boot is not None or self.settings.site.date is not None

    def utc_iso(self, t_boot_s: float) -> str:
        """ISO 8601 UTC of a boot time (the site date at midnight without SYSTEM_TIME)."""
        if self._unix_minus_boot is not None:
            dt = datetime.fromtimestamp(t_boot_s + self._unix_minus_boot, tz=UTC)
            return dt.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
        d = self.settings.site.date
        assert isinstance(d, date)
        return f"{d.isoformat()}T00:00:00.000000Z"

    # ------------------------------------------------------------------ feeding
    def feed(self, msg: Any) -> InputRow | None:
        """Take one message; returns a row when it was a new magnetometer sample."""
        typ = msg.get_type()
        if typ == "ATTITUDE":
            self._attitude(msg.time_boot_ms * 1e-3, msg.yaw, msg.pitch, msg.roll,
                           msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        elif typ == "ATTITUDE_QUATERNION":
            yaw, pitch, roll = _quat_to_euler(msg.q1, msg.q2, msg.q3, msg.q4)
            self._attitude(msg.time_boot_ms * 1e-3, yaw, pitch, roll,
                           msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        elif typ == "GLOBAL_POSITION_INT":
            self._position(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
        elif typ == "SYSTEM_TIME":
            if msg.time_unix_usec > 0 and self.settings.site.date is None:
                self._unix_minus_boot = msg.time_unix_usec * 1e-6 - msg.time_boot_ms * 1e-3
        elif typ == self._mag_type:
            if typ == "HIGHRES_IMU":
                if not (int(msg.fields_updated) & _HIGHRES_MAG_BITS):
                    return None
                m = np.array([msg.xmag, msg.ymag, msg.zmag], float) * GAUSS_TO_NT
                t = msg.time_usec * 1e-6
            else:
                m = np.array([msg.xmag, msg.ymag, msg.zmag], float) * MG_TO_NT
                t = msg.time_boot_ms * 1e-3
            return self._mag(t, m)
        return None

    def _attitude(self, t: float, yaw: float, pitch: float, roll: float, p: float, q: float,
                  r: float) -> None:
        e = _euler_yaw_rate(p, q, r, pitch, roll)
        if self._att is not None and t > self._att[0]:
            gap = t - self._att[0]
            self._int += 0.5 * (self._att[4] + e) * gap
            self._last_att_gap = gap
        elif self._att is not None and t <= self._att[0]:
            return  # an old or repeated attitude message
        self._att = (t, yaw, pitch, roll, e)
        self._int_valid = True

    def _position(self, lat: float, lon: float, alt: float) -> None:
        site = self.settings.site
        if site.lat_deg is not None and site.lon_deg is not None:
            return
        if self._pos is not None:
            la, lo, al = self._pos
            dn = (lat - la) * _EARTH_M_PER_DEG
            de = (lon - lo) * _EARTH_M_PER_DEG * math.cos(math.radians(la))
            if math.hypot(dn, de) <= self.settings.position_step_m and \
                    abs(alt - al) <= self.settings.position_step_m:
                return
        self._pos = (lat, lon, alt if site.alt_m is None else float(site.alt_m))

    def _integral_at(self, t: float) -> float:
        assert self._att is not None
        return self._int + self._att[4] * (t - self._att[0])

    def _mag(self, t: float, m_nT: np.ndarray) -> InputRow | None:
        if self._prev_t is not None and not t > self._prev_t:
            self.counts["dropped_time"] += 1
            return None
        if not self.ready:
            self.counts["dropped_waiting"] += 1
            return None
        assert self._att is not None and self._pos is not None
        ta, yaw, pitch, roll, _ = self._att
        raw = self.undo.raw(m_nT) if self.undo is not None else m_nT
        if self._axis is not None:
            raw = self._axis @ raw
        if t <= self._blank_until:
            raw = np.full(3, np.nan)
            self.counts["mag_blanked"] += 1
        stale = abs(t - ta) > self.settings.max_attitude_age_s
        yaw_deg = math.degrees(yaw) % 360.0
        integral = self._integral_at(t)
        if self._prev_t is None:
            rate = 0.0
        else:
            dt = t - self._prev_t
            use_yaw = (self.settings.rate_source is RateSource.ATTITUDE or self._prev_int is None
                       or dt > self.settings.max_rate_gap_s
                       or self._last_att_gap > self.settings.max_rate_gap_s)
            if use_yaw:
                assert self._prev_yaw_deg is not None
                rate = _wrap_pi(math.radians(yaw_deg - self._prev_yaw_deg)) / dt
                if self.settings.rate_source is RateSource.GYRO:
                    self.counts["yaw_from_attitude"] += 1
            else:
                assert self._prev_int is not None
                rate = (integral - self._prev_int) / dt
        if stale:
            self.counts["stale_attitude"] += 1
        self._prev_t, self._prev_yaw_deg, self._prev_int = t, yaw_deg, integral
        self._last_att_gap = 0.0
        self.counts["rows"] += 1
        lat, lon, alt = self._pos
        return InputRow(
            t, float(raw[0]), float(raw[1]), float(raw[2]),
            math.nan if stale else math.degrees(pitch), math.nan if stale else math.degrees(roll),
            math.degrees(rate), yaw_deg, lat, lon, alt, self.utc_iso(t), self._clock())
