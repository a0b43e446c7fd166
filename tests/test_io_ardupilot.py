"""ArduPilot DataFlash reader on small logs written here.

pymavlink has a DataFlash *reader* only; the logs are built with the small struct-based
writer in ``tests/dataflash_writer.py`` (message layout and format characters described there).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dataflash_writer import DataFlashWriter

from magheading.frames import body_field
from magheading.io.ardupilot import read_ardupilot
from magheading.onboard import MagInput
from magheading.record import RecordError


def _truth(t: np.ndarray):
    yaw = np.radians(20.0 + 30.0 * t)  # 30 °/s turn
    pitch = np.radians(8.0 * np.sin(0.7 * t))
    roll = np.radians(25.0 * np.sin(0.5 * t))
    dyaw = np.radians(30.0) * np.ones_like(t)
    dpitch = np.radians(8.0 * 0.7) * np.cos(0.7 * t)
    droll = np.radians(25.0 * 0.5) * np.cos(0.5 * t)
    # Euler-rate → body-rate kinematics (ZYX)
    p = droll - dyaw * np.sin(pitch)
    q = dpitch * np.cos(roll) + dyaw * np.cos(pitch) * np.sin(roll)
    r = -dpitch * np.sin(roll) + dyaw * np.cos(pitch) * np.cos(roll)
    return yaw, pitch, roll, np.column_stack([p, q, r])


OFS_MG = np.array([120.0, -80.0, 45.0])
DIA = np.array([1.05, 0.97, 1.02])
ODI = np.array([0.02, -0.01, 0.015])
MAT = np.array([[DIA[0], ODI[0], ODI[1]], [ODI[0], DIA[1], ODI[2]], [ODI[1], ODI[2], DIA[2]]])


def _write_log(path: Path, duration_s: float = 6.0, matrix_params: bool = True) -> dict:
    w = DataFlashWriter()
    w.define("PARM", "QNff", "TimeUS,Name,Value,Default")
    w.define("MAG", "QBhhhhhhhhhBI", "TimeUS,I,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ,Health,S")
    w.define("ATT", "QccccCCCCB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF")
    w.define(
        "IMU", "QBffffffIIfBBHH", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz"
    )
    w.define(
        "GPS", "QBBIHBcLLeffffB", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U"
    )
    for ax, i in zip("XYZ", range(3), strict=True):
        w.write("PARM", TimeUS=1000, Name=f"COMPASS_OFS_{ax}", Value=OFS_MG[i])
        if matrix_params:
            w.write("PARM", TimeUS=1000, Name=f"COMPASS_DIA_{ax}", Value=DIA[i])
            w.write("PARM", TimeUS=1000, Name=f"COMPASS_ODI_{ax}", Value=ODI[i])
    t0_us = 2_000_000
    # IMU at 200 Hz, ATT at 25 Hz, MAG at 10 Hz (offset stamps), GPS at 5 Hz
    events = []
    for t in np.arange(0, duration_s, 0.005):
        events.append((t, "IMU"))
    for t in np.arange(0, duration_s, 0.04):
        events.append((t + 0.001, "ATT"))
    for t in np.arange(0.2, duration_s - 0.2, 0.1):
        events.append((t + 0.0033, "MAG"))
    for t in np.arange(0, duration_s, 0.2):
        events.append((t + 0.002, "GPS"))
    events.sort()
    truth = {"t_mag": [], "raw": [], "yaw": []}
    for t, kind in events:
        yaw, pitch, roll, w_b = _truth(np.array([t]))
        us = t0_us + int(round(t * 1e6))
        if kind == "IMU":
            w.write(
                "IMU", TimeUS=us, I=0, GyrX=w_b[0, 0], GyrY=w_b[0, 1], GyrZ=w_b[0, 2], AccZ=-9.8
            )
        elif kind == "ATT":
            w.write(
                "ATT",
                TimeUS=us,
                Roll=np.degrees(roll[0]),
                Pitch=np.degrees(pitch[0]),
                Yaw=np.degrees(yaw[0]) % 360.0,
            )
        elif kind == "GPS":
            w.write(
                "GPS",
                TimeUS=us,
                I=0,
                Status=3,
                GMS=int(3.6e8 + t * 1e3),
                GWk=2300,
                Lat=52.5 + 1e-5 * t,
                Lng=13.4,
                Alt=100.0 + t,
            )
        else:
            h = body_field(yaw, pitch, roll, 50000.0, np.radians(67.0))[0]
            raw = h + np.array([2000.0, -1500.0, 800.0])  # hard iron seen by the sensor
            logged_mg = MAT @ (raw / 100.0 + OFS_MG)
            w.write(
                "MAG",
                TimeUS=us,
                I=0,
                MagX=logged_mg[0],
                MagY=logged_mg[1],
                MagZ=logged_mg[2],
                OfsX=OFS_MG[0],
                OfsY=OFS_MG[1],
                OfsZ=OFS_MG[2],
                Health=1,
            )
            truth["t_mag"].append(t)
            truth["raw"].append(raw)
            truth["yaw"].append(yaw[0])
    path.write_bytes(bytes(w.buf))
    return {k: np.asarray(v) for k, v in truth.items()}


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("ap") / "flight.bin"
    truth = _write_log(path)
    return path, truth


def test_raw_field_reconstructed(log):
    path, truth = log
    rec = read_ardupilot(path)
    assert rec.meta["source_format"] == "ardupilot-dataflash"
    assert rec.meta["calibration_undone"] is True
    assert len(rec) == len(truth["t_mag"])
    # int16 milligauss quantization: ≤ ~1 mG = 100 nT per axis after the inverse matrix
    err = rec.mag_nT - truth["raw"]
    assert np.max(np.abs(err)) < 80.0
    # the calibrated field differs from raw by the offsets/matrix: several thousand nT
    cal = read_ardupilot(path, undo_calibration=False)
    assert np.median(np.abs(cal.mag_nT - truth["raw"])) > 1000.0


def test_attitude_and_interval_mean_yaw_rate(log):
    path, truth = log
    rec = read_ardupilot(path)
    t = truth["t_mag"]
    _, pitch, roll, _ = _truth(t)
    assert np.allclose(rec.column("pitch_deg"), np.degrees(pitch), atol=0.05)
    assert np.allclose(rec.column("roll_deg"), np.degrees(roll), atol=0.05)
    rate = rec.column("yaw_rate_dps")[1:]
    # analytic interval mean of ψ over (t_{k-1}, t_k]: constant 30 °/s here
    assert np.allclose(rate, 30.0, atol=0.05)
    yaw = rec.column("ins_yaw_deg")
    d = (np.diff(yaw) + 180.0) % 360.0 - 180.0
    assert np.allclose(d, 30.0 * np.diff(t), atol=0.02)


def test_attitude_rate_option_and_position(log):
    path, _ = log
    rec = read_ardupilot(path, yaw_rate_source="attitude")
    assert np.allclose(rec.column("yaw_rate_dps")[1:], 30.0, atol=0.3)
    assert np.all(np.abs(rec.column("lat_deg") - 52.5) < 1e-3)
    assert "time_utc" in rec.data.columns
    assert rec.data["time_utc"].iloc[0].startswith("20")
    assert "mean sea level" in rec.meta["alt_reference"]


def test_truncated_log_reads_what_is_complete(log, tmp_path):
    path, truth = log
    data = path.read_bytes()
    cut = tmp_path / "cut.bin"
    cut.write_bytes(data[: int(len(data) * 0.6) + 7])
    rec = read_ardupilot(cut)
    assert 0 < len(rec) < len(truth["t_mag"])
    assert rec.meta["truncated"] is True


def test_bad_files_raise(tmp_path, log):
    path, _ = log
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"hello world, not a log" * 10)
    with pytest.raises(RecordError, match="junk.bin.*DataFlash"):
        read_ardupilot(junk)
    head = tmp_path / "head.bin"
    head.write_bytes(path.read_bytes()[:2000])  # only FMT/PARM messages
    with pytest.raises(RecordError, match="head.bin.*MAG"):
        read_ardupilot(head)


def test_mag_input_reports_raw_reconstruction(log):
    path, _ = log
    mi = MagInput.from_dict(read_ardupilot(path).meta["mag_input"])
    assert (mi.autopilot, mi.topic, mi.instance, mi.index, mi.state) == (
        "ardupilot", "MAG", 0, 1, "raw")
    assert {"COMPASS_OFS_X", "COMPASS_DIA_X", "COMPASS_ODI_Z"} <= set(mi.params)
    assert "undone" in mi.describe()


def test_logged_calibrated_field_composes_back_to_raw(log):
    """undo_calibration=False keeps ArduPilot's corrected field; its Poisson equivalent
    (s M)⁻¹ c − OFS rebuilds the raw field (to the int16-mG quantization)."""
    path, truth = log
    rec = read_ardupilot(path, undo_calibration=False)
    mi = MagInput.from_dict(rec.meta["mag_input"])
    assert mi.state == "applied" and mi.calibrated_on_board
    assert np.max(np.abs(mi.raw_field(rec.mag_nT) - truth["raw"])) < 80.0
    assert np.median(np.abs(rec.mag_nT - truth["raw"])) > 1000.0


def test_unknown_matrix_is_reported(tmp_path):
    """Without COMPASS_DIA/ODI in the log the applied matrix is unknown: the reconstruction is not
    the raw field, and mag_input says so (calibrate refuses autopilot parameters)."""
    path = tmp_path / "nomatrix.bin"
    _write_log(path, matrix_params=False)
    for undo in (True, False):
        rec = read_ardupilot(path, undo_calibration=undo)
        mi = MagInput.from_dict(rec.meta["mag_input"])
        assert mi.state == "unknown" and not mi.exportable
        assert "COMPASS_DIA_X" in mi.reason and "unknown" in mi.reason
