"""The shape annotations of the public surface (``forward.types``, jaxtyping) hold at run time.

Each public function is wrapped here, and only here, in ``jaxtyping.jaxtyped(typechecker=beartype)``
and called on small real inputs: every annotated argument and return value is checked for its dtype
kind and shape, with the dimension names (``"R 3"``, ``"nx ny nz"``, ...) bound consistently within
the call. Dataclass fields are checked against their annotations with ``beartype.door`` inside one
``jaxtyped`` context (so one name is one size across the fields). The negative cases show that a
wrong shape does raise, i.e. that these tests can fail. The package itself never checks (no import
hook, no decorator): the last test makes sure of that.
"""

from __future__ import annotations

import dataclasses
import math
import typing

import pytest
import torch
from beartype import beartype
from beartype.door import die_if_unbearable
from beartype.roar import BeartypeDoorHintViolation
from jaxtyping import TypeCheckError, jaxtyped

import cloudfit
import cloudfit.api
from forward import atmosphere, colour, diffusion, first_order, metaballs, montecarlo, phase, raymarch, sky_light
from forward.camera import PinholeCamera
from forward.grid import DensityGrid, GridSpec, sample_grid, slab_grid
from forward.lights import ConstantSky, Medium, Sun, angles_from_direction, constant_sky_radiance, direction_from_angles
from forward.transmittance import optical_depth_towards, sun_transmittance
from forward.types import RGB, Image, ImageMap, Scalar, Vector3, Volume

D = torch.float64


def checked(fn):
    """``fn`` with its annotations checked on every call (arguments and return value)."""
    return jaxtyped(typechecker=beartype)(fn)


def check_fields(obj) -> None:
    """Every dataclass field of ``obj`` against its annotation, dimension names shared across fields."""
    hints = typing.get_type_hints(type(obj), include_extras=True)
    with jaxtyped("context"):
        for f in dataclasses.fields(obj):
            die_if_unbearable(getattr(obj, f.name), hints[f.name])


def tiny_camera(width: int = 5, height: int = 4) -> PinholeCamera:
    return PinholeCamera(torch.tensor([0.0, -6.0, 0.5], dtype=D), torch.tensor([0.0, 0.0, 0.5], dtype=D),
                         torch.tensor([0.0, 0.0, 1.0], dtype=D), 30.0, width, height)


@pytest.fixture(scope="module")
def grid6():
    """A 6^3 grid over [-1, 1]^2 x [0, 1.2] km with a smooth positive density."""
    spec = GridSpec((-1.0, -1.0, 0.0), (1.0, 1.0, 1.2), (6, 6, 6))
    x = spec.voxel_centres(dtype=D)
    values = torch.exp(-(x**2).sum(-1) / 0.5)
    return DensityGrid(values, spec)


@pytest.fixture(scope="module")
def balls():
    centres = torch.tensor([[0.0, 0.0, 0.5], [0.3, 0.1, 0.6], [-0.3, 0.0, 0.45]], dtype=D)
    return centres, torch.tensor([0.4, 0.3, 0.35], dtype=D), torch.tensor([1.0, 0.8, 0.9], dtype=D)


# ---------------------------------------------------------------------------------------------- camera, grid


def test_camera():
    cam = tiny_camera()
    check_fields(cam)
    o, d = checked(PinholeCamera.generate_rays)(cam)
    assert o.shape == d.shape == (4, 5, 3)
    right, up, fwd = checked(PinholeCamera.basis)(cam)
    assert right.shape == up.shape == fwd.shape == (3,)
    assert checked(PinholeCamera.project)(cam, torch.randn(7, 3, dtype=D)).shape == (7, 2)
    assert checked(PinholeCamera.project)(cam, torch.randn(2, 3, 3, dtype=D)).shape == (2, 3, 2)


def test_grid(grid6):
    check_fields(grid6)
    spec = grid6.spec
    pts = torch.rand(10, 3, dtype=D) * 2 - 1
    assert checked(sample_grid)(grid6.values, spec, pts).shape == (10,)
    assert checked(sample_grid)(torch.stack([grid6.values] * 2), spec, pts.reshape(5, 2, 3)).shape == (5, 2, 2)
    assert checked(GridSpec.voxel_centres)(spec, dtype=D).shape == (6, 6, 6, 3)
    assert checked(GridSpec.axis_centres)(spec, 2, dtype=D).shape == (6,)
    assert checked(GridSpec.to_normalized)(spec, pts).shape == (10, 3)
    check_fields(checked(slab_grid)(nz=4, half=0.5))


# ---------------------------------------------------------------------------------------------- optics, lights


def test_phase_functions():
    mu = torch.linspace(-1, 1, 50, dtype=D)
    g = torch.tensor(0.8, dtype=D, requires_grad=True)
    p = checked(phase.phase_function)(mu, g, "cornette_shanks", 0.05)
    assert p.shape == (50,)
    p.sum().backward()  # a 0-d tensor g is the documented way to get a gradient
    assert g.grad is not None
    grid_mu = mu.reshape(5, 10)
    assert checked(phase.henyey_greenstein)(grid_mu, torch.linspace(0.1, 0.9, 10, dtype=D)).shape == (5, 10)
    assert checked(phase.cornette_shanks)(grid_mu, 0.85).shape == (5, 10)
    assert checked(phase.rayleigh)(grid_mu).shape == checked(phase.isotropic)(grid_mu).shape == (5, 10)
    assert checked(phase.mean_cosine)("cornette_shanks", torch.tensor(0.85, dtype=D), 0.05).shape == ()
    assert isinstance(checked(phase.cornette_shanks_mean_cosine)(0.5), float)
    assert checked(phase.sample_henyey_greenstein)(torch.rand(3, 4, dtype=D), 0.7).shape == (3, 4)


def test_lights_and_medium():
    d = checked(direction_from_angles)(30.0, 45.0)
    assert d.shape == (3,)
    assert checked(direction_from_angles)(torch.tensor([10.0, 20.0, 30.0]), torch.tensor([0.0, 90.0, 180.0])).shape == (3, 3)
    el, az = checked(angles_from_direction)(d)
    assert el == pytest.approx(30.0) and az == pytest.approx(45.0)
    check_fields(Sun(d, torch.ones(3)))
    sky = ConstantSky(torch.tensor([0.1, 0.2, 0.3]), torch.tensor([0.05, 0.05, 0.05]))
    check_fields(sky)
    assert checked(constant_sky_radiance)(sky, torch.randn(4, 2, 3)).shape == (4, 2, 3)
    # the medium's scalars: numbers or 0-d tensors (with requires_grad for gradients)
    check_fields(Medium(30.0))
    check_fields(Medium(torch.tensor(30.0, requires_grad=True), torch.tensor(0.9), torch.tensor(0.8, requires_grad=True),
                        "henyey_greenstein", torch.tensor(0.0)))


# ---------------------------------------------------------------------------------------------- metaballs, transmittance


def test_metaballs(balls):
    c, r, dens = balls
    pts = torch.rand(4, 5, 3, dtype=D)
    assert checked(metaballs.metaball_density)(pts, c, r, dens).shape == (4, 5)
    assert checked(metaballs.wyvill_kernel)(torch.rand(7, dtype=D)).shape == (7,)
    spec = checked(metaballs.grid_spec_for_metaballs)(c, r, resolution=6, margin_voxels=1.0)
    vox = checked(metaballs.voxelize_metaballs)(c, r, dens, spec)
    assert vox.shape == spec.shape
    o = torch.tensor([[0.0, -3.0, 0.5], [0.1, -3.0, 0.55], [2.0, -3.0, 5.0], [0.0, -3.0, 0.6]], dtype=D)
    dirs = torch.tensor([0.0, 1.0, 0.0], dtype=D).expand(4, 3)
    t_in, t_out, hit = checked(metaballs.ray_ball_intervals)(o, dirs, c, r)
    assert t_in.shape == hit.shape == (4, 3) and hit.dtype == torch.bool
    near, far = checked(metaballs.ray_metaball_hull)(o, dirs, c, r)
    assert near.shape == far.shape == (4,)
    tau = checked(metaballs.metaball_optical_depth)(o, dirs, c, r, dens, 0.0, far)
    assert tau.shape == (4,) and float(tau[0]) > 0
    lo, hi = checked(metaballs.metaball_bounds)(c, r)
    assert len(lo) == len(hi) == 3


@pytest.mark.parametrize("direction", [(0.0, 0.0, 1.0), (0.3, 0.2, 0.9), (1.0, 1.0, 1.0), (-0.5, 0.1, -0.2)])
def test_transmittance_sweep(grid6, direction):
    ext = 3.0 * grid6.values
    tau = checked(optical_depth_towards)(ext, grid6.spec, torch.tensor(direction, dtype=D))
    assert tau.shape == (6, 6, 6)
    assert checked(optical_depth_towards)(ext, grid6.spec, direction).shape == (6, 6, 6)  # a tuple works too
    t = checked(sun_transmittance)(ext, grid6.spec, torch.tensor(direction, dtype=D))
    assert bool(((t > 0) & (t <= 1)).all())


# ---------------------------------------------------------------------------------------------- ray march, first order


def test_raymarch_and_first_order(grid6):
    spec = grid6.spec
    ext = 4.0 * grid6.values
    o, d = tiny_camera().generate_rays()
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    t_near, t_far = checked(raymarch.ray_box_interval)(o, d, spec)
    assert t_near.shape == (20,)
    samples = checked(raymarch.ray_samples)(o, d, t_near, t_far, 0.1)
    check_fields(samples)
    S = samples.ray_index.shape[0]
    assert S > 0
    sigma = sample_grid(ext, spec, samples.points)
    dtau = sigma * samples.length
    before, total = checked(raymarch.optical_depth_before)(samples, dtau)
    assert before.shape == (S,) and total.shape == (20,)
    rad, trans, w = checked(raymarch.composite)(samples, dtau, torch.ones(S, 2, dtype=D))
    assert rad.shape == (20, 2) and trans.shape == (20,) and w.shape == (S,)

    sun = torch.tensor([0.3, 0.2, 0.9], dtype=D)
    sun = sun / sun.norm()
    tau_grid = optical_depth_towards(ext, spec, sun)
    starts = torch.rand(8, 3, dtype=D) - 0.5
    assert checked(first_order.line_integral)(ext, spec, starts, sun, torch.full((8,), 0.5, dtype=D)).shape == (8,)
    assert checked(first_order.sun_optical_depth)(starts, ext, tau_grid, spec, sun, 0.3).shape == (8,)
    assert checked(first_order.neighbourhood_range)(ext).shape == (6, 6, 6)
    x = torch.linspace(-1, 1, 5, dtype=D)
    assert checked(first_order.one_minus_exp_over)(x).shape == (5,)
    assert checked(first_order.segment_sun_factor)(x.abs(), x.abs(), 2 * x.abs()).shape == (5,)
    dt2, factor, info = checked(first_order.exact_single_scattering)(samples, o, d, ext, tau_grid, spec, sun, sigma)
    assert dt2.shape == factor.shape == (S,) and isinstance(info, dict)


# ---------------------------------------------------------------------------------------------- sky light, diffusion


def test_sky_light(grid6):
    el = checked(sky_light.sky_elements)(6, sun_direction=torch.tensor([0.0, 0.6, 0.8]), solid_angle_resolution=8)
    check_fields(el)
    assert el.count == 7
    dirs, w = checked(sky_light.cube_map_quadrature)(3)
    assert dirs.shape == (54, 3) and w.shape == (54,)
    assert checked(sky_light.SkyElements.assign)(el, dirs).shape == (54,)
    theta, phi, omega = checked(sky_light.cap_quadrature)(20.0, 3, 4)
    assert theta.shape == omega.shape == (3,) and phi.shape == (4,)
    sky = ConstantSky(torch.tensor([0.1, 0.2, 0.3]))
    view = torch.nn.functional.normalize(torch.randn(2, 2, 3), dim=-1)
    I = checked(sky_light.element_intensities)(view, sky, el, g=torch.tensor(0.85), quadrature_size=4, cap_size=(3, 4),
                                               sun_cap_size=(3, 4))
    assert I.shape == (2, 2, 7, 3)
    ext = (3.0 * grid6.values).float()
    t = checked(sky_light.element_transmittances)(ext, grid6.spec, el)
    assert t.shape == (7, 6, 6, 6)
    assert checked(sky_light.sky_first_order_source)(t, I[0, 0], 0.99).shape == (6, 6, 6, 3)
    t2, I2 = checked(sky_light.sky_light_terms)(ext, grid6.spec, Medium(3.0), sky, view.reshape(4, 3), 6)
    assert t2.shape == (6, 6, 6, 6) and I2.shape == (4, 6, 3)


def test_diffusion(grid6):
    ext = 20.0 * grid6.values
    T = sun_transmittance(ext, grid6.spec, torch.tensor([0.0, 0.0, 1.0], dtype=D))
    src, info = checked(diffusion.diffusion_source)(ext, T, grid6.spec.spacing, 0.99, 0.8, max_iter=50)
    assert src.shape == (4, 6, 6, 6) and "cg_iterations" in info
    two, _ = checked(diffusion.diffusion_source)(ext, torch.stack([T, T]), grid6.spec.spacing, torch.tensor(0.99, dtype=D),
                                                 torch.tensor(0.8, dtype=D), max_iter=50)
    assert two.shape == (2, 4, 6, 6, 6)
    J = checked(diffusion.evaluate_directional)(src.movedim(0, -1).reshape(-1, 4), torch.tensor([0.0, 0.0, -1.0], dtype=D))
    assert J.shape == (216,)


# ---------------------------------------------------------------------------------------------- colour, atmosphere


def test_colour():
    lam = torch.linspace(400.0, 700.0, 7, dtype=D)
    assert checked(colour.cie_cmf)(lam).shape == (7, 3)
    assert checked(colour.cie_cmf_wyman)([500.0, 550.0]).shape == (2, 3)
    assert checked(colour.solar_irradiance_toa)(lam).shape == (7,)
    spectrum = torch.rand(2, 3, 7, dtype=D)
    rgb = checked(colour.spectrum_to_rgb)(spectrum, lam)
    assert rgb.shape == (2, 3, 3)
    assert checked(colour.chromaticity_xy)(rgb).shape == (2, 3, 2)
    assert checked(colour.desaturate_to_gamut)(rgb - 0.5).shape == (2, 3, 3)
    assert checked(colour.solar_band_rgb_weights)(4, D).shape == (4, 3)
    assert checked(colour.band_edges)(4).shape == (5,)
    assert checked(colour.sun_rgb_toa)(D).shape == (3,)
    assert checked(colour.interp1d)(lam, lam, torch.rand(7, 2, dtype=D)).shape == (7, 2)


@pytest.fixture(scope="module")
def small_atmosphere():
    """Tiny tables and sample counts: shapes, not accuracy."""
    return atmosphere.Atmosphere(num_wavelengths=4, transmittance_lut_size=(8, 16), transmittance_steps=16,
                                 ms_lut_size=(4, 6), ms_directions=8, ms_samples=4, irradiance_lut_size=6,
                                 irradiance_quadrature=(2, 4), irradiance_samples=4, view_samples=6)


def test_atmosphere(small_atmosphere):
    atm = small_atmosphere
    sun = direction_from_angles(20.0, 30.0).to(D)
    assert checked(atmosphere.Atmosphere.wavelengths)(atm, D).shape == (4,)
    assert checked(atmosphere.Atmosphere.densities)(atm, torch.rand(3, 2, dtype=D)).shape == (3, 2, 3)
    assert checked(atmosphere.Atmosphere.sun_irradiance_at)(atm, 1.0, sun).shape == (3,)
    assert checked(atmosphere.Atmosphere.sun_irradiance_at)(atm, 1.0, sun, spectral=True).shape == (4,)
    dirs = torch.nn.functional.normalize(torch.randn(5, 3, dtype=D), dim=-1)
    assert checked(atmosphere.Atmosphere.transmittance_to_space)(atm, torch.rand(5, dtype=D), dirs).shape == (5, 4)
    assert checked(atmosphere.Atmosphere.column_densities)(atm, 0.5, torch.rand(5, dtype=D), 16).shape == (5, 3)
    assert checked(atmosphere.Atmosphere.sky_radiance)(atm, dirs, sun).shape == (5, 3)
    t, ins = checked(atmosphere.Atmosphere.aerial_perspective)(atm, 0.5, dirs, torch.full((5,), 2.0, dtype=D), sun,
                                                               samples=4)
    assert t.shape == ins.shape == (5, 3)
    sky = atmosphere.AtmosphereSky(sun, altitude_km=1.0, atmosphere=atm, lut_size=(4, 4))
    assert checked(atmosphere.AtmosphereSky.radiance)(sky, dirs.reshape(5, 1, 3)).shape == (5, 1, 3)
    assert checked(atmosphere.AtmosphereSky.sun_irradiance)(sky).shape == (3,)
    check_fields(checked(atmosphere.AtmosphereSky.sun)(sky))
    t, ins = checked(atmosphere.AtmosphereSky.aerial_perspective)(sky, torch.tensor([0.0, 0.0, 1.0], dtype=D), dirs, 2.0,
                                                                  samples=4)
    assert t.shape == ins.shape == (5, 3)


# ---------------------------------------------------------------------------------------------- Monte Carlo


def test_montecarlo(grid6):
    gen = torch.Generator().manual_seed(0)
    assert checked(montecarlo.sample_rayleigh)(torch.rand(3, 2, dtype=D)).shape == (3, 2)
    mu = checked(montecarlo.sample_phase_cosine)(6, 0.85, "cornette_shanks", 0.05, gen)
    assert mu.shape == (6,)
    d = torch.nn.functional.normalize(torch.randn(6, 3, dtype=D), dim=-1)
    assert checked(montecarlo.scatter_directions)(d, mu, torch.rand(6, dtype=D)).shape == (6, 3)
    med = Medium(3.0, 0.9, 0.7, "henyey_greenstein", 0.0)
    o = torch.tensor([[0.0, -3.0, 0.5], [0.2, -3.0, 0.6]], dtype=D)
    dirs = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]], dtype=D)
    assert checked(montecarlo.grid_optical_depth)(grid6, med, o, dirs, n_steps=100).shape == (2,)
    settings = montecarlo.MonteCarloSettings(samples_per_pixel=4, max_order=2)
    res = checked(montecarlo.render_reference)(grid6, med, Sun(direction_from_angles(40.0, 10.0).to(D), torch.ones(3, dtype=D)),
                                               ConstantSky(torch.full((3,), 0.1, dtype=D)), tiny_camera(3, 2), settings)
    check_fields(res)
    assert res.radiance.shape == (2, 3, 3) and res.per_order.shape == (3, 2, 3, 3)


# ---------------------------------------------------------------------------------------------- cloudfit.render


@pytest.fixture(scope="module")
def tiny_scene():
    d = cloudfit.Scene.from_preset("cumulus").to_dict()
    d["density"]["resolution"] = 16
    return cloudfit.Scene.from_dict(d).with_camera(width=8, height=6).with_render(first_order="midpoint")


def test_cloudfit_render(tiny_scene):
    render = checked(cloudfit.api.render)
    g = torch.tensor(0.8, dtype=D, requires_grad=True)
    res = render(tiny_scene, dtype=D, g=g, albedo=0.95)
    with jaxtyped("context"):  # forward.render.RenderResult has no annotations of its own (yet)
        die_if_unbearable(res.radiance, Image)
        die_if_unbearable(res.transmittance, ImageMap)
        die_if_unbearable(res.depth, ImageMap)
        die_if_unbearable(res.alpha, ImageMap)
        for v in res.components.values():
            die_if_unbearable(v, Image)
    assert res.radiance.shape == (6, 8, 3)
    res.radiance.mean().backward()
    assert g.grad is not None and math.isfinite(float(g.grad))
    st = checked(cloudfit.api.Scene.tensors)(tiny_scene, dtype=D)
    for obj in (st.density, st.medium, st.sun, st.camera):
        check_fields(obj)
    die_if_unbearable(st.medium.g, Scalar)
    density = st.density.values.clone().requires_grad_(True)
    res = render(tiny_scene, dtype=D, density=density)
    res.radiance.sum().backward()
    assert density.grad is not None and density.grad.shape == density.shape


# ---------------------------------------------------------------------------------------------- failures


def test_wrong_shapes_raise(grid6, balls, tiny_scene):
    cam = tiny_camera()
    with pytest.raises(TypeCheckError):  # points must end in 3
        checked(PinholeCamera.project)(cam, torch.randn(5, 2, dtype=D))
    with pytest.raises(TypeCheckError):  # a 2-D grid is no volume
        checked(optical_depth_towards)(grid6.values[:, :, 0], grid6.spec, (0.0, 0.0, 1.0))
    c, r, dens = balls
    with pytest.raises(TypeCheckError):  # B is 3 for the centres, 2 for the radii: one name, one size
        checked(metaballs.metaball_density)(torch.rand(4, 3, dtype=D), c, r[:2], dens)
    with pytest.raises(TypeCheckError):  # origins and directions of one batch of rays share R
        checked(raymarch.ray_box_interval)(torch.zeros(4, 3, dtype=D), torch.ones(5, 3, dtype=D), grid6.spec)
    with pytest.raises(TypeCheckError):  # Float: an integer tensor is not a cosine
        checked(phase.phase_function)(torch.arange(3), 0.85)
    with pytest.raises(TypeCheckError):  # g broadcasts against cos_theta, (4,) does not against (5,)
        checked(phase.henyey_greenstein)(torch.zeros(5, dtype=D), torch.zeros(4, dtype=D))
    with pytest.raises(TypeCheckError):  # the medium's g is a scalar: a (1,) tensor is refused
        checked(cloudfit.api.render)(tiny_scene, g=torch.tensor([0.8]))
    with pytest.raises(BeartypeDoorHintViolation):  # a field of the wrong shape
        check_fields(Medium(30.0, g=torch.tensor([0.8, 0.9])))
    with pytest.raises(BeartypeDoorHintViolation):
        check_fields(Sun(torch.zeros(2), torch.ones(3)))

    @jaxtyped(typechecker=beartype)
    def wrong_return(x: Vector3) -> RGB:  # the return value is checked too
        return x[:2]

    with pytest.raises(TypeCheckError):
        wrong_return(torch.zeros(3))
    with pytest.raises(TypeCheckError):
        checked(sample_grid)(grid6.values, grid6.spec, torch.zeros(4, 2, dtype=D))
    die_if_unbearable(grid6.values, Volume)


def test_the_package_does_not_check_at_run_time(balls):
    """No decorator or import hook in the package: the plain functions take wrong shapes silently (or
    fail in their own way), so the annotations cost nothing in production."""
    assert not hasattr(phase.phase_function, "__wrapped__")
    assert not hasattr(optical_depth_towards, "__wrapped__")
    assert not hasattr(cloudfit.api.render, "__wrapped__")
    phase.henyey_greenstein(torch.zeros(3, dtype=D), torch.zeros(3, 1, dtype=D))  # broadcasts up, unchecked
    c, r, dens = balls
    with pytest.raises(ValueError, match="must have shape"):  # the function's own check, not a TypeCheckError
        metaballs.metaball_density(torch.rand(4, 3, dtype=D), c, r[:2], dens)
