"""Shared reader machinery and the generic CSV/Parquet reader with a TOML column map.

Helpers used by every log reader live here:

* unit tables (:data:`MAG_UNITS_NT`, :data:`ANGLE_UNITS_RAD`, :data:`RATE_UNITS_RAD_S`,
  :data:`TIME_UNITS_S`), with unknown unit names rejected;
* :func:`interp_angle` — resample an angle onto other time stamps, unwrapping first;
* :func:`euler_yaw_rate` — body rates ``p, q, r`` → Euler heading rate
  ``ψ̇ = (q sin γ + r cos γ) / cos ϑ``;
* :func:`interval_mean_rate` — turn a sampled rate into the interval-mean convention of the
  canonical record (row ``k`` holds the mean over ``(t_{k−1}, t_k]``) by integrating it with the
  trapezoidal rule at its own rate and differencing the integral at the output stamps;
* :func:`rate_from_angle` — the same convention from an attitude angle (difference of the
  unwrapped angle divided by the step).

Column-map file (TOML)
----------------------
::

    axis_map = "x,-y,-z"          # sensor -> body FRD, see frames.axis_map_matrix
    gyro_axis_map = "x,-y,-z"     # optional, defaults to axis_map
    yaw_rate_timing = "interval_mean"   # or "instantaneous" (samples of the rate at t_k)

    [columns]                     # canonical name (or gyro_x/y/z) = source column
    time_s = "t"
    mag_x_nT = "bx"
    ...
    [units]                       # source units per quantity
    mag = "uT"                    # nT, uT, G, mG
    angle = "deg"                 # deg, rad   (pitch, roll, ins_yaw, lat/lon stay deg)
    rate = "rad/s"                # dps, rad/s (yaw_rate and gyro_x/y/z)
    time = "ms"                   # s, ms, us

Unknown keys, column names and unit names raise :class:`~magheading.record.RecordError` naming
them.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from magheading.frames import axis_map_matrix
from magheading.record import FlightRecord, RecordError, read_frame

__all__ = [
    "MAG_UNITS_NT",
    "ANGLE_UNITS_RAD",
    "RATE_UNITS_RAD_S",
    "TIME_UNITS_S",
    "unit_factor",
    "interp_angle",
    "interp_linear",
    "euler_yaw_rate",
    "interval_mean_rate",
    "rate_from_angle",
    "read_column_map",
    "read_table",
    "apply_column_map",
    "assemble_on_mag_stamps",
]

#: nT per unit of magnetic field.
MAG_UNITS_NT: dict[str, float] = {
    "nT": 1.0,
    "uT": 1.0e3,
    "µT": 1.0e3,
    "G": 1.0e5,
    "gauss": 1.0e5,
    "mG": 100.0,
}
#: rad per unit of angle.
ANGLE_UNITS_RAD: dict[str, float] = {"deg": np.pi / 180.0, "rad": 1.0}
#: rad/s per unit of angular rate.
RATE_UNITS_RAD_S: dict[str, float] = {
    "dps": np.pi / 180.0,
    "deg/s": np.pi / 180.0,
    "rad/s": 1.0,
}
#: s per unit of time.
TIME_UNITS_S: dict[str, float] = {"s": 1.0, "ms": 1.0e-3, "us": 1.0e-6}

_UNIT_TABLES: dict[str, dict[str, float]] = {
    "mag": MAG_UNITS_NT,
    "angle": ANGLE_UNITS_RAD,
    "rate": RATE_UNITS_RAD_S,
    "time": TIME_UNITS_S,
}


def unit_factor(quantity: str, unit: str, source: str = "column map") -> float:
    """Factor converting ``unit`` of ``quantity`` to the internal unit (nT, rad, rad/s, s).

    Raises
    ------
    RecordError
        For an unknown quantity or unit name (the message lists the accepted ones).
    """
    table = _UNIT_TABLES.get(quantity)
    if table is None:
        raise RecordError(
            f"{source}: unknown unit quantity '{quantity}' (use {', '.join(_UNIT_TABLES)})"
        )
    if unit not in table:
        raise RecordError(f"{source}: unknown {quantity} unit '{unit}' (use {', '.join(table)})")
    return table[unit]


def interp_linear(t_src: ArrayLike, values: ArrayLike, t_dst: ArrayLike) -> NDArray:
    """Linear interpolation of ``values`` (shape ``(N,)`` or ``(N, m)``) onto ``t_dst``.

    Points outside ``[t_src[0], t_src[-1]]`` become NaN (no extrapolation).  NaN samples stay
    NaN in the intervals that touch them.
    """
    ts = np.asarray(t_src, float)
    td = np.asarray(t_dst, float)
    v = np.asarray(values, float)
    squeeze = v.ndim == 1
    v2 = v.reshape(len(ts), -1)
    out = np.empty((len(td), v2.shape[1]))
    for j in range(v2.shape[1]):
        out[:, j] = np.interp(td, ts, v2[:, j], left=np.nan, right=np.nan)
        bad = ~np.isfinite(v2[:, j])
        if bad.any():
            # mark outputs whose bracketing source samples include a NaN
            idx = np.clip(np.searchsorted(ts, td, side="right"), 1, len(ts) - 1)
            touch = bad[idx - 1] | bad[idx]
            out[touch, j] = np.nan
    return out[:, 0] if squeeze else out


def interp_angle(t_src: ArrayLike, angle_rad: ArrayLike, t_dst: ArrayLike) -> NDArray:
    """Resample an angle (rad) onto ``t_dst``: unwrap, interpolate linearly, re-wrap to (−π, π].

    NaN gaps split the unwrapping (each finite run is unwrapped on its own).
    """
    a = np.asarray(angle_rad, float).copy()
    fin = np.isfinite(a)
    if fin.any():
        a[fin] = np.unwrap(a[fin])
    out = interp_linear(t_src, a, t_dst)
    w = np.mod(out + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def euler_yaw_rate(
    body_rate_rad_s: ArrayLike, pitch_rad: ArrayLike, roll_rad: ArrayLike
) -> NDArray:
    """Euler heading rate ``ψ̇ = (q sin γ + r cos γ) / cos ϑ`` from body FRD rates.

    Parameters
    ----------
    body_rate_rad_s : array_like, shape (N, 3)
        ``p, q, r`` about body x, y, z, rad/s.
    pitch_rad, roll_rad : array_like, shape (N,)
        Attitude at the same instants, rad.

    Returns
    -------
    ndarray, shape (N,)
        rad/s.
    """
    w = np.asarray(body_rate_rad_s, float)
    th = np.asarray(pitch_rad, float)
    ga = np.asarray(roll_rad, float)
    return (w[:, 1] * np.sin(ga) + w[:, 2] * np.cos(ga)) / np.cos(th)


def interval_mean_rate(t_src: ArrayLike, rate: ArrayLike, t_dst: ArrayLike) -> NDArray:
    """Interval means of a sampled rate over ``(t_dst[k−1], t_dst[k]]``.

    The rate is integrated with the trapezoidal rule at its own sampling times, the integral is
    interpolated linearly at ``t_dst`` and differenced, so that
    ``∫ rate dt`` over each output interval is preserved.  Row 0 gets the instantaneous rate
    interpolated at ``t_dst[0]`` (the canonical record never uses it).  NaN rate samples are
    replaced by linear interpolation between their finite neighbours before integrating.
    """
    ts = np.asarray(t_src, float)
    r = np.asarray(rate, float).copy()
    td = np.asarray(t_dst, float)
    fin = np.isfinite(r)
    if not fin.any():
        return np.full(len(td), np.nan)
    if not fin.all():
        r[~fin] = np.interp(ts[~fin], ts[fin], r[fin])
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * np.diff(ts))])
    at = np.interp(td, ts, integral, left=np.nan, right=np.nan)
    out = np.empty(len(td))
    out[1:] = np.diff(at) / np.diff(td)
    out[0] = np.interp(td[0], ts, r, left=np.nan, right=np.nan)
    return out


def rate_from_angle(t: ArrayLike, angle_rad: ArrayLike) -> NDArray:
    """Interval-mean rate (rad/s) from a sampled angle: ``Δunwrap(angle)/Δt``; row 0 = row 1."""
    tt = np.asarray(t, float)
    a = np.unwrap(np.asarray(angle_rad, float))
    out = np.empty(len(tt))
    out[1:] = np.diff(a) / np.diff(tt)
    out[0] = out[1] if len(tt) > 1 else np.nan
    return out


# ----------------------------------------------------------------------------- column map

_TOP_KEYS = {"columns", "units", "axis_map", "gyro_axis_map", "yaw_rate_timing"}
_MAP_COLUMNS = {
    "time_s",
    "mag_x_nT",
    "mag_y_nT",
    "mag_z_nT",
    "pitch_deg",
    "roll_deg",
    "yaw_rate_dps",
    "ins_yaw_deg",
    "lat_deg",
    "lon_deg",
    "alt_m",
    "time_utc",
    "gyro_x",
    "gyro_y",
    "gyro_z",
}
_TIMINGS = ("interval_mean", "instantaneous")


def read_column_map(path: str | Path) -> dict[str, Any]:
    """Read and check a TOML column-map file (see the module docstring for the layout).

    Returns
    -------
    dict
        ``columns`` (canonical → source), ``units`` (quantity → unit name), ``axis_map``
        (3×3 ndarray), ``gyro_axis_map`` (3×3), ``yaw_rate_timing``.

    Raises
    ------
    RecordError
        Unreadable TOML, unknown keys, canonical names, quantities or unit names.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except OSError as exc:
        raise RecordError(f"{path}: cannot read column map: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise RecordError(f"{path}: not valid TOML: {exc}") from exc
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise RecordError(
            f"{path}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(_TOP_KEYS))})"
        )
    cols = raw.get("columns")
    if not isinstance(cols, Mapping) or not cols:
        raise RecordError(f"{path}: needs a non-empty [columns] table")
    bad = sorted(set(cols) - _MAP_COLUMNS)
    if bad:
        raise RecordError(
            f"{path}: unknown canonical column name(s) in [columns]: {', '.join(bad)}"
        )
    for k, v in cols.items():
        if not isinstance(v, str):
            raise RecordError(f"{path}: [columns] {k} must be a source column name (string)")
    units = raw.get("units", {})
    if not isinstance(units, Mapping):
        raise RecordError(f"{path}: [units] must be a table")
    for q, u in units.items():
        unit_factor(q, str(u), source=str(path))
    try:
        m = axis_map_matrix(raw.get("axis_map", "x,y,z"))
        mg = axis_map_matrix(raw.get("gyro_axis_map", raw.get("axis_map", "x,y,z")))
    except ValueError as exc:
        raise RecordError(f"{path}: {exc}") from exc
    timing = raw.get("yaw_rate_timing", "interval_mean")
    if timing not in _TIMINGS:
        raise RecordError(f"{path}: unknown yaw_rate_timing '{timing}' (use {', '.join(_TIMINGS)})")
    gyro = [c for c in ("gyro_x", "gyro_y", "gyro_z") if c in cols]
    if gyro and len(gyro) != 3:
        raise RecordError(f"{path}: give all of gyro_x, gyro_y, gyro_z or none")
    return {
        "columns": dict(cols),
        "units": {str(k): str(v) for k, v in units.items()},
        "axis_map": m,
        "gyro_axis_map": mg,
        "yaw_rate_timing": timing,
    }


def _read_source_table(path: Path) -> pd.DataFrame:
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            return pd.read_csv(path, comment="#")
        if suffix in (".parquet", ".pq"):
            return pd.read_parquet(path)
    except (OSError, ValueError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise RecordError(f"{path}: cannot be read as a table: {exc}") from exc
    except Exception as exc:  # pyarrow raises its own types on corrupt files
        raise RecordError(f"{path}: cannot be read ({type(exc).__name__}: {exc})") from exc
    raise RecordError(f"{path}: unknown table format '{suffix}' (use .csv or .parquet)")


def apply_column_map(
    df: pd.DataFrame, cmap: Mapping[str, Any], source: str
) -> tuple[pd.DataFrame, dict]:
    """Convert a source table to canonical columns according to a checked column map."""
    cols = cmap["columns"]
    units = cmap["units"]
    missing = [src for src in cols.values() if src not in df.columns]
    if missing:
        raise RecordError(
            f"{source}: column(s) {', '.join(repr(m) for m in missing)} named in the column "
            f"map are not in the file (it has {', '.join(map(str, df.columns[:20]))})"
        )

    def get(name: str) -> NDArray:
        s = pd.to_numeric(df[cols[name]], errors="coerce")
        bad = s.isna() & df[cols[name]].notna()
        if bad.any():
            raise RecordError(f"{source}: column '{cols[name]}' is not numeric")
        return s.to_numpy(float)

    conversions: list[str] = []
    out: dict[str, Any] = {}
    if "time_s" not in cols:
        raise RecordError(f"{source}: the column map must name a time_s column")
    f_t = unit_factor("time", units.get("time", "s"), source)
    t = get("time_s") * f_t
    t0 = float(t[0]) if len(t) else 0.0
    out["time_s"] = t - t0
    conversions.append(f"time × {f_t:g} s/{units.get('time', 's')}, minus first stamp {t0:.9g} s")

    mag_names = ("mag_x_nT", "mag_y_nT", "mag_z_nT")
    if not all(n in cols for n in mag_names):
        raise RecordError(f"{source}: the column map must name mag_x_nT, mag_y_nT and mag_z_nT")
    f_m = unit_factor("mag", units.get("mag", "nT"), source)
    mag_s = np.column_stack([get(n) for n in mag_names]) * f_m
    m_bs = cmap["axis_map"]
    mag_b = mag_s @ m_bs.T
    for i, n in enumerate(mag_names):
        out[n] = mag_b[:, i]
    conversions.append(
        f"magnetometer × {f_m:g} nT/{units.get('mag', 'nT')}, axis map {m_bs.tolist()}"
    )

    f_a = unit_factor("angle", units.get("angle", "deg"), source)
    rad2deg = 180.0 / np.pi
    for n in ("pitch_deg", "roll_deg", "ins_yaw_deg"):
        if n in cols:
            out[n] = get(n) * f_a * rad2deg
    for n in ("lat_deg", "lon_deg", "alt_m"):
        if n in cols:
            out[n] = get(n)
    if "time_utc" in cols:
        out["time_utc"] = df[cols["time_utc"]].astype(str).to_numpy()

    f_r = unit_factor("rate", units.get("rate", "dps"), source)
    if "yaw_rate_dps" in cols:
        r = get("yaw_rate_dps") * f_r
        if cmap["yaw_rate_timing"] == "instantaneous":
            r = interval_mean_rate(out["time_s"], r, out["time_s"])
            conversions.append("yaw rate samples converted to interval means (trapezoid)")
        out["yaw_rate_dps"] = r * rad2deg
    elif "gyro_x" in cols:
        if "pitch_deg" not in out or "roll_deg" not in out:
            raise RecordError(f"{source}: gyro columns need pitch_deg and roll_deg")
        w_s = np.column_stack([get(n) for n in ("gyro_x", "gyro_y", "gyro_z")]) * f_r
        w_b = w_s @ cmap["gyro_axis_map"].T
        psi_dot = euler_yaw_rate(w_b, np.radians(out["pitch_deg"]), np.radians(out["roll_deg"]))
        out["yaw_rate_dps"] = interval_mean_rate(out["time_s"], psi_dot, out["time_s"]) * rad2deg
        conversions.append(
            "gyro p,q,r → Euler heading rate (q sinγ + r cosγ)/cosϑ, interval means (trapezoid)"
        )
    conversions.append(
        f"angles {units.get('angle', 'deg')} → deg, rates {units.get('rate', 'dps')} → dps"
    )
    return pd.DataFrame(out), {"conversions": conversions}


def read_table(
    path: str | Path, *, column_map: str | Path | Mapping[str, Any] | None = None
) -> FlightRecord:
    """Read a CSV/Parquet file, canonical or mapped through a TOML column map.

    Parameters
    ----------
    path : path
        ``.csv`` or ``.parquet`` file.
    column_map : path or dict, optional
        A column-map TOML file (or the dict :func:`read_column_map` returns).  Without it the
        file must already be in the canonical format of :mod:`magheading.record`.

    Returns
    -------
    FlightRecord

    Raises
    ------
    RecordError
        Unreadable file, bad column map, missing or non-numeric columns.
    """
    path = Path(path)
    if not path.exists():
        raise RecordError(f"{path}: no such file")
    if column_map is None:
        df, meta = read_frame(path)
        meta.setdefault("source_format", "canonical")
        return FlightRecord(df, meta)
    cmap = column_map if isinstance(column_map, Mapping) else read_column_map(column_map)
    df_src = _read_source_table(path)
    df, info = apply_column_map(df_src, cmap, str(path))
    meta = {
        "source": str(path),
        "source_format": "table+column_map",
        "column_map": {k: v for k, v in cmap["columns"].items()},
        "units": dict(cmap["units"]),
        **info,
        "dropped_columns": [c for c in df_src.columns if c not in cmap["columns"].values()],
    }
    return FlightRecord(df, meta)


def assemble_on_mag_stamps(
    t_mag_s: NDArray,
    mag_body_nT: NDArray,
    *,
    t_att_s: NDArray,
    yaw_rad: NDArray | None,
    pitch_rad: NDArray,
    roll_rad: NDArray,
    t_gyro_s: NDArray | None = None,
    gyro_body_rad_s: NDArray | None = None,
    t_pos_s: NDArray | None = None,
    lat_deg: NDArray | None = None,
    lon_deg: NDArray | None = None,
    alt_m: NDArray | None = None,
    utc_epoch_s: tuple[NDArray, NDArray] | None = None,
    yaw_rate_source: str = "gyro",
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Resample attitude, rates and position onto the magnetometer's time stamps.

    Attitude angles are unwrapped and interpolated linearly; magnetometer rows outside the time
    span of the attitude are dropped (the count is returned).  ``yaw_rate_dps`` is the interval
    mean of the Euler heading rate computed from the gyro (``yaw_rate_source="gyro"``; attitude
    interpolated to the gyro stamps first) or the difference of the interpolated attitude yaw
    (``"attitude"``).  Positions are interpolated linearly (NaN outside their span).

    Parameters
    ----------
    t_mag_s : ndarray, shape (N,)
        Magnetometer stamps, s (any common origin).
    mag_body_nT : ndarray, shape (N, 3)
        Field in body FRD, nT.
    utc_epoch_s : (t_s, unix_s), optional
        Pairs of log time and UTC (seconds since 1970) used to stamp ``time_utc``.

    Returns
    -------
    DataFrame, dict
        Canonical columns (``time_s`` from the first kept row) and notes for ``meta``.
    """
    notes: dict[str, Any] = {}
    keep = (
        (t_mag_s >= t_att_s[0])
        & (t_mag_s <= t_att_s[-1])
        & np.all(np.isfinite(mag_body_nT), axis=1)
    )
    order_ok = np.r_[True, np.diff(t_mag_s) > 0]
    keep &= order_ok
    if yaw_rate_source == "gyro" and t_gyro_s is not None:
        keep &= (t_mag_s >= t_gyro_s[0]) & (t_mag_s <= t_gyro_s[-1])
    notes["dropped_mag_rows"] = int((~keep).sum())
    t = t_mag_s[keep]
    if len(t) < 2:
        raise RecordError("fewer than two magnetometer samples overlap the attitude data")
    mag = mag_body_nT[keep]
    pitch = interp_angle(t_att_s, pitch_rad, t)
    roll = interp_angle(t_att_s, roll_rad, t)
    out: dict[str, Any] = {
        "time_s": t - t[0],
        "mag_x_nT": mag[:, 0],
        "mag_y_nT": mag[:, 1],
        "mag_z_nT": mag[:, 2],
        "pitch_deg": np.degrees(pitch),
        "roll_deg": np.degrees(roll),
    }
    notes["time_origin_s"] = float(t[0])
    if yaw_rad is not None:
        yaw = interp_angle(t_att_s, yaw_rad, t)
        out["ins_yaw_deg"] = np.mod(np.degrees(yaw), 360.0)
    if yaw_rate_source == "gyro" and t_gyro_s is not None and gyro_body_rad_s is not None:
        pg = interp_angle(t_att_s, pitch_rad, t_gyro_s)
        rg = interp_angle(t_att_s, roll_rad, t_gyro_s)
        psi_dot = euler_yaw_rate(gyro_body_rad_s, pg, rg)
        out["yaw_rate_dps"] = np.degrees(interval_mean_rate(t_gyro_s, psi_dot, t))
        notes["yaw_rate"] = (
            "gyro body rates -> Euler heading rate (q sin(roll) + r cos(roll))/cos(pitch) at the "
            "gyro rate, integrated (trapezoid) and differenced at the magnetometer stamps"
        )
    elif yaw_rad is not None:
        out["yaw_rate_dps"] = np.degrees(rate_from_angle(t, np.radians(out["ins_yaw_deg"])))
        notes["yaw_rate"] = "difference of the interpolated attitude yaw over each interval"
    else:
        raise RecordError(
            "neither gyro rates nor an attitude yaw are available for the heading rate"
        )
    if t_pos_s is not None and len(t_pos_s) >= 2:
        for name, v in (("lat_deg", lat_deg), ("lon_deg", lon_deg), ("alt_m", alt_m)):
            if v is not None:
                out[name] = interp_linear(t_pos_s, v, t)
    if utc_epoch_s is not None and len(utc_epoch_s[0]) >= 1:
        tl, tu = (np.asarray(x, float) for x in utc_epoch_s)
        if len(tl) >= 2:
            slope, icpt = np.polyfit(tl - tl[0], tu, 1)
            unix = icpt + slope * (t - tl[0])
        else:
            unix = tu[0] + (t - tl[0])
        out["time_utc"] = (
            pd.to_datetime(unix, unit="s", utc=True).strftime("%Y-%m-%dT%H:%M:%S.%fZ").to_numpy()
        )
    notes["resampling"] = (
        "attitude unwrapped and interpolated linearly onto the magnetometer stamps; "
        "positions interpolated linearly"
    )
    return pd.DataFrame(out), notes
