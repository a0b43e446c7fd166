"""One live session: link → rows → engine → log, heading out, dashboard, calibration push.

:func:`run_live` is what ``magheading live`` runs.  Set-up: open the link, wait for the
autopilot's HEARTBEAT (ArduPilot or PX4), read the compass calibration and the route's
parameters, close the route when they do not fit it, request the message rates, open (or
resume) the estimate log.  Then, until ``stop`` is set or no message came for ``idle_exit_s``:
every magnetometer sample becomes one log row; healthy fresh updates go out on the route;
TIMESYNC requests are answered on the PX4 route; a HEARTBEAT (companion) goes out each second.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..estimation.config import FilterConfig
from ..estimation.layout import INDUCED, PERMANENT
from .calibration import (
    CalibrationPusher,
    PushPhase,
    PushResult,
    PushSettings,
    calibration_parameters,
)
from .loop import LiveEstimator, LiveUpdate, LoopSettings
from .sink import (
    BootClock,
    HeadingSink,
    Route,
    SinkSettings,
    check_route,
    open_sink,
    route_parameter_names,
)
from .source import (
    MAV_AUTOPILOT_INVALID,
    MAV_TYPE_ONBOARD_CONTROLLER,
    Assembler,
    AssemblySettings,
    Autopilot,
    CalibrationUndo,
    LiveSourceError,
    MagMessage,
    SourceSettings,
    calibration_parameter_names,
    calibration_undo_from_parameters,
    open_link,
    read_parameters,
    request_message_intervals,
    wait_autopilot,
)

__all__ = ["LiveSettings", "LiveSummary", "live_filter_config", "run_live"]


def live_filter_config(base: FilterConfig, mag_message: MagMessage) -> FilterConfig:
    """``base`` with the magnetometer message's quantization added to the fluxgate noise.

    SCALED_IMU* carry whole milligauss (100 nT steps: σ = 100/√12 ≈ 29 nT per axis), far more
    than a fluxgate's noise; the filter is told so: ``mag_noise = √(base² + q²/12)``.
    """
    q = MagMessage(mag_message).quantum_nT
    if q <= 0:
        return base
    return replace(base, mag_noise_nT=math.hypot(base.mag_noise_nT, q / math.sqrt(12.0)))


@dataclass(frozen=True)
class LiveSettings:
    """Everything ``magheading live`` takes.

    Attributes
    ----------
    source : SourceSettings
    log_path : Path
    loop : LoopSettings
    config : FilterConfig
        Base tuning (the magnetometer message's quantization is added, see
        :func:`live_filter_config`).
    assembly : AssemblySettings
        Row building (its ``mag_message`` is replaced by the one in use).
    sink : SinkSettings or None
        Heading out (None: nothing is sent).
    push : PushSettings or None
        Calibration out (None: never).
    idle_exit_s : float or None
        Stop after this long without any message from the autopilot, s.
    dashboard_port : int or None
        Serve the dashboard on this port (0: any free port).
    dashboard_host : str
    """

    source: SourceSettings
    log_path: Path
    loop: LoopSettings = field(default_factory=LoopSettings)
    config: FilterConfig = field(default_factory=FilterConfig)
    assembly: AssemblySettings = field(default_factory=AssemblySettings)
    sink: SinkSettings | None = None
    push: PushSettings | None = None
    idle_exit_s: float | None = None
    dashboard_port: int | None = None
    dashboard_host: str = "127.0.0.1"

    def __post_init__(self) -> None:
        object.__setattr__(self, "log_path", Path(self.log_path))
        if self.idle_exit_s is not None and not self.idle_exit_s > 0:
            raise ValueError("--idle-exit must be > 0 seconds")
        if self.dashboard_port is not None and not 0 <= self.dashboard_port < 65536:
            raise ValueError(f"--dashboard port {self.dashboard_port} outside 0–65535")


@dataclass(frozen=True)
class LiveSummary:
    """What a session did (counts for the CLI to print)."""

    autopilot: Autopilot
    mag_message: MagMessage
    rows: int
    resumed_rows: int
    source_counts: dict[str, int]
    sink_counts: dict[str, int]
    route_problems: list[str]
    interval_acks: dict[str, int | None]
    push: PushResult | None
    stopped_by: str
    dashboard_url: str | None
    log_path: Path


def _param_id(msg: Any) -> str:
    pid = msg.param_id
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "replace")
    return str(pid).rstrip("\x00")


def run_live(settings: LiveSettings, *, stop: threading.Event | None = None,
             on_event: Callable[[str, str], None] | None = None,
             on_update: Callable[[LiveUpdate], None] | None = None,
             clock: Callable[[], float] = time.monotonic) -> LiveSummary:
    """Run a live session until ``stop`` is set or the link stays idle (see the module
    docstring).

    Parameters
    ----------
    settings : LiveSettings
    stop : threading.Event, optional
        Set it (e.g. from a SIGINT/SIGTERM handler) to end the session cleanly.
    on_event : callable, optional
        ``on_event(kind, message)`` for notes (set-up, route, push, resume).
    on_update : callable, optional
        Called with each :class:`~.loop.LiveUpdate`.

    Raises
    ------
    LiveSourceError
        No autopilot, unreadable calibration, a route that needs a link it does not have.
    LiveLogError
        The log cannot be resumed with these settings.
    """
    note = on_event or (lambda kind, msg: None)
    stop = stop or threading.Event()
    src = settings.source
    conn = open_link(src.url)
    try:
        sock = getattr(conn, "port", None)
        if isinstance(sock, socket.socket):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    except OSError:
        pass
    sink: HeadingSink | None = None
    dash: Any = None
    est: LiveEstimator | None = None
    try:
        found, sysid, compid = wait_autopilot(conn, src.heartbeat_timeout_s, clock)
        autopilot = found if src.autopilot is Autopilot.AUTO else src.autopilot
        target = (sysid, compid)
        note("setup", f"autopilot {autopilot.value} (system {sysid}, component {compid})")
        mag_msg = src.mag_message
        if mag_msg is MagMessage.AUTO:
            mag_msg = MagMessage.SCALED_IMU if autopilot is Autopilot.ARDUPILOT \
                else MagMessage.HIGHRES_IMU
        cal_index = mag_msg.compass_index if autopilot is Autopilot.ARDUPILOT else src.mag_index
        names: list[str] = []
        if src.undo_calibration or settings.push is not None:
            names += calibration_parameter_names(autopilot, cal_index)
        if settings.sink is not None and settings.sink.route.is_mavlink:
            names += route_parameter_names(settings.sink.route)
        params = read_parameters(conn, target, names, timeout_s=src.param_timeout_s,
                                 retries=src.param_retries, clock=clock) if names else {}
        undo: CalibrationUndo | None = None
        if src.undo_calibration:
            try:
                undo = calibration_undo_from_parameters(autopilot, params, cal_index)
            except LiveSourceError as exc:
                raise LiveSourceError(f"{exc}; pass --keep-onboard-calibration to estimate on "
                                      "top of it") from exc
            note("setup", f"on-board calibration undone: p = {undo.p_nT.round(1).tolist()} nT")
        route_problems: list[str] = []
        if settings.sink is not None:
            route_problems = check_route(settings.sink.route, params)
            expected = {Route.ARDUPILOT_EXTNAV: Autopilot.ARDUPILOT,
                        Route.ARDUPILOT_GPS: Autopilot.ARDUPILOT,
                        Route.PX4_ODOMETRY: Autopilot.PX4}.get(settings.sink.route)
            if expected is not None and expected is not autopilot:
                route_problems.insert(0, f"route {settings.sink.route.value} is for "
                                         f"{expected.value}, the autopilot is {autopilot.value}")
        acks: dict[str, int | None] = {}
        if src.request_rates:
            acks = request_message_intervals(conn, target, {
                mag_msg.value: src.mag_rate_hz, "ATTITUDE": src.attitude_rate_hz,
                "GLOBAL_POSITION_INT": src.position_rate_hz, "SYSTEM_TIME": src.time_rate_hz})
        config = live_filter_config(settings.config, mag_msg)
        est = LiveEstimator(settings.log_path, config, settings.loop, meta={
            "autopilot": autopilot.value, "mag_message": mag_msg.value, "url": src.url,
            "calibration_undone": undo is not None,
            "onboard_calibration": None if undo is None else undo.to_dict()}, on_event=note)
        asm = Assembler(replace(settings.assembly, mag_message=mag_msg), undo,
                        previous=est.previous_row(), clock=clock)
        boot = BootClock(clock)
        if settings.sink is not None:
            sink = open_sink(settings.sink, conn, attitude_var_rad2=float(config.att_var[0]))
            if route_problems and settings.sink.check_route:
                sink.block("; ".join(route_problems))
                note("route", f"heading out closed: {sink.blocked_reason}")
        if settings.dashboard_port is not None:
            from .dashboard import Dashboard

            dash = Dashboard(settings.dashboard_port, settings.dashboard_host)
            dash.start()
            note("dashboard", f"dashboard at {dash.url}")
        pusher: CalibrationPusher | None = None
        if settings.push is not None:
            pusher = CalibrationPusher(conn, target, autopilot, cal_index, settings.push, clock)
        healthy_since: float | None = None
        last_rx = clock()
        next_hb = 0.0
        stopped_by = "stop"
        while not stop.is_set():
            now = clock()
            if now >= next_hb:
                conn.mav.heartbeat_send(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, 4)
                next_hb = now + 1.0
            if pusher is not None:
                pusher.tick()
            msg = conn.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                if settings.idle_exit_s is not None and clock() - last_rx > settings.idle_exit_s:
                    stopped_by = "idle"
                    break
                continue
            if msg.get_srcSystem() != sysid:
                continue
            last_rx = clock()
            typ = msg.get_type()
            if typ == "TIMESYNC":
                if msg.tc1 == 0 and sink is not None and \
                        settings.sink is not None and settings.sink.route is Route.PX4_ODOMETRY:
                    conn.mav.timesync_send(int(boot.now_s() * 1e9), msg.ts1)
                continue
            if typ == "PARAM_VALUE":
                if pusher is not None:
                    pusher.on_param_value(_param_id(msg), float(msg.param_value))
                    if pusher.phase in (PushPhase.DONE, PushPhase.FAILED) and \
                            pusher.result is not None and not pusher.applied:
                        asm.set_undo(pusher.undo_after() if src.undo_calibration else None)
                        pusher.applied = True
                        note("push", pusher.result.message)
                continue
            row = asm.feed(msg)
            if row is None:
                continue
            upd = est.process(row)
            boot.observe(row.time_boot_s, row.receipt_s)
            if sink is not None:
                sink.offer(upd)
            if dash is not None:
                dash.update(upd, sink)
            if on_update is not None:
                on_update(upd)
            if pusher is not None and settings.push is not None:
                if pusher.active:
                    asm.blank_magnetometer(row.time_boot_s + settings.push.blank_s)
                elif pusher.phase is PushPhase.IDLE:
                    healthy_since = _push_due(pusher, settings.push, upd, healthy_since, params,
                                              asm, note)
        if pusher is not None and pusher.active:  # finish (or roll back) a push under way
            end = clock() + 3.0 * pusher.settings.retries * pusher.settings.timeout_s + 1.0
            while pusher.active and clock() < end:
                m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.05)
                if m is not None and m.get_srcSystem() == sysid:
                    pusher.on_param_value(_param_id(m), float(m.param_value))
                pusher.tick()
            if pusher.result is not None:
                note("push", pusher.result.message)
        summary = LiveSummary(
            autopilot, mag_msg, est.rows, est.resumed_rows, dict(asm.counts),
            {} if sink is None else dict(sink.counts), route_problems, acks,
            None if pusher is None else pusher.result, stopped_by,
            None if dash is None else dash.url, settings.log_path)
        return summary
    finally:
        if est is not None:
            est.close()
        if sink is not None and sink.link is not conn:
            sink.close()
        if dash is not None:
            dash.stop()
        conn.close()


def _push_due(pusher: CalibrationPusher, ps: PushSettings, upd: LiveUpdate,
              healthy_since: float | None, params: dict[str, float], asm: Assembler,
              note: Callable[[str, str], None]) -> float | None:
    """Start the push when the estimate has been healthy long enough and converged."""
    if not upd.health.ok or upd.warmup:
        return None
    since = upd.time_s if healthy_since is None else healthy_since
    s = upd.sigma
    if (upd.time_s - since >= ps.after_healthy_s and float(s[INDUCED].max()) <= ps.max_induced_sigma
            and float(s[PERMANENT].max()) <= ps.max_permanent_sigma_nT):
        new = calibration_parameters(pusher.autopilot, pusher.index, upd.x)
        try:
            pusher.start(new, params)
        except ValueError as exc:
            pusher.phase = PushPhase.FAILED
            note("push", f"not pushed: {exc}")
            return since
        asm.blank_magnetometer(upd.row.time_boot_s + ps.blank_s)
        note("push", f"pushing {len(new)} compass parameters (rollback file {ps.rollback_path})")
    return since
