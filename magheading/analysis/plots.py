"""Figures of a Monte Carlo campaign (matplotlib, no pyplot state: safe in workers and tests).

Every function takes the campaign dataset of :mod:`.montecarlo` and returns a
:class:`matplotlib.figure.Figure` (rendered with the Agg canvas when saved).

* :func:`coefficient_errors` — the paper's figure: error of coefficients (default ``b`` and
  ``g``) over time for a few runs, the Monte Carlo spread (±2 RMSE over runs), the filter's own
  ±2σ (mean over runs) and, when the campaign has it, ±2 PCRB.
* :func:`heading_envelope` — heading error envelopes in degrees (same elements, plus the bias).
* :func:`consistency_panels` — heading NEES and NIS averages with their 95 % χ² bands, the share
  of errors inside 2σ, and the NIS whiteness per lag.
* :func:`trajectory_map` — the track (run 0) coloured by the crustal anomaly along it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import xarray as xr

__all__ = [
    "coefficient_errors",
    "heading_envelope",
    "consistency_panels",
    "trajectory_map",
    "all_figures",
    "figure_png",
]

_SAMPLE_RUNS = 8


def _figure(rows: int, cols: int = 1, height: float = 2.6, width: float = 8.0) -> Any:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _scale(ds: xr.Dataset, state: str) -> tuple[float, str]:
    unit = str(ds["unit"].sel(state=state).values) if "unit" in ds.coords else ""
    if unit == "rad":
        return float(np.degrees(1.0)), "deg"
    return 1.0, unit if unit and unit != "1" else ""


def _envelope(ax: Any, ds: xr.Dataset, state: str, label: str) -> None:
    from . import consistency as C

    k, unit = _scale(ds, state)
    t_min = ds["time"].values / 60.0
    err = ds["error"].sel(state=state) * k
    for r in range(min(_SAMPLE_RUNS, ds.sizes["run"])):
        ax.plot(t_min, err.isel(run=r).values, color="0.6", lw=0.6, alpha=0.8,
                label="runs" if r == 0 else None)
    rm = C.rmse(ds).sel(state=state).values * k
    ax.fill_between(t_min, -2 * rm, 2 * rm, color="tab:blue", alpha=0.18,
                    label="Monte Carlo ±2 RMSE")
    sig = ds["sigma"].sel(state=state).mean("run").values * k
    ax.plot(t_min, 2 * sig, color="tab:red", lw=1.2, ls="--", label="filter ±2σ")
    ax.plot(t_min, -2 * sig, color="tab:red", lw=1.2, ls="--")
    ax.plot(t_min, C.bias(ds).sel(state=state).values * k, color="k", lw=1.0, label="bias")
    if "pcrb" in ds:
        b = C.pooled_pcrb(ds).sel(state=state).values * k
        ax.plot(t_min, 2 * b, color="tab:green", lw=1.0, ls=":", label="±2 PCRB")
        ax.plot(t_min, -2 * b, color="tab:green", lw=1.0, ls=":")
    lim = np.nanpercentile(np.abs(np.r_[4 * rm, 4 * sig]), 90)
    if np.isfinite(lim) and lim > 0:
        ax.set_ylim(-lim, lim)
    ax.set_ylabel(f"Δ{label}" + (f" [{unit}]" if unit else ""))
    ax.grid(alpha=0.3)


def coefficient_errors(ds: xr.Dataset, states: tuple[str, ...] = ("b", "g")) -> Any:
    """The paper's figure: errors of the chosen coefficients inside their 2σ bounds.

    Parameters
    ----------
    ds : xarray.Dataset
        Campaign dataset.
    states : tuple of str
        State labels (default the induced coefficients ``b`` and ``g``).

    Returns
    -------
    matplotlib.figure.Figure
    """
    known = [str(s) for s in ds["state"].values]
    for s in states:
        if s not in known:
            raise ValueError(f"unknown state '{s}' (states: {known})")
    fig, axes = _figure(len(states))
    for ax, s in zip(axes[:, 0], states, strict=True):
        _envelope(ax, ds, s, s)
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("time [min]")
    fig.suptitle(f"Coefficient errors, {ds.sizes['run']} runs ({ds.attrs.get('filter', '?')})")
    return fig


def heading_envelope(ds: xr.Dataset) -> Any:
    """Heading error over time with its envelopes (degrees)."""
    fig, axes = _figure(1, height=3.2)
    _envelope(axes[0, 0], ds, "heading_mag", "ψ_m")
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[0, 0].set_xlabel("time [min]")
    fig.suptitle(f"Magnetic heading error, {ds.sizes['run']} runs")
    return fig


def consistency_panels(ds: xr.Dataset) -> Any:
    """Heading NEES, NIS (with 95 % bands), share inside 2σ and NIS whiteness."""
    from . import consistency as C

    fig, axes = _figure(4, height=2.3)
    t_min = ds["time"].values / 60.0
    hn = C.heading_nees(ds)
    ax = axes[0, 0]
    ax.semilogy(t_min, hn["nees"].values, lw=0.8, label="heading NEES (mean over runs)")
    ax.fill_between(t_min, hn["lo"].values, hn["hi"].values, color="tab:green", alpha=0.2,
                    label="95 % χ²(N)/N band")
    ax.set_ylabel("NEES")
    ax.legend(fontsize=7, loc="upper right")
    an = C.average_nis(ds)
    ax = axes[1, 0]
    ax.plot(t_min, an["nis"].values, lw=0.8, label="NIS (mean over runs)")
    ax.fill_between(t_min, an["lo"].values, an["hi"].values, color="tab:green", alpha=0.2,
                    label="95 % χ²(3n)/n band")
    ax.axhline(3.0, color="k", lw=0.6)
    ax.set_ylabel("NIS")
    ax.legend(fontsize=7, loc="upper right")
    sh = C.share_inside(ds)
    ax = axes[2, 0]
    ax.plot(t_min, sh.sel(state="heading_mag").values, lw=0.9, label="heading")
    ax.plot(t_min, sh.mean("state").values, lw=0.9, label="mean of 15 states")
    ax.axhline(C.TWO_SIGMA_SHARE, color="k", ls="--", lw=0.8, label="95.45 %")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("share inside 2σ")
    ax.set_xlabel("time [min]")
    ax.legend(fontsize=7, loc="lower right")
    ax = axes[3, 0]
    if "nis_autocorr" in ds:
        wh = C.whiteness(ds)
        lags = ds["lag"].values
        pos = np.arange(lags.size)
        ax.bar(pos, wh["autocorr"].values, color="tab:blue")
        ax.plot(pos, wh["hi"].values, "k_", ms=18)
        ax.plot(pos, wh["lo"].values, "k_", ms=18)
        ax.set_xticks(pos, [str(int(v)) for v in lags])
        ax.set_xlabel("lag [samples]")
        ax.set_ylabel("NIS autocorr.")
    for a in axes[:3, 0]:
        a.grid(alpha=0.3)
    fig.suptitle("Consistency")
    return fig


def trajectory_map(ds: xr.Dataset) -> Any:
    """Track of run 0 coloured by the crustal anomaly (projection on the main field, nT)."""
    fig, axes = _figure(1, height=5.0, width=6.5)
    ax = axes[0, 0]
    lon, lat = ds["lon_deg"].values, ds["lat_deg"].values
    anom = ds["anomaly_total_nT"].values if "anomaly_total_nT" in ds else np.zeros_like(lat)
    sc = ax.scatter(lon, lat, c=anom, s=6, cmap="RdBu_r")
    ax.plot(lon[0], lat[0], "k^", ms=8, label="start")
    fig.colorbar(sc, ax=ax, label="anomaly along track [nT]")
    ax.set_xlabel("longitude [deg]")
    ax.set_ylabel("latitude [deg]")
    ax.set_aspect(1.0 / max(np.cos(np.radians(np.nanmean(lat))), 1e-3))
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.suptitle(f"Track and crustal anomaly ({ds.attrs.get('scenario', '')})")
    return fig


def all_figures(ds: xr.Dataset) -> dict[str, Any]:
    """Every campaign figure, keyed by a short name (in report order)."""
    figs = {
        "coefficient_errors": coefficient_errors(ds),
        "heading_envelope": heading_envelope(ds),
        "consistency": consistency_panels(ds),
    }
    if "lat_deg" in ds and "lon_deg" in ds:
        figs["trajectory"] = trajectory_map(ds)
    return figs


def figure_png(fig: Any, dpi: int = 110) -> bytes:
    """PNG bytes of a figure."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()
