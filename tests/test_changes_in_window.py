"""Issue 11 item 6: a carrier-field change inside the anchored filter's start window is detected
like a later one (synthetic flights, no data needed), and the arming rule of the switching
filter (the model must fit before a change can be declared)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from magheading.analysis.release_study import release_scenario
from magheading.estimation.changes import SwitchingConfig, start_filter
from magheading.estimation.config import FilterConfig, FilterKind
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.switching import _FitWindow, estimate_changes
from magheading.scenario import simulate

T_CHANGE = 50.0  # s, inside the default 120-s start window
MINUTES = 2.5


def _inputs(seed: int, events: tuple[float, ...]):
    rec = simulate(release_scenario("payload-release", events, keep_events=bool(events)),
                   seed=seed, minutes=MINUTES)
    return prepare_inputs(rec)


@pytest.fixture(scope="module")
def in_window_runs():
    cfg = SwitchingConfig(detect_in_window=True)  # anchored start, test inside the window
    assert cfg.filter.start_window_s > T_CHANGE + 10
    out = []
    for seed in (21, 22):
        inp = _inputs(seed, (T_CHANGE,))
        frame, events = estimate_changes(inp, "switching", cfg)
        out.append((inp, frame, events))
    return out


@pytest.mark.slow
def test_change_inside_start_window_declared_within_3_s(in_window_runs):
    for _inp, _frame, events in in_window_runs:
        times = [e.time_s for e in events]
        assert any(T_CHANGE <= t <= T_CHANGE + 3.0 for t in times), times


@pytest.mark.slow
def test_change_inside_start_window_no_other_declaration(in_window_runs):
    """Only the change is declared (was an xfail: the early refits gave false declarations).
    Measured 2026-12-21 on seeds 21-28: one declaration each, 50.5-50.6 s with the declaration
    at the crossing, 51.5-51.6 s with the 1-s persistence test (the default); nothing on the
    same flights without the change."""
    for _inp, _frame, events in in_window_runs:
        times = [e.time_s for e in events]
        assert len(times) == 1 and T_CHANGE <= times[0] <= T_CHANGE + 3.0, times


@pytest.mark.slow
def test_switching_without_window_detection_is_blind_there(in_window_runs):
    inp = in_window_runs[0][0]
    assert SwitchingConfig().detect_in_window  # the default since 2026-12-21
    cfg = SwitchingConfig(detect_in_window=False)
    _frame, events = estimate_changes(inp, "switching", cfg)
    assert all(e.time_s >= cfg.filter.start_window_s for e in events)


def test_in_window_start_stops_after_first_refit():
    inp = _inputs(23, ())
    cfg = FilterConfig()
    sf = start_filter(inp, cfg, in_window=True)
    first_fit = cfg.next_window_fit_s(0.0)
    t = inp.time_s
    assert t[sf.start] - t[0] == pytest.approx(first_fit, abs=3 * float(np.median(inp.dt_s)))
    assert sf.channel.state.in_start_window
    assert t[sf.after_window] - t[0] >= cfg.start_window_s
    ekf = start_filter(inp, FilterConfig(kind=FilterKind.EKF), in_window=True)
    assert ekf.start == ekf.after_window  # the paper's EKF has no refits: old behaviour


def test_fit_window_band_and_ratio():
    rng = np.random.default_rng(5)
    w = _FitWindow(5.0, 30.0, 1e-3, 0.2, baseline_s=20.0)
    assert not w.fits()  # no samples yet
    for k in range(500):  # 50 s of χ²(3) innovations at 10 Hz: the model fits
        w.add(0.1 * k, float(rng.chisquare(3)), False, baseline=True)
    assert w.fits()
    for k in range(500, 520):  # 2 s of innovations 10 times too large
        w.add(0.1 * k, 10.0 * float(rng.chisquare(3)), False)
    assert not w.fits()
    w.clear()
    assert not w.fits()
    w2 = _FitWindow(2.0, 30.0, 1e-3, 0.2, baseline_s=20.0)
    for k in range(500):  # deflated NIS (noise overestimated): inside the band
        w2.add(0.1 * k, 0.1 * float(rng.chisquare(3)), False, baseline=True)
    for k in range(500, 520):  # a step to NIS ≈ 1.5: in the band, but 5× the usual
        w2.add(0.1 * k, 0.5 * float(rng.chisquare(3)), False)
    assert w2.fits()
    assert not w2.fits(ratio=3.0)
    w3 = _FitWindow(5.0, 30.0, 0.0, 0.2)
    assert w3.fits()  # alpha 0: the test is off
    w4 = _FitWindow(5.0, 30.0, 1e-3, 0.2)
    for k in range(50):
        w4.add(0.1 * k, 1.0, k % 2 == 0)  # half the updates gated
    assert not w4.fits()


def test_config_validation():
    with pytest.raises(ValueError, match="rearm_nis_alpha"):
        SwitchingConfig(rearm_nis_alpha=1.0)
    with pytest.raises(ValueError, match="rearm_gated_share"):
        SwitchingConfig(rearm_gated_share=0.0)
    with pytest.raises(ValueError, match="declare_nis_ratio"):
        SwitchingConfig(declare_nis_ratio=0.0)
    assert math.isfinite(SwitchingConfig().declare_nis_ratio)


def test_fit_window_fails_needs_band_and_ratio():
    w = _FitWindow(2.0, 30.0, 1e-3, 0.2, baseline_s=20.0)
    assert w.fails(4.0)  # no samples: not shown to fit
    for k in range(500):  # usual NIS 3 (a fitting model)
        w.add(0.1 * k, 3.0, False, baseline=True)
    assert not w.fails(4.0)
    for k in range(500, 520):  # twice the usual NIS: above the χ² band (≈ 5.0 for 20
        w.add(0.1 * k, 6.0, False)  # updates), below 4× the usual
    assert not w.fits() and not w.fails(4.0)
    assert w.fails(1.5)
    for k in range(520, 540):  # ten times the usual: fails
        w.add(0.1 * k, 30.0, False)
    assert w.fails(4.0)
    g = _FitWindow(2.0, 30.0, 1e-3, 0.2, baseline_s=20.0)
    for k in range(20):
        g.add(0.1 * k, 1.0, k % 3 == 0)  # a third of the updates gated
    assert g.fails(4.0)
    assert not _FitWindow(2.0, 30.0, 0.0, 0.2).fails(4.0)  # alpha 0: the test is off


def test_white_nis_takes_the_inflation_out_of_S():
    from magheading.estimation.changes import white_nis
    from magheading.estimation.engine import UpdateInfo

    HPHt = np.diag([4.0e4, 1.0e4, 9.0e4])  # nT²
    r = np.array([1.0e4, 2.5e4, 4.0e4])  # white-noise variances, nT²
    c = np.array([100.0, 1.0, 30.0])  # correlation inflation
    S = HPHt + np.diag(r * c)
    nu = np.array([300.0, -200.0, 500.0])
    info = UpdateInfo(True, False, float(nu @ np.linalg.solve(S, nu)), 0.0, np.zeros(5),
                      np.zeros(3), np.zeros(3), innovation_nT=nu, S=S)
    expect = float(nu @ np.linalg.solve(HPHt + np.diag(r), nu))
    assert white_nis(info, r * (c - 1.0)) == pytest.approx(expect)
    assert white_nis(info, np.zeros(3)) == pytest.approx(info.nis)
    assert white_nis(info, r * (c - 1.0)) > 3 * info.nis  # the inflation hid the misfit
    missing = UpdateInfo(False, False, math.nan, math.nan, np.zeros(5), np.zeros(3),
                         np.zeros(3))
    assert math.isnan(white_nis(missing, np.zeros(3)))


def test_turned_since_integrates_the_body_rate():
    from magheading.estimation.switching import _turned_since

    inp = _inputs(24, ())
    turned = _turned_since(inp, 2.0)
    assert turned.shape == (len(inp),)
    assert np.all(turned >= 0)
    whole = _turned_since(inp, 1e9)
    assert whole[-1] >= turned.max() - 1e-12
    assert np.all(np.diff(whole) >= -1e-12)  # the integral since the start never decreases


def test_config_new_fields_validated():
    from magheading.estimation.changes import MisfitNis

    assert SwitchingConfig(misfit_nis="inflated").misfit_nis is MisfitNis.INFLATED
    assert SwitchingConfig().misfit_nis is MisfitNis.WHITE
    for name in ("declare_still_deg", "declare_still_s", "declare_verified_deg"):
        with pytest.raises(ValueError, match=name):
            SwitchingConfig(**{name: -1.0})
