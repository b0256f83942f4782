"""cloudfit: fitting, data generation and the command line around the differentiable forward model
in ``forward`` (Nishita, Dobashi & Nakamae 1996).

Public API (imported lazily, so ``cloudfit --help`` does not load torch)::

    import cloudfit
    scene = cloudfit.Scene.from_preset("cumulus")          # or Scene.load("scene.toml")
    result = cloudfit.render(scene.with_camera(width=160, height=120))
    result.numpy()                                          # (H, W, 3) linear radiance
    cloudfit.fit(cloudfit.load_target("t.exr", scene="scene.toml"))
"""

__version__ = "0.1.0"
__all__ = ["Scene", "render", "fit", "load_target", "FitOptions", "FitResult", "FitStatus", "__version__"]

_LAZY = {"Scene": "cloudfit.api", "render": "cloudfit.api", "fit": "cloudfit.fit", "load_target": "cloudfit.fit",
         "FitOptions": "cloudfit.fit", "FitResult": "cloudfit.fit", "FitStatus": "cloudfit.fit"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'cloudfit' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
