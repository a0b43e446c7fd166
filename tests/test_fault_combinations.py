"""Randomized fault combinations (issue 7 acceptance: held-out corrupted logs with the faults in
other places and combinations).

Every combination: no crash, one output row per input row for every estimator kind, every
injected fault reported; for the filters, the heading error back within 2σ within the stated
recovery time after each fault.
"""

from __future__ import annotations

import numpy as np
import pytest

from magheading import faults as F
from magheading.estimation.api import EstimateOptions, EstimatorKind
from magheading.robust import DataFault, clean_record, estimate_robust
from magheading.scenario import load_scenario, simulate

#: Stated recovery time for any combination of the sensor/logger faults below (s).
COMBINATION_RECOVERY_S = 15.0
_KINDS = ("dropout", "missing", "spikes", "saturation", "stuck_axis", "frozen_attitude",
          "time_jump", "duplicate_time")


@pytest.fixture(scope="module")
def flight():
    # the fault machinery is tested on the ideal-sensor flight (issue 12: seed-paper is realistic)
    return simulate(load_scenario("textbook"), seed=23, minutes=4)


def random_specs(rng: np.random.Generator, flight) -> list[tuple[str, dict]]:
    """2–4 faults in disjoint 22-s slots after the start window, random kinds and sizes."""
    slots = rng.permutation([130.0, 152.0, 174.0, 196.0])[: rng.integers(2, 5)]
    mag = np.abs(flight.data[["mag_x_nT", "mag_y_nT", "mag_z_nT"]].to_numpy())
    specs: list[tuple[str, dict]] = []
    for t0 in np.sort(slots):
        kind = str(rng.choice(_KINDS))
        start = float(t0 + rng.uniform(0.0, 4.0))
        dur = float(rng.uniform(3.0, 15.0))
        if kind in ("dropout", "missing", "frozen_attitude"):
            kw = {"start_s": start, "duration_s": dur}
        elif kind == "stuck_axis":
            kw = {"start_s": start, "duration_s": dur, "axis": int(rng.integers(0, 3))}
        elif kind == "spikes":
            kw = {"count": int(rng.integers(1, 6)), "start_s": start, "duration_s": dur,
                  "amplitude_nT": float(rng.uniform(5e3, 2e4))}
        elif kind == "saturation":
            kw = {"limit_nT": float(np.percentile(mag, rng.uniform(93.0, 99.0))),
                  "start_s": start, "duration_s": dur}
        elif kind == "time_jump":
            kw = {"at_s": start, "offset_s": float(rng.choice([-1, 1]) * rng.uniform(5.0, 40.0))}
        else:
            kw = {"count": int(rng.integers(1, 6))}
        specs.append((kind, kw))
    return specs


def _inject(flight, seed: int) -> F.FaultyLog:
    rng = np.random.default_rng(seed)
    for _ in range(20):  # a saturation limit no sample reaches is redrawn
        try:
            return F.inject(flight, random_specs(rng, flight), rng)
        except ValueError:
            continue
    raise AssertionError("no valid combination drawn")


@pytest.mark.parametrize("seed", [101, 102, 103])
def test_random_combination_default_filter(flight, seed):
    log = _inject(flight, seed)
    frame, rep = estimate_robust(log.table(), EstimateOptions())
    assert len(frame) == len(log.data)
    np.testing.assert_array_equal(frame["input_row"], np.arange(len(log.data)))
    assert np.isfinite(frame["heading_mag_deg"]).all() and np.isfinite(
        frame["heading_mag_sigma_deg"]).all()
    for s in F.score_faults(log, frame):
        assert s.reported, (s.fault.kind, s.fault.detail, rep.lines())
        assert s.recovery_s <= COMBINATION_RECOVERY_S, (s.fault.kind, s.recovery_s, rep.lines())


@pytest.mark.parametrize("kind", list(EstimatorKind))
def test_random_combination_every_estimator_one_row_per_sample(flight, kind):
    log = _inject(flight, 200 + list(EstimatorKind).index(kind))
    frame, rep = estimate_robust(log.table(), EstimateOptions(kind=kind))
    assert len(frame) == len(log.data)
    np.testing.assert_array_equal(frame["input_time_s"], log.data["time_s"])
    assert np.isfinite(frame["heading_mag_deg"]).all(), rep.lines()
    assert all(s.reported for s in F.score_faults(log, frame)), rep.lines()


@pytest.mark.faults
# seed 306 draws a short saturation at 56.5 µT, well below the axis maximum: once a known
# miss (xfail), it is reported now (checked 2026-12-25)
@pytest.mark.parametrize("seed", range(300, 310))
def test_many_random_combinations(flight, seed):
    log = _inject(flight, seed)
    frame, rep = estimate_robust(log.table())
    assert len(frame) == len(log.data)
    for s in F.score_faults(log, frame):
        assert s.reported, (s.fault.kind, rep.lines())
        # duplicates land anywhere, also inside the 120-s start window, where the filter is
        # not yet consistent: recovery then counts from the end of the window
        limit = COMBINATION_RECOVERY_S + max(0.0, 120.0 - s.fault.end_time_s)
        assert s.recovery_s <= limit, (s.fault.kind, s.recovery_s)


def test_spike_on_a_stuck_axis_does_not_restart_the_detection(flight):
    log = F.inject_stuck_axis(flight, 120.0, 20.0, axis=2)
    df = log.table()
    rows = log.faults[0].rows
    row = rows[100]
    df.loc[row, "mag_z_nT"] += 9000.0
    _, rep = clean_record(df)
    # causal: the spike row is used as it comes (a spike, for the gate); when the axis comes
    # back to the held value the stuck flag resumes at once, without a new 3-s recognition
    want = [r for r in range(rows[0] + 30, rows[-1] + 1) if r != row]
    np.testing.assert_array_equal(rep.rows_of(DataFault.STUCK_AXIS), want)
    assert row in rep.rows_of(DataFault.SPIKE)


def test_interruptions_keep_the_filter_state(flight):
    log = F.inject(flight, [("dropout", {"start_s": 150.0, "duration_s": 10.0}),
                            ("missing", {"start_s": 185.0, "duration_s": 8.0})],
                   np.random.default_rng(0))
    frame, rep = estimate_robust(log.table())
    assert [r.reason for r in rep.restarts] == [DataFault.GAP, DataFault.MISSING_MAG]
    assert all(r.continued for r in rep.restarts)
    # coefficients continue across the restarts (no new start from the priors)
    for r in rep.restarts:
        i = int(np.flatnonzero(frame["input_row"] == r.row)[0])
        for c in ("P_nT", "Q_nT", "R_nT"):
            assert abs(frame[c][i] - frame[c][i - 1]) < 5.0 * frame[f"{c}_sigma"][i - 1] + 1.0
    err = np.abs(F.heading_error_deg(log, frame))
    sig = frame["heading_mag_sigma_deg"].to_numpy()
    after = log.original_time_s >= 160.0
    assert np.mean(err[after] <= 2.0 * sig[after]) > 0.9
