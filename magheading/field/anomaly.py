"""Crustal magnetic anomaly grids: the public entry point.

The anomaly code is layered so that imports run one way only:

:mod:`magheading.field.anomaly_grid`
    The grid model: :class:`AnomalyGrid`, its errors, the local flat-earth mapping, sampling,
    upward continuation, vector components and synthetic grids (numpy/scipy only).
:mod:`magheading.field.anomaly_io`
    Reading and writing grid files (netCDF, GeoTIFF, MagNav ``.mat``); builds on the model.
this module
    Re-exports both, so callers keep importing everything from ``magheading.field.anomaly``.

Neither lower module imports this one, so new code inside :mod:`magheading.field` should import
from the layer it needs rather than from here.
"""

# ruff: noqa: F401  (re-exports; keep this a plain list of imports)

from magheading.field.anomaly_grid import (
    DEFAULT_ORIGIN_LAT_DEG,
    DEFAULT_ORIGIN_LON_DEG,
    AnomalyFileNotFoundError,
    AnomalyGrid,
    AnomalyMapError,
    Outside,
    dipole_anomaly,
    field_direction_ned,
    latlon_from_local,
    local_from_latlon,
    synthetic_grid,
)
from magheading.field.anomaly_io import read_grid, write_grid

__all__ = [
    "AnomalyGrid",
    "AnomalyMapError",
    "AnomalyFileNotFoundError",
    "Outside",
    "dipole_anomaly",
    "synthetic_grid",
    "read_grid",
    "write_grid",
    "local_from_latlon",
    "latlon_from_local",
    "field_direction_ned",
]
