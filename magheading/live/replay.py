"""Replay: a log streamed as the MAVLink messages an autopilot would send.

:func:`replay` plays a small simulated autopilot on a link: HEARTBEAT (ArduPilot or PX4) once
a second, and for each row of a canonical record (any log :func:`magheading.io.read_log`
reads) the messages that autopilot streams — ``ATTITUDE`` (roll, pitch, yaw and body rates) and
the magnetometer (``SCALED_IMU*`` in whole milligauss for ArduPilot, ``HIGHRES_IMU`` in gauss
for PX4, both *after* the on-board calibration held in its parameters), plus
``GLOBAL_POSITION_INT`` and ``SYSTEM_TIME`` at their own rates — paced at the log's timing
divided by ``speed``.  It answers PARAM_REQUEST_READ and PARAM_SET (a parameter table: the
on-board calibration, route parameters), MAV_CMD_SET_MESSAGE_INTERVAL (acknowledged) and
TIMESYNC requests; as PX4 it also sends TIMESYNC requests and counts the answers.  Streaming
starts once the peer has asked for message rates (the end of its set-up), or after
``wait_peer_s``.

Body rates sent
    The record's heading rate is an interval mean (SPEC §1); the instantaneous Euler rate at a
    row is taken as the mean of the two intervals around it, turned into body rates
    ``p = φ̇ − ψ̇ sin ϑ``, ``q = ϑ̇ cos φ + ψ̇ sin φ cos ϑ``, ``r = −ϑ̇ sin φ + ψ̇ cos φ cos ϑ``.
What was sent
    With ``save`` the messages actually sent (after quantization) are decoded again and turned
    into canonical rows by the same :class:`~.source.Assembler` the live loop uses, with the
    parameters as the peer reads them (float32): the batch ``estimate`` of that record is what
    ``magheading live`` must reproduce.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..record import FlightRecord
from .source import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    Assembler,
    AssemblySettings,
    Autopilot,
    MagMessage,
    calibration_parameter_names,
    calibration_undo_from_parameters,
    mavutil_module,
    open_link,
)

__all__ = ["ReplaySettings", "ReplayResult", "replay", "default_parameters", "float32"]

MAV_TYPE_FIXED_WING = 1
MAV_PARAM_TYPE_REAL32 = 9


def float32(v: float) -> float:
    """``v`` rounded to float32 (as PARAM_VALUE carries it)."""
    return float(np.float32(v))


def default_parameters(autopilot: Autopilot, index: int | None = None) -> dict[str, float]:
    """Parameter table of the simulated autopilot: identity compass calibration and the
    parameters of every heading route set for it."""
    ap = Autopilot(autopilot)
    if ap is Autopilot.ARDUPILOT:
        idx = 1 if index is None else index
        p = {n: 0.0 for n in calibration_parameter_names(ap, idx)}
        s = "" if idx == 1 else str(idx)
        p.update({f"COMPASS_DIA{s}_{a}": 1.0 for a in "XYZ"})
        p[f"COMPASS_SCALE{s}"] = 1.0
        p.update({"EK3_SRC1_YAW": 6.0, "VISO_TYPE": 1.0, "GPS2_TYPE": 14.0})
        return p
    idx = 0 if index is None else index
    p = {n: 0.0 for n in calibration_parameter_names(ap, idx)}
    p.update({f"CAL_MAG{idx}_{a}SCALE": 1.0 for a in "XYZ"})
    p["EKF2_EV_CTRL"] = 8.0
    return p


@dataclass(frozen=True)
class ReplaySettings:
    """How to replay.

    Attributes
    ----------
    url : str
        Link to play the autopilot on (e.g. ``udpout:127.0.0.1:14550`` towards a live loop
        listening with ``udpin``).
    autopilot : Autopilot
        ``ARDUPILOT`` or ``PX4``.
    speed : float
        Time scale (2 = twice real time; ``math.inf`` = as fast as possible).
    mag_message : MagMessage
        ``AUTO``: SCALED_IMU (ArduPilot), HIGHRES_IMU (PX4).
    parameters : dict
        Parameter table overrides (name → value) on top of :func:`default_parameters`; the
        compass calibration among them is applied to the field before sending.
    boot_offset_s : float
        Boot time of the first row, s.
    position_rate_hz, time_rate_hz : float
        Rates of GLOBAL_POSITION_INT and SYSTEM_TIME, Hz of log time.
    wait_peer_s : float
        Longest wait for the peer's rate requests before streaming anyway, s.
    linger_s : float
        Keep answering requests this long after the last row, s.
    heartbeat_s : float
        Interval of HEARTBEAT (and of PX4 TIMESYNC requests), s of wall time.
    assembly : AssemblySettings or None
        Row building for the record of what was sent (default: the live loop's default for
        the magnetometer message).
    system_id : int
    """

    url: str
    autopilot: Autopilot = Autopilot.ARDUPILOT
    speed: float = 1.0
    mag_message: MagMessage = MagMessage.AUTO
    parameters: dict[str, float] = field(default_factory=dict)
    boot_offset_s: float = 20.0
    position_rate_hz: float = 5.0
    time_rate_hz: float = 1.0
    wait_peer_s: float = 5.0
    linger_s: float = 0.0
    heartbeat_s: float = 1.0
    assembly: AssemblySettings | None = None
    system_id: int = 1

    def __post_init__(self) -> None:
        ap = Autopilot(self.autopilot)
        if ap is Autopilot.AUTO:
            raise ValueError("replay plays ardupilot or px4, not auto")
        object.__setattr__(self, "autopilot", ap)
        mm = MagMessage(self.mag_message)
        if mm is MagMessage.AUTO:
            mm = MagMessage.SCALED_IMU if ap is Autopilot.ARDUPILOT else MagMessage.HIGHRES_IMU
        object.__setattr__(self, "mag_message", mm)
        if not self.speed > 0:
            raise ValueError(f"--speed must be > 0, got {self.speed}")
        for name in ("position_rate_hz", "time_rate_hz", "heartbeat_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ReplaySettings.{name} must be > 0")
        if self.wait_peer_s < 0 or self.linger_s < 0:
            raise ValueError("ReplaySettings: wait_peer_s and linger_s must be >= 0")

    @property
    def calibration_index(self) -> int:
        if self.autopilot is Autopilot.ARDUPILOT:
            return self.mag_message.compass_index
        return 0


@dataclass(frozen=True)
class ReplayResult:
    """What a replay did.

    Attributes
    ----------
    sent : dict
        Messages sent per type.
    rows : int
        Magnetometer samples sent.
    record : FlightRecord or None
        Canonical record of what was sent (with ``save``, or ``keep_record``).
    requests : dict
        Requests answered: ``param_read``, ``param_set``, ``set_interval``, ``timesync``,
        ``timesync_answers`` (answers to our PX4 TIMESYNC requests).
    parameters : dict
        Parameter table at the end.
    wall_s : float
    """

    sent: dict[str, int]
    rows: int
    record: FlightRecord | None
    requests: dict[str, int]
    parameters: dict[str, float]
    wall_s: float


def _interval_rates(t: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    d = np.zeros_like(angle_rad)
    if len(t) > 1:
        step = np.diff(t)
        d[1:] = np.diff(np.unwrap(angle_rad)) / np.where(step > 0, step, 1.0)
    return d


def _point_rates(interval: np.ndarray) -> np.ndarray:
    """Instantaneous rate at each row: mean of the interval means around it."""
    out = interval.copy()
    if len(interval) > 1:
        out[1:-1] = 0.5 * (interval[1:-1] + interval[2:])
        out[0] = interval[1]
    return out


def _unix_times(record: FlightRecord) -> np.ndarray:
    d = record.data
    t = record.time_s
    if "time_utc" in d:
        first = datetime.fromisoformat(str(d["time_utc"].iloc[0]).replace("Z", "+00:00"))
        return first.timestamp() + (t - t[0])
    for key in ("start_utc", "date"):
        if key in record.meta:
            s = datetime.fromisoformat(str(record.meta[key]).replace("Z", "+00:00"))
            if s.tzinfo is None:
                s = s.replace(tzinfo=datetime.now().astimezone().tzinfo)
            return s.timestamp() + (t - t[0])
    raise ValueError(f"{record.meta.get('source', 'record')}: no time_utc column or start_utc "
                     "metadata: the replayed autopilot needs a date for SYSTEM_TIME")


def replay(record: FlightRecord | str | Path, settings: ReplaySettings, *,
           save: str | Path | None = None, keep_record: bool = False,
           stop: Callable[[], bool] | None = None,
           on_progress: Callable[[int, int], None] | None = None) -> ReplayResult:
    """Stream a record as an autopilot would (see the module docstring).

    Parameters
    ----------
    record : FlightRecord or path
        The log (any format :func:`magheading.io.read_log` reads).
    settings : ReplaySettings
    save : path, optional
        Write the canonical record of what was sent (``.csv``, ``.parquet``, ``.nc``).
    keep_record : bool
        Return that record without writing it.
    stop : callable, optional
        Polled between messages; True ends the replay early.
    on_progress : callable, optional
        ``on_progress(rows_sent, rows_total)`` about once a second.

    Raises
    ------
    RecordError
        Unreadable log.
    ValueError
        A record without date, position or heading rate.
    """
    if not isinstance(record, FlightRecord):
        from ..io import read_log

        record = read_log(record)
    s = settings
    d = record.data
    n = len(d)
    t_rec = record.time_s
    t_ms = np.round((s.boot_offset_s + t_rec - t_rec[0]) * 1000.0).astype(np.int64)
    pitch = np.radians(record.column("pitch_deg"))
    roll = np.radians(record.column("roll_deg"))
    if "ins_yaw_deg" in d:
        yaw = np.radians(record.column("ins_yaw_deg"))
        yaw_int = _interval_rates(t_rec, yaw)
    else:
        yaw_int = np.radians(record.column("yaw_rate_dps"))
        yaw_int[0] = 0.0
        yaw = np.concatenate([[0.0], np.cumsum(yaw_int[1:] * np.diff(t_rec))])
    if "yaw_rate_dps" in d:
        yaw_int = np.radians(record.column("yaw_rate_dps"))
    psi_dot = _point_rates(np.nan_to_num(yaw_int))
    th_dot = _point_rates(_interval_rates(t_rec, np.nan_to_num(pitch)))
    ph_dot = _point_rates(_interval_rates(t_rec, np.nan_to_num(roll)))
    p_rate = ph_dot - psi_dot * np.sin(pitch)
    q_rate = th_dot * np.cos(roll) + psi_dot * np.sin(roll) * np.cos(pitch)
    r_rate = -th_dot * np.sin(roll) + psi_dot * np.cos(roll) * np.cos(pitch)
    if not all(c in d for c in ("lat_deg", "lon_deg")):
        raise ValueError(f"{record.meta.get('source', 'record')}: no lat_deg/lon_deg: the "
                         "replayed autopilot needs a position")
    lat = np.nan_to_num(record.column("lat_deg"))
    lon = np.nan_to_num(record.column("lon_deg"))
    alt = np.nan_to_num(record.column("alt_m")) if "alt_m" in d else np.zeros(n)
    unix = _unix_times(record)
    raw = record.mag_nT

    params = {k: float32(v) for k, v in default_parameters(s.autopilot,
                                                           s.calibration_index).items()}
    params.update({k: float32(v) for k, v in s.parameters.items()})
    cal_names = calibration_parameter_names(s.autopilot, s.calibration_index)

    def calibration() -> tuple[np.ndarray, np.ndarray]:
        undo = calibration_undo_from_parameters(s.autopilot, params, s.calibration_index)
        return np.linalg.inv(np.eye(3) + undo.A), undo.p_nT

    W, p_cal = calibration()

    mavutil = mavutil_module()
    conn = open_link(s.url, source_system=s.system_id, source_component=1)
    mav = conn.mav
    parser = mavutil.mavlink.MAVLink(None)
    parser.robust_parsing = True
    assembly = s.assembly or AssemblySettings(mag_message=s.mag_message)
    asm: Assembler | None = None
    if save is not None or keep_record:
        asm = Assembler(assembly, calibration_undo_from_parameters(
            s.autopilot, params, s.calibration_index))
    rows_out: list[Any] = []
    sent: dict[str, int] = {}
    req = {"param_read": 0, "param_set": 0, "set_interval": 0, "timesync": 0,
           "timesync_answers": 0}
    autopilot_id = (MAV_AUTOPILOT_ARDUPILOTMEGA if s.autopilot is Autopilot.ARDUPILOT
                    else MAV_AUTOPILOT_PX4)
    wall0 = time.monotonic()
    state = {"next_hb": 0.0, "peer_ready": False, "boot_ms": int(t_ms[0])}

    def boot_ns() -> int:
        return int(state["boot_ms"]) * 1_000_000

    def emit(msg: Any) -> None:
        buf = msg.pack(mav)
        conn.write(buf)
        name = msg.get_type()
        sent[name] = sent.get(name, 0) + 1
        if asm is not None:
            dec = parser.decode(bytearray(buf))
            row = asm.feed(dec)
            if row is not None:
                rows_out.append(row)

    def param_value(name: str) -> None:
        idx = sorted(params).index(name)
        mav.param_value_send(name.encode("ascii"), params[name], MAV_PARAM_TYPE_REAL32,
                             len(params), idx)

    def service() -> None:
        nonlocal W, p_cal
        now = time.monotonic()
        if now >= state["next_hb"]:
            mav.heartbeat_send(MAV_TYPE_FIXED_WING, autopilot_id, 0, 0, 4)
            if s.autopilot is Autopilot.PX4 and state["peer_ready"]:
                mav.timesync_send(0, boot_ns())
            state["next_hb"] = now + s.heartbeat_s
        while True:
            m = conn.recv_msg()
            if m is None:
                return
            typ = m.get_type()
            if typ == "PARAM_REQUEST_READ":
                name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                name = name.rstrip("\x00")
                req["param_read"] += 1
                if name in params:
                    param_value(name)
            elif typ == "PARAM_SET":
                name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                name = name.rstrip("\x00")
                req["param_set"] += 1
                params[name] = float32(m.param_value)
                if name in cal_names:
                    W, p_cal = calibration()
                param_value(name)
            elif typ == "COMMAND_LONG" and m.command == MAV_CMD_SET_MESSAGE_INTERVAL:
                req["set_interval"] += 1
                mav.command_ack_send(MAV_CMD_SET_MESSAGE_INTERVAL, 0)
                state["peer_ready"] = True
            elif typ == "TIMESYNC":
                if m.tc1 == 0:
                    req["timesync"] += 1
                    mav.timesync_send(boot_ns(), m.ts1)
                else:
                    req["timesync_answers"] += 1

    try:
        # set-up phase: heartbeats and answers until the peer asked for its message rates
        end_wait = time.monotonic() + s.wait_peer_s
        while not state["peer_ready"] and time.monotonic() < end_wait:
            if stop is not None and stop():
                break
            service()
            time.sleep(0.01)
        if state["peer_ready"]:
            t_settle = time.monotonic() + 0.2
            while time.monotonic() < t_settle:
                service()
                time.sleep(0.01)
        start_wall = time.monotonic()
        next_pos = next_time = -math.inf
        next_progress = start_wall + 1.0
        quantum = s.mag_message is not MagMessage.HIGHRES_IMU
        for k in range(n):
            if stop is not None and stop():
                break
            due = start_wall + (t_rec[k] - t_rec[0]) / s.speed
            while True:
                service()
                wait = due - time.monotonic()
                if wait <= 0:
                    break
                time.sleep(min(wait, 0.02))
            ms = int(t_ms[k])
            state["boot_ms"] = ms
            tl = t_rec[k] - t_rec[0]
            if tl >= next_time:
                emit(mav.system_time_encode(int(round(unix[k] * 1e6)), ms))
                next_time = tl + 1.0 / s.time_rate_hz
            if tl >= next_pos:
                emit(mav.global_position_int_encode(
                    ms, int(round(lat[k] * 1e7)), int(round(lon[k] * 1e7)),
                    int(round(alt[k] * 1000.0)), int(round(alt[k] * 1000.0)), 0, 0, 0, 65535))
                next_pos = tl + 1.0 / s.position_rate_hz
            if np.isfinite(pitch[k]) and np.isfinite(roll[k]):
                emit(mav.attitude_encode(ms, float(roll[k]), float(pitch[k]),
                                         float(math.atan2(math.sin(yaw[k]), math.cos(yaw[k]))),
                                         float(p_rate[k]), float(q_rate[k]), float(r_rate[k])))
            if np.all(np.isfinite(raw[k])):
                m = W @ (raw[k] - p_cal)
                if quantum:
                    mg = np.clip(np.round(m / 100.0), -32768, 32767).astype(int)
                    emit(getattr(mav, f"{s.mag_message.value.lower()}_encode")(
                        ms, 0, 0, 0, 0, 0, 0, int(mg[0]), int(mg[1]), int(mg[2]), 0))
                else:
                    g = m / 1.0e5
                    emit(mav.highres_imu_encode(ms * 1000, 0.0, 0.0, 0.0, float(p_rate[k]),
                                                float(q_rate[k]), float(r_rate[k]), float(g[0]),
                                                float(g[1]), float(g[2]), 0.0, 0.0, 0.0, 0.0,
                                                0x1C0 | 0x38, 0))
            if on_progress is not None and time.monotonic() >= next_progress:
                on_progress(k + 1, n)
                next_progress = time.monotonic() + 1.0
        end_linger = time.monotonic() + s.linger_s
        while time.monotonic() < end_linger:
            if stop is not None and stop():
                break
            service()
            time.sleep(0.01)
    finally:
        conn.close()
    out_rec: FlightRecord | None = None
    if asm is not None and rows_out:
        from .source import INPUT_COLUMNS

        df = pd.DataFrame([[getattr(r, c) for c in INPUT_COLUMNS] for r in rows_out],
                          columns=list(INPUT_COLUMNS))
        df.insert(0, "time_s", df["time_boot_s"] - df["time_boot_s"].iloc[0])
        origin = float(df["time_boot_s"].iloc[0])
        df = df.drop(columns=["time_boot_s"])
        out_rec = FlightRecord(df, {
            "source": f"replay of {record.meta.get('source', 'record')}",
            "replay_autopilot": s.autopilot.value, "replay_mag_message": s.mag_message.value,
            "time_origin_boot_s": origin, "replay_parameters": params})
        if save is not None:
            from ..record import write_record

            write_record(out_rec, save)
    return ReplayResult(sent, sent.get(s.mag_message.value, 0), out_rec, req, dict(params),
                        time.monotonic() - wall0)
