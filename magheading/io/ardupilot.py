"""ArduPilot DataFlash ``.bin`` logs (read with pymavlink's ``DFReader``).

Messages used
-------------
``MAG``  ``MagX/MagY/MagZ`` (milligauss, 1 mG = 100 nT) in the **body frame** (the driver has
         already applied the board/compass orientation) and **with the calibration applied**:
         ArduPilot's backend computes ``corrected = M · (s · (raw + OFS)) + MO`` with the symmetric
         matrix ``M = [[DIA_X, ODI_X, ODI_Y], [ODI_X, DIA_Y, ODI_Z], [ODI_Y, ODI_Z, DIA_Z]]``,
         the scalar ``s = COMPASS_SCALE`` (1 when unset) and the motor-interference offset ``MO``.
         The logged ``OfsX/Y/Z`` are the offsets in use and ``MOX/MOY/MOZ`` the motor offsets.
``ATT``  ``Roll, Pitch, Yaw`` in degrees (EKF attitude).
``IMU``  ``GyrX/GyrY/GyrZ`` rad/s, body frame (instance 0; ``GYR`` is used when ``IMU`` is absent).
``GPS``  ``Lat, Lng`` (deg), ``Alt`` (m above mean sea level — *not* the ellipsoid; noted in
         ``meta``), ``GWk``/``GMS`` for UTC.
``PARM`` ``COMPASS_OFS*_*``, ``COMPASS_DIA*_*``, ``COMPASS_ODI*_*``, ``COMPASS_SCALE*``.

Raw field reconstruction
------------------------
With ``undo_calibration=True`` (default) the field the sensor saw (body axes) is reconstructed as
``raw = M⁻¹ (MagXYZ − MO) / s − OFS`` using the per-sample logged ``OfsX…``/``MOX…`` and ``M``,
``s`` from the last ``PARM`` values.  This is the quantity our model ``r = (I+A)H + p`` describes,
so coefficients fitted on it can be exported back with
:func:`magheading.calibration_export.to_ardupilot`.  When ``DIA``/``ODI`` parameters are missing
the matrix is taken as identity (noted in ``meta``) and ``meta["mag_input"]``
(:class:`magheading.onboard.MagInput`) is ``unknown`` — the reconstruction is then not the raw
field and ``calibrate`` refuses autopilot parameters (as it does when a compass parameter changes
during the log); with the parameters present it is ``raw``.  With ``undo_calibration=False`` the
record keeps the corrected field and ``mag_input`` is ``applied`` (the correction's Poisson
equivalent ``raw = (s M)⁻¹ logged − OFS``, motor offsets neglected), for an export composed with
it.  Older firmware added ``MO`` before the matrix; the difference is ``(M − I)·MO``, negligible
unless motor compensation is large.

Rates and timing: see :func:`magheading.io.generic.assemble_on_mag_stamps` (attitude
interpolated onto the MAG stamps, heading rate from the gyro by default).
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path
from typing import Any

import numpy as np

from magheading.io.generic import assemble_on_mag_stamps
from magheading.onboard import APPLIED, META_KEY, RAW, UNKNOWN, MagInput
from magheading.record import FlightRecord, RecordError

__all__ = ["read_ardupilot", "compass_param_names", "MG_TO_NT"]

#: nT per milligauss.
MG_TO_NT = 100.0
_GPS_EPOCH_UNIX_S = 315964800.0  # 1980-01-06T00:00:00Z
_GPS_UTC_LEAP_S = 18.0  # valid for logs after 2017-01-01


def compass_param_names(compass_index: int = 1) -> dict[str, str]:
    """ArduPilot parameter names of compass ``compass_index`` (1, 2 or 3).

    Returns a dict with keys ``ofs_x … odi_z, scale`` mapped to names such as ``COMPASS_OFS2_X``.
    """
    if compass_index not in (1, 2, 3):
        raise ValueError(f"compass_index must be 1, 2 or 3, got {compass_index}")
    sfx = "" if compass_index == 1 else str(compass_index)
    names = {}
    for kind in ("OFS", "DIA", "ODI"):
        for ax in ("X", "Y", "Z"):
            names[f"{kind.lower()}_{ax.lower()}"] = f"COMPASS_{kind}{sfx}_{ax}"
    names["scale"] = f"COMPASS_SCALE{sfx}"
    return names


def _changed_during(param_log: list[tuple[float, str, float]], names: set[str], t0_us: float,
                    t1_us: float) -> str:
    """The first of ``names`` whose value changes between ``t0_us`` and ``t1_us`` ("" if none)."""
    last: dict[str, float] = {}
    for t, name, value in param_log:
        if name not in names:
            continue
        if name in last and value != last[name] and t0_us <= t <= t1_us:
            return f"{name} ({last[name]:g} -> {value:g} at {t * 1e-6:.1f} s)"
        last[name] = value
    return ""


def _open(path: Path) -> Any:
    from pymavlink import DFReader

    with open(path, "rb") as fh:
        head = fh.read(3)
    if len(head) < 3 or head[0] != 0xA3 or head[1] != 0x95:
        raise RecordError(f"{path}: not an ArduPilot DataFlash log (no 0xA3 0x95 header)")
    sink = io.StringIO()
    try:
        with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
            return DFReader.DFReader_binary(str(path), zero_time_base=False)
    except Exception as exc:
        raise RecordError(
            f"{path}: cannot be parsed as a DataFlash log ({type(exc).__name__}: {exc})"
        ) from exc


def read_ardupilot(
    path: str | Path,
    *,
    compass_instance: int = 0,
    undo_calibration: bool = True,
    yaw_rate_source: str = "gyro",
) -> FlightRecord:
    """Read an ArduPilot DataFlash ``.bin`` log into a canonical record.

    Parameters
    ----------
    path : path
        The ``.bin`` file.
    compass_instance : int
        ``I`` field of the MAG messages to use (0 = first compass).  Old logs with ``MAG2``,
        ``MAG3`` message names are handled too.
    undo_calibration : bool
        Reconstruct the raw body-axis field (module docstring); otherwise keep the calibrated
        field as logged.
    yaw_rate_source : {"gyro", "attitude"}
        Heading rate from the gyro (Euler-rate conversion) or from differencing ATT.Yaw.

    Returns
    -------
    FlightRecord
        ``meta`` has ``source_format="ardupilot-dataflash"``, conversions, the compass
        parameters found, dropped rows and whether the file ended mid-message.

    Raises
    ------
    RecordError
        Not a DataFlash file, corrupt, or missing MAG/ATT messages.
    """
    path = Path(path)
    if not path.exists():
        raise RecordError(f"{path}: no such file")
    if yaw_rate_source not in ("gyro", "attitude"):
        raise RecordError(f"{path}: unknown yaw_rate_source '{yaw_rate_source}' (gyro, attitude)")
    log = _open(path)
    mag_name = "MAG" if compass_instance == 0 else f"MAG{compass_instance + 1}"
    rows: dict[str, list] = {"MAG": [], "ATT": [], "IMU": [], "GYR": [], "GPS": []}
    params: dict[str, float] = {}
    param_log: list[tuple[float, str, float]] = []
    sink = io.StringIO()
    try:
        with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
            while True:
                m = log.recv_msg()
                if m is None:
                    break
                typ = m.get_type()
                if typ == "PARM":
                    params[str(m.Name)] = float(m.Value)
                    param_log.append((float(getattr(m, "TimeUS", 0)), str(m.Name), float(m.Value)))
                    continue
                if typ in ("MAG", mag_name):
                    inst = getattr(m, "I", 0 if typ == "MAG" else compass_instance)
                    if typ == "MAG" and inst != compass_instance:
                        continue
                    rows["MAG"].append(
                        (
                            m.TimeUS,
                            m.MagX,
                            m.MagY,
                            m.MagZ,
                            getattr(m, "OfsX", 0.0),
                            getattr(m, "OfsY", 0.0),
                            getattr(m, "OfsZ", 0.0),
                            getattr(m, "MOX", getattr(m, "MOfsX", 0.0)),
                            getattr(m, "MOY", getattr(m, "MOfsY", 0.0)),
                            getattr(m, "MOZ", getattr(m, "MOfsZ", 0.0)),
                        )
                    )
                elif typ == "ATT":
                    rows["ATT"].append((m.TimeUS, m.Roll, m.Pitch, m.Yaw))
                elif typ in ("IMU", "GYR"):
                    if getattr(m, "I", 0) != 0:
                        continue
                    if typ == "IMU":
                        rows["IMU"].append((m.TimeUS, m.GyrX, m.GyrY, m.GyrZ))
                    else:
                        rows["GYR"].append(
                            (getattr(m, "SampleUS", m.TimeUS), m.GyrX, m.GyrY, m.GyrZ)
                        )
                elif typ == "GPS":
                    if getattr(m, "I", 0) != 0:
                        continue
                    rows["GPS"].append(
                        (
                            m.TimeUS,
                            getattr(m, "Status", 3),
                            m.Lat,
                            m.Lng,
                            m.Alt,
                            getattr(m, "GWk", 0),
                            getattr(m, "GMS", 0),
                        )
                    )
    except Exception as exc:
        raise RecordError(f"{path}: corrupt DataFlash log ({type(exc).__name__}: {exc})") from exc
    trailing = int(log.data_len - log.offset) if hasattr(log, "offset") else 0
    if not rows["MAG"]:
        raise RecordError(f"{path}: no MAG messages for compass instance {compass_instance}")
    if not rows["ATT"]:
        raise RecordError(f"{path}: no ATT (attitude) messages")

    meta: dict[str, Any] = {"source": str(path), "source_format": "ardupilot-dataflash"}
    conversions = ["MagX/Y/Z milligauss × 100 → nT (body frame as logged)"]
    mag = np.asarray(rows["MAG"], float)
    t_mag = mag[:, 0] * 1e-6
    field = mag[:, 1:4] * MG_TO_NT
    ofs = mag[:, 4:7] * MG_TO_NT
    mot = mag[:, 7:10] * MG_TO_NT
    names = compass_param_names(compass_instance + 1)
    found = {k: params[v] for k, v in names.items() if v in params}
    meta["compass_params"] = {names[k]: v for k, v in found.items()}
    diag = np.array([found.get(f"dia_{a}", 0.0) for a in "xyz"])
    if not np.any(diag):
        diag = np.ones(3)  # ArduPilot treats all-zero diagonals as identity
    odi = np.array([found.get(f"odi_{a}", 0.0) for a in "xyz"])
    mat = np.array(
        [[diag[0], odi[0], odi[1]], [odi[0], diag[1], odi[2]], [odi[1], odi[2], diag[2]]]
    )
    scale = found.get("scale", 0.0)
    scale = scale if 0.0 < scale else 1.0
    missing = [names[k] for k in (*(f"dia_{a}" for a in "xyz"), *(f"odi_{a}" for a in "xyz"))
               if k not in found]
    unknown = ""
    if missing:
        meta["calibration_note"] = (
            "COMPASS_DIA/ODI parameters missing: matrix taken as identity"
        )
        unknown = (f"{', '.join(missing)} not in the log's PARM messages: the matrix applied on "
                   "board is unknown")
    elif _changed_during(param_log, set(names.values()), mag[0, 0], mag[-1, 0]):
        unknown = (f"{_changed_during(param_log, set(names.values()), mag[0, 0], mag[-1, 0])} "
                   "changed during the log")
    try:
        inv = np.linalg.inv(mat)
    except np.linalg.LinAlgError as exc:
        raise RecordError(f"{path}: singular COMPASS_DIA/ODI matrix {mat.tolist()}") from exc
    primary = params.get("COMPASS_PRIMARY")
    mag_notes: list[str] = []
    if primary is not None and int(primary) != compass_instance:
        mag_notes.append(f"compass instance {compass_instance} is not the primary "
                         f"(COMPASS_PRIMARY = {int(primary)})")
    used = {names[k]: v for k, v in found.items()}
    is_primary = primary is not None and int(primary) == compass_instance
    base: dict[str, Any] = dict(autopilot="ardupilot", topic="MAG", instance=int(compass_instance),
                                index=compass_instance + 1, params=used,
                                primary="COMPASS_PRIMARY" if is_primary else "")
    if undo_calibration:
        field = (field - mot) @ inv.T / scale - ofs
        conversions.append(
            "raw field reconstructed: M^-1 (Mag - MO) / COMPASS_SCALE - Ofs "
            f"(M = {mat.tolist()}, scale = {scale:g})"
        )
        meta["calibration_undone"] = True
        mag_in = MagInput(state=UNKNOWN if unknown else RAW, reason=unknown,
                          notes=tuple(mag_notes), **base)
    else:
        meta["calibration_undone"] = False
        conversions.append("field kept as logged (ArduPilot calibration applied)")
        if unknown or np.ptp(ofs, axis=0).max() > 0.0:
            why = unknown or "the logged offsets OfsX/Y/Z change during the log"
            mag_in = MagInput(state=UNKNOWN, reason=why, notes=tuple(mag_notes), **base)
        else:
            # logged = s M (raw + OFS) + MO  <=>  raw = (s M)^-1 logged - OFS (MO neglected)
            if np.any(mot):
                mag_notes.append("motor-interference offsets MO are not composed")
            mag_in = MagInput(state=APPLIED, onboard_A=inv / scale - np.eye(3),
                              onboard_p_nT=-ofs[0], notes=tuple(mag_notes),
                              **base)
    meta[META_KEY] = mag_in.to_dict()

    att = np.asarray(rows["ATT"], float)
    t_att = att[:, 0] * 1e-6
    conversions.append("ATT Roll/Pitch/Yaw deg (ArduPilot ZYX Euler, NED, FRD body)")
    gyro = np.asarray(rows["IMU"] or rows["GYR"], float) if (rows["IMU"] or rows["GYR"]) else None
    src = yaw_rate_source
    if gyro is None and src == "gyro":
        src = "attitude"
        meta["yaw_rate_fallback"] = "no IMU/GYR messages: heading rate from ATT.Yaw differences"
    gps = np.asarray(rows["GPS"], float) if rows["GPS"] else None
    pos_kw: dict[str, Any] = {}
    utc = None
    if gps is not None:
        ok = gps[:, 1] >= 3
        if ok.sum() >= 2:
            g = gps[ok]
            pos_kw = dict(t_pos_s=g[:, 0] * 1e-6, lat_deg=g[:, 2], lon_deg=g[:, 3], alt_m=g[:, 4])
            meta["alt_reference"] = "GPS.Alt: above mean sea level (not converted to the ellipsoid)"
            wk = g[:, 5]
            if np.all(wk > 0):
                unix = _GPS_EPOCH_UNIX_S + wk * 604800.0 + g[:, 6] * 1e-3 - _GPS_UTC_LEAP_S
                utc = (g[:, 0] * 1e-6, unix)
        meta["gps_rows_without_fix"] = int((~ok).sum())
    df, notes = assemble_on_mag_stamps(
        t_mag,
        field,
        t_att_s=t_att,
        yaw_rad=np.radians(att[:, 3]),
        pitch_rad=np.radians(att[:, 2]),
        roll_rad=np.radians(att[:, 1]),
        t_gyro_s=None if gyro is None else gyro[:, 0] * 1e-6,
        gyro_body_rad_s=None if gyro is None else gyro[:, 1:4],
        utc_epoch_s=utc,
        yaw_rate_source=src,
        **pos_kw,
    )
    meta.update(notes)
    meta["conversions"] = conversions
    meta["trailing_bytes_ignored"] = trailing
    meta["truncated"] = trailing > 0
    return FlightRecord(df, meta)
