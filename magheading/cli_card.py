"""Commands ``card`` and ``swing``: the maintenance deviation card and the ground swing fit.

Registered on the main application by :func:`register` (one line at the end of ``cli.py``).
Conventions: heights in metres (``--alt``), dates ``--date YYYY-MM-DD``, positions in degrees,
case-insensitive choices, the output format from the extension (``.html``, ``.pdf``,
``.json``), errors exit 2 with a one-line message.  Sign convention of every output:
deviation = magnetic heading − compass heading (east positive).
"""

from __future__ import annotations

import datetime as _dt
import json
from pathlib import Path
from typing import Any, NoReturn

import typer

__all__ = ["register", "card_command", "swing_command"]

_TABLE_SUFFIXES = (".csv", ".parquet", ".pq")


def _fail(message: str, code: int = 2) -> NoReturn:
    """One-line error on stderr, exit ``code``."""
    typer.echo("error: " + " ".join(str(message).split()), err=True)
    raise typer.Exit(code)


def _parse_date(date: str | None) -> _dt.date | None:
    if date is None:
        return None
    try:
        return _dt.date.fromisoformat(date)
    except ValueError:
        _fail(f"--date {date!r} is not YYYY-MM-DD")


def _field_model(name: str) -> str:
    from .field.main import FieldModel

    key = name.strip().lower()
    if key not in {m.value for m in FieldModel}:
        _fail(f"--field-model {name!r}: choose one of {', '.join(m.value for m in FieldModel)}")
    return key


def _read_log(path: str) -> Any:
    """A flight record: canonical file or any format the readers know."""
    from .io import read_log
    from .record import RecordError, read_record

    p = Path(path)
    if p.suffix.lower() in (".csv", ".parquet", ".pq", ".nc"):
        try:
            return read_record(p)
        except RecordError:
            if p.suffix.lower() != ".csv":
                raise
    return read_log(p)


def _is_estimate_table(path: Path) -> bool:
    import pandas as pd

    if path.suffix.lower() == ".csv":
        cols = pd.read_csv(path, nrows=0, comment="#").columns
    else:
        cols = pd.read_parquet(path).columns
    return {"a", "P_nT", "a_sigma"} <= set(cols)


def _log_event_times(record: Any) -> tuple[float, ...]:
    for key in ("event_times_s", "change_event_times_s"):
        v = record.meta.get(key)
        if v:
            return tuple(float(t) for t in v)
    return ()


def card_command(
    source: str = typer.Argument(..., metavar="EST.csv|CAL.json|LOG",
                                 help="Estimate table (.csv/.parquet: coefficient sigmas only), "
                                      "calibrate JSON (full covariance) or a flight log "
                                      "(estimated here: full covariance)."),
    output: str = typer.Option(..., "-o", "--output", help="card.html, card.pdf or card.json."),
    lat: float = typer.Option(None, "--lat", help="Site latitude, deg."),
    lon: float = typer.Option(None, "--lon", help="Site longitude, deg east."),
    alt: float = typer.Option(None, "--alt", help="Site height above the ellipsoid, m."),
    date: str = typer.Option(None, "--date", help="Date YYYY-MM-DD (field model, drift calendar)."),
    field_model: str = typer.Option("auto", "--field-model", help="wmm2025 | igrf14 | auto."),
    log: str = typer.Option(None, "--log", help="Flight log giving the site, date and event times."),
    aircraft: str = typer.Option("", "--aircraft", help="Aircraft identification for the card."),
    conditions: str = typer.Option("", "--conditions", help="e.g. 'radios on, generators on'."),
    compare_swing: str = typer.Option(None, "--compare-swing", help="Ground swing CSV (heading_mag_deg, compass_deg) to overlay and compare."),
    swing_sigma_deg: float = typer.Option(None, "--swing-sigma-deg", help="σ of one swing reading, deg (default: the swing fit's residual σ)."),
    previous: str = typer.Option(None, "--previous", help="Earlier card.json: coefficient and curve drift."),
    drift_limit_deg: float = typer.Option(2.0, "--drift-limit-deg", help="Change of deviation that warrants a new swing, deg."),
    swing_interval_months: float = typer.Option(12.0, "--swing-interval-months", help="Calendar interval of swings, months."),
    events: str = typer.Option(None, "--events", help="EST.events.json with carrier-field steps (default: the one beside EST.csv)."),
    event_time: list[float] = typer.Option(None, "--event-time", help="Known load switching time, s (repeatable): the switching filter runs on the log."),  # noqa: B008
    horizontal_limit_nT: float = typer.Option(500.0, "--horizontal-limit-nT", help="Interference limit, horizontal step, nT (5 mG)."),
    vertical_limit_nT: float = typer.Option(800.0, "--vertical-limit-nT", help="Interference limit, vertical step, nT (8 mG)."),
) -> None:
    """Deviation card of the uncompensated fluxgate channel, its limits and correction card.

    Deviation = magnetic heading − compass heading (east positive), on every heading in level
    flight, exact from the identified coefficients, with its ±2σ band; A–E; FOR/STEER cards at
    30° and 45°; 14 CFR 25.1327 / 25.1547 / 23.1547 checks; optional swing comparison,
    interference of switched loads and drift against an earlier card.
    """
    from .analysis import card as C
    from .analysis.card_render import output_format, write_card
    from .estimation.inputs import SiteOverride
    from .estimation.switching import events_path
    from .record import RecordError

    when = _parse_date(date)
    model = _field_model(field_model)
    if (lat is None) != (lon is None):
        _fail("give both --lat and --lon (or neither)")
    try:
        output_format(output)
        src = Path(source)
        if not src.exists():
            raise C.CardError(f"{source}: file not found")
        record = _read_log(log) if log else None
        override = SiteOverride(lat, lon, alt, when)
        steps: tuple[Any, ...] = ()
        times = tuple(event_time or ())
        suffix = src.suffix.lower()
        input_is_log = suffix != ".json" and not (suffix in _TABLE_SUFFIXES
                                                  and _is_estimate_table(src))
        if input_is_log:
            flight = _read_log(source)
            record = record or flight  # --log, when given, names the site
            times = times or _log_event_times(flight)
            carrier, steps = C.identify(flight, times, site=override, field_model=model)
        else:
            carrier = C.load_carrier(src)
        # site
        if lat is not None:
            d = when or (C.record_date(record) if record is not None else None)
            if d is None:
                raise C.CardError("--lat/--lon need --date YYYY-MM-DD (or --log with a date)")
            site = C.site_from_field_model(lat, lon, alt if alt is not None else 0.0, d, model)
        elif record is not None:
            site = C.site_from_record(record, date=when, alt_m=alt, model=model)
        elif carrier.inclination_rad is not None:
            site = C.site_from_carrier(carrier, when)
        else:
            raise C.CardError(f"{source} carries no site: give --lat --lon --alt --date "
                              "(or --log FLIGHT)")
        # interference steps
        if events:
            steps = C.read_events(events)
        elif not input_is_log:
            times = times or (_log_event_times(record) if record is not None else ())
            if times:
                if record is None:
                    raise C.CardError("--event-time needs the flight log (--log FLIGHT) to run "
                                      "the switching filter on")
                _, steps = C.identify(record, times, site=override, field_model=model)
            elif suffix in _TABLE_SUFFIXES and events_path(src).exists():
                steps = C.read_events(events_path(src))
        opts = C.CardOptions(drift_limit_deg=drift_limit_deg,
                             swing_interval_days=swing_interval_months * 365.25 / 12.0,
                             swing_reading_sigma_deg=swing_sigma_deg,
                             horizontal_step_limit_nT=horizontal_limit_nT,
                             vertical_step_limit_nT=vertical_limit_nT)
        card = C.deviation_card(
            carrier, site, opts, aircraft=aircraft, conditions=conditions,
            swing=C.read_swing(compare_swing) if compare_swing else None, steps=steps,
            previous=C.read_previous(previous) if previous else None)
        path = write_card(card, output)
    except (C.CardError, RecordError, ValueError, KeyError, OSError) as exc:
        _fail(str(exc))
    _print_summary(card, path)


def _print_summary(card: Any, path: Path) -> None:
    from .analysis.card import SIGN_CONVENTION

    t = card.terms
    typer.echo(f"card -> {path}")
    typer.echo(f"  sign convention: {SIGN_CONVENTION}")
    typer.echo(f"  coefficients: {card.carrier.source} (covariance {card.carrier.covariance_kind.value})")
    s = card.site
    typer.echo(f"  site: I {s.inclination_rad * 57.29577951308232:.3f} deg, T {s.total_nT:.0f} nT "
               f"({s.source.value}{': ' + s.model if s.model else ''})")
    typer.echo("  " + "  ".join(f"{n} {v:+.3f}±{e:.3f}" for n, v, e in
                               zip("ABCDE", t.value_deg, t.sigma_deg, strict=True)) + " deg")
    typer.echo(f"  largest deviation {float(abs(card.deviation_deg).max()):.2f} deg; after "
               f"in-flight compensation within ±{card.residual_max_deg:.3f} deg")
    for c in card.limits:
        value = f"{c.value_deg:.3g} deg" if c.unit == "deg" else f"{c.value_deg:.0f} {c.unit}"
        typer.echo(f"  {'pass' if c.passed else 'FAIL'}  {c.name} [{c.reference}]: "
                   f"{value} (limit {c.limit_deg:g})")
    if card.swing is not None:
        sw = card.swing
        typer.echo(f"  swing {sw.fit.swing.source}: chi2 {sw.chi2:.2f} on {sw.z.size} points, "
                   f"p {sw.p_value:.3g}: {'agree' if sw.agree else 'DISAGREE'}")
    if card.drift is not None:
        dr = card.drift
        typer.echo(f"  drift vs {dr.previous.source}: largest change {dr.max_change_deg:+.2f}"
                   f"±{dr.max_change_sigma_deg:.2f} deg, {dr.verdict.value}; new swing "
                   f"warranted: {'yes' if dr.swing_warranted else 'no'}")
        for r in dr.reasons:
            typer.echo(f"    {r}")
    for n in card.notes:
        typer.echo(f"  note: {n}")


def swing_command(
    swing: str = typer.Argument(..., metavar="SWING.csv", help="Ground swing: columns heading_mag_deg, compass_deg (8, 12 or 24 headings)."),
    output: str = typer.Option(None, "-o", "--output", help="Write the fit as .json."),
) -> None:
    """A–E of a ground compass swing by least squares, with standard errors and the residual.

    Deviation = magnetic heading − compass heading (east positive).
    """
    from .analysis.card import SIGN_CONVENTION, CardError, fit_swing, read_swing
    from .analysis.card_render import OutputFormat, output_format

    try:
        if output:
            output_format(output, (OutputFormat.JSON,))
        fit = fit_swing(read_swing(swing))
        if output:
            out = Path(output)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(fit.to_dict(), indent=1), encoding="utf-8")
    except (CardError, ValueError, OSError) as exc:
        _fail(str(exc))
    typer.echo(f"swing {fit.swing.source}: {fit.swing.heading_mag_deg.size} headings, "
               f"{fit.dof} degrees of freedom")
    typer.echo(f"  sign convention: {SIGN_CONVENTION}")
    for i, n in enumerate("ABCDE"):
        extra = ("" if fit.classical_deg is None
                 else f"   (8-point closed form {fit.classical_deg[i]:+.3f})")
        typer.echo(f"  {n} = {fit.value_deg[i]:+.3f} ± {fit.standard_error_deg[i]:.3f} deg{extra}")
    typer.echo(f"  residual sigma {fit.residual_sigma_deg:.3f} deg, largest "
               f"{fit.residual_max_deg:.3f} deg")
    if output:
        typer.echo(f"  -> {output}")


def register(app: typer.Typer) -> None:
    """Add the ``card`` and ``swing`` commands to ``app``."""
    app.command("card")(card_command)
    app.command("swing")(swing_command)
