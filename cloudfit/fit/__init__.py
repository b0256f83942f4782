"""Fitting: recover metaballs, g, albedo (and exposure, white balance, sun, sky scale) from a render
or a photo by differentiable rendering.

Public API::

    from cloudfit.fit import fit, load_target, builtin_target, FitOptions, FitResult, FitStatus
    target = load_target("render.exr", scene="scene.toml")      # or a photo: load_target("cu.jpg")
    result = fit(target, FitOptions(solver="adam"), outdir="fit_out")
    print(result.summary())

The loop (``fit``): initial balls from the target's cloud mask (``init``), then coarse-to-fine
stages over an image pyramid (``losses``); after every stage but the last, a structure round prunes
balls the image does not need and grows balls where the cloud is under-covered; each stage runs
one solver (``torch_solvers``: Adam, L-BFGS; ``jax_solvers``: optimistix LM, Dogleg,
Gauss-Newton, BFGS through ``jax_bridge``), checkpointing every few iterations (``checkpoint``).
At the optimum, J^T J gives every free parameter an uncertainty; ``report`` writes the outputs.
JAX is imported only when an optimistix solver is used.
"""

# The names below are imported on first use (PEP 562), so that the command line can build its
# parser (and ``cloudfit --help`` answer) without loading torch.
_LAZY = {
    "fit": "cloudfit.fit.driver", "build_model": "cloudfit.fit.setup", "initial_state": "cloudfit.fit.setup",
    "structure_round": "cloudfit.fit.structure", "level_resolution": "cloudfit.fit.setup",
    "photo_camera": "cloudfit.fit.setup", "fit_render_settings": "cloudfit.fit.setup",
    "final_render_settings": "cloudfit.fit.setup",
    "FitOptions": "cloudfit.fit.options", "FitResult": "cloudfit.fit.result", "FitStatus": "cloudfit.fit.result",
    "Target": "cloudfit.fit.targets", "load_target": "cloudfit.fit.targets", "builtin_target": "cloudfit.fit.targets",
    "random_cloud_scene": "cloudfit.fit.targets", "render_scene_target": "cloudfit.fit.targets",
    "uncertainties": "cloudfit.fit.uncertainty",
}
__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'cloudfit.fit' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
