"""Reading and writing anomaly grids (netCDF, GeoTIFF, MagNav/NAMAD MATLAB files).

Formats, chosen by the file suffix:

``.nc .nc4 .cdf .netcdf``
    netCDF through xarray.  Files written by :func:`write_grid` (attribute
    ``magheading_anomaly_grid``) come back exactly.  Foreign files need one 2-D variable on
    latitude/longitude axes in degrees (``lat``/``latitude`` and ``lon``/``longitude``) or on
    metric axes (``north_m``/``northing``/``y`` and ``east_m``/``easting``/``x``; then the origin
    must be given).
``.tif .tiff .gxf``
    Rasters through rioxarray/rasterio: our own files (tags) or rasters in a geographic CRS
    (degrees).  Projected rasters must be reprojected to EPSG:4326 first.
``.mat``
    The MagNav.jl / NAMAD layout (MATLAB v5): a struct (by default the first one with a ``map``
    field, e.g. ``map_data``) with ``map`` (ny × nx, rows along ``yy``), axes ``xx``, ``yy`` and
    ``alt``.  The axis units (degrees, radians or metres) are recognised from the stored ``dx``
    spacing when present, or given with ``xy_units=``.

Latitude/longitude axes are mapped to the local plane of :mod:`magheading.field.anomaly_grid`
with the origin at the centre of the grid (unless ``origin_lat_deg``/``origin_lon_deg`` are
passed).  Axes stored in decreasing order (rows bottom-up or top-down) are flipped so that the
grid's axes increase.

This module builds on :mod:`magheading.field.anomaly_grid` and must not import
:mod:`magheading.field.anomaly` (that module re-exports this one).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from magheading.field.anomaly_grid import (
    AnomalyFileNotFoundError,
    AnomalyGrid,
    AnomalyMapError,
    local_from_latlon,
)

__all__ = ["read_grid", "write_grid", "NETCDF_SUFFIXES", "RASTER_SUFFIXES"]

NETCDF_SUFFIXES = (".nc", ".nc4", ".cdf", ".netcdf")
RASTER_SUFFIXES = (".tif", ".tiff", ".gxf")
_MARK = "magheading_anomaly_grid"
_COMPONENTS = ("north", "east", "down")
_LAT_NAMES = ("lat", "latitude")
_LON_NAMES = ("lon", "longitude", "long")
_NORTH_NAMES = ("north_m", "northing", "y", "north")
_EAST_NAMES = ("east_m", "easting", "x", "east")


# --------------------------------------------------------------------------------------------
# public
# --------------------------------------------------------------------------------------------
def read_grid(path: str | Path, **kw: Any) -> AnomalyGrid:
    """Read a total-field anomaly grid.

    Parameters
    ----------
    path : str or Path
        netCDF, GeoTIFF/GXF or MagNav ``.mat`` file (module docstring).
    **kw
        ``alt_m`` (float, m; overrides/replaces the file's altitude), ``origin_lat_deg``,
        ``origin_lon_deg`` (degrees; required for metric axes of foreign files), ``name``,
        ``variable`` (netCDF variable or ``.mat`` field; ``"map_out"`` of a MagNav file is read
        at ``alt + dz``), ``key`` (``.mat`` struct name), ``xy_units`` (``"deg"``, ``"rad"``,
        ``"m"``; ``.mat``), ``band`` (raster band, 1-based, foreign rasters).

    Returns
    -------
    AnomalyGrid

    Raises
    ------
    AnomalyFileNotFoundError
        The file does not exist.
    AnomalyMapError
        Unknown suffix, unreadable file, missing fields or an invalid grid; the message names
        the file.
    """
    p = Path(path)
    allowed = {"alt_m", "origin_lat_deg", "origin_lon_deg", "name", "variable", "key",
               "xy_units", "band"}
    unknown = set(kw) - allowed
    if unknown:
        raise AnomalyMapError(f"{p}: unknown read_grid option(s) {sorted(unknown)}")
    if not p.exists():
        raise AnomalyFileNotFoundError(f"{p}: anomaly grid file not found")
    if p.is_dir():
        raise AnomalyMapError(f"{p}: is a directory, not an anomaly grid file")
    suffix = p.suffix.lower()
    try:
        if suffix in NETCDF_SUFFIXES:
            return _read_netcdf(p, kw)
        if suffix in RASTER_SUFFIXES:
            return _read_raster(p, kw)
        if suffix == ".mat":
            return _read_mat(p, kw)
    except AnomalyMapError as exc:
        if str(p) in str(exc):
            raise
        raise AnomalyMapError(f"{p}: {exc}") from exc
    raise AnomalyMapError(
        f"{p}: unknown anomaly grid format {suffix!r} "
        f"(expected one of {NETCDF_SUFFIXES + RASTER_SUFFIXES + ('.mat',)})"
    )


def write_grid(grid: AnomalyGrid, path: str | Path) -> None:
    """Write a grid to netCDF (``.nc`` …) or GeoTIFF (``.tif``/``.tiff``).

    netCDF keeps everything exactly (coordinates, ``total_nT``, ``vector_ned_nT``, altitude,
    origin, name).  GeoTIFF stores band 1 = ``total_nT`` and, if present, bands 2–4 = the
    vector (north, east, down), on the local metric axes, with altitude/origin/name as tags and
    no CRS (the local tangent plane is not a registered CRS).

    Raises
    ------
    AnomalyMapError
        Unknown suffix or the file cannot be written (message names the file).
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in NETCDF_SUFFIXES:
        writer = _write_netcdf
    elif suffix in (".tif", ".tiff"):
        writer = _write_geotiff
    else:
        raise AnomalyMapError(
            f"{p}: cannot write anomaly grids as {suffix!r} (use .nc or .tif)"
        )
    try:
        writer(grid, p)
    except AnomalyMapError:
        raise
    except (OSError, ValueError, RuntimeError) as exc:
        raise AnomalyMapError(f"{p}: cannot write anomaly grid: {exc}") from exc


# --------------------------------------------------------------------------------------------
# shared construction
# --------------------------------------------------------------------------------------------
def _meta(p: Path, kw: dict, attrs: dict) -> tuple[float | None, float | None, float | None, str]:
    def num(key: str, *alts: str) -> float | None:
        if key in kw and kw[key] is not None:
            return float(kw[key])
        for k in (key, *alts):
            if k in attrs:
                try:
                    return float(np.asarray(attrs[k]).reshape(-1)[0])
                except (TypeError, ValueError) as exc:
                    raise AnomalyMapError(f"{p}: attribute {k!r} is not a number") from exc
        return None

    alt = num("alt_m", "alt", "altitude", "altitude_m", "height")
    lat0 = num("origin_lat_deg")
    lon0 = num("origin_lon_deg")
    name = str(kw.get("name", attrs.get("name", p.stem)))
    return alt, lat0, lon0, name


def _increasing(values: NDArray, axis_vals: NDArray, axis: int, label: str, p: Path) -> tuple:
    a = np.asarray(axis_vals, float).reshape(-1)
    if a.size < 2:
        raise AnomalyMapError(f"{p}: axis {label!r} needs at least 2 points")
    d = np.diff(a)
    if np.all(d < 0):
        return np.flip(values, axis=axis), a[::-1]
    if not np.all(d > 0):
        raise AnomalyMapError(f"{p}: axis {label!r} is not monotonic")
    return values, a


def _build(
    p: Path,
    values: NDArray,
    x: NDArray,
    y: NDArray,
    units: str,
    alt: float | None,
    lat0: float | None,
    lon0: float | None,
    name: str,
    vector: NDArray | None = None,
) -> AnomalyGrid:
    """Grid from values (ny, nx) on axes x (columns) and y (rows) in ``units`` deg/rad/m."""
    values = np.asarray(values, float)
    if values.shape != (np.size(y), np.size(x)):
        raise AnomalyMapError(
            f"{p}: grid shape {values.shape} does not match the axes (len y, len x) = "
            f"{(np.size(y), np.size(x))}"
        )
    if vector is not None:
        values = np.concatenate([values[..., None], vector], axis=-1)
    else:
        values = values[..., None]
    values, x = _increasing(values, x, 1, "x", p)
    values, y = _increasing(values, y, 0, "y", p)
    if alt is None:
        raise AnomalyMapError(f"{p}: no altitude in the file; pass alt_m=")
    if units == "rad":
        x, y, units = np.degrees(x), np.degrees(y), "deg"
    if units == "deg":
        if np.max(np.abs(y)) > 90.0:
            raise AnomalyMapError(f"{p}: latitude axis outside ±90°")
        lat0 = 0.5 * (y[0] + y[-1]) if lat0 is None else lat0
        lon0 = 0.5 * (x[0] + x[-1]) if lon0 is None else lon0
        east, _ = local_from_latlon(lat0, x, lat0, lon0)
        _, north = local_from_latlon(y, lon0, lat0, lon0)
    elif units == "m":
        if lat0 is None or lon0 is None:
            raise AnomalyMapError(
                f"{p}: metric grid axes need origin_lat_deg= and origin_lon_deg= "
                "(taken as the position of the grid centre)"
            )
        east = x - 0.5 * (x[0] + x[-1])
        north = y - 0.5 * (y[0] + y[-1])
    else:
        raise AnomalyMapError(f"{p}: unknown axis units {units!r} (deg, rad or m)")
    nonfinite = int(np.sum(~np.isfinite(values[..., 0])))
    if nonfinite:
        raise AnomalyMapError(
            f"{p}: {nonfinite} missing/non-finite grid values; fill or crop them before use"
        )
    try:
        return AnomalyGrid(
            east_m=east, north_m=north, total_nT=values[..., 0], alt_m=alt,
            origin_lat_deg=lat0, origin_lon_deg=lon0,
            vector_ned_nT=values[..., 1:] if vector is not None else None, name=name,
        )
    except AnomalyMapError as exc:
        raise AnomalyMapError(f"{p}: {exc}") from exc


# --------------------------------------------------------------------------------------------
# netCDF
# --------------------------------------------------------------------------------------------
def _write_netcdf(grid: AnomalyGrid, p: Path) -> None:
    import xarray as xr

    data: dict[str, Any] = {
        "total_nT": (("north_m", "east_m"), np.asarray(grid.total_nT),
                     {"long_name": "total-field anomaly", "units": "nT"}),
    }
    if grid.vector_ned_nT is not None:
        data["vector_ned_nT"] = (("north_m", "east_m", "component"),
                                 np.asarray(grid.vector_ned_nT),
                                 {"long_name": "anomaly vector (north, east, down)", "units": "nT"})
    ds = xr.Dataset(
        data,
        coords={
            "north_m": ("north_m", np.asarray(grid.north_m), {"units": "m"}),
            "east_m": ("east_m", np.asarray(grid.east_m), {"units": "m"}),
            "component": ("component", list(_COMPONENTS)),
        },
        attrs={
            _MARK: 1,
            "alt_m": grid.alt_m,
            "origin_lat_deg": grid.origin_lat_deg,
            "origin_lon_deg": grid.origin_lon_deg,
            "name": grid.name,
            "mapping": "north = R_M(lat0)*dlat, east = R_N(lat0)*cos(lat0)*dlon (WGS84, rad)",
        },
    )
    if grid.vector_ned_nT is None:
        ds = ds.drop_vars("component")
    ds.to_netcdf(p)


def _read_netcdf(p: Path, kw: dict) -> AnomalyGrid:
    import xarray as xr

    try:
        with xr.open_dataset(p) as ds:
            ds = ds.load()
    except Exception as exc:  # xarray raises many types for unreadable files
        raise AnomalyMapError(f"{p}: cannot read as netCDF ({type(exc).__name__}: {exc})") from exc
    attrs = dict(ds.attrs)
    alt, lat0, lon0, name = _meta(p, kw, attrs)
    if _MARK in attrs:
        if "total_nT" not in ds:
            raise AnomalyMapError(f"{p}: variable 'total_nT' missing")
        vec = ds["vector_ned_nT"].transpose("north_m", "east_m", "component").values \
            if "vector_ned_nT" in ds else None
        tot = ds["total_nT"].transpose("north_m", "east_m")
        if alt is None:
            raise AnomalyMapError(f"{p}: no altitude in the file; pass alt_m=")
        if lat0 is None or lon0 is None:
            raise AnomalyMapError(f"{p}: origin attributes missing")
        try:
            return AnomalyGrid(
                east_m=tot["east_m"].values, north_m=tot["north_m"].values, total_nT=tot.values,
                alt_m=alt, origin_lat_deg=lat0, origin_lon_deg=lon0, vector_ned_nT=vec,
                name=name,
            )
        except (AnomalyMapError, TypeError) as exc:
            raise AnomalyMapError(f"{p}: {exc}") from exc
    var = kw.get("variable")
    if var is None:
        cands = [v for v in ds.data_vars if ds[v].ndim == 2]
        if len(cands) != 1:
            raise AnomalyMapError(
                f"{p}: cannot choose the anomaly variable among {cands}; pass variable="
            )
        var = cands[0]
    if var not in ds:
        raise AnomalyMapError(f"{p}: variable {var!r} not found (have {list(ds.data_vars)})")
    da = ds[var]
    if da.ndim != 2:
        raise AnomalyMapError(f"{p}: variable {var!r} has {da.ndim} dimensions, expected 2")
    alt = alt if alt is not None else _meta(p, {}, dict(da.attrs))[0]
    ydim, xdim, units = _classify_dims(p, da)
    for d in (ydim, xdim):
        if d not in da.coords:
            raise AnomalyMapError(f"{p}: axis {d!r} of {var!r} has no coordinate values")
    da = da.transpose(ydim, xdim)
    return _build(p, da.values, da[xdim].values, da[ydim].values, units, alt, lat0, lon0, name)


def _classify_dims(p: Path, da: Any) -> tuple[str, str, str]:
    dims = [str(d) for d in da.dims]
    low = {d.lower(): d for d in dims}
    lat = next((low[n] for n in _LAT_NAMES if n in low), None)
    lon = next((low[n] for n in _LON_NAMES if n in low), None)
    if lat and lon:
        return lat, lon, "deg"
    yn = next((low[n] for n in _NORTH_NAMES if n in low), None)
    xe = next((low[n] for n in _EAST_NAMES if n in low), None)
    if yn and xe:
        units = str(da[xe].attrs.get("units", "")).lower() if xe in da.coords else ""
        return yn, xe, "deg" if "degree" in units else "m"
    raise AnomalyMapError(
        f"{p}: cannot recognise the grid axes {dims} (expected lat/lon or northing/easting)"
    )


# --------------------------------------------------------------------------------------------
# GeoTIFF / rasters
# --------------------------------------------------------------------------------------------
def _write_geotiff(grid: AnomalyGrid, p: Path) -> None:
    import rioxarray  # noqa: F401  (registers the .rio accessor)
    import xarray as xr

    layers = [np.asarray(grid.total_nT)]
    if grid.vector_ned_nT is not None:
        layers += [np.asarray(grid.vector_ned_nT[..., c]) for c in range(3)]
    stack = np.stack(layers)[:, ::-1, :]  # north-up raster: first row is the northernmost
    da = xr.DataArray(
        stack, dims=("band", "y", "x"),
        coords={"band": np.arange(1, len(layers) + 1), "y": np.asarray(grid.north_m)[::-1],
                "x": np.asarray(grid.east_m)},
    )
    tags = {
        _MARK: "1",
        "alt_m": repr(grid.alt_m),
        "origin_lat_deg": repr(grid.origin_lat_deg),
        "origin_lon_deg": repr(grid.origin_lon_deg),
        "name": grid.name,
        "bands": "total_nT" + (",north_nT,east_nT,down_nT" if len(layers) == 4 else ""),
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no CRS on purpose (local tangent plane)
        da.rio.to_raster(p, tags=tags)


def _read_raster(p: Path, kw: dict) -> AnomalyGrid:
    try:
        import rioxarray
        import xarray as xr
    except ImportError as exc:  # pragma: no cover
        raise AnomalyMapError(f"{p}: reading rasters needs rioxarray (extra 'maps')") from exc
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            da = rioxarray.open_rasterio(p)
            if not isinstance(da, list):
                da = da.load()
    except Exception as exc:  # rasterio raises its own error types
        raise AnomalyMapError(
            f"{p}: cannot read as a raster ({type(exc).__name__}: {exc})"
        ) from exc
    # several subdatasets come back as a list or a Dataset: only single rasters are supported
    if not isinstance(da, xr.DataArray) or "band" not in da.dims:
        raise AnomalyMapError(f"{p}: unsupported raster layout")
    attrs = dict(da.attrs)
    alt, lat0, lon0, name = _meta(p, kw, attrs)
    x = da["x"].values
    y = da["y"].values
    if _MARK in attrs:
        nb = da.sizes["band"]
        vec = np.moveaxis(da.values[1:4], 0, -1) if nb >= 4 else None
        if lat0 is None or lon0 is None:
            raise AnomalyMapError(f"{p}: origin tags missing")
        if alt is None:
            raise AnomalyMapError(f"{p}: no altitude in the file; pass alt_m=")
        vals = da.values[0]
        stack = vals[..., None] if vec is None else np.concatenate([vals[..., None], vec], -1)
        stack, x = _increasing(stack, x, 1, "x", p)
        stack, y = _increasing(stack, y, 0, "y", p)
        try:
            return AnomalyGrid(
                east_m=x, north_m=y, total_nT=stack[..., 0], alt_m=alt, origin_lat_deg=lat0,
                origin_lon_deg=lon0, vector_ned_nT=stack[..., 1:] if vec is not None else None,
                name=name,
            )
        except (AnomalyMapError, TypeError) as exc:
            raise AnomalyMapError(f"{p}: {exc}") from exc
    crs = da.rio.crs
    if crs is None or not crs.is_geographic:
        raise AnomalyMapError(
            f"{p}: raster CRS {crs} is not geographic; reproject it to EPSG:4326 first "
            "(e.g. rioxarray's .rio.reproject) or convert it to netCDF with metric axes"
        )
    band = int(kw.get("band", 1))
    if not 1 <= band <= da.sizes["band"]:
        raise AnomalyMapError(f"{p}: band {band} not in 1..{da.sizes['band']}")
    vals = da.isel(band=band - 1).values.astype(float)
    nodata = da.rio.nodata
    if nodata is not None and np.isfinite(nodata):
        vals = np.where(vals == nodata, np.nan, vals)
    return _build(p, vals, x, y, "deg", alt, lat0, lon0, name)


# --------------------------------------------------------------------------------------------
# MagNav / NAMAD .mat
# --------------------------------------------------------------------------------------------
def _read_mat(p: Path, kw: dict) -> AnomalyGrid:
    import scipy.io

    try:
        content = scipy.io.loadmat(p, squeeze_me=True, struct_as_record=False)
    except NotImplementedError as exc:
        raise AnomalyMapError(
            f"{p}: MATLAB v7.3 (HDF5) files are not supported; save it as v5 or netCDF"
        ) from exc
    except Exception as exc:  # scipy raises ValueError/TypeError/OSError for broken files
        raise AnomalyMapError(
            f"{p}: cannot read as a MATLAB file ({type(exc).__name__}: {exc})"
        ) from exc
    key = kw.get("key")
    if key is not None:
        if key not in content:
            raise AnomalyMapError(f"{p}: no variable {key!r} in the file")
        fields = _struct_fields(content[key])
        if fields is None:
            raise AnomalyMapError(f"{p}: {key!r} is not a struct")
    else:
        fields = None
        for k, v in content.items():
            if k.startswith("__"):
                continue
            f = _struct_fields(v)
            if f is not None and "map" in f:
                fields = f
                break
        if fields is None:
            fields = {k: v for k, v in content.items() if not k.startswith("__")}
    var = kw.get("variable", "map")
    for need in (var, "xx", "yy"):
        if need not in fields:
            raise AnomalyMapError(f"{p}: field {need!r} missing (have {sorted(fields)})")
    values = np.asarray(fields[var], float)
    xx = np.asarray(fields["xx"], float).reshape(-1)
    yy = np.asarray(fields["yy"], float).reshape(-1)
    if values.ndim != 2:
        raise AnomalyMapError(f"{p}: field {var!r} is not 2-D (shape {values.shape})")
    if values.shape != (yy.size, xx.size) and values.shape == (xx.size, yy.size):
        values = values.T  # stored as (nx, ny)
    attrs: dict[str, Any] = {}
    if "alt" in fields:
        alt_file = float(np.asarray(fields["alt"]).reshape(-1)[0])
        if var == "map_out":  # MagNav's reference continuation is at alt + dz
            if "dz" not in fields:
                raise AnomalyMapError(f"{p}: 'map_out' without 'dz'")
            alt_file += float(np.asarray(fields["dz"]).reshape(-1)[0])
        attrs["alt"] = alt_file
    alt, lat0, lon0, name = _meta(p, kw, attrs)
    dx = float(np.asarray(fields["dx"]).reshape(-1)[0]) if "dx" in fields else None
    units = kw.get("xy_units") or _guess_mat_units(p, xx, yy, dx)
    return _build(p, values, xx, yy, units, alt, lat0, lon0, name)


def _struct_fields(v: Any) -> dict | None:
    names = getattr(v, "_fieldnames", None)
    if names is None:
        return None
    return {n: getattr(v, n) for n in names}


def _guess_mat_units(p: Path, xx: NDArray, yy: NDArray, dx: float | None) -> str:
    ymax, xmax = float(np.max(np.abs(yy))), float(np.max(np.abs(xx)))
    cands = []
    if ymax <= math.pi / 2 and xmax <= 2 * math.pi:
        cands.append("rad")
    if ymax <= 90.0 and xmax <= 360.0:
        cands.append("deg")
    cands.append("m")
    if dx is not None and dx > 0:
        step = float(np.mean(np.abs(np.diff(xx))))
        lat_mid = 0.5 * (yy[0] + yy[-1])
        for u in cands:
            if u == "m":
                implied = step
            else:
                lat_deg = math.degrees(lat_mid) if u == "rad" else lat_mid
                step_deg = math.degrees(step) if u == "rad" else step
                e, _ = local_from_latlon(lat_deg, step_deg, lat_deg, 0.0)
                implied = float(e)
            if abs(implied - dx) <= 0.02 * dx:
                return u
        raise AnomalyMapError(
            f"{p}: axis units not recognised from dx = {dx} m; pass xy_units='deg'|'rad'|'m'"
        )
    if cands == ["m"]:
        return "m"
    if cands == ["deg", "m"]:
        return "deg"
    raise AnomalyMapError(f"{p}: axis units are ambiguous; pass xy_units='deg'|'rad'|'m'")
