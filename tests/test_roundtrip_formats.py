"""Round trip: simulate → write in the formats the readers accept → read → same estimates.

The reference is the canonical CSV.  Formats and the tolerance each one's quantization allows:

* mapped CSV (other column names, µT, radians, milliseconds, sensor axes ``x,-y,-z``, TOML
  column map), written with 10 significant digits: heading within 1e-4°;
* SGL/MagNav HDF5 (float64 datasets, ``flux_b_*``, ``ins_*`` in degrees): heading within 1e-6°.

The base record carries the heading rate only as ``ins_yaw_deg`` (the SGL layout has no rate
channel; its reader differences the INS yaw), so all formats feed the filter the same inputs.
"""

from __future__ import annotations

import datetime as dt

import h5py
import numpy as np
import pandas as pd
import pytest

from magheading.estimation.api import EstimateOptions, EstimatorKind, estimate
from magheading.estimation.ekf import FilterConfig
from magheading.estimation.inputs import SiteOverride
from magheading.io import read_log
from magheading.record import FlightRecord, write_record
from magheading.scenario import simulate

_DATE = dt.date(2026, 5, 15)
_OPTS = EstimateOptions(kind=EstimatorKind.ANCHORED, config=FilterConfig(start_window_s=60.0),
                        site=SiteOverride(date=_DATE))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    rec = simulate("seed-paper", seed=9, minutes=3.0)
    keep = ["time_s", "mag_x_nT", "mag_y_nT", "mag_z_nT", "pitch_deg", "roll_deg",
            "ins_yaw_deg", "lat_deg", "lon_deg", "alt_m"]
    rec = FlightRecord(rec.data[keep].copy(), {"source": "roundtrip"})
    tmp = tmp_path_factory.mktemp("rt")
    path = write_record(rec, tmp / "canonical.csv")
    ref = estimate(read_log(path), _OPTS).frame
    return rec, tmp, ref


def _heading_diff_deg(a: pd.DataFrame, b: pd.DataFrame) -> np.ndarray:
    d = a["heading_mag_deg"].to_numpy() - b["heading_mag_deg"].to_numpy()
    return np.abs((d + 180.0) % 360.0 - 180.0)


def test_canonical_reference_is_a_real_estimate(base):
    rec, _, ref = base
    assert len(ref) == len(rec)
    # the estimate must differ from a trivial constant: the flight turns
    assert np.ptp(ref["heading_mag_deg"].to_numpy()) > 30.0


def test_mapped_csv_with_column_map(base):
    rec, tmp, ref = base
    d = rec.data
    m = np.diag([1.0, -1.0, -1.0])  # body = M · sensor for axis_map "x,-y,-z" (M is its own inverse)
    sensor_uT = d[["mag_x_nT", "mag_y_nT", "mag_z_nT"]].to_numpy() @ m / 1000.0
    src = pd.DataFrame({
        "t_ms": d["time_s"] * 1000.0,
        "bx": sensor_uT[:, 0], "by": sensor_uT[:, 1], "bz": sensor_uT[:, 2],
        "pitch": np.radians(d["pitch_deg"]), "roll": np.radians(d["roll_deg"]),
        "yaw": np.radians(d["ins_yaw_deg"]),
        "lat": d["lat_deg"], "lon": d["lon_deg"], "alt": d["alt_m"],
        "unused": 1.0,
    })
    csv = tmp / "mapped.csv"
    src.to_csv(csv, index=False, float_format="%.10g")
    cmap = tmp / "map.toml"
    cmap.write_text(
        'axis_map = "x,-y,-z"\n\n[columns]\n'
        'time_s = "t_ms"\nmag_x_nT = "bx"\nmag_y_nT = "by"\nmag_z_nT = "bz"\n'
        'pitch_deg = "pitch"\nroll_deg = "roll"\nins_yaw_deg = "yaw"\n'
        'lat_deg = "lat"\nlon_deg = "lon"\nalt_m = "alt"\n\n'
        '[units]\nmag = "uT"\nangle = "rad"\ntime = "ms"\n',
        encoding="utf-8",
    )
    got = read_log(csv, column_map=cmap)
    np.testing.assert_allclose(got.mag_nT, rec.mag_nT, rtol=1e-8, atol=1e-3)
    out = estimate(got, _OPTS).frame
    assert len(out) == len(ref)
    assert np.max(_heading_diff_deg(out, ref)) < 1e-4
    np.testing.assert_allclose(out["heading_mag_sigma_deg"], ref["heading_mag_sigma_deg"],
                               rtol=1e-4)


def test_sgl_hdf5(base):
    rec, tmp, ref = base
    d = rec.data
    path = tmp / "flight.h5"
    with h5py.File(path, "w") as f:
        f["tt"] = d["time_s"].to_numpy() + 1000.0  # arbitrary origin: the reader removes it
        for ax, col in zip("xyz", ("mag_x_nT", "mag_y_nT", "mag_z_nT"), strict=True):
            f[f"flux_b_{ax}"] = d[col].to_numpy()
            f[f"flux_c_{ax}"] = d[col].to_numpy() + 500.0  # another fluxgate, not selected
        f["ins_pitch"] = d["pitch_deg"].to_numpy()
        f["ins_roll"] = d["roll_deg"].to_numpy()
        f["ins_yaw"] = d["ins_yaw_deg"].to_numpy()
        f["lat"] = d["lat_deg"].to_numpy()
        f["lon"] = d["lon_deg"].to_numpy()
        f["alt"] = d["alt_m"].to_numpy()
    got = read_log(path)
    assert got.meta["source_format"] == "sgl-hdf5"
    np.testing.assert_allclose(got.mag_nT, rec.mag_nT, rtol=0, atol=1e-9)
    out = estimate(got, _OPTS).frame
    assert np.max(_heading_diff_deg(out, ref)) < 1e-6
    np.testing.assert_allclose(out["P_nT"], ref["P_nT"], rtol=1e-6, atol=1e-3)
