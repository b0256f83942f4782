"""Differentiable forward model of Nishita, Dobashi & Nakamae (1996) cloud rendering, in torch only.

Units, stated once and kept everywhere in this package:

* world lengths are **kilometres** (km);
* extinction and scattering coefficients are **per kilometre** (km^-1), so that
  ``extinction_scale * density`` times a length in km is an optical depth;
* radiance is in arbitrary linear units per steradian, irradiance in the same units times sr, so a
  sun of irradiance ``E`` seen by a white Lambertian plane at normal incidence gives radiance
  ``E / pi``; phase functions are normalised to integrate to 1 over the sphere (units sr^-1).

Conventions: right-handed world, ``+z`` is up; the sun direction is the unit vector from the scene
**towards** the sun (light travels along its negative); image pixel (0, 0) is the top-left and image
``y`` grows downward. Density grids are indexed ``[ix, iy, iz]`` along world ``x, y, z``.

The data path reads like the physics:
metaballs -> density grid -> optical properties -> lighting -> scattering orders -> ray-marched image.
"""

from forward.grid import DensityGrid, GridSpec, sample_grid
from forward.metaballs import (
    grid_spec_for_metaballs,
    metaball_density,
    metaball_optical_depth,
    voxelize_metaballs,
    wyvill_kernel,
)
from forward.phase import (
    cornette_shanks,
    cornette_shanks_mean_cosine,
    henyey_greenstein,
    phase_function,
    rayleigh,
)

__all__ = [
    "DensityGrid",
    "GridSpec",
    "sample_grid",
    "grid_spec_for_metaballs",
    "metaball_density",
    "metaball_optical_depth",
    "voxelize_metaballs",
    "wyvill_kernel",
    "cornette_shanks",
    "cornette_shanks_mean_cosine",
    "henyey_greenstein",
    "phase_function",
    "rayleigh",
]
