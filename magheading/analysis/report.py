"""One self-contained HTML report of a Monte Carlo campaign.

Figures are embedded as base64 PNG (``<img src="data:image/png;base64,…">``), so the file needs
nothing else to render: no scripts, no external style sheets, no network.  Sections: campaign
(scenario, seed, filter, runs), per-state statistics after convergence, consistency (final
full-covariance NEES, NIS, whiteness), figures, the scenario document and package versions.
Every figure is an ``<img>`` with ``class="figure"`` and an ``id`` ``fig-<name>`` (the rendering
test checks they all load).
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

__all__ = ["render_report", "write_report"]

_CSS = """
body{font-family:sans-serif;margin:2em auto;max-width:60em;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;margin-top:1.6em}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}
td,th{border:1px solid #ccc;padding:.2em .5em;text-align:right}
th{background:#f0f0f0}td.l,th.l{text-align:left}
.bad{color:#b00000;font-weight:bold}.ok{color:#006000}
img.figure{max-width:100%;display:block;margin:.8em 0}
pre{background:#f6f6f6;padding:.6em;overflow-x:auto;font-size:.8em}
"""


def _esc(v: Any) -> str:
    return html.escape(str(v))


def _fmt(v: float, unit: str) -> str:
    if not np.isfinite(v):
        return "–"
    if unit == "rad":
        return f"{np.degrees(v):.4g}°"
    return f"{v:.4g}" + (f" {unit}" if unit not in ("", "1") else "")


def _table(header: list[str], rows: list[list[str]], left: int = 1) -> str:
    th = "".join(f'<th class="{"l" if i < left else ""}">{_esc(h)}</th>'
                 for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(f'<td class="{"l" if i < left else ""}">{c}</td>'
                                    for i, c in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _inside(flag: bool) -> str:
    return '<span class="ok">yes</span>' if flag else '<span class="bad">no</span>'


def render_report(ds: xr.Dataset, *, after_s: float | None = None,
                  progress: Callable[[int, int], None] | None = None) -> str:
    """HTML text of the report of a campaign dataset.

    Parameters
    ----------
    ds : xarray.Dataset
        Campaign dataset (:func:`~.montecarlo.load_results`).
    after_s : float, optional
        Start of the 'after convergence' window (default: end of the start window).
    progress : callable(done, total), optional
        Called after each figure.

    Returns
    -------
    str
    """
    from . import consistency as C
    from . import plots

    s = C.window_summary(ds, after_s=after_s)
    units = {str(a): str(b) for a, b in zip(ds["state"].values, ds["unit"].values, strict=True)} \
        if "unit" in ds.coords else {}
    a = ds.attrs
    parts: list[str] = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
                        f"<title>{_esc(a.get('title', 'magheading campaign'))}</title>"
                        f"<style>{_CSS}</style></head><body>"]
    parts.append(f"<h1>{_esc(a.get('title', 'magheading Monte Carlo campaign'))}</h1>")
    info = [["scenario", _esc(a.get("scenario", "?"))],
            ["description", _esc(a.get("scenario_description", ""))],
            ["filter", _esc(a.get("filter", "?"))],
            ["runs", _esc(ds.sizes["run"])],
            ["master seed", _esc(a.get("seed", "?"))],
            ["minutes", _esc(a.get("minutes", "?"))],
            ["samples per run", _esc(a.get("samples_per_run", "?"))],
            ["stored every", f"{_esc(a.get('store_every_s', '?'))} s"],
            ["created (UTC)", _esc(a.get("created_utc", "?"))]]
    parts.append("<h2 id='campaign'>Campaign</h2>" + _table(["item", "value"], info, left=2))

    lo, hi = s["nees_band"]
    parts.append(f"<h2 id='statistics'>Statistics after convergence (t ≥ {s['after_s']:.0f} s)"
                 "</h2>")
    parts.append(f"<p>Mean NEES per state over runs and time; 95 % band of χ²(N)/N for N = "
                 f"{s['runs']} runs: [{lo:.3f}, {hi:.3f}] (conservative for a time average). "
                 f"A consistent filter has 95.45 % of errors inside 2σ.</p>")
    has_pcrb = "pcrb" in ds
    rows = []
    w = ds.sel(time=ds["time"] >= s["after_s"])
    pooled = C.pooled_pcrb(w) if has_pcrb else None
    for st, d in s["states"].items():
        u = units.get(st, "")
        row = [_esc(st), _fmt(d["rmse"], u), _fmt(d["bias"], u), _fmt(d["mean_sigma"], u)]
        if pooled is not None:
            pc = float(np.sqrt((pooled.sel(state=st) ** 2).mean()))
            row += [_fmt(pc, u), f"{d['rmse'] / pc:.3g}" if pc > 0 else "–"]
        row += [f"{d['nees']:.3g}", _inside(d["nees_inside_band"]),
                f"{100 * d['share_inside_2sigma']:.1f} %"]
        rows.append(row)
    header = ["state", "RMSE", "bias", "mean σ"] + (["PCRB", "RMSE/PCRB"] if has_pcrb else []) \
        + ["NEES", "in band", "inside 2σ"]
    parts.append(_table(header, rows))
    if has_pcrb:
        chk = s.get("pcrb_check", {})
        warns = [v["warning"] for k, v in chk.items() if isinstance(v, dict) and v["warning"]]
        note = ("PCRB pooled over runs (root mean square over runs and time), along each run's "
                "own truth.")
        parts.append(f"<p>{_esc(note)}</p>")
        for knows in chk.get("bound_knows", []):
            parts.append(f"<p class='note' id='pcrb-knows'>{_esc(knows[0].upper() + knows[1:])}."
                         "</p>")
        for wtxt in warns:
            parts.append(f"<p class='warning' id='pcrb-warning'><b>Warning:</b> {_esc(wtxt)}</p>")

    cons = []
    if "final_nees" in s:
        f = s["final_nees"]
        cons.append(["15-state NEES at the last sample (full covariance)", f"{f['nees']:.3g}",
                     f"[{f['lo']:.3g}, {f['hi']:.3g}]", _inside(f["lo"] <= f["nees"] <= f["hi"])])
    n = s["nis"]
    cons.append(["mean NIS after convergence (3 dof)", f"{n['mean']:.3g}",
                 f"[{n['lo']:.3g}, {n['hi']:.3g}]", _inside(n["lo"] <= n["mean"] <= n["hi"])])
    for lag, (ac, half) in s.get("whiteness", {}).items():
        cons.append([f"NIS autocorrelation, lag {lag}", f"{ac:.3g}", f"±{half:.3g}",
                     _inside(abs(ac) <= half)])
    if "gated_samples" in ds:
        g = ds["gated_samples"].values
        total = int(a.get("samples_per_run", 0)) * ds.sizes["run"]
        share = f"{100 * g.sum() / total:.2f} %" if total else "–"
        cons.append(["gated samples (all runs)", _esc(int(g.sum())), share, ""])
    parts.append("<h2 id='consistency'>Consistency</h2>"
                 + _table(["quantity", "value", "95 % band", "inside"], cons))

    parts.append("<h2 id='figures'>Figures</h2>")
    figs = plots.all_figures(ds)
    for i, (name, fig) in enumerate(figs.items()):
        b64 = base64.b64encode(plots.figure_png(fig)).decode("ascii")
        parts.append(f"<img class='figure' id='fig-{_esc(name)}' alt='{_esc(name)}' "
                     f"src='data:image/png;base64,{b64}'>")
        if progress is not None:
            progress(i + 1, len(figs))

    parts.append("<h2 id='scenario'>Scenario</h2>")
    scn = a.get("scenario_json")
    if scn:
        try:
            scn = json.dumps(json.loads(scn), indent=1)
        except ValueError:
            pass
        parts.append(f"<pre>{_esc(scn)}</pre>")
    cfg = a.get("filter_config")
    if cfg:
        parts.append("<h2 id='filter'>Filter configuration</h2>"
                     f"<pre>{_esc(json.dumps(json.loads(cfg), indent=1))}</pre>")
    vers = json.loads(a.get("versions", "{}") or "{}")
    parts.append("<h2 id='versions'>Versions</h2>"
                 + _table(["package", "version"], [[_esc(k), _esc(v)] for k, v in vers.items()],
                          left=2))
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(results: str | Path | xr.Dataset, output: str | Path, *,
                 after_s: float | None = None,
                 progress: Callable[[int, int], None] | None = None) -> Path:
    """Write the HTML report of a campaign (dataset or its netCDF file) to ``output``."""
    from .montecarlo import load_results

    ds = results if isinstance(results, xr.Dataset) else load_results(results)
    out = Path(output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_report(ds, after_s=after_s, progress=progress), encoding="utf-8")
    return out
