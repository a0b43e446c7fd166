"""Issue 11 item 6: the switching filter's return to a known model (``SwitchingConfig.revert``).

A payload attached and later removed (or released and attached again) takes the carrier back to
its earlier field.  The filter keeps the model in force before a declaration and declares a
return when that model explains the data again; the return restores it at once (coefficients,
covariance and noise level) instead of identifying the old field anew.  Simulated flights (the
payload-release scenario with its change applied and then undone); no data needed.
"""

from __future__ import annotations

import math
import tomllib
from functools import lru_cache
from importlib import resources

import numpy as np
import pytest

from magheading.estimation.changes import ChangeKind, SwitchingConfig, white_fit
from magheading.estimation.config import FilterConfig, FilterKind
from magheading.estimation.engine import UpdateInfo
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.switching import (
    Channel,
    _KeptModel,
    _with_model,
    estimate_changes,
    start_filter,
)
from magheading.scenario import scenario_from_dict, simulate

T_ATTACH = 150.0  # s
T_DETACH = 200.0  # s
MINUTES = 4.0
SEEDS = (31, 32)
TOLERANCE_S = 2.0
COEFFS = ("a", "b", "c", "d", "e", "f", "g", "h", "k", "P_nT", "Q_nT", "R_nT")
#: Scale of a jump per coefficient (≈ the scenario's change): 0.01 induced, 500 nT permanent.
JUMP_SCALE = np.r_[[0.01] * 9, [500.0] * 3]
# the EKF start keeps these short (as in test_switching)
CFG = SwitchingConfig(filter=FilterConfig(kind=FilterKind.EKF))


def _scenario(times: tuple[float, ...]):
    """payload-release with its change at ``times[0]`` and undone at ``times[1]`` (if given)."""
    text = (resources.files("magheading") / "scenarios" / "payload-release.toml").read_text(
        encoding="utf-8")
    data = tomllib.loads(text)
    ev = data["carrier"]["events"][0]
    events = []
    for i, t in enumerate(times):
        sign = 1.0 if i % 2 == 0 else -1.0
        events.append(dict(ev, time_s=float(t),
                           delta_A=[[sign * v for v in row] for row in ev["delta_A"]],
                           delta_p_nT=[sign * v for v in ev["delta_p_nT"]]))
    data["carrier"]["events"] = events
    return scenario_from_dict(data, source="payload-release (attached and removed)")


@lru_cache(maxsize=8)
def _run(seed: int, times: tuple[float, ...], revert: bool = True):
    rec = simulate(_scenario(times), seed=seed, minutes=MINUTES)
    inp = prepare_inputs(rec)
    frame, events = estimate_changes(inp, "switching", SwitchingConfig(
        filter=CFG.filter, revert=revert))
    return inp, frame, events


def _restoration(inp, frame, t_return: float) -> float:
    """Largest coefficient difference 0.5 s after the declared return (``t_return``) from 1 s
    before the attach, in units of :data:`JUMP_SCALE`."""
    t = inp.time_s
    x = frame[list(COEFFS)].to_numpy()
    before = int(np.searchsorted(t, T_ATTACH - 1.0))
    after = int(np.searchsorted(t, t_return + 0.5))
    return float(np.max(np.abs(x[after] - x[before]) / JUMP_SCALE))


@pytest.mark.parametrize("seed", SEEDS)
def test_attach_and_detach_declared_and_the_old_model_restored(seed):
    inp, frame, events = _run(seed, (T_ATTACH, T_DETACH))
    times = [e.time_s for e in events]
    assert len(times) == 2, times  # nothing else declared
    assert T_ATTACH <= times[0] <= T_ATTACH + TOLERANCE_S, times
    assert T_DETACH <= times[1] <= T_DETACH + TOLERANCE_S, times
    # the return restores the model before the attach at once (measured 0.02-0.04)
    assert _restoration(inp, frame, times[1]) < 0.2
    assert [e.kind for e in events] == [ChangeKind.CHANGE, ChangeKind.RETURN]
    assert events[1].to_dict()["kind"] == "return"
    # a declaration of a new change instead leaves the coefficients to be identified again
    # (measured 2.9-3.1 without the reversion test): the test above can tell
    inp_off, frame_off, events_off = _run(seed, (T_ATTACH, T_DETACH), revert=False)
    assert len(events_off) == 2, [e.time_s for e in events_off]
    assert _restoration(inp_off, frame_off, events_off[1].time_s) > 1.0
    assert [e.kind for e in events_off] == [ChangeKind.CHANGE, ChangeKind.CHANGE]


@pytest.mark.parametrize("seed", SEEDS)
def test_a_change_that_stays_is_declared_once(seed):
    """A release without a return: one declaration, no return to the model before it."""
    _inp, _frame, events = _run(seed, (T_ATTACH,))
    times = [e.time_s for e in events]
    assert len(times) == 1 and T_ATTACH <= times[0] <= T_ATTACH + TOLERANCE_S, times


@pytest.mark.parametrize("seed", SEEDS)
def test_nothing_declared_on_a_clean_flight(seed):
    _inp, frame, events = _run(seed, ())
    assert events == []
    assert not frame["structure"].any()


def test_probe_carries_the_kept_carrier_field():
    inp = prepare_inputs(simulate(_scenario(()), seed=33, minutes=2.5))
    sf = start_filter(inp, FilterConfig(), in_window=True)  # anchored, inside its window
    ch = sf.channel.copy()
    assert ch.state.in_start_window
    rows = ch.state.window_rows
    c = slice(3, 15)
    kept = _KeptModel(ch.x[c] + 0.5, ch.x_lin[c] + 0.5, 2.0 * np.eye(12),
                      ch.state.noise_ab * 3.0, 1.7)
    x_before, P_before = ch.x.copy(), ch.P.copy()
    probe = _with_model(ch, kept)
    assert isinstance(probe, Channel) and not probe.state.in_start_window
    np.testing.assert_array_equal(probe.x[c], kept.x)
    np.testing.assert_array_equal(probe.x_lin[c], kept.x_lin)
    np.testing.assert_array_equal(probe.P[c, c], kept.P)
    assert not probe.P[c, :3].any() and not probe.P[:3, c].any()  # uncorrelated
    np.testing.assert_array_equal(probe.x[:3], x_before[:3])  # heading, I, T: the current
    np.testing.assert_array_equal(probe.P[:3, :3], P_before[:3, :3])
    np.testing.assert_array_equal(probe.state.noise_ab, kept.noise_ab)
    # the channel itself is untouched (its start window too)
    np.testing.assert_array_equal(ch.x, x_before)
    np.testing.assert_array_equal(ch.P, P_before)
    assert ch.state.in_start_window and ch.state.window_rows == rows


def test_white_fit_gives_the_log_determinant():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    S = A @ A.T + 4.0 * np.eye(3)
    infl = np.array([1.0, 0.5, 2.0])
    nu = rng.normal(size=3)
    info = UpdateInfo(used=True, gated=False, nis=float(nu @ np.linalg.solve(S, nu)),
                      loglik=math.nan, att_jac=np.zeros(2), x=np.zeros(15),
                      sigma=np.zeros(15), innovation_nT=nu, S=S)
    nis, logdet = white_fit(info, infl)
    S0 = S - np.diag(infl)
    assert nis == pytest.approx(float(nu @ np.linalg.solve(S0, nu)))
    assert logdet == pytest.approx(float(np.linalg.slogdet(S0)[1]))
    missing = UpdateInfo(used=False, gated=False, nis=math.nan, loglik=math.nan,
                         att_jac=np.zeros(2), x=np.zeros(15), sigma=np.zeros(15))
    assert all(math.isnan(v) for v in white_fit(missing, infl))
