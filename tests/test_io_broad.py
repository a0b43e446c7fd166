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


# ---------------------------------------------------------------- strapdown heading-rate input


def test_strapdown_exact_for_constant_rate():
    from scipy.spatial.transform import Rotation

    from magheading.io.broad import strapdown_attitude

    fs = 200.0
    t = np.arange(2000) / fs
    w = np.array([0.7, -1.1, 2.3])  # rad/s, body axes
    c0 = Rotation.from_euler("ZYX", [0.4, 1.2, -0.5])
    truth = c0 * Rotation.from_rotvec(t[:, None] * w)
    valid = np.zeros(len(t), bool)
    valid[100:] = True  # starts from the reference at sample 100, backwards before it
    for aiding in (False, True):
        est = strapdown_attitude(t, np.tile(w, (len(t), 1)), truth, valid, tilt_aiding=aiding)
        assert np.degrees((truth.inv() * est).magnitude()).max() < 1e-6


def _heading_vs_reference(rec):
    d = rec.data
    t = rec.time_s
    psi = np.r_[0.0, np.cumsum(np.radians(d["yaw_rate_dps"].to_numpy()[1:]) * np.diff(t))]
    ref = np.radians(d["ref_heading_deg"].to_numpy())
    # Euler heading increments are ill-conditioned at high pitch: compare at |pitch| < 60°
    ok = np.isfinite(ref) & (np.abs(d["pitch_deg"].to_numpy()) < 60.0)
    return t, psi, ref, ok


def _wrap_deg(x):
    return (np.degrees(x) + 180.0) % 360.0 - 180.0


@pytest.mark.parametrize("key", ["07", "30"])
def test_integrated_yaw_rate_tracks_reference_over_10_s(shared_data, key):
    rec = _read(shared_data, key, downsample_hz=50.0)
    t, psi, ref, ok = _heading_vs_reference(rec)
    w = int(round(10.0 / np.median(np.diff(t))))
    s = np.arange(0, len(t) - w, 5)
    e = s + w
    g = ok[s] & ok[e]
    assert g.sum() > 500
    err = _wrap_deg((psi[e] - psi[s]) - (ref[e] - ref[s]))[g]
    # measured: max 2.7° (07) and 3.2° (30); p95 1.1° / 2.7°
    assert np.max(np.abs(err)) < 5.0
    assert np.percentile(np.abs(err), 95) < 3.5


def test_trial_30_heading_no_longer_drifts_by_tens_of_degrees(shared_data):
    rec = _read(shared_data, "30", downsample_hz=50.0)
    t, psi, ref, ok = _heading_vs_reference(rec)
    i0 = int(np.argmax(ok))
    drift = _wrap_deg(psi - ref - (psi[i0] - ref[i0]))[ok]
    # measured: 17.5° at most over 175 s (≈ 0.1°/s of MEMS gyro drift), 16.7° at the end;
    # the Euler-rate input drifted ~150° (next test)
    assert np.max(np.abs(drift)) < 25.0
    assert rec.meta["gimbal_lock_rows"] > 0  # trial 30 passes 85° of pitch
    assert rec.meta["gimbal_lock_spans_s"]
    assert rec.meta["yaw_rate"].startswith("gyro strapdown")


def test_euler_rate_formula_drifts_near_gimbal_lock(shared_data):
    """The old input (Euler rate at full rate) on trial 30: the failure the reader avoids."""
    from scipy.spatial.transform import Rotation

    from magheading.io.broad import M_NED_ENU
    from magheading.io.generic import euler_yaw_rate

    path = shared_data / "broad" / TRIALS["30"]
    if not path.exists():
        pytest.skip(f"{path.name} missing")
    import h5py

    with h5py.File(path, "r") as f:
        gyr, quat = f["imu_gyr"][()], f["opt_quat"][()]
        fs = float(f.attrs["sampling_rate"])
    m_bs = np.diag([1.0, -1.0, -1.0])
    ok = np.isfinite(quat).all(axis=1)
    t = np.arange(len(gyr)) / fs
    c = Rotation.from_matrix(
        M_NED_ENU @ Rotation.from_quat(quat[ok][:, [1, 2, 3, 0]]).as_matrix() @ m_bs.T
    )
    eul = c.as_euler("ZYX")
    pitch = np.interp(t, t[ok], eul[:, 1])
    roll = np.interp(t, t[ok], np.unwrap(eul[:, 2]))
    rate = euler_yaw_rate(gyr @ m_bs.T, pitch, roll)
    psi = np.cumsum(rate) / fs
    low = np.abs(eul[:, 1]) < np.radians(60.0)
    drift = _wrap_deg(psi[ok] - eul[:, 0] - (psi[ok][0] - eul[0, 0]))[low]
    assert np.max(np.abs(drift)) > 60.0


def test_mag_delay_option(shared_data):
    from scipy.spatial.transform import Rotation

    from magheading.io.broad import MEASURED_MAG_DELAY_S

    def residual(delay):
        rec = _read(shared_data, "07", mag_delay_s=delay)
        d = rec.data
        e = np.radians(d[["ref_heading_deg", "pitch_deg", "roll_deg"]].to_numpy())
        ok = np.isfinite(e).all(axis=1) & (d["movement"].to_numpy() > 0.5)
        # field = K · vec(C_bn) + p contains every (I + A) C_bn h + p model
        x = np.c_[Rotation.from_euler("ZYX", e[ok]).inv().as_matrix().reshape(-1, 9),
                  np.ones(ok.sum())]
        y = rec.mag_nT[ok]
        coef = np.linalg.lstsq(x, y, rcond=None)[0]
        return float(np.sqrt(np.mean((y - x @ coef) ** 2))), rec

    r0, rec0 = residual(0.0)
    r1, rec1 = residual(MEASURED_MAG_DELAY_S)
    r2, _ = residual(2.0 * MEASURED_MAG_DELAY_S)
    # measured: 2.87 µT, 0.89 µT, 2.9 µT; the minimum of a 2-ms scan is at 15.4 ms
    assert r1 < 0.5 * r0 and r1 < 0.5 * r2
    assert rec0.meta["dropped_mag_rows"] == 0 and rec0.meta["mag_delay_s"] == 0.0
    fs = rec1.meta["sampling_rate_hz"]
    assert rec1.meta["dropped_mag_rows"] == int(np.ceil(MEASURED_MAG_DELAY_S * fs - 1e-9))
    assert len(rec1) == len(rec0) - rec1.meta["dropped_mag_rows"]
    with pytest.raises(RecordError, match="mag_delay_s"):
        read_broad(shared_data / "broad" / TRIALS["07"], mag_delay_s=float("nan"))
    with pytest.raises(RecordError, match="gyro_bias"):
        read_broad(shared_data / "broad" / TRIALS["07"], gyro_bias="mean")
