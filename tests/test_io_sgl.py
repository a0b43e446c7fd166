"""SGL/MagNav HDF5 reader on a file written here from a known synthetic truth."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from magheading.frames import body_field
from magheading.io.sgl import read_sgl
from magheading.record import RecordError


def _write(path, *, flux_map=np.eye(3), drop=()):
    t = 1000.0 + np.arange(0, 60.0, 0.1)
    yaw = np.radians(350.0 + 3.0 * t - 3000.0)  # crosses north, 3 °/s
    pitch = np.radians(3.0 * np.sin(0.2 * t))
    roll = np.radians(20.0 * np.sin(0.1 * t))
    h = body_field(yaw, pitch, roll, 54000.0, np.radians(70.0))
    carrier = h + np.array([300.0, -200.0, 150.0])
    flux = carrier @ flux_map.T  # body -> fluxgate axes
    with h5py.File(path, "w") as f:
        f["tt"] = t
        for g, scale in zip("abcd", (1.0, 1.0, 1.1, 0.9), strict=True):
            for i, a in enumerate("xyz"):
                name = f"flux_{g}_{a}"
                if name not in drop:
                    f[name] = flux[:, i] * scale
        f["ins_pitch"] = np.degrees(pitch)
        f["ins_roll"] = np.degrees(roll)
        f["ins_yaw"] = np.degrees(yaw) % 360.0
        f["lat"] = 45.0 + 1e-4 * (t - t[0])
        f["lon"] = -75.5 + np.zeros_like(t)
        f["utm_z"] = 400.0 + np.zeros_like(t)
        f["mag_1_c"] = 54000.0 + np.zeros_like(t)
    return t, carrier, np.degrees(yaw)


def test_read_back_truth(tmp_path):
    path = tmp_path / "flt.h5"
    t, carrier, yaw_deg = _write(path)
    rec = read_sgl(path)
    assert np.allclose(rec.mag_nT, carrier, atol=1e-6)
    assert np.allclose(rec.time_s, t - t[0])
    assert np.allclose(rec.column("yaw_rate_dps")[1:], 3.0, atol=1e-6)  # across the 360→0 wrap
    assert np.allclose(rec.column("alt_m"), 400.0)
    assert "mag_1_c" in rec.meta["dropped"]
    assert rec.meta["vertical_check"] > 0.8  # sin(70°) ≈ 0.94 in the northern hemisphere


def test_fluxgate_choice_and_axis_override(tmp_path):
    path = tmp_path / "flt.h5"
    # fluxgate mounted with x = body -y, y = body x (flux = F @ body)
    f_map = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    _, carrier, _ = _write(path, flux_map=f_map)
    rec = read_sgl(path, fluxgate="c", axis_map="y,-x,z")  # body = Fᵀ flux
    assert np.allclose(rec.mag_nT, 1.1 * carrier, atol=1e-6)
    wrong = read_sgl(path, fluxgate="c")
    assert not np.allclose(wrong.mag_nT, 1.1 * carrier, atol=1.0)


def test_errors_name_file_and_problem(tmp_path):
    path = tmp_path / "partial.h5"
    _write(path, drop=("flux_b_y",))
    with pytest.raises(RecordError, match="partial.h5.*flux_b_y"):
        read_sgl(path)
    with pytest.raises(RecordError, match="fluxgate 'e'"):
        read_sgl(path, fluxgate="e")
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"\x89HDF\r\n" + b"\x00" * 20)
    with pytest.raises(RecordError, match="bad.h5"):
        read_sgl(bad)
