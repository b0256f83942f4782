"""Reading and writing metaball sets and density grids with their bounds.

Formats (lengths in km, density dimensionless):

* metaballs ``.npz``: arrays ``centres`` (B, 3), ``radii`` (B,), ``densities`` (B,);
* metaballs ``.toml``: ``[[metaballs]]`` tables with ``centre = [x, y, z]``, ``radius``, ``density``;
* density grid ``.npz``: ``density`` (nx, ny, nz) indexed [ix, iy, iz] along world x, y, z, ``lower`` (3,),
  ``upper`` (3,): the box the voxels tile (voxel centres at lower + (i + 0.5) * spacing, as in
  ``forward.grid.GridSpec``);
* density grid ``.npy``: the bare (nx, ny, nz) array; its bounds are passed in when loading;
* Mitsuba 3 ``.vol`` (``gridvolume``): little endian; bytes 1-3 ``VOL``; byte 4 the version, 3 (one
  byte); int32 encoding 1 (float32); int32 xres, yres, zres; int32 channels; 6 float32 bounding box
  xmin, ymin, zmin, xmax, ymax, zmax; then float32 data with x fastest,
  ``data[((z * yres + y) * xres + x) * channels + c]`` (48-byte header);
* netCDF ``.nc`` (read and write, CF-1.8, coordinates x, y, z at voxel centres): through
  ``cloudfit.xarray_io`` (needs the ``netcdf`` extra: xarray, h5netcdf);
* OpenVDB ``.vdb`` (experimental, never run: no binding installs here): only through the official
  ``openvdb``/``pyopenvdb`` binding, when installed.

Every write goes to a temporary file in the target directory and is moved into place with
``os.replace``, so a reader never sees a half-written file. Bad files raise ``GridFormatError`` (a
``ValueError``), unwritable paths ``GridWriteError`` (an ``OSError``), each with one line naming the
file, the key, what was expected and what was found.
"""

from __future__ import annotations

import io
import math
import os
import pathlib
import struct
import tomllib
from typing import TYPE_CHECKING, Any, Callable, NamedTuple, cast

import numpy as np

from cloudfit.errors import CloudfitInputError
from cloudfit.modelling import Metaballs, ModellingError

if TYPE_CHECKING:
    from forward.grid import Shape3, Vec3

__all__ = [
    "GridData",
    "GridFormatError",
    "GridWriteError",
    "check_output_path",
    "load_density_grid",
    "load_metaballs",
    "read_mitsuba_vol",
    "save_density_grid",
    "save_metaballs",
    "write_mitsuba_vol",
    "write_openvdb",
]

VOL_HEADER = struct.Struct("<3sBiiiii6f")  # 48 bytes
assert VOL_HEADER.size == 48


class GridFormatError(CloudfitInputError):
    """A grid or metaball file (or array) that is not what it should be."""


class GridWriteError(OSError):
    """An output path that cannot be written."""


class GridData(NamedTuple):
    """A density grid: ``values`` (nx, ny, nz) or (nx, ny, nz, C); ``lower``/``upper`` box corners (km)."""

    values: np.ndarray
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def spec(self):
        from forward.grid import GridSpec

        return GridSpec(self.lower, self.upper, cast("Shape3", tuple(int(n) for n in self.values.shape[:3])))

    def to_density_grid(self, dtype=None, device=None):
        """As a ``forward.grid.DensityGrid`` (single-channel grids only)."""
        import torch

        from forward.grid import DensityGrid

        if self.values.ndim != 3:
            raise GridFormatError("only single-channel grids become a DensityGrid", key="values",
                                  expected="shape (nx, ny, nz)", got=tuple(self.values.shape))
        dtype = dtype or torch.float32
        return DensityGrid(torch.tensor(self.values, dtype=dtype, device=device), self.spec())


# --------------------------------------------------------------------------------------------------
# paths and atomic writes
# --------------------------------------------------------------------------------------------------


def check_output_path(path: str | os.PathLike, what: str = "output", create_parents: bool = False) -> pathlib.Path:
    """Raise ``GridWriteError`` (one line) unless ``path`` can be written; returns it as a Path.
    With ``create_parents`` missing parent directories are made first."""
    p = pathlib.Path(path)
    parent = p.parent if str(p.parent) else pathlib.Path(".")
    if p.is_dir():
        raise GridWriteError(f"{p}: cannot write the {what}: the path is a directory; give a file name inside it")
    if create_parents and not parent.exists():
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise GridWriteError(f"{p}: cannot write the {what}: cannot create directory {parent} "
                                 f"({e.strerror or e}); choose a writable path") from e
    if not parent.exists():
        raise GridWriteError(f"{p}: cannot write the {what}: directory {parent} does not exist; "
                             "create it first or choose another path")
    if not parent.is_dir():
        raise GridWriteError(f"{p}: cannot write the {what}: {parent} is not a directory; choose another path")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise GridWriteError(f"{p}: cannot write the {what}: directory {parent} is not writable; "
                             "choose a writable directory")
    return p


def _atomic_write(path: str | os.PathLike, what: str, write: Callable[[io.BufferedWriter], object]) -> pathlib.Path:
    from cloudfit.fsutil import atomic_path

    p = check_output_path(path, what)
    try:
        with atomic_path(p, fsync=True, suffix=".tmp") as tmp, open(tmp, "wb") as f:
            write(f)
    except OSError as e:
        raise GridWriteError(f"{p}: cannot write the {what} ({e.strerror or e}); choose a writable path") from e
    return p


def _existing(path: str | os.PathLike, what: str) -> pathlib.Path:
    p = pathlib.Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such {what} file; check the path (relative paths are from {os.getcwd()})")
    return p


# --------------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------------


def _as_numpy(values: Any) -> np.ndarray:
    if hasattr(values, "detach"):  # torch tensor
        values = values.detach().cpu().numpy()
    return np.asarray(values)


def _check_values(values: Any, file: str | None, key: str = "density", channels: bool = False) -> np.ndarray:
    try:
        a = _as_numpy(values)
    except Exception as e:  # noqa: BLE001 - report anything unconvertible the same way
        raise GridFormatError("not an array", file=file, key=key, expected="a numeric array", got=type(values).__name__) from e
    ndims = "3 (nx, ny, nz)" + (" or 4 (nx, ny, nz, channels)" if channels else "")
    if a.ndim not in ((3, 4) if channels else (3,)):
        raise GridFormatError("wrong number of dimensions", file=file, key=key, expected=ndims, got=f"shape {a.shape}")
    if a.size == 0:
        raise GridFormatError("empty grid", file=file, key=key, expected="at least one voxel", got=f"shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)) or a.dtype == bool:
        raise GridFormatError("not a numeric array", file=file, key=key, expected="float values", got=str(a.dtype))
    if not np.all(np.isfinite(a)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise GridFormatError("non-finite voxel", file=file, key=key, expected="finite values",
                              got=f"{a[bad]} at index {bad}", fix="replace NaN/inf before saving")
    return a


def _check_bounds(lower: Any, upper: Any, file: str | None) -> tuple[Vec3, Vec3]:
    out: list[Vec3] = []
    for key, v in (("lower", lower), ("upper", upper)):
        if v is None:
            raise GridFormatError("missing grid bounds", file=file, key=key, expected="3 numbers (km)", got=None,
                                  fix="pass lower=(x, y, z) and upper=(x, y, z)")
        a = _as_numpy(v)
        if a.shape != (3,) or not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
            raise GridFormatError("bad grid bound", file=file, key=key, expected="3 finite numbers (km)",
                                  got=a.tolist() if a.size < 10 else f"shape {a.shape}")
        out.append(cast("Vec3", tuple(float(x) for x in a)))  # a.shape == (3,)
    lo, hi = out
    if not all(h > l for l, h in zip(lo, hi, strict=True)):
        raise GridFormatError("empty box", file=file, key="upper", expected=f"every component above lower {list(lo)}",
                              got=list(hi), fix="swap or fix the bounds")
    return lo, hi


def _metaballs_from(balls: Any) -> Metaballs:
    if isinstance(balls, Metaballs):
        return balls
    try:
        if isinstance(balls, (tuple, list)) and len(balls) == 3:
            c, r, d = balls
        else:
            c, r, d = balls.centres, balls.radii, balls.densities
        return Metaballs(_as_numpy(c), _as_numpy(r), _as_numpy(d))
    except ModellingError:
        raise
    except Exception as e:  # noqa: BLE001
        raise GridFormatError("not a metaball set", key="balls", expected="Metaballs or (centres, radii, densities)",
                              got=type(balls).__name__) from e


# --------------------------------------------------------------------------------------------------
# metaballs
# --------------------------------------------------------------------------------------------------


def save_metaballs(path: str | os.PathLike, balls: Any) -> pathlib.Path:
    """Write balls (``Metaballs`` or (centres, radii, densities)) to ``.npz`` or ``.toml``; exact round trip."""
    b = _metaballs_from(balls)
    p = pathlib.Path(path)
    suffix = p.suffix.lower()
    if suffix == ".npz":
        return _atomic_write(p, "metaballs", lambda f: np.savez(f, centres=b.centres, radii=b.radii, densities=b.densities))
    if suffix == ".toml":
        import tomli_w

        doc = {"metaballs": [{"centre": [float(x) for x in c], "radius": float(r), "density": float(d)}
                             for c, r, d in zip(b.centres, b.radii, b.densities, strict=True)]}
        data = tomli_w.dumps(doc).encode("utf-8")
        return _atomic_write(p, "metaballs", lambda f: f.write(data))
    raise GridFormatError("unknown metaballs format", file=str(p), expected="a .npz or .toml path", got=p.suffix or "(none)",
                          fix="name the file *.npz or *.toml")


def load_metaballs(path: str | os.PathLike) -> Metaballs:
    """Read balls written by ``save_metaballs`` (``.npz`` keys centres/radii/densities, or ``.toml``
    ``[[metaballs]]`` tables with centre/radius/density)."""
    p = _existing(path, "metaballs")
    suffix = p.suffix.lower()
    if suffix == ".npz":
        with _open_npz(p) as z:
            arrays = {}
            for key, shape in (("centres", "(B, 3)"), ("radii", "(B,)"), ("densities", "(B,)")):
                if key not in z.files:
                    raise GridFormatError("missing array", file=str(p), key=key, expected=f"an array of shape {shape}",
                                          got=f"keys {sorted(z.files)}")
                arrays[key] = z[key]
        return _wrap_balls(arrays["centres"], arrays["radii"], arrays["densities"], str(p))
    if suffix == ".toml":
        try:
            doc = tomllib.loads(p.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise GridFormatError(f"not valid TOML ({e})", file=str(p)) from e
        tables = doc.get("metaballs")
        if not isinstance(tables, list):
            raise GridFormatError("no metaballs", file=str(p), key="metaballs",
                                  expected="[[metaballs]] tables with centre, radius, density", got=type(tables).__name__)
        from cloudfit.scene import Ball  # the scene's inline-ball schema: the same keys, types and limits

        balls = [Ball.load(t, file=str(p), prefix=f"metaballs[{i}]", error=GridFormatError) for i, t in enumerate(tables)]
        c = [b.centre for b in balls]
        r = [b.radius for b in balls]
        d = [b.density for b in balls]
        return _wrap_balls(np.array(c, dtype=np.float64).reshape(-1, 3), np.array(r), np.array(d), str(p))
    raise GridFormatError("unknown metaballs format", file=str(p), expected="a .npz or .toml file", got=p.suffix or "(none)")


def _wrap_balls(c: np.ndarray, r: np.ndarray, d: np.ndarray, file: str) -> Metaballs:
    try:
        return Metaballs(c, r, d)
    except ModellingError as e:
        raise GridFormatError(str(e), file=file) from e


class _open_npz:
    def __init__(self, p: pathlib.Path):
        self.p = p

    def __enter__(self):
        try:
            self.z = np.load(self.p, allow_pickle=False)
        except Exception as e:  # noqa: BLE001
            raise GridFormatError(f"not a readable .npz archive ({type(e).__name__}: {e})", file=str(self.p)) from e
        if not hasattr(self.z, "files"):
            raise GridFormatError("not an .npz archive", file=str(self.p), expected="an .npz (zip of arrays)", got="a bare .npy")
        return self.z

    def __exit__(self, *exc):
        self.z.close()
        return False


# --------------------------------------------------------------------------------------------------
# density grids
# --------------------------------------------------------------------------------------------------


def _grid_args(values: Any, lower: Any, upper: Any) -> tuple[Any, Any, Any]:
    """Accept a forward.grid.DensityGrid (or GridData) in place of values when no bounds are given."""
    if lower is None and upper is None:
        if hasattr(values, "spec") and hasattr(values, "values") and not callable(values.spec):
            return values.values, values.spec.lower, values.spec.upper
        if isinstance(values, GridData):
            return values.values, values.lower, values.upper
    return values, lower, upper


def save_density_grid(path: str | os.PathLike, values: Any, lower: Any = None, upper: Any = None) -> pathlib.Path:
    """Write a grid: ``.npz`` (density, lower, upper; dtype kept, exact round trip), ``.npy`` (values
    only: pass the bounds again when loading), ``.vol`` (Mitsuba, float32) or ``.nc`` (netCDF, CF
    density variable, dtype kept; ``cloudfit.xarray_io.write_netcdf``). ``values`` may be a numpy
    array, a torch tensor or a ``forward.grid.DensityGrid`` (then the bounds come from its spec)."""
    values, lower, upper = _grid_args(values, lower, upper)
    p = pathlib.Path(path)
    suffix = p.suffix.lower()
    if suffix == ".vol":
        return write_mitsuba_vol(p, values, lower, upper)
    if suffix == ".nc":
        from cloudfit.xarray_io import write_netcdf

        return write_netcdf(p, (values, lower, upper))
    a = _check_values(values, str(p))
    if suffix == ".npz":
        lo, hi = _check_bounds(lower, upper, str(p))
        return _atomic_write(p, "density grid", lambda f: np.savez(f, density=a, lower=np.array(lo), upper=np.array(hi)))
    if suffix == ".npy":
        if lower is not None or upper is not None:
            _check_bounds(lower, upper, str(p))
        return _atomic_write(p, "density grid", lambda f: np.save(f, a))
    raise GridFormatError("unknown grid format", file=str(p), expected="a .npz, .npy, .vol or .nc path", got=p.suffix or "(none)",
                          fix="name the file *.npz, *.npy, *.vol or *.nc")


def load_density_grid(path: str | os.PathLike, lower: Any = None, upper: Any = None) -> GridData:
    """Read a grid: ``.npz`` (density, lower, upper), ``.npy`` with ``lower``/``upper`` given,
    ``.vol`` or ``.nc`` (its only 3-D variable, ``cloudfit.xarray_io.read_netcdf``). Returns
    ``GridData(values, lower, upper)`` (unpacks as a 3-tuple). Bounds passed for an
    ``.npz``/``.vol``/``.nc`` must match the stored ones."""
    p = _existing(path, "density grid")
    suffix = p.suffix.lower()
    if suffix == ".npz":
        with _open_npz(p) as z:
            for key in ("density", "lower", "upper"):
                if key not in z.files:
                    raise GridFormatError("missing array", file=str(p), key=key,
                                          expected="keys density (nx, ny, nz), lower (3,), upper (3,)",
                                          got=f"keys {sorted(z.files)}")
            values, lo, hi = z["density"], z["lower"], z["upper"]
        values = _check_values(values, str(p))
        data = GridData(values, *_check_bounds(lo, hi, str(p)))
    elif suffix == ".npy":
        try:
            values = np.load(p, allow_pickle=False)
        except Exception as e:  # noqa: BLE001
            why = "not a numpy .npy array file" if "pickle" in str(e) else f"{type(e).__name__}: {e}"
            raise GridFormatError(f"not a readable .npy array ({why})", file=str(p),
                                  fix="save the grid with numpy.save (arrays only) or as .npz") from e
        if lower is None or upper is None:
            raise GridFormatError("a bare .npy grid has no bounds", file=str(p), key="lower" if lower is None else "upper",
                                  expected="grid_lower and grid_upper (km) given with the file", got=None,
                                  fix="pass lower=(x, y, z), upper=(x, y, z) or save an .npz with bounds")
        return GridData(_check_values(values, str(p)), *_check_bounds(lower, upper, str(p)))
    elif suffix == ".vol":
        data = read_mitsuba_vol(p)
    elif suffix == ".nc":  # the only 3-D variable; see cloudfit.xarray_io
        from cloudfit.xarray_io import read_netcdf

        data = read_netcdf(p)
    else:
        raise GridFormatError("unknown grid format", file=str(p), expected="a .npz, .npy, .vol or .nc file",
                              got=p.suffix or "(none)")
    if lower is not None or upper is not None:
        lo, hi = _check_bounds(lower if lower is not None else data.lower, upper if upper is not None else data.upper, str(p))
        tol = 1e-6 if suffix in (".vol", ".nc") else 0.0
        for key, given, stored in (("lower", lo, data.lower), ("upper", hi, data.upper)):
            if any(abs(a - b) > tol * max(1.0, abs(b)) for a, b in zip(given, stored, strict=True)):
                raise GridFormatError("bounds disagree with the file", file=str(p), key=key,
                                      expected=f"the stored {list(stored)}", got=list(given),
                                      fix="drop grid_lower/grid_upper for files that carry their bounds")
    return data


# --------------------------------------------------------------------------------------------------
# Mitsuba .vol
# --------------------------------------------------------------------------------------------------


def write_mitsuba_vol(path: str | os.PathLike, values: Any, lower: Any = None, upper: Any = None) -> pathlib.Path:
    """Write a Mitsuba 3 ``gridvolume`` file. ``values`` (nx, ny, nz) or (nx, ny, nz, C) indexed
    [ix, iy, iz] along world x, y, z (stored as float32, x fastest); the bounding box is [lower, upper]
    (the box the voxels tile; Mitsuba uses it with ``use_grid_bbox = true``)."""
    values, lower, upper = _grid_args(values, lower, upper)
    p = pathlib.Path(path)
    a = _check_values(values, str(p), channels=True)
    lo, hi = _check_bounds(lower, upper, str(p))
    if a.ndim == 3:
        a = a[..., None]
    nx, ny, nz, nc = a.shape
    if max(nx, ny, nz, nc) > 2**31 - 1:
        raise GridFormatError("grid too large for int32 sizes", file=str(p), key="density", expected="< 2^31 per axis",
                              got=a.shape)
    f32 = a.astype("<f4")
    if not np.all(np.isfinite(f32)):
        raise GridFormatError("values overflow float32", file=str(p), key="density", expected="|value| < 3.4e38",
                              got=float(np.abs(a).max()))
    header = VOL_HEADER.pack(b"VOL", 3, 1, nx, ny, nz, nc, *lo, *hi)
    body = np.ascontiguousarray(f32.transpose(2, 1, 0, 3)).tobytes()  # (z, y, x, c): x fastest

    def write(f):
        f.write(header)
        f.write(body)

    return _atomic_write(p, "Mitsuba volume", write)


def read_mitsuba_vol(path: str | os.PathLike) -> GridData:
    """Read a Mitsuba ``.vol`` (format above). Returns float32 ``values`` (nx, ny, nz) for one channel,
    (nx, ny, nz, C) otherwise, indexed [ix, iy, iz], and the bounding box as lower/upper."""
    p = _existing(path, "Mitsuba volume")
    raw = p.read_bytes()
    f = str(p)
    if len(raw) < VOL_HEADER.size:
        raise GridFormatError("truncated header", file=f, expected=f">= {VOL_HEADER.size} bytes", got=f"{len(raw)} bytes")
    magic, version, encoding, nx, ny, nz, nc, *box = VOL_HEADER.unpack_from(raw)
    if magic != b"VOL":
        raise GridFormatError("not a Mitsuba volume", file=f, key="magic", expected="b'VOL'", got=magic)
    if version != 3:
        raise GridFormatError("unsupported version", file=f, key="version", expected="3", got=version)
    if encoding != 1:
        raise GridFormatError("unsupported encoding", file=f, key="encoding", expected="1 (float32)", got=encoding)
    if min(nx, ny, nz, nc) < 1:
        raise GridFormatError("bad size", file=f, key="xres/yres/zres/channels", expected="positive", got=(nx, ny, nz, nc))
    n = nx * ny * nz * nc
    if len(raw) != VOL_HEADER.size + 4 * n:
        raise GridFormatError("wrong data size", file=f, key="data", expected=f"{VOL_HEADER.size + 4 * n} bytes",
                              got=f"{len(raw)} bytes", fix="the file is truncated or its header is wrong")
    data = np.frombuffer(raw, dtype="<f4", count=n, offset=VOL_HEADER.size).reshape(nz, ny, nx, nc)
    values = np.ascontiguousarray(data.transpose(2, 1, 0, 3)).astype(np.float32)
    if nc == 1:
        values = values[..., 0]
    values = _check_values(values, f, channels=True)
    lo, hi = _check_bounds(np.array(box[:3], dtype=np.float64), np.array(box[3:], dtype=np.float64), f)
    return GridData(values, lo, hi)


# --------------------------------------------------------------------------------------------------
# OpenVDB (optional)
# --------------------------------------------------------------------------------------------------


def _openvdb_module():
    for name in ("openvdb", "pyopenvdb"):
        try:
            return __import__(name)
        except ImportError:
            continue
    return None


def write_openvdb(path: str | os.PathLike, values: Any, lower: Any = None, upper: Any = None,
                  grid_name: str = "density") -> pathlib.Path:
    """**Experimental, never run** (no binding installs here: ``pip install openvdb``, ``pyopenvdb``,
    ``pyopenvdb-3-8`` find no distribution; see docs/modelling.md).

    Write a fog-volume FloatGrid ``grid_name`` with the official OpenVDB Python binding (module
    ``openvdb``, or ``pyopenvdb`` before OpenVDB 11). Voxel (i, j, k) maps to world
    lower + (i, j, k) * spacing in the index-to-world transform, the VDB convention that a voxel's
    value sits at its index point; that point is our voxel centre, so the transform is offset by half a
    voxel. Needs cubic voxels. Raises ``ImportError`` when no binding is installed (none installs
    from PyPI for this Python; see docs/modelling.md)."""
    vdb = _openvdb_module()
    if vdb is None:
        raise ImportError("write_openvdb: no OpenVDB Python binding (module 'openvdb' or 'pyopenvdb') is installed; "
                          "install OpenVDB's Python binding (e.g. from conda-forge 'openvdb') or use write_mitsuba_vol")
    values, lower, upper = _grid_args(values, lower, upper)
    p = pathlib.Path(path)
    a = _check_values(values, str(p)).astype(np.float32)
    lo, hi = _check_bounds(lower, upper, str(p))
    h = [(u - l) / n for l, u, n in zip(lo, hi, a.shape, strict=True)]
    if not all(math.isclose(x, h[0], rel_tol=1e-6) for x in h):
        raise GridFormatError("OpenVDB needs cubic voxels", file=str(p), key="spacing", expected="equal spacing on x, y, z",
                              got=h)
    grid = vdb.FloatGrid()
    grid.copyFromArray(a)
    grid.name = grid_name
    fog = getattr(getattr(vdb, "GridClass", None), "FOG_VOLUME", None)
    if fog is not None:
        grid.gridClass = fog
    # row-vector 4x4 (OpenVDB convention): scale h, translation in the last row
    t = [l + 0.5 * h[0] for l in lo]
    grid.transform = vdb.createLinearTransform(
        [[h[0], 0.0, 0.0, 0.0], [0.0, h[0], 0.0, 0.0], [0.0, 0.0, h[0], 0.0], [t[0], t[1], t[2], 1.0]])
    check_output_path(p, "OpenVDB file")
    from cloudfit.fsutil import atomic_path

    with atomic_path(p, suffix=".vdb") as tmp:
        vdb.write(tmp, grids=[grid])
    return p
