"""What the long commands share: ``--quiet``, the progress line, Ctrl-C, ``--plot DIR``.

* ``--quiet`` (``magheading --quiet CMD`` or ``CMD --quiet``, the same meaning everywhere):
  no progress and no human summary; errors and warnings still go to stderr.
* Progress: :class:`magheading.progress.ProgressLine` on stderr (a refreshing line in a
  terminal, one line every 5 % otherwise).
* Ctrl-C: :func:`interruptible` ends the command with :data:`EXIT_INTERRUPTED` (130) after a
  message on stderr saying what was saved and the command that resumes (or reruns) it.
* ``--plot DIR``: :func:`check_plot_dir` before the work (matplotlib present, the directory
  usable), :func:`write_plots` after it.
"""

from __future__ import annotations

import shlex
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

import typer

from .progress import ProgressLine

__all__ = [
    "EXIT_INTERRUPTED",
    "QUIET_HELP",
    "PLOT_HELP",
    "check_plot_dir",
    "command_line",
    "interruptible",
    "is_quiet",
    "progress_line",
    "write_plots",
]

#: Exit code of a command stopped by Ctrl-C (128 + SIGINT, as a shell reports it).
EXIT_INTERRUPTED = 130

QUIET_HELP = "No progress and no summary (errors and warnings are still printed)."
PLOT_HELP = "Write PNG figures to this directory (heading ±2σ, NIS and gating, coefficients ±2σ, deviation curve)."


def _fail(message: str, code: int = 2) -> NoReturn:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def is_quiet(ctx: typer.Context | None, local: bool = False) -> bool:
    """``--quiet`` given to the command or to ``magheading`` itself."""
    if local:
        return True
    c: Any = ctx
    while c is not None:
        obj = c.obj
        if isinstance(obj, dict) and obj.get("quiet"):
            return True
        c = c.parent
    return False


FILTER_OPTION_HELP = ("KEY=VALUE: set a FilterConfig field for every run (repeatable; VALUE "
                      "as JSON, e.g. lag_response_share=0.75 or adaptive_noise=false).")


def filter_option_values(pairs: list[str] | tuple[str, ...] | None) -> dict[str, Any]:
    """The ``KEY=VALUE`` pairs of ``--filter-option`` as FilterConfig field values (VALUE as
    JSON, a list as a tuple; a bare word as a string).

    Raises
    ------
    ValueError
        A pair without ``=`` or an unknown field (or ``kind``: the command's ``--filter``
        sets it).
    """
    import dataclasses
    import json

    from .estimation.config import FilterConfig

    defaults = {f.name: f.default for f in dataclasses.fields(FilterConfig)}
    types = {f.name: str(f.type) for f in dataclasses.fields(FilterConfig)}
    fields = set(defaults) - {"kind"}
    kw: dict[str, Any] = {}
    for pair in pairs or ():
        key, sep, raw = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--filter-option {pair!r}: expected KEY=VALUE")
        if key not in fields:
            raise ValueError(f"--filter-option: {key!r} is not a FilterConfig field (have "
                             f"{', '.join(sorted(fields))})")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw.strip()
        d = defaults[key]
        if types[key] in ("bool", "bool | None") and not (
                isinstance(value, bool) or (value is None and d is None)):
            raise ValueError(f"--filter-option {key}: expected true or false"
                             f"{' or null' if d is None else ''}, got {raw!r}")
        if (isinstance(d, (int, float)) and not isinstance(d, bool)
                and not (isinstance(value, (int, float)) and not isinstance(value, bool))):
            raise ValueError(f"--filter-option {key}: expected a number, got {raw!r}")
        kw[key] = tuple(value) if isinstance(value, list) else value
    return kw


def filter_config_from_options(pairs: list[str] | tuple[str, ...] | None) -> Any:
    """``FilterConfig()`` with ``KEY=VALUE`` overrides (``--filter-option``); None without any.

    Raises
    ------
    ValueError
        As :func:`filter_option_values`, or a value the configuration refuses.
    """
    if not pairs:
        return None
    from .estimation.config import FilterConfig

    try:
        return FilterConfig(**filter_option_values(pairs))
    except TypeError as exc:
        raise ValueError(f"--filter-option: {exc}") from None


def progress_line(ctx: typer.Context | None, label: str, quiet: bool = False,
                  unit: str = "") -> ProgressLine:
    """The progress line of a command on stderr (silent with ``--quiet``)."""
    return ProgressLine(label, quiet=is_quiet(ctx, quiet), unit=unit)


def _option_text(param: Any, value: Any) -> list[str]:
    name = next((o for o in param.opts if o.startswith("--")), param.opts[0])
    if getattr(param, "is_flag", False):
        if value == param.default:
            return []
        if value:
            return [name]
        off = next((o for o in getattr(param, "secondary_opts", ()) if o.startswith("--")), None)
        return [off] if off else []
    if value is None or value == param.default:
        return []
    if getattr(param, "multiple", False) or isinstance(value, list | tuple):
        if not value:
            return []
        out: list[str] = []
        for v in value:
            out += [name, str(v)]
        return out
    return [name, str(value)]


def command_line(ctx: typer.Context, drop: tuple[str, ...] = (), add: tuple[str, ...] = ()
                 ) -> str:
    """The command being run, rebuilt from its parsed parameters (for a resume hint).

    Options at their default are left out; ``drop`` names parameters to leave out, ``add``
    appends words.
    """
    names: list[str] = []
    c: Any = ctx
    while c is not None:
        names.append(c.info_name or "")
        c = c.parent
    words = ["magheading", *reversed(names[:-1])]
    args: list[str] = []
    opts: list[str] = []
    for param in ctx.command.params:
        if param.name in drop or param.name in ("quiet",):
            continue
        value = ctx.params.get(param.name)
        if param.param_type_name == "argument":
            if isinstance(value, list | tuple):
                args += [str(v) for v in value]
            elif value is not None:
                args.append(str(value))
        elif param.param_type_name == "option" and not getattr(param, "hidden", False):
            opts += _option_text(param, value)
    return shlex.join([*words, *args, *opts, *add])


@contextmanager
def interruptible(bar: ProgressLine | None, saved: Callable[[], str]) -> Iterator[None]:
    """On Ctrl-C: end the progress line, print ``interrupted: <saved()>`` and exit 130."""
    try:
        yield
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        try:
            what = saved()
        except Exception as exc:  # noqa: BLE001 - the message must not hide the interrupt
            what = f"(could not tell what was saved: {exc})"
        typer.echo(f"interrupted: {what}", err=True)
        raise typer.Exit(EXIT_INTERRUPTED) from None


def check_plot_dir(plot: str | None) -> Path | None:
    """``--plot DIR`` checked before the work: matplotlib importable, DIR a directory."""
    if not plot:
        return None
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        _fail("--plot needs matplotlib: pip install 'magheading[plots]'")
    d = Path(plot)
    if d.exists() and not d.is_dir():
        _fail(f"--plot {plot}: exists and is not a directory")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _fail(f"--plot {plot}: {exc}")
    return d


def write_plots(figures: dict[str, Any], directory: Path, prefix: str) -> list[str]:
    """Save the figures as PNG (``DIR/<prefix><name>.png``); returns the file names."""
    from .analysis.flight_plots import write_figures

    try:
        return [str(p) for p in write_figures(figures, directory, prefix)]
    except OSError as exc:
        _fail(f"--plot {directory}: {exc}")
