"""Rendering and encoding one sample (``render_sample_files``: pure, returns the files as bytes) and
the version of the code that decides a sample's bytes."""

from __future__ import annotations

import contextlib
import hashlib
import json
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from cloudfit.dataset.config import DatasetConfig, parse_config
from cloudfit.dataset.sampling import sample_id, sample_scene

SAMPLE_FILES = ("image.exr", "image.png", "mask.png", "scene.toml", "labels.json")


@dataclass
class SampleFiles:
    """One rendered sample: its files as bytes (``sample.json`` not yet included), its labels, the
    code version that made it and per-stage timings (s, not stored)."""

    index: int
    files: dict[str, bytes]
    labels: dict[str, Any]
    code_sha256: str
    timings: dict[str, float]

    @property
    def id(self) -> str:
        return sample_id(self.index)


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    import torch

    prev = torch.get_num_threads()
    if prev != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if prev != n:
            torch.set_num_threads(prev)


def _json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n").encode("utf-8")


def _mask_png(mask: np.ndarray, path: Path) -> None:
    from PIL import Image

    Image.fromarray((mask.astype(np.uint8) * 255)).save(path, format="PNG")


def render_sample_files(config: DatasetConfig | dict, global_seed: int, index: int) -> SampleFiles:
    """Draw, grow, render and encode sample ``index``; returns the files as bytes. Pure: writes only
    in a private temporary directory, always renders on one torch thread (bit-exact on CPU)."""
    import tomli_w
    import torch

    from cloudfit.imageio import auto_exposure, write_exr, write_png_preview
    from cloudfit.scene import build_scene, parse_scene
    from forward.render import render

    cfg = config if isinstance(config, DatasetConfig) else parse_config(config)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    with _torch_threads(1):
        scene, labels = sample_scene(cfg, global_seed, index)
        t1 = time.perf_counter()
        timings["grow"] = t1 - t0
        sid = sample_id(index)
        header = (f"# cloudfit generate: sample {sid} of dataset seed {global_seed}, "
                  f"numpy SeedSequence([{global_seed}, {index}]); render with: cloudfit render scene.toml\n")
        toml_text = header + tomli_w.dumps(scene)
        # render exactly what is written: parse the TOML text back
        scfg = parse_scene(tomllib.loads(toml_text), file=f"sample {sid}")
        st = build_scene(scfg, device="cpu")
        t15 = time.perf_counter()
        timings["voxelise"] = t15 - t1
        hull = st.ray_hull()  # as `cloudfit render` does, so scene.toml reproduces the image exactly
        t2 = time.perf_counter()
        timings["ray_hull"] = t2 - t15
        with torch.no_grad():
            res = render(st.density, st.medium, st.sun, st.sky, st.camera, st.settings, hull)
        t3 = time.perf_counter()
        timings["render"] = t3 - t2
        rgb = res.radiance.float().numpy()
        if not np.isfinite(rgb).all():
            raise RuntimeError(f"sample {sid}: render produced non-finite values")
        alpha = res.alpha.float().numpy()
        depth = res.depth.float().numpy()
        mask = alpha > cfg.output.mask_alpha
        layers: dict[str, np.ndarray] = {}
        if cfg.output.aovs:
            layers["depth"] = depth
            layers["mask"] = mask.astype(np.float32)
            for name, comp in res.components.items():
                layers[name] = comp.float().numpy()
        ext = st.density.values.float() * float(scene["medium"]["extinction_scale"])
        dz = float(st.density.spec.spacing[2])
        tau_col = (ext.sum(dim=2) * dz).numpy()
    exposure = auto_exposure(rgb) if cfg.output.auto_exposure else cfg.output.exposure
    labels.update({
        "coverage": float(mask.mean()),
        "alpha_mean": float(alpha.mean()),
        "max_vertical_optical_depth": float(tau_col.max()),
        "png_exposure": float(exposure),
        "components": sorted(res.components),
        "ms_method_chosen": str(res.info.get("chosen", scene["render"]["multiple_scattering"])),
    })
    files: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory(prefix="cloudfit-sample-") as tmp:
        d = Path(tmp)
        write_exr(d / "image.exr", rgb, alpha, layers)
        if cfg.output.png:
            write_png_preview(d / "image.png", rgb, exposure)
            _mask_png(mask, d / "mask.png")
        for name in SAMPLE_FILES:
            if (d / name).exists():
                files[name] = (d / name).read_bytes()
    files["scene.toml"] = toml_text.encode("utf-8")
    files["labels.json"] = _json_bytes(labels)
    timings["encode"] = time.perf_counter() - t3
    return SampleFiles(int(index), files, labels, code_version()["source_sha256"], timings)


# hashed with forward/*.py and every module of this package (cloudfit/dataset/*.py)
_CODE_MODULES = ("cloudfit/__init__.py", "cloudfit/config.py", "cloudfit/errors.py",
                 "cloudfit/gridio.py", "cloudfit/imageio.py", "cloudfit/model_cli.py", "cloudfit/modelling.py",
                 "cloudfit/scene.py")
_code_cache: dict | None = None


def code_version() -> dict[str, str]:
    """Versions that decide a sample's bytes: cloudfit's version, a SHA-256 of the source files that
    render (forward/*.py, cloudfit's scene, modelling and image modules and the dataset package) and
    the library versions."""
    global _code_cache
    if _code_cache is None:
        import OpenEXR
        import PIL
        import scipy
        import torch

        import cloudfit

        root = Path(cloudfit.__file__).resolve().parent.parent
        h = hashlib.sha256()
        paths = sorted(str(p.relative_to(root)) for p in (root / "forward").glob("*.py")) + list(_CODE_MODULES)
        paths += [str(p.relative_to(root)) for p in (root / "cloudfit" / "dataset").glob("*.py")]
        for rel in sorted(paths):
            p = root / rel
            if p.is_file():
                h.update(rel.encode() + b"\0" + p.read_bytes() + b"\0")
        try:
            import skimage

            sk = skimage.__version__
        except ImportError:  # pragma: no cover
            sk = "none"
        _code_cache = {"cloudfit": cloudfit.__version__, "source_sha256": h.hexdigest(), "torch": torch.__version__,
                       "numpy": np.__version__, "scipy": scipy.__version__, "scikit-image": sk,
                       "OpenEXR": getattr(OpenEXR, "__version__", "unknown"), "pillow": PIL.__version__,
                       "python": ".".join(map(str, sys.version_info[:3]))}
    return dict(_code_cache)
