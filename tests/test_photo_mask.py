"""Automatic photo masks (cloudfit/fit/photo_mask.py) on synthetic frames with a known cloud and on
the real photos in ../shared/photos: bright ground, a dim lower sky, several clouds and a sunset sky
must not become cloud. The blue-red-ratio mask it replaced scored IoU 0.22 / 0.59 / 0.25 / 0.11 on
the four synthetic frames below (the field, the pale lower sky and the whole orange sky taken as
cloud); this one scores 1.00 on each (measured)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from cloudfit.fit.photo_mask import photo_masks

PHOTOS = Path(__file__).resolve().parents[2] / "shared" / "photos"


def _noise(h, w, seed, scale):
    n = ndimage.gaussian_filter(np.random.default_rng(seed).standard_normal((h, w)), scale)
    return n / n.std()


def _sky(h, w, top, bottom, power=1.0):
    t = np.linspace(0, 1, h)[:, None, None] ** power
    return (1 - t) * np.array(top) + t * np.array(bottom) + np.zeros((h, w, 3))


def _blob(h, w, cy, cx, ry, rx, seed):
    gy, gx = np.mgrid[0:h, 0:w]
    return ((gy - cy) / ry) ** 2 + ((gx - cx) / rx) ** 2 < 1.0 + 0.25 * _noise(h, w, seed, 4)


def synthetic_frame(kind: str, h: int = 120, w: int = 160):
    """(linear image, true cloud, true ground) of a textured white cloud with a darker base in a
    sky whose blue fades and pales towards the horizon."""
    img = _sky(h, w, (0.05, 0.10, 0.25), (0.20, 0.22, 0.26))
    ground = np.zeros((h, w), bool)
    white = np.array([0.85, 0.85, 0.88])
    if kind == "bright_field":  # a brown field brighter than the sky above it, 40 % of the frame
        truth = _blob(h, w, 35, 80, 18, 40, 1)
        ground[int(0.6 * h):] = True
        img[ground] = (np.array([0.30, 0.20, 0.10]) * (1 + 0.15 * _noise(h, w, 5, 2))[..., None])[ground]
    elif kind == "dark_lower_sky":  # the sky's lower half darker and greyer than the cloud's base
        img = _sky(h, w, (0.06, 0.12, 0.30), (0.05, 0.055, 0.06), power=1.5)
        truth = _blob(h, w, 40, 80, 20, 45, 2)
    elif kind == "two_clouds":
        truth = _blob(h, w, 40, 45, 16, 30, 3) | _blob(h, w, 70, 120, 14, 26, 4)
    elif kind == "sunset":  # nowhere blue: an orange sky with a cloud lit orange
        img = _sky(h, w, (0.30, 0.15, 0.08), (0.45, 0.22, 0.08))
        truth = _blob(h, w, 50, 80, 18, 40, 6)
        white = np.array([0.9, 0.6, 0.45])
    else:
        raise ValueError(kind)
    shade = 0.75 + 0.25 * np.clip(1 - (np.mgrid[0:h, 0:w][0] - 20) / 60, 0, 1)
    cloud = white * (shade * (1 + 0.08 * _noise(h, w, 9, 2)))[..., None]
    img[truth] = cloud[truth]
    return img, truth, ground


@pytest.mark.parametrize("kind", ["bright_field", "dark_lower_sky", "two_clouds", "sunset"])
def test_synthetic_frames(kind):
    img, truth, ground = synthetic_frame(kind)
    cloud, ignore, info = photo_masks(img)
    iou = (cloud & truth).sum() / (cloud | truth).sum()
    assert iou > 0.9, (kind, iou, info)
    assert (cloud & ~truth).sum() < 0.05 * truth.sum()
    assert ndimage.label(cloud)[1] == ndimage.label(truth)[1]
    sky = ~cloud & ~ignore
    assert (sky & ~truth & ~ground).mean() > 0.8 * (~truth & ~ground).mean()  # the sky is found as sky
    if ground.any():
        assert (ignore & ground).sum() > 0.95 * ground.sum()  # the field is ignored, not fitted


def test_a_textured_frame_without_sky_has_no_sky():
    """No blue and no smooth top rows (an overcast or all-cloud frame): no sky at all, so the fit
    refuses it in one line asking for --mask (tests/test_cli_reliability.py)."""
    rng = np.random.default_rng(0)
    img = np.repeat(0.6 + 0.3 * rng.random((40, 50, 1)), 3, 2)
    cloud, ignore, info = photo_masks(img)
    assert cloud.all() and not ignore.any() and info["sky_fraction"] == 0.0


@pytest.mark.skipif(not PHOTOS.is_dir(), reason="../shared/photos is not there")
def test_real_photos():
    from cloudfit.fit.targets import area_downsample
    from cloudfit.imageio import read_image_linear

    def masks(name):
        img = area_downsample(read_image_linear(PHOTOS / name, 256).astype(np.float64), 256)[0]
        return photo_masks(img)

    cloud, ignore, _ = masks("ccsn_Cu-N017.jpg")  # cumulus over a dark horizon strip
    assert not cloud[-12:].any() and ignore[-12:].mean() > 0.9  # the ground is ignored, not cloud
    assert 0.2 < cloud[: cloud.shape[0] // 2].mean() < 0.6  # the cumulus tops are cloud
    cloud, ignore, _ = masks("ccsn_Cu-N083.jpg")  # several cumulus in a blue sky
    assert ndimage.label(cloud)[1] >= 4 and not ignore.any()
    cloud, ignore, _ = masks("ccsn_Cu-N091.jpg")  # one cumulus in a pale blue sky
    assert ndimage.label(cloud)[1] == 1 and 0.1 < cloud.mean() < 0.3


def test_area_downsample_fractional_factor_is_an_exact_box_filter():
    """A 400 px photo goes to 256 px (an integer factor gave 200): every output pixel is the mean of
    the input over its exact footprint (factor 25/16: the same as repeating each pixel 16 x 16
    times and taking 25 x 25 block means), the image mean is kept, and an integer factor is the
    plain block mean."""
    from cloudfit.fit.targets import area_downsample

    rng = np.random.default_rng(1)
    img = rng.random((400, 300, 3))
    out, f = area_downsample(img, 256)
    assert out.shape == (256, 192, 3) and f == pytest.approx(400 / 256)
    fine = np.repeat(np.repeat(img, 16, 0), 16, 1)
    ref = fine.reshape(256, 25, 192, 25, 3).mean((1, 3))
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)
    assert out.mean() == pytest.approx(img.mean(), rel=1e-12)
    sq = rng.random((400, 400, 3))
    block, f4 = area_downsample(sq, 100)
    assert f4 == 4.0
    np.testing.assert_allclose(block, sq.reshape(100, 4, 100, 4, 3).mean((1, 3)), rtol=0, atol=1e-15)
    same, f1 = area_downsample(sq, 512)
    assert f1 == 1.0 and same is sq
