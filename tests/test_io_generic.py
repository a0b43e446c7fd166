"""Generic CSV/Parquet reader with a TOML column map, helpers, and read_log dispatch."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from magheading.frames import body_field
from magheading.io import LogFormat, detect_format, read_log
from magheading.io.generic import interp_angle, interval_mean_rate
from magheading.record import FlightRecord, RecordError, write_record

MAP = """
axis_map = "x,-y,-z"
yaw_rate_timing = "instantaneous"
[columns]
time_s = "t_ms"
mag_x_nT = "bx"
mag_y_nT = "by"
mag_z_nT = "bz"
pitch_deg = "pitch"
roll_deg = "roll"
yaw_rate_dps = "yawrate"
ins_yaw_deg = "yaw"
[units]
mag = "uT"
angle = "rad"
rate = "rad/s"
time = "ms"
"""


def _source(n=200):
    t = np.arange(n) * 0.1
    yaw = np.radians(10.0) + np.radians(5.0) * t + 0.02 * t**2  # accelerating turn
    pitch = np.radians(4.0) * np.sin(0.3 * t)
    roll = np.radians(15.0) * np.sin(0.2 * t)
    h = body_field(yaw, pitch, roll, 50000.0, np.radians(65.0))
    sensor = h * np.array([1.0, -1.0, -1.0])  # FLU sensor
    df = pd.DataFrame(
        {
            "t_ms": 5000.0 + 1e3 * t,
            "bx": sensor[:, 0] / 1e3,
            "by": sensor[:, 1] / 1e3,
            "bz": sensor[:, 2] / 1e3,
            "pitch": pitch,
            "roll": roll,
            "yawrate": np.radians(5.0) + 0.04 * t,
            "yaw": yaw,
            "extra": 1.0,
        }
    )
    return df, t, h, yaw


def test_column_map_conversions(tmp_path):
    df, t, h, yaw = _source()
    src = tmp_path / "log.csv"
    df.to_csv(src, index=False)
    cmap = tmp_path / "map.toml"
    cmap.write_text(MAP)
    rec = read_log(src, column_map=cmap)
    assert np.allclose(rec.time_s, t)
    assert np.allclose(rec.mag_nT, h, rtol=1e-9, atol=1e-6)
    # instantaneous rate samples → interval means: exact for a linearly varying rate
    expect = np.degrees(np.diff(yaw) / np.diff(t))
    assert np.allclose(rec.column("yaw_rate_dps")[1:], expect, atol=1e-9)
    assert "extra" in rec.meta["dropped_columns"]


def test_parquet_and_canonical_roundtrip(tmp_path):
    df, *_ = _source()
    src = tmp_path / "log.parquet"
    df.to_parquet(src)
    cmap = tmp_path / "map.toml"
    cmap.write_text(MAP)
    rec = read_log(src, column_map=cmap)
    out = write_record(rec, tmp_path / "canon.csv")
    back = read_log(out)
    assert np.allclose(back.mag_nT, rec.mag_nT)
    assert detect_format(out) is LogFormat.TABLE


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda s: s.replace('mag = "uT"', 'mag = "tesla"'), "unknown mag unit 'tesla'"),
        (lambda s: s.replace("[units]", "[unit]"), "unknown key"),
        (lambda s: s.replace('ins_yaw_deg = "yaw"', 'heading = "yaw"'), "heading"),
        (lambda s: s.replace('"by"', '"b_y"'), "'b_y'"),
        (lambda s: s.replace('"x,-y,-z"', '"x,-y,-q"'), "axis"),
    ],
)
def test_bad_column_maps_rejected(tmp_path, edit, match):
    df, *_ = _source()
    src = tmp_path / "log.csv"
    df.to_csv(src, index=False)
    cmap = tmp_path / "map.toml"
    cmap.write_text(edit(MAP))
    with pytest.raises(RecordError, match=match):
        read_log(src, column_map=cmap)


def test_gyro_columns_give_euler_rate(tmp_path):
    t = np.arange(300) * 0.05
    yaw = 0.3 * t
    pitch = 0.1 * np.sin(t)
    roll = 0.4 * np.sin(0.5 * t)
    dy, dp, dr = 0.3 + 0 * t, 0.1 * np.cos(t), 0.2 * np.cos(0.5 * t)
    p = dr - dy * np.sin(pitch)
    q = dp * np.cos(roll) + dy * np.cos(pitch) * np.sin(roll)
    r = -dp * np.sin(roll) + dy * np.cos(pitch) * np.cos(roll)
    h = body_field(yaw, pitch, roll, 50000.0, 1.1)
    df = pd.DataFrame(
        {
            "t": t,
            "x": h[:, 0],
            "y": h[:, 1],
            "z": h[:, 2],
            "th": np.degrees(pitch),
            "ph": np.degrees(roll),
            "p": p,
            "q": q,
            "r": r,
        }
    )
    src = tmp_path / "g.csv"
    df.to_csv(src, index=False)
    cmap = tmp_path / "g.toml"
    cmap.write_text(
        '[columns]\ntime_s="t"\nmag_x_nT="x"\nmag_y_nT="y"\nmag_z_nT="z"\npitch_deg="th"\n'
        'roll_deg="ph"\ngyro_x="p"\ngyro_y="q"\ngyro_z="r"\n[units]\nrate="rad/s"\n'
    )
    rec = read_log(src, column_map=cmap)
    assert np.allclose(rec.column("yaw_rate_dps")[1:], np.degrees(0.3), atol=0.01)


def test_helpers():
    t = np.linspace(0, 10, 101)
    ang = np.radians(170.0) + np.radians(4.0) * t  # crosses ±180
    td = t[:-1] + 0.03
    got = interp_angle(t, np.angle(np.exp(1j * ang)), td)
    assert np.allclose(
        np.angle(np.exp(1j * (got - (np.radians(170) + np.radians(4) * td)))), 0, atol=1e-12
    )
    assert np.isnan(interp_angle(t, ang, [11.0])[0])
    rate = 1.0 + 2.0 * t  # integral t + t²
    tk = np.array([0.5, 1.7, 3.2])
    m = interval_mean_rate(t, rate, tk)
    exact = np.diff(tk + tk**2) / np.diff(tk)
    assert np.allclose(m[1:], exact, atol=1e-9)


def test_dispatch_errors(tmp_path):
    with pytest.raises(RecordError, match="no such file"):
        read_log(tmp_path / "missing.bin")
    f = tmp_path / "x.xyz"
    f.write_text("1")
    with pytest.raises(RecordError, match="unknown log format"):
        read_log(f)
    with pytest.raises(RecordError, match="unknown format 'foo'"):
        read_log(f, format="foo")
    h5 = tmp_path / "other.h5"
    import h5py

    with h5py.File(h5, "w") as g:
        g["stuff"] = np.zeros(3)
    with pytest.raises(RecordError, match="neither"):
        read_log(h5)
    df, *_ = _source()
    csv = tmp_path / "raw.csv"
    df.to_csv(csv, index=False)
    with pytest.raises(RecordError, match="missing required column"):
        read_log(csv)


def test_dispatch_broad_by_content(shared_data):
    path = shared_data / "broad" / "07_undisturbed_fast_rotation_B.hdf5"
    if not path.exists():
        pytest.skip("BROAD trial missing")
    assert detect_format(path) is LogFormat.BROAD
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = read_log(path, downsample_hz=25)
    assert isinstance(rec, FlightRecord) and rec.meta["source_format"] == "broad"
    with pytest.raises(RecordError, match="option"):
        read_log(path, fluxgate="b")


def test_cli_convert(tmp_path):
    from typer.testing import CliRunner

    from magheading.cli import app

    df, t, h, _ = _source()
    src = tmp_path / "log.csv"
    df.to_csv(src, index=False)
    cmap = tmp_path / "map.toml"
    cmap.write_text(MAP)
    out = tmp_path / "out.csv"
    res = CliRunner().invoke(app, ["convert", str(src), "-o", str(out), "--column-map", str(cmap)])
    assert res.exit_code == 0, res.output
    back = read_log(out)
    assert np.allclose(back.mag_nT, h, atol=1e-3)
    res = CliRunner().invoke(app, ["convert", str(src), "-o", str(out)])
    assert res.exit_code == 2 and "missing required column" in res.output
