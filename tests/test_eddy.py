"""The eddy-current block of the Tolles–Lawson model as states (``FilterConfig.eddy_currents``).

A conducting airframe near the sensor carries currents proportional to the rate of change of
the field it sees, and they add a field ``E·ḣ_E`` (``E`` 3×3, s; ``ḣ_E`` the body-frame rate
of change of the Earth field).  The lag state models one number of that kind (a common time
constant or delay); with the 9 eddy states the filter fits the whole 3×3 term.

Checked here: the measurement Jacobian in the new columns (and the heading, inclination, field
and rate-bias columns that move with them) against central differences; that the states enter
the estimate table and the live log; bad configurations refused; and, statistically over
seeds of a flight with a strong eddy matrix (a few hundredths of a second: hundreds of nT at a
roll-in), that with the states the heading NEES lies in its band, without them far above it,
the error several times smaller, and the cross terms of ``E`` (which the lag state cannot
absorb) recovered to within a few tenths of their size.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from magheading.estimation.config import FilterConfig
from magheading.estimation.eddy import eddy_evidence
from magheading.estimation.ekf import run_filter
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.layout import EDDY_LABELS, StateLayout
from magheading.estimation.models import measurement_model
from magheading.estimation.output import EDDY_COLUMNS
from magheading.frames import wrap_angle
from magheading.live.loop import estimate_columns
from magheading.scenario import simulate

_SCENARIO_DIR = Path(__file__).resolve().parents[1] / "magheading" / "scenarios"
#: A strong eddy matrix, s (each run adds N(0, 0.005²) to every entry).
EDDY_S = ((0.030, 0.010, -0.005), (-0.008, 0.020, 0.012), (0.006, -0.010, 0.040))
SEEDS = 8
OFF_DIAGONAL = [3 * i + j for i in range(3) for j in range(3) if i != j]


def _model(x, layout, args):
    h, H, J = np.zeros(3), np.zeros((3, layout.size)), np.zeros((3, 2))
    measurement_model(x, *args, layout.bias_index, layout.lag_index,
                      layout.attitude_error_index, h, H, J, layout.eddy_index)
    return h, H


def test_measurement_jacobian_with_the_eddy_block_matches_finite_differences():
    lay = StateLayout(yaw_rate_bias=True, lag=True, eddy=True)
    rng = np.random.default_rng(4)
    x = np.zeros(lay.size)
    x[0], x[1], x[2] = 0.7, math.radians(70.0), 50_000.0
    x[3:12] = rng.normal(0.0, 0.03, 9)
    x[12:15] = rng.normal(0.0, 2000.0, 3)
    x[lay.bias_index] = 0.01
    x[lay.lag_index] = 0.12
    x[lay.block("eddy").slice] = rng.normal(0.0, 0.01, 9)
    args = (0.2, -0.3, 0.15, 0.05, -0.2)  # pitch, roll (rad); heading, pitch, roll rates
    h, H = _model(x, lay, args)
    for j in range(lay.size):
        d = 1e-6 * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += d
        xm[j] -= d
        fd = (_model(xp, lay, args)[0] - _model(xm, lay, args)[0]) / (2 * d)
        np.testing.assert_allclose(H[:, j], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max() + 1e-9,
                                   err_msg=lay.labels[j])
    # the block adds E·r, r the lag term's regressor: with E = −τ I it cancels the lag term
    # up to (I + A), which the eddy term does not carry
    x0 = x.copy()
    x0[lay.block("eddy").slice] = 0.0
    h0, H0 = _model(x0, lay, args)
    r = -H0[:, lay.lag_index]  # (I + A) r
    A = x[3:12].reshape(3, 3)
    np.testing.assert_allclose(h - h0, x[lay.block("eddy").slice].reshape(3, 3)
                               @ np.linalg.solve(np.eye(3) + A, r), rtol=1e-9)


def test_eddy_states_are_in_the_layout_the_table_and_the_live_log():
    cfg = FilterConfig(eddy_currents=True)
    lay = cfg.layout
    assert lay.block("eddy").labels == EDDY_LABELS
    assert lay.eddy_index == lay.lag_index + 1
    assert np.all(cfg.q_rate[lay.block("eddy").slice] == 0.0)
    cols = estimate_columns(lay)
    for c in EDDY_COLUMNS:
        assert c in cols and f"{c}_sigma" in cols
    assert not any(c in estimate_columns(FilterConfig().layout) for c in EDDY_COLUMNS)
    from magheading.estimation.api import EstimateOptions, estimate

    rec = simulate("textbook", seed=1, minutes=2.0)
    fr = estimate(rec, EstimateOptions(config=cfg)).frame
    for c in EDDY_COLUMNS:
        assert np.all(np.isfinite(fr[c])) and np.all(fr[f"{c}_sigma"] > 0)
    # the prior σ at the first row, shrunk by the manoeuvres at the end
    assert fr[f"{EDDY_COLUMNS[1]}_sigma"].iloc[0] == pytest.approx(cfg.eddy_sigma0_s, rel=0.2)
    assert fr[f"{EDDY_COLUMNS[1]}_sigma"].iloc[-1] < 0.5 * cfg.eddy_sigma0_s


def test_config_refuses_bad_eddy_settings():
    with pytest.raises(ValueError, match="lag state"):
        FilterConfig(eddy_currents=True, lag=False)
    with pytest.raises(ValueError, match="eddy_sigma0_s"):
        FilterConfig(eddy_sigma0_s=0.0)
    with pytest.raises(ValueError, match="eddy_rw_s_rts"):
        FilterConfig(eddy_rw_s_rts=-1.0)


def _eddy_world(tmp_path: Path) -> Path:
    """The textbook flight (ideal sensors) with a strong eddy matrix."""
    text = (_SCENARIO_DIR / "textbook.toml").read_text(encoding="utf-8")
    assert "[carrier.eddy]" not in text and "\n[fluxgate]" in text
    rows = ", ".join("[" + ", ".join(f"{v:.3f}" for v in row) + "]" for row in EDDY_S)
    text = text.replace("\n[fluxgate]", f"\n[carrier.eddy]\ncoefficients_s = [{rows}]\n"
                                        "sigma_s = 0.005\n\n[fluxgate]", 1)
    out = tmp_path / "eddy.toml"
    out.write_text(text, encoding="utf-8")
    return out


@pytest.fixture(scope="module")
def eddy_runs(tmp_path_factory):
    """Heading errors and σ after 5 min of 12-min flights with and without the eddy states
    (ideal INS: the attitude-error states off, as its model), and the final eddy estimates
    against the run's drawn matrix."""
    scn = _eddy_world(tmp_path_factory.mktemp("eddy"))
    out: dict[bool, list[tuple[np.ndarray, np.ndarray]]] = {True: [], False: []}
    z_cross, err, truth_cross, wald = [], [], [], []
    for seed in range(SEEDS):
        rec = simulate(scn, seed=seed, minutes=12.0)
        truth_E = np.asarray(rec.meta["generator"]["carrier"]["eddy_coefficients_s"]).ravel()
        inp = prepare_inputs(rec)
        truth = np.radians(rec.column("true_heading_mag_deg"))
        keep = rec.time_s - rec.time_s[0] >= 300.0
        if seed < 3:
            wald.append(eddy_evidence(inp, FilterConfig(attitude_errors=False)))
        for on in (True, False):
            cfg = FilterConfig(eddy_currents=on, attitude_errors=False)
            r = run_filter(inp, cfg)
            e = wrap_angle(r.x[:, 0] - truth)[keep]
            out[on].append((e, r.sigma[keep, 0]))
            if on:
                j = cfg.layout.eddy_index
                est, sig = r.x[-1, j:j + 9], r.sigma[-1, j:j + 9]
                z_cross.append(((est - truth_E) / sig)[OFF_DIAGONAL])
                err.append((est - truth_E)[OFF_DIAGONAL])
                truth_cross.append(truth_E[OFF_DIAGONAL])
    return out, np.array(err), np.array(truth_cross), np.array(z_cross), wald


def _nees_per_run(runs):
    return np.array([np.mean((e / s) ** 2) for e, s in runs])


def test_heading_nees_is_consistent_with_the_eddy_states(eddy_runs):
    """Each flight's mean NEES is one draw of a slowly varying error: their mean over the
    seeds against the 99 % band of χ²(SEEDS)/SEEDS (one independent error per flight)."""
    runs = eddy_runs[0]
    on = _nees_per_run(runs[True])
    lo, hi = chi2.ppf([0.005, 0.995], on.size) / on.size
    assert lo <= on.mean() <= hi, (on, lo, hi)


def test_without_the_eddy_states_the_heading_is_worse_and_overconfident(eddy_runs):
    runs = eddy_runs[0]
    off = _nees_per_run(runs[False])
    hi = chi2.ppf(0.995, off.size) / off.size
    assert off.mean() > hi, off
    rms = {k: math.sqrt(np.mean(np.concatenate([e for e, _ in v]) ** 2))
           for k, v in runs.items()}
    # measured over 8 seeds: 0.053° with the states, 0.27° without
    assert rms[True] < 0.5 * rms[False], rms


def test_cross_terms_of_the_eddy_matrix_are_recovered(eddy_runs):
    """The six off-diagonal entries (the diagonal shares its direction with the lag state) at
    the end of the flights, pooled over the seeds.

    Their regressor is built from differenced attitude (0.05° white noise: about 0.7 °/s of
    rate noise at 10 Hz), shrunk towards zero by that noise; what the shrinkage leaves is an
    errors-in-variables bias of about 1–2 σ (measured over 8 seeds: mean squared normalized
    error 2.2; 140 without the shrinkage).  So the test asks for most of the cross terms
    (RMS error under 0.4 of their RMS; measured 0.28) and for errors of that order of σ, not
    for the χ² band."""
    _, err, truth, z, _ = eddy_runs
    assert math.sqrt(np.mean(err**2)) < 0.4 * math.sqrt(np.mean(truth**2)), (err, truth)
    assert float(np.mean(z**2)) < 4.0, z


def test_the_start_window_tells_an_eddy_field_from_none(eddy_runs):
    """:func:`eddy_evidence` (the Wald test of ``E = 0`` at the window's end, 99 %): supported
    on the strong-eddy flights, not on the ideal textbook flight (measured 907–1740 against
    2.3–4.7; quantile 21.7)."""
    strong = eddy_runs[4]
    assert all(ev.supported for ev in strong), [ev.wald for ev in strong]
    for seed in range(3):
        ev = eddy_evidence(prepare_inputs(simulate("textbook", seed=seed, minutes=2.5)),
                           FilterConfig(attitude_errors=False))
        assert not ev.supported, (seed, ev.wald)
        assert ev.eddy_s.shape == (3, 3) and np.all(ev.eddy_sigma_s > 0)
    with pytest.raises(ValueError, match="window_s"):
        eddy_evidence(prepare_inputs(simulate("textbook", seed=0, minutes=0.5)), window_s=0.0)


def test_estimate_reports_the_evidence_on_request(tmp_path):
    """``EstimateOptions(eddy_evidence=True)`` (``estimate --eddy-evidence``): the robust
    pipeline's summary carries the test of the first start window; refused for the EKF."""
    from magheading.estimation.api import EstimateOptions, Method
    from magheading.pipeline import estimate_robust

    strong = estimate_robust(simulate(_eddy_world(tmp_path), seed=1, minutes=2.5),
                             EstimateOptions(eddy_evidence=True)).summary["eddy_evidence"]
    none = estimate_robust(simulate("textbook", seed=1, minutes=2.5),
                           EstimateOptions(eddy_evidence=True)).summary["eddy_evidence"]
    assert strong["supported"] and strong["wald"] > strong["wald_threshold"]
    assert not none["supported"] and none["wald"] < none["wald_threshold"]
    assert np.asarray(strong["eddy_s"]).shape == (3, 3)
    assert "eddy_evidence" not in estimate_robust(simulate("textbook", seed=1, minutes=2.5),
                                                  EstimateOptions()).summary
    with pytest.raises(ValueError, match="eddy-evidence"):
        EstimateOptions(kind=Method.EKF, eddy_evidence=True)
