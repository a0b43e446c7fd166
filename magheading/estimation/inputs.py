"""Filter inputs prepared from a flight record, and the field-model priors along the track."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from datetime import date, datetime

import numpy as np

from ..frames import axis_map_matrix, wrap_angle
from ..record import FlightRecord, RecordError

__all__ = ["FieldPrior", "FilterInputs", "SiteOverride", "prepare_inputs", "field_prior", "slice_inputs"]


@dataclass(frozen=True)
class SiteOverride:
    """Position and date to use when the log has none (or to override it).

    Attributes
    ----------
    lat_deg, lon_deg : float | None
        Geodetic position, degrees.
    alt_m : float | None
        Height above the WGS84 ellipsoid, m.
    date : date | None
        Date for the main-field model.
    """

    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    date: date | None = None


@dataclass(frozen=True)
class FieldPrior:
    """Main field (plus anomaly) along the track.

    Attributes
    ----------
    declination_rad, inclination_rad, total_nT : ndarray (N,)
        Model values at each sample.
    model : str
        Which model produced them (and whether an anomaly map was added).
    declination_sigma_rad : ndarray (N,) | None
        One-sigma uncertainty of the declination (:func:`~magheading.field.main.declination_sigma_deg`:
        the WMM error model without a map; main field + map + temporal variation with one).
    """

    declination_rad: np.ndarray
    inclination_rad: np.ndarray
    total_nT: np.ndarray
    model: str = ""
    declination_sigma_rad: np.ndarray | None = None


@dataclass(frozen=True)
class FilterInputs:
    """Everything the filter kernels read, one row per record sample.

    Attributes
    ----------
    time_s, dt_s : ndarray (N,)
        Time and interval ending at the sample (``dt_s[0] = 0``).
    mag_nT : ndarray (N, 3)
        Magnetometer in body axes (axis map applied).
    pitch_rad, roll_rad : ndarray (N,)
    rates_rad_s : ndarray (N, 3)
        Heading-rate input, pitch and roll rates (the lag term): means over the interval ending
        at the sample, rad/s.
    increments : ndarray (N, 3)
        Known model increments over each interval: heading (−ΔD), inclination, field.
    prior : FieldPrior
    ins_yaw_rad : ndarray (N,) | None
        INS heading when the log has it.
    """

    time_s: np.ndarray
    dt_s: np.ndarray
    mag_nT: np.ndarray
    pitch_rad: np.ndarray
    roll_rad: np.ndarray
    rates_rad_s: np.ndarray
    increments: np.ndarray
    prior: FieldPrior
    ins_yaw_rad: np.ndarray | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    def __len__(self) -> int:
        return len(self.time_s)


def _record_date(record: FlightRecord, site: SiteOverride) -> date:
    if site.date is not None:
        return site.date
    if "time_utc" in record.data.columns:
        first = record.data["time_utc"].iloc[0]
        try:
            return datetime.fromisoformat(str(first).replace("Z", "+00:00")).date()
        except ValueError as exc:
            raise RecordError(f"time_utc value {first!r} is not ISO 8601") from exc
    for key in ("start_utc", "date"):
        if key in record.meta:
            return datetime.fromisoformat(str(record.meta[key]).replace("Z", "+00:00")).date()
    raise RecordError(
        "the log has no date (no time_utc column or start_utc metadata): pass --date YYYY-MM-DD"
    )


def field_prior(
    lat_deg: np.ndarray,
    lon_deg: np.ndarray,
    alt_m: np.ndarray,
    when: date,
    model: str = "auto",
    anomaly: object | None = None,
) -> FieldPrior:
    """Main field (+ optional anomaly grid) along a track.

    Parameters
    ----------
    lat_deg, lon_deg, alt_m : ndarray (N,)
        Track, degrees and metres above the ellipsoid.
    when : date
    model : str
        ``"wmm2025"``, ``"igrf14"`` or ``"auto"``.
    anomaly : AnomalyGrid | None
        Crustal anomaly with vector components (see :mod:`magheading.field.anomaly`).
    """
    from ..field.main import FieldModel, decimal_year, declination_sigma_deg, main_field

    mf = main_field(lat_deg, lon_deg, alt_m, decimal_year(when), FieldModel(model))
    ned = np.array(mf.vector_ned_nT, dtype=float).reshape(-1, 3)
    name = f"{FieldModel(model).value}"
    dec_main = np.arctan2(ned[:, 1], ned[:, 0])
    if anomaly is not None:
        ned = ned + anomaly.sample_ned(lat_deg, lon_deg, alt_m)  # type: ignore[attr-defined]
        name += f"+{getattr(anomaly, 'name', 'anomaly')}"
    horiz = np.hypot(ned[:, 0], ned[:, 1])
    dec = np.arctan2(ned[:, 1], ned[:, 0])
    dec_anom = None if anomaly is None else np.degrees(wrap_angle(dec - dec_main))
    return FieldPrior(
        declination_rad=dec,
        inclination_rad=np.arctan2(ned[:, 2], horiz),
        total_nT=np.linalg.norm(ned, axis=1),
        model=name,
        declination_sigma_rad=np.radians(declination_sigma_deg(horiz, dec_anom)),
    )


def _interval_rate(angle: np.ndarray, dt: np.ndarray) -> np.ndarray:
    d = np.zeros_like(angle)
    d[1:] = wrap_angle(np.diff(angle))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(dt > 0, d / np.where(dt > 0, dt, 1.0), 0.0)
    return out


def prepare_inputs(
    record: FlightRecord,
    *,
    site: SiteOverride | None = None,
    field_model: str = "auto",
    anomaly: object | None = None,
    axis_map: str | None = None,
    prior: FieldPrior | None = None,
) -> FilterInputs:
    """Turn a canonical record into filter inputs.

    The heading-rate input is ``yaw_rate_dps`` when present (SPEC §1 interval-mean convention),
    otherwise the increments of ``ins_yaw_deg``.  Positions missing from the log come from
    ``site``; a constant position is used when the log has none at all.

    Raises
    ------
    RecordError
        No position or date available, or non-finite attitude/rate samples that cannot be used.
    """
    site = site or SiteOverride()
    df = record.data
    if prior is not None and len(prior.total_nT) != len(record):
        raise ValueError(f"prior has {len(prior.total_nT)} samples, the record {len(record)}")
    t = record.time_s
    n = len(t)
    dt = np.zeros(n)
    dt[1:] = np.diff(t)
    mag = record.mag_nT
    notes: list[str] = []
    if axis_map is not None:
        m = axis_map_matrix(axis_map)
        mag = mag @ m.T
        notes.append(f"axis map {axis_map} applied")
    pitch = np.radians(record.column("pitch_deg"))
    roll = np.radians(record.column("roll_deg"))
    ins_yaw = np.radians(record.column("ins_yaw_deg")) if "ins_yaw_deg" in df else None
    if "yaw_rate_dps" in df:
        yaw_rate = np.radians(record.column("yaw_rate_dps"))
        yaw_rate[0] = 0.0
    elif ins_yaw is not None:
        yaw_rate = _interval_rate(ins_yaw, dt)
        notes.append("heading rate from increments of ins_yaw_deg")
    else:  # validate_frame guarantees one of them
        raise RecordError("record has neither yaw_rate_dps nor ins_yaw_deg")
    # pitch and roll rates (used only by the lag/delay term) of the interval ending at each
    # sample, aligned with the heading rate; the engine takes those of the interval before
    # when FilterConfig.lag_rate_delay_samples = 1 (the default until 2026-12-21: one sample
    # late, hundreds of nT at every roll-in at 10 Hz)
    pitch_rate = _interval_rate(pitch, dt)
    roll_rate = _interval_rate(roll, dt)
    bad_att = ~(np.isfinite(pitch) & np.isfinite(roll))
    if bad_att.any():
        notes.append(f"{int(bad_att.sum())} samples without attitude: measurement skipped")
        mag = mag.copy()
        mag[bad_att] = np.nan
        pitch = np.where(bad_att, 0.0, pitch)
        roll = np.where(bad_att, 0.0, roll)
    for arr in (pitch_rate, roll_rate):
        arr[~np.isfinite(arr)] = 0.0
    bad_rate = ~np.isfinite(yaw_rate)
    if bad_rate.any():
        notes.append(f"{int(bad_rate.sum())} samples without heading rate: rate held at 0")
        yaw_rate = np.where(bad_rate, 0.0, yaw_rate)

    def _pos(col: str, override: float | None) -> np.ndarray | None:
        if override is not None:
            return np.full(n, float(override))
        if col in df:
            v = record.column(col)
            if np.isfinite(v).any():
                ok = np.isfinite(v)
                return np.interp(t, t[ok], v[ok])
        return None

    lat = _pos("lat_deg", site.lat_deg)
    lon = _pos("lon_deg", site.lon_deg)
    alt = _pos("alt_m", site.alt_m)
    if lat is None or lon is None:
        raise RecordError(
            f"{record.meta.get('source', 'record')}: no position (lat_deg/lon_deg) in the log: "
            "pass --lat and --lon (and --alt)"
        )
    if alt is None:
        alt = np.zeros(n)
        notes.append("no altitude: 0 m above the ellipsoid assumed")
    if prior is None:
        prior = field_prior(lat, lon, alt, _record_date(record, site), field_model, anomaly)
    inc = np.zeros((n, 3))
    inc[1:, 0] = -wrap_angle(np.diff(prior.declination_rad))
    inc[1:, 1] = np.diff(prior.inclination_rad)
    inc[1:, 2] = np.diff(prior.total_nT)
    return FilterInputs(
        time_s=t,
        dt_s=dt,
        mag_nT=np.ascontiguousarray(mag, dtype=float),
        pitch_rad=np.ascontiguousarray(pitch),
        roll_rad=np.ascontiguousarray(roll),
        rates_rad_s=np.ascontiguousarray(np.column_stack([yaw_rate, pitch_rate, roll_rate])),
        increments=inc,
        prior=prior,
        ins_yaw_rad=ins_yaw,
        notes=tuple(notes),
    )


def slice_inputs(inputs: FilterInputs, sl: slice) -> FilterInputs:
    """Rows ``sl`` of ``inputs`` (the field prior sliced along; arrays contiguous copies)."""
    pr = inputs.prior

    def cut(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a[sl]).copy()

    prior = replace(pr, declination_rad=cut(pr.declination_rad),
                    inclination_rad=cut(pr.inclination_rad), total_nT=cut(pr.total_nT),
                    declination_sigma_rad=(None if pr.declination_sigma_rad is None
                                           else cut(pr.declination_sigma_rad)))
    return replace(
        inputs, time_s=cut(inputs.time_s), dt_s=cut(inputs.dt_s), mag_nT=cut(inputs.mag_nT),
        pitch_rad=cut(inputs.pitch_rad), roll_rad=cut(inputs.roll_rad),
        rates_rad_s=cut(inputs.rates_rad_s), increments=cut(inputs.increments), prior=prior,
        ins_yaw_rad=None if inputs.ins_yaw_rad is None else cut(inputs.ins_yaw_rad))
