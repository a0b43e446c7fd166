"""Command-line interface: thin commands over the public functions.

Each command parses options, calls one library function and prints or writes its result.
"""

from __future__ import annotations

import math
from typing import Any, NoReturn

import typer

from .cli_support import (
    FILTER_OPTION_HELP,
    PLOT_HELP,
    QUIET_HELP,
    check_plot_dir,
    command_line,
    filter_config_from_options,
    filter_option_values,
    interruptible,
    is_quiet,
    progress_line,
    write_plots,
)

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Magnetic heading with in-flight identification of the carrier's own field.",
)


#: Exit code of a command that finished and wrote its output, but whose result is unreliable
#: (``estimate``: health verdict degraded or lost; ``calibrate``: written with ``--force``
#: although implausible or not observable).  2 is an error (nothing or a partial
#: result written), 0 a reliable result, 130 Ctrl-C (``cli_support.EXIT_INTERRUPTED``).
EXIT_UNRELIABLE = 3
#: Exit code of ``calibrate`` when it refuses to export (nothing written): the residual or the
#: coefficients are implausible, the flight is not informative enough, or autopilot parameters
#: cannot be computed from the log (on-board calibration unknown).  With ``--force`` the
#: unreliable calibration is written and the exit code is :data:`EXIT_UNRELIABLE`.
EXIT_REFUSED = 4


def _fail(message: str, code: int = 2) -> NoReturn:
    """Print an error message to stderr and exit with ``code``."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _version_callback(value: bool) -> None:
    if value:
        from magheading import __version__

        typer.echo(f"magheading {__version__}")
        raise typer.Exit(0)


@app.callback()
def _main(
    ctx: typer.Context,
    version: bool = typer.Option(False, "--version", callback=_version_callback, is_eager=True,
                                 help="Print the version and exit."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help=QUIET_HELP + " For every command."),
) -> None:
    """Magnetic heading with in-flight identification of the carrier's own field."""
    ctx.obj = {"quiet": quiet}


#: The one spelling of a date on the command line (a decimal year is accepted too).
DATE_HELP = "Date YYYY-MM-DD (or a decimal year such as 2026.37)"


def _parse_date(text: str, option: str = "--date") -> Any:  # datetime.date
    """A command-line date: ISO ``YYYY-MM-DD`` (a full ISO timestamp or a decimal year such as
    ``2026.37`` is accepted too); exits with an error naming ``option`` otherwise."""
    import datetime as _dt

    s = text.strip()
    try:
        return _dt.datetime.fromisoformat(s.replace("Z", "+00:00")).date()
    except ValueError:
        pass
    try:
        year = float(s)
    except ValueError:
        _fail(f"{option} {text!r} is not a date: use YYYY-MM-DD (or a decimal year, 2026.37)")
    if not 1900.0 <= year < 2200.0:
        _fail(f"{option} {text!r}: a decimal year between 1900 and 2200 was expected")
    start = _dt.date(int(year), 1, 1)
    days = (_dt.date(int(year) + 1, 1, 1) - start).days
    return start + _dt.timedelta(days=int((year - int(year)) * days))


def _choice(value: str, enum_type: Any, option: str) -> Any:
    """``enum_type`` member for ``value`` in any letter case, or an error listing the choices."""
    try:
        return enum_type(value.strip().lower())
    except ValueError:
        _fail(f"{option} {value!r}: choose one of {', '.join(m.value for m in enum_type)} "
              "(any case)")


def _missing_site(data: Any, meta: Any, lat: Any, lon: Any, date: Any) -> list[str]:
    """The site inputs (position, date) neither the log nor the options give, as option hints."""
    import numpy as np

    def has(col: str) -> bool:
        return col in data.columns and bool(np.isfinite(
            np.asarray(data[col], dtype=float)).any())

    missing = []
    if lat is None and not has("lat_deg"):
        missing.append("--lat DEG")
    if lon is None and not has("lon_deg"):
        missing.append("--lon DEG")
    dated = ("time_utc" in data.columns and data["time_utc"].notna().any()) or any(
        meta.get(k) for k in ("start_utc", "date"))
    if date is None and not dated:
        missing.append("--date YYYY-MM-DD")
    return missing


def _require_site(record: Any, lat: Any, lon: Any, date: Any, source: str) -> None:
    """Exit with one message naming every site input the log lacks and no option gives."""
    data = record.data if hasattr(record, "data") else record
    meta = record.meta if hasattr(record, "meta") else record.attrs.get("magheading_meta", {})
    missing = _missing_site(data, meta, lat, lon, date)
    if missing:
        what = [w for w, keys in (("position", ("--lat", "--lon")), ("date", ("--date",)))
                if any(m.split()[0] in keys for m in missing)]
        _fail(f"{source}: the log has no {' and no '.join(what)}: pass {' '.join(missing)}"
              " (and --alt M, metres above the ellipsoid, when it has no alt_m)")


# Commands are added below, one block per area (field, maps, simulate, estimate, ...).


# ---------------------------------------------------------------- field (main geomagnetic field)
@app.command("field", context_settings={"ignore_unknown_options": True})
def field_command(
    legacy: list[str] = typer.Argument(  # noqa: B008
        None, metavar="[LAT LON ALT_KM YEAR]",
        help="Deprecated positional form (height in KILOMETRES, decimal year); use the options."),
    lat: float = typer.Option(None, "--lat", help="Geodetic latitude, degrees (-90 … 90)."),
    lon: float = typer.Option(None, "--lon", help="Longitude, degrees east (negative west)."),
    alt: float = typer.Option(None, "--alt", "--alt-m",
                              help="Height above the WGS84 ellipsoid, metres (default 0)."),
    date: str = typer.Option(None, "--date", help=DATE_HELP + "."),
    model: str = typer.Option("auto", "--model", help="wmm2025 | wmmhr2025 | igrf14 | auto (any case)."),
    as_json: bool = typer.Option(False, "--json", help="Print the elements as JSON."),
) -> None:
    """Main-field elements X, Y, Z, F, H (nT), D, I (deg) at one point and date.

    ``magheading field --lat 45 --lon 7 --alt 1500 --date 2026-05-15``; the old positional form
    ``field LAT LON ALT_KM YEAR`` (kilometres, decimal year) still works with a deprecation note.
    """
    import json

    from magheading.field.main import (
        FieldModel,
        FieldModelError,
        decimal_year,
        main_field,
        model_validity,
    )

    if legacy:
        if len(legacy) != 4 or any(v is not None for v in (lat, lon, alt, date)):
            _fail("field: give --lat --lon --alt (m) --date, or the deprecated four positionals "
                  "LAT LON ALT_KM YEAR, not a mix")
        try:
            lat, lon, alt_km, year = (float(v) for v in legacy)
        except ValueError:
            _fail(f"field: positionals LAT LON ALT_KM YEAR must be numbers, got {' '.join(legacy)}")
        typer.echo("note: `field LAT LON ALT_KM YEAR` is deprecated (height in km); use "
                   f"`field --lat {lat:g} --lon {lon:g} --alt {alt_km * 1000.0:g} "
                   f"--date {year:g}` (height in metres)", err=True)
        alt = alt_km * 1000.0
    else:
        missing = [o for o, v in (("--lat DEG", lat), ("--lon DEG", lon),
                                  ("--date YYYY-MM-DD", date)) if v is None]
        if missing:
            _fail(f"field: missing {', '.join(missing)}")
        year = float(decimal_year(_parse_date(date)))
        try:
            year = float(date)  # a decimal year is used as given (no rounding to a day)
        except ValueError:
            pass
    alt_m = 0.0 if alt is None else float(alt)
    try:
        elements = main_field(lat, lon, alt_m, year, model).as_dict_deg()
    except FieldModelError as exc:
        _fail(str(exc))
        return
    if as_json:
        typer.echo(json.dumps(elements))
        return
    units = {"D_deg": "deg", "I_deg": "deg"}
    used = model.lower()
    if used == FieldModel.AUTO.value:
        lo, hi = model_validity(FieldModel.WMM2025)
        used = "wmm2025" if lo <= year < hi else "igrf14"
    typer.echo(
        f"model {used}  lat {lat:g}°  lon {lon:g}°  "
        f"h {alt_m:g} m  {year:.4f}"
    )
    for key, value in elements.items():
        name, unit = key.split("_")[0], units.get(key, "nT")
        typer.echo(f"  {name:>2} = {value:14.4f} {unit}")


# ---------------------------------------------------------------- scenarios / simulate / validate
@app.command("scenarios")
def scenarios_command() -> None:
    """List the bundled simulation scenarios with their descriptions."""
    from magheading.scenario import list_scenarios

    for name, description in list_scenarios():
        typer.echo(f"{name:<20} {description}")


@app.command("simulate")
def simulate_command(
    ctx: typer.Context,
    scenario: str = typer.Argument(..., help="Bundled scenario name or path of a .toml file."),
    output: str = typer.Option(..., "-o", "--output", help="Output file: .csv, .parquet or .nc."),
    seed: int | None = typer.Option(None, "--seed", help="Override the scenario's seed."),
    minutes: float | None = typer.Option(None, "--minutes", help="Simulate only the first M minutes."),
    map_out: str = typer.Option(None, "--map-out", help="Also write the anomaly grid flown over (with its vector components) to GRID.nc, for estimate --anomaly-map."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help=QUIET_HELP),
) -> None:
    """Simulate a flight record from a scenario and write it."""
    import numpy as np

    from magheading.record import RecordError, table_format, write_record
    from magheading.scenario import ScenarioError, load_scenario, simulate_with_truth

    bar = progress_line(ctx, "simulate", quiet)
    try:
        with interruptible(bar, lambda: f"nothing was written ({output}); rerun: "
                           f"{command_line(ctx)}"):
            table_format(output)  # before the simulation: a wrong suffix fails at once
            scn = load_scenario(scenario)
            bar.stage(f"simulating {scn.name}"
                      + (f" ({minutes:g} min)" if minutes is not None else ""))
            record, truth = simulate_with_truth(scn, seed=seed, minutes=minutes)
            if map_out and truth.anomaly_grid is None:
                _fail(f"--map-out: scenario {scn.name} flies over no anomaly map "
                      "([anomaly] kind = \"none\")")
            bar.stage(f"writing {len(record)} rows to {output}")
            path = write_record(record, output)
            if map_out:
                from magheading.field.anomaly import write_grid

                write_grid(truth.anomaly_grid, map_out)
    except (ScenarioError, RecordError) as exc:
        _fail(str(exc))
        return
    except ValueError as exc:  # errors of the composed models name their parameter
        _fail(f"{scenario}: {exc}")
        return
    if is_quiet(ctx, quiet):
        return
    d = record.data
    t = d["time_s"].to_numpy()
    own = np.linalg.norm(truth.sensor_field_nT - truth.earth_body_nT, axis=1)
    perm = np.linalg.norm(truth.p_eff_nT[0])
    typer.echo(f"scenario {record.meta['scenario']}  seed {record.meta['seed']}  -> {path}")
    typer.echo(f"  duration {t[-1] - t[0]:.1f} s, {len(d)} rows at {scn.rate_hz:g} Hz")
    typer.echo(
        f"  own field: |p_eff| {perm:.0f} nT, carrier field |r - H| median {np.median(own):.0f} nT "
        f"(max {own.max():.0f}), change events {int(d['true_event'].max())}"
    )
    typer.echo(
        f"  Earth field ({record.meta['field_model']} + anomaly + variation): "
        f"T {d['true_field_nT'].mean():.0f} nT, I {d['true_inclination_deg'].mean():.3f} deg, "
        f"D {d['true_declination_deg'].mean():.3f} deg "
        f"(range {d['true_declination_deg'].min():.3f} … {d['true_declination_deg'].max():.3f})"
    )
    for term in record.meta.get("generator", {}).get("terms", []):
        typer.echo(f"  {term}")
    if map_out:
        g = truth.anomaly_grid
        typer.echo(f"  anomaly grid {g.name!r} at {g.alt_m:.0f} m ({g.shape[0]}×{g.shape[1]}, "
                   f"with vector components) -> {map_out}")


@app.command("validate")
def validate_command(
    log: str = typer.Argument(..., help="Flight record (.csv, .parquet, .nc) to check."),
    date: str = typer.Option(None, "--date", help=DATE_HELP + ", when the log has none."),
    lat: float = typer.Option(None, "--lat", help="Latitude, deg, when the log has none."),
    lon: float = typer.Option(None, "--lon", help="Longitude, deg, when the log has none."),
    alt: float = typer.Option(None, "--alt", "--alt-m", help="Height above the ellipsoid, m."),
    field_model: str = typer.Option("auto", "--field-model", help="wmm2025 | igrf14 | auto."),
) -> None:
    """Check a flight record: the format, and the mistakes that make ``estimate`` fail or go
    wrong (|B| and inclination against the field model at the log's site and date, attitude in
    radians, axis signs, position and date, NaN at the ends, duplicated timestamps), each with
    what ``estimate`` will do.  Exit code 1 when there are errors."""
    from magheading.preflight import Severity, check_flight
    from magheading.record import RecordError, read_frame, validate_frame

    try:
        df, meta = read_frame(log)
    except RecordError as exc:
        _fail(str(exc))
        return
    source = str(meta.get("source", log))
    report = validate_frame(df, source)
    for line in report.lines():
        typer.echo(line)
    findings = [] if report.n_rows == 0 else check_flight(
        df, meta, source=source, lat_deg=lat, lon_deg=lon, alt_m=alt,
        when=_parse_date(date) if date else None, field_model=field_model)
    for f in findings:
        typer.echo(f.line())
    n_err = len(report.errors) + sum(f.severity is Severity.ERROR for f in findings)
    typer.echo("OK" if n_err == 0 else f"{n_err} error(s)")
    if n_err:
        raise typer.Exit(1)


# --- convert (external logs -> canonical record) ------------------------------------------
@app.command("convert")
def convert_command(
    log: str = typer.Argument(..., help="Log file: .csv/.parquet, .bin, .ulg, .h5/.hdf5, .mat."),
    output: str = typer.Option(..., "-o", "--output", help="Output record (.csv, .parquet, .nc)."),
    format: str = typer.Option(  # noqa: A002
        None, "--format", help="Force the format: table, ardupilot, px4, sgl, broad."
    ),
    column_map: str = typer.Option(None, "--column-map", help="TOML column map for tables."),
    fluxgate: str = typer.Option(None, "--fluxgate", help="SGL: fluxgate a, b, c or d."),
    axis_map: str = typer.Option(None, "--axis-map", help="Sensor→body map, e.g. 'x,-y,-z'."),
    downsample_hz: float = typer.Option(None, "--downsample-hz", help="BROAD: block-mean rate."),
) -> None:
    """Convert an external log into the canonical flight-record format."""
    from magheading.io import read_log
    from magheading.record import RecordError, table_format, write_record

    try:
        table_format(output)
    except RecordError as exc:
        _fail(f"-o: {exc}")
    opts: dict[str, Any] = {}
    if fluxgate is not None:
        opts["fluxgate"] = fluxgate
    if axis_map is not None:
        opts["axis_map"] = axis_map
    if downsample_hz is not None:
        opts["downsample_hz"] = downsample_hz
    try:
        rec = read_log(log, format=format, column_map=column_map, **opts)
        path = write_record(rec, output)
    except RecordError as exc:
        _fail(str(exc))
        return
    fmt = rec.meta.get("source_format", "?")
    typer.echo(f"{log} ({fmt}) -> {path}: {len(rec)} rows, {rec.time_s[-1]:.2f} s")
    dropped = rec.meta.get("dropped_mag_rows")
    if dropped:
        typer.echo(f"  dropped {dropped} magnetometer rows outside the attitude span")


# --- estimation: estimate / evaluate / observability (lead) -------------------------------


def _read_any_log(path: str):  # noqa: ANN202 - FlightRecord
    """Read a canonical file or any supported log format."""
    from pathlib import Path

    from .record import RecordError, read_record

    p = Path(path)
    if p.suffix.lower() in (".csv", ".parquet", ".pq", ".nc"):
        try:
            return read_record(p)
        except RecordError:
            if p.suffix.lower() != ".csv":
                raise
    from .io import read_log

    return read_log(p)


def _read_raw_log(path: str):  # noqa: ANN202 - FlightRecord or DataFrame
    """A log for the robust pipeline: a canonical table that breaks the record contract in
    ways cleaning repairs (time order, duplicates, NaN blocks) is returned as read, with its
    metadata in ``attrs``; anything else as :func:`_read_any_log` reads it."""
    from pathlib import Path

    from .record import REQUIRED_COLUMNS, RecordError, read_frame

    try:
        return _read_any_log(path)
    except RecordError:
        if Path(path).suffix.lower() not in (".csv", ".parquet", ".pq", ".nc"):
            raise
        df, meta = read_frame(path)
        if not set(REQUIRED_COLUMNS) <= set(df.columns):
            raise
        df.attrs["magheading_meta"] = meta
        return df


@app.command("estimate")
def estimate_command(
    ctx: typer.Context,
    log: str = typer.Argument(..., help="Flight log (canonical CSV/Parquet/netCDF or a supported format)."),
    output: str = typer.Option(..., "-o", "--output", help="Output estimate file (.csv or .parquet)."),
    filter_kind: str = typer.Option("anchored", "--filter", help="anchored (default) | ekf | switching | cusum | glr | swing | batch (case-insensitive)."),
    event_time: list[float] = typer.Option(None, "--event-time", help="Known carrier-field change time, s (repeatable): covariance restoration there; writes EST.events.json."),  # noqa: B008
    date: str = typer.Option(None, "--date", help=DATE_HELP + ", when the log has none."),
    lat: float = typer.Option(None, "--lat", help="Latitude, deg, when the log has none."),
    lon: float = typer.Option(None, "--lon", help="Longitude, deg, when the log has none."),
    alt: float = typer.Option(None, "--alt", "--alt-m", help="Height above the ellipsoid, m, when the log has none."),
    field_model: str = typer.Option("auto", "--field-model", help="wmm2025 | igrf14 | auto."),
    anomaly_map: str = typer.Option(None, "--anomaly-map", help="Crustal anomaly grid file (netCDF/GeoTIFF/.mat)."),
    axis_map: str = typer.Option(None, "--axis-map", help="Sensor-to-body axis map, e.g. 'x,-y,-z'."),
    swing: str = typer.Option(None, "--swing", help="Compass swing CSV (heading_mag_deg, compass_deg); --filter swing only."),
    fix_field: bool = typer.Option(False, "--fix-field", help="Hold T at the field model."),
    fix_inclination: bool = typer.Option(False, "--fix-inclination", help="Hold I at the field model."),
    yaw_rate_bias: bool = typer.Option(False, "--yaw-rate-bias", help="Estimate the heading-rate bias (INS heading correction); filters only."),
    yaw_rate_scale: bool = typer.Option(False, "--yaw-rate-scale", help="Estimate the heading-rate scale-factor error (heading input off by a share of the angle turned, e.g. a gyro's); filters only."),
    lag: bool = typer.Option(None, "--lag/--no-lag", help="Lag/delay state (magnetometer delay plus sensor lag to first order; reported as delay_s): default on for the anchored filter, off for ekf; filters only."),
    eddy: bool = typer.Option(False, "--eddy/--no-eddy", help="Eddy-current states: the 3x3 Tolles-Lawson matrix E (s) of a field E*dH/dt, H the body-frame Earth field (columns E_xx_s ... E_zz_s); needs the lag state; off by default (the summary's eddy_evidence says whether the start window supports them); filters only."),
    mag_noise_nT: float = typer.Option(10.0, "--mag-noise-nT", help="Magnetometer noise, nT: the prior of its online estimate (anchored) or the fixed value (ekf)."),
    delay_s: float = typer.Option(None, "--delay-s", help="Magnetometer delay behind the attitude, s (applied to every row; default none)."),
    max_update_rate_hz: float = typer.Option(30.0, "--max-update-rate-hz", help="A faster log runs its updates on causal block means at most this often, every row still estimated (0 = every sample)."),
    calibration: str = typer.Option(None, "--calibration", help="Start from a saved calibration (calibrate --export json): its coefficients and covariance are the prior."),
    fixed_calibration: bool = typer.Option(False, "--fixed-calibration", help="With --calibration: hold the saved coefficients instead of refining them."),
    attitude_noise_deg: float = typer.Option(0.05, "--attitude-noise-deg", help="Attitude reference noise, deg."),
    checkpoint: str = typer.Option(None, "--checkpoint", help="Checkpoint directory (anchored or ekf, clean logs): save progress every 60 s of log, resume an interrupted run."),
    plot: str = typer.Option(None, "--plot", help=PLOT_HELP),
    eddy_evidence: bool = typer.Option(False, "--eddy-evidence", help="Also test the eddy-current block on the start window (Wald test of E = 0 at 99 %; the summary's eddy_evidence says whether the data ask for --eddy); anchored filter only."),
    filter_option: list[str] = typer.Option(None, "--filter-option", help="KEY=VALUE: set any FilterConfig field (repeatable; VALUE as JSON, e.g. attitude_error_sigma_deg=0.2 or start_window_s=180); applied after the named options, so it wins over them."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help=QUIET_HELP),
) -> None:
    """Estimate magnetic and true heading, the 12 Poisson coefficients, I and T over a log.

    Runs the robust, causal pipeline: input faults (NaN blocks, duplicated or non-increasing
    timestamps, spikes, frozen attitude, saturated or dead axes) are handled, counted in the
    summary and flagged per row (column ``fault``); one output row per input row, in order.
    """
    _run_estimate(log, output, filter_kind, tuple(event_time or ()), date, lat, lon, alt,
                  field_model, anomaly_map, axis_map, swing, fix_field, fix_inclination,
                  yaw_rate_bias, lag, mag_noise_nT, attitude_noise_deg, checkpoint,
                  delay_s=delay_s, calibration=calibration,
                  fixed_calibration=fixed_calibration, ctx=ctx, plot=plot, quiet=quiet,
                  max_update_rate_hz=max_update_rate_hz, yaw_rate_scale=yaw_rate_scale,
                  eddy=eddy, filter_option=tuple(filter_option or ()),
                  eddy_evidence=eddy_evidence)


def _estimate_interrupted(ctx: Any, output: str, checkpoint: str | None, resumable: bool) -> str:
    """What an interrupted ``estimate`` saved, and the command that resumes it."""
    cmd = command_line(ctx) if ctx is not None else "the same command"
    if checkpoint:
        from .checkpoint import CheckpointError, read_checkpoint

        try:
            info = read_checkpoint(checkpoint)
        except (CheckpointError, OSError, ValueError, KeyError):
            return f"nothing was saved yet in the checkpoint {checkpoint}; rerun: {cmd}"
        return (f"the checkpoint {checkpoint} holds {info.rows_done} of {info.rows_total} rows "
                f"({len(info.parts)} parts); {output} was not written; resume with: {cmd}")
    hint = (" (add --checkpoint DIR to keep the progress of a long run)" if resumable else "")
    return f"nothing was saved ({output} was not written); rerun: {cmd}{hint}"


def _run_estimate(log, output, filter_kind, event_times, date, lat, lon, alt,  # type: ignore[no-untyped-def]
                  field_model, anomaly_map, axis_map, swing, fix_field, fix_inclination,
                  yaw_rate_bias, lag, mag_noise_nT, attitude_noise_deg, checkpoint,
                  delay_s=None, calibration=None, fixed_calibration=False, ctx=None,
                  plot=None, quiet=False, max_update_rate_hz=30.0,
                  yaw_rate_scale=False, eddy=False, filter_option=(),
                  eddy_evidence=False) -> None:
    """The body of ``estimate`` (and of its alias ``estimate-switching``)."""
    bar = progress_line(ctx, "estimate", quiet, unit="rows")
    with interruptible(bar, lambda: _estimate_interrupted(
            ctx, output, checkpoint, resumable=not event_times and filter_kind.strip().lower()
            in ("anchored", "ekf"))):
        _estimate_body(log, output, filter_kind, event_times, date, lat, lon, alt,
                       field_model, anomaly_map, axis_map, swing, fix_field, fix_inclination,
                       yaw_rate_bias, lag, mag_noise_nT, attitude_noise_deg, checkpoint,
                       delay_s, calibration, fixed_calibration, bar, plot,
                       is_quiet(ctx, quiet), max_update_rate_hz, yaw_rate_scale, eddy,
                       filter_option, eddy_evidence)


def _estimate_body(log, output, filter_kind, event_times, date, lat, lon, alt,  # type: ignore[no-untyped-def]
                   field_model, anomaly_map, axis_map, swing, fix_field, fix_inclination,
                   yaw_rate_bias, lag, mag_noise_nT, attitude_noise_deg, checkpoint,
                   delay_s, calibration, fixed_calibration, bar, plot, quiet,
                   max_update_rate_hz=30.0, yaw_rate_scale=False, eddy=False,
                   filter_option=(), eddy_evidence=False) -> None:
    import json
    from dataclasses import replace
    from pathlib import Path

    import pandas as pd

    from .estimation.api import EstimateOptions, Method
    from .estimation.ekf import FilterConfig
    from .estimation.inputs import SiteOverride
    from .estimation.switching import events_path, events_to_json

    try:
        method = Method.parse(filter_kind)
    except ValueError as exc:
        _fail(str(exc))
    if checkpoint and (not method.runs_engine or method.follows_changes or event_times):
        what = f"--filter {method.value}" + (" with --event-time" if event_times else "")
        _fail(f"--checkpoint applies only to --filter anchored or ekf without --event-time, "
              f"not {what}")
    when = _parse_date(date) if date else None
    from .record import RecordError, table_format, write_table

    path = Path(output)
    try:
        table_format(path)
    except RecordError as exc:
        _fail(f"-o: {exc}")
    plot_dir = check_plot_dir(plot)
    try:
        bar.stage(f"reading {log}")
        record = _read_any_log(log) if checkpoint else _read_raw_log(log)
        _require_site(record, lat, lon, when, log)
        anomaly = None
        if anomaly_map:
            from .field.anomaly import read_grid

            anomaly = read_grid(anomaly_map)
        cfg = replace(FilterConfig(), fix_field=fix_field, fix_inclination=fix_inclination,
                      yaw_rate_bias=yaw_rate_bias, yaw_rate_scale=yaw_rate_scale, lag=lag,
                      eddy_currents=eddy, mag_noise_nT=mag_noise_nT,
                      attitude_noise_deg=attitude_noise_deg, mag_delay_s=delay_s,
                      max_update_rate_hz=_update_rate_limit(max_update_rate_hz))
        if filter_option:
            try:
                cfg = replace(cfg, **filter_option_values(filter_option))
            except TypeError as exc:  # a value of the wrong kind (text for a number)
                raise ValueError(f"--filter-option: {exc}") from None
        if fixed_calibration and not calibration:
            _fail("--fixed-calibration needs --calibration CAL.json")
        if calibration:
            if not method.runs_engine:
                _fail(f"--calibration needs a filter (anchored, ekf, switching, cusum, glr), "
                      f"not --filter {method.value}")
            from .calibrate import calibration_prior

            cfg = calibration_prior(calibration, cfg, fixed=fixed_calibration)
        opts = EstimateOptions(kind=method, config=cfg,
                               site=SiteOverride(lat, lon, alt, when), field_model=field_model,
                               anomaly=anomaly, axis_map=axis_map,
                               swing=pd.read_csv(swing) if swing else None,
                               event_times_s=event_times, eddy_evidence=eddy_evidence)
        n_rows = len(record)
        preflight = _preflight_errors(record, lat, lon, alt, when, field_model)
        bar.counting(f"{method.value} filter" if method.runs_engine else method.value)
        if checkpoint:
            from .checkpoint import estimate_checkpointed

            out = estimate_checkpointed(record, opts, checkpoint, every_s=60.0, progress=bar)
            frame, summary, events = out.frame, out.summary, out.events
        else:
            from .pipeline import estimate_robust

            bar(0, n_rows)
            res = estimate_robust(record, opts, progress=bar)
            frame, summary, events = res.frame, res.summary, res.events
    except (ValueError, KeyError, OSError) as exc:
        _fail(str(exc))
    if preflight:
        summary["preflight_errors"] = preflight
    bar.stage(f"writing {len(frame)} rows to {path}")
    write_table(frame, path, {"source": str(log), "summary": summary}, float_format="%.9g")
    if method.follows_changes or event_times:
        ev_path = events_path(path)
        ev_path.write_text(json.dumps(events_to_json(events, method.value), indent=1),
                           encoding="utf-8")
        summary["events_file"] = str(ev_path)
    if plot_dir is not None:
        from .analysis.flight_plots import estimate_figures

        bar.stage(f"drawing the figures into {plot_dir}")
        data = record.data if hasattr(record, "data") else record
        figs, plot_notes = estimate_figures(frame, data, gate=opts.config.gate)
        summary["plots"] = write_plots(figs, plot_dir, path.stem + "_")
        for note in plot_notes:
            typer.echo(f"note: --plot: {note}", err=True)
        bar.stage("figures: " + ", ".join(summary["plots"]))
    bar.close()
    if not quiet:
        from .record import json_safe

        typer.echo(json.dumps(json_safe(summary), indent=2, default=str))
    for msg in preflight:
        typer.echo(f"warning: {msg}", err=True)
    verdict = summary.get("health_verdict", "ok")
    if preflight and verdict == "ok":
        typer.echo("warning: the estimate finished, but the log disagrees with the field model "
                   f"or the conventions (see above and `magheading validate`); exit code "
                   f"{EXIT_UNRELIABLE}", err=True)
        raise typer.Exit(EXIT_UNRELIABLE)
    if verdict != "ok":
        counts = summary.get("health", {})
        typer.echo(f"warning: the estimate finished but is {verdict} (rows ok/degraded/lost: "
                   f"{counts.get('ok', 0)}/{counts.get('degraded', 0)}/{counts.get('lost', 0)}; "
                   f"see the health column); exit code {EXIT_UNRELIABLE}", err=True)
        raise typer.Exit(EXIT_UNRELIABLE)


def _update_rate_limit(hz: float) -> float | None:
    """``--max-update-rate-hz``: None (off) for 0, else the limit; a clear error otherwise."""
    if not math.isfinite(hz) or hz < 0:
        _fail(f"--max-update-rate-hz {hz}: expected a rate in Hz >= 0 (0 = every sample)")
    return None if hz == 0 else float(hz)


def _preflight_errors(record: Any, lat: float | None, lon: float | None, alt: float | None,
                      when: Any, field_model: str) -> list[str]:
    """The errors ``validate`` would report for this log (|B| or inclination against the field
    model at the site and date, attitude in radians, ...): ``estimate`` runs anyway, says so
    and exits :data:`EXIT_UNRELIABLE` (a filter fed wrong units or a wrong site still finishes
    with a small σ)."""
    import datetime as _dt

    from magheading.preflight import Severity, check_flight

    df = record.data if hasattr(record, "data") else record
    meta = getattr(record, "meta", {}) or {}
    try:
        found = check_flight(df, meta, lat_deg=lat, lon_deg=lon, alt_m=alt,
                             when=when if isinstance(when, _dt.date) else None,
                             field_model=field_model)
    except (ValueError, KeyError, TypeError):  # the estimate itself names what is missing
        return []
    return [f.problem for f in found if f.severity is Severity.ERROR]


@app.command("evaluate")
def evaluate_command(
    est: str = typer.Argument(..., help="Estimate file written by 'magheading estimate'."),
    truth: str = typer.Option(..., "--truth", help="The simulated flight (with truth columns)."),
    settle_s: float = typer.Option(None, "--settle-s", help="Metrics after this time, s (default 300 s; on a flight shorter than 10 min, half of it, with a note)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON (NaN/inf as null)."),
    no_pcrb: bool = typer.Option(False, "--no-pcrb", help="Skip the PCRB (faster)."),
) -> None:
    """Heading accuracy and consistency of an estimate against the simulated truth.

    Numbers that do not exist (no PCRB, never converged, no NIS) are NaN in the table and
    null in ``--json``; notes (an adapted settle time) go to stderr.
    """
    import json

    from .analysis.evaluate import evaluate
    from .record import read_frame, read_record

    try:
        rec = read_record(truth)
        frame, _ = read_frame(est)
        bound = None
        if not no_pcrb:
            from .analysis.bounds import pcrb
            from .estimation.inputs import prepare_inputs

            bound = pcrb(rec, prepare_inputs(rec))[:, 0]
        ev = evaluate(frame, rec, settle_s=settle_s, pcrb_heading_rad=bound)
    except (ValueError, KeyError, OSError) as exc:
        _fail(str(exc))
    for note in ev.notes:
        typer.echo(f"note: {note}", err=True)
    if as_json:
        typer.echo(json.dumps(ev.as_dict(json_safe=True), allow_nan=False))
    else:
        for k, v in ev.as_dict().items():
            if k == "notes":
                continue
            typer.echo(f"{k:24s} {v:.6g}" if isinstance(v, float) else f"{k:24s} {v}")


@app.command("observability")
def observability_command(
    log: str = typer.Argument(..., help="Flight log."),
    date: str = typer.Option(None, "--date", help=DATE_HELP + ", when the log has none."),
    lat: float = typer.Option(None, "--lat", help="Latitude, deg, when the log has none."),
    lon: float = typer.Option(None, "--lon", help="Longitude, deg, when the log has none."),
    alt: float = typer.Option(None, "--alt", "--alt-m", help="Height above the ellipsoid, m."),
) -> None:
    """Information-matrix spectrum of a flight and its unobservable combinations."""

    import numpy as np

    from .analysis.bounds import observability, truth_states
    from .estimation.api import EstimateOptions, estimate
    from .estimation.attitude import jacobian_attitude
    from .estimation.ekf import FilterConfig, initial_state
    from .estimation.inputs import SiteOverride

    try:
        record = _read_any_log(log)
        when = _parse_date(date) if date else None
        _require_site(record, lat, lon, when, log)
        site = SiteOverride(lat, lon, alt, when)
        out = estimate(record, EstimateOptions(site=site))
        inp = out.inputs
        cfg = FilterConfig()
        att = jacobian_attitude(inp.pitch_rad, inp.roll_rad, inp.dt_s, cfg)
        if record.has_truth:
            states = truth_states(record)
            source = "truth"
            if "true_pitch_deg" in record.data:
                att = np.radians(record.data[["true_pitch_deg", "true_roll_deg"]].to_numpy(float))
        else:
            if out.result is None:
                raise ValueError("the estimate returned no filter states to linearize along")
            states = out.result.x[:, :15]
            source = "estimate"
        _, P0 = initial_state(inp, cfg)
        ob = observability(states, att[:, 0], att[:, 1], inp.rates_rad_s,
                           np.sqrt(np.diag(P0))[:15], cfg)
    except (ValueError, KeyError, OSError) as exc:
        _fail(str(exc))
    typer.echo(f"linearized along the {source}; {len(record)} samples")
    for line in ob.lines():
        typer.echo(line)


# --- montecarlo, report (Monte Carlo campaigns and their HTML report) ----------------------
@app.command("montecarlo")
def montecarlo_command(
    ctx: typer.Context,
    scenario: str = typer.Argument(..., help="Bundled scenario name or TOML path."),
    runs: int = typer.Option(..., "--runs", help="Number of runs."),
    output: str = typer.Option(..., "-o", "--output", help="Results file (.nc)."),
    filter_kind: str = typer.Option("anchored", "--filter", help="anchored | ekf."),
    minutes: float = typer.Option(None, "--minutes", help="Keep only the first minutes."),
    seed: int = typer.Option(None, "--seed", help="Master seed (default: the scenario's)."),
    workers: int = typer.Option(None, "--workers", help="Dask LocalCluster with K workers."),
    scheduler: str = typer.Option(None, "--scheduler", help="Address of a Dask scheduler."),
    store_every_s: float = typer.Option(1.0, "--store-every-s", help="Stored time spacing, s."),
    pcrb: bool = typer.Option(False, "--pcrb", help="Also store the PCRB along every run's truth."),
    truth: str = typer.Option("redraw", "--truth", help="redraw (default: coefficients, initial heading, map, INS errors, trajectory jitter per run) | noise-only (one truth, new noise)."),
    filter_option: list[str] = typer.Option(None, "--filter-option", help=FILTER_OPTION_HELP),
    quiet: bool = typer.Option(False, "--quiet", "-q", help=QUIET_HELP),
) -> None:
    """Monte Carlo campaign: seeded runs of a scenario through a filter, saved as netCDF.

    By default every run redraws the truth (Monte Carlo over the truth); --truth noise-only
    keeps one truth.  Finished runs are kept in OUTPUT.parts/; rerunning the same command
    resumes (Ctrl-C says how many are kept).
    """
    from magheading.analysis.montecarlo import (
        CampaignSpec,
        Engine,
        finished_runs,
        parts_dir_for,
        run_campaign,
    )
    from magheading.scenario import ScenarioError

    def saved() -> str:
        parts = parts_dir_for(output)
        done = len(finished_runs(parts, runs)) if parts.is_dir() else 0
        return (f"{done} of {runs} runs are kept in {parts}/ ({output} not written); resume "
                f"with the same command: {command_line(ctx)}")

    if workers is not None and scheduler is not None:
        _fail("give either --workers or --scheduler, not both")
        return
    engine = Engine.DASK if (workers is not None or scheduler is not None) else Engine.LOCAL
    try:
        spec = CampaignSpec(scenario, runs=runs, seed=seed, filter=filter_kind.lower(),
                            minutes=minutes, store_every_s=store_every_s, truth=truth.lower(),
                            config=filter_config_from_options(filter_option))
        bar = progress_line(ctx, "montecarlo", quiet, unit="runs").counting(
            f"{scenario} ({engine.value})")
        with interruptible(bar, saved):
            ds = run_campaign(spec, output, engine=engine, workers=workers, scheduler=scheduler,
                              progress=bar, pcrb=pcrb)
        bar.close()
    except (ScenarioError, ValueError, KeyError, OSError) as exc:
        _fail(str(exc))
        return
    say = (lambda _text: None) if is_quiet(ctx, quiet) else typer.echo
    say(f"{output}: {ds.sizes['run']} runs × {ds.sizes['time']} times × "
        f"{ds.sizes['state']} states ({spec.filter}, seed {ds.attrs['seed']}, "
        f"truth {spec.truth})")
    if "pcrb" in ds:
        import math

        from magheading.analysis.consistency import pcrb_check

        full = pcrb_check(ds)
        chk = full["heading_mag"]
        say(f"heading after {full['after_s']:.0f} s: pooled RMSE "
            f"{math.degrees(chk['rmse']):.4g}°, pooled PCRB "
            f"{math.degrees(chk['pcrb']):.4g}°, ratio {chk['ratio']:.3g}")
        for knows in full["bound_knows"]:
            say(f"note: {knows}")
        if chk["warning"]:
            typer.echo(f"WARNING: {chk['warning']}", err=True)


@app.command("budget")
def budget_command(
    ctx: typer.Context,
    scenario: str = typer.Argument(..., help="Bundled scenario name or TOML path."),
    runs: int = typer.Option(6, "--runs", help="Monte Carlo runs over the truth."),
    terms: str = typer.Option(None, "--terms", help="Comma-separated terms to remove one at a "
                              "time (default all): switched-loads, manoeuvre-currents, eddy, "
                              "lag-delay, temperature, flicker, ins."),
    minutes: float = typer.Option(None, "--minutes", help="Keep only the first minutes."),
    seed: int = typer.Option(None, "--seed", help="Master seed (default: the scenario's)."),
    after_s: float = typer.Option(300.0, "--after-s", help="Start of the scored part, s."),
    output: str = typer.Option(None, "-o", "--output", help="Also write the table here (.md)."),
    filter_option: list[str] = typer.Option(None, "--filter-option", help=FILTER_OPTION_HELP),
    quiet: bool = typer.Option(False, "--quiet", "-q", help=QUIET_HELP),
) -> None:
    """Error budget: the anchored filter's heading RMSE with each realism term of the simulator
    removed in turn (same seeds), pooled over Monte Carlo runs over the truth."""
    from magheading.analysis.budget import Term, budget_markdown, error_budget
    from magheading.scenario import ScenarioError

    try:
        chosen = (tuple(Term) if not terms else
                  tuple(Term(t.strip()) for t in terms.split(",") if t.strip()))
    except ValueError:
        _fail(f"--terms: unknown term in {terms!r} (have {', '.join(t.value for t in Term)})")
        return
    try:
        bar = progress_line(ctx, "budget", quiet, unit="filter runs").counting(scenario)
        rows = error_budget(scenario, runs, chosen, seed=seed, minutes=minutes,
                            config=filter_config_from_options(filter_option), after_s=after_s,
                            progress=bar)
        bar.close()
    except (ScenarioError, ValueError, KeyError, OSError) as exc:
        _fail(str(exc))
        return
    text = budget_markdown(rows, command_line(ctx))
    typer.echo(text, nl=False)
    if output:
        from pathlib import Path

        Path(output).write_text(text)


@app.command("report")
def report_command(
    results: str = typer.Argument(..., help="Campaign results (.nc) from `montecarlo`."),
    output: str = typer.Option(..., "-o", "--output", help="HTML file to write."),
    after_s: float = typer.Option(None, "--after-s", help="Start of the converged window, s."),
) -> None:
    """Self-contained HTML report (figures, tables, scenario, versions) of a campaign."""
    from magheading.analysis.report import write_report

    try:
        path = write_report(results, output, after_s=after_s)
    except (ValueError, KeyError, OSError) as exc:
        _fail(str(exc))
        return
    typer.echo(f"{results} -> {path}")


# ---------------------------------------------------------------- faults (robustness suite, issue 7)
@app.command("faults")
def faults_command(
    scenario: str = typer.Option("seed-paper", "--scenario", help="Bundled scenario or .toml."),
    minutes: float = typer.Option(4.0, "--minutes", help="Flight length simulated, minutes."),
    seed: int = typer.Option(11, "--seed", help="Simulation and injection seed."),
    filter_kind: str = typer.Option("anchored", "--filter", help="Estimator: anchored (default) | ekf | swing | batch."),
) -> None:
    """Inject each fault of the suite, run the robust estimator and print the table."""
    import numpy as np

    from magheading import faults as F
    from magheading.estimation.api import EstimateOptions, Method
    from magheading.record import RecordError
    from magheading.scenario import ScenarioError, load_scenario, simulate

    try:
        kind = Method.parse(filter_kind)
        record = simulate(load_scenario(scenario), seed=seed, minutes=minutes)
    except (ScenarioError, RecordError, ValueError) as exc:
        _fail(str(exc))
        return
    opts = EstimateOptions(kind=kind)
    rows = F.run_suite(record, np.random.default_rng(seed), opts)
    typer.echo(f"{scenario}, {minutes:g} min, seed {seed}, estimator {kind.value}")
    typer.echo(f"{'fault':<22} {'survived':>8} {'rows ok':>7} {'reported':>8} "
               f"{'max err°':>8} {'bound°':>6} {'to 2σ s':>7} {'limit s':>7}")
    for r in rows:
        typer.echo(f"{r.name:<22} {str(r.survived):>8} {str(r.one_row_per_sample):>7} "
                   f"{str(r.reported):>8} {r.max_error_after_deg:8.3f} {r.bound_deg:6.1f} "
                   f"{r.recovery_s:7.1f} {r.recovery_limit_s:7.0f}" +
                   (f"  {r.message}" if r.message else ""))
    n = len(rows)
    typer.echo(f"faults injected {n}, survived {sum(r.survived for r in rows)}, "
               f"reported {sum(r.reported for r in rows)}, within bound "
               f"{sum(r.max_error_after_deg <= r.bound_deg for r in rows)}")
    bad = F.try_bad_inputs(record, opts)
    n_ok = sum(ok for _, ok, _ in bad)
    typer.echo(f"bad inputs tried {len(bad)}, rejected with a message {n_ok}")
    for name, ok, msg in bad:
        typer.echo(f"  {'rejected' if ok else 'NOT REJECTED'}: {name}: {msg}")


# ---------------------------------------------------------------- abrupt carrier-field changes
@app.command("estimate-switching")
def estimate_switching_command(
    ctx: typer.Context,
    log: str = typer.Argument(..., help="Flight log (canonical or a supported format)."),
    output: str = typer.Option(..., "-o", "--output", help="Estimate table (.csv or .parquet)."),
    filter_name: str = typer.Option(
        "switching", "--filter", help="switching | cusum | glr (as for estimate)."
    ),
    event_time: list[float] = typer.Option(  # noqa: B008
        None, "--event-time", help="Known change time, s (repeatable; a release signal)."
    ),
    date: str = typer.Option(None, "--date", help=DATE_HELP + ", when the log has none."),
    lat: float = typer.Option(None, "--lat", help="Latitude, deg, when the log has none."),
    lon: float = typer.Option(None, "--lon", help="Longitude, deg, when the log has none."),
    alt: float = typer.Option(None, "--alt", "--alt-m", help="Height above the ellipsoid, m."),
) -> None:
    """Alias of ``estimate --filter switching`` (writes EST.events.json); kept for old scripts."""
    typer.echo(f"note: estimate-switching is `magheading estimate --filter {filter_name}`",
               err=True)
    _run_estimate(log, output, filter_name, tuple(event_time or ()), date, lat, lon, alt,
                  "auto", None, None, None, False, False, False, False, 10.0, 0.05, None,
                  ctx=ctx)


study_app = typer.Typer(no_args_is_help=True, help="Monte Carlo studies.")
app.add_typer(study_app, name="study")


@study_app.command("payload-release")
def study_payload_release_command(
    ctx: typer.Context,
    runs: int = typer.Option(20, "--runs", help="Monte Carlo runs (each with and without change)."),
    output_dir: str = typer.Option("release-study", "-o", "--output", help="Output directory."),
    seed: int = typer.Option(2026, "--seed", help="Master seed."),
    scenario: str = typer.Option("payload-release", "--scenario", help="Bundled scenario or .toml with one carrier change event ([[carrier.events]])."),
    minutes: float = typer.Option(None, "--minutes", help="Truncate the flights (a change after the end is moved inside, with a note)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help=QUIET_HELP),
) -> None:
    """Switching filter vs plain filter, CUSUM, GLR and the known-time oracle; Markdown+JSON+PNG."""
    from magheading.analysis.release_study import (
        ReleaseStudyConfig,
        resolve_event_time,
        run_release_study,
        study_markdown,
        write_study,
    )
    from magheading.scenario import ScenarioError

    try:
        cfg = ReleaseStudyConfig(runs=runs, master_seed=seed, minutes=minutes, scenario=scenario)
        _, note = resolve_event_time(cfg)  # fails now, not after the first run
    except (ValueError, ScenarioError) as exc:
        _fail(str(exc))
        return
    if note:
        typer.echo(f"note: {note}", err=True)
    bar = progress_line(ctx, "study", quiet, unit="steps").counting(f"{runs} run(s)")
    with interruptible(bar, lambda: f"nothing was written ({output_dir}/ is written at the "
                       f"end); rerun (fewer --runs is quicker): {command_line(ctx)}"):
        try:
            study = run_release_study(cfg, progress=bar)
        except (ValueError, ScenarioError) as exc:
            bar.close()
            _fail(str(exc))
            return
        bar.close()
        paths = write_study(study, output_dir)
    if is_quiet(ctx, quiet):
        return
    typer.echo(study_markdown(study))
    typer.echo(f"written: {', '.join(str(p) for p in paths.values())}")


# ---------------------------------------------------------------- advise (manoeuvre advisor)
@app.command("advise")
def advise_command(
    plans: list[str] = typer.Argument(
        None, help="Candidate plans: bundled names (turn360, s-turns, compensation-box, "
                   "level-cruise) or plan TOML paths. Default: all bundled plans."),
    target_deg: float = typer.Option(0.1, "--target-deg", help="Heading-bound target, deg."),
    rate_hz: float = typer.Option(10.0, "--rate-hz", help="Measurement rate, Hz."),
    lat_deg: float = typer.Option(None, "--lat", "--lat-deg", help="Site latitude, deg."),
    lon_deg: float = typer.Option(None, "--lon", "--lon-deg", help="Site longitude, deg."),
    alt_m: float = typer.Option(None, "--alt", "--alt-m", help="Height above the ellipsoid, m."),
    date: str = typer.Option(None, "--date", help="Take-off: YYYY-MM-DD, an ISO 8601 UTC time (2026-05-15T07:30) or a decimal year."),
    field_model: str = typer.Option("auto", "--field-model", help="wmm2025 | igrf14 | auto."),
    heading_sigma_deg: float = typer.Option(20.0, "--heading-sigma-deg",
                                            help="Prior σ of the heading, deg."),
    induced_sigma: float = typer.Option(0.1, "--induced-sigma",
                                        help="Prior σ of the induced coefficients a…k."),
    permanent_sigma_nt: float = typer.Option(5000.0, "--permanent-sigma-nt",
                                             help="Prior σ of the permanent field P, Q, R, nT."),
    as_json: bool = typer.Option(False, "--json", help="Print the advice as JSON."),
) -> None:
    """Predicted heading PCRB and coefficient observability per segment; what to fly first."""
    import datetime as dt
    import json

    from magheading.analysis.advisor import (
        AdvisorConfig,
        AdvisorError,
        Site,
        advise,
        list_plans,
    )
    from magheading.estimation.ekf import FilterConfig

    start = None
    if date is not None:
        try:
            start = dt.datetime.fromisoformat(date.replace("Z", "+00:00"))
        except ValueError:
            start = dt.datetime.combine(_parse_date(date), dt.time())
        start = start.replace(tzinfo=dt.UTC) if start.tzinfo is None else start.astimezone(dt.UTC)
    try:
        fcfg = FilterConfig(heading_sigma0_deg=heading_sigma_deg, induced_sigma0=induced_sigma,
                            permanent_sigma0_nT=permanent_sigma_nt)
        cfg = AdvisorConfig(target_deg=target_deg, rate_hz=rate_hz, filter_config=fcfg)
        site = Site(lat_deg, lon_deg, alt_m, start, field_model)
        names = list(plans) if plans else [n for n, _ in list_plans()]
        advice = advise(names, site, cfg)
    except (AdvisorError, ValueError) as exc:
        _fail(str(exc))
        return
    if as_json:
        typer.echo(json.dumps(advice.to_dict(), indent=1, ensure_ascii=False))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"heading PCRB per segment (target {target_deg:g}°, {rate_hz:g} Hz)")
    for col in ("plan", "seg", "type", "end s", "heading σ°", "still unobservable (≥ ½ prior σ)",
                "weak directions"):
        table.add_column(col, overflow="fold")
    for c in advice.candidates:
        for s in c.segments:
            table.add_row(c.name, str(s.index), s.kind, f"{s.end_time_s:.0f}",
                          f"{s.heading_sigma_deg:.3g}", " ".join(s.unobservable) or "—",
                          "; ".join(s.weak_directions) or "—")
        table.add_section()
    summary = Table(title="candidates side by side")
    for col in ("plan", "duration s", "best heading σ°", f"time to {target_deg:g}° s",
                "stops improving at s"):
        summary.add_column(col)
    for c in advice.candidates:
        summary.add_row(c.name, f"{c.duration_s:.0f}", f"{c.best_heading_sigma_deg:.3g}",
                        "—" if c.target_time_s is None else f"{c.target_time_s:.0f}",
                        f"{c.plateau_time_s:.0f}")
    con = Console()
    con.print(table)
    con.print(summary)
    con.print(advice.recommendation.sentence(target_deg))


# ---------------------------------------------------------------- calibrate (issue 6: post-flight)
def _calibrate_with_progress(ctx: Any, record: Any, opts: Any, bar: Any, output: str) -> Any:
    """``calibrate(record, opts)`` with its smoother's progress on ``bar``; Ctrl-C says so."""
    from magheading.calibrate import calibrate
    from magheading.progress import reporting

    bar.counting(f"identifying ({opts.method.value}, {len(record)} rows)")
    with interruptible(bar, lambda: f"nothing was written ({output}); rerun: "
                       f"{command_line(ctx)}"), reporting(bar):
        cal = calibrate(record, opts)
    bar.close()
    return cal


def _calibrate_plots(plot_dir: Any, record: Any, cal: Any, opts: Any, output: str,
                     bar: Any) -> list[str]:
    """``calibrate --plot DIR``: the figures of a calibration (also of a refused one)."""
    if plot_dir is None:
        return []
    from pathlib import Path

    from magheading.analysis.flight_plots import calibration_figures, calibration_trace

    bar.stage(f"drawing the figures into {plot_dir}")
    names = write_plots(calibration_figures(cal, calibration_trace(record, cal, opts)),
                        plot_dir, Path(output).stem + "_")
    bar.stage("figures: " + ", ".join(names))
    return names


@app.command("calibrate")
def calibrate_command(
    ctx: typer.Context,
    log: str = typer.Argument(..., help="Flight log in any supported format (raw magnetometer)."),
    export: str = typer.Option(..., "--export", help="ardupilot | px4 | json."),
    output: str = typer.Option(..., "-o", "--output", help="File to write."),
    method: str = typer.Option("smoother", "--method", help="smoother (RTS) | batch."),
    date: str = typer.Option(None, "--date", help=DATE_HELP + ", when the log has none."),
    lat: float = typer.Option(None, "--lat", help="Latitude, deg, when the log has none."),
    lon: float = typer.Option(None, "--lon", help="Longitude, deg, when the log has none."),
    alt: float = typer.Option(None, "--alt", "--alt-m", help="Height above the ellipsoid, m."),
    axis_map: str = typer.Option(None, "--axis-map", help="Sensor-to-body axis map."),
    column_map: str = typer.Option(None, "--column-map", help="TOML column map for a CSV."),
    compass_index: int = typer.Option(None, "--compass-index", help="ArduPilot compass 1-3 (default: the log's compass, else 1)."),
    mag_index: int = typer.Option(None, "--mag-index", help="PX4 CAL_MAGn index 0-3 (default: the log's primary magnetometer's slot, else 0)."),
    orientation: int = typer.Option(None, "--orientation", help="Orientation in effect when the log was recorded: ArduPilot COMPASS_ORIENTn (AHRS_ORIENTATION for an internal compass) or PX4 CAL_MAGn_ROT; the custom rotation is composed with it."),
    internal: bool = typer.Option(False, "--internal-compass", help="ArduPilot: the compass is internal (the export then forces it external so that its custom rotation applies)."),
    rotation: str = typer.Option(None, "--rotation", help="custom (ArduPilot default: exact, custom sensor rotation) | fit (PX4 default: symmetric matrix fitted for heading over the flight) | polar (rotation dropped)."),
    custom_slot: int = typer.Option(1, "--custom-rotation", help="ArduPilot custom rotation 1 or 2 (CUST_ROTn)."),
    min_information: float = typer.Option(100.0, "--min-information", help="Smallest information (x prior) accepted in every direction."),
    max_residual_nT: float = typer.Option(None, "--max-residual-nT", help="Largest accepted rms of |compensated field| - fitted modulus, nT (default max(250, 5 x the noise measured on the log); the limit against the field model is this + 900 nT)."),
    force: bool = typer.Option(False, "--force", help="Export even when the flight is not informative enough or the residual is implausible (exit 3)."),
    plot: str = typer.Option(None, "--plot", help="Write PNG figures to this directory (heading with the calibration ±2σ, field residual, coefficients ±2σ, deviation curve); also for a refused calibration."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help=QUIET_HELP),
) -> None:
    """Compass calibration (A, p) from a flight, exported for ArduPilot, PX4 or as JSON."""

    from magheading.calibrate import (
        CalibrationMethod,
        CalibrationOptions,
        CalibrationRefused,
        ExportFormat,
        ExportOptions,
        ExportRefused,
        autopilot_export,
        export_calibration,
        export_slot,
    )
    from magheading.calibration_export import (
        ParamFormat,
        RotationHandling,
        write_param_file,
    )
    from magheading.estimation.inputs import SiteOverride
    from magheading.io import read_log
    from magheading.record import RecordError

    fmt = _choice(export, ExportFormat, "--export")
    meth = _choice(method, CalibrationMethod, "--method")
    rot = None if rotation is None else _choice(rotation, RotationHandling, "--rotation")
    when = _parse_date(date) if date else None
    bar = progress_line(ctx, "calibrate", quiet, unit="steps")
    plot_dir = check_plot_dir(plot)
    try:
        bar.stage(f"reading {log}")
        record = read_log(log, column_map=column_map)
        _require_site(record, lat, lon, when, log)
        opts = CalibrationOptions(method=meth, site=SiteOverride(lat, lon, alt, when),
                                  axis_map=axis_map, min_information=min_information,
                                  refuse=not force, max_residual_nT=max_residual_nT)
        cal = _calibrate_with_progress(ctx, record, opts, bar, output)
    except CalibrationRefused as exc:
        _calibrate_plots(plot_dir, record, exc.calibration, opts, output, bar)
        _calibrate_input_lines(exc.calibration, err=True)
        _fail(f"calibration refused ({exc.kind}, nothing written): {exc}", code=EXIT_REFUSED)
        return
    except (RecordError, ValueError, KeyError, OSError) as exc:
        _fail(str(exc))
        return
    exp = None
    try:
        xopt = ExportOptions(compass_index=export_slot(cal, ExportFormat.ARDUPILOT, compass_index),
                             mag_index=export_slot(cal, ExportFormat.PX4, mag_index), rotation=rot,
                             orientation=orientation, internal=internal, custom_slot=custom_slot)
        if fmt is ExportFormat.JSON:
            path = export_calibration(cal, fmt, output, options=xopt)
        else:
            exp = autopilot_export(cal, fmt, xopt)
            path = write_param_file(exp.params, output, ParamFormat.ARDUPILOT
                                    if fmt is ExportFormat.ARDUPILOT else ParamFormat.QGC)
    except ExportRefused as exc:
        _fail(f"export refused (nothing written): {exc}", code=EXIT_REFUSED)
        return
    except (ValueError, OSError) as exc:
        _fail(str(exc))
        return
    _calibrate_plots(plot_dir, record, cal, opts, output, bar)
    if not cal.reliable:
        typer.echo(f"warning: {path} written with --force although the calibration is "
                   + ("implausible" if cal.implausible else "not observable")
                   + f"; exit code {EXIT_UNRELIABLE}", err=True)
    if is_quiet(ctx, quiet):
        if not cal.reliable:
            raise typer.Exit(EXIT_UNRELIABLE)
        return
    _calibrate_summary(log, path, fmt, meth, cal)
    typer.echo(f"  predicted level-flight heading sigma: {cal.heading_sigma_deg:.3f} deg")
    typer.echo(f"  smallest information (x prior): {cal.eigenvalues[0]:.3g}"
               + ("" if cal.observable else "  NOT OBSERVABLE (exported with --force)"))
    for w in cal.weak:
        typer.echo(f"  weak: {w}")
    if exp is None:
        typer.echo(f"  rotational part of the correction: {cal.rotation_angle_deg:.3f} deg "
                   "(see exports in the JSON for what each autopilot keeps)")
        _calibrate_exit(cal)
    kept = ("carried by the custom rotation" if exp.rotation is RotationHandling.CUSTOM_ROTATION
            else "not carried")
    typer.echo(f"  rotational part of the correction: {exp.rotation_angle_deg:.3f} deg, {kept} "
               f"({exp.rotation.value})")
    if exp.custom_euler_deg is not None:
        r_, p_, y_ = exp.custom_euler_deg
        typer.echo(f"  custom rotation roll {r_:+.3f} pitch {p_:+.3f} yaw {y_:+.3f} deg")
    for label, chk in (("this flight", exp.check), ("level flight, all headings", exp.level_check),
                       ("±30° bank, all headings", exp.turn_check)):
        if chk is not None:
            h = chk.heading
            typer.echo(f"  {fmt.value} chain vs full model, {label}: heading error std "
                       f"{h.std_deg:.3f} deg, max {h.max_abs_deg:.3f} deg (mean {h.mean_deg:+.3f})")
    for v in exp.limits:
        typer.echo(f"  limit: {v.sentence()}")
    for n in exp.notes:
        typer.echo(f"  note: {n}")
    _calibrate_exit(cal)


def _calibrate_summary(log: str, path: Any, fmt: Any, meth: Any, cal: Any) -> None:
    """The first lines of ``calibrate``'s summary: what was read, the residuals and limits."""
    typer.echo(f"{log} -> {path} ({fmt.value}, method {meth.value}, {cal.n_samples} samples)")
    mi = cal.mag_input
    _calibrate_input_lines(cal)
    if mi is not None and not mi.exportable and fmt.value == "json":
        typer.echo("  autopilot parameters: none (on-board calibration unknown); the JSON's "
                   "coefficients describe the logged field, for estimate --calibration")
    typer.echo(f"  residual rms of |compensated field| vs fitted modulus: "
               f"{cal.fit_residual_rms_nT:.1f} nT (limit {cal.max_residual_nT:.0f} nT; "
               f"magnetometer noise {cal.noise_nT:.1f} nT)")
    typer.echo(f"  residual rms of |compensated field| vs model: {cal.residual_rms_nT:.1f} nT "
               f"(limit {cal.max_model_residual_nT:.0f} nT)")
    for w in cal.implausible:
        typer.echo(f"  IMPLAUSIBLE (exported with --force): {w}")


def _calibrate_input_lines(cal: Any, err: bool = False) -> None:
    """Which magnetometer the log gave and whether it was raw or calibrated on board."""
    mi = cal.mag_input
    typer.echo("  input: " + (mi.describe() if mi is not None
                              else "magnetometer taken as raw (no on-board calibration known)"),
               err=err)
    for n in () if mi is None else mi.notes:
        typer.echo(f"  input note: {n}", err=err)


def _calibrate_exit(cal: Any) -> NoReturn:
    """End ``calibrate``: 0 for a reliable calibration, :data:`EXIT_UNRELIABLE` otherwise."""
    raise typer.Exit(0 if cal.reliable else EXIT_UNRELIABLE)


@app.command("compare")
def compare_command(
    first: str = typer.Argument(..., help="Earlier calibration (calibrate --export json)."),
    second: str = typer.Argument(..., help="Later calibration (calibrate --export json)."),
    field_nT: float = typer.Option(50000.0, "--field-nT", help="Earth field for the heading effect, nT."),
    inclination_deg: float = typer.Option(65.0, "--inclination-deg", help="Inclination for the heading effect, deg."),
    as_json: bool = typer.Option(False, "--json", help="Print the comparison as JSON."),
) -> None:
    """Coefficient changes between two calibrations with σ, significance and heading effect."""
    import json

    from .calibration_compare import NAMES, compare_calibrations, load_calibration

    try:
        x1, c1 = load_calibration(first)
        x2, c2 = load_calibration(second)
        cmp = compare_calibrations(x1, c1, x2, c2, total_nT=field_nT,
                                   inclination_deg=inclination_deg)
    except ValueError as exc:
        _fail(str(exc))
    if as_json:
        typer.echo(json.dumps(cmp.to_dict(), indent=1))
        return
    typer.echo(f"{second} vs {first}")
    typer.echo(f"{'coef':<6} {'change':>12} {'σ':>10} {'z':>7}")
    for n, d, s, g in zip(NAMES, cmp.delta, cmp.sigma, cmp.significant, strict=True):
        typer.echo(f"{n:<6} {d:12.5g} {s:10.3g} {d / s:7.2f}" + ("  significant" if g else ""))
    typer.echo(f"joint χ² {cmp.chi2:.3g} (12 dof), p {cmp.p_value:.3g}: "
               + ("SIGNIFICANT change" if cmp.significant_overall else "no significant change"))
    typer.echo(f"level-flight heading effect of flying on the first with the second's field "
               f"(F {field_nT:.0f} nT, I {inclination_deg:g}°): rms {cmp.heading_rms_deg:.3f}°, "
               f"max {cmp.heading_max_deg:.3f}°")


from .cli_card import register as _register_card; _register_card(app)  # noqa: E402, E702, I001
from .cli_live import register as _register_live; _register_live(app)  # noqa: E402, E702, I001
