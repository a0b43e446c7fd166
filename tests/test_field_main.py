"""Main-field models against the official test values and independent checks."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from magheading.field import (
    FieldModel,
    FieldModelError,
    MainField,
    decimal_year,
    main_field,
    model_validity,
    wmm_declination_sigma_deg,
)

# Column layout of the NOAA WMM test files (heights in km, decimal years per row)
WMM_COLS = {"D_deg": 4, "I_deg": 5, "H_nT": 6, "X_nT": 7, "Y_nT": 8, "Z_nT": 9, "F_nT": 10}
# IGRF-14 test file: D, I, H, F, X, Y, Z (heights in km above WGS-84)
IGRF_COLS = {"D_deg": 4, "I_deg": 5, "H_nT": 6, "F_nT": 7, "X_nT": 8, "Y_nT": 9, "Z_nT": 10}


def _load(shared_data, name: str) -> np.ndarray:
    path = shared_data / "geomag" / name
    if not path.is_file():
        pytest.skip(f"{path} not available")
    table = np.loadtxt(path, comments="#")
    assert table.ndim == 2 and table.shape[1] == 18, f"{name}: unexpected layout"
    return table


def _compare(result: dict, table: np.ndarray, cols: dict, tol_nT: float, tol_deg: float) -> None:
    for key, col in cols.items():
        tol = tol_deg if key.endswith("_deg") else tol_nT
        got, want = np.asarray(result[key]), table[:, col]
        if key == "D_deg":
            err = np.abs((got - want + 180.0) % 360.0 - 180.0)
        else:
            err = np.abs(got - want)
        worst = int(np.argmax(err))
        assert err[worst] <= tol, (
            f"{key}: row {worst} got {got[worst]:.6f}, official {want[worst]:.6f} (tol {tol})"
        )


# ------------------------------------------------------------------ official test values


@pytest.mark.shared_data
def test_wmm2025_official_values(shared_data):
    t = _load(shared_data, "WMM2025_TEST_VALUES.txt")
    assert len(t) == 100
    f = main_field(t[:, 2], t[:, 3], t[:, 1] * 1000.0, t[:, 0], FieldModel.WMM2025)
    # six decimals in nT, two in degrees
    _compare(f.as_dict_deg(), t, WMM_COLS, tol_nT=1e-3, tol_deg=0.005 + 1e-6)


@pytest.mark.shared_data
def test_wmmhr2025_official_values(shared_data):
    pytest.importorskip("pygeomag", reason="WMMHR2025 coefficients ship with pygeomag")
    t = _load(shared_data, "WMMHR2025_TEST_VALUES.txt")
    f = main_field(t[:, 2], t[:, 3], t[:, 1] * 1000.0, t[:, 0], FieldModel.WMMHR2025)
    _compare(f.as_dict_deg(), t, WMM_COLS, tol_nT=1e-3, tol_deg=0.005 + 1e-6)


@pytest.mark.shared_data
def test_igrf14_official_values(shared_data):
    t = _load(shared_data, "IGRF14_TEST_VALUES.txt")
    f = main_field(t[:, 2], t[:, 3], t[:, 1] * 1000.0, t[:, 0], FieldModel.IGRF14)
    # one decimal in nT, three in degrees
    _compare(f.as_dict_deg(), t, IGRF_COLS, tol_nT=0.05 + 2e-3, tol_deg=0.0005 + 2e-5)


@pytest.mark.shared_data
def test_wmm2020_reference_and_igrf_consistency(shared_data):
    """magheading has no WMM2020 model; the file validates pygeomag (our test oracle) and
    bounds the WMM2020 − IGRF-14 difference over 2020–2024.5."""
    pygeomag = pytest.importorskip("pygeomag")
    t = _load(shared_data, "WMM2020_TEST_VALUES.txt")
    gm = pygeomag.GeoMag(coefficients_file="wmm/WMM_2020.COF")
    ref = {k: [] for k in WMM_COLS}
    for row in t:
        r = gm.calculate(row[2], row[3], row[1], row[0], allow_date_outside_lifespan=True)
        for k, v in zip(WMM_COLS, (r.d, r.i, r.h, r.x, r.y, r.z, r.f), strict=True):
            ref[k].append(v)
    _compare(ref, t, WMM_COLS, tol_nT=0.05 + 1e-3, tol_deg=0.005 + 1e-4)
    # IGRF-14 (definitive for 2020-2025) vs the WMM2020 forecast: a few hundred nT at most
    f = main_field(t[:, 2], t[:, 3], t[:, 1] * 1000.0, t[:, 0], FieldModel.IGRF14)
    diff = np.linalg.norm(f.vector_ned_nT - t[:, [7, 8, 9]], axis=1)
    assert diff.max() < 300.0
    assert np.sqrt(np.mean(diff**2)) < 100.0


# ------------------------------------------------------------------ independent of shared data


def test_wmm2025_matches_pygeomag_pointwise():
    pygeomag = pytest.importorskip("pygeomag")
    rng = np.random.default_rng(12345)
    n = 25
    lat = rng.uniform(-89.0, 89.0, n)
    lon = rng.uniform(-180.0, 180.0, n)
    alt_m = rng.uniform(-500.0, 15_000.0, n)
    year = rng.uniform(2025.0, 2029.9, n)
    f = main_field(lat, lon, alt_m, year, FieldModel.WMM2025)
    gm = pygeomag.GeoMag(coefficients_file="wmm/WMM_2025.COF")
    for i in range(n):
        r = gm.calculate(lat[i], lon[i], alt_m[i] / 1000.0, year[i])
        np.testing.assert_allclose(
            [f.north_nT[i], f.east_nT[i], f.down_nT[i]], [r.x, r.y, r.z], atol=1e-3
        )


def test_wmm_and_igrf_agree_away_from_poles():
    lat, lon = np.meshgrid(np.arange(-60.0, 61.0, 20.0), np.arange(-180.0, 180.0, 30.0))
    w = main_field(lat, lon, 3000.0, 2026.5, FieldModel.WMM2025)
    g = main_field(lat, lon, 3000.0, 2026.5, FieldModel.IGRF14)
    assert w.north_nT.shape == lat.shape
    dvec = np.linalg.norm(w.vector_ned_nT - g.vector_ned_nT, axis=-1)
    assert dvec.max() < 150.0  # two fits of the same field: tens of nT
    dd = np.degrees(np.abs(w.declination_rad - g.declination_rad))
    assert dd.max() < 0.3 and np.sqrt(np.mean(dd**2)) < 0.1
    di = np.degrees(np.abs(w.inclination_rad - g.inclination_rad))
    assert di.max() < 0.2


def test_igrf_interpolation_matches_ppigrf_between_epochs():
    ppigrf = pytest.importorskip("ppigrf")
    when = dt.datetime(2022, 7, 2, 12)  # exactly 2022.5
    be, bn, bu = ppigrf.igrf(10.0, 50.0, 1.0, when)
    f = main_field(50.0, 10.0, 1000.0, decimal_year(when), FieldModel.IGRF14)
    np.testing.assert_allclose(
        [f.north_nT, f.east_nT, f.down_nT],
        [bn.item(), be.item(), -bu.item()],
        atol=0.2,
    )


def test_vectorized_equals_pointwise_with_per_point_times():
    lat = np.array([45.0, -33.0, 10.0, 70.0])
    lon = np.array([7.0, 151.0, -80.0, 20.0])
    alt = np.array([0.0, 1000.0, 5000.0, 300.0])
    years = np.array([2025.1, 2027.7, 2019.3, 1995.0])  # AUTO mixes WMM and IGRF
    f = main_field(lat, lon, alt, years)
    for i in range(4):
        fi = main_field(lat[i], lon[i], alt[i], years[i])
        assert np.shape(fi.north_nT) == ()
        np.testing.assert_allclose(f.vector_ned_nT[i], fi.vector_ned_nT, rtol=0, atol=1e-6)
    # AUTO picks WMM inside its window and IGRF outside
    np.testing.assert_allclose(
        f.vector_ned_nT[0], main_field(45.0, 7.0, 0.0, 2025.1, "wmm2025").vector_ned_nT
    )
    np.testing.assert_allclose(
        f.vector_ned_nT[2], main_field(10.0, -80.0, 5000.0, 2019.3, "igrf14").vector_ned_nT
    )


def test_broadcasting_and_longitude_wrap():
    years = np.linspace(2025.0, 2029.0, 5)
    f = main_field(45.0, -93.0, 300.0, years, FieldModel.WMM2025)
    assert f.north_nT.shape == (5,) and f.vector_ned_nT.shape == (5, 3)
    g = main_field(45.0, 267.0, 300.0, years, FieldModel.WMM2025)
    np.testing.assert_allclose(f.vector_ned_nT, g.vector_ned_nT, atol=1e-9)
    grid = main_field(np.array([[0.0], [30.0]]), np.array([0.0, 90.0, 180.0]), 0.0, 2026.0)
    assert grid.north_nT.shape == (2, 3)


def test_height_is_metres_above_ellipsoid():
    # the dipole field falls off as (a / (a + h))^3: 10 km up is about 0.47 % weaker
    lo = main_field(40.0, -100.0, 0.0, 2026.0).total_nT
    hi = main_field(40.0, -100.0, 10_000.0, 2026.0).total_nT
    ratio = hi / lo
    assert 0.994 < ratio < 0.9965


def test_main_field_properties_conventions():
    f = MainField(np.array(1000.0), np.array(1000.0), np.array(2000.0))
    d = f.as_dict_deg()
    assert d["D_deg"] == pytest.approx(45.0)  # east positive
    assert d["H_nT"] == pytest.approx(np.sqrt(2e6))
    assert d["I_deg"] == pytest.approx(np.degrees(np.arctan2(2000.0, np.sqrt(2e6))))
    assert d["F_nT"] == pytest.approx(np.sqrt(6e6))
    assert set(d) == {"X_nT", "Y_nT", "Z_nT", "F_nT", "H_nT", "D_deg", "I_deg"}
    assert isinstance(d["X_nT"], float)
    south = MainField(np.array(-1.0), np.array(-1e-9), np.array(-5.0))
    assert np.degrees(south.declination_rad) == pytest.approx(-180.0, abs=1e-6)
    assert south.inclination_rad < 0  # field pointing up: southern hemisphere


def test_decimal_year_conversions():
    assert decimal_year("2025-07-02T12:00:00Z") == pytest.approx(2025.5, abs=1e-12)
    assert decimal_year(dt.date(2024, 11, 13)) == pytest.approx(2024 + 317 / 366)
    assert decimal_year(np.datetime64("2020-01-01")) == 2020.0
    cet = dt.timezone(dt.timedelta(hours=1))
    assert decimal_year(dt.datetime(2025, 1, 1, 1, tzinfo=cet)) == pytest.approx(2025.0)
    arr = decimal_year(["2021-01-01", "2023-07-02 12:00"])
    np.testing.assert_allclose(arr, [2021.0, 2023.0 + 182.5 / 365.0])
    arr64 = decimal_year(np.array(["2024-01-01", "2024-12-31"], dtype="datetime64[D]"))
    np.testing.assert_allclose(arr64, [2024.0, 2024.0 + 365 / 366])
    with pytest.raises(FieldModelError, match="numbers"):
        decimal_year(2025.3)
    with pytest.raises(FieldModelError, match="parse"):
        decimal_year("not a date")


def test_declination_sigma_formula():
    s = wmm_declination_sigma_deg(np.array([5417.0, 1e9, 0.0]))
    np.testing.assert_allclose(s[:2], [np.sqrt(0.26**2 + 1.0), 0.26], rtol=1e-9)
    assert s[2] == 180.0
    with pytest.raises(ValueError, match="horizontal_nT"):
        wmm_declination_sigma_deg(-1.0)


@pytest.mark.parametrize(
    ("args", "model", "pattern"),
    [
        ((np.nan, 0.0, 0.0, 2026.0), "auto", "lat_deg has 1 NaN"),
        ((10.0, 0.0, 0.0, [2026.0, np.inf]), "auto", "decimal_year has 1 NaN/inf"),
        ((91.0, 0.0, 0.0, 2026.0), "auto", r"lat_deg must be in \[-90, 90\]"),
        ((10.0, 0.0, 0.0, 2031.0), "wmm2025", r"WMM2025 is valid from 2024-11-13 to 2030-01-01"),
        ((10.0, 0.0, 0.0, 2020.0), "wmm2025", "WMM2025 is valid"),
        ((10.0, 0.0, 0.0, 2026.0), "wmmhr2025x", "unknown field model"),
        ((10.0, 0.0, 0.0, 1899.5), "igrf14", r"IGRF14 is valid from 1900.0 to 2030.0"),
        ((10.0, 0.0, 0.0, 2030.5), "auto", "IGRF14 is valid"),
        ((10.0, 0.0, 5e6, 2026.0), "auto", "alt_m must be metres"),
        (([1.0, 2.0], [1.0, 2.0, 3.0], 0.0, 2026.0), "auto", "do not broadcast"),
    ],
)
def test_errors_name_the_problem(args, model, pattern):
    with pytest.raises(FieldModelError, match=pattern):
        main_field(*args, model=model)


def test_validity_windows():
    lo, hi = model_validity(FieldModel.WMM2025)
    assert lo == pytest.approx(decimal_year("2024-11-13")) and hi == 2030.0
    assert model_validity("igrf14") == (1900.0, 2030.0)
    # the first valid instant and the IGRF end point both evaluate
    main_field(0.0, 0.0, 0.0, lo, "wmm2025")
    main_field(0.0, 0.0, 0.0, 2030.0, "igrf14")
    assert issubclass(FieldModelError, ValueError)


# ------------------------------------------------------------------ command line


def _invoke(args: list[str]):
    from typer.testing import CliRunner

    from magheading.cli import app

    # the app has several commands: name the one under test
    prefix = ["field"]
    return CliRunner().invoke(app, prefix + args)


def test_cli_field_json_reproduces_official_point():
    import json

    # WMM2025 official test value: 2025.0, 66 km, 14°N, 143°E
    res = _invoke(["--lat", "14", "--lon", "143", "--alt", "66000", "--date", "2025.0",
                   "--model", "wmm2025", "--json"])
    assert res.exit_code == 0, res.output
    got = json.loads(res.output)
    want = {"X_nT": 35003.441364, "Y_nT": -116.624818, "Z_nT": 7966.315182,
            "F_nT": 35898.700342, "H_nT": 35003.635649, "D_deg": -0.19, "I_deg": 12.82}
    assert set(got) == set(want)
    for key, value in want.items():
        assert got[key] == pytest.approx(value, abs=0.005 if key.endswith("_deg") else 1e-3)


def test_cli_field_table_negative_longitude_and_errors():
    res = _invoke(["--lat", "89", "--lon", "-121", "--alt", "28000", "--date", "2025.0"])
    assert res.exit_code == 0, res.output
    assert "wmm2025" in res.output and "-99.77" in res.output and "deg" in res.output
    # the deprecated positional form (km, decimal year) still works, with a note
    legacy = _invoke(["89", "-121", "28", "2025.0"])  # negative numbers are positional values
    assert legacy.exit_code == 0 and "-99.77" in legacy.output and "deprecated" in legacy.output
    bad = _invoke(["91", "0", "0", "2026"])
    assert bad.exit_code == 2 and "lat_deg" in bad.output
    old = _invoke(["0", "0", "0", "2020", "--model", "wmm2025"])
    assert old.exit_code == 2 and "WMM2025 is valid from" in old.output
