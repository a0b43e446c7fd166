"""The attitude reference's slowly varying errors as states (``FilterConfig.attitude_errors``).

An aided INS or an AHRS reads pitch and roll with errors that wander over minutes (Gauss–Markov,
Schuler).  A tilt error turns the body-frame Earth field about a horizontal axis; with a steep
field (inclination 72° over Moscow) the heading takes ``tan I ≈ 3`` times it.  A filter that
takes those errors for white noise averages them down and claims a σ they do not allow.

Checked here: the prediction's Gauss–Markov step (mean, covariance, stationarity), the
start-window fit's Jacobian in the two states against finite differences, and — statistically,
over seeds of a flight whose only attitude error besides white noise is such a process — that
the heading NEES with the states lies in its band, and without them far above it.  The
measurement Jacobian of the two columns is in ``test_estimation``; the smoother against the
dense solution with them in ``test_smoother``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from magheading.estimation.batch import whitened_residuals
from magheading.estimation.config import FilterConfig
from magheading.estimation.ekf import run_filter
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.layout import StateLayout
from magheading.estimation.models import predict_state
from magheading.frames import wrap_angle
from magheading.scenario import simulate

_SCENARIO_DIR = Path(__file__).resolve().parents[1] / "magheading" / "scenarios"
GM_SIGMA_DEG = 0.08
GM_TAU_S = 300.0


def test_prediction_is_the_exact_gauss_markov_step():
    lay = StateLayout(lag=True, attitude_error=True)
    cfg = FilterConfig(attitude_error_sigma_deg=GM_SIGMA_DEG, attitude_error_tau_s=GM_TAU_S)
    assert cfg.layout == lay
    n, a = lay.size, lay.attitude_error_index
    q = cfg.q_rate
    rng = np.random.default_rng(3)
    x = rng.normal(size=n)
    M = rng.normal(size=(n, n))
    P = M @ M.T + np.eye(n)
    dt = 0.7
    x1, P1 = x.copy(), P.copy()
    predict_state(x1, P1, q, dt, 0.0, 0.0, 0.0, 0.0, -1, -1, a, GM_TAU_S)
    phi = np.eye(n)
    f = math.exp(-dt / GM_TAU_S)
    phi[a, a] = phi[a + 1, a + 1] = f
    Qd = np.diag(q * dt)
    s2 = math.radians(GM_SIGMA_DEG) ** 2
    Qd[a, a] = Qd[a + 1, a + 1] = s2 * (1.0 - f * f)
    np.testing.assert_allclose(x1[a:a + 2], f * x[a:a + 2], rtol=1e-14)
    np.testing.assert_allclose(np.delete(x1, [0, a, a + 1]), np.delete(x, [0, a, a + 1]))
    np.testing.assert_allclose(P1, phi @ P @ phi.T + Qd, rtol=1e-12, atol=1e-15)
    # stationary: from the stationary variance, many steps keep it
    P = np.diag(np.r_[np.ones(n - 2), s2, s2])
    for _ in range(2000):
        predict_state(np.zeros(n), P, np.zeros(n) + np.where(np.arange(n) >= a, q, 0.0), 1.0,
                      0.0, 0.0, 0.0, 0.0, -1, -1, a, GM_TAU_S)
    np.testing.assert_allclose(np.diag(P)[a:], s2, rtol=1e-9)


def test_window_fit_jacobian_of_the_attitude_errors_matches_finite_differences():
    """The fit's residual Jacobian in the two states against central differences (white
    attitude noise off, so the whitening is constant), and their random-walk offsets (the
    extra columns of ``cum``) enter each sample as the states themselves do."""
    rec = simulate("textbook", seed=2, minutes=1.0)
    inp = prepare_inputs(rec)
    lay = FilterConfig().layout
    a = lay.attitude_error_index
    z = np.ascontiguousarray(inp.mag_nT)
    pitch = np.ascontiguousarray(inp.pitch_rad)
    roll = np.ascontiguousarray(inp.roll_rad)
    att = np.ascontiguousarray(np.column_stack([pitch, roll]))
    rates = np.ascontiguousarray(inp.rates_rad_s)
    N, n = z.shape[0], lay.size
    tk = np.cumsum(np.r_[0.0, inp.dt_s[1:]])
    theta = np.zeros(n)
    theta[0], theta[1], theta[2] = 0.3, math.radians(72.0), 52000.0
    theta[a], theta[a + 1] = 0.004, -0.003
    rng = np.random.default_rng(4)
    cum = np.zeros((N, 5))
    cum[:, 3:5] = np.cumsum(rng.normal(0.0, 1e-5, (N, 2)), axis=0)

    def residuals(th, c=cum):
        res, jac = np.zeros(3 * N), np.zeros((3 * N, n))
        whitened_residuals(th, z, pitch, roll, att, rates, c, tk, 100.0, np.zeros(2),
                           -1, -1, res, jac, np.zeros(N), -1, a)
        return res, jac

    res0, jac = residuals(theta)
    for j in (a, a + 1):
        e = np.zeros(n)
        e[j] = 1e-7
        fd = (residuals(theta + e)[0] - residuals(theta - e)[0]) / 2e-7
        np.testing.assert_allclose(jac[:, j], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    # an offset at sample k moves that sample's residual as the state would
    moved = theta.copy()
    moved[a] += cum[-1, 3]
    k_last = slice(3 * (N - 1), 3 * N)
    c0 = cum.copy()
    c0[:, 3:5] = 0.0
    c0[-1, 4] = cum[-1, 4]
    r_shift = residuals(moved, c0)[0]
    np.testing.assert_allclose(r_shift[k_last], res0[k_last], rtol=1e-9, atol=1e-9)
    assert not np.allclose(residuals(theta, np.zeros((N, 5)))[0], res0)


def _gm_world(tmp_path: Path) -> Path:
    """seed-paper's flight with textbook sensors, except the attitude reference: white
    0.02° plus a Gauss–Markov error of GM_SIGMA_DEG over GM_TAU_S."""
    text = (_SCENARIO_DIR / "textbook.toml").read_text(encoding="utf-8")
    old = '[ins]\npreset = "ideal"\nattitude_noise_deg = 0.05'
    assert old in text
    text = text.replace(old, f'[ins]\npreset = "ideal"\nattitude_noise_deg = 0.02\n'
                             f'attitude_gm_sigma_deg = {GM_SIGMA_DEG}\n'
                             f'attitude_gm_tau_s = {GM_TAU_S}')
    out = tmp_path / "gm.toml"
    out.write_text(text, encoding="utf-8")
    return out


@pytest.fixture(scope="module")
def gm_runs(tmp_path_factory):
    """Heading errors and σ after 5 min of 12-min flights, with and without the states, over
    12 seeds."""
    scn = _gm_world(tmp_path_factory.mktemp("gm"))
    base = dict(attitude_noise_deg=0.02, attitude_error_sigma_deg=GM_SIGMA_DEG,
                attitude_error_tau_s=GM_TAU_S)
    out: dict[bool, list[tuple[np.ndarray, np.ndarray]]] = {True: [], False: []}
    for seed in range(12):
        rec = simulate(scn, seed=seed, minutes=12.0)
        inp = prepare_inputs(rec)
        truth = np.radians(rec.column("true_heading_mag_deg"))
        keep = rec.time_s - rec.time_s[0] >= 300.0
        for on in (True, False):
            r = run_filter(inp, FilterConfig(attitude_errors=on, **base))
            e = wrap_angle(r.x[:, 0] - truth)[keep]
            out[on].append((e, r.sigma[keep, 0]))
    return out


def _nees_per_run(runs):
    return np.array([np.mean((e / s) ** 2) for e, s in runs])


def test_heading_nees_is_consistent_with_the_states(gm_runs):
    """Each flight's time-averaged NEES is one draw of a slowly varying error: over 12 flights
    their mean is compared with the 99 % band of a χ² of 12 degrees of freedom (the
    conservative count: one independent error per flight)."""
    on = _nees_per_run(gm_runs[True])
    lo, hi = chi2.ppf([0.005, 0.995], on.size) / on.size
    assert lo <= on.mean() <= hi, (on, lo, hi)


def test_heading_nees_without_the_states_is_overconfident(gm_runs):
    on = _nees_per_run(gm_runs[True])
    off = _nees_per_run(gm_runs[False])
    hi = chi2.ppf(0.995, off.size) / off.size
    assert off.mean() > hi, off
    assert off.mean() > 4.0 * on.mean(), (off, on)
    # and the states cost no accuracy beyond what 12 flights can resolve (measured over 24
    # flights of 15 min: 0.259° with them, 0.284° without; one flight's error is one draw of
    # the slowly varying tilt, so 12 flights' RMSE scatter by about 1/√24 each)
    rms = {k: math.sqrt(np.mean(np.concatenate([e for e, _ in v]) ** 2))
           for k, v in gm_runs.items()}
    assert rms[True] <= 1.2 * rms[False], rms


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="attitude_error"):
        FilterConfig(attitude_error_sigma_deg=0.0)
    with pytest.raises(ValueError, match="attitude_error"):
        FilterConfig(attitude_error_tau_s=-1.0)
    assert FilterConfig().layout.attitude_error
    assert not FilterConfig(kind="ekf").layout.attitude_error


def test_window_fit_holds_or_walks_the_attitude_errors(tmp_path):
    """By default the start-window fit holds the two states at zero (the anchor the filter
    continues from has them at zero, their σ from the covariance pass); with
    ``attitude_errors_in_window`` it fits them as random walks over the window."""
    from magheading.estimation.engine import Engine

    rec = simulate(_gm_world(tmp_path), seed=1, minutes=3.0)
    inp = prepare_inputs(rec)
    ref = run_filter(inp, FilterConfig())
    end = int(np.flatnonzero(ref.warmup)[-1]) + 1  # rows of the window
    anchors = {}
    for walk in (False, True):
        cfg = FilterConfig(attitude_errors_in_window=walk)
        eng = Engine(cfg)
        st, _ = eng.run(eng.initial_state(inp), inp, 0, end)
        assert st.window is None  # the window has been fitted
        anchors[walk] = (st.x.copy(), np.sqrt(np.diag(st.P)))
    a = FilterConfig().layout.attitude_error_index
    x_held, s_held = anchors[False]
    x_walk, s_walk = anchors[True]
    assert np.all(x_held[a:a + 2] == 0.0)
    assert np.all(np.abs(x_walk[a:a + 2]) > 1e-7)
    for s in (s_held, s_walk):
        assert np.all(s[a:a + 2] > 0.0)
        assert np.all(s[a:a + 2] <= math.radians(0.03) * (1 + 1e-9))


def test_window_fit_refuses_walk_rates_of_the_wrong_length():
    from magheading.estimation.batch import fit_window

    n = 17
    with pytest.raises(ValueError, match="walk_rates needs 5"):
        fit_window(np.zeros(n), np.eye(n), np.zeros((4, 3)), np.zeros(4), np.zeros(4),
                   np.zeros((4, 2)), np.zeros((4, 3)), np.zeros((4, 3)), np.arange(4.0), 1.0,
                   np.zeros(2), knot_spacing_s=1.0, walk_rates=np.ones(3), att_idx=15)
