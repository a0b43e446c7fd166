"""Compass deviation card for maintenance: from identified Poisson coefficients to a placard.

What this module computes (rendering is in :mod:`magheading.analysis.card_render`):

* the **deviation of the uncompensated fluxgate heading channel** in level flight on every
  heading, exactly, from the coefficients ``(A, p)`` at the site's inclination ``I`` and field
  ``T`` (a level fluxgate reads ``ψ_c = atan2(−r_y, r_x)`` of ``r = (I₃ + A) H + p``), with its
  ±2σ band from the coefficient covariance (first-order propagation through the analytic
  Jacobian of the curve);
* the classical coefficients **A–E** as the least-squares Fourier coefficients of that exact
  curve over the headings, with their σ, beside the approximate closed forms of SPEC §3
  (:func:`magheading.deviation.deviation_coefficients`);
* the **residual deviation after in-flight compensation** (the compensated heading of
  ``(I + Â)⁻¹ (r − p̂)``): zero at the estimate, with its σ from the coefficient covariance, and
  the residual a classical compensator leaves (A rotated out, B and C cancelled by magnets);
* the **correction card** in FOR/STEER form (FOR = magnetic heading wanted, STEER = compass
  reading to fly) at 30° and 45° steps;
* **limit checks** (14 CFR 25.1327/29.1327 ≤ 10°, 25.1547 / 23.1547 placard increments, a
  slaved heading system's ±2°, a remote compass's 1° index error), pass or fail;
* optional sections: a **ground swing** fit (A–E by least squares with standard errors) and its
  comparison with the in-flight curve, the **interference** of switched electrical loads from
  the switching filter's jump estimates, and the **drift** against an earlier card.

Sign convention
---------------
Everywhere here ``deviation = magnetic heading − compass heading`` (degrees, east positive): add
the deviation to the compass reading to get the magnetic heading.  :data:`SIGN_CONVENTION` is
the sentence written into every output.

Verdicts are conservative: a check passes when its value **plus** ``band_sigmas`` standard
deviations is within the limit (the 95 % upper bound for the default 2σ).

Units: inside nT and rad; degrees only in the fields named ``_deg``.
"""

from __future__ import annotations

import datetime as _dt
import enum
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from ..deviation import deviation_coefficients, exact_deviation
from ..frames import wrap_angle, wrap_deg_360
from ..record import COEFF_NAMES, FlightRecord

__all__ = [
    "SIGN_CONVENTION",
    "SCHEMA",
    "PARAMETER_NAMES",
    "CardError",
    "CovarianceKind",
    "SiteSource",
    "DriftVerdict",
    "Site",
    "Carrier",
    "CardOptions",
    "FourierTerms",
    "CardRow",
    "CorrectionCard",
    "LimitCheck",
    "Swing",
    "SwingFit",
    "SwingComparison",
    "CarrierStep",
    "StepCheck",
    "Interference",
    "PreviousCard",
    "Drift",
    "DeviationCard",
    "site_from_field_model",
    "site_from_record",
    "record_date",
    "site_from_carrier",
    "carrier_from_estimate",
    "carrier_from_table",
    "carrier_from_calibration",
    "load_carrier",
    "identify",
    "deviation_curve_with_sigma",
    "compass_reading_deg",
    "read_swing",
    "fit_swing",
    "compare_swing",
    "steps_from_events",
    "read_events",
    "interference",
    "read_previous",
    "drift",
    "deviation_card",
]

#: The sign convention, stated in every output.
SIGN_CONVENTION = (
    "deviation = magnetic heading - compass heading (degrees, east positive): add the deviation "
    "to the compass reading to get the magnetic heading; FOR = magnetic heading wanted, "
    "STEER = compass reading to fly"
)
#: Identifier of the card JSON layout.
SCHEMA = "magheading.card/1"
#: Order of the parameter vector of a :class:`Carrier` covariance: the 12 Poisson coefficients,
#: then the inclination (rad) and the total field (nT) the curve is evaluated at.
PARAMETER_NAMES: tuple[str, ...] = (*COEFF_NAMES, "P_nT", "Q_nT", "R_nT", "inclination",
                                    "field_nT")
_N = len(PARAMETER_NAMES)
_COEF_COLUMNS = (*COEFF_NAMES, "P_nT", "Q_nT", "R_nT")
_TERMS = ("A", "B", "C", "D", "E")
_MONTH_DAYS = 365.25 / 12.0


class CardError(ValueError):
    """Bad input to the card computations (the message names the file, key or argument)."""


class CovarianceKind(str, enum.Enum):
    """What is known about the coefficient uncertainty."""

    FULL = "full"  # full covariance (filter state, smoother, calibrate JSON)
    DIAGONAL = "diagonal"  # sigmas only (estimate table): correlations ignored
    NONE = "none"  # coefficients given as exact (no uncertainty)


class SiteSource(str, enum.Enum):
    """Where the inclination and field of the card come from."""

    FIELD_MODEL = "field_model"  # main-field model at a given position and date
    ESTIMATE = "estimate"  # the estimator's own I and T (with their covariance)
    GIVEN = "given"  # values given directly (tests, scripts)


class DriftVerdict(str, enum.Enum):
    """Outcome of a comparison with an earlier card."""

    NO_SIGNIFICANT_CHANGE = "no_significant_change"
    CHANGED_WITHIN_LIMIT = "changed_within_limit"
    SWING_WARRANTED = "swing_warranted"
    INCONCLUSIVE = "inconclusive"


# ------------------------------------------------------------------ site and carrier


@dataclass(frozen=True)
class Site:
    """Earth field at which the card is computed.

    Attributes
    ----------
    inclination_rad : float
        Inclination ``I``, rad, positive down.
    total_nT : float
        Total intensity ``T``, nT.
    source : SiteSource
    lat_deg, lon_deg : float | None
        Position, degrees (None when unknown).
    alt_m : float | None
        Height above the WGS84 ellipsoid, m.
    date : datetime.date | None
    declination_rad : float | None
        Declination, rad, east positive (for the record; the card is magnetic).
    model : str
        Field model (or estimate) that gave ``I`` and ``T``.
    """

    inclination_rad: float
    total_nT: float
    source: SiteSource = SiteSource.GIVEN
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    date: _dt.date | None = None
    declination_rad: float | None = None
    model: str = ""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.total_nT) and self.total_nT > 0):
            raise CardError(f"site total_nT must be > 0, got {self.total_nT}")
        if not (np.isfinite(self.inclination_rad)
                and abs(self.inclination_rad) < np.radians(89.0)):
            raise CardError(f"site inclination {np.degrees(self.inclination_rad):g}° leaves "
                            "too little horizontal field for a compass (|I| must be < 89°)")

    @property
    def horizontal_nT(self) -> float:
        """Horizontal intensity ``T cos I``, nT."""
        return float(self.total_nT * np.cos(self.inclination_rad))

    @property
    def vertical_nT(self) -> float:
        """Vertical intensity ``T sin I``, nT (positive down)."""
        return float(self.total_nT * np.sin(self.inclination_rad))


@dataclass(frozen=True)
class Carrier:
    """Identified Poisson coefficients with their uncertainty.

    Attributes
    ----------
    A : ndarray, shape (3, 3)
        Induced coefficients (dimensionless, body axes).
    p_nT : ndarray, shape (3,)
        Permanent field ``[P, Q, R]``, nT.
    covariance : ndarray, shape (14, 14)
        Covariance of ``[a … k, P, Q, R, I, T]`` (:data:`PARAMETER_NAMES`; nT² for ``p`` and
        ``T``, rad² for ``I``).  The ``I``/``T`` rows are used only when the site is the
        estimate's own (:attr:`SiteSource.ESTIMATE`); they are zero when unknown.
    covariance_kind : CovarianceKind
    source : str
        Where the coefficients came from (file, row, time), for the card.
    inclination_rad, total_nT : float | None
        The estimator's own ``I`` and ``T`` at that point (None when the source has none).
    time_s : float | None
        Record time of the estimate, s.
    """

    A: NDArray[np.float64]
    p_nT: NDArray[np.float64]
    covariance: NDArray[np.float64]
    covariance_kind: CovarianceKind
    source: str = ""
    inclination_rad: float | None = None
    total_nT: float | None = None
    time_s: float | None = None

    def __post_init__(self) -> None:
        a = np.asarray(self.A, dtype=float)
        p = np.asarray(self.p_nT, dtype=float)
        c = np.asarray(self.covariance, dtype=float)
        if a.shape != (3, 3) or p.shape != (3,) or c.shape != (_N, _N):
            raise CardError(f"carrier {self.source or ''}: A must be (3, 3), p_nT (3,) and the "
                            f"covariance ({_N}, {_N}); got {a.shape}, {p.shape}, {c.shape}")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(p)) and np.all(np.isfinite(c))):
            raise CardError(f"carrier {self.source or ''}: coefficients or covariance contain "
                            "NaN or inf")
        object.__setattr__(self, "A", a)
        object.__setattr__(self, "p_nT", p)
        object.__setattr__(self, "covariance", 0.5 * (c + c.T))
        object.__setattr__(self, "covariance_kind", CovarianceKind(self.covariance_kind))

    @classmethod
    def exact(cls, A: ArrayLike, p_nT: ArrayLike, source: str = "given") -> Carrier:
        """Coefficients taken as exact (no uncertainty), e.g. a simulation's truth."""
        return cls(np.asarray(A, float), np.asarray(p_nT, float), np.zeros((_N, _N)),
                   CovarianceKind.NONE, source)

    @property
    def theta(self) -> NDArray[np.float64]:
        """The 12 coefficients ``[a … k, P, Q, R]``."""
        return np.r_[self.A.ravel(), self.p_nT]

    @property
    def sigma(self) -> NDArray[np.float64]:
        """σ of ``[a … k, P, Q, R, I, T]``, shape (14,)."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))


def _coerce_date(when: _dt.date | str | None) -> _dt.date | None:
    if when is None or isinstance(when, _dt.date):
        return when
    try:
        return _dt.date.fromisoformat(str(when)[:10])
    except ValueError:
        raise CardError(f"date {when!r} is not YYYY-MM-DD") from None


def site_from_field_model(lat_deg: float, lon_deg: float, alt_m: float, date: _dt.date | str,
                          model: str = "auto") -> Site:
    """Site from the main-field model at one position and date.

    Parameters
    ----------
    lat_deg, lon_deg : float
        Geodetic position, degrees.
    alt_m : float
        Height above the WGS84 ellipsoid, m.
    date : datetime.date or str (YYYY-MM-DD)
    model : str
        ``wmm2025``, ``igrf14`` or ``auto`` (case-insensitive).

    Returns
    -------
    Site
        ``I``, ``T`` and ``D`` of the model (its own uncertainty is not propagated).
    """
    from ..estimation.inputs import field_prior

    when = _coerce_date(date)
    if when is None:
        raise CardError("site: a date is needed for the field model (--date YYYY-MM-DD)")
    try:
        prior = field_prior(np.array([float(lat_deg)]), np.array([float(lon_deg)]),
                            np.array([float(alt_m)]), when, str(model).strip().lower())
    except ValueError as exc:
        raise CardError(f"site: {exc}") from exc
    name = prior.model
    if name == "auto":
        from ..field.main import FieldModel, decimal_year, model_validity

        lo, hi = model_validity(FieldModel.WMM2025)
        name = "wmm2025" if lo <= float(decimal_year(when)) < hi else "igrf14"
    return Site(inclination_rad=float(prior.inclination_rad[0]),
                total_nT=float(prior.total_nT[0]), source=SiteSource.FIELD_MODEL,
                lat_deg=float(lat_deg), lon_deg=float(lon_deg), alt_m=float(alt_m), date=when,
                declination_rad=float(prior.declination_rad[0]), model=name)


def record_date(record: FlightRecord) -> _dt.date | None:
    """Date of a flight log (``time_utc`` first row, else ``start_utc``/``date`` metadata)."""
    if "time_utc" in record.data.columns:
        first = str(record.data["time_utc"].iloc[0])
        try:
            return _dt.datetime.fromisoformat(first.replace("Z", "+00:00")).date()
        except ValueError:
            raise CardError(f"time_utc value {first!r} is not ISO 8601") from None
    for key in ("start_utc", "date"):
        if key in record.meta:
            return _coerce_date(str(record.meta[key]))
    return None


def site_from_record(record: FlightRecord, *, date: _dt.date | str | None = None,
                     alt_m: float | None = None, model: str = "auto") -> Site:
    """Site from a flight log: median position (and the log's date) through the field model.

    Parameters
    ----------
    record : FlightRecord
        Needs ``lat_deg``, ``lon_deg``; ``alt_m`` (else 0 m or ``alt_m``) and a date
        (``time_utc``, metadata, or ``date``).
    date : datetime.date or str, optional
        Overrides the log's date.
    alt_m : float, optional
        Overrides the log's height, m.
    model : str
        Field model name.
    """
    src = record.meta.get("source", "log")
    pos = {}
    for col in ("lat_deg", "lon_deg", "alt_m"):
        v = record.data[col].to_numpy(float) if col in record.data.columns else np.array([])
        v = v[np.isfinite(v)]
        pos[col] = float(np.median(v)) if v.size else None
    if pos["lat_deg"] is None or pos["lon_deg"] is None:
        raise CardError(f"{src}: no position (lat_deg/lon_deg) in the log: give --lat and --lon")
    when = _coerce_date(date) or record_date(record)
    if when is None:
        raise CardError(f"{src}: the log has no date: give --date YYYY-MM-DD")
    alt = alt_m if alt_m is not None else (pos["alt_m"] if pos["alt_m"] is not None else 0.0)
    return site_from_field_model(pos["lat_deg"], pos["lon_deg"], alt, when, model)


def site_from_carrier(carrier: Carrier, date: _dt.date | str | None = None) -> Site:
    """Site from the estimator's own ``I`` and ``T`` (their covariance is then propagated)."""
    if carrier.inclination_rad is None or carrier.total_nT is None:
        raise CardError(f"{carrier.source or 'carrier'}: carries no inclination/field estimate: "
                        "give the site (--lat --lon --alt --date, or --log FLIGHT)")
    return Site(inclination_rad=carrier.inclination_rad, total_nT=carrier.total_nT,
                source=SiteSource.ESTIMATE, date=_coerce_date(date),
                model="the filter's own inclination and field")


_ORDER_15 = np.r_[np.arange(3, 15), 1, 2]  # filter layout [ψ, I, T, a…k, P, Q, R] -> ours


def carrier_from_estimate(output: Any, row: int = -1) -> Carrier:
    """Carrier from an :class:`~magheading.estimation.api.EstimateOutput`.

    Uses the full 15×15 covariance of the filter's final state when the output has one
    (``output.result.final_state.P``, only for ``row=-1``); otherwise the table's sigmas.

    Parameters
    ----------
    output : EstimateOutput
    row : int
        Row of the estimate table (default: the last, the vehicle as it is after the flight).
    """
    frame = output.frame
    result = getattr(output, "result", None)
    if result is None or row not in (-1, len(frame) - 1):
        return carrier_from_table(frame, row=row, source="estimate")
    st = result.final_state
    x = np.asarray(st.x, float)
    P = np.asarray(st.P, float)
    cov = P[np.ix_(_ORDER_15, _ORDER_15)]
    return Carrier(A=x[3:12].reshape(3, 3), p_nT=x[12:15], covariance=cov,
                   covariance_kind=CovarianceKind.FULL,
                   source=f"estimate, final filter state (t = {frame['time_s'].iloc[-1]:.1f} s)",
                   inclination_rad=float(x[1]), total_nT=float(x[2]),
                   time_s=float(frame["time_s"].iloc[-1]))


def carrier_from_table(frame: pd.DataFrame, row: int | None = None, source: str = "table"
                       ) -> Carrier:
    """Carrier from an estimate table (``magheading estimate -o EST.csv``): sigmas only.

    Parameters
    ----------
    frame : DataFrame
        Columns ``a`` … ``k``, ``P_nT``, ``Q_nT``, ``R_nT`` with ``_sigma`` columns; optionally
        ``inclination_deg``/``field_nT`` (+ sigmas) and ``time_s``.
    row : int, optional
        Row to use (default: the last row whose coefficients and sigmas are all finite).
    source : str
        Name for messages and the card.
    """
    need = [*_COEF_COLUMNS, *(f"{c}_sigma" for c in _COEF_COLUMNS)]
    missing = [c for c in need if c not in frame.columns]
    if missing:
        raise CardError(f"{source}: not an estimate table: missing column(s) {missing[:4]}"
                        + (" …" if len(missing) > 4 else ""))
    vals = frame[need].to_numpy(float)
    ok = np.all(np.isfinite(vals), axis=1)
    if row is None:
        if not ok.any():
            raise CardError(f"{source}: no row with finite coefficients and sigmas")
        i = int(np.flatnonzero(ok)[-1])
    else:
        i = int(row) % len(frame)
        if not ok[i]:
            raise CardError(f"{source}: row {i} has NaN coefficients or sigmas")
    theta, sig = vals[i, :12], vals[i, 12:]
    cov = np.zeros((_N, _N))
    cov[np.arange(12), np.arange(12)] = sig**2
    inc = tot = None
    if {"inclination_deg", "field_nT"} <= set(frame.columns):
        inc_v = float(frame["inclination_deg"].iloc[i])
        tot_v = float(frame["field_nT"].iloc[i])
        if np.isfinite(inc_v) and np.isfinite(tot_v):
            inc, tot = float(np.radians(inc_v)), tot_v
            if "inclination_sigma_deg" in frame.columns:
                cov[12, 12] = np.radians(float(frame["inclination_sigma_deg"].iloc[i])) ** 2
            if "field_sigma_nT" in frame.columns:
                cov[13, 13] = float(frame["field_sigma_nT"].iloc[i]) ** 2
    t = float(frame["time_s"].iloc[i]) if "time_s" in frame.columns else None
    where = f"{source} row {i}" + (f" (t = {t:.1f} s)" if t is not None else "")
    return Carrier(A=theta[:9].reshape(3, 3), p_nT=theta[9:12],
                   covariance=np.nan_to_num(cov), covariance_kind=CovarianceKind.DIAGONAL,
                   source=where, inclination_rad=inc, total_nT=tot, time_s=t)


def carrier_from_calibration(data: Mapping[str, Any], source: str = "calibration") -> Carrier:
    """Carrier from the JSON of ``magheading calibrate --export json`` (full 12×12 covariance).

    The calibration carries no site: give one (:func:`site_from_field_model`).
    """
    if "A" not in data or "p_nT" not in data:
        raise CardError(f"{source}: not a calibration JSON (needs keys 'A' and 'p_nT')")
    try:
        A = np.asarray(data["A"], float).reshape(3, 3)
        p = np.asarray(data["p_nT"], float).reshape(3)
    except (TypeError, ValueError) as exc:
        raise CardError(f"{source}: 'A' must be 3×3 and 'p_nT' 3 numbers ({exc})") from None
    cov = np.zeros((_N, _N))
    kind = CovarianceKind.FULL
    if data.get("covariance") is not None:
        c = np.asarray(data["covariance"], float)
        if c.shape != (12, 12):
            raise CardError(f"{source}: 'covariance' must be 12×12, got {c.shape}")
        cov[:12, :12] = c
    elif isinstance(data.get("sigma"), Mapping):
        s = data["sigma"]
        try:
            sig = np.array([float(s[c]) for c in _COEF_COLUMNS])
        except KeyError as exc:
            raise CardError(f"{source}: 'sigma' lacks {exc}") from None
        cov[np.arange(12), np.arange(12)] = sig**2
        kind = CovarianceKind.DIAGONAL
    else:
        raise CardError(f"{source}: neither 'covariance' nor 'sigma' given")
    return Carrier(A, p, cov, kind, source=f"{source} ({data.get('method', 'calibrate')})")


def load_carrier(path: str | Path) -> Carrier:
    """Read an estimate table (``.csv``/``.parquet``) or a calibration JSON (``.json``).

    Raises
    ------
    CardError
        Unknown extension, missing file or columns/keys (named).
    """
    p = Path(path)
    if not p.exists():
        raise CardError(f"{p}: file not found")
    suffix = p.suffix.lower()
    try:
        if suffix == ".json":
            data = json.loads(p.read_text(encoding="utf-8"))
            if not isinstance(data, Mapping):
                raise CardError(f"{p}: expected a JSON object")
            return carrier_from_calibration(data, source=p.name)
        if suffix in (".csv",):
            frame = pd.read_csv(p, comment=None)
        elif suffix in (".parquet", ".pq"):
            frame = pd.read_parquet(p)
        else:
            raise CardError(f"{p}: give an estimate table (.csv, .parquet) or a calibration "
                            "(.json)")
    except (OSError, ValueError) as exc:
        if isinstance(exc, CardError):
            raise
        raise CardError(f"{p}: cannot be read ({exc})") from None
    return carrier_from_table(frame, source=p.name)


def identify(record: FlightRecord, event_times_s: Sequence[float] = (), *,
             site: Any = None, field_model: str = "auto") -> tuple[Carrier, tuple[Any, ...]]:
    """Estimate the carrier from a flight log (and the steps at known switching times).

    Without event times the default (anchored) filter runs and its final full covariance is
    used.  With event times the switching filter runs with them as known events: its final
    table row gives the carrier (sigmas only) and its jump estimates the steps.

    Parameters
    ----------
    record : FlightRecord
    event_times_s : sequence of float
        Known switching times, s (record time).
    site : SiteOverride, optional
        Position/date for a log without them (:class:`~.estimation.inputs.SiteOverride`).
    field_model : str

    Returns
    -------
    carrier : Carrier
    steps : tuple of CarrierStep
    """
    from ..estimation.api import EstimateOptions, Method, estimate
    from ..estimation.inputs import SiteOverride

    times = tuple(float(t) for t in event_times_s)
    opts = EstimateOptions(kind=Method.SWITCHING if times else Method.ANCHORED,
                           site=site or SiteOverride(), field_model=str(field_model).lower(),
                           event_times_s=times)
    out = estimate(record, opts)
    src = str(record.meta.get("source", "log"))
    carrier = carrier_from_estimate(out)
    carrier = Carrier(carrier.A, carrier.p_nT, carrier.covariance, carrier.covariance_kind,
                      f"{src}: {opts.kind.value} filter, {carrier.source}",
                      carrier.inclination_rad, carrier.total_nT, carrier.time_s)
    return carrier, steps_from_events(out.events) if times else ()


# ------------------------------------------------------------------ curves


def _level_field(psi: NDArray, inc: float, tot: float) -> NDArray:
    h, z = tot * np.cos(inc), tot * np.sin(inc)
    return np.stack([h * np.cos(psi), -h * np.sin(psi), np.full_like(psi, z)], axis=-1)


def _raw_jacobian(A: NDArray, p: NDArray, inc: float, tot: float, psi: NDArray
                  ) -> tuple[NDArray, NDArray]:
    """Exact raw deviation (rad) and its Jacobian (N, 14) w.r.t. ``[a…k, P, Q, R, I, T]``."""
    H = _level_field(psi, inc, tot)
    M = np.eye(3) + A
    r = H @ M.T + p
    rho2 = r[:, 0] ** 2 + r[:, 1] ** 2
    delta = wrap_angle(psi - np.arctan2(-r[:, 1], r[:, 0]))
    # δ = ψ − atan2(−r_y, r_x): dδ = (r_x dr_y − r_y dr_x) / ρ²
    gx, gy = -r[:, 1] / rho2, r[:, 0] / rho2
    J = np.zeros((psi.size, _N))
    J[:, 0:3] = gx[:, None] * H
    J[:, 3:6] = gy[:, None] * H
    J[:, 9] = gx
    J[:, 10] = gy
    dH_dI = np.stack([-tot * np.sin(inc) * np.cos(psi), tot * np.sin(inc) * np.sin(psi),
                      np.full_like(psi, tot * np.cos(inc))], axis=-1)
    dr_dI = dH_dI @ M.T
    dr_dT = (H / tot) @ M.T
    J[:, 12] = gx * dr_dI[:, 0] + gy * dr_dI[:, 1]
    J[:, 13] = gx * dr_dT[:, 0] + gy * dr_dT[:, 1]
    return delta, J


def _compensated_jacobian(A: NDArray, inc: float, tot: float, psi: NDArray) -> NDArray:
    """Jacobian (N, 14) of the residual deviation after in-flight compensation.

    The compensated heading is that of ``c = (I + Â)⁻¹ (r − p̂)``; at ``Â = A``, ``p̂ = p``
    ``c = H`` and ``dc = −(I + A)⁻¹ (dÂ H + dp̂)``.  The residual ``ε = ψ − heading(c)`` does
    not depend on ``I`` and ``T`` (the compensation uses only the coefficients).
    """
    H = _level_field(psi, inc, tot)
    Minv = np.linalg.inv(np.eye(3) + A)
    rho2 = H[:, 0] ** 2 + H[:, 1] ** 2
    gx, gy = -H[:, 1] / rho2, H[:, 0] / rho2  # dε = gx dc_x + gy dc_y
    K = np.zeros((psi.size, _N))
    for i in range(3):
        w = -(gx * Minv[0, i] + gy * Minv[1, i])  # effect of a unit change of r_i
        K[:, 3 * i:3 * i + 3] = w[:, None] * H
        K[:, 9 + i] = w
    return K


def _band(J: NDArray, cov: NDArray) -> NDArray:
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", J, cov, J), 0.0))


def _site_covariance(carrier: Carrier, site: Site) -> NDArray:
    cov = carrier.covariance.copy()
    if site.source is not SiteSource.ESTIMATE:
        cov[12:, :] = 0.0
        cov[:, 12:] = 0.0
    return cov


def deviation_curve_with_sigma(carrier: Carrier, site: Site, heading_mag_deg: ArrayLike
                               ) -> tuple[NDArray, NDArray]:
    """Exact uncompensated level-flight deviation and its 1σ at given magnetic headings.

    Parameters
    ----------
    carrier : Carrier
    site : Site
    heading_mag_deg : array_like, shape (N,)
        Magnetic headings, degrees.

    Returns
    -------
    deviation_deg, sigma_deg : ndarray, shape (N,)
        ``ψ_m − ψ_c`` and its standard deviation, degrees.
    """
    psi = np.radians(np.atleast_1d(np.asarray(heading_mag_deg, float)))
    d, J = _raw_jacobian(carrier.A, carrier.p_nT, site.inclination_rad, site.total_nT, psi)
    return np.degrees(d), np.degrees(_band(J, _site_covariance(carrier, site)))


def compass_reading_deg(carrier: Carrier, site: Site, heading_mag_deg: ArrayLike) -> NDArray:
    """Reading of the uncompensated level fluxgate at magnetic headings, degrees in [0, 360)."""
    psi = np.radians(np.atleast_1d(np.asarray(heading_mag_deg, float)))
    d = exact_deviation(carrier.A, carrier.p_nT, site.inclination_rad, site.total_nT, psi)
    return wrap_deg_360(np.degrees(psi - d))


def _basis(psi: NDArray) -> NDArray:
    return np.stack([np.ones_like(psi), np.sin(psi), np.cos(psi), np.sin(2 * psi),
                     np.cos(2 * psi)], axis=-1)


# ------------------------------------------------------------------ card result types


@dataclass(frozen=True)
class CardOptions:
    """Resolution, band width and the limits checked.

    Attributes
    ----------
    heading_step_deg : float
        Spacing of the curve's headings, degrees (must divide 360 into ≥ 24 steps).
    card_steps_deg : tuple of float
        Steps of the FOR/STEER cards, degrees (each must divide 360).
    band_sigmas : float
        Width of the band and of the conservative verdicts, in σ (2 → ±2σ).
    deviation_limit_deg : float
        14 CFR 25.1327 / 29.1327: largest deviation on any heading in level flight.
    slaved_limit_deg : float
        Accuracy commonly required of a slaved heading system (after compensation).
    index_limit_deg : float
        Remote-compass index error (the constant part A after compensation).
    horizontal_step_limit_nT, vertical_step_limit_nT : float
        Interference reference for a switched load (5 mG = 500 nT horizontal, 8 mG = 800 nT
        vertical).
    load_placard_deg : float
        23.1547: loads whose heading effect exceeds this must be named on the placard.
    drift_limit_deg : float
        Change of deviation on any heading that makes a new swing necessary.
    swing_interval_days : float
        Calendar interval after which a swing is due (12 months by default).
    swing_reading_sigma_deg : float | None
        σ of one swing reading for the comparison; None uses the swing fit's residual σ.
    agreement_p : float
        χ² p-value below which the swing and the in-flight curve disagree.
    """

    heading_step_deg: float = 1.0
    card_steps_deg: tuple[float, ...] = (30.0, 45.0)
    band_sigmas: float = 2.0
    deviation_limit_deg: float = 10.0
    slaved_limit_deg: float = 2.0
    index_limit_deg: float = 1.0
    horizontal_step_limit_nT: float = 500.0
    vertical_step_limit_nT: float = 800.0
    load_placard_deg: float = 10.0
    drift_limit_deg: float = 2.0
    swing_interval_days: float = 12 * _MONTH_DAYS
    swing_reading_sigma_deg: float | None = None
    agreement_p: float = 0.01

    def __post_init__(self) -> None:
        n = 360.0 / self.heading_step_deg if self.heading_step_deg > 0 else 0.0
        if not (n >= 24 and abs(n - round(n)) < 1e-9):
            raise CardError(f"heading_step_deg {self.heading_step_deg:g} must divide 360 into "
                            "at least 24 steps")
        for s in self.card_steps_deg:
            m = 360.0 / s if s > 0 else 0.0
            if not (m >= 4 and abs(m - round(m)) < 1e-9):
                raise CardError(f"card step {s:g}° must divide 360 into at least 4 steps")
        positive = ("band_sigmas", "deviation_limit_deg", "slaved_limit_deg", "index_limit_deg",
                    "horizontal_step_limit_nT", "vertical_step_limit_nT", "load_placard_deg",
                    "drift_limit_deg", "swing_interval_days")
        for name in positive:
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise CardError(f"{name} must be > 0, got {v}")
        if self.swing_reading_sigma_deg is not None and not self.swing_reading_sigma_deg > 0:
            raise CardError("swing_reading_sigma_deg must be > 0")
        if not 0 < self.agreement_p < 1:
            raise CardError("agreement_p must be in (0, 1)")

    @property
    def headings_deg(self) -> NDArray[np.float64]:
        """The curve's magnetic headings, degrees, shape (N,)."""
        n = int(round(360.0 / self.heading_step_deg))
        return np.arange(n, dtype=np.float64) * (360.0 / n)


@dataclass(frozen=True)
class FourierTerms:
    """Classical coefficients A–E, degrees.

    Attributes
    ----------
    value_deg : ndarray (5,)
        Least-squares Fourier coefficients of the exact curve over all headings.
    sigma_deg : ndarray (5,)
        Their σ.
    covariance_deg2 : ndarray (5, 5)
    closed_form_deg : ndarray (5,)
        SPEC §3 closed forms (first order in the coefficients).
    higher_harmonics_max_deg : float
        Largest difference between the exact curve and its five-term fit.
    """

    value_deg: NDArray[np.float64]
    sigma_deg: NDArray[np.float64]
    covariance_deg2: NDArray[np.float64]
    closed_form_deg: NDArray[np.float64]
    higher_harmonics_max_deg: float

    def as_dict(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for i, t in enumerate(_TERMS):
            out[f"{t}_deg"] = float(self.value_deg[i])
        for i, t in enumerate(_TERMS):
            out[f"{t}_sigma_deg"] = float(self.sigma_deg[i])
        return out


@dataclass(frozen=True)
class CardRow:
    """One FOR/STEER line: to fly magnetic ``for_deg``, steer compass ``steer_deg``."""

    for_deg: float
    steer_deg: float
    deviation_deg: float
    deviation_sigma_deg: float


@dataclass(frozen=True)
class CorrectionCard:
    """A FOR/STEER card at one heading step."""

    step_deg: float
    rows: tuple[CardRow, ...]

    def to_list(self) -> list[dict[str, float]]:
        return [{"for_deg": r.for_deg, "steer_deg": r.steer_deg,
                 "deviation_deg": r.deviation_deg, "deviation_sigma_deg": r.deviation_sigma_deg}
                for r in self.rows]


@dataclass(frozen=True)
class LimitCheck:
    """One limit: ``passed`` when ``value_deg`` (already including its 2σ) ≤ ``limit_deg``.

    ``unit`` is ``"deg"`` for angles and ``"nT"`` for the field-step limits (then the two
    numbers are nT despite their names; the JSON carries ``limit``/``value`` and ``unit``).
    """

    name: str
    reference: str
    limit_deg: float
    value_deg: float
    passed: bool
    basis: str
    unit: str = "deg"

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"name": self.name, "reference": self.reference}
        if self.unit == "deg":
            d.update(limit_deg=self.limit_deg, value_deg=self.value_deg)
        else:
            d.update({f"limit_{self.unit}": self.limit_deg, f"value_{self.unit}": self.value_deg})
        d.update({"pass": self.passed, "basis": self.basis, "unit": self.unit})
        return d


def _check(name: str, reference: str, limit: float, value: float, basis: str,
           unit: str = "deg") -> LimitCheck:
    return LimitCheck(name, reference, float(limit), float(value), bool(value <= limit), basis,
                      unit)


# ------------------------------------------------------------------ swing


@dataclass(frozen=True)
class Swing:
    """Ground compass swing readings.

    Attributes
    ----------
    heading_mag_deg : ndarray (N,)
        Reference magnetic headings, degrees.
    compass_deg : ndarray (N,)
        Compass readings there, degrees.
    source : str
    """

    heading_mag_deg: NDArray[np.float64]
    compass_deg: NDArray[np.float64]
    source: str = "swing"

    def __post_init__(self) -> None:
        h = np.asarray(self.heading_mag_deg, float).ravel()
        c = np.asarray(self.compass_deg, float).ravel()
        if h.size != c.size:
            raise CardError(f"{self.source}: {h.size} headings but {c.size} compass readings")
        if not (np.all(np.isfinite(h)) and np.all(np.isfinite(c))):
            raise CardError(f"{self.source}: heading_mag_deg / compass_deg contain NaN or "
                            "empty cells")
        object.__setattr__(self, "heading_mag_deg", h)
        object.__setattr__(self, "compass_deg", c)

    @property
    def deviation_deg(self) -> NDArray[np.float64]:
        """``heading_mag − compass`` wrapped to (−180, 180], degrees."""
        return np.degrees(wrap_angle(np.radians(self.heading_mag_deg - self.compass_deg)))


def read_swing(path: str | Path) -> Swing:
    """Read a swing CSV with columns ``heading_mag_deg`` and ``compass_deg``."""
    p = Path(path)
    if not p.exists():
        raise CardError(f"{p}: file not found")
    try:
        df = pd.read_csv(p, comment="#")
    except (OSError, ValueError) as exc:
        raise CardError(f"{p}: cannot be read as CSV ({exc})") from None
    missing = {"heading_mag_deg", "compass_deg"} - set(df.columns)
    if missing:
        raise CardError(f"{p}: missing column(s) {sorted(missing)} (has {list(df.columns)})")
    try:
        h = df["heading_mag_deg"].to_numpy(float)
        c = df["compass_deg"].to_numpy(float)
    except ValueError:
        raise CardError(f"{p}: heading_mag_deg / compass_deg must be numbers") from None
    return Swing(h, c, source=p.name)


@dataclass(frozen=True)
class SwingFit:
    """Least-squares A–E of a swing with standard errors.

    Attributes
    ----------
    value_deg, standard_error_deg : ndarray (5,)
        ``A … E`` and their standard errors (residual variance with ``N − 5`` degrees of
        freedom times ``(GᵀG)⁻¹``), degrees.
    covariance_deg2 : ndarray (5, 5)
    residual_deg : ndarray (N,)
        Reading minus fitted curve (in deviation), degrees.
    residual_sigma_deg : float
        Residual standard deviation ``√(RSS / (N − 5))``, degrees.
    residual_max_deg : float
    dof : int
    classical_deg : ndarray (5,) | None
        The eight-point closed forms (A = mean, B = (E − W)/2, C = (N − S)/2,
        D = [(NE + SW) − (SE + NW)]/4, E = [(N + S) − (E + W)]/4) when the swing has the eight
        cardinal and intercardinal headings, else None.
    swing : Swing
    """

    value_deg: NDArray[np.float64]
    standard_error_deg: NDArray[np.float64]
    covariance_deg2: NDArray[np.float64]
    residual_deg: NDArray[np.float64]
    residual_sigma_deg: float
    residual_max_deg: float
    dof: int
    classical_deg: NDArray[np.float64] | None
    swing: Swing

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"sign_convention": SIGN_CONVENTION, "source": self.swing.source,
                             "headings": int(self.swing.heading_mag_deg.size), "dof": self.dof}
        for i, t in enumerate(_TERMS):
            d[f"{t}_deg"] = float(self.value_deg[i])
        for i, t in enumerate(_TERMS):
            d[f"{t}_se_deg"] = float(self.standard_error_deg[i])
        d["residual_sigma_deg"] = self.residual_sigma_deg
        d["residual_max_deg"] = self.residual_max_deg
        d["classical_8_point"] = (None if self.classical_deg is None else
                                  {f"{t}_deg": float(v)
                                   for t, v in zip(_TERMS, self.classical_deg, strict=True)})
        d["points"] = [{"heading_mag_deg": float(h), "compass_deg": float(c),
                        "deviation_deg": float(dv), "residual_deg": float(r)}
                       for h, c, dv, r in zip(self.swing.heading_mag_deg, self.swing.compass_deg,
                                              self.swing.deviation_deg, self.residual_deg,
                                              strict=True)]
        return d


def _classical(swing: Swing) -> NDArray | None:
    h = wrap_deg_360(np.round(swing.heading_mag_deg, 6))
    dev = swing.deviation_deg
    pts: dict[int, float] = {}
    for target in range(0, 360, 45):
        hit = np.flatnonzero(np.abs(wrap_angle(np.radians(h - target))) < np.radians(0.5))
        if hit.size != 1:
            return None
        pts[target] = float(dev[hit[0]])
    n, ne, e, se, s, sw, w, nw = (pts[k] for k in range(0, 360, 45))
    return np.array([np.mean(list(pts.values())), (e - w) / 2, (n - s) / 2,
                     ((ne + sw) - (se + nw)) / 4, ((n + s) - (e + w)) / 4])


def fit_swing(swing: Swing) -> SwingFit:
    """A–E of a ground swing by least squares, with standard errors.

    Parameters
    ----------
    swing : Swing
        At least 6 headings spread enough to separate the five terms (8, 12 or 24 are usual).

    Returns
    -------
    SwingFit
    """
    n = swing.heading_mag_deg.size
    if n < 6:
        raise CardError(f"{swing.source}: {n} headings; at least 6 are needed for A–E with "
                        "standard errors (8, 12 or 24 are usual)")
    G = _basis(np.radians(swing.heading_mag_deg))
    if np.linalg.matrix_rank(G) < 5:
        raise CardError(f"{swing.source}: headings too close together to separate A–E")
    y = swing.deviation_deg
    coef, *_ = np.linalg.lstsq(G, y, rcond=None)
    res = y - G @ coef
    dof = n - 5
    s2 = float(res @ res) / dof
    cov = s2 * np.linalg.inv(G.T @ G)
    return SwingFit(value_deg=coef, standard_error_deg=np.sqrt(np.diag(cov)),
                    covariance_deg2=cov, residual_deg=res, residual_sigma_deg=float(np.sqrt(s2)),
                    residual_max_deg=float(np.max(np.abs(res))), dof=dof,
                    classical_deg=_classical(swing), swing=swing)


@dataclass(frozen=True)
class SwingComparison:
    """A ground swing against the in-flight curve.

    Attributes
    ----------
    heading_mag_deg, swing_deviation_deg, card_deviation_deg, difference_deg : ndarray (N,)
        Per swing point: heading, swing deviation, in-flight deviation there, swing − card.
    card_sigma_deg, point_sigma_deg, combined_sigma_deg, z : ndarray (N,)
        σ of the in-flight curve there, σ of one reading, their root sum square, and
        ``difference / combined``.
    chi2 : float
        ``Σ z²`` (N degrees of freedom).
    p_value : float
    agree : bool
        ``p_value ≥ agreement_p``.
    reading_sigma_basis : str
        Where the reading σ came from.
    fit : SwingFit
    term_difference_deg, term_difference_sigma_deg : ndarray (5,)
        Swing A–E minus in-flight A–E, and the combined σ of each difference.
    """

    heading_mag_deg: NDArray[np.float64]
    swing_deviation_deg: NDArray[np.float64]
    card_deviation_deg: NDArray[np.float64]
    difference_deg: NDArray[np.float64]
    card_sigma_deg: NDArray[np.float64]
    point_sigma_deg: NDArray[np.float64]
    combined_sigma_deg: NDArray[np.float64]
    z: NDArray[np.float64]
    chi2: float
    p_value: float
    agree: bool
    reading_sigma_basis: str
    fit: SwingFit
    term_difference_deg: NDArray[np.float64]
    term_difference_sigma_deg: NDArray[np.float64]

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.fit.swing.source,
            "chi2": self.chi2, "dof": int(self.z.size), "p_value": self.p_value,
            "agree": self.agree, "max_abs_z": float(np.max(np.abs(self.z))),
            "reading_sigma_basis": self.reading_sigma_basis,
            "fit": self.fit.to_dict(),
            "terms": {t: {"difference_deg": float(d), "sigma_deg": float(s)}
                      for t, d, s in zip(_TERMS, self.term_difference_deg,
                                         self.term_difference_sigma_deg, strict=True)},
            "points": [{"heading_mag_deg": float(h), "swing_deviation_deg": float(sw),
                        "card_deviation_deg": float(c), "difference_deg": float(d),
                        "combined_sigma_deg": float(s), "z": float(z)}
                       for h, sw, c, d, s, z in zip(self.heading_mag_deg,
                                                    self.swing_deviation_deg,
                                                    self.card_deviation_deg,
                                                    self.difference_deg,
                                                    self.combined_sigma_deg, self.z,
                                                    strict=True)],
        }


def compare_swing(swing: Swing, carrier: Carrier, site: Site, terms: FourierTerms,
                  options: CardOptions | None = None) -> SwingComparison:
    """Compare a ground swing with the in-flight curve at the swing's headings.

    The two are independent measurements: each difference is divided by the root sum square
    of the curve's σ there and the σ of one reading (``options.swing_reading_sigma_deg``, or
    the swing fit's residual σ), and ``Σ z²`` is tested against χ² with N degrees of freedom.
    """
    from scipy.stats import chi2 as _chi2

    opt = options or CardOptions()
    fit = fit_swing(swing)
    card_dev, card_sig = deviation_curve_with_sigma(carrier, site, swing.heading_mag_deg)
    diff = np.degrees(wrap_angle(np.radians(swing.deviation_deg - card_dev)))
    if opt.swing_reading_sigma_deg is not None:
        point = float(opt.swing_reading_sigma_deg)
        basis = f"given: {point:g}° per reading"
    else:
        point = fit.residual_sigma_deg
        basis = (f"swing fit residual σ {point:.3g}° ({fit.dof} degrees of freedom; "
                 "includes harmonics above the second)")
    pts = np.full(diff.size, point)
    comb = np.hypot(card_sig, pts)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(comb > 0, diff / comb, np.inf * np.sign(diff))
    chi2 = float(np.sum(z**2))
    p = float(_chi2.sf(chi2, diff.size)) if np.isfinite(chi2) else 0.0
    tdiff = fit.value_deg - terms.value_deg
    tsig = np.sqrt(np.diag(fit.covariance_deg2) + terms.sigma_deg**2)
    return SwingComparison(swing.heading_mag_deg, swing.deviation_deg, card_dev, diff, card_sig,
                           pts, comb, z, chi2, p, bool(p >= opt.agreement_p), basis, fit,
                           tdiff, tsig)


# ------------------------------------------------------------------ interference


@dataclass(frozen=True)
class CarrierStep:
    """A step of the carrier field at a switching instant (from the switching filter).

    Attributes
    ----------
    time_s : float
        Record time of the switch, s.
    jump : ndarray (12,)
        Estimated change of ``[a … k, P, Q, R]`` (nT for ``P, Q, R``).
    jump_sigma : ndarray (12,)
        Its σ (the filter reports sigmas only: correlations are not propagated).
    label : str
        What was switched (or the detecting method).
    """

    time_s: float
    jump: NDArray[np.float64]
    jump_sigma: NDArray[np.float64]
    label: str = ""


def steps_from_events(events: Sequence[Any]) -> tuple[CarrierStep, ...]:
    """Steps from :class:`~magheading.estimation.changes.ChangeEvent` objects or their dicts."""
    out = []
    for j, ev in enumerate(events):
        d = ev.to_dict() if hasattr(ev, "to_dict") else ev
        if not isinstance(d, Mapping):
            raise CardError(f"event {j}: expected an object with time_s, jump, jump_sigma")
        try:
            t = float(d["time_s"])
            jump = np.array([float(d["jump"][c]) for c in _COEF_COLUMNS])
            sig = np.array([float(d["jump_sigma"][c]) for c in _COEF_COLUMNS])
        except (KeyError, TypeError, ValueError) as exc:
            raise CardError(f"event {j}: missing or bad jump entry ({exc})") from None
        label = d.get("label") or (f"{d['method']} filter" if d.get("method") else "")
        out.append(CarrierStep(t, jump, sig, str(label)))
    return tuple(out)


def read_events(path: str | Path) -> tuple[CarrierStep, ...]:
    """Steps from an ``EST.events.json`` file (written by ``magheading estimate``)."""
    p = Path(path)
    if not p.exists():
        raise CardError(f"{p}: file not found")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CardError(f"{p}: not JSON ({exc})") from None
    if not isinstance(data, Mapping) or not isinstance(data.get("events"), list):
        raise CardError(f"{p}: expected an object with an 'events' list")
    try:
        return steps_from_events(data["events"])
    except CardError as exc:
        raise CardError(f"{p}: {exc}") from None


@dataclass(frozen=True)
class StepCheck:
    """Effect of one carrier-field step in level flight (largest over all headings).

    Attributes
    ----------
    step : CarrierStep
    horizontal_nT, horizontal_sigma_nT : float
        Largest horizontal change of the field at the sensor, and its σ there, nT.
    vertical_nT, vertical_sigma_nT : float
        Largest vertical change, and its σ, nT.
    heading_effect_deg, heading_effect_sigma_deg : float
        Largest change of the deviation (signed), and its σ, degrees.
    heading_effect_at_deg : float
        Magnetic heading where it occurs, degrees.
    passed : bool
        Both field changes (plus their band) within the limits.
    placard : bool
        Heading effect (plus its band) above ``load_placard_deg``: name it on the placard.
    """

    step: CarrierStep
    horizontal_nT: float
    horizontal_sigma_nT: float
    vertical_nT: float
    vertical_sigma_nT: float
    heading_effect_deg: float
    heading_effect_sigma_deg: float
    heading_effect_at_deg: float
    passed: bool
    placard: bool

    def to_dict(self) -> dict[str, Any]:
        return {"time_s": self.step.time_s, "label": self.step.label,
                "horizontal_nT": self.horizontal_nT,
                "horizontal_sigma_nT": self.horizontal_sigma_nT,
                "vertical_nT": self.vertical_nT, "vertical_sigma_nT": self.vertical_sigma_nT,
                "heading_effect_deg": self.heading_effect_deg,
                "heading_effect_sigma_deg": self.heading_effect_sigma_deg,
                "heading_effect_at_deg": self.heading_effect_at_deg,
                "pass": self.passed, "placard": self.placard,
                "jump": {c: float(v) for c, v in zip(_COEF_COLUMNS, self.step.jump,
                                                     strict=True)},
                "jump_sigma": {c: float(v) for c, v in zip(_COEF_COLUMNS, self.step.jump_sigma,
                                                           strict=True)}}


@dataclass(frozen=True)
class Interference:
    """Interference check of switched loads."""

    checks: tuple[StepCheck, ...]
    horizontal_limit_nT: float
    vertical_limit_nT: float
    load_placard_deg: float
    basis: str

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def to_dict(self) -> dict[str, Any]:
        return {"horizontal_limit_nT": self.horizontal_limit_nT,
                "vertical_limit_nT": self.vertical_limit_nT,
                "load_placard_deg": self.load_placard_deg, "pass": self.passed,
                "basis": self.basis, "steps": [c.to_dict() for c in self.checks]}


def _field_change(jump: NDArray, H: NDArray) -> NDArray:
    return H @ jump[:9].reshape(3, 3).T + jump[9:12]


def interference(steps: Sequence[CarrierStep], carrier: Carrier, site: Site,
                 options: CardOptions | None = None) -> Interference:
    """Field step and heading effect of each switch, against the interference limits.

    The field change at the sensor in level flight at heading ψ is ``ΔA H(ψ) + Δp`` (body axes
    are level axes there); its horizontal part ``|(Δr_x, Δr_y)|`` and vertical part ``|Δr_z|``
    are maximized over headings.  The heading effect is ``δ(θ̂ + Δθ) − δ(θ̂)`` at the card's
    coefficients.  σ: the jump sigmas propagated to first order at the maximizing heading.
    """
    opt = options or CardOptions()
    k = opt.band_sigmas
    psi = np.radians(opt.headings_deg)
    inc, tot = site.inclination_rad, site.total_nT
    H = _level_field(psi, inc, tot)
    base, _ = _raw_jacobian(carrier.A, carrier.p_nT, inc, tot, psi)
    checks = []
    for st in steps:
        dr = _field_change(st.jump, H)
        var = st.jump_sigma**2
        # ∂Δr_i/∂Δθ: row i of ΔA times H, plus Δp_i
        var_r = np.zeros_like(dr)
        for i in range(3):
            var_r[:, i] = (H**2) @ var[3 * i:3 * i + 3] + var[9 + i]
        horiz = np.hypot(dr[:, 0], dr[:, 1])
        ih = int(np.argmax(horiz))
        if horiz[ih] > 0:
            ux, uy = dr[ih, 0] / horiz[ih], dr[ih, 1] / horiz[ih]
            hs = float(np.sqrt(ux**2 * var_r[ih, 0] + uy**2 * var_r[ih, 1]))
        else:
            hs = float(np.sqrt(var_r[ih, 0] + var_r[ih, 1]))
        iv = int(np.argmax(np.abs(dr[:, 2])))
        vs = float(np.sqrt(var_r[iv, 2]))
        A2 = carrier.A + st.jump[:9].reshape(3, 3)
        p2 = carrier.p_nT + st.jump[9:12]
        after, J2 = _raw_jacobian(A2, p2, inc, tot, psi)
        effect = np.degrees(wrap_angle(after - base))
        ie = int(np.argmax(np.abs(effect)))
        es = float(np.degrees(np.sqrt(np.sum(J2[ie, :12] ** 2 * var))))
        passed = (horiz[ih] + k * hs <= opt.horizontal_step_limit_nT
                  and abs(dr[iv, 2]) + k * vs <= opt.vertical_step_limit_nT)
        checks.append(StepCheck(st, float(horiz[ih]), hs, float(abs(dr[iv, 2])), vs,
                                float(effect[ie]), es, float(opt.headings_deg[ie]),
                                bool(passed), bool(abs(effect[ie]) + k * es > opt.load_placard_deg)))
    basis = (f"largest over level headings at I {np.degrees(inc):.2f}°, T {tot:.0f} nT; pass "
             f"when step + {k:g}σ is within the limit; the filter gives jump sigmas only, so "
             "correlations are ignored (the common-scale direction of a, e, k then inflates the "
             "vertical σ)")
    return Interference(tuple(checks), opt.horizontal_step_limit_nT, opt.vertical_step_limit_nT,
                        opt.load_placard_deg, basis)


# ------------------------------------------------------------------ drift


@dataclass(frozen=True)
class PreviousCard:
    """An earlier card read back from its JSON (:func:`read_previous`).

    Attributes
    ----------
    source : str
    date : datetime.date | None
    site : Site | None
        Where it was computed (None when the JSON lacks inclination/field).
    carrier : Carrier | None
        Its Poisson coefficients and covariance, when the JSON carries them.
    heading_mag_deg, deviation_deg, deviation_sigma_deg : ndarray (M,)
        Its stored curve.
    terms_deg, terms_sigma_deg : ndarray (5,)
    """

    source: str
    date: _dt.date | None
    site: Site | None
    carrier: Carrier | None
    heading_mag_deg: NDArray[np.float64]
    deviation_deg: NDArray[np.float64]
    deviation_sigma_deg: NDArray[np.float64]
    terms_deg: NDArray[np.float64]
    terms_sigma_deg: NDArray[np.float64]


def _previous_parts(d: Mapping[str, Any], name: str
                    ) -> tuple[Site | None, _dt.date | None, Carrier | None]:
    s = d.get("site") or {}
    date = _coerce_date(s.get("date")) if s.get("date") else None
    site = None
    if s.get("inclination_deg") is not None and s.get("field_nT") is not None:
        site = Site(float(np.radians(s["inclination_deg"])), float(s["field_nT"]),
                    SiteSource(s.get("source", "given")), s.get("lat_deg"), s.get("lon_deg"),
                    s.get("alt_m"), date, None, str(s.get("model", "")))
    carrier = None
    poi = d.get("poisson")
    if isinstance(poi, Mapping) and "A" in poi and "p_nT" in poi:
        cov = np.asarray(poi.get("covariance", np.zeros((_N, _N))), float)
        if cov.shape != (_N, _N):
            raise CardError(f"poisson.covariance must be {_N}×{_N}")
        carrier = Carrier(np.asarray(poi["A"], float), np.asarray(poi["p_nT"], float), cov,
                          CovarianceKind(poi.get("covariance_kind", "full")),
                          source=f"{name}: {poi.get('source', '')}",
                          inclination_rad=(site.inclination_rad if site else None),
                          total_nT=(site.total_nT if site else None))
    return site, date, carrier


def read_previous(path: str | Path) -> PreviousCard:
    """Read an earlier ``card.json`` (this module's :data:`SCHEMA`)."""
    p = Path(path)
    if not p.exists():
        raise CardError(f"{p}: file not found")
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CardError(f"{p}: not JSON ({exc})") from None
    if not isinstance(d, Mapping) or "curve" not in d or "A_deg" not in d:
        raise CardError(f"{p}: not a deviation card JSON (needs 'curve' and 'A_deg')")
    try:
        curve = d["curve"]
        h = np.array([float(c["heading_mag_deg"]) for c in curve])
        dev = np.array([float(c["deviation_deg"]) for c in curve])
        sig = np.array([float(c.get("deviation_sigma_deg", 0.0)) for c in curve])
        terms = np.array([float(d[f"{t}_deg"]) for t in _TERMS])
        tsig = np.array([float(d.get(f"{t}_sigma_deg", 0.0)) for t in _TERMS])
    except (KeyError, TypeError, ValueError) as exc:
        raise CardError(f"{p}: bad curve or A–E entries ({exc})") from None
    try:
        site, date, carrier = _previous_parts(d, p.name)
    except CardError as exc:
        raise CardError(f"{p}: {exc}") from None
    except (KeyError, TypeError, ValueError) as exc:
        raise CardError(f"{p}: bad 'site' or 'poisson' entry ({exc})") from None
    return PreviousCard(p.name, date, site, carrier, h, dev, sig, terms, tsig)


@dataclass(frozen=True)
class Drift:
    """Comparison with an earlier card.

    Attributes
    ----------
    previous : PreviousCard
    basis : str
        How the old curve was obtained (its Poisson coefficients re-evaluated at this site, or
        its stored curve).
    term_change_deg, term_change_sigma_deg : ndarray (5,)
        New minus old A–E and the σ of each change (the two cards taken as independent).
    curve_change_deg, curve_change_sigma_deg : ndarray (N,)
        New minus old deviation on the card's headings, and σ.
    max_change_deg, max_change_sigma_deg, max_change_at_deg : float
        Largest change (signed), its σ and heading.
    chi2, p_value : float
        χ² of the A–E changes (5 degrees of freedom) and its p-value.
    significant : bool
        ``p_value < agreement_p``.
    location_effect_deg : float | None
        Largest change of the *old* carrier's curve from moving it from its site to this one.
    days_elapsed : int | None
    verdict : DriftVerdict
    swing_warranted : bool
    reasons : tuple of str
    """

    previous: PreviousCard
    basis: str
    term_change_deg: NDArray[np.float64]
    term_change_sigma_deg: NDArray[np.float64]
    curve_change_deg: NDArray[np.float64]
    curve_change_sigma_deg: NDArray[np.float64]
    max_change_deg: float
    max_change_sigma_deg: float
    max_change_at_deg: float
    chi2: float
    p_value: float
    significant: bool
    location_effect_deg: float | None
    days_elapsed: int | None
    verdict: DriftVerdict
    swing_warranted: bool
    reasons: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "previous": self.previous.source,
            "previous_date": None if self.previous.date is None else self.previous.date.isoformat(),
            "basis": self.basis,
            "terms": {t: {"change_deg": float(c), "sigma_deg": float(s)}
                      for t, c, s in zip(_TERMS, self.term_change_deg,
                                         self.term_change_sigma_deg, strict=True)},
            "max_change_deg": self.max_change_deg,
            "max_change_sigma_deg": self.max_change_sigma_deg,
            "max_change_at_deg": self.max_change_at_deg,
            "chi2": self.chi2, "dof": 5, "p_value": self.p_value,
            "significant": self.significant,
            "location_effect_deg": self.location_effect_deg,
            "days_elapsed": self.days_elapsed,
            "verdict": self.verdict.value, "swing_warranted": self.swing_warranted,
            "reasons": list(self.reasons),
        }


def _fourier(J_or_curve: NDArray, psi: NDArray) -> NDArray:
    G = _basis(psi)
    return np.linalg.solve(G.T @ G, G.T @ J_or_curve)


def drift(previous: PreviousCard, carrier: Carrier, site: Site, terms: FourierTerms,
          curve_deg: NDArray, curve_sigma_deg: NDArray, options: CardOptions | None = None,
          date: _dt.date | None = None) -> Drift:
    """Compare this card with an earlier one and decide whether a new swing is warranted.

    When the earlier card carries its Poisson coefficients they are re-evaluated at this
    card's site, so the change is the carrier's own; otherwise the stored curves are compared
    (a change of site then shows up as a change).  Verdict: ``SWING_WARRANTED`` when the A–E
    change is significant (χ², ``p < agreement_p``) and the curve moved by more than
    ``drift_limit_deg`` somewhere; ``INCONCLUSIVE`` when not significant but the band of the
    change reaches the limit; calendar (``swing_interval_days``) and location (old carrier
    moved to this site changes by more than the limit) are further reasons for a swing.
    """
    from scipy.stats import chi2 as _chi2

    opt = options or CardOptions()
    k = opt.band_sigmas
    h = opt.headings_deg
    psi = np.radians(h)
    location = None
    if previous.carrier is not None:
        old_site = Site(site.inclination_rad, site.total_nT, SiteSource.GIVEN)
        d_old, J_old = _raw_jacobian(previous.carrier.A, previous.carrier.p_nT,
                                     old_site.inclination_rad, old_site.total_nT, psi)
        cov_old = previous.carrier.covariance.copy()
        cov_old[12:, :] = 0.0
        cov_old[:, 12:] = 0.0
        old = np.degrees(d_old)
        old_sig = np.degrees(_band(J_old, cov_old))
        L = _fourier(np.eye(psi.size), psi)
        LJ = L @ J_old
        old_terms = np.degrees(L @ d_old)
        old_terms_cov = np.degrees(np.degrees(LJ @ cov_old @ LJ.T))
        basis = "earlier carrier's Poisson coefficients re-evaluated at this site"
        if previous.site is not None:
            d_there = exact_deviation(previous.carrier.A, previous.carrier.p_nT,
                                      previous.site.inclination_rad, previous.site.total_nT, psi)
            location = float(np.max(np.abs(np.degrees(wrap_angle(d_old - d_there)))))
    else:
        old = np.interp(h, previous.heading_mag_deg, previous.deviation_deg, period=360.0)
        old_sig = np.interp(h, previous.heading_mag_deg, previous.deviation_sigma_deg,
                            period=360.0)
        old_terms = previous.terms_deg
        old_terms_cov = np.diag(previous.terms_sigma_deg**2)
        basis = "stored curves compared (the earlier card has no Poisson coefficients)"
    change = curve_deg - old
    change_sig = np.hypot(curve_sigma_deg, old_sig)
    im = int(np.argmax(np.abs(change)))
    tc = terms.value_deg - old_terms
    tcov = terms.covariance_deg2 + old_terms_cov
    tsig = np.sqrt(np.maximum(np.diag(tcov), 0.0))
    try:
        chi2 = float(tc @ np.linalg.solve(tcov, tc)) if np.all(tsig > 0) else float("inf")
    except np.linalg.LinAlgError:
        chi2 = float(np.sum(np.where(tsig > 0, tc / np.where(tsig > 0, tsig, 1.0), np.inf) ** 2))
    p = float(_chi2.sf(chi2, 5)) if np.isfinite(chi2) else 0.0
    significant = p < opt.agreement_p
    big = abs(change[im]) > opt.drift_limit_deg
    reach = float(np.max(np.abs(change) + k * change_sig)) > opt.drift_limit_deg
    reasons = []
    if significant and big:
        verdict = DriftVerdict.SWING_WARRANTED
        reasons.append(f"deviation changed by {change[im]:+.2f} ± {change_sig[im]:.2f}° at "
                       f"{h[im]:.0f}° (limit {opt.drift_limit_deg:g}°, A–E change significant, "
                       f"p = {p:.2g})")
    elif significant:
        verdict = DriftVerdict.CHANGED_WITHIN_LIMIT
    elif reach:
        verdict = DriftVerdict.INCONCLUSIVE
        reasons.append(f"the change is not significant but its {k:g}σ band reaches the "
                       f"{opt.drift_limit_deg:g}° limit: the uncertainty is too large to rule "
                       "out a change")
    else:
        verdict = DriftVerdict.NO_SIGNIFICANT_CHANGE
    days = None
    due = False
    if date is not None and previous.date is not None:
        days = (date - previous.date).days
        if days > opt.swing_interval_days:
            due = True
            reasons.append(f"{days} days since the earlier card (calendar interval "
                           f"{opt.swing_interval_days:.0f} days)")
    moved = location is not None and location > opt.drift_limit_deg
    if moved:
        reasons.append(f"moving the earlier carrier from its site to this one changes its "
                       f"deviation by up to {location:.2f}° (large change of location)")
    warranted = verdict is DriftVerdict.SWING_WARRANTED or due or moved
    return Drift(previous, basis, tc, tsig, change, change_sig, float(change[im]),
                 float(change_sig[im]), float(h[im]), chi2, p, bool(significant), location,
                 days, verdict, bool(warranted), tuple(reasons))


# ------------------------------------------------------------------ the card


@dataclass(frozen=True)
class DeviationCard:
    """Everything the maintenance record and the placard show.

    Attributes
    ----------
    site : Site
    carrier : Carrier
    options : CardOptions
    aircraft, conditions : str
        Identification and the electrical/engine state the card holds for.
    heading_mag_deg : ndarray (N,)
        Magnetic headings of the curve, degrees.
    deviation_deg, deviation_sigma_deg : ndarray (N,)
        Exact uncompensated deviation and its σ.
    residual_sigma_deg : ndarray (N,)
        σ of the residual deviation after in-flight compensation (its expected value is 0).
    compensator_residual_deg, compensator_residual_sigma_deg : ndarray (N,)
        What is left after a classical compensator removes A, B and C.
    terms : FourierTerms
    index_sigma_deg : float
        σ of the constant part of the residual after in-flight compensation.
    residual_max_deg : float
        Largest ``band_sigmas``·σ of the residual after in-flight compensation.
    cards : tuple of CorrectionCard
    invertible : bool
        Compass reading increases monotonically with heading (the card is unambiguous).
    limits : tuple of LimitCheck
    swing : SwingComparison | None
    interference : Interference | None
    drift : Drift | None
    notes : tuple of str
    """

    site: Site
    carrier: Carrier
    options: CardOptions
    aircraft: str
    conditions: str
    heading_mag_deg: NDArray[np.float64]
    deviation_deg: NDArray[np.float64]
    deviation_sigma_deg: NDArray[np.float64]
    residual_sigma_deg: NDArray[np.float64]
    compensator_residual_deg: NDArray[np.float64]
    compensator_residual_sigma_deg: NDArray[np.float64]
    terms: FourierTerms
    index_sigma_deg: float
    residual_max_deg: float
    cards: tuple[CorrectionCard, ...]
    invertible: bool
    limits: tuple[LimitCheck, ...]
    swing: SwingComparison | None = None
    interference: Interference | None = None
    drift: Drift | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def passed(self) -> bool:
        """All limits passed."""
        return all(c.passed for c in self.limits)

    def card(self, step_deg: float) -> CorrectionCard:
        """The FOR/STEER card at ``step_deg``."""
        for c in self.cards:
            if abs(c.step_deg - step_deg) < 1e-9:
                return c
        raise KeyError(f"no card at {step_deg:g}° (has {[c.step_deg for c in self.cards]})")

    def to_dict(self) -> dict[str, Any]:
        """The ``card.json`` content (:data:`SCHEMA`, documented in ``docs/card.md``)."""
        from .. import __version__

        s = self.site
        sig = np.sqrt(np.maximum(np.diag(_site_covariance(self.carrier, s)), 0.0))
        site = {
            "source": s.source.value, "model": s.model,
            "lat_deg": s.lat_deg, "lon_deg": s.lon_deg, "alt_m": s.alt_m,
            "date": None if s.date is None else s.date.isoformat(),
            "inclination_deg": float(np.degrees(s.inclination_rad)),
            "inclination_sigma_deg": float(np.degrees(sig[12])),
            "field_nT": s.total_nT, "field_sigma_nT": float(sig[13]),
            "horizontal_nT": s.horizontal_nT, "vertical_nT": s.vertical_nT,
            "declination_deg": (None if s.declination_rad is None
                                else float(np.degrees(s.declination_rad))),
        }
        steps = sorted(self.cards, key=lambda c: c.step_deg)
        return {
            "schema": SCHEMA,
            "sign_convention": SIGN_CONVENTION,
            "generated_by": f"magheading {__version__}",
            "aircraft": self.aircraft,
            "conditions": self.conditions,
            "source": self.carrier.source,
            "covariance": self.carrier.covariance_kind.value,
            "site": site,
            **self.terms.as_dict(),
            "closed_form": {f"{t}_deg": float(v)
                            for t, v in zip(_TERMS, self.terms.closed_form_deg, strict=True)},
            "higher_harmonics_max_deg": self.terms.higher_harmonics_max_deg,
            "band_sigmas": self.options.band_sigmas,
            "max_abs_deviation_deg": float(np.max(np.abs(self.deviation_deg))),
            "curve": [{"heading_mag_deg": float(h), "deviation_deg": float(d),
                       "deviation_sigma_deg": float(sd), "residual_deg": 0.0,
                       "residual_sigma_deg": float(rs),
                       "compensator_residual_deg": float(cr)}
                      for h, d, sd, rs, cr in zip(self.heading_mag_deg, self.deviation_deg,
                                                  self.deviation_sigma_deg,
                                                  self.residual_sigma_deg,
                                                  self.compensator_residual_deg, strict=True)],
            "card": steps[0].to_list(),
            "cards": [{"step_deg": c.step_deg, "rows": c.to_list()} for c in steps],
            "card_invertible": self.invertible,
            "residual_max_deg": self.residual_max_deg,
            "index_sigma_deg": self.index_sigma_deg,
            "compensator_residual_max_deg": float(np.max(
                np.abs(self.compensator_residual_deg)
                + self.options.band_sigmas * self.compensator_residual_sigma_deg)),
            "limits": [c.to_dict() for c in self.limits],
            "pass": self.passed,
            "swing_comparison": None if self.swing is None else self.swing.to_dict(),
            "interference": None if self.interference is None else self.interference.to_dict(),
            "drift": None if self.drift is None else self.drift.to_dict(),
            "poisson": {"A": self.carrier.A.tolist(), "p_nT": self.carrier.p_nT.tolist(),
                        "parameters": list(PARAMETER_NAMES),
                        "covariance": _site_covariance(self.carrier, s).tolist(),
                        "covariance_kind": self.carrier.covariance_kind.value,
                        "source": self.carrier.source},
            "notes": list(self.notes),
        }


def deviation_card(
    carrier: Carrier,
    site: Site,
    options: CardOptions | None = None,
    *,
    aircraft: str = "",
    conditions: str = "",
    swing: Swing | None = None,
    steps: Sequence[CarrierStep] = (),
    previous: PreviousCard | None = None,
) -> DeviationCard:
    """Build the deviation card of the uncompensated fluxgate channel.

    Parameters
    ----------
    carrier : Carrier
        Identified coefficients and covariance.
    site : Site
        Inclination and field (and where they come from).
    options : CardOptions, optional
    aircraft, conditions : str
        Printed on the card (e.g. ``"radios on, generators on"``).
    swing : Swing, optional
        A ground swing to fit and compare with.
    steps : sequence of CarrierStep
        Carrier-field steps at switched loads (interference check).
    previous : PreviousCard, optional
        An earlier card (drift check).

    Returns
    -------
    DeviationCard
    """
    opt = options or CardOptions()
    k = opt.band_sigmas
    h_deg = opt.headings_deg
    psi = np.radians(h_deg)
    inc, tot = site.inclination_rad, site.total_nT
    cov = _site_covariance(carrier, site)
    d, J = _raw_jacobian(carrier.A, carrier.p_nT, inc, tot, psi)
    dev = np.degrees(d)
    dev_sig = np.degrees(_band(J, cov))
    # A–E: least squares over the headings (linear in the curve, so σ follows exactly)
    L = _fourier(np.eye(psi.size), psi)
    G = _basis(psi)
    val = np.degrees(L @ d)
    LJ = L @ J
    tcov = np.degrees(np.degrees(LJ @ cov @ LJ.T))
    closed = np.degrees(deviation_coefficients(carrier.A, carrier.p_nT, inc, tot).as_array())
    harmonics = float(np.max(np.abs(dev - G @ val)))
    terms = FourierTerms(val, np.sqrt(np.maximum(np.diag(tcov), 0.0)), tcov, closed, harmonics)
    # after in-flight compensation
    K = _compensated_jacobian(carrier.A, inc, tot, psi)
    res_sig = np.degrees(_band(K, cov))
    index_sig = float(np.degrees(_band((L[0] @ K)[None, :], cov)[0]))
    # after a classical compensator (A rotated out, B and C by magnets)
    P3 = np.eye(psi.size) - G[:, :3] @ L[:3]
    comp_res = P3 @ dev
    comp_sig = np.degrees(_band(P3 @ J, cov))
    # FOR/STEER cards, exact at the card headings
    cards = []
    for step in sorted(opt.card_steps_deg):
        fors = np.arange(int(round(360.0 / step))) * step
        dv, sv = deviation_curve_with_sigma(carrier, site, fors)
        steer = wrap_deg_360(fors - dv)
        cards.append(CorrectionCard(float(step), tuple(
            CardRow(float(f), float(s), float(x), float(e))
            for f, s, x, e in zip(fors, steer, dv, sv, strict=True))))
    fine = np.radians(np.arange(0.0, 360.0, 0.25))
    reading = np.unwrap(fine - exact_deviation(carrier.A, carrier.p_nT, inc, tot, fine))
    invertible = bool(np.all(np.diff(np.r_[reading, reading[0] + 2 * np.pi]) > 0))
    notes: list[str] = []
    if carrier.covariance_kind is CovarianceKind.DIAGONAL:
        notes.append("only the sigmas of the coefficients were available (estimate table): "
                     "their correlations are ignored, so the band is approximate (use a "
                     "calibrate JSON or the estimator's final covariance for the full one)")
    elif carrier.covariance_kind is CovarianceKind.NONE:
        notes.append("coefficients taken as exact: no uncertainty band")
    else:
        notes.append("band from the full coefficient covariance")
    if site.source is SiteSource.ESTIMATE:
        notes.append("inclination and field are the estimator's own, their uncertainty "
                     "propagated")
    else:
        notes.append(f"inclination and field from {site.model or 'the given values'}; their "
                     "uncertainty is not propagated")
    if not invertible:
        notes.append("the compass reading is not monotonic in heading: the FOR/STEER card is "
                     "ambiguous; compensate before using a card")
    rad_note = ("deviation of the level, uncompensated fluxgate channel; each value includes "
                f"{k:g}σ")
    limits = [
        _check("deviation, uncompensated channel", "14 CFR 25.1327 / 29.1327",
               opt.deviation_limit_deg, float(np.max(np.abs(dev) + k * dev_sig)),
               f"largest |deviation| + {k:g}σ over level headings; " + rad_note),
        _check("deviation after A/B/C compensator adjustment", "14 CFR 25.1327 / 29.1327",
               opt.deviation_limit_deg, float(np.max(np.abs(comp_res) + k * comp_sig)),
               "what remains when A is rotated out and B, C cancelled by magnets "
               "(D, E and higher harmonics)"),
        _check("deviation after in-flight compensation", "14 CFR 25.1327 / 29.1327",
               opt.deviation_limit_deg, float(np.max(k * res_sig)),
               f"{k:g}σ of the compensated heading from the coefficient covariance"),
        _check("slaved heading accuracy after in-flight compensation", "common practice ±2°",
               opt.slaved_limit_deg, float(np.max(k * res_sig)),
               f"{k:g}σ of the compensated heading, largest over headings"),
        _check("index error after in-flight compensation", "remote compass, 1°",
               opt.index_limit_deg, k * index_sig,
               f"{k:g}σ of the constant part (A) of the compensated residual"),
    ]
    steps_sorted = sorted(opt.card_steps_deg)
    limits.append(_check("placard increments", "14 CFR 25.1547 (≤ 45°)", 45.0,
                         max(steps_sorted), "coarsest card printed"))
    limits.append(_check("placard increments", "14 CFR 23.1547 (≤ 30°, older rule)", 30.0,
                         min(steps_sorted), "finest card printed"))
    if not conditions:
        notes.append("25.1547 asks the placard to state whether radios were on or off and "
                     "engines operating: no conditions were given")
    swing_cmp = compare_swing(swing, carrier, site, terms, opt) if swing is not None else None
    interf = None
    if steps:
        interf = interference(steps, carrier, site, opt)
        for c in interf.checks:
            what = f"carrier-field step at {c.step.time_s:.1f} s" + (
                f" ({c.step.label})" if c.step.label else "")
            limits.append(_check(f"{what}: horizontal", "interference reference 5 mG",
                                 opt.horizontal_step_limit_nT,
                                 c.horizontal_nT + k * c.horizontal_sigma_nT,
                                 f"largest horizontal field step + {k:g}σ", unit="nT"))
            limits.append(_check(f"{what}: vertical", "interference reference 8 mG",
                                 opt.vertical_step_limit_nT,
                                 c.vertical_nT + k * c.vertical_sigma_nT,
                                 f"largest vertical field step + {k:g}σ", unit="nT"))
            limits.append(_check(f"{what}: heading effect",
                                 "14 CFR 23.1547 (> 10°: on the placard)",
                                 opt.load_placard_deg,
                                 abs(c.heading_effect_deg) + k * c.heading_effect_sigma_deg,
                                 f"largest change of deviation + {k:g}σ"))
    drift_rep = None
    if previous is not None:
        drift_rep = drift(previous, carrier, site, terms, dev, dev_sig, opt, site.date)
    return DeviationCard(
        site=site, carrier=carrier, options=opt, aircraft=aircraft, conditions=conditions,
        heading_mag_deg=h_deg, deviation_deg=dev, deviation_sigma_deg=dev_sig,
        residual_sigma_deg=res_sig, compensator_residual_deg=comp_res,
        compensator_residual_sigma_deg=comp_sig, terms=terms, index_sigma_deg=index_sig,
        residual_max_deg=float(np.max(k * res_sig)), cards=tuple(cards), invertible=invertible,
        limits=tuple(limits), swing=swing_cmp, interference=interf, drift=drift_rep,
        notes=tuple(notes))
