"""forward/ordinates_balance.py: the energy balance of the discrete-ordinates sweep at albedo 1.

Exact transport sends out all the power the scaled beam deposits. The sweep does so where cells are
optically thin (a check of the measurement and of the sweep's lossless transport in empty cells);
where they are optically thick it emits more than it deposits (the linear source across a sharp
surface, docs/multiple-scattering.md "Energy balance of the sweep"), and the excess shrinks as the
cells do."""

import pytest
import torch

from forward.grid import GridSpec
from forward.lights import Medium
from forward.metaballs import voxelize_metaballs
from forward.ordinates import delta_m_scaling
from forward.ordinates_balance import energy_balance
from forward.transmittance import optical_depth_towards

D = torch.float64


def _two_ball_balance(cells: int, extinction: float, n: int = 4) -> dict:
    spec = GridSpec((-0.6, -0.6, -0.6), (0.6, 0.6, 0.6), (cells, cells, cells))
    centres = torch.tensor([[0.0, 0.0, 0.0], [0.15, 0.1, 0.1]], dtype=D)
    ext = extinction * voxelize_metaballs(centres, torch.tensor([0.45, 0.3], dtype=D), torch.tensor([1.0, 0.8], dtype=D),
                                          spec)
    sun = torch.tensor([0.5, -0.3, 0.8], dtype=D)
    sun = sun / sun.norm()
    medium = Medium(torch.tensor(1.0, dtype=D), 1.0, 0.85, "henyey_greenstein", 0.0)
    beam = torch.exp(-delta_m_scaling(medium, 1.0, n).factor * optical_depth_towards(ext, spec, sun))
    return energy_balance(ext, spec.spacing, medium, beam, sun, n=n)


def test_optically_thin_cells_conserve_energy():
    r = _two_ball_balance(8, 0.1)
    assert r["max_cell_scaled_tau"] < 0.02
    assert r["deposited"] > 0
    assert r["ratio"] == pytest.approx(1.0, abs=2e-3)  # measured 1.0004


def test_optically_thick_cells_create_light_and_finer_cells_less():
    coarse = _two_ball_balance(8, 30.0)  # cells of scaled optical depth up to 3.2
    fine = _two_ball_balance(16, 30.0)  # the same cloud, cells half as thick
    assert coarse["max_cell_scaled_tau"] > 3.0
    assert coarse["ratio"] > 1.1  # measured 1.167: the sweep emits more than the beam deposited
    assert 1.0 < fine["ratio"] < 1.0 + 0.4 * (coarse["ratio"] - 1.0)  # measured 1.041


@pytest.mark.parametrize("shape", [(12, 3, 3), (5, 5, 5)])
def test_a_cloud_filling_its_grid_is_measured_whole(shape):
    """Cells with extinction on the grid's own faces (their last half-step emits past the face) and an
    elongated grid (lateral spread over 12 planes): an optically thin uniform block filling its grid
    conserves (measured 1.0006 for both; a first version, which read the last plane inside the grid
    and padded each axis by its own size, measured 0.90 for the cube and 0.83 for the long grid)."""
    spec = GridSpec((0.0, 0.0, 0.0), tuple(0.1 * s for s in shape), shape)
    ext = torch.full(shape, 0.05, dtype=D)
    sun = torch.tensor([0.3, -0.5, 0.8], dtype=D)
    sun = sun / sun.norm()
    medium = Medium(torch.tensor(1.0, dtype=D), 1.0, 0.85, "henyey_greenstein", 0.0)
    beam = torch.exp(-delta_m_scaling(medium, 1.0, 4).factor * optical_depth_towards(ext, spec, sun))
    assert energy_balance(ext, spec.spacing, medium, beam, sun, n=4)["ratio"] == pytest.approx(1.0, abs=2e-3)


def test_an_empty_grid_is_refused_not_a_nan():
    spec = GridSpec((0.0, 0.0, 0.0), (0.4, 0.4, 0.4), (4, 4, 4))
    medium = Medium(torch.tensor(1.0, dtype=D), 1.0, 0.85, "henyey_greenstein", 0.0)
    sun = torch.tensor([0.0, 0.0, 1.0], dtype=D)
    with pytest.raises(ValueError, match="deposits no power"):
        energy_balance(torch.zeros(4, 4, 4, dtype=D), spec.spacing, medium, torch.ones(4, 4, 4, dtype=D), sun)
