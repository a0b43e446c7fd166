"""Monte Carlo campaigns: seeding, engines, incremental saving/resume, dataset contract."""

from __future__ import annotations

import json

import numpy as np
import pytest

from magheading.analysis import montecarlo as mc

MINUTES = 3.0


@pytest.fixture(scope="module")
def spec() -> mc.CampaignSpec:
    return mc.CampaignSpec("seed-paper", runs=3, minutes=MINUTES, filter="ekf", seed=7)


@pytest.fixture(scope="module")
def local(spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("mc") / "local.nc"
    calls = []
    ds = mc.run_campaign(spec, out, progress=lambda d, n: calls.append((d, n)))
    return ds, out, calls


def _same(a, b, names=("truth", "estimate", "error", "sigma", "nis", "gated", "P_final",
                       "nis_autocorr", "run_seed")):
    for v in names:
        assert np.array_equal(a[v].values, b[v].values, equal_nan=True), v


def test_run_seed_is_child_of_spawn():
    children = np.random.SeedSequence(123).spawn(5)
    for i, c in enumerate(children):
        expect = int(c.generate_state(1, np.uint64)[0] >> np.uint64(1))
        assert mc.run_seed(123, i) == expect
    assert len({mc.run_seed(123, i) for i in range(50)}) == 50
    with pytest.raises(ValueError, match="index"):
        mc.run_seed(1, -1)


def test_spec_validation():
    with pytest.raises(ValueError, match="runs"):
        mc.CampaignSpec("seed-paper", runs=0)
    with pytest.raises(ValueError, match="filter"):
        mc.CampaignSpec("seed-paper", runs=1, filter="ukf")
    with pytest.raises(ValueError, match="minutes"):
        mc.CampaignSpec("seed-paper", runs=1, minutes=-1)
    assert mc.CampaignSpec("seed-paper", runs=1).master_seed() == 20260515  # scenario's seed


def test_dataset_contract(local, spec):
    ds, out, calls = local
    assert dict(ds.sizes)["run"] == 3 and ds.sizes["state"] == 15
    assert ds.sizes["time"] == int(MINUTES * 60 / spec.store_every_s) + 1
    assert calls[0] == (0, 3) and calls[-1] == (3, 3)
    # error = estimate − truth, heading wrapped into (−π, π]
    h = ds["error"].sel(state="heading_mag").values
    assert np.all(np.abs(h) <= np.pi)
    raw = (ds["estimate"] - ds["truth"]).sel(state="heading_mag").values
    assert np.allclose(np.angle(np.exp(1j * raw)), h)
    other = ds["error"].drop_sel(state="heading_mag")
    assert np.allclose(other, (ds["estimate"] - ds["truth"]).drop_sel(state="heading_mag"))
    assert (ds["sigma"].values > 0).all()
    # runs differ (different seeds), seeds are the spawned children
    assert ds["run_seed"].values.tolist() == [mc.run_seed(7, i) for i in range(3)]
    assert not np.array_equal(ds["estimate"][0].values, ds["estimate"][1].values)
    # truth heading matches the simulated record of that run (Monte Carlo over the truth: the
    # run's own varied scenario, map and sensors)
    rec, _ = mc.simulate_run(spec, mc.run_seed(7, 1))
    t_deg = rec.column("true_heading_mag_deg")[:: 10]
    got = np.degrees(ds["truth"].sel(run=1, state="heading_mag").values) % 360
    assert np.allclose(got, t_deg % 360, atol=1e-9)
    for key in ("scenario", "seed", "filter", "versions", "scenario_json"):
        assert key in ds.attrs
    assert ds.attrs["seed"] == 7 and ds.attrs["filter"] == "ekf"
    assert "numpy" in json.loads(ds.attrs["versions"])
    # the file reads back identical
    back = mc.load_results(out)
    _same(ds, back)
    # parts directory holds one file per run
    parts = mc.parts_dir_for(out)
    assert sorted(p.name for p in parts.glob("run_*.nc")) == [f"run_{i:06d}.nc" for i in range(3)]


def test_same_seed_same_result_and_independent_of_run_count(local, spec):
    ds, _, _ = local
    # a campaign of another size: its run 1 is the same run (no files involved)
    small = mc.CampaignSpec("seed-paper", runs=2, minutes=MINUTES, filter="ekf", seed=7)
    one = mc.run_one(small, 1)
    _same(ds.isel(run=1), one, names=("truth", "error", "sigma", "nis", "P_final"))


def test_three_runs_redraw_the_truth(local):
    """Issue 12 acceptance: a 3-run campaign shows different true coefficients per run."""
    ds, _, _ = local
    assert ds.attrs["truth"] == "redraw"
    coef = ds["truth"].isel(time=0).sel(state=["a", "b", "c", "g", "P", "Q", "R"]).values
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.all(coef[i] != coef[j]), (i, j)
    # initial headings, magnetometer delays and the anomaly maps differ as well
    assert len(set(np.round(ds["initial_heading_deg"].values, 6))) == 3
    assert len(set(ds["mag_delay_s"].values)) == 3
    a = ds["anomaly_total_nT"]  # run 0's track
    assert np.isfinite(a).all()


def test_noise_only_keeps_the_truth_and_the_map(spec):
    from magheading.scenario import simulate

    quiet = mc.CampaignSpec("seed-paper", runs=3, minutes=MINUTES, filter="ekf", seed=7,
                            truth="noise-only")
    fixed = [mc.run_one(quiet, i) for i in (0, 1)]
    # one map per campaign: the anomaly along the (seed-independent) track is the same
    assert np.array_equal(fixed[0]["anomaly_total_nT"].values, fixed[1]["anomaly_total_nT"].values)
    c0 = fixed[0]["truth"].isel(time=0).sel(state=["a", "P"]).values
    c1 = fixed[1]["truth"].isel(time=0).sel(state=["a", "P"]).values
    np.testing.assert_allclose(c0, c1, rtol=1e-6)  # the scenario's carrier (+ fixed sensor errors)
    redraw = mc.CampaignSpec("seed-paper", runs=3, minutes=MINUTES, filter="ekf", seed=7,
                             truth="noise-only", redraw_anomaly=True)
    r1 = mc.run_one(redraw, 1)
    assert not np.array_equal(r1["anomaly_total_nT"].values, fixed[1]["anomaly_total_nT"].values)
    # per-run maps reproduce a plain simulation of the run seed
    rec = simulate("seed-paper", seed=mc.run_seed(7, 1), minutes=MINUTES)
    got = np.degrees(r1["truth"].sel(state="heading_mag").values) % 360
    assert np.allclose(got, rec.column("true_heading_mag_deg")[::10] % 360, atol=1e-9)
    assert len({redraw.identity()["truth"], spec.identity()["truth"]}) == 2
    with pytest.raises(ValueError, match="truth"):
        mc.CampaignSpec("seed-paper", runs=1, truth="everything")


def test_resume_after_interruption(local, spec, tmp_path, monkeypatch):
    ds, out_local, _ = local
    out = tmp_path / "killed.nc"
    parts = mc.parts_dir_for(out)
    # a campaign that was killed after run 0: copy its directory state
    parts.mkdir()
    src = mc.parts_dir_for(out_local)
    for name in ("campaign.json", "run_000000.nc"):
        (parts / name).write_bytes((src / name).read_bytes())

    class Killed(Exception):
        pass

    def stop_after_second(done, total):
        if done == 2:
            raise Killed

    computed = []
    real = mc.run_one

    def counting(s, i):
        computed.append(i)
        return real(s, i)

    monkeypatch.setattr(mc, "run_one", counting)
    with pytest.raises(Killed):
        mc.run_campaign(spec, out, progress=stop_after_second)
    assert computed == [1]
    assert not out.exists()
    assert mc.finished_runs(parts, 3) == [0, 1]
    resumed = mc.run_campaign(spec, out)
    assert computed == [1, 2]
    _same(ds, resumed)
    _same(ds, mc.load_results(out))
    # a different campaign may not reuse that directory
    other = mc.CampaignSpec("seed-paper", runs=3, minutes=MINUTES, filter="ekf", seed=8)
    with pytest.raises(ValueError, match="another campaign"):
        mc.run_campaign(other, out)


def test_dask_engine_identical(local, spec, tmp_path):
    pytest.importorskip("distributed")
    ds, _, _ = local
    two = mc.CampaignSpec("seed-paper", runs=2, minutes=MINUTES, filter="ekf", seed=7)
    dsk = mc.run_campaign(two, tmp_path / "dask.nc", engine="dask", workers=2)
    _same(ds.isel(run=slice(0, 2)), dsk)


def test_load_results_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        mc.load_results(tmp_path / "nope.nc")
    import xarray as xr

    xr.Dataset({"x": ("t", [1.0])}).to_netcdf(tmp_path / "x.nc", engine=mc.NETCDF_ENGINE)
    with pytest.raises(ValueError, match="not a magheading campaign"):
        mc.load_results(tmp_path / "x.nc")


@pytest.mark.slow
@pytest.mark.parametrize("filter_kind", ["anchored", "ekf"])
def test_nees_after_convergence_100_runs_over_the_truth(filter_kind, tmp_path):
    """Issues 5 and 12.4: over 100 runs of seed-paper (Monte Carlo over the truth) the default
    filter's time-averaged heading NEES after convergence lies inside the (conservative)
    χ²(100)/100 band; the paper's plain EKF falls outside it (overconfident from bad starts)."""
    from magheading.analysis import consistency as C

    spec = mc.CampaignSpec("seed-paper", runs=100, filter=filter_kind, store_every_s=5.0)
    ds = mc.run_campaign(spec, tmp_path / "c.nc", engine="dask", workers=2)
    s = C.window_summary(ds)
    lo, hi = s["nees_band"]
    nees = s["states"]["heading_mag"]["nees"]
    if filter_kind == "anchored":
        assert lo <= nees <= hi, s["states"]["heading_mag"]
    else:
        assert not lo <= nees <= hi, s["states"]["heading_mag"]
