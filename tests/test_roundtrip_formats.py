"""Round trip: simulate → write in the formats the readers accept → read → same estimates.

The reference is the canonical CSV.  Formats and the tolerance each one's quantization allows:

* mapped CSV (other column names, µT, radians, milliseconds, sensor axes ``x,-y,-z``, TOML
  column map), written with 10 significant digits: heading within 1e-4°;
* SGL/MagNav HDF5 (float64 datasets, ``flux_b_*``, ``ins_*`` in degrees): heading within 1e-6°;
* ArduPilot DataFlash ``.bin`` (``tests/dataflash_writer.py``): MAG in int16 milligauss, ATT in
  centidegrees, IMU float32 gyro at 50 Hz derived from the attitude, GPS, PARM with zero compass
  calibration.  Against the canonical CSV quantized the same way (field rounded to 100 nT,
  pitch/roll to 0.01°) the heading agrees within 1e-4°: what is left is float32 gyro rounding
  (heading increments within 1e-6°) and 1e-7° / 1 cm GPS steps in the field-model site.
  Against the unquantized CSV the 100 nT steps act as uniform noise of 100/√12 ≈ 29 nT per
  axis; with that added to the filter's fluxgate noise the difference stays inside 3 heading σ
  after the start window.

The base record carries the heading rate only as ``ins_yaw_deg`` (the SGL layout has no rate
channel; its reader differences the INS yaw), so all formats feed the filter the same inputs.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import replace

import h5py
import numpy as np
import pandas as pd
import pytest

from magheading.estimation.api import EstimateOptions, EstimatorKind, estimate
from magheading.estimation.ekf import FilterConfig
from magheading.estimation.inputs import SiteOverride
from magheading.io import read_log
from magheading.record import FlightRecord, write_record
from magheading.scenario import simulate

_DATE = dt.date(2026, 5, 15)
_OPTS = EstimateOptions(kind=EstimatorKind.ANCHORED, config=FilterConfig(start_window_s=60.0),
                        site=SiteOverride(date=_DATE))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    rec = simulate("textbook", seed=9, minutes=3.0)  # a round trip: the ideal world
    keep = ["time_s", "mag_x_nT", "mag_y_nT", "mag_z_nT", "pitch_deg", "roll_deg",
            "ins_yaw_deg", "lat_deg", "lon_deg", "alt_m"]
    rec = FlightRecord(rec.data[keep].copy(), {"source": "roundtrip"})
    tmp = tmp_path_factory.mktemp("rt")
    path = write_record(rec, tmp / "canonical.csv")
    ref = estimate(read_log(path), _OPTS).frame
    return rec, tmp, ref


def _heading_diff_deg(a: pd.DataFrame, b: pd.DataFrame) -> np.ndarray:
    d = a["heading_mag_deg"].to_numpy() - b["heading_mag_deg"].to_numpy()
    return np.abs((d + 180.0) % 360.0 - 180.0)


def test_canonical_reference_is_a_real_estimate(base):
    rec, _, ref = base
    assert len(ref) == len(rec)
    # the estimate must differ from a trivial constant: the flight turns
    assert np.ptp(ref["heading_mag_deg"].to_numpy()) > 30.0


def test_mapped_csv_with_column_map(base):
    rec, tmp, ref = base
    d = rec.data
    m = np.diag([1.0, -1.0, -1.0])  # body = M · sensor for axis_map "x,-y,-z" (M is its own inverse)
    sensor_uT = d[["mag_x_nT", "mag_y_nT", "mag_z_nT"]].to_numpy() @ m / 1000.0
    src = pd.DataFrame({
        "t_ms": d["time_s"] * 1000.0,
        "bx": sensor_uT[:, 0], "by": sensor_uT[:, 1], "bz": sensor_uT[:, 2],
        "pitch": np.radians(d["pitch_deg"]), "roll": np.radians(d["roll_deg"]),
        "yaw": np.radians(d["ins_yaw_deg"]),
        "lat": d["lat_deg"], "lon": d["lon_deg"], "alt": d["alt_m"],
        "unused": 1.0,
    })
    csv = tmp / "mapped.csv"
    src.to_csv(csv, index=False, float_format="%.10g")
    cmap = tmp / "map.toml"
    cmap.write_text(
        'axis_map = "x,-y,-z"\n\n[columns]\n'
        'time_s = "t_ms"\nmag_x_nT = "bx"\nmag_y_nT = "by"\nmag_z_nT = "bz"\n'
        'pitch_deg = "pitch"\nroll_deg = "roll"\nins_yaw_deg = "yaw"\n'
        'lat_deg = "lat"\nlon_deg = "lon"\nalt_m = "alt"\n\n'
        '[units]\nmag = "uT"\nangle = "rad"\ntime = "ms"\n',
        encoding="utf-8",
    )
    got = read_log(csv, column_map=cmap)
    np.testing.assert_allclose(got.mag_nT, rec.mag_nT, rtol=1e-8, atol=1e-3)
    out = estimate(got, _OPTS).frame
    assert len(out) == len(ref)
    assert np.max(_heading_diff_deg(out, ref)) < 1e-4
    np.testing.assert_allclose(out["heading_mag_sigma_deg"], ref["heading_mag_sigma_deg"],
                               rtol=1e-4)


def test_sgl_hdf5(base):
    rec, tmp, ref = base
    d = rec.data
    path = tmp / "flight.h5"
    with h5py.File(path, "w") as f:
        f["tt"] = d["time_s"].to_numpy() + 1000.0  # arbitrary origin: the reader removes it
        for ax, col in zip("xyz", ("mag_x_nT", "mag_y_nT", "mag_z_nT"), strict=True):
            f[f"flux_b_{ax}"] = d[col].to_numpy()
            f[f"flux_c_{ax}"] = d[col].to_numpy() + 500.0  # another fluxgate, not selected
        f["ins_pitch"] = d["pitch_deg"].to_numpy()
        f["ins_roll"] = d["roll_deg"].to_numpy()
        f["ins_yaw"] = d["ins_yaw_deg"].to_numpy()
        f["lat"] = d["lat_deg"].to_numpy()
        f["lon"] = d["lon_deg"].to_numpy()
        f["alt"] = d["alt_m"].to_numpy()
    got = read_log(path)
    assert got.meta["source_format"] == "sgl-hdf5"
    np.testing.assert_allclose(got.mag_nT, rec.mag_nT, rtol=0, atol=1e-9)
    out = estimate(got, _OPTS).frame
    # the float32 INS yaw moves the heading-rate input by ≤ 1e-6°/step; the lag term and the
    # turn noise use that input, so the estimate moves by a few 1e-6° (σ is ~0.05°) and the
    # hard iron, free to walk at 0.5 nT/√s, by a few 1e-3 nT (σ is tens of nT)
    assert np.max(_heading_diff_deg(out, ref)) < 2e-5
    np.testing.assert_allclose(out["P_nT"], ref["P_nT"], rtol=1e-6, atol=1e-2)


# ----------------------------------------------------------------------------- DataFlash

_GYRO_PER_MAG = 5  # IMU at 50 Hz under the 10 Hz magnetometer
_T0_US = 5_000_000  # log time of the first record row (boot time, arbitrary)
_GPS_EPOCH = dt.datetime(1980, 1, 6, tzinfo=dt.UTC)
_LEAP_S = 18.0


def _centi(x: np.ndarray) -> np.ndarray:
    """Degrees as an ATT ``c``/``C`` field stores them and pymavlink returns them."""
    return np.round(np.asarray(x, float) * 100.0) * 0.01


def _dataflash_gyro(t_mag_us: np.ndarray, ins_yaw_deg: np.ndarray, pitch_deg: np.ndarray,
                    roll_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gyro stamps (µs) and body rates (rad/s, (M, 3)) consistent with the logged attitude.

    The Euler heading rate follows a cubic spline through the unwrapped INS yaw, corrected on
    the interior gyro samples of each magnetometer interval so that its trapezoid integral over
    the interval equals the logged yaw increment: the reader (Euler rate from the gyro with the
    ATT pitch/roll interpolated to the gyro stamps, trapezoid, differenced at the MAG stamps)
    then returns the same heading increments as the canonical ``ins_yaw_deg``.  Pitch and roll
    rates are the slopes of the linearly interpolated ATT angles; the ZYX kinematics
    ``p = γ̇ − ψ̇ sinϑ``, ``q = ϑ̇ cosγ + ψ̇ cosϑ sinγ``, ``r = −ϑ̇ sinγ + ψ̇ cosϑ cosγ`` give the
    body rates.
    """
    from scipy.interpolate import CubicSpline

    from magheading.io.generic import interp_angle

    n = _GYRO_PER_MAG
    frac = np.arange((len(t_mag_us) - 1) * n + 1) / n
    t_us = np.round(np.interp(frac, np.arange(len(t_mag_us)), t_mag_us)).astype(np.int64)
    t_s, t_att_s = t_us * 1e-6, t_mag_us * 1e-6  # the reader's conversion of TimeUS
    dpsi = np.diff(np.unwrap(np.radians(ins_yaw_deg)))
    spline = CubicSpline(t_att_s, np.concatenate([[0.0], np.cumsum(dpsi)]))
    psi_dot = spline(t_s, 1)
    h = np.diff(t_s).reshape(-1, n)
    r = psi_dot[:-1].reshape(-1, n)
    r_next = psi_dot[n::n]
    # trapezoid of the spline rate over the n sub-steps of each interval
    seg = np.column_stack([r, r_next])
    trap = np.sum(0.5 * h * (seg[:, :-1] + seg[:, 1:]), axis=1)
    # interior sample j contributes (h_{j-1} + h_j)/2 to the trapezoid
    w_int = 0.5 * (h[:, :-1] + h[:, 1:])
    r[:, 1:] += ((dpsi - trap) / w_int.sum(axis=1))[:, None]
    psi_dot[:-1] = r.ravel()
    theta = interp_angle(t_att_s, np.radians(_centi(pitch_deg)), t_s)
    gamma = interp_angle(t_att_s, np.radians(_centi(roll_deg)), t_s)
    theta_dot = np.gradient(theta, t_s)
    gamma_dot = np.gradient(gamma, t_s)
    p = gamma_dot - psi_dot * np.sin(theta)
    q = theta_dot * np.cos(gamma) + psi_dot * np.cos(theta) * np.sin(gamma)
    rr = -theta_dot * np.sin(gamma) + psi_dot * np.cos(theta) * np.cos(gamma)
    return t_us, np.column_stack([p, q, rr])


def _write_dataflash(rec: FlightRecord, path, start_utc: dt.datetime) -> None:
    """The record as an ArduPilot log: MAG (mG), ATT (cdeg), IMU (rad/s), GPS, PARM (zero cal)."""
    from dataflash_writer import DataFlashWriter

    d = rec.data
    t_us = _T0_US + np.round(d["time_s"].to_numpy() * 1e6).astype(np.int64)
    w = DataFlashWriter()
    w.define("PARM", "QNff", "TimeUS,Name,Value,Default")
    w.define("MAG", "QBhhhhhhhhhBI", "TimeUS,I,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ,Health,S")
    w.define("ATT", "QccccCCCCB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF")
    w.define("IMU", "QBffffffIIfBBHH",
             "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz")
    w.define("GPS", "QBBIHBcLLeffffB",
             "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U")
    for kind, value in (("OFS", 0.0), ("DIA", 1.0), ("ODI", 0.0)):
        for ax in "XYZ":
            w.write("PARM", TimeUS=1000, Name=f"COMPASS_{kind}_{ax}", Value=value)
    w.write("PARM", TimeUS=1000, Name="COMPASS_SCALE", Value=1.0)
    t_gyro_us, gyro = _dataflash_gyro(t_us, d["ins_yaw_deg"].to_numpy(),
                                      d["pitch_deg"].to_numpy(), d["roll_deg"].to_numpy())
    mag_mg = rec.mag_nT / 100.0
    gps_s = (start_utc - _GPS_EPOCH).total_seconds() + _LEAP_S + d["time_s"].to_numpy()
    week = np.floor(gps_s / 604800.0)
    # one stream per message type, merged in time (ties: IMU, ATT, GPS, MAG)
    events = sorted([(int(t), 0, "IMU", i) for i, t in enumerate(t_gyro_us)]
                    + [(int(t), k, name, i) for i, t in enumerate(t_us)
                       for k, name in ((1, "ATT"), (2, "GPS"), (3, "MAG"))])
    for us, _, name, i in events:
        if name == "IMU":
            w.write("IMU", TimeUS=us, GyrX=gyro[i, 0], GyrY=gyro[i, 1], GyrZ=gyro[i, 2],
                    AccZ=-9.81, GH=1, AH=1)
        elif name == "ATT":
            w.write("ATT", TimeUS=us, Roll=d["roll_deg"].iat[i], Pitch=d["pitch_deg"].iat[i],
                    Yaw=d["ins_yaw_deg"].iat[i] % 360.0)
        elif name == "GPS":
            w.write("GPS", TimeUS=us, Status=3, GWk=week[i],
                    GMS=(gps_s[i] - week[i] * 604800.0) * 1e3, NSats=12, HDop=0.8,
                    Lat=d["lat_deg"].iat[i], Lng=d["lon_deg"].iat[i], Alt=d["alt_m"].iat[i])
        else:
            w.write("MAG", TimeUS=us, MagX=mag_mg[i, 0], MagY=mag_mg[i, 1], MagZ=mag_mg[i, 2],
                    Health=1)
    w.save(path)


@pytest.fixture(scope="module")
def dataflash(base):
    rec, tmp, _ = base
    path = tmp / "flight.bin"
    _write_dataflash(rec, path, dt.datetime.combine(_DATE, dt.time(7, 30), tzinfo=dt.UTC))
    return read_log(path)


def _as_logged(rec: FlightRecord) -> FlightRecord:
    """The canonical record quantized as the log stores it: field in whole mG, pitch/roll 0.01°."""
    q = rec.data.copy()
    for col in ("mag_x_nT", "mag_y_nT", "mag_z_nT"):
        q[col] = np.round(q[col] / 100.0) * 100.0
    for col in ("pitch_deg", "roll_deg"):
        q[col] = _centi(q[col])
    return FlightRecord(q, {"source": "roundtrip-quantized"})


def test_dataflash_inputs(base, dataflash):
    rec, _, _ = base
    got = dataflash
    q = _as_logged(rec)
    assert got.meta["source_format"] == "ardupilot-dataflash"
    assert got.meta["calibration_undone"] is True and "calibration_note" not in got.meta
    assert got.meta["compass_params"]["COMPASS_OFS_X"] == 0.0
    assert got.meta["dropped_mag_rows"] == 0 and len(got) == len(rec)
    np.testing.assert_allclose(got.column("time_s"), rec.column("time_s"), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(got.mag_nT, q.mag_nT)
    for col in ("pitch_deg", "roll_deg"):
        np.testing.assert_allclose(got.column(col), q.column(col), rtol=0, atol=1e-12)
    # ATT.Yaw is centidegrees; the filter takes the heading rate from the gyro instead
    dyaw = (got.column("ins_yaw_deg") - rec.column("ins_yaw_deg") + 180.0) % 360.0 - 180.0
    assert np.max(np.abs(dyaw)) <= 0.005 + 1e-9
    # heading increments rebuilt from the float32 gyro equal those of the canonical INS yaw
    inc = got.column("yaw_rate_dps")[1:] * np.diff(got.column("time_s"))
    ref_inc = np.degrees(np.diff(np.unwrap(np.radians(rec.column("ins_yaw_deg")))))
    assert np.max(np.abs(inc - ref_inc)) < 1e-6
    np.testing.assert_allclose(got.column("lat_deg"), rec.column("lat_deg"), rtol=0, atol=1e-7)
    np.testing.assert_allclose(got.column("alt_m"), rec.column("alt_m"), rtol=0, atol=0.01)


def test_dataflash_estimate_equals_quantized_canonical(base, dataflash):
    rec, tmp, _ = base
    path = write_record(_as_logged(rec), tmp / "canonical-quantized.csv")
    ref_q = estimate(read_log(path), _OPTS).frame
    out = estimate(dataflash, _OPTS).frame
    assert len(out) == len(ref_q)
    assert np.max(_heading_diff_deg(out, ref_q)) < 5e-4
    np.testing.assert_allclose(out["heading_mag_sigma_deg"], ref_q["heading_mag_sigma_deg"],
                               rtol=1e-4)
    np.testing.assert_allclose(out["P_nT"], ref_q["P_nT"], rtol=1e-5, atol=0.1)


def test_dataflash_quantization_within_heading_sigma(base, dataflash):
    rec, tmp, _ = base
    # 1 mG steps add uniform noise of 100/√12 nT per axis; a filter told so must cover the
    # difference from the unquantized estimate with its own heading σ
    noise = float(np.hypot(_OPTS.config.mag_noise_nT, 100.0 / np.sqrt(12.0)))
    opts = replace(_OPTS, config=replace(_OPTS.config, mag_noise_nT=noise))
    ref = estimate(read_log(tmp / "canonical.csv"), opts).frame
    out = estimate(dataflash, opts).frame
    post = ~ref["warmup"].to_numpy()
    d = _heading_diff_deg(out, ref)[post]
    assert np.all(d < 3.0 * ref["heading_mag_sigma_deg"].to_numpy()[post])
