"""PX4 ULog reader on the shared sample log."""

from __future__ import annotations

import numpy as np
import pytest

from magheading.io.px4 import read_px4
from magheading.record import RecordError


@pytest.fixture(scope="module")
def ulg(shared_data):
    path = shared_data / "px4" / "sample_log_small.ulg"
    if not path.exists():
        pytest.skip("sample_log_small.ulg missing")
    return path


@pytest.fixture(scope="module")
def rec(ulg):
    return read_px4(ulg)


def test_record_valid_and_plausible(rec):
    assert rec.meta["source_format"] == "px4-ulog"
    assert len(rec) > 100
    norm = np.linalg.norm(rec.mag_nT, axis=1)
    assert np.all((norm > 2.0e4) & (norm < 7.0e4))  # tens of thousands of nT
    assert np.all(np.abs(rec.column("pitch_deg")) <= 90.0)
    assert np.all(np.abs(rec.column("roll_deg")) <= 180.0)
    yaw = rec.column("ins_yaw_deg")
    assert np.all((yaw >= 0.0) & (yaw < 360.0))
    assert np.all(np.diff(rec.time_s) > 0)
    # sample log is from Trondheim (≈63.4 N, 10.4 E)
    assert abs(np.nanmedian(rec.column("lat_deg")) - 63.4) < 0.5
    assert rec.data["time_utc"].iloc[0].startswith("2021-")


def test_yaw_rate_follows_interval_convention(rec, ulg):
    # the attitude-differenced option must reproduce ins_yaw increments exactly
    alt = read_px4(ulg, yaw_rate_source="attitude")
    t = alt.time_s
    d = (np.diff(alt.column("ins_yaw_deg")) + 180.0) % 360.0 - 180.0
    assert np.allclose(alt.column("yaw_rate_dps")[1:] * np.diff(t), d, atol=1e-9)
    # gyro-derived rates are finite and of the same order (the EKF's gyro bias is still
    # converging in this short log, so they differ by a few °/s)
    r = rec.column("yaw_rate_dps")
    assert np.all(np.isfinite(r)) and np.max(np.abs(r)) < 50.0


def test_sensor_mag_needs_axis_map(ulg):
    with pytest.raises(RecordError, match="axis_map"):
        read_px4(ulg, mag_source="sensor_mag")


def test_truncated_and_foreign_files(ulg, tmp_path):
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(RecordError, match="bad.ulg.*ULog"):
        read_px4(bad)
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(ulg.read_bytes()[:4000])  # header/definitions only
    with pytest.raises(RecordError, match="cut.ulg"):
        read_px4(cut)
