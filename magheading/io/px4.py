"""PX4 ULog ``.ulg`` logs (read with pyulog).

Topics used
-----------
``vehicle_magnetometer``  ``magnetometer_ga[0..2]``: gauss (1 G = 10⁵ nT), **body frame, with
                          PX4's calibration applied** (``R·S·(m − OFF)``).  Default source.
``sensor_mag``            ``x, y, z``: gauss, **sensor frame**, uncalibrated in current PX4.  Use
                          ``mag_source="sensor_mag"`` together with ``axis_map`` (the device
                          rotation, sensor → body FRD); PX4's ``CAL_MAGn_ROT`` enumeration is not
                          translated here.
``vehicle_attitude``      ``q[0..3]``: Hamilton quaternion ``w, x, y, z`` rotating body FRD into
                          NED → ZYX Euler yaw, pitch, roll.
``vehicle_angular_velocity``  ``xyz[0..2]``: body rates rad/s (``sensor_combined.gyro_rad`` as
                          fallback) → Euler heading rate, interval means on the MAG stamps.
``vehicle_gps_position``  ``lat, lon`` (deg × 1e7), ``alt_ellipsoid`` (mm, WGS84 ellipsoid),
                          ``time_utc_usec`` for UTC.

All topic times are the ULog ``timestamp`` (µs since boot).  The field and attitude of PX4 logs are
not independent when the EKF fuses the magnetometer (the heading is then no external reference).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from magheading.frames import axis_map_matrix
from magheading.io.generic import assemble_on_mag_stamps
from magheading.record import FlightRecord, RecordError

__all__ = ["read_px4", "GAUSS_TO_NT"]

#: nT per gauss.
GAUSS_TO_NT = 1.0e5


def _topic(ulog: Any, name: str, multi_id: int = 0) -> dict[str, np.ndarray] | None:
    for d in ulog.data_list:
        if d.name == name and d.multi_id == multi_id:
            return d.data
    return None


def read_px4(
    path: str | Path,
    *,
    mag_source: str = "vehicle_magnetometer",
    mag_instance: int = 0,
    axis_map: str | None = None,
    yaw_rate_source: str = "gyro",
) -> FlightRecord:
    """Read a PX4 ULog file into a canonical record.

    Parameters
    ----------
    path : path
        The ``.ulg`` file.
    mag_source : {"vehicle_magnetometer", "sensor_mag"}
        Calibrated body-frame field (default) or the raw sensor-frame topic.
    mag_instance : int
        ``multi_id`` of the magnetometer topic.
    axis_map : str, optional
        Sensor → body map for ``sensor_mag`` (required there; ignored for
        ``vehicle_magnetometer`` unless given, then applied as well).
    yaw_rate_source : {"gyro", "attitude"}
        Heading rate from body rates or from differencing the attitude yaw.

    Raises
    ------
    RecordError
        Unreadable/corrupt file or missing topics.
    """
    path = Path(path)
    if not path.exists():
        raise RecordError(f"{path}: no such file")
    if mag_source not in ("vehicle_magnetometer", "sensor_mag"):
        raise RecordError(f"{path}: unknown mag_source '{mag_source}'")
    if mag_source == "sensor_mag" and axis_map is None:
        raise RecordError(f"{path}: mag_source='sensor_mag' needs axis_map (sensor → body FRD)")
    with open(path, "rb") as fh:
        magic = fh.read(7)
    if magic != b"ULog\x01\x12\x35":
        raise RecordError(f"{path}: not a ULog file (bad magic bytes)")
    from pyulog import ULog

    topics = [
        "vehicle_magnetometer",
        "sensor_mag",
        "vehicle_attitude",
        "vehicle_angular_velocity",
        "sensor_combined",
        "vehicle_gps_position",
    ]
    try:
        ulog = ULog(str(path), topics, True)
    except Exception as exc:
        raise RecordError(
            f"{path}: cannot be parsed as ULog ({type(exc).__name__}: {exc})"
        ) from exc

    meta: dict[str, Any] = {"source": str(path), "source_format": "px4-ulog"}
    conversions: list[str] = []
    mag_t = _topic(ulog, mag_source, mag_instance)
    if mag_t is None or len(mag_t["timestamp"]) < 2:
        raise RecordError(f"{path}: no {mag_source} (instance {mag_instance}) messages")
    if mag_source == "vehicle_magnetometer":
        cols = [f"magnetometer_ga[{i}]" for i in range(3)]
        conversions.append(
            "vehicle_magnetometer gauss × 1e5 → nT (body frame, PX4 calibration applied)"
        )
        meta["calibration_applied_by_px4"] = True
    else:
        cols = ["x", "y", "z"]
        conversions.append("sensor_mag gauss × 1e5 → nT (sensor frame, raw)")
        meta["calibration_applied_by_px4"] = False
    missing = [c for c in cols if c not in mag_t]
    if missing:
        raise RecordError(f"{path}: {mag_source} lacks field(s) {', '.join(missing)}")
    t_mag = mag_t["timestamp"].astype(float) * 1e-6
    field = np.column_stack([mag_t[c].astype(float) for c in cols]) * GAUSS_TO_NT
    if axis_map is not None:
        try:
            m_bs = axis_map_matrix(axis_map)
        except ValueError as exc:
            raise RecordError(f"{path}: {exc}") from exc
        field = field @ m_bs.T
        conversions.append(f"axis map {m_bs.tolist()} applied")

    att = _topic(ulog, "vehicle_attitude")
    if att is None or len(att["timestamp"]) < 2:
        raise RecordError(f"{path}: no vehicle_attitude messages")
    from scipy.spatial.transform import Rotation

    q = np.column_stack([att[f"q[{i}]"] for i in (1, 2, 3, 0)]).astype(float)  # scipy: x,y,z,w
    good = np.isfinite(q).all(axis=1) & (np.linalg.norm(q, axis=1) > 0.5)
    meta["dropped_attitude_rows"] = int((~good).sum())
    t_att = att["timestamp"][good].astype(float) * 1e-6
    eul = Rotation.from_quat(q[good]).as_euler("ZYX")
    conversions.append("vehicle_attitude quaternion (w,x,y,z, body→NED) → ZYX Euler")

    gyro = _topic(ulog, "vehicle_angular_velocity")
    gyro_cols = [f"xyz[{i}]" for i in range(3)]
    if gyro is None:
        gyro = _topic(ulog, "sensor_combined")
        gyro_cols = [f"gyro_rad[{i}]" for i in range(3)]
    t_gyro = w_b = None
    src = yaw_rate_source
    if gyro is not None and all(c in gyro for c in gyro_cols):
        t_gyro = gyro["timestamp"].astype(float) * 1e-6
        w_b = np.column_stack([gyro[c] for c in gyro_cols]).astype(float)
    elif src == "gyro":
        src = "attitude"
        meta["yaw_rate_fallback"] = "no body-rate topic: heading rate from attitude yaw differences"

    pos_kw: dict[str, Any] = {}
    utc = None
    gps = _topic(ulog, "vehicle_gps_position")
    if gps is not None and len(gps["timestamp"]) >= 2:
        fix = gps.get("fix_type", np.full(len(gps["timestamp"]), 3)) >= 3
        if fix.sum() >= 2:
            tg = gps["timestamp"][fix].astype(float) * 1e-6
            alt_key = "alt_ellipsoid" if "alt_ellipsoid" in gps else "alt"
            pos_kw = dict(
                t_pos_s=tg,
                lat_deg=gps["lat"][fix].astype(float) * 1e-7,
                lon_deg=gps["lon"][fix].astype(float) * 1e-7,
                alt_m=gps[alt_key][fix].astype(float) * 1e-3,
            )
            meta["alt_reference"] = "WGS84 ellipsoid" if alt_key == "alt_ellipsoid" else "MSL"
            if "time_utc_usec" in gps:
                tu = gps["time_utc_usec"][fix].astype(float) * 1e-6
                ok = tu > 1e9
                if ok.any():
                    utc = (tg[ok], tu[ok])
    df, notes = assemble_on_mag_stamps(
        t_mag,
        field,
        t_att_s=t_att,
        yaw_rad=eul[:, 0],
        pitch_rad=eul[:, 1],
        roll_rad=eul[:, 2],
        t_gyro_s=t_gyro,
        gyro_body_rad_s=w_b,
        utc_epoch_s=utc,
        yaw_rate_source=src,
        **pos_kw,
    )
    meta.update(notes)
    meta["conversions"] = conversions
    meta["px4_mag_params"] = {
        k: float(v) for k, v in ulog.initial_parameters.items() if k.startswith("CAL_MAG")
    }
    return FlightRecord(df, meta)
