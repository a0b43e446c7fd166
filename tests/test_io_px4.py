"""PX4 ULog reader on the shared sample log."""

from __future__ import annotations

import numpy as np
import pytest

from magheading.calibration_export import apply_px4
from magheading.frames import body_field
from magheading.io.px4 import Px4Topics, px4_rotation, read_px4, read_px4_topics
from magheading.onboard import MagInput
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


def test_truncated_and_foreign_files(ulg, tmp_path):
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(RecordError, match="bad.ulg.*ULog"):
        read_px4(bad)
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(ulg.read_bytes()[:4000])  # header/definitions only
    with pytest.raises(RecordError, match="cut.ulg"):
        read_px4(cut)


# --------------------------------------------------------------- which magnetometer, raw or not
def test_sample_log_primary_is_mag1_already_calibrated(rec, ulg):
    """The sample log's primary is MAG1 (CAL_MAG_PRIME 592905 = CAL_MAG1_ID); PX4 v1.11 logs it
    calibrated only (its 6 sensor_mag samples are already corrected by the driver), so the
    reader takes vehicle_magnetometer and carries CAL_MAG1_* for the export."""
    mi = MagInput.from_dict(rec.meta["mag_input"])
    assert (mi.topic, mi.instance, mi.device_id, mi.index) == ("vehicle_magnetometer", 0,
                                                               592905, 1)
    assert mi.primary == "CAL_MAG_PRIME" and mi.external is True
    assert mi.state == "applied" and mi.calibrated_on_board and mi.exportable
    assert "CAL_MAG1_XOFF" in mi.params and not any(k.startswith("CAL_MAG0") for k in mi.params)
    assert "already calibrated" in mi.describe() and "CAL_MAG1" in mi.describe()
    assert rec.meta["calibration_applied_by_px4"] is True
    # the reconstructed raw field, run through PX4's own chain R·S·(raw − OFF), is the log again
    raw = mi.raw_field(rec.mag_nT)
    again = apply_px4(mi.params, raw, mag_index=1, sensor_to_body=mi.sensor_to_body)
    np.testing.assert_allclose(again, rec.mag_nT, rtol=0, atol=1e-6)
    assert np.median(np.linalg.norm(raw - rec.mag_nT, axis=1)) > 30000.0  # offsets ≈ 0.68 G


def test_sample_log_sensor_mag_equals_vehicle_magnetometer(ulg, rec):
    """In v1.11 sensor_mag (here 6 samples at 1 Hz) is the driver-calibrated field: rotated with
    CAL_MAG1_ROT = 0 it equals vehicle_magnetometer, and it is not reported as raw."""
    sm = read_px4(ulg, mag_source="sensor_mag")
    mi = MagInput.from_dict(sm.meta["mag_input"])
    assert (mi.topic, mi.instance, mi.state) == ("sensor_mag", 1, "applied")
    t_sm = sm.time_s + sm.meta["time_origin_s"]
    t_vm = rec.time_s + rec.meta["time_origin_s"]
    near = np.array([np.argmin(np.abs(t_vm - t)) for t in t_sm])
    assert np.max(np.abs(t_vm[near] - t_sm)) < 1e-3  # the same samples (v1.11: equal stamps)
    np.testing.assert_allclose(sm.mag_nT, rec.mag_nT[near], rtol=0, atol=1e-3)


def _modern_topics(*, n_raw: int = 200, drop: tuple[str, ...] = (), comp: float = 0.0,
                   changed: list | None = None) -> tuple[Px4Topics, dict]:
    """A PX4 v1.13-like log: internal MAG (board rotation 4 + level offsets) and external MAG
    (CAL_MAG1_ROT 8), raw sensor_mag for both, vehicle_magnetometer = R·S·(raw − OFF) per sensor,
    the primary (external) named by sensors_status_mag."""
    rng = np.random.default_rng(3)
    t_us = (1_000_000 + np.arange(200) * 100_000).astype(np.uint64)
    yaw = np.radians(np.linspace(0.0, 700.0, 200))
    pitch = np.radians(5.0 * np.sin(np.linspace(0, 6, 200)))
    roll = np.radians(20.0 * np.sin(np.linspace(0, 9, 200)))
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_quat()  # x,y,z,w
    H = body_field(yaw, pitch, roll, 50000.0, np.radians(66.0))
    params: dict[str, float] = {"SENS_BOARD_ROT": 4, "SENS_BOARD_X_OFF": 1.5,
                                "SENS_BOARD_Y_OFF": -2.0, "SENS_BOARD_Z_OFF": 0.5,
                                "CAL_MAG_COMP_TYP": 1 if comp else 0}
    truth: dict = {}
    topics: dict = {("vehicle_attitude", 0): {"timestamp": t_us, "q[0]": q[:, 3],
                                              "q[1]": q[:, 0], "q[2]": q[:, 1],
                                              "q[3]": q[:, 2]},
                    ("sensors_status_mag", 0): {"timestamp": t_us[:1],
                                                "device_id_primary": np.array([0xA20901])}}
    for n, (dev, rot, ext) in enumerate(((0x10202, -1, 0), (0xA20901, 8, 1))):
        r_sb = (_euler(1.5, -2.0, 0.5) @ px4_rotation(8 if ext else 4))
        off = rng.normal(0, 0.05, 3)
        S = np.eye(3) + 0.02 * rng.normal(size=(3, 3))
        S = 0.5 * (S + S.T)
        for a, i in zip("XYZ", range(3), strict=True):
            params[f"CAL_MAG{n}_{a}OFF"] = off[i]
            params[f"CAL_MAG{n}_{a}SCALE"] = S[i, i]
            params[f"CAL_MAG{n}_{a}COMP"] = comp
        params[f"CAL_MAG{n}_XODIAG"], params[f"CAL_MAG{n}_YODIAG"] = S[0, 1], S[0, 2]
        params[f"CAL_MAG{n}_ZODIAG"] = S[1, 2]
        params[f"CAL_MAG{n}_ID"], params[f"CAL_MAG{n}_ROT"] = dev, rot
        # sensor sees its own hard/soft iron: raw_s = Rᵀ ((I + A) H + p) in gauss
        A_t = 0.03 * rng.normal(size=(3, 3))
        p_t = rng.normal(0, 3000.0, 3)
        raw_s = ((H @ (np.eye(3) + A_t).T + p_t) @ r_sb) / 1e5
        vm = (raw_s - off) @ S.T @ r_sb.T
        topics[("sensor_mag", n)] = {"timestamp": t_us[:n_raw], "device_id": np.full(n_raw, dev),
                                     "is_external": np.full(n_raw, ext),
                                     "x": raw_s[:n_raw, 0], "y": raw_s[:n_raw, 1],
                                     "z": raw_s[:n_raw, 2]}
        topics[("vehicle_magnetometer", n)] = {
            "timestamp": t_us, "device_id": np.full(200, dev),
            **{f"magnetometer_ga[{i}]": vm[:, i] for i in range(3)}}
        truth[n] = {"raw_s_nT": raw_s * 1e5, "R": r_sb, "A": A_t, "p": p_t, "H": H}
    for k in drop:
        params.pop(k)
    return Px4Topics(topics, params, changed or [], version=0x010D0000,
                     source="modern.ulg"), truth


def _euler(roll, pitch, yaw):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix()


def test_modern_log_takes_the_primarys_raw_sensor_mag():
    log, truth = _modern_topics()
    rec = read_px4_topics(log)
    mi = MagInput.from_dict(rec.meta["mag_input"])
    assert (mi.topic, mi.instance, mi.device_id, mi.index, mi.state) == (
        "sensor_mag", 1, 0xA20901, 1, "raw")
    assert mi.primary == "sensors_status_mag.device_id_primary" and mi.external
    # rotated with CAL_MAG1_ROT 8 and the level adjustment (v1.12+ applies it to externals too)
    np.testing.assert_allclose(mi.sensor_to_body, truth[1]["R"], atol=1e-12)
    np.testing.assert_allclose(rec.mag_nT, truth[1]["raw_s_nT"] @ truth[1]["R"].T, atol=1e-6)
    assert "raw" in mi.describe() and "already calibrated" not in mi.describe()


def test_modern_log_without_enough_raw_uses_vehicle_magnetometer_composed_exactly():
    log, truth = _modern_topics(n_raw=10)
    rec = read_px4_topics(log)
    mi = MagInput.from_dict(rec.meta["mag_input"])
    assert (mi.topic, mi.instance, mi.state, mi.index) == ("vehicle_magnetometer", 1,
                                                           "applied", 1)
    assert any("10 samples" in n for n in mi.notes)
    # composition: the raw body field rebuilt from the calibrated topic is R·raw_s exactly
    np.testing.assert_allclose(mi.raw_field(rec.mag_nT), truth[1]["raw_s_nT"] @ truth[1]["R"].T,
                               atol=1e-6)


@pytest.mark.parametrize("kw, match", [
    ({"drop": ("CAL_MAG1_XOFF",)}, "CAL_MAG1_XOFF not in the log"),
    ({"comp": 0.01}, "power compensation"),
    ({"changed": [(5_000_000, "CAL_MAG1_YOFF", 0.3)]}, "CAL_MAG1_YOFF changed"),
])
def test_calibrated_input_with_unknown_parameters_is_unknown(kw, match):
    log, _ = _modern_topics(n_raw=0, **kw)
    rec = read_px4_topics(log)
    mi = MagInput.from_dict(rec.meta["mag_input"])
    assert mi.topic == "vehicle_magnetometer" and mi.state == "unknown" and not mi.exportable
    assert match in mi.reason and "UNKNOWN" in mi.describe()
    with pytest.raises(ValueError, match=match):
        mi.to_raw(np.zeros((3, 3)), np.zeros(3))


def test_sensor_mag_without_rotation_needs_axis_map():
    log, _ = _modern_topics(drop=("CAL_MAG1_ROT",))
    with pytest.raises(RecordError, match="axis_map"):
        read_px4_topics(log, mag_source="sensor_mag")
    rec = read_px4_topics(log, mag_source="sensor_mag", axis_map="x,y,z")
    assert MagInput.from_dict(rec.meta["mag_input"]).state == "raw"


def test_px4_rotation_table():
    assert np.allclose(px4_rotation(0), np.eye(3))
    assert np.allclose(px4_rotation(4), np.diag([-1.0, -1.0, 1.0]))  # yaw 180
    assert np.allclose(px4_rotation(8), np.diag([1.0, -1.0, -1.0]))  # roll 180
    assert np.allclose(px4_rotation(2) @ [1.0, 0, 0], [0, 1.0, 0])  # yaw 90: x → y
    with pytest.raises(ValueError):
        px4_rotation(48)
