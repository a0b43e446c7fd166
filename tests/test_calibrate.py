"""`calibrate`: coefficients from a flight, quality figures, refusal, ArduPilot acceptance."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from magheading.calibrate import (
    CalibrationMethod,
    CalibrationOptions,
    CalibrationRefused,
    ExportRefused,
    calibrate,
    export_calibration,
    magnetometer_noise_nT,
)
from magheading.calibration_export import apply_ardupilot, apply_px4, to_ardupilot, to_px4
from magheading.cli import EXIT_REFUSED, EXIT_UNRELIABLE, app
from magheading.frames import body_field
from magheading.onboard import META_KEY, MagInput
from magheading.record import FlightRecord, write_record
from magheading.scenario import idealized, load_scenario, simulate

_SCENARIO_DIR = Path(__file__).resolve().parents[1] / "magheading" / "scenarios"
_SYM_A = "A = [[0.040, 0.025, -0.015],\n     [0.025, -0.030, 0.020],\n     [-0.015, 0.020, 0.050]]\n"


def _symmetric_box(tmp_path: Path) -> Path:
    """compensation-box with a symmetric soft-iron matrix (what ArduPilot can hold), no eddy."""
    text = (_SCENARIO_DIR / "compensation-box.toml").read_text(encoding="utf-8")
    a = text.index("A = [[")
    b = text.index("p_nT", a)
    text = text[:a] + _SYM_A + text[b:]
    e = text.index("[carrier.eddy]")
    f = text.index("[fluxgate]")
    out = tmp_path / "sym-box.toml"
    out.write_text(text[:e] + text[f:], encoding="utf-8")
    return out


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cal")
    # the exported parameters against the true coefficients: an identity of the ideal world
    rec = simulate(idealized(load_scenario(_symmetric_box(tmp))), seed=4, minutes=5.0)
    path = write_record(rec, tmp / "box.csv")
    return rec, path


def _true_body_field(rec) -> np.ndarray:
    d = rec.data
    return body_field(np.radians(d["true_heading_mag_deg"].to_numpy(float)),
                      np.radians(d["true_pitch_deg"].to_numpy(float)),
                      np.radians(d["true_roll_deg"].to_numpy(float)),
                      d["true_field_nT"].to_numpy(float),
                      np.radians(d["true_inclination_deg"].to_numpy(float)))


@pytest.mark.parametrize("method", list(CalibrationMethod))
def test_ardupilot_parameters_reproduce_the_true_field_to_1_percent(box, method):
    """Exported COMPASS_* applied with ArduPilot's correction M·(s·(raw + OFS)) give the true body
    field within 1 % (99th percentile of |error|/|H|); the raw field is far off (test can fail)."""
    rec, _ = box
    cal = calibrate(rec, CalibrationOptions(method=method))
    assert cal.observable
    params = to_ardupilot(cal.A, cal.p_nT)
    H = _true_body_field(rec)
    corrected = apply_ardupilot(params, rec.mag_nT)
    rel = np.linalg.norm(corrected - H, axis=1) / np.linalg.norm(H, axis=1)
    raw_rel = np.linalg.norm(rec.mag_nT - H, axis=1) / np.linalg.norm(H, axis=1)
    assert np.percentile(raw_rel, 50) > 0.05
    assert np.percentile(rel, 99) <= 0.01, np.percentile(rel, [50, 99])
    # symmetric truth: almost nothing is lost to the autopilot's symmetric matrix
    assert cal.rotation_angle_deg < 0.5
    # quality figures are those of a good calibration
    assert cal.residual_rms_nT < 0.02 * 50000.0
    assert 0.0 < cal.heading_sigma_deg < 1.0


def test_cli_exports_json_ardupilot_px4(box, tmp_path):
    _, path = box
    runner = CliRunner()
    out_json = tmp_path / "cal.json"
    res = runner.invoke(app, ["calibrate", str(path), "--export", "json", "-o", str(out_json)])
    assert res.exit_code == 0, res.output
    d = json.loads(out_json.read_text())
    assert np.shape(d["A"]) == (3, 3) and len(d["p_nT"]) == 3
    assert set(d["sigma"]) == {"a", "b", "c", "d", "e", "f", "g", "h", "k", "P_nT", "Q_nT", "R_nT"}
    assert all(v > 0 for v in d["sigma"].values())
    q = d["quality"]
    assert q["observable"] is True and q["residual_rms_nT"] > 0
    assert q["predicted_heading_sigma_deg"] > 0 and len(q["information_eigenvalues"]) == 14
    # the ArduPilot parameters in the JSON invert our model: OFS = −p in mG
    np.testing.assert_allclose([d["ardupilot"][f"COMPASS_OFS_{a}"] for a in "XYZ"],
                               -np.asarray(d["p_nT"]) / 100.0)
    out_ap = tmp_path / "cal.param"
    res = runner.invoke(app, ["calibrate", str(path), "--export", "ardupilot", "-o", str(out_ap),
                              "--method", "batch"])
    assert res.exit_code == 0, res.output
    names = {ln.split(",")[0] for ln in out_ap.read_text().splitlines() if not ln.startswith("#")}
    assert {"COMPASS_OFS_X", "COMPASS_DIA_Z", "COMPASS_ODI_Y", "COMPASS_SCALE"} <= names
    out_px = tmp_path / "cal.params"
    res = runner.invoke(app, ["calibrate", str(path), "--export", "px4", "-o", str(out_px),
                              "--mag-index", "1"])
    assert res.exit_code == 0, res.output
    assert "CAL_MAG1_XOFF" in out_px.read_text() and "CAL_MAG1_ZODIAG" in out_px.read_text()


def test_cli_rejects_bad_choices(box, tmp_path):
    _, path = box
    runner = CliRunner()
    res = runner.invoke(app, ["calibrate", str(path), "--export", "mavlink", "-o", "x"])
    assert res.exit_code != 0 and "--export" in res.output
    res = runner.invoke(app, ["calibrate", str(path), "--export", "json", "-o", "x",
                              "--method", "ouija"])
    assert res.exit_code != 0 and "--method" in res.output


@pytest.fixture(scope="module")
def level(tmp_path_factory):
    rec = simulate("level-cruise", seed=2, minutes=4.0)
    return rec, write_record(rec, tmp_path_factory.mktemp("lvl") / "level.csv")


def test_level_flight_is_refused_with_the_reason(level, tmp_path):
    rec, path = level
    with pytest.raises(CalibrationRefused) as info:
        calibrate(rec)
    cal = info.value.calibration
    assert not cal.observable and cal.weak
    assert cal.eigenvalues[0] < 100.0
    # the honest level-flight heading σ is degrees, not hundredths
    assert cal.heading_sigma_deg > 1.0
    runner = CliRunner()
    out = tmp_path / "cal.json"
    res = runner.invoke(app, ["calibrate", str(path), "--export", "json", "-o", str(out)])
    assert res.exit_code == EXIT_REFUSED
    assert "refused" in res.output and "observable" in res.output
    assert any(w in res.output for w in ("heading offset", "inseparable", "inclination"))
    assert not out.exists()
    res = runner.invoke(app, ["calibrate", str(path), "--export", "json", "-o", str(out),
                              "--force"])
    # written, but "finished and unreliable": the exit code says so
    assert res.exit_code == EXIT_UNRELIABLE and "NOT OBSERVABLE" in res.output
    assert json.loads(out.read_text())["quality"]["observable"] is False


# ------------------------------------------------------------------ implausible residual: refused
def test_good_flight_residual_is_near_the_noise_and_allowed(box):
    rec, _ = box
    cal = calibrate(rec, CalibrationOptions(method=CalibrationMethod.BATCH))
    assert cal.plausible and cal.reliable and not cal.implausible
    assert 5.0 < cal.noise_nT < 30.0  # the simulated 10-nT fluxgate, measured on the log
    assert cal.max_residual_nT == 250.0 and cal.fit_residual_rms_nT < 100.0
    assert cal.residual_rms_nT < cal.max_model_residual_nT


def test_broken_field_is_refused_naming_the_residual(box, tmp_path):
    """A dead z axis (stuck at 40 000 nT): no Poisson model fits it — thousands of nT of
    compensated-field residual; calibrate refuses (exit 4, nothing written) and names the
    residual and the limit; --force writes it with exit 3."""
    rec, _ = box
    d = rec.data.copy()
    d["mag_z_nT"] = 40000.0 + np.random.default_rng(0).normal(0.0, 10.0, len(d))
    path = write_record(FlightRecord(d, dict(rec.meta)), tmp_path / "deadz.csv")
    out = tmp_path / "cal.param"
    runner = CliRunner()
    res = runner.invoke(app, ["calibrate", str(path), "--export", "ardupilot", "-o", str(out),
                              "--method", "batch"])
    assert res.exit_code == EXIT_REFUSED, res.output
    assert not out.exists()
    msg = res.output
    assert "implausible" in msg and "compensated-field residual" in msg
    m = re.search(r"residual (\d+) nT rms against the fitted field modulus exceeds (\d+) nT",
                  msg)
    assert m and int(m.group(1)) > 1000 and int(m.group(2)) == 250, msg
    res = runner.invoke(app, ["calibrate", str(path), "--export", "ardupilot", "-o", str(out),
                              "--method", "batch", "--force"])
    assert res.exit_code == EXIT_UNRELIABLE, res.output
    assert out.exists() and "IMPLAUSIBLE" in res.output


def test_noise_estimate_and_limit_option():
    rng = np.random.default_rng(1)
    t = np.linspace(0, 60, 3000)
    slow = 50000.0 * np.column_stack([np.cos(0.1 * t), np.sin(0.1 * t), 0.5 + 0 * t])
    for sigma in (10.0, 300.0):
        est = magnetometer_noise_nT(slow + rng.normal(0, sigma, slow.shape))
        assert abs(est / sigma - 1.0) < 0.1
    with pytest.raises(ValueError, match="max_residual_nT"):
        CalibrationOptions(max_residual_nT=0.0)


# ------------------------------------------------------- already calibrated on board: composition
def _px4_chain(seed: int = 7):
    """Synthetic PX4 on-board calibration: S symmetric, OFF, R = level·rot(CAL_MAG2_ROT 8)."""
    from scipy.spatial.transform import Rotation

    from magheading.io.px4 import px4_rotation

    rng = np.random.default_rng(seed)
    S = np.eye(3) + 0.03 * rng.normal(size=(3, 3))
    S = 0.5 * (S + S.T)
    off_g = rng.normal(0.0, 0.04, 3)
    R = Rotation.from_euler("ZYX", [0.5, -2.0, 1.5], degrees=True).as_matrix() @ px4_rotation(8)
    params = {f"CAL_MAG2_{a}OFF": off_g[i] for i, a in enumerate("XYZ")}
    params.update({f"CAL_MAG2_{a}SCALE": S[i, i] for i, a in enumerate("XYZ")})
    params.update({"CAL_MAG2_XODIAG": S[0, 1], "CAL_MAG2_YODIAG": S[0, 2],
                   "CAL_MAG2_ZODIAG": S[1, 2]})
    w0 = R @ S @ R.T
    mi = MagInput(autopilot="px4", topic="vehicle_magnetometer", instance=0, state="applied",
                  index=2, device_id=1234, external=True, params=params,
                  onboard_A=np.linalg.inv(w0) - np.eye(3), onboard_p_nT=R @ off_g * 1e5,
                  sensor_to_body=R)
    return mi, params, R


def test_composition_with_px4_onboard_calibration_is_exact():
    """raw_s = Rᵀ((I+A)B + p); PX4 logs c = R S (raw_s − OFF); the exact fit on c composed with
    the on-board correction gives back (A, p), and PX4's chain with the exported CAL_MAG2_* on the
    raw samples gives B."""
    mi, params, R = _px4_chain()
    rng = np.random.default_rng(2)
    B = rng.normal(0.0, 30000.0, (50, 3))
    A_t = np.array([[0.04, 0.02, -0.01], [0.02, -0.03, 0.015], [-0.01, 0.015, 0.05]])
    p_t = np.array([2500.0, -1800.0, 900.0])
    raw_s = (B @ (np.eye(3) + A_t).T + p_t) @ R  # rows: Rᵀ raw_b
    c = apply_px4(params, raw_s, mag_index=2, sensor_to_body=R)
    # the coefficients of the field PX4 logs: c = (I + A_c) B + p_c exactly
    m0_inv = np.linalg.inv(np.eye(3) + mi.onboard_A)
    A_c = m0_inv @ (np.eye(3) + A_t) - np.eye(3)
    p_c = m0_inv @ (p_t - mi.onboard_p_nT)
    np.testing.assert_allclose(c, B @ (np.eye(3) + A_c).T + p_c, atol=1e-6)
    A_tot, p_tot = mi.to_raw(A_c, p_c)
    np.testing.assert_allclose(A_tot, A_t, atol=1e-12)
    np.testing.assert_allclose(p_tot, p_t, atol=1e-8)
    np.testing.assert_allclose(mi.raw_field(c), raw_s @ R.T, atol=1e-6)
    exported = to_px4(A_tot, p_tot, mag_index=2, sensor_to_body=R)
    np.testing.assert_allclose(apply_px4(exported, raw_s, mag_index=2, sensor_to_body=R), B,
                               atol=1e-6)
    # exporting the fit on c as if it were raw is what the finding was: far off
    naive = to_px4(A_c, p_c, mag_index=2, sensor_to_body=R)
    err = apply_px4(naive, raw_s, mag_index=2, sensor_to_body=R) - B
    assert np.median(np.linalg.norm(err, axis=1)) > 1000.0


@pytest.fixture(scope="module")
def onboard(box):
    """The box flight as PX4 would log it after its own (imperfect) calibration."""
    rec, _ = box
    mi, params, R = _px4_chain()
    raw_s = rec.mag_nT @ R  # the sensor's axes: raw_b = R raw_s
    c = apply_px4(params, raw_s, mag_index=2, sensor_to_body=R)
    d = rec.data.copy()
    d[["mag_x_nT", "mag_y_nT", "mag_z_nT"]] = c
    logged = FlightRecord(d, {**rec.meta, META_KEY: mi.to_dict()})
    cal = calibrate(logged, CalibrationOptions(method=CalibrationMethod.BATCH))
    return rec, logged, cal, params, R, raw_s


def test_calibrated_input_export_is_relative_to_raw(onboard, tmp_path):
    rec, _, cal, _, R, raw_s = onboard
    assert cal.reliable and cal.mag_input is not None and cal.mag_input.state == "applied"
    path = export_calibration(cal, "px4", tmp_path / "cal.params")  # slot from the log: 2
    exported = {ln.split("\t")[2]: float(ln.split("\t")[3])
                for ln in path.read_text().splitlines() if not ln.startswith("#")}
    assert set(exported) >= {"CAL_MAG2_XOFF", "CAL_MAG2_ZODIAG"}
    assert not any(k.startswith("CAL_MAG0") for k in exported)
    H = _true_body_field(rec)
    corrected = apply_px4(exported, raw_s, mag_index=2, sensor_to_body=R)
    rel = np.linalg.norm(corrected - H, axis=1) / np.linalg.norm(H, axis=1)
    assert np.percentile(rel, 99) <= 0.01, np.percentile(rel, [50, 99])
    d = json.loads(export_calibration(cal, "json", tmp_path / "cal.json").read_text())
    assert d["input"]["state"] == "applied" and d["relative_to_raw"] is not None
    assert d["px4"] is not None and d["ardupilot"] is None  # a PX4 log: no ArduPilot parameters
    assert "another chain" in d["export_refused"]["ardupilot"]


def test_calibrated_input_with_unknown_parameters_refuses_autopilot_export(onboard, tmp_path):
    """On-board calibration unknown: estimating and JSON are fine, PX4/ArduPilot parameters are
    refused (exit 4) with the reason; the JSON says why and has no parameter sets."""
    _, logged, _, _, _, _ = onboard
    unknown = MagInput(autopilot="px4", topic="vehicle_magnetometer", instance=0,
                       state="unknown", index=2, reason="CAL_MAG2_XOFF not in the log's parameters")
    rec_u = FlightRecord(logged.data, {**logged.meta, META_KEY: unknown.to_dict()})
    path = write_record(rec_u, tmp_path / "unknown.csv")
    runner = CliRunner()
    out = tmp_path / "cal.params"
    res = runner.invoke(app, ["calibrate", str(path), "--export", "px4", "-o", str(out),
                              "--method", "batch"])
    assert res.exit_code == EXIT_REFUSED, res.output
    assert not out.exists()
    assert "export refused" in res.output and "CAL_MAG2_XOFF not in the log" in res.output
    cal_u = calibrate(rec_u, CalibrationOptions(method=CalibrationMethod.BATCH))
    with pytest.raises(ExportRefused, match="UNKNOWN"):
        export_calibration(cal_u, "px4", tmp_path / "x.params")
    d = json.loads(export_calibration(cal_u, "json", tmp_path / "cal.json").read_text())
    assert d["px4"] is None and d["ardupilot"] is None and "relative_to_raw" not in d
    assert "cannot be computed" in d["export_refused"]["px4"]
    assert d["input"]["state"] == "unknown"


# ------------------------------------------------------------------ the PX4 sample log, end to end
def test_px4_sample_log_reports_its_input_and_writes_cal_mag1(shared_data, tmp_path):
    ulg = shared_data / "px4" / "sample_log_small.ulg"
    if not ulg.exists():
        pytest.skip("sample_log_small.ulg missing")
    runner = CliRunner()
    out = tmp_path / "cal.params"
    # 6.5 s on the ground: refused (exit 4) — and the refusal says what was read
    res = runner.invoke(app, ["calibrate", str(ulg), "--export", "px4", "-o", str(out)])
    assert res.exit_code == EXIT_REFUSED and not out.exists()
    assert "vehicle_magnetometer instance 0 (device 592905, CAL_MAG1" in res.output
    assert "already calibrated on board" in res.output
    res = runner.invoke(app, ["calibrate", str(ulg), "--export", "px4", "-o", str(out),
                              "--force", "--mag-index", "0"])
    assert res.exit_code == EXIT_REFUSED and "another sensor" in res.output
    # the slot is the log's, and the composition is exact on the log's own parameters: a new
    # fit that finds nothing to correct (A = 0, p = 0) exports CAL_MAG1_* as they are
    from dataclasses import replace

    from magheading.calibrate import ExportOptions, export_slot
    from magheading.calibration_export import RotationHandling
    from magheading.io import read_log

    cal = calibrate(read_log(ulg), CalibrationOptions(refuse=False))
    assert export_slot(cal, "px4", None) == 1
    null = replace(cal, A=np.zeros((3, 3)), p_nT=np.zeros(3))
    path = export_calibration(null, "px4", out,
                              options=ExportOptions(rotation=RotationHandling.POLAR))
    got = {ln.split("\t")[2]: float(ln.split("\t")[3])
           for ln in path.read_text().splitlines() if not ln.startswith("#")}
    assert got and all(k.startswith("CAL_MAG1_") for k in got)
    for k, v in cal.mag_input.params.items():
        if k in got:
            assert abs(got[k] - v) < 1e-7, (k, got[k], v)
    assert {"CAL_MAG1_XOFF", "CAL_MAG1_YSCALE"} <= set(got)
