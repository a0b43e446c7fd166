"""SGL / MagNav-style flight HDF5 files (one 1-D dataset per channel).

Channels used
-------------
``tt`` time (s), ``flux_{a,b,c,d}_{x,y,z}`` vector fluxgates (nT), ``ins_pitch``, ``ins_roll``,
``ins_yaw`` (deg), ``lat``, ``lon`` (deg), ``alt`` (m; ``utm_z`` as fallback; taken as height
above the ellipsoid, noted in ``meta``).  Other datasets are listed in ``meta["dropped"]``.

Assumed axis convention (overridable)
-------------------------------------
The fluxgate components are assumed to be already in aircraft axes **x forward, y right, z down**
(``axis_map="x,y,z"``).  If a survey's fluxgate is mounted differently pass the map, e.g.
``axis_map="-y,x,z"``.  ``meta["vertical_check"]`` reports the median ratio of the levelled
vertical component to the total field, which is positive in the northern hemisphere when the
convention is right.

``ins_yaw`` is taken as the INS heading (``ins_yaw_deg``); ``yaw_rate_dps`` is the interval
difference of the unwrapped INS yaw (no gyro channel in these files).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from magheading.frames import axis_map_matrix, level_components
from magheading.io.generic import rate_from_angle
from magheading.record import FlightRecord, RecordError

__all__ = ["read_sgl", "is_sgl_hdf5", "FLUXGATES"]

FLUXGATES: tuple[str, ...] = ("a", "b", "c", "d")


def is_sgl_hdf5(path: str | Path) -> bool:
    """True if the HDF5 file has ``tt`` and at least one ``flux_?_x`` channel."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return "tt" in f and any(f"flux_{g}_x" in f for g in FLUXGATES)
    except OSError:
        return False


def read_sgl(
    path: str | Path,
    *,
    fluxgate: str = "b",
    axis_map: str = "x,y,z",
) -> FlightRecord:
    """Read an SGL/MagNav HDF5 flight file into a canonical record.

    Parameters
    ----------
    path : path
        ``.h5``/``.hdf5`` file.
    fluxgate : {"a", "b", "c", "d"}
        Which vector magnetometer to use (``flux_<g>_x/y/z``).
    axis_map : str
        Fluxgate → body FRD map (default: identity, see the module docstring).

    Raises
    ------
    RecordError
        Unreadable file, unknown fluxgate, missing channels, non-increasing time.
    """
    import h5py

    path = Path(path)
    if not path.exists():
        raise RecordError(f"{path}: no such file")
    if fluxgate not in FLUXGATES:
        raise RecordError(f"{path}: unknown fluxgate '{fluxgate}' (use {', '.join(FLUXGATES)})")
    try:
        m_bs = axis_map_matrix(axis_map)
    except ValueError as exc:
        raise RecordError(f"{path}: {exc}") from exc
    need = ["tt", *(f"flux_{fluxgate}_{a}" for a in "xyz"), "ins_pitch", "ins_roll", "ins_yaw"]
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in need if k not in f]
            if missing:
                raise RecordError(f"{path}: missing dataset(s) {', '.join(missing)}")
            names = list(f.keys())
            ch = {k: np.asarray(f[k][()], float).ravel() for k in need}
            for k in ("lat", "lon", "alt", "utm_z"):
                if k in f:
                    ch[k] = np.asarray(f[k][()], float).ravel()
    except RecordError:
        raise
    except Exception as exc:
        raise RecordError(f"{path}: cannot be read as HDF5 ({type(exc).__name__}: {exc})") from exc
    n = len(ch["tt"])
    bad = [k for k, v in ch.items() if len(v) != n]
    if bad:
        raise RecordError(f"{path}: dataset(s) {', '.join(bad)} differ in length from tt ({n})")
    t = ch["tt"]
    mag = np.column_stack([ch[f"flux_{fluxgate}_{a}"] for a in "xyz"]) @ m_bs.T
    pitch, roll, yaw = ch["ins_pitch"], ch["ins_roll"], ch["ins_yaw"]
    out: dict[str, Any] = {
        "time_s": t - t[0],
        "mag_x_nT": mag[:, 0],
        "mag_y_nT": mag[:, 1],
        "mag_z_nT": mag[:, 2],
        "pitch_deg": pitch,
        "roll_deg": roll,
        "ins_yaw_deg": np.mod(yaw, 360.0),
        "yaw_rate_dps": np.degrees(rate_from_angle(t, np.radians(yaw))) if n > 1 else np.nan,
    }
    meta: dict[str, Any] = {
        "source": str(path),
        "source_format": "sgl-hdf5",
        "fluxgate": fluxgate,
        "axis_map": m_bs.tolist(),
        "time_origin_s": float(t[0]) if n else 0.0,
        "conversions": [
            f"flux_{fluxgate}_x/y/z nT, axis map {m_bs.tolist()}",
            "ins_pitch/roll/yaw deg; yaw_rate_dps = interval difference of unwrapped ins_yaw",
        ],
    }
    if "lat" in ch and "lon" in ch:
        out["lat_deg"], out["lon_deg"] = ch["lat"], ch["lon"]
    alt_key = "alt" if "alt" in ch else ("utm_z" if "utm_z" in ch else None)
    if alt_key:
        out["alt_m"] = ch[alt_key]
        meta["alt_reference"] = f"'{alt_key}' taken as height above the WGS84 ellipsoid"
    used = set(need) | {k for k in ("lat", "lon", alt_key) if k}
    meta["dropped"] = sorted(k for k in names if k not in used)
    if n > 1:
        lev = level_components(mag, np.radians(pitch), np.radians(roll))
        norm = np.linalg.norm(mag, axis=1)
        meta["vertical_check"] = float(np.nanmedian(lev[:, 2] / norm))
    return FlightRecord(pd.DataFrame(out), meta)
