"""What does it cost to ignore sky light in the higher scattering orders (the paper's choice)?

The built-in cumulus lit by a uniform sky only (no sun), rendered by the Monte Carlo reference with
per-order tallies: the share of the cloud's sky-lit radiance that scattered more than once is what
the renderer's first-order-only sky light misses. Also compares the renderer's first-order sky light
(26 elements) with the MC's order 1, and the renderer's first + higher orders of sky light (the
diffusion with the sky as source) with the MC's all orders. Writes docs/data/sky_light_orders.csv.
Usage: python experiments/sky_light_orders.py (1 thread; 256 spp at 32^2)
"""

from __future__ import annotations

import csv
import time

import torch

from cloudfit.presets import preset
from cloudfit.scene import build_scene, parse_scene
from forward.lights import ConstantSky, Sun
from forward.montecarlo import MonteCarloSettings, render_reference
from forward.render import RenderSettings, render


def main(spp: int = 96, size: int = 32):
    d = preset("cumulus")
    d["camera"]["width"] = d["camera"]["height"] = size
    st = build_scene(parse_scene(d))
    sky = ConstantSky(torch.ones(3))
    dark_sun = Sun(st.sun.direction, torch.zeros(3))
    t = time.perf_counter()
    mc = render_reference(st.density, st.medium, dark_sun, sky, st.camera,
                          MonteCarloSettings(samples_per_pixel=spp, max_order=3, dtype=torch.float32))
    t_mc = time.perf_counter() - t
    cloud = mc.transmittance < 0.5
    orders = [float(x[..., 0][cloud].mean()) for x in mc.per_order]  # 0 = sky through the cloud, 1, 2, >=3
    errs = [float(x[..., 0][cloud].std() / cloud.sum() ** 0.5) for x in mc.per_order]
    scattered = sum(orders[1:])
    ours = render(st.density, st.medium, dark_sun, sky, st.camera, RenderSettings(sky_elements=26), st.ray_hull())
    first = float(ours.components["sky_light"][..., 0][cloud].mean())
    rows = [dict(quantity="MC order 1 (sky, mean over cloud pixels)", value=orders[1]),
            dict(quantity="MC order 2", value=orders[2]), dict(quantity="MC orders >= 3", value=orders[3]),
            dict(quantity="share of sky-lit radiance in orders >= 2", value=(orders[2] + orders[3]) / scattered),
            dict(quantity="renderer first-order sky light (26 elements)", value=first),
            dict(quantity="renderer / MC order 1", value=first / orders[1]),
            dict(quantity="MC seconds", value=t_mc), dict(quantity="MC samples per pixel", value=spp)]
    # the renderer with sky light in the higher orders (diffusion) vs the MC's all-order sky light
    for method in ("diffusion", "reference_pattern+diffusion"):
        t = time.perf_counter()
        out = render(st.density, st.medium, dark_sun, sky, st.camera,
                     RenderSettings(sky_elements=26, multiple_scattering=method), st.ray_hull())
        dt = time.perf_counter() - t
        one = float(out.components["sky_light"][..., 0][cloud].mean())
        multi = float(out.components["sky_multiple"][..., 0][cloud].mean())
        rows += [dict(quantity=f"renderer {method}: first + higher orders of sky light", value=one + multi),
                 dict(quantity=f"renderer {method}: / MC all orders", value=(one + multi) / scattered),
                 dict(quantity=f"renderer {method}: seconds", value=dt)]
    for r in rows:
        print(f"{r['quantity']}: {r['value']:.4g}")
    print("per-order stderr of the means:", [f"{e:.2g}" for e in errs])
    with open("docs/data/sky_light_orders.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["quantity", "value"])
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    torch.set_num_threads(1)
    main(spp=256)
