"""RTS smoother: exact against the batch information form, better than the filter, consistent."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from dense_reference import dense_smoother
from scipy.stats import chi2

from magheading.analysis.bounds import truth_states
from magheading.estimation.ekf import FilterConfig, initial_state
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.layout import HEADING, INDUCED, PERMANENT
from magheading.estimation.smoother import (
    Linearization,
    SmootherOptions,
    prior_path,
    smooth,
)
from magheading.frames import wrap_angle
from magheading.scenario import simulate

_SCENARIO_DIR = Path(__file__).resolve().parents[1] / "magheading" / "scenarios"


@pytest.fixture(scope="module")
def short_inputs():
    rec = simulate("textbook", seed=5, minutes=0.5)  # exact identities: the ideal world
    return rec, prepare_inputs(rec)


@pytest.mark.parametrize("bias", [False, True])
def test_fixed_linearization_equals_batch_information_form(short_inputs, bias):
    """Linear-Gaussian case: RTS means and covariances equal the dense MAP solution."""
    _, inp = short_inputs
    N = 40
    sub = replace(inp, **{f: getattr(inp, f)[:N] for f in
                          ("time_s", "dt_s", "mag_nT", "pitch_rad", "roll_rad", "rates_rad_s",
                           "increments")})
    cfg = FilterConfig(gate_probability=1.0, jacobian_attitude_window_s=0.0, yaw_rate_bias=bias,
                       steady_tilt_deg=0.0, adaptive_noise=False,  # linear-Gaussian case
                       heading_rw_deg_rts=0.5, induced_rw_rts=1e-3, permanent_rw_nT_rts=5.0,
                       lag=False, heading_turn_rw_deg_rtdeg=0.0)
    x0, P0 = initial_state(sub, cfg)
    res = smooth(sub, cfg, SmootherOptions(linearization=Linearization.FIXED,
                                           keep_covariance=True), x0=x0, P0=P0)
    path = prior_path(sub, x0, cfg.layout.bias_index)
    mean, covs = dense_smoother(sub, cfg, x0, P0, path)
    assert res.P is not None
    for k in (0, N // 2, N - 1):
        scale = np.sqrt(np.outer(np.diag(covs[k]), np.diag(covs[k])))
        # 1e-5: the dense solve's own rounding (the attitude-error states' Gauss–Markov steps
        # put 1/(σ²(1 − φ²)) ≈ 1e9 beside unit entries of the scaled information matrix)
        np.testing.assert_allclose(res.P[k] / scale, covs[k] / scale, atol=1e-5)
    err = res.x - mean
    err[:, HEADING] = wrap_angle(err[:, HEADING])
    assert np.max(np.abs(err / res.sigma)) < 1e-5
    # the filter at the last sample is the smoother there; earlier the smoother knows more
    np.testing.assert_allclose(res.sigma[-1], res.sigma_filtered[-1], rtol=1e-9)
    assert np.all(res.sigma[0] <= res.sigma_filtered[0] * (1 + 1e-9))
    assert res.sigma[0, INDUCED].sum() < 0.9 * res.sigma_filtered[0, INDUCED].sum()


@pytest.mark.parametrize("lin", [Linearization.EKF, Linearization.RELINEARIZED])
def test_checkpointed_storage_gives_the_same_result(short_inputs, lin):
    _, inp = short_inputs
    cfg = FilterConfig(start_window_s=10.0)
    full = smooth(inp, cfg, SmootherOptions(linearization=lin))
    ck = smooth(inp, cfg, SmootherOptions(linearization=lin, checkpoint_every=37))
    np.testing.assert_allclose(ck.x, full.x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ck.sigma, full.sigma, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ck.P_first, full.P_first, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(ck.gated, full.gated)


def _clean_scenario(tmp_path: Path) -> Path:
    """seed-paper's manoeuvres with the ideal sensors of `textbook`, without anomaly and daily
    variation (4 minutes are used): the filter's model (constant coefficients, model field) is
    then exactly right."""
    text = (_SCENARIO_DIR / "textbook.toml").read_text(encoding="utf-8")
    a, b = text.index("[anomaly]"), text.index("[carrier]")
    out = tmp_path / "clean.toml"
    out.write_text(text[:a] + text[b:], encoding="utf-8")
    return out


def test_smoothed_coefficients_beat_filter_at_start_and_are_consistent(tmp_path):
    """Over 6 seeds: smoothed coefficient errors at 10 s are much smaller than the filter's, and
    the smoothed NEES of (heading, a…k, P, Q, R) at the first sample lies in the χ²(13·6) band."""
    scn = _clean_scenario(tmp_path)
    # the clean scenario's coefficients are constant: a near-zero coefficient random walk is
    # its model (the defaults let them drift as real installations do); its attitude reference
    # has white noise only, so no attitude-error states either
    cfg = FilterConfig(inclination_rw_deg_rts=1e-4, field_rw_nT_rts=0.01, start_window_s=60.0,
                       induced_rw_rts=1e-6, permanent_rw_nT_rts=0.05, attitude_errors=False)
    seeds = range(1, 7)
    nees = 0.0
    sq_s = sq_f = 0.0
    idx = np.r_[HEADING, np.arange(INDUCED.start, PERMANENT.stop)]
    prior = np.r_[[0.1] * 9, [5000.0] * 3]
    k10 = 100
    for seed in seeds:
        rec = simulate(scn, seed=seed, minutes=4.0)
        inp = prepare_inputs(rec)
        xt = truth_states(rec)
        r = smooth(inp, cfg)
        e = r.x[0, idx] - xt[0, idx]
        e[0] = wrap_angle(e[0])
        nees += float(e @ np.linalg.solve(r.P_first[np.ix_(idx, idx)], e))
        es = (r.x[k10, 3:15] - xt[k10, 3:15]) / prior
        ef = (r.x_filtered[k10, 3:15] - xt[k10, 3:15]) / prior
        sq_s += float(es @ es)
        sq_f += float(ef @ ef)
    dof = idx.size * len(seeds)
    lo, hi = chi2.ppf([0.001, 0.999], dof)
    assert lo < nees < hi, f"smoothed NEES {nees:.1f} outside [{lo:.1f}, {hi:.1f}] (dof {dof})"
    assert sq_s < 0.1 * sq_f, (sq_s, sq_f)


def test_options_validated():
    with pytest.raises(ValueError, match="passes"):
        SmootherOptions(passes=0)
    with pytest.raises(ValueError, match="checkpoint"):
        SmootherOptions(checkpoint_every=-1)
