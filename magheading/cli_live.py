"""Commands ``live`` and ``replay`` (registered by :func:`register`, one line at the end of
``cli.py``).

``magheading live --connect URL --log EST.csv [--route R] [--heading-out URL] ...`` runs the
live loop of :mod:`magheading.live.session` until SIGINT/SIGTERM or ``--idle-exit`` seconds
without input; ``magheading replay LOG --to URL [--speed X]`` plays a log as an autopilot.
Nothing is written to an autopilot without a flag that says so (``--route`` for the heading,
``--push-calibration`` / ``--rollback`` for parameters).  Errors exit 2 with one line.
"""

from __future__ import annotations

import datetime as _dt
import math
import signal
import threading
import time
from pathlib import Path
from typing import Any, NoReturn

import typer

__all__ = ["register", "live_command", "replay_command"]


def _fail(message: str, code: int = 2) -> NoReturn:
    typer.echo("error: " + " ".join(str(message).split()), err=True)
    raise typer.Exit(code)


def _choice(enum_cls: Any, value: str, option: str) -> Any:
    try:
        return enum_cls(value.lower() if value.lower() in {e.value for e in enum_cls}
                        else value)
    except ValueError:
        _fail(f"{option} {value!r}: choose one of {', '.join(e.value for e in enum_cls)}")


def _install_stop() -> threading.Event:
    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(sig, handler)
        except ValueError:  # not the main thread (tests)
            pass
    return stop


def live_command(
    connect: str = typer.Option(None, "--connect", help="Autopilot link: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or /dev/ttyX:BAUD."),
    log: Path = typer.Option(None, "--log", help="Estimate log (CSV, appended; an existing log is resumed)."),
    heading_out: str = typer.Option(None, "--heading-out", help="Where the heading goes (default: the autopilot link); udpout:HOST:PORT or a serial device for nmea."),
    route: str = typer.Option(None, "--route", help="ardupilot-extnav | ardupilot-gps | px4-odometry | nmea (none: no heading out)."),
    idle_exit: float = typer.Option(None, "--idle-exit", help="Stop after S seconds without input."),
    autopilot: str = typer.Option("auto", "--autopilot", help="auto | ardupilot | px4."),
    mag_message: str = typer.Option("auto", "--mag-message", help="auto | SCALED_IMU | SCALED_IMU2 | SCALED_IMU3 | HIGHRES_IMU."),
    mag_index: int = typer.Option(0, "--mag-index", help="PX4 CAL_MAGn index of the HIGHRES_IMU magnetometer."),
    keep_onboard: bool = typer.Option(False, "--keep-onboard-calibration", help="Do not undo the on-board compass calibration."),
    no_rates: bool = typer.Option(False, "--no-request-rates", help="Send no MAV_CMD_SET_MESSAGE_INTERVAL."),
    rate_source: str = typer.Option("gyro", "--rate-source", help="Heading rate from gyro (body rates) or attitude (yaw differences)."),
    heading_rate: float = typer.Option(10.0, "--heading-rate", help="Most heading messages per second."),
    declination_sigma: float = typer.Option(0.0, "--declination-sigma", help="Declination σ (deg) added to the heading variance sent."),
    no_route_check: bool = typer.Option(False, "--no-route-check", help="Send even when the autopilot's parameters do not fit the route."),
    method: str = typer.Option("anchored", "--filter", help="anchored | ekf."),
    field_model: str = typer.Option("auto", "--field-model", help="auto | wmm2025 | igrf14."),
    lat: float = typer.Option(None, "--lat", help="Latitude, deg, when the link gives no position."),
    lon: float = typer.Option(None, "--lon", help="Longitude, deg east."),
    alt: float = typer.Option(None, "--alt", help="Height, m."),
    date: str = typer.Option(None, "--date", help="Date YYYY-MM-DD when the link gives no SYSTEM_TIME."),
    checkpoint: float = typer.Option(10.0, "--checkpoint", help="Seconds between saved states."),
    dashboard: int = typer.Option(None, "--dashboard", help="Serve the read-only dashboard on this port (0: any)."),
    dashboard_host: str = typer.Option("127.0.0.1", "--dashboard-host", help="Address the dashboard binds (default loopback only)."),
    push_calibration: bool = typer.Option(False, "--push-calibration", help="WRITE the estimated compass calibration to the autopilot once converged (read back, rollback file saved first)."),
    push_after: float = typer.Option(60.0, "--push-after", help="Healthy seconds before pushing."),
    rollback_file: Path = typer.Option(None, "--rollback-file", help="Where previous parameter values are saved (default <log>.rollback.param)."),
    rollback: Path = typer.Option(None, "--rollback", help="WRITE the parameters of this file to the autopilot (read back, verified) and exit."),
    print_setup: bool = typer.Option(False, "--print-autopilot-setup", help="Print the parameter checklist of --route and exit."),
    quiet: bool = typer.Option(False, "--quiet", help="No status lines."),
) -> None:
    """Live heading from a MAVLink autopilot (see docs/live.md)."""
    from .estimation.config import FilterConfig, FilterKind
    from .estimation.inputs import SiteOverride
    from .live.calibration import PushSettings
    from .live.loop import LiveLogError, LoopSettings
    from .live.session import LiveSettings, run_live
    from .live.sink import Route, SinkSettings, autopilot_setup_text
    from .live.source import (
        AssemblySettings,
        Autopilot,
        LiveSourceError,
        MagMessage,
        RateSource,
        SourceSettings,
    )

    rt = None if route is None else _choice(Route, route, "--route")
    if print_setup:
        if rt is None:
            _fail("--print-autopilot-setup needs --route")
        typer.echo(autopilot_setup_text(rt))
        return
    if connect is None:
        _fail("--connect URL is required")
    if rollback is not None:
        _rollback(connect, rollback, _choice(Autopilot, autopilot, "--autopilot"))
        return
    if log is None:
        _fail("--log EST.csv is required")
    try:
        when = _dt.date.fromisoformat(date) if date else None
    except ValueError:
        _fail(f"--date {date!r} is not YYYY-MM-DD")
    kind = _choice(FilterKind, method, "--filter")
    mm = MagMessage.AUTO if mag_message.lower() == "auto" else _choice(MagMessage,
                                                                       mag_message.upper(),
                                                                       "--mag-message")
    try:
        src = SourceSettings(connect, autopilot=_choice(Autopilot, autopilot, "--autopilot"),
                             mag_message=mm, mag_index=mag_index, undo_calibration=not keep_onboard,
                             request_rates=not no_rates)
        sink = None if rt is None else SinkSettings(
            rt, url=heading_out, rate_hz=heading_rate, declination_sigma_deg=declination_sigma,
            check_route=not no_route_check)
        if rt is None and heading_out is not None:
            _fail("--heading-out needs --route")
        push = None
        if push_calibration:
            push = PushSettings(rollback_file or log.with_name(log.name + ".rollback.param"),
                                after_healthy_s=push_after)
        settings = LiveSettings(
            src, log, LoopSettings(checkpoint_s=checkpoint, field_model=field_model),
            FilterConfig(kind=kind),
            AssemblySettings(rate_source=_choice(RateSource, rate_source, "--rate-source"),
                             site=SiteOverride(lat, lon, alt, when)),
            sink, push, idle_exit, dashboard, dashboard_host)
    except (ValueError, LiveSourceError) as exc:
        _fail(str(exc))
    stop = _install_stop()
    last = [0.0]

    def on_event(kind: str, msg: str) -> None:
        typer.echo(f"{kind}: {msg}", err=True)

    def on_update(u: Any) -> None:
        now = time.monotonic()
        if quiet or now - last[0] < 10.0:
            return
        last[0] = now
        typer.echo(f"row {u.index}  t {u.time_s:.1f} s  heading {math.degrees(u.heading_true_rad):.2f}"
                   f" deg (mag {math.degrees(u.heading_mag_rad):.2f})  sigma "
                   f"{math.degrees(u.heading_sigma_rad):.3f}  {u.health.reason}", err=True)

    try:
        s = run_live(settings, stop=stop, on_event=on_event, on_update=on_update)
    except (LiveSourceError, LiveLogError, ValueError, OSError) as exc:
        _fail(str(exc))
    typer.echo(f"{s.log_path}: {s.rows} rows ({s.resumed_rows} before this run), autopilot "
               f"{s.autopilot.value}, {s.mag_message.value}, stopped by {s.stopped_by}")
    typer.echo("  source: " + ", ".join(f"{k} {v}" for k, v in s.source_counts.items()))
    if s.sink_counts:
        typer.echo("  heading out: " + ", ".join(f"{k} {v}" for k, v in s.sink_counts.items()))
    for p in s.route_problems:
        typer.echo(f"  route: {p}")
    if s.push is not None:
        typer.echo(f"  calibration push: {'ok' if s.push.ok else 'FAILED'}: {s.push.message} "
                   f"(previous values in {s.push.rollback_path})")


def _rollback(connect: str, path: Path, autopilot: Any) -> None:
    from .live.calibration import push_parameters_now, read_param_file
    from .live.source import Autopilot, LiveSourceError, open_link, wait_autopilot

    try:
        values = read_param_file(path)
        conn = open_link(connect)
    except (ValueError, LiveSourceError) as exc:
        _fail(str(exc))
    try:
        found, sysid, compid = wait_autopilot(conn, 10.0)
        ap = found if autopilot is Autopilot.AUTO else autopilot
        res = push_parameters_now(conn, (sysid, compid), ap, values,
                                  path.with_name(path.name + ".before-rollback"))
    except (ValueError, LiveSourceError) as exc:
        _fail(str(exc))
    finally:
        conn.close()
    typer.echo(f"{path}: {'restored' if res.ok else 'NOT restored'}: {res.message}")
    if not res.ok:
        raise typer.Exit(1)


def replay_command(
    log: str = typer.Argument(..., help="Any readable log (.csv/.parquet, .bin, .ulg, BROAD .mat/.h5)."),
    to: str = typer.Option(..., "--to", help="Link to play the autopilot on, e.g. udpout:127.0.0.1:14550."),
    speed: float = typer.Option(1.0, "--speed", help="Time scale (2 = twice real time)."),
    autopilot: str = typer.Option("ardupilot", "--autopilot", help="ardupilot | px4."),
    mag_message: str = typer.Option("auto", "--mag-message", help="auto | SCALED_IMU | SCALED_IMU2 | SCALED_IMU3 | HIGHRES_IMU."),
    save: Path = typer.Option(None, "--save", help="Write the canonical record of what was sent."),
    param: list[str] = typer.Option([], "--param", help="NAME=VALUE in the simulated autopilot's parameter table (repeatable)."),
    wait_peer: float = typer.Option(5.0, "--wait-peer", help="Longest wait for the peer's set-up, s."),
    linger: float = typer.Option(0.0, "--linger", help="Keep answering requests S seconds after the end."),
) -> None:
    """Stream a log as the MAVLink messages of an autopilot (a small simulated autopilot)."""
    from .live.replay import ReplaySettings, replay
    from .live.source import Autopilot, LiveSourceError, MagMessage
    from .record import RecordError

    params: dict[str, float] = {}
    for p in param:
        name, sep, value = p.partition("=")
        try:
            params[name.strip()] = float(value)
        except ValueError:
            _fail(f"--param {p!r}: use NAME=VALUE with a number")
        if not sep or not name.strip():
            _fail(f"--param {p!r}: use NAME=VALUE")
    mm = MagMessage.AUTO if mag_message.lower() == "auto" else _choice(
        MagMessage, mag_message.upper(), "--mag-message")
    try:
        settings = ReplaySettings(to, autopilot=_choice(Autopilot, autopilot, "--autopilot"),
                                  speed=speed, mag_message=mm, parameters=params,
                                  wait_peer_s=wait_peer, linger_s=linger)
    except (ValueError, LiveSourceError) as exc:
        _fail(str(exc))
    stop = _install_stop()
    try:
        res = replay(log, settings, save=save, stop=stop.is_set)
    except (RecordError, ValueError, LiveSourceError, OSError) as exc:
        _fail(str(exc))
    typer.echo(f"{log} -> {to}: {res.rows} magnetometer samples in {res.wall_s:.1f} s "
               f"({', '.join(f'{k} {v}' for k, v in sorted(res.sent.items()))})")
    typer.echo("  requests answered: " + ", ".join(f"{k} {v}" for k, v in res.requests.items()))
    if save is not None:
        typer.echo(f"  what was sent: {save}")


def register(app: typer.Typer) -> None:
    """Add ``live`` and ``replay`` to the main application."""
    app.command("live")(live_command)
    app.command("replay")(replay_command)
