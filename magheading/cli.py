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
