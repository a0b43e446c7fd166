"""The switching filter's persistence test (``SwitchingConfig.confirm_s``, 1 s by default): a
misfit shorter than the window is no change of the carrier field.

A 0.5-s burst of 1000-1700 nT on the magnetometer (a transient the model cannot follow: on
BROAD trial 36 a fast turn with the magnet on did this for about 2 s) is declared as a change,
and 5 s later as a return, when the declaration is made at the crossing; with the persistence
test nothing is declared and the burst's samples, which the nominal channel did not use, are
flagged as disturbed from the crossing on.  Simulated flights (the payload-release scenario without its change); no
data needed.
"""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest
from test_switching_revert import CFG, MINUTES, _scenario

from magheading.estimation.changes import SwitchingConfig
from magheading.estimation.inputs import prepare_inputs
from magheading.estimation.switching import estimate_changes
from magheading.scenario import simulate

MAG = ["mag_x_nT", "mag_y_nT", "mag_z_nT"]
T_BURST = 180.0  # s, after the start window
BURST_S = 0.5
BURST_NT = np.array([1000.0, -1000.0, 700.0])


@lru_cache(maxsize=2)
def _burst_inputs(seed: int):
    rec = simulate(_scenario(()), seed=seed, minutes=MINUTES)
    df = rec.data.copy()
    t = df["time_s"].to_numpy()
    m = (t >= T_BURST) & (t < T_BURST + BURST_S)
    df.loc[m, MAG] = df.loc[m, MAG].to_numpy() + BURST_NT
    return prepare_inputs(replace(rec, data=df)), m


@pytest.mark.parametrize("seed", (31, 32))
def test_a_short_burst_is_no_change(seed):
    inp, burst = _burst_inputs(seed)
    assert SwitchingConfig().confirm_s == 1.0
    frame, events = estimate_changes(inp, "switching", SwitchingConfig(filter=CFG.filter))
    assert events == [], [e.time_s for e in events]
    # the window runs from the crossing (inside the burst) for 1 s: its samples are flagged,
    # and nothing else is
    flagged = inp.time_s[frame["disturbed"].to_numpy(bool)]
    assert flagged.size and frame["disturbed"].to_numpy(bool)[np.flatnonzero(burst)[-1]]
    assert T_BURST <= flagged.min() and flagged.max() <= T_BURST + BURST_S + 1.2, flagged
    # the test can tell: declared at the crossing, the same burst is a change (measured
    # 2026-12-21: 180.4 s, and a return at 185.4 s)
    _frame0, events0 = estimate_changes(inp, "switching",
                                        SwitchingConfig(filter=CFG.filter, confirm_s=0.0))
    assert any(T_BURST <= e.time_s <= T_BURST + 1.0 for e in events0), [
        e.time_s for e in events0]
