"""Live mode: conventions, rows, health, the crash-safe log, and replay → live end to end.

Network tests use 127.0.0.1 only, every wait has a timeout, and every thread or process is
stopped by the test itself.
"""

from __future__ import annotations

import functools
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from magheading.calibration_export import apply_ardupilot, apply_px4
from magheading.estimation.api import EstimateOptions, estimate
from magheading.live.loop import (
    HealthRule,
    LiveEstimator,
    LiveLogError,
    LoopSettings,
    config_from_dict,
    state_path_for,
)
from magheading.live.replay import ReplaySettings, replay
from magheading.live.session import LiveSettings, run_live
from magheading.live.sink import (
    NmeaSentence,
    Route,
    SinkSettings,
    check_route,
    nmea_sentences,
    quaternion_from_euler,
    yaw_from_quaternion,
)
from magheading.live.source import (
    Assembler,
    AssemblySettings,
    Autopilot,
    InputRow,
    LiveSourceError,
    MagMessage,
    SourceSettings,
    calibration_undo_from_parameters,
    open_link,
    parse_url,
)
from magheading.record import FlightRecord, read_frame, read_record

ROOT = Path(__file__).resolve().parents[1]
AP_CAL = {"COMPASS_OFS_X": -25.0, "COMPASS_OFS_Y": 18.0, "COMPASS_OFS_Z": -32.0,
          "COMPASS_DIA_X": 1.02, "COMPASS_DIA_Y": 0.99, "COMPASS_DIA_Z": 1.01,
          "COMPASS_ODI_X": 0.01, "COMPASS_ODI_Y": -0.005, "COMPASS_ODI_Z": 0.003}
PX4_CAL = {"CAL_MAG0_XOFF": 0.05, "CAL_MAG0_YOFF": -0.03, "CAL_MAG0_ZOFF": 0.02,
           "CAL_MAG0_XSCALE": 1.03, "CAL_MAG0_YSCALE": 0.98, "CAL_MAG0_XODIAG": 0.01}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@functools.lru_cache(maxsize=1)
def _flight() -> FlightRecord:
    from magheading.scenario import simulate

    return simulate("seed-paper", seed=3, minutes=2.6)


@pytest.fixture(scope="module")
def flight() -> FlightRecord:
    return _flight()


def _wrap180(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


# ----------------------------------------------------------------------------- small parts
def test_parse_url_accepts_pymavlink_strings_and_names_problems():
    assert parse_url("udpin:127.0.0.1:14550").port == 14550
    assert parse_url("udp::14550").device == "udpin:0.0.0.0:14550"
    assert parse_url("/dev/ttyACM0:57600").baud == 57600
    assert parse_url("/dev/ttyUSB1,921600").device == "/dev/ttyUSB1"
    for bad, word in (("http://x:1", "connection string"), ("udpin:127.0.0.1:0", "port"),
                      ("udpout::14550", "host"), ("/dev/ttyS0:12", "baud")):
        with pytest.raises(LiveSourceError, match=word):
            parse_url(bad)
    with pytest.raises(ValueError):
        SourceSettings("tcp:localhost")
    with pytest.raises(ValueError, match="heading-out"):
        SinkSettings(Route.NMEA)


def test_nmea_sentences_checksum_and_fields():
    out = nmea_sentences(359.96, 12.345, -7.25, decimals=1)
    assert [s[3:6] for s in out] == ["HDT", "HDM", "HDG"]
    for s in out:
        assert s.startswith("$HC") and s.endswith("\r\n")
        body, star, cs = s[1:-2].partition("*")
        x = 0
        for ch in body.encode():
            x ^= ch
        assert star and int(cs, 16) == x
    assert out[0].split(",")[1] == "0.0"  # 359.96 rounds to 360 → 0
    assert out[1].split(",")[1] == "12.3"
    hdg = out[2][1:-2].split("*")[0].split(",")
    assert hdg[1:] == ["12.3", "", "", "7.2", "W"] or hdg[1:] == ["12.3", "", "", "7.3", "W"]
    assert len(nmea_sentences(1, 1, 1, which=(NmeaSentence.HDT,))) == 1


def test_quaternion_matches_scipy_zyx():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    for _ in range(20):
        y, p, r = rng.uniform(-3, 3), rng.uniform(-1.4, 1.4), rng.uniform(-3, 3)
        q = quaternion_from_euler(y, p, r)
        x, yy, z, w = Rotation.from_euler("ZYX", [y, p, r]).as_quat()
        ref = np.array([w, x, yy, z])
        assert min(np.abs(np.array(q) - ref).max(), np.abs(np.array(q) + ref).max()) < 1e-12
        assert abs(_wrap180(np.degrees(yaw_from_quaternion(q) - y))) < 1e-9


def test_undo_inverts_the_onboard_calibration_of_both_autopilots():
    rng = np.random.default_rng(2)
    raw = rng.normal(0, 30000, (50, 3))
    full = {**AP_CAL, "COMPASS_SCALE": 1.0}
    undo = calibration_undo_from_parameters(Autopilot.ARDUPILOT, full, 1)
    assert np.allclose(undo.raw(apply_ardupilot(full, raw)), raw, atol=1e-6)
    undo = calibration_undo_from_parameters(Autopilot.PX4, PX4_CAL, 0)
    assert np.allclose(undo.raw(apply_px4(PX4_CAL, raw)), raw, atol=1e-6)
    with pytest.raises(LiveSourceError, match="COMPASS_OFS"):
        calibration_undo_from_parameters(Autopilot.ARDUPILOT, {}, 1)


class _Msg:
    def __init__(self, typ: str, **kw: float) -> None:
        self._t = typ
        self.__dict__.update(kw)

    def get_type(self) -> str:
        return self._t


def _att(ms, yaw=0.0, pitch=0.0, roll=0.0, r=0.0):
    return _Msg("ATTITUDE", time_boot_ms=ms, yaw=yaw, pitch=pitch, roll=roll, rollspeed=0.0,
                pitchspeed=0.0, yawspeed=r)


def test_assembler_rates_staleness_and_order():
    a = Assembler(AssemblySettings(mag_message=MagMessage.SCALED_IMU, max_attitude_age_s=0.2))
    mag = dict(xmag=200, ymag=0, zmag=500)
    assert a.feed(_Msg("SCALED_IMU", time_boot_ms=1000, **mag)) is None  # nothing known yet
    a.feed(_Msg("SYSTEM_TIME", time_unix_usec=1_780_000_000_000_000, time_boot_ms=1000))
    a.feed(_Msg("GLOBAL_POSITION_INT", lat=557500000, lon=376200000, alt=150000))
    # the Euler heading rate ramps 0.1 → 0.3 rad/s at level attitude: trapezoid means
    rows = []
    for k, ms in enumerate(range(1000, 1600, 100)):
        a.feed(_att(ms, r=0.1 + 0.04 * k))
        rows.append(a.feed(_Msg("SCALED_IMU", time_boot_ms=ms, **mag)))
    rates = np.radians([r.yaw_rate_dps for r in rows])
    assert rates[0] == 0.0
    assert np.allclose(rates[1:], 0.1 + 0.04 * (np.arange(1, 6) - 0.5), atol=1e-12)
    assert rows[0].mag_x_nT == 20000.0 and rows[0].lat_deg == pytest.approx(55.75)
    assert rows[0].time_utc.startswith("2026-05-28T")
    # stale attitude → NaN attitude; a repeated stamp is dropped
    stale = a.feed(_Msg("SCALED_IMU", time_boot_ms=2000, **mag))
    assert stale is not None and math.isnan(stale.pitch_deg)
    assert a.feed(_Msg("SCALED_IMU", time_boot_ms=2000, **mag)) is None
    assert a.counts["dropped_time"] == 1 and a.counts["stale_attitude"] == 1
    # a gap longer than max_rate_gap_s takes the heading change from the attitude yaw
    a.feed(_att(2900, yaw=0.5))
    gap = a.feed(_Msg("SCALED_IMU", time_boot_ms=2900, **mag))
    assert gap is not None and a.counts["yaw_from_attitude"] == 1
    assert math.radians(gap.yaw_rate_dps) == pytest.approx(0.5 / 0.9)
    h = Assembler(AssemblySettings(mag_message=MagMessage.HIGHRES_IMU))
    assert h.feed(_Msg("HIGHRES_IMU", time_usec=1, fields_updated=0x7, xmag=0.1, ymag=0,
                       zmag=0.5)) is None


def test_route_checks():
    assert check_route(Route.ARDUPILOT_EXTNAV, {"EK3_SRC1_YAW": 6, "VISO_TYPE": 1}) == []
    probs = check_route(Route.ARDUPILOT_EXTNAV, {"EK3_SRC1_YAW": 1})
    assert len(probs) == 2 and "EK3_SRC1_YAW is 1" in probs[0] and "not readable" in probs[1]
    assert check_route(Route.PX4_ODOMETRY, {"EKF2_EV_CTRL": 15}) == []
    assert check_route(Route.PX4_ODOMETRY, {"EKF2_EV_CTRL": 7})
    assert check_route(Route.ARDUPILOT_GPS, {"EK3_SRC1_YAW": 2, "GPS_TYPE2": 14}) == []


def _rows(record: FlightRecord, offset_s: float = 5.0) -> list[InputRow]:
    d = record.data
    cols = ["mag_x_nT", "mag_y_nT", "mag_z_nT", "pitch_deg", "roll_deg", "yaw_rate_dps",
            "ins_yaw_deg", "lat_deg", "lon_deg", "alt_m"]
    arr = d[cols].to_numpy(float)
    t = d["time_s"].to_numpy(float) + offset_s
    return [InputRow(float(t[i]), *map(float, arr[i]), str(d["time_utc"].iloc[i]))
            for i in range(len(d))]


def test_log_resume_after_crash_with_torn_line_is_exact(flight, tmp_path):
    """Rows written before a crash stay; a torn line is cut; outputs equal one straight run."""
    d = flight.data.iloc[:1500].reset_index(drop=True).copy()
    for c in ("lat_deg", "lon_deg", "alt_m"):  # one position: one field-model call
        d[c] = d[c].iloc[0]
    rows = _rows(FlightRecord(d, dict(flight.meta)))
    straight = tmp_path / "straight.csv"
    with LiveEstimator(straight, settings=LoopSettings(checkpoint_s=7.0)) as le:
        ref = [le.process(r).x.copy() for r in rows]
    log = tmp_path / "crash.csv"
    le = LiveEstimator(log, settings=LoopSettings(checkpoint_s=7.0))
    for r in rows[:1234]:
        le.process(r)
    le._fh.flush()  # crash: no close, no final checkpoint, and half a line written
    with open(log, "a") as fh:
        fh.write("5.0,1.0,2")
    del le
    saved = state_path_for(log)
    assert saved.exists()
    events: list[str] = []
    with LiveEstimator(log, settings=LoopSettings(checkpoint_s=7.0),
                       on_event=lambda k, m: events.append(m)) as le2:
        assert le2.rows == 1234 and le2.resumed_rows == 1234
        out = [le2.process(r).x.copy() for r in rows[1234:]]
    assert any("torn" in e for e in events) and any("replayed" in e for e in events)
    assert np.array_equal(np.array(ref[1234:]), np.array(out))
    a, _ = read_frame(straight)
    b, _ = read_frame(log)
    assert len(b) == len(rows)
    assert np.array_equal(a["heading_mag_deg"].to_numpy(), b["heading_mag_deg"].to_numpy())
    # another configuration must not continue this log
    from magheading.estimation.config import FilterConfig

    with pytest.raises(LiveLogError, match="configuration"):
        LiveEstimator(log, FilterConfig(mag_noise_nT=20.0))


def test_health_rule_window():
    from magheading.estimation.engine import Engine
    from magheading.estimation.inputs import prepare_inputs
    from magheading.live.loop import HealthMonitor

    rec = _flight()
    inp = prepare_inputs(FlightRecord(rec.data.iloc[:300].reset_index(drop=True), rec.meta))
    eng = Engine()
    st = eng.initial_state(inp)
    mon = HealthMonitor(HealthRule(window_s=5.0, allow_start_window=True), eng.gate)
    from magheading.estimation.engine import Sample

    h = None
    for k in range(len(inp)):
        info = eng.advance(st, Sample.from_inputs(inp, k))
        h = mon.update(float(inp.time_s[k]), info, st)
    assert h is not None and h.updates == 50  # 5 s at 10 Hz
    assert h.reason != "" and (h.ok or any(w in h.reason for w in ("NIS", "sigma", "gated")))
    # the verdict names what the window's statistics show (here at 25-30 s of seed-paper the
    # filter gates about half of its updates as the first manoeuvre starts)
    assert ("gated share" in h.reason) == (h.gated_share > mon.rule.max_gated_share)
    strict = HealthMonitor(HealthRule(), eng.gate).update(0.0, info, st)
    assert not strict.ok and "start window" in strict.reason


# ----------------------------------------------------------------------------- end to end
def _listen(port: int, got: list, stop: threading.Event, types: tuple[str, ...]) -> None:
    conn = open_link(f"udpin:127.0.0.1:{port}")
    try:
        while not stop.is_set():
            m = conn.recv_match(blocking=True, timeout=0.1)
            if m is not None and m.get_type() in types:
                got.append(m)
    finally:
        conn.close()


def _e2e(record, autopilot, route, tmp, params, push=None, speed=40.0, linger=0.0):
    p_in, p_out = free_port(), free_port()
    got: list = []
    stop_l = threading.Event()
    lt = threading.Thread(target=_listen, args=(p_out, got, stop_l,
                                                ("VISION_POSITION_ESTIMATE", "ODOMETRY")))
    lt.start()
    res: dict = {}
    events: list = []
    settings = LiveSettings(SourceSettings(f"udpin:127.0.0.1:{p_in}", heartbeat_timeout_s=15),
                            tmp / "live.csv",
                            sink=SinkSettings(route, url=f"udpout:127.0.0.1:{p_out}"),
                            push=push, idle_exit_s=1.5)

    def live() -> None:
        try:
            res["summary"] = run_live(settings, on_event=lambda k, m: events.append((k, m)))
        except Exception as exc:  # surfaced below
            res["error"] = exc

    th = threading.Thread(target=live)
    th.start()
    time.sleep(0.2)
    rr = replay(record, ReplaySettings(f"udpout:127.0.0.1:{p_in}", autopilot=autopilot,
                                       speed=speed, parameters=params, heartbeat_s=0.2,
                                       wait_peer_s=10.0, linger_s=linger),
                save=tmp / "sent.parquet")
    th.join(60)
    stop_l.set()
    lt.join(10)
    assert not th.is_alive()
    assert "error" not in res, res.get("error")
    return res["summary"], rr, got, events


@pytest.mark.parametrize("autopilot,route,params,tol_nT", [
    (Autopilot.ARDUPILOT, Route.ARDUPILOT_EXTNAV, AP_CAL, 80.0),
    (Autopilot.PX4, Route.PX4_ODOMETRY, PX4_CAL, 1.0),
])
def test_replay_into_live_matches_batch_estimate(flight, tmp_path, autopilot, route, params,
                                                 tol_nT):
    summary, rr, got, _ = _e2e(flight, autopilot, route, tmp_path, params)
    live, meta = read_frame(tmp_path / "live.csv")
    sent = read_record(tmp_path / "sent.parquet")
    # one row per magnetometer sample sent, and the on-board calibration undone
    assert rr.rows == len(flight) == len(live) == len(sent) == summary.rows
    assert np.abs(sent.mag_nT - flight.mag_nT).max() < tol_nT
    assert meta["autopilot"] == autopilot.value
    # the live rows are the batch estimate of exactly what was sent
    cfg = config_from_dict(meta["filter_config"])
    batch = estimate(sent, EstimateOptions(config=cfg)).frame
    assert np.abs(_wrap180(live["heading_deg"] - batch["heading_deg"])).max() < 1e-9
    # what came out on the heading port
    t0 = sent.meta["time_origin_boot_s"]
    row_of = {round(t * 1000): i for i, t in enumerate(batch["time_s"])}
    diff, cov_rel = [], []
    for m in got:
        if m.get_type() == "ODOMETRY":
            yaw, cov, usec = math.degrees(yaw_from_quaternion(m.q)), m.pose_covariance[20], \
                m.time_usec
            assert m.frame_id == 1 and math.isnan(m.x)
        else:
            yaw, cov, usec = math.degrees(m.yaw), m.covariance[20], m.usec
        i = row_of[round((usec * 1e-6 - t0) * 1000)]
        assert not batch["warmup"].iloc[i]
        diff.append(_wrap180(yaw - batch["heading_deg"].iloc[i]))
        cov_rel.append(cov / math.radians(batch["heading_mag_sigma_deg"].iloc[i]) ** 2 - 1.0)
    assert len(got) == summary.sink_counts["sent"] > 200
    assert np.median(np.abs(diff)) <= 0.01
    assert np.max(np.abs(cov_rel)) < 1e-5  # float32 of σ²
    # heading went out only while healthy
    assert summary.sink_counts["unhealthy"] >= int(batch["warmup"].sum())


def test_route_refused_when_autopilot_not_set_up(flight, tmp_path):
    rec = FlightRecord(flight.data.iloc[:200].reset_index(drop=True), dict(flight.meta))
    summary, _, got, events = _e2e(rec, Autopilot.ARDUPILOT, Route.ARDUPILOT_EXTNAV, tmp_path,
                                   {"EK3_SRC1_YAW": 1.0}, speed=20.0)
    assert got == [] and summary.sink_counts["sent"] == 0
    assert any("EK3_SRC1_YAW is 1" in p for p in summary.route_problems)
    assert any(k == "route" for k, _ in events)


def test_push_calibration_writes_reads_back_and_keeps_rollback(flight, tmp_path):
    from magheading.live.calibration import PushSettings, read_param_file

    rb = tmp_path / "previous.param"
    # read-back timeout and linger sized for a loaded machine (the default 1-s timeout failed
    # here once in CI while other jobs ran; the link's timing is not what this test is about)
    push = PushSettings(rb, after_healthy_s=5.0, max_induced_sigma=1.0,
                        max_permanent_sigma_nT=5000.0, timeout_s=3.0)
    summary, rr, _, events = _e2e(flight, Autopilot.ARDUPILOT, Route.ARDUPILOT_EXTNAV, tmp_path,
                                  AP_CAL, push=push, linger=12.0)
    assert summary.push is not None and summary.push.ok, events
    prev = read_param_file(rb)
    assert prev["COMPASS_OFS_X"] == pytest.approx(AP_CAL["COMPASS_OFS_X"])
    for k, v in summary.push.written.items():
        assert rr.parameters[k] == pytest.approx(v, rel=1e-6)
    # rows go on through the push: the ones blanked while parameters changed predict only
    live, _ = read_frame(tmp_path / "live.csv")
    assert len(live) == rr.rows
    blank = np.flatnonzero(live["mag_x_nT"].isna().to_numpy())
    assert blank.size > 0 and np.all(np.diff(blank) == 1)  # one run, from the push on
    assert live["warmup"].iloc[blank[0]] == False  # noqa: E712 - pushed only after convergence
    assert any(k == "push" and "read back" in m for k, m in events)


# ----------------------------------------------------------------------------- kill and resume
def _lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except OSError:
        return 0


def test_kill_live_mid_flight_and_restart_resumes_without_losing_rows(flight, tmp_path):
    p_in = free_port()
    log = tmp_path / "live.csv"
    cmd = [sys.executable, "-c", "from magheading.cli import app; app()", "live", "--connect",
           f"udpin:127.0.0.1:{p_in}", "--log", str(log), "--idle-exit", "3", "--checkpoint",
           "5", "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
    done = threading.Event()
    out: dict = {}

    def play() -> None:
        # slow enough that the replay is still sending when the restarted process (a fresh
        # interpreter, seconds to start on a loaded machine) listens again
        out["rr"] = replay(flight, ReplaySettings(f"udpout:127.0.0.1:{p_in}", speed=6.0,
                                                  heartbeat_s=0.2, wait_peer_s=30.0),
                           stop=done.is_set)

    th = threading.Thread(target=play)
    th.start()
    try:
        end = time.monotonic() + 60
        while _lines(log) < 2 + 500 and time.monotonic() < end:
            time.sleep(0.05)
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        before = log.read_bytes()
        kept = before[: before.rfind(b"\n") + 1]
        n_before = kept.count(b"\n") - 2
        assert n_before >= 500
        second = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=90)
    finally:
        done.set()
        th.join(30)
        if first.poll() is None:
            first.kill()
    assert second.returncode == 0, second.stderr[-2000:]
    assert f"resumed after {n_before} rows" in second.stderr
    after = log.read_bytes()
    assert after.startswith(kept)  # nothing written before the kill was lost or changed
    live, meta = read_frame(log)
    assert len(live) > n_before + 100
    assert (np.diff(live["time_boot_s"].to_numpy()) > 0).all()  # no duplicates
    # the estimate carried across the kill: the whole log is the batch estimate of its inputs
    cfg = config_from_dict(meta["filter_config"])
    batch = estimate(read_record(log), EstimateOptions(config=cfg)).frame
    assert np.abs(_wrap180(live["heading_deg"] - batch["heading_deg"])).max() < 1e-9
