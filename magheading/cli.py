"""Command-line interface: thin commands over the public functions.

Each command parses options, calls one library function and prints or writes its result.
"""

from __future__ import annotations

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Magnetic heading with in-flight identification of the carrier's own field.",
)


def _fail(message: str, code: int = 2) -> None:
    """Print an error message to stderr and exit with ``code``."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


# Commands are added below, one block per area (field, maps, simulate, estimate, ...).


# ---------------------------------------------------------------- field (main geomagnetic field)
@app.command("field", context_settings={"ignore_unknown_options": True})
def field_command(
    lat_deg: float = typer.Argument(..., help="Geodetic latitude, degrees (-90 … 90)."),
    lon_deg: float = typer.Argument(..., help="Longitude, degrees east (negative west)."),
    alt_km: float = typer.Argument(..., help="Height above the WGS84 ellipsoid, KILOMETRES."),
    decimal_year: float = typer.Argument(..., help="Date as a decimal year, e.g. 2026.25."),
    model: str = typer.Option("auto", "--model", help="wmm2025 | wmmhr2025 | igrf14 | auto."),
    as_json: bool = typer.Option(False, "--json", help="Print the elements as JSON."),
) -> None:
    """Main-field elements X, Y, Z, F, H (nT), D, I (deg) at one point and date."""
    import json

    from magheading.field.main import FieldModel, FieldModelError, main_field, model_validity

    try:
        elements = main_field(lat_deg, lon_deg, alt_km * 1000.0, decimal_year, model).as_dict_deg()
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
        used = "wmm2025" if lo <= decimal_year < hi else "igrf14"
    typer.echo(
        f"model {used}  lat {lat_deg:g}°  lon {lon_deg:g}°  "
        f"h {alt_km:g} km  {decimal_year:g}"
    )
    for key, value in elements.items():
        name, unit = key.split("_")[0], units.get(key, "nT")
        typer.echo(f"  {name:>2} = {value:14.4f} {unit}")
