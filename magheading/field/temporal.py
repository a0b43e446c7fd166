"""Temporal variations of the geomagnetic field: quiet-day (Sq) daily variation, disturbances.

The variation is returned as a field vector in the local geodetic NED frame (nT) to be added to
the main field and the crustal anomaly.  Three independent parts, each switchable in
:class:`TemporalVariationConfig`:

Daily (Sq) variation
    NOAA/CIRES' DIFI model (package ``pydifi``, imported as ``DIFI``) of the solar-quiet
    ionospheric currents and their induced counterpart: a function of geodetic position, UT,
    season and the F10.7 solar-flux index.  The package's own F10.7 table ends in 2025, so the
    index is always passed explicitly (``f107_sfu``).  Outside the years DIFI was fitted to, its
    time dependence (local time and season harmonics) is used as a climatology.  The model is
    evaluated on a two-minute grid of whole UTC minutes spanning the samples (positions
    interpolated along the track) and interpolated with a cubic spline; the Sq field changes on
    hour scales, so the interpolation error is far below 0.01 nT.
Disturbance
    A first-order Gauss–Markov process, independent on each NED axis: stationary, variance
    ``σ²``, autocorrelation ``exp(−|Δt| / τ)``; the exact discretisation is used, so irregular
    sampling is fine.
Storm
    A step of ``storm_amplitude_nT`` in the north component at ``storm_onset_s`` recovering
    exponentially with time constant ``storm_recovery_s`` (negative amplitudes model the main
    phase depression of a magnetic storm).
"""

from __future__ import annotations

import datetime as _dt
import enum
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "DifiModel",
    "TemporalVariationConfig",
    "TemporalVariationError",
    "sq_variation_ned",
    "temporal_variation_ned",
]

#: Spacing of the Sq evaluation grid, s (whole UTC minutes, as DIFI takes integer minutes).
_SQ_STEP_S = 120


class TemporalVariationError(ValueError):
    """Invalid input to the temporal-variation model (names the argument and the problem)."""


class DifiModel(str, enum.Enum):  # noqa: UP042
    """Coefficient sets of the DIFI Sq model."""

    DIFI8 = "difi8"  #: DIFI-8 (Swarm, 2014–2024)
    XDIFI2 = "xdifi2"  #: xDIFI-2 (Swarm + CHAMP, 2001–2024)


@dataclass(frozen=True)
class TemporalVariationConfig:
    """What temporal variations to add, with their parameters.

    Attributes
    ----------
    diurnal : bool
        Add the quiet-day Sq variation of the DIFI model (default True).
    f107_sfu : float
        F10.7 solar radio flux in solar flux units (10⁻²² W m⁻² Hz⁻¹) driving the Sq amplitude;
        default 120 sfu (moderate solar activity; ~70 at minimum, ~200 at maximum).
    difi_model : DifiModel
        DIFI coefficient set (default DIFI-8).
    disturbance_sigma_nT : float
        Standard deviation of the Gauss–Markov disturbance on each NED axis, nT (default 0: off).
        Disturbed days: 5–30 nT.
    disturbance_tau_s : float
        Correlation time of that process, s (default 600).
    storm_amplitude_nT : float
        Step of the north component at the storm onset, nT (default 0: off).
    storm_onset_s : float or None
        Onset time in the record's ``time_s`` scale, s; required when the amplitude is non-zero.
    storm_recovery_s : float
        Time constant of the exponential recovery, s (default 3600).
    """

    diurnal: bool = True
    f107_sfu: float = 120.0
    difi_model: DifiModel = DifiModel.DIFI8
    disturbance_sigma_nT: float = 0.0
    disturbance_tau_s: float = 600.0
    storm_amplitude_nT: float = 0.0
    storm_onset_s: float | None = None
    storm_recovery_s: float = 3600.0

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> TemporalVariationError:
            return TemporalVariationError(f"TemporalVariationConfig.{name}: {why}")

        if not (np.isfinite(self.f107_sfu) and 0.0 < self.f107_sfu <= 500.0):
            raise bad("f107_sfu", f"must be in (0, 500] sfu, got {self.f107_sfu}")
        try:
            object.__setattr__(self, "difi_model", DifiModel(self.difi_model))
        except ValueError:
            names = ", ".join(m.value for m in DifiModel)
            raise bad("difi_model", f"unknown {self.difi_model!r} (choose {names})") from None
        if not (np.isfinite(self.disturbance_sigma_nT) and self.disturbance_sigma_nT >= 0.0):
            raise bad("disturbance_sigma_nT", f"must be finite and >= 0, got "
                      f"{self.disturbance_sigma_nT}")
        if not (np.isfinite(self.disturbance_tau_s) and self.disturbance_tau_s > 0.0):
            raise bad("disturbance_tau_s", f"must be > 0, got {self.disturbance_tau_s}")
        if not np.isfinite(self.storm_amplitude_nT):
            raise bad("storm_amplitude_nT", "must be finite")
        if not (np.isfinite(self.storm_recovery_s) and self.storm_recovery_s > 0.0):
            raise bad("storm_recovery_s", f"must be > 0, got {self.storm_recovery_s}")
        if self.storm_amplitude_nT != 0.0 and self.storm_onset_s is None:
            raise bad("storm_onset_s", "must be set when storm_amplitude_nT is non-zero")
        if self.storm_onset_s is not None and not np.isfinite(self.storm_onset_s):
            raise bad("storm_onset_s", "must be finite")

    @classmethod
    def none(cls) -> TemporalVariationConfig:
        """A configuration that adds nothing."""
        return cls(diurnal=False)


def temporal_variation_ned(
    time_s: Any,
    start_utc: _dt.datetime,
    lat_deg: Any,
    lon_deg: Any,
    alt_m: Any,
    config: TemporalVariationConfig,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Temporal variation of the geomagnetic field along a track.

    Parameters
    ----------
    time_s : array_like, shape (N,)
        Seconds from ``start_utc``, non-decreasing.
    start_utc : datetime
        UTC time of ``time_s = 0`` (naive datetimes are taken as UTC).
    lat_deg, lon_deg : float or array_like, shape (N,)
        Geodetic latitude and longitude, degrees.
    alt_m : float or array_like, shape (N,)
        Height above the WGS84 ellipsoid, m.
    config : TemporalVariationConfig
        Which parts to add.
    rng : numpy.random.Generator, optional
        Source of randomness; required when ``config.disturbance_sigma_nT > 0``.

    Returns
    -------
    ndarray, shape (N, 3)
        Variation in NED components, nT.
    """
    t = _check_time(time_s)
    n = t.size
    lat, lon, alt = _track(n, lat_deg, lon_deg, alt_m)
    out = np.zeros((n, 3))
    if n == 0:
        return out
    if config.diurnal:
        out += sq_variation_ned(
            t, start_utc, lat, lon, alt, f107_sfu=config.f107_sfu, model=config.difi_model
        )
    if config.disturbance_sigma_nT > 0.0:
        if not isinstance(rng, np.random.Generator):
            raise TemporalVariationError(
                "temporal_variation_ned: rng (numpy.random.Generator) is required when "
                "disturbance_sigma_nT > 0"
            )
        out += _gauss_markov(t, config.disturbance_sigma_nT, config.disturbance_tau_s, rng)
    if config.storm_amplitude_nT != 0.0:
        assert config.storm_onset_s is not None
        dt_on = t - config.storm_onset_s
        after = dt_on >= 0.0
        out[after, 0] += config.storm_amplitude_nT * np.exp(
            -dt_on[after] / config.storm_recovery_s
        )
    return out


def sq_variation_ned(
    time_s: Any,
    start_utc: _dt.datetime,
    lat_deg: Any,
    lon_deg: Any,
    alt_m: Any,
    f107_sfu: float = 120.0,
    model: DifiModel | str = DifiModel.DIFI8,
) -> np.ndarray:
    """Quiet-day (Sq) variation of the DIFI model along a track.

    Parameters
    ----------
    time_s : array_like, shape (N,)
        Seconds from ``start_utc``, non-decreasing.
    start_utc : datetime
        UTC time of ``time_s = 0`` (naive = UTC).
    lat_deg, lon_deg : float or array_like, shape (N,)
        Geodetic latitude and longitude, degrees.
    alt_m : float or array_like, shape (N,)
        Height above the WGS84 ellipsoid, m (below ~80 km for the ground/aircraft case).
    f107_sfu : float
        F10.7 index, sfu.
    model : DifiModel
        Coefficient set.

    Returns
    -------
    ndarray, shape (N, 3)
        Sq field (primary + induced) in NED components, nT.  It is the whole Sq field, so its
        daily mean is not zero.
    """
    from scipy.interpolate import CubicSpline

    t = _check_time(time_s)
    lat, lon, alt = _track(t.size, lat_deg, lon_deg, alt_m)
    if t.size == 0:
        return np.zeros((0, 3))
    try:
        model = DifiModel(model)
    except ValueError:
        raise TemporalVariationError(f"sq_variation_ned: unknown DIFI model {model!r}") from None
    start = _as_utc(start_utc)
    # whole-minute grid covering the samples, at least two nodes
    first = start + _dt.timedelta(seconds=float(t[0]))
    g0 = first.replace(second=0, microsecond=0)
    g0_s = (g0 - start).total_seconds()
    n_nodes = max(2, int(np.ceil((t[-1] - g0_s) / _SQ_STEP_S)) + 1)
    node_s = g0_s + _SQ_STEP_S * np.arange(n_nodes)
    node_dt = [g0 + _dt.timedelta(seconds=_SQ_STEP_S * k) for k in range(n_nodes)]
    lat_n, lon_n, alt_n = _positions_at(node_s, t, lat, lon, alt)

    from DIFI import getSQfield

    with warnings.catch_warnings():
        # DIFI warns about dates outside its fitting interval (handled as a climatology above)
        warnings.simplefilter("ignore")
        b = getSQfield(
            lat_n,
            lon_n,
            np.array([d.year for d in node_dt]),
            np.array([d.month for d in node_dt]),
            np.array([d.day for d in node_dt]),
            hour=np.array([d.hour for d in node_dt]),
            minutes=np.array([d.minute for d in node_dt]),
            h=alt_n / 1000.0,
            f107_1=np.full(n_nodes, float(f107_sfu)),
            model_name=model.value,
        )
    nodes = np.column_stack([b["X"], b["Y"], b["Z"]]).astype(float)
    if not np.all(np.isfinite(nodes)):
        raise TemporalVariationError("sq_variation_ned: DIFI returned non-finite values")
    return CubicSpline(node_s, nodes, axis=0)(t)


# ------------------------------------------------------------------ internals


def _as_utc(when: _dt.datetime) -> _dt.datetime:
    if not isinstance(when, _dt.datetime):
        raise TemporalVariationError(
            f"start_utc must be a datetime, got {type(when).__name__}"
        )
    if when.tzinfo is not None:
        when = when.astimezone(_dt.UTC).replace(tzinfo=None)
    return when


def _check_time(time_s: Any) -> np.ndarray:
    t = np.asarray(time_s, dtype=float)
    if t.ndim != 1:
        raise TemporalVariationError(f"time_s must be 1-D, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise TemporalVariationError(f"time_s has {int((~np.isfinite(t)).sum())} NaN/inf values")
    if np.any(np.diff(t) < 0):
        raise TemporalVariationError("time_s must be non-decreasing")
    return t


def _track(n: int, lat: Any, lon: Any, alt: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    arrays = []
    for name, v in (("lat_deg", lat), ("lon_deg", lon), ("alt_m", alt)):
        a = np.asarray(v, dtype=float)
        if a.ndim == 0:
            a = np.full(n, float(a))
        if a.shape != (n,):
            raise TemporalVariationError(
                f"{name} must be a scalar or have shape ({n},) like time_s, got {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise TemporalVariationError(f"{name} has NaN/inf values")
        arrays.append(a)
    if np.any(np.abs(arrays[0]) > 90.0):
        raise TemporalVariationError("lat_deg must be in [-90, 90]")
    return arrays[0], arrays[1], arrays[2]


def _positions_at(
    node_s: np.ndarray, t: np.ndarray, lat: np.ndarray, lon: np.ndarray, alt: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track position at the grid times (held constant beyond the ends, lon unwrapped)."""
    if t.size == 1:
        one = np.ones(node_s.size)
        return lat[0] * one, ((lon[0] + 180.0) % 360.0 - 180.0) * one, alt[0] * one
    lon_u = np.degrees(np.unwrap(np.radians(lon)))
    lo = np.interp(node_s, t, lon_u)
    return np.interp(node_s, t, lat), (lo + 180.0) % 360.0 - 180.0, np.interp(node_s, t, alt)


def _gauss_markov(
    t: np.ndarray, sigma: float, tau: float, rng: np.random.Generator
) -> np.ndarray:
    """Stationary first-order Gauss–Markov process on three axes, exact discretisation."""
    n = t.size
    w = rng.standard_normal((n, 3))
    phi = np.exp(-np.diff(t) / tau)
    q = sigma * np.sqrt(1.0 - phi**2)
    x = np.empty((n, 3))
    x[0] = sigma * w[0]
    if n > 1 and np.ptp(phi) <= 1e-12 * phi[0]:
        from scipy.signal import lfilter  # uniform sampling: one AR(1) filter per axis

        x[1:], _ = lfilter(
            [1.0], [1.0, -phi[0]], q[0] * w[1:], axis=0, zi=(phi[0] * x[0])[None, :]
        )
        return x
    for k in range(1, n):
        x[k] = phi[k - 1] * x[k - 1] + q[k - 1] * w[k]
    return x
