"""Fit targets: EXR/PNG renders with a known camera (a scene file), or photos (JPEG/PNG, sRGB with
unknown exposure), plus the automatic cloud / sky mask and its override by a mask file.

Masks (H, W):

* ``cloud``: pixels that see cloud. Renders with alpha (an EXR written by ``cloudfit render``):
  alpha > 0.02. Renders without alpha: the colour distance from the sky colour (the median of the
  image border) > 10 % of the sky's brightness. Photos: the normalised blue-red difference
  ``(B - R) / (B + R)`` of the linear image is low for white/grey cloud and high for blue sky; the
  threshold is Otsu's on that map (clamped to [0.05, 0.45]); small blobs (< 0.1 % of the image)
  are dropped and holes filled.
* ``ignore``: photo pixels that are neither cloud nor sky (ground, horizon, objects): dark pixels
  (luminance < 25 % of the sky's median) that are not blue, grown from the lower image border; they
  get zero weight in the loss.
* A mask file (PNG/JPEG, any size, resized with nearest neighbour) overrides both: grey level
  >= 192 cloud, <= 63 sky, in between ignore.

Photos are area-downsampled so that the longer edge is ``max_size`` pixels (default 128);
their sky is a fixed background image: the photo itself on sky pixels and, behind the cloud, a
quadratic polynomial in the pixel coordinates fitted per channel to the sky pixels (linear).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from cloudfit.errors import CloudfitInputError
from cloudfit.fit.photo_mask import clean_mask, photo_masks  # noqa: F401  (photo_masks: re-exported)
from forward.colour import luminance

if TYPE_CHECKING:
    from cloudfit.scene import SceneConfig

IMAGE_SUFFIXES = (".exr", ".png", ".jpg", ".jpeg")

# the default camera for photos (stated in docs/fitting.md)
PHOTO_CAMERA = dict(position=[0.0, 0.0, 0.0], distance_km=5.0, pitch_deg=20.0, fov_deg=45.0)


@dataclass
class Target:
    """A target image and what is known about it."""

    image: np.ndarray  # (H, W, 3) linear float64
    cloud: np.ndarray  # (H, W) bool
    weight: np.ndarray  # (H, W) float loss weight (0 = ignored)
    kind: str  # "render" (known camera and sun) or "photo"
    path: str
    scene_cfg: SceneConfig | None = None  # camera, sun, sky, render settings
    alpha: np.ndarray | None = None
    background: np.ndarray | None = None  # (H, W, 3) fixed sky behind the cloud ("image" background)
    exposure_known: bool = True
    truth: dict | None = None  # ground truth of synthetic targets (never used by the fit, only reported)
    info: dict = field(default_factory=dict)

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def cloud_fraction(self) -> float:
        return float(self.cloud.mean())

    @property
    def has_cloud(self) -> bool:
        return int(self.cloud.sum()) >= max(4, int(1e-3 * self.cloud.size))


def _area_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) box-filter weights: output pixel j averages the input over [j, j + 1) x n_in / n_out,
    the input pixels weighted by their overlap with it (each row sums to 1)."""
    edges = np.arange(n_out + 1, dtype=np.float64) * (n_in / n_out)
    i = np.arange(n_in, dtype=np.float64)[None, :]
    w = np.clip(np.minimum(edges[1:, None], i + 1.0) - np.maximum(edges[:-1, None], i), 0.0, None)
    return w / w.sum(1, keepdims=True)


def area_downsample(img: np.ndarray, max_size: int) -> tuple[np.ndarray, float]:
    """Box-filter (area-average) an image (H, W, ...) down so its longer edge is ``max_size`` pixels
    (the shorter edge rounded to the nearest pixel, at least 1); smaller images are returned as they
    are. Fractional factors average each output pixel over its exact footprint, so a 400 px photo
    can be fitted at 256 px (an integer factor would give 200). Returns (image, factor = H / H_out)."""
    H, W = img.shape[:2]
    if max(H, W) <= max_size:
        return img, 1.0
    scale = max_size / max(H, W)
    H2, W2 = max(1, round(H * scale)), max(1, round(W * scale))
    if H % H2 == 0 and W % W2 == 0 and H // H2 == W // W2:  # an integer factor: plain block means
        f = H // H2
        x = img.reshape(H2, f, W2, f, *img.shape[2:]).mean(axis=(1, 3))
        return x, float(f)
    x = np.einsum("ih,hw...->iw...", _area_weights(H, H2), img)
    x = np.einsum("jw,iw...->ij...", _area_weights(W, W2), x)
    return x, H / H2


def render_mask_from_image(img: np.ndarray) -> tuple[np.ndarray, dict]:
    """Cloud mask of a render without alpha: colour distance from the border's median (the sky)."""
    border = np.concatenate([img[0], img[-1], img[:, 0], img[:, -1]], 0)
    sky = np.median(border, 0)
    dist = np.linalg.norm(img - sky, axis=-1) / max(float(np.linalg.norm(sky)), 1e-6)
    return clean_mask(dist > 0.1), dict(method="distance from border sky colour > 10 %", sky=sky.tolist())


def read_mask_file(path: str | Path, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(cloud, ignore) from a grey mask image: >= 192 cloud, <= 63 sky, otherwise ignore."""
    from PIL import Image

    p = Path(path)
    if not p.is_file():
        raise CloudfitInputError("mask file not found", file=str(p), fix="give a PNG: white = cloud, black = sky")
    try:
        from PIL import ImageOps

        im: Image.Image  # an ImageFile until exif_transpose
        with Image.open(p) as im:
            im = ImageOps.exif_transpose(im)
            size = im.size
            if im.mode in ("I;16", "I;16L", "I;16B", "I;16N", "I"):  # 16-bit grey: convert("L") would clip
                m = Image.fromarray(np.clip(np.asarray(im, dtype=np.float64) / 257.0 + 0.5, 0, 255).astype(np.uint8))
            else:
                m = im.convert("L")
            if size != (shape[1], shape[0]):
                # the same picture at another resolution (same aspect) is resampled; anything else is
                # a mask of another image
                if abs(size[0] * shape[0] - size[1] * shape[1]) > 0.02 * size[0] * shape[0]:
                    raise CloudfitInputError("mask has another shape than the target", file=str(p),
                                             expected=f"{shape[1]}x{shape[0]} (or the same aspect ratio)",
                                             got=f"{size[0]}x{size[1]}", fix="make the mask from this target")
                m = m.resize((shape[1], shape[0]), Image.Resampling.NEAREST)
            a = np.asarray(m)
    except CloudfitInputError:
        raise
    except Exception as exc:
        raise CloudfitInputError(f"not a readable mask image ({exc})", file=str(p)) from None
    return a >= 192, (a > 63) & (a < 192)


def sky_background(img: np.ndarray, sky: np.ndarray) -> np.ndarray:
    """The photo's own sky: the photo itself on sky pixels; elsewhere (behind the cloud, ignored
    pixels) a quadratic polynomial in the pixel coordinates fitted per channel to the sky pixels."""
    H, W = sky.shape
    yy, xx = np.mgrid[0:H, 0:W]
    x, y = (xx + 0.5) / W - 0.5, (yy + 0.5) / H - 0.5
    basis = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], -1)
    if sky.sum() < 12:
        med = np.median(img.reshape(-1, 3), 0) if sky.sum() == 0 else np.median(img[sky], 0)
        return np.broadcast_to(med, img.shape).copy()
    A = basis[sky]
    out = np.empty_like(img)
    for c in range(3):
        coef, *_ = np.linalg.lstsq(A, img[..., c][sky], rcond=None)
        out[..., c] = basis @ coef
    out = np.where(sky[..., None], img, out)
    return np.clip(out, 1e-6, None)


def load_target(path: str | Path, scene: str | Path | SceneConfig | None = None, mask: str | Path | None = None,
                max_size: int = 128, kind: str = "auto") -> Target:
    """Load a target image.

    Args:
        path: .exr (linear; RGB(A)), .png or .jpg/.jpeg (sRGB-decoded to linear).
        scene: scene TOML (or a SceneConfig) giving camera, sun, sky and render settings of a render
            target (its metaballs are ignored). Without it a PNG/JPEG is treated as a photo and an EXR
            is refused (unless ``kind = "photo"``).
        mask: optional mask image overriding the automatic cloud/sky mask.
        max_size: photos larger than this are area-downsampled to this many pixels on the longer edge.
        kind: "auto" (render if a scene is given, else photo), "render" or "photo".
    """
    from cloudfit.imageio import read_exr, read_image_linear
    from cloudfit.scene import SceneConfig, load_scene

    p = Path(path)
    if p.suffix.lower() not in IMAGE_SUFFIXES:
        raise CloudfitInputError("unsupported target image type", file=str(p), expected=" ".join(IMAGE_SUFFIXES),
                                 got=p.suffix or "(none)")
    if not p.is_file():
        raise CloudfitInputError("target image not found", file=str(p), fix="check the path")
    alpha = None
    if p.suffix.lower() == ".exr":
        layers = read_exr(p)
        img = layers["RGB"].astype(np.float64)
        alpha = layers.get("A")
        if alpha is not None:
            alpha = alpha.astype(np.float64)
            if not np.isfinite(alpha).all():
                raise CloudfitInputError("target image has NaN or infinite alpha pixels", file=str(p), key="A",
                                         fix="write finite alpha (or none) into the EXR")
    else:
        img = read_image_linear(p, None if scene is not None or kind == "render" else max_size).astype(np.float64)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 4 or img.shape[1] < 4:
        raise CloudfitInputError("target must be an RGB image of at least 4x4 pixels", file=str(p), got=img.shape)
    if not np.isfinite(img).all():
        raise CloudfitInputError("target image has NaN or infinite pixels", file=str(p))
    img = np.clip(img, 0.0, None)
    cfg = None
    if scene is not None:
        cfg = scene if isinstance(scene, SceneConfig) else load_scene(scene)
    if kind == "auto":
        if cfg is None and p.suffix.lower() == ".exr":  # an HDR render is almost never a photo
            raise CloudfitInputError("an EXR target needs the scene it was rendered with", file=str(p), key="--scene",
                                     expected="--scene SCENE.toml (camera, sun, sky)", got=None,
                                     fix="give --scene, or --kind photo to fit the EXR as a photo with a default camera")
        kind = "render" if cfg is not None else "photo"
    if kind not in ("render", "photo"):
        raise CloudfitInputError("unknown target kind", key="--kind", expected="auto, render or photo", got=kind)
    source_size = [int(img.shape[1]), int(img.shape[0])]
    if p.suffix.lower() != ".exr":  # a large JPEG was decoded reduced: report the file's own size
        from PIL import Image

        with Image.open(p) as im:
            source_size = [int(im.size[0]), int(im.size[1])]
    info: dict = dict(source_size=source_size)
    if kind == "render":
        if cfg is None:
            raise CloudfitInputError("a render target needs its scene", key="--scene",
                                     expected="the scene TOML it was rendered from (camera, sun, sky, render)", got=None)
        exposure_known = p.suffix.lower() == ".exr"
        if (img.shape[1], img.shape[0]) != (cfg.camera.width, cfg.camera.height):
            raise CloudfitInputError("target size differs from the scene camera", file=str(p),
                                     expected=f"{cfg.camera.width}x{cfg.camera.height}",
                                     got=f"{img.shape[1]}x{img.shape[0]}", fix="render the target with this scene")
        if alpha is not None:
            cloud = clean_mask(alpha > 0.02)
            info["mask"] = dict(method="EXR alpha > 0.02")
        else:
            cloud, minfo = render_mask_from_image(img)
            info["mask"] = minfo
        ignore = np.zeros_like(cloud)
        background = None
    else:
        img, factor = area_downsample(img, max_size)
        if alpha is not None:
            alpha = area_downsample(alpha, max_size)[0]
        info["downsample"] = factor
        cloud, ignore, minfo = photo_masks(img)
        info["mask"] = minfo
        exposure_known = False
    if mask is not None:
        cloud, ignore = read_mask_file(mask, img.shape[:2])
        info["mask"] = dict(method=f"mask file {mask}")
    if kind == "photo":
        check_photo_content(img, cloud, ignore, str(p), mask_given=mask is not None)
        sky = ~cloud & ~ignore
        background = sky_background(img, sky)
        info["sky_fraction"] = float(sky.mean())
    weight = (~ignore).astype(np.float64)
    return Target(img, cloud, weight, kind, str(p), cfg, alpha, background, exposure_known, None, info)


def check_photo_content(img: np.ndarray, cloud: np.ndarray, ignore: np.ndarray, path: str, mask_given: bool,
                        min_sky_fraction: float = 0.02) -> None:
    """Refuse, in one line, a photo with nothing to fit: blank (all black, or every pixel the same
    value: no cloud can be told from sky) or, with the automatic mask, no sky (the fit needs sky
    pixels around the cloud for its background and exposure; an orange sunset sky made 99.4 % of a
    frame 'cloud')."""
    lum = luminance(img)
    if (float(lum.max()) <= 1e-6
            or float(np.percentile(lum, 99.5) - np.percentile(lum, 0.5)) <= 1e-3 * max(float(lum.max()), 1e-12)):
        raise CloudfitInputError("the photo is blank (all pixels black or the same value): there is no cloud to fit",
                                 file=path, expected="a photo with a cloud against sky",
                                 got=f"luminance {float(lum.min()):.3g}-{float(lum.max()):.3g}")
    if not mask_given:
        sky = ~cloud & ~ignore
        frac = float(sky.mean())
        if frac < min_sky_fraction:
            raise CloudfitInputError("no sky found in the photo", file=path, key="--mask",
                                     expected=f"at least {min_sky_fraction:.0%} sky pixels",
                                     got=f"{frac:.1%} sky, {float(cloud.mean()):.1%} cloud (automatic mask)",
                                     fix="give --mask MASK.png (white = cloud, black = sky, grey = ignore)")


# ---------------------------------------------------------------------------------------------
# Synthetic targets: random clouds of metaballs rendered with a known camera and sun
# ---------------------------------------------------------------------------------------------

def random_cloud_scene(seed: int, n_balls: int | None = None, size: int = 128, resolution: int = 64,
                       multiple_scattering: str = "none") -> dict:
    """A scene dictionary with a random cumulus-like cloud of 5-20 metaballs (unless ``n_balls``),
    a random g in [0.6, 0.9], albedo in [0.9, 0.999], sun elevation 20-60 deg at any azimuth (so
    back-, side- and front-lit clouds all occur), a dim constant sky (0.01, 0.015, 0.03): with
    single scattering only a cloud is dim, and a sky as bright as a real one would hide its shading,
    seen by the cumulus preset's camera (6 km away, 30 deg field of view)."""
    rng = np.random.default_rng(seed)
    n = int(n_balls if n_balls is not None else rng.integers(5, 21))
    balls: list[dict[str, Any]] = [
        dict(centre=[0.0, 0.0, 1.5], radius=float(rng.uniform(0.4, 0.55)), density=float(rng.uniform(0.7, 1.0)))]
    while len(balls) < n:
        parent = balls[int(rng.integers(len(balls)))]
        r = float(rng.uniform(0.18, 0.42)) * (parent["radius"] / 0.5) ** 0.3
        theta = rng.uniform(0, 2 * np.pi)
        elev = rng.uniform(-0.15, 1.2)
        dist = parent["radius"] * rng.uniform(0.55, 0.95)
        c = np.array(parent["centre"]) + dist * np.array(
            [np.cos(theta) * np.cos(elev), 0.6 * np.sin(theta) * np.cos(elev), np.sin(elev)])
        c[2] = max(c[2], 1.2 + 0.5 * r)  # flat-ish base
        if np.linalg.norm(c[:2]) > 1.0 or c[2] > 2.5:
            continue
        balls.append(dict(centre=[float(x) for x in c], radius=r, density=float(rng.uniform(0.6, 1.0))))
    return {
        "density": {"metaballs": balls, "resolution": int(resolution)},
        "medium": {"extinction_scale": 30.0, "albedo": float(rng.uniform(0.9, 0.999)), "phase": "cornette_shanks",
                   "g": float(rng.uniform(0.6, 0.9)), "rayleigh_fraction": 0.05},
        "sun": {"elevation_deg": float(rng.uniform(20.0, 60.0)), "azimuth_deg": float(rng.uniform(0.0, 360.0)),
                "irradiance": [1.0, 1.0, 1.0]},
        "sky": {"model": "constant", "radiance": [0.01, 0.015, 0.03]},
        "camera": {"position": [0.0, -6.0, 1.2], "look_at": [0.0, 0.0, 1.55], "up": [0.0, 0.0, 1.0],
                   "fov_deg": 30.0, "width": int(size), "height": int(size)},
        "render": {"step_voxels": 0.5, "multiple_scattering": multiple_scattering},
    }


def render_scene_target(scene_dict: dict, name: str = "synthetic") -> Target:
    """Render a scene dictionary and return it as a render target with known camera (and its truth)."""
    from cloudfit.scene import build_scene, parse_scene
    from forward.render import render

    cfg = parse_scene(scene_dict, file=name)
    st = build_scene(cfg, device="cpu")
    with torch.no_grad():
        res = render(st.density, st.medium, st.sun, st.sky, st.camera, st.settings, st.ray_hull())
    img = res.radiance.double().numpy()
    alpha = res.alpha.double().numpy()
    cloud = clean_mask(alpha > 0.02)
    truth = dict(n_balls=len(scene_dict["density"]["metaballs"]), g=scene_dict["medium"]["g"],
                 albedo=scene_dict["medium"]["albedo"], extinction_scale=scene_dict["medium"]["extinction_scale"],
                 metaballs=scene_dict["density"]["metaballs"])
    return Target(img, cloud, np.ones(cloud.shape), "render", name, cfg, alpha, None, True, truth,
                  dict(mask=dict(method="render alpha > 0.02")))


def builtin_target(seed: int = 3, size: int = 64) -> Target:
    """The built-in synthetic target of ``cloudfit fit`` with no TARGET: a random 7-ball cloud at
    64x64 with water-cloud optics (albedo 0.9995, g 0.85, Cornette-Shanks), rendered with the full
    model of a default fit's last stage (discrete ordinates n = 2 for orders >= 2, 6 sky elements)."""
    sd = random_cloud_scene(seed, n_balls=7, size=size, resolution=32, multiple_scattering="discrete_ordinates")
    sd["medium"].update(albedo=0.9995, g=0.85)
    sd["render"].update(sky_elements=6, ordinates_n=2)
    return render_scene_target(sd, name=f"builtin:seed{seed}")
