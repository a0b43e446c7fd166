"""Steps of the permanent field in steady flight (switched loads; :mod:`magheading.estimation.loadstep`).

A load switched on in cruise is declared within seconds, the permanent-field estimate takes the
step, and the heading keeps its value across it; without the test the heading takes the step.
Clean flights declare nothing; the test's state saves, restores and splits like the rest of the
engine's state.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from magheading.estimation.config import FilterConfig, FilterKind
from magheading.estimation.engine import Engine, FilterState, Sample
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.layout import HEADING, PERMANENT
from magheading.estimation.loadstep import MAX_CANDIDATES
from magheading.frames import wrap_angle
from magheading.scenario import load_scenario, scenario_from_dict, simulate

ON_S = 420.0
STEP_NT = np.array([300.0, -250.0, 150.0])


def _with_load(name: str, on_s: float, step_nT: np.ndarray):
    scn = load_scenario(name)
    d = scn.spec.model_dump(mode="python")
    d["carrier"]["interference"] = [dict(on_s=on_s, off_s=1e9, field_nT=list(map(float, step_nT)),
                                         field_sigma_nT=0.0)]
    return scenario_from_dict(d, source=scn.source)


@pytest.fixture(scope="module", params=[1, 2])
def stepped(request):
    rec = simulate(_with_load("textbook", ON_S, STEP_NT), seed=request.param, minutes=9.0)
    inp = prepare_inputs(rec)
    runs = {}
    for on in (True, False):
        eng = Engine(FilterConfig(load_steps=on))
        st, out = eng.run(eng.initial_state(inp), inp)
        runs[on] = (st, out)
    return rec, inp, runs


def _heading_err_deg(rec, out) -> np.ndarray:
    return np.degrees(wrap_angle(out.x[:, HEADING]
                                 - np.radians(rec.column("true_heading_mag_deg"))))


def test_step_declared_once_within_seconds(stepped):
    rec, _, runs = stepped
    st, out = runs[True]
    t = rec.time_s[out.load_step]
    assert st.n_load_steps == len(t) == 1
    assert ON_S < t[0] < ON_S + 3.0
    assert runs[False][0].n_load_steps == 0 and not runs[False][1].load_step.any()


def test_permanent_field_takes_the_step(stepped):
    rec, _, runs = stepped
    t = rec.time_s
    for on, expect_taken in ((True, True), (False, False)):
        out = runs[on][1]
        p = out.x[:, PERMANENT]
        before = p[(t > ON_S - 20) & (t < ON_S - 1)].mean(axis=0)
        after = p[(t > ON_S + 5) & (t < ON_S + 15)].mean(axis=0)
        sig = out.sigma[(t > ON_S + 5) & (t < ON_S + 15)][:, PERMANENT].mean(axis=0)
        miss = np.abs(after - before - STEP_NT)
        if expect_taken:  # within 3 σ of the step and 10 nT of the sensor noise
            assert np.all(miss < 3 * sig + 10.0), (miss, sig)
        else:  # the slow random walk leaves most of the step to the heading
            assert np.linalg.norm(after - before) < 0.5 * np.linalg.norm(STEP_NT)


def test_heading_keeps_its_value_across_the_step(stepped):
    rec, _, runs = stepped
    t = rec.time_s
    jump = {}
    for on in (True, False):
        e = _heading_err_deg(rec, runs[on][1])
        jump[on] = abs(e[(t > ON_S + 10) & (t < ON_S + 60)].mean()
                       - e[(t > ON_S - 30) & (t < ON_S - 1)].mean())
    # the step turns the plain filter's heading by ≈ 0.3° (its component across the field)
    assert jump[False] > 0.2
    assert jump[True] < 0.25 * jump[False]


def test_clean_flight_declares_nothing():
    rec = simulate("seed-paper", seed=4, minutes=12.0)
    scn = load_scenario("seed-paper")
    assert scn.spec.carrier.interference  # the bundled flight has loads: remove them
    clean = simulate(_with_load("seed-paper", 1e8, np.zeros(3)), seed=4, minutes=12.0)
    inp = prepare_inputs(clean)
    eng = Engine(FilterConfig())
    st, out = eng.run(eng.initial_state(inp), inp)
    assert st.n_load_steps == 0
    assert rec.time_s.shape == clean.time_s.shape


def test_a_spike_is_not_a_step():
    rec = simulate("textbook", seed=5, minutes=9.0)
    inp = prepare_inputs(rec)
    k = int(np.searchsorted(rec.time_s, ON_S))
    inp.mag_nT[k] += np.array([10000.0, -10000.0, 10000.0])
    eng = Engine(FilterConfig())
    st, out = eng.run(eng.initial_state(inp), inp)
    assert st.n_load_steps == 0
    assert out.gated[k]


def test_off_for_the_papers_ekf_and_by_flag():
    assert FilterConfig().load_steps_on
    assert not FilterConfig(kind=FilterKind.EKF).load_steps_on
    assert not FilterConfig(load_steps=False).load_steps_on
    with pytest.raises(ValueError, match="load_step"):
        FilterConfig(load_step_min_s=5.0, load_step_window_s=4.0)
    with pytest.raises(ValueError, match="load_step"):
        FilterConfig(load_step_threshold=0.0)


def test_split_saved_and_restored_across_a_declaration(stepped):
    rec, inp, runs = stepped
    st_ref, out_ref = runs[True]
    k_decl = int(np.flatnonzero(out_ref.load_step)[0])
    eng = Engine(FilterConfig(load_steps=True))
    st = eng.initial_state(inp)
    xs = np.empty_like(out_ref.x)
    flags = np.zeros(len(inp), bool)
    cut = k_decl - 5  # inside the window of candidates that will declare
    st, out_a = eng.run(st, inp, 0, cut)
    xs[:cut] = out_a.x
    flags[:cut] = out_a.load_step
    st = FilterState.from_dict(json.loads(json.dumps(st.to_dict())))
    for k in range(cut, cut + 20):
        st, info = eng.step(st, Sample.from_inputs(inp, k))
        xs[k] = info.x
    st, out_b = eng.run(st, inp, cut + 20, len(inp))
    xs[cut + 20:] = out_b.x
    flags[cut + 20:] = out_b.load_step
    assert st.n_load_steps == st_ref.n_load_steps == 1
    np.testing.assert_allclose(xs[:, 1:], out_ref.x[:, 1:], rtol=1e-9, atol=1e-9)
    assert np.max(np.abs(wrap_angle(xs[:, 0] - out_ref.x[:, 0]))) < 1e-9


def test_old_states_load_without_the_test_state(stepped):
    _, inp, runs = stepped
    d = runs[True][0].to_dict()
    d.pop("load_buf")
    d.pop("load_meta")
    st = FilterState.from_dict(d)
    assert st.n_load_steps == 0
    eng = Engine(replace(FilterConfig(), load_steps=True))
    st2, info = eng.step(st, Sample.from_inputs(inp, len(inp) - 1))
    assert np.all(np.isfinite(info.x))


def test_a_long_window_fits_the_ring(stepped):
    # 20 s at 10 Hz is 200 samples: a candidate every second sample in a ring of 100
    rec, inp, _ = stepped
    eng = Engine(FilterConfig(load_step_window_s=20.0))
    st, out = eng.run(eng.initial_state(inp), inp)
    assert st.load_buf is not None and st.load_buf.shape[0] == MAX_CANDIDATES
    t = rec.time_s[out.load_step]
    assert len(t) == 1 and ON_S < t[0] < ON_S + 3.0


@pytest.mark.parametrize("seed", [1, 2])
def test_a_declaration_in_level_flight_adds_no_heading_information(seed):
    """Straight and level, the heading is limited by the coefficients' prior (SPEC §3): a
    declared step adds uncertainty to the state and can take none away.  Resetting the
    Jacobian's anchor to the estimate at the declaration (as the test first did) turned the
    geometry of the unobservable heading rotation once: on run 1 of the level-cruise campaign
    the heading σ fell from 8.5° to 5.2° within 0.2 s (the campaign's NEES 9.9), and on these
    two flights it fails this test."""
    rec = simulate(load_scenario("level-cruise"), seed=seed, minutes=6.0)  # de-icing on at 300 s
    inp = prepare_inputs(rec)
    eng = Engine(FilterConfig())
    st, out = eng.run(eng.initial_state(inp), inp)
    t = rec.time_s
    declared = t[out.load_step]
    assert declared.size >= 1 and np.any(np.abs(declared - 300.0) < 3.0), declared
    sig = np.degrees(out.sigma[:, HEADING])
    before = sig[np.searchsorted(t, 299.0)]
    after = sig[(t > 300.0) & (t < 320.0)]
    assert np.all(after > 0.97 * before), (before, after.min())
