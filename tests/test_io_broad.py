"""BROAD reader on the shared trials 01, 07, 30, 36."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from magheading.io.broad import read_broad
from magheading.record import RecordError

TRIALS = {
    "01": "01_undisturbed_slow_rotation_A.mat",
    "07": "07_undisturbed_fast_rotation_B.hdf5",
    "30": "30_disturbed_stationary_magnet_C.hdf5",
    "36": "36_disturbed_attached_magnet_5cm.hdf5",
}


def _read(shared_data, key, **kw):
    path = shared_data / "broad" / TRIALS[key]
    if not path.exists():
        pytest.skip(f"{path.name} missing")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_broad(path, **kw)


@pytest.mark.parametrize("key", list(TRIALS))
def test_valid_record_and_static_gravity(shared_data, key):
    rec = _read(shared_data, key, downsample_hz=50.0)
    d = rec.data
    assert rec.meta["source_format"] == "broad"
    assert abs(1.0 / np.median(np.diff(rec.time_s)) - 285.714 / 6) < 0.5
    # optical dropouts are reported, not hidden
    assert rec.meta["nan_attitude_rows"] == int(d["pitch_deg"].isna().sum())
    # static phases: reference pitch/roll agree with the accelerometer's gravity direction
    static = (d["movement"] < 0.5).to_numpy() & d["pitch_deg"].notna().to_numpy()
    assert static.sum() > 500
    fx, fy, fz = (d[f"acc_{a}_mps2"].to_numpy() for a in "xyz")
    pitch_acc = np.degrees(np.arctan2(fx, np.hypot(fy, fz)))
    roll_acc = np.degrees(np.arctan2(-fy, -fz))
    dp = pitch_acc - d["pitch_deg"].to_numpy()
    dr = (roll_acc - d["roll_deg"].to_numpy() + 180.0) % 360.0 - 180.0
    assert np.median(np.abs(dp[static])) < 1.0
    assert np.median(np.abs(dr[static])) < 1.0


@pytest.mark.parametrize("key", ["01", "07"])
def test_field_magnitude_constant_when_undisturbed(shared_data, key):
    rec = _read(shared_data, key, downsample_hz=50.0)
    norm = np.linalg.norm(rec.mag_nT, axis=1)
    med = np.median(norm)
    assert 3.0e4 < med < 7.0e4  # µT converted to nT
    lo, hi = np.percentile(norm, [1, 99])
    assert (hi - lo) / med < 0.15  # uncalibrated MEMS sensor, but no disturbance


def test_attached_magnet_changes_field(shared_data):
    quiet = _read(shared_data, "07", downsample_hz=50.0)
    magnet = _read(shared_data, "36", downsample_hz=50.0)

    def spread(r):
        n = np.linalg.norm(r.mag_nT, axis=1)
        return np.percentile(n, 99.5) - np.percentile(n, 0.5)

    assert spread(magnet) > 1.5 * spread(quiet)


def test_gyro_rate_matches_reference_heading(shared_data):
    rec = _read(shared_data, "07", downsample_hz=50.0)
    d = rec.data
    ref = d["ref_heading_deg"].to_numpy()
    dref = (np.diff(ref) + 180.0) % 360.0 - 180.0
    integ = d["yaw_rate_dps"].to_numpy()[1:] * np.diff(rec.time_s)
    pitch = d["pitch_deg"].to_numpy()
    ok = np.isfinite(dref) & (np.abs(pitch[1:]) < 60.0)
    moving = ok & (np.abs(dref) > 0.5)
    # interval-mean Euler rate from the gyro reproduces the reference increments
    err = integ[ok] - dref[ok]
    assert np.median(np.abs(err)) < 0.1
    assert np.corrcoef(integ[moving], dref[moving])[0, 1] > 0.99


def test_full_rate_and_bad_options(shared_data, tmp_path):
    full = _read(shared_data, "36")
    assert abs(1.0 / np.median(np.diff(full.time_s)) - 285.714) < 0.5
    path = shared_data / "broad" / TRIALS["36"]
    with pytest.raises(RecordError, match="downsample_hz"):
        read_broad(path, downsample_hz=-1.0)
    with pytest.raises(RecordError, match="axis"):
        read_broad(path, axis_map="x,y")
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"not hdf5")
    with pytest.raises(RecordError, match="junk.hdf5"):
        read_broad(junk)
