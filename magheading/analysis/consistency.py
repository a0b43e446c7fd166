"""Consistency statistics of a Monte Carlo campaign (dataset of :mod:`.montecarlo`).

All functions take the campaign dataset (dims ``run`` × ``time`` × ``state``) and return xarray
objects or plain dictionaries.

NEES
    Per state: ``ε_i = (e_i/σ_i)²`` averaged over the runs.  For a consistent filter ``e_i/σ_i``
    is standard normal, so the average over ``N`` runs is distributed as ``χ²(N)/N`` — its 95 %
    band is :func:`chi2_band` with ``dof=1``.  Over time the campaign stores only σ (the
    covariance diagonal), so the 15-state NEES over time is the *sum of the per-state NEES*: its
    mean is 15 for a consistent filter but it is not χ²(15) (the states are correlated), so no
    χ² band is given for it.  At the last sample the full covariance is stored (``P_final``) and
    the proper 15-dof NEES ``eᵀP⁻¹e`` with its χ²(15N)/N band is :func:`final_nees`.
NIS
    ``νᵀS⁻¹ν`` of the 3-component magnetometer update, averaged over the runs that used the
    measurement at that time (gated samples excluded): band ``χ²(3n)/n`` with ``n`` the number
    of contributing runs.
Time averages
    A NEES/NIS averaged over runs *and* a time window: consecutive samples are correlated, so the
    honest band is not χ²(N·M)/(N·M).  Because an average of positively correlated terms has a
    variance no larger than the largest single term's, the band of one time (``χ²(N)/N``) is used
    — conservative (wide) but valid; :func:`window_summary` reports it.
PCRB check
    With a stored ``pcrb`` (per run, along each run's truth) the RMSE pooled over runs and the
    window is compared with the pooled bound (both root mean squares over runs and time,
    :func:`pcrb_check`).  An estimator cannot beat a bound: a pooled ratio below
    :data:`~magheading.analysis.bounds.PCRB_WARNING_RATIO` (0.85) means the simulator and the
    bound disagree, and is reported as a warning.  One flight alone says little (its error can
    be one slowly varying draw), hence the pooling.  The bound is informed of what the
    scenario fixes in time: the switching times of the carrier's loads and its change events
    enter it as known (:mod:`~magheading.analysis.bounds`), while the filter has to find them;
    :func:`bound_knowledge` names them, and a ratio above 1 is to be read with them.
Whiteness
    The campaign keeps no innovation vectors, so whiteness is tested on the NIS sequence of each
    run after the start window: for independent innovations the NIS values are independent and
    the sample autocorrelation at lag ``l ≥ 1`` is ≈ N(0, 1/n).  Averaged over runs the band is
    ``±1.96/√(Σn)``.
"""

from __future__ import annotations

import json
from typing import Any, cast

import numpy as np
import xarray as xr
from scipy.stats import chi2

__all__ = [
    "chi2_band",
    "nees",
    "nees_total_diagonal",
    "heading_nees",
    "final_nees",
    "average_nis",
    "share_inside",
    "rmse",
    "bias",
    "whiteness",
    "window_summary",
    "pcrb_check",
    "bound_knowledge",
    "pooled_pcrb",
    "convergence_time_s",
    "TWO_SIGMA_SHARE",
]

#: Probability that a standard normal lies inside ±2σ.
TWO_SIGMA_SHARE = float(chi2.cdf(4.0, 1))


def chi2_band(dof: int, runs: Any, probability: float = 0.95) -> tuple[Any, Any]:
    """Two-sided band of the average of ``runs`` independent χ²(``dof``) values.

    Parameters
    ----------
    dof : int
        Degrees of freedom of one term.
    runs : int or array_like of int
        Number of terms averaged (array: one band per element; 0 gives NaN).
    probability : float
        Coverage of the band.

    Returns
    -------
    (lo, hi) : floats or ndarrays
        ``χ²_{(1−p)/2}(dof·N)/N`` and ``χ²_{(1+p)/2}(dof·N)/N``.
    """
    if not 0 < probability < 1:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    n = np.asarray(runs, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        nn = np.where(n > 0, n, np.nan)
        lo = chi2.ppf((1 - probability) / 2, dof * nn) / nn
        hi = chi2.ppf((1 + probability) / 2, dof * nn) / nn
    if lo.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


def _check(ds: xr.Dataset, *names: str) -> None:
    for v in names:
        if v not in ds:
            raise ValueError(f"campaign dataset lacks variable '{v}'")


def nees(ds: xr.Dataset) -> xr.DataArray:
    """Average over runs of ``(error/σ)²`` per state and time, dims (time, state)."""
    _check(ds, "error", "sigma")
    r = (ds["error"] / ds["sigma"]) ** 2
    return r.mean("run").rename("nees")


def nees_total_diagonal(ds: xr.Dataset) -> xr.DataArray:
    """Sum over the 15 states of the per-state NEES (mean 15 if consistent; no χ² band)."""
    return nees(ds).sum("state").rename("nees_total_diagonal")


def heading_nees(ds: xr.Dataset, probability: float = 0.95) -> xr.Dataset:
    """Heading NEES over time with its χ²(N)/N band: variables ``nees``, ``lo``, ``hi``."""
    e = nees(ds).sel(state="heading_mag")
    lo, hi = chi2_band(1, ds.sizes["run"], probability)
    ones = np.ones(e.sizes["time"])
    return xr.Dataset({"nees": e, "lo": ("time", lo * ones), "hi": ("time", hi * ones)})


def final_nees(ds: xr.Dataset, probability: float = 0.95) -> dict[str, float]:
    """Full-covariance NEES ``eᵀP⁻¹e`` at the last sample averaged over runs, with its band."""
    _check(ds, "final_error", "P_final")
    e = ds["final_error"].values
    P = ds["P_final"].values
    vals = np.array([float(ei @ np.linalg.solve(Pi, ei)) for ei, Pi in zip(e, P, strict=True)])
    n_state = e.shape[1]
    lo, hi = chi2_band(n_state, e.shape[0], probability)
    return {"nees": float(vals.mean()), "lo": lo, "hi": hi, "dof": n_state,
            "runs": int(e.shape[0])}


def average_nis(ds: xr.Dataset, probability: float = 0.95) -> xr.Dataset:
    """Average NIS over the runs that used the measurement, with its χ²(3n)/n band per time.

    Returns variables ``nis``, ``lo``, ``hi`` and ``count`` (dims time).
    """
    _check(ds, "nis", "gated")
    # numpy stubs type ufuncs on DataArrays as ndarray; xarray dispatches and returns a DataArray
    used = cast(xr.DataArray, np.isfinite(ds["nis"])) & (ds["gated"] == 0)
    count = used.sum("run")
    avg = ds["nis"].where(used).sum("run") / count.where(count > 0)
    lo, hi = chi2_band(3, count.values, probability)
    return xr.Dataset({"nis": avg, "lo": ("time", lo), "hi": ("time", hi), "count": count})


def share_inside(ds: xr.Dataset, k: float = 2.0) -> xr.DataArray:
    """Share of runs with ``|error| ≤ k·σ`` per time and state (0.9545 expected for k=2)."""
    _check(ds, "error", "sigma")
    return (abs(ds["error"]) <= k * ds["sigma"]).mean("run").rename("share_inside")


def rmse(ds: xr.Dataset) -> xr.DataArray:
    """Root-mean-square error over runs, dims (time, state)."""
    return cast(xr.DataArray, np.sqrt((ds["error"] ** 2).mean("run"))).rename("rmse")


def bias(ds: xr.Dataset) -> xr.DataArray:
    """Mean error over runs, dims (time, state)."""
    return ds["error"].mean("run").rename("bias")


def whiteness(ds: xr.Dataset, probability: float = 0.95) -> xr.Dataset:
    """Run-weighted mean NIS autocorrelation per lag with its normal band ``±z/√Σn``."""
    _check(ds, "nis_autocorr", "nis_count")
    from scipy.stats import norm

    w = ds["nis_count"].astype(float)
    ac = ds["nis_autocorr"]
    ok = np.isfinite(ac)
    wsum = w.where(ok).sum("run")
    mean = (ac.where(ok, 0.0) * w).sum("run") / wsum
    z = float(norm.ppf((1 + probability) / 2))
    half = z / np.sqrt(wsum)
    return xr.Dataset({"autocorr": mean, "lo": -half, "hi": half})


def convergence_time_s(ds: xr.Dataset) -> float:
    """Default start of the 'after convergence' window: end of the start window, or 10 % of the
    stored span when there is none."""
    t = ds["time"].values
    if "warmup" in ds:
        warm = ds["warmup"].max("run").values.astype(bool)
        if warm.any() and not warm.all():
            return float(t[np.flatnonzero(warm)[-1] + 1])
    return float(t[0] + 0.1 * (t[-1] - t[0]))


def pooled_pcrb(ds: xr.Dataset) -> xr.DataArray:
    """The bound pooled over runs, ``√(mean over runs of PCRB²)`` (time, state).

    Accepts the per-run bound (run, time, state) and the older run-0 bound (time, state).
    """
    _check(ds, "pcrb")
    b = ds["pcrb"]
    if "run" in b.dims:
        return cast(xr.DataArray, np.sqrt((b**2).mean("run")))
    return b


def pcrb_check(ds: xr.Dataset, after_s: float | None = None,
               states: tuple[str, ...] = ("heading_mag",)) -> dict[str, Any]:
    """Pooled RMSE against the pooled PCRB over the window ``time ≥ after_s``.

    Returns
    -------
    dict
        Per state: ``rmse``, ``pcrb``, ``ratio`` (pooled RMSE / pooled PCRB) and ``warning``
        (a sentence when the ratio is below ``PCRB_WARNING_RATIO``, else ``""``); plus
        ``after_s``, ``threshold`` and ``bound_knows`` (:func:`bound_knowledge`).
    """
    from .bounds import PCRB_WARNING_RATIO, pooled_ratio

    _check(ds, "pcrb", "error")
    t0 = convergence_time_s(ds) if after_s is None else float(after_s)
    w = ds.sel(time=ds["time"] >= t0)
    out: dict[str, Any] = {"after_s": t0, "threshold": PCRB_WARNING_RATIO,
                           "bound_knows": bound_knowledge(ds)}
    for st in states:
        e = w["error"].sel(state=st).values
        b = w["pcrb"].sel(state=st)
        bv = b.values if "run" in b.dims else np.broadcast_to(b.values, e.shape)
        rmse_v, pc, ratio = pooled_ratio(e, bv)
        warn = ""
        if np.isfinite(ratio) and ratio < PCRB_WARNING_RATIO:
            warn = (f"{st}: pooled RMSE {rmse_v:.3g} is {ratio:.2f} × the pooled PCRB "
                    f"{pc:.3g} (< {PCRB_WARNING_RATIO}): an estimator cannot beat its bound, so "
                    "the simulator and the bound disagree")
        out[str(st)] = {"rmse": rmse_v, "pcrb": pc, "ratio": ratio, "warning": warn}
    return out


def bound_knowledge(ds: xr.Dataset) -> list[str]:
    """What the campaign's PCRB knows that the filter must find by itself, one sentence per
    kind (empty when nothing, or when the campaign holds no scenario).

    Read from the campaign's attributes: the on/off times of the switched loads inside the
    flight (``carrier.interference`` of ``scenario_json``) and the change event times
    (``change_event_times_s``, as :mod:`.montecarlo` stores them).  The bound
    takes each as a state switched in at its known time; a filter that must detect the switch
    (or follow it as a random walk) cannot reach it there.  Measured on ``seed-paper``
    (2026-12-25, 20 runs over the truth, heading after 5 min): with its three loads the
    anchored filter is 1.68 × the pooled bound, with the loads removed from the scenario 1.35 ×.
    """
    try:
        scn = json.loads(str(ds.attrs["scenario_json"]))
    except (KeyError, ValueError):
        return []
    end = float(ds["time"].values[-1]) if "time" in ds.coords and ds.sizes.get("time") else np.inf
    car = scn.get("carrier") or {}
    times = sorted({float(t) for src in car.get("interference") or ()
                    for t in (src.get("on_s"), src.get("off_s"))
                    if t is not None and 0.0 < float(t) < end})
    out = []
    if times:
        out.append(f"the bound knows the {len(times)} switching times of the carrier's loads "
                   f"({', '.join(f'{t:g}' for t in times)} s), which the filter has to detect "
                   "or follow as a walk: an estimator without them is expected above it")
    ev = [float(t) for t in json.loads(str(ds.attrs.get("change_event_times_s", "[]")))]
    if ev:
        out.append(f"the bound knows the change times of the carrier field "
                   f"({', '.join(f'{t:g}' for t in sorted(ev))} s)")
    return out


def window_summary(ds: xr.Dataset, after_s: float | None = None,
                   probability: float = 0.95) -> dict[str, Any]:
    """Per-state statistics over the window ``time ≥ after_s`` (default
    :func:`convergence_time_s`).

    Returns
    -------
    dict
        ``after_s``, ``runs``, ``nees_band`` (χ²(N)/N, conservative, see module docstring),
        ``nis`` (window mean and band), ``final_nees``, ``pcrb_check`` (with a stored
        ``pcrb``, :func:`pcrb_check`) and ``states``: a dict per state with
        ``rmse``, ``bias``, ``mean_sigma``, ``nees``, ``nees_inside_band`` and
        ``share_inside_2sigma``.
    """
    t0 = convergence_time_s(ds) if after_s is None else float(after_s)
    w = ds.sel(time=ds["time"] >= t0)
    if w.sizes["time"] == 0:
        raise ValueError(f"no stored sample after {t0} s (last is {float(ds['time'][-1])} s)")
    N = ds.sizes["run"]
    lo, hi = chi2_band(1, N, probability)
    e = w["error"]
    s = w["sigma"]
    ne = ((e / s) ** 2).mean(("run", "time"))
    rm = cast(xr.DataArray, np.sqrt((e**2).mean(("run", "time"))))
    bi = e.mean(("run", "time"))
    ms = s.mean(("run", "time"))
    sh = (abs(e) <= 2 * s).mean(("run", "time"))
    states = {}
    for st in ds["state"].values:
        n_val = float(ne.sel(state=st))
        states[str(st)] = {"rmse": float(rm.sel(state=st)), "bias": float(bi.sel(state=st)),
                           "mean_sigma": float(ms.sel(state=st)), "nees": n_val,
                           "nees_inside_band": bool(lo <= n_val <= hi),
                           "share_inside_2sigma": float(sh.sel(state=st))}
    nis = w["nis"].where(np.isfinite(w["nis"]) & (w["gated"] == 0))
    n_nis = int((cast(xr.DataArray, np.isfinite(nis)).sum("time") > 0).sum())  # runs with at least one NIS
    nis_lo, nis_hi = chi2_band(3, n_nis, probability)
    out: dict[str, Any] = {
        "after_s": t0,
        "runs": N,
        "nees_band": (lo, hi),
        "nis": {"mean": float(nis.mean()), "lo": nis_lo, "hi": nis_hi},
        "states": states,
    }
    if "final_error" in ds and "P_final" in ds:
        out["final_nees"] = final_nees(ds, probability)
    if "pcrb" in ds:
        out["pcrb_check"] = pcrb_check(ds, t0)
    if "nis_autocorr" in ds:
        wh = whiteness(ds, probability)
        out["whiteness"] = {int(lag): (float(wh["autocorr"].sel(lag=lag)), float(wh["hi"].sel(
            lag=lag))) for lag in ds["lag"].values}
    return out
