"""Energy balance of the discrete-ordinates solve (``forward.ordinates``): how much power the
discrete sweep creates or loses.

At single-scattering albedo 1 every photon the sun's (delta-M scaled) beam deposits in the cloud
leaves it again, so the diffuse power leaving the grid equals the deposited power exactly. The
discrete sweep need not do so: its linear source between cell centres, with the trapezoidal optical
depth, counts the source of the cell upwind of a sharp surface (where the beam is unattenuated)
against the extinction of the cell downwind of it, and so emits more than the cell deposited where
cells are optically thick. ``energy_balance`` measures the ratio outgoing / deposited on a given
grid: 1 for exact transport; measured for the default sweep 1.000 for optically thin cells and
1.07-1.16 on the fits' grids (ms_downsample 2) of the ten acceptance clouds, 1.13-1.36 at
ms_downsample 4 (docs/multiple-scattering.md, "Energy balance of the sweep").

Method: the grid is padded with P = (its largest dimension + 1) empty cells on every side, the
orders >= 2 are solved at albedo 1, and one more sweep of the converged source (beam included) with
the identity as "harmonics" gives each direction's radiance in every cell. Every direction is swept
along its dominant axis (``forward.sweep.dominant_axes``) and its stencil reaches at most one cell
sideways per plane, so in the P + 1 planes from the unpadded grid's first plane to the first empty
plane past its last nothing reaches the padded grid's sides: that plane carries all the power
emitted in the direction (the step into it included), outgoing = sum over directions of weight x
|Omega_a| x cell face area x the plane's summed radiance. (The sweep moves radiance through empty
cells without loss: its stencils' weights sum to 1.)
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from forward.sweep import dominant_axes


def energy_balance(sigma: torch.Tensor, spacing, medium, scaled_sun_transmittance: torch.Tensor,
                   sun_direction: torch.Tensor, n: int = 4, interpolation: str = "quadratic",
                   tol: float = 1e-8) -> dict:
    """Outgoing / deposited diffuse power of the orders >= 2 at albedo 1 on one grid.

    Args:
        sigma: (nx, ny, nz) extinction (km^-1) on the solve's grid; spacing: its voxel edges (km).
        medium: for the phase function (its albedo is replaced by 1).
        scaled_sun_transmittance: (nx, ny, nz) the delta-M scaled beam exp(-tau'_sun) as the cells'
            scatterers see it (``forward.orders``' ``_scaled_sun_beam``).
        sun_direction: (3,) towards the sun. n, interpolation: of the solve.
    Returns:
        dict: ``ratio`` (outgoing / deposited; 1 = conservative), ``outgoing``, ``deposited``
        (km^2 per unit irradiance), ``max_cell_scaled_tau`` (the largest delta-M scaled optical
        depth of a cell along its longest edge), ``gmres_iterations``. Float64 throughout; memory
        and time of a solve on the padded grid, each dimension + 2 (largest + 1) cells.
    Raises:
        ValueError: nothing is deposited (no extinction where the beam reaches).
    """
    import forward.ordinates as o  # module attributes, so that an experiment may swap the sweep

    D = torch.float64
    sun = sun_direction.to(D) / sun_direction.to(D).norm()
    shape = tuple(sigma.shape)
    P = max(shape) + 1  # empty cells on every side: more than the planes from the grid's first to past its last
    pad = (P, P, P, P, P, P)
    sig = F.pad(sigma.detach().to(D), pad)
    beam = F.pad(scaled_sun_transmittance.detach().to(D), pad, value=1.0)
    h = [float(v) for v in spacing]
    one = torch.tensor(1.0, dtype=D)
    dm = o.delta_m_scaling(medium, one, n)
    sig_s = dm.factor * sig
    volume = math.prod(h)
    deposited = float((sig_s * beam).sum()) * volume
    if not deposited > 0.0:
        raise ValueError(f"energy_balance: the beam deposits no power in this grid (deposited {deposited}); "
                         "give it a cloud (positive extinction)")
    coeff, info = o.ordinates_source(sig, h, one, medium, beam, sun, n=n, tol=tol, max_iter=5000,
                                     interpolation=interpolation)
    dirs, w = o.quadrature(n, dtype=D)
    K = dirs.shape[0]
    beam_phase = o.truncated_beam_phase(dm, dirs, sun)
    source = (torch.einsum("mxyz,km->kxyz", coeff[0], o.real_spherical_harmonics(n - 1, dirs))
              + dm.albedo * beam[None] * beam_phase[:, None, None, None])
    geometry = o.SweepGeometry(sig_s, h, dirs, interpolation)
    radiance = o.sweep(geometry, torch.eye(K, dtype=D), torch.ones(K, dtype=D), source[None], None, None, None)[0]
    outgoing = 0.0
    axis = dominant_axes(h, dirs)
    for k in range(K):  # each direction's plane flux in the first empty plane past the unpadded grid
        a = int(axis[k])
        plane = radiance[k].select(a, P + shape[a] if float(dirs[k, a]) > 0 else P - 1)
        outgoing += float(plane.sum()) * abs(float(dirs[k, a])) * volume / h[a] * float(w[k])
    return dict(ratio=outgoing / deposited, outgoing=outgoing, deposited=deposited,
                max_cell_scaled_tau=float(sig_s.max()) * max(h), gmres_iterations=info.get("iterations"))
