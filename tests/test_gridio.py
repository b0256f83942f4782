"""Metaball and density-grid I/O: exact round trips, the Mitsuba .vol layout, atomic writes and clear
errors for bad files and unwritable paths."""

from __future__ import annotations

import os
import struct

import numpy as np
import pytest
import torch

from cloudfit.gridio import (
    GridData,
    GridFormatError,
    GridWriteError,
    load_density_grid,
    load_metaballs,
    read_mitsuba_vol,
    save_density_grid,
    save_metaballs,
    write_mitsuba_vol,
    write_openvdb,
)
from cloudfit.modelling import Metaballs, grow_cloud
from forward.grid import DensityGrid, GridSpec


@pytest.fixture(scope="module")
def balls() -> Metaballs:
    return grow_cloud("cumulus", seed=11, n_balls=60)


@pytest.fixture
def grid():
    rng = np.random.default_rng(0)
    return rng.random((5, 4, 3)).astype(np.float32), (-1.0, 0.5, 1.0), (1.5, 2.5, 2.5)


def _single_line(e, *words):
    msg = str(e.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, (w, msg)


def _no_temp_files(d):
    return not [p for p in os.listdir(d) if p.endswith(".tmp") or p.startswith(".")]


# ---------------------------------------------------------------- metaballs


@pytest.mark.parametrize("suffix", [".npz", ".toml"])
def test_metaballs_round_trip_exactly(tmp_path, balls, suffix):
    path = save_metaballs(tmp_path / f"cloud{suffix}", balls)
    back = load_metaballs(path)
    assert back.equals(balls)  # bitwise
    assert back.centres.dtype == np.float64 and len(back) == 60
    assert _no_temp_files(tmp_path)


def test_metaballs_npz_keys_and_tuple_input(tmp_path):
    c, r, d = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.2]]), np.array([0.4, 0.3]), np.array([1.0, 0.8])
    save_metaballs(tmp_path / "b.npz", (c, r, d))
    with np.load(tmp_path / "b.npz") as z:
        assert sorted(z.files) == ["centres", "densities", "radii"]
        np.testing.assert_array_equal(z["centres"], c)


def test_metaballs_toml_tables(tmp_path):
    (tmp_path / "b.toml").write_text(
        "[[metaballs]]\ncentre = [0.0, 0.1, 1.2]\nradius = 0.5\ndensity = 1\n"
        "[[metaballs]]\ncentre = [1, 0, 1]\nradius = 0.25\ndensity = 0.5\n")
    b = load_metaballs(tmp_path / "b.toml")
    np.testing.assert_array_equal(b.centres, [[0.0, 0.1, 1.2], [1.0, 0.0, 1.0]])
    np.testing.assert_array_equal(b.radii, [0.5, 0.25])
    np.testing.assert_array_equal(b.densities, [1.0, 0.5])


def test_bad_metaball_files(tmp_path):
    np.savez(tmp_path / "missing.npz", centres=np.zeros((2, 3)), radii=np.ones(2))
    with pytest.raises(GridFormatError) as e:
        load_metaballs(tmp_path / "missing.npz")
    _single_line(e, "missing.npz", "densities", "expected")
    np.savez(tmp_path / "zero.npz", centres=np.zeros((2, 3)), radii=np.array([0.5, 0.0]), densities=np.ones(2))
    with pytest.raises(ValueError) as e:
        load_metaballs(tmp_path / "zero.npz")
    _single_line(e, "zero.npz", "radii", "positive")
    (tmp_path / "extra.toml").write_text("[[metaballs]]\ncentre = [0, 0, 0]\nradius = 1\ndensity = 1\ncolour = 2\n")
    with pytest.raises(GridFormatError) as e:
        load_metaballs(tmp_path / "extra.toml")
    _single_line(e, "extra.toml", "metaballs[0].colour")
    with pytest.raises(FileNotFoundError) as e:
        load_metaballs(tmp_path / "nope.npz")
    _single_line(e, "nope.npz", "no such")


# ---------------------------------------------------------------- density grids


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_density_grid_npz_round_trips_exactly(tmp_path, grid, dtype):
    values, lo, hi = grid
    values = values.astype(dtype)
    save_density_grid(tmp_path / "g.npz", values, lo, hi)
    back = load_density_grid(tmp_path / "g.npz")
    assert back.values.dtype == dtype and np.array_equal(back.values, values)
    assert back.lower == lo and back.upper == hi
    v, l, u = back  # unpacks like a tuple
    with np.load(tmp_path / "g.npz") as z:
        assert sorted(z.files) == ["density", "lower", "upper"]


def test_density_grid_npy_with_bounds(tmp_path, grid):
    values, lo, hi = grid
    save_density_grid(tmp_path / "g.npy", values)
    back = load_density_grid(tmp_path / "g.npy", lo, hi)
    assert np.array_equal(back.values, values) and back.lower == lo and back.upper == hi
    with pytest.raises(GridFormatError) as e:
        load_density_grid(tmp_path / "g.npy")
    _single_line(e, "g.npy", "lower", "bounds")


def test_density_grid_from_torch_and_densitygrid(tmp_path, grid):
    values, lo, hi = grid
    dg = DensityGrid(torch.tensor(values), GridSpec(lo, hi, values.shape))
    save_density_grid(tmp_path / "g.npz", dg)
    back = load_density_grid(tmp_path / "g.npz")
    assert np.array_equal(back.values, values) and back.lower == lo
    again = back.to_density_grid(torch.float64)
    assert again.spec == dg.spec and torch.equal(again.values, torch.tensor(values, dtype=torch.float64))


def test_bad_grids_are_rejected(tmp_path, grid):
    values, lo, hi = grid
    bad = values.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(GridFormatError) as e:
        save_density_grid(tmp_path / "g.npz", bad, lo, hi)
    _single_line(e, "density", "finite", "(1, 2, 0)")
    with pytest.raises(GridFormatError) as e:
        save_density_grid(tmp_path / "g.npz", values[0], lo, hi)
    _single_line(e, "density", "3 (nx, ny, nz)")
    with pytest.raises(GridFormatError) as e:
        save_density_grid(tmp_path / "g.npz", values, hi, lo)
    _single_line(e, "upper", "above lower")
    with pytest.raises(GridFormatError) as e:
        save_density_grid(tmp_path / "g.npz", values, (0.0, 0.0), hi)
    _single_line(e, "lower", "3 finite numbers")
    assert not os.listdir(tmp_path)  # nothing written, no temp files


def test_stored_bounds_must_match_given_ones(tmp_path, grid):
    values, lo, hi = grid
    save_density_grid(tmp_path / "g.npz", values, lo, hi)
    assert load_density_grid(tmp_path / "g.npz", lo, hi).lower == lo
    with pytest.raises(GridFormatError) as e:
        load_density_grid(tmp_path / "g.npz", (0.0, 0.0, 0.0), hi)
    _single_line(e, "lower", "stored")


# ---------------------------------------------------------------- atomic writes and paths


def test_failed_write_leaves_old_file_and_no_temp(tmp_path, grid, monkeypatch):
    values, lo, hi = grid
    target = save_density_grid(tmp_path / "g.npz", values, lo, hi)
    before = target.read_bytes()

    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(GridWriteError) as e:
        save_density_grid(tmp_path / "g.npz", values * 2, lo, hi)
    _single_line(e, "g.npz", "No space left")
    assert target.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["g.npz"]


def test_unwritable_output_paths(tmp_path, grid, balls):
    values, lo, hi = grid
    with pytest.raises(OSError) as e:
        save_density_grid(tmp_path / "no_such_dir" / "g.npz", values, lo, hi)
    assert isinstance(e.value, GridWriteError)
    _single_line(e, "no_such_dir", "does not exist", "create it")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(GridWriteError) as e:
        save_metaballs(tmp_path / "afile" / "b.npz", balls)
    _single_line(e, "not a directory")
    with pytest.raises(GridWriteError) as e:
        write_mitsuba_vol(tmp_path, values, lo, hi)
    _single_line(e, "is a directory")
    with pytest.raises(GridFormatError) as e:
        save_metaballs(tmp_path / "b.csv", balls)
    _single_line(e, "b.csv", ".npz or .toml")


# ---------------------------------------------------------------- Mitsuba .vol


def test_vol_written_and_read_back_matches(tmp_path, grid):
    values, lo, hi = grid
    path = write_mitsuba_vol(tmp_path / "g.vol", values, lo, hi)
    back = read_mitsuba_vol(path)
    assert back.values.dtype == np.float32 and np.array_equal(back.values, values)
    assert back.lower == lo and back.upper == hi  # exactly representable in float32
    assert load_density_grid(path).values.shape == (5, 4, 3)


def test_vol_binary_layout(tmp_path, grid):
    values, lo, hi = grid
    raw = write_mitsuba_vol(tmp_path / "g.vol", values, lo, hi).read_bytes()
    nx, ny, nz = values.shape
    assert raw[:3] == b"VOL" and raw[3] == 3  # magic, one version byte
    assert struct.unpack_from("<5i", raw, 4) == (1, nx, ny, nz, 1)  # float32 encoding, sizes, channels
    assert struct.unpack_from("<6f", raw, 24) == (*lo, *hi)
    assert len(raw) == 48 + 4 * values.size
    for ix, iy, iz in [(0, 0, 0), (4, 0, 0), (0, 3, 0), (0, 0, 2), (3, 2, 1)]:
        off = 48 + 4 * ((iz * ny + iy) * nx + ix)  # x fastest
        assert struct.unpack_from("<f", raw, off)[0] == values[ix, iy, iz]


def test_vol_multichannel_and_float64_input(tmp_path):
    rng = np.random.default_rng(1)
    v = rng.random((3, 2, 4, 3))
    back = read_mitsuba_vol(write_mitsuba_vol(tmp_path / "c.vol", v, (0, 0, 0), (0.3, 0.2, 0.4)))
    assert back.values.shape == (3, 2, 4, 3)
    np.testing.assert_array_equal(back.values, v.astype(np.float32))
    np.testing.assert_allclose(back.upper, (0.3, 0.2, 0.4), rtol=1e-7)


def test_bad_vol_files(tmp_path, grid):
    values, lo, hi = grid
    raw = write_mitsuba_vol(tmp_path / "g.vol", values, lo, hi).read_bytes()
    (tmp_path / "magic.vol").write_bytes(b"XYZ" + raw[3:])
    with pytest.raises(GridFormatError) as e:
        read_mitsuba_vol(tmp_path / "magic.vol")
    _single_line(e, "magic.vol", "magic", "VOL")
    (tmp_path / "short.vol").write_bytes(raw[:-4])
    with pytest.raises(GridFormatError) as e:
        read_mitsuba_vol(tmp_path / "short.vol")
    _single_line(e, "short.vol", "data", f"{len(raw)} bytes")
    (tmp_path / "v4.vol").write_bytes(raw[:3] + bytes([4]) + raw[4:])
    with pytest.raises(GridFormatError) as e:
        read_mitsuba_vol(tmp_path / "v4.vol")
    _single_line(e, "version", "3", "4")


def test_vol_matches_mitsuba_reader(tmp_path, grid):
    """Cross-check with Mitsuba 3's own gridvolume plugin when it is installed (it is not a dependency)."""
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    values, lo, hi = grid
    path = write_mitsuba_vol(tmp_path / "g.vol", values, lo, hi)
    assert np.array_equal(np.array(mi.VolumeGrid(str(path))), values.transpose(2, 1, 0))
    vol = mi.load_dict({"type": "gridvolume", "filename": str(path), "use_grid_bbox": True, "filter_type": "nearest"})
    it = mi.Interaction3f()
    h = (np.array(hi) - np.array(lo)) / np.array(values.shape)
    for idx in [(0, 0, 0), (4, 3, 2), (2, 1, 0)]:
        it.p = mi.Point3f(*(np.array(lo) + (np.array(idx) + 0.5) * h))  # our voxel centre, world km
        assert float(vol.eval_1(it)) == pytest.approx(float(values[idx]), abs=1e-6)


# ---------------------------------------------------------------- OpenVDB


def test_openvdb_without_binding_says_so(tmp_path, grid):
    try:
        import openvdb  # noqa: F401
        pytest.skip("an OpenVDB binding is installed")
    except ImportError:
        pass
    try:
        import pyopenvdb  # noqa: F401
        pytest.skip("an OpenVDB binding is installed")
    except ImportError:
        pass
    values, lo, hi = grid
    with pytest.raises(ImportError) as e:
        write_openvdb(tmp_path / "g.vdb", values, lo, hi)
    _single_line(e, "openvdb", "write_mitsuba_vol")
    assert not os.listdir(tmp_path)


def test_griddata_spec(grid):
    values, lo, hi = grid
    assert GridData(values, lo, hi).spec() == GridSpec(lo, hi, (5, 4, 3))
