"""Issue 11 item 6 on real data: the switching filter with the change test inside the start
window (``SwitchingConfig.detect_in_window``) on the BROAD trials, as ``magheading estimate
--filter switching`` runs it (robust pipeline, gyro heading input, default tuning), averaged to
28.6 Hz.

Measured 2026-12-20 (28.6 Hz, in-window test on; declarations in trial time, s):

* before the un-inflated NIS / identification rules: 01 → 34.9, 70.4, 156.7; 03 → 50.0;
  05 → 37.2; 07 → 28.8, 48.2; 10 → 38.1, 51.0; 15 → 42.5; 30 → 32.6; 36 → 37.0;
* after (un-inflated NIS, both the χ² band and 5× the usual NIS, identification after a turn):
  nothing on 01, 03, 05, 07, 10, 15 and 30 (room magnet); 36 → 37.0 (attach at ~36.6 s), the
  detach (~98.3 s) is not declared.  With the test off (the default) all eight declare nothing.
  At the full 285.7 Hz: 07 nothing, 36 nothing (the attach is missed there too).

Before the return to a known model, the detach was missed: after the attach the nominal model
is identified only loosely (the adaptive noise of the x axis grows to 1.7–2.7 µT with a
correlation inflation of 100–300), so the detach raises the un-inflated NIS to only ~2.5 times
its usual level.  With ``SwitchingConfig.revert`` (default on) the model before the attach is
kept and each sample is also predicted with it: from ~99.7 s it fits again (NIS ~2 against the
current model's 15–25), and the 2-s likelihood ratio of the two declares the return at
100.28 s (measured 2026-12-21, 28.6 Hz, in-window test on; the window's LR had stayed below
−160 while the magnet was on).  01, 03, 05, 07, 10, 15, 30: still nothing; 36: 37.0 and
100.28 s; with the in-window test off all eight declare nothing; at the full rate 36 declares
nothing (the attach is missed there, so no model is kept).  Since the change followers run
under the update-rate limit (block means of 10 samples at the full rate), 36 at 285.7 Hz
declares 37.03 and 100.31 s, 01 and 07 nothing (measured 2026-12-21).

With the lag term on the sample's own interval (``FilterConfig.lag_rate_delay_samples = 0``,
the default since 2026-12-21) and the declaration at the crossing, trial 36 declared 37.0 and
93.2 s and missed the detach: a fast turn with the magnet still on raises the white NIS to 4–6
times its usual level over 91–93 s, the change test took that for a change, and the kept model
was then the magnet-on one.  With the persistence test (``SwitchingConfig.confirm_s`` 1 s, the
default since): 38.01 and 99.78 s (the return) at 28.6 Hz, 38.05 and 99.82 s at the full rate;
01, 03, 05, 07, 10, 15, 30 nothing at 28.6 Hz, 01 and 07 nothing at the full rate (measured
2026-12-21).  These tests run the defaults.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from magheading.analysis.broad_changes import BROAD_SITE
from magheading.estimation.api import EstimateOptions, Method
from magheading.estimation.changes import SwitchingConfig
from magheading.io import read_log
from magheading.pipeline import estimate_robust

pytestmark = pytest.mark.shared_data

RATE_HZ = 28.6
T_ATTACH_S = 36.6
T_DETACH_S = 98.3
TOLERANCE_S = 3.0
NO_OWN_FIELD_CHANGE = ("01", "03", "05", "07", "10", "15", "30")  # 30: magnet in the room


def _declared(data: Path, trial: str, full_rate: bool = False) -> tuple[float, ...]:
    return tuple(float(e.time_s) for e in _events(data, trial, full_rate))


def _kinds(data: Path, trial: str, full_rate: bool = False) -> tuple[str, ...]:
    return tuple(e.kind.value for e in _events(data, trial, full_rate))


@lru_cache(maxsize=4)
def _events(data: Path, trial: str, full_rate: bool = False) -> tuple:
    hits = sorted(p for p in (data / "broad").glob(f"{trial}_*")
                  if p.suffix in (".mat", ".hdf5"))
    if not hits:
        pytest.skip(f"BROAD trial {trial} not in ../shared/data")
    rec = read_log(hits[0]) if full_rate else read_log(hits[0], downsample_hz=RATE_HZ)
    opts = EstimateOptions(kind=Method.SWITCHING, site=BROAD_SITE, switching=SwitchingConfig())
    return tuple(estimate_robust(rec, opts).events)


@pytest.mark.parametrize("trial", NO_OWN_FIELD_CHANGE)
def test_no_declaration_without_an_own_field_change(shared_data, trial):
    """Undisturbed trials and the room magnet (an external field): nothing declared, also
    inside the start window (each took 35–70 s of false declarations before)."""
    assert _declared(shared_data, trial) == ()


def test_attached_magnet_declared_within_3_s_and_nothing_else(shared_data):
    times = np.array(_declared(shared_data, "36"))
    assert np.any(np.abs(times - T_ATTACH_S) <= TOLERANCE_S), times
    near = ((np.abs(times - T_ATTACH_S) <= TOLERANCE_S)
            | (np.abs(times - T_DETACH_S) <= TOLERANCE_S))
    assert near.all(), times  # no declaration away from the attach and the detach


def test_attached_magnet_detach_declared_within_3_s(shared_data):
    """The detach is a return to the model before the attach (``SwitchingConfig.revert``),
    and the event says so."""
    times = np.array(_declared(shared_data, "36"))
    assert np.any(np.abs(times - T_DETACH_S) <= TOLERANCE_S), times
    kinds = dict(zip(_declared(shared_data, "36"), _kinds(shared_data, "36"), strict=True))
    assert [kinds[t] for t in times if abs(t - T_ATTACH_S) <= TOLERANCE_S] == ["change"]
    assert [kinds[t] for t in times if abs(t - T_DETACH_S) <= TOLERANCE_S] == ["return"]


def test_full_rate_attach_and_detach_declared_and_nothing_on_a_fast_trial(shared_data):
    """At the full 285.7 Hz the switching filter runs on the update-rate limit's block means
    (28.6 Hz, as the plain filter does): the attach and the detach are declared within 3 s
    and nothing else (measured 2026-12-21: 38.05 and 99.82 s; before the limit applied to the
    change followers, the attach was missed at this rate); fast rotation (07): nothing."""
    times = np.array(_declared(shared_data, "36", True))
    assert np.any(np.abs(times - T_ATTACH_S) <= TOLERANCE_S), times
    assert np.any(np.abs(times - T_DETACH_S) <= TOLERANCE_S), times
    near = ((np.abs(times - T_ATTACH_S) <= TOLERANCE_S)
            | (np.abs(times - T_DETACH_S) <= TOLERANCE_S))
    assert near.all(), times
    assert _declared(shared_data, "07", True) == ()
