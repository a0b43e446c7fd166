"""Temporal variations: DIFI Sq daily variation, Gauss–Markov disturbance, storm."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from magheading.field.temporal import (
    DifiModel,
    TemporalVariationConfig,
    TemporalVariationError,
    sq_variation_ned,
    temporal_variation_ned,
)

DAY_S = np.arange(0.0, 86_400.0, 60.0)


def _loop_diameter_nT(b: np.ndarray) -> float:
    """Largest distance between two field vectors of the day (vector peak-to-peak)."""
    return float(np.max(np.linalg.norm(b[:, None, :] - b[None, ::5, :], axis=-1)))


@pytest.mark.parametrize(
    ("lat", "lon", "month"),
    [(45.0, 10.0, 6), (45.0, 120.0, 6), (40.0, -100.0, 9), (50.0, 30.0, 4), (-45.0, 170.0, 1),
     (48.0, -75.0, 5)],
)
def test_diurnal_peak_to_peak_mid_latitudes(lat, lon, month):
    """Sunlit-season quiet days at mid latitudes: SPEC's 40–106 nT peak-to-peak."""
    b = temporal_variation_ned(
        DAY_S, dt.datetime(2026, month, 20), lat, lon, 3000.0, TemporalVariationConfig()
    )
    assert b.shape == (DAY_S.size, 3)
    assert 40.0 <= _loop_diameter_nT(b) <= 106.0
    # the variation is a daily cycle: the east component swings most at these latitudes,
    # and the field returns close to its start value after 24 h
    assert np.ptp(b[:, 1]) > 20.0
    end = temporal_variation_ned(
        np.array([86_400.0]), dt.datetime(2026, month, 20), lat, lon, 3000.0,
        TemporalVariationConfig(),
    )
    assert np.linalg.norm(end[0] - b[0]) < 3.0


def test_diurnal_grows_with_solar_flux():
    start = dt.datetime(2026, 6, 20)
    lo = sq_variation_ned(DAY_S, start, 45.0, 10.0, 0.0, f107_sfu=70.0)
    hi = sq_variation_ned(DAY_S, start, 45.0, 10.0, 0.0, f107_sfu=200.0)
    assert _loop_diameter_nT(hi) > 1.3 * _loop_diameter_nT(lo)
    # DIFI scales the whole field by one factor (1 + N·F10.7): the ratio is the same everywhere
    mask = np.abs(lo) > 2.0
    ratio = hi[mask] / lo[mask]
    np.testing.assert_allclose(ratio, np.median(ratio), rtol=1e-6)


def test_sq_interpolation_matches_direct_difi_evaluation():
    difi = pytest.importorskip("DIFI")
    # start 30 s past the minute so the samples fall between the two-minute grid nodes
    start = dt.datetime(2026, 3, 20, 5, 17, 30)
    t = np.arange(30.0, 3 * 3600.0, 60.0)  # whole UTC minutes 05:18, 05:19, …
    lat = np.linspace(44.0, 46.0, t.size)
    lon = np.linspace(179.0, 181.0, t.size)  # crosses the antimeridian
    got = sq_variation_ned(t, start, lat, lon, 2000.0, f107_sfu=150.0)
    when = [start + dt.timedelta(seconds=s) for s in t]
    with pytest.warns(UserWarning):  # the library warns about dates after 2024
        ref = difi.getSQfield(
            lat, (lon + 180.0) % 360.0 - 180.0,
            [w.year for w in when], [w.month for w in when], [w.day for w in when],
            hour=[w.hour for w in when], minutes=[w.minute for w in when], h=2.0,
            f107_1=np.full(t.size, 150.0), model_name="difi8",
        )
    want = np.column_stack([ref["X"], ref["Y"], ref["Z"]])
    assert np.ptp(want, axis=0).max() > 5.0  # the test spans a real variation
    # position interpolation along a 2° track between nodes is the only approximation
    np.testing.assert_allclose(got, want, atol=0.05)


def test_timezone_aware_start_equals_utc():
    t = np.arange(0.0, 7200.0, 10.0)
    naive = sq_variation_ned(t, dt.datetime(2026, 5, 1, 10), 50.0, 8.0, 500.0)
    cest = dt.timezone(dt.timedelta(hours=2))
    aware = sq_variation_ned(t, dt.datetime(2026, 5, 1, 12, tzinfo=cest), 50.0, 8.0, 500.0)
    np.testing.assert_array_equal(naive, aware)
    other = sq_variation_ned(t, dt.datetime(2026, 5, 1, 16), 50.0, 8.0, 500.0)
    assert np.abs(other - naive).max() > 1.0  # six hours later is a different field


def test_zero_config_gives_zero():
    t = np.linspace(0.0, 1000.0, 101)
    out = temporal_variation_ned(
        t, dt.datetime(2026, 1, 1), 45.0, 10.0, 0.0, TemporalVariationConfig.none()
    )
    assert out.shape == (101, 3) and not out.any()
    explicit = TemporalVariationConfig(diurnal=False, disturbance_sigma_nT=0.0)
    assert not temporal_variation_ned(t, dt.datetime(2026, 1, 1), 0, 0, 0, explicit).any()


def test_gauss_markov_variance_and_correlation_uniform_steps():
    sigma, tau, dt_s, n = 7.0, 600.0, 60.0, 200_000
    cfg = TemporalVariationConfig(diurnal=False, disturbance_sigma_nT=sigma, disturbance_tau_s=tau)
    x = temporal_variation_ned(
        np.arange(n) * dt_s, dt.datetime(2026, 1, 1), 45.0, 10.0, 0.0, cfg,
        np.random.default_rng(2024),
    )
    phi = np.exp(-dt_s / tau)
    # sample variance of an AR(1) sequence: relative s.d. sqrt(2/n · (1+φ²)/(1−φ²)) ≈ 1 %
    rel_sd = np.sqrt(2.0 / n * (1 + phi**2) / (1 - phi**2))
    var = x.var(axis=0)
    assert np.all(np.abs(var / sigma**2 - 1.0) < 5 * rel_sd)
    for lag in (1, 10, 30):  # 0.1 τ, τ, 3 τ
        rho = np.array(
            [np.corrcoef(x[:-lag, i], x[lag:, i])[0, 1] for i in range(3)]
        )
        # Bartlett: s.d. of the estimate below sqrt((1+φ²)/((1−φ²) n))
        band = 5 * np.sqrt((1 + phi**2) / ((1 - phi**2) * n))
        np.testing.assert_allclose(rho, np.exp(-lag * dt_s / tau), atol=band)
    cross = np.corrcoef(x.T)[np.triu_indices(3, 1)]
    assert np.all(np.abs(cross) < 5 * np.sqrt((1 + phi**2) / ((1 - phi**2) * n)))


def test_gauss_markov_irregular_steps_ensemble():
    sigma, tau = 3.0, 100.0
    t = np.array([0.0, 3.0, 50.0, 51.5, 240.0, 1000.0])
    cfg = TemporalVariationConfig(diurnal=False, disturbance_sigma_nT=sigma, disturbance_tau_s=tau)
    rng = np.random.default_rng(7)
    m = 3000
    runs = np.stack(
        [temporal_variation_ned(t, dt.datetime(2026, 1, 1), 0.0, 0.0, 0.0, cfg, rng)
         for _ in range(m)]
    )  # (m, 6, 3): the three axes are independent realizations too
    samples = runs.transpose(0, 2, 1).reshape(-1, t.size)  # (3m, 6)
    k = samples.shape[0]
    var = samples.var(axis=0)
    assert np.all(np.abs(var / sigma**2 - 1.0) < 5 * np.sqrt(2.0 / k))
    corr = np.corrcoef(samples.T)
    theory = np.exp(-np.abs(t[:, None] - t[None, :]) / tau)
    assert np.all(np.abs(corr - theory) <= 5 * (1 - theory**2) / np.sqrt(k) + 1e-12)


def test_storm_step_and_recovery_is_analytic():
    t = np.linspace(0.0, 20_000.0, 2001)
    cfg = TemporalVariationConfig(
        diurnal=False, storm_amplitude_nT=-80.0, storm_onset_s=5000.0, storm_recovery_s=3000.0
    )
    out = temporal_variation_ned(t, dt.datetime(2026, 1, 1), 45.0, 10.0, 0.0, cfg)
    expect = np.where(t >= 5000.0, -80.0 * np.exp(-(t - 5000.0) / 3000.0), 0.0)
    np.testing.assert_allclose(out[:, 0], expect, atol=1e-12)
    assert not out[:, 1:].any()


def test_parts_add_up():
    t = np.arange(0.0, 3600.0, 5.0)
    start = dt.datetime(2026, 7, 1, 12)
    both = TemporalVariationConfig(
        disturbance_sigma_nT=4.0, storm_amplitude_nT=30.0, storm_onset_s=600.0
    )
    total = temporal_variation_ned(t, start, 45.0, 10.0, 0.0, both, np.random.default_rng(3))
    sq = temporal_variation_ned(t, start, 45.0, 10.0, 0.0, TemporalVariationConfig())
    gm = temporal_variation_ned(
        t, start, 45.0, 10.0, 0.0,
        TemporalVariationConfig(diurnal=False, disturbance_sigma_nT=4.0),
        np.random.default_rng(3),
    )
    storm = temporal_variation_ned(
        t, start, 45.0, 10.0, 0.0,
        TemporalVariationConfig(diurnal=False, storm_amplitude_nT=30.0, storm_onset_s=600.0),
    )
    np.testing.assert_allclose(total, sq + gm + storm, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"f107_sfu": -5.0}, "f107_sfu"),
        ({"disturbance_sigma_nT": -1.0}, "disturbance_sigma_nT"),
        ({"disturbance_tau_s": 0.0}, "disturbance_tau_s"),
        ({"storm_amplitude_nT": 50.0}, "storm_onset_s"),
        ({"storm_recovery_s": -1.0}, "storm_recovery_s"),
        ({"difi_model": "difi7"}, "difi_model"),
    ],
)
def test_config_validation(kwargs, pattern):
    with pytest.raises(TemporalVariationError, match=pattern):
        TemporalVariationConfig(**kwargs)


def test_input_errors():
    cfg = TemporalVariationConfig(diurnal=False, disturbance_sigma_nT=1.0)
    start = dt.datetime(2026, 1, 1)
    with pytest.raises(TemporalVariationError, match="rng"):
        temporal_variation_ned(np.arange(3.0), start, 0.0, 0.0, 0.0, cfg)
    with pytest.raises(TemporalVariationError, match="non-decreasing"):
        temporal_variation_ned(np.array([0.0, 2.0, 1.0]), start, 0, 0, 0, cfg,
                               np.random.default_rng(0))
    with pytest.raises(TemporalVariationError, match="lat_deg must be a scalar or have shape"):
        temporal_variation_ned(np.arange(3.0), start, np.zeros(2), 0, 0, cfg,
                               np.random.default_rng(0))
    with pytest.raises(TemporalVariationError, match="start_utc"):
        sq_variation_ned(np.arange(3.0), "2026-01-01", 0.0, 0.0, 0.0)
    assert TemporalVariationConfig(difi_model="xdifi2").difi_model is DifiModel.XDIFI2
