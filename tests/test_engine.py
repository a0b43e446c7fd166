"""One engine (issue "One filter engine"): every path that should give the plain filter gives it,
every online method is causal, and the engine's state saves and restores exactly."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from magheading.checkpoint import estimate_checkpointed
from magheading.estimation.api import EstimateOptions, Method, estimate, estimate_inputs
from magheading.estimation.changes import SwitchingConfig, start_filter
from magheading.estimation.config import FilterConfig, FilterKind
from magheading.estimation.detectors import run_cusum, run_glr, run_known_time
from magheading.estimation.ekf import HeadingFilter, run_filter
from magheading.estimation.engine import Engine, FilterState, Sample
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.switching import run_switching
from magheading.scenario import idealized, simulate

TOL = 1e-9
#: change detectors that cannot fire here (the comparison is with the plain filter)
QUIET = dict(cusum_threshold=1e12, glr_threshold=1e12, threshold=0.999999, disturbance=False)


class Stop(RuntimeError):
    pass


def _flight(scenario: str, minutes: float, ideal: bool = False):
    rec = simulate(idealized(scenario) if ideal else scenario, seed=3, minutes=minutes)
    return rec, prepare_inputs(rec)


@pytest.fixture(scope="module", params=["textbook", "level-cruise"])
def flight(request):
    # code equivalences (every path = the plain filter): checked with the ideal sensors
    rec, inp = _flight(request.param, 4.0, ideal=True)
    cfg = FilterConfig(start_window_s=90.0)
    ref = run_filter(inp, cfg)
    return request.param, rec, inp, cfg, ref


def _close(x: np.ndarray, sigma: np.ndarray, ref, rows: slice = slice(None)) -> None:
    d = np.angle(np.exp(1j * (x[rows, 0] - ref.x[rows, 0])))
    assert np.max(np.abs(d)) < TOL
    np.testing.assert_allclose(sigma[rows, 0], ref.sigma[rows, 0], rtol=TOL, atol=0)
    np.testing.assert_allclose(x[rows, 1:], ref.x[rows, 1:], rtol=TOL, atol=TOL)


def test_estimate_table_is_the_engine_run(flight):
    _, rec, inp, cfg, ref = flight
    fr = estimate(rec, EstimateOptions(config=cfg)).frame
    x = ref.x.copy()
    x[:, 0] = np.radians(fr["heading_mag_deg"].to_numpy())
    s = ref.sigma.copy()
    s[:, 0] = np.radians(fr["heading_mag_sigma_deg"].to_numpy())
    _close(x, s, ref)


def test_streaming_step_by_step(flight):
    _, _, inp, cfg, ref = flight
    eng = Engine(cfg)
    st = eng.initial_state(inp)
    xs, ss = np.empty_like(ref.x), np.empty_like(ref.sigma)
    for k in range(len(inp)):
        if k == 700:  # save and restore through JSON mid-window and go on from the copy
            st = FilterState.from_dict(json.loads(json.dumps(st.to_dict())))
        st, info = eng.step(st, Sample.from_inputs(inp, k))
        xs[k], ss[k] = info.x, info.sigma
    _close(xs, ss, ref)
    np.testing.assert_array_equal(st.P, ref.final_state.P)


def test_heading_filter_front(flight):
    _, _, inp, cfg, ref = flight
    eng = Engine(cfg)
    st0 = eng.initial_state(inp)
    hf = HeadingFilter(cfg, st0.x, st0.P)
    xs, ss = np.empty_like(ref.x), np.empty_like(ref.sigma)
    for k in range(len(inp)):
        xs[k], ss[k], _, _ = hf.step(inp.mag_nT[k], inp.pitch_rad[k], inp.roll_rad[k],
                                     inp.rates_rad_s[k], inp.dt_s[k], inp.increments[k])
    _close(xs, ss, ref)


def test_checkpointed_and_resumed(flight, tmp_path):
    _, rec, inp, cfg, ref = flight
    opt = EstimateOptions(config=cfg)
    calls = []

    def cb(done: int, total: int) -> None:
        calls.append(done)
        if len(calls) in (2, 5):
            raise Stop

    for _ in range(2):
        with pytest.raises(Stop):
            estimate_checkpointed(rec, opt, tmp_path, every_s=17.0, progress=cb)
    fr = estimate_checkpointed(rec, opt, tmp_path, every_s=17.0, progress=cb).frame
    assert fr.shape[0] == len(inp)
    h = np.radians(fr["heading_mag_deg"].to_numpy())
    assert np.max(np.abs(np.angle(np.exp(1j * (h - ref.x[:, 0]))))) < TOL
    np.testing.assert_allclose(np.radians(fr["heading_mag_sigma_deg"].to_numpy()),
                               ref.sigma[:, 0], rtol=TOL)


@pytest.mark.parametrize("runner", [run_known_time, run_cusum, run_glr])
def test_change_detectors_without_a_change_are_the_plain_filter(flight, runner):
    _, _, inp, cfg, ref = flight
    run = runner(inp, SwitchingConfig(filter=cfg, **QUIET))
    assert run.events == []
    _close(run.x, run.sigma, ref)


def test_switching_nominal_channel_is_the_plain_filter(flight):
    _, _, inp, cfg, ref = flight
    run = run_switching(inp, SwitchingConfig(filter=cfg, **QUIET))
    assert run.events == []
    _close(run.nominal_x, run.nominal_sigma, ref)
    # the mixture differs only by the small probability of the changed structure; inside the
    # start window (the change test runs there: SwitchingConfig.detect_in_window) the model is
    # not yet identified and that probability is not small, so there the mixture stays within
    # 2σ of the nominal heading (measured on textbook: at most 1.3σ, at 21 s)
    d = np.abs(np.angle(np.exp(1j * (run.x[:, 0] - ref.x[:, 0]))))
    settled = ~ref.warmup
    assert settled.any()
    assert np.max(np.degrees(d[settled])) < 0.05
    assert np.all(d[~settled] <= 2.0 * ref.sigma[~settled, 0])


def test_monte_carlo_run_is_the_plain_filter():
    from magheading.analysis.montecarlo import CampaignSpec, run_one, simulate_run

    spec = CampaignSpec("seed-paper", runs=2, minutes=3.0, store_every_s=0.0,
                        config=FilterConfig(start_window_s=90.0))
    ds = run_one(spec, 1)
    from magheading.analysis.montecarlo import run_seed

    rec, _ = simulate_run(spec, run_seed(spec.master_seed(), 1))
    ref = run_filter(prepare_inputs(rec), spec.filter_config())
    est = ds["estimate"].sel(state="heading_mag").to_numpy()
    sig = ds["sigma"].sel(state="heading_mag").to_numpy()
    assert est.shape == ref.x[:, 0].shape
    assert np.max(np.abs(np.angle(np.exp(1j * (est - ref.x[:, 0]))))) < TOL
    np.testing.assert_allclose(sig, ref.sigma[:, 0], rtol=TOL)


def test_robust_pipeline_without_faults_is_the_plain_filter(flight):
    from magheading.pipeline import estimate_robust

    name, rec, inp, cfg, ref = flight
    res = estimate_robust(rec, EstimateOptions(config=cfg))
    fr, rep = res.frame, res.report
    assert len(fr) == len(inp)
    assert not rep.restarts, rep.lines()
    h = np.radians(fr["heading_mag_deg"].to_numpy())
    assert np.max(np.abs(np.angle(np.exp(1j * (h - ref.x[:, 0]))))) < TOL
    # the pipeline inflates σ where the innovations say so and combines the heading σ with the
    # local field's (health.local_field_sigma_deg); the filter's own σ is recoverable
    inflation = fr["sigma_inflation"].to_numpy()
    assert np.all(inflation >= 1.0)
    local = np.radians(fr["local_field_sigma_deg"].to_numpy())
    own = np.sqrt(np.radians(fr["heading_mag_sigma_deg"].to_numpy()) ** 2 - local**2)
    np.testing.assert_allclose(own / inflation, ref.sigma[:, 0], rtol=TOL)


# ------------------------------------------------------------------ causality
@pytest.fixture(scope="module")
def causal_flight():
    return _flight("seed-paper", 4.0)


N_CUT = 1500  # after the start window of 90 s at 10 Hz (also checks the anchored part)


def _perturbed(inp):
    mag = inp.mag_nT.copy()
    rng = np.random.default_rng(0)
    mag[N_CUT:] += 300.0 + 50.0 * rng.standard_normal((len(inp) - N_CUT, 3))
    return replace(inp, mag_nT=mag)


@pytest.mark.parametrize("method", ["anchored", "ekf", "switching", "cusum", "glr",
                                    "known-time"])
def test_online_methods_are_causal(causal_flight, method):
    """Perturbing the magnetometer from sample n on leaves every row before n bit-identical."""
    rec, inp = causal_flight
    cfg = FilterConfig(start_window_s=90.0)
    kind = Method.parse("anchored" if method == "known-time" else method)
    opt = EstimateOptions(kind=kind, config=cfg,
                          event_times_s=(200.0,) if method == "known-time" else ())
    a = estimate_inputs(rec, inp, opt).frame
    b = estimate_inputs(rec, _perturbed(inp), opt).frame
    before = slice(0, N_CUT)
    for c in ("heading_mag_deg", "heading_mag_sigma_deg", "a", "P_nT", "nis"):
        np.testing.assert_array_equal(a[c].to_numpy()[before], b[c].to_numpy()[before])
    # and the perturbation did reach the rows after n (the test can fail)
    assert not np.array_equal(a["P_nT"].to_numpy()[N_CUT:], b["P_nT"].to_numpy()[N_CUT:])


def test_streaming_is_causal(causal_flight):
    _, inp = causal_flight
    cfg = FilterConfig(start_window_s=90.0)
    eng = Engine(cfg)
    st = eng.initial_state(inp)
    pert = _perturbed(inp)
    st_b = st.copy()
    for k in range(N_CUT + 5):
        st, ia = eng.step(st, Sample.from_inputs(inp, k))
        st_b, ib = eng.step(st_b, Sample.from_inputs(pert, k))
        if k < N_CUT:
            np.testing.assert_array_equal(ia.x, ib.x)
    assert not np.array_equal(ia.x, ib.x)


def test_started_filter_is_shared_not_modified(causal_flight):
    _, inp = causal_flight
    cfg = FilterConfig(kind=FilterKind.ANCHORED, start_window_s=90.0)
    sf = start_filter(inp, cfg)
    before = sf.channel.state.to_dict()
    run_known_time(inp, SwitchingConfig(filter=cfg), started=sf)
    assert sf.channel.state.to_dict() == before


def test_state_from_dict_rejects_garbage():
    with pytest.raises(ValueError, match="saved filter state"):
        FilterState.from_dict({"x": [1.0]})
