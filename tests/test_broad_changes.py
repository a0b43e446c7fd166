"""BROAD trials 36 (magnet attached) and 30 (magnet in the room) through the change filters.

Reference times on trial 36 come from a batch calibration fitted on the undisturbed trial 07 and
applied to trial 36: the residual rises from ~0.3 µT to ~5 µT between 36.2 and 37.5 s (attach)
and falls back between 97.5 and 100 s (detach, with ~1 µT left until ~127 s).
"""

from __future__ import annotations

import numpy as np
import pytest

from magheading.analysis.broad_changes import prepare_broad, run_broad_trial
from magheading.io import read_log

T_ATTACH_S = 36.6
T_DETACH_S = 98.5
TRIAL_36 = "36_disturbed_attached_magnet_5cm.hdf5"
TRIAL_30 = "30_disturbed_stationary_magnet_C.hdf5"
TRIAL_07 = "07_undisturbed_fast_rotation_B.hdf5"


def _path(shared_data, name):
    p = shared_data / "broad" / name
    if not p.exists():
        pytest.skip(f"{p} not available")
    return p


@pytest.fixture(scope="module")
def trial36(shared_data):
    return run_broad_trial(_path(shared_data, TRIAL_36))


def test_prepare_broad_uses_optical_yaw(shared_data):
    rec = prepare_broad(read_log(_path(shared_data, TRIAL_30), downsample_hz=20.0))
    df = rec.data
    assert "yaw_rate_dps" not in df
    y = df["ins_yaw_deg"].to_numpy()
    assert np.isfinite(y).all() and np.all(np.abs(y) <= 180.0)
    ok = np.isfinite(df["ref_heading_deg"].to_numpy())
    d = (y[ok] - df["ref_heading_deg"].to_numpy()[ok] + 180.0) % 360.0 - 180.0
    assert np.max(np.abs(d)) < 1e-6  # equal to the optical yaw where it exists
    assert np.isfinite(df["pitch_deg"].iloc[[0, -1]]).all()  # trimmed to the optical span


def test_attach_detected_within_3_s(trial36):
    times = np.array(trial36.event_times_s)
    assert times.size >= 1
    assert np.any(np.abs(times - T_ATTACH_S) <= 3.0), times
    assert not np.any(times < T_ATTACH_S - 3.0), times  # nothing in the static start


def test_detach_detected_and_no_extra_declarations(trial36):
    times = np.array(trial36.event_times_s)
    assert np.any(np.abs(times - T_DETACH_S) <= 3.0), times
    near = (np.abs(times - T_ATTACH_S) <= 3.0) | (np.abs(times - T_DETACH_S) <= 3.0)
    assert near.all(), times


def test_room_magnet_declares_no_own_field_change(shared_data):
    res = run_broad_trial(_path(shared_data, TRIAL_30))
    assert res.events == [], res.event_times_s


def test_undisturbed_fast_trial_declares_nothing(shared_data):
    res = run_broad_trial(_path(shared_data, TRIAL_07))
    assert res.events == [], res.event_times_s
