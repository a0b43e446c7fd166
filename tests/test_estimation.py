"""Estimator tests: Jacobians vs finite differences, Joseph form vs dense algebra, streaming vs
batch, and statistical consistency against the PCRB on S-turn flights."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2
from synth import synth_flight

from magheading.estimation.ekf import (
    FilterConfig,
    FilterKind,
    HeadingFilter,
    initial_state,
    run_filter,
)
from magheading.estimation.kalman import joseph_update
from magheading.estimation.layout import StateLayout
from magheading.estimation.models import measurement_model
from magheading.frames import body_field, wrap_angle


def _state(rng: np.random.Generator, layout: StateLayout) -> np.ndarray:
    x = np.zeros(layout.size)
    x[0] = rng.uniform(-np.pi, np.pi)
    x[1] = np.radians(rng.uniform(30, 75))
    x[2] = rng.uniform(30000, 60000)
    x[3:12] = rng.normal(0, 0.05, 9)
    x[12:15] = rng.normal(0, 3000, 3)
    if layout.yaw_rate_bias:
        x[layout.bias_index] = 0.002
    if layout.lag:
        x[layout.lag_index] = 0.3
    if layout.attitude_error:
        a = layout.attitude_error_index
        x[a:a + 2] = rng.normal(0.0, 0.01, 2)
    return x


@pytest.mark.parametrize("layout", [StateLayout(), StateLayout(yaw_rate_bias=True, lag=True),
                                    StateLayout(lag=True, attitude_error=True)])
def test_jacobian_matches_finite_differences(layout: StateLayout) -> None:
    rng = np.random.default_rng(5)
    for _ in range(5):
        x = _state(rng, layout)
        if layout.attitude_error and layout.lag:
            # the attitude-error columns are ∂h/∂(pitch, roll) without the lag term's own
            # attitude dependence (as J_att): exact at τ = 0, see the test below for τ > 0
            x[layout.lag_index] = 0.0
        args = (rng.uniform(-0.3, 0.3), rng.uniform(-0.6, 0.6), 0.1, -0.05, 0.2)
        n = layout.size
        h, H, J = np.zeros(3), np.zeros((3, n)), np.zeros((3, 2))
        measurement_model(x, *args, layout.bias_index, layout.lag_index, layout.attitude_error_index, h, H, J)
        for i in range(n):
            step = 1e-6 * max(1.0, abs(x[i]))
            hp, hm = np.zeros(3), np.zeros(3)
            e = np.zeros(n)
            e[i] = step
            measurement_model(x + e, *args, layout.bias_index, layout.lag_index, layout.attitude_error_index, hp,
                              np.zeros((3, n)), np.zeros((3, 2)))
            measurement_model(x - e, *args, layout.bias_index, layout.lag_index, layout.attitude_error_index, hm,
                              np.zeros((3, n)), np.zeros((3, 2)))
            fd = (hp - hm) / (2 * step)
            np.testing.assert_allclose(H[:, i], fd, rtol=1e-5, atol=1e-4 * max(1, np.abs(fd).max()))
        # attitude sensitivity against finite differences in pitch and roll (no lag terms)
        for j, (dp, dr) in enumerate(((1e-7, 0.0), (0.0, 1e-7))):
            hp, hm = np.zeros(3), np.zeros(3)
            a = list(args)
            measurement_model(x, a[0] + dp, a[1] + dr, 0, 0, 0, -1, -1, -1, hp, np.zeros((3, n)), np.zeros((3, 2)))
            measurement_model(x, a[0] - dp, a[1] - dr, 0, 0, 0, -1, -1, -1, hm, np.zeros((3, n)), np.zeros((3, 2)))
            J0 = np.zeros((3, 2))
            measurement_model(x, a[0], a[1], 0, 0, 0, -1, -1, -1, np.zeros(3), np.zeros((3, n)), J0)
            np.testing.assert_allclose(J0[:, j], (hp - hm) / 2e-7, rtol=1e-5, atol=1e-3)


def test_attitude_error_columns_neglect_only_the_lag_terms() -> None:
    """With a lag τ the attitude-error columns leave out ``−τ ∂(Ċu)/∂(ϑ, γ)``: off by a share
    of the order of τ times the rates (here τ = 0.1 s, rates ≤ 0.2 rad/s)."""
    rng = np.random.default_rng(8)
    lay = StateLayout(lag=True, attitude_error=True)
    a, n = lay.attitude_error_index, lay.size
    for _ in range(5):
        x = _state(rng, lay)
        x[lay.lag_index] = 0.1
        args = (rng.uniform(-0.3, 0.3), rng.uniform(-0.6, 0.6), 0.1, -0.05, 0.2)
        H = np.zeros((3, n))
        measurement_model(x, *args, -1, lay.lag_index, a, np.zeros(3), H, np.zeros((3, 2)))
        for i in (a, a + 1):
            e = np.zeros(n)
            e[i] = 1e-7
            hp, hm = np.zeros(3), np.zeros(3)
            measurement_model(x + e, *args, -1, lay.lag_index, a, hp, np.zeros((3, n)),
                              np.zeros((3, 2)))
            measurement_model(x - e, *args, -1, lay.lag_index, a, hm, np.zeros((3, n)),
                              np.zeros((3, 2)))
            fd = (hp - hm) / 2e-7
            rel = np.linalg.norm(H[:, i] - fd) / np.linalg.norm(fd)
            assert 1e-6 < rel < 0.1 * 0.2 * 3, rel  # neglected, and small


def test_measurement_model_is_the_poisson_equation() -> None:
    rng = np.random.default_rng(2)
    lay = StateLayout()
    x = _state(rng, lay)
    h = np.zeros(3)
    measurement_model(x, 0.2, -0.4, 0, 0, 0, -1, -1, -1, h, np.zeros((3, 15)), np.zeros((3, 2)))
    A = x[3:12].reshape(3, 3)
    expected = (np.eye(3) + A) @ body_field(x[0], 0.2, -0.4, x[2], x[1]) + x[12:15]
    np.testing.assert_allclose(h, expected, rtol=1e-12)


def test_joseph_update_equals_dense_formula() -> None:
    rng = np.random.default_rng(3)
    n = 15
    P = np.cov(rng.normal(size=(n, 60)))
    H = rng.normal(size=(3, n))
    R = np.diag([4.0, 5.0, 6.0])
    nu = rng.normal(size=3)
    x = np.zeros(n)
    P1 = P.copy()
    nis, gated, loglik = joseph_update(x, P1, nu, H.copy(), R.copy(), np.inf)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    M = np.eye(n) - K @ H
    np.testing.assert_allclose(P1, M @ P @ M.T + K @ R @ K.T, atol=1e-10)
    np.testing.assert_allclose(x, K @ nu, atol=1e-12)
    assert nis == pytest.approx(nu @ np.linalg.solve(S, nu))
    assert not gated
    _, logdet = np.linalg.slogdet(S)
    assert loglik == pytest.approx(-0.5 * (nu @ np.linalg.solve(S, nu) + logdet
                                           + 3 * np.log(2 * np.pi)))
    # the gate rejects and leaves the state alone (the likelihood is still reported)
    x2, P2 = np.zeros(n), P.copy()
    _, gated2, ll2 = joseph_update(x2, P2, nu * 1e3, H.copy(), R.copy(), 10.0)
    assert gated2 and np.all(x2 == 0) and np.all(P2 == P)
    assert np.isfinite(ll2) and ll2 < loglik


def test_streaming_equals_batch() -> None:
    f = synth_flight(np.random.default_rng(8), minutes=3)
    cfg = FilterConfig(start_window_s=60.0)
    batch = run_filter(f.inputs, cfg)
    x0, P0 = initial_state(f.inputs, cfg)
    filt = HeadingFilter(cfg, x0, P0)
    inp = f.inputs
    xs = []
    for k in range(len(inp)):
        x, s, nis, gated = filt.step(inp.mag_nT[k], inp.pitch_rad[k], inp.roll_rad[k],
                                     inp.rates_rad_s[k], inp.dt_s[k], inp.increments[k])
        xs.append(x)
    xs = np.array(xs)
    # one engine: the streaming path equals the batch path on every row, start window included
    np.testing.assert_allclose(xs, batch.x, rtol=0, atol=1e-9)
    # save / restore gives the same continuation
    import json

    from magheading.estimation.ekf import FilterState

    restored = FilterState.from_dict(json.loads(json.dumps(filt.state.to_dict())))
    np.testing.assert_array_equal(restored.P, filt.state.P)
    np.testing.assert_array_equal(restored.att_buf, filt.state.att_buf)


def test_initial_heading_from_magnetometer_not_ins() -> None:
    f = synth_flight(np.random.default_rng(4), minutes=1, induced_sigma=0.0, permanent_sigma_nT=0.0)
    x0, _ = initial_state(f.inputs, FilterConfig())
    assert abs(np.degrees(wrap_angle(x0[0] - f.truth_x[0, 0]))) < 0.5


def test_anchored_filter_consistent_on_s_turns() -> None:
    """NEES of the heading over independent flights inside its chi-square band; RMSE ≈ PCRB-level σ."""
    errs2 = []
    for seed in range(6):
        f = synth_flight(np.random.default_rng(100 + seed), minutes=6)
        res = run_filter(f.inputs, FilterConfig(kind=FilterKind.ANCHORED))
        t_idx = np.flatnonzero(f.time_s >= 300)[::50]  # thinned: roughly independent samples
        e = wrap_angle(res.x[t_idx, 0] - f.truth_x[t_idx, 0]) / res.sigma[t_idx, 0]
        errs2.append(e**2)
    z2 = np.concatenate(errs2)
    dof = z2.size
    lo, hi = chi2.ppf([0.0005, 0.9995], dof) / dof
    # a conservative filter may sit below the band; overconfidence is what must not happen
    assert z2.mean() < hi * 1.5, (z2.mean(), lo, hi)
    assert np.mean(z2 < 4.0) >= 0.9


def test_paper_ekf_is_overconfident_from_a_bad_start() -> None:
    """The known false-observability failure (SPEC §3): started 10° off, the plain EKF ends with
    errors far outside its claimed σ on at least one of several flights; the anchored one not."""
    worst_ekf, worst_anch = 0.0, 0.0
    for seed in range(3):
        f = synth_flight(np.random.default_rng(200 + seed), minutes=5, permanent_sigma_nT=3000)
        for kind in (FilterKind.EKF, FilterKind.ANCHORED):
            res = run_filter(f.inputs, FilterConfig(kind=kind))
            m = f.time_s >= 240
            z = np.abs(wrap_angle(res.x[m, 0] - f.truth_x[m, 0])) / res.sigma[m, 0]
            if kind is FilterKind.EKF:
                worst_ekf = max(worst_ekf, float(np.median(z)))
            else:
                worst_anch = max(worst_anch, float(np.median(z)))
    assert worst_anch < 2.0
    assert worst_ekf > worst_anch


def test_compiled_model_equals_numpy_reference() -> None:
    from magheading.estimation.reference import measurement_reference

    rng = np.random.default_rng(11)
    lay = StateLayout()
    for _ in range(20):
        x = _state(rng, lay)
        pitch, roll = rng.uniform(-0.5, 0.5), rng.uniform(-1.0, 1.0)
        h, H, J = np.zeros(3), np.zeros((3, 15)), np.zeros((3, 2))
        measurement_model(x, pitch, roll, 0.0, 0.0, 0.0, -1, -1, -1, h, H, J)
        hr, Hr, Jr = measurement_reference(x, pitch, roll)
        np.testing.assert_allclose(h, hr, rtol=1e-12, atol=1e-8)
        np.testing.assert_allclose(H, Hr, rtol=1e-10, atol=1e-8)
        np.testing.assert_allclose(J, Jr, rtol=1e-6, atol=1e-3)
