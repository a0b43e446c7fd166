"""The canonical flight record: one table, units in the column names.

This is the contract between the simulator, the log readers and the estimators.

Required columns
    ``time_s`` (strictly increasing), ``mag_x_nT``, ``mag_y_nT``, ``mag_z_nT`` (field at the
    magnetometer in body FRD axes, after the axis map), ``pitch_deg``, ``roll_deg`` and at least one
    of ``yaw_rate_dps`` (mean heading rate over the interval ending at the row) or ``ins_yaw_deg``
    (INS heading; estimators use only its increments).
Optional columns
    ``lat_deg``, ``lon_deg``, ``alt_m`` (height above the WGS84 ellipsoid), ``time_utc`` (ISO 8601).
Truth columns (simulated files)
    ``true_heading_mag_deg``, ``true_heading_deg``, ``true_declination_deg``,
    ``true_inclination_deg``, ``true_field_nT``, ``true_a`` … ``true_k``, ``true_P_nT``,
    ``true_Q_nT``, ``true_R_nT``, plus ``true_pitch_deg``, ``true_roll_deg``.

Files: the suffix decides the format (:data:`TABLE_SUFFIXES`; anything else is an error).
CSV is a plain table with the header on its first line (``pandas.read_csv`` and
``csv.DictReader`` read it unchanged); its metadata goes to the sidecar ``NAME.meta.json``
beside it.  Files of earlier versions, whose first line is ``# magheading-meta: {json}``, still
read.  Parquet keeps the metadata in the schema, netCDF in the attributes (and each also gets
no sidecar).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

__all__ = [
    "COEFF_NAMES",
    "REQUIRED_COLUMNS",
    "RATE_COLUMNS",
    "OPTIONAL_COLUMNS",
    "TRUTH_COLUMNS",
    "FlightRecord",
    "RecordError",
    "ValidationReport",
    "validate_frame",
    "read_record",
    "write_record",
    "write_table",
    "table_format",
    "meta_path",
    "json_safe",
    "TABLE_SUFFIXES",
]

COEFF_NAMES: tuple[str, ...] = ("a", "b", "c", "d", "e", "f", "g", "h", "k")
REQUIRED_COLUMNS: tuple[str, ...] = (
    "time_s",
    "mag_x_nT",
    "mag_y_nT",
    "mag_z_nT",
    "pitch_deg",
    "roll_deg",
)
RATE_COLUMNS: tuple[str, ...] = ("yaw_rate_dps", "ins_yaw_deg")
OPTIONAL_COLUMNS: tuple[str, ...] = ("lat_deg", "lon_deg", "alt_m", "time_utc")
TRUTH_COLUMNS: tuple[str, ...] = (
    "true_heading_mag_deg",
    "true_heading_deg",
    "true_declination_deg",
    "true_inclination_deg",
    "true_field_nT",
    *(f"true_{c}" for c in COEFF_NAMES),
    "true_P_nT",
    "true_Q_nT",
    "true_R_nT",
)
EXTRA_TRUTH_COLUMNS: tuple[str, ...] = ("true_pitch_deg", "true_roll_deg", "true_event")
KNOWN_COLUMNS: frozenset[str] = frozenset(
    REQUIRED_COLUMNS + RATE_COLUMNS + OPTIONAL_COLUMNS + TRUTH_COLUMNS + EXTRA_TRUTH_COLUMNS
)

_META_PREFIX = "# magheading-meta: "
#: Field magnitudes beyond this are not a geomagnetic field plus a carrier field (nT).
MAX_PLAUSIBLE_FIELD_NT = 2.0e5


class RecordError(ValueError):
    """A flight record that cannot be used, with the reason (file, column, rows)."""


@dataclass(frozen=True)
class ValidationReport:
    """Problems found in a record.  ``errors`` make it unusable; ``warnings`` are handled."""

    n_rows: int
    errors: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    counts: Mapping[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.errors

    def lines(self) -> list[str]:
        out = [f"rows: {self.n_rows}"]
        out += [f"ERROR: {e}" for e in self.errors]
        out += [f"warning: {w}" for w in self.warnings]
        return out


def _positions(mask: np.ndarray, limit: int = 5) -> str:
    idx = np.flatnonzero(mask)
    shown = ", ".join(str(i) for i in idx[:limit])
    return shown + (", …" if idx.size > limit else "")


def _close_names(name: str, candidates: list[str]) -> list[str]:
    import difflib

    return difflib.get_close_matches(name, candidates, n=2, cutoff=0.6)


def validate_frame(df: pd.DataFrame, source: str = "record") -> ValidationReport:
    """Check a table against the canonical format.

    Parameters
    ----------
    df : DataFrame
        The table.
    source : str
        Name used in messages (usually the file path).

    Returns
    -------
    ValidationReport
        Errors (missing columns, non-numeric data, non-increasing time, implausible units) and
        warnings (NaNs, gaps, unknown columns) with counts and row positions.
    """
    errors: list[str] = []
    warnings: list[str] = []
    counts: dict[str, int] = {}
    if len(df) == 0:
        return ValidationReport(0, (f"{source}: no data rows (only a header, or an empty file)",))
    cols = list(df.columns)
    unknown = [c for c in cols if c not in KNOWN_COLUMNS]
    for req in REQUIRED_COLUMNS:
        if req not in df.columns:
            near = _close_names(req, unknown)
            hint = f" (found {', '.join(repr(n) for n in near)}: misspelled?)" if near else ""
            errors.append(f"{source}: missing required column '{req}'{hint}")
    if not any(c in df.columns for c in RATE_COLUMNS):
        near = [n for c in RATE_COLUMNS for n in _close_names(c, unknown)]
        hint = f" (found {', '.join(repr(n) for n in near)}: misspelled?)" if near else ""
        errors.append(
            f"{source}: needs a heading-rate column 'yaw_rate_dps' or 'ins_yaw_deg'{hint}"
        )
    if unknown:
        warnings.append(f"{source}: unknown columns ignored: {', '.join(unknown)}")
        counts["unknown_columns"] = len(unknown)
    n = len(df)
    if n < 2:
        errors.append(f"{source}: {n} rows; at least 2 are needed")
    numeric = [c for c in cols if c in KNOWN_COLUMNS and c != "time_utc"]
    for c in numeric:
        if not pd.api.types.is_numeric_dtype(df[c]):
            bad = pd.to_numeric(df[c], errors="coerce").isna() & df[c].notna()
            errors.append(
                f"{source}: column '{c}' is not numeric (rows {_positions(bad.to_numpy())})"
            )
    if errors:
        return ValidationReport(n, tuple(errors), tuple(warnings), counts)

    t = df["time_s"].to_numpy(float)
    nan_t = ~np.isfinite(t)
    if nan_t.any():
        errors.append(f"{source}: time_s has {nan_t.sum()} NaN/inf values (rows {_positions(nan_t)})")
    dt = np.diff(t)
    back = ~(dt > 0) & np.isfinite(dt)
    if back.any():
        counts["non_increasing_time"] = int(back.sum())
        errors.append(
            f"{source}: time_s is not strictly increasing at {back.sum()} rows "
            f"(rows {_positions(np.r_[False, back])})"
        )
    fin = dt[np.isfinite(dt) & (dt > 0)]
    if fin.size:
        med = float(np.median(fin))
        gaps = np.r_[False, np.isfinite(dt) & (dt > 3.0 * med)]
        if gaps.any():
            counts["gaps"] = int(gaps.sum())
            warnings.append(
                f"{source}: {gaps.sum()} gaps longer than 3x the median step {med:.4g} s "
                f"(rows {_positions(gaps)})"
            )
    for c in numeric:
        if c == "time_s":
            continue
        v = df[c].to_numpy(float)
        bad = ~np.isfinite(v)
        if bad.any():
            counts[f"nan_{c}"] = int(bad.sum())
            warnings.append(f"{source}: column '{c}' has {bad.sum()} NaN values (rows {_positions(bad)})")
    mag = df[["mag_x_nT", "mag_y_nT", "mag_z_nT"]].to_numpy(float)
    norm = np.linalg.norm(mag, axis=1)
    med_norm = float(np.nanmedian(norm)) if np.isfinite(norm).any() else np.nan
    if np.isfinite(med_norm) and med_norm < 200.0:
        errors.append(
            f"{source}: median field magnitude {med_norm:.4g} is far below any geomagnetic field "
            "in nT — is the magnetometer in µT or gauss? Convert to nT."
        )
    elif np.isfinite(med_norm) and med_norm > MAX_PLAUSIBLE_FIELD_NT:
        errors.append(
            f"{source}: median field magnitude {med_norm:.4g} nT is implausibly large (units?)"
        )
    # radians written as degrees: a heading that turns by more than 30° yet never leaves ±π
    if "ins_yaw_deg" in df:
        yaw = df["ins_yaw_deg"].to_numpy(float)
        if np.isfinite(yaw).any():
            span = np.nanmax(yaw) - np.nanmin(yaw)
            if np.nanmax(np.abs(yaw)) <= np.pi + 1e-9 and span > 0.5:
                warnings.append(f"{source}: 'ins_yaw_deg' stays within ±π while varying by "
                                f"{span:.3g}: radians?")
    if "pitch_deg" in df:
        pitch = np.abs(df["pitch_deg"].to_numpy(float))
        if np.isfinite(pitch).any() and np.nanmax(pitch) > 90.0:
            errors.append(f"{source}: pitch_deg outside [-90, 90]")
    return ValidationReport(n, tuple(errors), tuple(warnings), counts)


@dataclass(frozen=True)
class FlightRecord:
    """A validated flight record.

    Attributes
    ----------
    data : DataFrame
        The canonical columns (see module docstring).
    meta : dict
        Free metadata: ``scenario``, ``seed``, ``date`` (ISO), ``source``, versions …
    """

    data: pd.DataFrame
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        rep = validate_frame(self.data, str(self.meta.get("source", "record")))
        if not rep.ok:
            raise RecordError("; ".join(rep.errors))

    def __len__(self) -> int:
        return len(self.data)

    @property
    def has_truth(self) -> bool:
        return all(c in self.data.columns for c in TRUTH_COLUMNS)

    def column(self, name: str) -> np.ndarray:
        """A column as a float array (KeyError naming the column when absent)."""
        if name not in self.data.columns:
            raise KeyError(f"record has no column '{name}'")
        return self.data[name].to_numpy(float)

    @property
    def time_s(self) -> np.ndarray:
        return self.column("time_s")

    @property
    def mag_nT(self) -> np.ndarray:
        """Magnetometer, body FRD, shape (N, 3), nT."""
        return self.data[["mag_x_nT", "mag_y_nT", "mag_z_nT"]].to_numpy(float)

    def true_coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """Truth ``(A, p)`` with shapes (N, 3, 3) and (N, 3) (simulated records only)."""
        a = self.data[[f"true_{c}" for c in COEFF_NAMES]].to_numpy(float).reshape(-1, 3, 3)
        p = self.data[["true_P_nT", "true_Q_nT", "true_R_nT"]].to_numpy(float)
        return a, p


#: The table formats, by file suffix (aliases ``.pq`` and ``.netcdf`` are accepted too).
TABLE_SUFFIXES: tuple[str, ...] = (".csv", ".parquet", ".nc")
_FORMAT_OF_SUFFIX = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet", ".nc": "netcdf",
                     ".netcdf": "netcdf"}


def table_format(path: str | Path) -> str:
    """The format a table path asks for: ``"csv"``, ``"parquet"`` or ``"netcdf"``.

    Raises
    ------
    RecordError
        For any other suffix, naming the allowed ones.
    """
    path = Path(path)
    fmt = _FORMAT_OF_SUFFIX.get(path.suffix.lower())
    if fmt is None:
        got = f"'{path.suffix}'" if path.suffix else "no suffix"
        raise RecordError(f"{path}: unknown table format ({got}); the suffix decides the format: "
                          f"use {', '.join(TABLE_SUFFIXES)}")
    return fmt


def meta_path(path: str | Path) -> Path:
    """The metadata sidecar of a CSV table: ``flight.csv`` → ``flight.meta.json``."""
    path = Path(path)
    return path.with_name(path.stem + ".meta.json")


def json_safe(obj: Any) -> Any:
    """``obj`` with NaN/inf floats as ``None`` (strict JSON) and NumPy scalars as Python ones."""
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def write_table(frame: pd.DataFrame, path: str | Path, meta: Mapping[str, Any] | None = None,
                *, float_format: str = "%.10g") -> Path:
    """Write a table to ``.csv``, ``.parquet`` or ``.nc`` (chosen by the suffix).

    Parameters
    ----------
    frame : DataFrame
        The table (its index is not written).
    path : str or Path
        Output file; its suffix decides the format (:func:`table_format`).
    meta : mapping, optional
        Metadata: the ``NAME.meta.json`` sidecar for CSV (none written when empty), schema
        metadata for Parquet, attribute ``magheading_meta`` for netCDF.
    float_format : str
        CSV number format.

    Returns
    -------
    Path
        The file written.
    """
    path = Path(path)
    fmt = table_format(path)
    meta = json_safe(dict(meta or {}))
    meta_json = json.dumps(meta, default=str)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "csv":
        tmp = path.with_suffix(path.suffix + ".part")
        frame.to_csv(tmp, index=False, float_format=float_format)
        side = meta_path(path)
        if meta:
            side.write_text(json.dumps(meta, default=str, indent=1, allow_nan=False),
                            encoding="utf-8")
        elif side.exists():
            side.unlink()  # a stale sidecar of an earlier file would describe the wrong table
        tmp.replace(path)
    elif fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(frame, preserve_index=False)
        table = table.replace_schema_metadata(
            {**(table.schema.metadata or {}), b"magheading-meta": meta_json.encode()}
        )
        pq.write_table(table, path)
    else:
        ds = frame.reset_index(drop=True).to_xarray().rename({"index": "sample"})
        ds.attrs["magheading_meta"] = meta_json
        ds.to_netcdf(path)
    return path


def write_record(record: FlightRecord, path: str | Path) -> Path:
    """Write a record to ``.csv`` (+ ``NAME.meta.json``), ``.parquet`` or ``.nc`` (by suffix)."""
    return write_table(record.data, path, record.meta)


def read_frame(path: str | Path) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Read a canonical file into a table and its metadata without validating it."""
    path = Path(path)
    if not path.exists():
        raise RecordError(f"{path}: no such file")
    fmt = _FORMAT_OF_SUFFIX.get(path.suffix.lower())
    meta: dict[str, Any] = {}
    try:
        if fmt == "csv":
            with open(path) as fh:
                first = fh.readline()
            if first.startswith(_META_PREFIX):  # files of earlier versions
                meta = json.loads(first[len(_META_PREFIX) :])
                df = pd.read_csv(path, comment=None, skiprows=1)
            else:
                side = meta_path(path)
                if side.exists():
                    meta = json.loads(side.read_text(encoding="utf-8"))
                df = pd.read_csv(path, comment=None)
        elif fmt == "parquet":
            import pyarrow.parquet as pq

            table = pq.read_table(path)
            raw = (table.schema.metadata or {}).get(b"magheading-meta")
            meta = json.loads(raw) if raw else {}
            df = table.to_pandas()
        elif fmt == "netcdf":
            import xarray as xr

            with xr.open_dataset(path) as ds:
                meta = json.loads(ds.attrs.get("magheading_meta", "{}"))
                df = ds.to_dataframe().reset_index(drop=True)
        else:
            table_format(path)  # raises, naming the allowed suffixes
    except RecordError:
        raise
    except (json.JSONDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError, OSError) as exc:
        raise RecordError(f"{path}: cannot be read as a flight record: {exc}") from exc
    except Exception as exc:  # pyarrow / netCDF engines raise their own types on corrupt files
        raise RecordError(f"{path}: cannot be read ({type(exc).__name__}: {exc})") from exc
    meta.setdefault("source", str(path))
    meta["source"] = str(path)
    return df, meta


def read_record(path: str | Path) -> FlightRecord:
    """Read and validate a canonical file; :class:`RecordError` names every problem."""
    df, meta = read_frame(path)
    return FlightRecord(df, meta)
