"""Steady flight holds no heading information beyond one sample's geometry.

At a constant attitude the magnetometer reads ``(I + A) C(ψ) b + p``: a heading change is
absorbed exactly by the permanent field (and by a rotation of ``A``), so repeating the sample
adds nothing about the heading.  With the engine's own prior the linear posterior after any
number of such samples is a fixed σ (about 15° for the default coefficient prior).  A filter
whose Jacobian follows its own heading estimate turns that geometry with every update's noise
and takes the turns for information (measured before the fix: 6° within a second of every
window fit, 1.2° for the plain EKF).  The anchored filter keeps the anchor's own heading in
steady flight (``MODE_FIRST_ESTIMATE``), inside the start window too (the refits re-anchor it;
``FilterConfig.window_first_estimate``, :func:`magheading.estimation.kalman.linearize`).
"""

from __future__ import annotations

import numpy as np
import pytest

from magheading.estimation.config import FilterConfig
from magheading.estimation.engine import Engine
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.models import measurement_model
from magheading.scenario import Simulator, load_scenario, scenario_from_dict


@pytest.fixture(scope="module")
def straight():
    """Two minutes of straight and level flight of ``textbook`` without a crustal map."""
    scn = load_scenario("textbook")
    d = scn.spec.model_dump(mode="python")
    d["plan"]["segments"] = [{"type": "straight", "duration_s": 120.0}]
    d["anomaly"] = {"kind": "none"}
    rec, _ = Simulator(scenario_from_dict(d, source=scn.source), minutes=2).simulate_with_truth(1)
    return prepare_inputs(rec)


def _static_bound_deg(inp, cfg: FilterConfig) -> float:
    """Heading σ of the linear posterior after many identical samples (the engine's prior)."""
    eng = Engine(cfg)
    st = eng.initial_state(inp)
    lay = cfg.layout
    n = lay.size
    h, H, J = np.zeros(3), np.zeros((3, n)), np.zeros((3, 2))
    measurement_model(st.x, float(inp.pitch_rad[0]), float(inp.roll_rad[0]), 0.0, 0.0, 0.0,
                      lay.bias_index, lay.lag_index, lay.attitude_error_index, h, H, J,
                      lay.eddy_index)
    R = np.eye(3) * cfg.mag_noise_nT**2 + J @ np.diag(cfg.att_var) @ J.T
    info = np.linalg.inv(st.P) + 1e4 * H.T @ np.linalg.solve(R, H)
    return float(np.degrees(np.sqrt(np.linalg.inv(info)[0, 0])))


def test_anchored_filter_takes_no_heading_information_in_steady_flight(straight):
    cfg = FilterConfig(start_window_s=30.0)
    bound = _static_bound_deg(straight, cfg)
    assert 10.0 < bound < 20.0, bound  # the default prior: 5000 nT, 0.1 against ~17 µT
    eng = Engine(cfg)
    _, out = eng.run(eng.initial_state(straight), straight)
    sigma = np.degrees(out.sigma[:, 0])
    after = ~out.warmup
    assert after.sum() > 500
    # the window fit keeps most of it (its heading path wanders a little: 12.3° here), and
    # the 90 s after it add nothing (measured before: 5.9°)
    assert sigma[after].min() > 0.6 * bound, (sigma[after].min(), bound)
    assert sigma[after].min() > 0.85 * sigma[after][0], (sigma[after].min(), sigma[after][0])


def test_bound_of_the_test_is_what_one_sample_gives(straight):
    """The bound is the one-sample posterior: the first row's σ equals it (to the heading
    prior's rounding), so the test above compares like with like."""
    cfg = FilterConfig()
    eng = Engine(cfg)
    out = eng.run_into(eng.initial_state(straight), straight, 0, 1)
    assert np.degrees(out.sigma[0, 0]) == pytest.approx(_static_bound_deg(straight, cfg),
                                                        rel=0.1)
