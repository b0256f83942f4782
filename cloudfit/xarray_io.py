"""Density grids as xarray Datasets and netCDF files (LES output, AT3D / pySHDOM tomography).

Layout written by ``to_xarray`` / ``write_netcdf`` (CF-1.8):

* coordinates ``x``, ``y``, ``z`` (float64, km): the voxel **centres** ``lower + (i + 0.5) * spacing``
  (as ``forward.grid.GridSpec``), with ``units = "km"``, ``standard_name``, ``long_name``, ``axis``
  (X/Y/Z; z also ``positive = "up"``) and ``bounds`` naming ``x_bounds`` etc. (n, 2): the cell
  edges, so the box ``[lower, upper]`` round-trips exactly and single-cell axes work;
* one data variable, dims ``(z, y, x)`` (CF order), dtype kept (float32 or float64):
  ``density`` (dimensionless, ``units = "1"``) or ``extinction`` (``units = "1/km"``, the density
  times ``extinction_scale``);
* global ``Conventions = "CF-1.8"``.

``from_xarray`` / ``read_netcdf`` read that and datasets made elsewhere: the variable by name or the
only 3-D data variable; dims identified by coordinate name (x, y, z) or CF ``axis`` attribute, in any
order ((z, y, x) or (x, y, z)); descending coordinates flipped; ``m`` coordinates (and ``1/m``
extinction) converted to km; coordinates without ``units`` taken as km. Coordinates are read as cell
centres: the box is the first/last centre -/+ half a spacing (or the CF cell bounds when present).
The result is a ``cloudfit.gridio.GridData`` (values (nx, ny, nz) indexed [ix, iy, iz], lower/upper
in km). Bad input raises ``GridFormatError`` with one line; missing xarray/h5netcdf raises
``NetcdfUnavailableError`` (an ``ImportError`` and a ``CloudfitInputError``) saying
``install cloudfit[netcdf]``.
"""

from __future__ import annotations

import math
import os
import pathlib
from typing import Any

import numpy as np

from cloudfit.errors import CloudfitInputError
from cloudfit.gridio import (
    GridData,
    GridFormatError,
    GridWriteError,
    _check_bounds,
    _check_values,
    _existing,
    _grid_args,
    check_output_path,
)

__all__ = ["NetcdfUnavailableError", "from_xarray", "read_netcdf", "to_xarray", "write_netcdf"]

VARIABLES = ("density", "extinction")
_AXES = ("x", "y", "z")
_KM = {"km": 1.0, "kilometer": 1.0, "kilometers": 1.0, "kilometre": 1.0, "kilometres": 1.0,
       "m": 1e-3, "meter": 1e-3, "meters": 1e-3, "metre": 1e-3, "metres": 1e-3}
_PER_M = {"1/m", "m-1", "m^-1", "m**-1"}
_COORD_ATTRS = {
    "x": {"standard_name": "projection_x_coordinate", "long_name": "x of the voxel centre", "axis": "X"},
    "y": {"standard_name": "projection_y_coordinate", "long_name": "y of the voxel centre", "axis": "Y"},
    "z": {"standard_name": "height", "long_name": "height of the voxel centre above the scene's z = 0",
          "axis": "Z", "positive": "up"},
}


class NetcdfUnavailableError(CloudfitInputError, ImportError):
    """xarray or h5netcdf (with h5py) is not installed."""


def _xarray():
    try:
        import xarray
    except ImportError:
        raise NetcdfUnavailableError("netCDF / xarray grids need xarray and h5netcdf: install cloudfit[netcdf] "
                                     "(pip install 'cloudfit[netcdf]')") from None
    return xarray


def _h5netcdf() -> None:
    try:
        import h5netcdf  # noqa: F401
        import h5py  # noqa: F401
    except ImportError:
        raise NetcdfUnavailableError("netCDF-4 files need h5netcdf and h5py: install cloudfit[netcdf] "
                                     "(pip install 'cloudfit[netcdf]')") from None


# --------------------------------------------------------------------------------------------------
# grid -> Dataset
# --------------------------------------------------------------------------------------------------


def to_xarray(grid: Any, *, variable: str = "density", extinction_scale: float | None = None,
              attrs: dict | None = None):
    """A density grid as a CF-1.8 ``xarray.Dataset`` (layout in the module docstring).

    Args:
        grid: ``forward.grid.DensityGrid`` (values (nx, ny, nz), torch), ``gridio.GridData`` or a tuple
            ``(values (nx, ny, nz), lower (3,) km, upper (3,) km)``; density dimensionless, >= 0, finite.
        variable: ``"density"`` (values as they are, units "1") or ``"extinction"`` (values x
            ``extinction_scale``, units "1/km").
        extinction_scale: km^-1 per unit density; required for ``"extinction"``, stored as an attribute.
        attrs: extra global attributes (e.g. ``{"source": "LES run 12"}``).
    Returns:
        Dataset with the variable (z, y, x) in the grid's dtype, coordinates x, y, z (km, float64) and
        their cell bounds ``x_bounds`` etc. (n, 2).
    """
    xr = _xarray()
    if isinstance(grid, tuple) and not isinstance(grid, GridData) and len(grid) == 3:
        grid = GridData(*grid)
    values, lower, upper = _grid_args(grid, None, None)
    a = _check_values(values, None, key="values")
    lo, hi = _check_bounds(lower, upper, None)
    if np.any(a < 0):
        raise GridFormatError(f"{int(np.sum(a < 0))} negative values (min {float(a.min()):.4g})", key="values",
                              fix="clip the grid at 0 first")
    if variable not in VARIABLES:
        raise GridFormatError("unknown variable", key="variable", expected=" or ".join(VARIABLES), got=variable)
    var_attrs: dict[str, Any]
    if variable == "extinction":
        if extinction_scale is None or not _finite_nonneg(extinction_scale):
            raise GridFormatError("extinction needs the scale", key="extinction_scale",
                                  expected="a finite number >= 0 (1/km per unit density)", got=extinction_scale,
                                  fix="pass extinction_scale=medium.extinction_scale or use variable='density'")
        a = a * a.dtype.type(extinction_scale) if np.issubdtype(a.dtype, np.floating) else a * float(extinction_scale)
        var_attrs = {"units": "1/km", "long_name": "volume extinction coefficient of cloud particles",
                     "extinction_scale": float(extinction_scale), "extinction_scale_units": "1/km"}
    else:
        var_attrs = {"units": "1", "long_name": "cloud density (dimensionless; extinction = extinction_scale x density)"}
    coords: dict[str, tuple] = {}
    for i, name in enumerate(_AXES):
        n = a.shape[i]
        h = (hi[i] - lo[i]) / n
        edges = lo[i] + np.arange(n + 1, dtype=np.float64) * h
        edges[0], edges[-1] = lo[i], hi[i]
        centres = lo[i] + (np.arange(n, dtype=np.float64) + 0.5) * h
        coords[name] = (name, centres, {"units": "km", **_COORD_ATTRS[name], "bounds": f"{name}_bounds"})
        coords[f"{name}_bounds"] = ((name, "nv"), np.stack([edges[:-1], edges[1:]], axis=1), {"units": "km"})
    data = np.ascontiguousarray(np.transpose(a, (2, 1, 0)))  # (z, y, x)
    ds = xr.Dataset({variable: (("z", "y", "x"), data, var_attrs)}, coords=coords)
    ds.attrs = {"Conventions": "CF-1.8", "title": "cloud density grid", "source": "cloudfit", **(attrs or {})}
    return ds


def _finite_nonneg(v: Any) -> bool:
    return bool(isinstance(v, (int, float, np.number)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0)


# --------------------------------------------------------------------------------------------------
# Dataset -> grid
# --------------------------------------------------------------------------------------------------


def from_xarray(ds: Any, *, variable: str | None = None, scale: float = 1.0) -> GridData:
    """Read a grid from an ``xarray.Dataset`` (or DataArray) with x, y, z coordinates.

    Args:
        ds: Dataset whose variable has the three dims x, y, z (named so, or by their coordinates'
            ``axis`` attribute) in any order, e.g. (z, y, x) or (x, y, z); coordinates are cell
            centres in km or m (``units``; none = km), uniformly spaced, ascending or descending.
        variable: the data variable; default the only 3-D data variable.
        scale: multiplies the values (e.g. 1 / extinction_scale to turn extinction into density).
    Returns:
        ``GridData(values (nx, ny, nz) indexed [ix, iy, iz] in the variable's dtype, lower, upper km)``.
    """
    return _from_dataset(ds, variable, scale, None)


def _from_dataset(ds: Any, variable: str | None, scale: float, file: str | None) -> GridData:
    xr = _xarray()
    if not _finite_nonneg(scale):
        raise GridFormatError("bad scale", file=file, key="scale", expected="a finite number >= 0", got=scale)
    if isinstance(ds, xr.DataArray):
        variable = variable or (ds.name if ds.name is not None else "values")
        ds = ds.to_dataset(name=variable)
    da = ds[_pick_variable(ds, variable, file)]
    name = da.name
    if da.ndim != 3:
        raise GridFormatError(f"variable '{name}' is not 3-D", file=file, expected="dims x, y, z",
                              got=f"dims {tuple(da.dims)}", fix="select one time/level first, e.g. ds.isel(time=0)")
    axis_of = {}
    for dim in da.dims:
        coord = ds.coords.get(dim)
        ax = str(coord.attrs.get("axis", "")).lower() if coord is not None else ""
        ax = ax if ax in _AXES else str(dim).lower()
        if ax not in _AXES or ax in axis_of:
            raise GridFormatError(f"variable '{name}': cannot tell the x, y, z dims", file=file,
                                  expected="dims named x, y, z or coordinates with axis = X/Y/Z", got=tuple(da.dims))
        axis_of[ax] = dim
    dims = [axis_of[a] for a in _AXES]
    raw = da.transpose(*dims).values
    values = np.asarray(raw)
    if not (np.issubdtype(values.dtype, np.floating) or np.issubdtype(values.dtype, np.integer)) or values.dtype == bool:
        raise GridFormatError(f"variable '{name}' is not numeric", file=file, expected="float values", got=str(values.dtype))
    if values.size == 0:
        raise GridFormatError(f"variable '{name}' is empty", file=file, expected="at least one voxel", got=values.shape)
    bad_f, bad_n = int(np.sum(~np.isfinite(values))), int(np.sum(values < 0))
    if bad_f or bad_n:
        what = ", ".join(s for s in (f"{bad_f} NaN/inf" if bad_f else "", f"{bad_n} negative" if bad_n else "") if s)
        raise GridFormatError(f"variable '{name}' has {what} values out of {values.size}", file=file,
                              fix="fill missing cells with 0 and clip at 0 first (e.g. ds.fillna(0).clip(min=0))")
    lower, upper = [], []
    for i, dim in enumerate(dims):
        lo, hi, flip = _axis_box(ds, dim, values.shape[i], file)
        if flip:
            values = np.flip(values, axis=i)
        lower.append(lo)
        upper.append(hi)
    values = np.ascontiguousarray(values)
    units = str(da.attrs.get("units", "")).strip().lower().replace(" ", "")
    factor = float(scale) * (1000.0 if units in _PER_M else 1.0)
    if factor != 1.0:
        values = values * (values.dtype.type(factor) if np.issubdtype(values.dtype, np.floating) else factor)
    return GridData(values, *_check_bounds(np.array(lower), np.array(upper), file))


def _pick_variable(ds: Any, variable: str | None, file: str | None) -> str:
    names = [str(k) for k in ds.data_vars]
    if variable is not None:
        if variable not in ds.data_vars:
            raise GridFormatError(f"no variable '{variable}'", file=file, expected=f"one of {names}", got=variable)
        return variable
    three = [k for k in names if ds[k].ndim == 3]
    if len(three) == 1:
        return three[0]
    if not three:
        raise GridFormatError("no 3-D data variable", file=file, expected="a variable with dims x, y, z",
                              got={k: tuple(ds[k].dims) for k in names})
    raise GridFormatError(f"several 3-D data variables: {', '.join(three)}", file=file,
                          fix="pass variable= one of them")


def _axis_box(ds: Any, dim: str, n: int, file: str | None) -> tuple[float, float, bool]:
    """(lower km, upper km, descending) of one axis from its centre coordinate (and CF bounds)."""
    if dim not in ds.coords:
        raise GridFormatError(f"dimension '{dim}' has no coordinate", file=file,
                              expected="cell-centre coordinates (km or m)", got=None)
    coord = ds.coords[dim]
    units = str(coord.attrs.get("units", "km")).strip().lower()
    if units not in _KM:
        raise GridFormatError(f"coordinate '{dim}' has units '{units}'", file=file, expected="km or m", got=units,
                              fix="convert the coordinate to km (or m) first")
    k = _KM[units]
    c = np.asarray(coord.values, dtype=np.float64)
    if not np.all(np.isfinite(c)):
        raise GridFormatError(f"coordinate '{dim}' is not finite", file=file, expected="finite values",
                              got=f"{int(np.sum(~np.isfinite(c)))} NaN/inf")
    descending = n > 1 and c[-1] < c[0]
    if descending:
        c = c[::-1]
    edges = None
    bname = coord.attrs.get("bounds")
    if bname is not None and bname in ds.variables and ds[bname].shape == (n, 2):
        b = np.sort(np.asarray(ds[bname].values, dtype=np.float64), axis=1)
        b = b[::-1] if descending else b
        edges = (float(b[0, 0]), float(b[-1, 1]))
    if n > 1:
        d = np.diff(c)
        h = (c[-1] - c[0]) / (n - 1)
        dev = float(np.max(np.abs(d - h)))
        tol = max(1e-6 * abs(h), 16 * np.finfo(coord.dtype if coord.dtype.kind == "f" else np.float64).eps
                  * float(np.max(np.abs(c))))
        if not h > 0 or dev > tol:
            raise GridFormatError(f"coordinate '{dim}' is not uniformly spaced (max deviation {dev * k:.3g} km "
                                  f"from spacing {h * k:.6g} km)", file=file,
                                  fix="regrid onto uniform cells first (e.g. ds.interp)")
        if edges is not None and (abs(edges[0] - (c[0] - h / 2)) > 1e-3 * h or abs(edges[1] - (c[-1] + h / 2)) > 1e-3 * h):
            raise GridFormatError(f"bounds '{bname}' do not enclose the cells of '{dim}'", file=file,
                                  expected=f"[{(c[0] - h / 2) * k:.6g}, {(c[-1] + h / 2) * k:.6g}] km",
                                  got=[e * k for e in edges], fix=f"drop or fix '{bname}'")
        edges = edges or (c[0] - h / 2, c[-1] + h / 2)
    elif edges is None:
        raise GridFormatError(f"coordinate '{dim}' has one cell and no bounds", file=file,
                              expected=f"a '{dim}' bounds attribute naming an (1, 2) variable", got=None,
                              fix="add CF cell bounds or more cells")
    if k == 1.0:
        return edges[0], edges[1], descending
    return edges[0] * k, edges[1] * k, descending


# --------------------------------------------------------------------------------------------------
# netCDF files
# --------------------------------------------------------------------------------------------------


def read_netcdf(path: str | os.PathLike, variable: str | None = None, scale: float = 1.0) -> GridData:
    """Read a grid from a netCDF file (netCDF-4/HDF5 through xarray's h5netcdf engine; classic
    netCDF-3 files through xarray's scipy engine). Arguments and result as ``from_xarray``."""
    xr = _xarray()
    p = _existing(path, "netCDF grid")
    with open(p, "rb") as f:
        classic = f.read(3) == b"CDF"
    if not classic:
        _h5netcdf()
    try:
        ds = xr.open_dataset(p, engine="scipy" if classic else "h5netcdf", decode_times=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file gives one line
        raise GridFormatError(f"not a readable netCDF file ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})",
                              file=str(p), fix="write it with xarray/netCDF4 (netCDF-4 or classic)") from None
    with ds:
        return _from_dataset(ds.load(), variable, scale, str(p))


def write_netcdf(path: str | os.PathLike, grid: Any, *, variable: str = "density",
                 extinction_scale: float | None = None, attrs: dict | None = None,
                 compress: bool = True) -> pathlib.Path:
    """Write ``to_xarray(grid, ...)`` as a netCDF-4 file (h5netcdf engine, dtype kept, no fill value,
    gzip level 4 unless ``compress=False``), atomically: a temporary file in the target directory is
    moved into place. Returns the path."""
    ds = to_xarray(grid, variable=variable, extinction_scale=extinction_scale, attrs=attrs)
    _h5netcdf()
    from cloudfit.imageio import atomic_path

    p = check_output_path(path, "netCDF grid")
    enc: dict[str, dict] = {k: {"_FillValue": None} for k in ds.variables}
    if compress:
        enc[variable].update(zlib=True, complevel=4)
    try:
        with atomic_path(p) as tmp:
            ds.to_netcdf(tmp, engine="h5netcdf", encoding=enc)
    except OSError as e:
        raise GridWriteError(f"{p}: cannot write the netCDF grid ({e.strerror or e}); choose a writable path") from e
    return p
