"""Live loop speed and memory: a 2-hour flight streamed through the whole live path.

Each magnetometer sample goes the way it goes in ``magheading live``: MAVLink bytes (ATTITUDE,
SCALED_IMU, GLOBAL_POSITION_INT at 5 Hz, SYSTEM_TIME at 1 Hz, encoded beforehand as an
ArduPilot would send them) → pymavlink parser → :class:`magheading.live.source.Assembler` →
:class:`magheading.live.loop.LiveEstimator` (engine step, health, log row written and flushed,
checkpoints) → the ExternalNav heading sink (messages encoded into a null link).  No sockets:
the numbers are the processing cost on one core, the link's own delay excluded.

Reported: ``live_max_rate_hz`` (samples per second of CPU time over the whole flight, field
model calls and the anchored filter's start-window fit included), ``live_latency_ms_p50`` /
``p99`` / ``max`` (wall time from the first byte of a sample's messages to its heading out),
``live_rss_growth_mb`` (resident memory at the end minus after the first 15 minutes).

With ``--merge`` the lines of another benchmark are read from standard input and echoed, and
the last line printed is their JSON merged with this one's (``make bench`` uses it).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from magheading.estimation.config import FilterConfig
from magheading.frames import body_field
from magheading.live.loop import LiveEstimator, LoopSettings
from magheading.live.session import live_filter_config
from magheading.live.sink import HeadingSink, Route, SinkSettings
from magheading.live.source import Assembler, AssemblySettings, MagMessage, mavutil_module


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def flight_messages(minutes: float, rate_hz: float, seed: int = 1) -> list[tuple[bool, bytes]]:
    """Encoded messages of a synthetic S-turn flight; ``(ends_a_sample, bytes)`` each."""
    mavutil = mavutil_module()
    mav = mavutil.mavlink.MAVLink(io.BytesIO(), srcSystem=1, srcComponent=1)
    rng = np.random.default_rng(seed)
    n = int(minutes * 60 * rate_hz)
    t = np.arange(n) / rate_hz
    roll = np.radians(30.0) * np.sin(2 * np.pi * t / 60.0)
    pitch = np.radians(5.0) * np.sin(2 * np.pi * t / 23.0)
    rate = 9.81 * np.tan(roll) / 60.0
    psi = np.cumsum(rate) / rate_hz
    A = rng.normal(0, 0.03, (3, 3))
    p = rng.normal(0, 2000.0, 3)
    H = body_field(psi, pitch, roll, 52000.0, np.radians(65.0))
    mag = H @ (np.eye(3) + A).T + p + rng.normal(0, 10.0, (n, 3))
    lat = 52.0 + t * 60.0 / 111_195.0
    lon = np.full(n, 13.0)
    unix0 = 1_780_000_000.0
    out: list[tuple[bool, bytes]] = []
    for k in range(n):
        ms = int(round(20_000 + t[k] * 1000))
        if k % int(rate_hz) == 0:
            out.append((False, mav.system_time_encode(int((unix0 + t[k]) * 1e6), ms).pack(mav)))
        if k % max(1, int(rate_hz / 5)) == 0:
            out.append((False, mav.global_position_int_encode(
                ms, int(lat[k] * 1e7), int(lon[k] * 1e7), 1_000_000, 1_000_000, 0, 0, 0,
                65535).pack(mav)))
        out.append((False, mav.attitude_encode(ms, roll[k], pitch[k],
                                               math.atan2(math.sin(psi[k]), math.cos(psi[k])),
                                               0.0, 0.0, rate[k] * math.cos(roll[k])
                                               * math.cos(pitch[k])).pack(mav)))
        mg = np.round(mag[k] / 100.0).astype(int)
        out.append((True, mav.scaled_imu_encode(ms, 0, 0, 0, 0, 0, 0, int(mg[0]), int(mg[1]),
                                                int(mg[2]), 0).pack(mav)))
    return out


class _NullLink:
    def __init__(self) -> None:
        mavutil = mavutil_module()
        self.mav = mavutil.mavlink.MAVLink(open(os.devnull, "wb"), srcSystem=1,
                                           srcComponent=191)


def run(minutes: float, rate_hz: float) -> dict[str, float]:
    msgs = flight_messages(minutes, rate_hz)
    mavutil = mavutil_module()
    parser = mavutil.mavlink.MAVLink(None)
    cfg = live_filter_config(FilterConfig(), MagMessage.SCALED_IMU)
    lat: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        est = LiveEstimator(Path(tmp) / "live.csv", cfg, LoopSettings())
        asm = Assembler(AssemblySettings(mag_message=MagMessage.SCALED_IMU))
        sink = HeadingSink(SinkSettings(Route.ARDUPILOT_EXTNAV, rate_hz=rate_hz), _NullLink())
        rss_early = None
        early = int(15 * 60 * rate_hz)
        cpu0 = time.process_time()
        t_first: float | None = None
        for ends, buf in msgs:
            if t_first is None:
                t_first = time.perf_counter()
            for m in parser.parse_buffer(buf) or []:
                row = asm.feed(m)
                if row is not None:
                    sink.offer(est.process(row))
            if ends:
                lat.append(time.perf_counter() - t_first)
                t_first = None
                if len(lat) == early:
                    rss_early = _rss_mb()
        cpu = time.process_time() - cpu0
        est.close()
        rows = est.rows
    ms = np.array(lat) * 1e3
    return {"live_max_rate_hz": round(rows / cpu, 1),
            "live_latency_ms_p50": round(float(np.median(ms)), 4),
            "live_latency_ms_p99": round(float(np.percentile(ms, 99)), 4),
            "live_latency_ms_max": round(float(ms.max()), 1),
            "live_rss_growth_mb": round(_rss_mb() - (rss_early or _rss_mb()), 2),
            "live_samples": rows, "live_heading_sent": sink.counts["sent"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=120.0)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--merge", action="store_true",
                    help="echo standard input and merge its last JSON line into ours")
    a = ap.parse_args()
    other: dict = {}
    if a.merge:
        lines = sys.stdin.read().splitlines()
        if not lines:
            sys.exit("bench_live --merge: nothing on standard input")
        try:
            other = json.loads(lines[-1])
        except json.JSONDecodeError:
            sys.exit("bench_live --merge: the last input line is not JSON")
        for line in lines[:-1]:
            print(line)
    r = run(a.minutes, a.rate_hz)
    print(f"live loop, {a.minutes:g} min at {a.rate_hz:g} Hz ({r['live_samples']} samples): "
          f"{r['live_max_rate_hz']:.0f} samples/s of CPU, latency p50 "
          f"{r['live_latency_ms_p50']:.3f} ms, p99 {r['live_latency_ms_p99']:.3f} ms, max "
          f"{r['live_latency_ms_max']:.0f} ms (start-window fit), RSS growth "
          f"{r['live_rss_growth_mb']:.1f} MB")
    print(json.dumps({**other, **r}))


if __name__ == "__main__":
    main()
