"""The anomaly grid model: geometry, sampling, upward continuation, vector components, synthesis.

This is the bottom layer of the anomaly code.  It imports nothing else from :mod:`magheading`;
the file formats in :mod:`magheading.field.anomaly_io` build on it, and
:mod:`magheading.field.anomaly` gathers both into the public entry point.

An :class:`AnomalyGrid` is a regular grid of the total-field anomaly ``ΔT`` (nT) on a horizontal
surface at ``alt_m`` metres above the WGS84 ellipsoid, optionally with the anomaly vector in NED
components.  Grid nodes are addressed in a local tangent plane around ``(origin_lat_deg,
origin_lon_deg)``:

Local flat-earth mapping
------------------------
``north_m = R_M(φ0) · (φ − φ0)`` and ``east_m = R_N(φ0) · cos φ0 · (λ − λ0)`` (angles in rad, the
longitude difference wrapped to ``(−π, π]``), with the WGS84 meridian radius ``R_M`` and
prime-vertical radius ``R_N`` evaluated at the origin latitude ``φ0`` and on the ellipsoid (the
altitude is ignored: at 3 km it changes distances by 5e-4 relative).  The mapping is exact at the
origin and its scale error grows with the distance from it (≈ 1e-4 relative at 50 km); it is
the same in both directions, so a grid read from latitude/longitude and sampled at
latitude/longitude puts every value back where it was.

Physics
-------
Above the sources the anomaly is a potential field.  With ``z`` down, a horizontal wavenumber
``k = (k_n, k_e)`` and the forward transform ``F(k) = ∫ f(x) exp(−i k·x) dx``:

* upward continuation by ``Δh > 0`` multiplies every component by ``exp(−|k| Δh)``;
* ``B̂_n = i (k_n/|k|) B̂_d`` and ``B̂_e = i (k_e/|k|) B̂_d``;
* the total-field anomaly is the projection on the unit main-field direction ``f``,
  ``ΔT ≈ f · B`` (valid because ``|B| ≪ |T|``), hence ``ΔT̂ = Θ B̂_d`` with
  ``Θ = f_d + i (f_n k_n + f_e k_e)/|k|``.

The FFT work of :meth:`AnomalyGrid.upward` and :meth:`AnomalyGrid.with_vector` uses the
optional map stack (``harmonica``, ``xrft``; extra ``maps``), imported only inside those methods,
so importing this module (or :mod:`magheading.field.anomaly`) and calling
:func:`synthetic_grid` need only numpy and scipy.
Grids are padded with their edge values before every transform (``xrft.pad(mode="edge")``),
which reduces the wrap-around error of the periodic FFT (SPEC §8).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "AnomalyGrid",
    "AnomalyMapError",
    "AnomalyFileNotFoundError",
    "Outside",
    "dipole_anomaly",
    "synthetic_grid",
    "local_from_latlon",
    "latlon_from_local",
    "field_direction_ned",
]

# WGS84 ellipsoid
_A_M = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)
_MU0_4PI = 1e-7  # μ0 / 4π, T m / A

#: Default origin of synthetic grids: central Kansas (the NAMAD test grid's centre).
DEFAULT_ORIGIN_LAT_DEG = 39.065
DEFAULT_ORIGIN_LON_DEG = -95.375


class AnomalyMapError(ValueError):
    """A grid, a grid file or a sampling request is invalid (the message names what and why)."""


class AnomalyFileNotFoundError(AnomalyMapError, FileNotFoundError):
    """A grid file does not exist (also a :class:`FileNotFoundError`)."""


class Outside(StrEnum):
    """What :meth:`AnomalyGrid.sample_ned` does with points outside the grid."""

    RAISE = "raise"
    """Raise :class:`AnomalyMapError` stating how many points are outside."""
    ZERO = "zero"
    """Return a zero anomaly for them."""


# --------------------------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------------------------
def _radii(lat0_rad: float) -> tuple[float, float]:
    s2 = math.sin(lat0_rad) ** 2
    w = 1.0 - _E2 * s2
    r_n = _A_M / math.sqrt(w)
    r_m = _A_M * (1.0 - _E2) / w**1.5
    return r_m, r_n


def local_from_latlon(
    lat_deg: ArrayLike, lon_deg: ArrayLike, origin_lat_deg: float, origin_lon_deg: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Local flat-earth coordinates (module docstring) of latitude/longitude points.

    Parameters
    ----------
    lat_deg, lon_deg : array_like
        Geodetic latitude and longitude, degrees; broadcast together.
    origin_lat_deg, origin_lon_deg : float
        The point mapped to ``east = north = 0``, degrees.

    Returns
    -------
    east_m, north_m : ndarray
        Broadcast shape, m.
    """
    lat, lon = np.broadcast_arrays(np.asarray(lat_deg, float), np.asarray(lon_deg, float))
    lat0 = math.radians(float(origin_lat_deg))
    r_m, r_n = _radii(lat0)
    dlon = np.mod(np.radians(lon - float(origin_lon_deg)) + np.pi, 2.0 * np.pi) - np.pi
    east = r_n * math.cos(lat0) * dlon
    north = r_m * np.radians(lat - float(origin_lat_deg))
    return east, north


def latlon_from_local(
    east_m: ArrayLike, north_m: ArrayLike, origin_lat_deg: float, origin_lon_deg: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Inverse of :func:`local_from_latlon`; returns ``(lat_deg, lon_deg)``."""
    e, n = np.broadcast_arrays(np.asarray(east_m, float), np.asarray(north_m, float))
    lat0 = math.radians(float(origin_lat_deg))
    r_m, r_n = _radii(lat0)
    lat = float(origin_lat_deg) + np.degrees(n / r_m)
    lon = float(origin_lon_deg) + np.degrees(e / (r_n * math.cos(lat0)))
    lon = np.mod(lon + 180.0, 360.0) - 180.0
    return lat, lon


def field_direction_ned(inclination_rad: float, declination_rad: float) -> NDArray[np.float64]:
    """Unit main-field direction ``(north, east, down)`` from inclination and declination (rad)."""
    ci = math.cos(inclination_rad)
    return np.array(
        [ci * math.cos(declination_rad), ci * math.sin(declination_rad), math.sin(inclination_rad)]
    )


# --------------------------------------------------------------------------------------------
# FFT helpers (map stack imported lazily)
# --------------------------------------------------------------------------------------------
def _map_stack() -> tuple[Any, Any, Any]:
    try:
        import harmonica
        import xarray
        import xrft
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "anomaly-grid FFT operations need the optional map stack: "
            "pip install 'magheading[maps]' (harmonica, xrft)"
        ) from exc
    return xarray, xrft, harmonica


def _pad_widths(ny: int, nx: int, pad: bool) -> tuple[int, int]:
    if not pad:
        return 0, 0
    # Half the grid on each side: the padded grid is twice as long in each direction.
    return max(ny // 2, 1), max(nx // 2, 1)


def _padded_dataarray(values: NDArray, north: NDArray, east: NDArray, pad: bool) -> Any:
    xr, xrft, _ = _map_stack()
    da = xr.DataArray(values, dims=("northing", "easting"),
                      coords={"northing": north, "easting": east})
    ny, nx = values.shape
    pn, pe = _pad_widths(ny, nx, pad)
    if pn or pe:
        # constant_values=None: xrft's default 0 makes xarray's edge padding fail.
        da = xrft.pad(da, {"northing": pn, "easting": pe}, mode="edge", constant_values=None)
    return da


def _crop(values: NDArray, ny: int, nx: int, pad: bool) -> NDArray:
    pn, pe = _pad_widths(ny, nx, pad)
    return np.ascontiguousarray(values[pn : pn + ny, pe : pe + nx])


def _upward_2d(values: NDArray, north: NDArray, east: NDArray, dz_m: float, pad: bool) -> NDArray:
    _, _, hm = _map_stack()
    da = _padded_dataarray(values, north, east, pad)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        out = hm.upward_continuation(da, dz_m)
    ny, nx = values.shape
    return _crop(np.asarray(out.values, float), ny, nx, pad)


def _vector_from_total(
    total: NDArray, north: NDArray, east: NDArray, f_ned: NDArray, pad: bool, theta_min: float
) -> NDArray:
    xr, xrft, _ = _map_stack()
    da = _padded_dataarray(total, north, east, pad)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        ft = xrft.fft(da, true_phase=True, true_amplitude=True)
        kn = 2.0 * np.pi * ft["freq_northing"]
        ke = 2.0 * np.pi * ft["freq_easting"]
        kabs = np.sqrt(kn**2 + ke**2)
        safe = xr.where(kabs > 0, kabs, 1.0)
        un = xr.where(kabs > 0, kn / safe, 0.0)
        ue = xr.where(kabs > 0, ke / safe, 0.0)
        theta = f_ned[2] + 1j * (f_ned[0] * un + f_ned[1] * ue)
        # ΔT̂/Θ, regularised where |Θ| is tiny (near the magnetic equator, k ⟂ horizontal f).
        denom = np.maximum(np.abs(theta) ** 2, theta_min**2)
        bd_hat = ft * np.conj(theta) / denom
        bn_hat = 1j * un * bd_hat
        be_hat = 1j * ue * bd_hat
        comps = []
        for hat in (bn_hat, be_hat, bd_hat):
            comps.append(np.asarray(xrft.ifft(hat, true_phase=True, true_amplitude=True).real))
    mean_t = float(np.mean(np.asarray(da.values, float)))
    dc = np.array([float(np.mean(c)) for c in comps])
    ny, nx = total.shape
    out = np.stack([_crop(c, ny, nx, pad) for c in comps], axis=-1)
    # The k = 0 term is not determined by the physics (a dipole's components average to zero
    # over an infinite plane); put the grid's mean ΔT along f, which keeps f·B = ΔT and changes
    # neither declination nor inclination.
    return out - dc + mean_t * f_ned


# --------------------------------------------------------------------------------------------
# interpolation
# --------------------------------------------------------------------------------------------
def _bilinear_weights(
    axis: NDArray, x: NDArray
) -> tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.bool_]]:
    """Lower index, fractional position and in-range flag of ``x`` on increasing ``axis``."""
    n = axis.size
    inside = (x >= axis[0]) & (x <= axis[-1])
    i0 = np.clip(np.searchsorted(axis, x, side="right") - 1, 0, n - 2)
    t = (x - axis[i0]) / (axis[i0 + 1] - axis[i0])
    return i0, np.where(inside, t, 0.0), inside


# --------------------------------------------------------------------------------------------
# the grid
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class AnomalyGrid:
    """Regular grid of the crustal anomaly on a horizontal surface.

    Parameters
    ----------
    east_m : ndarray, shape (nx,)
        Local east coordinate of the grid columns, m; strictly increasing, evenly spaced.
    north_m : ndarray, shape (ny,)
        Local north coordinate of the grid rows, m; strictly increasing, evenly spaced.
    total_nT : ndarray, shape (ny, nx)
        Total-field anomaly ``ΔT``, nT (row ``i`` at ``north_m[i]``, column ``j`` at
        ``east_m[j]``).
    alt_m : float
        Altitude of the grid surface above the WGS84 ellipsoid, m.
    origin_lat_deg, origin_lon_deg : float
        Latitude/longitude of ``east = north = 0`` (local flat-earth mapping of the module
        docstring), degrees.
    vector_ned_nT : ndarray, shape (ny, nx, 3), optional
        Anomaly vector (north, east, down), nT.
    name : str
        Label (region, source file).

    Notes
    -----
    Arrays are copied to float64 and made read-only.  Continued grids used by the samplers are
    memoized per instance (altitude levels every ``level_step_m``).
    """

    east_m: np.ndarray
    north_m: np.ndarray
    total_nT: np.ndarray
    alt_m: float
    origin_lat_deg: float
    origin_lon_deg: float
    vector_ned_nT: np.ndarray | None = None
    name: str = ""
    _levels: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        label = f"anomaly grid {self.name!r}" if self.name else "anomaly grid"

        def frozen(a: Any) -> NDArray:
            arr = np.array(a, dtype=float, copy=True)
            arr.flags.writeable = False
            return arr

        east = frozen(self.east_m)
        north = frozen(self.north_m)
        total = frozen(self.total_nT)
        for key, ax in (("east_m", east), ("north_m", north)):
            if ax.ndim != 1 or ax.size < 2:
                raise AnomalyMapError(f"{label}: {key} must be 1-D with at least 2 points")
            d = np.diff(ax)
            if not np.all(d > 0):
                raise AnomalyMapError(f"{label}: {key} must be strictly increasing")
            if np.max(np.abs(d - d.mean())) > 1e-6 * d.mean():
                raise AnomalyMapError(f"{label}: {key} must be evenly spaced")
        if total.shape != (north.size, east.size):
            raise AnomalyMapError(
                f"{label}: total_nT has shape {total.shape}, expected (len(north_m), len(east_m))"
                f" = {(north.size, east.size)}"
            )
        if not np.all(np.isfinite(total)):
            n_bad = int(np.sum(~np.isfinite(total)))
            raise AnomalyMapError(f"{label}: total_nT has {n_bad} missing/non-finite values")
        vec = None
        if self.vector_ned_nT is not None:
            vec = frozen(self.vector_ned_nT)
            if vec.shape != total.shape + (3,):
                raise AnomalyMapError(
                    f"{label}: vector_ned_nT has shape {vec.shape}, expected {total.shape + (3,)}"
                )
            if not np.all(np.isfinite(vec)):
                raise AnomalyMapError(f"{label}: vector_ned_nT has non-finite values")
        for key in ("alt_m", "origin_lat_deg", "origin_lon_deg"):
            v = float(getattr(self, key))
            if not math.isfinite(v):
                raise AnomalyMapError(f"{label}: {key} must be finite")
            object.__setattr__(self, key, v)
        if abs(self.origin_lat_deg) >= 89.0:
            raise AnomalyMapError(
                f"{label}: origin_lat_deg {self.origin_lat_deg} is too close to a pole"
            )
        object.__setattr__(self, "east_m", east)
        object.__setattr__(self, "north_m", north)
        object.__setattr__(self, "total_nT", total)
        object.__setattr__(self, "vector_ned_nT", vec)
        object.__setattr__(self, "name", str(self.name))

    # ---- geometry --------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """``(ny, nx)``."""
        return self.total_nT.shape  # type: ignore[return-value]

    @property
    def spacing_m(self) -> tuple[float, float]:
        """Grid spacing ``(d_north, d_east)``, m."""
        return (float(np.mean(np.diff(self.north_m))), float(np.mean(np.diff(self.east_m))))

    def to_local(
        self, lat_deg: ArrayLike, lon_deg: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Local ``(east_m, north_m)`` of latitude/longitude points (degrees), m."""
        return local_from_latlon(lat_deg, lon_deg, self.origin_lat_deg, self.origin_lon_deg)

    def to_latlon(
        self, east_m: ArrayLike, north_m: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(lat_deg, lon_deg)`` of local points (m)."""
        return latlon_from_local(east_m, north_m, self.origin_lat_deg, self.origin_lon_deg)

    def _replace(self, **changes: Any) -> AnomalyGrid:
        kw: dict[str, Any] = dict(
            east_m=self.east_m, north_m=self.north_m, total_nT=self.total_nT, alt_m=self.alt_m,
            origin_lat_deg=self.origin_lat_deg, origin_lon_deg=self.origin_lon_deg,
            vector_ned_nT=self.vector_ned_nT, name=self.name,
        )
        kw.update(changes)
        return AnomalyGrid(**kw)

    # ---- potential-field operations -------------------------------------------------------
    def upward(self, alt_m: float, *, pad: bool = True) -> AnomalyGrid:
        """Continue the grid upward to altitude ``alt_m`` (FFT, harmonica).

        Parameters
        ----------
        alt_m : float
            New altitude above the ellipsoid, m; ``>= self.alt_m``.
        pad : bool
            Pad each side by half the grid with edge values before the FFT (default); ``False``
            reproduces a plain periodic FFT continuation.

        Returns
        -------
        AnomalyGrid
            Same coordinates, continued ``total_nT`` (and ``vector_ned_nT`` if present).

        Raises
        ------
        AnomalyMapError
            If ``alt_m`` is below the grid (downward continuation is unstable).
        """
        alt_m = float(alt_m)
        if not math.isfinite(alt_m):
            raise AnomalyMapError(f"upward: alt_m must be finite, got {alt_m}")
        dz = alt_m - self.alt_m
        if dz < 0.0:
            raise AnomalyMapError(
                f"upward: alt_m = {alt_m} m is below the grid {self.name!r} at {self.alt_m} m "
                "(downward continuation is not supported)"
            )
        if dz == 0.0:
            return self._replace()
        tot = _upward_2d(self.total_nT, self.north_m, self.east_m, dz, pad)
        vec = None
        if self.vector_ned_nT is not None:
            vec = np.stack(
                [_upward_2d(self.vector_ned_nT[..., c], self.north_m, self.east_m, dz, pad)
                 for c in range(3)],
                axis=-1,
            )
        return self._replace(total_nT=tot, vector_ned_nT=vec, alt_m=alt_m)

    def with_vector(
        self, field_direction_ned: ArrayLike, *, pad: bool = True, theta_min: float = 0.05
    ) -> AnomalyGrid:
        """Add the anomaly vector computed from the total-field anomaly (wavenumber domain).

        Parameters
        ----------
        field_direction_ned : array_like, shape (3,)
            Direction of the main field (north, east, down); normalised here.  A constant
            direction over the grid is assumed.
        pad : bool
            Edge padding by half the grid on each side (default).
        theta_min : float
            Floor on ``|Θ|`` (see module docstring); only active close to the magnetic equator
            where ``f_d < theta_min``.

        Returns
        -------
        AnomalyGrid
            Copy with ``vector_ned_nT`` (replacing any existing one).  The mean of ``ΔT`` is
            assigned to the direction ``f`` (the wavenumber-zero term is otherwise undefined).
        """
        f = np.asarray(field_direction_ned, float).reshape(-1)
        if f.size != 3 or not np.all(np.isfinite(f)) or np.linalg.norm(f) == 0.0:
            raise AnomalyMapError(
                f"with_vector: field_direction_ned must be a finite non-zero 3-vector, got {f}"
            )
        f = f / np.linalg.norm(f)
        vec = _vector_from_total(self.total_nT, self.north_m, self.east_m, f, pad, theta_min)
        return self._replace(vector_ned_nT=vec)

    # ---- sampling --------------------------------------------------------------------------
    def _level(self, j: int, step_m: float) -> tuple[NDArray, NDArray | None]:
        """Grid (total, vector) continued to ``alt_m + j·step_m``, memoized.

        The levels are computed with numpy's real FFT from one stored spectrum of the
        edge-padded grid: the same padding and kernel ``exp(−|k| Δh)`` as :meth:`upward`
        (harmonica), without re-transforming the grid for every level (the tests check that
        both agree to rounding).
        """
        key = (j, float(step_m))
        got = self._levels.get(key)
        if got is not None:
            return got
        if j == 0:
            got = (self.total_nT, self.vector_ned_nT)
        else:
            spec = self._levels.get("spectrum")
            if spec is None:
                ny, nx = self.shape
                pn, pe = _pad_widths(ny, nx, True)
                layers = [self.total_nT]
                if self.vector_ned_nT is not None:
                    layers += [self.vector_ned_nT[..., c] for c in range(3)]
                stack = np.pad(np.stack(layers), ((0, 0), (pn, pn), (pe, pe)), mode="edge")
                d_n, d_e = self.spacing_m
                kn = 2.0 * np.pi * np.fft.fftfreq(stack.shape[1], d=d_n)
                ke = 2.0 * np.pi * np.fft.rfftfreq(stack.shape[2], d=d_e)
                kabs = np.sqrt(kn[:, None] ** 2 + ke[None, :] ** 2)
                spec = (np.fft.rfft2(stack), kabs, stack.shape[2])
                self._levels["spectrum"] = spec
            hat, kabs, width = spec
            cont = np.fft.irfft2(hat * np.exp(-kabs * (j * step_m)), s=(hat.shape[1], width))
            cont = np.stack([_crop(c, *self.shape, True) for c in cont])
            vec = None if cont.shape[0] == 1 else np.moveaxis(cont[1:], 0, -1)
            got = (cont[0], vec)
        self._levels[key] = got
        return got

    def _sample(
        self,
        lat_deg: ArrayLike,
        lon_deg: ArrayLike,
        alt_m: ArrayLike,
        want_vector: bool,
        outside: Outside | str,
        level_step_m: float,
    ) -> NDArray:
        try:
            outside = Outside(outside)
        except ValueError:
            raise AnomalyMapError(
                f"outside must be one of {[o.value for o in Outside]}, got {outside!r}"
            ) from None
        if not (level_step_m > 0.0):
            raise AnomalyMapError(f"level_step_m must be > 0, got {level_step_m}")
        lat, lon, alt = np.broadcast_arrays(
            np.asarray(lat_deg, float), np.asarray(lon_deg, float), np.asarray(alt_m, float)
        )
        lat, lon, alt = lat.ravel(), lon.ravel(), alt.ravel()
        n_pts = lat.size
        ncomp = 3 if want_vector else 1
        out = np.zeros((n_pts, ncomp))
        if n_pts == 0:
            return out if want_vector else out[:, 0]
        if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon)) and np.all(np.isfinite(alt))):
            raise AnomalyMapError(f"grid {self.name!r}: sample positions must be finite")
        dz = alt - self.alt_m
        tol = 1e-6 * level_step_m
        if np.any(dz < -tol):
            n_low = int(np.sum(dz < -tol))
            raise AnomalyMapError(
                f"grid {self.name!r} is at {self.alt_m} m: {n_low} of {n_pts} points lie below it"
                " (downward continuation is not supported)"
            )
        dz = np.maximum(dz, 0.0)
        east, north = self.to_local(lat, lon)
        ie, te, in_e = _bilinear_weights(self.east_m, east)
        in_, tn, in_n = _bilinear_weights(self.north_m, north)
        inside = in_e & in_n
        if not np.all(inside) and outside is Outside.RAISE:
            n_out = int(np.sum(~inside))
            raise AnomalyMapError(
                f"{n_out} of {n_pts} points are outside grid {self.name!r} "
                f"(east {self.east_m[0]:.0f}…{self.east_m[-1]:.0f} m, north "
                f"{self.north_m[0]:.0f}…{self.north_m[-1]:.0f} m around "
                f"{self.origin_lat_deg:.4f}°, {self.origin_lon_deg:.4f}°); pass outside='zero' "
                "to treat them as zero anomaly"
            )
        u = dz / level_step_m
        j0 = np.floor(u + 1e-9).astype(np.int64)
        w1 = np.clip(u - j0, 0.0, 1.0)
        w1 = np.where(w1 < 1e-9, 0.0, w1)
        for j in np.unique(j0[inside]):
            for jj, wt in ((int(j), 1.0 - w1), (int(j) + 1, w1)):
                sel = inside & (j0 == j) & (wt > 0.0)
                if not np.any(sel):
                    continue
                tot, vec = self._level(jj, level_step_m)
                if want_vector:
                    if vec is None:
                        raise AnomalyMapError(
                            f"grid {self.name!r} has no vector components: call "
                            "with_vector(field_direction_ned) first"
                        )
                    arr = vec
                else:
                    arr = tot[..., None]
                a, b = in_[sel], ie[sel]
                s, t = tn[sel, None], te[sel, None]
                val = ((1 - s) * (1 - t) * arr[a, b] + (1 - s) * t * arr[a, b + 1]
                       + s * (1 - t) * arr[a + 1, b] + s * t * arr[a + 1, b + 1])
                out[sel] += wt[sel, None] * val
        return out if want_vector else out[:, 0]

    def sample_ned(
        self,
        lat_deg: ArrayLike,
        lon_deg: ArrayLike,
        alt_m: ArrayLike,
        *,
        outside: Outside | str = Outside.RAISE,
        level_step_m: float = 100.0,
    ) -> NDArray[np.float64]:
        """Anomaly vector at points, bilinear in the horizontal, linear between altitude levels.

        The grid is continued upward to levels ``alt_m + j·level_step_m`` (computed once per
        level and memoized) bracketing each requested altitude.

        Parameters
        ----------
        lat_deg, lon_deg, alt_m : array_like
            Positions (degrees, degrees, m above the ellipsoid); broadcast and flattened to N.
        outside : Outside or {"raise", "zero"}
            Points outside the grid raise :class:`AnomalyMapError` (default) or get zero.
        level_step_m : float
            Spacing of the altitude levels, m.

        Returns
        -------
        ndarray, shape (N, 3)
            Anomaly (north, east, down), nT.

        Raises
        ------
        AnomalyMapError
            No vector components, points outside (and ``outside="raise"``) or below the grid.
        """
        return self._sample(lat_deg, lon_deg, alt_m, True, outside, level_step_m)

    def sample_total(
        self,
        lat_deg: ArrayLike,
        lon_deg: ArrayLike,
        alt_m: ArrayLike,
        *,
        outside: Outside | str = Outside.RAISE,
        level_step_m: float = 100.0,
    ) -> NDArray[np.float64]:
        """Total-field anomaly at points, shape (N,), nT; as :meth:`sample_ned`."""
        return self._sample(lat_deg, lon_deg, alt_m, False, outside, level_step_m)


# --------------------------------------------------------------------------------------------
# analytic dipole
# --------------------------------------------------------------------------------------------
def dipole_anomaly(
    east_m: ArrayLike,
    north_m: ArrayLike,
    up_m: ArrayLike,
    source_east_m: ArrayLike,
    source_north_m: ArrayLike,
    source_depth_m: ArrayLike,
    moment_ned_Am2: ArrayLike,
) -> NDArray[np.float64]:
    """Field of point dipoles, ``B = μ0/4π · (3 (m·r̂) r̂ − m) / r³``.

    Parameters
    ----------
    east_m, north_m, up_m : array_like
        Observation points (local east, north, height above the reference surface), m;
        broadcast and flattened to N.
    source_east_m, source_north_m, source_depth_m : array_like
        Dipole positions, shape () or (K,); depth below the reference surface (positive
        down), m.
    moment_ned_Am2 : array_like, shape (3,) or (K, 3)
        Dipole moments (north, east, down), A m².

    Returns
    -------
    ndarray, shape (N, 3)
        Sum of the dipole fields (north, east, down), nT.

    Raises
    ------
    AnomalyMapError
        If an observation point coincides with a source or shapes do not match.
    """
    e, n, u = np.broadcast_arrays(
        np.asarray(east_m, float), np.asarray(north_m, float), np.asarray(up_m, float)
    )
    obs = np.stack([n.ravel(), e.ravel(), -u.ravel()], axis=-1)  # NED, z down
    se, sn, sd = np.broadcast_arrays(
        np.atleast_1d(np.asarray(source_east_m, float)),
        np.atleast_1d(np.asarray(source_north_m, float)),
        np.atleast_1d(np.asarray(source_depth_m, float)),
    )
    src = np.stack([sn.ravel(), se.ravel(), sd.ravel()], axis=-1)  # (K, 3)
    m = np.asarray(moment_ned_Am2, float)
    m = np.broadcast_to(m.reshape(-1, 3) if m.ndim > 1 else m[None, :], (src.shape[0], 3))
    r = obs[:, None, :] - src[None, :, :]  # (N, K, 3)
    dist = np.linalg.norm(r, axis=-1)
    if np.any(dist == 0.0):
        raise AnomalyMapError("dipole_anomaly: an observation point coincides with a source")
    rhat = r / dist[..., None]
    mdotr = np.einsum("nkc,kc->nk", rhat, m)
    b = _MU0_4PI * (3.0 * mdotr[..., None] * rhat - m[None, :, :]) / dist[..., None] ** 3
    return 1e9 * b.sum(axis=1)


# --------------------------------------------------------------------------------------------
# synthetic grids
# --------------------------------------------------------------------------------------------
def _matern_range_from_efold(nu: float) -> float:
    """``x_e`` with ``ρ(x_e) = 1/e`` for the Matérn correlation ``2^{1−ν}/Γ(ν) x^ν K_ν(x)``."""
    from scipy.optimize import brentq
    from scipy.special import gammaln, kv

    def rho(x: float) -> float:
        return math.exp((1.0 - nu) * math.log(2.0) - gammaln(nu) + nu * math.log(x)) * kv(nu, x)

    return float(brentq(lambda x: rho(x) - math.exp(-1.0), 1e-8, 200.0))


def synthetic_grid(
    rng: np.random.Generator,
    *,
    rms_nT: float = 100.0,
    correlation_length_m: float = 5000.0,
    spectral_slope: float = 4.0,
    size_m: tuple[float, float] = (60_000.0, 60_000.0),
    spacing_m: float = 250.0,
    alt_m: float = 0.0,
    origin_lat_deg: float = DEFAULT_ORIGIN_LAT_DEG,
    origin_lon_deg: float = DEFAULT_ORIGIN_LON_DEG,
    dipoles: int = 0,
    field_direction_ned: ArrayLike | None = None,
    name: str = "synthetic",
) -> AnomalyGrid:
    """Seeded Gaussian random total-field anomaly with a Matérn (power-law tail) spectrum.

    The 2-D power spectrum is ``S(k) ∝ (1 + (k ℓ)²)^(−s/2)`` (``s = spectral_slope``): flat at
    long wavelengths, a power law ``k^(−s)`` at short ones, i.e. the Matérn covariance of
    smoothness ``ν = s/2 − 1``.  ``ℓ`` is chosen so that the autocorrelation falls to ``1/e``
    at ``correlation_length_m``.  The exponential depth factor of real spectra appears when the
    grid is continued upward (:meth:`AnomalyGrid.upward`) to flight altitude.  The field is
    synthesised on a grid twice as large and cropped (so it is not periodic over the grid), its
    sample mean removed and its rms rescaled to exactly ``rms_nT``.

    Parameters
    ----------
    rng : numpy.random.Generator
        The only source of randomness.
    rms_nT : float
        Rms of the random field over the grid, nT (the dipoles come on top).
    correlation_length_m : float
        Lag at which the autocorrelation is ``1/e``, m.
    spectral_slope : float
        High-wavenumber power-law exponent ``s`` of the power spectrum, > 2 (default 4:
        ``ν = 1``, a field with continuous slopes).
    size_m : (float, float)
        Extent (east, north), m; the grid is centred on the origin.
    spacing_m : float
        Grid spacing in both directions, m.
    alt_m : float
        Altitude of the grid surface, m.
    origin_lat_deg, origin_lon_deg : float
        Geographic position of the grid centre (default central Kansas), degrees.
    dipoles : int
        Number of buried dipoles added: positions uniform over the inner 80 % of the grid,
        depths uniform in 1–5 km below the surface, moments along the main-field direction
        (induced) with magnitude set so that ``2 μ0/4π · m / depth³`` is uniform in
        ``[1, 3] · rms_nT``.
    field_direction_ned : array_like, shape (3,), optional
        Main-field direction used for the dipoles' moments and their total-field projection;
        default inclination 60°, declination 0.
    name : str
        Grid name.

    Returns
    -------
    AnomalyGrid
        ``total_nT`` only (call :meth:`AnomalyGrid.with_vector` with the real main-field
        direction for vector components).
    """
    import scipy.fft

    if not (rms_nT >= 0.0 and math.isfinite(rms_nT)):
        raise AnomalyMapError(f"synthetic_grid: rms_nT must be >= 0, got {rms_nT}")
    if not (correlation_length_m > 0.0):
        raise AnomalyMapError(
            f"synthetic_grid: correlation_length_m must be > 0, got {correlation_length_m}"
        )
    if not (spectral_slope > 2.0):
        raise AnomalyMapError(f"synthetic_grid: spectral_slope must be > 2, got {spectral_slope}")
    if not (spacing_m > 0.0):
        raise AnomalyMapError(f"synthetic_grid: spacing_m must be > 0, got {spacing_m}")
    if len(size_m) != 2 or min(size_m) < 2 * spacing_m:
        raise AnomalyMapError(f"synthetic_grid: size_m {size_m} must be two extents >= 2 spacings")
    if int(dipoles) < 0:
        raise AnomalyMapError(f"synthetic_grid: dipoles must be >= 0, got {dipoles}")
    nx = int(round(size_m[0] / spacing_m)) + 1
    ny = int(round(size_m[1] / spacing_m)) + 1
    east = (np.arange(nx) - (nx - 1) / 2.0) * spacing_m
    north = (np.arange(ny) - (ny - 1) / 2.0) * spacing_m

    # numpy/scipy FFT (not xrft): this generator must work without the optional map stack, and
    # filtering white noise on a periodic, oversized lattice needs no coordinate bookkeeping.
    mx = scipy.fft.next_fast_len(2 * nx)
    my = scipy.fft.next_fast_len(2 * ny)
    nu = spectral_slope / 2.0 - 1.0
    ell = correlation_length_m / _matern_range_from_efold(nu)
    kx = 2.0 * np.pi * np.fft.fftfreq(mx, d=spacing_m)
    ky = 2.0 * np.pi * np.fft.fftfreq(my, d=spacing_m)
    k2 = ky[:, None] ** 2 + kx[None, :] ** 2
    amp = (1.0 + k2 * ell**2) ** (-spectral_slope / 4.0)
    white = rng.standard_normal((my, mx))
    fieldp = np.fft.ifft2(np.fft.fft2(white) * amp).real[:ny, :nx]
    fieldp -= fieldp.mean()
    sd = float(np.sqrt(np.mean(fieldp**2)))
    total = fieldp * (rms_nT / sd) if sd > 0 else np.zeros_like(fieldp)

    if dipoles:
        f = np.array([0.5, 0.0, math.sqrt(3.0) / 2.0]) if field_direction_ned is None else (
            np.asarray(field_direction_ned, float).reshape(3)
        )
        f = f / np.linalg.norm(f)
        k = int(dipoles)
        se = rng.uniform(0.8 * east[0], 0.8 * east[-1], k)
        sn = rng.uniform(0.8 * north[0], 0.8 * north[-1], k)
        depth = rng.uniform(1000.0, 5000.0, k)
        peak_nT = rng.uniform(1.0, 3.0, k) * rms_nT
        moment = (peak_nT * 1e-9 * depth**3 / (2.0 * _MU0_4PI))[:, None] * f[None, :]
        ee, nn = np.meshgrid(east, north)
        b = dipole_anomaly(ee, nn, 0.0, se, sn, depth, moment)
        total = total + (b @ f).reshape(ny, nx)

    return AnomalyGrid(
        east_m=east, north_m=north, total_nT=total, alt_m=alt_m,
        origin_lat_deg=origin_lat_deg, origin_lon_deg=origin_lon_deg, name=name,
    )
