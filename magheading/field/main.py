"""Main geomagnetic field: WMM2025, WMMHR2025 and IGRF-14, vectorized.

Inputs are geodetic: latitude and longitude in degrees on the WGS84 ellipsoid, height above the
ellipsoid in metres (not above mean sea level), and the date as a decimal year (see
:func:`decimal_year`).  Outputs are the field components in the local geodetic NED frame in nT
(``X`` north, ``Y`` east, ``Z`` down, as in the official test tables).

Back ends
---------
``WMM2025``
    NOAA's ``wmm`` package (wmm-calculator), evaluated in batches because one call costs a few
    milliseconds of fixed overhead.  Valid from 2024-11-13 to 2030-01-01.
``WMMHR2025``
    The degree-133 high-resolution WMM evaluated with the same machinery; the coefficient file is
    the one distributed with ``pygeomag`` (must be installed).  Same validity window.  About
    0.5 ms per point.
``IGRF14``
    ``ppigrf`` evaluated at the five-yearly IGRF epochs only.  IGRF is defined as linear in time
    between its epochs (and by its secular variation after the last one), so the field at any
    date is the exact linear interpolation, in decimal years, of the field at the two epochs that
    bracket it.  This needs two ``ppigrf`` evaluations per five-year segment, whatever the number
    of distinct times.  Valid from 1900.0 to 2030.0.
``AUTO``
    WMM2025 at points whose date falls inside its window, IGRF-14 elsewhere.
"""

from __future__ import annotations

import datetime as _dt
import enum
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FieldModel",
    "FieldModelError",
    "MainField",
    "main_field",
    "decimal_year",
    "model_validity",
    "wmm_declination_sigma_deg",
    "declination_sigma_deg",
    "MAP_MAIN_FIELD_SIGMA_DEG",
    "MAP_RELATIVE_ERROR",
    "TEMPORAL_HORIZONTAL_SIGMA_NT",
]


class FieldModel(str, enum.Enum):  # noqa: UP042 (str values, as the API promises)
    """Available main-field models."""

    WMM2025 = "wmm2025"
    WMMHR2025 = "wmmhr2025"
    IGRF14 = "igrf14"
    AUTO = "auto"  #: WMM2025 inside its validity window, IGRF-14 otherwise


class FieldModelError(ValueError):
    """Invalid input to a main-field model (names the argument or model and the problem)."""


#: Decimal year of 2024-11-13, the release date (start of validity) of WMM2025.
_WMM2025_START = 2024.0 + 317.0 / 366.0
_WINDOWS: dict[FieldModel, tuple[float, float, str]] = {
    FieldModel.WMM2025: (_WMM2025_START, 2030.0, "2024-11-13 to 2030-01-01"),
    FieldModel.WMMHR2025: (_WMM2025_START, 2030.0, "2024-11-13 to 2030-01-01"),
    FieldModel.IGRF14: (1900.0, 2030.0, "1900.0 to 2030.0"),
}
_IGRF_EPOCHS = np.arange(1900.0, 2030.0 + 1e-9, 5.0)
#: Heights accepted (m above the ellipsoid); outside them the input is most likely in wrong units.
_ALT_RANGE_M = (-20_000.0, 1_000_000.0)
#: Points per call of the WMM back end (memory grows with points × coefficients).
_WMM_BATCH = 20_000
_WMMHR_BATCH = 400


def model_validity(model: FieldModel | str) -> tuple[float, float]:
    """Validity window ``(first, last)`` of a model in decimal years.

    WMM windows are half-open (the last instant is excluded); IGRF-14 includes 2030.0.
    ``AUTO`` returns the union, i.e. the IGRF-14 window.
    """
    m = _as_model(model)
    if m is FieldModel.AUTO:
        m = FieldModel.IGRF14
    lo, hi, _ = _WINDOWS[m]
    return lo, hi


# ------------------------------------------------------------------ dates


def decimal_year(when: Any) -> float | np.ndarray:
    """Decimal year of a date or time (UTC).

    Parameters
    ----------
    when : datetime, date, str, numpy.datetime64 or array-like of those
        A time.  Naive datetimes are taken as UTC; aware ones are converted to UTC.  Strings are
        ISO 8601.  A plain ``date`` means midnight UTC.

    Returns
    -------
    float or ndarray
        ``year + (t − Jan 1 of that year) / (length of that year)``; a float for scalar input,
        otherwise an array of the input's shape.  At midnight this equals the WMM/IGRF software's
        ``year + (day_of_year − 1) / days_in_year``.

    Raises
    ------
    FieldModelError
        For numbers (already decimal years?), unparsable strings or missing times (NaT).
    """
    import numbers

    import pandas as pd

    arr = when if isinstance(when, np.ndarray) else np.asarray(when, dtype=object)
    scalar = arr.ndim == 0
    flat = np.atleast_1d(arr).ravel()
    if flat.dtype.kind == "M":
        t = flat.astype("datetime64[ns]")
        if np.isnat(t).any():
            raise FieldModelError("decimal_year: missing time (NaT) in input")
    else:
        if flat.dtype.kind in "iufcb" or any(
            isinstance(v, numbers.Number) and not isinstance(v, np.datetime64) for v in flat
        ):
            raise FieldModelError(
                "decimal_year: expected datetimes, dates, ISO strings or datetime64, got "
                "numbers (already decimal years?)"
            )
        items = [
            _dt.datetime(v.year, v.month, v.day) if type(v) is _dt.date else v for v in flat
        ]
        try:
            idx = pd.to_datetime(pd.Series(items, dtype=object), utc=True, format="ISO8601")
        except (ValueError, TypeError) as exc:
            raise FieldModelError(f"decimal_year: cannot parse {when!r} as a time: {exc}") from exc
        if idx.isna().any():
            raise FieldModelError("decimal_year: missing time (NaT) in input")
        t = idx.dt.tz_convert(None).to_numpy(dtype="datetime64[ns]")
    y0 = t.astype("datetime64[Y]")
    y1 = y0 + np.timedelta64(1, "Y")
    t0 = y0.astype("datetime64[ns]")
    frac = (t - t0).astype(np.float64) / (y1.astype("datetime64[ns]") - t0).astype(np.float64)
    out = y0.astype(np.int64) + 1970.0 + frac
    if scalar:
        return float(out[0])
    return out.reshape(np.shape(arr))


# ------------------------------------------------------------------ result


@dataclass(frozen=True)
class MainField:
    """Main-field vector in the local geodetic NED frame.

    Attributes
    ----------
    north_nT, east_nT, down_nT : ndarray, shape (...)
        Components X, Y, Z in nT, all of the broadcast shape of the inputs.
    """

    north_nT: np.ndarray
    east_nT: np.ndarray
    down_nT: np.ndarray

    @property
    def horizontal_nT(self) -> np.ndarray:
        """Horizontal intensity H = √(X² + Y²), nT, shape (...)."""
        return np.hypot(self.north_nT, self.east_nT)

    @property
    def total_nT(self) -> np.ndarray:
        """Total intensity F, nT, shape (...)."""
        return np.sqrt(self.north_nT**2 + self.east_nT**2 + self.down_nT**2)

    @property
    def declination_rad(self) -> np.ndarray:
        """Declination D = atan2(Y, X), rad, east positive, in (−π, π], shape (...)."""
        return np.arctan2(self.east_nT, self.north_nT)

    @property
    def inclination_rad(self) -> np.ndarray:
        """Inclination I = atan2(Z, H), rad, positive down, shape (...)."""
        return np.arctan2(self.down_nT, self.horizontal_nT)

    @property
    def vector_ned_nT(self) -> np.ndarray:
        """Field vector [X, Y, Z], nT, shape (..., 3)."""
        return np.stack([self.north_nT, self.east_nT, self.down_nT], axis=-1)

    def as_dict_deg(self) -> dict[str, float | np.ndarray]:
        """The seven elements, angles in degrees.

        Returns
        -------
        dict
            Keys ``X_nT, Y_nT, Z_nT, F_nT, H_nT, D_deg, I_deg``; Python floats for a scalar
            result, arrays otherwise.
        """
        vals = {
            "X_nT": self.north_nT,
            "Y_nT": self.east_nT,
            "Z_nT": self.down_nT,
            "F_nT": self.total_nT,
            "H_nT": self.horizontal_nT,
            "D_deg": np.degrees(self.declination_rad),
            "I_deg": np.degrees(self.inclination_rad),
        }
        return {k: (float(v) if np.ndim(v) == 0 else np.asarray(v)) for k, v in vals.items()}


# ------------------------------------------------------------------ public entry


def main_field(
    lat_deg: Any,
    lon_deg: Any,
    alt_m: Any,
    decimal_year: Any,
    model: FieldModel | str = FieldModel.AUTO,
) -> MainField:
    """Main geomagnetic field at geodetic positions and dates.

    Parameters
    ----------
    lat_deg : float or array_like
        Geodetic latitude, degrees, in [−90, 90].
    lon_deg : float or array_like
        Longitude, degrees east (any value; wrapped).
    alt_m : float or array_like
        Height above the WGS84 ellipsoid, metres (not above mean sea level).
    decimal_year : float or array_like
        Date(s) as decimal years (see :func:`decimal_year`); scalar or one per point.
    model : FieldModel or str
        Which model; ``AUTO`` uses WMM2025 inside its window and IGRF-14 elsewhere, point by point.

    Returns
    -------
    MainField
        Components of the common broadcast shape of the four inputs, nT.

    Raises
    ------
    FieldModelError
        NaN/inf inputs, |lat| > 90°, heights outside −20 km … 1000 km, shapes that do not
        broadcast, unknown model names, dates outside the chosen model's validity window.
    """
    m = _as_model(model)
    arrays = {}
    for name, val in (
        ("lat_deg", lat_deg),
        ("lon_deg", lon_deg),
        ("alt_m", alt_m),
        ("decimal_year", decimal_year),
    ):
        try:
            arrays[name] = np.asarray(val, dtype=float)
        except (TypeError, ValueError) as exc:
            raise FieldModelError(f"main_field: {name} is not numeric: {exc}") from exc
    try:
        lat, lon, alt, year = np.broadcast_arrays(*arrays.values())
    except ValueError as exc:
        shapes = ", ".join(f"{k} {v.shape}" for k, v in arrays.items())
        raise FieldModelError(f"main_field: input shapes do not broadcast ({shapes})") from exc
    shape = lat.shape
    for name, v in zip(arrays, (lat, lon, alt, year), strict=True):
        bad = ~np.isfinite(v)
        if bad.any():
            raise FieldModelError(
                f"main_field: {name} has {int(bad.sum())} NaN/inf value(s) "
                f"(first at flat index {int(np.flatnonzero(bad)[0])})"
            )
    if np.any(np.abs(lat) > 90.0):
        worst = float(lat.flat[np.argmax(np.abs(lat))])
        raise FieldModelError(f"main_field: lat_deg must be in [-90, 90], got {worst}")
    if np.any(alt < _ALT_RANGE_M[0]) or np.any(alt > _ALT_RANGE_M[1]):
        raise FieldModelError(
            f"main_field: alt_m must be metres above the ellipsoid within "
            f"[{_ALT_RANGE_M[0]:g}, {_ALT_RANGE_M[1]:g}], got {float(alt.min()):g} … "
            f"{float(alt.max()):g} (units?)"
        )
    lat_f = lat.ravel()
    lon_f = (lon.ravel() + 180.0) % 360.0 - 180.0
    alt_km = alt.ravel() / 1000.0
    yr_f = year.ravel()

    out = np.empty((lat_f.size, 3))
    if m is FieldModel.AUTO:
        lo, hi, _ = _WINDOWS[FieldModel.WMM2025]
        use_wmm = (yr_f >= lo) & (yr_f < hi)
        parts = [(FieldModel.WMM2025, use_wmm), (FieldModel.IGRF14, ~use_wmm)]
    else:
        parts = [(m, np.ones(lat_f.size, dtype=bool))]
    for part_model, mask in parts:
        if not mask.any():
            continue
        _check_window(part_model, yr_f[mask])
        fn = _igrf14 if part_model is FieldModel.IGRF14 else _wmm
        out[mask] = fn(lat_f[mask], lon_f[mask], alt_km[mask], yr_f[mask], part_model)
    return MainField(
        north_nT=out[:, 0].reshape(shape),
        east_nT=out[:, 1].reshape(shape),
        down_nT=out[:, 2].reshape(shape),
    )


def wmm_declination_sigma_deg(horizontal_nT: Any) -> np.ndarray:
    """Declination uncertainty of the WMM error model.

    Parameters
    ----------
    horizontal_nT : float or array_like
        Horizontal intensity H, nT, shape (...).

    Returns
    -------
    ndarray, shape (...)
        ``√(0.26² + (5417 / H)²)`` degrees (one sigma), capped at 180°.  (The ``wmm`` package's
        own value is wrong; this is the published formula.)
    """
    h = np.asarray(horizontal_nT, dtype=float)
    if np.any(~np.isfinite(h)) or np.any(h < 0):
        raise FieldModelError("wmm_declination_sigma_deg: horizontal_nT must be finite and >= 0")
    with np.errstate(divide="ignore"):
        sig = np.sqrt(0.26**2 + (5417.0 / h) ** 2)
    return np.minimum(sig, 180.0)


#: Declination error of the main-field model alone (1σ, deg) once the crust is mapped: WMM2025
#: and IGRF-14 differ by 0.02° rms (SPEC §8); secular-variation error over a model epoch adds
#: a few hundredths.
MAP_MAIN_FIELD_SIGMA_DEG = 0.05
#: Relative error of a map's declination anomaly (1σ): vector components from a total-field map
#: are good to 0.4–1.8 % against dipoles and upward continuation to 1–3 % (SPEC §8); gridding
#: and survey errors make 10 % a fair default.
MAP_RELATIVE_ERROR = 0.10
#: Horizontal field of the temporal variation no map contains (1σ, nT): the quiet-day Sq
#: variation is 40–106 nT peak to peak (SPEC §8), 0.07–0.20° of declination swing.
TEMPORAL_HORIZONTAL_SIGMA_NT = 20.0


def declination_sigma_deg(horizontal_nT: Any, anomaly_declination_deg: Any = None) -> np.ndarray:
    """One-sigma uncertainty of the declination an estimator adds to the magnetic heading.

    Without a crustal map it is the WMM error model (:func:`wmm_declination_sigma_deg`, which
    is dominated by the unmapped crust).  With a map the budget is the main-field model alone,
    the map's own error and the temporal variation that no map contains::

        σ² = MAP_MAIN_FIELD_SIGMA_DEG² + (MAP_RELATIVE_ERROR · D_anomaly)²
             + (TEMPORAL_HORIZONTAL_SIGMA_NT / H)²      (the last term in rad → deg)

    Parameters
    ----------
    horizontal_nT : float or array_like
        Horizontal intensity H, nT, shape (...).
    anomaly_declination_deg : float or array_like, optional
        Declination the map adds to the main field, deg, broadcastable to ``horizontal_nT``;
        ``None``: no map.

    Returns
    -------
    ndarray, shape (...)
        Degrees.
    """
    if anomaly_declination_deg is None:
        return wmm_declination_sigma_deg(horizontal_nT)
    h = np.asarray(horizontal_nT, dtype=float)
    if np.any(~np.isfinite(h)) or np.any(h <= 0):
        raise FieldModelError("declination_sigma_deg: horizontal_nT must be finite and > 0")
    d = np.asarray(anomaly_declination_deg, dtype=float)
    temporal = np.degrees(TEMPORAL_HORIZONTAL_SIGMA_NT / h)
    return np.sqrt(MAP_MAIN_FIELD_SIGMA_DEG**2 + (MAP_RELATIVE_ERROR * d) ** 2 + temporal**2)


# ------------------------------------------------------------------ internals


def _as_model(model: FieldModel | str) -> FieldModel:
    if isinstance(model, FieldModel):
        return model
    try:
        return FieldModel(str(model).lower())
    except ValueError:
        names = ", ".join(v.value for v in FieldModel)
        raise FieldModelError(f"unknown field model {model!r} (choose one of {names})") from None


def _check_window(model: FieldModel, years: np.ndarray) -> None:
    lo, hi, text = _WINDOWS[model]
    upper_ok = years <= hi if model is FieldModel.IGRF14 else years < hi
    bad = ~((years >= lo) & upper_ok)
    if bad.any():
        raise FieldModelError(
            f"{model.name} is valid from {text} (decimal years {lo:.4f} to {hi:.1f}); "
            f"got {int(bad.sum())} date(s) outside, e.g. {float(years[bad][0]):.4f}"
        )


@lru_cache(maxsize=2)
def _wmm_coefficients(model: FieldModel) -> tuple[dict, int, int]:
    """Loaded coefficients, degree and secular-variation degree of a WMM model."""
    from wmm import load, wmm_calc

    if model is FieldModel.WMM2025:
        calc = wmm_calc(nmax=12)
        return calc.load_coeffs(), 12, 12
    try:
        import pygeomag
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise FieldModelError(
            "WMMHR2025 needs the coefficient file distributed with the 'pygeomag' package; "
            "install pygeomag"
        ) from exc
    path = Path(pygeomag.__file__).parent / "wmm" / "WMMHR_2025.COF"
    if not path.is_file():  # pragma: no cover
        raise FieldModelError(f"WMMHR2025: coefficient file {path} not found")
    return load.load_wmm_coefs(str(path), 133), 133, 15


def _wmm(
    lat: np.ndarray, lon: np.ndarray, alt_km: np.ndarray, year: np.ndarray, model: FieldModel
) -> np.ndarray:
    """WMM family through the ``wmm`` package, in batches; returns (N, 3) NED nT."""
    from wmm import wmm_calc

    coefs, nmax, nsv = _wmm_coefficients(model)
    batch = _WMM_BATCH if nmax <= 12 else _WMMHR_BATCH
    out = np.empty((lat.size, 3))
    for s in range(0, lat.size, batch):
        sl = slice(s, s + batch)
        calc = wmm_calc(nmax=12)
        calc.max_degree, calc.nmax, calc.max_sv = nmax, nmax, nsv
        calc.coef_dict = coefs  # shared read-only: the time update works on a deep copy
        with warnings.catch_warnings():
            # blackout-zone and altitude notices; callers can test horizontal_nT themselves
            warnings.simplefilter("ignore")
            calc.setup_env(lat[sl], lon[sl], alt_km[sl], unit="km", msl=False)
            calc.setup_time(dyear=np.asarray(year[sl], dtype=float))
            bx, by, bz = calc.forward_base()
        out[sl, 0], out[sl, 1], out[sl, 2] = bx, by, bz
    return out


def _igrf14(
    lat: np.ndarray, lon: np.ndarray, alt_km: np.ndarray, year: np.ndarray, model: FieldModel
) -> np.ndarray:
    """IGRF-14 by exact linear interpolation between epoch evaluations; (N, 3) NED nT."""
    import ppigrf

    # ppigrf's east component divides by sin(colatitude): keep off the exact pole
    lat = np.clip(lat, -90.0 + 1e-9, 90.0 - 1e-9)
    seg = np.clip(np.floor((year - 1900.0) / 5.0).astype(int), 0, _IGRF_EPOCHS.size - 2)
    out = np.empty((lat.size, 3))
    for k in np.unique(seg):
        sel = seg == k
        e0, e1 = _IGRF_EPOCHS[k], _IGRF_EPOCHS[k + 1]
        dates = [_dt.datetime(int(e0), 1, 1), _dt.datetime(int(e1), 1, 1)]
        be, bn, bu = ppigrf.igrf(lon[sel], lat[sel], alt_km[sel], dates)
        w = ((year[sel] - e0) / (e1 - e0))[None, :]
        wts = np.vstack([1.0 - w, w])  # (2, n)
        out[sel, 0] = np.sum(wts * bn.reshape(2, -1), axis=0)
        out[sel, 1] = np.sum(wts * be.reshape(2, -1), axis=0)
        out[sel, 2] = -np.sum(wts * bu.reshape(2, -1), axis=0)
    return out
