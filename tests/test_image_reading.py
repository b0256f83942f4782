"""Reading photos as linear sRGB: 16-bit PNGs (Pillow's I;16 -> RGB clips to white), embedded ICC
profiles converted to sRGB (an Adobe RGB (1998) profile written here byte by byte), EXIF
orientation, 16-bit masks."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from PIL import Image

from cloudfit.imageio import read_image_linear, srgb_to_linear

# Adobe RGB (1998), colorants adapted to the D50 PCS (as in Adobe's own profile), gamma 563/256
ADOBE_D50 = np.array([[0.60974, 0.20528, 0.14919],
                      [0.31111, 0.62567, 0.06322],
                      [0.01947, 0.06087, 0.74457]])
ADOBE_GAMMA = 563 / 256
# sRGB colorants adapted to D50 (Bradford), as LittleCMS's built-in sRGB profile
SRGB_D50 = np.array([[0.4360747, 0.3850649, 0.1430804],
                     [0.2225045, 0.7168786, 0.0606169],
                     [0.0139322, 0.0971045, 0.7141733]])


def _s15(x: float) -> bytes:
    return struct.pack(">i", int(round(x * 65536)))


def _xyz_tag(v) -> bytes:
    return b"XYZ " + b"\0" * 4 + b"".join(_s15(c) for c in v)


def icc_matrix_trc(colorants: np.ndarray, gamma: float, name: str) -> bytes:
    """A minimal ICC v2 RGB display profile (matrix + gamma TRC), bytes."""
    text = name.encode("ascii") + b"\0"
    desc = b"desc" + b"\0" * 4 + struct.pack(">I", len(text)) + text + b"\0" * 8 + b"\0" * 3 + b"\0" * 67
    curv = b"curv" + b"\0" * 4 + struct.pack(">I", 1) + struct.pack(">H", int(round(gamma * 256))) + b"\0\0"
    tags = [(b"desc", desc), (b"wtpt", _xyz_tag([0.9642, 1.0, 0.8249])), (b"cprt", b"text" + b"\0" * 4 + b"none\0\0\0\0"),
            (b"rXYZ", _xyz_tag(colorants[:, 0])), (b"gXYZ", _xyz_tag(colorants[:, 1])), (b"bXYZ", _xyz_tag(colorants[:, 2])),
            (b"rTRC", curv), (b"gTRC", curv), (b"bTRC", curv)]
    table_len = 4 + 12 * len(tags)
    offset = 128 + table_len
    entries, blobs = b"", b""
    for sig, data in tags:
        data = data + b"\0" * (-len(data) % 4)
        entries += sig + struct.pack(">II", offset + len(blobs), len(data))
        blobs += data
    body = struct.pack(">I", len(tags)) + entries + blobs
    size = 128 + len(body)
    header = (struct.pack(">I", size) + b"\0" * 4 + struct.pack(">I", 0x02100000) + b"mntrRGB XYZ " + b"\0" * 12
              + b"acsp" + b"\0" * 24 + struct.pack(">I", 0) + _s15(0.9642) + _s15(1.0) + _s15(0.8249) + b"\0" * 48)
    assert len(header) == 128
    return header + body


def test_a_16_bit_grey_png_keeps_its_levels(tmp_path):
    a = np.linspace(0, 65535, 64).reshape(8, 8).astype(np.uint16)
    Image.fromarray(a).save(tmp_path / "g16.png")
    lin = read_image_linear(tmp_path / "g16.png")
    expect = srgb_to_linear(a / 65535.0)
    assert lin.shape == (8, 8, 3)
    np.testing.assert_allclose(lin[..., 1], expect, atol=1e-6)
    assert float(lin.min()) == 0.0 and float(lin.std()) > 0.2  # not uniform white


def test_an_adobe_rgb_photo_is_converted_to_srgb(tmp_path):
    pixel = np.array([200, 100, 50], dtype=np.uint8)
    im = Image.fromarray(np.tile(pixel, (8, 8, 1)))
    im.save(tmp_path / "adobe.png", icc_profile=icc_matrix_trc(ADOBE_D50, ADOBE_GAMMA, "Adobe RGB (1998) test"))
    im.save(tmp_path / "untagged.png")
    lin = read_image_linear(tmp_path / "adobe.png")[0, 0]
    xyz = ADOBE_D50 @ (pixel / 255.0) ** ADOBE_GAMMA
    expect = np.clip(np.linalg.solve(SRGB_D50, xyz), 0, 1)
    np.testing.assert_allclose(lin, expect, atol=0.01)  # 8-bit output of LittleCMS
    untagged = read_image_linear(tmp_path / "untagged.png")[0, 0]
    assert np.abs(untagged - expect).max() > 0.05  # the profile changes the colour: the test can fail


def test_an_srgb_tagged_photo_is_unchanged(tmp_path):
    from PIL import ImageCms

    pixel = np.array([200, 100, 50], dtype=np.uint8)
    im = Image.fromarray(np.tile(pixel, (4, 4, 1)))
    srgb = ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()
    im.save(tmp_path / "srgb.png", icc_profile=srgb)
    np.testing.assert_allclose(read_image_linear(tmp_path / "srgb.png")[0, 0], srgb_to_linear(pixel / 255.0), atol=1e-6)


def test_a_broken_profile_warns_and_reads_as_srgb(tmp_path):
    pixel = np.array([10, 200, 30], dtype=np.uint8)
    Image.fromarray(np.tile(pixel, (4, 4, 1))).save(tmp_path / "bad.png", icc_profile=b"not a profile at all")
    with pytest.warns(UserWarning, match="ICC profile could not be applied"):
        lin = read_image_linear(tmp_path / "bad.png")
    np.testing.assert_allclose(lin[0, 0], srgb_to_linear(pixel / 255.0), atol=1e-6)


def test_exif_orientation_is_applied(tmp_path):
    a = np.zeros((4, 8, 3), np.uint8)
    a[:, :4] = 255  # left half white
    im = Image.fromarray(a)
    exif = im.getexif()
    exif[0x0112] = 6  # rotate 90 deg clockwise on display
    im.save(tmp_path / "rot.jpg", exif=exif.tobytes(), quality=95)
    lin = read_image_linear(tmp_path / "rot.jpg")
    assert lin.shape == (8, 4, 3)
    assert lin[:3].mean() > 0.8 and lin[5:].mean() < 0.1  # white on top after the rotation


def test_a_16_bit_mask_is_read_at_its_levels(tmp_path):
    from cloudfit.fit.targets import read_mask_file

    m = np.zeros((8, 8), np.uint16)
    m[:4] = 65535  # cloud
    m[4:6] = 32768  # ignore
    Image.fromarray(m).save(tmp_path / "m16.png")
    cloud, ignore = read_mask_file(tmp_path / "m16.png", (8, 8))
    assert cloud[:4].all() and not cloud[4:].any()
    assert ignore[4:6].all() and not ignore[:4].any() and not ignore[6:].any()
