"""Tests of magheading.field.anomaly (analytic dipoles, the real NAMAD grid, statistics)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from magheading.field.anomaly import (
    AnomalyGrid,
    AnomalyMapError,
    Outside,
    dipole_anomaly,
    field_direction_ned,
    latlon_from_local,
    local_from_latlon,
    read_grid,
    synthetic_grid,
    write_grid,
)

# Kansas-like main field: I ≈ 66°, D ≈ 3°, F ≈ 53 000 nT.
F_KANSAS = field_direction_ned(math.radians(66.0), math.radians(3.0))
T_KANSAS_nT = 53000.0
NAMAD = "maps/namad_kansas_100x100_305m.mat"


def _dipole_scene(alt_obs_m: float = 0.0):
    """Grid 60 km × 60 km at 250 m with one induced dipole 3 km deep (and one remanent)."""
    e = np.arange(-30000.0, 30000.1, 250.0)
    n = np.arange(-30000.0, 30000.1, 250.0)
    ee, nn = np.meshgrid(e, n)
    src = dict(
        source_east_m=[1500.0, -4000.0],
        source_north_m=[-2500.0, 3000.0],
        source_depth_m=[3000.0, 2000.0],
        moment_ned_Am2=np.array([2e10 * F_KANSAS, [5e9, -4e9, -2e9]]),
    )
    b = dipole_anomaly(ee, nn, alt_obs_m, **src).reshape(*ee.shape, 3)
    return e, n, ee, nn, b, src


def _interior(ee, nn, half_m=15000.0):
    return (np.abs(ee) <= half_m) & (np.abs(nn) <= half_m)


def _rel_rms(err, ref):
    return float(np.sqrt(np.mean(err**2)) / np.sqrt(np.mean(ref**2)))


# --------------------------------------------------------------------------------------------
# analytic dipole
# --------------------------------------------------------------------------------------------
def test_dipole_axis_and_equator_values():
    m = 1e10  # A m², pointing down
    h = 2000.0
    # Directly above a down-pointing dipole: B = +2 μ0/4π m / h³ along down.
    b = dipole_anomaly(0.0, 0.0, 0.0, 0.0, 0.0, h, [0.0, 0.0, m])
    assert b.shape == (1, 3)
    np.testing.assert_allclose(b[0], [0.0, 0.0, 2e-7 * m / h**3 * 1e9], rtol=1e-12, atol=1e-12)
    # In the dipole's equatorial plane: B = −μ0/4π m / r³.
    b = dipole_anomaly(h, 0.0, -h, 0.0, 0.0, h, [0.0, 0.0, m])
    np.testing.assert_allclose(b[0], [0.0, 0.0, -1e-7 * m / h**3 * 1e9], atol=1e-12)
    with pytest.raises(AnomalyMapError):
        dipole_anomaly(0.0, 0.0, -h, 0.0, 0.0, h, [0.0, 0.0, m])


def test_dipole_field_is_curl_and_divergence_free():
    rng = np.random.default_rng(3)
    p = rng.uniform(-3000, 3000, (20, 3))
    mom = [3e9, -1e9, 2e9]
    h = 1.0

    def b(e, n, u):
        return dipole_anomaly(e, n, u, 100.0, -200.0, 4000.0, mom)

    # Jacobian J[i, j] = ∂B_i/∂x_j in NED (x_d = −up)
    jac = np.zeros((20, 3, 3))
    for j, (de, dn, du) in enumerate([(0, h, 0), (h, 0, 0), (0, 0, -h)]):
        jac[:, :, j] = (b(p[:, 0] + de, p[:, 1] + dn, p[:, 2] + du)
                        - b(p[:, 0] - de, p[:, 1] - dn, p[:, 2] - du)) / (2 * h)
    scale = np.linalg.norm(jac, axis=(1, 2))  # per point
    assert np.all(np.abs(np.trace(jac, axis1=1, axis2=2)) < 1e-5 * scale)
    asym = np.linalg.norm(jac - np.swapaxes(jac, 1, 2), axis=(1, 2))
    assert np.all(asym < 1e-5 * scale)


# --------------------------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------------------------
def test_local_mapping_round_trip_and_scale():
    lat = np.array([44.0, 45.0, 46.0])
    e, n = local_from_latlon(lat, [10.0, 10.5, 9.5], 45.0, 10.0)
    # A degree of latitude at 45° is 111 132.95 m of meridian arc (WGS84).
    assert abs((n[2] - n[0]) / 2.0 - 111132.95) < 30.0
    la, lo = latlon_from_local(e, n, 45.0, 10.0)
    np.testing.assert_allclose(la, lat, atol=1e-12)
    np.testing.assert_allclose(lo, [10.0, 10.5, 9.5], atol=1e-12)
    # Across the antimeridian the longitude difference is wrapped.
    e2, _ = local_from_latlon(0.0, -179.9, 0.0, 179.9)
    assert 0.0 < e2 < 30000.0


def test_grid_validation_messages():
    e = np.arange(5.0)
    with pytest.raises(AnomalyMapError, match="total_nT has shape"):
        AnomalyGrid(e, e, np.zeros((4, 5)), 0.0, 0.0, 0.0)
    with pytest.raises(AnomalyMapError, match="evenly spaced"):
        AnomalyGrid(np.array([0.0, 1, 2, 4, 5]), e, np.zeros((5, 5)), 0.0, 0.0, 0.0)
    z = np.zeros((5, 5))
    z[2, 2] = np.nan
    with pytest.raises(AnomalyMapError, match="non-finite"):
        AnomalyGrid(e, e, z, 0.0, 0.0, 0.0, name="x")


# --------------------------------------------------------------------------------------------
# upward continuation and vector components vs analytic dipoles
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dz_m", [300.0, 3000.0])
def test_upward_continuation_matches_dipole(dz_m):
    e, n, ee, nn, b0, src = _dipole_scene()
    g = AnomalyGrid(e, n, b0 @ F_KANSAS, 0.0, 39.0, -95.0, name="dipoles")
    b1 = dipole_anomaly(ee, nn, dz_m, **src).reshape(*ee.shape, 3)
    t1 = b1 @ F_KANSAS
    gu = g.upward(dz_m)
    assert gu.alt_m == dz_m
    inner = _interior(ee, nn)
    err = _rel_rms(gu.total_nT[inner] - t1[inner], t1[inner])
    assert err <= 0.01
    # The continued field really changed (the test would fail for an identity "continuation").
    assert _rel_rms(g.total_nT[inner] - t1[inner], t1[inner]) > 0.05


def test_upward_rejects_downward():
    g = synthetic_grid(np.random.default_rng(0), size_m=(5000.0, 5000.0), alt_m=300.0)
    with pytest.raises(AnomalyMapError, match="below"):
        g.upward(200.0)


def test_vector_components_match_dipole_and_continue():
    e, n, ee, nn, b0, src = _dipole_scene()
    g = AnomalyGrid(e, n, b0 @ F_KANSAS, 0.0, 39.0, -95.0).with_vector(F_KANSAS)
    inner = _interior(ee, nn)
    for c in range(3):
        got, ref = g.vector_ned_nT[..., c][inner], b0[..., c][inner]
        assert _rel_rms(got - ref, ref) < 0.03
    # The projection on f gives the total-field anomaly back.
    np.testing.assert_allclose(g.vector_ned_nT @ F_KANSAS, g.total_nT, atol=1e-6)
    # Continuing the vector grid agrees with the dipole vector at the new altitude.
    b1 = dipole_anomaly(ee, nn, 1000.0, **src).reshape(*ee.shape, 3)
    gu = g.upward(1000.0)
    for c in range(3):
        got, ref = gu.vector_ned_nT[..., c][inner], b1[..., c][inner]
        assert _rel_rms(got - ref, ref) < 0.03


def test_vector_needs_a_direction():
    g = synthetic_grid(np.random.default_rng(0), size_m=(5000.0, 5000.0))
    with pytest.raises(AnomalyMapError, match="field_direction_ned"):
        g.with_vector([0.0, 0.0, 0.0])


# --------------------------------------------------------------------------------------------
# the real NAMAD grid
# --------------------------------------------------------------------------------------------
def _load_namad(path):
    import scipy.io

    return scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)["map_data"]


def test_namad_continuation_equals_magnav_reference(shared_data):
    md = _load_namad(shared_data / NAMAD)
    ny, nx = md.map.shape
    north = np.arange(ny) * float(md.dy)  # the file's own (MagNav) spacing, rows along yy
    east = np.arange(nx) * float(md.dx)
    g = AnomalyGrid(east, north, md.map, float(md.alt), 39.065, -95.375, name="namad")
    out = g.upward(float(md.alt) + float(md.dz), pad=False)
    assert np.max(np.abs(out.total_nT - md.map_out)) < 1e-3
    # Orientation matters: with rows and columns swapped the reference is far off.
    g_swapped = AnomalyGrid(east, north, md.map.T, float(md.alt), 39.065, -95.375)
    bad = g_swapped.upward(float(md.alt) + float(md.dz), pad=False).total_nT.T
    assert np.max(np.abs(bad - md.map_out)) > 0.05


def test_namad_read_grid_geometry(shared_data):
    path = shared_data / NAMAD
    md = _load_namad(path)
    g = read_grid(path)
    assert g.alt_m == 305.0 and g.shape == md.map.shape
    assert "namad" in g.name
    d_n, d_e = g.spacing_m
    assert abs(d_e - float(md.dx)) < 1e-6 * d_e  # same prime-vertical scale at the centre
    assert abs(d_n - float(md.dy)) < 0.005 * d_n  # WGS84 meridian radius vs the file's R_N
    # Node (yy[i], xx[j]) carries map[i, j]: rows are along latitude, not flipped.
    i = np.array([0, 10, 57, 99])
    j = np.array([3, 99, 41, 0])
    got = g.sample_total(md.yy[i], md.xx[j], 305.0)
    np.testing.assert_allclose(got, md.map[i, j], atol=1e-9)
    gout = read_grid(path, variable="map_out")
    assert gout.alt_m == 405.0
    # Our geometry differs from MagNav's by 0.4 % in the north spacing: small effect.
    diff = g.upward(405.0, pad=False).total_nT - gout.total_nT
    assert np.sqrt(np.mean(diff**2)) < 0.05 * np.std(md.map_out - md.map)


def _declination_anomaly_deg(vec):
    tot = T_KANSAS_nT * F_KANSAS + vec
    return np.degrees(np.arctan2(tot[..., 1], tot[..., 0])) - 3.0


def test_namad_declination_anomaly_order(shared_data):
    g = read_grid(shared_data / NAMAD).with_vector(F_KANSAS)
    d305 = _declination_anomaly_deg(g.vector_ned_nT)
    rms305 = float(np.sqrt(np.mean(d305**2)))
    assert 0.4 < rms305 < 0.8  # SPEC §8: ≈ 0.6° rms
    assert 1.5 < np.max(np.abs(d305)) < 3.5  # ≈ 2.3° max
    d3k = _declination_anomaly_deg(g.upward(3300.0).vector_ned_nT)
    rms3k = float(np.sqrt(np.mean(d3k**2)))
    assert 0.25 < rms3k < rms305  # ≈ 0.41° at 3.3 km


# --------------------------------------------------------------------------------------------
# synthetic grids
# --------------------------------------------------------------------------------------------
def _efold_lag_m(z, spacing_m):
    """Lag where the empirical autocorrelation (mean over the two axes) drops to 1/e."""
    z = z - z.mean()
    ny, nx = z.shape
    shape = (2 * ny, 2 * nx)
    ac = np.fft.irfft2(np.abs(np.fft.rfft2(z, s=shape)) ** 2, s=shape)
    cnt = np.fft.irfft2(np.abs(np.fft.rfft2(np.ones_like(z), s=shape)) ** 2, s=shape)
    ac = ac / np.maximum(cnt, 1.0)
    ac = ac / ac[0, 0]
    r = 0.5 * (ac[0, : nx // 2] + ac[: ny // 2, 0])
    i = int(np.argmax(r < math.exp(-1)))
    return spacing_m * (i - 1 + (r[i - 1] - math.exp(-1)) / (r[i - 1] - r[i]))


def test_synthetic_rms_and_seeds():
    kw = dict(rms_nT=150.0, size_m=(20000.0, 30000.0), spacing_m=200.0)
    a = synthetic_grid(np.random.default_rng(11), **kw)
    b = synthetic_grid(np.random.default_rng(11), **kw)
    c = synthetic_grid(np.random.default_rng(12), **kw)
    assert a.shape == (151, 101)
    assert abs(np.sqrt(np.mean(a.total_nT**2)) - 150.0) < 1e-9 * 150.0
    assert abs(a.total_nT.mean()) < 1e-9
    np.testing.assert_array_equal(a.total_nT, b.total_nT)
    assert np.sqrt(np.mean((a.total_nT - c.total_nT) ** 2)) > 50.0
    # Centred on the origin.
    assert a.east_m[50] == 0.0 and a.north_m[75] == 0.0
    assert a.origin_lat_deg == pytest.approx(39.065)


@pytest.mark.parametrize(("length_m", "slope", "tol"), [(2000.0, 4.0, 0.15), (5000.0, 4.0, 0.25),
                                                       (3000.0, 3.0, 0.25)])
def test_synthetic_correlation_length(length_m, slope, tol):
    est = [
        _efold_lag_m(synthetic_grid(np.random.default_rng(100 + k), correlation_length_m=length_m,
                                    spectral_slope=slope).total_nT, 250.0)
        for k in range(6)
    ]
    assert abs(np.mean(est) / length_m - 1.0) < tol


def test_synthetic_dipoles_and_validation():
    kw = dict(size_m=(20000.0, 20000.0), rms_nT=50.0)
    plain = synthetic_grid(np.random.default_rng(5), **kw)
    with_d = synthetic_grid(np.random.default_rng(5), dipoles=3, **kw)
    assert np.max(np.abs(with_d.total_nT - plain.total_nT)) > 50.0
    with pytest.raises(AnomalyMapError, match="spectral_slope"):
        synthetic_grid(np.random.default_rng(5), spectral_slope=2.0)
    with pytest.raises(AnomalyMapError, match="correlation_length_m"):
        synthetic_grid(np.random.default_rng(5), correlation_length_m=0.0)


# --------------------------------------------------------------------------------------------
# sampling
# --------------------------------------------------------------------------------------------
def _linear_grid():
    e = np.linspace(-5000.0, 5000.0, 41)
    n = np.linspace(-4000.0, 6000.0, 21)
    ee, nn = np.meshgrid(e, n)
    coef = np.array([[0.01, -0.02, 5.0], [0.03, 0.004, -7.0], [-0.005, 0.01, 20.0]])
    vec = np.stack([c[0] * ee + c[1] * nn + c[2] for c in coef], axis=-1)
    g = AnomalyGrid(e, n, vec @ F_KANSAS, 500.0, 50.0, 8.0, vector_ned_nT=vec, name="linear")
    return g, coef


def test_sample_bilinear_exact_on_linear_field():
    g, coef = _linear_grid()
    rng = np.random.default_rng(2)
    pe = rng.uniform(-5000, 5000, 200)
    pn = rng.uniform(-4000, 6000, 200)
    lat, lon = g.to_latlon(pe, pn)
    got = g.sample_ned(lat, lon, 500.0)
    want = np.stack([c[0] * pe + c[1] * pn + c[2] for c in coef], axis=-1)
    np.testing.assert_allclose(got, want, atol=1e-8)
    np.testing.assert_allclose(g.sample_total(lat, lon, 500.0), want @ F_KANSAS, atol=1e-8)


def test_sample_altitude_levels_interpolate_continued_grids():
    g = synthetic_grid(np.random.default_rng(4), size_m=(20000.0, 20000.0)).with_vector(F_KANSAS)
    # At grid nodes the horizontal interpolation is exact, so the result is the linear blend of
    # the grids continued to the two bracketing 100 m levels.
    lat, lon = g.to_latlon(g.east_m[[30, 41]], g.north_m[[12, 70]])
    lo, hi = g.upward(200.0), g.upward(300.0)
    got = g.sample_ned(lat, lon, 230.0)
    want = np.stack([0.7 * lo.vector_ned_nT[[12, 70], [30, 41]]
                     + 0.3 * hi.vector_ned_nT[[12, 70], [30, 41]]])[0]
    np.testing.assert_allclose(got, want, atol=1e-8)
    at_level = g.sample_total(lat, lon, 300.0)
    np.testing.assert_allclose(at_level, hi.total_nT[[12, 70], [30, 41]], atol=1e-8)


def test_sample_errors_and_outside_zero():
    g, _ = _linear_grid()
    lat, lon = g.to_latlon([0.0, 9000.0, -9000.0, 100.0], [0.0, 0.0, 0.0, 9000.0])
    with pytest.raises(AnomalyMapError, match="3 of 4 points are outside"):
        g.sample_ned(lat, lon, 500.0)
    got = g.sample_ned(lat, lon, 500.0, outside="zero")
    np.testing.assert_array_equal(got[1:], 0.0)
    assert np.all(got[0] != 0.0)
    assert np.array_equal(g.sample_ned(lat, lon, 500.0, outside=Outside.ZERO), got)
    with pytest.raises(AnomalyMapError, match="below"):
        g.sample_ned(lat[:1], lon[:1], 400.0)
    no_vec = AnomalyGrid(g.east_m, g.north_m, g.total_nT, 500.0, 50.0, 8.0)
    with pytest.raises(AnomalyMapError, match="with_vector"):
        no_vec.sample_ned(lat[:1], lon[:1], 500.0)
    with pytest.raises(AnomalyMapError, match="outside must be"):
        g.sample_ned(lat[:1], lon[:1], 500.0, outside="clip")


# --------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------
def _grid_with_vector():
    g = synthetic_grid(np.random.default_rng(8), size_m=(8000.0, 6000.0), spacing_m=500.0,
                       alt_m=120.5, origin_lat_deg=-33.25, origin_lon_deg=151.5, name="rt")
    return g.with_vector(field_direction_ned(-1.0, 0.2))


def test_netcdf_round_trip_exact(tmp_path):
    g = _grid_with_vector()
    for grid in (g, AnomalyGrid(g.east_m, g.north_m, g.total_nT, g.alt_m, g.origin_lat_deg,
                                g.origin_lon_deg, name="")):
        p = tmp_path / "grid.nc"
        write_grid(grid, p)
        r = read_grid(p)
        np.testing.assert_array_equal(r.total_nT, grid.total_nT)
        np.testing.assert_array_equal(r.east_m, grid.east_m)
        np.testing.assert_array_equal(r.north_m, grid.north_m)
        if grid.vector_ned_nT is None:
            assert r.vector_ned_nT is None
        else:
            np.testing.assert_array_equal(r.vector_ned_nT, grid.vector_ned_nT)
        assert (r.alt_m, r.origin_lat_deg, r.origin_lon_deg) == (
            grid.alt_m, grid.origin_lat_deg, grid.origin_lon_deg)
        assert r.name == grid.name


def test_geotiff_round_trip(tmp_path):
    pytest.importorskip("rioxarray")
    g = _grid_with_vector()
    p = tmp_path / "grid.tif"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        write_grid(g, p)
        r = read_grid(p)
    np.testing.assert_array_equal(r.total_nT, g.total_nT)
    np.testing.assert_array_equal(r.vector_ned_nT, g.vector_ned_nT)
    np.testing.assert_allclose(r.east_m, g.east_m, atol=1e-6)
    np.testing.assert_allclose(r.north_m, g.north_m, atol=1e-6)
    assert (r.alt_m, r.origin_lat_deg, r.origin_lon_deg, r.name) == (
        g.alt_m, g.origin_lat_deg, g.origin_lon_deg, g.name)


def test_foreign_netcdf_on_lat_lon_bottom_up(tmp_path):
    import xarray as xr

    lat = np.linspace(40.5, 40.0, 26)  # stored top-down
    lon = np.linspace(-100.0, -99.0, 41)
    vals = np.add.outer(10.0 * lat, lon)
    xr.Dataset({"mag": (("lat", "lon"), vals)}).to_netcdf(tmp_path / "no_coords.nc")
    with pytest.raises(AnomalyMapError, match="no_coords.nc.*coordinate values"):
        read_grid(tmp_path / "no_coords.nc", alt_m=0.0)
    xr.Dataset({"mag": (("lat", "lon"), vals)}, coords={"lat": lat, "lon": lon}).to_netcdf(
        tmp_path / "foreign.nc")
    with pytest.raises(AnomalyMapError, match="foreign.nc.*alt_m"):
        read_grid(tmp_path / "foreign.nc")
    g = read_grid(tmp_path / "foreign.nc", alt_m=1000.0)
    assert np.all(np.diff(g.north_m) > 0)
    np.testing.assert_allclose(g.sample_total(40.3, -99.25, 1000.0), 10 * 40.3 - 99.25, atol=1e-9)


def test_file_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.nc"
    with pytest.raises(AnomalyMapError, match="nope.nc") as ei:
        read_grid(missing)
    assert isinstance(ei.value, FileNotFoundError)
    junk = tmp_path / "junk.nc"
    junk.write_bytes(b"this is not netCDF")
    with pytest.raises(AnomalyMapError, match="junk.nc"):
        read_grid(junk)
    junk_mat = tmp_path / "junk.mat"
    junk_mat.write_bytes(b"\x00" * 64)
    with pytest.raises(AnomalyMapError, match="junk.mat"):
        read_grid(junk_mat)
    other = tmp_path / "grid.xyz"
    other.write_text("1 2 3\n")
    with pytest.raises(AnomalyMapError, match="grid.xyz.*unknown anomaly grid format"):
        read_grid(other)
    g = synthetic_grid(np.random.default_rng(0), size_m=(2000.0, 2000.0))
    with pytest.raises(AnomalyMapError, match="grid.csv"):
        write_grid(g, tmp_path / "grid.csv")
    with pytest.raises(AnomalyMapError, match="no_dir"):
        write_grid(g, tmp_path / "no_dir" / "g.nc")
