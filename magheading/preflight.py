"""Pre-flight checks of a log beyond the record contract: the mistakes that make ``estimate``
fail or go wrong, each with what ``estimate`` will do with it.

:func:`magheading.record.validate_frame` checks the format (columns, types, time order, gross
units).  :func:`check_flight` compares the data with the world: the field magnitude and the
inclination the magnetometer and attitude give against the main-field model at the log's
position and date (nT/µT/milligauss/gauss mix-ups, attitude in radians, axis sign errors),
position and attitude ranges, whether a position and a date are there at all, leading or
trailing rows without magnetometer or attitude, and duplicated or backward timestamps, gaps
(which :mod:`magheading.cleaning` repairs: the finding says how).
"""

from __future__ import annotations

import enum
import itertools
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import date, datetime
from typing import Any

import numpy as np
import pandas as pd

from .frames import level_components

__all__ = ["Severity", "Finding", "check_flight"]

#: Within this factor of the model the field magnitude is taken as in nT (a carrier field of a
#: few thousand nT and an unmapped anomaly stay well inside it).
FIELD_RATIO_OK = 1.5
#: Inclination differences (deg) above which the log disagrees with the model.
INCLINATION_WARN_DEG = 10.0
#: Unit mix-ups recognised from |B| / F: factor → (unit name, what to multiply by).
_UNIT_FACTORS: tuple[tuple[float, str, str], ...] = (
    (1e-5, "gauss", "1e5"),
    (1e-4, "10 µT (or mT×10)", "1e4"),
    (1e-3, "µT", "1000"),
    (1e-2, "milligauss", "100"),
    (1e3, "pT", "1e-3"),
)


class Severity(enum.StrEnum):
    """``error``: estimate refuses or its result is wrong; ``warning``: handled or suspect."""

    ERROR = "error"
    WARNING = "warning"
    INFO = "info"


@dataclass(frozen=True)
class Finding:
    """One problem found, and what ``magheading estimate`` does with it."""

    severity: Severity
    problem: str
    estimate: str

    def line(self) -> str:
        label = "ERROR" if self.severity is Severity.ERROR else self.severity.value
        return f"{label}: {self.problem}\n    estimate: {self.estimate}"


def _finite_col(df: pd.DataFrame, col: str) -> np.ndarray | None:
    if col not in df.columns:
        return None
    v = pd.to_numeric(df[col], errors="coerce").to_numpy(float)
    return v if np.isfinite(v).any() else None


def _log_date(df: pd.DataFrame, meta: Mapping[str, Any]) -> date | None:
    vals: list[Any] = []
    if "time_utc" in df.columns:
        vals += list(df["time_utc"].dropna().iloc[:1])
    vals += [meta[k] for k in ("start_utc", "date") if meta.get(k)]
    for v in vals:
        try:
            return datetime.fromisoformat(str(v).replace("Z", "+00:00")).date()
        except ValueError:
            continue
    return None


def _run_length(bad: np.ndarray) -> int:
    """Number of leading True values."""
    idx = np.flatnonzero(~bad)
    return int(bad.size if idx.size == 0 else idx[0])


def _inclination_deg(mag: np.ndarray, pitch_rad: np.ndarray, roll_rad: np.ndarray) -> np.ndarray:
    h = level_components(mag, pitch_rad, roll_rad)
    return np.degrees(np.arctan2(h[:, 2], np.hypot(h[:, 0], h[:, 1])))


def _axis_map(signs: tuple[float, ...]) -> str:
    return ",".join(("-" if s < 0 else "") + a for s, a in zip(signs, "xyz", strict=True))


def check_flight(
    df: pd.DataFrame,
    meta: Mapping[str, Any] | None = None,
    *,
    source: str = "record",
    lat_deg: float | None = None,
    lon_deg: float | None = None,
    alt_m: float | None = None,
    when: date | None = None,
    field_model: str = "auto",
) -> list[Finding]:
    """Check a log against the field model and the conventions; see the module docstring.

    Parameters
    ----------
    df : DataFrame
        The table as read (it may break the record contract in ways cleaning repairs).
    meta : mapping, optional
        Its metadata (``start_utc`` / ``date`` give the date when there is no ``time_utc``).
    source : str
        Name used in messages.
    lat_deg, lon_deg, alt_m, when : optional
        The site options of ``estimate`` (used instead of the log's position and date).
    field_model : str
        ``auto``, ``wmm2025`` or ``igrf14``.

    Returns
    -------
    list of Finding
        In the order: site, units, attitude, inclination, NaN at the ends, time.
    """
    from .field.main import FieldModelError, decimal_year, main_field

    meta = meta or {}
    out: list[Finding] = []
    n = len(df)
    if n == 0:
        return out
    mag_cols = ["mag_x_nT", "mag_y_nT", "mag_z_nT"]
    have_mag = all(c in df.columns for c in mag_cols)
    mag = (df[mag_cols].apply(pd.to_numeric, errors="coerce").to_numpy(float)
           if have_mag else np.full((n, 3), np.nan))
    pitch = _finite_col(df, "pitch_deg")
    roll = _finite_col(df, "roll_deg")
    pitch = np.full(n, np.nan) if pitch is None else pitch
    roll = np.full(n, np.nan) if roll is None else roll

    # --- position and date
    lat = np.full(n, float(lat_deg)) if lat_deg is not None else _finite_col(df, "lat_deg")
    lon = np.full(n, float(lon_deg)) if lon_deg is not None else _finite_col(df, "lon_deg")
    alt = np.full(n, float(alt_m)) if alt_m is not None else _finite_col(df, "alt_m")
    site_ok = True
    if lat is None or lon is None:
        site_ok = False
        out.append(Finding(Severity.ERROR, f"{source}: no position (no lat_deg/lon_deg values)",
                           "refuses to start: pass --lat DEG --lon DEG (and --alt M)"))
    else:
        bad = (np.abs(lat) > 90.0) | (np.abs(lon) > 360.0)
        if np.nanmax(np.where(bad, 1.0, 0.0)) > 0:
            site_ok = False
            out.append(Finding(Severity.ERROR, f"{source}: position outside lat ±90°, lon ±360° "
                               f"({int(np.nansum(bad))} rows)",
                               "cannot evaluate the field model there: fix lat_deg/lon_deg"))
        elif (np.nanmax(np.abs(lat)) <= np.pi / 2 and np.nanmax(np.abs(lon)) <= np.pi
              and np.nanmax(np.abs(lat)) + np.nanmax(np.abs(lon)) > 0.05):
            out.append(Finding(Severity.WARNING,
                               f"{source}: lat_deg {np.nanmedian(lat):.4g}, lon_deg "
                               f"{np.nanmedian(lon):.4g} are within ±π/2, ±π: radians? "
                               f"(as radians: {np.degrees(np.nanmedian(lat)):.2f}°, "
                               f"{np.degrees(np.nanmedian(lon)):.2f}°)",
                               "uses them as degrees (the field checks below say whether the "
                               "field there matches)"))
    day = when if when is not None else _log_date(df, meta)
    if day is None:
        site_ok = False
        out.append(Finding(Severity.ERROR, f"{source}: no date (no time_utc column, no "
                           "start_utc/date metadata)", "refuses to start: pass --date YYYY-MM-DD"))

    # --- attitude ranges and units
    att_ok = np.isfinite(pitch) & np.isfinite(roll)
    if np.abs(roll[np.isfinite(roll)]).max(initial=0.0) > 180.0:
        out.append(Finding(Severity.ERROR, f"{source}: roll_deg outside ±180°",
                           "refuses the log (record contract): fix roll_deg"))
    use = att_ok & np.isfinite(mag).all(axis=1)
    radians_attitude = False
    if use.sum() >= 10:
        p_deg, r_deg = pitch[use], roll[use]
        inc_deg = _inclination_deg(mag[use], np.radians(p_deg), np.radians(r_deg))
        span = max(np.abs(p_deg).max(), np.abs(r_deg).max())
        if span <= np.pi / 2 + 1e-9 and span > 0.05:
            inc_rad = _inclination_deg(mag[use], p_deg, r_deg)
            if np.std(inc_rad) < 0.5 * np.std(inc_deg):
                radians_attitude = True
                out.append(Finding(
                    Severity.ERROR,
                    f"{source}: pitch_deg/roll_deg look like radians (they stay within ±π/2; read "
                    f"as radians the tilt-compensated inclination varies {np.std(inc_rad):.2g}° "
                    f"rms instead of {np.std(inc_deg):.2g}°)",
                    "would use them as degrees: heading and coefficients wrong; convert to "
                    "degrees (convert --column-map with a unit) before estimating"))
                inc_deg = inc_rad

    # --- the field model at the site
    if site_ok and lat is not None and lon is not None and day is not None and use.sum() >= 10:
        k = int(np.flatnonzero(np.isfinite(lat) & np.isfinite(lon))[0])
        h = float(alt[k]) if alt is not None and np.isfinite(alt[k]) else 0.0
        try:
            el = main_field(float(lat[k]), float(lon[k]), h, float(decimal_year(day)),
                            field_model).as_dict_deg()
        except FieldModelError as exc:
            out.append(Finding(Severity.ERROR, f"{source}: field model: {exc}",
                               "refuses to start: check the site and date"))
            return out + _time_and_ends(df, mag, att_ok, source)
        f_model, i_model = float(el["F_nT"]), float(el["I_deg"])
        where = f"at {float(lat[k]):.3f}°, {float(lon[k]):.3f}°, {h:.0f} m, {day.isoformat()}"
        norm = float(np.median(np.linalg.norm(mag[use], axis=1)))
        ratio = norm / f_model
        if not 1 / FIELD_RATIO_OK <= ratio <= FIELD_RATIO_OK:
            unit = next(((u, m) for fct, u, m in _UNIT_FACTORS
                         if 1 / FIELD_RATIO_OK <= ratio / fct <= FIELD_RATIO_OK), None)
            if unit is not None:
                out.append(Finding(Severity.ERROR,
                                   f"{source}: median |B| {norm:.4g} against the model's "
                                   f"{f_model:.0f} nT {where}: the magnetometer looks like "
                                   f"{unit[0]}, not nT (multiply by {unit[1]})",
                                   "refuses or fits nonsense coefficients: convert to nT"))
            else:
                out.append(Finding(Severity.ERROR,
                                   f"{source}: median |B| {norm:.0f} nT is {ratio:.2f} × the "
                                   f"model's {f_model:.0f} nT {where}: wrong position or date, "
                                   "a wrong scale, or a carrier field larger than the Earth's",
                                   "starts from the model's field and fits the difference as "
                                   "carrier field: expect a biased or gated (unreliable) run"))
        if not radians_attitude:
            inc_meas = float(np.median(inc_deg))
            diff = inc_meas - i_model
            if abs(diff) > INCLINATION_WARN_DEG:
                best = None
                for signs in itertools.product((1.0, -1.0), repeat=3):
                    if signs == (1.0, 1.0, 1.0):
                        continue
                    inc_s = _inclination_deg(mag[use] * np.array(signs), np.radians(pitch[use]),
                                             np.radians(roll[use]))
                    score = abs(float(np.median(inc_s)) - i_model) + float(np.std(inc_s))
                    if best is None or score < best[0]:
                        best = (score, signs, float(np.median(inc_s)))
                hint = ""
                if best is not None and best[0] < 0.5 * (abs(diff) + float(np.std(inc_deg))):
                    hint = (f"; with --axis-map {_axis_map(best[1])} it would be "
                            f"{best[2]:.1f}°: an axis sign error?")
                out.append(Finding(
                    Severity.ERROR,
                    f"{source}: inclination from the magnetometer and attitude {inc_meas:.1f}° "
                    f"against the model's {i_model:.1f}° {where}{hint or ': wrong axis map, site or attitude?'}",
                    "starts from the model's inclination and cannot reconcile the two: the "
                    "heading is wrong or the run unreliable (exit code 3); fix the axes or site"))
    return out + _time_and_ends(df, mag, att_ok, source)


def _time_and_ends(df: pd.DataFrame, mag: np.ndarray, att_ok: np.ndarray,
                   source: str) -> list[Finding]:
    out: list[Finding] = []
    n = len(df)
    mag_ok = np.isfinite(mag).all(axis=1)
    t = pd.to_numeric(df["time_s"], errors="coerce").to_numpy(float) if "time_s" in df else None
    both = mag_ok & att_ok
    if not both.any():
        out.append(Finding(Severity.ERROR, f"{source}: no row has both a magnetometer sample "
                           "and an attitude", "refuses the log"))
        return out
    for what, ok in (("magnetometer", mag_ok), ("attitude (pitch/roll)", att_ok)):
        lead = _run_length(~ok)
        trail = _run_length(~ok[::-1])
        if lead:
            span = f" ({t[0]:.2f}–{t[lead - 1]:.2f} s)" if t is not None else ""
            out.append(Finding(Severity.WARNING,
                               f"{source}: the first {lead} rows{span} have no {what}",
                               f"flags them (fault column) and starts the filter at row "
                               f"{_run_length(~both)}, the first with magnetometer and attitude"))
        if trail and trail < n:
            span = f" ({t[n - trail]:.2f}–{t[-1]:.2f} s)" if t is not None else ""
            out.append(Finding(Severity.WARNING,
                               f"{source}: the last {trail} rows{span} have no {what}",
                               "flags them; the filter only predicts over them (heading from "
                               "the rate, σ growing)"))
    if t is not None:
        dt = np.diff(t)
        dup = int(np.sum(dt == 0))
        back = int(np.sum(dt < 0))
        if dup:
            rows = ", ".join(str(i + 1) for i in np.flatnonzero(dt == 0)[:5])
            out.append(Finding(Severity.WARNING,
                               f"{source}: {dup} duplicated timestamps (rows {rows}"
                               f"{', …' if dup > 5 else ''})",
                               "drops each duplicate (its output row repeats the estimate of "
                               "the row before) and counts them in the summary"))
        if back:
            out.append(Finding(Severity.WARNING, f"{source}: time goes backwards {back} times",
                               "drops out-of-order rows; a sustained jump back is a clock reset "
                               "where the filter restarts"))
        fin = dt[np.isfinite(dt) & (dt > 0)]
        if fin.size:
            gaps = int(np.sum(dt > 3.0 * float(np.median(fin))))
            if gaps:
                out.append(Finding(Severity.INFO, f"{source}: {gaps} gaps in time",
                                   "keeps the time as is and restarts the filter after a gap "
                                   "long enough to leave the heading unverified"))
    return out
