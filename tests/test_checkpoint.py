"""Checkpoint and resume of long estimation runs (issue 7, item 4)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from magheading.checkpoint import CheckpointError, estimate_checkpointed, read_checkpoint
from magheading.estimation.api import EstimateOptions, EstimatorKind, estimate
from magheading.scenario import load_scenario, simulate


class Stop(RuntimeError):
    pass


@pytest.fixture(scope="module")
def flight():
    return simulate(load_scenario("seed-paper"), seed=5, minutes=3)


def _stop_after(calls: int):
    seen = []

    def cb(done: int, total: int) -> None:
        seen.append((done, total))
        if len(seen) == calls:
            raise Stop(f"killed at row {done}")

    return cb, seen


@pytest.mark.parametrize("kind", [EstimatorKind.ANCHORED, EstimatorKind.EKF])
def test_checkpointed_run_equals_plain_estimate(flight, tmp_path, kind):
    opt = EstimateOptions(kind=kind)
    ref = estimate(flight, opt)
    out = estimate_checkpointed(flight, opt, tmp_path / "ck", every_s=25.0)
    pd.testing.assert_frame_equal(out.frame, ref.frame, check_exact=True)
    assert out.summary["checkpoint"]["parts"] >= 7
    info = read_checkpoint(tmp_path / "ck")
    assert info.complete and info.rows_done == len(flight)


def test_interrupted_run_resumes_to_the_same_output(flight, tmp_path):
    opt = EstimateOptions()
    whole = estimate_checkpointed(flight, opt, tmp_path / "a", every_s=20.0).frame
    d = tmp_path / "b"
    for calls in (2, 6):  # killed twice: inside the start window, then after it
        cb, seen = _stop_after(calls)
        with pytest.raises(Stop):
            estimate_checkpointed(flight, opt, d, every_s=20.0, progress=cb)
        info = read_checkpoint(d)
        assert not info.complete and info.rows_done == seen[-1][0]
    assert info.rows_done > 1201  # the second stop came after the anchored start
    cb, seen = _stop_after(10**6)
    out = estimate_checkpointed(flight, opt, d, every_s=20.0, progress=cb)
    assert out.summary["checkpoint"]["resumed_from_row"] == info.rows_done
    assert seen[0][0] > info.rows_done and seen[-1] == (len(flight), len(flight))
    pd.testing.assert_frame_equal(out.frame, whole, check_exact=True)


def test_unlisted_part_from_a_kill_between_writes_is_recomputed(flight, tmp_path):
    d = tmp_path / "ck"
    cb, _ = _stop_after(3)
    with pytest.raises(Stop):
        estimate_checkpointed(flight, EstimateOptions(kind=EstimatorKind.EKF), d, 15.0, cb)
    done = read_checkpoint(d).rows_done
    junk = d / f"part-{done:09d}-{done + 5:09d}.npz"
    junk.write_bytes(b"half-written")
    out = estimate_checkpointed(flight, EstimateOptions(kind=EstimatorKind.EKF), d, 15.0)
    assert not junk.exists()
    ref = estimate(flight, EstimateOptions(kind=EstimatorKind.EKF)).frame
    np.testing.assert_array_equal(out.frame["heading_mag_deg"], ref["heading_mag_deg"])


def test_other_log_or_options_in_the_same_directory_is_refused(flight, tmp_path):
    d = tmp_path / "ck"
    cb, _ = _stop_after(1)
    with pytest.raises(Stop):
        estimate_checkpointed(flight, EstimateOptions(kind=EstimatorKind.EKF), d, 30.0, cb)
    with pytest.raises(CheckpointError, match="another log or other options"):
        estimate_checkpointed(flight, EstimateOptions(), d, 30.0)
    other = type(flight)(flight.data.iloc[:-10].reset_index(drop=True), dict(flight.meta))
    with pytest.raises(CheckpointError):
        estimate_checkpointed(other, EstimateOptions(kind=EstimatorKind.EKF), d, 30.0)
    (d / "state.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="unreadable"):
        estimate_checkpointed(flight, EstimateOptions(kind=EstimatorKind.EKF), d, 30.0)


def test_fixed_coefficient_baseline_is_stored_in_one_piece(flight, tmp_path):
    out = estimate_checkpointed(flight, EstimateOptions(kind=EstimatorKind.BATCH),
                                tmp_path / "ck", every_s=10.0)
    assert len(out.frame) == len(flight)
    state = json.loads((tmp_path / "ck" / "state.json").read_text())
    assert state["complete"] and len(state["parts"]) == 1


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_every_s_must_be_positive(flight, tmp_path, bad):
    with pytest.raises(ValueError, match="every_s"):
        estimate_checkpointed(flight, EstimateOptions(), tmp_path / "ck", every_s=bad)
