"""Readers of external logs; every one returns a canonical :class:`~magheading.record.FlightRecord`.

:func:`read_log` dispatches on the suffix and, for HDF5, on the content:

======================  ==================================  ==============================
suffix                  format                              module
======================  ==================================  ==============================
``.csv``, ``.parquet``  canonical, or table + column map    :mod:`magheading.io.generic`
``.bin``                ArduPilot DataFlash                 :mod:`magheading.io.ardupilot`
``.ulg``                PX4 ULog                            :mod:`magheading.io.px4`
``.h5``, ``.hdf5``      SGL/MagNav flight or BROAD trial    :mod:`magheading.io.sgl`,
                                                            :mod:`magheading.io.broad`
``.mat``                BROAD trial                         :mod:`magheading.io.broad`
======================  ==================================  ==============================

Units and axis conventions per format: ``docs/readers.md``.
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Any

from magheading.record import FlightRecord, RecordError

__all__ = ["LogFormat", "detect_format", "read_log"]


class LogFormat(enum.Enum):
    """Log formats understood by :func:`read_log`."""

    TABLE = "table"
    ARDUPILOT = "ardupilot"
    PX4 = "px4"
    SGL = "sgl"
    BROAD = "broad"


_SUFFIX = {
    ".csv": LogFormat.TABLE,
    ".parquet": LogFormat.TABLE,
    ".pq": LogFormat.TABLE,
    ".bin": LogFormat.ARDUPILOT,
    ".ulg": LogFormat.PX4,
    ".mat": LogFormat.BROAD,
}


def detect_format(path: str | Path) -> LogFormat:
    """Guess the format from the suffix (and the datasets, for HDF5).

    Raises
    ------
    RecordError
        Unknown suffix or an HDF5 file that is neither SGL- nor BROAD-like.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in _SUFFIX:
        return _SUFFIX[suffix]
    if suffix in (".h5", ".hdf5"):
        from magheading.io.broad import is_broad_hdf5
        from magheading.io.sgl import is_sgl_hdf5

        if is_broad_hdf5(path):
            return LogFormat.BROAD
        if is_sgl_hdf5(path):
            return LogFormat.SGL
        raise RecordError(
            f"{path}: HDF5 file is neither an SGL flight file (tt, flux_?_x…) nor a BROAD trial "
            "(imu_mag, opt_quat…)"
        )
    raise RecordError(
        f"{path}: unknown log format '{suffix}' (use .csv, .parquet, .bin, .ulg, .h5/.hdf5, .mat "
        "or give format=)"
    )


def read_log(
    path: str | Path,
    *,
    format: LogFormat | str | None = None,  # noqa: A002 - public keyword name
    column_map: str | Path | None = None,
    **opts: Any,
) -> FlightRecord:
    """Read any supported log into a canonical flight record.

    Parameters
    ----------
    path : path
        Log file.
    format : LogFormat or str, optional
        Force a format instead of detecting it.
    column_map : path, optional
        TOML column map for non-canonical tables (:mod:`magheading.io.generic`).
    **opts
        Passed to the format's reader (e.g. ``fluxgate="b"`` for SGL, ``downsample_hz=50`` for
        BROAD, ``undo_calibration=False`` for ArduPilot, ``mag_source=`` for PX4).

    Raises
    ------
    RecordError
        Missing file, unknown format or option, or any reader error (naming file and problem).
    """
    path = Path(path)
    if not path.exists():
        raise RecordError(f"{path}: no such file")
    if format is None:
        fmt = detect_format(path)
    else:
        try:
            fmt = LogFormat(format)
        except ValueError as exc:
            raise RecordError(
                f"{path}: unknown format '{format}' (use {', '.join(f.value for f in LogFormat)})"
            ) from exc
    if column_map is not None and fmt is not LogFormat.TABLE:
        raise RecordError(f"{path}: a column map applies to CSV/Parquet tables only")
    if fmt is LogFormat.TABLE:
        from magheading.io.generic import read_table

        reader: Any = read_table
        opts = {**opts, "column_map": column_map}
    elif fmt is LogFormat.ARDUPILOT:
        from magheading.io.ardupilot import read_ardupilot as reader
    elif fmt is LogFormat.PX4:
        from magheading.io.px4 import read_px4 as reader
    elif fmt is LogFormat.SGL:
        from magheading.io.sgl import read_sgl as reader
    else:
        from magheading.io.broad import read_broad as reader
    try:
        return reader(path, **opts)
    except TypeError as exc:
        if "unexpected keyword" in str(exc):
            raise RecordError(
                f"{path}: option not understood by the {fmt.value} reader: {exc}"
            ) from exc
        raise
