"""The start window's refits keep its rows honest (issue 11: a σ that covers the error from
the first minute, not only after the window).

Between two refits the anchored filter runs on its own, and with the coefficients still poorly
known it can walk far along a nearly unobservable ridge while its σ shrinks (measured with the
refits of ratio 2 on the ideal textbook flight: a 30° bank held from 26 to 45 s at 8–14°
heading error with σ 0.3–0.9°).  Refits 25 % apart, at most ``window_refit_max_gap_s`` apart,
with the window's rows anchored from the prior on (``window_first_estimate``), keep the window's
heading NEES near 1 on ideal and realistic flights.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from magheading.estimation.config import FilterConfig
from magheading.estimation.ekf import run_filter
from magheading.estimation.inputs import prepare_inputs
from magheading.scenario import idealized, simulate

#: the schedule before 2026-12-21: halvings of the window, rows anchored only after a fit
SPARSE = dict(window_refit_ratio=2.0, window_refit_max_gap_s=math.inf,
              window_first_estimate=False)


def test_refit_schedule_is_geometric_then_capped():
    cfg = FilterConfig(start_window_s=120.0, window_refits=7, window_refit_ratio=1.25,
                       window_refit_max_gap_s=5.0)  # (default 10 s)
    t = np.array(cfg.window_fit_times_s())
    assert t[0] == pytest.approx(120.0 / 2**7)
    assert t[-1] == 120.0
    gaps = np.diff(t)
    assert np.all(gaps > 0)
    # each refit 1.25 × the one before until the gap reaches 5 s, then every 5 s
    expected = np.minimum(t[:-2] * 0.25, 5.0)
    np.testing.assert_allclose(gaps[:-1], expected, rtol=1e-12)
    assert gaps[-1] <= 5.0
    # ratio 2 without a cap: the halvings of the window
    halvings = FilterConfig(start_window_s=120.0, **SPARSE).window_fit_times_s()
    np.testing.assert_allclose(halvings, 120.0 / 2.0 ** np.arange(7, -1, -1), rtol=1e-12)
    # the engine's next fit after any elapsed time is the first scheduled one after it
    for el in (0.0, 0.5, t[3], 0.5 * (t[10] + t[11]), 119.0, 500.0):
        later = t[t > el]
        assert cfg.next_window_fit_s(el) == (later[0] if later.size else 120.0)


@pytest.mark.parametrize("bad", [dict(window_refit_ratio=1.0), dict(window_refit_ratio=8.0),
                                 dict(window_refit_max_gap_s=0.0),
                                 dict(window_refit_max_gap_s=float("nan"))])
def test_bad_refit_schedule_is_refused(bad):
    with pytest.raises(ValueError, match="window_refit"):
        FilterConfig(**bad)


def _window_nees(cfg: FilterConfig) -> tuple[float, float]:
    """Heading NEES and share inside 3σ pooled over the window rows after 5 s of six 3-min
    flights (ideal textbook and level-cruise, realistic seed-paper; seeds 3 and 5)."""
    r2 = []
    for name in ("textbook", "level-cruise", "seed-paper"):
        for seed in (3, 5):
            rec = simulate(idealized(name) if name != "seed-paper" else name, seed=seed,
                           minutes=3.0)
            inp = prepare_inputs(rec)
            out = run_filter(inp, cfg)
            true = np.radians(rec.data["true_heading_mag_deg"].to_numpy())
            e = np.angle(np.exp(1j * (out.x[:, 0] - true)))
            rows = out.warmup & (inp.time_s > 5.0)
            r2.append((e[rows] / out.sigma[rows, 0]) ** 2)
    r2a = np.concatenate(r2)
    return float(np.mean(r2a)), float(np.mean(r2a <= 9.0))


def test_window_rows_are_honest_both_ways():
    nees, in3 = _window_nees(FilterConfig(start_window_s=90.0))
    # two-sided: neither overconfident (the ridge walks) nor a σ far larger than the error
    assert 0.4 < nees < 3.0, nees
    assert in3 > 0.95, in3
    # the sparse schedule of before fails the same check (this test can fail)
    nees_sparse, _ = _window_nees(FilterConfig(start_window_s=90.0, **SPARSE))
    assert nees_sparse > 3.0, nees_sparse
