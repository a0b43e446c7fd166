"""`calibrate`: coefficients from a flight, quality figures, refusal, ArduPilot acceptance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from magheading.calibrate import (
    CalibrationMethod,
    CalibrationOptions,
    CalibrationRefused,
    calibrate,
)
from magheading.calibration_export import apply_ardupilot, to_ardupilot
from magheading.cli import app
from magheading.frames import body_field
from magheading.record import write_record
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
    assert res.exit_code == 3
    assert "refused" in res.output and "observable" in res.output
    assert any(w in res.output for w in ("heading offset", "inseparable", "inclination"))
    assert not out.exists()
    res = runner.invoke(app, ["calibrate", str(path), "--export", "json", "-o", str(out),
                              "--force"])
    assert res.exit_code == 0 and "NOT OBSERVABLE" in res.output
    assert json.loads(out.read_text())["quality"]["observable"] is False
