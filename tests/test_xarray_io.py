"""netCDF / xarray grids (cloudfit.xarray_io): exact round trips, metre and descending coordinates,
dimension orders, a scene from a .nc grid renders like the same grid from .npy, one-line errors."""

from __future__ import annotations

import os
import sys
import textwrap

import numpy as np
import pytest
import torch

xr = pytest.importorskip("xarray")
pytest.importorskip("h5netcdf")
pytest.importorskip("h5py")

# after the skips on purpose: the module is skipped, not failed, where xarray / h5netcdf are missing
from cloudfit.errors import CloudfitInputError  # noqa: E402
from cloudfit.gridio import (  # noqa: E402
    GridData,
    GridFormatError,
    load_density_grid,
    save_density_grid,
)
from cloudfit.xarray_io import (  # noqa: E402
    NetcdfUnavailableError,
    from_xarray,
    read_netcdf,
    to_xarray,
    write_netcdf,
)
from forward.grid import DensityGrid, GridSpec  # noqa: E402

LOWER, UPPER = (-1.0, -0.7, 0.3), (1.0, 1.1, 2.1)


@pytest.fixture
def values():
    rng = np.random.default_rng(3)
    return rng.random((5, 4, 3))  # (nx, ny, nz), unequal sizes so a transposed axis shows


def _one_line(e, *words):
    msg = str(e.value)
    assert "\n" not in msg, msg
    for w in words:
        assert w in msg, (w, msg)


def _same(g, values, lower=LOWER, upper=UPPER):
    assert np.array_equal(g.values, values) and g.values.dtype == values.dtype
    assert g.lower == tuple(lower) and g.upper == tuple(upper)


# --------------------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_dataset_round_trip_is_exact(values, dtype):
    v = values.astype(dtype)
    ds = to_xarray(GridData(v, LOWER, UPPER))
    assert ds.attrs["Conventions"] == "CF-1.8"
    assert ds["density"].dims == ("z", "y", "x") and ds["density"].attrs["units"] == "1"
    for name, axis in zip("xyz", "XYZ", strict=True):
        c = ds[name]
        assert c.attrs["units"] == "km" and c.attrs["axis"] == axis and c.attrs["standard_name"] and c.attrs["long_name"]
    i = np.arange(5)
    assert np.allclose(ds["x"].values, LOWER[0] + (i + 0.5) * (UPPER[0] - LOWER[0]) / 5)  # cell centres
    _same(from_xarray(ds), v)


def test_densitygrid_and_extinction(values):
    spec = GridSpec(LOWER, UPPER, values.shape)
    g = DensityGrid(torch.tensor(values, dtype=torch.float64), spec)
    ds = to_xarray(g, variable="extinction", extinction_scale=40.0, attrs={"source": "test LES"})
    da = ds["extinction"]
    assert da.attrs["units"] == "1/km" and da.attrs["extinction_scale"] == 40.0 and ds.attrs["source"] == "test LES"
    assert np.array_equal(da.transpose("x", "y", "z").values, values * 40.0)
    back = from_xarray(ds, scale=1 / 40.0)
    assert np.allclose(back.values, values, rtol=1e-15) and back.spec() == spec


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_netcdf_file_round_trip_is_exact(tmp_path, values, dtype):
    v = values.astype(dtype)
    p = write_netcdf(tmp_path / "g.nc", GridData(v, LOWER, UPPER))
    assert [f for f in os.listdir(tmp_path)] == ["g.nc"]  # no temporary left
    _same(read_netcdf(p), v)
    _same(load_density_grid(p), v)  # the gridio dispatcher
    _same(load_density_grid(p, LOWER, UPPER), v)  # matching bounds are accepted
    save_density_grid(tmp_path / "h.nc", v, LOWER, UPPER)
    _same(read_netcdf(tmp_path / "h.nc", variable="density"), v)
    write_netcdf(tmp_path / "raw.nc", GridData(v, LOWER, UPPER), compress=False)
    _same(read_netcdf(tmp_path / "raw.nc"), v)


def test_single_cell_axis_round_trips(tmp_path):
    v = np.ones((3, 1, 2), np.float32)
    _same(read_netcdf(write_netcdf(tmp_path / "g.nc", (v, LOWER, UPPER))), v)


def test_classic_netcdf3_file_is_read(tmp_path, values):
    ds = to_xarray(GridData(values, LOWER, UPPER))
    ds.to_netcdf(tmp_path / "c.nc", engine="scipy")  # netCDF-3 (b"CDF"), as many LES codes write
    g = read_netcdf(tmp_path / "c.nc")
    assert np.array_equal(g.values, values) and np.allclose(g.lower, LOWER) and np.allclose(g.upper, UPPER)


# --------------------------------------------------------------------------------------------------
# datasets made elsewhere
# --------------------------------------------------------------------------------------------------


def _foreign(values, order=("z", "y", "x"), units="km", descending=(), name="ext", h=(0.4, 0.45, 0.6)):
    """A dataset as an LES model writes one: centres only, no bounds."""
    k = 1000.0 if units == "m" else 1.0
    coords = {}
    for i, a in enumerate("xyz"):
        c = (LOWER[i] + (np.arange(values.shape[i]) + 0.5) * h[i]) * k
        coords[a] = (a, c[::-1] if a in descending else c, {"units": units})
    v = values
    for i, a in enumerate("xyz"):
        if a in descending:
            v = np.flip(v, axis=i)
    perm = ["xyz".index(a) for a in order]
    return xr.Dataset({name: (order, np.transpose(v, perm)), "ground": (("x", "y"), np.zeros(values.shape[:2]))},
                      coords=coords)


def _box(values, h=(0.4, 0.45, 0.6)):
    return LOWER, tuple(l + n * s for l, n, s in zip(LOWER, values.shape, h, strict=True))


@pytest.mark.parametrize("order", [("z", "y", "x"), ("x", "y", "z"), ("y", "z", "x")])
def test_dimension_orders_by_name(values, order):
    g = from_xarray(_foreign(values, order))
    lo, hi = _box(values)
    assert np.array_equal(g.values, values) and np.allclose(g.lower, lo) and np.allclose(g.upper, hi)


def test_axis_attribute_names_the_dims(values):
    ds = _foreign(values).rename({"x": "west_east", "y": "south_north", "z": "level"})
    for d, a in (("west_east", "X"), ("south_north", "Y"), ("level", "Z")):
        ds[d].attrs["axis"] = a
    assert np.array_equal(from_xarray(ds).values, values)


def test_metre_coordinates_become_km(values):
    g = from_xarray(_foreign(values, units="m"))
    km = from_xarray(_foreign(values))
    assert np.array_equal(g.values, values)
    assert np.allclose(g.lower, km.lower, rtol=0, atol=1e-12) and np.allclose(g.upper, km.upper, rtol=0, atol=1e-12)


def test_per_metre_extinction_becomes_per_km(values):
    ds = _foreign(values)
    ds["ext"].attrs["units"] = "m-1"
    assert np.allclose(from_xarray(ds).values, values * 1000.0)


def test_descending_coordinates_are_sorted(values):
    g = from_xarray(_foreign(values, descending=("y", "z")))
    lo, hi = _box(values)
    assert np.array_equal(g.values, values) and np.allclose(g.lower, lo) and np.allclose(g.upper, hi)
    ds = to_xarray(GridData(values, LOWER, UPPER)).isel(x=slice(None, None, -1))  # with CF bounds
    _same(from_xarray(ds), values)


def test_dataarray_and_nc_in_metres_on_disk(tmp_path, values):
    ds = _foreign(values, units="m")
    g = from_xarray(ds["ext"])
    assert np.array_equal(g.values, values)
    ds.to_netcdf(tmp_path / "les.nc", engine="h5netcdf")
    assert np.array_equal(read_netcdf(tmp_path / "les.nc").values, values)


# --------------------------------------------------------------------------------------------------
# a scene from a .nc grid
# --------------------------------------------------------------------------------------------------

SCENE = """
[density]
grid_file = "{name}"
{bounds}
[medium]
extinction_scale = 20.0
[sun]
elevation_deg = 40.0
azimuth_deg = -60.0
[camera]
position = [0.0, -4.0, 1.0]
look_at = [0.0, 0.0, 1.0]
width = 12
height = 9
"""


def test_scene_from_nc_renders_like_npy(tmp_path):
    from cloudfit.scene import build_scene, load_scene
    from forward.render import render

    x, y, z = np.meshgrid(*(np.linspace(-1, 1, 8),) * 3, indexing="ij")
    v = np.clip(1.0 - (x**2 + y**2 + z**2), 0.0, None).astype(np.float32)
    lo, hi = (-1.0, -1.0, 0.0), (1.0, 1.0, 2.0)
    np.save(tmp_path / "g.npy", v)
    write_netcdf(tmp_path / "g.nc", (v, lo, hi))
    images = []
    for name, bounds in (("g.npy", f"grid_lower = {list(lo)}\ngrid_upper = {list(hi)}"), ("g.nc", "")):
        p = tmp_path / f"{name}.toml"
        p.write_text(textwrap.dedent(SCENE.format(name=name, bounds=bounds)))
        st = build_scene(load_scene(p), device="cpu")
        assert st.density.spec == GridSpec(lo, hi, (8, 8, 8))
        images.append(render(st.density, st.medium, st.sun, st.sky, st.camera, st.settings).radiance)
    assert images[0].abs().max() > 0 and torch.equal(images[0], images[1])


def test_scene_with_a_bad_nc_grid_is_one_line(tmp_path):
    from cloudfit.scene import build_scene, load_scene

    v = np.ones((4, 4, 4), np.float32)
    ds = to_xarray((v, (0.0,) * 3, (1.0,) * 3))
    ds["other"] = ds["density"] * 2
    ds.to_netcdf(tmp_path / "two.nc", engine="h5netcdf")
    p = tmp_path / "s.toml"
    p.write_text(textwrap.dedent(SCENE.format(name="two.nc", bounds="")))
    with pytest.raises(CloudfitInputError) as e:
        build_scene(load_scene(p), device="cpu")
    _one_line(e, "two.nc", "density", "other")


# --------------------------------------------------------------------------------------------------
# bad input: one line each
# --------------------------------------------------------------------------------------------------


def test_variable_selection_errors(values):
    ds = _foreign(values)
    with pytest.raises(GridFormatError) as e:
        from_xarray(ds, variable="lwc")
    _one_line(e, "no variable 'lwc'", "ext", "ground")
    ds["lwc"] = ds["ext"] * 0.1
    with pytest.raises(GridFormatError) as e:
        from_xarray(ds)
    _one_line(e, "several 3-D data variables", "ext", "lwc", "variable=")
    assert np.array_equal(from_xarray(ds, variable="ext").values, values)
    with pytest.raises(GridFormatError) as e:
        from_xarray(ds[["ground"]])
    _one_line(e, "no 3-D data variable", "ground")


def test_non_uniform_spacing_names_coordinate_and_deviation(values):
    ds = _foreign(values)
    y = ds["y"].values.copy()
    y[2] += 0.05
    ds = ds.assign_coords(y=("y", y, {"units": "km"}))
    with pytest.raises(GridFormatError) as e:
        from_xarray(ds)
    _one_line(e, "coordinate 'y'", "not uniformly spaced", "max deviation 0.05", "km")


def test_nan_and_negative_values_are_counted(values):
    v = values.copy()
    v[0, 0, 0] = v[1, 2, 0] = np.nan
    v[4, 3, 2] = -0.5
    with pytest.raises(GridFormatError) as e:
        from_xarray(_foreign(v))
    _one_line(e, "variable 'ext'", "2 NaN/inf", "1 negative", f"out of {v.size}")
    with pytest.raises(GridFormatError) as e:
        to_xarray((-values, LOWER, UPPER))
    _one_line(e, f"{values.size} negative")


def test_other_bad_inputs(tmp_path, values):
    cases = [
        (lambda: from_xarray(_foreign(values).rename({"x": "lon"})), ("cannot tell the x, y, z dims", "lon")),
        (lambda: from_xarray(_foreign(values).drop_vars("z")), ("dimension 'z' has no coordinate",)),
        (lambda: from_xarray(_foreign(values).assign_coords(z=("z", np.arange(3.0), {"units": "degrees"}))),
         ("coordinate 'z' has units 'degrees'", "km or m")),
        (lambda: from_xarray(_foreign(values).isel(z=[0])), ("coordinate 'z' has one cell and no bounds",)),
        (lambda: from_xarray(_foreign(values), scale=-1.0), ("scale",)),
        (lambda: from_xarray(xr.Dataset({"a": (("t", "z", "y", "x"), np.ones((1, 2, 2, 2)))})), ("no 3-D data variable",)),
        (lambda: to_xarray((values, LOWER, UPPER), variable="extinction"), ("extinction_scale",)),
        (lambda: to_xarray((values, LOWER, UPPER), variable="lwc"), ("unknown variable", "lwc")),
        (lambda: to_xarray((values, UPPER, LOWER)), ("empty box",)),
        (lambda: to_xarray(np.ones((2, 2, 2))), ("missing grid bounds",)),
        (lambda: to_xarray(np.ones((2, 2))), ("wrong number of dimensions",)),
    ]
    for call, words in cases:
        with pytest.raises(GridFormatError) as e:
            call()
        _one_line(e, *words)
    ds = to_xarray((values, LOWER, UPPER))
    ds["x_bounds"] = ds["x_bounds"] + 0.3
    with pytest.raises(GridFormatError) as e:
        from_xarray(ds)
    _one_line(e, "bounds 'x_bounds'", "'x'")


def test_bad_files(tmp_path, values):
    (tmp_path / "junk.nc").write_bytes(b"\x89HDF not really")
    with pytest.raises(GridFormatError) as e:
        read_netcdf(tmp_path / "junk.nc")
    _one_line(e, "junk.nc", "not a readable netCDF file")
    with pytest.raises(FileNotFoundError):
        read_netcdf(tmp_path / "missing.nc")
    p = write_netcdf(tmp_path / "g.nc", (values, LOWER, UPPER))
    with pytest.raises(GridFormatError) as e:
        load_density_grid(p, (0.0, 0.0, 0.0), UPPER)
    _one_line(e, "bounds disagree with the file")
    with pytest.raises(OSError) as e:
        write_netcdf(tmp_path / "no" / "g.nc", (values, LOWER, UPPER))
    _one_line(e, "does not exist")
    before = p.read_bytes()
    with pytest.raises(GridFormatError):
        write_netcdf(p, (values, LOWER, UPPER), variable="extinction")  # fails before touching the file
    assert p.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["g.nc", "junk.nc"]


def test_missing_packages_say_install_the_extra(tmp_path, values, monkeypatch):
    monkeypatch.setitem(sys.modules, "xarray", None)  # import xarray now raises ImportError
    with pytest.raises(ImportError) as e:
        to_xarray((values, LOWER, UPPER))
    _one_line(e, "install cloudfit[netcdf]")
    assert isinstance(e.value, NetcdfUnavailableError) and isinstance(e.value, CloudfitInputError)
    monkeypatch.setitem(sys.modules, "xarray", xr)
    monkeypatch.setitem(sys.modules, "h5netcdf", None)
    with pytest.raises(ImportError) as e:
        write_netcdf(tmp_path / "g.nc", (values, LOWER, UPPER))
    _one_line(e, "install cloudfit[netcdf]")
    assert not (tmp_path / "g.nc").exists()
