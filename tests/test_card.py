"""Deviation card (issue 15): exact curve, band, A–E, FOR/STEER, limits, swing, interference,
drift, JSON/HTML/PDF and the CLI.

Independent references: the compass reading is recomputed by brute force from the estimation
measurement model (:func:`magheading.estimation.models.measurement_model`) and
:func:`magheading.frames.tilt_compensated_heading` at every heading in level flight; the band
against finite differences of that brute force and against Monte Carlo samples of the
coefficients; ground swings are simulated independently of the card code.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.optimize import brentq
from scipy.stats import t as student_t
from typer.testing import CliRunner

from magheading.analysis import card as C
from magheading.analysis.card_render import render_html, write_card, write_pdf
from magheading.cli import app
from magheading.estimation.models import measurement_model
from magheading.frames import body_field, tilt_compensated_heading, wrap_angle

CHROMIUM = Path("/usr/bin/chromium")
DEG = np.pi / 180.0


# ------------------------------------------------------------------ independent references


def brute_compass(A, p, inc, tot, psi):
    """Compass heading (rad) of a level fluxgate, one measurement-model call per heading."""
    x = np.zeros(15)
    x[1], x[2] = inc, tot
    x[3:12] = np.asarray(A, float).ravel()
    x[12:15] = p
    h, H, J = np.zeros(3), np.zeros((3, 15)), np.zeros((3, 2))
    out = np.empty(np.size(psi))
    for i, ps in enumerate(np.atleast_1d(psi)):
        x[0] = ps
        measurement_model(x, 0.0, 0.0, 0.0, 0.0, 0.0, -1, -1, -1, h, H, J)
        out[i] = tilt_compensated_heading(h.copy(), 0.0, 0.0)
    return out


def brute_deviation(theta, psi):
    """``wrap(ψ − ψ_c)`` (rad) from the 14 parameters ``[a … k, P, Q, R, I, T]``."""
    theta = np.asarray(theta, float)
    return wrap_angle(psi - brute_compass(theta[:9], theta[9:12], theta[12], theta[13], psi))


def compensated_heading(theta_hat, A, p, inc, tot, psi):
    """Heading after in-flight compensation with ``theta_hat`` of the true field (rad)."""
    H = body_field(psi, 0.0, 0.0, tot, inc)
    r = H @ (np.eye(3) + A).T + p
    c = np.linalg.solve(np.eye(3) + theta_hat[:9].reshape(3, 3), (r - theta_hat[9:12]).T).T
    return tilt_compensated_heading(c, 0.0, 0.0)


def fourier_terms(delta_rad, psi):
    G = np.column_stack([np.ones_like(psi), np.sin(psi), np.cos(psi), np.sin(2 * psi),
                         np.cos(2 * psi)])
    return np.degrees(np.linalg.lstsq(G, delta_rad, rcond=None)[0])


def theta_of(carrier, site):
    return np.r_[carrier.theta, site.inclination_rad, site.total_nT]


def swing_readings(A, p, inc, tot, headings_deg, noise_deg, rng):
    """A level ground swing computed from body_field + tilt_compensated_heading."""
    psi = np.radians(headings_deg)
    r = body_field(psi, 0.0, 0.0, tot, inc) @ (np.eye(3) + A).T + p
    comp = tilt_compensated_heading(r, 0.0, 0.0) + np.radians(noise_deg) * rng.standard_normal(
        psi.size)
    return C.Swing(np.asarray(headings_deg, float), np.mod(np.degrees(comp), 360.0))


def _ideal_flight_scenario() -> str:
    """The paper's flight with ideal sensors: ``seed-paper`` until the sensor-realism work
    moves that ideal version to ``textbook`` (the card's statistical checks need an estimator
    whose covariance is honest, i.e. a flight without unmodelled timing errors)."""
    from magheading.scenario import list_scenarios

    names = {n for n, _ in list_scenarios()}
    return "textbook" if "textbook" in names else "seed-paper"


#: A flight with one switched load at 300 s (ideal sensors), written for the interference test.
SWITCHED_LOAD_TOML = """
[scenario]
name = "switched-load"
description = "S-turns, cruise, a load switched on at 300 s, more S-turns"
seed = 17
rate_hz = 10.0
start_utc = "2026-03-10T12:00:00Z"
field_model = "wmm2025"

[plan]
start_lat_deg = 48.1
start_lon_deg = 11.6
start_alt_m = 1200.0
start_heading_true_deg = 270.0
speed_mps = 45.0

[[plan.segments]]
type = "straight"
duration_s = 15.0

[[plan.segments]]
type = "s_turns"
count = 2
bank_deg = 30.0
heading_amplitude_deg = 45.0

[[plan.segments]]
type = "straight"
duration_s = 170.0

[[plan.segments]]
type = "s_turns"
count = 2
bank_deg = 25.0
heading_amplitude_deg = 30.0

[[plan.segments]]
type = "straight"
duration_s = 120.0

[carrier]
A = [[0.020, -0.015, 0.010],
     [0.012, -0.025, 0.018],
     [-0.008, 0.015, 0.030]]
p_nT = [1800.0, -1200.0, 2600.0]

[[carrier.events]]
time_s = 300.0
delta_A = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
delta_p_nT = [-450.0, 300.0, -600.0]

[fluxgate]
white_sigma_nT = 10.0

[ins]
attitude_noise_deg = 0.05
"""


MODEST_A = np.array([[0.010, -0.006, 0.004], [0.008, -0.012, 0.003], [0.002, 0.004, 0.01]])
MODEST_P = np.array([250.0, -180.0, 400.0])
SITE_50 = C.Site(np.radians(66.0), 50000.0)


# ------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def flight():
    """A held-out simulated flight (4 minutes of the paper's flight, seed 21), its estimate."""
    from magheading.estimation.api import estimate
    from magheading.scenario import simulate

    record = simulate(_ideal_flight_scenario(), seed=21, minutes=4)
    return record, estimate(record)


@pytest.fixture(scope="module")
def inflight(flight):
    record, out = flight
    carrier = C.carrier_from_estimate(out)
    site = C.site_from_carrier(carrier)
    return carrier, site, C.deviation_card(carrier, site)


# ------------------------------------------------------------------ curve, terms, band


def test_curve_and_terms_match_bruteforce_measurement_model(inflight):
    carrier, site, card = inflight
    assert carrier.covariance_kind is C.CovarianceKind.FULL
    psi = np.radians(card.heading_mag_deg)
    ref = brute_deviation(theta_of(carrier, site), psi)
    assert np.max(np.abs(card.deviation_deg - np.degrees(ref))) < 1e-6  # acceptance: 0.05°
    # A–E: least squares on a different (finer) heading grid of the brute force
    fine = np.radians(np.arange(0.0, 360.0, 0.5))
    terms = fourier_terms(brute_deviation(theta_of(carrier, site), fine), fine)
    assert np.max(np.abs(card.terms.value_deg - terms)) < 1e-4
    # SPEC §3 closed forms, written out here
    a, b, c, d, e, f = carrier.A.ravel()[:6]
    P, Q = carrier.p_nT[:2]
    lam = 1 + (a + e) / 2
    H, Z = site.horizontal_nT, site.vertical_nT
    closed = np.degrees([(d - b) / (2 * lam), (c * Z + P) / (lam * H), (f * Z + Q) / (lam * H),
                         (a - e) / (2 * lam), (b + d) / (2 * lam)])
    assert np.allclose(card.terms.closed_form_deg, closed, atol=1e-9)
    # the five-term fit describes the exact curve up to the reported harmonics
    G = np.column_stack([np.ones_like(psi), np.sin(psi), np.cos(psi), np.sin(2 * psi),
                         np.cos(2 * psi)])
    assert np.isclose(np.max(np.abs(card.deviation_deg - G @ card.terms.value_deg)),
                      card.terms.higher_harmonics_max_deg)


def test_band_matches_finite_differences_and_monte_carlo(inflight):
    carrier, site, card = inflight
    psi = np.radians(card.heading_mag_deg[::5])
    th = theta_of(carrier, site)
    steps = np.r_[[1e-6] * 9, [1e-2] * 3, 1e-7, 1e-2]
    J = np.empty((psi.size, 14))
    for j in range(14):
        up, dn = th.copy(), th.copy()
        up[j] += steps[j]
        dn[j] -= steps[j]
        J[:, j] = wrap_angle(brute_deviation(up, psi) - brute_deviation(dn, psi)) / (2 * steps[j])
    sig = np.degrees(np.sqrt(np.einsum("ij,jk,ik->i", J, carrier.covariance, J)))
    assert np.allclose(card.deviation_sigma_deg[::5], sig, rtol=1e-3)
    # residual after in-flight compensation: finite differences of the compensated heading
    K = np.empty((psi.size, 12))
    for j in range(12):
        up, dn = carrier.theta.copy(), carrier.theta.copy()
        up[j] += steps[j]
        dn[j] -= steps[j]
        K[:, j] = -wrap_angle(
            compensated_heading(up, carrier.A, carrier.p_nT, site.inclination_rad,
                                site.total_nT, psi)
            - compensated_heading(dn, carrier.A, carrier.p_nT, site.inclination_rad,
                                  site.total_nT, psi)) / (2 * steps[j])
    rs = np.degrees(np.sqrt(np.einsum("ij,jk,ik->i", K, carrier.covariance[:12, :12], K)))
    assert np.allclose(card.residual_sigma_deg[::5], rs, rtol=1e-3)
    # Monte Carlo: the spread of curves of sampled coefficients is the band (linearization ok)
    rng = np.random.default_rng(5)
    samples = rng.multivariate_normal(th, carrier.covariance, size=3000, method="eigh")
    psi_mc = np.radians(np.arange(0.0, 360.0, 30.0))
    curves = []
    for s in samples:
        A, p = s[:9].reshape(3, 3), s[9:12]
        H = body_field(psi_mc, 0.0, 0.0, s[13], s[12])
        r = H @ (np.eye(3) + A).T + p
        curves.append(wrap_angle(psi_mc - tilt_compensated_heading(r, 0.0, 0.0)))
    mc = np.degrees(np.std(np.array(curves), axis=0, ddof=1))
    dev, want = C.deviation_curve_with_sigma(carrier, site, np.degrees(psi_mc))
    assert np.all(np.abs(mc / want - 1) < 0.08), (mc, want)
    assert np.allclose(dev, card.deviation_deg[::30])


def test_compensator_residual_is_curve_minus_abc(inflight):
    _, _, card = inflight
    psi = np.radians(card.heading_mag_deg)
    G3 = np.column_stack([np.ones_like(psi), np.sin(psi), np.cos(psi)])
    abc = np.linalg.lstsq(G3, card.deviation_deg, rcond=None)[0]
    assert np.allclose(card.compensator_residual_deg, card.deviation_deg - G3 @ abc, atol=1e-9)


def test_exact_truth_has_no_band_and_estimate_close_to_truth(flight, inflight):
    record, _ = flight
    carrier, site, card = inflight
    A, p = record.true_coefficients()
    tsite = C.Site(np.radians(record.column("true_inclination_deg")[-1]),
                   record.column("true_field_nT")[-1])
    truth = C.deviation_card(C.Carrier.exact(A[-1], p[-1]), tsite)
    assert np.all(truth.deviation_sigma_deg == 0) and truth.residual_max_deg == 0
    # a filter's errors are statistical: the estimated A–E lie within 4σ of the truth
    z = (card.terms.value_deg - truth.terms.value_deg) / card.terms.sigma_deg
    assert np.all(np.abs(z) < 4.0), z


def test_diagonal_covariance_is_stated(flight):
    _, out = flight
    carrier = C.carrier_from_table(out.frame)
    assert carrier.covariance_kind is C.CovarianceKind.DIAGONAL
    card = C.deviation_card(carrier, C.site_from_carrier(carrier))
    assert any("only the sigmas" in n for n in card.notes)
    assert card.to_dict()["covariance"] == "diagonal"


# ------------------------------------------------------------------ FOR / STEER


@pytest.mark.parametrize("which", ["estimate", "large"])
def test_for_steer_inverts_the_curve(inflight, flight, which):
    carrier, site, card = inflight
    if which == "large":
        A, p = flight[0].true_coefficients()
        carrier = C.Carrier.exact(A[0], p[0])
        card = C.deviation_card(carrier, site)
        assert np.max(np.abs(card.deviation_deg)) > 10.0
    assert card.invertible
    inc, tot = site.inclination_rad, site.total_nT
    for step in (30.0, 45.0):
        rows = card.card(step).rows
        assert len(rows) == int(360 / step)
        for row in rows:
            for steer in (row.steer_deg, round(row.steer_deg, 1)):  # as printed: 0.1°
                def g(psi_deg, steer=steer):
                    reading = brute_compass(carrier.A, carrier.p_nT, inc, tot,
                                            np.radians([psi_deg]))[0]
                    return float(wrap_angle(reading - np.radians(steer)))
                flown = brentq(g, row.for_deg - 25.0, row.for_deg + 25.0, xtol=1e-10)
                assert abs(np.degrees(wrap_angle(np.radians(flown - row.for_deg)))) < 0.1


# ------------------------------------------------------------------ limits


@pytest.mark.parametrize("max_dev_deg, passes", [(9.0, True), (11.0, False)])
def test_25_1327_on_a_permanent_field_carrier(max_dev_deg, passes):
    # a permanent field P along x alone: the largest deviation is asin(P/H), analytically
    p = np.array([SITE_50.horizontal_nT * np.sin(np.radians(max_dev_deg)), 0.0, 0.0])
    card = C.deviation_card(C.Carrier.exact(np.zeros((3, 3)), p), SITE_50,
                            C.CardOptions(heading_step_deg=0.25))
    assert abs(np.max(np.abs(card.deviation_deg)) - max_dev_deg) < 1e-3
    check = next(c for c in card.limits if c.name == "deviation, uncompensated channel")
    assert check.reference.startswith("14 CFR 25.1327")
    assert check.passed is passes
    entry = next(d for d in card.to_dict()["limits"] if d["name"] == check.name)
    assert entry["pass"] is passes and entry["limit_deg"] == 10.0


def test_large_carrier_fails_25_1327(flight, inflight):
    _, _, card = inflight
    assert np.max(np.abs(card.deviation_deg)) > 10.0  # seed-paper's carrier: B ≈ 11°
    check = next(c for c in card.limits if c.name == "deviation, uncompensated channel")
    assert not check.passed and not card.passed
    # after in-flight compensation it is well within the slaved-system ±2°
    slaved = next(c for c in card.limits if c.name.startswith("slaved"))
    assert slaved.passed and slaved.value_deg == pytest.approx(card.residual_max_deg)


def test_small_carrier_passes_everything():
    cov = np.zeros((14, 14))
    cov[:9, :9] = np.diag(np.full(9, 2e-4**2))
    cov[9:12, 9:12] = np.diag(np.full(3, 10.0**2))
    carrier = C.Carrier(MODEST_A, MODEST_P, cov, C.CovarianceKind.FULL, "synthetic")
    card = C.deviation_card(carrier, SITE_50, conditions="radios on, generators on")
    assert card.passed, [(c.name, c.value_deg) for c in card.limits if not c.passed]


# ------------------------------------------------------------------ swing


def test_swing_fit_standard_errors_are_honest():
    """Many simulated 8- and 24-heading swings of a known carrier: A–E inside their standard
    errors as often as Student's t says."""
    rng = np.random.default_rng(2026)
    truth = C.deviation_card(C.Carrier.exact(MODEST_A, MODEST_P), SITE_50).terms.value_deg
    for n_head in (8, 24):
        heads = np.arange(n_head) * 360.0 / n_head
        fits = [C.fit_swing(swing_readings(MODEST_A, MODEST_P, SITE_50.inclination_rad,
                                           SITE_50.total_nT, heads, 0.1, rng))
                for _ in range(400)]
        z = np.array([(f.value_deg - truth) / f.standard_error_deg for f in fits])
        inside = np.mean(np.abs(z) <= 1.0)
        expect = 2 * student_t.cdf(1.0, n_head - 5) - 1
        assert abs(inside - expect) < 0.06, (n_head, inside, expect)
        # unbiased: the mean over swings is within 4 of its standard errors of the truth
        G = np.column_stack([np.ones(n_head), np.sin(np.radians(heads)), np.cos(np.radians(heads)),
                             np.sin(np.radians(2 * heads)), np.cos(np.radians(2 * heads))])
        se_mean = 0.1 * np.sqrt(np.diag(np.linalg.inv(G.T @ G))) / np.sqrt(len(fits))
        mean = np.mean([f.value_deg for f in fits], axis=0)
        assert np.all(np.abs(mean - truth) < 4 * se_mean), (mean - truth) / se_mean


def test_swing_fit_equals_existing_least_squares_and_closed_forms():
    from magheading.deviation import (
        DeviationCoefficients,
        deviation_curve,
        fit_deviation_from_swing,
    )

    rng = np.random.default_rng(1)
    sw = swing_readings(MODEST_A, MODEST_P, SITE_50.inclination_rad, SITE_50.total_nT,
                        np.arange(8) * 45.0, 0.2, rng)
    fit = C.fit_swing(sw)
    ref = fit_deviation_from_swing(np.radians(sw.heading_mag_deg), np.radians(sw.compass_deg))
    assert np.allclose(fit.value_deg, np.degrees(ref.as_array()), atol=1e-10)
    # a pure five-term curve: the eight-point closed forms give the same five numbers
    coef = DeviationCoefficients(*np.radians([1.0, -2.0, 3.0, 0.5, -0.7]))
    h = np.arange(8) * 45.0
    pure = C.Swing(h, h - np.degrees(deviation_curve(coef, np.radians(h))))
    f2 = C.fit_swing(pure)
    assert np.allclose(f2.classical_deg, [1.0, -2.0, 3.0, 0.5, -0.7], atol=1e-9)
    assert np.allclose(f2.value_deg, f2.classical_deg, atol=1e-9)
    assert C.fit_swing(C.Swing(np.arange(12) * 30.0, np.arange(12) * 30.0)).classical_deg is None
    with pytest.raises(C.CardError, match="at least 6"):
        C.fit_swing(C.Swing(np.arange(5) * 72.0, np.arange(5) * 72.0))


def test_known_carrier_ground_swing_reproduces_terms(flight):
    """The api's simulated ground swing of seed-paper's carrier: A–E within their standard
    errors (the residual includes the third harmonic, so the errors are conservative)."""
    from magheading.estimation.api import simulate_ground_swing

    record, _ = flight
    A, p = record.true_coefficients()
    site = C.Site(np.radians(record.column("true_inclination_deg")[0]),
                  record.column("true_field_nT")[0])
    truth = C.deviation_card(C.Carrier.exact(A[0], p[0]), site).terms.value_deg
    rng = np.random.default_rng(8)
    z = []
    for _ in range(60):
        sw = simulate_ground_swing(record, rng, noise_deg=0.1, headings=8)
        fit = C.fit_swing(C.Swing(sw["heading_mag_deg"].to_numpy(), sw["compass_deg"].to_numpy()))
        z.append((fit.value_deg - truth) / fit.standard_error_deg)
    assert np.mean(np.abs(np.array(z)) <= 1.0) >= 2 * student_t.cdf(1.0, 3) - 1 - 0.05


def test_inflight_curve_agrees_with_ground_swing(flight, inflight):
    from magheading.estimation.api import simulate_ground_swing

    record, _ = flight
    carrier, _, _ = inflight
    site = C.Site(np.radians(record.column("true_inclination_deg")[0]),
                  record.column("true_field_nT")[0])
    opts = C.CardOptions(swing_reading_sigma_deg=0.1)
    terms = C.deviation_card(carrier, site, opts).terms
    rng = np.random.default_rng(11)
    agree, shifted_agree = [], []
    A, p = record.true_coefficients()
    for _ in range(40):
        sw = simulate_ground_swing(record, rng, noise_deg=0.1, headings=8)
        swing = C.Swing(sw["heading_mag_deg"].to_numpy(), sw["compass_deg"].to_numpy())
        agree.append(C.compare_swing(swing, carrier, site, terms, opts).agree)
        # negative control: a swing of a carrier whose P differs by 400 nT (≈ 1.4° of B)
        bad = swing_readings(A[0], p[0] + [400.0, 0, 0], site.inclination_rad, site.total_nT,
                             swing.heading_mag_deg, 0.1, rng)
        shifted_agree.append(C.compare_swing(bad, carrier, site, terms, opts).agree)
    assert np.mean(agree) >= 0.9
    assert np.mean(shifted_agree) <= 0.1
    card = C.deviation_card(carrier, site, opts, swing=swing)
    d = card.to_dict()["swing_comparison"]
    assert d["dof"] == 8 and len(d["points"]) == 8 and "fit" in d


# ------------------------------------------------------------------ interference


def test_interference_of_known_steps(inflight):
    carrier, site, _ = inflight
    tiny = np.r_[np.full(9, 1e-6), np.full(3, 1.0)]
    steps = [C.CarrierStep(10.0, np.r_[np.zeros(9), 600.0, 0, 0], tiny, "radar"),
             C.CarrierStep(20.0, np.r_[np.zeros(9), 200.0, 100.0, 300.0], tiny, "pitot heat"),
             C.CarrierStep(30.0, np.r_[np.zeros(9), 0, 0, 900.0], tiny, "strobe")]
    it = C.interference(steps, carrier, site)
    h = [c.horizontal_nT for c in it.checks]
    v = [c.vertical_nT for c in it.checks]
    assert np.allclose(h, [600.0, np.hypot(200, 100), 0.0], atol=1e-6)
    assert np.allclose(v, [0.0, 300.0, 900.0], atol=1e-6)
    assert [c.passed for c in it.checks] == [False, True, False]
    # heading effect against the brute force
    psi = np.radians(np.arange(0.0, 360.0, 1.0))
    inc, tot = site.inclination_rad, site.total_nT
    before = brute_compass(carrier.A, carrier.p_nT, inc, tot, psi)
    for c in it.checks:
        after = brute_compass(carrier.A, carrier.p_nT + c.step.jump[9:], inc, tot, psi)
        effect = np.degrees(wrap_angle(before - after))
        assert abs(abs(c.heading_effect_deg) - np.max(np.abs(effect))) < 1e-6
    card = C.deviation_card(carrier, site, steps=steps)
    names = [c.name for c in card.limits if "radar" in c.name]
    assert len(names) == 3
    js = card.to_dict()["interference"]
    assert js["steps"][0]["horizontal_nT"] == pytest.approx(600.0)
    entry = next(d for d in card.to_dict()["limits"]
                 if d["name"].endswith("horizontal") and "radar" in d["name"])
    assert entry["unit"] == "nT" and entry["limit_nT"] == 500.0 and entry["pass"] is False


def test_interference_from_the_switching_filter(tmp_path):
    """A load switched on at 300 s: the switching filter's step (known event time) reproduces
    the true field step within its σ, and the card states the verdict."""
    from magheading.scenario import simulate

    toml = tmp_path / "switched-load.toml"
    toml.write_text(SWITCHED_LOAD_TOML, encoding="utf-8")
    record = simulate(toml)
    assert record.meta["change_event_times_s"] == [300.0]
    carrier, steps = C.identify(record, (300.0,))
    assert len(steps) >= 1
    st = min(steps, key=lambda s: abs(s.time_s - 300.0))
    A, p = record.true_coefficients()
    t = record.time_s
    before, after = np.searchsorted(t, 290.0), np.searchsorted(t, 340.0)
    true_jump = np.r_[(A[after] - A[before]).ravel(), p[after] - p[before]]
    site = C.site_from_record(record)
    est = C.interference([st], carrier, site).checks[0]
    true = C.interference([C.CarrierStep(300.0, true_jump, np.zeros(12))], carrier,
                          site).checks[0]
    assert abs(est.horizontal_nT - true.horizontal_nT) < 3 * est.horizontal_sigma_nT
    assert abs(est.vertical_nT - true.vertical_nT) < 3 * est.vertical_sigma_nT
    assert abs(est.heading_effect_deg - true.heading_effect_deg) < 3 * est.heading_effect_sigma_deg
    # the scenario's permanent step (450, 300) nT: above the 5 mG (500 nT) reference
    assert true.horizontal_nT == pytest.approx(np.hypot(450.0, 300.0), rel=0.02)
    assert true.horizontal_nT > 500.0
    card = C.deviation_card(carrier, site, steps=[st])
    assert card.interference is not None and not card.interference.passed


# ------------------------------------------------------------------ drift


def _synthetic_carrier(dp=(0.0, 0.0, 0.0)):
    cov = np.zeros((14, 14))
    cov[:9, :9] = np.diag(np.full(9, 3e-4**2))
    cov[9:12, 9:12] = np.diag(np.full(3, 15.0**2))
    return C.Carrier(MODEST_A, MODEST_P + np.asarray(dp), cov, C.CovarianceKind.FULL, "synth")


def _site(date, inc_deg=66.0):
    import datetime as dt

    return C.Site(np.radians(inc_deg), 50000.0, C.SiteSource.GIVEN,
                  date=dt.date.fromisoformat(date))


def _previous(tmp_path, card, drop_poisson=False):
    d = card.to_dict()
    if drop_poisson:
        del d["poisson"]
    path = tmp_path / ("old_np.json" if drop_poisson else "old.json")
    path.write_text(json.dumps(d), encoding="utf-8")
    return C.read_previous(path)


def test_drift_no_change_then_change(tmp_path):
    old = C.deviation_card(_synthetic_carrier(), _site("2026-01-10"))
    prev = _previous(tmp_path, old)
    same = C.deviation_card(_synthetic_carrier(), _site("2026-06-10"), previous=prev)
    assert same.drift.verdict is C.DriftVerdict.NO_SIGNIFICANT_CHANGE
    assert not same.drift.swing_warranted and same.drift.max_change_deg == pytest.approx(0.0)
    moved = C.deviation_card(_synthetic_carrier((1500.0, 0.0, 0.0)), _site("2026-06-10"),
                             previous=prev)
    dr = moved.drift
    assert dr.verdict is C.DriftVerdict.SWING_WARRANTED and dr.swing_warranted
    # the change equals the brute-force difference of the two carriers' curves
    psi = np.radians(moved.heading_mag_deg)
    site = _site("2026-06-10")
    diff = np.degrees(wrap_angle(
        brute_deviation(theta_of(_synthetic_carrier((1500.0, 0.0, 0.0)), site), psi)
        - brute_deviation(theta_of(_synthetic_carrier(), site), psi)))
    assert np.allclose(dr.curve_change_deg, diff, atol=1e-9)
    small = C.deviation_card(_synthetic_carrier((150.0, 0.0, 0.0)), _site("2026-06-10"),
                             previous=prev)
    assert small.drift.verdict is C.DriftVerdict.CHANGED_WITHIN_LIMIT
    # stored curves when the earlier card has no Poisson coefficients
    prev_np = _previous(tmp_path, old, drop_poisson=True)
    again = C.deviation_card(_synthetic_carrier((1500.0, 0.0, 0.0)), _site("2026-06-10"),
                             previous=prev_np)
    assert "stored curves" in again.drift.basis
    assert again.drift.verdict is C.DriftVerdict.SWING_WARRANTED


def test_drift_calendar_and_location(tmp_path):
    old = C.deviation_card(_synthetic_carrier(), _site("2024-01-10", inc_deg=45.0))
    prev = _previous(tmp_path, old)
    new = C.deviation_card(_synthetic_carrier(), _site("2026-01-10", inc_deg=72.0), previous=prev)
    dr = new.drift
    assert dr.verdict is C.DriftVerdict.NO_SIGNIFICANT_CHANGE  # same carrier, re-evaluated here
    assert dr.days_elapsed == 731 and dr.swing_warranted
    assert any("days since" in r for r in dr.reasons)
    # location effect: the old carrier's curve moved from 45° to 72° inclination
    psi = np.radians(new.heading_mag_deg)
    th = _synthetic_carrier().theta
    here = brute_deviation(np.r_[th, np.radians(72.0), 50000.0], psi)
    there = brute_deviation(np.r_[th, np.radians(45.0), 50000.0], psi)
    assert dr.location_effect_deg == pytest.approx(np.degrees(np.max(np.abs(here - there))),
                                                   abs=1e-9)


# ------------------------------------------------------------------ documents


def _strict_json(path):
    def bad(token):
        raise AssertionError(f"non-standard JSON constant {token}")

    return json.loads(Path(path).read_text(encoding="utf-8"), parse_constant=bad)


def test_json_schema(tmp_path, inflight):
    carrier, site, card = inflight
    path = write_card(card, tmp_path / "card.json")
    d = _strict_json(path)
    assert d["schema"] == C.SCHEMA and d["sign_convention"] == C.SIGN_CONVENTION
    assert "magnetic heading - compass heading" in d["sign_convention"]
    for t in "ABCDE":
        assert isinstance(d[f"{t}_deg"], float) and d[f"{t}_sigma_deg"] > 0
    assert {"inclination_deg", "field_nT", "source", "date"} <= set(d["site"])
    assert len(d["curve"]) == 360
    assert set(d["curve"][0]) >= {"heading_mag_deg", "deviation_deg", "deviation_sigma_deg"}
    assert [r["for_deg"] for r in d["card"]] == list(np.arange(0.0, 360.0, 30.0))
    assert [c["step_deg"] for c in d["cards"]] == [30.0, 45.0] and len(d["cards"][1]["rows"]) == 8
    assert set(d["card"][0]) >= {"for_deg", "steer_deg"}
    assert d["residual_max_deg"] == pytest.approx(card.residual_max_deg)
    for lim in d["limits"]:
        assert {"name", "pass"} <= set(lim)
        assert ("limit_deg" in lim and "value_deg" in lim) or lim["unit"] != "deg"
    assert np.array(d["poisson"]["covariance"]).shape == (14, 14)
    back = C.read_previous(path)
    assert np.allclose(back.carrier.A, carrier.A) and np.allclose(back.deviation_deg,
                                                                  card.deviation_deg)


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.ids, self.tags = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.ids += [v for k, v in attrs if k == "id"]


def test_html_structure(tmp_path, inflight):
    carrier, site, _ = inflight
    rng = np.random.default_rng(4)
    swing = swing_readings(carrier.A, carrier.p_nT, site.inclination_rad, site.total_nT,
                           np.arange(12) * 30.0, 0.1, rng)
    card = C.deviation_card(carrier, site, aircraft="D-EXMP", conditions="radios on", swing=swing)
    text = render_html(card)
    p = _Collect()
    p.feed(text)
    for needed in ("sign-convention", "fig-deviation", "card-30", "card-45", "limits", "swing"):
        assert needed in p.ids
    assert "script" not in p.tags and "link" not in p.tags
    assert not re.search(r"(src|href)\s*=\s*['\"](http|//|file:)", text)
    assert "D-EXMP" in text and "radios on" in text and "STEER" in text


def test_pdf_one_page_per_card(tmp_path, inflight):
    pypdf = pytest.importorskip("pypdf")
    carrier, site, card = inflight
    other = C.deviation_card(C.Carrier.exact(MODEST_A, MODEST_P), SITE_50, aircraft="second")
    one = write_card(card, tmp_path / "card.pdf")
    two = write_pdf([card, other], tmp_path / "two.pdf")
    assert one.read_bytes()[:5] == b"%PDF-"
    r1, r2 = pypdf.PdfReader(one), pypdf.PdfReader(two)
    assert len(r1.pages) == 1 and len(r2.pages) == 2
    text = r1.pages[0].extract_text()
    assert "STEER" in text and "25.1327" in text
    w, h = float(r1.pages[0].mediabox.width), float(r1.pages[0].mediabox.height)
    assert abs(w - 595.4) < 2 and abs(h - 841.7) < 2  # A4 in points


@pytest.mark.skipif(not CHROMIUM.exists(), reason="chromium not installed")
def test_html_renders_in_headless_chromium(tmp_path, inflight):
    _, _, card = inflight
    page = tmp_path / "card.html"
    probe = ("<script>window.addEventListener('load',function(){var im=document.images,ok=0;"
             "for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)ok++;}"
             "var p=document.createElement('p');p.id='probe';"
             "p.textContent='loaded '+ok+' of '+im.length+' tables '+"
             "document.getElementsByTagName('table').length;document.body.appendChild(p);});"
             "</script>")
    page.write_text(render_html(card).replace("</body>", probe + "</body>"), encoding="utf-8")
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run",
             f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run([str(CHROMIUM), *flags, "--dump-dom", page.as_uri()],
                         capture_output=True, text=True, timeout=90)
    m = re.search(r'<p id="probe">loaded (\d+) of (\d+) tables (\d+)</p>', dom.stdout)
    assert m, dom.stderr[-2000:]
    assert int(m.group(1)) == int(m.group(2)) == 1
    assert int(m.group(3)) >= 5
    assert 'id="card-30"' in dom.stdout and 'id="card-45"' in dom.stdout
    shutil.rmtree(tmp_path / "profile", ignore_errors=True)


# ------------------------------------------------------------------ CLI


@pytest.fixture(scope="module")
def files(tmp_path_factory, flight):
    record, out = flight
    d = tmp_path_factory.mktemp("card")
    est = d / "EST.csv"
    out.frame.to_csv(est, index=False)
    carrier = C.carrier_from_estimate(out)
    cal = d / "CAL.json"
    cal.write_text(json.dumps({"method": "smoother", "A": carrier.A.tolist(),
                               "p_nT": carrier.p_nT.tolist(),
                               "covariance": carrier.covariance[:12, :12].tolist()}))
    from magheading.estimation.api import simulate_ground_swing

    sw = simulate_ground_swing(record, np.random.default_rng(3), noise_deg=0.1, headings=8)
    swing = d / "SWING.csv"
    sw.to_csv(swing, index=False)
    return {"dir": d, "est": est, "cal": cal, "swing": swing}


def run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


SITE_ARGS = ("--lat", "55.75", "--lon", "37.62", "--alt", "1500", "--date", "2026-05-15")


def test_cli_card_from_estimate_table(files):
    d = files["dir"]
    r = run("card", files["est"], "-o", d / "a.json", *SITE_ARGS, "--field-model", "WMM2025",
            "--aircraft", "TEST", "--conditions", "radios on, generators on")
    assert r.exit_code == 0, r.output
    js = _strict_json(d / "a.json")
    assert js["covariance"] == "diagonal" and js["site"]["source"] == "field_model"
    assert js["site"]["model"] == "wmm2025" and js["conditions"] == "radios on, generators on"
    assert "sign convention" in r.output and "FAIL" in r.output  # the >10° carrier
    r = run("card", files["est"], "-o", d / "b.json")  # site: the estimate's own I and T
    assert r.exit_code == 0, r.output
    assert _strict_json(d / "b.json")["site"]["source"] == "estimate"


def test_cli_card_from_calibration_with_swing_and_previous(files):
    d = files["dir"]
    r = run("card", files["cal"], "-o", d / "old.json", *SITE_ARGS)
    assert r.exit_code == 0, r.output
    assert _strict_json(d / "old.json")["covariance"] == "full"
    r = run("card", files["cal"], "-o", d / "new.pdf", *SITE_ARGS, "--compare-swing",
            files["swing"], "--swing-sigma-deg", "0.1", "--previous", d / "old.json")
    assert r.exit_code == 0, r.output
    assert "swing SWING.csv" in r.output and "drift vs old.json" in r.output
    assert (d / "new.pdf").read_bytes()[:5] == b"%PDF-"
    r = run("card", files["cal"], "-o", d / "new.html", *SITE_ARGS)
    assert r.exit_code == 0 and "fig-deviation" in (d / "new.html").read_text()


def test_cli_card_events_beside_the_table(files, flight):
    d = files["dir"]
    ev = {"method": "switching", "events": [{
        "time_s": 100.0, "index": 1000, "probability": 1.0, "method": "switching",
        "jump": {**{c: 0.0 for c in "abcdefghk"}, "P_nT": 700.0, "Q_nT": 0.0, "R_nT": 0.0},
        "jump_sigma": {**{c: 1e-5 for c in "abcdefghk"}, "P_nT": 5.0, "Q_nT": 5.0,
                       "R_nT": 5.0}}]}
    est = d / "EVT.csv"
    shutil.copy(files["est"], est)
    (d / "EVT.events.json").write_text(json.dumps(ev))
    r = run("card", est, "-o", d / "ev.json")
    assert r.exit_code == 0, r.output
    it = _strict_json(d / "ev.json")["interference"]
    assert it["steps"][0]["horizontal_nT"] == pytest.approx(700.0, abs=1e-6)
    assert it["pass"] is False


def test_cli_card_from_flight_log(files, flight):
    from magheading.record import write_record

    record, _ = flight
    log = write_record(record, files["dir"] / "FLIGHT.csv")
    r = run("card", log, "-o", files["dir"] / "log.json")
    assert r.exit_code == 0, r.output
    js = _strict_json(files["dir"] / "log.json")
    assert js["covariance"] == "full" and js["site"]["source"] == "field_model"
    assert js["site"]["date"] == "2026-05-15"


def test_cli_card_errors(files):
    d = files["dir"]
    cases = [
        (("card", files["est"], "-o", d / "x.txt"), ".html, .pdf, .json"),
        (("card", files["cal"], "-o", d / "x.json"), "carries no site"),
        (("card", files["cal"], "-o", d / "x.json", "--lat", "55", "--lon", "37"), "--date"),
        (("card", files["cal"], "-o", d / "x.json", "--lat", "55"), "both --lat and --lon"),
        (("card", files["est"], "-o", d / "x.json", "--date", "15.05.2026"), "YYYY-MM-DD"),
        (("card", files["est"], "-o", d / "x.json", "--field-model", "nope"), "wmm2025"),
        (("card", d / "missing.csv", "-o", d / "x.json"), "not found"),
        (("card", files["est"], "-o", d / "x.json", "--event-time", "100"), "--log"),
        (("card", files["est"], "-o", d / "x.json", "--previous", files["swing"]),
         "not JSON"),
    ]
    for args, message in cases:
        r = run(*args)
        assert r.exit_code == 2, (args, r.output)
        assert message in r.output, (args, r.output)
        assert len(r.output.strip().splitlines()) == 1, r.output
        assert not (d / "x.json").exists()


def test_cli_swing(files, tmp_path):
    r = run("swing", files["swing"], "-o", tmp_path / "fit.json")
    assert r.exit_code == 0, r.output
    assert "A = " in r.output and "8-point closed form" in r.output
    js = _strict_json(tmp_path / "fit.json")
    assert {"A_deg", "A_se_deg", "residual_sigma_deg"} <= set(js) and len(js["points"]) == 8
    r = run("swing", files["swing"], "-o", tmp_path / "fit.html")
    assert r.exit_code == 2 and ".json" in r.output
    short = tmp_path / "short.csv"
    pd.DataFrame({"heading_mag_deg": [0, 90, 180, 270], "compass_deg": [1, 91, 181, 271]}).to_csv(
        short, index=False)
    r = run("swing", short)
    assert r.exit_code == 2 and "at least 6" in r.output
    bad = tmp_path / "bad.csv"
    pd.DataFrame({"heading": [0, 90]}).to_csv(bad, index=False)
    r = run("swing", bad)
    assert r.exit_code == 2 and "heading_mag_deg" in r.output
