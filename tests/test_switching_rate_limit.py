"""The change-following filters under the update-rate limit (``FilterConfig.max_update_rate_hz``).

A log sampled faster than the limit (a 285-Hz MEMS IMU) runs the switching filter, like the
plain filter, on causal block means, and every row is mapped back from its block as the plain
filter's rows are (:func:`magheading.estimation.ratelimit.row_sources`).  Checked: one output
row per input row; the limit off is the per-sample run; with no change declared the
switching estimate is the rate-limited plain filter's after the start window; nothing looks
ahead (a later sample leaves every earlier row alone, a prefix gives the first rows); a
declaration is dated at the row that completes its block.  The BROAD attach/detach trial at its
full rate is in ``test_broad_switching_in_window``.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
from synth import synth_flight

from magheading.estimation.changes import SwitchingConfig
from magheading.estimation.config import FilterConfig
from magheading.estimation.inputs import slice_inputs
from magheading.estimation.ratelimit import block_factor, run_filter_limited
from magheading.estimation.switching import estimate_changes

QUIET = dict(cusum_threshold=1e12, glr_threshold=1e12, threshold=0.999999, disturbance=False)


@functools.lru_cache(maxsize=1)
def _flight():
    return synth_flight(np.random.default_rng(5), minutes=3.0, rate_hz=100.0).inputs


def _heading(frame):
    return np.radians(frame["heading_mag_deg"].to_numpy())


def test_switching_at_high_rate_is_the_rate_limited_plain_filter_without_a_change():
    inp = _flight()
    assert block_factor(float(inp.dt_s[1]), FilterConfig().max_update_rate_hz) == 4
    cfg = SwitchingConfig(**QUIET)
    frame, events = estimate_changes(inp, "switching", cfg)
    assert events == [] and len(frame) == len(inp)
    plain, m = run_filter_limited(inp, cfg.filter)
    assert m == 4
    settled = ~plain.warmup
    d = np.abs(np.angle(np.exp(1j * (_heading(frame) - plain.x[:, 0]))))
    assert np.degrees(d[settled]).max() < 0.05
    assert np.all(d[~settled] <= 2.0 * plain.sigma[~settled, 0])
    # the limit off: the per-sample run, which differs
    off = SwitchingConfig(filter=FilterConfig(max_update_rate_hz=0.0), **QUIET)
    frame_off, _ = estimate_changes(inp, "switching", off)
    assert len(frame_off) == len(inp)
    assert not np.allclose(frame_off["heading_mag_deg"], frame["heading_mag_deg"])


def test_switching_at_high_rate_is_causal():
    inp = _flight()
    cfg = SwitchingConfig(**QUIET)
    h0 = _heading(estimate_changes(inp, "switching", cfg)[0])
    for k in (4 * 3000 + 2, 4 * 4000 + 3):  # rows inside a block, after the start window
        mag = inp.mag_nT.copy()
        mag[k] += 800.0
        h = _heading(estimate_changes(replace(inp, mag_nT=mag), "switching", cfg)[0])
        assert np.array_equal(h[:k], h0[:k])
        assert not np.array_equal(h[k:], h0[k:])
    cut = 4 * 3500 + 1
    pre = _heading(estimate_changes(slice_inputs(inp, slice(0, cut)), "switching", cfg)[0])
    assert np.array_equal(pre, h0[:cut])


def test_a_declaration_is_dated_at_the_row_completing_its_block():
    """A 600-nT step of the own field (body axes) in steady flight after the start window:
    declared once, at a row that completes a block, within 3 s of the step."""
    inp = _flight()
    t = inp.time_s - inp.time_s[0]
    k0 = int(np.searchsorted(t, 150.0))
    mag = inp.mag_nT.copy()
    mag[k0:] += np.array([600.0, -400.0, 300.0])
    _, events = estimate_changes(replace(inp, mag_nT=mag), "switching", SwitchingConfig())
    assert events, "the step was not declared"
    first = events[0]
    assert (first.index + 1) % 4 == 0
    assert first.time_s == inp.time_s[first.index]
    assert 0.0 <= first.time_s - inp.time_s[k0] <= 3.0, first.time_s - inp.time_s[k0]
