"""Consistency statistics on synthetic campaigns with known error distributions."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr
from scipy.stats import binom, chi2

from magheading.analysis import consistency as C

STATES = ["heading_mag", "inclination", "field"]


def _synthetic(rng: np.random.Generator, runs: int, times: int, scale: float = 1.0,
               gated_share: float = 0.0, nis_scale: float = 1.0) -> xr.Dataset:
    """Errors ~ N(0, (scale·σ)²) with σ varying over time and state; NIS ~ scale·χ²(3)."""
    sig = np.exp(rng.normal(size=(1, times, len(STATES)))) * np.ones((runs, 1, 1))
    err = scale * sig * rng.standard_normal((runs, times, len(STATES)))
    nis = nis_scale * rng.chisquare(3, size=(runs, times))
    gated = (rng.random((runs, times)) < gated_share).astype(np.int8)
    nis[gated == 1] = 50.0  # a gated innovation must not enter the average
    P = np.stack([np.diag(sig[0, -1] ** 2)] * runs)
    return xr.Dataset(
        {"error": (("run", "time", "state"), err), "sigma": (("run", "time", "state"), sig),
         "nis": (("run", "time"), nis), "gated": (("run", "time"), gated),
         "warmup": (("run", "time"), np.zeros((runs, times), np.int8)),
         "final_error": (("run", "state"), err[:, -1]),
         "P_final": (("run", "state", "state2"), P)},
        coords={"time": np.arange(times, dtype=float), "state": STATES, "state2": STATES},
    )


def test_chi2_band_matches_simulated_quantiles():
    rng = np.random.default_rng(1)
    for dof, n in ((1, 20), (3, 7), (15, 50)):
        avg = rng.chisquare(dof, size=(40000, n)).mean(axis=1)
        lo, hi = C.chi2_band(dof, n)
        assert np.mean(avg < lo) == pytest.approx(0.025, abs=0.004)
        assert np.mean(avg > hi) == pytest.approx(0.025, abs=0.004)
    lo, hi = C.chi2_band(3, np.array([0, 5]))
    assert np.isnan(lo[0]) and np.isfinite(hi[1])
    with pytest.raises(ValueError, match="probability"):
        C.chi2_band(1, 10, 1.5)


def _coverage_ok(inside: np.ndarray, p: float) -> bool:
    """Share of `inside` consistent with probability p (two-sided 99.9 % binomial band)."""
    n = inside.size
    lo, hi = binom.ppf([0.0005, 0.9995], n, p)
    return bool(lo <= inside.sum() <= hi)


def test_nees_in_band_for_consistent_errors_and_out_for_inflated():
    rng = np.random.default_rng(2)
    ds = _synthetic(rng, runs=40, times=400)
    hn = C.heading_nees(ds)
    inside = ((hn["nees"] >= hn["lo"]) & (hn["nees"] <= hn["hi"])).values
    assert _coverage_ok(inside, 0.95)
    # errors 1.5× larger than σ claims: average NEES 2.25, far outside χ²(40)/40
    bad = C.heading_nees(_synthetic(rng, runs=40, times=400, scale=1.5))
    assert np.mean(bad["nees"].values > bad["hi"]) > 0.9
    # per-state NEES and the diagonal total have mean 1 and 3
    assert float(C.nees(ds).mean()) == pytest.approx(1.0, abs=0.03)
    assert float(C.nees_total_diagonal(ds).mean()) == pytest.approx(3.0, abs=0.1)


def test_share_inside_two_sigma_is_binomial():
    rng = np.random.default_rng(3)
    ds = _synthetic(rng, runs=50, times=200)
    share = C.share_inside(ds)
    counts = np.round(share.values * 50).ravel()
    # every (time, state) share is Binomial(50, 0.9545)/50: pooled total within its band
    total = counts.sum()
    n = counts.size * 50
    lo, hi = binom.ppf([0.0005, 0.9995], n, C.TWO_SIGMA_SHARE)
    assert lo <= total <= hi
    assert C.TWO_SIGMA_SHARE == pytest.approx(0.9545, abs=1e-4)


def test_average_nis_ignores_gated_and_detects_scale():
    rng = np.random.default_rng(4)
    ds = _synthetic(rng, runs=30, times=300, gated_share=0.2)
    an = C.average_nis(ds)
    assert (an["count"].values < 30).all() or (an["count"].values <= 30).all()
    assert an["count"].min() < 30  # some runs were gated somewhere
    inside = ((an["nis"] >= an["lo"]) & (an["nis"] <= an["hi"])).values
    assert _coverage_ok(inside, 0.95)
    big = C.average_nis(_synthetic(rng, runs=30, times=300, nis_scale=1.6))
    assert np.mean(big["nis"].values > big["hi"].values) > 0.9


def test_final_nees_full_covariance():
    rng = np.random.default_rng(5)
    runs, n = 400, 4
    M = rng.normal(size=(n, n))
    P = M @ M.T + 0.1 * np.eye(n)
    e = rng.multivariate_normal(np.zeros(n), P, size=runs)
    st = [f"s{i}" for i in range(n)]
    ds = xr.Dataset({"final_error": (("run", "state"), e),
                     "P_final": (("run", "state", "state2"), np.stack([P] * runs))},
                    coords={"state": st, "state2": st})
    out = C.final_nees(ds)
    assert out["dof"] == n
    assert out["lo"] < out["nees"] < out["hi"]
    # with a covariance claiming half the variance the NEES doubles: out of band
    ds2 = ds.assign(P_final=ds["P_final"] / 2)
    out2 = C.final_nees(ds2)
    assert out2["nees"] > out2["hi"]


def test_whiteness_white_vs_correlated():
    rng = np.random.default_rng(6)
    from magheading.analysis.montecarlo import WHITENESS_LAGS, _autocorr

    def ds_for(seqs: list[np.ndarray]) -> xr.Dataset:
        ac = np.array([_autocorr(s, WHITENESS_LAGS) for s in seqs])
        return xr.Dataset({"nis_autocorr": (("run", "lag"), ac),
                           "nis_count": ("run", np.array([s.size for s in seqs]))},
                          coords={"lag": list(WHITENESS_LAGS)})

    white = [rng.chisquare(3, 2000) for _ in range(10)]
    wh = C.whiteness(ds_for(white), probability=0.999)
    assert (np.abs(wh["autocorr"]) <= wh["hi"]).all()
    # an AR(1) driven NIS (filter too slow) is not white at lag 1
    corr = []
    for _ in range(10):
        g = np.empty(2000)
        g[0] = 0
        w = rng.standard_normal(2000)
        for k in range(1, 2000):
            g[k] = 0.7 * g[k - 1] + w[k]
        corr.append(g**2)
    wc = C.whiteness(ds_for(corr))
    assert float(wc["autocorr"].sel(lag=1)) > float(wc["hi"].sel(lag=1))


def test_window_summary_fields_and_errors():
    rng = np.random.default_rng(7)
    ds = _synthetic(rng, runs=60, times=100)
    s = C.window_summary(ds, after_s=10.0)
    assert s["runs"] == 60 and s["after_s"] == 10.0
    lo, hi = s["nees_band"]
    assert chi2.ppf(0.025, 60) / 60 == pytest.approx(lo)
    for st in STATES:
        d = s["states"][st]
        assert d["rmse"] >= abs(d["bias"])
        assert d["nees_inside_band"]
    with pytest.raises(ValueError, match="no stored sample"):
        C.window_summary(ds, after_s=1e6)
    with pytest.raises(ValueError, match="lacks variable"):
        C.nees(ds.drop_vars("sigma"))


def test_bound_knowledge_names_switch_times_inside_the_flight():
    """The bound's known switching times are named (on at 0 s and after the end are not
    switches the filter has to find); nothing without a scenario or without loads."""
    import json

    ds = _synthetic(np.random.default_rng(5), runs=2, times=100)  # time 0…99 s
    assert C.bound_knowledge(ds) == []
    car = {"interference": [{"on_s": 0.0, "off_s": 42.0}, {"on_s": 60.5, "off_s": 400.0}]}
    ds.attrs["scenario_json"] = json.dumps({"carrier": car})
    ds.attrs["change_event_times_s"] = json.dumps([70.0])
    notes = C.bound_knowledge(ds)
    assert len(notes) == 2
    assert "2 switching times" in notes[0] and "42, 60.5 s" in notes[0]
    assert "400" not in notes[0]
    assert "70 s" in notes[1]
    ds.attrs["scenario_json"] = json.dumps({"carrier": {"interference": []}})
    ds.attrs["change_event_times_s"] = "[]"
    assert C.bound_knowledge(ds) == []
    ds["pcrb"] = ds["sigma"]
    assert C.pcrb_check(ds, after_s=0.0)["bound_knows"] == []
